"""An importance-weighted ELBO per arm, so that the group level fits the arms' marginal likelihood.

The ELBO of an arm guide ``q(g) prod_i q(b_i | g)`` is, with ``Z_i(g) = p(y_i | g)``,

    E_q(g) [ log p(g) - log q(g) + sum_i ( log Z_i(g) - KL(q(b_i | g) || p(b_i | g, y_i)) ) ]

so its group level fits ``p(g) prod_i Z_i(g) exp(-KL_i(g))``, not ``p(g | y)``: wherever an arm's
Gaussian block fits its conditional posterior worse (a plateau where a large reward makes an arm
always called, a reward x call-effect posterior that is curved), that region of ``g`` is penalised by
the arm's ``KL_i(g)``.  Those penalties add up over arms and do not average out, so the group level
comes out too narrow and misplaced (what VI's group-level check, `bayes_rmab.inference.importance`,
sees on the programme study).  `arm_importance_elbo` replaces each arm's term by the
importance-weighted bound of Burda, Grosse and Salakhutdinov (2016) with ``K`` draws of the arm's block
from the guide given the group draw,

    log (1/K) sum_k p(b_ik, y_i | g) / q(b_ik | g)  <=  log Z_i(g)  (in expectation),

whose gap shrinks like ``1/K`` (``K = 1`` is the usual ELBO).  The arms are independent given the
group level and the steps' thresholds (`bayes_rmab.inference.arm_terms`); the exact-K term that
couples them (``rest``: O(1) per step in total) enters as its mean over the ``K`` draws.  One step
costs ``K`` evaluations of the model, O(N) each.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from numpyro.infer.elbo import ELBO

from bayes_rmab.inference.arm_terms import arm_terms
from bayes_rmab.inference.importance import conditional_blocks, unpack

__all__ = ["ArmImportanceELBO", "arm_importance_elbo", "arm_importance_bound"]


def arm_importance_elbo(key, guide, params, model, data, context, *, num_particles: int, arm_sites: tuple,
                        arm_factors: tuple):
    """One draw of the bound (a scalar): one group-level draw, ``num_particles`` draws of every arm's
    block given it.  ``params``: the guide's constrained parameters."""
    group_key, block_key = jax.random.split(key)
    _, globals_ = guide.split(guide.get_posterior(params).sample(group_key))  # (G,), reparameterised
    blocks, _ = guide.split(guide._init_latent)
    standard = jax.random.normal(block_key, (num_particles,) + blocks.shape, blocks.dtype)  # (K, N, d)
    return arm_importance_bound(globals_, standard, guide, params, model, data, context, arm_sites=arm_sites,
                                arm_factors=arm_factors)


def arm_importance_bound(globals_, standard, guide, params, model, data, context, *, arm_sites: tuple,
                         arm_factors: tuple):
    """The bound at the group-level values ``globals_`` (G,), every arm's block drawn from the guide
    given them with the standard normals ``standard`` (K, N, d).  -> a scalar"""
    draws, log_q = conditional_blocks(guide, params, globals_, standard)  # (K, N, d), (K, N)

    def one(draw):
        terms = arm_terms(model, unpack(guide, guide.join(draw, globals_)), data, context, arm_sites=arm_sites,
                          arm_factors=arm_factors)
        return terms.arms, terms.shared, terms.rest

    arms, shared, rest = jax.vmap(one)(draws)
    per_arm = jax.nn.logsumexp(arms - log_q, axis=0) - jnp.log(standard.shape[0])  # (N,)
    return shared[0] - guide.global_log_density(params, globals_) + jnp.sum(per_arm) + jnp.mean(rest)


class ArmImportanceELBO(ELBO):
    """`arm_importance_elbo` as a NumPyro loss for an arm guide (`bayes_rmab.inference.guides`) of a
    model called as ``model(data, context)``."""

    def __init__(self, num_particles: int, *, arm_sites: tuple, arm_factors: tuple):
        super().__init__(num_particles=int(num_particles))
        self.arm_sites, self.arm_factors = tuple(arm_sites), tuple(arm_factors)

    def loss_with_mutable_state(self, rng_key, param_map, model, guide, *args, **kwargs):
        data, context = args
        elbo = arm_importance_elbo(rng_key, guide, param_map, model, data, context, num_particles=self.num_particles,
                                   arm_sites=self.arm_sites, arm_factors=self.arm_factors)
        return {"loss": -elbo, "mutable_state": None}
