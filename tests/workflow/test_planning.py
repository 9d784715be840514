"""Call planning from posterior draws, against a NumPy loop over draws."""

import jax
import numpy as np
import pytest

import bayes_rmab as br
from bayes_rmab.workflow.planning import plan_calls
from reference import brute_force_whittle


@pytest.fixture(scope="module")
def setting():
    problem = br.random_rmab(jax.random.key(3), 6, 2, budget=2, discount=0.9)
    truth = br.random_rewards(jax.random.key(4), 6, 2)
    rng = np.random.default_rng(0)
    draws = truth[None] + 0.3 * rng.normal(size=(40, 6, 2))
    states = np.array([0, 1, 0, 1, 1, 0])
    return problem, draws, states


def test_probabilities_match_a_loop_over_draws(setting):
    problem, draws, states = setting
    plan = plan_calls(problem, draws, states, arm_ids=[f"B{i}" for i in range(6)])
    counts = np.zeros(6)
    scores = []
    for rewards in draws:
        index = brute_force_whittle(problem.transitions, rewards, 0.9)[np.arange(6), states]
        scores.append(index)
        counts[np.argsort(-index, kind="stable")[:2]] += 1
    scores = np.array(scores)
    np.testing.assert_allclose(plan.probability, counts / len(draws), atol=0)
    np.testing.assert_allclose(plan.index_mean, scores.mean(0), atol=1e-8)
    np.testing.assert_allclose(plan.index_interval, np.quantile(scores, [0.05, 0.95], axis=0).T, atol=1e-8)
    assert plan.called.sum() == 2
    # the plan calls the beneficiaries most often in the top K
    assert plan.probability[plan.called].min() >= plan.probability[~plan.called].max()
    table = plan.table
    assert list(table["call"])[:2] == [True, True] and table["call"].sum() == 2
    assert set(table["id"]) == {f"B{i}" for i in range(6)}


def test_each_draws_transitions_give_its_brute_force_indices(setting):
    """With each draw's own transitions, 2-state arms (whose indices the plan takes in closed form since
    issue 23, `two_state_tables`) get the indices of the bisection reference at those transitions."""
    problem, draws, states = setting
    rng = np.random.default_rng(2)
    transitions = np.clip(problem.transitions[None] + 0.05 * rng.normal(size=(40, *problem.transitions.shape)), 0.01, 1)
    transitions /= transitions.sum(-1, keepdims=True)
    plan = plan_calls(problem, draws, states, transition_draws=transitions)
    scores = np.array([brute_force_whittle(p, r, 0.9)[np.arange(6), states] for r, p in zip(draws, transitions)])
    counts = np.zeros(6)
    for index in scores:
        counts[np.argsort(-index, kind="stable")[:2]] += 1
    np.testing.assert_allclose(plan.probability, counts / len(draws), atol=0)
    np.testing.assert_allclose(plan.index_mean, scores.mean(0), atol=1e-8)
    np.testing.assert_allclose(plan.index_interval, np.quantile(scores, [0.05, 0.95], axis=0).T, atol=1e-8)


def test_chunks_of_draws_do_not_change_the_plan(setting):
    """Indices a chunk of draws at a time (bounded memory): chunks of 7 (the last padded) give the plan of
    one chunk of all 40, number for number, with each draw's own transitions."""
    problem, draws, states = setting
    rng = np.random.default_rng(1)
    transitions = np.clip(problem.transitions[None] + 0.02 * rng.normal(size=(40, *problem.transitions.shape)), 0.01, 1)
    transitions /= transitions.sum(-1, keepdims=True)
    whole = plan_calls(problem, draws, states, transition_draws=transitions, chunk=40)
    chunked = plan_calls(problem, draws, states, transition_draws=transitions, chunk=7)
    for got, want in zip(chunked[1:5], whole[1:5]):  # called, probability, index_mean, index_interval
        np.testing.assert_array_equal(got, want)
    assert ((whole.probability > 0) & (whole.probability < 1)).any()  # draws that disagree: a plan worth comparing


def test_csv_is_written_atomically_and_not_overwritten(setting, tmp_path):
    """Read back: fixed decimals per column (3 for probabilities, the same for the three index columns,
    4 significant digits on the largest), each number within half a unit of its last decimal."""
    import csv

    import pandas as pd

    problem, draws, states = setting
    plan = plan_calls(problem, draws, states)
    path = plan.to_csv(tmp_path / "plan.csv")
    read = pd.read_csv(path)
    assert read.columns.tolist() == plan.table.columns.tolist() and read["id"].tolist() == plan.table["id"].tolist()
    with open(path, newline="") as file:
        text = list(csv.DictReader(file))
    decimals = {name: {len(row[name].partition(".")[2]) for row in text}
                for name in ("probability_in_top_k", "index_mean", "index_5%", "index_95%")}
    assert decimals["probability_in_top_k"] == {3}
    (index_decimals,) = decimals["index_mean"] | decimals["index_5%"] | decimals["index_95%"]  # one for all three
    largest = np.abs(plan.table[["index_mean", "index_5%", "index_95%"]].to_numpy()).max()
    assert len(f"{largest:.{index_decimals}f}".lstrip("0.").replace(".", "")) == 4  # significant digits
    # 40 draws: every probability is a multiple of 1/40, exact in 3 decimals
    np.testing.assert_array_equal(read["probability_in_top_k"], plan.table["probability_in_top_k"])
    for name in ("index_mean", "index_5%", "index_95%"):
        np.testing.assert_allclose(read[name], plan.table[name], rtol=0, atol=0.5 * 10.0**-index_decimals + 1e-12)
    assert not any(row[name].startswith("-0.") and not row[name].strip("-0.") for row in text for name in row)
    with pytest.raises(FileExistsError, match="already exists"):
        plan.to_csv(path)


def test_bad_inputs_are_named(setting):
    problem, draws, states = setting
    with pytest.raises(ValueError, match=r"reward_draws must have shape \(D, N, M\)"):
        plan_calls(problem, draws[0], states)
    with pytest.raises(ValueError, match=r"current_states\[2\] = 5 is outside 0..1"):
        plan_calls(problem, draws, np.array([0, 1, 5, 0, 0, 0]))
    with pytest.raises(ValueError, match="budget must be between 1 and N=6"):
        plan_calls(problem, draws, states, budget=7)
