"""Importance resampling of an arm guide's draws: the group level by PSIS, each arm given it.

An arm guide (`bayes_rmab.inference.guides`) is ``q(g) prod_i q(theta_i | g)``.  The posterior is
``p(g | y) prod_i p(theta_i | g, y_i)`` given the steps' thresholds (`bayes_rmab.inference.arm_terms`),
with ``p(g | y) ∝ p(g) prod_i Z_i(g)`` and ``Z_i(g) = p(y_i | g)``.  So

1. *group level* (`group_log_weights`): at each group-level draw ``g_s`` every ``Z_i(g_s)`` is
   estimated by importance sampling with ``L`` candidates of arm i's block, and ``log p(g_s) -
   log q(g_s) + sum_i log Z_i(g_s)`` is the log ratio of ``g_s`` (the arms integrated out).  The
   candidates' standard normals are the same at every ``g_s`` (common random numbers): the estimate
   is then a smooth function of ``g`` whose error is nearly the same at every draw, so it cancels when
   the ratios are normalised instead of adding ``N`` arms' worth of noise to each ratio.  PSIS
   (``arviz.psislw``) smooths the ratios; their Pareto k is the group level's diagnostic, and the
   group-level draws are resampled by the smoothed weights.
2. *arms* (`arm_resample`): at each (resampled) group-level draw, ``L`` fresh candidates of every arm's
   block, one of them kept with probability proportional to its ratio (sampling-importance-
   resampling, Rubin 1988): given ``g`` an arm's draw then follows ``p(theta_i | g, y_i)`` as ``L``
   grows.  The ratios of the first candidates (plain guide draws given ``g``) give every arm's
   Pareto k (`bayes_rmab.inference.importance.pareto_k`).

Both steps cost ``S L`` evaluations of the model, O(N) each.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from bayes_rmab.inference._arviz import az
from bayes_rmab.inference.importance import candidate_log_weights

__all__ = ["group_log_weights", "arm_resample", "resample_indices"]


def _batch(num_candidates, data) -> int:
    j, h, n = data.shape
    return int(max(1, 2**20 // (num_candidates * j * h * n)))


def group_log_weights(key, guide, params, model, data, context, standard_globals: Array, *, num_candidates: int,
                      arm_sites: tuple, arm_factors: tuple, proposal_scale: float = 1.0) -> Array:
    """The log ratio of every group-level draw, the arms integrated out (module docstring).
    standard_globals: (S, G) standard normals of the group-level draws -> (S,)."""
    blocks, _ = guide.split(guide._init_latent)
    standard = jax.random.normal(key, (num_candidates,) + blocks.shape, blocks.dtype)  # shared by every draw

    def one(standard_global):
        globals_ = guide.global_values(params, standard_global)
        candidates = candidate_log_weights(guide, params, model, data, context, globals_, standard, arm_sites=arm_sites,
                                           arm_factors=arm_factors, proposal_scale=proposal_scale)
        per_arm = jax.nn.logsumexp(candidates.log_weights, axis=0) - jnp.log(num_candidates)
        return candidates.shared - guide.global_log_density(params, globals_) + jnp.sum(per_arm) + candidates.rest

    return jax.lax.map(one, standard_globals, batch_size=_batch(num_candidates, data))


def arm_resample(key, guide, params, model, data, context, standard_globals: Array, *, num_candidates: int,
                 arm_sites: tuple, arm_factors: tuple, proposal_scale: float = 1.0, resample: bool = True):
    """One draw of every arm's block per group-level draw.  standard_globals: (S, G) -> (flat latent
    vectors (S, L_latent), the first candidates' log ratios (S, N)).  ``resample=False`` keeps the first
    candidate (a plain guide draw given the group level)."""
    blocks, _ = guide.split(guide._init_latent)
    keys = jax.random.split(key, standard_globals.shape[0])
    arms = jnp.arange(blocks.shape[0])

    def one(inputs):
        standard_global, draw_key = inputs
        candidate_key, choice_key = jax.random.split(draw_key)
        globals_ = guide.global_values(params, standard_global)
        standard = jax.random.normal(candidate_key, (num_candidates,) + blocks.shape, blocks.dtype)
        candidates = candidate_log_weights(guide, params, model, data, context, globals_, standard, arm_sites=arm_sites,
                                           arm_factors=arm_factors, proposal_scale=proposal_scale)
        log_weights = jnp.where(jnp.isnan(candidates.log_weights), -jnp.inf, candidates.log_weights)
        choice = jax.random.categorical(choice_key, log_weights, axis=0) if resample else jnp.zeros_like(arms)
        return guide.join(candidates.blocks[choice, arms], globals_), candidates.log_weights[0]

    return jax.lax.map(one, (standard_globals, keys), batch_size=_batch(num_candidates, data))


def resample_indices(seed: int, log_weights) -> tuple[np.ndarray, float]:
    """PSIS-smoothed weights of ``S`` log ratios, and ``S`` indices drawn by them (systematic
    resampling: each draw kept about its weight's share of times).  -> (indices (S,), Pareto k)."""
    log_weights = np.asarray(log_weights, dtype=np.float64)
    if not np.isfinite(log_weights).any():
        return np.arange(log_weights.size), float("inf")
    floor = np.min(log_weights[np.isfinite(log_weights)]) - 1e3
    log_weights = np.where(np.isfinite(log_weights), log_weights, floor)
    smoothed, k = az.psislw(log_weights)
    weights = np.exp(smoothed - np.max(smoothed))
    weights /= weights.sum()
    positions = (np.random.default_rng(seed).random() + np.arange(weights.size)) / weights.size
    indices = np.minimum(np.searchsorted(np.cumsum(weights), positions), weights.size - 1)
    return indices, float(k)
