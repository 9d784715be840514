"""The seed's Fig. 3: DF-IRL (our MAP) on N = 100 arms from J = 3 trajectories, the metric per epoch.

N = 100, M = 2, K = 20, H = 10, gamma = 0.99, 30 epochs.  For each random instance (the seed's
generator, seeded) the soft-k L2 distance between the learned and the expert's soft Whittle policy is
taken at the joint states of held-out expert trajectories after every epoch.  With ``--nuts`` the
posterior mean from NUTS is also planned with.  Decision quality, under the true rewards, of the
Whittle policy planned with the learned rewards is reported raw and normalised against random calls.

    python examples/fig3_large_problem.py             # 3 instances, a few minutes
    python examples/fig3_large_problem.py --paper     # 10 instances, as the seed
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _shared import save_figure, write_csv  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", type=int, default=3)
    parser.add_argument("--paper", action="store_true", help="the seed's settings: 10 instances")
    parser.add_argument("--arms", type=int, default=100)
    parser.add_argument("--budget", type=int, default=20)
    parser.add_argument("--trajectories", type=int, default=3)
    parser.add_argument("--held-out", type=int, default=10, help="held-out expert trajectories for the metric")
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--temperature", type=float, default=0.1)
    parser.add_argument("--nuts", action="store_true", help="also fit NUTS and plan with its posterior mean")
    parser.add_argument("--value-trajectories", type=int, default=1000, help="Monte Carlo rollouts for the value")
    parser.add_argument("--seed", type=int, default=0, help="instance i uses seed + i")
    parser.add_argument("--out", type=Path, default=Path("out/fig3"))
    args = parser.parse_args(argv)
    if args.paper:
        args.instances = 10
    return args


def main(args: argparse.Namespace) -> dict:
    import bayes_rmab as br

    args.out.mkdir(parents=True, exist_ok=True)
    curve_rows, value_rows = [], []
    for instance in range(args.instances):
        seed = args.seed + instance
        keys = jax.random.split(jax.random.key(seed), 5)
        problem = br.random_rmab(keys[0], args.arms, 2, budget=args.budget, discount=0.99)
        true_rewards = br.random_rewards(keys[1], args.arms, 2)
        train, held_out = (
            br.rollout(key, problem, true_rewards, n_trajectories=n, horizon=args.horizon,
                       temperature=args.temperature)
            for key, n in ((keys[2], args.trajectories), (keys[3], args.held_out))
        )
        # the seed's DF-IRL (Adam, a fixed number of epochs), the metric at the held-out states per epoch
        track = br.soft_k_l2_callback(problem, true_rewards, held_out.states, temperature=args.temperature)
        fits = {"map": br.fit(br.RMABDataset(problem, train, true_rewards=true_rewards),
                              method=br.MAP.seed(args.epochs), temperature=args.temperature, seed=seed,
                              callback=track, progress_bar=False)}
        curve = fits["map"].idata.fit_history["soft_k_l2"].values
        curve_rows += [dict(instance=instance, seed=seed, epoch=epoch, soft_k_l2=float(value))
                       for epoch, value in enumerate(curve)]
        if args.nuts:
            fits["nuts"] = br.fit(problem, train, method=br.NUTS(), temperature=args.temperature, seed=seed,
                                  progress_bar=False)
        for method, result in fits.items():
            value = br.policy_value(keys[4], problem, result.rewards(), true_rewards, horizon=args.horizon,
                                    n_trajectories=args.value_trajectories)
            value_rows.append(dict(instance=instance, seed=seed, method=method, ratio=value.ratio,
                                   ratio_se=value.ratio_se, normalised=value.normalised,
                                   normalised_se=value.normalised_se, diagnostics="; ".join(result.problems)))
        print(f"instance {instance} (seed {seed}): soft-k L2 {curve[0]:.3f} -> {curve[10]:.3f} (epoch 10) -> "
              f"{curve[-1]:.3f} (epoch {args.epochs}); "
              + ", ".join(f"{r['method']} value {100 * r['ratio']:.1f}% (normalised {100 * r['normalised']:.0f}%)"
                          for r in value_rows[-len(fits):]))

    curves = np.array([[r["soft_k_l2"] for r in curve_rows if r["instance"] == i] for i in range(args.instances)])
    summary = {"instances": args.instances, "seeds": [args.seed + i for i in range(args.instances)],
               "epoch10_over_final": float(np.mean(curves[:, 10] / curves[:, -1])) if args.epochs >= 10 else None}
    for method in sorted({r["method"] for r in value_rows}):
        ratios = np.array([r["ratio"] for r in value_rows if r["method"] == method])
        normalised = np.array([r["normalised"] for r in value_rows if r["method"] == method])
        summary[f"{method}_ratio_mean"] = float(ratios.mean())
        summary[f"{method}_ratio_sem"] = float(ratios.std(ddof=1) / np.sqrt(len(ratios))) if len(ratios) > 1 else None
        summary[f"{method}_normalised_mean"] = float(normalised.mean())
        summary[f"{method}_normalised_sem"] = (
            float(normalised.std(ddof=1) / np.sqrt(len(normalised))) if len(normalised) > 1 else None
        )
    write_csv(args.out / "fig3_curves.csv", curve_rows)
    write_csv(args.out / "fig3_values.csv", value_rows)
    write_csv(args.out / "fig3_summary.csv", [{k: v for k, v in summary.items() if k != "seeds"} | {
        "seeds": " ".join(map(str, summary["seeds"]))}])

    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(5, 3.5))
    epochs = np.arange(curves.shape[1])
    axis.plot(epochs, curves.T, color="tab:blue", alpha=0.25, linewidth=1)
    axis.plot(epochs, curves.mean(axis=0), color="tab:blue", linewidth=2, label=f"mean of {args.instances}")
    axis.set(xlabel="epoch", ylabel="soft-k L2 (held-out states)",
             title=f"DF-IRL (MAP), N={args.arms}, K={args.budget}, J={args.trajectories}")
    axis.legend()
    save_figure(figure, args.out / "fig3.png")
    plt.close(figure)
    print(f"wrote {args.out}/fig3.png and fig3_*.csv; summary: {summary}")
    return summary


if __name__ == "__main__":
    main(parse_args())
