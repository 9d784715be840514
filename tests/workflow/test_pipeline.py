"""The workflow as library calls (`bayes_rmab.workflow.pipeline`): the same dataset as ``bayes-rmab ingest``,
the last logged states, the current rule's allocation, and bad expert specifications."""

import json

import numpy as np
import pytest

from bayes_rmab import (
    DecisionsFile, EditWeeks, IdealPatterns, build_dataset, current_rule_plan, default_model, last_states, read_logs,
)
from bayes_rmab.core.data import load_dataset
from bayes_rmab.workflow.cli import EXIT_OK, main
from bayes_rmab.workflow.cohort import demo_cohort, write_demo_csvs
from bayes_rmab.workflow.pipeline import call_rates, current_rule_allocation

BUDGET = 2


@pytest.fixture(scope="module")
def logs_files(tmp_path_factory):
    cohort = demo_cohort(0, n_per_group=(3, 4, 3), budget=BUDGET, weeks=6, current_rule="weighted")
    return write_demo_csvs(tmp_path_factory.mktemp("csv"), cohort, 1)


@pytest.fixture(scope="module")
def logs(logs_files):
    return read_logs(*logs_files, budget=BUDGET)


def test_build_dataset_is_what_ingest_writes(logs_files, logs, tmp_path):
    """The CLI only parses and calls: its dataset and the library's agree in every array and attribute."""
    path = tmp_path / "data.nc"
    assert main(["ingest", *map(str, logs_files), "--out", str(path), "--budget", str(BUDGET), "--rate", "0.7",
                 "--seed", "5", "--quiet"]) == EXIT_OK
    from_cli = load_dataset(path)
    ours = build_dataset(logs, EditWeeks(rate=0.7), budget=BUDGET, discount=from_cli.problem.discount, seed=5)
    np.testing.assert_array_equal(ours.trajectories.actions, from_cli.trajectories.actions)
    np.testing.assert_array_equal(ours.trajectories.states, from_cli.trajectories.states)
    np.testing.assert_allclose(ours.problem.transitions, from_cli.problem.transitions, rtol=1e-12)
    skip = {"created", "bayes_rmab_version"}  # a time stamp differs between the two
    assert {k: v for k, v in ours.attrs.items() if k not in skip} == \
        {k: v for k, v in from_cli.attrs.items() if k not in skip and k in ours.attrs}


def test_last_states_and_current_rule(logs):
    dataset = build_dataset(logs, EditWeeks(), budget=BUDGET, discount=0.95)
    np.testing.assert_array_equal(last_states(dataset), logs.states[-1])
    assert dataset.attrs["last_logged_week"] == int(logs.weeks[-1])
    allocation = current_rule_plan(dataset)
    assert list(allocation) == ["low", "medium", "high"]  # first appearance in the beneficiary table
    assert sum(allocation.values()) == pytest.approx(BUDGET, rel=1e-12)
    assert sum(current_rule_plan(dataset, budget=5).values()) == pytest.approx(5, rel=1e-12)
    assert default_model(dataset) == "hierarchical"
    del dataset.attrs["current_rule_call_rates"]
    assert current_rule_plan(dataset) is None


def test_last_states_without_the_logs_record(logs):
    dataset = build_dataset(logs, EditWeeks(), budget=BUDGET, discount=0.95)
    del dataset.attrs["last_logged_states"]
    np.testing.assert_array_equal(last_states(dataset), dataset.trajectories.states[-1, -1])


def test_ideal_patterns_and_decisions_file(logs, tmp_path):
    patterns = {"high": [1.0, 0.2], "medium": [0.6, 0.1], "low": [0.3, 0.0]}
    dataset = build_dataset(logs, IdealPatterns(patterns, weeks=4, n_trajectories=2), budget=BUDGET, discount=0.9)
    assert dataset.trajectories.actions.shape == (2, 4, len(logs.arm_ids))
    assert (dataset.trajectories.actions.sum(-1) == BUDGET).all()

    decisions = tmp_path / "experts.csv"
    rows = ["id,week,called"] + [f"{arm},{week},{int(called)}" for t, week in enumerate(logs.weeks)
                                 for arm, called in zip(logs.arm_ids, logs.calls[t])]
    decisions.write_text("\n".join(rows) + "\n")
    dataset = build_dataset(logs, DecisionsFile(decisions), budget=BUDGET, discount=0.9)
    np.testing.assert_array_equal(dataset.trajectories.actions[0], logs.calls)
    assert json.loads(dataset.attrs["last_logged_states"]) == [int(s) for s in logs.states[-1]]


def test_bad_experts(logs):
    with pytest.raises(TypeError, match="experts must be EditWeeks, IdealPatterns, DecisionsFile"):
        build_dataset(logs, {"method": "edit"}, budget=BUDGET, discount=0.9)
    with pytest.raises(ValueError, match="patterns must give the priorities"):
        build_dataset(logs, IdealPatterns({}), budget=BUDGET, discount=0.9)


def test_current_rule_allocation():
    groups = np.array(["a", "a", "b", "b"])
    rates = call_rates(np.array([[0, 1, 0, 1]] * 3), np.array([[1, 0, 0, 0]] * 3), groups, 2)
    assert rates == {"a": [1.0, 0.0], "b": [0.0, 0.0]}
    allocation = current_rule_allocation({"a": [0.3, 0.1], "b": [0.1, 0.1]}, groups, np.array([0, 1, 0, 1]), 3)
    np.testing.assert_allclose([allocation["a"], allocation["b"]], [3 * 0.4 / 0.6, 3 * 0.2 / 0.6])
