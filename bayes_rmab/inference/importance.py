"""Importance ratios of a per-arm guide against the posterior, arm by arm: VI's own diagnostic.

Yao, Vehtari, Simpson and Gelman (2018, "Yes, but did it work?") judge a variational fit by the
Pareto shape k of the importance ratios ``p(theta, y) / q(theta)`` at the guide's draws: below 0.5
the guide is close, above 0.7 importance sampling cannot repair it and its intervals are not to be
trusted.  Over all parameters of a cohort (hundreds of arms) that ratio is a product of hundreds of
factors and always heavy-tailed, so here it is taken arm by arm.  The arms are independent given
the group-level values and the steps' thresholds (`bayes_rmab.inference.arm_terms`), so at a guide
draw ``s`` with group-level values ``g_s``

    log w[s, i] = arms_i(theta_s)  -  log q(theta_s,i | g_s)

is arm i's own factor of the joint ratio: its log joint terms (prior, logs, decisions at the
draw's thresholds) over its block's density in the guide given ``g_s``, both in the unconstrained
space.  `pareto_k` smooths each arm's ``S`` ratios (``arviz.psislw``) and returns its shape ``k``.

For an exact guide the ratio is ``p(y_i | g_s)``, which varies only with the group-level values
(little, when groups hold many arms), so k is small; a block too narrow for its arm's posterior (a
Gaussian where the reward x call-effect posterior is curved) gives heavy tails and a large k.

The per-arm ratios cannot see a group level that is itself wrong (a spread squeezed towards zero:
given it, every arm is well approximated).  `group_log_weights` checks it: the ratio ``p(g, y) /
q(g)`` at the guide's group-level draws, each arm integrated out by importance sampling over its
guide block.  `bayes_rmab.inference.diagnose.khat_problems` judges both.

The arm guides (`bayes_rmab.inference.guides`) provide ``split``, ``join``, ``arm_conditionals`` and
``global_log_density`` on flat latent vectors; `arm_log_weights` needs nothing else.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from bayes_rmab.inference._arviz import az
from bayes_rmab.inference.arm_terms import arm_terms

__all__ = ["ArmWeights", "arm_log_weights", "group_log_weights", "group_log_weights_at", "block_log_density", "pareto_k", "unpack"]


class ArmWeights(NamedTuple):
    """The per-arm importance ratios of ``S`` guide draws."""

    log_weights: Array  # (S, N): arm i's log p-terms minus its block's log q given the draw's group-level values
    shared: Array  # (S,): the group-level log density minus the guide's, log p(g) - log q(g)
    rest: Array  # (S,): the joint's remaining terms (exact-K's -log P(sum = K)), `arm_terms`


def block_log_density(blocks: Array, loc: Array, scale_tril: Array) -> Array:
    """Gaussian log density of every arm block.  blocks, loc: (..., N, d), scale_tril: (..., N, d, d) -> (..., N)."""
    centred = (blocks - loc)[..., None]
    tril = jnp.broadcast_to(scale_tril, centred.shape[:-1] + centred.shape[-2:-1])
    standard = jax.scipy.linalg.solve_triangular(tril, centred, lower=True)[..., 0]
    log_det = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(scale_tril, axis1=-2, axis2=-1))), axis=-1)
    d = blocks.shape[-1]
    return -0.5 * jnp.sum(standard**2, axis=-1) - log_det - 0.5 * d * jnp.log(2 * jnp.pi)


def unpack(guide, flat: Array) -> dict:
    """A flat latent vector (L,) -> site -> unconstrained value (the guide's own unpacking)."""
    return guide._unpack_latent(flat)


def arm_log_weights(flat: Array, guide, params, model, data, context, *, arm_sites: tuple, arm_factors: tuple,
                    batch: int | None = None) -> ArmWeights:
    """The ratios at guide draws ``flat`` (S, L) (unconstrained latent vectors in the model's order),
    ``batch`` draws at a time (None: 16, fewer above N = 6,000 so that memory stays that of a few
    model evaluations)."""
    if batch is None:
        batch = max(1, min(16, 100_000 // data.shape[-1]))

    def one(latent):
        terms = arm_terms(model, unpack(guide, latent), data, context, arm_sites=arm_sites, arm_factors=arm_factors)
        # each draw's block densities inside the map: all S at once held S x N x d x d conditional
        # scales (20 GB at N = 100,000 with S = 1,000, the default fit's check)
        blocks, globals_ = guide.split(latent[None])
        loc, scale_tril = guide.arm_conditionals(params, globals_)
        log_q_arms = block_log_density(blocks, loc, scale_tril)[0]  # (N,)
        log_q_shared = guide.global_log_density(params, globals_)[0]
        return terms.arms - log_q_arms, terms.shared - log_q_shared, terms.rest

    arms, shared, rest = jax.lax.map(one, flat, batch_size=batch)
    return ArmWeights(arms, shared, rest)


def group_log_weights(key, guide, params, model, data, context, *, arm_sites: tuple, arm_factors: tuple,
                      num_groups: int, num_blocks: int, batch: int | None = None) -> Array:
    """The group-level log ratios (num_groups,) ``log p(g_s, y) - log q(g_s)`` of an arm guide at
    ``num_groups`` draws ``g_s`` of its group level, each arm integrated out by importance sampling
    over ``num_blocks`` draws of its block from the guide's conditional given ``g_s``
    (``arm_conditionals``: independent of ``g`` for `AutoArmBlockNormal`, moving with it for
    `AutoArmCoupledNormal`).  The block draws are common: ``b_{s,l,i} = loc_i(g_s) + L_i(g_s) eps_{l,i}``
    with the same ``eps_l`` at every ``g_s``, so the estimates' error hardly varies with ``g`` and the
    ratios vary as ``p(g | y) / q(g)`` does::

        log w(g_s) = log p(g_s) - log q(g_s) + mean_l rest(s, l)
                     + sum_i log mean_l exp(arms_i(g_s, b_{s,l}) - log q(b_{s,l,i} | g_s))

    Each latent vector is built inside the map: memory O(num_blocks N d), not O(num_groups num_blocks N d).
    """
    group_key, block_key = jax.random.split(key)
    _, globals_ = guide.split(guide.get_posterior(params).sample(group_key, (num_groups,)))  # (S, G)
    standard, _ = guide.split(jax.random.normal(block_key, (num_blocks, guide.latent_dim)))  # (L, N, d)
    return group_log_weights_at(globals_, standard, guide, params, model, data, context, arm_sites=arm_sites,
                                arm_factors=arm_factors, batch=batch)


def group_log_weights_at(globals_: Array, standard: Array, guide, params, model, data, context, *, arm_sites: tuple,
                         arm_factors: tuple, batch: int | None = None) -> Array:
    """`group_log_weights` at given group-level draws ``globals_`` (S, G) with the blocks' standard
    normals ``standard`` (L, N, d).  -> (S,)"""
    num_groups, num_blocks = globals_.shape[0], standard.shape[0]
    d, n_arms = standard.shape[-1], data.shape[-1]
    if batch is None:
        batch = max(1, min(16, 100_000 // n_arms))

    def one(index):
        group_values, eps = globals_[index // num_blocks], standard[index % num_blocks]
        loc, scale_tril = guide.arm_conditionals(params, group_values[None])
        loc, scale_tril = loc[0], jnp.broadcast_to(scale_tril, loc.shape[:1] + scale_tril.shape[-3:])[0]
        blocks = loc + jnp.einsum("nij,nj->ni", scale_tril, eps)
        log_det = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(scale_tril, axis1=-2, axis2=-1))), axis=-1)
        log_q = -0.5 * jnp.sum(eps**2, axis=-1) - log_det - 0.5 * d * jnp.log(2 * jnp.pi)  # (N,) log q(b | g)
        terms = arm_terms(model, unpack(guide, guide.join(blocks, group_values)), data, context, arm_sites=arm_sites,
                          arm_factors=arm_factors)
        return terms.arms - log_q, terms.shared, terms.rest

    arms, shared, rest = jax.lax.map(one, jnp.arange(num_groups * num_blocks), batch_size=batch)  # group draw major
    integrated = jax.scipy.special.logsumexp(arms.reshape(num_groups, num_blocks, n_arms), axis=1) - jnp.log(num_blocks)
    group = (shared.reshape(num_groups, num_blocks)[:, 0] - guide.global_log_density(params, globals_)
             + rest.reshape(num_groups, num_blocks).mean(1) + integrated.sum(-1))
    return group


def pareto_k(log_weights) -> np.ndarray:
    """Pareto shape k of each arm's importance ratios.  log_weights: (S, N) -> (N,).

    A ratio of zero (``-inf``: the guide proposed a draw where some arm is not indexable, outside the
    posterior's support) is a weight of zero; a NaN ratio counts as an infinitely heavy tail: k = inf.
    """
    log_weights = np.asarray(log_weights, dtype=np.float64).T  # (N, S)
    floor = np.min(np.where(np.isfinite(log_weights), log_weights, np.inf), axis=1, keepdims=True) - 1e3
    log_weights = np.where(log_weights == -np.inf, floor, log_weights)
    finite = np.isfinite(log_weights).all(axis=1)
    k = np.full(log_weights.shape[0], np.inf)
    if finite.any():
        _, k[finite] = az.psislw(log_weights[finite])
    return k
