"""The health-partner report: self-contained, escaped, honest about diagnostics, numbers equal to the posterior's."""

import re

import numpy as np
import pandas as pd
import pytest

from bayes_rmab.inference._arviz import az
from bayes_rmab.workflow.cohort import demo_cohort, simulate_current_rule
from bayes_rmab.core.data import RMABDataset
from bayes_rmab.inference.diagnostics import Problem
from bayes_rmab.inference.fitting import FitResult
from bayes_rmab.workflow.planning import CallPlan
from bayes_rmab.core.problem import Trajectories
from bayes_rmab.workflow.report import CSV_COLUMNS, call_rates, current_rule_allocation, write_report

EVIL = "<script>alert('x')</script>&"


@pytest.fixture(scope="module")
def dataset():
    """6 beneficiaries (2 per group), one hostile id and group name; 6 weeks of the current rule."""
    cohort = demo_cohort(0, n_per_group=(2, 2, 2), budget=2, weeks=6)
    states, calls = simulate_current_rule(cohort, 1)
    ids = cohort.arm_ids.copy().astype(object)
    ids[0] = EVIL
    groups = cohort.risk_groups.astype(object)
    groups[groups == "medium"] = "<b>medium</b>"
    return RMABDataset(
        cohort.problem,
        Trajectories(states[None], calls[None], 2, 2),
        arm_ids=np.array(ids, dtype=str),
        state_names=["non-adherent", "adherent"],
        risk_groups=np.array(groups, dtype=str),
        attrs={"source_logs": "<i>logs</i>.csv"},
    )


def fake_fit(dataset, draws, *, method="nuts", problems=()):
    """A FitResult whose posterior holds the given reward draws (chains, draws, N, M)."""
    idata = az.from_dict(
        posterior={"rewards": draws},
        dims={"rewards": ["arm", "state"]},
        coords={"arm": list(dataset.arm_ids), "state": list(dataset.state_names)},
    )
    idata.posterior.attrs.update(temperature=0.1, kind="bernoulli")
    return FitResult(idata, method, "monotone", list(problems))


@pytest.fixture(scope="module")
def draws(dataset):
    rng = np.random.default_rng(3)
    increments = rng.gamma(2.0, 0.1, size=(2, 50, dataset.problem.n_arms))
    return np.stack([np.zeros_like(increments), increments], axis=-1)  # (chain, draw, N, M)


def page_of(path):
    return path.read_text(encoding="utf-8")


def test_self_contained_and_escaped(tmp_path, dataset, draws):
    result = fake_fit(dataset, draws)
    html_path, csv_path = write_report(tmp_path / "r.html", result, dataset)
    page = page_of(html_path)
    assert csv_path == tmp_path / "r.csv" and csv_path.exists()
    assert "http://" not in page and "https://" not in page
    sources = re.findall(r"src=['\"]([^'\"]*)", page)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    assert "<script" not in page and "<link" not in page
    assert "&lt;script&gt;alert(&#x27;x&#x27;)&lt;/script&gt;&amp;" in page  # the hostile id, escaped
    assert "&lt;b&gt;medium&lt;/b&gt;" in page and "<b>medium</b>" not in page
    assert "&lt;i&gt;logs&lt;/i&gt;.csv" in page
    assert "90% credible interval" in page


def test_csv_numbers_are_the_posterior_quantiles(tmp_path, dataset, draws):
    result = fake_fit(dataset, draws)
    _, csv_path = write_report(tmp_path / "r.html", result, dataset)
    table = pd.read_csv(csv_path, keep_default_na=False, na_values=[""])
    assert tuple(table.columns) == CSV_COLUMNS
    flat = draws.reshape(-1, *draws.shape[2:])
    difference = flat[:, :, 1] - flat[:, :, 0]  # (D, N)
    arms = table[table["level"] == "beneficiary"].set_index("id")
    for i, arm_id in enumerate(dataset.arm_ids):
        row = arms.loc[arm_id]
        np.testing.assert_allclose(
            [row["mean"], row["median"], row["q05"], row["q95"]],
            [difference[:, i].mean(), np.median(difference[:, i]), *np.quantile(difference[:, i], [0.05, 0.95])],
            rtol=1e-12,
        )
    groups = table[table["level"] == "group"].set_index("id")
    for group in ("low", "<b>medium</b>", "high"):
        per_draw = difference[:, np.asarray(dataset.risk_groups) == group].mean(axis=1)
        np.testing.assert_allclose(
            [groups.loc[group, "q05"], groups.loc[group, "q95"]], np.quantile(per_draw, [0.05, 0.95]), rtol=1e-12
        )
    # the page shows the same interval for the low group
    low = groups.loc["low"]
    assert f"{low['q05']:.3g} to {low['q95']:.3g}" in page_of(tmp_path / "r.html")


def test_problems_are_explained(tmp_path, dataset, draws):
    # the plain words follow the problem's code (bayes_rmab.inference.diagnostics), not its wording
    result = fake_fit(dataset, draws, problems=[Problem("rhat", "R-hat up to 1.200 (> 1.01): the chains disagree; "
                                                        "run longer", "rewards[B0001, adherent]")])
    html_path, _ = write_report(tmp_path / "r.html", result, dataset)
    page = page_of(html_path)
    assert "Not yet." in page
    assert "Independent runs of the sampler ended in different places" in page
    assert "R-hat up to 1.200" in page


def test_map_is_called_a_point_estimate(tmp_path, dataset, draws):
    result = fake_fit(dataset, draws[:1, :1], method="map")
    html_path, csv_path = write_report(tmp_path / "r.html", result, dataset)
    page = page_of(html_path)
    assert "point estimate" in page and "No warning signs." in page
    assert pd.read_csv(csv_path)[["q05", "q95"]].isna().all().all()


def test_refuses_to_overwrite(tmp_path, dataset, draws):
    result = fake_fit(dataset, draws)
    (tmp_path / "r.csv").write_text("keep")
    with pytest.raises(FileExistsError, match="r.csv"):
        write_report(tmp_path / "r.html", result, dataset)
    assert (tmp_path / "r.csv").read_text() == "keep" and not (tmp_path / "r.html").exists()
    write_report(tmp_path / "r.html", result, dataset, overwrite=True)
    assert (tmp_path / "r.csv").read_text() != "keep"


def test_plan_comparison_with_current_rule(tmp_path, dataset, draws):
    """A plan that calls two high-risk beneficiaries against a rule that would call two low-risk ones."""
    groups = np.asarray(dataset.risk_groups)
    called = groups == "high"
    table = pd.DataFrame({
        "id": dataset.arm_ids, "risk_group": groups, "state": np.zeros(6, int), "call": called,
        "probability_in_top_k": called.astype(float), "index_mean": np.arange(6.0),
        "index_5%": np.zeros(6), "index_95%": np.ones(6),
    })
    plan = CallPlan(table, called, called.astype(float), np.arange(6.0), np.zeros((6, 2)))
    result = fake_fit(dataset, draws)
    html_path, _ = write_report(tmp_path / "r.html", result, dataset, plan=plan, current_rule_plan={"low": 2})
    page = page_of(html_path)
    assert "about 2 of next week&#x27;s 2 calls would move: 2 fewer to the low group; 2 more to the high group" in page


def test_current_rule_allocation():
    groups = np.array(["a", "a", "b", "b"])
    rates = call_rates(np.array([[0, 1, 0, 1]] * 3), np.array([[1, 0, 0, 0]] * 3), groups, 2)
    assert rates == {"a": [1.0, 0.0], "b": [0.0, 0.0]}
    allocation = current_rule_allocation({"a": [0.3, 0.1], "b": [0.1, 0.1]}, groups, np.array([0, 1, 0, 1]), 3)
    np.testing.assert_allclose([allocation["a"], allocation["b"]], [3 * 0.4 / 0.6, 3 * 0.2 / 0.6])


@pytest.mark.slow
def test_edit_toward_high_risk_moves_values_and_calls():
    """Issue 5's must-show, on the demo cohort (100 beneficiaries, 26 weeks, K = 10).

    The unedited weeks and the weeks where experts moved each low-risk call to a high-risk beneficiary
    with probability 0.8 (same seeds) are fitted by MAP (hierarchical model); the high group's mean
    reward difference must rise relative to the low group's, and the plan must call more high-risk
    beneficiaries.  About 2 minutes on 2 loaded cores::

        PYTHONPATH=. .venv/bin/python -m pytest -m slow -s tests/workflow/test_report.py -k edit_toward
    """
    import warnings

    from bayes_rmab.workflow.experts import edit_weeks
    from bayes_rmab.inference.fitting import fit
    from bayes_rmab.workflow.ingest import estimate_transitions, logs_to_dataset, read_logs
    from bayes_rmab.workflow.planning import plan_calls
    from bayes_rmab.workflow.cohort import write_demo_csvs
    import tempfile

    cohort = demo_cohort(0)
    with tempfile.TemporaryDirectory() as folder:
        logs = read_logs(*write_demo_csvs(folder, cohort, 1), budget=cohort.problem.budget)
    estimate = estimate_transitions(logs)
    groups = np.asarray(logs.risk_groups)
    measured = {}
    for rate in (0.0, 0.8):
        expert = edit_weeks(logs, rate=rate, key=2)
        dataset = logs_to_dataset(logs, estimate, budget=cohort.problem.budget, discount=cohort.problem.discount,
                                  trajectories=expert, state_names=cohort.state_names)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = fit(dataset, model="hierarchical", method="map", seed=0, progress_bar=False)
        assert result.problems == []
        rewards = result.rewards()
        difference = rewards[:, 1] - rewards[:, 0]
        plan = plan_calls(dataset.problem, result.reward_draws(), logs.states[-1], arm_ids=logs.arm_ids,
                          risk_groups=groups)
        measured[rate] = dict(
            low=float(difference[groups == "low"].mean()),
            high=float(difference[groups == "high"].mean()),
            high_calls=int(plan.called[groups == "high"].sum()),
            moved=expert.attrs["expert_calls_moved"],
        )
    print("\nmust-show:", measured)
    before, after = measured[0.0], measured[0.8]
    assert after["moved"] > 0 and before["moved"] == 0
    assert after["high"] - after["low"] > before["high"] - before["low"]
    assert after["high_calls"] > before["high_calls"]
