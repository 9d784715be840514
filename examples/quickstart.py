"""Quick start: rewards from three expert trajectories on the seed paper's synthetic problem.

Simulates an RMAB with N arms (the seed's generator), lets an expert who knows the true rewards act
with the soft Whittle policy for a few weeks, then infers the rewards back: MAP (the seed's DF-IRL)
and, unless ``--no-nuts``, a full NUTS posterior with 90% credible intervals.  Finally it plans with
the learned rewards and reports the value of that plan under the true rewards.

    python examples/quickstart.py                 # N=100, K=20, J=3, H=10 (about 3 minutes)
    python examples/quickstart.py --arms 20 --budget 4 --no-nuts   # seconds
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arms", type=int, default=100, help="N, number of beneficiaries (arms)")
    parser.add_argument("--states", type=int, default=2, help="M, engagement states per arm")
    parser.add_argument("--budget", type=int, default=20, help="K, calls per week")
    parser.add_argument("--trajectories", type=int, default=3, help="J, expert trajectories")
    parser.add_argument("--horizon", type=int, default=10, help="H, decision steps per trajectory")
    parser.add_argument("--discount", type=float, default=0.99)
    parser.add_argument("--temperature", type=float, default=0.1, help="the expert's soft top-k temperature")
    parser.add_argument("--warmup", type=int, default=500, help="NUTS warm-up draws per chain")
    parser.add_argument("--samples", type=int, default=500, help="NUTS draws per chain")
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--no-nuts", action="store_true", help="MAP only")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="folder for the posterior file and a JSON summary")
    parser.add_argument("--quiet", action="store_true", help="no progress bars (there are none when stderr is not a terminal)")
    return parser.parse_args(argv)


def main(args: argparse.Namespace) -> dict:
    import bayes_rmab as br

    keys = jax.random.split(jax.random.key(args.seed), 4)
    problem = br.random_rmab(keys[0], args.arms, args.states, budget=args.budget, discount=args.discount)
    true_rewards = br.random_rewards(keys[1], args.arms, args.states)
    trajectories = br.rollout(
        keys[2], problem, true_rewards, n_trajectories=args.trajectories, horizon=args.horizon,
        temperature=args.temperature,
    )
    print(f"{problem}; expert {trajectories}, temperature {args.temperature}, seed {args.seed}")

    results = {"seed": args.seed}
    dataset = br.RMABDataset(problem, trajectories, true_rewards=true_rewards)
    # the seed's DF-IRL (30 epochs of Adam), with the seed's metric recorded after every epoch
    track = br.soft_k_l2_callback(problem, true_rewards, trajectories.states, temperature=args.temperature)
    fits = {"map": br.fit(dataset, method=br.MAP.seed(), temperature=args.temperature, seed=args.seed,
                          callback=track, progress_bar=False)}
    history = fits["map"].idata.fit_history["soft_k_l2"].values
    print(f"MAP (DF-IRL): soft-k L2 {history[0]:.3f} at the start, {history[10]:.3f} after 10 epochs, "
          f"{history[-1]:.3f} after 30")
    results["map_soft_k_l2"] = [float(history[0]), float(history[10]), float(history[-1])]
    if not args.no_nuts:
        nuts = br.NUTS(num_warmup=args.warmup, num_samples=args.samples, num_chains=args.chains)
        fits["nuts"] = br.fit(dataset, method=nuts, temperature=args.temperature, seed=args.seed,
                              progress_bar=not args.quiet and sys.stderr.isatty())
        print(fits["nuts"])
        draws = fits["nuts"].reward_draws()[:, :, 1:] - fits["nuts"].reward_draws()[:, :, :1]
        low, high = np.quantile(draws, [0.05, 0.95], axis=0)
        truth = true_rewards[:, 1:] - true_rewards[:, :1]
        results["nuts_coverage90"] = float(np.mean((low <= truth) & (truth <= high)))
        results["nuts_problems"] = fits["nuts"].problems
        print(f"NUTS: the 90% credible intervals of the reward differences cover the truth for "
              f"{100 * results['nuts_coverage90']:.0f}% of arms")

    for method, result in fits.items():
        value = br.policy_value(keys[3], problem, result.rewards(), true_rewards, horizon=args.horizon,
                                n_trajectories=500)
        error = br.reward_difference_error(true_rewards, result.rewards())
        results[f"{method}_value_ratio"] = float(value.ratio)
        results[f"{method}_normalised_value"] = float(value.normalised)
        results[f"{method}_reward_rmse"] = float(error.rmse)
        print(f"{method}: planning with the learned rewards earns {100 * value.ratio:.1f}% of the true-reward "
              f"plan's value ({100 * value.normalised:.0f}% of its gain over random calls, "
              f"± {100 * value.normalised_se:.1f}); reward-difference RMSE {error.rmse:.3f}")

    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        for method, result in fits.items():
            result.save(args.out / f"posterior_{method}.nc", overwrite=True)
        (args.out / "summary.json").write_text(json.dumps(results, indent=2))
        print(f"wrote {args.out}/posterior_*.nc and {args.out}/summary.json")
    return results


if __name__ == "__main__":
    main(parse_args())
