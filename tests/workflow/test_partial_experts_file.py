"""An experts' decisions file that reviews only some beneficiaries: the ``reviewed`` column, the mask it
gives the dataset, and errors that name the row and column."""

import numpy as np
import pytest
from test_ingest import _check, _write

from bayes_rmab.workflow.ingest import InputError, read_expert_decisions, read_logs


def _experts(tmp_path, text):
    logs = read_logs(*_write(tmp_path), budget=1)  # A, B, C x weeks 1..3
    path = tmp_path / "experts.csv"
    path.write_text(text)
    return logs, path


def test_reviewed_column_gives_the_mask_and_missing_rows_are_not_reviewed(tmp_path):
    text = ("id,week,called,reviewed\n"
            "A,1,1,1\nB,1,,0\nC,1,0,1\n"   # week 1: B explicitly not reviewed
            "A,2,0,1\nB,2,1,1\n"           # week 2: C has no row, so not reviewed
            "A,3,0,1\nB,3,0,1\nC,3,1,1\n")
    logs, path = _experts(tmp_path, text)
    trajectories = read_expert_decisions(path, logs, budget=1)
    want = np.ones((1, 3, 3), bool)
    want[0, 0, 1] = want[0, 1, 2] = False
    np.testing.assert_array_equal(trajectories.observed, want)
    np.testing.assert_array_equal(trajectories.actions[0], [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    # the unreviewed decisions are masked, not "not called": only week 3 is reviewed in full
    assert trajectories.fully_observed_steps.tolist() == [[False, False, True]]


@pytest.mark.parametrize("row, column, words", [
    ("B,1,1,0", "called", ("called is '1' but reviewed is 0",)),
    ("B,1,,1", "called", ("called is empty but reviewed is 1",)),
    ("B,1,0,yes", "reviewed", ("'yes' is not a number",)),
    ("B,1,0,2", "reviewed", ("reviewed is '2'; it must be 1 (reviewed) or 0",)),
])
def test_bad_reviewed_rows_name_row_and_column(tmp_path, row, column, words):
    logs, path = _experts(tmp_path, f"id,week,called,reviewed\nA,1,1,1\n{row}\nC,1,0,1\n")
    with pytest.raises(InputError) as caught:
        read_expert_decisions(path, logs, budget=1)
    _check(caught.value, "experts.csv", 3, column, *words)


def test_a_blank_called_without_a_reviewed_column_is_an_error_not_a_zero(tmp_path):
    logs, path = _experts(tmp_path, "id,week,called\nA,1,1\nB,1,\nC,1,0\n")
    with pytest.raises(InputError) as caught:
        read_expert_decisions(path, logs, budget=1)
    _check(caught.value, "experts.csv", 3, "called", "needs a 'reviewed' column", "never read as 'not called'")


def test_a_file_that_reviews_nothing_is_an_error(tmp_path):
    logs, path = _experts(tmp_path, "id,week,called,reviewed\nA,1,,0\nB,1,,0\n")
    with pytest.raises(InputError) as caught:
        read_expert_decisions(path, logs, budget=1)
    _check(caught.value, "experts.csv", 1, "reviewed", "no row has reviewed = 1")


def test_ingest_records_the_mask_through_the_cli(tmp_path, capsys):
    from bayes_rmab.core.data import load_dataset
    from bayes_rmab.workflow.cli import EXIT_OK, main

    logs, beneficiaries = _write(tmp_path)
    experts = tmp_path / "experts.csv"
    experts.write_text("id,week,called,reviewed\nA,1,1,1\nB,1,,0\nC,1,0,1\nA,2,0,1\nB,2,1,1\nC,2,0,1\n")
    out = tmp_path / "data.nc"
    assert main(["ingest", str(logs), str(beneficiaries), "--budget", "1", "--expert", "file", "--experts-file",
                 str(experts), "--out", str(out)]) == EXIT_OK
    assert "partial review: 5 of 6 decisions reviewed (1 week in full)" in capsys.readouterr().out
    dataset = load_dataset(out)
    assert dataset.trajectories.observed.tolist() == [[[True, False, True], [True, True, True]]]
    assert dataset.attrs["expert_likelihood"] == "exact_k" and dataset.attrs["expert_reviewed_decisions"] == 5
