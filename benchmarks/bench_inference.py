"""Wall time of `bayes_rmab.fit` by MAP, NUTS and VI, each in a fresh interpreter, against targets.

The problem is the seed's Fig. 3 setting: N = 100 arms, M = 2 states, K = 20, J = 3 expert
trajectories of H = 10 steps, discount 0.99, temperature 0.1 (`random_rmab`, `random_rewards`,
`rollout` with ``sampling="bernoulli"``), and the default ``monotone`` model.

* MAP: 30 epochs (the seed's DF-IRL).  Target: under 5 s including compilation.
* NUTS: 4 chains x (500 warm-up + 500 draws), ``chain_method="vectorized"`` and ``"parallel"``
  (4 host devices via ``numpyro.set_host_device_count``, set in the child before JAX starts).
  Target: under 3 min, max R-hat over ``rewards[:, 1]`` <= 1.01, min bulk ESS >= 400, no divergences.
* VI: N = 10,000, K = 100, 2,000 steps (the default).  Target: under 2 min.

    python benchmarks/bench_inference.py            # everything, full settings (about 5-15 minutes)
    python benchmarks/bench_inference.py --only map vi
    python benchmarks/bench_inference.py --quick    # tiny settings, targets not judged

The data are drawn once, in this process, and handed to every child as a ``.npz`` file, so that a
child spends no JAX work before `fit`.  Each child reports the time of the ``fit(...)`` call (which
includes every compilation: the interpreter is fresh) and of its imports; the parent adds the whole
process's wall time.  The load average is printed with the results: a busy machine slows everything.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# No JAX import at module level: a child must call numpyro.set_host_device_count before JAX starts.

ROOT = Path(__file__).resolve().parent.parent
TARGETS = dict(map_seconds=5.0, nuts_seconds=180.0, nuts_rhat=1.01, nuts_bulk_ess=400.0, nuts_divergences=0, vi_seconds=120.0)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", choices=["map", "nuts", "vi"], default=["map", "nuts", "vi"])
    parser.add_argument("--arms", type=int, default=100, help="N for MAP and NUTS")
    parser.add_argument("--budget", type=int, default=20, help="K for MAP and NUTS")
    parser.add_argument("--trajectories", type=int, default=3, help="J")
    parser.add_argument("--horizon", type=int, default=10, help="H")
    parser.add_argument("--discount", type=float, default=0.99)
    parser.add_argument("--temperature", type=float, default=0.1)
    parser.add_argument("--epochs", type=int, default=30, help="MAP epochs")
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--samples", type=int, default=500)
    parser.add_argument("--chain-methods", nargs="+", choices=["vectorized", "parallel"], default=["vectorized", "parallel"])
    parser.add_argument("--vi-arms", type=int, default=10_000, help="N for VI")
    parser.add_argument("--vi-budget", type=int, default=100, help="K for VI")
    parser.add_argument("--vi-steps", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0, help="data and fits")
    parser.add_argument("--x64", action="store_true", help="run the fits in float64 (jax_enable_x64)")
    parser.add_argument(
        "--compilation-cache", metavar="DIR",
        help="give every child JAX's persistent compilation cache in DIR (run twice: the second run reuses it)",
    )
    parser.add_argument(
        "--profile", nargs="+", choices=["map", "nuts", "vi"], default=[], metavar="METHOD",
        help="for these methods, one more fresh run that splits fit's wall time into phases and lists JAX's "
        "tracing and compilation times (NUTS: the first chain method)",
    )
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds allowed per child")
    parser.add_argument("--quick", action="store_true", help="tiny settings (N=20, 2 chains x 50+50, VI N=200); targets not judged")
    parser.add_argument("--worker", help=argparse.SUPPRESS)  # JSON job description, for the child
    args = parser.parse_args(argv)
    if args.quick:
        args.arms, args.budget, args.trajectories, args.horizon, args.epochs = 20, 4, 2, 5, 5
        args.chains, args.warmup, args.samples = 2, 50, 50
        args.vi_arms, args.vi_budget, args.vi_steps = 200, 2, 100
    return args


# --- the parent -------------------------------------------------------------------------------------


def main(args: argparse.Namespace) -> dict:
    """Run each timed fit in a fresh interpreter; print a table and return the results.

    Returns ``{"rows": [...], "load_average": {...}, "quick": bool}``; each row has ``name``,
    ``fit_seconds`` (the ``fit`` call, compilation included), ``import_seconds``,
    ``process_seconds``, ``problems`` (``FitResult.problems``), NUTS diagnostics where relevant, and
    ``checks``: ``{what: (target, measured, met)}`` (``met`` is None in quick mode).
    """
    if args.worker:
        return _worker(json.loads(args.worker))
    load = dict(start=os.getloadavg())
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_inference_") as folder:
        small = large = None
        if {"map", "nuts"} & set(args.only):
            small = _write_data(Path(folder) / "small.npz", args, args.arms, args.budget)
        if "vi" in args.only:
            large = _write_data(Path(folder) / "large.npz", args, args.vi_arms, args.vi_budget)
        common = dict(seed=args.seed, temperature=args.temperature, x64=args.x64, cache=args.compilation_cache)
        if "map" in args.only:
            _run_timed(args, rows, dict(common, name="map", method="map", data=str(small), num_epochs=args.epochs))
        if "nuts" in args.only:
            for chain_method in args.chain_methods:
                job = dict(
                    common, name=f"nuts {chain_method}", method="nuts", data=str(small), num_chains=args.chains,
                    num_warmup=args.warmup, num_samples=args.samples, chain_method=chain_method,
                )
                _run_timed(args, rows, job, profile=chain_method == args.chain_methods[0])
        if "vi" in args.only:
            _run_timed(args, rows, dict(common, name="vi", method="vi", data=str(large), num_steps=args.vi_steps))
    load["end"] = os.getloadavg()
    for row in rows:
        row["checks"] = _checks(row, args.quick)
    results = dict(rows=rows, load_average=load, quick=args.quick)
    _print_table(results, args)
    return results


def _write_data(path: Path, args, n_arms: int, budget: int) -> Path:
    sys.path.insert(0, str(ROOT))
    import jax
    import numpy as np

    from bayes_rmab.core.simulate import random_rewards, random_rmab, rollout

    problem_key, rewards_key, rollout_key = jax.random.split(jax.random.key(args.seed), 3)
    problem = random_rmab(problem_key, n_arms, 2, budget=budget, discount=args.discount)
    rewards = random_rewards(rewards_key, n_arms, 2)
    trajectories = rollout(
        rollout_key, problem, rewards, n_trajectories=args.trajectories, horizon=args.horizon,
        temperature=args.temperature, sampling="bernoulli",
    )
    np.savez(
        path, transitions=problem.transitions, budget=problem.budget, discount=problem.discount,
        states=trajectories.states, actions=trajectories.actions, true_rewards=rewards,
    )
    return path


def _run_timed(args, rows, job, *, profile=True):
    """The timed run, then (if asked) a profiled one in another fresh interpreter: profiling adds overhead."""
    rows.append(_run_child(args, job))
    if profile and job["method"] in args.profile and "error" not in rows[-1]:
        profiled = _run_child(args, dict(job, name=f"{job['name']} (profiled)", profile=True))
        rows[-1]["profile"] = profiled.get("profile", dict(error=profiled.get("error")))


def _run_child(args, job: dict) -> dict:
    argv = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(job)]
    load_before = os.getloadavg()
    start = time.perf_counter()
    try:
        completed = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, timeout=args.timeout)
    except subprocess.TimeoutExpired:
        return dict(name=job["name"], job=job, error=f"timed out after {args.timeout:.0f} s", process_seconds=args.timeout,
                    load_average=dict(start=load_before, end=os.getloadavg()))
    elapsed = time.perf_counter() - start
    if completed.returncode != 0:
        return dict(name=job["name"], job=job, error=f"exit {completed.returncode}: {completed.stderr[-2000:]}",
                    process_seconds=elapsed, load_average=dict(start=load_before, end=os.getloadavg()))
    row = json.loads(completed.stdout.strip().splitlines()[-1])
    row.update(name=job["name"], job=job, process_seconds=elapsed, load_average=dict(start=load_before, end=os.getloadavg()))
    print(f"  {job['name']}: fit {row['fit_seconds']:.1f} s (process {elapsed:.1f} s)", file=sys.stderr)
    return row


def _checks(row, quick) -> dict:
    """``{what: (target text, measured text, met)}``; ``met`` is None where nothing is judged."""
    if "error" in row:
        return {"runs": ("completes", row["error"].splitlines()[0], False)}

    def check(target, measured, met):
        return (target, measured, None if quick or met is None else bool(met))

    method = row["job"]["method"]
    seconds = row["fit_seconds"]
    limit = TARGETS[f"{method}_seconds"]
    checks = {"wall time": check(f"< {limit:g} s", f"{seconds:.1f} s", seconds < limit)}
    if method == "nuts":
        checks["max R-hat rewards[:, 1]"] = check(
            f"<= {TARGETS['nuts_rhat']}", f"{row['rhat_max']:.4f}", row["rhat_max"] <= TARGETS["nuts_rhat"]
        )
        checks["min bulk ESS"] = check(
            f">= {TARGETS['nuts_bulk_ess']:g}", f"{row['ess_bulk_min']:.0f}", row["ess_bulk_min"] >= TARGETS["nuts_bulk_ess"]
        )
        checks["min tail ESS"] = check("(reported)", f"{row['ess_tail_min']:.0f}", None)
        checks["divergences"] = check(
            f"{TARGETS['nuts_divergences']}", f"{row['divergences']}", row["divergences"] <= TARGETS["nuts_divergences"]
        )
    return checks


def _print_table(results, args):
    load = results["load_average"]
    rows = results["rows"]
    print(
        f"bayes_rmab.fit, each in a fresh interpreter; {'float64' if args.x64 else 'float32'}; seed {args.seed}; "
        f"{'persistent compilation cache ' + args.compilation_cache + '; ' if args.compilation_cache else ''}"
        f"{os.cpu_count()} CPUs ({platform.processor() or platform.machine()}); load average (1/5/15 min) "
        f"{_load(load['start'])} at start, {_load(load['end'])} at end{'; QUICK settings, targets not judged' if results['quick'] else ''}"
    )
    print(f"{'fit':<16} {'setting':<34} {'check':<24} {'target':>10} {'measured':>10} {'met':>4} | {'import':>7} {'process':>8} {'load 1 min':>10}")
    for row in rows:
        setting = _setting(row["job"], args)
        for i, (what, (target, measured, met)) in enumerate(row["checks"].items()):
            tail = (
                f"{row.get('import_seconds', float('nan')):>6.1f}s {row['process_seconds']:>7.1f}s "
                f"{row['load_average']['start'][0]:>4.1f}->{row['load_average']['end'][0]:<4.1f}"
                if i == 0 else ""
            )
            verdict = "-" if met is None else ("yes" if met else "NO")
            print(f"{row['name'] if i == 0 else '':<16} {setting if i == 0 else '':<34} {what:<24} {target:>10} {measured:>10} {verdict:>4} | {tail}")
    for row in rows:
        if "profile" in row:
            _print_profile(row["name"], row["profile"])
    for row in rows:
        extra = [f"{row['devices']} JAX device(s)"] if "devices" in row else []
        if "mean_tree_steps" in row:
            extra.append(f"mean leapfrog steps per draw {row['mean_tree_steps']:.1f}, step size {row['step_size']:.3g}")
        if row.get("problems"):
            extra.append("FitResult.problems: " + " | ".join(row["problems"]))
        if extra:
            print(f"{row['name']}: " + "; ".join(extra))


def _print_profile(name, profile):
    if "error" in profile:
        print(f"{name} profile failed: {profile['error']}")
        return
    phases = ", ".join(f"{phase} {seconds:.2f} s" for phase, seconds in profile["phases"].items())
    print(f"{name} profile (another fresh run): fit {profile['fit_seconds']:.2f} s = {phases}")
    totals = profile["compile_totals"]
    print(
        f"  JAX: {totals['count']} compilations, tracing {totals['tracing']:.2f} s, lowering {totals['lowering']:.2f} s, "
        f"XLA compilation {totals['compilation']:.2f} s; the largest (tracing + lowering + compilation):"
    )
    for entry in profile["by_function"][:8]:
        print(f"    {entry['seconds']:>6.2f} s  {entry['name']} ({entry['compilations']} compilation(s))")


def _setting(job, args) -> str:
    if job["method"] == "map":
        return f"N={args.arms} K={args.budget} {job['num_epochs']} epochs"
    if job["method"] == "vi":
        return f"N={args.vi_arms} K={args.vi_budget} {job['num_steps']} steps"
    return f"N={args.arms} K={args.budget} {job['num_chains']}x({job['num_warmup']}+{job['num_samples']})"


def _load(triple) -> str:
    return "/".join(f"{x:.1f}" for x in triple)


# --- the child: one timed fit ---------------------------------------------------------------------


def _worker(job: dict) -> dict:
    start = time.perf_counter()
    import numpyro

    if job.get("chain_method") == "parallel":
        numpyro.set_host_device_count(job["num_chains"])
    import jax

    jax.config.update("jax_enable_x64", bool(job["x64"]))
    if job.get("cache"):
        jax.config.update("jax_compilation_cache_dir", job["cache"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    sys.path.insert(0, str(ROOT))
    import numpy as np

    from bayes_rmab.inference._arviz import az
    from bayes_rmab.inference.fitting import fit
    from bayes_rmab.inference.methods import MAP, NUTS, VI
    from bayes_rmab.core.problem import RMAB, Trajectories

    imported = time.perf_counter()
    data = np.load(job["data"])
    problem = RMAB(data["transitions"], int(data["budget"]), float(data["discount"]))
    trajectories = Trajectories(data["states"], data["actions"], problem.n_states, problem.budget, allow_over_budget=True)
    method = {
        "map": lambda: MAP.seed(job["num_epochs"]),  # the seed's DF-IRL: a fixed 30 epochs of Adam
        "vi": lambda: VI(num_steps=job["num_steps"]),
        "nuts": lambda: NUTS(**{name: job[name] for name in ("num_chains", "num_warmup", "num_samples", "chain_method")}),
    }[job["method"]]()
    import warnings

    profile = _start_profile(job) if job.get("profile") else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the FitWarnings are returned in result.problems
        fit_start = time.perf_counter()
        result = fit(problem, trajectories, method=method, temperature=job["temperature"], seed=job["seed"],
                     progress_bar=False)
        fit_seconds = time.perf_counter() - fit_start
    row = dict(
        fit_seconds=fit_seconds,
        import_seconds=imported - start,
        devices=jax.local_device_count(),
        problems=list(result.problems),
    )
    if profile is not None:
        row["profile"] = _finish_profile(profile, fit_seconds)
    if job["method"] == "nuts":
        increments = result.idata.posterior["rewards"].isel(reward_state=0).to_dataset(name="rewards_1")
        stats = result.idata.sample_stats
        row.update(
            rhat_max=float(az.rhat(increments)["rewards_1"].max()),
            ess_bulk_min=float(az.ess(increments, method="bulk")["rewards_1"].min()),
            ess_tail_min=float(az.ess(increments, method="tail")["rewards_1"].min()),
            divergences=int(stats["diverging"].sum()),
            mean_tree_steps=float(stats["n_steps"].mean()),
            step_size=float(stats["step_size"].mean()),
        )
    print(json.dumps(row))
    return row


def _start_profile(job) -> dict:
    """Time the phases of `fit` (by wrapping its helpers) and record JAX's compile log."""
    import logging
    import re

    import jax

    import bayes_rmab.inference.fitting as inference

    phases = {}

    def timed(name, function):
        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                phases[name] = phases.get(name, 0.0) + time.perf_counter() - start

        return wrapper

    names = {
        "expert_data": "expert_data (index tables)", "run_map": "MAP (compile + steps)", "run_vi": "VI (compile + steps)",
        "run_nuts": "NUTS (compile + sampling)", "to_inference_data": "InferenceData (log-lik + ArviZ)", "diagnose": "diagnose",
    }
    for attribute, label in names.items():
        setattr(inference, attribute, timed(label, getattr(inference, attribute)))
    # "Finished tracing f for jit in 0.1 sec", "... MLIR module conversion jit(f) in ...", "... XLA compilation of jit(f) in ..."
    pattern = re.compile(r"Finished (tracing|jaxpr to MLIR module conversion|XLA compilation of) (.*?) in ([0-9.eE+-]+) sec")
    compiles = []

    class Collect(logging.Handler):
        def emit(self, record):
            match = pattern.search(record.getMessage())
            if match:
                kind = {"tracing": "tracing", "jaxpr": "lowering", "XLA": "compilation"}[match.group(1).split()[0]]
                name = match.group(2).removesuffix(" for jit").strip()
                compiles.append(dict(kind=kind, name=name, seconds=float(match.group(3))))

    handler = Collect(level=logging.DEBUG)
    jax_logger = logging.getLogger("jax")  # the dispatch and pxla loggers propagate to it
    jax_logger.addHandler(handler)
    jax_logger.propagate = False  # keep the log lines off stderr
    jax.config.update("jax_log_compiles", True)
    return dict(phases=phases, compiles=compiles)


def _finish_profile(profile, fit_seconds) -> dict:
    compiles = sorted(profile["compiles"], key=lambda entry: -entry["seconds"])
    totals = {kind: sum(e["seconds"] for e in compiles if e["kind"] == kind) for kind in ("tracing", "lowering", "compilation")}
    totals["count"] = sum(e["kind"] == "compilation" for e in compiles)
    by_function = {}
    for entry in compiles:
        # tracing names the Python function ("f"), lowering and compilation the jit ("jit(f)")
        name = entry["name"].removeprefix("jit(").removesuffix(")")
        total = by_function.setdefault(name, dict(name=name, seconds=0.0, compilations=0))
        total["seconds"] += entry["seconds"]
        total["compilations"] += entry["kind"] == "compilation"
    phases = dict(profile["phases"])
    phases["rest"] = fit_seconds - sum(phases.values())
    return dict(
        fit_seconds=fit_seconds, phases=phases, compile_totals=totals,
        by_function=sorted(by_function.values(), key=lambda entry: -entry["seconds"]),
    )


if __name__ == "__main__":
    main(parse_args())
