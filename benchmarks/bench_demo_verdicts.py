"""The demo's verdict over seeds: does ``bayes-rmab demo`` say "trusted", and how long does it take?

Runs the command itself, one fresh process per seed (so each time includes start-up and compilation, as
a user sees it), with any further ``demo`` flags passed through, and reads the verdict and its reasons
from each run's ``report.csv``.  Prints one line per seed and writes them as CSV.

    python benchmarks/bench_demo_verdicts.py                                  # seeds 0-4, the demo's defaults
    python benchmarks/bench_demo_verdicts.py --seeds 0 1 -- --current-rule weighted --call-effect herlihy
    python benchmarks/bench_demo_verdicts.py --quick                          # seed 0, demo --quick
"""

from __future__ import annotations

import argparse
import csv
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--out", type=Path, default=None, help="CSV of the verdicts (default: print only)")
    parser.add_argument("--quick", action="store_true", help="seed 0 only, with the demo's own --quick")
    parser.add_argument("demo_flags", nargs="*", help="flags for 'bayes-rmab demo', after '--'")
    return parser.parse_args(argv)


def main(args) -> dict:
    seeds, flags = ([0], [*args.demo_flags, "--quick"]) if args.quick else (args.seeds, args.demo_flags)
    print(f"load average {os.getloadavg()[0]:.1f}", flush=True)
    rows = []
    for seed in seeds:
        with tempfile.TemporaryDirectory() as folder:
            command = [sys.executable, "-m", "bayes_rmab.workflow.cli", "demo", "--out", folder, "--seed", str(seed),
                       "--quiet", *flags]
            started, cpu_before = time.perf_counter(), _children_cpu()
            finished = subprocess.run(command, capture_output=True, text=True)
            seconds, cpu_seconds = time.perf_counter() - started, _children_cpu() - cpu_before
            if finished.returncode != 0:
                raise SystemExit(f"seed {seed}: 'bayes-rmab demo' failed ({finished.returncode}):\n{finished.stderr}")
            with open(Path(folder) / "report.csv", newline="", encoding="utf-8") as handle:
                first = next(csv.DictReader(handle))
            lines = [line for line in finished.stdout.splitlines() if line.startswith(("verdict", "  - ["))]
        row = dict(seed=seed, verdict=first["verdict"], reasons=first["reasons"], seconds=round(seconds, 1),
                   cpu_seconds=round(cpu_seconds, 1), load_average=round(os.getloadavg()[0], 1), flags=" ".join(flags))
        rows.append(row)
        print(f"seed {seed}: {row['verdict']} ({row['reasons'] or 'no problems'}), {seconds:.0f} s "
              f"(CPU {cpu_seconds:.0f} s, load average {row['load_average']})", flush=True)
        for line in lines[1:]:
            print("   ", line.strip()[:300], flush=True)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with open(args.out, "w", newline="", encoding="utf-8") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return {"rows": rows}


def _children_cpu() -> float:
    """User + system CPU seconds of the finished child processes (a fairer clock than the wall on a shared machine)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


if __name__ == "__main__":
    main(parse_args())
