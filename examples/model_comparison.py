"""What each model buys: pooling, features and the monotone constraint, measured on synthetic data.

1. *Pooling.*  Arms in three risk groups share their group's reward increments (the rewards differ
   between groups, not within).  With few trajectories, the `hierarchical` model should recover
   the reward differences better than `monotone`, which treats every arm on its own.
2. *Features.*  Log-increments are linear in two beneficiary features.  The `features` model is fit
   on some beneficiaries and predicts the reward differences of others never seen in the data; the
   baseline is the population average of the fitted beneficiaries (what a model without features
   would predict for a newcomer).
3. *Constraint.*  On the seed's problem (rewards increasing in the state), the `unconstrained` model
   inverts the order of some arms' rewards; `monotone` cannot.

Every comparison uses NUTS posterior means, the same data for both models, and seeds ``seed + r``.
Each row also records its fit's own diagnostics (`_shared.nuts_diagnostics`: divergent transitions,
the largest R-hat, the smallest bulk and tail ESS, over the variables `fit` checks, and the codes of
the fit's problems); the two rows of the features part come from one fit and share them.  The
summary gives, per part and model, the divergences summed over replications, the largest R-hat, the
smallest ESS and the number of fits with any problem.

    python examples/model_comparison.py              # 3 replications, 5 minutes at a load of 6-7 on 2 cores
    python examples/model_comparison.py --replications 10
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _shared import machine_load, nuts_diagnostics, write_csv  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--replications", type=int, default=3)
    parser.add_argument("--arms-per-group", type=int, default=10)
    parser.add_argument("--trajectories", type=int, default=2)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--temperature", type=float, default=0.1)
    parser.add_argument("--chains", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("out/model_comparison"))
    return parser.parse_args(argv)


def main(args: argparse.Namespace) -> dict:
    import bayes_rmab as br
    from bayes_rmab.inference.modelling import load_model

    args.out.mkdir(parents=True, exist_ok=True)
    load_start, started = machine_load(), time.perf_counter()
    nuts = dict(method=br.NUTS(num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples),
                temperature=args.temperature, progress_bar=False)
    rows = []
    n = 3 * args.arms_per_group
    groups = np.repeat(["low", "medium", "high"], args.arms_per_group)
    for replication in range(args.replications):
        seed = args.seed + replication
        keys = jax.random.split(jax.random.key(seed), 8)

        # 1. pooling: rewards shared within groups
        problem = br.random_rmab(keys[0], n, 2, budget=max(1, n // 5), discount=0.95)
        group_rewards = br.random_rewards(keys[1], 3, 2)
        truth = group_rewards[np.repeat(np.arange(3), args.arms_per_group)]
        expert = br.rollout(keys[2], problem, truth, n_trajectories=args.trajectories, horizon=args.horizon,
                            temperature=args.temperature)
        for model in ("monotone", "hierarchical"):
            result = br.fit(br.RMABDataset(problem, expert, risk_groups=groups), model=model, seed=seed, **nuts)
            error = br.reward_difference_error(truth, result.rewards())
            rows.append(dict(part="pooling", replication=replication, seed=seed, model=model, rmse=error.rmse,
                             inverted_fraction=np.nan, **nuts_diagnostics(result, model),
                             diagnostics="; ".join(result.problems)))

        # 2. features: predict beneficiaries never seen
        features = np.asarray(jax.random.normal(keys[3], (2 * n, 2)))
        increments = np.exp(np.log(0.3) + features @ np.array([0.6, -0.4]))[:, None]
        truth = np.concatenate([np.zeros((2 * n, 1)), increments], axis=1)
        problem = br.random_rmab(keys[4], 2 * n, 2, budget=max(1, n // 5), discount=0.95)
        seen = np.arange(n)
        unseen = np.arange(n, 2 * n)
        seen_problem = br.RMAB(problem.transitions[seen], problem.budget, problem.discount)
        expert = br.rollout(keys[5], seen_problem, truth[seen], n_trajectories=args.trajectories,
                            horizon=args.horizon, temperature=args.temperature)
        result = br.fit(br.RMABDataset(seen_problem, expert, features=features[seen]), model="features", seed=seed,
                        **nuts)
        posterior = {name: result.idata.posterior[name].stack(sample=("chain", "draw")).transpose("sample", ...).values
                     for name in ("intercept", "weights", "spread")}
        predicted = load_model("features").predict(posterior, features[unseen], keys[6])
        predicted_difference = np.asarray(predicted[..., 1] - predicted[..., 0]).mean(axis=0)
        true_difference = truth[unseen, 1] - truth[unseen, 0]
        population = np.mean(result.rewards()[:, 1] - result.rewards()[:, 0])
        diagnostics = nuts_diagnostics(result, "features")
        for model, guess in (("features", predicted_difference), ("population average", population)):
            rmse = float(np.sqrt(np.mean((guess - true_difference) ** 2)))
            rows.append(dict(part="features (unseen beneficiaries)", replication=replication, seed=seed, model=model,
                             rmse=rmse, inverted_fraction=np.nan, **diagnostics,
                             diagnostics="; ".join(result.problems)))

        # 3. the monotone constraint on the seed's problem
        problem = br.random_rmab(keys[7], n, 2, budget=max(1, n // 5), discount=0.99)
        truth = br.random_rewards(keys[1], n, 2)
        expert = br.rollout(keys[2], problem, truth, n_trajectories=args.trajectories, horizon=args.horizon,
                            temperature=args.temperature)
        for model in ("unconstrained", "monotone"):
            result = br.fit(problem, expert, model=model, seed=seed, **nuts)
            rows.append(dict(part="constraint", replication=replication, seed=seed, model=model,
                             rmse=br.reward_difference_error(truth, result.rewards()).rmse,
                             inverted_fraction=float(br.inverted_fraction(result.rewards())),
                             **nuts_diagnostics(result, model), diagnostics="; ".join(result.problems)))
        print(f"replication {replication} (seed {seed}) done")

    write_csv(args.out / "model_comparison.csv", rows)
    summary = {}
    for part in dict.fromkeys(row["part"] for row in rows):
        for model in dict.fromkeys(row["model"] for row in rows if row["part"] == part):
            chosen = [row for row in rows if row["part"] == part and row["model"] == model]
            rmse = np.array([row["rmse"] for row in chosen])
            summary[(part, model)] = dict(
                rmse_mean=float(rmse.mean()),
                rmse_sem=float(rmse.std(ddof=1) / np.sqrt(len(rmse))) if len(rmse) > 1 else float("nan"),
                inverted_fraction=float(np.mean([row["inverted_fraction"] for row in chosen])),
                replications=len(chosen),
                divergences=int(sum(row["divergences"] for row in chosen)),
                max_rhat=float(np.max([row["max_rhat"] for row in chosen])),
                min_ess_bulk=float(np.min([row["min_ess_bulk"] for row in chosen])),
                min_ess_tail=float(np.min([row["min_ess_tail"] for row in chosen])),
                fits_with_problems=int(sum(bool(row["problem_codes"]) for row in chosen)),
            )
    load_end, minutes = machine_load(), (time.perf_counter() - started) / 60
    write_csv(args.out / "model_comparison_summary.csv",
              [dict(part=part, model=model, **values, minutes=minutes, load_start=load_start, load_end=load_end)
               for (part, model), values in summary.items()])
    for (part, model), values in summary.items():
        print(f"{part:32s} {model:20s} RMSE {values['rmse_mean']:.3f} ± {values['rmse_sem']:.3f}"
              + (f"  inverted {100 * values['inverted_fraction']:.0f}%" if part == "constraint" else "")
              + f"  divergences {values['divergences']}, R-hat <= {values['max_rhat']:.3f}, ESS >= "
              f"{min(values['min_ess_bulk'], values['min_ess_tail']):.0f}, "
              f"{values['fits_with_problems']}/{values['replications']} fits with problems")
    print(f"{minutes:.1f} minutes ({load_start} at the start, {load_end} at the end)")
    return summary


if __name__ == "__main__":
    main(parse_args())
