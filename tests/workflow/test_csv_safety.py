"""Issue 24: ids, group and state names from the programme's files never run as spreadsheet formulas in
the CSV files the program writes (plan, report, the demo's logs), numbers stay numbers, and ``ingest``
reads the program's own files back to the same ids."""

import csv

import numpy as np
import pytest

from bayes_rmab.core.csv_files import FORMULA_TRIGGERS, read_cell
from bayes_rmab.core.data import RMABDataset, load_dataset
from bayes_rmab.core.problem import Trajectories
from bayes_rmab.inference._arviz import az
from bayes_rmab.inference.fitting import FitResult
from bayes_rmab.inference.ppc import posterior_predictive_check
from bayes_rmab.workflow.cli import EXIT_OK, main
from bayes_rmab.workflow.cohort import demo_cohort, simulate_current_rule, write_demo_csvs
from bayes_rmab.workflow.ingest import read_logs
from bayes_rmab.workflow.pipeline import plan_next_week
from bayes_rmab.workflow.report_html import write_report

# one id per trigger (tab and carriage return too: they survive the program's own files), two plain ones
IDS = ['=HYPERLINK("http://x")', "+1+2", "-1+2", "@SUM(1)", "\tB5", "\rB6", "B7", "B8"]
GROUPS = {"low": "=low", "medium": "+medium", "high": "-high"}
STATE_NAMES = ["@non-adherent", "-adherent"]  # --state-names strips spaces, so no tab here (see below)
TEXT_COLUMNS = {"plan": ("id", "risk_group", "state"), "report": ("id", "risk_group", "state", "compared_with")}


def read_rows(path):
    with open(path, newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def assert_neutralised(rows, columns):
    """No text cell starts a formula, each reads back through read_cell; numbers are plain numbers."""
    for row in rows:
        for column, cell in row.items():
            if column in columns:
                assert cell.lstrip(" ")[:1] not in FORMULA_TRIGGERS, (column, cell)
                assert read_cell(cell) != cell or not cell.startswith("'"), (column, cell)
            elif cell and column not in ("call", "level", "verdict", "reasons"):
                float(cell)  # a number, never quoted


def fake_posterior(dataset, *, negative_arm=None):
    """A bayes-rmab posterior of (2 chains x 20 draws) reward tables, no fit needed."""
    rng = np.random.default_rng(0)
    increments = rng.gamma(2.0, 0.2, size=(2, 20, dataset.problem.n_arms))
    if negative_arm is not None:
        increments[..., negative_arm] *= -1  # a negative mean: it must stay a number in report.csv
    rewards = np.stack([np.zeros_like(increments), increments], axis=-1)
    idata = az.from_dict(posterior={"rewards": rewards}, dims={"rewards": ["arm", "state"]},
                         coords={"arm": list(dataset.arm_ids), "state": list(dataset.state_names)})
    idata.posterior.attrs.update(temperature=0.1, kind="bernoulli", bayes_rmab_method="nuts",
                                 bayes_rmab_model="unconstrained", bayes_rmab_problems="[]")
    return FitResult(idata, "nuts", "unconstrained", [])


@pytest.fixture(scope="module")
def cohort():
    base = demo_cohort(0, n_per_group=(3, 3, 2), budget=2, weeks=6, current_rule="weighted")
    return base._replace(arm_ids=np.array(IDS), risk_groups=np.array([GROUPS[g] for g in base.risk_groups]))


def test_demo_logs_are_neutralised_and_ingest_reads_them_back(cohort, tmp_path):
    logs_path, beneficiaries_path = write_demo_csvs(tmp_path, cohort, 1)
    raw = read_rows(logs_path)
    assert {row["id"] for row in raw} == {"'" + i if i[0] in FORMULA_TRIGGERS else i for i in IDS}
    assert_neutralised(read_rows(beneficiaries_path), ("id", "risk_group"))
    logs = read_logs(logs_path, beneficiaries_path, budget=2)
    assert logs.arm_ids.tolist() == IDS  # round trip, the tab and carriage return included
    assert logs.risk_groups.tolist() == cohort.risk_groups.tolist()
    states, _ = simulate_current_rule(cohort, 1)
    np.testing.assert_array_equal(logs.states, states)


def test_plan_csv_from_formula_ids_through_the_cli(cohort, tmp_path):
    """The issue's path: a user's own logs.csv and beneficiaries.csv with formula ids and group names
    (written plainly, as a spreadsheet exports them), ingest, then plan: plan.csv is neutralised."""
    states, calls = simulate_current_rule(cohort, 1)
    logs, beneficiaries = tmp_path / "logs.csv", tmp_path / "beneficiaries.csv"
    plain = [i.strip() for i in IDS]  # what a user's file can hold: ingest strips spaces around a field
    with open(beneficiaries, "w", newline="") as handle:
        csv.writer(handle).writerows([["id", "risk_group"], *zip(plain, cohort.risk_groups)])
    with open(logs, "w", newline="") as handle:
        csv.writer(handle).writerows([["id", "week", "state", "called"]] + [
            [plain[i], week + 1, states[week, i], calls[week, i]] for i in range(len(IDS)) for week in range(6)])
    data, posterior, plan = tmp_path / "data.nc", tmp_path / "posterior.nc", tmp_path / "plan.csv"
    assert main(["ingest", str(logs), str(beneficiaries), "--out", str(data), "--budget", "2", "--quiet",
                 f"--state-names={','.join(STATE_NAMES)}", "--move-from==low", "--move-to=-high"]) == EXIT_OK
    dataset = load_dataset(data)
    assert dataset.arm_ids.tolist() == plain and dataset.state_names.tolist() == STATE_NAMES
    fake_posterior(dataset).save(posterior)
    assert main(["plan", str(data), str(posterior), "--out", str(plan), "--quiet"]) == EXIT_OK
    rows = read_rows(plan)
    assert_neutralised(rows, TEXT_COLUMNS["plan"])
    assert sorted(read_cell(row["id"]) for row in rows) == sorted(plain)
    assert {read_cell(row["state"]) for row in rows} <= set(STATE_NAMES)  # names, not 0/1
    assert {read_cell(row["risk_group"]) for row in rows} == set(GROUPS.values())
    hyperlink = next(row for row in rows if "HYPERLINK" in row["id"])
    assert hyperlink["id"] == '\'=HYPERLINK("http://x")'


@pytest.mark.filterwarnings("ignore:Glyph:UserWarning")  # the report's figures have no glyph for a tab
def test_tab_and_carriage_return_in_group_and_state_names(tmp_path):
    """Names built in Python (no stripping) with every trigger: plan.csv, the predictive check's CSV and
    report.csv neutralise them, and a negative number in report.csv stays a number."""
    cohort = demo_cohort(0, n_per_group=(2, 2, 2), budget=2, weeks=6, current_rule="weighted")
    states, calls = simulate_current_rule(cohort, 1)
    triggers = list(FORMULA_TRIGGERS)  # = + - @ \t \r
    dataset = RMABDataset(
        cohort.problem, Trajectories(states[None], calls[None], 2, 2),
        arm_ids=np.array([t + f"id{i}" for i, t in enumerate(triggers)]),
        risk_groups=np.array([triggers[(i + 3) % 6] + "group" for i in range(6)]),
        state_names=[triggers[4] + "no", triggers[5] + "yes"],
        attrs={"last_logged_states": "[0, 1, 0, 1, 0, 1]"},
    )
    result = fake_posterior(dataset, negative_arm=2)
    plan = plan_next_week(dataset, result)
    plan.to_csv(tmp_path / "plan.csv")
    rows = read_rows(tmp_path / "plan.csv")
    assert_neutralised(rows, TEXT_COLUMNS["plan"])
    assert {read_cell(row["state"]) for row in rows} == {"\tno", "\ryes"}
    assert sorted(read_cell(row["id"]) for row in rows) == sorted(dataset.arm_ids.tolist())
    ppc = posterior_predictive_check(result, dataset, num_draws=10)
    rows = read_rows(ppc.to_csv(tmp_path / "ppc.csv"))
    assert_neutralised(rows, ("check", "group", "state"))
    assert {read_cell(row["group"]) for row in rows} >= set(dataset.risk_groups.tolist())
    assert {read_cell(row["state"]) for row in rows} >= {"\tno", "\ryes"}
    _, report_csv = write_report(tmp_path / "report.html", result, dataset, plan=plan)
    rows = read_rows(report_csv)
    assert_neutralised(rows, TEXT_COLUMNS["report"])
    assert {read_cell(row["risk_group"]) for row in rows} >= set(dataset.risk_groups.tolist())
    arm = next(row for row in rows if row["level"] == "beneficiary" and read_cell(row["id"]) == "-id2")
    assert arm["id"] == "'-id2" and arm["mean"].startswith("-") and float(arm["mean"]) < 0
