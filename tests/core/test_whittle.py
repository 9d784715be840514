"""Exact Whittle indices (`bayes_rmab.core.whittle`) against independent references.

* values: the brute-force bisection of `tests/reference.py` (an exact policy-iteration MDP solve per
  step), within 1e-8 in float64, for M in {2, 3, 5, 10} and gamma in {0.5, 0.9, 0.99};
* derivatives: central finite differences, of the library itself (raw and row-preserving directions)
  and of the reference (row-preserving directions only);
* the facts the solver rests on: shift invariance, positive homogeneity, the bound
  ``|W| <= gamma span(R) / (1 - gamma)``, the 2-state tables, detection of a non-indexable arm.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference

from bayes_rmab.core.whittle import (
    non_indexable_arms,
    two_state_indices,
    two_state_tables,
    whittle,
    whittle_indices,
)

STATES = [2, 3, 5, 10]
DISCOUNTS = [0.5, 0.9, 0.99]
CASES = [(m, g) for m in STATES for g in DISCOUNTS]


def make_arms(n_states: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Nine arms of mixed kinds: transitions (9, M, 2, M), rewards (9, M).

    Dense and sparse random arms, arms in the style of the seed paper (rewards increasing in the
    state, pulling moves mass up), one with rewards of scale 50, and a strong-effect arm (pulling lifts
    to the top state, resting drops to the bottom) whose indices are large.  All 12 (M, gamma) sets
    were checked indexable with `reference.indexability_violation` when the seeds were chosen; the
    tests re-check this with a coarser grid.
    """
    rng = np.random.default_rng(seed)
    dense = rng.dirichlet(np.ones(n_states), size=(3, n_states, 2))
    sparse = rng.dirichlet(np.full(n_states, 0.3), size=(2, n_states, 2))
    base = rng.dirichlet(np.ones(n_states), size=(3, n_states))
    up = np.roll(np.eye(n_states), 1, axis=1)
    up[-1] = np.eye(n_states)[-1]
    mix = rng.uniform(0.2, 0.8, size=(3, n_states, 1))
    seedlike = np.stack([base, (1 - mix) * base + mix * up[None]], axis=2)
    strong = np.empty((1, n_states, 2, n_states))
    strong[0, :, 0] = 0.85 * np.eye(n_states)[0] + 0.15 * rng.dirichlet(np.ones(n_states), size=n_states)
    strong[0, :, 1] = 0.85 * np.eye(n_states)[-1] + 0.15 * rng.dirichlet(np.ones(n_states), size=n_states)
    transitions = np.concatenate([dense, sparse, seedlike, strong])
    rewards = np.concatenate(
        [
            rng.uniform(size=(3, n_states)),
            3 * rng.normal(size=(2, n_states)),
            np.sort(rng.uniform(size=(2, n_states)), axis=1),
            50 * np.sort(rng.uniform(size=(1, n_states)), axis=1),
            np.linspace(0.0, 10.0, n_states)[None],
        ]
    )
    return transitions, rewards


@functools.lru_cache(maxsize=None)
def case(n_states: int, discount: float):
    """(transitions, rewards, reference indices) of one (M, gamma) set, computed once per session."""
    transitions, rewards = make_arms(n_states, 1000 * n_states + int(100 * discount))
    want = reference.brute_force_whittle(transitions, rewards, discount)
    return transitions, rewards, want


def bound(rewards, discount):
    """``gamma span(R_i) / (1 - gamma)`` per arm: (N, M) -> (N, 1)."""
    rewards = np.asarray(rewards)
    return discount * (rewards.max(1, keepdims=True) - rewards.min(1, keepdims=True)) / (1 - discount)


def tangent(rng, transitions_shape):
    """A random direction of transitions that keeps every row summing to 1 (entries sum to 0 per row)."""
    direction = rng.normal(size=transitions_shape)
    return direction - direction.mean(-1, keepdims=True)


# --- the reference itself -------------------------------------------------------------------------


def test_reference_index_is_an_indifference_point():
    """At the bisection index of state u, resting and pulling u are equally good (to round-off)."""
    transitions, rewards, want = case(5, 0.9)
    for arm in range(3):
        for state in range(5):
            _, q = reference.solve_subsidised_mdp(transitions[arm], rewards[arm], 0.9, want[arm, state])
            assert abs(q[state, 0] - q[state, 1]) < 1e-9


@pytest.mark.parametrize("n_states, discount", CASES)
def test_reference_arms_are_indexable(n_states, discount):
    """The bisection reference is meaningful only for indexable arms; the grid check says they are."""
    transitions, rewards, _ = case(n_states, discount)
    for p, r in zip(transitions, rewards):
        assert reference.is_indexable(p, r, discount, grid=60)


# --- values -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_states, discount", CASES)
def test_indices_match_brute_force(n_states, discount):
    """float64 indices equal the bisection reference within 1e-8, including indices beyond [-2, 2]."""
    transitions, rewards, want = case(n_states, discount)
    assert np.abs(want).max() > 2, "the set must contain indices that a [-2, 2] bracket would clip"
    result = whittle(transitions, rewards, discount)
    assert result.indices.dtype == jnp.float64
    assert result.indices.shape == rewards.shape and result.indexable.shape == rewards.shape[:1]
    assert bool(jnp.all(result.indexable))
    np.testing.assert_allclose(result.indices, want, rtol=0, atol=1e-8)
    np.testing.assert_allclose(whittle_indices(transitions, rewards, discount), want, rtol=0, atol=1e-8)


@pytest.mark.parametrize("n_states", STATES)
@pytest.mark.parametrize("discount", DISCOUNTS)
def test_bound_holds_on_many_random_arms(n_states, discount):
    """``|W| <= gamma span(R) / (1 - gamma)`` on 900 random arms, dense, sparse and near-deterministic."""
    rng = np.random.default_rng(n_states)
    concentrations = np.repeat([1.0, 0.3, 0.05], 300)[:, None, None, None]
    draws = rng.gamma(np.broadcast_to(concentrations, (900, n_states, 2, n_states)))
    transitions = (draws + 1e-12) / (draws + 1e-12).sum(-1, keepdims=True)
    rewards = rng.normal(size=(900, n_states)) * rng.exponential(3.0, size=(900, 1))
    result = whittle(transitions, rewards, discount)
    indexable = np.asarray(result.indexable)
    assert indexable.mean() > 0.9
    indices = np.asarray(result.indices)[indexable]
    limit = bound(rewards, discount)[indexable]
    assert np.all(np.abs(indices) <= limit * (1 + 1e-9) + 1e-12)


def test_large_batches_match_small_batches():
    """Past 512 arms the CPU path works in padded blocks; every arm's indices are unchanged by it."""
    transitions, rewards, want = case(3, 0.9)
    copies = 70  # 630 arms: one full block and a padded one
    result = whittle(np.tile(transitions, (copies, 1, 1, 1)), np.tile(rewards, (copies, 1)), 0.9)
    assert result.indices.shape == (copies * rewards.shape[0], 3) and bool(jnp.all(result.indexable))
    np.testing.assert_allclose(result.indices, np.tile(want, (copies, 1)), rtol=0, atol=1e-8)


@pytest.mark.parametrize("n_states", STATES)
def test_shift_invariance_and_positive_homogeneity(n_states):
    """W(R + c) = W(R) per arm, and W(a R) = a W(R) for a > 0."""
    transitions, rewards, _ = case(n_states, 0.9)
    rng = np.random.default_rng(0)
    base = np.asarray(whittle_indices(transitions, rewards, 0.9))
    shift = rng.normal(scale=10.0, size=(rewards.shape[0], 1))
    np.testing.assert_allclose(whittle_indices(transitions, rewards + shift, 0.9), base, rtol=0, atol=1e-9)
    for scale in [0.01, 0.3, 7.0, 150.0]:
        np.testing.assert_allclose(
            whittle_indices(transitions, scale * rewards, 0.9), scale * base, rtol=1e-10, atol=1e-12 * scale
        )


# --- non-indexable arms ------------------------------------------------------------------------------

# Found by random search (M = 3, rows Dirichlet(0.2), rewards uniform on [0, 1], gamma = 0.9): the
# library flagged 824 of 200,000 arms, every one of 150 that were re-checked was confirmed non-indexable
# by `reference.indexability_violation`, and markovianbandit-pkg 0.4 flagged exactly the same arms on a
# second sample of 100,000.  This is the arm with the largest violation, rounded to two decimals and
# re-checked: the passive set shrinks by 0.28 value units (state 1 is strictly passive at a lower subsidy
# and strictly active at a higher one).  The test re-checks it with the reference.
NON_INDEXABLE_TRANSITIONS = np.array(
    [
        [[0.66, 0.25, 0.09], [0.97, 0.03, 0.00]],
        [[0.92, 0.00, 0.08], [0.02, 0.02, 0.96]],
        [[0.00, 0.01, 0.99], [0.00, 0.99, 0.01]],
    ]
)
NON_INDEXABLE_REWARDS = np.array([0.81, 0.17, 0.82])
NON_INDEXABLE_DISCOUNT = 0.9


def test_reference_confirms_the_non_indexable_arm():
    violation = reference.indexability_violation(NON_INDEXABLE_TRANSITIONS, NON_INDEXABLE_REWARDS, 0.9)
    assert violation > 0.2


def batch_with_non_indexable_arm(dtype=np.float64):
    """The non-indexable arm at position 2 among the indexable M = 3 arms of `case(3, 0.9)`."""
    transitions, rewards, want = case(3, NON_INDEXABLE_DISCOUNT)
    transitions = np.concatenate([transitions[:2], NON_INDEXABLE_TRANSITIONS[None], transitions[2:]])
    rewards = np.concatenate([rewards[:2], NON_INDEXABLE_REWARDS[None], rewards[2:]])
    return transitions.astype(dtype), rewards.astype(dtype), want


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_non_indexable_arm_is_reported_and_others_unaffected(dtype):
    transitions, rewards, want = batch_with_non_indexable_arm(dtype)
    result = whittle(transitions, rewards, NON_INDEXABLE_DISCOUNT)
    expected_indexable = np.ones(rewards.shape[0], bool)
    expected_indexable[2] = False
    np.testing.assert_array_equal(result.indexable, expected_indexable)
    assert np.all(np.isnan(result.indices[2]))
    np.testing.assert_array_equal(non_indexable_arms(transitions, rewards, NON_INDEXABLE_DISCOUNT), [2])
    others = np.delete(np.arange(rewards.shape[0]), 2)
    alone = whittle_indices(transitions[others], rewards[others], NON_INDEXABLE_DISCOUNT)
    np.testing.assert_allclose(result.indices[others], alone, rtol=0, atol=1e-12 if dtype == np.float64 else 1e-6)
    if dtype == np.float64:
        np.testing.assert_allclose(result.indices[others], want, rtol=0, atol=1e-8)


def test_gradients_of_indexable_arms_unaffected_by_a_non_indexable_neighbour():
    """Masking out the NaN row leaves finite gradients, equal to those of the indexable arms alone."""
    transitions, rewards, _ = batch_with_non_indexable_arm()
    others = np.delete(np.arange(rewards.shape[0]), 2)

    def masked_total(r):
        result = whittle(transitions, r, NON_INDEXABLE_DISCOUNT)
        return jnp.sum(jnp.where(result.indexable[:, None], result.indices, 0.0))

    gradient = jax.grad(masked_total)(jnp.asarray(rewards))
    assert bool(jnp.all(jnp.isfinite(gradient)))
    np.testing.assert_array_equal(gradient[2], 0.0)
    alone = jax.grad(lambda r: jnp.sum(whittle_indices(transitions[others], r, 0.9)))(jnp.asarray(rewards[others]))
    np.testing.assert_allclose(gradient[others], alone, rtol=0, atol=1e-12)


# --- derivatives -------------------------------------------------------------------------------------


def central_difference(function, point, direction, step):
    return (function(point + step * direction) - function(point - step * direction)) / (2 * step)


@pytest.mark.parametrize("n_states, discount", CASES)
def test_gradients_match_finite_differences(n_states, discount):
    """Reverse-mode gradients of ``sum(weights * W)`` against central differences of the library.

    Checked as directional derivatives ``<grad, d>``, tolerance ``1e-5 * (1 + |fd|)`` in float64.
    Rewards: random directions, step 1e-6.  Transitions: a raw random direction (W is defined by the
    same linear equations for any matrix, and the library returns that raw partial derivative), step
    1e-7 because raw derivatives reach ~1e3 at gamma = 0.99 and a larger step can swap the order of
    two nearly tied indices (a kink); and a row-preserving direction (rows keep summing to 1), step 1e-6.
    """
    transitions, rewards, _ = case(n_states, discount)
    rng = np.random.default_rng(n_states)
    weights = rng.normal(size=rewards.shape)

    def total(p, r):
        return jnp.sum(weights * whittle_indices(p, r, discount))

    grad_transitions, grad_rewards = jax.grad(total, argnums=(0, 1))(transitions, rewards)
    assert grad_transitions.shape == transitions.shape and grad_rewards.shape == rewards.shape
    for _ in range(3):
        direction = rng.normal(size=rewards.shape)
        fd = central_difference(lambda r: float(total(transitions, r)), rewards, direction, 1e-6)
        assert abs(float(jnp.sum(grad_rewards * direction)) - fd) <= 1e-5 * (1 + abs(fd))
    for direction, step in [(rng.normal(size=transitions.shape), 1e-7), (tangent(rng, transitions.shape), 1e-6)]:
        fd = central_difference(lambda p: float(total(p, rewards)), transitions, direction, step)
        assert abs(float(jnp.sum(grad_transitions * direction)) - fd) <= 1e-5 * (1 + abs(fd))


@pytest.mark.parametrize("n_states, discount", [(3, 0.5), (3, 0.9), (5, 0.9)])
def test_gradients_match_finite_differences_of_the_reference(n_states, discount):
    """Directional derivatives for one arm against central differences of the bisection reference.

    The reference is run to a bracket of 1e-14 (relative); step 1e-5; tolerance ``1e-6 * (1 + |fd|)``.
    Transition directions keep rows summing to 1, so every perturbed arm is a genuine Markov chain.
    """
    transitions, rewards, _ = case(n_states, discount)
    rng = np.random.default_rng(1)
    weights = np.zeros(rewards.shape)
    weights[0] = rng.normal(size=n_states)  # arm 0 only: the reference is slow
    grad_transitions, grad_rewards = jax.grad(
        lambda p, r: jnp.sum(weights * whittle_indices(p, r, discount)), argnums=(0, 1)
    )(transitions, rewards)

    def reference_total(p, r):
        return float(np.sum(weights[0] * reference.brute_force_arm(p, r, discount, tolerance=1e-14)))

    step = 1e-5
    direction = rng.normal(size=n_states)
    fd = central_difference(lambda r: reference_total(transitions[0], r), rewards[0], direction, step)
    assert abs(float(jnp.sum(grad_rewards[0] * direction)) - fd) <= 1e-6 * (1 + abs(fd))
    direction = 0.1 * tangent(rng, transitions.shape[1:])
    fd = central_difference(lambda p: reference_total(p, rewards[0]), transitions[0], direction, step)
    assert abs(float(jnp.sum(grad_transitions[0] * direction)) - fd) <= 1e-6 * (1 + abs(fd))


@pytest.mark.parametrize("n_states", [3])
def test_forward_mode_matches_reverse_mode(n_states):
    """jax.jvp works through the solver and agrees with jax.grad."""
    transitions, rewards, _ = case(n_states, 0.9)
    rng = np.random.default_rng(2)
    weights = rng.normal(size=rewards.shape)
    d_transitions, d_rewards = tangent(rng, transitions.shape), rng.normal(size=rewards.shape)

    def total(p, r):
        return jnp.sum(weights * whittle_indices(p, r, 0.9))

    value, derivative = jax.jvp(total, (jnp.asarray(transitions), jnp.asarray(rewards)), (d_transitions, d_rewards))
    grad_transitions, grad_rewards = jax.grad(total, argnums=(0, 1))(transitions, rewards)
    np.testing.assert_allclose(value, total(transitions, rewards), rtol=1e-12)
    expected = jnp.sum(grad_transitions * d_transitions) + jnp.sum(grad_rewards * d_rewards)
    np.testing.assert_allclose(derivative, expected, rtol=1e-9, atol=1e-9)
    jacobian = jax.jacfwd(lambda r: whittle_indices(transitions, r, 0.9))(rewards)
    assert jacobian.shape == rewards.shape * 2 and bool(jnp.all(jnp.isfinite(jacobian)))


# --- two states ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("discount", DISCOUNTS)
def test_two_state_tables_equal_general_solver(discount):
    """W(R) = (r1 - r0)+ W(0, 1) + (r0 - r1)+ W(1, 0), for rewards increasing, decreasing and flat."""
    transitions, rewards, want = case(2, discount)
    tables = two_state_tables(transitions, discount)
    assert tables.indices.shape == (rewards.shape[0], 2, 2) and bool(jnp.all(tables.indexable))
    np.testing.assert_allclose(two_state_indices(tables.indices, rewards), want, rtol=0, atol=1e-8)
    rng = np.random.default_rng(3)
    variants = [rewards[:, ::-1], 5 * rng.normal(size=rewards.shape), rng.normal(size=rewards.shape)]
    variants[2][:3, 1] = variants[2][:3, 0]  # flat rewards: every index is 0
    for r in variants:
        np.testing.assert_allclose(
            two_state_indices(tables.indices, r), whittle_indices(transitions, r, discount), rtol=1e-10, atol=1e-10
        )
    everything = np.concatenate([rewards, *variants])
    assert np.any(everything[:, 1] < everything[:, 0]) and np.any(everything[:, 1] > everything[:, 0])

    r = variants[1]  # no ties, so both sides are differentiable
    grad_tables = jax.grad(lambda r: jnp.sum(two_state_indices(tables.indices, r)))(r)
    grad_solver = jax.grad(lambda r: jnp.sum(whittle_indices(transitions, r, discount)))(r)
    np.testing.assert_allclose(grad_tables, grad_solver, rtol=1e-9, atol=1e-9)


# --- dtypes, jit, errors -------------------------------------------------------------------------------


@pytest.mark.parametrize("n_states, discount", CASES)
def test_float32_inputs(n_states, discount):
    """float32 in, float32 out, within ``1e-5 (1 + |W|) / (1 - gamma)`` of the float64 indices.

    The conditioning of ``I - gamma P`` grows like ``1 / (1 - gamma)``; the constant leaves a margin of
    about 8 over the worst case measured on these arms (1.2e-6).  Arms with nearly absorbing states
    are worse conditioned still: on sparse random arms at gamma = 0.99 the relative error reached 1e-3.
    """
    transitions, rewards, want = case(n_states, discount)
    result = whittle(transitions.astype(np.float32), rewards.astype(np.float32), discount)
    assert result.indices.dtype == jnp.float32
    assert bool(jnp.all(result.indexable))
    tolerance = 1e-5 * (1 + np.abs(want)) / (1 - discount)
    assert np.all(np.abs(np.asarray(result.indices, np.float64) - want) <= tolerance)


def test_jit_compiles_once_for_new_rewards():
    """A jitted caller traces the solver once; new rewards (and a new discount) reuse the compilation."""
    transitions, rewards, want = case(2, 0.9)
    traces = []

    @jax.jit
    def indices(p, r, discount):
        traces.append(None)  # runs only while tracing
        return whittle_indices(p, r, discount)

    rng = np.random.default_rng(4)
    for _ in range(3):
        new_rewards = rng.normal(size=rewards.shape)
        indices(transitions, new_rewards, 0.9).block_until_ready()
    np.testing.assert_allclose(indices(transitions, rewards, 0.9), want, rtol=0, atol=1e-8)
    indices(transitions, rewards, 0.5).block_until_ready()
    assert len(traces) == 1
    assert indices._cache_size() == 1

    # a fresh function: jit caches are shared by every jax.jit(whittle_indices) in the process
    direct = jax.jit(lambda p, r, discount: whittle_indices(p, r, discount))
    for _ in range(3):
        direct(transitions, rng.normal(size=rewards.shape), 0.9).block_until_ready()
    assert direct._cache_size() == 1


def test_shape_errors_name_the_problem():
    transitions, rewards, _ = case(3, 0.9)
    with pytest.raises(ValueError, match=r"\(N, M, 2, M\)"):
        whittle(transitions[:, :, :1], rewards, 0.9)
    with pytest.raises(ValueError, match="rewards must have shape"):
        whittle(transitions, rewards[:, :2], 0.9)
