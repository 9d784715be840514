"""Fits with uncertain transitions: NUTS at the seed's size, VI at a cohort's.

The data: the seed's generator (M = 2, K = N / 5 for NUTS and N / 100 for VI, J = 3, H = 10,
discount 0.99, temperature 0.1), call logs of 26 weeks under a random calling rule (10% of
beneficiaries called a week), transitions estimated from them as ``bayes-rmab ingest`` does, and the
default ``transitions="joint"``.  Printed: wall time of the whole ``fit`` call (compilation
included), divergences, the largest R-hat and the smallest bulk ESS over the identified parameters
(reward increments and transition rows), and the diagnostics' verdict.

    python benchmarks/bench_transition_uncertainty.py                    # NUTS N=100 and VI N=10,000
    python benchmarks/bench_transition_uncertainty.py --stages nuts --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import time
import warnings

import jax


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--stages", nargs="+", choices=("nuts", "vi"), default=["nuts", "vi"])
    parser.add_argument("--nuts-arms", type=int, default=100)
    parser.add_argument("--vi-arms", type=int, default=10_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--target-accept", type=float, default=0.9)
    parser.add_argument("--vi-steps", type=int, default=3000)
    return parser.parse_args(argv)


def logged_dataset(seed: int, n_arms: int, budget: int):
    import bayes_rmab as br
    from bayes_rmab.workflow.ingest import estimate_transitions, logs_to_dataset
    from bayes_rmab.workflow.ingest import simulate_call_logs

    keys = jax.random.split(jax.random.key(seed), 4)
    problem = br.random_rmab(keys[0], n_arms, 2, budget=budget, discount=0.99)
    truth = br.random_rewards(keys[1], n_arms, 2)
    experts = br.rollout(keys[2], problem, truth, n_trajectories=3, horizon=10, temperature=0.1)
    logs = simulate_call_logs(keys[3], problem.transitions, weeks=26, call_rate=0.1)
    return logs_to_dataset(logs, estimate_transitions(logs), budget=budget, discount=0.99, trajectories=experts)


def main(args: argparse.Namespace) -> list[dict]:
    import arviz as az

    import bayes_rmab as br

    rows = []
    for stage in args.stages:
        for seed in args.seeds:
            n = args.nuts_arms if stage == "nuts" else args.vi_arms
            dataset = logged_dataset(seed, n, max(1, n // 5) if stage == "nuts" else max(1, n // 100))
            method = (br.NUTS(num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples,
                              target_accept_prob=args.target_accept)
                      if stage == "nuts" else br.VI(num_steps=args.vi_steps, num_samples=200))
            start = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result = br.fit(dataset, method=method, seed=seed, progress_bar=False)
            seconds = time.perf_counter() - start
            row = dict(stage=stage, seed=seed, n_arms=n, transitions=result.transition_mode, seconds=round(seconds, 1),
                       problems=len(result.problems))
            if stage == "nuts":
                posterior = result.idata.posterior
                identified = posterior[["increments", "transitions"]]
                row["divergences"] = int(result.idata.sample_stats["diverging"].sum())
                row["max_rhat"] = round(float(max(az.rhat(identified)[v].max() for v in identified.data_vars)), 4)
                row["min_bulk_ess"] = round(float(min(az.ess(identified)[v].min() for v in identified.data_vars)))
            rows.append(row)
            print(row, "|", "; ".join(result.problems) or "no problems", flush=True)
    return rows


if __name__ == "__main__":
    main(parse_args())
