"""Each arm integrated out by its own Laplace approximation at the group-level values: VI's nested
Laplace correction (``VI(correction="laplace")``).

`bayes_rmab.inference.group_resample` estimates the group level's marginal posterior density

    f(g) = log p(g) + rest(g) + sum_i log p(y_i | g)

by importance sampling each arm's block from the guide's conditional ``q(b_i | g)``.  Those
conditionals were fitted where the guide's own (too narrow) group level lies, so a few guide standard
deviations out they miss each arm's conditional posterior, every ``p(y_i | g)`` comes out too low there,
and ``f`` is too narrow (README, "And VI?").  Here the proposal of each arm's block is fitted at ``g``
itself, as in INLA's nested Laplace approximations (Rue, Martino and Chopin 2009):

1. `arm_laplace`: from the guide's conditional mean at ``g``, a few Newton steps on each arm's own log
   joint terms ``arms_i(g, b_i)`` (`bayes_rmab.inference.arm_terms`) with the steps' soft top-k
   thresholds held at their value at the start (so that the arms are independent: one gradient of
   their sum is every arm's gradient); each arm's Hessian by central differences of that gradient,
   every arm's coordinate j stepped at once (d + d gradients for all N Hessians; the likelihood's
   custom VJPs have no forward mode), its eigenvalues floored, each step capped and halved where it
   does not raise the arm's terms;
2. `nested_terms`: each arm's ``log p(y_i | g)`` by importance sampling over ``L`` draws of a
   multivariate t (``dof``) at its mode with the inverse negative Hessian as its scale, the draws'
   standard normals and chi-square mixtures the same at every ``g`` (so ``f`` is smooth in ``g``),
   the arms' decisions at the thresholds of the modes, ``rest`` (the exact-K term) at the modes.

Given ``g`` the estimate of each ``p(y_i | g)`` is unbiased for any proposal, and the proposal is now
as good as a Gaussian (a t) fitted at ``g`` can be, wherever ``g`` lies.  The group level then goes as
in `group_resample`: its Laplace approximation (BFGS on ``f``; ``f``'s gradient with the arms'
proposals held fixed, the gradient of an importance estimate), a t proposal, Pareto-smoothed
importance resampling, and each arm's block resampled among its ``L`` draws in proportion to its own
ratio.  Cost per group value: ``newton_steps`` x (2 d + 1) gradients and 2 evaluations of the arms'
terms (at fixed thresholds: no exact-K normaliser, a thirtieth of a full model evaluation at N = 999),
``L`` more evaluations of them and one full evaluation; O(N), vectorised over arms.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from bayes_rmab.inference.arm_terms import arm_terms
from bayes_rmab.inference.importance import conditional_blocks, unpack

__all__ = ["ArmLaplace", "block_hessians", "arm_laplace", "arm_t_log_density", "nested_terms", "nested_proposal_terms",
           "group_newton", "weighted_moments", "HeldProposal", "held_proposal", "held_terms", "held_weights", "ADAPT_ROUNDS", "NEWTON_STEPS", "GROUP_NEWTON_STEPS", "MIN_PRECISION", "MAX_STEP", "DIFFERENCE_STEP"]

NEWTON_STEPS = 4  # from the guide's conditional mean; each costs 2 d + 1 gradients of the arms' terms
# an arm's block is in standard-normal units of its prior (z-scores): a precision below 0.1 (a standard
# deviation above 3 prior ones) is a direction the data flatten beyond the prior, not a real one
MIN_PRECISION = 0.1
MAX_STEP = 1.0  # a Newton step moves each coordinate at most one prior standard deviation
DIFFERENCE_STEP = 0.1  # central differences of the gradient, in the guide's conditional standard deviations
GROUP_NEWTON_STEPS = 4  # the group level's Newton steps, each 2 G + 1 gradients of f
GROUP_MAX_STEP = 3.0  # a group-level step is at most this long in its own Hessian's metric
# After the Laplace proposal's draws, this many rounds of a t refitted to the weighted draws (adaptive
# importance sampling).  None: on the programme study (N = 45, datasets 0-9, 1,000 x 8) the Laplace
# proposal alone left 5 to 20 effective draws of 1,000 on 6 datasets, and 2 rounds refitted to those few
# draws covered less (0.58 of the arms against 0.78; README, "And VI?")
ADAPT_ROUNDS = 0


class ArmLaplace(NamedTuple):
    """Every arm's Laplace approximation at one group value."""

    modes: Array  # (N, d) each arm's block after the Newton steps
    scale_tril: Array  # (N, d, d) Cholesky factor of the inverse of the negative Hessian there
    log_evidence: Array  # (N,) the Laplace approximation of log p(y_i | g), at the thresholds below
    values: Array  # (N,) the arms' terms at the modes
    thresholds: Array  # (J, H) the thresholds the Newton steps held


def block_hessians(gradient, blocks: Array, steps: Array) -> Array:
    """Every arm's Hessian of a function that is a sum of one term per arm, by central differences of
    its ``gradient`` ((N, d) -> (N, d)), coordinate j of every arm stepped by ``steps[:, j]`` at once.
    blocks, steps: (N, d) -> (N, d, d), symmetrised."""
    d = blocks.shape[-1]

    def column(unit):
        step = steps * unit  # (N, d): coordinate j of every arm
        return (gradient(blocks + step) - gradient(blocks - step)) / (2 * jnp.sum(step, axis=-1, keepdims=True))

    columns = jax.lax.map(column, jnp.eye(d, dtype=blocks.dtype))  # (d, N, d): [j, i, k] = d grad_ik / d b_ij
    hessian = jnp.moveaxis(columns, 0, -1)
    return 0.5 * (hessian + jnp.swapaxes(hessian, -1, -2))


def _precision(hessian: Array, min_precision: float) -> tuple[Array, Array]:
    """The negative Hessians (N, d, d), not finite entries replaced by the prior's unit precision,
    eigenvalues floored at ``min_precision``.  -> (eigenvalues (N, d), eigenvectors (N, d, d))"""
    d = hessian.shape[-1]
    negative = jnp.where(jnp.isfinite(hessian), -hessian, jnp.eye(d, dtype=hessian.dtype))
    values, vectors = jnp.linalg.eigh(negative)
    return jnp.maximum(jnp.where(jnp.isfinite(values), values, 1.0), min_precision), vectors


def arm_laplace(objective, gradient, start: Array, steps: Array, *, newton_steps: int = NEWTON_STEPS,
                min_precision: float = MIN_PRECISION, max_step: float = MAX_STEP) -> ArmLaplace:
    """Every arm's Laplace approximation: ``newton_steps`` Newton steps on ``objective`` ((N, d) ->
    (N,), one term per arm, each depending on its own block only) from ``start`` (N, d), Hessians by
    `block_hessians` with ``steps`` (N, d).  Each step is capped at ``max_step`` per coordinate and
    taken whole or halved, whichever raises the arm's term more, else not taken.  ``thresholds`` of
    the result is left empty (the caller's).  -> `ArmLaplace`"""

    def finite_gradient(blocks):
        value = gradient(blocks)
        return jnp.where(jnp.isfinite(value), value, 0.0)

    def newton(carry, _):
        blocks, value = carry
        values, vectors = _precision(block_hessians(finite_gradient, blocks, steps), min_precision)
        direction = jnp.einsum("nij,nj,nkj,nk->ni", vectors, 1.0 / values, vectors, finite_gradient(blocks))
        direction = jnp.clip(direction, -max_step, max_step)
        full, half = objective(blocks + direction), objective(blocks + 0.5 * direction)
        full, half = (jnp.where(jnp.isfinite(v), v, -jnp.inf) for v in (full, half))
        take_full = (full >= half) & (full > value)
        take_half = ~take_full & (half > value)
        blocks = blocks + jnp.where(take_full, 1.0, jnp.where(take_half, 0.5, 0.0))[:, None] * direction
        return (blocks, jnp.where(take_full, full, jnp.where(take_half, half, value))), None

    start_value = jnp.where(jnp.isfinite(value := objective(start)), value, -jnp.inf)
    (modes, values), _ = jax.lax.scan(newton, (start, start_value), None, length=newton_steps)
    precision_values, vectors = _precision(block_hessians(finite_gradient, modes, steps), min_precision)
    covariance = jnp.einsum("nij,nj,nkj->nik", vectors, 1.0 / precision_values, vectors)
    d = start.shape[-1]
    scale_tril = jnp.linalg.cholesky(0.5 * (covariance + jnp.swapaxes(covariance, -1, -2))
                                     + 1e-9 * jnp.eye(d, dtype=start.dtype))
    log_evidence = values + 0.5 * d * jnp.log(2 * jnp.pi) - 0.5 * jnp.sum(jnp.log(precision_values), axis=-1)
    return ArmLaplace(modes, scale_tril, log_evidence, values, jnp.zeros((0, 0), start.dtype))


def arm_t_log_density(standard: Array, mix: Array, scale_tril: Array, dof: float) -> Array:
    """Log density of each arm's draw ``mode + sqrt(mix) L eps`` in its multivariate t (``dof`` inf: a
    Gaussian, ``mix`` 1), from the standard normals ``standard`` (..., N, d) and chi-square mixtures
    ``mix`` (..., N) (``dof / chi2_dof``); scale_tril: (N, d, d) -> (..., N)."""
    d = standard.shape[-1]
    log_det = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(scale_tril, axis1=-2, axis2=-1))), axis=-1)  # (N,)
    quad = mix * jnp.sum(standard**2, axis=-1)  # the draw's squared distance in the scale's metric
    if np.isinf(dof):
        return -0.5 * quad - log_det - 0.5 * d * jnp.log(2 * jnp.pi)
    return (jax.scipy.special.gammaln((dof + d) / 2) - jax.scipy.special.gammaln(dof / 2) - 0.5 * d * jnp.log(dof * jnp.pi)
            - log_det - 0.5 * (dof + d) * jnp.log1p(quad / dof))


def nested_terms(group_values: Array, standard: Array, mix: Array, guide, params, model, data, context, *, dof: float,
                 arm_sites: tuple, arm_factors: tuple, newton_steps: int = NEWTON_STEPS):
    """``f(g)`` (module docstring) at group-level values ``group_values`` (G,), each arm integrated out by
    importance sampling over its ``L`` draws from its Laplace t, from the standard normals ``standard``
    (L, N, d) and mixtures ``mix`` (L, N).  The proposals (modes, scales, thresholds) are held fixed
    for the gradient: ``jax.grad`` of ``f`` is the gradient of the importance estimate.
    -> (f (), every arm's log ratio at every draw (L, N), the draws (L, N, d), `ArmLaplace`)"""
    terms = dict(arm_sites=arm_sites, arm_factors=arm_factors)
    zeros = jnp.zeros(standard.shape[1:], standard.dtype)
    start, _ = conditional_blocks(guide, params, group_values, zeros)  # the guide's conditional mean (N, d)
    _, conditional_tril = guide.arm_conditionals(params, group_values[None])
    conditional_tril = jnp.broadcast_to(conditional_tril, (1,) + conditional_tril.shape[-3:])[0]  # (N, d, d)
    conditional_sd = jnp.sqrt(jnp.sum(conditional_tril**2, axis=-1))  # (N, d): each coordinate's

    def at(blocks, thresholds=None):
        return arm_terms(model, unpack(guide, guide.join(blocks, group_values)), data, context, thresholds=thresholds,
                         **terms)

    fixed_g = jax.lax.stop_gradient(group_values)
    start = jax.lax.stop_gradient(start)
    thresholds = jax.lax.stop_gradient(at(start).thresholds)

    def objective(blocks):
        return arm_terms(model, unpack(guide, guide.join(blocks, fixed_g)), data, context, thresholds=thresholds,
                         **terms).arms

    laplace = arm_laplace(objective, jax.grad(lambda blocks: jnp.sum(objective(blocks))), start,
                          jax.lax.stop_gradient(DIFFERENCE_STEP * conditional_sd), newton_steps=newton_steps)
    laplace = jax.tree_util.tree_map(jax.lax.stop_gradient, laplace._replace(thresholds=thresholds))
    at_modes = at(laplace.modes)  # rest and the thresholds of the modes
    modes_thresholds = jax.lax.stop_gradient(at_modes.thresholds)
    draws = laplace.modes + jnp.sqrt(mix)[..., None] * jnp.einsum("nij,lnj->lni", laplace.scale_tril, standard)
    log_q = arm_t_log_density(standard, mix, laplace.scale_tril, dof)  # (L, N)
    arms = jax.lax.map(lambda blocks: at(blocks, modes_thresholds).arms, draws) - log_q  # (L, N)
    per_arm = jax.nn.logsumexp(arms, axis=0) - jnp.log(standard.shape[0])
    return at_modes.shared + at_modes.rest + jnp.sum(per_arm), arms, draws, laplace._replace(thresholds=modes_thresholds)


def group_newton(log_density, start: Array, steps: Array, *, fallback: Array, newton_steps: int = GROUP_NEWTON_STEPS,
                 max_sd: float = 10.0) -> tuple[Array, Array, Array]:
    """Mode and covariance of a Gaussian fitted to ``log_density`` ((G,) -> ()) by ``newton_steps``
    Newton steps from ``start`` (G,), each Hessian by central differences of ``jax.grad(log_density)``
    (`group_resample.fd_hessian`, ``steps`` (G,)), its eigenvalues floored at ``1 / max_sd**2``, entries
    that are not finite taken from ``fallback`` (G, G), a precision matrix.  Each step is at most
    `GROUP_MAX_STEP` long in the Hessian's metric and taken whole, halved or quartered, whichever gives
    the highest density, if higher.

    Not BFGS (`group_resample.laplace`): the gradient of `nested_terms`' ``f`` holds the arms'
    proposals fixed, so it is not quite the gradient of its value (a quarter apart on a 12-arm test
    fit), and BFGS's line search stopped after two iterations there; Newton needs the gradient only to
    point uphill, and its steps are judged by the value.  -> (mode (G,), covariance (G, G), steps taken ())"""
    from bayes_rmab.inference.group_resample import fd_hessian

    gradient = jax.grad(log_density)

    def precision_at(x):
        precision = -fd_hessian(gradient, x, steps)
        precision = jnp.where(jnp.isfinite(precision), precision, fallback)
        values, vectors = jnp.linalg.eigh(0.5 * (precision + precision.T))
        return jnp.maximum(jnp.where(jnp.isfinite(values), values, 1.0 / max_sd**2), 1.0 / max_sd**2), vectors

    def finite(value):
        return jnp.where(jnp.isfinite(value), value, -jnp.inf)

    def newton(carry, _):
        x, value, taken = carry
        values, vectors = precision_at(x)
        slope = gradient(x)
        slope = jnp.where(jnp.isfinite(slope), slope, 0.0)
        step = vectors @ ((vectors.T @ slope) / values)
        length = jnp.sqrt(jnp.sum(values * (vectors.T @ step) ** 2))
        step = step * jnp.minimum(1.0, GROUP_MAX_STEP / jnp.maximum(length, 1e-12))
        fractions = jnp.asarray([1.0, 0.5, 0.25], x.dtype)
        tries = jax.lax.map(lambda t: finite(log_density(x + t * step)), fractions)  # one copy of f to compile
        best = jnp.argmax(tries)
        better = tries[best] > value
        fraction = fractions[best]
        return (jnp.where(better, x + fraction * step, x), jnp.where(better, tries[best], value),
                taken + better.astype(jnp.int32)), None

    (mode, _, taken), _ = jax.lax.scan(newton, (start, finite(log_density(start)), jnp.zeros((), jnp.int32)), None,
                                       length=newton_steps)
    values, vectors = precision_at(mode)
    covariance = (vectors / values) @ vectors.T
    return mode, 0.5 * (covariance + covariance.T), taken


def weighted_moments(draws: Array, log_weights: Array, fallback_loc: Array, fallback_covariance: Array, *,
                     ridge: float = 0.1) -> tuple[Array, Array]:
    """Mean (G,) and covariance (G, G) of draws (S, G) under their importance weights, truncated at
    ``sqrt(S)`` times their mean (Ionides 2008) so that one draw cannot make the covariance singular,
    plus ``ridge`` times ``fallback_covariance``; no finite weight: the fallbacks."""
    finite = jnp.isfinite(log_weights)
    shifted = jnp.where(finite, log_weights - jnp.max(jnp.where(finite, log_weights, -jnp.inf)), -jnp.inf)
    weights = jnp.exp(shifted)
    weights = jnp.minimum(weights, jnp.sqrt(draws.shape[0]) * jnp.mean(weights))
    total = jnp.sum(weights)
    weights = weights / jnp.where(total > 0, total, 1.0)
    loc = weights @ draws
    centred = draws - loc
    covariance = (weights[:, None] * centred).T @ centred + ridge * fallback_covariance
    ok = jnp.any(finite) & jnp.all(jnp.isfinite(loc)) & jnp.all(jnp.isfinite(covariance))
    return jnp.where(ok, loc, fallback_loc), jnp.where(ok, 0.5 * (covariance + covariance.T), fallback_covariance)


def nested_proposal_terms(key, draws: Array, log_r: Array, standard: Array, mix: Array, guide, params, model, data,
                          context, *, dof: float, arm_sites: tuple, arm_factors: tuple,
                          newton_steps: int = NEWTON_STEPS) -> tuple[Array, Array]:
    """At group-level draws ``draws`` (S, G) of a proposal with log density ``log_r`` (S,): the log weights
    ``f(g_s) - log r(g_s)`` (S,) and, per draw, every arm's block chosen among its ``L`` draws in
    proportion to its ratio (Gumbel-max).  -> ((S,), blocks (S, N, d))"""
    keys = jax.random.split(key, draws.shape[0])
    arm_index = jnp.arange(standard.shape[1])

    def one(inputs):
        group_values, draw_key = inputs
        value, arms, blocks, _ = nested_terms(group_values, standard, mix, guide, params, model, data, context, dof=dof,
                                              arm_sites=arm_sites, arm_factors=arm_factors, newton_steps=newton_steps)
        noisy = jnp.where(jnp.isnan(arms), -jnp.inf, arms) + jax.random.gumbel(draw_key, arms.shape, arms.dtype)
        return value, blocks[jnp.argmax(noisy, axis=0), arm_index]

    values, chosen = jax.lax.map(one, (draws, keys))
    return values - log_r, chosen


# --- every arm's proposal held across group values (``VI(correction="laplace_held")``) -----------------
# `nested_terms` refits each arm's t at every group value, and that fit is not a smooth function of it:
# on programme dataset 2 (N = 999), moving the group values 0.01 along a line moved the sum of the arms'
# modes by 1-5 (their 4 Newton steps, each taken whole, halved or not at all, from starts where the
# arms' Hessians are not negative definite), so ``f`` jumped by 10-24 nats between neighbours while its
# gradient (the proposals held) changed by a few: a finite-difference Hessian of ``f`` with 14 of 30
# eigenvalues negative, a group-level proposal nowhere near ``f``'s mode, and weights that pick 3-6
# draws of 1,000.  Held fixed, the proposals make ``f`` a smooth function of ``g`` whose gradient is its
# own, and every arm's estimate stays unbiased at every ``g`` (any proposal will do).  It serves where the
# arms' conditionals hardly move over the group level's posterior; at N = 999 that posterior was not
# narrow in every direction (Laplace standard deviations 0.03 to 4.2), the held estimate's downward bias
# grew away from where the t's were fitted, and the correction covered less than `nested_terms`'
# (README, "Why its weights fail at N = 999").


class HeldProposal(NamedTuple):
    """Every arm's ``L`` draws of its Laplace t fitted at one group value, held for every other."""

    draws: Array  # (L, N, d)
    log_q: Array  # (L, N) their log density in the t
    modes: Array  # (N, d) the t's centres: ``rest`` and the thresholds are taken there


def held_proposal(group_values: Array, standard: Array, mix: Array, guide, params, model, data, context, *, dof: float,
                  arm_sites: tuple, arm_factors: tuple, newton_steps: int = NEWTON_STEPS) -> HeldProposal:
    """Every arm's Laplace t at ``group_values`` (G,) (`nested_terms`' fit) and its draws from the standard
    normals ``standard`` (L, N, d) and mixtures ``mix`` (L, N).  -> `HeldProposal`"""
    _, _, draws, laplace = nested_terms(group_values, standard, mix, guide, params, model, data, context, dof=dof,
                                        arm_sites=arm_sites, arm_factors=arm_factors, newton_steps=newton_steps)
    proposal = HeldProposal(draws, arm_t_log_density(standard, mix, laplace.scale_tril, dof), laplace.modes)
    return jax.tree_util.tree_map(jax.lax.stop_gradient, proposal)


def held_terms(group_values: Array, proposal: HeldProposal, guide, params, model, data, context, *, arm_sites: tuple,
               arm_factors: tuple) -> tuple[Array, Array]:
    """``f(g)`` (module docstring) at ``group_values`` (G,), each arm integrated out by importance sampling
    over its held draws: ``shared + rest + sum_i log mean_l exp(arms_i(g, b_li) - log q_i(b_li))``, the
    thresholds and ``rest`` those of the held modes at ``g``.  Smooth in ``g``, and ``jax.grad`` of it is
    its gradient.  -> (f (), every arm's log ratio at every draw (L, N))"""
    terms = dict(arm_sites=arm_sites, arm_factors=arm_factors)

    def at(blocks, thresholds=None):
        return arm_terms(model, unpack(guide, guide.join(blocks, group_values)), data, context, thresholds=thresholds,
                         **terms)

    at_modes = at(proposal.modes)
    arms = jax.lax.map(lambda blocks: at(blocks, at_modes.thresholds).arms, proposal.draws) - proposal.log_q  # (L, N)
    per_arm = jax.nn.logsumexp(arms, axis=0) - jnp.log(proposal.draws.shape[0])
    return at_modes.shared + at_modes.rest + jnp.sum(per_arm), arms


def held_weights(key, draws: Array, log_r: Array, proposal: HeldProposal, guide, params, model, data, context, *,
                 arm_sites: tuple, arm_factors: tuple) -> tuple[Array, Array]:
    """At group-level draws ``draws`` (S, G) of a proposal with log density ``log_r`` (S,): the log weights
    ``f(g_s) - log r(g_s)`` (S,) (`held_terms`) and, per draw, every arm's block chosen among its held
    draws in proportion to its ratio at ``g_s`` (Gumbel-max).  -> ((S,), blocks (S, N, d))"""
    keys = jax.random.split(key, draws.shape[0])
    arm_index = jnp.arange(proposal.draws.shape[1])

    def one(inputs):
        group_values, draw_key = inputs
        value, arms = held_terms(group_values, proposal, guide, params, model, data, context, arm_sites=arm_sites,
                                 arm_factors=arm_factors)
        noisy = jnp.where(jnp.isnan(arms), -jnp.inf, arms) + jax.random.gumbel(draw_key, arms.shape, arms.dtype)
        return value, proposal.draws[jnp.argmax(noisy, axis=0), arm_index]

    values, chosen = jax.lax.map(one, (draws, keys))
    return values - log_r, chosen
