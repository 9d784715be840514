"""The seed's Fig. 3: DF-IRL on N = 100 arms from J = 3 trajectories, the metric per epoch, for the seed's
DF-IRL and ours side by side.

N = 100, M = 2, K = 20, H = 10, gamma = 0.99, expert temperature 0.1 (Bernoulli expert, the seed's).
For each random instance (the seed's generator, instance i seeded with ``seed + i``) three fits:

* ``seed-dfirl``: the seed's DF-IRL: ``unconstrained`` model, flat prior, ``--epochs`` (30) epochs of
  Adam from zero rewards (``MAP.seed()``; `_shared.seed_dfirl`);
* ``monotone-30``: the ``monotone`` model, the same 30 Adam epochs (this README's earlier Fig. 3);
* ``map``: the ``monotone`` model to convergence (``MAP()``: L-BFGS after 10 Adam epochs, stopping
  rules; its epochs are recorded in ``epochs``).

The soft-k L2 distance between the learned and the expert's soft Whittle policy at the joint states of
10 held-out expert trajectories is recorded after every epoch (``callback=soft_k_l2_callback``).  At
the end: that distance, the same at the learned rewards' best single scale (an oracle,
`_shared.best_scale_soft_k_l2`), the share of arms with inverted rewards, and the decision quality
under the true rewards of the Whittle top-K plan made with the learned rewards, raw and normalised
against random calls (``(V - V_random) / (V_true - V_random)``).  With ``--nuts`` the NUTS posterior
mean (monotone) is added to the final metrics.

    python examples/fig3_large_problem.py             # 3 instances, a few minutes
    python examples/fig3_large_problem.py --paper     # 10 instances, as the seed
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _shared import best_scale_soft_k_l2, machine_load, save_figure, seed_dfirl, write_csv  # noqa: E402

LABELS = {"seed-dfirl": "seed's DF-IRL (unconstrained, no prior, Adam)", "monotone-30": "monotone, 30 Adam epochs",
          "map": "MAP (monotone, converged)", "nuts": "NUTS posterior mean"}
COLOURS = {"seed-dfirl": "tab:purple", "monotone-30": "tab:cyan", "map": "tab:blue", "nuts": "tab:green"}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", type=int, default=3)
    parser.add_argument("--paper", action="store_true", help="the seed's settings: 10 instances")
    parser.add_argument("--arms", type=int, default=100)
    parser.add_argument("--budget", type=int, default=20)
    parser.add_argument("--trajectories", type=int, default=3)
    parser.add_argument("--held-out", type=int, default=10, help="held-out expert trajectories for the metric")
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--epochs", type=int, default=30, help="Adam epochs of the 30-epoch fits")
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
    load_before = machine_load()
    settings = {"seed-dfirl": seed_dfirl(args.epochs),
                "monotone-30": dict(model="monotone", method=br.MAP.seed(args.epochs)),
                "map": dict(model="monotone", method=br.MAP())}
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
        dataset = br.RMABDataset(problem, train, true_rewards=true_rewards)
        track = br.soft_k_l2_callback(problem, true_rewards, held_out.states, temperature=args.temperature)
        fits = {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", br.FitWarning)  # each fit's problems go to the CSV
            for method, chosen in settings.items():
                fits[method] = br.fit(dataset, **chosen, temperature=args.temperature, seed=seed, callback=track,
                                      progress_bar=False)
                curve = fits[method].idata.fit_history["soft_k_l2"].values
                curve_rows += [dict(instance=instance, seed=seed, method=method, epoch=epoch, soft_k_l2=float(value))
                               for epoch, value in enumerate(curve)]
            if args.nuts:
                fits["nuts"] = br.fit(dataset, method=br.NUTS(), temperature=args.temperature, seed=seed,
                                      progress_bar=False)
        for method, result in fits.items():
            rewards = np.asarray(result.rewards(), dtype=np.float64)
            value = br.policy_value(keys[4], problem, rewards, true_rewards, horizon=args.horizon,
                                    n_trajectories=args.value_trajectories)
            best, scale = best_scale_soft_k_l2(problem, true_rewards, rewards, held_out.states,
                                               temperature=args.temperature)
            history = result.idata.fit_history if "fit_history" in result.idata.groups() else None
            value_rows.append(dict(
                instance=instance, seed=seed, method=method,
                epochs=int(history.attrs["updates"]) if history is not None else np.nan,
                stop=history.attrs["stop"] if history is not None else "",
                soft_k_l2=br.soft_k_l2(problem.transitions, true_rewards, rewards, held_out.states,
                                       budget=args.budget, discount=0.99, temperature=args.temperature),
                soft_k_l2_best=best, best_scale=scale, inverted=float(br.inverted_fraction(rewards)),
                ratio=value.ratio, ratio_se=value.ratio_se, normalised=value.normalised,
                normalised_se=value.normalised_se, diagnostics="; ".join(result.problems)))
        print(f"instance {instance} (seed {seed}): " + "; ".join(
            f"{r['method']} soft-k L2 {r['soft_k_l2']:.3f} (best scale {r['soft_k_l2_best']:.3f}), "
            f"inverted {100 * r['inverted']:.0f}%, normalised value {100 * r['normalised']:.1f}%"
            for r in value_rows[-len(fits):]), flush=True)

    summary = summarise(curve_rows, value_rows, args)
    write_csv(args.out / "fig3_curves.csv", curve_rows)
    write_csv(args.out / "fig3_values.csv", value_rows)
    write_csv(args.out / "fig3_summary.csv", [row | {"load_start": load_before, "load_end": machine_load()}
                                             for row in summary["rows"]])
    plot(curve_rows, args, args.out / "fig3.png")
    print(f"wrote {args.out}/fig3.png and fig3_*.csv; summary: {summary}")
    return summary


def curves_of(curve_rows: list[dict], method: str, instances: int) -> np.ndarray:
    """(instances, longest run + 1): each run's curve, held at its last value after it stopped."""
    runs = [[r["soft_k_l2"] for r in curve_rows if r["instance"] == i and r["method"] == method]
            for i in range(instances)]
    longest = max(len(run) for run in runs)
    return np.array([run + [run[-1]] * (longest - len(run)) for run in runs])


def summarise(curve_rows: list[dict], value_rows: list[dict], args) -> dict:
    """Per method: means and standard errors over instances of the final metrics; the curve at epochs 10 and 30."""
    rows = []
    for method in [m for m in LABELS if any(r["method"] == m for r in value_rows)]:
        chosen = [r for r in value_rows if r["method"] == method]
        row = dict(method=method, instances=len(chosen))
        for name in ("soft_k_l2", "soft_k_l2_best", "inverted", "ratio", "normalised", "epochs"):
            values = np.array([r[name] for r in chosen], dtype=float)
            row[f"{name}_mean"] = float(values.mean())
            row[f"{name}_se"] = float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else np.nan
        if any(r["method"] == method for r in curve_rows):
            curves = curves_of(curve_rows, method, args.instances)
            row["soft_k_l2_start"] = float(curves[:, 0].mean())
            for epoch in (10, 30):
                row[f"soft_k_l2_epoch{epoch}"] = float(curves[:, epoch].mean()) if curves.shape[1] > epoch else np.nan
        row["seeds"] = " ".join(str(r["seed"]) for r in chosen)
        rows.append(row)
    return {"instances": args.instances, "rows": rows}


def plot(curve_rows: list[dict], args, path: Path) -> Path:
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 3.8))
    for method in [m for m in LABELS if any(r["method"] == m for r in curve_rows)]:
        curves = curves_of(curve_rows, method, args.instances)
        epochs = np.arange(curves.shape[1])
        axis.plot(epochs + 1, curves.T, color=COLOURS[method], alpha=0.15, linewidth=0.8)
        axis.plot(epochs + 1, curves.mean(axis=0), color=COLOURS[method], linewidth=2, label=LABELS[method])
    axis.axvline(args.epochs + 1, color="grey", linewidth=0.8, linestyle=":")
    axis.set(xscale="log", xlabel="epoch + 1", ylabel="soft-k L2 (held-out states)",
             title=f"N={args.arms}, K={args.budget}, J={args.trajectories}: mean of {args.instances} (thin: each)")
    axis.legend(fontsize=7)
    save_figure(figure, path)
    plt.close(figure)
    return path


if __name__ == "__main__":
    main(parse_args())
