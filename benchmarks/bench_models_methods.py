"""Every built-in model x method (MAP, VI, NUTS) on two problems: converged or not, iterations, time,
divergences, R-hat (issue 12, item 6).

Problems (temperature 0.1, Bernoulli likelihood, transitions known):

* ``seed``: the seed paper's N = 100, M = 2, K = 20, J = 3, H = 10, discount 0.99 problem
  (`random_rmab`, `random_rewards`, `rollout`), three risk groups (arm i in group i mod 3) and two
  standard-normal features so that every model can be fitted (``bench_nuts_geometry.seed_dataset``).
* ``groups500``: N = 500 in four risk groups with their own WHIRL-style dynamics, K = 60, J = 3,
  H = 10, group-level rewards with per-arm log-normal spread and soft-Whittle experts
  (``bench_map_convergence.make_dataset``).

Each fit is ``fit(dataset, model=..., method=...)`` with the method's defaults (``MAP()``, ``VI()``,
``NUTS()`` with ``--chains`` x (``--warmup`` + ``--samples``)), one process, in the order printed, so a
time includes compilation for the first fit of each model and shape.  "converged" is a fit that
reports no problem (`FitResult.problems`: R-hat, ESS, divergences, an unconverged MAP or VI).
"iterations" is MAP's epochs, VI's steps, NUTS's mean leapfrog steps per draw.  Rows go to
``--out/models_methods.csv`` after every fit, replacing earlier rows of the same (problem, model,
method) and keeping the others, so a table can be built in several runs.  R-hat is the largest
over the identified sites (as ``diagnose`` checks them), NUTS only.

    python benchmarks/bench_models_methods.py                      # the README table (~30 min on 2 cores)
    python benchmarks/bench_models_methods.py --problems seed --methods map vi
    python benchmarks/bench_models_methods.py --quick              # tiny settings (for a test)
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
import warnings
from pathlib import Path

# No JAX import at module level: the CPU device count (one per chain) must be set before JAX starts.

ROOT = Path(__file__).resolve().parent.parent
MODELS = ("monotone", "hierarchical", "features", "unconstrained")
METHODS = ("map", "vi", "nuts")
PROBLEMS = ("seed", "groups500")
COLUMNS = ("problem", "model", "method", "converged", "iterations", "seconds", "divergences", "max_rhat",
           "rhat_site", "problems")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--problems", nargs="+", choices=PROBLEMS, default=list(PROBLEMS))
    parser.add_argument("--seed", type=int, default=0, help="every problem's and fit's seed")
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--warmup", type=int, default=500, help="NUTS warm-up draws per chain")
    parser.add_argument("--samples", type=int, default=1000, help="NUTS draws per chain")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "models_methods",
                        help="folder of models_methods.csv")
    parser.add_argument("--quick", action="store_true",
                        help="N = 12 and N = 40 problems, MAP 50 epochs, VI 50 steps, NUTS 2 x (20 + 20)")
    args = parser.parse_args(argv)
    if args.quick:
        args.chains, args.warmup, args.samples = 2, 20, 20
    return args


def datasets(args):
    """problem label -> dataset, built by the two benchmarks that define the problems."""
    from bench_map_convergence import make_dataset
    from bench_nuts_geometry import seed_dataset

    built = {}
    if "seed" in args.problems:
        built[f"seed N={12 if args.quick else 100}"] = seed_dataset(args.seed, 0.1, args.quick)
    if "groups500" in args.problems:
        arms, budget = (40, 5) if args.quick else (500, 60)
        settings = argparse.Namespace(arms=arms, budget=budget, trajectories=3, horizon=10, seed=args.seed)
        built[f"4 groups N={arms}"] = make_dataset(settings)
    return built


def method_object(name, args):
    import bayes_rmab as br

    if name == "map":
        return br.MAP(max_epochs=50) if args.quick else br.MAP()
    if name == "vi":
        return br.VI(num_steps=50, num_samples=50) if args.quick else br.VI()
    return br.NUTS(num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples)


def one_fit(dataset, model, method_name, args) -> dict:
    import numpy as np

    import bayes_rmab as br
    from bench_nuts_geometry import diagnostics

    method = method_object(method_name, args)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the problems are in the table
        result = br.fit(dataset, model=model, method=method, seed=args.seed, progress_bar=False)
    seconds = time.perf_counter() - start
    row = dict(converged=not result.problems, seconds=seconds, divergences="", max_rhat="", rhat_site="",
               problems="; ".join(dict.fromkeys(p.code for p in result.problems)) or "none")
    if method_name == "nuts":
        found = diagnostics(result, model)
        steps = result.idata.sample_stats.get("n_steps")
        row.update(iterations=f"{float(np.mean(steps)):.0f}" if steps is not None else "",
                   divergences=found["divergences"], max_rhat=f"{found['rhat']:.4f}", rhat_site=found["rhat_site"])
    else:
        row["iterations"] = int(result.idata.fit_history.sizes["epoch"])
    return row


def main(args: argparse.Namespace) -> dict:
    import numpyro

    numpyro.set_host_device_count(args.chains)  # as the CLI: one CPU device per chain
    for folder in (ROOT, Path(__file__).resolve().parent):  # the package, and the benchmarks that define the problems
        if str(folder) not in sys.path:
            sys.path.insert(0, str(folder))
    problems = datasets(args)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "models_methods.csv"
    rows = []
    print(f"NUTS {args.chains} chains x ({args.warmup} + {args.samples}); MAP(), VI() defaults; temperature 0.1; "
          f"load average {os.getloadavg()[0]:.1f}")
    header = (f"{'problem':<16} {'model':<14} {'method':<6} {'converged':<9} {'iterations':>10} {'seconds':>8} "
              f"{'divergences':>11} {'max R-hat':>9}  problems")
    print(header)
    print("-" * len(header))
    for label, dataset in problems.items():
        for method_name in args.methods:  # NUTS last: the quick methods' rows come first
            for model in args.models:
                row = dict(problem=label, model=model, method=method_name, **one_fit(dataset, model, method_name, args))
                rows.append(row)
                print(f"{label:<16} {model:<14} {method_name:<6} {'yes' if row['converged'] else 'no':<9} "
                      f"{row['iterations']!s:>10} {row['seconds']:>8.1f} {row['divergences']!s:>11} "
                      f"{row['max_rhat']!s:>9}  {row['problems']}", flush=True)
                _write(path, rows)  # after every fit: a long run that is stopped keeps its rows
    print(f"load average at the end {os.getloadavg()[0]:.1f}; wrote {path}")
    return {"rows": rows, "csv": path}


def _write(path: Path, rows: list[dict]) -> None:
    """Rows of this run, beside those of earlier runs in the same file for other (problem, model, method)."""
    key = lambda row: (row["problem"], row["model"], row["method"])  # noqa: E731
    new = [{**{k: row[k] for k in COLUMNS}, "seconds": f"{row['seconds']:.1f}"} for row in rows]
    kept = []
    if path.exists():
        with open(path, newline="", encoding="utf-8") as handle:
            kept = [row for row in csv.DictReader(handle) if key(row) not in {key(r) for r in new}]
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(kept + new)


if __name__ == "__main__":
    main(parse_args())
