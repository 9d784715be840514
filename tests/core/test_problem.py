"""Validation of `RMAB` and `Trajectories`: every check fires, and its message names what is wrong."""

from __future__ import annotations

import re

import numpy as np
import pytest

from bayes_rmab.core.problem import RMAB, Trajectories


def random_transitions(n_arms=3, n_states=2, seed=0):
    rng = np.random.default_rng(seed)
    transitions = rng.random((n_arms, n_states, 2, n_states)) + 0.1
    return transitions / transitions.sum(-1, keepdims=True)


def valid_trajectories(n_trajectories=2, horizon=4, n_arms=3, n_states=2, budget=1, seed=0):
    """States anywhere in range; each step pulls exactly ``budget`` arms."""
    rng = np.random.default_rng(seed)
    states = rng.integers(0, n_states, size=(n_trajectories, horizon, n_arms))
    actions = np.zeros_like(states)
    for j in range(n_trajectories):
        for h in range(horizon):
            actions[j, h, rng.choice(n_arms, size=budget, replace=False)] = 1
    return states, actions


# --- RMAB -------------------------------------------------------------------------------------------


def test_valid_problem_is_kept():
    transitions = random_transitions()
    problem = RMAB(transitions, 2, 0.9)
    np.testing.assert_array_equal(problem.transitions, transitions)
    assert (problem.n_arms, problem.n_states, problem.budget, problem.discount) == (3, 2, 2, 0.9)
    assert type(problem.budget) is int and type(problem.discount) is float
    assert repr(problem) == "RMAB(N=3, M=2, budget=2, discount=0.9)"


def test_integer_transitions_become_float():
    transitions = np.zeros((1, 2, 2, 2), dtype=np.int64)
    transitions[..., 0] = 1
    problem = RMAB(transitions, 1, 0.5)
    assert np.issubdtype(problem.transitions.dtype, np.floating)


def test_accepts_numpy_scalars_and_whole_float_budget():
    problem = RMAB(random_transitions(), np.int64(2), np.float32(0.5))
    assert problem.budget == 2 and problem.discount == 0.5
    assert RMAB(random_transitions(), 2.0, 0.5).budget == 2


@pytest.mark.parametrize("arm, state, action", [(0, 0, 0), (2, 1, 1), (1, 0, 1)])
def test_row_not_summing_to_one_names_arm_state_action(arm, state, action):
    transitions = random_transitions()
    transitions[arm, state, action] *= 0.5  # still positive and finite, sums to 0.5
    with pytest.raises(
        ValueError,
        match=re.escape(f"transitions[{arm}, {state}, {action}, :] sums to 0.500000, not 1"),
    ):
        RMAB(transitions, 1, 0.9)


def test_row_message_counts_bad_rows():
    transitions = random_transitions()
    transitions[0, 0, 0] *= 2
    transitions[1, 1, 1] *= 2
    with pytest.raises(ValueError, match=r"transitions\[0, 0, 0, :\].*\(2 rows like this\).*distribution"):
        RMAB(transitions, 1, 0.9)


def test_row_within_tolerance_is_accepted():
    transitions = random_transitions()
    transitions[0, 0, 0, 0] += 1e-9
    RMAB(transitions, 1, 0.9)


def test_negative_entry_is_named():
    transitions = random_transitions()
    transitions[1, 0, 1] = [1.25, -0.25]  # the row still sums to 1: only the sign check can catch it
    with pytest.raises(
        ValueError,
        match=re.escape("transitions[1, 0, 1, 1] = -0.25 is negative (1 entries like this)"),
    ):
        RMAB(transitions, 1, 0.9)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_entry_is_named(value):
    transitions = random_transitions()
    transitions[2, 1, 0, 0] = value
    with pytest.raises(ValueError, match=re.escape(f"transitions[2, 1, 0, 0] = {value!r} is not finite")):
        RMAB(transitions, 1, 0.9)


@pytest.mark.parametrize(
    "shape",
    [
        (3, 2, 2),  # missing next_state axis
        (3, 2, 3, 2),  # three actions
        (3, 2, 2, 3),  # next_state axis differs from state axis
        (2, 2, 2, 2, 2),  # an extra axis
        (3, 3, 2, 2),  # more states than next states
    ],
)
def test_wrong_transition_shape(shape):
    with pytest.raises(
        ValueError,
        match=re.escape("transitions must have shape (N, M, 2, M)") + r".*" + re.escape(f"got shape {shape}"),
    ):
        RMAB(np.full(shape, 0.5), 1, 0.9)


def test_too_few_states_or_arms():
    with pytest.raises(ValueError, match="at least 1 arm and 2 states; got N=3, M=1"):
        RMAB(np.ones((3, 1, 2, 1)), 1, 0.9)
    with pytest.raises(ValueError, match="at least 1 arm and 2 states; got N=0, M=2"):
        RMAB(np.ones((0, 2, 2, 2)) / 2, 1, 0.9)


@pytest.mark.parametrize("transitions", [np.full((1, 2, 2, 2), "0.5"), np.full((1, 2, 2, 2), 0.5 + 0j)])
def test_non_real_transitions_are_rejected(transitions):
    with pytest.raises(
        ValueError,
        match=f"transitions must be a real-valued numeric array; got dtype {transitions.dtype}",
    ):
        RMAB(transitions, 1, 0.9)


@pytest.mark.parametrize("budget", [0, -1, 4, 100])
def test_budget_outside_one_to_n(budget):
    with pytest.raises(ValueError, match=f"budget must be between 1 and the number of arms N=3; got {budget}"):
        RMAB(random_transitions(), budget, 0.9)


@pytest.mark.parametrize(
    "budget, shown",
    [
        (1.5, "1.5"),
        (np.float64(2.5), "2.5"),
        (True, "True"),
        ("2", "'2'"),
        (None, "None"),
        (np.nan, "nan"),
        ([1], "[1]"),
    ],
)
def test_non_integer_budget(budget, shown):
    with pytest.raises(ValueError, match=re.escape(f"budget must be an integer number of arms; got {shown}")):
        RMAB(random_transitions(), budget, 0.9)


@pytest.mark.parametrize("discount", [0, 0.0, 1, 1.0, -0.5, 1.5, np.nan, np.inf])
def test_discount_outside_open_unit_interval(discount):
    with pytest.raises(ValueError, match=re.escape(f"discount must lie strictly between 0 and 1; got {discount!r}")):
        RMAB(random_transitions(), 1, discount)


@pytest.mark.parametrize("discount", ["0.9", None, True])
def test_non_numeric_discount(discount):
    with pytest.raises(
        ValueError,
        match=re.escape(f"discount must be a number strictly between 0 and 1; got {discount!r}"),
    ):
        RMAB(random_transitions(), 1, discount)


def test_problem_copies_input_and_is_read_only():
    transitions = random_transitions()
    before = transitions.copy()
    problem = RMAB(transitions, 1, 0.9)
    assert transitions.flags.writeable, "construction must not freeze the caller's array"
    assert not np.shares_memory(problem.transitions, transitions)
    transitions[0, 0, 0] = [1.0, 0.0]  # the caller may go on using its array
    np.testing.assert_array_equal(problem.transitions, before)
    with pytest.raises(ValueError, match="read-only"):
        problem.transitions[0, 0, 0, 0] = 0.3
    with pytest.raises(AttributeError):
        problem.budget = 2


# --- Trajectories -----------------------------------------------------------------------------------


def test_valid_trajectories_are_kept():
    states, actions = valid_trajectories()
    trajectories = Trajectories(states, actions, 2, 1)
    np.testing.assert_array_equal(trajectories.states, states)
    np.testing.assert_array_equal(trajectories.actions, actions)
    assert (trajectories.n_trajectories, trajectories.horizon, trajectories.n_arms) == (2, 4, 3)
    assert repr(trajectories) == "Trajectories(J=2, H=4, N=3)"


def test_bool_and_whole_float_arrays_are_accepted():
    states, actions = valid_trajectories()
    trajectories = Trajectories(states.astype(float), actions.astype(bool), 2, 1)
    assert np.issubdtype(trajectories.states.dtype, np.integer)
    np.testing.assert_array_equal(trajectories.actions, actions)


@pytest.mark.parametrize("shape", [(4, 3), (2, 4, 3, 1), (3,)])
def test_states_not_three_dimensional(shape):
    with pytest.raises(
        ValueError,
        match=re.escape(f"states must have shape (J, H, N) [trajectory, step, arm]; got shape {shape}"),
    ):
        Trajectories(np.zeros(shape, int), np.zeros(shape, int))


@pytest.mark.parametrize("shape", [(2, 4, 2), (2, 3, 3), (1, 4, 3), (2, 4)])
def test_actions_shape_differs_from_states(shape):
    states, _ = valid_trajectories()
    with pytest.raises(
        ValueError,
        match=re.escape(f"actions must have the same shape as states (J, H, N) = (2, 4, 3); got {shape}"),
    ):
        Trajectories(states, np.zeros(shape, int))


def test_empty_trajectories():
    with pytest.raises(ValueError, match=re.escape("trajectories are empty: shape (J, H, N) = (0, 4, 3)")):
        Trajectories(np.zeros((0, 4, 3), int), np.zeros((0, 4, 3), int))


def test_state_above_range_is_named():
    states, actions = valid_trajectories()
    states[1, 2, 0] = 2
    states[0, 3, 2] = 5
    with pytest.raises(ValueError, match=re.escape("states[0, 3, 2] = 5 is outside 0..1 (M=2; 2 entries like this)")):
        Trajectories(states, actions, 2, 1)
    Trajectories(states, actions)  # without n_states the upper end is not known


def test_negative_state_is_named():
    states, actions = valid_trajectories()
    states[1, 0, 1] = -1
    with pytest.raises(ValueError, match=re.escape("states[1, 0, 1] = -1 is negative; states are 0..M-1")):
        Trajectories(states, actions)


@pytest.mark.parametrize("value", [2, -1])
def test_action_not_zero_or_one_is_named(value):
    states, actions = valid_trajectories()
    actions[1, 3, 2] = value
    with pytest.raises(
        ValueError,
        match=re.escape(f"actions[1, 3, 2] = {value}; actions must be 0 (passive) or 1 (pull)"),
    ):
        Trajectories(states, actions)


@pytest.mark.parametrize("name", ["states", "actions"])
def test_fractional_values_are_named(name):
    states, actions = valid_trajectories()
    arrays = {"states": states.astype(float), "actions": actions.astype(float)}
    arrays[name][0, 1, 2] = 0.5
    with pytest.raises(ValueError, match=re.escape(f"{name}[0, 1, 2] = 0.5 is not a whole number")):
        Trajectories(arrays["states"], arrays["actions"])


def test_non_numeric_states():
    states, actions = valid_trajectories()
    with pytest.raises(ValueError, match="states must be an integer array; got dtype <U"):
        Trajectories(states.astype(str), actions)


def test_huge_state_is_not_wrapped_into_range():
    """A 64-bit value that a silent int32 cast would wrap to 0."""
    states, actions = valid_trajectories()
    states[0, 0, 0] = 2**32
    with pytest.raises(ValueError, match=re.escape("states[0, 0, 0] = 4294967296 does not fit in a 32-bit integer")):
        Trajectories(states, actions, 2)


def test_step_over_budget_is_an_error():
    states, actions = valid_trajectories(budget=1)
    actions[1, 2] = [1, 1, 0]
    with pytest.raises(
        ValueError,
        match=re.escape("trajectory 1, step 2 pulls 2 arms, more than the budget K=1 (1 steps like this)")
        + ".*allow_over_budget=True",
    ):
        Trajectories(states, actions, 2, 1)


def test_allow_over_budget_accepts_such_steps():
    states, actions = valid_trajectories(budget=1)
    actions[1, 2] = [1, 1, 1]
    trajectories = Trajectories(states, actions, 2, 1, allow_over_budget=True)
    assert trajectories.actions[1, 2].sum() == 3
    assert trajectories.allow_over_budget


def test_fewer_pulls_than_budget_is_fine():
    states, actions = valid_trajectories(budget=1)
    actions[0, 0] = 0
    Trajectories(states, actions, 2, 2)


def test_for_problem_checks_arm_count():
    problem = RMAB(random_transitions(n_arms=3), 1, 0.9)
    states, actions = valid_trajectories(n_arms=4, budget=1)
    with pytest.raises(
        ValueError,
        match=re.escape("trajectories have N=4 arms") + r".*" + re.escape("but the problem has N=3"),
    ):
        Trajectories.for_problem(problem, states, actions)


def test_for_problem_reports_arm_count_before_budget():
    """With the wrong arm count, a budget message would point at the wrong problem."""
    problem = RMAB(random_transitions(n_arms=3), 1, 0.9)
    states, actions = valid_trajectories(n_arms=5, budget=2)
    with pytest.raises(ValueError, match="trajectories have N=5 arms"):
        Trajectories.for_problem(problem, states, actions)


def test_for_problem_checks_states_and_budget():
    problem = RMAB(random_transitions(n_arms=3, n_states=2), 1, 0.9)
    states, actions = valid_trajectories(n_arms=3, budget=1)
    trajectories = Trajectories.for_problem(problem, states, actions)
    assert (trajectories.n_states, trajectories.budget) == (2, 1)
    high = states.copy()
    high[0, 0, 0] = 2
    with pytest.raises(ValueError, match=re.escape("states[0, 0, 0] = 2 is outside 0..1")):
        Trajectories.for_problem(problem, high, actions)
    over = actions.copy()
    over[0, 0] = 1
    with pytest.raises(ValueError, match="more than the budget K=1"):
        Trajectories.for_problem(problem, states, over)
    assert Trajectories.for_problem(problem, states, over, allow_over_budget=True).allow_over_budget


def test_check_against_a_problem():
    states, actions = valid_trajectories(n_arms=3, n_states=3, budget=2)
    trajectories = Trajectories(states, actions)
    with pytest.raises(ValueError, match="trajectories have N=3 arms"):
        trajectories.check_against(RMAB(random_transitions(n_arms=2, n_states=3), 1, 0.9))
    with pytest.raises(ValueError, match="outside 0..1"):
        trajectories.check_against(RMAB(random_transitions(n_arms=3, n_states=2), 2, 0.9))
    with pytest.raises(ValueError, match="more than the budget K=1"):
        trajectories.check_against(RMAB(random_transitions(n_arms=3, n_states=3), 1, 0.9))
    trajectories.check_against(RMAB(random_transitions(n_arms=3, n_states=3), 2, 0.9))


@pytest.mark.parametrize("dtype", [np.int32, np.int64, bool])
def test_trajectories_copy_inputs_and_are_read_only(dtype):
    states, actions = valid_trajectories()
    states, actions = states.astype(dtype if dtype is not bool else np.int32), actions.astype(dtype)
    states_before, actions_before = states.copy(), actions.copy()
    trajectories = Trajectories(states, actions, 2, 1)
    assert states.flags.writeable and actions.flags.writeable
    assert not np.shares_memory(trajectories.states, states)
    assert not np.shares_memory(trajectories.actions, actions)
    states[...] = 0
    actions[...] = 0
    np.testing.assert_array_equal(trajectories.states, states_before)
    np.testing.assert_array_equal(trajectories.actions, actions_before.astype(int))
    for array in (trajectories.states, trajectories.actions):
        with pytest.raises(ValueError, match="read-only"):
            array[0, 0, 0] = 1
    with pytest.raises(AttributeError):
        trajectories.states = states
