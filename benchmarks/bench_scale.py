"""Programme scale: time and peak memory of the likelihood and of MAP and VI fits up to N = 1,000,000.

The setting of issue 6: M = 2, K = N / 100, J = 3 expert trajectories of H = 10 steps, discount 0.99,
temperature 0.1, the seed's generator (`random_rmab`, `random_rewards`, `rollout`, Bernoulli
experts) and the default ``monotone`` model.  For each N, each stage runs in its own fresh
interpreter, so its compile time is honest and its peak resident memory (``ru_maxrss``) is its own:

* ``likelihood``: ``jax.jit(jax.value_and_grad(log_likelihood))``, median of ``--repeats`` calls
  after one warm-up (compilation timed separately);
* ``map``: ``fit(method=MAP.seed(epochs))``, 30 epochs of Adam (a fixed amount of work per N), compilation included;
* ``vi``: ``fit(method=VI(...))`` with ``--vi-steps`` steps and ``--vi-samples`` draws, compilation included.

The data are drawn in the child before the clock starts; "before" is the resident memory once they
are drawn, "peak" the high-water mark of the whole child.

    python benchmarks/bench_scale.py                     # N in {1e4, 1e5, 1e6}, float32 (about 15 minutes)
    python benchmarks/bench_scale.py --x64               # float64
    python benchmarks/bench_scale.py --arms 1000 10000 --stages likelihood map   # a quick look
    python benchmarks/bench_scale.py --stages map vi --transitions joint          # uncertain transitions
    python benchmarks/bench_scale.py --stages map vi --default-methods            # MAP() and VI() as `fit` runs them

With ``--default-methods`` the fits are the defaults a user gets: ``MAP()`` (L-BFGS until its
stopping rules say converged, at most 1,000 epochs) and ``VI()`` (2,000 steps, 500 draws); the table
then adds the updates run, why it stopped and the problems the fit reports.

With ``--transitions joint`` the MAP and VI fits infer the transitions too: every row Dirichlet with
20 pseudo-observations around the generated transitions (the size of the logs does not change the
cost), the default VI guide (a Gaussian block per arm), the indices from the closed form in the
sampled rows at every step.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MAX_GROWTH = 12.0  # issue 6: from 1e5 to 1e6 arms, time no worse than 12x
STAGES = ("likelihood", "map", "vi")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arms", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    parser.add_argument("--epochs", type=int, default=30, help="MAP epochs")
    parser.add_argument("--vi-steps", type=int, default=100)
    parser.add_argument("--vi-samples", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5, help="timed likelihood calls (median)")
    parser.add_argument("--x64", action="store_true", help="float64 (jax_enable_x64)")
    parser.add_argument("--transitions", choices=("fixed", "joint"), default="fixed",
                        help="MAP and VI: transitions known, or inferred with the rewards")
    parser.add_argument("--default-methods", action="store_true",
                        help="MAP() and VI() with their defaults (converged MAP) instead of the fixed work above")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds per child")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def main(args: argparse.Namespace) -> dict:
    """Run every (N, stage) in a child, print the table; returns ``{"rows": [...], "load_average": ...}``."""
    if args.worker:
        return _worker(json.loads(args.worker))
    load = [os.getloadavg()]
    rows = []
    for n_arms in args.arms:
        for stage in args.stages:
            job = dict(stage=stage, n_arms=n_arms, x64=args.x64, seed=args.seed, epochs=args.epochs,
                       vi_steps=args.vi_steps, vi_samples=args.vi_samples, repeats=args.repeats,
                       transitions=args.transitions, default_methods=args.default_methods)
            row = _run_child(job, args.timeout)
            rows.append(row)
            print(f"  {stage} N={n_arms}: {row['seconds']:.2f} s, peak {row['peak_mib']:.0f} MiB", file=sys.stderr, flush=True)
    load.append(os.getloadavg())
    results = dict(rows=rows, load_average=load, x64=args.x64, transitions=args.transitions)
    _print_table(results, args)
    return results


def _run_child(job: dict, timeout: float) -> dict:
    command = [sys.executable, __file__, "--worker", json.dumps(job)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"child {job} failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _print_table(results: dict, args) -> None:
    rows = results["rows"]
    before, after = results["load_average"]
    work = ("MAP() and VI() defaults" if args.default_methods else
            f"MAP {args.epochs} epochs, VI {args.vi_steps} steps + {args.vi_samples} draws")
    print(
        f"M=2, K=N/100, J=3, H=10, {'float64' if results['x64'] else 'float32'}; {work}; transitions {results['transitions']}; "
        f"{os.cpu_count()} CPUs; load average "
        f"{before[0]:.1f} before, {after[0]:.1f} after"
    )
    print(f"{'stage':>10} {'N':>9} | {'seconds':>9} {'compile':>8} {'growth':>8} {'cpu':>8} {'load':>5} | "
          f"{'before':>9} {'peak':>9} {'extra/arm':>10}")
    previous = {}
    for row in rows:
        last = previous.get(row["stage"])
        growth = f"{row['seconds'] / last['seconds']:.1f}x" if last else "-"
        compile_text = f"{row['compile_seconds']:.2f}" if row.get("compile_seconds") is not None else "-"
        cpu_text = f"{row['cpu_seconds']:.1f}" if row.get("cpu_seconds") is not None else "-"
        print(
            f"{row['stage']:>10} {row['n_arms']:>9} | {row['seconds']:>9.3f} {compile_text:>8} {growth:>8} {cpu_text:>8} "
            f"{row.get('load_average', float('nan')):>5.1f} | "
            f"{row['before_mib']:>6.0f}MiB {row['peak_mib']:>6.0f}MiB {2**20 * (row['peak_mib'] - row['before_mib']) / row['n_arms']:>8.0f} B"
        )
        previous[row["stage"]] = row
    for row in rows:
        if "updates" in row:
            print(f"{row['stage']:>10} {row['n_arms']:>9}: {row['updates']} updates, stopped by {row['stop']}, "
                  f"problems: {', '.join(row['problems']) or 'none'}")
    print("seconds: likelihood = one value-and-gradient call (median), map/vi = the whole fit() call, compilation included; "
          "cpu: the fit's CPU seconds, every thread; load: the 1-minute load average as the child ended")
    print("rows: " + json.dumps(rows))
    print("before: resident memory once the data are drawn (JAX and the imports are most of it); peak: the child's "
          "high-water mark; extra/arm: (peak - before) / N")
    by = {(row["stage"], row["n_arms"]): row for row in rows}
    for stage in args.stages:
        if (stage, 100_000) in by and (stage, 1_000_000) in by:
            growth = by[stage, 1_000_000]["seconds"] / by[stage, 100_000]["seconds"]
            verdict = "meets" if growth <= MAX_GROWTH else "MISSES"
            print(f"{stage}: {growth:.1f}x the time from N=1e5 to 1e6, {verdict} the <= {MAX_GROWTH:g}x target")


# --- the child --------------------------------------------------------------------------------------


def _worker(job: dict) -> dict:
    import resource
    import warnings

    import jax

    jax.config.update("jax_enable_x64", job["x64"])
    import jax.numpy as jnp
    import numpy as np

    import bayes_rmab as br
    from bayes_rmab.core.likelihood import expert_data, log_likelihood

    n_arms = job["n_arms"]
    problem_key, rewards_key, rollout_key = jax.random.split(jax.random.key(job["seed"]), 3)
    problem = br.random_rmab(problem_key, n_arms, 2, budget=max(1, n_arms // 100), discount=0.99)
    rewards = br.random_rewards(rewards_key, n_arms, 2)
    trajectories = br.rollout(rollout_key, problem, rewards, n_trajectories=3, horizon=10, temperature=0.1)

    def rss_mib():
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    out = dict(stage=job["stage"], n_arms=n_arms, before_mib=rss_mib(), compile_seconds=None)
    if job["stage"] == "likelihood":
        data = expert_data(problem, trajectories)
        step = jax.jit(jax.value_and_grad(lambda r, d: log_likelihood(r, d, temperature=0.1)))
        probe = jnp.asarray(rewards, data.transitions.dtype)
        start = time.perf_counter()
        compiled = step.lower(probe, data).compile()
        out["compile_seconds"] = time.perf_counter() - start
        jax.block_until_ready(compiled(probe, data))
        times = []
        for repeat in range(job["repeats"]):
            shifted = jax.block_until_ready(probe + 0.01 * (repeat + 1))
            start = time.perf_counter()
            jax.block_until_ready(compiled(shifted, data))
            times.append(time.perf_counter() - start)
        out["seconds"] = float(np.median(times))
    else:
        if job.get("default_methods"):
            method = br.MAP() if job["stage"] == "map" else br.VI()
        else:
            method = br.MAP.seed(job["epochs"]) if job["stage"] == "map" else br.VI(
                num_steps=job["vi_steps"], num_samples=job["vi_samples"]
            )
        start, cpu_start = time.perf_counter(), time.process_time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", br.FitWarning)
            dataset = br.RMABDataset(problem, trajectories)
            if job.get("transitions") == "joint":
                dataset = br.RMABDataset(problem, trajectories, transition_concentration=20 * problem.transitions)
            result = br.fit(dataset, method=method, progress_bar=False, seed=job["seed"],
                            transition_mode=job.get("transitions", "fixed"))
        out["seconds"] = time.perf_counter() - start
        out["cpu_seconds"] = time.process_time() - cpu_start  # every thread of the child
        out["finite"] = bool(np.isfinite(result.rewards()).all())
        attrs = result.idata.fit_history.attrs
        out["updates"] = int(attrs.get("updates", attrs.get("num_steps", -1)))
        out["stop"] = str(attrs.get("stop", "steps"))
        out["problems"] = sorted({problem.code for problem in result.problems})
    out["peak_mib"] = rss_mib()
    out["load_average"] = os.getloadavg()[0]  # at the child's end: the other jobs beside it
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main(parse_args())
