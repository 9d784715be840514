"""An importance-weighted ELBO per arm: the group level learns from every arm's marginal likelihood.

The usual ELBO of a guide ``q(g) prod_i q(theta_i | g)`` is, with ``Z_i(g) = p(y_i | g)``,

    E_q(g) [ log p(g) - log q(g) + sum_i ( log Z_i(g) - KL(q(theta_i | g) || p(theta_i | g, y_i)) ) ],

so the group level fits ``p(g) prod_i Z_i(g) exp(-sum_i KL_i(g))``: every arm whose Gaussian block
misses its posterior (a curved reward x call-effect posterior, a plateau where an arm is always
called) tilts the group level by its own ``KL_i(g)``.  Those tilts do not average out over arms, while
the group level's posterior narrows as arms are added, so the bias in units of the posterior width
grows with N.  `ArmImportanceELBO` replaces each arm's term by the importance-weighted bound of
Burda, Grosse and Salakhutdinov (2016) with ``L`` candidates from the arm's block given the group draw,

    log (1/L) sum_l p(theta_il, y_i | g) / q(theta_il | g),

whose gap to ``log Z_i(g)`` shrinks like ``1/L`` (it is the usual ELBO at ``L = 1``).  The arms are
independent given the group level and the steps' thresholds (`bayes_rmab.inference.arm_terms`); the
thresholds come from the first candidate set.  One step costs ``L`` evaluations of the model.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from numpyro.infer.elbo import ELBO

from bayes_rmab.inference.importance import candidate_log_weights

__all__ = ["ArmImportanceELBO", "arm_importance_elbo"]


def arm_importance_elbo(key, guide, params, model, data, context, *, num_candidates: int, arm_sites: tuple,
                        arm_factors: tuple):
    """One draw of the bound (a scalar): a group-level draw, ``num_candidates`` candidates per arm."""
    global_key, arm_key = jax.random.split(key)
    blocks, globals_ = guide.split(guide._init_latent)
    standard_globals = jax.random.normal(global_key, globals_.shape, globals_.dtype)
    globals_ = guide.global_values(params, standard_globals)
    standard = jax.random.normal(arm_key, (num_candidates,) + blocks.shape, blocks.dtype)
    candidates = candidate_log_weights(guide, params, model, data, context, globals_, standard, arm_sites=arm_sites,
                                       arm_factors=arm_factors)
    per_arm = jax.nn.logsumexp(candidates.log_weights, axis=0) - jnp.log(num_candidates)
    return candidates.shared - guide.global_log_density(params, globals_) + jnp.sum(per_arm) + candidates.rest


class ArmImportanceELBO(ELBO):
    """`arm_importance_elbo` as a NumPyro loss for an arm guide (`bayes_rmab.inference.guides`); the
    model takes ``(data, context)``."""

    def __init__(self, num_candidates: int, *, arm_sites: tuple, arm_factors: tuple):
        super().__init__(num_particles=1)
        self.num_candidates, self.arm_sites, self.arm_factors = int(num_candidates), tuple(arm_sites), tuple(arm_factors)

    def loss_with_mutable_state(self, rng_key, param_map, model, guide, *args, **kwargs):
        data, context = args
        elbo = arm_importance_elbo(rng_key, guide, param_map, model, data, context, num_candidates=self.num_candidates,
                                   arm_sites=self.arm_sites, arm_factors=self.arm_factors)
        return {"loss": -elbo, "mutable_state": None}
