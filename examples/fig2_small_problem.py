"""The seed's Fig. 2: DF-IRL against ME-IRL on a two-arm problem as the number of trajectories J grows.

N = 2, M = 2, K = 1, H = 10, gamma = 0.99, expert temperature 0.1.  For each random instance (the
seed's generator, instance i seeded with ``seed + i``) and each J, J expert trajectories are drawn and
fitted by

* DF-IRL: our MAP (``br.fit(method=br.MAP.seed())``, 30 epochs of Adam), the seed's decision-focused IRL;
* ME-IRL: maximum causal entropy IRL on the joint MDP (``bayes_rmab.baseline.maxent.maxent_irl``); its
  ``converged`` flag is a CSV column (its maximum-likelihood reward often does not exist from few
  trajectories; ``--maxent-l2`` adds its L2 penalty).

The metric is the soft-k L2 distance between the expert's soft Whittle policy (true rewards) and the
soft Whittle policy of the learned rewards, over ALL 4 joint states (``all_joint_states(2, 2)``), at
the expert's temperature for both methods.  ME-IRL's reward scale is its own (its rewards make a
Boltzmann policy over joint soft values, not a soft top-k of Whittle indices at temperature 0.1), so
its rewards are planned with on a scale they were not fitted for; the metric is not scale invariant.

With ``--nuts`` (on with ``--paper``) the Bayesian view is added: a small NUTS posterior
(2 chains x (300 + 300) by default), its posterior mean's soft-k L2, and the width and coverage of
the central 90% posterior interval of each arm's reward difference ``R[i, 1] - R[i, 0]``.

The figure shows the mean over instances and, shaded, the min-max range.

    python examples/fig2_small_problem.py             # 3 instances, J = 1, 2, 5, 10, a few minutes
    python examples/fig2_small_problem.py --paper     # 10 instances, J = 1, 2, 3, 4, 5, 10, 20, 50, NUTS
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _shared import save_figure, write_csv  # noqa: E402

PAPER_TRAJECTORIES = (1, 2, 3, 4, 5, 10, 20, 50)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", type=int, default=3)
    parser.add_argument("--paper", action="store_true",
                        help="the seed's settings: 10 instances, J = 1, 2, 3, 4, 5, 10, 20, 50, with NUTS")
    parser.add_argument("--trajectories", type=int, nargs="+", default=[1, 2, 5, 10], help="the values of J")
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--epochs", type=int, default=30, help="DF-IRL (MAP) epochs")
    parser.add_argument("--maxent-steps", type=int, default=500, help="ME-IRL optimiser steps")
    parser.add_argument("--maxent-learning-rate", type=float, default=0.05)
    parser.add_argument("--maxent-l2", type=float, default=0.0, help="ME-IRL's L2 penalty (0: the seed's ME-IRL)")
    parser.add_argument("--temperature", type=float, default=0.1)
    parser.add_argument("--nuts", action="store_true", help="also fit NUTS: posterior interval width and coverage")
    parser.add_argument("--chains", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0, help="instance i uses seed + i")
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


def main(args: argparse.Namespace) -> dict:
    import bayes_rmab as br
    from bayes_rmab.baseline.maxent import maxent_irl
    from bayes_rmab.core.metrics import all_joint_states

    n_arms, n_states, budget, discount = 2, 2, 1, 0.99
    states = all_joint_states(n_arms, n_states)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for instance in range(args.instances):
        seed = args.seed + instance
        keys = jax.random.split(jax.random.key(seed), 2 + len(args.trajectories))
        problem = br.random_rmab(keys[0], n_arms, n_states, budget=budget, discount=discount)
        true_rewards = br.random_rewards(keys[1], n_arms, n_states)

        def metric(learned):
            return br.soft_k_l2(problem.transitions, true_rewards, learned, states, budget=budget,
                                discount=discount, temperature=args.temperature)

        for key, n_trajectories in zip(keys[2:], args.trajectories):
            train = br.rollout(key, problem, true_rewards, n_trajectories=n_trajectories, horizon=args.horizon,
                               temperature=args.temperature)
            base = dict(instance=instance, seed=seed, J=n_trajectories)
            start = time.perf_counter()
            fit_map = br.fit(problem, train, method=br.MAP.seed(args.epochs), temperature=args.temperature,
                             seed=seed, progress_bar=False)
            rows.append(base | dict(method="df-irl", soft_k_l2=metric(fit_map.rewards()),
                                    interval_width=np.nan, covered=np.nan, seconds=time.perf_counter() - start,
                                    converged=np.nan, diagnostics="; ".join(fit_map.problems)))
            start = time.perf_counter()
            fit_maxent = maxent_irl(problem, train, n_steps=args.maxent_steps, learning_rate=args.maxent_learning_rate,
                                    l2=args.maxent_l2, warn=False)
            rows.append(base | dict(method="me-irl", soft_k_l2=metric(fit_maxent.rewards),
                                    interval_width=np.nan, covered=np.nan, seconds=time.perf_counter() - start,
                                    converged=float(fit_maxent.converged), diagnostics="; ".join(fit_maxent.problems)))
            if args.nuts:
                start = time.perf_counter()
                fit_nuts = br.fit(problem, train, method=br.NUTS(num_chains=args.chains, num_warmup=args.warmup,
                                                                 num_samples=args.samples),
                                  temperature=args.temperature, seed=seed, progress_bar=False)
                width, covered = _interval(np.asarray(fit_nuts.reward_draws()), np.asarray(true_rewards))
                rows.append(base | dict(method="nuts", soft_k_l2=metric(fit_nuts.rewards()),
                                        interval_width=width, covered=covered,
                                        seconds=time.perf_counter() - start, converged=np.nan,
                                        diagnostics="; ".join(fit_nuts.problems)))
            print(f"instance {instance} (seed {seed}) J={n_trajectories}: "
                  + ", ".join(f"{r['method']} {r['soft_k_l2']:.3f}" for r in rows if r["instance"] == instance
                              and r["J"] == n_trajectories))

    methods = [m for m in ("df-irl", "me-irl", "nuts") if any(r["method"] == m for r in rows)]

    def column(method, name):  # (instances, len(J))
        return np.array([[next(r[name] for r in rows if r["instance"] == i and r["J"] == j and r["method"] == method)
                          for j in args.trajectories] for i in range(args.instances)], dtype=float)

    summary = {"instances": args.instances, "seeds": [args.seed + i for i in range(args.instances)],
               "J": list(args.trajectories)}
    for method in methods:
        values = column(method, "soft_k_l2")
        summary[f"{method}_soft_k_l2_mean"] = [float(v) for v in values.mean(axis=0)]
    summary["me-irl_converged_fraction"] = [float(v) for v in column("me-irl", "converged").mean(axis=0)]
    if "nuts" in methods:
        summary["nuts_interval_width_mean"] = [float(v) for v in column("nuts", "interval_width").mean(axis=0)]
        summary["nuts_coverage90"] = [float(v) for v in column("nuts", "covered").mean(axis=0)]
    write_csv(args.out / "fig2_metrics.csv", rows)
    write_csv(args.out / "fig2_summary.csv", [
        {"J": j} | {key: values[index] for key, values in summary.items() if key not in ("instances", "seeds", "J")}
        | {"instances": args.instances, "seeds": " ".join(map(str, summary["seeds"]))}
        for index, j in enumerate(args.trajectories)])

    import matplotlib.pyplot as plt

    panels = 2 if "nuts" in methods else 1
    figure, axes = plt.subplots(1, panels, figsize=(5 * panels, 3.5), squeeze=False)
    axis = axes[0, 0]
    colours = {"df-irl": "tab:blue", "me-irl": "tab:orange", "nuts": "tab:green"}
    labels = {"df-irl": "DF-IRL (MAP)", "me-irl": "ME-IRL", "nuts": "NUTS posterior mean"}
    for method in methods:
        values = column(method, "soft_k_l2")
        axis.plot(args.trajectories, values.mean(axis=0), "o-", color=colours[method], label=labels[method])
        axis.fill_between(args.trajectories, values.min(axis=0), values.max(axis=0), color=colours[method],
                          alpha=0.2)
    axis.set(xscale="log", xlabel="trajectories J", ylabel="soft-k L2 (all 4 joint states)",
             title=f"N=2, K=1, H={args.horizon}: mean, min-max of {args.instances}")
    axis.legend()
    if panels == 2:
        axis = axes[0, 1]
        width, covered = column("nuts", "interval_width"), column("nuts", "covered")
        axis.plot(args.trajectories, width.mean(axis=0), "o-", color="tab:green", label="90% width (mean)")
        axis.fill_between(args.trajectories, width.min(axis=0), width.max(axis=0), color="tab:green", alpha=0.2)
        axis.set(xscale="log", xlabel="trajectories J", ylabel="90% interval width of R[:,1]-R[:,0]")
        twin = axis.twinx()
        twin.plot(args.trajectories, covered.mean(axis=0), "s--", color="black", label="coverage")
        twin.axhline(0.9, color="grey", linewidth=0.8, linestyle=":")
        twin.set(ylabel="coverage (fraction of arms)", ylim=(-0.05, 1.05))
        axis.legend(loc="upper right")
        twin.legend(loc="lower left")
    save_figure(figure, args.out / "fig2.png")
    plt.close(figure)
    print(f"wrote {args.out}/fig2.png and fig2_*.csv; summary: {summary}")
    return summary


if __name__ == "__main__":
    main(parse_args())
