"""The seed's Fig. 2, made fair: DF-IRL (as the seed ran it, and as we run it) against ME-IRL on a two-arm
problem as the number of trajectories J grows, under two experts, with metrics that do not favour
either method's reward scale.

N = 2, M = 2, K = 1, H = 10, gamma = 0.99, expert temperature 0.1.  Instance i (the seed's generator)
is seeded with ``seed + i``.  For each instance, expert and J, J expert trajectories are drawn and
fitted by

* ``seed-dfirl``: the seed's DF-IRL: the ``unconstrained`` model with a flat prior (reward scale 1e6),
  30 epochs of Adam from zero rewards (``MAP.seed()``), the Bernoulli likelihood (the seed's Eq. 7);
* ``map``: our MAP: the ``monotone`` model (half-normal increments, scale 1) to convergence (``MAP()``),
  with the likelihood of the expert that drew the data (``kind``);
* ``nuts`` (with ``--nuts``): the posterior mean of the same model by NUTS, plus the width and coverage
  of the central 90% interval of each arm's ``R[i, 1] - R[i, 0]``;
* ``me-irl``: maximum causal entropy IRL on the joint MDP of exactly K pulls (the seed's baseline,
  no penalty); ``me-irl-l2``: the same with its L2 penalty ``--maxent-l2`` (1 by default), whose
  optimum always exists;
* ``zero``: all-zero rewards (the uniform soft policy, a random plan): the floor every method must beat.

Two experts: ``bernoulli`` pulls each arm independently with its soft top-k probability (the seed's
expert, and DF-IRL's likelihood; a step may pull 0 or 2 arms, outside ME-IRL's joint MDP) and
``exact_k`` draws exactly K arms from the same scores conditioned on K pulls (the model that matches
ME-IRL's joint MDP, and our ``kind="exact_k"`` likelihood).

Metrics (CSV columns):

* ``soft_k_l2``: the seed's metric over all 4 joint states, at the expert's temperature for every
  method.  DF-IRL is handed that temperature, which fixes its reward scale; ME-IRL's scale is its own.
* ``soft_k_l2_best`` (``best_scale``): the same with the learned rewards at their best single scale
  ``c >= 0`` (`_shared.best_scale_soft_k_l2`).  An ORACLE: it uses the true rewards to choose ``c``.
  It measures the shape of the learned rewards, fairly across methods whose scales differ.
* ``normalised``: decision quality, ``(V_learned - V_random) / (V_true - V_random)`` of the strict
  Whittle top-K plan under the true rewards (`policy_value`, common random numbers per instance; 1 is
  the true-reward plan, 0 a random plan).  Scale-free: top-K ignores the scale.
* ``inverted``: the fraction of arms whose learned rewards fall from state 0 to state 1.

``fig2_paired.csv``: paired differences over the instances (same seeds, same data sets) of these three
metrics, ``first - second``, with their standard deviation, standard error ``sd / sqrt(n)`` and paired t
(`_shared.paired_difference`), and how many instances favour ``first`` (lower soft-k L2, higher value)
or tie: between every two methods at each J (``J == J_second``) and averaged over the values of J per
instance (``J == "all"``), and within each method between each J and the largest (``first == second``).

FitWarnings are silenced while fitting; each fit's diagnostics are in the CSV's ``diagnostics``.

    python examples/fig2_small_problem.py             # 3 instances, J = 1, 2, 5, 10, a few minutes
    python examples/fig2_small_problem.py --paper     # 10 instances, J = 1, 2, 3, 4, 5, 10, 20, 50, NUTS
    python examples/fig2_small_problem.py --merge docs/results/fig2/fig2_metrics.csv  # fits nothing
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _shared import (best_scale_soft_k_l2, machine_load, paired_difference, save_figure, seed_dfirl,  # noqa: E402
                     write_csv)

PAPER_TRAJECTORIES = (1, 2, 3, 4, 5, 10, 20, 50)
EXPERTS = ("bernoulli", "exact_k")
METHODS = ("seed-dfirl", "map", "nuts", "me-irl", "me-irl-l2", "zero")
LABELS = {"seed-dfirl": "seed's DF-IRL (30 Adam epochs, no prior)", "map": "MAP (monotone, converged)",
          "nuts": "NUTS posterior mean", "me-irl": "ME-IRL", "me-irl-l2": "ME-IRL + L2", "zero": "zero rewards"}
# metric -> +1 when higher is better, -1 when lower is (for the paired statistics)
PAIRED_METRICS = {"soft_k_l2": -1, "soft_k_l2_best": -1, "normalised": 1}
COLOURS = {"seed-dfirl": "tab:purple", "map": "tab:blue", "nuts": "tab:green", "me-irl": "tab:orange",
           "me-irl-l2": "tab:red", "zero": "grey"}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", type=int, default=3)
    parser.add_argument("--paper", action="store_true",
                        help="the seed's settings: 10 instances, J = 1, 2, 3, 4, 5, 10, 20, 50, with NUTS")
    parser.add_argument("--trajectories", type=int, nargs="+", default=[1, 2, 5, 10], help="the values of J")
    parser.add_argument("--experts", nargs="+", choices=EXPERTS, default=list(EXPERTS))
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--epochs", type=int, default=30, help="the seed's DF-IRL: Adam epochs")
    parser.add_argument("--maxent-steps", type=int, default=500, help="ME-IRL optimiser steps")
    parser.add_argument("--maxent-learning-rate", type=float, default=0.05)
    parser.add_argument("--maxent-l2", type=float, default=1.0, help="the penalty of the me-irl-l2 row")
    parser.add_argument("--temperature", type=float, default=0.1)
    parser.add_argument("--nuts", action="store_true", help="also fit NUTS: posterior mean, interval width, coverage")
    parser.add_argument("--chains", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--samples", type=int, default=500)
    parser.add_argument("--value-trajectories", type=int, default=2000, help="Monte Carlo rollouts per value")
    parser.add_argument("--seed", type=int, default=0, help="instance i uses seed + i")
    parser.add_argument("--first-instance", type=int, default=0,
                        help="run instances first, first + 1, ... (to split a run over processes)")
    parser.add_argument("--merge", type=Path, nargs="+", default=None, metavar="CSV",
                        help="fit nothing: summarise and plot these fig2_metrics.csv files together")
    parser.add_argument("--out", type=Path, default=Path("out/fig2"))
    args = parser.parse_args(argv)
    if args.paper:
        args.instances = 10
        args.trajectories = list(PAPER_TRAJECTORIES)
        args.nuts = True
    return args


def _interval(draws: np.ndarray, true_rewards: np.ndarray, level: float = 0.9) -> tuple[float, float]:
    """Mean width and coverage (fraction of arms) of the central interval of R[:, 1] - R[:, 0]."""
    differences = draws[..., 1] - draws[..., 0]  # (draws, N)
    low, high = np.quantile(differences, [(1 - level) / 2, (1 + level) / 2], axis=0)
    truth = true_rewards[:, 1] - true_rewards[:, 0]
    return float(np.mean(high - low)), float(np.mean((low <= truth) & (truth <= high)))


def _fits(args, problem, true_rewards, train, expert, seed):
    """{method: (rewards (N, M), extra columns)} for one data set."""
    import bayes_rmab as br

    kind = "exact_k" if expert == "exact_k" else "bernoulli"
    common = dict(temperature=args.temperature, seed=seed, progress_bar=False)
    out = {}

    def timed(method, run):
        start = time.perf_counter()
        rewards, extra = run()
        out[method] = (np.asarray(rewards, dtype=np.float64), extra | {"seconds": time.perf_counter() - start})

    def fitted(**settings):
        result = br.fit(problem, train, **settings, **common)
        return result.rewards(), {"diagnostics": "; ".join(result.problems)}

    def nuts():
        result = br.fit(problem, train, model="monotone", kind=kind, **common,
                        method=br.NUTS(num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples))
        width, covered = _interval(np.asarray(result.reward_draws()), np.asarray(true_rewards))
        return result.rewards(), {"interval_width": width, "covered": covered,
                                  "diagnostics": "; ".join(result.problems)}

    def maxent(l2):
        result = br.maxent_irl(problem, train, n_steps=args.maxent_steps, learning_rate=args.maxent_learning_rate,
                               l2=l2, warn=False)
        return result.rewards, {"converged": float(result.converged), "diagnostics": "; ".join(result.problems)}

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", br.FitWarning)
        timed("seed-dfirl", lambda: fitted(**seed_dfirl(args.epochs)))
        timed("map", lambda: fitted(model="monotone", method=br.MAP(), kind=kind))
        if args.nuts:
            timed("nuts", nuts)
        timed("me-irl", lambda: maxent(0.0))
        timed("me-irl-l2", lambda: maxent(args.maxent_l2))
    timed("zero", lambda: (np.zeros_like(true_rewards), {}))
    return out


def main(args: argparse.Namespace) -> dict:
    import bayes_rmab as br
    from bayes_rmab.core.metrics import all_joint_states

    n_arms, n_states, budget, discount = 2, 2, 1, 0.99
    states = all_joint_states(n_arms, n_states)
    args.out.mkdir(parents=True, exist_ok=True)
    load_before = machine_load()
    if args.merge:
        return finish([row for path in args.merge for row in read_rows(path)], args, load_before)
    rows = []
    for instance in range(args.first_instance, args.first_instance + args.instances):
        seed = args.seed + instance
        keys = jax.random.split(jax.random.key(seed), 3 + len(args.trajectories))
        problem = br.random_rmab(keys[0], n_arms, n_states, budget=budget, discount=discount)
        true_rewards = br.random_rewards(keys[1], n_arms, n_states)
        value_key = keys[2]  # one key per instance: common random numbers across methods, experts and J
        for key, n_trajectories in zip(keys[3:], args.trajectories):
            for expert in args.experts:
                train = br.rollout(key, problem, true_rewards, n_trajectories=n_trajectories, horizon=args.horizon,
                                   temperature=args.temperature, sampling=expert)
                off_budget = float(np.mean(train.actions.sum(-1) != budget))
                for method, (rewards, extra) in _fits(args, problem, true_rewards, train, expert, seed).items():
                    best, scale = best_scale_soft_k_l2(problem, true_rewards, rewards, states,
                                                       temperature=args.temperature)
                    value = br.policy_value(value_key, problem, rewards, true_rewards, horizon=args.horizon,
                                            n_trajectories=args.value_trajectories)
                    rows.append(dict(
                        instance=instance, seed=seed, expert=expert, J=n_trajectories, method=method,
                        soft_k_l2=br.soft_k_l2(problem.transitions, true_rewards, rewards, states, budget=budget,
                                               discount=discount, temperature=args.temperature),
                        soft_k_l2_best=best, best_scale=scale, normalised=value.normalised,
                        normalised_se=value.normalised_se, value_learned=value.learned, value_true=value.true,
                        value_random=value.random, inverted=float(br.inverted_fraction(rewards)),
                        reward_difference_1=float(rewards[0, 1] - rewards[0, 0]),
                        reward_difference_2=float(rewards[1, 1] - rewards[1, 0]),
                        interval_width=extra.get("interval_width", np.nan), covered=extra.get("covered", np.nan),
                        converged=extra.get("converged", np.nan), off_budget_steps=off_budget,
                        seconds=extra["seconds"], diagnostics=extra.get("diagnostics", "")))
                done = [r for r in rows if (r["instance"], r["J"], r["expert"]) == (instance, n_trajectories, expert)]
                print(f"instance {instance} (seed {seed}) {expert} J={n_trajectories}: "
                      + ", ".join(f"{r['method']} {r['soft_k_l2']:.3f}/{r['soft_k_l2_best']:.3f}" for r in done),
                      flush=True)
        write_csv(args.out / "fig2_metrics.csv", rows)  # after every instance: a stopped run keeps its rows
    return finish(rows, args, load_before)


def read_rows(path: Path) -> list[dict]:
    """Rows of a fig2_metrics.csv, numbers as numbers."""
    import csv

    text = ("expert", "method", "diagnostics")
    with open(path, newline="") as handle:
        return [{key: value if key in text else (int(value) if key in ("instance", "seed", "J") else float(value))
                 for key, value in row.items()} for row in csv.DictReader(handle)]


def finish(rows: list[dict], args, load_before: str) -> dict:
    """Write the metrics, the summary and the figure."""
    rows = sorted(rows, key=lambda r: (r["instance"], r["J"], r["expert"], METHODS.index(r["method"])))
    args.instances = len({r["instance"] for r in rows})
    args.trajectories = sorted({r["J"] for r in rows})
    args.experts = [e for e in EXPERTS if any(r["expert"] == e for r in rows)]
    summary = summarise(rows, args)
    summary_rows = summary["rows"]
    for row in summary_rows:
        row.update(load_start=load_before, load_end=machine_load())
    write_csv(args.out / "fig2_metrics.csv", rows)
    write_csv(args.out / "fig2_summary.csv", summary_rows)
    write_csv(args.out / "fig2_paired.csv", paired(rows, args))
    plot(rows, args, args.out / "fig2.png")
    print(f"wrote {args.out}/fig2.png and fig2_*.csv ({load_before} at the start, {machine_load()} at the end)")
    return summary


def summarise(rows: list[dict], args) -> dict:
    """Per expert, J and method: means and standard deviations over instances."""
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    out = []
    for expert in args.experts:
        for n_trajectories in args.trajectories:
            for method in methods:
                chosen = [r for r in rows if (r["expert"], r["J"], r["method"]) == (expert, n_trajectories, method)]
                column = {name: np.array([r[name] for r in chosen], dtype=float) for name in chosen[0]
                          if name not in ("expert", "method", "diagnostics")}
                gain = column["value_learned"] - column["value_random"]
                possible = column["value_true"] - column["value_random"]
                out.append(dict(
                    expert=expert, J=n_trajectories, method=method, instances=len(chosen),
                    soft_k_l2_mean=column["soft_k_l2"].mean(), soft_k_l2_sd=_sd(column["soft_k_l2"]),
                    soft_k_l2_best_mean=column["soft_k_l2_best"].mean(),
                    soft_k_l2_best_sd=_sd(column["soft_k_l2_best"]),
                    normalised_mean=column["normalised"].mean(), normalised_sd=_sd(column["normalised"]),
                    normalised_pooled=float(gain.sum() / possible.sum()),
                    inverted_mean=column["inverted"].mean(), converged_fraction=np.nanmean(column["converged"])
                    if np.isfinite(column["converged"]).any() else np.nan,
                    interval_width_mean=np.nanmean(column["interval_width"])
                    if np.isfinite(column["interval_width"]).any() else np.nan,
                    coverage90=np.nanmean(column["covered"]) if np.isfinite(column["covered"]).any() else np.nan,
                    off_budget_steps_mean=column["off_budget_steps"].mean(),
                    seeds=" ".join(str(int(s)) for s in column["seed"])))
    return {"instances": args.instances, "seeds": sorted({r["seed"] for r in rows}), "J": list(args.trajectories),
            "experts": list(args.experts), "methods": methods, "rows": out}


def paired(rows: list[dict], args) -> list[dict]:
    """Paired differences over instances (see the module docstring): between methods at each J and
    averaged over J, and within each method between each J and the largest."""
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    instances = sorted({r["instance"] for r in rows})
    value = {(r["expert"], r["J"], r["method"], r["instance"]): r for r in rows}
    last = max(args.trajectories)
    out = []

    def add(expert, metric, first, j_first, second, j_second, a, b):
        sign = PAIRED_METRICS[metric]
        out.append(dict(expert=expert, metric=metric, first=first, J=j_first, second=second, J_second=j_second,
                        **paired_difference(a, b), first_better=int(np.sum(sign * (a - b) > 0)),
                        ties=int(np.sum(a == b))))

    for expert in args.experts:
        for metric in PAIRED_METRICS:
            table = {(m, j): np.array([value[expert, j, m, i][metric] for i in instances], dtype=float)
                     for m in methods for j in args.trajectories}
            for a, b in ((a, b) for k, a in enumerate(methods) for b in methods[k + 1:]):
                for j in args.trajectories:
                    add(expert, metric, a, j, b, j, table[a, j], table[b, j])
                if len(args.trajectories) > 1:
                    add(expert, metric, a, "all", b, "all", np.mean([table[a, j] for j in args.trajectories], axis=0),
                        np.mean([table[b, j] for j in args.trajectories], axis=0))
            for m in methods:
                for j in args.trajectories[:-1]:
                    add(expert, metric, m, j, m, last, table[m, j], table[m, last])
    return out


def _sd(values: np.ndarray) -> float:
    return float(values.std(ddof=1)) if len(values) > 1 else np.nan


def plot(rows: list[dict], args, path: Path) -> Path:
    """Rows: experts; columns: soft-k L2 at the expert's temperature, at the oracle scale, decision value."""
    import matplotlib.pyplot as plt

    panels = (("soft_k_l2", f"soft-k L2 at T={args.temperature:g}"),
              ("soft_k_l2_best", "soft-k L2, best scale (oracle)"), ("normalised", "normalised value"))
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    figure, axes = plt.subplots(len(args.experts), 3, figsize=(14, 3.6 * len(args.experts)), squeeze=False)
    for row_axes, expert in zip(axes, args.experts):
        for axis, (name, label) in zip(row_axes, panels):
            for method in methods:
                values = np.array([[next(r[name] for r in rows if (r["instance"], r["J"], r["expert"], r["method"])
                                         == (i, j, expert, method)) for j in args.trajectories]
                                   for i in sorted({r["instance"] for r in rows})], dtype=float)
                mean = values.mean(axis=0)
                axis.plot(args.trajectories, mean, marker="o", color=COLOURS[method], label=LABELS[method],
                          markersize=3, linestyle="--" if method == "zero" else "-")
                if args.instances > 1:
                    error = values.std(axis=0, ddof=1) / np.sqrt(args.instances)
                    axis.fill_between(args.trajectories, mean - error, mean + error, color=COLOURS[method], alpha=0.15)
            axis.set(xscale="log", xlabel="trajectories J", title=f"{label}, {expert} expert")
            axis.set_xticks(args.trajectories, [str(j) for j in args.trajectories])
            axis.minorticks_off()
    axes[0, 0].legend(fontsize=7)
    figure.suptitle(f"N=2, K=1, H={args.horizon}: mean ± s.e. over {args.instances} instances")
    figure.tight_layout()
    save_figure(figure, path)
    plt.close(figure)
    return path


if __name__ == "__main__":
    main(parse_args())
