"""ME-IRL on the joint MDP (`bayes_rmab.baseline.maxent`).

Reference: `maxent_reference.py`, a brute force that builds every joint transition matrix
explicitly and runs soft value iteration and visitation by loops in float64.  Values, policies,
visitation frequencies, feature counts, gradients and objectives are compared at
``rtol = atol = 1e-12`` (both sides float64, only the order of summation differs; the observed
differences are below 2e-15).
"""

from __future__ import annotations

import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maxent_reference as reference
from bayes_rmab.baseline import maxent
from bayes_rmab.baseline.maxent import (
    MaxEntStatistics,
    empirical_statistics,
    expected_feature_counts,
    joint_actions,
    maxent_gradient,
    maxent_init,
    maxent_irl,
    maxent_step,
    soft_policy,
    soft_values,
    visitation_frequencies,
)
from bayes_rmab.inference.fitting import FitWarning
from bayes_rmab.core.problem import RMAB, Trajectories

TIGHT = dict(rtol=1e-12, atol=1e-12)


def random_case(seed, n_arms, n_states):
    rng = np.random.default_rng(seed)
    transitions = rng.dirichlet(np.ones(n_states), size=(n_arms, n_states, 2))
    rewards = rng.normal(size=(n_arms, n_states))
    start = rng.dirichlet(np.ones(n_states**n_arms))
    empirical_counts = rng.random((n_arms, n_states))
    return transitions, rewards, start, empirical_counts


CASES = [
    # (N, M, K, at_most, H, discount)
    (2, 2, 1, False, 10, 0.99),
    (3, 2, 1, False, 5, 0.9),
    (3, 2, 2, False, 4, 1.0),
    (3, 3, 2, False, 4, 0.8),
    (3, 2, 2, True, 4, 0.95),
    (2, 3, 1, True, 6, 1.0),
    (4, 2, 2, False, 3, 0.9),  # middle tree levels with two parts per block
]


@pytest.mark.parametrize("n_arms, n_states, budget, at_most, horizon, discount", CASES)
def test_matches_brute_force(n_arms, n_states, budget, at_most, horizon, discount):
    transitions, rewards, start, empirical_counts = random_case(n_arms * 10 + n_states, n_arms, n_states)
    want = reference.solve(transitions, rewards, budget, horizon, discount, start, empirical_counts, at_most)
    options = dict(budget=budget, horizon=horizon, discount=discount, at_most_budget=at_most)

    actions = joint_actions(n_arms, budget, at_most=at_most)
    assert sorted(map(tuple, actions)) == sorted(want["actions"])
    order = [want["actions"].index(tuple(a)) for a in actions]

    np.testing.assert_allclose(soft_values(rewards, transitions, **options), want["values"], **TIGHT)
    np.testing.assert_allclose(soft_policy(rewards, transitions, **options), want["policy"][:, :, order], **TIGHT)
    np.testing.assert_allclose(
        visitation_frequencies(rewards, transitions, start, **options), want["visitation"], **TIGHT
    )
    np.testing.assert_allclose(
        expected_feature_counts(rewards, transitions, start, **options), want["expected_counts"], **TIGHT
    )
    objective, gradient = maxent_gradient(rewards, transitions, MaxEntStatistics(start, empirical_counts), **options)
    np.testing.assert_allclose(gradient, want["gradient"], **TIGHT)
    np.testing.assert_allclose(objective, want["objective"], **TIGHT)


def test_recomputed_policies_match_stored_ones():
    """Under a tight memory limit the forward pass recomputes the per-step policies instead of
    keeping them; both paths must give the brute-force gradient."""
    n_arms, n_states, budget, horizon, discount = 3, 3, 2, 5, 0.9
    transitions, rewards, start, counts = random_case(31, n_arms, n_states)
    keep = maxent.memory_estimate_gb(n_arms, n_states, budget, horizon, store_policies=True)
    recompute = maxent.memory_estimate_gb(n_arms, n_states, budget, horizon, store_policies=False)
    assert recompute < keep
    want = reference.solve(transitions, rewards, budget, horizon, discount, start, counts)["gradient"]
    for limit, stored in ((None, True), ((keep + recompute) / 2, False)):
        assert maxent._plan(n_arms, n_states, budget, horizon, False, limit) is stored
        _, gradient = maxent_gradient(
            rewards, transitions, MaxEntStatistics(start, counts), budget=budget, horizon=horizon,
            discount=discount, max_memory_gb=limit,
        )
        np.testing.assert_allclose(gradient, want, **TIGHT)


def test_empirical_statistics_match_loops():
    rng = np.random.default_rng(3)
    states = rng.integers(0, 3, size=(7, 5, 3))
    trajectories = Trajectories(states, np.zeros_like(states), 3)
    got = empirical_statistics(trajectories, 3, discount=0.9)
    start, counts = reference.empirical(states, 3, 0.9)
    np.testing.assert_allclose(got.start_distribution, start, **TIGHT)
    np.testing.assert_allclose(got.feature_counts, counts, **TIGHT)
    np.testing.assert_allclose(got.feature_counts.sum(1), np.sum(0.9 ** np.arange(5)), **TIGHT)


def test_gradient_is_the_derivative_of_the_objective():
    """Envelope theorem: d/dtheta [theta . f_emp - E_{D0} V_0] = f_emp - f_exp.  Reverse mode through
    the soft value iteration computes the visitation frequencies a second, independent way."""
    transitions, rewards, start, empirical_counts = random_case(5, 3, 3)
    options = dict(budget=1, horizon=6, discount=0.95)
    # rows of real counts sum to sum_h gamma^h; then the gradient has no component along per-arm shifts
    empirical_counts *= np.sum(0.95 ** np.arange(6)) / empirical_counts.sum(1, keepdims=True)
    statistics = MaxEntStatistics(start, empirical_counts)
    autodiff = jax.grad(lambda r: maxent_gradient(r, transitions, statistics, **options)[0])(jnp.asarray(rewards))
    _, gradient = maxent_gradient(rewards, transitions, statistics, **options)
    np.testing.assert_allclose(autodiff, gradient, **TIGHT)
    np.testing.assert_allclose(np.sum(gradient, axis=1), 0.0, atol=1e-12)  # orthogonal to per-arm shifts


def test_gradient_vanishes_at_matched_counts_and_the_fit_recovers_them():
    """Feed the *exact* expected counts of theta* (brute force) as fractional empirical counts: the
    gradient is zero at theta*, and a fit from zero recovers theta*'s within-arm differences."""
    n_arms, n_states, budget, horizon, discount = 3, 2, 1, 6, 0.9
    transitions, _, start, _ = random_case(11, n_arms, n_states)
    truth = np.array([[0.0, 1.0], [0.0, -0.5], [0.0, 0.3]])
    counts = reference.solve(transitions, truth, budget, horizon, discount, start, np.zeros_like(truth))[
        "expected_counts"
    ]
    statistics = MaxEntStatistics(jnp.asarray(start), jnp.asarray(counts))
    options = dict(budget=budget, horizon=horizon, discount=discount)
    _, gradient = maxent_gradient(truth + 7.0, transitions, statistics, **options)
    np.testing.assert_allclose(gradient, 0.0, atol=1e-12)  # also checks the per-arm shift invariance

    problem = RMAB(transitions, budget, discount)
    trajectories = Trajectories(np.zeros((1, horizon, n_arms), int), np.zeros((1, horizon, n_arms), int), n_states)
    result = maxent_irl(problem, trajectories, statistics=statistics, n_steps=800, tolerance=1e-11)
    assert result.converged and result.problems == ()
    assert result.info.gradient_norm[-1] < 1e-9
    np.testing.assert_allclose(result.expected_counts, counts, atol=1e-9)
    np.testing.assert_allclose(np.diff(result.rewards, axis=1), np.diff(truth, axis=1), atol=1e-8)
    np.testing.assert_allclose(result.rewards.mean(1), 0.0, atol=1e-12)  # the unidentified mean stays at its start
    assert result.info.objective[-1] >= np.max(result.info.objective) - 1e-12  # concave: it ends at the top


def test_fit_moves_to_the_truth_on_data_from_the_model():
    """N=2, M=2, K=1, H=10: J=3000 trajectories sampled (by the reference) from the ME-IRL model's
    own soft policy.  Count matching solves f_exp(d) = f_emp, so by the delta method the within-arm
    differences d = theta[:, 1] - theta[:, 0] have covariance G^-1 V G^-T / J, with G = df_exp/dd
    and V the covariance of a trajectory's counts around their mean given its start state (the start
    distribution is the empirical one).  |z| < 4.5 for both arms fails with probability about 1.4e-5
    when the code is right (normal approximation); the seed is fixed, so the run is reproducible."""
    n_arms, n_states, budget, horizon, discount, n_trajectories = 2, 2, 1, 10, 0.99, 3000
    rng = np.random.default_rng(2024)
    transitions = rng.dirichlet(np.ones(n_states), size=(n_arms, n_states, 2))
    truth = np.array([[0.0, 1.0], [0.0, 0.5]])
    model = reference.solve(transitions, truth, budget, horizon, discount, np.full(4, 0.25), np.zeros((2, 2)))
    start_states = rng.integers(0, n_states, size=(n_trajectories, n_arms))
    states = reference.sample_states(transitions, model["policy"], model["actions"], start_states, rng)
    trajectories = Trajectories(states, np.zeros_like(states), n_states, budget)
    problem = RMAB(transitions, budget, discount)

    result = maxent_irl(problem, trajectories)
    assert result.converged  # counts matched to 1e-5 of a trajectory's discounted count: far below the s.e.
    fitted = np.asarray(result.rewards[:, 1] - result.rewards[:, 0])
    difference = truth[:, 1] - truth[:, 0]

    options = dict(budget=budget, horizon=horizon, discount=discount)
    statistics = empirical_statistics(trajectories, n_states, discount=discount)

    def counts_of(d, start):
        rewards = jnp.stack([jnp.zeros(2), d], axis=1)
        return expected_feature_counts(rewards, transitions, start, **options)[:, 1]

    jacobian = jax.jacfwd(counts_of)(jnp.asarray(difference), statistics.start_distribution)
    per_start = np.stack([counts_of(jnp.asarray(difference), jnp.eye(4)[k]) for k in range(4)])  # (4, N)
    weights = discount ** np.arange(horizon)
    own = np.einsum("h,jhn->jn", weights, states == 1)  # each trajectory's discounted count of state 1
    residuals = own - per_start[start_states @ np.array([2, 1])]
    inverse = np.linalg.inv(jacobian)
    covariance = inverse @ np.cov(residuals.T) @ inverse.T / n_trajectories
    standard_error = np.sqrt(np.diag(covariance))
    assert np.all(standard_error < 0.15), standard_error  # the check has power: errors << the truth
    z = (fitted - difference) / standard_error
    assert np.all(np.abs(z) < 4.5), (fitted, difference, standard_error)
    assert np.all(np.abs(fitted - difference) < np.abs(difference))  # closer than the zero start


def test_gradient_compiles_once_across_calls():
    transitions, rewards, start, counts = random_case(21, 2, 3)
    options = dict(budget=1, horizon=7, discount=0.9)
    before = maxent._TRACE_COUNT["gradient"]
    maxent_gradient(rewards, transitions, MaxEntStatistics(start, counts), **options)
    maxent_gradient(rewards + 1, transitions * 1.0, MaxEntStatistics(start[::-1], counts * 2), **options)
    state = maxent_init(rewards)
    for _ in range(3):
        state, info = maxent_step(state, transitions, MaxEntStatistics(start, counts), **options)
    maxent_gradient(rewards, transitions, MaxEntStatistics(start, counts), **{**options, "discount": 0.5})
    assert maxent._TRACE_COUNT["gradient"] - before == 1
    assert int(state.step) == 3 and np.isfinite(info.objective)


@pytest.mark.filterwarnings("ignore::bayes_rmab.inference.fitting.FitWarning")  # 20 steps do not converge
def test_fit_compiles_once_across_datasets():
    rng = np.random.default_rng(8)
    problem = RMAB(rng.dirichlet(np.ones(2), size=(2, 2, 2)), 1, 0.95)
    before = maxent._TRACE_COUNT["fit"]
    for learning_rate in (0.05, 0.1):
        states = rng.integers(0, 2, size=(9, 6, 2))
        maxent_irl(problem, Trajectories(states, np.zeros_like(states), 2, 1), n_steps=20, learning_rate=learning_rate)
    assert maxent._TRACE_COUNT["fit"] - before == 1


def test_memory_guard_refuses_large_problems_with_the_numbers():
    n_arms = 30
    problem = RMAB(np.full((n_arms, 2, 2, 2), 0.5), 6, 0.9)
    states = np.zeros((1, 3, n_arms), int)
    with pytest.raises(ValueError, match=r"N=30 arms.*needs about [0-9.e+]+ GB.*limit of [0-9.]+ GB.*this machine"):
        maxent_irl(problem, Trajectories(states, states, 2, 6))
    transitions, rewards, start, counts = random_case(1, 2, 2)
    with pytest.raises(ValueError, match=re.escape("(max_memory_gb)")):
        maxent_gradient(
            rewards, transitions, MaxEntStatistics(start, counts), budget=1, horizon=3, discount=0.9, max_memory_gb=1e-9
        )
    assert maxent.memory_estimate_gb(30, 2, 6, 3) > 1e3
    # the default estimate is that of the path the gradient takes under the same limit
    keep, recompute = (maxent.memory_estimate_gb(3, 3, 2, 5, store_policies=flag) for flag in (True, False))
    assert maxent.memory_estimate_gb(3, 3, 2, 5) == keep
    assert maxent.memory_estimate_gb(3, 3, 2, 5, max_memory_gb=(keep + recompute) / 2) == recompute


def test_one_step_horizon_and_bad_inputs():
    transitions, rewards, start, _ = random_case(4, 2, 2)
    counts = np.stack([start.reshape(2, 2).sum(1), start.reshape(2, 2).sum(0)])
    statistics = MaxEntStatistics(start, counts)
    _, gradient = maxent_gradient(rewards, transitions, statistics, budget=1, horizon=1, discount=0.9)
    np.testing.assert_allclose(gradient, 0.0, atol=1e-15)  # H = 1: the counts are the start marginals
    np.testing.assert_allclose(soft_policy(rewards, transitions, budget=1, horizon=1, discount=0.9), 0.5, **TIGHT)

    problem = RMAB(transitions, 1, 0.9)
    wrong_arms = np.zeros((2, 4, 3), int)
    with pytest.raises(ValueError, match="N=3 arms"):
        maxent_irl(problem, Trajectories(wrong_arms, wrong_arms, 2))
    states = np.zeros((2, 4, 2), int)
    with pytest.raises(ValueError, match="optimizer"):
        maxent_irl(problem, Trajectories(states, states, 2), optimizer="lbfgs")
    with pytest.raises(ValueError, match="discount"):
        maxent_irl(problem, Trajectories(states, states, 2), discount=1.5)


# --- convergence, and the L2 penalty where the maximum-likelihood reward does not exist ------------


def unmatchable_case():
    """N=2, M=2, K=1, H=6, J=2: arm 1 is in state 1 at every step, while every policy reaches its
    state 0 with positive probability (all transitions are positive): no finite reward matches that
    zero count, so the unpenalised optimum does not exist."""
    rng = np.random.default_rng(0)
    problem = RMAB(rng.dirichlet(np.ones(2), size=(2, 2, 2)), 1, 0.9)
    states = rng.integers(0, 2, size=(2, 6, 2))
    states[:, :, 1] = 1
    return problem, Trajectories(states, np.zeros_like(states), 2, 1)


def penalised_objective(problem, trajectories, rewards, l2):
    """The brute-force objective minus (l2 / 2) ||rewards centred per arm||^2 (shares no code with the library)."""
    start, counts = reference.empirical(np.asarray(trajectories.states), problem.n_states, problem.discount)
    objective = reference.solve(problem.transitions, rewards, problem.budget, trajectories.horizon,
                                problem.discount, start, counts)["objective"]
    centred = rewards - rewards.mean(axis=1, keepdims=True)
    return objective - 0.5 * l2 * np.sum(centred**2)


def test_fit_without_an_optimum_is_unconverged_and_says_why():
    problem, trajectories = unmatchable_case()
    with pytest.warns(FitWarning, match="does not exist") as caught:
        result = maxent_irl(problem, trajectories, n_steps=300)
    assert not result.converged and len(result.problems) == 1 and len(caught) == 1
    assert "arm 1 in state 0" in result.problems[0] and "l2" in result.problems[0]
    assert result.info.objective.shape == (300,)  # it ran every step
    longer = maxent_irl(problem, trajectories, n_steps=600, warn=False)
    assert not longer.converged and longer.problems  # warn=False keeps the problems
    span = lambda rewards: float(np.max(np.ptp(np.asarray(rewards), axis=1)))  # noqa: E731
    assert span(longer.rewards) > span(result.rewards) + 5.0  # more steps: the rewards keep growing


def test_fit_stopped_too_early_asks_for_more_steps():
    """A data set whose optimum exists (every state seen by every arm), given 3 steps."""
    rng = np.random.default_rng(8)
    problem = RMAB(rng.dirichlet(np.ones(2), size=(2, 2, 2)), 1, 0.95)
    states = np.array([[[0, 1], [1, 0], [1, 1], [0, 0]]] * 2)
    with pytest.warns(FitWarning, match="did not converge.*more steps"):
        result = maxent_irl(problem, Trajectories(states, np.zeros_like(states), 2, 1), n_steps=3)
    assert not result.converged


def test_l2_gives_an_optimum_where_the_penalised_gradient_vanishes():
    """On the unmatchable data the penalised objective has one maximiser: the fit converges there
    (and stays there with more steps), and central finite differences of the brute-force penalised
    objective vanish at it.  FD error at step 1e-5: about 1e-10 (third derivative x step^2) plus
    1e-11 (round-off / step); the library's own gradient there is below 2e-9 by the stopping rule."""
    problem, trajectories = unmatchable_case()
    l2 = 0.1
    options = dict(l2=l2, optimizer="gradient", learning_rate=0.5, tolerance=1e-10)
    result = maxent_irl(problem, trajectories, n_steps=2000, **options)
    assert result.converged and result.problems == ()
    assert result.info.objective.shape[0] < 2000  # it stopped at the rule
    rewards = np.asarray(result.rewards)
    gradient = np.zeros_like(rewards)
    step = 1e-5
    for index in np.ndindex(rewards.shape):
        bump = np.zeros_like(rewards)
        bump[index] = step
        gradient[index] = (penalised_objective(problem, trajectories, rewards + bump, l2)
                           - penalised_objective(problem, trajectories, rewards - bump, l2)) / (2 * step)
    np.testing.assert_allclose(gradient, 0.0, atol=1e-7)
    # the stationarity condition itself: f_emp - f_exp = l2 (theta - mean theta), with f_exp by brute force
    start, counts = reference.empirical(np.asarray(trajectories.states), 2, problem.discount)
    expected = reference.solve(problem.transitions, rewards, 1, 6, problem.discount, start, counts)["expected_counts"]
    np.testing.assert_allclose(counts - expected, l2 * (rewards - rewards.mean(1, keepdims=True)), atol=1e-8)
    again = maxent_irl(problem, trajectories, n_steps=4000, **{**options, "learning_rate": 0.3})
    np.testing.assert_allclose(again.rewards, rewards, atol=1e-8)  # the same point from another path


def test_l2_gradient_and_objective_match_finite_differences():
    transitions, rewards, start, counts = random_case(17, 3, 2)
    statistics = MaxEntStatistics(start, counts)
    options = dict(budget=1, horizon=5, discount=0.9, l2=0.3)

    def objective(r):
        return float(maxent_gradient(r, transitions, statistics, **options)[0])

    unpenalised, _ = maxent_gradient(rewards, transitions, statistics, **{**options, "l2": 0.0})
    centred = rewards - rewards.mean(1, keepdims=True)
    np.testing.assert_allclose(objective(rewards), float(unpenalised) - 0.15 * np.sum(centred**2), **TIGHT)
    _, gradient = maxent_gradient(rewards, transitions, statistics, **options)
    step = 1e-6
    numeric = np.zeros_like(rewards)
    for index in np.ndindex(rewards.shape):
        bump = np.zeros_like(rewards)
        bump[index] = step
        numeric[index] = (objective(rewards + bump) - objective(rewards - bump)) / (2 * step)
    np.testing.assert_allclose(gradient, numeric, atol=1e-8)


def test_unpenalised_fit_is_the_plain_optimiser_loop():
    """l2 = 0 and tolerance = 0: the same steps as before the stopping rule existed, checked against
    `maxent_step` called by hand (another compiled path), and l2 = 0 is the default."""
    rng = np.random.default_rng(5)
    problem = RMAB(rng.dirichlet(np.ones(3), size=(2, 3, 2)), 1, 0.9)
    states = rng.integers(0, 3, size=(4, 5, 2))
    trajectories = Trajectories(states, np.zeros_like(states), 3, 1)
    statistics = empirical_statistics(trajectories, 3, discount=0.9)
    n_steps = 25
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)  # 25 steps do not converge
        result = maxent_irl(problem, trajectories, n_steps=n_steps, tolerance=0.0)
        default = maxent_irl(problem, trajectories, n_steps=n_steps, tolerance=0.0, l2=0.0)
    state = maxent_init(np.zeros((2, 3)))
    objectives = []
    for _ in range(n_steps):
        state, info = maxent_step(state, problem.transitions, statistics, budget=1, horizon=5, discount=0.9)
        objectives.append(float(info.objective))
    np.testing.assert_allclose(result.rewards, state.rewards, **TIGHT)
    np.testing.assert_allclose(result.info.objective, objectives, **TIGHT)
    np.testing.assert_array_equal(result.rewards, default.rewards)
    assert result.info.objective.shape == (n_steps,)


def test_converged_fit_stops_early_at_the_rule():
    """The default rule: every centred gradient entry at most 1e-5 x sum_h gamma^h; then no problem."""
    n_arms, n_states, budget, horizon, discount = 3, 2, 1, 6, 0.9
    transitions, _, start, _ = random_case(11, n_arms, n_states)
    truth = np.array([[0.0, 1.0], [0.0, -0.5], [0.0, 0.3]])
    counts = reference.solve(transitions, truth, budget, horizon, discount, start, np.zeros_like(truth))[
        "expected_counts"
    ]
    problem = RMAB(transitions, budget, discount)
    trajectories = Trajectories(np.zeros((1, horizon, n_arms), int), np.zeros((1, horizon, n_arms), int), n_states)
    with warnings.catch_warnings():
        warnings.simplefilter("error", FitWarning)
        result = maxent_irl(problem, trajectories, statistics=MaxEntStatistics(start, counts), n_steps=800)
    assert result.converged and result.problems == ()
    steps = result.info.objective.shape[0]
    assert steps < 800 and np.isfinite(result.info.objective).all()
    threshold = 1e-5 * np.sum(discount ** np.arange(horizon))
    gap = np.asarray(counts - result.expected_counts)
    assert np.max(np.abs(gap - gap.mean(1, keepdims=True))) <= threshold
    # the info ends with the evaluation of the returned rewards, after steps - 1 updates; one update
    # fewer did not meet the rule (else the loop would have stopped there)
    earlier = maxent_irl(problem, trajectories, statistics=MaxEntStatistics(start, counts), n_steps=steps - 2,
                         warn=False)
    assert not earlier.converged


def test_bad_l2_and_tolerance_are_clear_errors():
    problem, trajectories = unmatchable_case()
    with pytest.raises(ValueError, match="l2 must be"):
        maxent_irl(problem, trajectories, l2=-1.0)
    with pytest.raises(ValueError, match="tolerance must be"):
        maxent_irl(problem, trajectories, tolerance=float("nan"))
