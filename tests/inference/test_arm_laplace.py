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
    ``d/2 log 2 pi - log det P / 2``.  Steps are capped at 1 per coordinate, so 6 Newton steps."""
    rng = np.random.default_rng(1)
    precisions, centres = _precisions(rng, 5, 4), jnp.asarray(rng.normal(size=(5, 4)))
    objective = _quadratic(precisions, centres)
    start = centres + 2.0
    result = arm_laplace(objective, jax.grad(lambda b: jnp.sum(objective(b))), start, jnp.full((5, 4), 1e-2),
                         newton_steps=6)
    np.testing.assert_allclose(result.modes, centres, atol=1e-8)
    covariance = result.scale_tril @ np.swapaxes(result.scale_tril, -1, -2)
    np.testing.assert_allclose(covariance, np.linalg.inv(precisions), rtol=1e-6)
    want = 0.5 * 4 * np.log(2 * np.pi) - 0.5 * np.linalg.slogdet(np.asarray(precisions))[1]
    np.testing.assert_allclose(result.log_evidence, want, rtol=1e-6)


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
    mode, covariance, taken = group_newton(lambda x: -0.5 * x @ a @ x + b @ x, jnp.linalg.solve(a, b) + 1.0,
                                           jnp.full(3, 1e-2), fallback=jnp.eye(3))
    np.testing.assert_allclose(mode, np.linalg.solve(a, b), atol=1e-6)
    np.testing.assert_allclose(covariance, np.linalg.inv(a), rtol=1e-5)
    assert int(taken) >= 1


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


@pytest.mark.slow  # about 3 minutes of compiling
def test_vi_with_the_laplace_correction_replaces_the_draws_and_says_how_it_went():
    """fit(VI(guide="coupled", correction="laplace")) on 12 arms with hierarchical transitions: num_samples
    draws, the correction's Pareto k judged (``correction_pareto_k``, also in the attributes), its first
    (Laplace) round's k and effective sample size kept, and each arm's Laplace evidence within 1 nat of
    its importance estimate at the group mode (both estimate the same integral)."""
    import bayes_rmab as br
    from test_importance import logged as make_logged

    method = br.VI(num_steps=1000, guide="coupled", num_samples=50, correction="laplace", correction_draws=100,
                   correction_blocks=4)
    result = br.fit(make_logged.__wrapped__(), model="hierarchical", method=method, temperature=0.1, seed=0,
                    progress_bar=False)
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
    from test_importance import logged as make_logged

    from bayes_rmab.inference.vi import HELD_ROUNDS

    method = br.VI(num_steps=500, guide="coupled", num_samples=50, correction="laplace_held", correction_draws=100,
                   correction_blocks=4)
    result = br.fit(make_logged.__wrapped__(), model="hierarchical", method=method, temperature=0.1, seed=0,
                    progress_bar=False)
    history = result.idata.fit_history
    assert result.reward_draws().shape[0] == 50
    assert history.attrs["correction"] == "laplace_held" and history.attrs["held_rounds"] == HELD_ROUNDS
    assert float(history["correction_pareto_k"]) == history.attrs["correction_pareto_k"]
    assert 0 < history.attrs["correction_ess"] <= 100
    assert len(history.attrs["held_mode_shifts"].split(";")) == HELD_ROUNDS
    with pytest.raises(ValueError, match="laplace_held"):
        br.VI(guide="coupled", correction="laplace_nested")
