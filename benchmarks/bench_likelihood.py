"""Time one jitted evaluation of the expert-action log-likelihood and its gradient, against N.

What is timed is ``jax.jit(jax.value_and_grad(log_likelihood))`` (the Bernoulli model, the seed's
Eq. 7) for ``N`` arms, ``K = N / 100``, ``J = 3`` trajectories of ``H = 10`` steps, temperature 0.1,
discount 0.99, on the seed's synthetic problems (`random_rmab`, `random_rewards`, `rollout`).  Each
timed run gets freshly drawn rewards (put on the device before the clock starts) and ends with
``block_until_ready``; the median of ``--repeats`` runs after two warm-up calls is reported, with
the compile time (``lower`` and ``compile``) on its own.  ``M = 2`` goes through the precomputed
two-state index tables, ``M = 3`` through the general batched solver.

    python benchmarks/bench_likelihood.py              # N in {1e3, 1e4, 1e5}, M in {2, 3}, float32 and float64
    python benchmarks/bench_likelihood.py --profile    # also time the pieces of one evaluation
    python benchmarks/bench_likelihood.py --x64        # float64 only
    python benchmarks/bench_likelihood.py --quick      # tiny settings, float32 only (add --x64 for float64)
    python benchmarks/bench_likelihood.py --devices 2  # the arms split over 2 host devices (one thread each)

Each precision runs in a child interpreter (``jax_enable_x64`` must be set before JAX is used, and
a fresh process makes the compile time honest).  The load average is printed with the results:
timings on a busy machine are pessimistic.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
TARGET_SECONDS = 1.0  # value and gradient at N = 100,000, K = 1,000, M = 2, J = 3, H = 10
TARGET_SETTING = dict(N=100_000, M=2)
SUPERLINEAR = 1.5  # flag a time that grows more than 1.5x faster than the number of arms


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arms", type=int, nargs="+", default=[1_000, 10_000, 100_000], help="N values")
    parser.add_argument("--states", type=int, nargs="+", default=[2, 3], help="M values")
    parser.add_argument("--budget-fraction", type=float, default=0.01, help="K = round(fraction * N), at least 1")
    parser.add_argument("--trajectories", type=int, default=3, help="J")
    parser.add_argument("--horizon", type=int, default=10, help="H")
    parser.add_argument("--temperature", type=float, default=0.1)
    parser.add_argument("--discount", type=float, default=0.99)
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per setting (median reported), >= 5")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dtypes", nargs="+", choices=["float32", "float64"], default=["float32", "float64"])
    parser.add_argument("--x64", action="store_true", help="float64 only (same as --dtypes float64)")
    parser.add_argument("--profile", action="store_true", help="also time the pieces of one evaluation")
    parser.add_argument("--devices", type=int, default=1,
                        help="host devices the child gets (XLA_FLAGS=--xla_force_host_platform_device_count); above 1 "
                             "the arms are split over them as `fit` does (`bayes_rmab.inference.sharding`)")
    parser.add_argument(
        "--quick", action="store_true", help="tiny settings: N in {100, 1000}, M in {2, 3}, 5 repeats, float32 unless --x64"
    )
    parser.add_argument("--worker", choices=["float32", "float64"], help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.x64:
        args.dtypes = ["float64"]
    if args.quick:
        args.arms, args.states, args.repeats = [100, 1_000], [2, 3], 5
        if not args.x64:
            args.dtypes = ["float32"]
    return args


# --- the parent: one child interpreter per precision, then the table ---------------------------------


def main(args: argparse.Namespace) -> dict:
    """Run every precision in its own interpreter; print and return the results.

    Returns ``{"rows": [...], "load_average": (1, 5, 15 min) before and after, "target": {...}}``;
    each row has ``dtype, N, M, K, seconds, seconds_min, per_arm_us, growth, compile_seconds`` and,
    with ``--profile``, ``pieces`` (seconds per piece) and ``threshold_iterations``.
    """
    if args.worker:
        return _worker(args)
    load_before = os.getloadavg()
    rows, failures = [], []
    for dtype in args.dtypes:
        try:
            rows += _run_child(args, dtype)
        except RuntimeError as error:  # keep the other precision's results
            failures.append(str(error))
            print(error, file=sys.stderr)
    load_after = os.getloadavg()
    _add_growth(rows)
    target = _target_verdict(rows)
    results = dict(rows=rows, load_average=dict(before=load_before, after=load_after), target=target, failures=failures)
    if rows:
        _print_table(results, args)
    if failures:
        raise RuntimeError("; ".join(failures))
    return results


def _run_child(args, dtype) -> list[dict]:
    """The child's rows; its progress and errors go straight to our stderr."""
    argv = [sys.executable, str(Path(__file__).resolve()), "--worker", dtype, *_forwarded(args)]
    env = dict(os.environ)
    if args.devices > 1:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={args.devices}".strip()
    completed = subprocess.run(argv, stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    if completed.returncode != 0:
        raise RuntimeError(f"the {dtype} child failed (exit {completed.returncode}); its traceback is above")
    return json.loads(completed.stdout.strip().splitlines()[-1])["rows"]


def _forwarded(args) -> list[str]:
    out = ["--arms", *map(str, args.arms), "--states", *map(str, args.states)]
    out += ["--budget-fraction", str(args.budget_fraction), "--trajectories", str(args.trajectories)]
    out += ["--horizon", str(args.horizon), "--temperature", repr(args.temperature), "--discount", repr(args.discount)]
    out += ["--repeats", str(args.repeats), "--seed", str(args.seed), "--devices", str(args.devices)]
    return out + (["--profile"] if args.profile else [])


def _add_growth(rows):
    previous = {}
    for row in rows:
        key = (row["dtype"], row["M"])
        before = previous.get(key)
        row["growth"] = row["seconds"] / before["seconds"] if before else None
        row["arms_growth"] = row["N"] / before["N"] if before else None
        previous[key] = row


def _growth_exponents(rows) -> dict:
    """{(dtype, M): slope of log(seconds) on log(N)} where at least three sizes were timed."""
    exponents = {}
    for key in dict.fromkeys((row["dtype"], row["M"]) for row in rows):
        points = [(row["N"], row["seconds"]) for row in rows if (row["dtype"], row["M"]) == key]
        if len(points) >= 3:
            arms, seconds = np.log(np.array(points, dtype=float)).T
            exponents[key] = float(np.polyfit(arms, seconds, 1)[0])
    return exponents


def _target_verdict(rows) -> dict:
    verdict = {}
    for row in rows:
        if row["N"] == TARGET_SETTING["N"] and row["M"] == TARGET_SETTING["M"]:
            verdict[row["dtype"]] = dict(seconds=row["seconds"], met=row["seconds"] < TARGET_SECONDS)
    return verdict


def _print_table(results, args):
    rows = results["rows"]
    load = results["load_average"]
    print(
        f"log-likelihood + gradient, jitted; J={args.trajectories}, H={args.horizon}, K=N*{args.budget_fraction:g}, "
        f"temperature {args.temperature:g}, discount {args.discount:g}, seed {args.seed}; {args.devices} device(s); "
        f"{os.cpu_count()} CPUs ({platform.processor() or platform.machine()}); "
        f"load average (1/5/15 min) {_load(load['before'])} before, {_load(load['after'])} after"
    )
    print(
        f"{'dtype':>8} {'M':>2} {'N':>8} {'K':>6} | {'median':>10} {'min':>10} {'per arm':>9} | "
        f"{'cpu/wall':>8} | {'growth':>13} | {'compile':>8} | {'finite':>6}"
    )
    for row in rows:
        growth = f"{row['growth']:.1f}x /{row['arms_growth']:.0f}x N" if row["growth"] else "-"
        print(
            f"{row['dtype']:>8} {row['M']:>2} {row['N']:>8} {row['K']:>6} | {_ms(row['seconds'])} {_ms(row['seconds_min'])} "
            f"{row['per_arm_us']:>7.2f}us | {row['cpu_seconds'] / row['seconds']:>8.2f} | {growth:>13} | {row['compile_seconds']:>7.2f}s | {str(row['finite']):>6}"
        )
    print(
        "cpu/wall: process CPU time over wall time of the timed call; up to the number of cores when XLA's threads "
        "run unhindered, well below 1 when other processes take the cores"
    )
    if args.profile:
        _print_profile(rows)
    for dtype, verdict in results["target"].items():
        print(
            f"target (N=100,000, K=1,000, M=2, {dtype}): {verdict['seconds']:.3f} s, "
            f"{'meets' if verdict['met'] else 'MISSES'} the < {TARGET_SECONDS:g} s target"
        )
    for row in rows:
        if row["redrawn_arms"]:
            print(
                f"note: {row['dtype']} M={row['M']} N={row['N']}: up to {row['redrawn_arms']} arm(s) per reward draw were not "
                "indexable and had their rewards redrawn"
            )
    for (dtype, m), exponent in _growth_exponents(rows).items():
        print(
            f"growth exponent {dtype} M={m}: time ~ N^{exponent:.2f} (least squares on log time vs log N over "
            "every N above; 1 is linear)"
        )
    for row in rows:
        if row["growth"] and row["growth"] > SUPERLINEAR * row["arms_growth"]:
            print(
                f"note: {row['dtype']} M={row['M']}: {row['growth']:.1f}x the time for {row['arms_growth']:.0f}x the "
                "arms, worse than linear (run with --profile to see which piece grows)"
            )


def _print_profile(rows):
    print("pieces of one evaluation (median seconds; each piece jitted alone, so they need not add up exactly):")
    names = list(rows[0]["pieces"])
    print(f"{'dtype':>8} {'M':>2} {'N':>8} | " + " ".join(f"{name:>12}" for name in names) + f" | {'Newton its':>10}")
    for row in rows:
        pieces = " ".join(_ms(row["pieces"][name], 12) for name in names)
        print(f"{row['dtype']:>8} {row['M']:>2} {row['N']:>8} | {pieces} | {row['threshold_iterations']:>10}")
    print(
        "  indices: (N, M) index table; scores: + lookup at the (J, H, N) observed states; threshold: "
        "topk_threshold on given scores (thresh. rows: the same, one (J, H) row at a time with lax.map); terms: the clipped log-sigmoid sum given scores and threshold; "
        "forward: log_likelihood; value+grad: the timed call; backward = value+grad - forward."
    )


def _ms(seconds, width=10) -> str:
    return f"{seconds * 1e3:>{width - 2}.2f}ms"


def _load(triple) -> str:
    return "/".join(f"{x:.1f}" for x in triple)


# --- the child: one precision ---------------------------------------------------------------------


def _worker(args) -> dict:
    sys.path.insert(0, str(ROOT))
    import jax

    jax.config.update("jax_enable_x64", args.worker == "float64")
    rows = []
    for n_states in args.states:
        for n_arms in args.arms:
            rows.append(_measure(args, n_arms, n_states))
    results = dict(rows=rows)
    print(json.dumps(results))
    return results


def _measure(args, n_arms: int, n_states: int) -> dict:
    import jax
    import jax.numpy as jnp

    from bayes_rmab.core.likelihood import expert_data, log_likelihood
    from bayes_rmab.core.simulate import random_rmab, rollout

    budget = max(1, round(args.budget_fraction * n_arms))
    key = jax.random.fold_in(jax.random.key(args.seed), n_arms * 100 + n_states)
    problem_key, rewards_key, rollout_key, repeat_key = jax.random.split(key, 4)
    problem = random_rmab(problem_key, n_arms, n_states, budget=budget, discount=args.discount)
    true_rewards, redrawn_true = _indexable_rewards(rewards_key, problem)
    redrawn = [redrawn_true]
    trajectories = rollout(
        rollout_key, problem, true_rewards, n_trajectories=args.trajectories, horizon=args.horizon,
        temperature=args.temperature, sampling="bernoulli",
    )
    from bayes_rmab.inference.sharding import arm_mesh, shard_along_arms, shard_expert_data

    mesh = arm_mesh(n_arms)  # None on one device (or when N has no divisor among the devices)
    data = shard_expert_data(expert_data(problem, trajectories), mesh)
    dtype = data.transitions.dtype
    temperature = args.temperature

    def objective(rewards, data):
        return log_likelihood(rewards, data, temperature=temperature)

    def fresh_rewards(i):
        rewards, count = _indexable_rewards(jax.random.fold_in(repeat_key, i), problem)
        redrawn.append(count)
        return jax.block_until_ready(shard_along_arms(jax.device_put(jnp.asarray(rewards, dtype)), mesh))

    value_and_grad = jax.jit(jax.value_and_grad(objective))
    first = fresh_rewards(0)
    start = time.perf_counter()
    lowered = value_and_grad.lower(first, data)
    traced = time.perf_counter()
    compiled = lowered.compile()
    compile_end = time.perf_counter()
    seconds, value, gradient, cpu_seconds = _time_calls(compiled, fresh_rewards, data, args.repeats)
    row = dict(
        dtype=str(dtype),
        N=n_arms,
        M=n_states,
        K=budget,
        seconds=float(np.median(seconds)),
        seconds_min=float(np.min(seconds)),
        per_arm_us=float(np.median(seconds)) / n_arms * 1e6,
        cpu_seconds=float(np.median(cpu_seconds)),
        trace_seconds=traced - start,
        compile_seconds=compile_end - traced,
        finite=bool(np.isfinite(value) and np.isfinite(gradient).all()),
        redrawn_arms=int(max(redrawn)),
        devices=1 if mesh is None else int(mesh.devices.size),
        load_average=os.getloadavg(),
    )
    if args.profile:
        row.update(_profile(args, data, objective, fresh_rewards, budget))
    print(f"  {row['dtype']} M={n_states} N={n_arms}: {row['seconds'] * 1e3:.2f} ms", file=sys.stderr)
    return row


def _indexable_rewards(key, problem, *, tries=20):
    """The seed's random rewards, with the rows of arms that are not indexable for them redrawn.

    For M > 2 a few arms in 100,000 are not indexable for some reward draws: their indices are NaN,
    which would time a NaN likelihood (and a threshold search that cannot converge) instead of the
    usual case.  Returns (rewards (N, M), number of arms redrawn).  M = 2 arms are always indexable
    here (`expert_data` has checked the two index tables).
    """
    import jax

    from bayes_rmab.core.simulate import random_rewards
    from bayes_rmab.core.whittle import non_indexable_arms

    n_arms, n_states = problem.n_arms, problem.n_states
    rewards = random_rewards(key, n_arms, n_states)
    if n_states == 2:
        return rewards, 0
    bad = np.asarray(non_indexable_arms(problem.transitions, rewards, problem.discount))
    redrawn = bad.size
    for attempt in range(tries):
        if not bad.size:
            return rewards, int(redrawn)
        rewards[bad] = random_rewards(jax.random.fold_in(key, attempt + 1), n_arms, n_states)[bad]
        bad = np.asarray(non_indexable_arms(problem.transitions, rewards, problem.discount))
    raise RuntimeError(f"arms {bad[:10].tolist()} stay non-indexable after {tries} reward draws")


def _time_calls(function, fresh_inputs, data, repeats, *, warmup=2):
    """Wall and CPU times of ``function(fresh_inputs(i), data)``, inputs made off the clock; and the last output."""
    import jax

    for i in range(warmup):
        jax.block_until_ready(function(fresh_inputs(1000 + i), data))
    seconds, cpu_seconds = [], []
    for i in range(max(repeats, 1)):
        inputs = fresh_inputs(i + 1)
        start, cpu_start = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(function(inputs, data))
        seconds.append(time.perf_counter() - start)
        cpu_seconds.append(time.process_time() - cpu_start)
    value, gradient = (out if isinstance(out, tuple) else (out, np.zeros(())))
    return seconds, np.asarray(value), np.asarray(gradient), cpu_seconds


def _profile(args, data, objective, fresh_rewards, budget) -> dict:
    """Time the pieces of one evaluation, each jitted on its own, on the same fresh rewards."""
    import jax
    import jax.numpy as jnp

    from bayes_rmab.core.likelihood import index_scores
    from bayes_rmab.core.topk import topk_threshold
    from bayes_rmab.core.whittle import two_state_indices, whittle_indices

    temperature = args.temperature

    def indices(rewards, data):
        if data.tables is not None:
            return two_state_indices(data.tables.astype(rewards.dtype), rewards)
        return whittle_indices(data.transitions.astype(rewards.dtype), rewards, data.discount)

    def scores(rewards, data):
        return index_scores(indices(rewards, data), data.states)

    def terms(inputs, data):
        # a copy of the tail of likelihood._trajectory_log_likelihood (Bernoulli model), for timing only
        scores, threshold = inputs
        logits = (scores - threshold[..., None]) / temperature
        bound = float(np.log((1 - 1e-10) / 1e-10))
        logits = jnp.clip(logits, -bound, bound)
        log_p = jnp.where(data.actions > 0, jax.nn.log_sigmoid(logits), jax.nn.log_sigmoid(-logits))
        return jnp.sum(log_p)

    scores_jit = jax.jit(scores)
    threshold_jit = jax.jit(lambda s, data: topk_threshold(s, budget, temperature))
    # the same threshold solved one (J, H) row at a time: a row of N scores stays in cache across iterations
    threshold_rows_jit = jax.jit(
        lambda s, data: jax.lax.map(lambda row: topk_threshold(row, budget, temperature), s.reshape(-1, s.shape[-1]))
    )

    def fresh_scores(i):
        return jax.block_until_ready(scores_jit(fresh_rewards(i), data))

    def fresh_scores_and_threshold(i):
        s = fresh_scores(i)
        return jax.block_until_ready((s, threshold_jit(s, data)))

    repeats = args.repeats
    pieces = {
        "indices": _time_calls(jax.jit(indices), fresh_rewards, data, repeats)[0],
        "scores": _time_calls(scores_jit, fresh_rewards, data, repeats)[0],
        "threshold": _time_calls(threshold_jit, fresh_scores, data, repeats)[0],
        "thresh. rows": _time_calls(threshold_rows_jit, fresh_scores, data, repeats)[0],
        "terms": _time_calls(jax.jit(terms), fresh_scores_and_threshold, data, repeats)[0],
        "forward": _time_calls(jax.jit(objective), fresh_rewards, data, repeats)[0],
        "value+grad": _time_calls(jax.jit(jax.value_and_grad(objective)), fresh_rewards, data, repeats)[0],
    }
    pieces = {name: float(np.median(times)) for name, times in pieces.items()}
    pieces["backward"] = pieces["value+grad"] - pieces["forward"]
    return dict(pieces=pieces, threshold_iterations=_threshold_iterations(fresh_scores(0), budget, temperature))


def _threshold_iterations(scores, budget, temperature) -> int:
    """Iterations of `topk_threshold`'s safeguarded Newton loop (the slowest row decides), read eagerly.

    The library does not return the count, so ``jax.lax.while_loop`` is wrapped for one eager call
    and the iteration counter, the last element of the loop state, is read off.
    """
    import jax

    from bayes_rmab.core.topk import topk_threshold

    original = jax.lax.while_loop
    seen = []

    def counting(cond_fun, body_fun, init_val):
        out = original(cond_fun, body_fun, init_val)
        seen.append(out[-1])
        return out

    jax.lax.while_loop = counting
    try:
        topk_threshold(scores, budget, temperature)
    finally:
        jax.lax.while_loop = original
    try:
        return int(seen[-1])
    except (IndexError, TypeError, jax.errors.ConcretizationTypeError):
        return -1  # traced rather than run eagerly: the count is not available


if __name__ == "__main__":
    main(parse_args())
