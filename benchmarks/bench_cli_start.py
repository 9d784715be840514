"""Time the start of the ``bayes-rmab`` command line: ``--help``, and an input error (a missing file).

Each command runs in a fresh interpreter, as a user's shell runs it, and is timed from spawn to exit;
the table gives the median and the slowest of ``--repeats`` runs, and which heavy modules (JAX, NumPyro,
ArviZ) the interpreter imported on the way (``-X importtime``, one extra run).  Neither should import
them: the CLI parses its arguments and checks its files before it imports the library's core.

    python benchmarks/bench_cli_start.py            # 7 runs per command
    python benchmarks/bench_cli_start.py --quick    # 2 runs per command

Target: ``bayes-rmab --help`` under 1.5 s.  The load average is printed because a busy machine slows
every start.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

TARGET_S = 1.5
HEAVY = ("jax", "numpyro", "arviz")
# the console script's own lines, so that the timing does not depend on where the venv put it
ENTRY = "import sys; from bayes_rmab.workflow.cli import main; sys.exit(main())"


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="fresh interpreters per command")
    parser.add_argument("--quick", action="store_true", help="2 runs per command")
    parser.add_argument("--seed", type=int, default=0, help="unused: nothing here is random (the common interface)")
    return parser.parse_args(argv)


def _run(arguments: list[str], *, importtime: bool = False) -> tuple[float, int, str]:
    flags = ["-X", "importtime"] if importtime else []
    started = time.perf_counter()
    done = subprocess.run([sys.executable, *flags, "-c", ENTRY, *arguments], capture_output=True, text=True)
    return time.perf_counter() - started, done.returncode, done.stderr


def _heavy_imports(arguments: list[str]) -> list[str]:
    _, _, stderr = _run(arguments, importtime=True)
    imported = {line.rsplit("|", 1)[-1].strip() for line in stderr.splitlines() if line.startswith("import time:")}
    return [name for name in HEAVY if name in imported]


def main(args: argparse.Namespace) -> dict:
    repeats = 2 if args.quick else args.repeats
    folder = tempfile.mkdtemp(prefix="bench-cli-")
    commands = {
        "bayes-rmab --help": ["--help"],
        "bayes-rmab fit <missing file>": ["fit", os.path.join(folder, "missing.nc"),
                                          "--out", os.path.join(folder, "p.nc")],
    }
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; "
          f"fresh interpreters per command: {repeats}")
    print(f"{'command':<32} {'exit':>4} {'median s':>9} {'max s':>7}  heavy imports")
    results = {}
    for label, arguments in commands.items():
        timings, codes = [], set()
        for _ in range(repeats):
            seconds, code, _ = _run(arguments)
            timings.append(seconds)
            codes.add(code)
        heavy = _heavy_imports(arguments)
        results[label] = dict(median_s=statistics.median(timings), max_s=max(timings), exit_codes=sorted(codes),
                              heavy_imports=heavy)
        print(f"{label:<32} {','.join(map(str, sorted(codes))):>4} {statistics.median(timings):>9.3f} "
              f"{max(timings):>7.3f}  {', '.join(heavy) or 'none'}")
    help_s = results["bayes-rmab --help"]["median_s"]
    verdict = "meets" if help_s < TARGET_S else "MISSES"
    print(f"--help: {help_s:.3f} s median, {verdict} the target of {TARGET_S} s")
    return results


if __name__ == "__main__":
    main(parse_args())
