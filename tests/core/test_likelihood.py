"""The expert-action likelihood against brute-force references, its gradient, its jit, its NumPyro factor.

References, written differently from `bayes_rmab.core.likelihood`:

* `brute_force_bernoulli`: Python loops over trajectories, *every* step ``h = 0..H-1`` and arms, with
  ``p`` from a SciPy Brent root of ``sum_i sigmoid((W_i - lam) / t) = K`` (no JAX, no Newton, no
  custom derivative) and ``sum a log p + (1 - a) log(1 - p)``, ``p`` clamped to ``[1e-10, 1 - 1e-10]``.
* `brute_force_exact_k`: the observed K-subset's probability by listing all K-subsets with itertools.
* The Whittle indices ``W`` come from `whittle_indices`, which `test_whittle.py` checks; here they are
  also checked once against the bisection reference of `tests/reference.py`.
* Central finite differences for gradients.
"""

from __future__ import annotations

import dataclasses
import itertools
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference
from scipy.optimize import brentq
from scipy.special import expit, logsumexp

from bayes_rmab.core.likelihood import (
    decision_log_likelihood, decision_log_likelihood_at, expert_data, expert_factor, log_likelihood, trajectory_log_likelihood,
)
from bayes_rmab.core.problem import RMAB, Trajectories
from bayes_rmab.core.simulate import random_rewards, random_rmab, rollout
from bayes_rmab.core.whittle import whittle_indices

TEMPERATURE = 0.05  # indices of these problems span about 0.01 .. 1 (rewards in [0, 1], discount 0.9)
MIN_PROBABILITY = 1e-10  # the library's default clamp


# --- references -------------------------------------------------------------------------------------


def reference_probabilities(scores: np.ndarray, k: int, temperature: float) -> np.ndarray:
    """Soft top-k of one step's scores (N,) by Brent's method on the threshold."""
    excess = lambda lam: expit((scores - lam) / temperature).sum() - k  # noqa: E731
    lam = brentq(excess, scores.min() - 40 * temperature, scores.max() + 40 * temperature, xtol=1e-15, maxiter=500)
    return expit((scores - lam) / temperature)


def brute_force_bernoulli_terms(indices, states, actions, budget, temperature) -> np.ndarray:
    """Every decision's term ``a log p + (1 - a) log(1 - p)``, loops over j, every h, i.  -> (J, H, N)."""
    indices = np.asarray(indices, np.float64)
    n_trajectories, horizon, n_arms = states.shape
    out = np.zeros(states.shape)
    for j in range(n_trajectories):
        for h in range(horizon):
            scores = np.array([indices[i, states[j, h, i]] for i in range(n_arms)])
            p = np.clip(reference_probabilities(scores, budget, temperature), MIN_PROBABILITY, 1 - MIN_PROBABILITY)
            for i in range(n_arms):
                a = actions[j, h, i]
                out[j, h, i] = a * np.log(p[i]) + (1 - a) * np.log(1 - p[i])
    return out


def brute_force_bernoulli(indices, states, actions, budget, temperature) -> np.ndarray:
    """Per-trajectory log-likelihood: the sum of the decisions' terms.  indices: (N, M) -> (J,)."""
    return brute_force_bernoulli_terms(indices, states, actions, budget, temperature).sum(axis=(1, 2))


def brute_force_exact_k_steps(indices, states, actions, budget, temperature) -> np.ndarray:
    """Every step's log P(observed K-subset), normalised over all K-subsets.  -> (J, H)."""
    indices = np.asarray(indices, np.float64)
    n_trajectories, horizon, n_arms = states.shape
    subsets = list(itertools.combinations(range(n_arms), budget))
    out = np.zeros((n_trajectories, horizon))
    for j in range(n_trajectories):
        for h in range(horizon):
            scores = indices[np.arange(n_arms), states[j, h]] / temperature
            chosen = np.flatnonzero(actions[j, h])
            assert len(chosen) == budget
            out[j, h] = scores[chosen].sum() - logsumexp([scores[list(s)].sum() for s in subsets])
    return out


def brute_force_exact_k(indices, states, actions, budget, temperature) -> np.ndarray:
    """Per-trajectory log P(observed K-subsets): the sum of the steps'.  -> (J,)."""
    return brute_force_exact_k_steps(indices, states, actions, budget, temperature).sum(axis=1)


def central_difference(f, x, step=1e-6):
    x = np.asarray(x, dtype=np.float64)
    grad = np.zeros_like(x)
    for index in np.ndindex(x.shape):
        up, down = x.copy(), x.copy()
        up[index] += step
        down[index] -= step
        grad[index] = (float(f(up)) - float(f(down))) / (2 * step)
    return grad


@dataclasses.dataclass
class Case:
    problem: RMAB
    rewards: np.ndarray
    trajectories: Trajectories
    indices: np.ndarray  # (N, M) from whittle_indices at the true rewards


# one compilation per problem shape, shared by every test
indices_of = jax.jit(whittle_indices, static_argnums=2)


def make_case(seed, n_arms, n_states, budget, *, exactly_k, n_trajectories=3, horizon=6):
    """A random problem and hand-made trajectories: uniform states, K random pulls per step
    (``exactly_k``) or independent pulls with probability K / N (some steps pull more or fewer)."""
    problem_key, reward_key = jax.random.split(jax.random.PRNGKey(seed))
    problem = random_rmab(problem_key, n_arms, n_states, budget=budget, discount=0.9)
    rewards = random_rewards(reward_key, n_arms, n_states)
    rng = np.random.default_rng(seed)
    shape = (n_trajectories, horizon, n_arms)
    states = rng.integers(0, n_states, size=shape)
    if exactly_k:
        actions = (rng.random(shape).argsort(-1) < budget).astype(int)
    else:
        actions = (rng.random(shape) < budget / n_arms).astype(int)
    trajectories = Trajectories(states, actions, n_states, budget, allow_over_budget=True)
    indices = np.asarray(indices_of(problem.transitions, rewards, problem.discount))
    assert np.isfinite(indices).all()  # every arm indexable
    return Case(problem, rewards, trajectories, indices)


@pytest.fixture(scope="module")
def two_state():
    """N = 4, M = 2, K = 2; exactly K pulls per step so both kinds apply."""
    return make_case(0, 4, 2, 2, exactly_k=True)


@pytest.fixture(scope="module")
def two_state_bernoulli():
    """The same problem; steps pull more or fewer than K."""
    case = make_case(0, 4, 2, 2, exactly_k=False)
    assert (case.trajectories.actions.sum(-1) != 2).any()
    return case


@pytest.fixture(scope="module")
def three_state():
    """N = 3, M = 3, K = 1."""
    return make_case(2, 3, 3, 1, exactly_k=True)


@partial(jax.jit, static_argnames="kinds")
def _evaluate(rewards, data, temperature, kinds):
    out = {}
    for kind in kinds:
        def total(r, kind=kind):
            values = trajectory_log_likelihood(r, data, temperature=temperature, kind=kind)
            return jnp.sum(values), values
        (_, values), gradient = jax.value_and_grad(total, has_aux=True)(rewards)
        out[kind] = values, gradient
    return out


def evaluate(rewards, data, temperature=TEMPERATURE):
    """{kind: (per-trajectory log-likelihood (J,), gradient of the total (N, M))} for every kind that applies.

    One compilation per dataset structure computes both kinds and both gradients (the Whittle solve
    is shared), which keeps this file fast.
    """
    kinds = ("bernoulli", "exact_k") if data.exactly_k else ("bernoulli",)
    return _evaluate(jnp.asarray(rewards), data, temperature, kinds)


def per_trajectory(rewards, data, temperature, kind):
    return evaluate(rewards, data, temperature)[kind][0]


def test_indices_used_here_match_bisection_reference(two_state, three_state):
    for case in (two_state, three_state):
        want = reference.brute_force_whittle(case.problem.transitions, case.rewards, case.problem.discount)
        np.testing.assert_allclose(case.indices, want, rtol=0, atol=1e-9)


# --- values against brute force ---------------------------------------------------------------------


@pytest.mark.parametrize("case_name", ["two_state", "two_state_bernoulli", "three_state"])
def test_bernoulli_matches_brute_force_loop(request, case_name):
    case = request.getfixturevalue(case_name)
    data = expert_data(case.problem, case.trajectories)
    got = per_trajectory(jnp.asarray(case.rewards), data, TEMPERATURE, "bernoulli")
    states, actions = case.trajectories.states, case.trajectories.actions
    want = brute_force_bernoulli(case.indices, states, actions, case.problem.budget, TEMPERATURE)
    assert got.shape == (case.trajectories.n_trajectories,)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-9)
    # the comparison covers the last step: leaving it out changes every trajectory's value
    budget = case.problem.budget
    without_last = brute_force_bernoulli(case.indices, states[:, :-1], actions[:, :-1], budget, TEMPERATURE)
    assert np.abs(want - without_last).min() > 1e-3
    total = log_likelihood(jnp.asarray(case.rewards), data, temperature=TEMPERATURE)
    np.testing.assert_allclose(total, want.sum(), rtol=1e-10)


def test_last_step_counts(two_state):
    """Flipping an action at the last step (only) changes the likelihood of that trajectory only."""
    states, actions = np.array(two_state.trajectories.states), np.array(two_state.trajectories.actions)
    flipped = actions.copy()
    flipped[1, -1] = np.roll(actions[1, -1], 1)  # another 2-subset at the final step of trajectory 1
    assert (flipped[1, -1] != actions[1, -1]).any()
    before = expert_data(two_state.problem, two_state.trajectories)
    after = expert_data(two_state.problem, Trajectories(states, flipped, 2, 2))
    rewards = jnp.asarray(two_state.rewards)
    for kind in ("bernoulli", "exact_k"):
        delta = np.asarray(per_trajectory(rewards, after, TEMPERATURE, kind))
        delta = delta - np.asarray(per_trajectory(rewards, before, TEMPERATURE, kind))
        assert abs(delta[1]) > 1e-3 and np.abs(delta[[0, 2]]).max() < 1e-12


@pytest.mark.parametrize("case_name", ["two_state", "three_state"])
def test_exact_k_matches_enumeration(request, case_name):
    case = request.getfixturevalue(case_name)
    data = expert_data(case.problem, case.trajectories)
    assert data.exactly_k
    got = per_trajectory(jnp.asarray(case.rewards), data, TEMPERATURE, "exact_k")
    want = brute_force_exact_k(
        case.indices, case.trajectories.states, case.trajectories.actions, case.problem.budget, TEMPERATURE
    )
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("case_name", ["two_state", "two_state_bernoulli", "three_state"])
def test_decision_terms_match_brute_force_and_sum_to_the_trajectory_likelihood(request, case_name):
    """The pointwise likelihood (`decision_log_likelihood`, what ``fit`` stores for ``az.loo``) against
    the loop reference term by term, and the summed likelihood against its sum: a test that fails if
    the two disagree.  Tolerances: 1e-10 relative (float64; the Brent reference is exact to 1e-15)."""
    case = request.getfixturevalue(case_name)
    data = expert_data(case.problem, case.trajectories)
    rewards = jnp.asarray(case.rewards)
    states, actions, budget = case.trajectories.states, case.trajectories.actions, case.problem.budget
    kinds = ("bernoulli", "exact_k") if data.exactly_k else ("bernoulli",)
    for kind in kinds:
        terms = np.asarray(decision_log_likelihood(rewards, data, temperature=TEMPERATURE, kind=kind))
        if kind == "bernoulli":
            assert terms.shape == states.shape
            want = brute_force_bernoulli_terms(case.indices, states, actions, budget, TEMPERATURE)
        else:
            assert terms.shape == states.shape[:2]  # the K-subset of a step has no per-arm terms
            want = brute_force_exact_k_steps(case.indices, states, actions, budget, TEMPERATURE)
        np.testing.assert_allclose(terms, want, rtol=1e-10, atol=1e-9)
        # from the indices computed once (`decision_log_likelihood_at`, the experts' questions since issue 23)
        at = decision_log_likelihood_at(jnp.asarray(case.indices), data, temperature=TEMPERATURE, kind=kind)
        np.testing.assert_allclose(np.asarray(at), want, rtol=1e-10, atol=1e-9)
        summed = per_trajectory(rewards, data, TEMPERATURE, kind)
        np.testing.assert_allclose(terms.reshape(terms.shape[0], -1).sum(-1), summed, rtol=1e-12, atol=1e-12)


def test_decision_terms_when_every_arm_is_pulled_and_where_an_arm_is_not_indexable(two_state):
    """K = N: every pull is certain, every term 0; an arm without a Whittle index makes every term -inf
    (as the summed likelihood), never NaN."""
    states, actions = two_state.trajectories.states, np.ones_like(two_state.trajectories.actions)
    full = RMAB(two_state.problem.transitions, 4, two_state.problem.discount)
    data = expert_data(full, Trajectories(states, actions, 2, 4))
    terms = decision_log_likelihood(jnp.asarray(two_state.rewards), data, temperature=TEMPERATURE)
    np.testing.assert_array_equal(terms, 0.0)
    np.testing.assert_array_equal(trajectory_log_likelihood(jnp.asarray(two_state.rewards), data, temperature=TEMPERATURE), 0.0)
    # a NaN index (what the solver returns for a non-indexable arm), through the 2-state tables
    data = expert_data(two_state.problem, two_state.trajectories)
    broken = dataclasses.replace(data, tables=data.tables.at[1].set(jnp.nan))
    for kind in ("bernoulli", "exact_k"):
        terms = np.asarray(decision_log_likelihood(jnp.asarray(two_state.rewards), broken, temperature=TEMPERATURE, kind=kind))
        assert np.all(terms == -np.inf)
        assert np.all(np.asarray(per_trajectory(jnp.asarray(two_state.rewards), broken, TEMPERATURE, kind)) == -np.inf)


def test_impossible_action_is_clamped_not_infinite(two_state):
    """At t = 1e-4 pulling the two lowest-index arms has p ~ exp(-1000), resting the two best 1 - p ~ exp(-1000):
    each of those terms is log(1e-10), not -inf."""
    problem = two_state.problem
    scores = two_state.indices[:, 0]  # every arm in state 0
    worst = np.argsort(scores)[:2]
    ordered = np.sort(scores)
    assert ordered[2] - ordered[1] > 0.01  # the gap across the threshold is > 100 temperatures
    states = np.zeros((3, 6, 4), int)  # the shape of `two_state`: no new compilation
    actions = np.zeros((3, 6, 4), int)
    actions[:, :, worst] = 1
    data = expert_data(problem, Trajectories(states, actions, 2, 2))
    rewards = jnp.asarray(two_state.rewards)
    got = evaluate(rewards, data, 1e-4)
    want = brute_force_bernoulli(two_state.indices, states, actions, 2, 1e-4)
    assert np.isfinite(want).all()
    np.testing.assert_allclose(got["bernoulli"][0], want, rtol=1e-8)
    np.testing.assert_allclose(got["bernoulli"][0], 6 * 4 * np.log(MIN_PROBABILITY), rtol=1e-6)  # 4 wrong per step
    assert np.isfinite(np.asarray(got["bernoulli"][1])).all()
    exact = got["exact_k"][0]  # log-space: finite, of order -gap / t
    assert np.isfinite(np.asarray(exact)).all() and float(exact.max()) < -100
    np.testing.assert_allclose(exact, brute_force_exact_k(two_state.indices, states, actions, 2, 1e-4), rtol=1e-9)


def test_reward_shift_is_not_identified_but_scale_is(two_state):
    """W is unchanged by R_i -> R_i + c_i, so the likelihood is too; with t fixed a scale of R_1 - R_0 is seen."""
    data = expert_data(two_state.problem, two_state.trajectories)
    rewards = two_state.rewards
    shifted = rewards + np.array([[0.3], [-1.0], [2.0], [0.7]])
    for kind in ("bernoulli", "exact_k"):
        base = per_trajectory(jnp.asarray(rewards), data, TEMPERATURE, kind)
        np.testing.assert_allclose(per_trajectory(jnp.asarray(shifted), data, TEMPERATURE, kind), base, rtol=1e-9)
        assert np.abs(per_trajectory(jnp.asarray(2 * rewards), data, TEMPERATURE, kind) - base).max() > 1e-2


# --- M = 2 fast path --------------------------------------------------------------------------------


def test_two_state_tables_equal_general_path(two_state):
    """The (N, 2, 2) tables and the general Whittle solve give the same values and gradients, both kinds.

    The rewards include arms with r1 < r0 (the other table) but none with r1 = r0 (a kink).
    """
    fast = expert_data(two_state.problem, two_state.trajectories)
    assert fast.tables is not None
    general = dataclasses.replace(fast, tables=None)
    rewards = jnp.asarray(two_state.rewards * np.array([[1, 1], [1, -1], [1, 1], [-1, 1]]))  # two arms reversed
    assert (np.diff(np.asarray(rewards), axis=1) < 0).any()
    got_fast, got_general = evaluate(rewards, fast), evaluate(rewards, general)
    for kind in ("bernoulli", "exact_k"):
        np.testing.assert_allclose(got_fast[kind][0], got_general[kind][0], rtol=1e-11)
        np.testing.assert_allclose(got_fast[kind][1], got_general[kind][1], rtol=1e-8, atol=1e-8)


# --- gradient ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "case_name, kind",
    [
        ("two_state", "exact_k"),
        ("two_state_bernoulli", "bernoulli"),
        ("three_state", "bernoulli"),
        ("three_state", "exact_k"),
    ],
)
def test_gradient_matches_finite_differences_of_brute_force(request, case_name, kind):
    """d loglik / d rewards, reverse mode, against central differences (step 1e-6) of the NumPy reference."""
    case = request.getfixturevalue(case_name)
    data = expert_data(case.problem, case.trajectories)
    brute = brute_force_bernoulli if kind == "bernoulli" else brute_force_exact_k
    states, actions = case.trajectories.states, case.trajectories.actions

    def reference_total(rewards):
        indices = np.asarray(indices_of(case.problem.transitions, rewards, case.problem.discount))
        return brute(indices, states, actions, case.problem.budget, TEMPERATURE).sum()

    gradient = evaluate(case.rewards, data)[kind][1]
    want = central_difference(reference_total, case.rewards)
    assert np.abs(want).max() > 1.0  # a gradient worth checking
    np.testing.assert_allclose(gradient, want, rtol=1e-5, atol=1e-5)


def test_temperature_gradient_matches_finite_differences(two_state_bernoulli):
    """d loglik / d temperature (the closed-form gradient of the blocked Bernoulli path) against
    central differences (step 1e-7) of the NumPy reference; rtol 1e-5."""
    case = two_state_bernoulli
    data = expert_data(case.problem, case.trajectories)
    states, actions = case.trajectories.states, case.trajectories.actions

    def reference_total(temperature):
        return brute_force_bernoulli(case.indices, states, actions, case.problem.budget, float(temperature)).sum()

    gradient = jax.grad(lambda t: log_likelihood(jnp.asarray(case.rewards), data, temperature=t))(TEMPERATURE)
    want = central_difference(reference_total, TEMPERATURE, step=1e-7)
    assert abs(want) > 1.0
    np.testing.assert_allclose(gradient, want, rtol=1e-5)


def test_blocked_rows_equal_all_rows_at_once(monkeypatch):
    """With a block smaller than one row the likelihood runs row by row (lax.map); value and gradient
    equal a plain all-rows-at-once autodiff of the same formula (threshold, clip, log-sigmoid) to 1e-12."""
    from bayes_rmab.core import likelihood

    case = make_case(3, 40, 2, 5, exactly_k=False, n_trajectories=2, horizon=3)
    data = expert_data(case.problem, case.trajectories)
    rewards = jnp.asarray(case.rewards)
    bound = float(np.log((1 - MIN_PROBABILITY) / MIN_PROBABILITY))

    def plain(r):
        from bayes_rmab.core.topk import topk_threshold

        scores = likelihood.index_scores(likelihood.arm_indices(r, data), data.states)
        z = jnp.clip((scores - topk_threshold(scores, 5, TEMPERATURE)[..., None]) / TEMPERATURE, -bound, bound)
        return jnp.sum(jnp.where(data.actions > 0, jax.nn.log_sigmoid(z), jax.nn.log_sigmoid(-z)))

    want_value, want_gradient = jax.value_and_grad(plain)(rewards)
    monkeypatch.setattr(likelihood, "_CPU_BLOCK_BYTES", 8)  # less than one row
    monkeypatch.setattr(likelihood, "_CPU_BLOCK_MIN_ROWS", 1)  # so one row per block
    likelihood._trajectory_log_likelihood.clear_cache()
    value, gradient = jax.value_and_grad(lambda r: log_likelihood(r, data, temperature=TEMPERATURE))(rewards)
    likelihood._trajectory_log_likelihood.clear_cache()
    np.testing.assert_allclose(value, want_value, rtol=1e-12)
    np.testing.assert_allclose(gradient, want_gradient, rtol=1e-12, atol=1e-12)


def test_jitted_value_and_gradient_compiles_once(two_state):
    """New rewards, a new temperature and new trajectories of the same shape reuse one compilation.

    A Python counter in the traced function counts traces (a retrace is what a recompilation needs).
    """
    traces = 0

    def loss(rewards, data, temperature):
        nonlocal traces
        traces += 1
        return log_likelihood(rewards, data, temperature=temperature)

    step = jax.jit(jax.value_and_grad(loss))
    first = expert_data(two_state.problem, two_state.trajectories)
    other = make_case(5, 4, 2, 2, exactly_k=True)  # another problem and dataset, the same shapes
    second = expert_data(other.problem, other.trajectories)
    rng = np.random.default_rng(0)
    values = []
    for data in (first, second, first):
        for _ in range(3):
            value, gradient = step(jnp.asarray(rng.uniform(size=(4, 2))), data, rng.uniform(0.03, 0.1))
            values.append(float(value))
            assert np.isfinite(np.asarray(gradient)).all()
    assert np.isfinite(values).all() and len(set(values)) == len(values)  # really new inputs each time
    assert traces == 1
    # the data closed over instead of passed: still one trace for new rewards
    traces = 0
    step_closed = jax.jit(jax.value_and_grad(lambda r: loss(r, first, TEMPERATURE)))
    for _ in range(4):
        step_closed(jnp.asarray(rng.uniform(size=(4, 2))))
    assert traces == 1


# --- errors -----------------------------------------------------------------------------------------


def test_exact_k_with_fewer_than_k_pulls_raises(two_state):
    actions = np.array(two_state.trajectories.actions)
    actions[0, 3] = 0  # step 3 of trajectory 0 pulls nobody
    data = expert_data(two_state.problem, Trajectories(two_state.trajectories.states, actions, 2, 2))
    assert not data.exactly_k
    with pytest.raises(ValueError, match=r"kind='exact_k' needs every step to pull exactly K=2 arms"):
        trajectory_log_likelihood(jnp.asarray(two_state.rewards), data, temperature=TEMPERATURE, kind="exact_k")
    # the Bernoulli kind accepts it
    assert np.isfinite(float(log_likelihood(jnp.asarray(two_state.rewards), data, temperature=TEMPERATURE)))


def test_bad_kind_and_reward_shape_raise(two_state):
    data = expert_data(two_state.problem, two_state.trajectories)
    with pytest.raises(ValueError, match="kind must be one of"):
        trajectory_log_likelihood(jnp.asarray(two_state.rewards), data, temperature=TEMPERATURE, kind="poisson")
    with pytest.raises(ValueError, match=r"rewards must have shape \(N, M\) = \(4, 2\)"):
        trajectory_log_likelihood(jnp.zeros((4, 3)), data, temperature=TEMPERATURE)


# --- NumPyro factor ---------------------------------------------------------------------------------


def test_expert_factor_gives_pointwise_log_likelihood(two_state):
    import numpyro
    import numpyro.distributions as dist
    from numpyro import handlers
    from numpyro.infer.util import log_density, log_likelihood as numpyro_log_likelihood

    data = expert_data(two_state.problem, two_state.trajectories)
    n_trajectories = data.shape[0]

    def model():
        rewards = numpyro.sample("rewards", dist.Normal(0.0, 1.0).expand([4, 2]).to_event(2))
        expert_factor(rewards, data, temperature=TEMPERATURE, kind="exact_k")

    draws = jnp.asarray(np.random.default_rng(1).uniform(size=(5, 4, 2)))
    pointwise = numpyro_log_likelihood(model, {"rewards": draws})["expert_actions"]
    assert pointwise.shape == (5, n_trajectories)
    for draw, row in zip(draws, pointwise):
        np.testing.assert_allclose(row, per_trajectory(draw, data, TEMPERATURE, "exact_k"), rtol=1e-10)

    trace = handlers.trace(handlers.substitute(handlers.seed(model, 0), {"rewards": draws[0]})).get_trace()
    site = trace["expert_actions"]
    assert [frame.name for frame in site["cond_indep_stack"]] == ["trajectory"]
    assert site["fn"].log_prob(site["value"]).shape == (n_trajectories,)
    joint, _ = log_density(model, (), {}, {"rewards": draws[0]})
    prior = dist.Normal(0.0, 1.0).log_prob(draws[0]).sum()
    np.testing.assert_allclose(joint, prior + pointwise[0].sum(), rtol=1e-10)


# --- the likelihood prefers the truth ---------------------------------------------------------------

N_REPLICATES, N_ARMS, BUDGET, N_TRAJECTORIES, HORIZON = 200, 10, 3, 5, 10
Z_THRESHOLD = 3.09  # one-sided normal quantile at 1 - 1e-3


@pytest.fixture(scope="module")
def replicated():
    """One N = 10, M = 2, K = 3 problem; R = 200 datasets of J = 5 trajectories, H = 10 steps each,
    from the independent-Bernoulli expert at the true rewards.

    The datasets are i.i.d. given the problem, so one rollout of R * J trajectories, cut into R groups
    of J, is R replicate datasets, and one vectorised likelihood call evaluates all of them.
    """
    problem_key, reward_key, rollout_key = jax.random.split(jax.random.PRNGKey(11), 3)
    problem = random_rmab(problem_key, N_ARMS, 2, budget=BUDGET, discount=0.9)
    rewards = random_rewards(reward_key, N_ARMS, 2)
    indices = np.asarray(indices_of(problem.transitions, rewards, problem.discount))
    # the indices span 0.0002 .. 0.84 (median 0.07): TEMPERATURE = 0.05 is soft but informative here
    assert 0.1 < np.ptp(indices) < 2
    trajectories = rollout(
        rollout_key, problem, rewards, n_trajectories=N_REPLICATES * N_TRAJECTORIES, horizon=HORIZON,
        temperature=TEMPERATURE, sampling="bernoulli",
    )  # fmt: skip
    return rewards, expert_data(problem, trajectories)


def perturbed(rewards, how):
    difference = rewards[:, 1] - rewards[:, 0]
    if how == "random":  # each arm's r1 - r0 scaled by its own factor in [0.5, 2], reward order kept
        factors = np.exp(np.random.default_rng(3).uniform(np.log(0.5), np.log(2.0), size=len(difference)))
    else:
        factors = np.full(len(difference), float(how))
    return np.stack([rewards[:, 0], rewards[:, 0] + factors * difference], axis=1)


bernoulli_values = jax.jit(lambda rewards, data: trajectory_log_likelihood(rewards, data, temperature=TEMPERATURE))


@pytest.mark.parametrize("how", [0.5, 1.5, "random"])
def test_likelihood_is_higher_at_the_true_rewards(replicated, how):
    """D_r = loglik(true) - loglik(perturbed) over R = 200 replicate datasets; E[D] = KL > 0.

    The perturbation changes the identified quantity (each arm's r1 - r0) with the temperature fixed.
    Test: z = mean(D) / (sd(D) / sqrt(R)) > 3.09.  A likelihood that did not prefer the truth (E[D] <= 0)
    passes with probability < 1e-3 (one-sided, normal approximation, R = 200).  Power, measured with
    this seed: z = 56 (scale 0.5), 28 (scale 1.5), 69 (random scales); the per-replicate effect size
    mean(D) / sd(D) is 2.0 to 4.9, so the expected z is far above 3.09 + 3.09 and a correct
    implementation fails with probability well below 1e-3 whatever the seed.
    """
    rewards, data = replicated
    truth = bernoulli_values(jnp.asarray(rewards), data)
    other = bernoulli_values(jnp.asarray(perturbed(rewards, how)), data)
    differences = np.asarray(truth - other).reshape(N_REPLICATES, N_TRAJECTORIES).sum(axis=1)
    z = differences.mean() / (differences.std(ddof=1) / np.sqrt(N_REPLICATES))
    print(f"perturbation={how}: mean D = {differences.mean():.3f}, sd D = {differences.std(ddof=1):.3f}, z = {z:.1f}")
    assert z > Z_THRESHOLD
