"""Every example runs with its smallest settings, and its outputs are read back and checked."""

import importlib.util
import csv
import json
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def load_example(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_quickstart(tmp_path):
    quickstart = load_example("quickstart")
    args = quickstart.parse_args(
        ["--arms", "6", "--budget", "2", "--trajectories", "3", "--horizon", "5", "--warmup", "30",
         "--samples", "30", "--chains", "2", "--quiet", "--out", str(tmp_path)]
    )
    with pytest.warns(UserWarning):  # 30 draws cannot pass the ESS check: the fit must say so
        results = quickstart.main(args)
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written == json.loads(json.dumps(results))
    assert set(written) >= {"map_soft_k_l2", "map_value_ratio", "nuts_coverage90", "nuts_normalised_value"}
    start, after_10, final = written["map_soft_k_l2"]
    assert final < start  # MAP moved toward the expert's policy
    assert 0 <= written["nuts_coverage90"] <= 1
    assert any("ESS" in problem for problem in written["nuts_problems"])
    assert (tmp_path / "posterior_map.nc").is_file() and (tmp_path / "posterior_nuts.nc").is_file()


def read_csv(path):
    import csv

    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_fig2_small_problem(tmp_path):
    """One instance, J = 1, the exactly-K expert (the seed's DF-IRL row still fits the Bernoulli
    likelihood, so both likelihoods run); the oracle metric is checked against `soft_k_l2` of the
    rescaled rewards, which recomputes the Whittle indices (W(cR) = c W(R) is not assumed there)."""
    import math

    import numpy as np

    import bayes_rmab as br
    from bayes_rmab.core.metrics import all_joint_states

    fig2 = load_example("fig2_small_problem")
    args = fig2.parse_args(["--instances", "1", "--trajectories", "1", "--experts", "exact_k", "--horizon", "5",
                            "--epochs", "3", "--maxent-steps", "5", "--value-trajectories", "20", "--seed", "7",
                            "--out", str(tmp_path)])
    summary = fig2.main(args)
    rows = read_csv(tmp_path / "fig2_metrics.csv")
    methods = ("seed-dfirl", "map", "me-irl", "me-irl-l2", "zero")
    assert sorted((r["expert"], r["J"], r["method"]) for r in rows) == sorted(("exact_k", "1", m) for m in methods)
    keys = jax_keys(7, 4)
    problem = br.random_rmab(keys[0], 2, 2, budget=1, discount=0.99)
    truth = br.random_rewards(keys[1], 2, 2)
    for row in rows:
        plain, best, scale = float(row["soft_k_l2"]), float(row["soft_k_l2_best"]), float(row["best_scale"])
        assert math.isfinite(plain) and 0 <= best <= plain + 1e-6 <= math.sqrt(2)  # the grid holds scale 1
        learned = np.array([[0.0, float(row["reward_difference_1"])], [0.0, float(row["reward_difference_2"])]])
        again = br.soft_k_l2(problem.transitions, truth, scale * learned, all_joint_states(2, 2), budget=1,
                             discount=0.99, temperature=0.1)
        assert abs(again - best) < 1e-5
        assert float(row["off_budget_steps"]) == 0  # the exactly-K expert pulls K arms at every step
    by_method = {r["method"]: r for r in rows}
    assert float(by_method["map"]["inverted"]) == 0  # monotone by construction
    assert float(by_method["zero"]["soft_k_l2"]) == float(by_method["zero"]["soft_k_l2_best"])  # no scale helps
    summary_rows = read_csv(tmp_path / "fig2_summary.csv")
    assert [r["method"] for r in summary_rows] == list(methods) and summary["J"] == [1]
    assert (tmp_path / "fig2.png").stat().st_size > 0


def jax_keys(seed, count):
    import jax

    return jax.random.split(jax.random.key(seed), count)


@pytest.mark.slow
def test_fig3_large_problem(tmp_path):
    """Three small fits (25 s on 2 cores at load 3, most of it compiling):
    ``pytest -m slow tests/test_examples.py -k fig3``."""
    fig3 = load_example("fig3_large_problem")
    args = fig3.parse_args(["--instances", "1", "--arms", "6", "--budget", "2", "--trajectories", "2",
                            "--held-out", "2", "--horizon", "4", "--epochs", "3", "--value-trajectories", "20",
                            "--out", str(tmp_path)])
    summary = fig3.main(args)
    values = {r["method"]: r for r in read_csv(tmp_path / "fig3_values.csv")}
    assert set(values) == {"seed-dfirl", "monotone-30", "map"}
    curves = read_csv(tmp_path / "fig3_curves.csv")
    for method, row in values.items():
        epochs = [int(r["epoch"]) for r in curves if r["method"] == method]
        assert epochs == list(range(int(row["epochs"]) + 1))  # the start and every update
        assert 0 <= float(row["soft_k_l2_best"]) <= float(row["soft_k_l2"]) + 1e-6
    assert int(values["seed-dfirl"]["epochs"]) == 3 and values["seed-dfirl"]["stop"] == "max_epochs"
    assert float(values["map"]["inverted"]) == 0 == float(values["monotone-30"]["inverted"])
    assert [r["method"] for r in summary["rows"]] == ["seed-dfirl", "monotone-30", "map"]
    assert (tmp_path / "fig3.png").stat().st_size > 0


def test_fig4_timing(tmp_path):
    import math

    fig4 = load_example("fig4_timing")
    assert fig4.df_irl_sizes(10_000)[-2:] == [8192, 10_000]
    assert (fig4.budget_for(2), fig4.budget_for(25), fig4.budget_for(100)) == (1, 5, 20)  # the seed's two problems
    # cap 0 s: ME-IRL is timed at its first size only, then sized
    args = fig4.parse_args(["--states", "2", "--max-arms", "2", "--maxent-cap", "0", "--maxent-max-arms", "3",
                            "--repeats", "1", "--out", str(tmp_path)])
    summary = fig4.main(args)
    rows = read_csv(tmp_path / "fig4_timing.csv")
    assert set(rows[0]) >= {"method", "M", "N", "K", "step_seconds", "compile_seconds", "note", "load"}
    assert [(r["method"], r["M"], r["N"]) for r in rows] == [
        ("df-irl-tables", "2", "2"), ("df-irl", "2", "2"), ("me-irl", "2", "2"), ("me-irl", "2", "3")]
    for row in rows[:3]:
        assert math.isfinite(float(row["step_seconds"])) and float(row["step_seconds"]) > 0
        assert float(row["compile_seconds"]) >= 0
    assert rows[3]["note"].startswith("not timed") and rows[0]["load"].startswith("load ")
    assert summary["maxent_stop"][2].startswith("step over")
    assert (tmp_path / "fig4.png").stat().st_size > 0


def test_fig4_records_maxent_refusal(tmp_path, monkeypatch):
    import bayes_rmab.baseline.maxent as maxent

    fig4 = load_example("fig4_timing")
    monkeypatch.setattr(maxent, "_machine_memory_gb", lambda: 1e-9)  # every size is refused
    args = fig4.parse_args(["--states", "2", "--max-arms", "2", "--maxent-max-arms", "5", "--repeats", "1",
                            "--out", str(tmp_path)])
    summary = fig4.main(args)
    rows = read_csv(tmp_path / "fig4_timing.csv")
    assert rows[-1]["method"] == "me-irl" and rows[-1]["note"].startswith("refused: ME-IRL")
    assert summary["maxent_stop"] == {2: "refused at N=2 (memory)"}


@pytest.mark.slow
def test_model_comparison(tmp_path):
    """Five small NUTS fits (about a minute): ``pytest -m slow tests/test_examples.py -k model_comparison``."""
    import csv

    comparison = load_example("model_comparison")
    args = comparison.parse_args(
        ["--replications", "1", "--arms-per-group", "2", "--trajectories", "1", "--horizon", "4",
         "--chains", "1", "--warmup", "20", "--samples", "20", "--out", str(tmp_path)]
    )
    with pytest.warns(UserWarning):  # 20 draws of one chain cannot pass the diagnostics
        summary = comparison.main(args)
    rows = list(csv.DictReader(open(tmp_path / "model_comparison.csv")))
    assert {(row["part"], row["model"]) for row in rows} == set(summary)
    assert len(rows) == 6
    constraint = {row["model"]: float(row["inverted_fraction"]) for row in rows if row["part"] == "constraint"}
    assert constraint["monotone"] == 0.0  # monotone by construction
    assert all(float(row["rmse"]) >= 0 for row in rows)


def test_transition_uncertainty(tmp_path):
    """Tiny study (VI only, to keep it short; NUTS runs the same code path): every transitions row is
    written, coverages are fractions."""
    study = load_example("transition_uncertainty")
    args = study.parse_args(
        ["--replications", "2", "--arms", "6", "--budget", "2", "--weeks", "8", "--trajectories", "2",
         "--horizon", "3", "--methods", "vi", "--chains", "2", "--samples", "30",
         "--vi-steps", "50", "--imputations", "2", "--out", str(tmp_path)]
    )
    results = study.main(args)
    runs = read_csv(tmp_path / "coverage_runs.csv")
    assert len(runs) == 2 * 4
    summary = read_csv(tmp_path / "coverage.csv")
    assert {(r["method"], r["transitions"]) for r in summary} == {("vi", t) for t in ("known", "fixed", "joint", "cut")}
    for row in summary:
        assert 0 <= float(row["coverage_90"]) <= 1 and float(row["width_90"]) > float(row["width_50"]) > 0
    assert results["summary"] == study.summarise(results["runs"])


def test_expert_edit_effect(tmp_path):
    """The demo's edit over cohorts: a row per (seed, rate, group), the logged weeks moving no call."""
    example = load_example("expert_edit_effect")
    args = example.parse_args(["--seeds", "1", "--method", "vi", "--steps", "20", "--samples", "20",
                               "--per-group", "3", "4", "3", "--weeks", "6", "--out", str(tmp_path)])
    rows = example.main(args)
    written = read_csv(tmp_path / "expert_edit_effect.csv")
    assert [(r["rate"], r["group"]) for r in written] == [
        (str(rate), group) for rate in (0.0, 0.8) for group in ("low", "medium", "high")]
    assert all(r["moved"] == 0 for r in rows if r["rate"] == 0.0)
    assert all(r["q05"] <= r["mean"] <= r["q95"] for r in rows)



def test_programme_coverage(tmp_path):
    """The programme-situation study with tiny settings: a row per (dataset, method, configuration),
    exactly K a week in the experts' file, a resumed run fits nothing again, and the summary."""
    study = load_example("programme_coverage")
    flags = ["--datasets", "1", "--per-group", "3", "--weeks", "4", "--configs", "today", "--methods", "vi",
             "--out", str(tmp_path)]
    # VI: the tiny run's own settings
    study.method_for = lambda name, config, args: __import__("bayes_rmab").VI(num_steps=20, num_samples=20)
    results = study.main(study.parse_args(flags))
    assert [(r["dataset"], r["method"], r["config"]) for r in results["runs"]] == [("0", "vi", "today")]
    row = results["runs"][0]
    assert 0 <= float(row["arm_coverage"]) <= 1 and 0 <= float(row["group_coverage"]) <= 1
    assert row["kind"] == "bernoulli" and row["transitions"] == "joint"
    again = study.main(study.parse_args(flags))
    assert len(again["runs"]) == 1  # resumed: nothing fitted twice
    assert results["summary"][0]["datasets"] == 1
    logs, experts, truth, transitions, budget = study.simulate_programme(0, per_group=3, weeks=4, folder=tmp_path)
    import numpy as np
    import pandas as pd

    decisions = pd.read_csv(experts)
    assert (decisions.groupby("week")["called"].sum() == budget).all()
    assert (logs.calls.sum(1) == budget).all() and truth.shape == (9, 2) and np.all(truth[:, 1] > 0)
    assert np.all(transitions[:, :, 1, 1] >= transitions[:, :, 0, 1])  # calls help


@pytest.mark.slow
@pytest.mark.parametrize("transitions", ["estimated", "hierarchical"])
def test_active_review(tmp_path, transitions):
    """The review-design study with tiny settings (VI instead of NUTS), with the transitions held fixed
    and inferred: a row per (strategy, queries), the design's queries are new decisions each round, the
    mode is recorded, a resumed run fits nothing again, the summary and figure; a runs file of another
    mode is refused.  About 35 s of CPU each (85 s on 2 busy cores):
    ``pytest -m slow tests/test_examples.py -k active_review``."""
    study = load_example("active_review")
    import bayes_rmab as br

    fits = []

    def tiny_fit(dataset, args, seed):
        fits.append(int(dataset.trajectories.observed_mask.sum()))
        return br.fit(dataset, model="hierarchical", method=br.VI(num_steps=20, num_samples=30),
                      temperature=study.TEMPERATURE, transition_mode=study.fit_mode(args), seed=seed,
                      progress_bar=False)

    study.fit_posterior = tiny_fit
    flags = ["--quick", "--datasets", "1", "--rounds", "1", "--strategies", "design", "random", "--out", str(tmp_path),
             "--transitions", transitions]
    results = study.main(study.parse_args(flags))
    # initial reviews: 1 week of 6 beneficiaries; each strategy then asks 3 new decisions
    assert fits == [6, 9, 9]
    table = {(row["strategy"], row["queries"]): row for row in results["table"]}
    assert set(table) == {("design", 0), ("design", 3), ("random", 0), ("random", 3)}
    assert all(0 <= row["group_coverage"] <= 1 and row["group_width"] > 0 for row in table.values())
    assert (tmp_path / "active_review.csv").exists() and (tmp_path / "active_review.png").stat().st_size > 0
    with open(tmp_path / "active_review_runs.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert {row["transitions"] for row in rows} == {transitions}
    assert all(float(row["compile_seconds"]) >= 0 for row in rows)
    study.main(study.parse_args(flags))
    assert len(fits) == 3  # resumed: nothing fitted twice
    # a strategy added later: the first fit repeated (same seed, the same rows at 0 queries), the others kept
    added = study.main(study.parse_args(flags[:6] + ["group_sd"] + flags[8:]))
    assert fits == [6, 9, 9, 6, 9]
    with open(tmp_path / "active_review_runs.csv") as handle:
        now = list(csv.DictReader(handle))
    assert now[: len(rows)] == rows and {row["strategy"] for row in now[len(rows):]} == {"group_sd"}
    table = {(row["strategy"], row["queries"]): row for row in added["table"]}
    assert table[("group_sd", 0)]["group_width"] == table[("design", 0)]["group_width"]
    assert ("group_sd", 3) in table
    other = "true" if transitions == "hierarchical" else "hierarchical"
    with pytest.raises(SystemExit, match="give --out a folder of its own"):
        study.main(study.parse_args(flags[:-1] + [other]))
