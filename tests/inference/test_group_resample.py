"""VI's group-level correction (`bayes_rmab.inference.group_resample`), piece by piece.

References: (a) SciPy's multivariate t and normal densities; (b) exact Hessians and the exact mode and
covariance of a Gaussian; (c) the counts systematic resampling must give (floor or ceil of ``D w``);
(d) a hierarchical Gaussian whose group-level posterior is known in closed form, against which nested
importance resampling (a marginal estimated from a few draws per arm, common to every group draw, then
resampled) must give its mean and standard deviation; (e) `marginal_terms` against its sum written out
with `arm_terms` at every block draw.  Tolerances are stated at each check.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from bayes_rmab.inference._arviz import az
from bayes_rmab.inference.group_resample import (fd_hessian, laplace, resample, systematic_indices, t_draws,
                                                 t_log_density)


@pytest.mark.parametrize("dof", [5.0, np.inf])
def test_t_log_density_is_scipys(dof):
    rng = np.random.default_rng(0)
    loc = rng.normal(size=3)
    tril = np.tril(rng.normal(size=(3, 3)), -1) + np.diag(rng.uniform(0.5, 2, 3))
    x = rng.normal(size=(7, 3)) * 2
    got = np.asarray(t_log_density(jnp.asarray(x), jnp.asarray(loc), jnp.asarray(tril), dof))
    reference = (stats.multivariate_normal(loc, tril @ tril.T).logpdf(x) if np.isinf(dof)
                 else stats.multivariate_t(loc, tril @ tril.T, df=dof).logpdf(x))
    np.testing.assert_allclose(got, reference, rtol=1e-10)  # float64: only rounding


def test_t_draws_have_the_t_covariance():
    """40,000 draws of a t with 7 degrees of freedom: covariance 7/5 scale^2, each entry within 0.06
    (the sample covariance's standard error is about 0.015 here; the t's fourth moment is finite)."""
    tril = jnp.asarray([[1.0, 0.0], [0.5, 0.8]])
    draws = np.asarray(t_draws(jax.random.key(0), jnp.zeros(2), tril, 7.0, 40_000))
    np.testing.assert_allclose(np.cov(draws.T), 7 / 5 * np.asarray(tril @ tril.T), atol=0.06)


def test_fd_hessian_and_laplace_are_exact_on_known_functions():
    """f(x) = -x'Ax/2 + b'x + sum(sin x): Hessian -A - diag(sin x), by central differences with step
    1e-3 to within 1e-5 (the error is step^2/6 times the fourth derivative, here at most 1e-6/6).  On a
    Gaussian log density (no sine) the Laplace approximation is the Gaussian: mode to 1e-5, covariance
    to 1e-5 relative, from a start far off."""
    a = jnp.asarray([[2.0, 0.3, 0.0], [0.3, 1.0, -0.2], [0.0, -0.2, 0.5]])
    b = jnp.asarray([0.4, -1.0, 0.2])

    def f(x):
        return -0.5 * x @ a @ x + b @ x + jnp.sum(jnp.sin(x))

    x = jnp.asarray([0.3, -0.7, 1.1])
    got = fd_hessian(jax.grad(f), x, jnp.full(3, 1e-3))
    np.testing.assert_allclose(got, -a - jnp.diag(jnp.sin(x)), atol=1e-5)

    def gaussian(x):
        return -0.5 * x @ a @ x + b @ x

    mode, covariance, _ = laplace(gaussian, jnp.asarray([5.0, 5.0, -5.0]), jnp.full(3, 1e-2))
    np.testing.assert_allclose(mode, np.linalg.solve(a, b), atol=1e-5)
    np.testing.assert_allclose(covariance, np.linalg.inv(a), rtol=1e-5)


def test_laplace_floors_a_flat_direction():
    """A direction the density does not see gets standard deviation ``max_sd`` (variance 100), not an
    infinite or negative variance."""
    _, covariance, _ = laplace(lambda x: -0.5 * x[0] ** 2, jnp.zeros(2), jnp.full(2, 1e-2))
    np.testing.assert_allclose(np.diag(covariance), [1.0, 100.0], rtol=1e-6)


def test_laplace_takes_a_nonfinite_hessian_entry_from_the_fallback():
    """Steps of 0.1 to where the gradient is NaN (beyond |x_1| = 0.05): the Hessian's x_1 entries are
    taken from the fallback precision (4: variance 1/4), the others stay exact (variance 1), no NaN."""
    def f(x):
        return -0.5 * x[0] ** 2 - 3.0 * x[1] ** 2 + 0.0 * jnp.sqrt(0.05 - jnp.abs(x[1]))

    _, covariance, _ = laplace(f, jnp.asarray([0.5, 0.0]), jnp.full(2, 0.1), fallback=jnp.diag(jnp.asarray([1.0, 4.0])))
    np.testing.assert_allclose(np.diag(covariance), [1.0, 0.25], rtol=1e-6)


def test_systematic_resampling_counts_are_floor_or_ceil():
    rng = np.random.default_rng(1)
    for _ in range(20):
        weights = rng.dirichlet(np.full(30, 0.3))
        u = rng.random()
        counts = np.bincount(systematic_indices(u, weights, 200), minlength=30)
        assert counts.sum() == 200
        assert np.all(counts >= np.floor(200 * weights) - 1e-9) and np.all(counts <= np.ceil(200 * weights) + 1e-9)


def test_resample_gives_the_target_and_flags_a_hopeless_proposal():
    """Proposal N(0, 1.5^2), target N(0.5, 0.8^2), 20,000 draws resampled to 4,000: the target's mean
    within 0.05 and standard deviation within 0.05 (Monte Carlo error about 0.02), k below 0.5.  A
    proposal 10 times too narrow for a unit target (weights with an infinite variance): k above 0.7."""
    rng = np.random.default_rng(2)
    x = rng.normal(0, 1.5, 20_000)
    log_w = stats.norm(0.5, 0.8).logpdf(x) - stats.norm(0, 1.5).logpdf(x)
    index, k, ess = resample(0.3, log_w, 4000)
    assert abs(x[index].mean() - 0.5) < 0.05 and abs(x[index].std() - 0.8) < 0.05
    assert k < 0.5 and 2000 < ess < 20_000
    narrow = rng.normal(0, 0.1, 5000)
    _, k_bad, _ = resample(0.3, stats.norm(0, 1).logpdf(narrow) - stats.norm(0, 0.1).logpdf(narrow), 1000)
    assert k_bad > 0.7


def test_resample_treats_nonfinite_weights_as_zero():
    log_w = np.random.default_rng(5).normal(0, 0.1, 200)
    log_w[1::4], log_w[2::4] = -np.inf, np.nan
    index, k, _ = resample(0.5, log_w, 100)
    assert set(np.unique(index % 4)) <= {0, 3} and np.isfinite(k)
    assert resample(0.5, np.full(10, -np.inf), 5)[1] == np.inf


def test_nested_importance_resampling_recovers_a_closed_form_group_posterior():
    """g ~ N(0, 1), b_i | g ~ N(g, 1), y_i | b_i ~ N(b_i, 0.5^2), 30 arms: p(g | y) is Gaussian with
    precision 1 + 30 / 1.25 and mean (sum y / 1.25) / that.  Each arm's p(y_i | g) is estimated from
    L = 8 draws of b_i from a conditional near the exact one (exact: N((g + 4 y_i) / 5, 0.447^2); here
    its mean 0.1 off and its standard deviation 0.5), the same standard normals at every g; g from a t
    proposal twice as wide as the posterior.  The resampled g's mean within 0.15 posterior standard
    deviations and its standard deviation within 10% (Monte Carlo error about 2%).  The scheme's weak
    point, shown too: with a conditional that ignores y_i (N(g + 0.2, 0.9^2)) each arm's 8-draw
    estimate falls the further g is from y_i, and the resampled mean is off by more than one standard
    deviation (the correction is only as good as the guide's conditionals)."""
    rng = np.random.default_rng(3)
    n, sd_y = 30, 0.5
    b = rng.normal(0.7, 1.0, n)
    y = rng.normal(b, sd_y)
    precision = 1 + n / (1 + sd_y**2)
    mean, sd = (y.sum() / (1 + sd_y**2)) / precision, precision**-0.5
    eps = rng.standard_normal((8, n))
    draws = np.asarray(t_draws(jax.random.key(4), jnp.asarray([mean]), jnp.asarray([[2 * sd]]), 7.0, 20_000))[:, 0]
    log_r = np.asarray(t_log_density(jnp.asarray(draws[:, None]), jnp.asarray([mean]), jnp.asarray([[2 * sd]]), 7.0))
    g = draws[:, None, None]

    def resampled(centre, scale):  # the conditional N(centre, scale^2) (S, L, N)
        blocks = centre + scale * eps
        log_ratio = (stats.norm(g, 1).logpdf(blocks) + stats.norm(blocks, sd_y).logpdf(y)
                     - stats.norm(centre, scale).logpdf(blocks))
        log_marginal = stats.norm(0, 1).logpdf(draws) + np.sum(np.logaddexp.reduce(log_ratio, axis=1) - np.log(8), 1)
        index, k, _ = resample(0.7, log_marginal - log_r, 5000)
        return draws[index], k

    good, k = resampled((g + 4 * y) / 5 + 0.1, 0.5)
    assert abs(good.mean() - mean) < 0.15 * sd and abs(good.std() / sd - 1) < 0.1 and k < 0.7
    poor, _ = resampled(g + 0.2 + 0 * y, 0.9)
    assert abs(poor.mean() - mean) > sd


def test_marginal_terms_is_the_streamed_group_ratio_plus_the_guides_density():
    """`marginal_terms`' f(g) at 3 block draws equals `importance.group_log_weights_at` (the streamed
    group-level ratio, itself tested against the one-shot form and NumPyro's joint density) plus the
    guide's group-level log density, to 1e-9 relative; its per-arm ratios are `arm_terms`' at each block
    draw minus the block's density, written out."""
    from test_importance import coupled_guide_with_coupling, logged as make_logged, setup

    from bayes_rmab.inference.arm_terms import arm_terms
    from bayes_rmab.inference.group_resample import marginal_terms
    from bayes_rmab.inference.importance import conditional_blocks, group_log_weights_at, unpack

    spec, data, context = setup(make_logged.__wrapped__(), "hierarchical", "fixed", "bernoulli")
    sites = dict(arm_sites=spec.arm_sites(data), arm_factors=spec.arm_factors(data))
    guide, params = coupled_guide_with_coupling(spec, data, context)
    _, globals_ = guide.split(guide.get_posterior(params).sample(jax.random.key(1), (2,)))
    standard, _ = guide.split(jax.random.normal(jax.random.key(2), (3, guide.latent_dim)))
    f = jax.jit(lambda g: marginal_terms(g, standard, guide, params, spec.model, data, context, **sites))
    streamed = group_log_weights_at(globals_, standard, guide, params, spec.model, data, context, **sites)
    for s in range(2):
        value, arms = f(globals_[s])
        np.testing.assert_allclose(value, streamed[s] + guide.global_log_density(params, globals_[s]), rtol=1e-9)
        blocks, log_q = conditional_blocks(guide, params, globals_[s], standard)
        for l in range(3):
            terms = arm_terms(spec.model, unpack(guide, guide.join(blocks[l], globals_[s])), data, context, **sites)
            np.testing.assert_allclose(arms[l], terms.arms - log_q[l], rtol=1e-9)


@pytest.mark.slow  # about 30 s of compiling
def test_vi_with_the_correction_replaces_the_draws_and_keeps_both_checks():
    """fit(VI(guide="coupled", correction="importance")) on 12 arms: num_samples draws, the guide's
    group-level Pareto k in ``group_pareto_k``, the correction's in ``correction_pareto_k`` (both judged),
    and the correction's settings and effective sample size in the history's attributes."""
    import bayes_rmab as br
    from test_importance import logged as make_logged

    dataset = make_logged.__wrapped__()
    method = br.VI(num_steps=1000, guide="coupled", num_samples=50, correction="importance", correction_draws=100,
                   correction_blocks=2, correction_rounds=1, correction_refit_steps=20)
    result = br.fit(dataset, model="hierarchical", method=method, temperature=0.1, seed=0, progress_bar=False)
    history = result.idata.fit_history
    assert result.reward_draws().shape[0] == 50
    assert history.attrs["correction"] == "importance" and history.attrs["correction_draws"] == 100
    assert float(history["correction_pareto_k"]) == history.attrs["correction_pareto_k"]
    assert "group_pareto_k" in history and 0 < history.attrs["correction_ess"] <= 100


def test_the_correction_needs_an_arm_guide():
    import bayes_rmab as br

    with pytest.raises(ValueError, match="arm guide"):
        br.VI(guide="normal", correction="importance")
    with pytest.raises(ValueError, match="correction"):
        br.VI(correction="psis")


def test_a_failed_correction_is_a_problem():
    """``correction_pareto_k`` above 0.7 in the history is a ``vi_khat`` problem on that quantity; at or below, none."""
    import xarray as xr

    from bayes_rmab.inference.diagnose import diagnose

    def problems(k):
        history = xr.Dataset({"loss": ("epoch", np.linspace(10, 9, 200) ** 0 * 9.0), "correction_pareto_k": ((), k)})
        idata = az.InferenceData(fit_history=history)
        return [(p.code, p.quantity) for p in diagnose(idata, "vi")]

    assert problems(0.9) == [("vi_khat", "correction_pareto_k")]
    assert problems(0.5) == []


def test_cholesky_or_falls_back_only_when_the_factor_fails():
    from bayes_rmab.inference.group_resample import cholesky_or

    covariance = jnp.asarray([[2.0, 0.5], [0.5, 1.0]])
    np.testing.assert_allclose(cholesky_or(covariance, jnp.eye(2)) @ cholesky_or(covariance, jnp.eye(2)).T, covariance,
                               rtol=1e-5)  # the jitter: 1e-6 of the mean variance
    np.testing.assert_array_equal(cholesky_or(jnp.asarray([[1.0, 2.0], [2.0, 1.0]]), 3 * jnp.eye(2)), 3 * jnp.eye(2))
