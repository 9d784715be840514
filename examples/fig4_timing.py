"""The seed's Fig. 4: time per gradient step against the number of arms N, DF-IRL against ME-IRL, M = 2 and 3.

All methods run in ONE process on the same machine, budget K = max(1, N // 5) (the seed does not state
K for Fig. 4; this rule gives both problems it does state, N = 2, K = 1 and N = 100, K = 20),
J = 3 expert trajectories of H = 10 steps, gamma = 0.99, temperature 0.1, JAX's default precision
(float32 unless x64 is enabled).  Timed steps, each one jitted call at random rewards:

* ``df-irl``: ``jax.value_and_grad`` of the log-likelihood of the rewards WITH the Whittle solve
  inside the step, as the seed's per-step cost: the exact general solver (``whittle_indices``, one
  linear solve and rank-one updates per arm) for M = 2 and M = 3.  N = 2, 4, 8, ... (powers of two)
  and the cap, up to ``--max-arms`` (10,000; 100,000 with ``--paper``).
* ``df-irl-tables`` (M = 2 only): the same with the per-arm index tables precomputed (closed form in
  the transitions, outside the step; the index is then linear in the rewards), as ``fit`` does with
  known transitions.
* ``me-irl``: one ``bayes_rmab.baseline.maxent.maxent_step`` (the joint-MDP gradient and an Adam
  update), for N = 2, 3, 4, ... until a step takes more than ``--maxent-cap`` seconds (10 s; 30 s with
  ``--paper``).  Beyond that the larger sizes are not timed, only sized (``memory_estimate_gb``) up to
  the first that ``maxent`` refuses for memory (more than a third of the machine's), whose
  ``ValueError`` (raised before anything is computed) is recorded as ``refused: <message>`` in the
  CSV's note.

``compile_seconds`` is the first call (trace, compile and one run) minus the step time;
``step_seconds`` is the median of ``--repeats`` (3) further calls, each waited on with
``block_until_ready``.  Every row records the load average when it was measured: timings on a
shared, loaded machine are noisy; read them as orders of magnitude.

    python examples/fig4_timing.py             # DF-IRL to N = 10,000, ME-IRL until a step takes 10 s
    python examples/fig4_timing.py --paper     # DF-IRL to N = 100,000, ME-IRL until a step takes 30 s
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _shared import machine_load, save_figure, write_csv  # noqa: E402

SERIES = (("df-irl", 2), ("df-irl", 3), ("df-irl-tables", 2), ("me-irl", 2), ("me-irl", 3))
COLOURS = {"df-irl": "tab:blue", "df-irl-tables": "tab:cyan", "me-irl": "tab:orange"}
LABELS = {"df-irl": "DF-IRL, Whittle solve in the step", "df-irl-tables": "DF-IRL, index tables precomputed",
          "me-irl": "ME-IRL (joint MDP step)"}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--paper", action="store_true",
                        help="the seed's range: DF-IRL to N = 100,000, ME-IRL until a step takes 30 s")
    parser.add_argument("--states", type=int, nargs="+", default=[2, 3], help="the values of M")
    parser.add_argument("--max-arms", type=int, default=None, help="largest N for DF-IRL (10,000; --paper 100,000)")
    parser.add_argument("--maxent-cap", type=float, default=None,
                        help="stop timing ME-IRL after a step slower than this (s; 10, --paper 30)")
    parser.add_argument("--maxent-max-arms", type=int, default=64, help="largest N tried (timed or sized) for ME-IRL")
    parser.add_argument("--trajectories", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--temperature", type=float, default=0.1)
    parser.add_argument("--repeats", type=int, default=3, help="timed calls after the first; the median is reported")
    parser.add_argument("--seed", type=int, default=0, help="problem of N arms and M states uses seed + 1000 M + N")
    parser.add_argument("--out", type=Path, default=Path("out/fig4"))
    args = parser.parse_args(argv)
    # --paper sets the seed's range; a value given explicitly wins
    if args.max_arms is None:
        args.max_arms = 100_000 if args.paper else 10_000
    if args.maxent_cap is None:
        args.maxent_cap = 30.0 if args.paper else 10.0
    return args


def budget_for(n_arms: int) -> int:
    """K = max(1, N // 5): the seed's N = 2, K = 1 and N = 100, K = 20."""
    return max(1, n_arms // 5)


def df_irl_sizes(max_arms: int) -> list[int]:
    sizes = [2**p for p in range(1, 64) if 2**p <= max_arms]
    return sizes + ([max_arms] if max_arms >= 2 and max_arms not in sizes else [])


def _time(call, repeats: int) -> tuple[float, float]:
    """(step seconds: median of ``repeats`` calls after the first, compile seconds: first call minus that)."""
    start = time.perf_counter()
    jax.block_until_ready(call())
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - start)
    step = float(np.median(times))
    return step, max(first - step, 0.0)


def _instance(args, n_arms, n_states):
    import bayes_rmab as br

    seed = args.seed + 1000 * n_states + n_arms
    keys = jax.random.split(jax.random.key(seed), 3)
    problem = br.random_rmab(keys[0], n_arms, n_states, budget=budget_for(n_arms), discount=0.99)
    rewards = br.random_rewards(keys[1], n_arms, n_states)
    # with M > 2 a few random arms are not indexable (1 in 10^5 here): redraw their transitions, as
    # the timing is about indexable problems
    transitions, key = np.array(problem.transitions), keys[0]
    for _ in range(20):
        bad = np.asarray(br.non_indexable_arms(transitions, rewards, problem.discount))
        if not bad.size:
            break
        key, redraw = jax.random.split(key)
        transitions[bad] = br.random_rmab(redraw, len(bad), n_states, budget=1, discount=0.99).transitions
    problem = br.RMAB(transitions, problem.budget, problem.discount)
    trajectories = br.rollout(keys[2], problem, rewards, n_trajectories=args.trajectories, horizon=args.horizon,
                              temperature=args.temperature)
    return seed, problem, rewards, trajectories


def time_df_irl(args, n_arms: int, n_states: int, *, tables: bool) -> dict:
    from bayes_rmab.core.likelihood import expert_data, log_likelihood

    seed, problem, rewards, trajectories = _instance(args, n_arms, n_states)
    data = expert_data(problem, trajectories)
    if not tables:  # no precomputed tables: `arm_indices` runs the general Whittle solver in every step
        data = dataclasses.replace(data, tables=None)
    step = jax.jit(jax.value_and_grad(lambda r, d: log_likelihood(r, d, temperature=args.temperature)))
    start = jax.numpy.asarray(rewards, data.transitions.dtype)  # indexable here (the rollout checked)
    step_seconds, compile_seconds = _time(lambda: step(start, data), args.repeats)
    return dict(method="df-irl-tables" if tables else "df-irl", M=n_states, N=n_arms, K=problem.budget, seed=seed,
                step_seconds=step_seconds, compile_seconds=compile_seconds, note="", load=machine_load())


def time_me_irl(args, n_arms: int, n_states: int, *, timed: bool) -> dict:
    """A timed step, or (``timed=False``) only a trace, which raises maxent's memory refusal if any."""
    from bayes_rmab.baseline.maxent import (_machine_memory_gb, empirical_statistics, maxent_gradient, maxent_init,
                                            maxent_step, memory_estimate_gb)

    seed, problem, rewards, trajectories = _instance(args, n_arms, n_states)
    row = dict(method="me-irl", M=n_states, N=n_arms, K=problem.budget, seed=seed)
    options = dict(budget=problem.budget, horizon=args.horizon, discount=problem.discount)
    try:
        statistics = empirical_statistics(trajectories, n_states, discount=problem.discount)
        if not timed:
            # maxent's own rule (a third of the memory): where it refuses, the call raises before computing
            need = memory_estimate_gb(n_arms, n_states, problem.budget, args.horizon, store_policies=False)
            if need > _machine_memory_gb() / 3:
                maxent_gradient(np.zeros((n_arms, n_states)), problem.transitions, statistics, **options)
            step_seconds = compile_seconds = np.nan
        else:
            state = maxent_init(np.zeros((n_arms, n_states)))
            step_seconds, compile_seconds = _time(
                lambda: maxent_step(state, problem.transitions, statistics, **options), args.repeats)
    except ValueError as error:
        return row | dict(step_seconds=np.nan, compile_seconds=np.nan, note=f"refused: {error}", load=machine_load())
    memory = memory_estimate_gb(n_arms, n_states, problem.budget, args.horizon)
    return row | dict(step_seconds=step_seconds, compile_seconds=compile_seconds,
                      note=f"{'' if timed else 'not timed; '}working memory about {memory:.3g} GB", load=machine_load())


def main(args: argparse.Namespace) -> dict:
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n_states in args.states:
        for tables in ((True, False) if n_states == 2 else (False,)):
            for n_arms in df_irl_sizes(args.max_arms):
                rows.append(time_df_irl(args, n_arms, n_states, tables=tables))
                row = rows[-1]
                print(f"{row['method']} M={n_states} N={n_arms} K={row['K']}: step {row['step_seconds']:.3g} s, "
                      f"compile {row['compile_seconds']:.3g} s ({row['load']})", flush=True)
    stops = {}
    for n_states in args.states:
        stop, timed = "reached --maxent-max-arms", True
        for n_arms in range(2, args.maxent_max_arms + 1):
            rows.append(time_me_irl(args, n_arms, n_states, timed=timed))
            row = rows[-1]
            print(f"me-irl M={n_states} N={n_arms} K={row['K']}: step {row['step_seconds']:.3g} s, compile "
                  f"{row['compile_seconds']:.3g} s {row['note']} ({row['load']})", flush=True)
            if row["note"].startswith("refused"):
                stop = (stop + "; " if not timed else "") + f"refused at N={n_arms} (memory)"
                break
            if timed and row["step_seconds"] > args.maxent_cap:
                stop, timed = f"step over {args.maxent_cap:g} s at N={n_arms}", False
        stops[n_states] = stop

    def series(method, n_states):
        chosen = [r for r in rows if (r["method"], r["M"]) == (method, n_states) and np.isfinite(r["step_seconds"])]
        return np.array([r["N"] for r in chosen], float), np.array([r["step_seconds"] for r in chosen])

    summary = {"machine": f"{platform.processor() or platform.machine()}, {jax.devices()[0].device_kind}",
               "budget": "K = max(1, N // 5)", "maxent_stop": stops}
    for method, n_states in SERIES:
        if n_states not in args.states:
            continue
        n, seconds = series(method, n_states)
        name = f"{method}_M{n_states}"
        summary[f"{name}_largest_N"] = int(n[-1]) if len(n) else None
        summary[f"{name}_largest_step_seconds"] = float(seconds[-1]) if len(n) else None
        upper = n >= np.median(n) if len(n) else n  # log-log slope over the upper half of the sizes: 1 is linear
        summary[f"{name}_loglog_slope_upper"] = (
            float(np.polyfit(np.log(n[upper]), np.log(seconds[upper]), 1)[0]) if upper.sum() >= 2 else None)
    write_csv(args.out / "fig4_timing.csv", rows)
    plot(rows, args, args.out / "fig4.png")
    print(f"wrote {args.out}/fig4.png and fig4_timing.csv; summary: {summary}")
    return summary


def plot(rows: list[dict], args, path: Path) -> Path:
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    for method, n_states in SERIES:
        chosen = [r for r in rows if (r["method"], r["M"]) == (method, n_states) and np.isfinite(r["step_seconds"])]
        if chosen:
            axis.plot([r["N"] for r in chosen], [r["step_seconds"] for r in chosen],
                      marker="o" if n_states == 2 else "s", markersize=3, linestyle="-" if n_states == 2 else "--",
                      color=COLOURS[method], label=f"{LABELS[method]}, M={n_states}")
        refused = [r["N"] for r in rows
                   if (r["method"], r["M"]) == (method, n_states) and r["note"].startswith("refused")]
        if refused:
            axis.axvline(refused[0], color=COLOURS[method], linestyle=":" if n_states == 2 else "-.", linewidth=1,
                         label=f"ME-IRL refuses (memory), M={n_states}: N={refused[0]}")
    loads = [float(r["load"].split()[1]) for r in rows]  # the 1-minute load average of each row
    axis.set(xscale="log", yscale="log", xlabel="arms N (K = max(1, N // 5))", ylabel="seconds per gradient step",
             title=f"median of {args.repeats} steps after compiling; load {min(loads):.1f}-{max(loads):.1f} on "
                   f"{os.cpu_count()} cores")
    axis.legend(fontsize=7)
    save_figure(figure, path)
    plt.close(figure)
    return path


if __name__ == "__main__":
    main(parse_args())
