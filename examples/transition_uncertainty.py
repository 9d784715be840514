"""Do the credible intervals cover the truth when the transitions come from sparse call logs?

For each replication: a cohort with known transitions (the seed's generator: uniform rows, a call
always helps) and known rewards drawn from the `monotone` model's prior (half-normal increments);
call logs of ``--weeks`` weeks under a random calling rule (each beneficiary called with probability
``--call-rate`` each week); transitions estimated from the logs as ``bayes-rmab ingest`` does
(Dirichlet posterior, prior strength learnt from the logs); expert trajectories simulated from the
true rewards and *true* transitions.  Each replication is fitted with the transitions

* ``known``: the true transitions (what a fit could do at best; not available in practice),
* ``fixed``: the logs' posterior mean taken as known (the behaviour before transition uncertainty),
* ``joint``: rewards and transitions inferred together (the default for a dataset from logs),
* ``cut``: transitions drawn from the logs' posterior alone, a reward posterior for each, pooled,

and the 50% and 90% central intervals of every arm's reward difference ``r1 - r0`` are checked
against the truth.  Coverage is averaged over arms and replications; its standard error is taken
over replications (arms of one replication share their data, so they are not independent).

    python examples/transition_uncertainty.py                       # NUTS, 26 weeks, 6 replications
    python examples/transition_uncertainty.py --weeks 13 26 52 --methods nuts vi --replications 10
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _shared import write_csv  # noqa: E402

MODES = ("known", "fixed", "joint", "cut")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--replications", type=int, default=6)
    parser.add_argument("--arms", type=int, default=40)
    parser.add_argument("--budget", type=int, default=4)
    parser.add_argument("--weeks", type=int, nargs="+", default=[26])
    parser.add_argument("--call-rate", type=float, default=0.1)
    parser.add_argument("--trajectories", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--temperature", type=float, default=0.1)
    parser.add_argument("--discount", type=float, default=0.99)
    parser.add_argument("--methods", nargs="+", choices=("nuts", "vi"), default=["nuts"])
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("--chains", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--samples", type=int, default=500)
    parser.add_argument("--vi-steps", type=int, default=3000)
    parser.add_argument("--vi-guide", choices=("arm_blocks", "normal", "lowrank"), default="arm_blocks")
    parser.add_argument("--imputations", type=int, default=8, help="transition draws of the cut posterior")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("out/transition_uncertainty"))
    return parser.parse_args(argv)


def simulate_replication(key, args, weeks):
    """(dataset from the logs, dataset with the true transitions, true rewards (N, 2))."""
    import bayes_rmab as br
    from bayes_rmab.core.simulate import random_transitions
    from bayes_rmab.workflow.ingest import estimate_transitions, logs_to_dataset, simulate_call_logs

    keys = jax.random.split(key, 4)
    n = args.arms
    transitions = random_transitions(keys[0], n, 2)
    increments = np.abs(np.asarray(jax.random.normal(keys[1], (n, 1), np.float32), dtype=np.float64))
    truth = np.concatenate([np.zeros((n, 1)), increments], axis=1)  # the monotone prior, reward_scale 1
    problem = br.RMAB(transitions, args.budget, args.discount)
    experts = br.rollout(keys[2], problem, truth, n_trajectories=args.trajectories, horizon=args.horizon,
                         temperature=args.temperature)
    logs = simulate_call_logs(keys[3], transitions, weeks=weeks, call_rate=args.call_rate)
    estimate = estimate_transitions(logs)
    from_logs = logs_to_dataset(logs, estimate, budget=args.budget, discount=args.discount, trajectories=experts)
    known = br.RMABDataset(problem, experts)
    return from_logs, known, truth


def method_for(name, args):
    import bayes_rmab as br

    if name == "nuts":
        return br.NUTS(num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples)
    return br.VI(num_steps=args.vi_steps, num_samples=args.chains * args.samples, guide=args.vi_guide)


def interval_rows(result, truth):
    """Coverage and mean width of the 50% and 90% central intervals of r1 - r0."""
    draws = result.reward_draws()
    difference = draws[:, :, 1] - draws[:, :, 0]  # (D, N)
    row = {}
    for level in (50, 90):
        low, high = np.quantile(difference, [(1 - level / 100) / 2, (1 + level / 100) / 2], axis=0)
        true = truth[:, 1] - truth[:, 0]
        row[f"coverage_{level}"] = float(np.mean((true >= low) & (true <= high)))
        row[f"width_{level}"] = float(np.mean(high - low))
    return row


def main(args: argparse.Namespace) -> dict:
    import warnings

    import bayes_rmab as br

    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for weeks in args.weeks:
        for replication in range(args.replications):
            seed = args.seed + 1000 * weeks + replication
            from_logs, known, truth = simulate_replication(jax.random.key(seed), args, weeks)
            calls_per_arm = from_logs.transition_counts[..., 1, :].sum((-1, -2)).mean()
            for method_name in args.methods:
                for mode in args.modes:
                    dataset = known if mode == "known" else from_logs
                    transition_mode = "fixed" if mode == "known" else mode
                    if mode == "cut":
                        transition_mode = br.CutTransitions(imputations=args.imputations)
                    start = time.perf_counter()
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", br.FitWarning)
                        result = br.fit(dataset, model="monotone", method=method_for(method_name, args),
                                        temperature=args.temperature, transition_mode=transition_mode, seed=seed,
                                        progress_bar=False)
                    seconds = time.perf_counter() - start
                    divergences = (int(result.idata.sample_stats["diverging"].sum())
                                   if "sample_stats" in result.idata.groups() else 0)
                    row = dict(weeks=weeks, replication=replication, method=method_name, transitions=mode,
                               **interval_rows(result, truth), divergences=divergences,
                               problems=len(result.problems), seconds=round(seconds, 1),
                               calls_per_arm=round(float(calls_per_arm), 2),
                               prior_strength=from_logs.transition_prior_strength)
                    rows.append(row)
                    print(", ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    write_csv(args.out / "coverage_runs.csv", rows)
    summary = summarise(rows)
    write_csv(args.out / "coverage.csv", summary)
    for line in summary:
        print(line)
    return {"runs": rows, "summary": summary}


def summarise(rows):
    """Mean coverage and width per (weeks, method, transitions), standard errors over replications."""
    keys = sorted({(r["weeks"], r["method"], r["transitions"]) for r in rows},
                  key=lambda k: (k[0], k[1], MODES.index(k[2])))
    summary = []
    for weeks, method, mode in keys:
        group = [r for r in rows if (r["weeks"], r["method"], r["transitions"]) == (weeks, method, mode)]
        line = dict(weeks=weeks, method=method, transitions=mode, replications=len(group))
        for name in ("coverage_50", "coverage_90", "width_50", "width_90"):
            values = np.array([r[name] for r in group])
            line[name] = round(float(values.mean()), 3)
            if name.startswith("coverage"):
                error = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else float("nan")
                line[name + "_se"] = round(float(error), 3)
        line["divergences"] = int(sum(r["divergences"] for r in group))
        line["seconds"] = round(float(np.mean([r["seconds"] for r in group])), 1)
        summary.append(line)
    return summary


if __name__ == "__main__":
    main(parse_args())
