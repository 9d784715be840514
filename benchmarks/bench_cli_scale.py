"""The whole command line at programme scale: ``ingest -> fit -> report -> plan``, as a new user runs it.

Issue 23's setting: the demo cohort's generator (`bayes_rmab.workflow.cohort`: three risk groups of
equal size, 26 weeks of logs, the planner current rule) with ``K = N / 100`` calls a week, and every
command with its defaults::

    bayes-rmab ingest logs.csv beneficiaries.csv --budget K --out data.nc
    bayes-rmab fit data.nc --out posterior.nc
    bayes-rmab report data.nc posterior.nc --out report.html
    bayes-rmab plan data.nc posterior.nc --out plan.csv

Each command runs in its own process; its wall time, its CPU time (user and system, all threads: on
a busy machine the wall time grows and this does not, much) and its peak resident memory
(``ru_maxrss`` of that child, from ``os.wait4``) are measured, and after it the size of every file it wrote
(and, for a VI fit, from its file, the seconds of the steps and of VI's own check and what the fit
estimated after its first chunk: the ``detail`` column).  A command
that fails is recorded with its exit code and its last line of error (a refusal in words, or a
signal: ``-9`` is the kernel's out-of-memory killer or the timeout), and the commands that need its
output are skipped.  The logs are generated before the clock starts (its time and memory are
reported as ``generate``, not a command).  For N in ``--fit-only-arms`` only ingest and fit run;
there the current rule is ``weighted`` (random calls): chosen when the planner rule's exact-K draw of
the logs cost O(N K) a week; it is O(N) now (`bayes_rmab.workflow.cohort.simulate_current_rule`).

    python benchmarks/bench_cli_scale.py                                   # N = 1e4 and 1e5, then 1e6 ingest + fit
    python benchmarks/bench_cli_scale.py --arms 10000 --fit-only-arms      # one size
    python benchmarks/bench_cli_scale.py --quick                           # N = 300 with MAP: a smoke test
    python benchmarks/bench_cli_scale.py --arms 100000 --fit-only-arms --folder runs --only report plan
                                            # report and plan again, on the files an earlier --folder run kept

``--only`` runs the named steps (``generate`` and the commands) on the files already in ``--folder``
(``n<N>/``, from an earlier run with the same ``--folder``), which it then does not clear.
``--memory-limit-gib`` caps each command's address space (``RLIMIT_AS``, set in the child before it
starts), a guard for a shared machine: an allocation beyond it fails in that process only (JAX says
``RESOURCE_EXHAUSTED``), and the product reads the limit as the memory it has
(`bayes_rmab.inference.memory.available_memory`), so a fit that cannot fit under it is refused in words.
A fit that fails or is stopped keeps, in ``detail``, its own last estimate of time and memory (the line
``vi: estimated ...`` after its first chunk of steps), if it got that far; ``--stop-after-estimate``
stops it there (SIGTERM), for a size whose fit would outlast the run.

The table is printed and written to ``--out`` (``docs/results/cli_scale/`` by default): ``commands.csv``
(one row per command) and ``files.csv`` (every file, its size, and the command that wrote it).
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
COMMANDS = ("ingest", "fit", "report", "plan")
STEPS = ("generate", *COMMANDS)
TARGET_MINUTES, TARGET_GIB = 15.0, 8.0  # issue 23 at N = 100,000: the whole path, and every command's peak
COLUMNS = ("n_arms", "budget", "command", "seconds", "cpu_seconds", "peak_mib", "exit_code", "outcome", "detail")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arms", type=int, nargs="*", default=[10_000, 100_000], help="N for the whole path")
    parser.add_argument("--fit-only-arms", type=int, nargs="*", default=[1_000_000], help="N for ingest and fit only")
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds per command before it is killed")
    parser.add_argument("--folder", help="where the files go (kept); default: a temporary folder, removed")
    parser.add_argument("--out", default=str(ROOT / "docs" / "results" / "cli_scale"), help="folder of the CSVs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fit-args", nargs=argparse.REMAINDER, default=[],
                        help="more arguments for fit, last on the line (e.g. --fit-args --method map); default none")
    parser.add_argument("--quick", action="store_true", help="N = 300, fit --method map, no 1e6: a smoke test")
    parser.add_argument("--only", nargs="+", choices=STEPS,
                        help="run only these steps, on the files an earlier run left in --folder (needs --folder)")
    parser.add_argument("--stop-after-estimate", action="store_true",
                        help="stop a fit once it has said its own estimate of time and memory (after its first chunk)")
    parser.add_argument("--memory-limit-gib", type=float,
                        help="each command's address-space limit (RLIMIT_AS), GiB; default none")
    args = parser.parse_args(argv)
    if args.quick:
        args.arms, args.fit_only_arms, args.fit_args = [300], [], ["--method", "map"]
    if args.only and not args.folder:
        parser.error("--only runs on the files of an earlier run: give its --folder")
    return args


def main(args: argparse.Namespace) -> dict:
    """Run every size; print the table and write the CSVs.  -> {"rows", "files", "load_average"}."""
    load = [os.getloadavg()]
    rows, files = [], []
    work = Path(args.folder) if args.folder else Path(tempfile.mkdtemp(prefix="bench_cli_scale_"))
    try:
        for n_arms, commands in [(n, COMMANDS) for n in args.arms] + [(n, COMMANDS[:2]) for n in args.fit_only_arms]:
            folder = work / f"n{n_arms}"
            if args.only:
                if "generate" in args.only:
                    folder.mkdir(parents=True, exist_ok=True)
                if not folder.is_dir():
                    raise SystemExit(f"--only: {folder} is not there; run the earlier steps with this --folder first")
            else:
                if folder.exists():
                    shutil.rmtree(folder)
                folder.mkdir(parents=True)
            size_rows, size_files = _one_size(n_arms, commands, folder, args)
            rows += size_rows
            files += size_files
    finally:
        if not args.folder:
            shutil.rmtree(work, ignore_errors=True)
    load.append(os.getloadavg())
    results = dict(rows=rows, files=files, load_average=load, fit_args=args.fit_args)
    _print_table(results)
    _write_csvs(results, Path(args.out))
    return results


def _one_size(n_arms: int, commands, folder: Path, args) -> tuple[list, list]:
    budget = max(1, n_arms // 100)
    rule = "planner" if "report" in commands else "weighted"
    rows, files = [], []
    steps = args.only or STEPS
    limit = None if args.memory_limit_gib is None else int(args.memory_limit_gib * 2**30)
    if "generate" in steps:
        generate = _run([sys.executable, __file__, "--generate", str(n_arms), str(budget), rule, str(args.seed)],
                        folder, args.timeout, limit)
        generate.pop("estimate")
        rows.append(dict(n_arms=n_arms, budget=budget, command=f"generate ({rule} rule)", **generate))
        files += _new_files(folder, set(), n_arms, "generate")
    else:
        generate = dict(exit_code=0)
    commands = [command for command in commands if command in steps]
    cli = [sys.executable, "-m", "bayes_rmab.workflow.cli"]
    arguments = {
        "ingest": ["ingest", "logs.csv", "beneficiaries.csv", "--budget", str(budget), "--out", "data.nc"],
        "fit": ["fit", "data.nc", "--out", "posterior.nc", *args.fit_args],
        "report": ["report", "data.nc", "posterior.nc", "--out", "report.html"],
        "plan": ["plan", "data.nc", "posterior.nc", "--out", "plan.csv"],
    }
    needs = {"ingest": ["logs.csv"], "fit": ["data.nc"], "report": ["posterior.nc"], "plan": ["posterior.nc"]}
    outputs = {"ingest": ["data.nc"], "fit": ["posterior.nc"], "report": ["report.html", "report.csv"],
               "plan": ["plan.csv"]}
    failed = generate["exit_code"] != 0
    for command in commands:
        if failed and any(not (folder / name).exists() for name in needs[command]):
            rows.append(dict(n_arms=n_arms, budget=budget, command=command, seconds=None, cpu_seconds=None,
                             peak_mib=None, exit_code=None, outcome="skipped: an earlier command failed"))
            continue
        for name in outputs[command]:  # --only: the earlier run's outputs of this command (the CLI refuses to overwrite)
            (folder / name).unlink(missing_ok=True)
        before = {path.name for path in folder.iterdir()}
        outcome = _run(cli + arguments[command], folder, args.timeout, limit,
                       stop_after_estimate=args.stop_after_estimate and command == "fit")
        estimate = outcome.pop("estimate")
        detail = ""
        if command == "fit":
            detail = _fit_detail(folder / "posterior.nc") if not outcome["exit_code"] else estimate
        rows.append(dict(n_arms=n_arms, budget=budget, command=command, **outcome, detail=detail))
        files += _new_files(folder, before, n_arms, command)
        failed = failed or outcome["exit_code"] != 0
        print(f"  N={n_arms:,} {command}: {outcome['seconds']:.1f} s, peak {outcome['peak_mib']:,.0f} MiB, "
              f"{outcome['outcome']}", file=sys.stderr, flush=True)
    return rows, files


def _run(command: list[str], folder: Path, timeout: float, memory_limit: int | None = None, *,
         stop_after_estimate: bool = False) -> dict:
    """Run ``command`` in ``folder``, its address space limited to ``memory_limit`` bytes (None: not);
    its wall time, its own peak resident memory, exit code, last error line, and its last line of
    ``estimated`` (a fit's estimate after its first chunk; "" if none)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    log = folder / f".{Path(command[-1]).stem}_{len(os.listdir(folder))}.log"

    def limit():  # in the child, before it runs: only that process is limited
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (memory_limit, memory_limit))

    stopped = 0.0
    with open(log, "w") as output:
        start = time.monotonic()
        child = subprocess.Popen(command, cwd=folder, stdout=output, stderr=subprocess.STDOUT, env=env,
                                 preexec_fn=limit if memory_limit else None)
        while True:
            pid, status, usage = os.wait4(child.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() - start > timeout:
                child.kill()
                pid, status, usage = os.wait4(child.pid, 0)
                break
            if stop_after_estimate and not stopped and _estimates(log):
                child.terminate()  # then wait4 collects it; the CLI removes its unfinished output
                stopped = time.monotonic() - start
            time.sleep(0.2)
        seconds = time.monotonic() - start
    child.returncode = os.waitstatus_to_exitcode(status)
    lines = [line.strip() for line in log.read_text(errors="replace").splitlines() if line.strip()]
    if child.returncode == 0:
        outcome = "ok"
    elif stopped:
        outcome = (f"stopped by the bench (--stop-after-estimate) after its own estimate, at {_seconds(stopped)} "
                   f"(exit {child.returncode})")
    elif child.returncode < 0:
        outcome = f"killed by signal {-child.returncode}" + (" (timeout)" if seconds > timeout else "")
    else:
        outcome = "failed: " + (lines[-1] if lines else "no output")
    estimates = _estimates(log)
    log.unlink()
    return dict(seconds=seconds, cpu_seconds=usage.ru_utime + usage.ru_stime, peak_mib=usage.ru_maxrss / 1024,
                exit_code=child.returncode, outcome=outcome, estimate=estimates[-1] if estimates else "")


def _estimates(log: Path) -> list[str]:
    """A fit's own estimates in its log so far (`bayes_rmab.inference.estimate`: "vi: estimated ...")."""
    text = log.read_text(errors="replace")
    return [line.strip() for line in text.splitlines() if line.startswith(("vi: estimated", "nuts: estimated"))]


def _fit_detail(posterior: Path) -> str:
    """Where a VI fit's time went, from its file (`fit_history.attrs`): the steps, VI's own check, and
    what the fit estimated after its first chunk of steps; "" for another method."""
    try:
        import xarray as xr

        with xr.open_dataset(posterior, group="fit_history") as history:
            attrs = dict(history.attrs)
    except Exception:  # noqa: BLE001: no fit_history (NUTS), or no reader here
        return ""
    parts = [f"{name} {_seconds(float(attrs[key]))}" for name, key in (("steps", "steps_seconds"),
                                                                          ("check", "check_seconds")) if key in attrs]
    if "estimated_seconds_left" in attrs:
        parts.append(f"estimated after the first chunk: {_seconds(float(attrs['estimated_seconds_left']))} more")
    if "pareto_subset" in attrs:
        parts.append(str(attrs["pareto_subset"]))
    return "; ".join(parts)


def _new_files(folder: Path, before: set, n_arms: int, command: str) -> list[dict]:
    return [dict(n_arms=n_arms, command=command, file=path.name, bytes=path.stat().st_size)
            for path in sorted(folder.iterdir()) if path.is_file() and path.name not in before
            and not path.name.startswith(".")]


def _generate(n_arms: int, budget: int, rule: str, seed: int) -> None:
    """The child that writes logs.csv and beneficiaries.csv into the working folder."""
    from bayes_rmab.workflow.cohort import demo_cohort, write_demo_csvs

    third = n_arms // 3
    cohort = demo_cohort(seed, n_per_group=(third, n_arms - 2 * third, third), budget=budget, current_rule=rule)
    write_demo_csvs(".", cohort, seed + 1)


def _mib(value) -> str:
    return "-" if value is None else (f"{value / 1024:.1f} GiB" if value >= 1024 else f"{value:.0f} MiB")


def _seconds(value) -> str:
    if value is None:
        return "-"
    return f"{value:.1f} s" if value < 120 else f"{int(value // 60)} min {value % 60:02.0f} s"


def _print_table(results: dict) -> None:
    before, after = results["load_average"]
    settings = "every command's defaults" + (f" but fit {' '.join(results['fit_args'])}" if results["fit_args"] else "")
    print(f"bayes-rmab command line at scale: K = N/100, 26 weeks, {settings}; {os.cpu_count()} CPUs, "
          f"load average {before[0]:.1f} before, {after[0]:.1f} after")
    print("| N | command | wall time | CPU time | peak memory | outcome |")
    print("|---|---|---|---|---|---|")
    for row in results["rows"]:
        detail = f" ({row['detail']})" if row.get("detail") else ""
        print(f"| {row['n_arms']:,} | {row['command']} | {_seconds(row['seconds'])} | {_seconds(row['cpu_seconds'])} | "
              f"{_mib(row['peak_mib'])} | {row['outcome']}{detail} |")
    by_size = {}
    for row in results["rows"]:
        if row["command"] in COMMANDS:
            by_size.setdefault(row["n_arms"], []).append(row)
    for n_arms, rows in by_size.items():
        if len(rows) == len(COMMANDS) and all(row["exit_code"] == 0 for row in rows):
            total = sum(row["seconds"] for row in rows) / 60
            peak = max(row["peak_mib"] for row in rows) / 1024
            verdict = "meets" if total < TARGET_MINUTES and peak < TARGET_GIB else "MISSES"
            print(f"N={n_arms:,}: whole path {total:.1f} min, largest peak {peak:.1f} GiB: {verdict} issue 23's "
                  f"{TARGET_MINUTES:g} min / {TARGET_GIB:g} GiB")
    print("\n| N | file | size |")
    print("|---|---|---|")
    for row in results["files"]:
        size = row["bytes"]
        text = f"{size / 2**20:.1f} MiB" if size >= 2**20 else f"{size / 1024:.0f} KiB"
        print(f"| {row['n_arms']:,} | {row['file']} ({row['command']}) | {text} |")


def _write_csvs(results: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    before, after = results["load_average"]
    with open(out / "commands.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(COLUMNS) + ["load_before", "load_after"])
        writer.writeheader()
        for row in results["rows"]:
            writer.writerow({**{k: row.get(k) for k in COLUMNS}, "load_before": f"{before[0]:.2f}",
                             "load_after": f"{after[0]:.2f}"})
    with open(out / "files.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["n_arms", "command", "file", "bytes"])
        writer.writeheader()
        writer.writerows(results["files"])


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--generate":
        _generate(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], int(sys.argv[5]))
    else:
        main(parse_args())
