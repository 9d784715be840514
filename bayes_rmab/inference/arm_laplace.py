"""Each arm integrated out by its own Laplace approximation at the group-level values: VI's nested
Laplace correction (``VI(correction="laplace")``).

`bayes_rmab.inference.group_resample` estimates the group level's marginal posterior density

    f(g) = log p(g) + rest(g) + sum_i log p(y_i | g)

by importance sampling each arm's block from the guide's conditional ``q(b_i | g)``.  Those
conditionals were fitted where the guide's own (too narrow) group level lies, so a few guide standard
deviations out they miss each arm's conditional posterior, every ``p(y_i | g)`` comes out too low there,
and ``f`` is too narrow (README, "And VI?").  Here the proposal of each arm's block is fitted at ``g``
itself, as in INLA's nested Laplace approximations (Rue, Martino and Chopin 2009):

1. `arm_laplace`: from the guide's conditional mean at ``g``, damped Newton steps on each arm's own log
   joint terms ``arms_i(g, b_i)`` (`bayes_rmab.inference.arm_terms`) until every arm has converged,
   with the steps' soft top-k thresholds held at their value at the start (so that the arms are
   independent: one gradient of their sum is every arm's gradient); each arm's Hessian by central
   differences of that gradient, every arm's coordinate j stepped at once (d + d gradients for all N
   Hessians; the likelihood's custom VJPs have no forward mode), a Levenberg-Marquardt step on its
   eigenvalues' absolute values, scaled whole and backtracked (`arm_laplace`'s docstring);
2. `nested_terms`: each arm's ``log p(y_i | g)`` by importance sampling over ``L`` draws of a
   multivariate t (``dof``) at its mode with the inverse negative Hessian as its scale, the draws'
   standard normals and chi-square mixtures the same at every ``g`` (so ``f`` is smooth in ``g``),
   the arms' decisions at the thresholds of the modes, ``rest`` (the exact-K term) at the modes.

Given ``g`` the estimate of each ``p(y_i | g)`` is unbiased for any proposal, and the proposal is now
as good as a Gaussian (a t) fitted at ``g`` can be, wherever ``g`` lies.  The group level then goes as
in `group_resample`: its Laplace approximation (Newton on ``f``, `group_newton`; ``f``'s gradient with
the arms' proposals held fixed, the gradient of an importance estimate), a t proposal, Pareto-smoothed
importance resampling, and each arm's block resampled among its ``L`` draws in proportion to its own
ratio.  Cost per group value: per Newton step of the slowest arm (9 to 42 at N = 45 and 999 on the
programme study), 2 d + 2 gradients and 8 evaluations of the arms' terms (at fixed thresholds: no
exact-K normaliser, a thirtieth of a full model evaluation at N = 999), ``L`` more evaluations of
them and one full evaluation; O(N), vectorised over arms.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from bayes_rmab.inference.arm_terms import arm_terms
from bayes_rmab.inference.importance import conditional_blocks, unpack

__all__ = ["ArmLaplace", "block_hessians", "symmetric_eigh", "small_cholesky", "arm_laplace", "arm_t_log_density", "nested_terms", "nested_proposal_terms",
           "group_newton", "weighted_moments", "HeldProposal", "held_proposal", "held_terms", "held_weights", "ADAPT_ROUNDS", "NEWTON_STEPS", "NEWTON_TOLERANCE", "GROUP_NEWTON_STEPS", "GROUP_TOLERANCE", "MIN_PRECISION", "MAX_STEP", "DIFFERENCE_STEP"]

# Each arm's Newton steps from the guide's conditional mean run until its Newton decrement is below
# NEWTON_TOLERANCE (at most NEWTON_STEPS; each costs 2 d + 1 gradients of the arms' terms and 8 evaluations).
# 4 steps with each coordinate clipped to 1 left gradient norms up to 31.6 on programme dataset 2 (N = 999)
# and made f jump by +-20 nats between neighbouring group values (README, "Why its weights fail at N = 999").
NEWTON_STEPS = 60
NEWTON_TOLERANCE = 1e-6  # the Newton decrement g' P^-1 g (twice the predicted rise), nats
# an arm's block is in standard-normal units of its prior (z-scores): a precision below 0.1 (a standard
# deviation above 3 prior ones) is a direction the data flatten beyond the prior, not a real one
MIN_PRECISION = 0.1
MAX_STEP = 1.0  # a Newton step moves each coordinate at most one prior standard deviation
DIFFERENCE_STEP = 0.1  # central differences of the gradient, in the guide's conditional standard deviations
GROUP_NEWTON_STEPS = 40  # at most, the group level's Newton steps, each 2 G + 1 gradients of f
GROUP_TOLERANCE = 1e-2  # the group level's Newton decrement at which it stops, nats
GROUP_MAX_STEP = 3.0  # the first trust radius of a group-level step, in its own Hessian's metric
# After the Laplace proposal's draws, this many rounds of a t refitted to the weighted draws (adaptive
# importance sampling).  None: on the programme study (N = 45, datasets 0-9, 1,000 x 8) the Laplace
# proposal alone left 5 to 20 effective draws of 1,000 on 6 datasets, and 2 rounds refitted to those few
# draws covered less (0.58 of the arms against 0.78; README, "And VI?")
ADAPT_ROUNDS = 0


# Every arm's d x d eigendecomposition and Cholesky factor are computed here with XLA's own operations
# rather than LAPACK's batched kernels.  jaxlib's batched symmetric eigensolver (``syevd``) splits a
# batch of 999 matrices over the intra-op thread pool and waits for its pieces (``ParallelBatchMap``);
# inside the correction's loops two of them ran at once on a 2-core machine, each on one of the pool's
# two threads, each waiting for pieces no free thread could run: the compiled function hung for good,
# every thread in a futex wait (programme dataset 0, N = 999; a backtrace by gdb: both "tf_XLAEigen"
# threads in ``lapack_ssyevd_ffi`` -> ``ParallelBatchMap`` -> ``BlockingCounter::Wait``).
JACOBI_SWEEPS = 8  # cyclic Jacobi sweeps: quadratic convergence, far below float64 rounding for d <= 8


def symmetric_eigh(matrices: Array, sweeps: int = JACOBI_SWEEPS) -> tuple[Array, Array]:
    """Eigenvalues (..., d) (unsorted) and eigenvectors (..., d, d) (columns) of symmetric matrices
    (..., d, d), by cyclic Jacobi rotations in XLA's own operations (no LAPACK call: comment above)."""
    d = matrices.shape[-1]
    if d == 1:
        return matrices[..., 0], jnp.ones_like(matrices)
    pairs = np.array([(p, q) for p in range(d) for q in range(p + 1, d)])
    eye = jnp.eye(d, dtype=matrices.dtype)

    def rotate(k, carry):
        a, v = carry
        p, q = jnp.asarray(pairs[:, 0])[k % len(pairs)], jnp.asarray(pairs[:, 1])[k % len(pairs)]
        app, aqq, apq = a[..., p, p], a[..., q, q], a[..., p, q]
        small = jnp.abs(apq) <= 1e-30
        theta = (aqq - app) / (2.0 * jnp.where(small, 1.0, apq))
        t = jnp.where(small, 0.0, jnp.sign(theta) / (jnp.abs(theta) + jnp.sqrt(theta**2 + 1.0)))
        t = jnp.where(small | (theta != 0), t, 1.0)  # theta 0: a rotation by pi/4
        c = 1.0 / jnp.sqrt(t**2 + 1.0)
        sn = t * c
        ep, eq = eye[p], eye[q]  # (d,)
        rotation = (eye + (c[..., None, None] - 1.0) * (ep[:, None] * ep + eq[:, None] * eq)
                    + sn[..., None, None] * (ep[:, None] * eq - eq[:, None] * ep))
        a = jnp.swapaxes(rotation, -1, -2) @ a @ rotation
        return 0.5 * (a + jnp.swapaxes(a, -1, -2)), v @ rotation

    a, v = jax.lax.fori_loop(0, sweeps * len(pairs), rotate,
                             (0.5 * (matrices + jnp.swapaxes(matrices, -1, -2)), jnp.broadcast_to(eye, matrices.shape)))
    return jnp.diagonal(a, axis1=-2, axis2=-1), v


def small_cholesky(matrices: Array) -> Array:
    """Lower Cholesky factors (..., d, d) of positive definite matrices (..., d, d), column by column in
    XLA's own operations (no LAPACK call: comment above)."""
    d = matrices.shape[-1]
    factor = jnp.zeros_like(matrices)
    for j in range(d):
        diagonal = jnp.sqrt(jnp.maximum(matrices[..., j, j] - jnp.sum(factor[..., j, :j] ** 2, axis=-1), 1e-30))
        factor = factor.at[..., j, j].set(diagonal)
        if j + 1 < d:
            below = (matrices[..., j + 1:, j] - jnp.einsum("...ik,...k->...i", factor[..., j + 1:, :j],
                                                             factor[..., j, :j])) / diagonal[..., None]
            factor = factor.at[..., j + 1:, j].set(below)
    return factor


class ArmLaplace(NamedTuple):
    """Every arm's Laplace approximation at one group value."""

    modes: Array  # (N, d) each arm's block after the Newton steps
    scale_tril: Array  # (N, d, d) Cholesky factor of the inverse of the negative Hessian there
    log_evidence: Array  # (N,) the Laplace approximation of log p(y_i | g), at the thresholds below
    values: Array  # (N,) the arms' terms at the modes
    thresholds: Array  # (J, H) the thresholds the Newton steps held
    gradient_norm: Array  # (N,) each arm's gradient norm at its mode (0 at a converged one)
    iterations: Array  # () the Newton steps the slowest arm took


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
    values, vectors = symmetric_eigh(negative)
    return jnp.maximum(jnp.where(jnp.isfinite(values), values, 1.0), min_precision), vectors


def arm_laplace(objective, gradient, start: Array, steps: Array, *, newton_steps: int = NEWTON_STEPS,
                min_precision: float = MIN_PRECISION, max_step: float = MAX_STEP,
                tolerance: float = NEWTON_TOLERANCE) -> ArmLaplace:
    """Every arm's Laplace approximation: damped Newton steps on ``objective`` ((N, d) -> (N,), one term
    per arm, each depending on its own block only) from ``start`` (N, d) until every arm has converged
    (at most ``newton_steps``), Hessians by `block_hessians` with ``steps`` (N, d).

    Each arm's step is a Levenberg-Marquardt one in its Hessian's eigenbasis: precision
    ``max(|lambda|, min_precision) + mu`` along each eigenvector (the absolute value: uphill also where
    the arm's terms are not concave), scaled whole (not coordinate by coordinate, which turns it) to at
    most ``max_step`` in every coordinate, then backtracked (1, 1/2, ..., 1/128 of it) to the longest
    that raises the arm's term by at least 1e-4 of its predicted rise (Armijo).  A step taken divides
    the arm's damping ``mu`` by 3; none taken multiplies it by 4 (from 1).  An arm has converged when
    its Newton decrement ``g' P^-1 g`` (the predicted rise, doubled) is below ``tolerance`` or its damping
    passes 1e3 (no uphill step left at its precision; `gradient_norm` then says how far it stopped).
    ``thresholds`` of the result is left empty (the caller's).  -> `ArmLaplace`"""

    def finite_gradient(blocks):
        value = gradient(blocks)
        return jnp.where(jnp.isfinite(value), value, 0.0)

    def finite(value):
        return jnp.where(jnp.isfinite(value), value, -jnp.inf)

    fractions = 0.5 ** jnp.arange(8.0, dtype=start.dtype)

    def decrement(values, vectors, slope):
        return jnp.einsum("nj,nj->n", jnp.einsum("nij,ni->nj", vectors, slope) ** 2, 1.0 / values)

    def newton(carry):
        blocks, value, damping, done, count = carry
        slope = finite_gradient(blocks)
        negative = -block_hessians(finite_gradient, blocks, steps)
        negative = jnp.where(jnp.isfinite(negative), negative, jnp.eye(blocks.shape[-1], dtype=blocks.dtype))
        eigenvalues, vectors = symmetric_eigh(negative)
        eigenvalues = jnp.maximum(jnp.abs(jnp.where(jnp.isfinite(eigenvalues), eigenvalues, 1.0)), min_precision)
        converged = decrement(eigenvalues, vectors, slope) < tolerance
        damped = eigenvalues + damping[:, None]
        direction = jnp.einsum("nij,nj,nkj,nk->ni", vectors, 1.0 / damped, vectors, slope)
        direction = direction * jnp.minimum(1.0, max_step / jnp.maximum(jnp.max(jnp.abs(direction), axis=-1,
                                                                                  keepdims=True), 1e-30))
        rise = jnp.sum(slope * direction, axis=-1)  # the step's predicted first-order rise, >= 0
        tries = jax.lax.map(lambda t: finite(objective(blocks + t * direction)), fractions)  # (F, N)
        enough = tries >= value + 1e-4 * fractions[:, None] * rise
        enough = enough & (tries > value)
        first = jnp.argmax(enough, axis=0)  # the longest that rises enough
        taken = jnp.any(enough, axis=0) & ~done & ~converged
        fraction = jnp.where(taken, fractions[first], 0.0)
        blocks = blocks + fraction[:, None] * direction
        value = jnp.where(taken, jnp.take_along_axis(tries, first[None], axis=0)[0], value)
        damping = jnp.where(taken, damping / 3.0, jnp.where(done | converged, damping, jnp.maximum(4.0 * damping, 1.0)))
        done = done | converged | (damping > 1e3)
        return blocks, value, damping, done, count + 1

    def going(carry):
        return (carry[4] < newton_steps) & ~jnp.all(carry[3])

    n = start.shape[0]
    start_value = finite(objective(start))
    modes, values, _, _, count = jax.lax.while_loop(
        going, newton, (start, start_value, jnp.zeros(n, start.dtype), jnp.zeros(n, bool), jnp.zeros((), jnp.int32)))
    precision_values, vectors = _precision(block_hessians(finite_gradient, modes, steps), min_precision)
    covariance = jnp.einsum("nij,nj,nkj->nik", vectors, 1.0 / precision_values, vectors)
    d = start.shape[-1]
    scale_tril = small_cholesky(0.5 * (covariance + jnp.swapaxes(covariance, -1, -2)) + 1e-9 * jnp.eye(d, dtype=start.dtype))
    log_evidence = values + 0.5 * d * jnp.log(2 * jnp.pi) - 0.5 * jnp.sum(jnp.log(precision_values), axis=-1)
    gradient_norm = jnp.sqrt(jnp.sum(finite_gradient(modes) ** 2, axis=-1))
    return ArmLaplace(modes, scale_tril, log_evidence, values, jnp.zeros((0, 0), start.dtype), gradient_norm, count)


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
                 max_sd: float = 10.0, tolerance: float = GROUP_TOLERANCE) -> tuple[Array, Array, Array, Array]:
    """Mode and covariance of a Gaussian fitted to ``log_density`` ((G,) -> ()) by Newton steps from
    ``start`` (G,) until its Newton decrement is below ``tolerance`` (at most ``newton_steps``), each
    Hessian by central differences of ``jax.grad(log_density)`` (`group_resample.fd_hessian`, ``steps``
    (G,)), entries that are not finite taken from ``fallback`` (G, G), a precision matrix.  A step uses
    the precision's eigenvalues' absolute values floored at ``1 / max_sd**2`` (uphill where the density
    is not concave), is at most a trust radius long in that metric (from `GROUP_MAX_STEP`, doubled after
    a whole step that reached it, quartered after a failed one), and is taken whole, halved or
    quartered, whichever gives the highest density, if higher.  The covariance is the inverse of the
    precision at the mode with its eigenvalues floored at ``1 / max_sd**2``.

    Not BFGS (`group_resample.laplace`): Newton needs the gradient only to point uphill, and its steps
    are judged by the value.  -> (mode (G,), covariance (G, G), steps taken (), the precision's
    eigenvalues at the mode that are not positive ())"""
    from bayes_rmab.inference.group_resample import fd_hessian

    gradient = jax.grad(log_density)
    floor = 1.0 / max_sd**2

    def precision_at(x):
        precision = -fd_hessian(gradient, x, steps)
        precision = jnp.where(jnp.isfinite(precision), precision, fallback)
        values, vectors = jnp.linalg.eigh(0.5 * (precision + precision.T))
        return jnp.where(jnp.isfinite(values), values, floor), vectors

    def finite(value):
        return jnp.where(jnp.isfinite(value), value, -jnp.inf)

    fractions = jnp.asarray([1.0, 0.5, 0.25], start.dtype)

    def newton(carry):
        x, value, radius, taken, count, _ = carry
        values, vectors = precision_at(x)
        values = jnp.maximum(jnp.abs(values), floor)
        slope = gradient(x)
        slope = jnp.where(jnp.isfinite(slope), slope, 0.0)
        step = vectors @ ((vectors.T @ slope) / values)
        length = jnp.sqrt(jnp.sum(values * (vectors.T @ step) ** 2))  # sqrt of the Newton decrement
        converged = length**2 < tolerance
        capped = length > radius
        step = step * jnp.minimum(1.0, radius / jnp.maximum(length, 1e-30))
        tries = jax.lax.map(lambda t: finite(log_density(x + t * step)), fractions)  # one copy of f to compile
        best = jnp.argmax(tries)
        better = (tries[best] > value) & ~converged
        x = jnp.where(better, x + fractions[best] * step, x)
        radius = jnp.where(better, jnp.where((best == 0) & capped, 2.0 * radius, radius),
                           jnp.where(converged, radius, radius / 4.0))
        stop = converged | (radius < 1e-3)
        return (x, jnp.where(better, tries[best], value), radius, taken + better.astype(jnp.int32), count + 1, stop)

    def going(carry):
        return (carry[4] < newton_steps) & ~carry[5]

    zero = jnp.zeros((), jnp.int32)
    mode, _, _, taken, _, _ = jax.lax.while_loop(
        going, newton, (start, finite(log_density(start)), jnp.asarray(GROUP_MAX_STEP, start.dtype), zero, zero,
                        jnp.zeros((), bool)))
    values, vectors = precision_at(mode)
    covariance = (vectors / jnp.maximum(values, floor)) @ vectors.T
    return mode, 0.5 * (covariance + covariance.T), taken, jnp.sum(values <= 0)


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
