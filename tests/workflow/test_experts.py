"""Expert trajectories: edited real weeks and ideal engagement patterns."""

import json

import numpy as np
import pytest

from bayes_rmab.workflow.experts import edit_weeks, ideal_patterns
from bayes_rmab.workflow.ingest import CallLogs
from bayes_rmab.core.problem import RMAB


def _logs(seed=0, weeks=200, n_low=20, n_high=40, budget=10):
    """K calls a week, uniformly at random over the cohort; states at random (1 in 3 non-adherent)."""
    rng = np.random.default_rng(seed)
    n = n_low + n_high
    calls = np.zeros((weeks, n), np.int64)
    for t in range(weeks):
        calls[t, rng.choice(n, budget, replace=False)] = 1
    return CallLogs(
        arm_ids=np.array([f"B{i}" for i in range(n)]),
        weeks=np.arange(1, weeks + 1),
        states=(rng.random((weeks, n)) > 1 / 3).astype(np.int64),
        calls=calls,
        risk_groups=np.array(["low"] * n_low + ["high"] * n_high),
        n_states=2,
        budget=budget,
    )


@pytest.fixture(scope="module")
def logs():
    return _logs()


def test_edit_keeps_calls_per_week_and_states(logs):
    edited = edit_weeks(logs, rate=0.5, key=1).trajectories
    assert edited.states.shape == (1, 200, 60) and edited.budget == 10
    np.testing.assert_array_equal(edited.actions[0].sum(1), logs.calls.sum(1))
    np.testing.assert_array_equal(edited.states[0], logs.states)
    low = logs.risk_groups == "low"
    # calls only leave low-risk beneficiaries and only reach high-risk ones who had none
    assert np.all(edited.actions[0][:, low] <= logs.calls[:, low])
    assert np.all(edited.actions[0][:, ~low] >= logs.calls[:, ~low])


def test_edit_moves_the_right_fraction(logs):
    """No move is blocked here (40 high-risk arms, at most 10 calls a week), so the number moved is
    Binomial(E, rate) over the E eligible calls; it lies within 4.5 standard deviations of E * rate,
    which fails with probability < 1e-5 when the code is right."""
    for rate in (0.25, 0.8):
        result = edit_weeks(logs, rate=rate, key=2)
        attrs = result.attrs
        eligible = int(logs.calls[:, logs.risk_groups == "low"].sum())
        assert attrs["expert_calls_eligible"] == eligible and attrs["expert_calls_blocked"] == 0
        moved = int((logs.calls - result.trajectories.actions[0] == 1).sum())
        assert moved == attrs["expert_calls_moved"]
        assert abs(moved - rate * eligible) < 4.5 * np.sqrt(eligible * rate * (1 - rate))
    assert edit_weeks(logs, rate=0.0, key=2).attrs["expert_calls_moved"] == 0
    everything = edit_weeks(logs, rate=1.0, key=2)
    assert everything.trajectories.actions[0][:, logs.risk_groups == "low"].sum() == 0


def test_edit_prefers_non_adherent_receivers(logs):
    result = edit_weeks(logs, rate=1.0, key=3)
    gained = (result.trajectories.actions[0] - logs.calls) == 1  # (T, N)
    high = logs.risk_groups == "high"
    for t in range(logs.calls.shape[0]):
        free_non_adherent = int((high & (logs.calls[t] == 0) & (logs.states[t] == 0)).sum())
        receivers = logs.states[t, gained[t]]
        # receivers are state 0 until none of those is left
        assert (receivers == 0).sum() == min(free_non_adherent, gained[t].sum())
    anyone = edit_weeks(logs, rate=1.0, prefer_state=None, key=3)
    assert anyone.attrs["expert_prefer_state"] == "none"


def test_edit_blocks_when_no_receiver_is_free():
    tight = _logs(weeks=5, n_low=8, n_high=2, budget=8)
    result = edit_weeks(tight, rate=1.0, key=0)
    np.testing.assert_array_equal(result.trajectories.actions[0].sum(1), tight.calls.sum(1))
    attrs = result.attrs
    assert attrs["expert_calls_moved"] + attrs["expert_calls_blocked"] == attrs["expert_calls_eligible"]
    assert attrs["expert_calls_blocked"] > 0


def test_edit_is_reproducible_by_seed(logs):
    a, b, c = (edit_weeks(logs, key=k).trajectories.actions for k in (5, 5, 6))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_edit_segments_and_errors(logs):
    segmented = edit_weeks(logs, key=1, segment_weeks=50).trajectories
    assert segmented.states.shape == (4, 50, 60)
    np.testing.assert_array_equal(segmented.actions.reshape(200, 60), edit_weeks(logs, key=1).trajectories.actions[0])
    with pytest.raises(ValueError, match="multiple of segment_weeks"):
        edit_weeks(logs, key=1, segment_weeks=30)
    with pytest.raises(ValueError, match="'medium' is not a risk group"):
        edit_weeks(logs, key=1, move_to="medium")
    with pytest.raises(ValueError, match="rate"):
        edit_weeks(logs, key=1, rate=1.5)


def _problem(n=12, budget=3):
    rng = np.random.default_rng(0)
    to_adherent = rng.uniform(0.1, 0.9, (n, 2, 2))
    to_adherent[:, :, 1] = np.maximum(to_adherent[:, :, 1], to_adherent[:, :, 0])
    return RMAB(np.stack([1 - to_adherent, to_adherent], -1), budget, 0.9)


PATTERNS = {"high": [1.0, 0.2], "medium": [0.6, 0.1], "low": [0.3, 0.0]}
GROUPS = np.array(["low"] * 4 + ["medium"] * 4 + ["high"] * 4)


def test_ideal_patterns_calls_the_highest_priorities():
    result = ideal_patterns(_problem(), GROUPS, patterns=PATTERNS, weeks=30, n_trajectories=3, key=0)
    states, actions = result.trajectories.states, result.trajectories.actions
    assert states.shape == (3, 30, 12)
    assert np.all(actions.sum(-1) == 3)
    table = {g: np.array(p) for g, p in PATTERNS.items()}
    priority = np.array([[table[g][s] for g, s in zip(GROUPS, row)] for row in states.reshape(-1, 12)])
    called, chosen = priority, actions.reshape(-1, 12) == 1
    lowest_called = np.where(chosen, called, np.inf).min(1)
    highest_left = np.where(chosen, -np.inf, called).max(1)
    assert np.all(lowest_called >= highest_left)
    assert result.attrs["expert_method"] == "ideal_patterns"
    assert json.loads(result.attrs["expert_patterns"]) == PATTERNS


def test_ideal_patterns_follow_the_transitions():
    # a call makes the arm adherent next week for sure, no call makes it non-adherent for sure
    transitions = np.zeros((6, 2, 2, 2))
    transitions[:, :, 1, 1] = 1.0
    transitions[:, :, 0, 0] = 1.0
    problem = RMAB(transitions, 2, 0.9)
    groups = np.array(["a"] * 3 + ["b"] * 3)
    result = ideal_patterns(problem, groups, patterns={"a": [1, 0], "b": [0.5, 0]}, weeks=20, key=1)
    states, actions = result.trajectories.states[0], result.trajectories.actions[0]
    np.testing.assert_array_equal(states[1:], actions[:-1])


def test_ideal_patterns_reproducible_and_checked():
    problem = _problem()
    a, b, c = (ideal_patterns(problem, GROUPS, patterns=PATTERNS, weeks=10, key=k) for k in (7, 7, 8))
    np.testing.assert_array_equal(a.trajectories.states, b.trajectories.states)
    np.testing.assert_array_equal(a.trajectories.actions, b.trajectories.actions)
    assert a.attrs == b.attrs and a.attrs["expert_seed"] == 7
    assert not np.array_equal(a.trajectories.actions, c.trajectories.actions)
    with pytest.raises(ValueError, match="no entry for risk groups \\['medium'\\]"):
        ideal_patterns(problem, GROUPS, patterns={"high": [1, 0], "low": [0, 0]}, weeks=3, key=0)
    with pytest.raises(ValueError, match="2 finite numbers"):
        ideal_patterns(problem, GROUPS, patterns={**PATTERNS, "low": [1]}, weeks=3, key=0)


def test_jax_keys_are_accepted_and_recorded(logs):
    import jax

    result = edit_weeks(logs, key=jax.random.key(3))
    again = edit_weeks(logs, key=jax.random.key(3))
    np.testing.assert_array_equal(result.trajectories.actions, again.trajectories.actions)
    assert result.attrs["expert_seed"].startswith("jax key")
