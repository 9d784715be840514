"""VI's nested Laplace correction (`bayes_rmab.inference.arm_laplace`), piece by piece.

References: (a) closed-form Hessians, modes, covariances and normalising constants of Gaussians; (b)
SciPy's multivariate t density; (c) each arm's marginal likelihood given the group level by
brute-force quadrature over its one-dimensional block (the hierarchical reward model with known
transitions: an arm's block is its ``z``), on a grid, with the integrand the model's own per-arm terms.
Tolerances are stated at each check.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from bayes_rmab.inference.arm_laplace import arm_laplace, arm_t_log_density, block_hessians, group_newton, nested_terms


def _quadratic(precisions, centres, extra=0.0):
    """A sum over arms of -(b - c)' P (b - c) / 2 + extra * sum(sin b): (N, d) -> (N,)."""

    def objective(blocks):
        centred = blocks - centres
        return -0.5 * jnp.einsum("ni,nij,nj->n", centred, precisions, centred) + extra * jnp.sum(jnp.sin(blocks), -1)

    return objective


def _precisions(rng, n, d):
    factors = rng.normal(size=(n, d, d))
    return jnp.asarray(factors @ np.swapaxes(factors, -1, -2) + d * np.eye(d))


def test_block_hessians_are_every_arms_own():
    """One central difference per coordinate, every arm at once, gives each arm's Hessian -P - diag(sin
    b): to 1e-6 with steps 1e-3 in float64 (the error is step^2 / 6 times a third derivative of at most 1)."""
    rng = np.random.default_rng(0)
    precisions, centres = _precisions(rng, 7, 3), jnp.asarray(rng.normal(size=(7, 3)))
    objective = _quadratic(precisions, centres, extra=1.0)
    blocks = jnp.asarray(rng.normal(size=(7, 3)))
    got = block_hessians(jax.grad(lambda b: jnp.sum(objective(b))), blocks, jnp.full((7, 3), 1e-3))
    want = -precisions - jax.vmap(jnp.diag)(jnp.sin(blocks))
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_arm_laplace_is_exact_on_gaussian_arms():
    """Per-arm Gaussians: from a start two standard deviations off, the modes to 1e-8, the scales'
    covariance to 1e-6 relative, and the Laplace evidence (exact for a Gaussian) to 1e-6 of
    ``d/2 log 2 pi - log det P / 2``.  Steps are scaled to at most 1 in every coordinate; they run to convergence."""
    rng = np.random.default_rng(1)
    precisions, centres = _precisions(rng, 5, 4), jnp.asarray(rng.normal(size=(5, 4)))
    objective = _quadratic(precisions, centres)
    start = centres + 2.0
    result = arm_laplace(objective, jax.grad(lambda b: jnp.sum(objective(b))), start, jnp.full((5, 4), 1e-2))
    np.testing.assert_allclose(result.modes, centres, atol=1e-8)
    covariance = result.scale_tril @ np.swapaxes(result.scale_tril, -1, -2)
    np.testing.assert_allclose(covariance, np.linalg.inv(precisions), rtol=1e-6)
    want = 0.5 * 4 * np.log(2 * np.pi) - 0.5 * np.linalg.slogdet(np.asarray(precisions))[1]
    np.testing.assert_allclose(result.log_evidence, want, rtol=1e-6)


@pytest.mark.slow  # 7 s at load average 7 on 2 cores, mostly compiling the damped Newton loop
def test_arm_laplace_converges_where_an_arms_terms_are_not_concave():
    """Rosenbrock arms ``-(1 - x)^2 - s_i (y - x^2)^2`` (s_i from 2 to 20, mode (1, 1)), from starts with
    x in [-2.5, -1], where each arm's Hessian has a positive eigenvalue.  The damped steps (absolute
    eigenvalues, scaled whole, backtracked) run every arm to its mode: to 1e-6 with a Newton decrement
    below 1e-14 (the analytic mode; the old 4 steps with each coordinate clipped to 1, or 60 of them,
    ended up to 4.3 away), every gradient norm at most 1e-6, and each arm's covariance within 1e-4
    relative of the inverse of the analytic negative Hessian at (1, 1), ``[[2 + 8 s, -4 s], [-4 s, 2 s]]``
    (central differences with step 1e-3 of an exact gradient; the error is of order 1e-6)."""
    rng = np.random.default_rng(0)
    scale = jnp.asarray(rng.uniform(2.0, 20.0, 6))

    def objective(blocks):
        return -(1 - blocks[:, 0]) ** 2 - scale * (blocks[:, 1] - blocks[:, 0] ** 2) ** 2

    start = jnp.asarray(np.c_[rng.uniform(-2.5, -1.0, 6), rng.uniform(-2.0, 3.0, 6)])
    result = arm_laplace(objective, jax.grad(lambda b: jnp.sum(objective(b))), start, jnp.full((6, 2), 1e-3),
                         tolerance=1e-14)
    np.testing.assert_allclose(result.modes, np.ones((6, 2)), atol=1e-6)
    assert np.all(np.asarray(result.gradient_norm) <= 1e-6), result.gradient_norm
    s = np.asarray(scale)[:, None, None]
    negative_hessian = np.concatenate([2 + 8 * s, -4 * s, -4 * s, 2 * s], axis=-1).reshape(6, 2, 2)
    covariance = result.scale_tril @ np.swapaxes(result.scale_tril, -1, -2)
    np.testing.assert_allclose(covariance, np.linalg.inv(negative_hessian), rtol=1e-4)


def test_arm_t_log_density_is_scipys():
    rng = np.random.default_rng(2)
    tril = jnp.asarray(np.tril(rng.normal(size=(3, 2, 2)), -1) + np.eye(2) * rng.uniform(0.5, 2, (3, 1, 2)))
    standard = jnp.asarray(rng.normal(size=(4, 3, 2)))
    mix = jnp.asarray(7.0 / rng.chisquare(7.0, (4, 3)))
    draws = np.sqrt(np.asarray(mix))[..., None] * np.einsum("nij,lnj->lni", tril, standard)  # around 0
    got = np.asarray(arm_t_log_density(standard, mix, tril, 7.0))
    for arm in range(3):
        covariance = np.asarray(tril[arm] @ tril[arm].T)
        want_t = stats.multivariate_t(np.zeros(2), covariance, df=7.0).logpdf(draws[:, arm])
        np.testing.assert_allclose(got[:, arm], want_t, rtol=1e-10)
    gaussian = np.asarray(arm_t_log_density(standard, jnp.ones((4, 3)), tril, np.inf))
    plain = np.einsum("nij,lnj->lni", tril, standard)
    for arm in range(3):
        want = stats.multivariate_normal(np.zeros(2), np.asarray(tril[arm] @ tril[arm].T)).logpdf(plain[:, arm])
        np.testing.assert_allclose(gaussian[:, arm], want, rtol=1e-10)


def test_group_newton_is_exact_on_a_gaussian():
    """On a Gaussian log density from a start 2 standard deviations off, 4 Newton steps (each capped at
    3 in the metric, so the first is whole) give the mode to 1e-6 and the covariance to 1e-5 relative."""
    a = jnp.asarray([[2.0, 0.3, 0.0], [0.3, 1.0, -0.2], [0.0, -0.2, 0.5]])
    b = jnp.asarray([0.4, -1.0, 0.2])
    mode, covariance, taken, negative = group_newton(lambda x: -0.5 * x @ a @ x + b @ x, jnp.linalg.solve(a, b) + 1.0,
                                                     jnp.full(3, 1e-2), fallback=jnp.eye(3))
    np.testing.assert_allclose(mode, np.linalg.solve(a, b), atol=1e-6)
    np.testing.assert_allclose(covariance, np.linalg.inv(a), rtol=1e-5)
    assert int(taken) >= 1 and int(negative) == 0


def test_group_newton_runs_to_the_mode_of_a_density_that_is_not_concave_at_the_start():
    """A 3-dimensional Rosenbrock density ``-(1 - x)^2 - 10 (y - x^2)^2 - (z - y)^2``, mode (1, 1, 1), from
    (-1.5, 2, 0), where its Hessian has a positive eigenvalue: 4 steps of at most 3 in the metric did not
    get there; run to a Newton decrement below 1e-10 the mode is within 1e-4 and the covariance within
    1e-3 relative of the inverse of the analytic negative Hessian at (1, 1, 1), none of its eigenvalues
    negative (steps 1e-3: central differences of an exact gradient, error of order 1e-6)."""

    def log_density(v):
        return -(1 - v[0]) ** 2 - 10.0 * (v[1] - v[0] ** 2) ** 2 - (v[2] - v[1]) ** 2

    mode, covariance, taken, negative = group_newton(log_density, jnp.asarray([-1.5, 2.0, 0.0]), jnp.full(3, 1e-3),
                                                     fallback=jnp.eye(3), tolerance=1e-10)
    precision = np.asarray([[2.0 + 80.0, -40.0, 0.0], [-40.0, 22.0, -2.0], [0.0, -2.0, 2.0]])
    np.testing.assert_allclose(mode, np.ones(3), atol=1e-4)
    np.testing.assert_allclose(covariance, np.linalg.inv(precision), rtol=1e-3)
    assert int(negative) == 0 and int(taken) > 4


def test_nested_terms_integrate_each_arm_as_quadrature_does():
    """Each arm's marginal likelihood given the group level, by the correction, against brute-force
    quadrature.  The hierarchical reward model with known transitions, exact-K decisions (12 arms, K =
    2): an arm's block is its one ``z``, its terms ``arms_i(g, z)`` (`arm_terms` at the thresholds the
    correction used).  Reference: the trapezoid rule over z in [-10, 10] on 8,001 points (the prior
    alone puts 1e-22 outside; the grid's error is far below 1e-6 for an integrand this smooth).  At a
    group value 1.5 guide standard deviations from a coupled guide's start, the importance estimate
    from 1,024 draws of each arm's Laplace t is within 5 of its own standard errors (about 0.005 here,
    by the delta method from the draws' weights) for every arm: it fails with probability below 1e-5 when
    the estimate is unbiased and near normal.  The Laplace evidence is within 0.1 (0.03 at most when
    written; this integrand is close to Gaussian in z)."""
    from test_importance import coupled_guide_with_coupling, logged as make_logged, setup

    from bayes_rmab.inference.arm_terms import arm_terms
    from bayes_rmab.inference.importance import unpack

    spec, data, context = setup(make_logged.__wrapped__(), "hierarchical", "fixed", "exact_k")
    sites = dict(arm_sites=spec.arm_sites(data), arm_factors=spec.arm_factors(data))
    guide, params = coupled_guide_with_coupling(spec, data, context)
    assert guide._block_size == 1
    globals_ = guide.split(guide._init_latent)[1]
    group_values = globals_ + 1.5 * 0.1 * jnp.asarray(np.random.default_rng(6).choice([-1.0, 1.0], globals_.shape))
    standard, _ = guide.split(jax.random.normal(jax.random.key(3), (1024, guide.latent_dim)))
    mix = 7.0 / (2.0 * jax.random.gamma(jax.random.key(4), 3.5, standard.shape[:-1]))
    value, arms, _, laplace = nested_terms(group_values, standard, mix, guide, params, spec.model, data, context,
                                           dof=7.0, **sites)
    estimate = np.asarray(jax.nn.logsumexp(arms, axis=0) - np.log(1024))
    grid = np.linspace(-10.0, 10.0, 8001)

    @jax.jit
    def terms_at(z):  # every arm's block at z at once: the arms are independent at fixed thresholds
        blocks = jnp.full((data.shape[-1], 1), z)
        return arm_terms(spec.model, unpack(guide, guide.join(blocks, group_values)), data, context,
                         thresholds=laplace.thresholds, **sites).arms

    integrand = np.stack([np.asarray(terms_at(z)) for z in grid])  # (grid, N)
    peak = integrand.max(axis=0)
    want = peak + np.log(np.trapezoid(np.exp(integrand - peak), grid, axis=0))
    assert np.all(np.isfinite(estimate)) and np.isfinite(value)
    weights = np.exp(np.asarray(arms) - np.asarray(arms).max(axis=0))
    standard_error = weights.std(axis=0) / weights.mean(axis=0) / np.sqrt(weights.shape[0])  # of log p-hat, delta method
    assert np.all(np.abs(estimate - want) <= 5 * standard_error), (estimate - want) / standard_error
    np.testing.assert_allclose(np.asarray(laplace.log_evidence), want, atol=0.1)


def test_held_terms_integrate_each_arm_away_from_where_the_proposals_were_fitted():
    """The held-proposal estimate (`held_terms`): every arm's Laplace t fitted at one group value, its
    draws held, the estimate taken at another (1.5 guide standard deviations away).  Same model and
    reference as above (trapezoid rule over z on 8,001 points, at the thresholds of the held modes at
    the new value): within 5 of its own standard errors for every arm (1,024 draws; fails with
    probability below 1e-5 when unbiased and near normal).  And ``jax.grad`` of ``f`` is the
    derivative of its value: along a random direction, within 2% of a central difference with step
    1e-3 (float64, the suite's; what ``nested_terms`` lacked on the programme study at N = 999: README)."""
    from test_importance import coupled_guide_with_coupling, logged as make_logged, setup

    from bayes_rmab.inference.arm_laplace import held_proposal, held_terms
    from bayes_rmab.inference.arm_terms import arm_terms
    from bayes_rmab.inference.importance import unpack

    spec, data, context = setup(make_logged.__wrapped__(), "hierarchical", "fixed", "exact_k")
    sites = dict(arm_sites=spec.arm_sites(data), arm_factors=spec.arm_factors(data))
    guide, params = coupled_guide_with_coupling(spec, data, context)
    globals_ = guide.split(guide._init_latent)[1]
    group_values = globals_ + 1.5 * 0.1 * jnp.asarray(np.random.default_rng(6).choice([-1.0, 1.0], globals_.shape))
    standard, _ = guide.split(jax.random.normal(jax.random.key(3), (1024, guide.latent_dim)))
    mix = 7.0 / (2.0 * jax.random.gamma(jax.random.key(4), 3.5, standard.shape[:-1]))
    proposal = held_proposal(globals_, standard, mix, guide, params, spec.model, data, context, dof=7.0, **sites)
    value, arms = held_terms(group_values, proposal, guide, params, spec.model, data, context, **sites)
    estimate = np.asarray(jax.nn.logsumexp(arms, axis=0) - np.log(1024))
    thresholds = arm_terms(spec.model, unpack(guide, guide.join(proposal.modes, group_values)), data, context,
                           **sites).thresholds
    grid = np.linspace(-10.0, 10.0, 8001)

    @jax.jit
    def terms_at(z):
        blocks = jnp.full((data.shape[-1], 1), z)
        return arm_terms(spec.model, unpack(guide, guide.join(blocks, group_values)), data, context,
                         thresholds=thresholds, **sites).arms

    integrand = np.stack([np.asarray(terms_at(z)) for z in grid])
    peak = integrand.max(axis=0)
    want = peak + np.log(np.trapezoid(np.exp(integrand - peak), grid, axis=0))
    assert np.all(np.isfinite(estimate)) and np.isfinite(value)
    weights = np.exp(np.asarray(arms) - np.asarray(arms).max(axis=0))
    standard_error = weights.std(axis=0) / weights.mean(axis=0) / np.sqrt(weights.shape[0])
    assert np.all(np.abs(estimate - want) <= 5 * standard_error), (estimate - want) / standard_error

    few = jax.tree_util.tree_map(lambda x: x[:8], proposal._replace(modes=proposal.modes[None]))._replace(modes=proposal.modes)
    f = jax.jit(lambda g: held_terms(g, few, guide, params, spec.model, data, context, **sites)[0])
    direction = jnp.asarray(np.random.default_rng(8).normal(size=globals_.shape))
    direction = direction / jnp.linalg.norm(direction)
    slope = float(jax.grad(f)(group_values) @ direction)
    central = (float(f(group_values + 1e-3 * direction)) - float(f(group_values - 1e-3 * direction))) / 2e-3
    np.testing.assert_allclose(slope, central, rtol=0.02)


def test_weighted_moments_are_the_targets():
    """Draws of N(0, 2^2 I) weighted towards N(m, C) (exact log ratios, 40,000 draws in 2 dimensions):
    the mean within 0.05 and the covariance within 0.1 of m and C + 0.1 * fallback (the ridge; Monte Carlo
    error about 0.02); no finite weight: the fallbacks themselves."""
    from bayes_rmab.inference.arm_laplace import weighted_moments

    rng = np.random.default_rng(7)
    m, c = np.array([0.5, -0.3]), np.array([[1.0, 0.3], [0.3, 0.5]])
    draws = rng.normal(0, 2.0, (40_000, 2))
    log_w = stats.multivariate_normal(m, c).logpdf(draws) - stats.multivariate_normal(np.zeros(2), 4 * np.eye(2)).logpdf(draws)
    loc, covariance = weighted_moments(jnp.asarray(draws), jnp.asarray(log_w), jnp.zeros(2), jnp.eye(2))
    np.testing.assert_allclose(loc, m, atol=0.05)
    np.testing.assert_allclose(covariance, c + 0.1 * np.eye(2), atol=0.1)
    loc, covariance = weighted_moments(jnp.asarray(draws), jnp.full(40_000, -jnp.inf), jnp.ones(2), 3 * jnp.eye(2))
    np.testing.assert_array_equal(loc, np.ones(2))
    np.testing.assert_array_equal(covariance, 3 * np.eye(2))


def _corrected_fit(correction, *, num_steps):
    """fit(VI(guide="coupled", correction=...)) of `test_importance`'s 12 logged arms, hierarchical model:
    50 draws, the correction's 100 draws of 4 blocks."""
    import bayes_rmab as br
    from test_importance import logged as make_logged

    method = br.VI(num_steps=num_steps, guide="coupled", num_samples=50, correction=correction, correction_draws=100,
                   correction_blocks=4)
    return br.fit(make_logged.__wrapped__(), model="hierarchical", method=method, temperature=0.1, seed=0,
                  progress_bar=False)


@pytest.mark.slow  # about 3 minutes of compiling
def test_vi_with_the_laplace_correction_replaces_the_draws_and_says_how_it_went():
    """fit(VI(guide="coupled", correction="laplace")) on 12 arms with hierarchical transitions: num_samples
    draws, the correction's Pareto k judged (``correction_pareto_k``, also in the attributes), its first
    (Laplace) round's k and effective sample size kept, and each arm's Laplace evidence within 1 nat of
    its importance estimate at the group mode (both estimate the same integral)."""
    result = _corrected_fit("laplace", num_steps=1000)
    history = result.idata.fit_history
    assert result.reward_draws().shape[0] == 50
    assert history.attrs["correction"] == "laplace" and history.attrs["correction_draws"] == 100
    assert float(history["correction_pareto_k"]) == history.attrs["correction_pareto_k"]
    assert 0 < history.attrs["correction_ess"] <= 100 and "laplace_proposal_pareto_k" in history.attrs
    assert history.attrs["arm_laplace_gap_max"] < 1.0


@pytest.mark.slow  # compiling the held correction's stages
def test_vi_with_the_held_correction_replaces_the_draws_and_says_how_it_went():
    """fit(VI(guide="coupled", correction="laplace_held")) on 12 arms with hierarchical transitions:
    num_samples draws, the correction's Pareto k in the history and the attributes, one mode shift per
    round, and an unknown correction refused by name."""
    import bayes_rmab as br
    from bayes_rmab.inference.vi import HELD_ROUNDS

    result = _corrected_fit("laplace_held", num_steps=500)
    history = result.idata.fit_history
    assert result.reward_draws().shape[0] == 50
    assert history.attrs["correction"] == "laplace_held" and history.attrs["held_rounds"] == HELD_ROUNDS
    assert float(history["correction_pareto_k"]) == history.attrs["correction_pareto_k"]
    assert 0 < history.attrs["correction_ess"] <= 100
    assert len(history.attrs["held_mode_shifts"].split(";")) == HELD_ROUNDS
    with pytest.raises(ValueError, match="laplace_held"):
        br.VI(guide="coupled", correction="laplace_nested")


@pytest.mark.slow  # 4 s at load average 7 on 2 cores, mostly compiling the Jacobi sweeps
def test_small_eigh_and_cholesky_are_numpys():
    """The arms' d x d eigendecompositions and Cholesky factors in XLA's own operations (no LAPACK call,
    whose batched eigensolver deadlocked on 2 cores: `arm_laplace`'s comment) against NumPy's, on 200
    random symmetric 5 x 5 matrices, a diagonal one and one with equal diagonal entries (a rotation by
    pi/4): eigenvalues to 1e-12, the reconstruction ``V diag(w) V'`` and ``V'V = I`` to 1e-12, the
    Cholesky factor of ``A A' + I`` to 1e-12 (float64; 8 Jacobi sweeps converge quadratically)."""
    from bayes_rmab.inference.arm_laplace import small_cholesky, symmetric_eigh

    rng = np.random.default_rng(7)
    a = rng.normal(size=(200, 5, 5))
    a = a + np.swapaxes(a, -1, -2)
    a[0] = np.diag([3.0, 1.0, 2.0, 0.5, -1.0])
    a[1] = np.eye(5) + 2.0 * (np.eye(5, k=1) + np.eye(5, k=-1))
    values, vectors = symmetric_eigh(jnp.asarray(a))
    np.testing.assert_allclose(np.sort(values, axis=-1), np.linalg.eigvalsh(a), atol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,nj,nkj->nik", vectors, values, vectors), a, atol=1e-12)
    np.testing.assert_allclose(np.swapaxes(vectors, -1, -2) @ vectors, np.broadcast_to(np.eye(5), a.shape), atol=1e-12)
    positive = a @ np.swapaxes(a, -1, -2) + np.eye(5)
    np.testing.assert_allclose(small_cholesky(jnp.asarray(positive)), np.linalg.cholesky(positive), atol=1e-12)
