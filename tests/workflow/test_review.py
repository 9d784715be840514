"""Reading a filled-in review form back into the dataset (`add_reviews`): answers become reviewed
decisions of a new trajectory, blanks stay unknown, and bad forms name the row and column.  No fit here:
the form is written by hand; the design is tested in tests/inference/test_design.py and the whole loop
through the CLI on the demo in `test_demo_round_trip_through_the_cli` (slow)."""

import numpy as np
import pandas as pd
import pytest

from bayes_rmab.core.data import RMABDataset, load_dataset, save_dataset
from bayes_rmab.core.problem import RMAB, Trajectories
from bayes_rmab.inference.design import Design
from bayes_rmab.inference.inference_data import logged_weeks
from bayes_rmab.workflow.cli import EXIT_OK, main
from bayes_rmab.workflow.ingest import InputError
from bayes_rmab.workflow.review import FORM_COLUMNS, ReviewForm, add_reviews, review_candidates

IDS = ["=a1", "b2", "c3", "d4"]  # a formula-like id: the form must neutralise it and read it back


@pytest.fixture(scope="module")
def dataset():
    transitions = np.zeros((4, 2, 2, 2))
    transitions[..., 0, :] = [[0.8, 0.2], [0.3, 0.7]]
    transitions[..., 1, :] = [[0.5, 0.5], [0.1, 0.9]]
    rng = np.random.default_rng(0)
    states = rng.integers(0, 2, (1, 3, 4))
    actions = np.zeros_like(states)
    actions[0, :, 0] = 1
    return RMABDataset(RMAB(transitions, 1, 0.9), Trajectories(states, actions, 2, 1), arm_ids=IDS,
                       state_names=["non-adherent", "adherent"], risk_groups=["low", "high", "high", "low"],
                       attrs={"expert_method": "edit_weeks", "source_weeks": "5..7"})


def form(rows, tmp_path, name="review.csv"):
    """A filled-in form: rows of (id, step, called)."""
    table = pd.DataFrame([{"id": arm_id, "risk_group": "", "week": 5 + step, "state": "", "called": called,
                           "why": "test", "trajectory": 0, "step": step} for arm_id, step, called in rows])
    empty = Design(*(np.zeros(0),) * 6)
    return ReviewForm(table[list(FORM_COLUMNS)], empty).to_csv(tmp_path / name)


def test_answers_become_reviewed_decisions_and_blanks_stay_unknown(dataset, tmp_path):
    path = form([("=a1", 1, "0"), ("b2", 1, "1"), ("c3", 2, ""), ("d4", 0, "no")], tmp_path)
    assert path.read_text().splitlines()[1].startswith("'=a1")  # neutralised for spreadsheets
    updated, answered, blank = add_reviews(dataset, path)
    assert (answered, blank) == (3, 1)
    trajectories = updated.trajectories
    assert trajectories.n_trajectories == 2 and updated.attrs["review_sources"] == "[0]"
    np.testing.assert_array_equal(trajectories.states[1], dataset.trajectories.states[0])
    want = np.zeros((3, 4), bool)
    want[1, 0] = want[1, 1] = want[0, 3] = True
    np.testing.assert_array_equal(trajectories.observed[1], want)  # the blank (c3, step 2) is not reviewed
    assert trajectories.actions[1, 1, 1] == 1 and trajectories.actions[1, 1, 0] == 0 == trajectories.actions[1, 0, 3]
    assert trajectories.observed[0].all()  # the original trajectory is untouched
    np.testing.assert_array_equal(logged_weeks(updated), [[5, 6, 7], [5, 6, 7]])
    # asked questions are not candidates any more; the file keeps all of it
    candidates = review_candidates(updated)
    assert not candidates[0][want].any() and candidates[0].sum() == 12 - 3 and not candidates[1].any()
    back = load_dataset(save_dataset(updated, tmp_path / "updated.nc"))
    np.testing.assert_array_equal(back.trajectories.observed, trajectories.observed)
    assert back.attrs["review_rounds"] == 1 and back.attrs["review_answers"] == 3
    # a second round appends another trajectory and refuses a question already answered
    again, answered, _ = add_reviews(updated, form([("c3", 2, "1")], tmp_path, "second.csv"))
    assert answered == 1 and again.attrs["review_sources"] == "[0, 0]" and again.attrs["review_rounds"] == 2
    with pytest.raises(InputError, match="answered in an earlier round"):
        add_reviews(again, form([("b2", 1, "1")], tmp_path, "third.csv"))


@pytest.mark.parametrize("rows, edit, row, column, words", [
    ([("b2", 0, "maybe")], None, 2, "called", "called is 'maybe'; give 1 (called) or 0"),
    ([("zz", 0, "1")], None, 2, "id", "beneficiary 'zz' is not in the dataset"),
    ([("b2", 0, "1"), ("b2", 0, "0")], None, 3, "id", "asked twice for trajectory 0, step 0 (the first is row 2)"),
    ([("b2", 0, "1"), ("c3", 0, "1")], None, 3, "called", "2 'called' answers for trajectory 0, step 0: more than the budget K=1"),
    ([("b2", 0, "1")], (",5,", ",6,"), 2, "week", "week '6' is not the week of trajectory 0, step 0 (5)"),
    ([("b2", 0, "1")], (",0,0\n", ",0,9\n"), 2, "step", "step 9 is not a step of the trajectories (0..2)"),
])
def test_bad_forms_name_row_and_column(dataset, tmp_path, rows, edit, row, column, words):
    path = form(rows, tmp_path)
    if edit:
        path.write_text(path.read_text().replace(*edit, 1))
    with pytest.raises(InputError) as caught:
        add_reviews(dataset, path)
    error = caught.value
    assert (error.row, error.column) == (row, column) and words in str(error), str(error)


@pytest.mark.slow
def test_demo_round_trip_through_the_cli(tmp_path):
    """demo (VI) -> review-next -> the experts answer -> add-reviews -> fit, every step through main()."""
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out), "--method", "vi", "--steps", "300", "--samples", "100",
                 "--quiet"]) == EXIT_OK
    assert "What to ask the experts next" in (out / "report.html").read_text(encoding="utf-8")
    review = tmp_path / "review.csv"
    assert main(["review-next", str(out / "dataset.nc"), str(out / "posterior.nc"), "--queries", "8",
                 "--out", str(review), "--quiet"]) == EXIT_OK
    table = pd.read_csv(review, dtype=str, keep_default_na=False)
    assert list(table.columns) == list(FORM_COLUMNS) and len(table) == 8 and (table["called"] == "").all()
    assert table["why"].str.startswith("Question 1 of 8").iloc[0] and table["state"].isin(["non-adherent", "adherent"]).all()
    aimed = tmp_path / "review_groups.csv"  # the objective aimed at the groups' values
    assert main(["review-next", str(out / "dataset.nc"), str(out / "posterior.nc"), "--queries", "8",
                 "--objective", "group_sd", "--out", str(aimed), "--quiet"]) == EXIT_OK
    assert "narrow what the fit says about the risk groups' values" in pd.read_csv(aimed)["why"].iloc[0]
    table.loc[:, "called"] = ["1", "0"] * 3 + ["", ""]  # two left unanswered
    table.to_csv(review, index=False)
    updated = tmp_path / "data2.nc"
    assert main(["add-reviews", str(out / "dataset.nc"), str(review), "--out", str(updated), "--quiet"]) == EXIT_OK
    dataset = load_dataset(updated)
    assert dataset.attrs["review_answers"] == 6
    assert main(["fit", str(updated), "--out", str(tmp_path / "posterior2.nc"), "--method", "vi", "--steps", "300",
                 "--samples", "100", "--quiet"]) == EXIT_OK


def test_the_model_check_runs_on_the_weeks_reviewed_in_full(dataset, tmp_path):
    """The posterior predictive check counts calls per week: it gets the dataset without the review answers
    (`reviewed_in_full`), and no dataset at all when the experts' own weeks are partly reviewed."""
    from bayes_rmab.workflow.pipeline import reviewed_in_full

    assert reviewed_in_full(dataset) is dataset
    updated, _, _ = add_reviews(dataset, form([("b2", 1, "1")], tmp_path))
    checked = reviewed_in_full(updated)
    assert checked.trajectories.n_trajectories == 1 and checked.trajectories.observed is None
    assert not any(key.startswith("review_") for key in checked.attrs)
    observed = np.ones((1, 3, 4), bool)
    observed[0, 0, 1] = False
    partial = Trajectories(dataset.trajectories.states, dataset.trajectories.actions, 2, 1, observed=observed)
    from dataclasses import replace

    assert reviewed_in_full(replace(dataset, trajectories=partial)) is None
    # a partial review's own reviewed decisions are not asked again; its unreviewed one is
    assert review_candidates(replace(dataset, trajectories=partial)).tolist() == (~observed).tolist()
