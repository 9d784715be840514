"""Synthetic problems and expert rollouts: structure, reproducibility, and the sampling laws.

Every statistical check states its error rate: it fails with probability < 1e-3 when the code is
right (chi-square or normal quantiles at 1 - 1e-3; each check on its own).  The references are the
definitions: the transition rows ``P[i, s, a, :]``, the soft top-k probabilities of the arms' current
indices, and the k-subset law ``P(A) ∝ exp(sum_{i in A} W_i / t)`` listed with `itertools`.

Three rollouts (one per sampling) of a single N = 5, M = 3, K = 2 problem serve most tests, so each
sampling compiles once.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference
from scipy import stats
from scipy.special import logsumexp

from bayes_rmab.core.problem import RMAB, Trajectories
from bayes_rmab.core.simulate import (
    random_rewards, random_rmab, random_transitions, rollout, sample_k_subset_split,
)
from bayes_rmab.core.topk import soft_topk
from bayes_rmab.core.whittle import whittle_indices

N_ARMS, N_STATES, BUDGET, DISCOUNT = 5, 3, 2, 0.9
TEMPERATURE = 0.05  # the indices of this problem span 0.05 .. 0.23
J, H = 4000, 5  # the shared rollouts: 20,000 decision steps
ALPHA = 1e-3
Z_TWO_SIDED = stats.norm.ppf(1 - ALPHA / 2)  # 3.29


@pytest.fixture(scope="module")
def problem():
    problem_key, reward_key = jax.random.split(jax.random.PRNGKey(1))
    problem = random_rmab(problem_key, N_ARMS, N_STATES, budget=BUDGET, discount=DISCOUNT)
    rewards = random_rewards(reward_key, N_ARMS, N_STATES)
    indices = np.asarray(whittle_indices(problem.transitions, rewards, DISCOUNT))
    assert np.isfinite(indices).all()
    return problem, rewards, indices


@pytest.fixture(scope="module")
def rollouts(problem):
    """{sampling: Trajectories (J, H, N)} from uniform initial states."""
    problem, rewards, _ = problem
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    return {
        sampling: rollout(
            key, problem, rewards, n_trajectories=J, horizon=H, temperature=TEMPERATURE, sampling=sampling,
            initial_states="uniform",
        )  # fmt: skip
        for key, sampling in zip(keys, ("bernoulli", "exact_k", "top_k"))
    }


def run(problem, rewards, key=0, **options):
    """A rollout with the shared shapes (J, H) unless given: no new compilation."""
    options = dict(n_trajectories=J, horizon=H, temperature=TEMPERATURE) | options
    return rollout(jax.random.PRNGKey(key), problem, rewards, **options)


# --- random problems --------------------------------------------------------------------------------


@pytest.mark.parametrize("n_states", [2, 3, 5])
def test_random_transitions_are_distributions_and_pulling_dominates(n_states):
    """Rows sum to 1, entries in [0, 1], and P(next >= t | pull) > P(next >= t | rest) for every t >= 1."""
    transitions = random_transitions(jax.random.PRNGKey(n_states), 200, n_states)
    assert transitions.shape == (200, n_states, 2, n_states) and transitions.dtype == np.float64
    assert (transitions >= 0).all() and (transitions <= 1).all()
    np.testing.assert_allclose(transitions.sum(-1), 1.0, rtol=0, atol=1e-12)
    tail = np.cumsum(transitions[..., ::-1], axis=-1)[..., ::-1]  # tail[..., t] = P(next >= t)
    assert (tail[:, :, 1, 1:] > tail[:, :, 0, 1:]).all()
    RMAB(transitions, 1, 0.9)  # and the problem's own validation accepts them


def test_random_transitions_law_for_two_states():
    """M = 2: P(next = 1 | pull) = 1 - min(u, v), P(next = 1 | rest) = 1 - max(u, v), u, v ~ U(0, 1).

    Means 2/3 and 1/3, each with sd sqrt(1/18); z-tests on 2,000 arms x 2 states, |z| < 3.29 each
    (both fail together with probability < 2e-3 when the construction is right).
    """
    transitions = random_transitions(jax.random.PRNGKey(7), 2000, 2)
    for action, mean in ((1, 2 / 3), (0, 1 / 3)):
        values = transitions[:, :, action, 1].ravel()
        z = (values.mean() - mean) / (np.sqrt(1 / 18) / np.sqrt(values.size))
        assert abs(z) < Z_TWO_SIDED, (action, z)


def test_random_rewards_strictly_increasing_in_unit_interval():
    rewards = random_rewards(jax.random.PRNGKey(3), 500, 4)
    assert rewards.shape == (500, 4) and rewards.dtype == np.float64
    assert (rewards >= 0).all() and (rewards <= 1).all()
    assert (np.diff(rewards, axis=1) > 0).all()
    np.testing.assert_array_equal(random_rewards(jax.random.PRNGKey(3), 500, 4), rewards)


def test_random_rmab_holds_budget_and_discount():
    problem = random_rmab(jax.random.PRNGKey(4), 6, 3, budget=2, discount=0.95)
    assert (problem.n_arms, problem.n_states, problem.budget, problem.discount) == (6, 3, 2, 0.95)
    np.testing.assert_array_equal(problem.transitions, random_transitions(jax.random.PRNGKey(4), 6, 3))


# --- rollout: structure -----------------------------------------------------------------------------


def test_rollout_shapes_and_values(rollouts):
    for sampling, trajectories in rollouts.items():
        assert isinstance(trajectories, Trajectories)
        assert trajectories.states.shape == trajectories.actions.shape == (J, H, N_ARMS)
        assert set(np.unique(trajectories.actions)) <= {0, 1}
        assert trajectories.states.min() >= 0 and trajectories.states.max() < N_STATES
        assert trajectories.budget == BUDGET and trajectories.n_states == N_STATES


def test_rollout_is_reproducible(problem, rollouts):
    problem, rewards, _ = problem
    key = jax.random.split(jax.random.PRNGKey(2), 3)[0]  # the key of the shared Bernoulli rollout
    again = rollout(
        key, problem, rewards, n_trajectories=J, horizon=H, temperature=TEMPERATURE, initial_states="uniform"
    )
    np.testing.assert_array_equal(again.states, rollouts["bernoulli"].states)
    np.testing.assert_array_equal(again.actions, rollouts["bernoulli"].actions)
    other = run(problem, rewards, key=99, initial_states="uniform")
    assert (other.states != again.states).mean() > 0.1 and (other.actions != again.actions).mean() > 0.1


@pytest.mark.parametrize("sampling", ["exact_k", "top_k"])
def test_exact_k_and_top_k_pull_exactly_k(rollouts, sampling):
    np.testing.assert_array_equal(rollouts[sampling].actions.sum(-1), BUDGET)


def test_bernoulli_pulls_k_on_average(rollouts):
    """Given the states, a step's pull count has mean exactly K, so the centred counts are martingale
    differences: z = (mean - K) / (sd / sqrt(J H)) is N(0, 1) in the limit; |z| < 3.29 (error rate 1e-3).
    The counts really vary (the Bernoulli expert may break the budget)."""
    pulls = rollouts["bernoulli"].actions.sum(-1).ravel()
    z = (pulls.mean() - BUDGET) / (pulls.std(ddof=1) / np.sqrt(pulls.size))
    assert abs(z) < Z_TWO_SIDED, z
    assert pulls.std() > 0.3 and pulls.max() > BUDGET


def test_top_k_pulls_the_largest_indices(problem, rollouts):
    _, _, indices = problem
    trajectories = rollouts["top_k"]
    scores = indices[np.arange(N_ARMS), trajectories.states]  # (J, H, N)
    pulled = trajectories.actions > 0
    lowest_pulled = np.where(pulled, scores, np.inf).min(-1)
    highest_rested = np.where(pulled, -np.inf, scores).max(-1)
    assert (lowest_pulled >= highest_rested).all()


def test_top_k_breaks_ties_at_random_for_each_trajectory(problem):
    """Identical arms in the same state tie: each trajectory must pick a uniform 2-subset of the 5 arms.

    Chi-square over the C(5, 2) = 10 subsets at step 0 of J = 4000 trajectories, 9 degrees of freedom,
    critical value at 1 - 1e-3.  (One tie-break order shared by all trajectories puts all J on one subset.)
    """
    problem, rewards, _ = problem
    identical = RMAB(np.broadcast_to(problem.transitions[:1], problem.transitions.shape), BUDGET, DISCOUNT)
    trajectories = run(identical, np.broadcast_to(rewards[:1], rewards.shape), key=5, sampling="top_k")
    first = trajectories.actions[:, 0]  # all arms start in state 0: every index ties
    subsets = [tuple(np.flatnonzero(row)) for row in first]
    counts = np.array([subsets.count(s) for s in itertools.combinations(range(N_ARMS), BUDGET)])
    assert counts.sum() == J
    statistic = ((counts - J / 10) ** 2 / (J / 10)).sum()
    assert statistic < stats.chi2.ppf(1 - ALPHA, 9), counts


# --- rollout: the sampling laws ---------------------------------------------------------------------


def test_bernoulli_frequencies_match_soft_topk(problem, rollouts):
    """Pulls against p = soft_topk(W[i, s_i]) at the observed states, cell by (arm, state).

    Z_{i,s} = sum over steps with arm i in state s of (a - p) / sqrt(sum p (1 - p)).  Arms of a step are
    independent given the states and steps are martingale differences, so sum Z^2 ~ chi-square with
    one degree of freedom per cell (cells with sum p (1 - p) >= 10); critical value at 1 - 1e-3.
    """
    _, _, indices = problem
    trajectories = rollouts["bernoulli"]
    scores = indices[np.arange(N_ARMS), trajectories.states]
    p = np.asarray(jax.jit(lambda x: soft_topk(x, BUDGET, temperature=TEMPERATURE))(jnp.asarray(scores)))
    statistic, cells = 0.0, 0
    for arm in range(N_ARMS):
        for state in range(N_STATES):
            where = trajectories.states[..., arm] == state
            variance = (p[..., arm] * (1 - p[..., arm]))[where].sum()
            if variance >= 10:
                statistic += (trajectories.actions[..., arm][where] - p[..., arm][where]).sum() ** 2 / variance
                cells += 1
    assert cells >= 12  # nearly all 15 cells are informative
    assert statistic < stats.chi2.ppf(1 - ALPHA, cells), (statistic, cells)


def test_bernoulli_arms_are_independent_within_a_step(problem):
    """All arms start in fixed states; the 2^5 pull patterns of step 0 against the product of soft_topk
    probabilities.  Chi-square over patterns with expected count >= 5 (the rest pooled), error rate 1e-3."""
    problem, rewards, indices = problem
    start = np.array([0, 1, 2, 1, 0])
    trajectories = run(problem, rewards, key=6, initial_states=start)
    np.testing.assert_array_equal(trajectories.states[:, 0], np.broadcast_to(start, (J, N_ARMS)))
    p = np.asarray(soft_topk(jnp.asarray(indices[np.arange(N_ARMS), start]), BUDGET, temperature=TEMPERATURE))
    patterns = list(itertools.product((0, 1), repeat=N_ARMS))
    probability = np.array([np.prod(np.where(np.array(a) > 0, p, 1 - p)) for a in patterns])
    observed = np.array([(trajectories.actions[:, 0] == np.array(a)).all(-1).sum() for a in patterns])
    assert _chi_square_pvalue(observed, J * probability) > ALPHA


def _chi_square_pvalue(observed, expected):
    """Pearson chi-square p-value, cells with expected < 5 pooled into one."""
    small = expected < 5
    observed = np.append(observed[~small], observed[small].sum())
    expected = np.append(expected[~small], expected[small].sum())
    if expected[-1] == 0:
        observed, expected = observed[:-1], expected[:-1]
    statistic = ((observed - expected) ** 2 / expected).sum()
    return stats.chi2.sf(statistic, len(observed) - 1)


def test_exact_k_matches_k_subset_law_by_enumeration(problem):
    """Fixed start states; the 10 two-subsets of step 0 against exp(sum_A W / t) / sum_B exp(sum_B W / t)
    listed with itertools.  Chi-square, 9 degrees of freedom, error rate 1e-3."""
    problem, rewards, indices = problem
    start = np.array([0, 1, 2, 1, 0])
    trajectories = run(problem, rewards, key=7, sampling="exact_k", initial_states=start)
    logits = indices[np.arange(N_ARMS), start] / TEMPERATURE
    subsets = list(itertools.combinations(range(N_ARMS), BUDGET))
    log_weights = np.array([logits[list(s)].sum() for s in subsets])
    probability = np.exp(log_weights - logsumexp(log_weights))
    chosen = [tuple(np.flatnonzero(row)) for row in trajectories.actions[:, 0]]
    observed = np.array([chosen.count(s) for s in subsets])
    assert observed.sum() == J
    assert probability.max() < 0.6  # a law worth testing, not a near-deterministic choice
    assert _chi_square_pvalue(observed, J * probability) > ALPHA


def test_split_sampler_matches_k_subset_law_by_enumeration():
    """`sample_k_subset_split` (the exact-K sampler above N K = 2**17) draws the k-subset law: the 210
    four-subsets of 10 arms against exp(sum_A x) / sum_B exp(sum_B x) listed with itertools, with a core of
    3 arms (by the recursion) and 7 by rejection.  Chi-square (cells expecting under 5 pooled), error rate 1e-3."""
    n, k, draws, core = 10, 4, 20_000, 3
    logits = np.random.default_rng(0).normal(0.0, 1.5, n).astype(np.float32)
    sample = jax.jit(jax.vmap(lambda key: sample_k_subset_split(key, jnp.asarray(logits), k, core=core)))
    actions = np.asarray(sample(jax.random.split(jax.random.key(core), draws)))
    assert (actions.sum(axis=1) == k).all()
    subsets = list(itertools.combinations(range(n), k))
    log_weights = np.array([logits[list(s)].sum() for s in subsets], dtype=np.float64)
    probability = np.exp(log_weights - logsumexp(log_weights))
    codes = {s: i for i, s in enumerate(subsets)}
    observed = np.bincount([codes[tuple(np.flatnonzero(row))] for row in actions], minlength=len(subsets))
    assert _chi_square_pvalue(observed, draws * probability) > ALPHA


@pytest.mark.parametrize("sampling", ["bernoulli", "top_k"])
def test_states_follow_the_transition_matrix(problem, rollouts, sampling):
    """Counts of s' after (arm, s, a), all steps h -> h + 1, against n P[arm, s, a, :].

    Given the past, the next states are draws from these rows (the Markov property), so the Pearson
    statistic summed over rows with every expected count >= 5 is chi-square with (M - 1) per row;
    error rate 1e-3.
    """
    problem, _, _ = problem
    trajectories = rollouts[sampling]
    now, nxt = trajectories.states[:, :-1], trajectories.states[:, 1:]
    action = trajectories.actions[:, :-1]
    statistic, dof, rows = 0.0, 0, 0
    for arm in range(N_ARMS):
        for state in range(N_STATES):
            for a in (0, 1):
                where = (now[..., arm] == state) & (action[..., arm] == a)
                n = where.sum()
                expected = n * problem.transitions[arm, state, a]
                if n == 0 or expected.min() < 5:
                    continue
                observed = np.bincount(nxt[..., arm][where], minlength=N_STATES)
                statistic += ((observed - expected) ** 2 / expected).sum()
                dof += N_STATES - 1
                rows += 1
    assert rows >= 10
    assert statistic < stats.chi2.ppf(1 - ALPHA, dof), (statistic, dof)


# --- initial states ---------------------------------------------------------------------------------


def test_initial_states_default_is_zero(problem):
    problem, rewards, _ = problem
    trajectories = run(problem, rewards, key=8)
    np.testing.assert_array_equal(trajectories.states[:, 0], 0)


def test_uniform_initial_states(rollouts):
    """Chi-square of the step-0 state counts of each arm against J / M, 5 arms x 2 dof, error rate 1e-3."""
    first = rollouts["bernoulli"].states[:, 0]
    counts = np.stack([np.bincount(first[:, arm], minlength=N_STATES) for arm in range(N_ARMS)])
    statistic = ((counts - J / N_STATES) ** 2 / (J / N_STATES)).sum()
    assert statistic < stats.chi2.ppf(1 - ALPHA, N_ARMS * (N_STATES - 1))


def test_initial_states_per_trajectory(problem):
    problem, rewards, _ = problem
    start = np.random.default_rng(0).integers(0, N_STATES, size=(J, N_ARMS))
    trajectories = run(problem, rewards, key=9, initial_states=start)
    np.testing.assert_array_equal(trajectories.states[:, 0], start)


@pytest.mark.parametrize(
    "initial_states, message",
    [
        ("random", "initial_states must be None, 'uniform' or an array"),
        (np.zeros(N_ARMS + 1, int), r"initial_states must have shape \(N,\) = \(5,\) or \(J, N\)"),
        (np.zeros((3, N_ARMS), int), r"initial_states must have shape"),
        (np.full(N_ARMS, N_STATES), "initial_states must be integers in 0..2"),
        (np.full(N_ARMS, -1), "initial_states must be integers in 0..2"),
        (np.full(N_ARMS, 0.5), "initial_states must be integers in 0..2"),
    ],
)
def test_bad_initial_states_raise(problem, initial_states, message):
    problem, rewards, _ = problem
    with pytest.raises(ValueError, match=message):
        run(problem, rewards, initial_states=initial_states)


# --- other errors -----------------------------------------------------------------------------------


def test_bad_arguments_raise(problem):
    problem, rewards, _ = problem
    with pytest.raises(ValueError, match="sampling must be one of"):
        run(problem, rewards, sampling="softmax")
    with pytest.raises(ValueError, match="horizon and n_trajectories must be positive integers"):
        run(problem, rewards, horizon=0)
    with pytest.raises(ValueError, match="horizon and n_trajectories must be positive integers"):
        run(problem, rewards, n_trajectories=2.0)
    with pytest.raises(ValueError, match=r"rewards must have shape \(N, M\) = \(5, 3\)"):
        run(problem, rewards[:, :2])


# the non-indexable M = 3 arm of tests/core/test_whittle.py, checked there and below with the reference
NON_INDEXABLE_TRANSITIONS = np.array(
    [
        [[0.66, 0.25, 0.09], [0.97, 0.03, 0.00]],
        [[0.92, 0.00, 0.08], [0.02, 0.02, 0.96]],
        [[0.00, 0.01, 0.99], [0.00, 0.99, 0.01]],
    ]
)
NON_INDEXABLE_REWARDS = np.array([0.81, 0.17, 0.82])


def test_non_indexable_rewards_raise(problem):
    problem, rewards, _ = problem
    assert reference.indexability_violation(NON_INDEXABLE_TRANSITIONS, NON_INDEXABLE_REWARDS, 0.9, grid=100) > 0.2
    transitions = np.concatenate([problem.transitions[:1], NON_INDEXABLE_TRANSITIONS[None]])
    mixed = RMAB(transitions, 1, 0.9)
    with pytest.raises(ValueError, match=r"arms \[1\] are not indexable for these rewards"):
        rollout(
            jax.random.PRNGKey(0), mixed, np.stack([rewards[0], NON_INDEXABLE_REWARDS]),
            n_trajectories=2, horizon=3, temperature=TEMPERATURE,
        )  # fmt: skip


def test_split_sampler_count_tables_against_float64():
    """The core's count tables of `sample_k_subset_split` (probabilities, since issue 23) against the
    same recursion in float64 by NumPy: ``log P(sum of the first i pulls = j)`` to 1e-5 wherever that
    probability is above 1e-25, and the log-space recursion's tables (what the sampler read before),
    shifted by each prefix's constant, to 1e-3."""
    from bayes_rmab.core.simulate import _log_count_tables
    from bayes_rmab.core.topk import log_elementary_symmetric_prefixes

    z = np.random.default_rng(4).normal(0.0, 2.0, 200).astype(np.float32)
    p = 1 / (1 + np.exp(-z.astype(np.float64)))
    q, prefixes = np.eye(1, 201)[0], []
    for p_i in p:
        prefixes.append(q)
        q = q * (1 - p_i) + np.concatenate([[0.0], q[:-1]]) * p_i
    with np.errstate(divide="ignore"):
        expected_before, expected_final = np.log(np.array(prefixes)), np.log(q)
    final, before = (np.asarray(table, np.float64) for table in jax.jit(_log_count_tables)(jnp.asarray(z)))
    for got, expected in ((final, expected_final), (before, expected_before)):
        kept = expected > np.log(1e-25)
        np.testing.assert_allclose(got[kept], expected[kept], rtol=0, atol=1e-5)
        assert (got[expected == -np.inf] == -np.inf).all()
    log_e_final, log_e_before = jax.jit(lambda x: log_elementary_symmetric_prefixes(x, 200))(jnp.asarray(z))
    constants = np.concatenate([[0.0], np.cumsum(np.logaddexp(0.0, z.astype(np.float64)))])
    kept = expected_before > np.log(1e-25)
    np.testing.assert_allclose((np.asarray(log_e_before) - constants[:-1, None])[kept], before[kept], atol=1e-3)
    kept = expected_final > np.log(1e-25)
    np.testing.assert_allclose((np.asarray(log_e_final) - constants[-1])[kept], final[kept], atol=1e-3)


def test_uniform_numbers_are_jax_randoms_own():
    """`uniform_numbers` (the split sampler's proposals, the Threefry rounds written out since issue 23)
    against `jax.random.uniform` itself: bit for bit, for typed keys (split and folded), a raw key, float32
    and float64, a length that is odd and past 2**16; a key of another implementation falls back."""
    from bayes_rmab.core.simulate import uniform_numbers

    numbers = jax.jit(uniform_numbers, static_argnums=(1, 2))
    typed = [jax.random.fold_in(jax.random.key(7), 3), jax.random.split(jax.random.key(2))[1]]
    cases = [(key, n, jnp.float32) for key in typed for n in (5, 70_001)] + [(typed[0], 70_001, jnp.float64)]
    cases += [(jax.random.PRNGKey(5), 70_001, jnp.float32), (jax.random.key(1, impl="rbg"), 5, jnp.float32)]
    for key, n, dtype in cases:
        got = numbers(key, n, dtype)
        assert got.dtype == dtype
        np.testing.assert_array_equal(got, jax.random.uniform(key, (n,), dtype))
