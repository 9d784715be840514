"""Simulation-based calibration of the monotone model (`bayes_rmab.inference.calibration`), and its statistics.

The slow test is the calibration study itself; the fast ones check the machinery (simulation, the
compiled sampler, the statistics against SciPy) and run a 16-dataset study whose coverage must not
be absurd.  Error rates: every statistical assertion fails with probability < 1e-3 when the code is
right (exact two-sided binomial tests and a chi-square test at alpha = 1e-3, each on its own),
up to the Monte Carlo error of finite posterior draws.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy import stats

from bayes_rmab.inference import calibration
from bayes_rmab.inference._arviz import az
from bayes_rmab.inference.calibration import binomial_p_value, coverage_test, rank_uniformity_test, run_sbc, simulate_datasets
from bayes_rmab.core.likelihood import expert_data
from bayes_rmab.inference.modelling import ModelContext
from bayes_rmab.core.problem import RMAB
from bayes_rmab.core.simulate import random_transitions, rollout

ALPHA = 1e-3


# --- the statistics -----------------------------------------------------------------------------------


@pytest.mark.parametrize("successes, trials, probability", [(0, 20, 0.5), (7, 20, 0.5), (18, 20, 0.9),
                                                            (173, 200, 0.9), (97, 200, 0.5), (200, 200, 0.9),
                                                            (150, 200, 0.9)])
def test_binomial_p_value_matches_scipy(successes, trials, probability):
    want = stats.binomtest(successes, trials, probability).pvalue
    np.testing.assert_allclose(binomial_p_value(successes, trials, probability), want, rtol=1e-9, atol=1e-300)


def fake_result(ranks, n_rank_draws, covered90=None):
    """An SBCResult holding only what the tests below read; one parameter per dataset."""
    d = len(ranks)
    blank = np.zeros((d, 1, 1))
    covered90 = np.ones((d, 1, 1), bool) if covered90 is None else np.asarray(covered90).reshape(d, 1, 1)
    return calibration.SBCResult(
        true_increments=blank, posterior_mean=blank, posterior_sd=blank, covered50=blank.astype(bool),
        covered90=covered90, ranks=np.asarray(ranks).reshape(d, 1, 1), n_rank_draws=n_rank_draws,
        tested=np.zeros(d, int), coverage50=0.0, coverage90=float(covered90.mean()), rhat=blank,
        divergences=np.zeros(d, int), mean_accept_prob=0.0, mean_tree_size=0.0, pulls_per_step=0.0,
        contraction=0.0, wall_time=0.0, sampling_time=0.0, settings={},
    )


def test_rank_uniformity_test_matches_scipy_chisquare():
    rng = np.random.default_rng(0)
    ranks = rng.integers(0, 100, size=300)  # 100 possible ranks (n_rank_draws = 99)
    chi2, p_value = rank_uniformity_test(fake_result(ranks, 99), n_bins=10)
    want = stats.chisquare(np.bincount(ranks // 10, minlength=10))
    np.testing.assert_allclose([chi2, p_value], [want.statistic, want.pvalue], rtol=1e-8)
    _, p_degenerate = rank_uniformity_test(fake_result(np.zeros(300, int), 99))  # truth below every draw
    assert p_degenerate < 1e-10
    with pytest.raises(ValueError, match="equal bins"):
        rank_uniformity_test(fake_result(ranks, 99), n_bins=7)


def test_coverage_test_counts_the_tested_parameter():
    covered = np.r_[np.ones(170, bool), np.zeros(30, bool)]
    result = fake_result(np.zeros(200, int), 9, covered90=covered)
    count, trials, p_value = coverage_test(result)[0.9]
    assert (count, trials) == (170, 200)
    np.testing.assert_allclose(p_value, stats.binomtest(170, 200, 0.9).pvalue, rtol=1e-9)


def test_split_rhat_matches_arviz():
    draws = np.random.default_rng(1).normal(size=(3, 2, 100, 2, 1))
    draws[1, 1] += 3.0  # one dataset's second chain is off
    got = calibration._split_rhat(draws)
    for d in range(3):
        want = az.rhat(az.convert_to_dataset(draws[d]), method="split")["x"].values
        np.testing.assert_allclose(got[d], want, rtol=1e-10)
    assert got[1].max() > 1.2 and got[0].max() < 1.1


# --- simulation and the compiled sampler --------------------------------------------------------------


def test_simulate_datasets_follows_the_library_rollout():
    """Dataset d is exactly what `rollout` gives for its problem, prior draw and key: the same observation model."""
    key = jax.random.key(5)
    increments, data = simulate_datasets(key, 4, n_arms=3, n_trajectories=5, horizon=10, temperature=0.1)
    assert increments.shape == (4, 3, 1) and (increments >= 0).all()
    assert data.states.shape == data.actions.shape == (4, 5, 10, 3)
    assert data.tables.shape == (4, 3, 2, 2)
    again_increments, again = simulate_datasets(key, 4, n_arms=3, n_trajectories=5, horizon=10, temperature=0.1)
    np.testing.assert_array_equal(again_increments, increments)
    np.testing.assert_array_equal(again.actions, data.actions)
    # rebuild dataset 2 by hand, with the documented key structure
    _, problem_key, rollout_key = jax.random.split(key, 3)
    problem = RMAB(random_transitions(jax.random.split(problem_key, 4)[2], 3, 2), 1, 0.9)
    rewards = np.concatenate([np.zeros((3, 1)), increments[2]], axis=1)
    trajectories = rollout(jax.random.split(rollout_key, 4)[2], problem, rewards, n_trajectories=5, horizon=10,
                           temperature=0.1, sampling="bernoulli")
    np.testing.assert_array_equal(data.actions[2], trajectories.actions)
    np.testing.assert_array_equal(data.states[2], trajectories.states)
    np.testing.assert_allclose(data.tables[2], expert_data(problem, trajectories).tables)


def test_the_prior_is_the_model_prior():
    """z ~ N(0, 1) mapped by the model's own increments_from_normal: half-normal(scale) increments."""
    # the shapes of the test above, so that the rollout is compiled already
    increments, _ = simulate_datasets(jax.random.key(0), 60, n_arms=3, n_trajectories=5, horizon=10,
                                      temperature=0.1, context=ModelContext(temperature=0.1, reward_scale=0.5))
    assert stats.kstest(increments.ravel() / 0.5, stats.halfnorm.cdf).pvalue > ALPHA


@pytest.fixture(scope="module")
def small_study():
    """16 datasets in two batches of 8 (the second padded): the sampler must compile once."""
    compiled = []
    original = calibration._sampler

    def recording(*args, **kwargs):
        compiled.append(original(*args, **kwargs))
        return compiled[-1]

    calibration._sampler = recording
    try:
        result = run_sbc(jax.random.key(2024), 16, num_warmup=150, num_samples=150, batch_size=10)
    finally:
        calibration._sampler = original
    return result, compiled


def test_small_study_runs_and_compiles_once(small_study):
    result, compiled = small_study
    assert len(compiled) == 1 and compiled[0]._cache_size() == 1
    n_parameters = result.settings["n_arms"] * (result.settings["n_states"] - 1)
    assert result.true_increments.shape == result.ranks.shape == result.covered90.shape == (16, 3, 1)
    assert result.n_rank_draws == 2 * (150 // 3) - 1
    assert ((result.ranks >= 0) & (result.ranks <= result.n_rank_draws)).all()
    assert ((result.tested >= 0) & (result.tested < n_parameters)).all()
    assert np.isfinite(result.posterior_mean).all() and (result.posterior_sd > 0).all()
    assert (result.covered50 <= result.covered90).all()  # the 50% interval lies inside the 90% one
    assert 0.5 < result.mean_accept_prob <= 1
    assert "50% intervals cover" in str(result)


def test_small_study_data_are_informative_but_not_degenerate(small_study):
    """The posterior variance is a fraction of the prior's (about 25% at these settings), never ~0."""
    result, _ = small_study
    assert 0.3 < result.contraction < 0.95
    assert result.posterior_sd.min() > 0.01
    assert abs(result.pulls_per_step - 1) < 0.1  # Bernoulli experts pull K = 1 arm per step on average


def test_small_study_coverage_is_not_absurd(small_study):
    """Exact binomial tests at alpha = 1e-3 on 16 datasets: loose, but a broken sampler or likelihood fails."""
    result, _ = small_study
    for level, (covered, trials, p_value) in coverage_test(result).items():
        assert p_value > ALPHA, f"{covered}/{trials} datasets covered at nominal {level}"


@pytest.mark.slow
def test_sbc_coverage_matches_nominal():
    """Simulation-based calibration of the monotone model fitted with NUTS, 300 datasets.

    Run with::

        PYTHONPATH=. .venv/bin/python -m pytest tests/inference/test_calibration.py -m slow -s

    (about 4 minutes on 2 CPU cores; prints the study's summary).  Settings: N = 3 arms,
    M = 2, K = 1, J = 5 trajectories of H = 10 steps, discount 0.9, temperature 0.1, reward_scale 1,
    half-normal increments; 2 chains x (300 warmup + 300 draws) per dataset.

    Tests, on one parameter per dataset chosen before the data (so the D indicators are independent):
    exact two-sided binomial tests of the 50% and 90% central-interval coverage at alpha = 1e-3, and a
    chi-square test of rank uniformity at alpha = 1e-3; together they fail with probability < 3e-3
    when the code is right.
    """
    result = run_sbc(jax.random.key(20250101), 300, num_warmup=300, num_samples=300)
    print()
    print(result)
    for level, (covered, trials, p_value) in coverage_test(result).items():
        print(f"  coverage {level}: {covered}/{trials}, two-sided binomial p = {p_value:.3g}")
        assert p_value > ALPHA, f"{covered}/{trials} datasets covered at nominal {level}"
    chi2, p_value = rank_uniformity_test(result)
    assert p_value > ALPHA, f"ranks are not uniform: chi-square {chi2:.1f}, p = {p_value:.2g}"
    assert result.divergences.sum() < 0.01 * result.n_datasets * 600  # under 1% of the draws
    # split R-hat of 2 x 300 draws scatters by about 0.01 around 1: a few of the 900 pass 1.05 by chance
    assert np.mean(result.rhat > 1.05) < 0.05
