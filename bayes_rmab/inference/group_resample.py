"""Draws of an arm guide corrected at the group level: a Laplace proposal for the group-level values,
importance resampling against their marginal posterior, arm blocks resampled given them.

An arm guide ``q(g) prod_i q(b_i | g)`` (`bayes_rmab.inference.guides`) fitted by the ELBO gets its
group level ``q(g)`` too narrow and misplaced (`bayes_rmab.inference.arm_elbo` says why), and every
arm's interval follows it.  The arms are independent given ``g`` and the steps' thresholds, so the
group level's marginal posterior density is, up to a constant, estimated by integrating every arm out
by importance sampling over ``L`` draws of its block from the guide's conditional
(`bayes_rmab.inference.importance.group_log_weights_at`)::

    f(g) = log p(g) + mean_l rest(g, b_l) + sum_i log mean_l exp(arms_i(g, b_l) - log q(b_li | g))

With the block draws' standard normals ``eps_l`` held fixed (``b_li = loc_i(g) + L_i(g) eps_li``),
``f`` is a smooth function of ``g`` (few coordinates: groups x transition rows and the reward
hyper-parameters), so

1. `laplace`: its mode (BFGS from the guide's group mean) and the inverse of its negative Hessian
   (central differences of its gradient: the likelihood's custom VJPs have no forward mode) give a
   Gaussian ``r(g)``, widened into a multivariate t (`t_draws`), a proposal that does not depend on
   how squeezed ``q(g)`` was;
2. `proposal_terms`: at ``S`` draws ``g_s`` of ``r`` the weights ``f(g_s) - log r(g_s)``, and for each
   arm one of its ``L`` block draws chosen with probability proportional to its own ratio (Gumbel-max);
3. the group draws are resampled by their Pareto-smoothed weights (`resample`, ``arviz.psislw``),
   whose Pareto k says whether the correction itself can be trusted.

Steps 2-3 are nested importance sampling: the joint proposal ``r(g) prod_i prod_l q(b_il | g)`` with
weight ``prod_i mean_l w_il`` targets the posterior exactly as S grows, for any ``L``, had the ``eps``
been drawn afresh at each ``g_s``; held common (so that the weights vary with ``g`` as the marginal
does, not with the noise of each estimate) the target is the posterior with each arm's marginal
likelihood replaced by its ``L``-draw estimate at those ``eps``, whose error is small where the
conditionals fit (VI's per-arm check).  Cost: ``S L`` model evaluations and a few hundred gradients
of ``f`` (``L`` evaluations each), all O(N).

Where the conditionals do not fit, that error is the correction's limit, and its own Pareto k (of the
weights against ``f``) cannot see it: on the programme study (README, "And VI?") the guide's
conditionals, fitted where its squeezed ``q(g)`` lies, underestimate the arms' marginal likelihoods
at group values a few guide standard deviations out (estimates from 8 and 128 block draws 4 nats
apart at 2 standard deviations, 10 at 4, medians), so ``f`` is itself too narrow, less so with more
blocks; VI's check keeps judging the guide's group-level k beside the correction's.
`bayes_rmab.inference.arm_laplace` (``VI(correction="laplace")``) replaces those conditionals by each
arm's own Laplace approximation at every ``g``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from bayes_rmab.inference._arviz import az
from bayes_rmab.inference.arm_terms import arm_terms
from bayes_rmab.inference.importance import conditional_blocks, unpack

__all__ = ["marginal_terms", "laplace", "cholesky_or", "fd_hessian", "t_draws", "t_log_density", "proposal_terms", "resample",
           "resampled_latents", "systematic_indices", "refit_conditionals"]


def marginal_terms(group_values: Array, standard: Array, guide, params, model, data, context, *, arm_sites: tuple,
                   arm_factors: tuple) -> tuple[Array, Array]:
    """``f(g)`` (module docstring) at group-level values ``group_values`` (G,) with the blocks' standard
    normals ``standard`` (L, N, d), and every arm's log ratio at every block draw.  -> ((), (L, N))"""
    blocks, log_q = conditional_blocks(guide, params, group_values, standard)  # (L, N, d), (L, N)

    def one(inputs):
        block, block_log_q = inputs
        terms = arm_terms(model, unpack(guide, guide.join(block, group_values)), data, context, arm_sites=arm_sites,
                          arm_factors=arm_factors)
        return terms.arms - block_log_q, terms.shared, terms.rest

    arms, shared, rest = jax.lax.map(one, (blocks, log_q))
    per_arm = jax.nn.logsumexp(arms, axis=0) - jnp.log(standard.shape[0])  # (N,)
    # shared (log p(g) and its Jacobian) is the same at every block draw
    return shared[0] + jnp.mean(rest) + jnp.sum(per_arm), arms


def fd_hessian(gradient, x: Array, steps: Array) -> Array:
    """The Hessian of a function at ``x`` (G,) by central differences of its ``gradient``, coordinate j
    stepped by ``steps[j]``, symmetrised.  -> (G, G)"""
    eye = jnp.diag(steps)

    def column(step):
        return (gradient(x + step) - gradient(x - step)) / (2 * jnp.sum(step))

    hessian = jax.lax.map(column, eye)  # row j: d grad / d x_j
    return 0.5 * (hessian + hessian.T)


def laplace(log_density, start: Array, steps: Array, *, fallback: Array | None = None, max_iter: int = 100,
            max_sd: float = 10.0) -> tuple[Array, Array, Array]:
    """Mode and covariance of a Gaussian fitted to ``log_density`` ((G,) -> ()) at its mode.

    The mode by BFGS from ``start`` (G,) (``start`` itself if BFGS ends where the density is not
    finite); the covariance the inverse of the negative Hessian (`fd_hessian`, ``steps`` (G,)), its
    eigenvalues held at or above ``1 / max_sd**2`` (a flat or convex direction gets standard deviation
    ``max_sd``, the scale of a weak prior in the unconstrained space).  An entry of the Hessian that is
    not finite (a step reached group values where some arm is not indexable: a density of zero) is
    taken from ``fallback`` (G, G), a precision matrix, else zero.  -> (mode (G,), covariance (G, G),
    BFGS's iterations ())"""
    result = jax.scipy.optimize.minimize(lambda x: -log_density(x), start, method="BFGS",
                                         options=dict(maxiter=max_iter))
    ok = jnp.isfinite(result.fun) & jnp.all(jnp.isfinite(result.x))
    mode = jnp.where(ok, result.x, start)
    precision = -fd_hessian(jax.grad(log_density), mode, steps)
    precision = jnp.where(jnp.isfinite(precision), precision, 0.0 if fallback is None else fallback)
    values, vectors = jnp.linalg.eigh(precision)
    values = jnp.maximum(jnp.where(jnp.isfinite(values), values, 0.0), 1.0 / max_sd**2)
    covariance = (vectors / values) @ vectors.T
    return mode, 0.5 * (covariance + covariance.T), result.nit


def cholesky_or(covariance: Array, fallback: Array) -> Array:
    """The Cholesky factor of ``covariance`` (G, G) with a jitter of 1e-6 of its mean variance on the
    diagonal (a covariance rebuilt from eigenvalues 10^4 apart, in float32, is not always positive
    definite to the last bit: at N = 999 its factor came out NaN), else ``fallback`` (G, G)."""
    jitter = 1e-6 * jnp.mean(jnp.diag(covariance)) * jnp.eye(covariance.shape[0], dtype=covariance.dtype)
    tril = jnp.linalg.cholesky(covariance + jitter)
    return jnp.where(jnp.all(jnp.isfinite(tril)), tril, fallback)


def t_draws(key, loc: Array, scale_tril: Array, dof: float, num: int) -> Array:
    """``num`` draws of a multivariate t (``dof`` inf: a Gaussian).  loc: (G,), scale_tril: (G, G) -> (num, G)"""
    normal_key, chi_key = jax.random.split(key)
    z = jax.random.normal(normal_key, (num, loc.shape[0]), loc.dtype)
    if np.isinf(dof):
        return loc + z @ scale_tril.T
    mix = jnp.sqrt(dof / (2.0 * jax.random.gamma(chi_key, dof / 2.0, (num, 1), loc.dtype)))
    return loc + mix * (z @ scale_tril.T)


def t_log_density(x: Array, loc: Array, scale_tril: Array, dof: float) -> Array:
    """Log density of `t_draws`' distribution.  x: (..., G) -> (...)"""
    g = loc.shape[0]
    centred = (x - loc)[..., None]
    tril = jnp.broadcast_to(scale_tril, centred.shape[:-2] + scale_tril.shape)
    quad = jnp.sum(jax.scipy.linalg.solve_triangular(tril, centred, lower=True)[..., 0] ** 2, axis=-1)
    log_det = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(scale_tril))))
    if np.isinf(dof):
        return -0.5 * quad - log_det - 0.5 * g * jnp.log(2 * jnp.pi)
    return (jax.scipy.special.gammaln((dof + g) / 2) - jax.scipy.special.gammaln(dof / 2)
            - 0.5 * g * jnp.log(dof * jnp.pi) - log_det - 0.5 * (dof + g) * jnp.log1p(quad / dof))


def proposal_terms(key, draws: Array, log_r: Array, standard: Array, guide, params, model, data, context, *,
                   arm_sites: tuple, arm_factors: tuple) -> tuple[Array, Array]:
    """At group-level draws ``draws`` (S, G) of a proposal with log density ``log_r`` (S,): the log
    weights ``f(g_s) - log r(g_s)`` (S,) and, per draw and arm, the block draw chosen in proportion to
    the arm's ratio (Gumbel-max, one ``key`` split per draw).  -> ((S,), (S, N) int32)"""
    keys = jax.random.split(key, draws.shape[0])

    def one(inputs):
        group_values, draw_key = inputs
        value, arms = marginal_terms(group_values, standard, guide, params, model, data, context, arm_sites=arm_sites,
                                     arm_factors=arm_factors)
        noisy = jnp.where(jnp.isnan(arms), -jnp.inf, arms) + jax.random.gumbel(draw_key, arms.shape, arms.dtype)
        return value, jnp.argmax(noisy, axis=0).astype(jnp.int32)

    values, choices = jax.lax.map(one, (draws, keys))
    return values - log_r, choices


def systematic_indices(u: float, weights: np.ndarray, num: int) -> np.ndarray:
    """Systematic resampling: ``num`` indices into ``weights`` (S,) (non-negative, summing to 1), index s
    taken ``floor`` or ``ceil`` of ``num * weights[s]`` times; ``u`` in [0, 1) the one uniform."""
    cumulative = np.cumsum(weights)
    cumulative[-1] = 1.0
    return np.searchsorted(cumulative, (u + np.arange(num)) / num, side="right").astype(np.int64)


def resample(u: float, log_weights, num: int) -> tuple[np.ndarray, float, float]:
    """Pareto-smoothed importance resampling of ``num`` draws from log weights (S,).  A weight that is
    not finite (a proposal draw outside the posterior's support) is zero; all such: k = inf, the
    first draw repeated.  -> (indices (num,), Pareto k, effective sample size of the smoothed weights)"""
    log_weights = np.asarray(log_weights, dtype=np.float64)
    finite = np.isfinite(log_weights)
    if finite.sum() < 2:
        return np.zeros(num, np.int64), float("inf"), 0.0
    smoothed = np.full(log_weights.shape, -np.inf)
    smoothed[finite], k = az.psislw(log_weights[finite])
    weights = np.exp(smoothed - np.max(smoothed[finite]))
    weights /= weights.sum()
    return systematic_indices(u, weights, num), float(k), float(1.0 / np.sum(weights**2))


def resampled_latents(draws: Array, choices: Array, standard: Array, guide, params) -> Array:
    """The flat latent vectors of resampled group draws ``draws`` (D, G) with each arm's chosen block
    draw ``choices`` (D, N) from the standard normals ``standard`` (L, N, d).  -> (D, latent)"""
    arms = jnp.arange(standard.shape[1])

    def one(inputs):
        group_values, choice = inputs
        blocks, _ = conditional_blocks(guide, params, group_values, standard[choice, arms])  # (N, d)
        return guide.join(blocks, group_values)

    return jax.lax.map(one, (draws, choices))


_REFIT = ("block_loc", "block_loc_coupling", "block_scale_coupling")  # `AutoArmCoupledNormal`'s conditional


def refit_conditionals(key, guide, params, loc: Array, scale_tril: Array, dof: float, model, data, context, *,
                       num_steps: int, learning_rate: float, arm_sites: tuple, arm_factors: tuple) -> dict:
    """The coupled guide's conditionals ``q(b_i | g)`` refitted with the group level drawn from a fixed
    distribution (a t, `t_draws`, ``loc`` (G,), ``scale_tril`` (G, G)) instead of ``q(g)``.

    The ELBO fits the conditionals only where its own ``q(g)`` puts mass, which is too narrow, so at
    the group values the posterior reaches they extrapolate (linearly) and the arms' importance
    estimates of their marginal likelihoods fall there, narrowing ``f`` as the ELBO narrowed ``q(g)``.
    Here ``num_steps`` Adam steps maximise ``E_g E_q(b | g) [sum_i arms_i(g, b) + rest - log q(b | g)]``
    over the conditional's means, couplings and a per-coordinate log scale of each block: no term
    pulls on ``g``.  -> the guide's parameters with those replaced (site -> constrained value)."""
    import optax

    prefix = guide.prefix
    theta = {name: params[f"{prefix}_{name}"] for name in _REFIT}
    theta["log_scale"] = jnp.zeros(theta["block_loc"].shape, theta["block_loc"].dtype)
    tril = params[f"{prefix}_block_scale_tril"]

    def with_theta(theta):
        updated = {f"{prefix}_{name}": theta[name] for name in _REFIT}
        updated[f"{prefix}_block_scale_tril"] = jnp.exp(theta["log_scale"])[..., None] * tril
        return {**params, **updated}

    latent_dim = guide.latent_dim

    def loss(theta, step_key):
        group_key, block_key = jax.random.split(step_key)
        group_values = t_draws(group_key, loc, scale_tril, dof, 1)[0]
        standard, _ = guide.split(jax.random.normal(block_key, (latent_dim,)))  # (N, d)
        blocks, log_q = conditional_blocks(guide, with_theta(theta), group_values, standard)
        terms = arm_terms(model, unpack(guide, guide.join(blocks, group_values)), data, context, arm_sites=arm_sites,
                          arm_factors=arm_factors)
        return -(jnp.sum(terms.arms - log_q) + terms.rest)

    optimiser = optax.adam(learning_rate)

    def step(carry, step_key):
        theta, state = carry
        value, grads = jax.value_and_grad(loss)(theta, step_key)
        grads = jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grads)  # a draw off the support
        updates, state = optimiser.update(grads, state, theta)
        return (optax.apply_updates(theta, updates), state), value

    (theta, _), _ = jax.lax.scan(step, (theta, optimiser.init(theta)), jax.random.split(key, num_steps))
    return with_theta(theta)
