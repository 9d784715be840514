"""Metrics against independent references: NumPy loops, hand-made cases, exact joint-chain values.

The Monte Carlo checks use fixed keys, so they are deterministic; their tolerances are sized by the
reported standard error (4 SE: each check fails with probability about 6e-5 when the code is right,
under the normal approximation, so the seven such closeness checks below fail together with
probability < 5e-4).
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_rmab.core import metrics
from bayes_rmab.core.metrics import (
    all_joint_states,
    inverted_fraction,
    normalised_value,
    policy_value,
    reward_difference_error,
    soft_k_l2,
    soft_k_l2_from_probabilities,
    soft_pull_probabilities,
)
from bayes_rmab.core.problem import Trajectories
from bayes_rmab.core.simulate import random_rewards, random_rmab

from reference import brute_force_whittle

DISCOUNT = 0.9
TEMPERATURE = 0.05


# --------------------------------------------------------------------------------------------------
# soft-k L2


def numpy_soft_topk(scores: np.ndarray, k: int, temperature: float) -> np.ndarray:
    """Soft top-k of one row by plain bisection on the threshold: sum_i sigmoid((x_i - lam) / t) = k.

    The sum is decreasing in ``lam``, the bracket [min - 50 t, max + 50 t] contains the root, and 200
    halvings leave it narrower than round-off.
    """
    low, high = scores.min() - 50 * temperature, scores.max() + 50 * temperature
    for _ in range(200):
        middle = 0.5 * (low + high)
        if np.sum(1 / (1 + np.exp(-(scores - middle) / temperature))) > k:
            low = middle
        else:
            high = middle
    return 1 / (1 + np.exp(-(scores - 0.5 * (low + high)) / temperature))


def brute_force_soft_k_l2(true_indices, learned_indices, states, budget, temperature):
    """Mean over the given joint states of the L2 distance between the two soft policies, one state at a time."""
    distances = []
    for joint in np.asarray(states).reshape(-1, true_indices.shape[0]):
        p_true = numpy_soft_topk(np.array([true_indices[i, s] for i, s in enumerate(joint)]), budget, temperature)
        p_learned = numpy_soft_topk(np.array([learned_indices[i, s] for i, s in enumerate(joint)]), budget, temperature)
        distances.append(math.sqrt(sum((a - b) ** 2 for a, b in zip(p_true, p_learned))))
    return sum(distances) / len(distances)


@pytest.fixture(scope="module")
def small():
    """4 arms, 3 states, K = 2, and some joint states (J, H, N) = (2, 3, 4).

    Both reward tables are indexable (`soft_k_l2` raises otherwise).
    """
    problem = random_rmab(jax.random.PRNGKey(3), 4, 3, budget=2, discount=DISCOUNT)
    true_rewards = random_rewards(jax.random.PRNGKey(4), 4, 3)
    learned_rewards = random_rewards(jax.random.PRNGKey(5), 4, 3)
    states = np.random.default_rng(6).integers(0, 3, size=(2, 3, 4))
    trajectories = Trajectories(states, np.zeros_like(states), 3, 2)
    return problem, true_rewards, learned_rewards, trajectories


def test_soft_k_l2_matches_brute_force(small):
    """Reference: bisection Whittle indices (tests/reference.py) and a NumPy soft top-k, state by state."""
    problem, true_rewards, learned_rewards, trajectories = small
    true_indices = brute_force_whittle(problem.transitions, true_rewards, DISCOUNT)
    learned_indices = brute_force_whittle(problem.transitions, learned_rewards, DISCOUNT)
    for states in (trajectories, all_joint_states(4, 3)):  # visited states; all 3^4 joint states
        got = soft_k_l2(
            problem.transitions, true_rewards, learned_rewards, states,
            budget=2, discount=DISCOUNT, temperature=TEMPERATURE,
        )
        raw = states.states if isinstance(states, Trajectories) else states
        want = brute_force_soft_k_l2(true_indices, learned_indices, raw, 2, TEMPERATURE)
        assert want > 0.05  # the two reward tables really disagree
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-8)


def test_soft_k_l2_zero_shift_invariant_not_scale_invariant(small):
    problem, true_rewards, _, trajectories = small

    def metric(learned):
        options = dict(budget=2, discount=DISCOUNT, temperature=TEMPERATURE)
        return soft_k_l2(problem.transitions, true_rewards, learned, trajectories, **options)

    assert metric(true_rewards) == 0.0
    shift = np.array([[3.0], [-1.0], [0.5], [10.0]])  # one constant per arm
    assert metric(true_rewards + shift) < 1e-10
    # the temperature is fixed in reward units: doubling the rewards sharpens the policy
    assert metric(2 * true_rewards) > 1e-3


def test_soft_k_l2_from_probabilities_is_a_mean_of_norms_with_finite_gradient(small):
    problem, true_rewards, learned_rewards, trajectories = small
    options = dict(budget=2, discount=DISCOUNT, temperature=TEMPERATURE)
    p_true = soft_pull_probabilities(problem.transitions, true_rewards, trajectories.states, **options)
    p_learned = soft_pull_probabilities(problem.transitions, learned_rewards, trajectories.states, **options)
    assert p_true.shape == trajectories.states.shape
    np.testing.assert_allclose(p_true.sum(-1), 2.0, atol=1e-9)
    want = np.mean(np.linalg.norm(np.asarray(p_true) - np.asarray(p_learned), axis=-1))
    got = jax.jit(soft_k_l2_from_probabilities)(p_true, p_learned)
    np.testing.assert_allclose(got, want, rtol=1e-12)

    def loss(rewards):
        learned = soft_pull_probabilities(problem.transitions, rewards, trajectories.states, **options)
        return soft_k_l2_from_probabilities(p_true, learned)

    gradient = jax.jit(jax.grad(loss))
    assert np.all(np.isfinite(gradient(jnp.asarray(true_rewards))))  # at the minimum: a zero distance
    assert np.all(np.isfinite(gradient(jnp.asarray(learned_rewards))))


def test_soft_k_l2_rejects_bad_states(small):
    problem, true_rewards, learned_rewards, _ = small
    options = dict(budget=2, discount=DISCOUNT, temperature=TEMPERATURE)
    with pytest.raises(ValueError, match="outside 0..2"):
        soft_k_l2(problem.transitions, true_rewards, learned_rewards, np.array([[0, 1, 3, 0]]), **options)
    with pytest.raises(ValueError, match="N=4 arms on the last axis"):
        soft_k_l2(problem.transitions, true_rewards, learned_rewards, np.zeros((2, 3), int), **options)


def test_all_joint_states_enumerates_every_state():
    states = all_joint_states(3, 4)
    assert states.shape == (64, 3)
    assert len({tuple(row) for row in states}) == 64
    np.testing.assert_array_equal(states, np.array(list(itertools.product(range(4), repeat=3))))
    np.testing.assert_array_equal(all_joint_states(2, 2), [[0, 0], [0, 1], [1, 0], [1, 1]])
    with pytest.raises(ValueError, match="2\\^40 = 1.1e\\+12 joint states"):
        all_joint_states(40, 2)


# --------------------------------------------------------------------------------------------------
# reward error


def test_reward_difference_error_hand_made():
    true = np.array([[0.0, 1.0, 3.0], [2.0, 2.0, 5.0]])
    learned = np.array([[10.0, 11.0, 12.0], [0.0, 1.0, 3.0]])
    # differences: true [[1, 3], [0, 3]], learned [[1, 2], [1, 3]] -> errors [[0, -1], [1, 0]]
    error = reward_difference_error(true, learned)
    np.testing.assert_allclose(error.rmse, math.sqrt(0.5), rtol=1e-14)
    np.testing.assert_allclose(error.mean_absolute_error, 0.5, rtol=1e-14)
    np.testing.assert_allclose(error.max_absolute_error, 1.0, rtol=1e-14)
    shifted = true + np.array([[-7.0], [4.0]])
    np.testing.assert_allclose(reward_difference_error(true, shifted).rmse, 0.0, atol=1e-14)
    draws = reward_difference_error(true, np.stack([learned, shifted, learned]))
    np.testing.assert_allclose(draws.rmse, [math.sqrt(0.5), 0.0, math.sqrt(0.5)], atol=1e-14)
    with pytest.raises(ValueError, match="shape"):
        reward_difference_error(true, learned[:, :2])


def test_inverted_fraction_hand_made():
    rewards = np.array([[0.0, 1.0, 2.0], [0.0, 2.0, 1.0], [3.0, 3.0, 3.0], [1.0, 0.0, 0.0]])
    assert float(inverted_fraction(rewards)) == 0.5  # arms 1 and 3; equal neighbours are fine
    assert float(inverted_fraction(rewards, tolerance=1.5)) == 0.0
    np.testing.assert_allclose(inverted_fraction(np.stack([rewards, np.sort(rewards, axis=-1)])), [0.5, 0.0])


# --------------------------------------------------------------------------------------------------
# policy value


def _top_k_subsets(scores, k):
    """The K-subsets a strict top-K with uniform random tie-breaking can choose (each equally likely)."""
    n = len(scores)
    subsets = []
    for chosen in itertools.combinations(range(n), k):
        rest = [scores[i] for i in range(n) if i not in chosen]
        if not rest or min(scores[i] for i in chosen) >= max(rest):
            subsets.append(chosen)
    return subsets


def exact_value(transitions, true_rewards, indices, budget, discount, horizon, start):
    """Expected discounted true reward by propagating the exact distribution over joint states.

    ``indices`` (N, M) defines the strict top-K policy (ties uniformly at random); ``None`` means K arms
    uniformly at random.  ``start`` maps joint states to probabilities.  Reward of the state at each
    decision step h = 0..H-1, discounted by discount^h (the convention of `policy_value`).
    """
    n, m = true_rewards.shape
    joint_states = list(itertools.product(range(m), repeat=n))
    distribution = dict(start)
    value = 0.0
    for h in range(horizon):
        value += discount**h * sum(p * sum(true_rewards[i, s[i]] for i in range(n)) for s, p in distribution.items())
        following = dict.fromkeys(joint_states, 0.0)
        for state, p in distribution.items():
            if indices is None:
                subsets = list(itertools.combinations(range(n), budget))
            else:
                subsets = _top_k_subsets([indices[i, state[i]] for i in range(n)], budget)
            for chosen in subsets:
                actions = [int(i in chosen) for i in range(n)]
                for target in joint_states:
                    move = math.prod(transitions[i, state[i], actions[i], target[i]] for i in range(n))
                    following[target] += p * move / len(subsets)
        distribution = following
    return value


@pytest.mark.parametrize("n_states", [2, 3])
def test_policy_value_matches_exact_enumeration(n_states):
    """N = 2, K = 1, H = 3: Monte Carlo values within 4 SE of the exact joint-chain values."""
    problem = random_rmab(jax.random.PRNGKey(10 + n_states), 2, n_states, budget=1, discount=DISCOUNT)
    true_rewards = random_rewards(jax.random.PRNGKey(20), 2, n_states)
    planning_rewards = true_rewards[:, ::-1].copy()  # reversed: the plan prefers the wrong states
    horizon = 3
    start = {s: 1 / n_states**2 for s in itertools.product(range(n_states), repeat=2)}
    result = policy_value(
        jax.random.PRNGKey(0), problem, planning_rewards, true_rewards,
        horizon=horizon, n_trajectories=4000, initial_states="uniform",
    )
    exact = {
        name: exact_value(problem.transitions, true_rewards, indices, 1, DISCOUNT, horizon, start)
        for name, indices in (
            ("learned", brute_force_whittle(problem.transitions, planning_rewards, DISCOUNT)),
            ("true", brute_force_whittle(problem.transitions, true_rewards, DISCOUNT)),
            ("random", None),
        )
    }
    # the plans differ (so this checks the learned policy), and reversed rewards plan worse
    assert exact["true"] - exact["learned"] > 0.02
    assert result.true - result.learned > 4 * result.true_minus_learned_se
    assert result.normalised < 0.5
    for name, want in exact.items():
        got, se = getattr(result, name), getattr(result, f"{name}_se")
        assert 0 < se < 0.05
        assert abs(got - want) < 4 * se, (name, got, want, se)


@pytest.fixture(scope="module")
def two_arms():
    problem = random_rmab(jax.random.PRNGKey(12), 2, 2, budget=1, discount=DISCOUNT)
    return problem, random_rewards(jax.random.PRNGKey(20), 2, 2)


def test_policy_value_of_the_true_plan_is_exactly_one(two_arms):
    problem, true_rewards = two_arms
    result = policy_value(
        jax.random.PRNGKey(0), problem, true_rewards + np.array([[1.0], [-2.0]]), true_rewards,
        horizon=3, n_trajectories=4000, initial_states="uniform",
    )
    assert result.learned == result.true
    assert result.ratio == 1.0 and result.normalised == 1.0
    assert result.normalised_se == 0.0 and result.true_minus_learned_se == 0.0
    assert result.returns.shape == (3, 4000)


def test_policy_value_common_random_numbers_across_calls(two_arms):
    """Same key, different plans: V_true and V_random are the same numbers; a zero plan is a random policy."""
    problem, true_rewards = two_arms
    options = dict(horizon=3, n_trajectories=4000, initial_states="uniform")
    first = policy_value(jax.random.PRNGKey(0), problem, true_rewards, true_rewards, **options)
    # all indices 0 (some possibly -0.0): every step is a full tie, broken at random
    zero = policy_value(jax.random.PRNGKey(0), problem, np.zeros((2, 2)), true_rewards, **options)
    assert zero.true == first.true and zero.random == first.random
    np.testing.assert_array_equal(zero.returns[1:], first.returns[1:])
    start = {s: 0.25 for s in itertools.product(range(2), repeat=2)}
    exact_random = exact_value(problem.transitions, true_rewards, None, 1, DISCOUNT, 3, start)
    assert abs(zero.learned - exact_random) < 4 * zero.learned_se
    again = normalised_value(jax.random.PRNGKey(0), problem, np.zeros((2, 2)), true_rewards, **options)
    assert again == zero.normalised


def test_summary_standard_errors_match_the_delta_method():
    """The paired ratio SE against the textbook delta-method variance of a ratio of means."""
    rng = np.random.default_rng(1)
    true = 10 + rng.normal(size=50)
    learned = true - 0.5 + 0.3 * rng.normal(size=50)
    random = true - 1.0 + 0.3 * rng.normal(size=50)
    summary = metrics._summarise(np.stack([learned, true, random]))
    a, b = learned - random, true - random
    covariance = np.cov(a, b)  # ddof = 1
    ratio = a.mean() / b.mean()
    variance = (covariance[0, 0] - 2 * ratio * covariance[0, 1] + ratio**2 * covariance[1, 1]) / b.mean() ** 2
    np.testing.assert_allclose(summary.normalised, ratio, rtol=1e-12)
    np.testing.assert_allclose(summary.normalised_se, math.sqrt(variance / 50), rtol=1e-10)
    np.testing.assert_allclose(summary.true_minus_random_se, np.std(b, ddof=1) / math.sqrt(50), rtol=1e-12)
    np.testing.assert_allclose(summary.ratio, learned.mean() / true.mean(), rtol=1e-12)


def test_policy_value_rejects_bad_input(two_arms):
    problem, true_rewards = two_arms
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="planning_rewards must have shape"):
        policy_value(key, problem, np.zeros((3, 2)), true_rewards, horizon=3, n_trajectories=10)
    with pytest.raises(ValueError, match="n_trajectories"):
        policy_value(key, problem, true_rewards, true_rewards, horizon=3, n_trajectories=1)
    with pytest.raises(ValueError, match="initial_states"):
        policy_value(key, problem, true_rewards, true_rewards, horizon=3, n_trajectories=10, initial_states="zeros")
