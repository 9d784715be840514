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

Bounded in N.  Every model evaluation above costs O(N), so the check of a large cohort is built to
cost what a fixed number of arms costs where it can.  `subset_log_weights` takes a given set of arms
(`bayes_rmab.inference.vi` draws 2,000 at random): the model is evaluated on those arms' data alone
(`subset_arms`), at fixed thresholds of the steps, since the draw's own soft top-k thresholds would
need every arm's index (`draw_thresholds` measures how little they move from draw to draw at large N).
The group level's ratio sums every arm and cannot be subset; `group_log_weights` streams it: one
group-level draw at a time, the block draws one at a time within it, each arm's log-mean over the
block draws accumulated as it goes, so memory is that of a few model evaluations at any N.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from bayes_rmab.inference._arviz import az
from bayes_rmab.inference.arm_terms import arm_terms

__all__ = ["ArmWeights", "arm_log_weights", "subset_log_weights", "draw_thresholds", "subset_arms",
           "group_log_weights", "group_log_weights_at", "conditional_blocks", "block_log_density", "pareto_k", "unpack"]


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


def _map(function, xs, batch: int):
    """``lax.map`` ``batch`` at a time; one at a time without ``vmap`` when ``batch`` is 1: a vmapped model
    evaluation of one draw (its while loops and gathers batched) took 3 times as long as the plain one
    at N = 100,000 (0.58 s against 0.18 s a draw)."""
    return jax.lax.map(function, xs, batch_size=batch if batch > 1 else None)


def _batch(n_arms: int, batch: int | None) -> int:
    """Draws per vectorised model evaluation: 16 for small cohorts, fewer above N = 6,000, one (no
    ``vmap``) above 50,000, so that memory stays that of a few model evaluations."""
    return max(1, min(16, 100_000 // n_arms)) if batch is None else batch


def arm_log_weights(flat: Array, guide, params, model, data, context, *, arm_sites: tuple, arm_factors: tuple,
                    batch: int | None = None, thresholds: Array | None = None) -> ArmWeights:
    """The ratios at guide draws ``flat`` (S, L) (unconstrained latent vectors in the model's order),
    ``batch`` draws at a time (`_batch`), each at its own soft top-k thresholds, or at ``thresholds``
    (J, H) when given (`subset_log_weights`' reference)."""
    batch = _batch(data.shape[-1], batch)

    def one(latent):
        terms = arm_terms(model, unpack(guide, latent), data, context, arm_sites=arm_sites, arm_factors=arm_factors,
                          thresholds=thresholds)
        # each draw's block densities inside the map: all S at once held S x N x d x d conditional
        # scales (20 GB at N = 100,000 with S = 1,000, the default fit's check)
        blocks, globals_ = guide.split(latent[None])
        loc, scale_tril = guide.arm_conditionals(params, globals_)
        log_q_arms = block_log_density(blocks, loc, scale_tril)[0]  # (N,)
        log_q_shared = guide.global_log_density(params, globals_)[0]
        return terms.arms - log_q_arms, terms.shared - log_q_shared, terms.rest

    arms, shared, rest = _map(one, flat, batch)
    return ArmWeights(arms, shared, rest)


def subset_arms(data, context, arms: Array):
    """The data and context of the arms ``arms`` (m,) alone, for their own terms of the log joint density.

    Every per-arm array is taken at ``arms``: the trajectories' arm axis (last), the transitions, index
    tables and the transition prior's per-arm arrays (leading axis N), the risk groups and features.
    The model's own expert factor on the subset is not any part of the arms' terms (`arm_terms` takes
    the decisions' Bernoulli terms at given thresholds, and the factor only enters ``rest``), so it is
    computed as the cheap Bernoulli kind, at a budget the subset can hold; every pulled (K = N) stays
    every pulled, whose terms are zero.  -> (data, context) with N = m.
    """
    n_arms, m = data.shape[-1], arms.shape[0]

    def first(value):
        return jnp.take(value, arms, axis=0) if jnp.ndim(value) and jnp.shape(value)[0] == n_arms else value

    def last(value):
        return None if value is None else jnp.take(value, arms, axis=-1)

    budget = m if data.budget >= n_arms else min(data.budget, m - 1)
    prior = None if data.transition_prior is None else jax.tree_util.tree_map(first, data.transition_prior)
    sub = dataclasses.replace(
        data, transitions=first(data.transitions), tables=None if data.tables is None else first(data.tables),
        states=last(data.states), actions=last(data.actions), observed=last(data.observed), transition_prior=prior,
        budget=budget, exactly_k=False)
    sub_context = context._replace(
        kind="bernoulli",
        groups=None if context.groups is None else jnp.take(jnp.asarray(context.groups), arms, axis=0),
        features=None if context.features is None else jnp.take(jnp.asarray(context.features), arms, axis=0))
    return sub, sub_context


def subset_log_weights(key, guide, params, model, data, context, *, arms: Array, num_draws: int, thresholds: Array,
                       arm_sites: tuple, arm_factors: tuple) -> Array:
    """The per-arm log ratios (num_draws, m) of the arms ``arms`` (m,) at ``num_draws`` guide draws (one
    each of ``jax.random.split(key, num_draws)``), their decisions' terms at ``thresholds`` (J, H).

    The model is evaluated on the subset alone (`subset_arms`: O(m) a draw); drawing each guide sample
    in full and reading its subset is O(N d^2) arithmetic (at N = 100,000 and m = 2,000 the whole of a
    draw took 20 ms on a loaded machine, a tenth of a full model evaluation).  Equal to
    `arm_log_weights` at the same draws and ``thresholds``, columns ``arms`` (tested).
    """
    posterior = guide.get_posterior(params)
    sub_data, sub_context = subset_arms(data, context, arms)

    def one(draw_key):
        latent = posterior.sample(draw_key)
        sites = unpack(guide, latent)
        sites = {name: value[arms] if name in arm_sites else value for name, value in sites.items()}
        # the subset's own factor is the cheap Bernoulli kind; its arms' terms stay those of the model's kind
        terms = arm_terms(model, sites, sub_data, sub_context, arm_sites=arm_sites, arm_factors=arm_factors,
                          thresholds=thresholds, clamp=context.kind != "exact_k")
        blocks, globals_ = guide.split(latent[None])
        loc, scale_tril = guide.arm_conditionals(params, globals_)
        log_q = block_log_density(blocks[:, arms], loc[:, arms], scale_tril[..., arms, :, :])[0]  # (m,)
        return terms.arms - log_q

    return _map(one, jax.random.split(key, num_draws), 1)


def draw_thresholds(key, guide, params, model, data, context, *, num_draws: int, arm_sites: tuple,
                    arm_factors: tuple) -> Array:
    """The steps' soft top-k thresholds at ``num_draws`` guide draws, a full model evaluation each.
    -> (num_draws, J, H)"""
    posterior = guide.get_posterior(params)

    def one(draw_key):
        sites = unpack(guide, posterior.sample(draw_key))
        return arm_terms(model, sites, data, context, arm_sites=arm_sites, arm_factors=arm_factors).thresholds

    return _map(one, jax.random.split(key, num_draws), 1)


def group_log_weights(key, guide, params, model, data, context, *, arm_sites: tuple, arm_factors: tuple,
                      num_groups: int, num_blocks: int, batch: int | None = None) -> Array:
    """The group-level log ratios (num_groups,) ``log p(g_s, y) - log q(g_s)`` of an arm guide at
    ``num_groups`` draws ``g_s`` of its group level (one guide draw each of ``jax.random.split(group_key,
    num_groups)``), each arm integrated out by importance sampling over ``num_blocks`` draws of its
    block from the guide's conditional given ``g_s`` (``arm_conditionals``: independent of ``g`` for
    `AutoArmBlockNormal`, moving with it for `AutoArmCoupledNormal`).  The block draws are common:
    ``b_{s,l,i} = loc_i(g_s) + L_i(g_s) eps_{l,i}`` with the same ``eps_l`` at every ``g_s``, so the
    estimates' error hardly varies with ``g`` and the ratios vary as ``p(g | y) / q(g)`` does::

        log w(g_s) = log p(g_s) - log q(g_s) + mean_l rest(s, l)
                     + sum_i log mean_l exp(arms_i(g_s, b_{s,l}) - log q(b_{s,l,i} | g_s))

    Streamed (`group_log_weights_at`): at no time are more than the standard normals (L, N, d) and
    one latent vector held; the one-shot form held (G L, latent) draws and (G, L, N) terms, 2 GB at
    N = 100,000 with the default 200 x 4 (20 GB at 10^6).
    """
    group_key, block_key = jax.random.split(key)
    posterior = guide.get_posterior(params)

    def group_draw(draw_key):
        return guide.split(posterior.sample(draw_key))[1]  # (Gdim,): only the group-level values are kept

    globals_ = _map(group_draw, jax.random.split(group_key, num_groups), 1)  # (G, Gdim)
    standard, _ = guide.split(jax.random.normal(block_key, (num_blocks, guide.latent_dim)))  # (L, N, d)
    return group_log_weights_at(globals_, standard, guide, params, model, data, context, arm_sites=arm_sites,
                                arm_factors=arm_factors, batch=batch)


def conditional_blocks(guide, params, group_values: Array, standard: Array) -> tuple[Array, Array]:
    """Arm blocks drawn from the guide's conditional given the group-level values ``group_values`` (G,),
    ``b_i = loc_i(g) + L_i(g) eps_i`` for standard normals ``standard`` (..., N, d), and their log
    density in it.  -> (blocks (..., N, d), log q(b | g) (..., N))"""
    loc, scale_tril = guide.arm_conditionals(params, group_values[None])
    loc, scale_tril = loc[0], jnp.broadcast_to(scale_tril, loc.shape[:1] + scale_tril.shape[-3:])[0]
    blocks = loc + jnp.einsum("nij,...nj->...ni", scale_tril, standard)
    log_det = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(scale_tril, axis1=-2, axis2=-1))), axis=-1)  # (N,)
    d = standard.shape[-1]
    return blocks, -0.5 * jnp.sum(standard**2, axis=-1) - log_det - 0.5 * d * jnp.log(2 * jnp.pi)


def group_log_weights_at(globals_: Array, standard: Array, guide, params, model, data, context, *, arm_sites: tuple,
                         arm_factors: tuple, batch: int | None = None) -> Array:
    """`group_log_weights` at given group-level draws ``globals_`` (S, G) with the blocks' standard
    normals ``standard`` (L, N, d).  -> (S,)

    One group draw at a time (``batch`` of them vectorised, `_batch`), and within each the block draws
    one at a time, each arm's ``log sum_l`` kept as a running ``logaddexp`` (N,)."""
    num_blocks, n_arms = standard.shape[0], data.shape[-1]

    def one_group(group_values):
        blocks, log_q = conditional_blocks(guide, params, group_values, standard)  # (L, N, d), (L, N)

        def one_block(carry, inputs):
            running, rest, _ = carry
            block, block_log_q = inputs
            terms = arm_terms(model, unpack(guide, guide.join(block, group_values)), data, context,
                              arm_sites=arm_sites, arm_factors=arm_factors)
            return (jnp.logaddexp(running, terms.arms - block_log_q), rest + terms.rest, terms.shared), None

        start = (jnp.full(n_arms, -jnp.inf, blocks.dtype), jnp.zeros((), blocks.dtype), jnp.zeros((), blocks.dtype))
        (running, rest, shared), _ = jax.lax.scan(one_block, start, (blocks, log_q))
        integrated = running - jnp.log(num_blocks)  # (N,): each arm's log mean over the block draws
        # shared (log p(g)) is the same at every block draw: the last one's
        return shared - guide.global_log_density(params, group_values) + rest / num_blocks + integrated.sum()

    return _map(one_group, globals_, _batch(n_arms, batch))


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
