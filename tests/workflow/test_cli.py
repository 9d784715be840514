"""The ``bayes-rmab`` command line: the whole path on a small generated CSV, read back and checked, and
bad input through the CLI (exit code 2 with a one-line message naming file, row and column)."""

import hashlib
import json
import re

import numpy as np
import pandas as pd
import pytest

from bayes_rmab.workflow.cli import EXIT_BAD_INPUT, EXIT_OK, EXIT_UNTRUSTED, main
from bayes_rmab.workflow.cohort import demo_cohort, write_demo_csvs
from bayes_rmab.core.data import load_dataset
from bayes_rmab.inference.fitting import load_fit

BUDGET = 2


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def csvs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("csv")
    # the weighted rule calls low-risk beneficiaries as often as anyone, so the experts' edit has calls to move
    cohort = demo_cohort(0, n_per_group=(4, 5, 4), budget=BUDGET, weeks=8, current_rule="weighted")
    return write_demo_csvs(folder, cohort, 1)


@pytest.fixture(scope="module")
def path_run(csvs, tmp_path_factory):
    """ingest -> fit (VI: draws, so intervals) -> report -> plan, through main(); returns the paths."""
    logs, beneficiaries = csvs
    before = digest(logs), digest(beneficiaries)
    out = tmp_path_factory.mktemp("out")
    paths = {name: out / name for name in ("data.nc", "posterior.nc", "report.html", "plan.csv")}
    codes = [
        main(["ingest", str(logs), str(beneficiaries), "--out", str(paths["data.nc"]), "--budget", str(BUDGET),
              "--rate", "1.0", "--seed", "3", "--state-names", "non-adherent,adherent", "--quiet"]),
        main(["fit", str(paths["data.nc"]), "--out", str(paths["posterior.nc"]), "--method", "vi", "--steps", "300",
              "--samples", "200", "--seed", "0", "--quiet"]),
        main(["report", str(paths["data.nc"]), str(paths["posterior.nc"]), "--out", str(paths["report.html"]),
              "--draws", "50", "--quiet"]),
        main(["plan", str(paths["data.nc"]), str(paths["posterior.nc"]), "--out", str(paths["plan.csv"]), "--quiet"]),
    ]
    assert (digest(logs), digest(beneficiaries)) == before  # inputs never modified
    return codes, paths


def test_whole_path(path_run):
    codes, paths = path_run
    assert codes == [EXIT_OK] * 4

    # the dataset: loads, with the experts' edit recorded
    dataset = load_dataset(paths["data.nc"])
    assert dataset.problem.budget == BUDGET and dataset.problem.n_arms == 13
    assert dataset.attrs["expert_method"] == "edit_weeks"
    assert dataset.attrs["expert_rate"] == 1.0 and dataset.attrs["expert_seed"] == 3
    assert dataset.attrs["expert_move_from"] == "low" and dataset.attrs["expert_move_to"] == "high"
    assert dataset.attrs["expert_calls_moved"] > 0
    assert set(json.loads(dataset.attrs["current_rule_call_rates"])) == {"low", "medium", "high"}
    groups = np.asarray(dataset.risk_groups)
    assert dataset.trajectories.actions[..., groups == "low"].sum() == dataset.attrs["expert_calls_blocked"]

    # the report: group names and the posterior's own 90% intervals
    result = load_fit(paths["posterior.nc"])
    assert result.method == "vi"
    page = paths["report.html"].read_text(encoding="utf-8")
    draws = result.reward_draws()
    difference = draws[:, :, 1] - draws[:, :, 0]
    for group in ("low", "medium", "high"):
        per_draw = difference[:, groups == group].mean(axis=1)
        low, high = np.quantile(per_draw, [0.05, 0.95])
        assert f"<td>{group}</td><td>adherent</td><td>non-adherent</td><td>{per_draw.mean():.3g}</td>" \
               f"<td>{low:.3g} to {high:.3g}</td>" in page
    assert "Can this fit be trusted?" in page and "posterior predictive" in page.lower()
    assert re.search(r"calls under the current rule", page)
    assert "What to ask the experts next" in page and "Question 1 of 5" in page  # the review design's first rows
    table = pd.read_csv(paths["report.html"].with_suffix(".csv"))
    arm0 = table[(table["level"] == "beneficiary") & (table["id"] == dataset.arm_ids[0])].iloc[0]
    np.testing.assert_allclose(arm0["q95"], np.quantile(difference[:, 0], 0.95), rtol=1e-6)

    # the plan: K calls, from the last logged week's states
    plan = pd.read_csv(paths["plan.csv"])
    assert len(plan) == 13 and plan["call"].sum() == BUDGET
    assert plan["probability_in_top_k"].between(0, 1).all()
    last = json.loads(dataset.attrs["last_logged_states"])
    states = dict(zip(dataset.arm_ids, last))
    assert all(dataset.state_names[states[i]] == s for i, s in zip(plan["id"], plan["state"]))  # --state-names

    # the logs' uncertainty about the transitions went through: recorded, fitted jointly, reported
    assert dataset.transition_counts is not None and dataset.transition_concentration is not None
    assert result.transition_mode == "hierarchical" and result.calls_help
    assert result.transition_draws().shape == (200, 13, 2, 2, 2)
    assert "Where the uncertainty comes from" in page and "from the call logs" in page


def test_experts_decisions_file_through_the_cli(csvs, tmp_path):
    """ingest --expert file: the experts' calls on logged weeks become the trajectories, states from the logs."""
    logs, beneficiaries = csvs
    ids = pd.read_csv(beneficiaries)["id"].tolist()
    rows = [dict(id=i, week=week, called=int(n == week % len(ids))) for week in (2, 3, 4) for n, i in enumerate(ids)]
    pd.DataFrame(rows).to_csv(tmp_path / "experts.csv", index=False)
    out = tmp_path / "data.nc"
    code = main(["ingest", str(logs), str(beneficiaries), "--out", str(out), "--budget", str(BUDGET),
                 "--expert", "file", "--experts-file", str(tmp_path / "experts.csv"), "--quiet"])
    assert code == EXIT_OK
    dataset = load_dataset(out)
    assert dataset.attrs["expert_method"] == "the experts' decisions file"
    assert dataset.trajectories.actions.shape == (1, 3, len(ids))
    assert [int(np.flatnonzero(a)[0]) for a in dataset.trajectories.actions[0]] == [2, 3, 4]
    logged = pd.read_csv(logs)
    week_2 = logged[logged["week"] == 2].set_index("id").loc[ids, "state"].to_numpy()  # weeks are numbered from 1
    np.testing.assert_array_equal(dataset.trajectories.states[0, 0], week_2)


def test_summary_and_strict(path_run, tmp_path, capsys):
    _, paths = path_run
    assert main(["summary", str(paths["posterior.nc"])]) == EXIT_OK
    out = capsys.readouterr().out
    assert "rewards[B0001, adherent]" in out or "B0001" in out
    # a fit whose diagnostics found a problem: --strict exits 3, without it 0
    result = load_fit(paths["posterior.nc"])
    result.idata.posterior.attrs["bayes_rmab_problems"] = json.dumps(["R-hat up to 1.3 (> 1.01): the chains disagree"])
    flagged = tmp_path / "flagged.nc"
    result.save(flagged)
    assert main(["summary", str(flagged)]) == EXIT_OK
    assert main(["summary", str(flagged), "--strict"]) == EXIT_UNTRUSTED
    assert "NOT trustworthy" in capsys.readouterr().out


def test_outputs_need_force(csvs, path_run, capsys):
    logs, beneficiaries = csvs
    _, paths = path_run
    before = digest(paths["data.nc"])
    args = ["ingest", str(logs), str(beneficiaries), "--out", str(paths["data.nc"]), "--budget", str(BUDGET), "--quiet"]
    assert main(args) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "already exists" in err and "--force" in err and "Traceback" not in err
    assert digest(paths["data.nc"]) == before
    for command in (["report", str(paths["data.nc"]), str(paths["posterior.nc"]), "--out", str(paths["report.html"])],
                    ["plan", str(paths["data.nc"]), str(paths["posterior.nc"]), "--out", str(paths["plan.csv"])]):
        assert main(command + ["--quiet"]) == EXIT_BAD_INPUT
        assert "already exists" in capsys.readouterr().err
    assert main(args + ["--force", "--rate", "0.0"]) == EXIT_OK
    assert load_dataset(paths["data.nc"]).attrs["expert_rate"] == 0.0
    restore = ["--force", "--rate", "1.0", "--seed", "3", "--state-names", "non-adherent,adherent"]
    assert main(args + restore) == EXIT_OK  # as it was, for the other tests


def test_report_stages_count_up_to_their_total(path_run, tmp_path, capsys):
    """Every stage of ``report`` is numbered out of the right total (it once printed "[4/3]")."""
    _, paths = path_run
    capsys.readouterr()
    assert main(["report", str(paths["data.nc"]), str(paths["posterior.nc"]), "--out", str(tmp_path / "r.html"),
                 "--draws", "50"]) == EXIT_OK
    stages = re.findall(r"^\[(\d+)/(\d+)\]", capsys.readouterr().err, flags=re.MULTILINE)
    assert stages == [(str(k), "4") for k in range(1, 5)], stages


def test_bad_csv_names_file_row_column(csvs, tmp_path, capsys):
    logs, beneficiaries = csvs
    lines = logs.read_text().splitlines()
    fields = lines[5].split(",")
    fields[2] = "high"  # the state column of line 6
    lines[5] = ",".join(fields)
    bad = tmp_path / "bad_logs.csv"
    bad.write_text("\n".join(lines) + "\n")
    code = main(["ingest", str(bad), str(beneficiaries), "--out", str(tmp_path / "d.nc"), "--quiet"])
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT
    assert "bad_logs.csv" in err and "row 6" in err and "'state'" in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "d.nc").exists()


def test_too_many_calls_for_budget(csvs, tmp_path, capsys):
    logs, beneficiaries = csvs
    code = main(["ingest", str(logs), str(beneficiaries), "--out", str(tmp_path / "d.nc"), "--budget", "1", "--quiet"])
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT and "logs.csv" in err and "'called'" in err


def test_missing_file_and_usage(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "nothing.nc"), "--out", str(tmp_path / "p.nc"), "--quiet"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "nothing.nc" in err and err.count("\n") == 1
    assert main(["ingest", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"), "--out", str(tmp_path / "d.nc")]) == 2
    assert "a.csv" in capsys.readouterr().err
    assert main(["fit"]) == EXIT_BAD_INPUT  # argparse usage error
    assert main(["fit", "x.nc", "--out", "y.nc", "--method", "magic"]) == EXIT_BAD_INPUT
    assert main(["ingest", "a", "b", "--out", "c", "--expert", "ideal", "--pattern", "low"]) == EXIT_BAD_INPUT


def test_help_documents_exit_codes(capsys):
    assert main(["--help"]) == EXIT_OK
    out = capsys.readouterr().out
    for line in ("0  success", "1  unexpected error", "2  bad input", "3  the fit is not trustworthy"):
        assert line in out
    for command in ("demo", "simulate", "ingest", "fit", "summary", "report", "plan"):
        assert main([command, "--help"]) == EXIT_OK
        assert len(capsys.readouterr().out) > 300


@pytest.mark.parametrize("flags, want", [
    ([], dict(current_rule="planner", call_effect="reengage")),
    (["--current-rule", "weighted", "--call-effect", "herlihy"], dict(current_rule="weighted", call_effect="herlihy")),
])
def test_demo_passes_its_cohort_choices_on(tmp_path, monkeypatch, flags, want):
    """The demo's cohort options reach `demo_cohort` (stopped there: the rest of the path is tested above)."""
    import bayes_rmab.workflow.cohort as cohort_module

    seen = {}

    def stop(seed, **options):
        seen.update(options)
        raise KeyboardInterrupt

    monkeypatch.setattr(cohort_module, "demo_cohort", stop)
    main(["demo", "--out", str(tmp_path / "demo"), "--quiet", *flags])
    assert {name: seen[name] for name in want} == want


# ---------------------------------------------------------------------------------------------------
# defaults: what the help says is what the run does (issues 19 and 25)

# what each command needs to parse at all: its positional arguments and required options
MINIMAL_ARGS = {
    "demo": [], "simulate": ["--out", "x.nc"], "ingest": ["a.csv", "b.csv", "--out", "x.nc"],
    "fit": ["d.nc", "--out", "x.nc"], "summary": ["p.nc"], "report": ["d.nc", "p.nc", "--out", "r.html"],
    "plan": ["d.nc", "p.nc", "--out", "p.csv"],
}


def help_text(capsys, *argv):
    assert main([*argv, "--help"]) == EXIT_OK
    return capsys.readouterr().out


def option_helps(text):
    """{dest: the option's help, on one line} from a command's --help."""
    options, current = {}, None
    for line in text.splitlines():
        if re.match(r"\s{2}-", line):
            flags = re.findall(r"--([a-z][a-z0-9-]*)", line.split("  ")[1] if "  " in line.strip() else line)
            current = flags[0].replace("-", "_") if flags else None
            options[current] = line
        elif current and line.startswith(" " * 6):
            options[current] += " " + line.strip()
        elif not line.strip():
            current = None
    return {dest: " ".join(words.split()) for dest, words in options.items() if dest}


@pytest.mark.parametrize("command", sorted(MINIMAL_ARGS))
def test_help_states_the_defaults_the_command_uses(command, capsys):
    """Every "(default: X)" in a command's --help is the value the parsed arguments hold (a parent parser
    shared between commands once made fit's help say map while it ran nuts)."""
    from bayes_rmab.workflow.cli import build_parser

    parsed = vars(build_parser().parse_args([command, *MINIMAL_ARGS[command]]))
    # "(default: 4)", or "'estimate' (default)" where the value starts a sentence
    stated = {dest: re.search(r"\(default: ([^()]*(?:\([^()]*\))?[^()]*)\)|'?([\w.-]+)'? \(default\)", words)
              for dest, words in option_helps(help_text(capsys, command)).items()}
    stated = {dest: match[1] or match[2] for dest, match in stated.items() if match}
    assert stated or command == "summary", "no defaults found in the help"
    for dest, value in stated.items():
        if parsed[dest] is not None:  # None: decided later, and the help says how ("the dataset's K")
            assert value == str(parsed[dest]), (command, dest, value, parsed[dest])
    required = {arg[2:].replace("-", "_") for arg in MINIMAL_ARGS[command] if arg.startswith("--")}
    for dest, value in parsed.items():  # and a default that is a value is stated (0 too)
        if dest in stated or dest in required or dest not in option_helps(help_text(capsys, command)):
            continue
        assert value is None or isinstance(value, bool), (command, dest, value)


def test_cli_defaults_are_the_librarys(capsys):
    """The method settings come from the method objects; the two literals kept for a JAX-free --help equal
    the library's defaults."""
    import inspect

    from bayes_rmab.inference.fitting import fit
    from bayes_rmab.inference.methods import METHODS, NUTS, VI
    from bayes_rmab.inference.uncertain_transitions import CutTransitions
    from bayes_rmab.workflow.cli import _method, build_parser

    args = build_parser().parse_args(["fit", "d.nc", "--out", "x.nc"])
    assert args.temperature == inspect.signature(fit).parameters["temperature"].default
    assert args.imputations == CutTransitions().imputations
    for name, settings in METHODS.items():
        args.method = name
        assert _method(args) == settings()  # no flag given: the object's own defaults, all of them
    samples = option_helps(help_text(capsys, "fit"))["samples"]
    assert f"(default: NUTS {NUTS().num_samples}, VI {VI().num_samples})" in samples
    args.method, args.samples, args.chains = "nuts", 7, 2
    assert _method(args) == NUTS(num_chains=2, num_samples=7)


def test_default_method_rule():
    from types import SimpleNamespace

    from bayes_rmab.workflow.pipeline import NUTS_MAX_ARMS, default_method

    def cohort(n):
        return SimpleNamespace(problem=SimpleNamespace(n_arms=n))

    assert default_method(cohort(100)) == ("nuts", "100 beneficiaries; VI is used above 1,000")
    assert default_method(cohort(NUTS_MAX_ARMS))[0] == "nuts"
    assert default_method(cohort(NUTS_MAX_ARMS + 1)) == ("vi", "1,001 beneficiaries; NUTS is used up to 1,000")


@pytest.mark.parametrize("flags, want, line", [
    ([], "nuts", "method: NUTS (13 beneficiaries; VI is used above 1,000)\n"),
    (["--method", "map"], "map", None),
    (["--method", "vi", "--steps", "5"], "vi", None),
])
def test_fit_default_is_stated_identically_in_help_readme_and_run(path_run, tmp_path, monkeypatch, capsys, flags,
                                                                  want, line):
    """fit's default method: one sentence (pipeline.DEFAULT_METHOD_RULE) in `bayes-rmab --help`, `fit --help`
    and the README, and the run says which it chose and why; an explicit --method is obeyed."""
    from pathlib import Path

    import bayes_rmab.inference.fitting as fitting
    import bayes_rmab.workflow.cli as cli
    from bayes_rmab.workflow.pipeline import DEFAULT_METHOD_RULE

    words = lambda text: " ".join(text.split())  # noqa: E731
    assert f"(method auto: {DEFAULT_METHOD_RULE})" in words(help_text(capsys))
    fit_help = words(help_text(capsys, "fit"))
    assert f"by default (--method auto): {DEFAULT_METHOD_RULE}." in fit_help
    assert f"auto: {DEFAULT_METHOD_RULE}, and the run says which and why" in fit_help and "(default: auto)" in fit_help
    readme = words((Path(__file__).parents[2] / "README.md").read_text(encoding="utf-8"))
    assert f"`bayes-rmab fit --method auto`, the default: {DEFAULT_METHOD_RULE}" in readme

    seen, devices = {}, []

    def stop(dataset, **options):
        seen.update(options)
        raise KeyboardInterrupt

    monkeypatch.setattr(fitting, "fit", stop)
    monkeypatch.setattr(cli, "_set_cpu_devices", devices.append)  # no XLA_FLAGS left for later tests' children
    _, paths = path_run
    main(["fit", str(paths["data.nc"]), "--out", str(tmp_path / "p.nc"), *flags])
    out = capsys.readouterr().out
    assert seen["method"].name == want
    if line is None:
        assert "method:" not in out
    else:
        assert out == line and devices == [4]  # NUTS's chains in parallel, as with --method nuts
