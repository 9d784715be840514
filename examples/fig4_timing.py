"""The seed's Fig. 4: time per gradient step against the number of arms N, DF-IRL against ME-IRL.

Both methods run in ONE process on the same machine, M = 2, budget K = max(1, N // 10) for both,
J = 3 expert trajectories of H = 10 steps, gamma = 0.99, temperature 0.1, JAX's default precision
(float32 unless x64 is enabled).

* DF-IRL: one jitted ``jax.value_and_grad`` of ``bayes_rmab.core.likelihood.log_likelihood`` at random
  rewards, for N = 2, 4, 8, ... (powers of two) and the cap itself, up to ``--max-arms`` (10,000 by
  default, 100,000 with ``--paper``).  For M = 2 the per-arm Whittle index tables are built once by
  ``expert_data`` (outside the timed step), as in fitting.
* ME-IRL: one jitted ``bayes_rmab.baseline.maxent.maxent_step`` (the joint-MDP gradient and an Adam update),
  for N = 2, 3, 4, ... until a step takes more than ``--maxent-cap`` seconds (10 s by default, 60 s with
  ``--paper``) or ``maxent`` refuses the size for memory (its ``ValueError`` is recorded as
  ``refused: <message>`` in the CSV's note).

``compile_seconds`` is the first call (trace, compile and one run) minus the step time;
``step_seconds`` is the median of ``--repeats`` (3) further calls, each waited on with
``block_until_ready``.  Timings on a shared, loaded machine are noisy: read them as orders of magnitude.

    python examples/fig4_timing.py             # DF-IRL to N = 10,000, ME-IRL until a step takes 10 s
    python examples/fig4_timing.py --paper     # DF-IRL to N = 100,000, ME-IRL until a step takes 60 s
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _shared import save_figure, write_csv  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--paper", action="store_true",
                        help="the seed's range: DF-IRL to N = 100,000, ME-IRL until a step takes 60 s")
    parser.add_argument("--max-arms", type=int, default=10_000, help="largest N for DF-IRL")
    parser.add_argument("--maxent-cap", type=float, default=10.0, help="stop ME-IRL after a step slower than this (s)")
    parser.add_argument("--maxent-max-arms", type=int, default=64, help="largest N tried for ME-IRL in any case")
    parser.add_argument("--trajectories", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--temperature", type=float, default=0.1)
    parser.add_argument("--repeats", type=int, default=3, help="timed calls after the first; the median is reported")
    parser.add_argument("--seed", type=int, default=0, help="problem of N arms uses seed + N")
    parser.add_argument("--out", type=Path, default=Path("out/fig4"))
    args = parser.parse_args(argv)
    if args.paper:
        args.max_arms = 100_000
        args.maxent_cap = 60.0
    return args


def budget_for(n_arms: int) -> int:
    return max(1, n_arms // 10)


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


def _instance(args, n_arms):
    import bayes_rmab as br

    seed = args.seed + n_arms
    keys = jax.random.split(jax.random.key(seed), 3)
    problem = br.random_rmab(keys[0], n_arms, 2, budget=budget_for(n_arms), discount=0.99)
    rewards = br.random_rewards(keys[1], n_arms, 2)
    trajectories = br.rollout(keys[2], problem, rewards, n_trajectories=args.trajectories, horizon=args.horizon,
                              temperature=args.temperature)
    return seed, problem, rewards, trajectories


def time_df_irl(args, n_arms: int) -> dict:
    from bayes_rmab.core.likelihood import expert_data, log_likelihood

    seed, problem, rewards, trajectories = _instance(args, n_arms)
    data = expert_data(problem, trajectories)
    step = jax.jit(jax.value_and_grad(lambda r, d: log_likelihood(r, d, temperature=args.temperature)))
    start = jax.numpy.zeros_like(rewards) + rewards.mean()  # any point: the cost does not depend on it
    step_seconds, compile_seconds = _time(lambda: step(start, data), args.repeats)
    return dict(method="df-irl", N=n_arms, K=problem.budget, seed=seed, step_seconds=step_seconds,
                compile_seconds=compile_seconds, note="")


def time_me_irl(args, n_arms: int) -> dict:
    from bayes_rmab.baseline.maxent import empirical_statistics, maxent_init, maxent_step, memory_estimate_gb

    seed, problem, rewards, trajectories = _instance(args, n_arms)
    row = dict(method="me-irl", N=n_arms, K=problem.budget, seed=seed)
    try:
        statistics = empirical_statistics(trajectories, 2, discount=problem.discount)
        state = maxent_init(np.zeros((n_arms, 2)))

        def call():
            return maxent_step(state, problem.transitions, statistics, budget=problem.budget,
                               horizon=args.horizon, discount=problem.discount)

        step_seconds, compile_seconds = _time(call, args.repeats)
    except ValueError as error:
        return row | dict(step_seconds=np.nan, compile_seconds=np.nan, note=f"refused: {error}")
    memory = memory_estimate_gb(n_arms, 2, problem.budget, args.horizon)
    return row | dict(step_seconds=step_seconds, compile_seconds=compile_seconds,
                      note=f"working memory about {memory:.3g} GB")


def main(args: argparse.Namespace) -> dict:
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n_arms in df_irl_sizes(args.max_arms):
        rows.append(time_df_irl(args, n_arms))
        print(f"DF-IRL N={n_arms} K={rows[-1]['K']}: step {rows[-1]['step_seconds']:.3g} s, "
              f"compile {rows[-1]['compile_seconds']:.3g} s", flush=True)
    stop = "reached --maxent-max-arms"
    for n_arms in range(2, args.maxent_max_arms + 1):
        rows.append(time_me_irl(args, n_arms))
        row = rows[-1]
        print(f"ME-IRL N={n_arms} K={row['K']}: step {row['step_seconds']:.3g} s, compile "
              f"{row['compile_seconds']:.3g} s {row['note']}", flush=True)
        if row["note"].startswith("refused"):
            stop = f"refused at N={n_arms} (memory)"
            break
        if row["step_seconds"] > args.maxent_cap:
            stop = f"step over {args.maxent_cap:g} s at N={n_arms}"
            break

    def series(method):
        chosen = [r for r in rows if r["method"] == method and np.isfinite(r["step_seconds"])]
        return np.array([r["N"] for r in chosen], float), np.array([r["step_seconds"] for r in chosen])

    summary = {"machine": f"{platform.processor() or platform.machine()}, {jax.devices()[0].device_kind}",
               "budget": "K = max(1, N // 10)", "maxent_stop": stop}
    for method in ("df-irl", "me-irl"):
        n, seconds = series(method)
        summary[f"{method}_largest_N"] = int(n[-1]) if len(n) else None
        summary[f"{method}_largest_step_seconds"] = float(seconds[-1]) if len(n) else None
        # log-log slope over the upper half of the sizes: about 1 for linear cost
        upper = n >= np.median(n) if len(n) else n
        summary[f"{method}_loglog_slope_upper"] = (
            float(np.polyfit(np.log(n[upper]), np.log(seconds[upper]), 1)[0]) if upper.sum() >= 2 else None)
    _, me_seconds = series("me-irl")
    if len(me_seconds) >= 4:  # growth factor per added arm over the last three sizes: about M = 2 (or more)
        summary["me-irl_growth_per_arm_last3"] = float(np.exp(np.mean(np.diff(np.log(me_seconds[-4:])))))
    write_csv(args.out / "fig4_timing.csv", rows)

    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(5, 3.5))
    for method, colour, label in (("df-irl", "tab:blue", "DF-IRL (value and grad)"),
                                  ("me-irl", "tab:orange", "ME-IRL (joint MDP step)")):
        n, seconds = series(method)
        axis.plot(n, seconds, "o-", color=colour, label=label)
    refused = [r["N"] for r in rows if r["note"].startswith("refused")]
    if refused:
        axis.axvline(refused[0], color="tab:orange", linestyle=":", label=f"ME-IRL refused (memory), N={refused[0]}")
    axis.set(xscale="log", yscale="log", xlabel="arms N (M=2, K=max(1, N//10))", ylabel="seconds per gradient step",
             title=f"median of {args.repeats} steps after compiling")
    axis.legend(fontsize=8)
    save_figure(figure, args.out / "fig4.png")
    plt.close(figure)
    print(f"wrote {args.out}/fig4.png and fig4_timing.csv; summary: {summary}")
    return summary


if __name__ == "__main__":
    main(parse_args())
