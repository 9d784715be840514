"""Diagnostics as data: every problem has a code and a quantity, the codes survive save/load, and the
report's and the CLI's verdict follow the codes (the posterior predictive check included)."""

import pickle
import warnings

import numpy as np
import pandas as pd
import pytest
import xarray as xr

from bayes_rmab.inference._arviz import az
from bayes_rmab.workflow.cli import EXIT_OK, EXIT_UNTRUSTED, _diagnostics_lines, main
from bayes_rmab.workflow.cohort import demo_cohort, simulate_current_rule
from bayes_rmab.core.data import RMABDataset
from bayes_rmab.inference.diagnostics import Problem, plain_words, ppc_problems, problems_to_json, verdict
from bayes_rmab.inference.diagnose import diagnose
from bayes_rmab.inference.results import FitResult, load_fit
from bayes_rmab.baseline.maxent import maxent_irl
from bayes_rmab.inference.ppc import posterior_predictive_check
from bayes_rmab.core.problem import RMAB, Trajectories
from bayes_rmab.workflow.report_html import write_report


@pytest.fixture(scope="module")
def dataset():
    """6 beneficiaries, 8 weeks of the weighted current rule (which favours calling non-adherent ones)."""
    cohort = demo_cohort(0, n_per_group=(2, 2, 2), budget=2, weeks=8, current_rule="weighted")
    states, calls = simulate_current_rule(cohort, 1)
    return RMABDataset(cohort.problem, Trajectories(states[None], calls[None], 2, 2), arm_ids=cohort.arm_ids,
                       state_names=["non-adherent", "adherent"], risk_groups=cohort.risk_groups)


def history_fit(dataset, method, loss, **attrs):
    """A FitResult with a (chains=1, draws) posterior, the given loss history, and `diagnose`'s problems."""
    n = dataset.problem.n_arms
    draws = np.zeros((1, 1 if method == "map" else 20, n, 2))
    draws[..., 1] = np.linspace(0.1, 0.3, draws.shape[1])[:, None]
    idata = az.from_dict(posterior={"rewards": draws}, dims={"rewards": ["arm", "state"]},
                         coords={"arm": list(dataset.arm_ids), "state": list(dataset.state_names)})
    idata.add_groups({"fit_history": xr.Dataset({"loss": ("epoch", np.asarray(loss, float))}, attrs=attrs)})
    idata.posterior.attrs.update(temperature=0.1, kind="bernoulli", bayes_rmab_method=method,
                                 bayes_rmab_model="monotone")
    problems = diagnose(idata, method)
    messages, codes = problems_to_json(problems)
    idata.posterior.attrs.update(bayes_rmab_problems=messages, bayes_rmab_problem_codes=codes)
    return FitResult(idata, method, "monotone", problems)


EPOCHS = np.arange(300.0)
OSCILLATING = 50 + 10 * np.exp(-EPOCHS / 5) + 20 * (-1.0) ** EPOCHS  # jumps by 40 nats a step, never settles
DRIFTING = 1000 + np.random.default_rng(0).normal(0, 5, 2000) - np.linspace(0, 40, 2000)  # noisy, still falling


def test_problem_reads_as_its_sentence_and_keeps_its_code():
    problem = Problem("ess_bulk", "bulk ESS as low as 12", "rewards[a, b]")
    assert str(problem) == "bulk ESS as low as 12" == problem and "ESS" in problem
    assert (problem.code, problem.quantity, problem.message) == ("ess_bulk", "rewards[a, b]", "bulk ESS as low as 12")
    copied = pickle.loads(pickle.dumps(problem))
    assert (copied.code, copied.quantity, str(copied)) == ("ess_bulk", "rewards[a, b]", "bulk ESS as low as 12")


def test_oscillating_map_loss_is_map_unconverged(dataset):
    for attrs in (dict(stop="max_epochs"), dict(stop="max_epochs", tolerance=1e-3, final_gradient_norm=3.0)):
        result = history_fit(dataset, "map", OSCILLATING, **attrs)
        (problem,) = result.problems
        assert (problem.code, problem.quantity) == ("map_unconverged", "loss") and "oscillates" in problem
        assert not verdict(result.problems).trusted
    assert history_fit(dataset, "map", np.r_[OSCILLATING[:10], np.inf]).problems[0].code == "nonfinite_loss"
    assert history_fit(dataset, "map", 50 + 10 * np.exp(-EPOCHS / 5), stop="gradient").problems == []


def test_unconverged_vi_is_vi_unconverged(dataset):
    (problem,) = history_fit(dataset, "vi", DRIFTING).problems
    assert (problem.code, problem.quantity) == ("vi_unconverged", "loss")
    flat = 1000 + np.random.default_rng(0).normal(0, 5, 2000)
    assert history_fit(dataset, "vi", flat).problems == []


def test_unconverged_maxent_is_a_coded_problem_and_not_yet():
    """N=2, M=2: arm 1 is never seen in state 0, which every policy reaches: no optimum exists."""
    rng = np.random.default_rng(0)
    problem = RMAB(rng.dirichlet(np.ones(2), size=(2, 2, 2)), 1, 0.9)
    states = rng.integers(0, 2, size=(2, 6, 2))
    states[:, :, 1] = 1
    result = maxent_irl(problem, Trajectories(states, np.zeros_like(states), 2, 1), n_steps=100, warn=False)
    (found,) = result.problems
    assert found.code == "maxent_unconverged" and found.quantity == "rewards" and "does not exist" in found
    decided = verdict(result.problems)
    assert decided.label == "not yet" and decided.codes == ("maxent_unconverged",)


def test_nuts_problems_name_the_worst_parameter():
    """Two chains around different means in one group-spread element: R-hat names that element."""
    rng = np.random.default_rng(1)
    spread = rng.normal(0, 1, size=(2, 200, 2))
    spread[1, :, 1] += 5.0
    idata = az.from_dict(
        posterior={"rewards": rng.normal(size=(2, 200, 3, 2)), "group_spread": spread},
        dims={"rewards": ["arm", "state"], "group_spread": ["group"]},
        coords={"arm": ["a", "b", "c"], "state": ["low", "high"], "group": ["adherent", "high"]},
        sample_stats={"diverging": np.zeros((2, 200), bool)},
    )
    by_code = {p.code: p for p in diagnose(idata, "nuts")}
    assert by_code["rhat"].quantity == "group_spread[high]" and "group_spread[high]" in by_code["rhat"]
    assert "divergences" not in by_code and "one_chain" not in by_code
    result = FitResult(idata, "nuts", "hierarchical", list(by_code.values()))
    table = result.summary()
    assert "group_spread[high]" in table.index and "group_spread[adherent]" not in table.index
    # the report's interval: 5% and 95% quantiles, not ArviZ's 94% HDI
    row = table.loc["rewards[a, high]"]
    want = np.quantile(idata.posterior["rewards"].sel(arm="a", state="high").values, [0.05, 0.95])
    np.testing.assert_allclose([row["eti_5%"], row["eti_95%"]], want, atol=1e-3)
    assert not any(column.startswith("hdi_") for column in table.columns)


def test_codes_survive_save_and_load(tmp_path, dataset):
    result = history_fit(dataset, "vi", DRIFTING)
    loaded = load_fit(result.save(tmp_path / "fit.nc"))
    assert loaded.problems == result.problems
    assert [(p.code, p.quantity) for p in loaded.problems] == [("vi_unconverged", "loss")]
    # a file whose problems carry no codes (written before codes, or edited): still problems
    loaded.idata.posterior.attrs.pop("bayes_rmab_problem_codes")
    legacy = load_fit(loaded.save(tmp_path / "legacy.nc"))
    assert [p.code for p in legacy.problems] == ["unspecified"] and not verdict(legacy.problems).trusted


def test_report_and_cli_say_not_yet_from_the_codes(tmp_path, dataset, capsys):
    for method, loss, code in (("map", OSCILLATING, "map_unconverged"), ("vi", DRIFTING, "vi_unconverged")):
        result = history_fit(dataset, method, loss, stop="max_epochs")
        html_path, csv_path = write_report(tmp_path / f"{method}.html", result, dataset)
        page = html_path.read_text(encoding="utf-8")
        assert "Not yet." in page and plain_words(result.problems[0]) in page and "No warning signs" not in page
        table = pd.read_csv(csv_path)
        assert set(table["verdict"]) == {"not yet"} and set(table["reasons"]) == {code}
        path = result.save(tmp_path / f"{method}.nc")
        assert main(["summary", str(path)]) == EXIT_OK
        out = capsys.readouterr().out
        assert "verdict: not yet" in out and f"[{code}, loss]" in out
        assert main(["summary", str(path), "--strict"]) == EXIT_UNTRUSTED
    clean = history_fit(dataset, "map", 50 + 10 * np.exp(-EPOCHS / 5), stop="gradient")
    _, csv_path = write_report(tmp_path / "clean.html", clean, dataset)
    table = pd.read_csv(csv_path, keep_default_na=False)
    assert set(table["verdict"]) == {"trusted"} and set(table["reasons"]) == {""}
    assert _diagnostics_lines(clean)[0].startswith("verdict: trusted")


class _Check:
    """What `ppc_problems` reads from a PPCResult: ``table``, ``flagged()`` and ``counted``; the first
    ``over_budget`` rows are "steps over the budget", which a Bernoulli fit does not count."""

    def __init__(self, n_rows, n_flagged, *, over_budget=0, kind="bernoulli"):
        checks = ["steps over the budget"] * over_budget + ["share called"] * (n_rows - over_budget)
        self.table = pd.DataFrame(dict(check=checks, group="g", state="s", time=np.nan, observed=0.2,
                                       low=0.05, high=0.15), index=range(n_rows))
        self.flagged = lambda level=0.05: self.table.iloc[:n_flagged]
        self.counted = (self.table["check"] != "steps over the budget").to_numpy() | (kind != "bernoulli")


def test_ppc_fails_only_beyond_chance():
    """36 numbers at level 0.05: 1.8 flagged on average; 7 happen with probability 0.004, 3 with 0.27."""
    (problem,) = ppc_problems(_Check(36, 7))
    assert problem.code == "ppc_failed" and "7 of 36" in problem and "observed 0.2, predicted 0.05 to 0.15" in problem
    assert ppc_problems(_Check(36, 3)) == [] and ppc_problems(_Check(36, 0)) == []


def test_ppc_counts_the_budget_row_only_where_the_model_keeps_the_budget():
    """6 of 36 flagged fails (P = 0.008 by chance); with the budget row one of them and a Bernoulli fit, 5
    of the 35 counted numbers remain (P = 0.029): no problem.  Under exact_k the row counts."""
    assert ppc_problems(_Check(36, 6, over_budget=1, kind="bernoulli")) == []
    (problem,) = ppc_problems(_Check(36, 6, over_budget=1, kind="exact_k"))
    assert "6 of 36" in problem and "steps over the budget" in problem.quantity


def test_failed_predictive_check_is_not_yet_in_report_and_cli(tmp_path, dataset):
    """Rewards that make every beneficiary's adherent state worth 20 (temperature 0.1): the model calls
    adherent beneficiaries, while the current rule favours non-adherent ones."""
    n = dataset.problem.n_arms
    draws = np.zeros((1, 50, n, 2))
    draws[..., 1] = 20.0 + np.random.default_rng(0).normal(0, 0.01, size=(1, 50, n))
    idata = az.from_dict(posterior={"rewards": draws}, dims={"rewards": ["arm", "state"]},
                         coords={"arm": list(dataset.arm_ids), "state": list(dataset.state_names)})
    idata.posterior.attrs.update(temperature=0.1, kind="bernoulli")
    result = FitResult(idata, "vi", "monotone", [])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ppc = posterior_predictive_check(result, dataset, num_draws=50, seed=0)
    (problem,) = ppc_problems(ppc)
    assert problem.code == "ppc_failed" and "share called" in problem
    html_path, csv_path = write_report(tmp_path / "r.html", result, dataset, ppc=ppc)
    page = html_path.read_text(encoding="utf-8")
    assert "Not yet." in page and "posterior predictive check failed" in page and "No warning signs" not in page
    assert set(pd.read_csv(csv_path)["reasons"]) == {"ppc_failed"}
    lines = _diagnostics_lines(result, ppc)
    assert lines[0].startswith("verdict: not yet") and "ppc_failed" in lines[0]
    assert _diagnostics_lines(result)[0].startswith("verdict: trusted")  # the fit alone raised nothing


def test_cut_problems_keep_their_codes(tmp_path):
    """The cut posterior prefixes each imputation's problems with its number; the codes stay."""
    import bayes_rmab as br
    from bayes_rmab.workflow.cohort import write_demo_csvs
    from bayes_rmab.inference.diagnostics import CODES
    from bayes_rmab.workflow.experts import edit_weeks
    from bayes_rmab.workflow.ingest import estimate_transitions, logs_to_dataset, read_logs

    cohort = demo_cohort(0, n_per_group=(2, 2, 2), budget=2, weeks=8, current_rule="weighted")
    logs = read_logs(*write_demo_csvs(tmp_path, cohort, 1), budget=2)
    logged = logs_to_dataset(logs, estimate_transitions(logs), budget=2, discount=cohort.problem.discount,
                             trajectories=edit_weeks(logs, rate=0.5, key=2), state_names=cohort.state_names)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = br.fit(logged, method=br.NUTS(num_chains=1, num_warmup=5, num_samples=20),
                        transition_mode=br.CutTransitions(imputations=2), progress_bar=False)
    # one chain is a problem whatever the draws: one per imputation, in order
    assert [p for p in result.problems if p.code == "one_chain"] == [
        f"imputation {d} of 2: only one chain: R-hat cannot detect non-convergence; use num_chains >= 2" for d in (1, 2)]
    assert all(p.startswith("imputation ") and p.code in CODES for p in result.problems), result.problems
    loaded = load_fit(result.save(tmp_path / "cut.nc"))
    assert [(p.code, p.quantity, str(p)) for p in loaded.problems] == [
        (p.code, p.quantity, str(p)) for p in result.problems]
