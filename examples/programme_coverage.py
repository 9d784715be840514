"""Do the 90% intervals hold in the programme's own situation?

Each dataset is a programme with a known truth, run through what a user runs (`build_dataset` with
the experts' decisions file, i.e. ``bayes-rmab ingest --expert file``, then `fit` with its defaults):

* three risk groups of ``--per-group`` beneficiaries; each group's passive ``P(s -> engaged)`` drawn
  at random (non-engaged: 0.05-0.6, engaged: 0.55-0.95), each beneficiary's drawn around its group's
  (Beta with concentration ``--concentration``), and a call that closes a share of the gap to
  engagement drawn per group and state (0.1-0.4) and per beneficiary around it: calls help;
* rewards from the ``hierarchical`` model's prior (group log-increments ``Normal(log 0.5, 1)``,
  spreads ``0.5 Beta(2, 2)``), so the truth of every beneficiary's and every group's value is known;
* ``--weeks`` weeks of call logs under the programme's current rule, the soft Whittle policy under
  one reward for everyone (exactly K calls a week; it calls some states far more than others);
* the experts' decisions file: on every logged week the experts name exactly K beneficiaries, drawn
  from the soft Whittle policy (exact-K) of the true rewards and transitions at the fit's temperature.

Coverage is of every beneficiary's reward difference (engaged minus not) and of every group's mean
difference; standard errors are over datasets (arms of one dataset share data).

    python examples/programme_coverage.py --datasets 20
    python examples/programme_coverage.py --datasets 4 --configs hierarchical:help --methods nuts
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
import warnings
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _shared import write_csv  # noqa: E402

# transition mode : calls-help prior
CONFIGS = ("joint:free", "joint:help", "hierarchical:free", "hierarchical:help")
GROUPS = ("low", "medium", "high")
TEMPERATURE = 0.1


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datasets", type=int, default=20)
    parser.add_argument("--per-group", type=int, default=15)
    parser.add_argument("--weeks", type=int, default=26)
    parser.add_argument("--budget", type=int, default=None, help="calls a week (default: a tenth of the cohort)")
    parser.add_argument("--concentration", type=float, default=30.0, help="arms' Beta concentration around the group")
    parser.add_argument("--configs", nargs="+", choices=CONFIGS, default=list(CONFIGS))
    parser.add_argument("--methods", nargs="+", choices=("nuts", "vi"), default=["nuts", "vi"])
    parser.add_argument("--kinds", nargs="+", choices=("exact_k", "bernoulli"), default=["exact_k"])
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--vi-steps", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("out/programme_coverage"))
    return parser.parse_args(argv)


def simulate_programme(seed: int, args):
    """(logs, path of the experts' decisions file, true rewards (N, 2), true transitions (N, 2, 2, 2))."""
    from bayes_rmab.core.simulate import sample_k_subset
    from bayes_rmab.core.whittle import whittle_indices
    from bayes_rmab.workflow.ingest import CallLogs

    generator = np.random.default_rng([seed, 20])
    n_groups, per_group = len(GROUPS), args.per_group
    n = n_groups * per_group
    budget = args.budget or max(1, round(n / 10))
    groups = np.repeat(np.arange(n_groups), per_group)
    group_passive = np.stack([generator.uniform(0.05, 0.6, n_groups), generator.uniform(0.55, 0.95, n_groups)], 1)
    group_share = generator.uniform(0.1, 0.4, (n_groups, 2))
    c = args.concentration
    passive = generator.beta(c * group_passive[groups], c * (1 - group_passive[groups]))
    share = generator.beta(c * group_share[groups], c * (1 - group_share[groups]))
    passive = np.clip(passive, 0.005, 0.995)
    called = passive + share * (1 - passive)
    to_engaged = np.stack([passive, called], axis=-1)  # (N, M, 2)
    transitions = np.stack([1 - to_engaged, to_engaged], axis=-1)  # (N, M, 2, M)

    location = generator.normal(np.log(0.5), 1.0, n_groups)
    spread = 0.5 * generator.beta(2.0, 2.0, n_groups)
    increments = np.exp(location[groups] + spread[groups] * generator.standard_normal(n))
    rewards = np.stack([np.zeros(n), increments], axis=1)

    key = jax.random.key(seed)
    sample = jax.jit(sample_k_subset, static_argnums=2)
    rule_indices = np.asarray(whittle_indices(transitions, np.stack([np.zeros(n), np.ones(n)], 1), 0.95))
    expert_indices = np.asarray(whittle_indices(transitions, rewards, 0.95))
    arms = np.arange(n)
    start = np.asarray([0.5] * n)
    current = (generator.random(n) < start).astype(np.int64)
    states = np.zeros((args.weeks, n), np.int64)
    calls = np.zeros((args.weeks, n), np.int64)
    decisions = np.zeros((args.weeks, n), np.int64)
    for week, week_key in enumerate(jax.random.split(key, args.weeks)):
        rule_key, expert_key = jax.random.split(week_key)
        states[week] = current
        calls[week] = np.asarray(sample(rule_key, rule_indices[arms, current] / TEMPERATURE, budget))
        decisions[week] = np.asarray(sample(expert_key, expert_indices[arms, current] / TEMPERATURE, budget))
        p = transitions[arms, current, calls[week], 1]
        current = (generator.random(n) < p).astype(np.int64)
    ids = np.array([f"P{i:03d}" for i in range(n)])
    logs = CallLogs(ids, np.arange(1, args.weeks + 1), states, calls, np.array(GROUPS)[groups], n_states=2,
                    budget=budget, logs_path="simulated logs", beneficiaries_path="simulated beneficiaries")
    folder = Path(tempfile.mkdtemp(prefix="programme_"))
    experts = folder / "experts.csv"
    with open(experts, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["id", "week", "called"])
        for week in range(args.weeks):
            for i in range(n):
                writer.writerow([ids[i], week + 1, int(decisions[week, i])])
    return logs, experts, rewards, transitions, budget


def method_for(name, args):
    import bayes_rmab as br

    if name == "nuts":
        return br.NUTS(num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples)
    return br.VI(num_steps=args.vi_steps)


def coverage_row(result, dataset, truth):
    """Coverage and width of the arms' and groups' 90% intervals of r1 - r0."""
    draws = result.reward_draws()
    difference = draws[:, :, 1] - draws[:, :, 0]  # (D, N)
    true = truth[:, 1] - truth[:, 0]
    low, high = np.quantile(difference, [0.05, 0.95], axis=0)
    groups = np.asarray(dataset.risk_groups)
    group_draws = np.stack([difference[:, groups == g].mean(1) for g in GROUPS], 1)  # (D, G)
    group_truth = np.array([true[groups == g].mean() for g in GROUPS])
    group_low, group_high = np.quantile(group_draws, [0.05, 0.95], axis=0)
    group_covered = (group_low <= group_truth) & (group_truth <= group_high)
    return dict(arm_coverage=float(np.mean((low <= true) & (true <= high))), arm_width=float(np.mean(high - low)),
                group_coverage=float(group_covered.mean()), group_width=float(np.mean(group_high - group_low)),
                **{f"group_{g}": f"{group_draws[:, k].mean():.3f} [{group_low[k]:.3f}, {group_high[k]:.3f}] "
                   f"vs {group_truth[k]:.3f}" for k, g in enumerate(GROUPS)})


def main(args: argparse.Namespace) -> dict:
    import bayes_rmab as br

    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for replication in range(args.datasets):
        seed = args.seed + replication
        logs, experts, truth, transitions, budget = simulate_programme(seed, args)
        dataset = br.build_dataset(logs, br.DecisionsFile(experts), budget=budget, discount=0.95)
        for method_name in args.methods:
            for config in args.configs:
                mode, prior = config.split(":")
                for kind in args.kinds:
                    start = time.perf_counter()
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", br.FitWarning)
                        result = br.fit(dataset, model="hierarchical", method=method_for(method_name, args),
                                        temperature=TEMPERATURE, kind=kind, transition_mode=mode,
                                        calls_help=prior == "help", seed=seed, progress_bar=False)
                    seconds = time.perf_counter() - start
                    stats = result.idata.get("sample_stats")
                    row = dict(dataset=replication, method=method_name, transition_mode=mode, calls_help=prior == "help",
                               kind=kind, **coverage_row(result, dataset, truth),
                               divergences=int(stats["diverging"].sum()) if stats is not None else 0,
                               problems="; ".join(p.code for p in result.problems), seconds=round(seconds, 1))
                    rows.append(row)
                    print(", ".join(f"{k}={v}" for k, v in row.items()), flush=True)
        write_csv(args.out / "coverage_runs.csv", rows)
    summary = summarise(rows)
    write_csv(args.out / "coverage.csv", summary)
    for line in summary:
        print(line)
    return {"runs": rows, "summary": summary}


def summarise(rows):
    """Mean coverage per (method, transitions, calls_help, kind); standard errors over datasets."""
    keys = list(dict.fromkeys((r["method"], r["transitions"], r["calls_help"], r["kind"]) for r in rows))
    summary = []
    for key in keys:
        group = [r for r in rows if (r["method"], r["transitions"], r["calls_help"], r["kind"]) == key]
        line = dict(zip(("method", "transitions", "calls_help", "kind"), key), datasets=len(group))
        for name in ("arm_coverage", "group_coverage", "arm_width", "group_width"):
            values = np.array([r[name] for r in group])
            line[name] = round(float(values.mean()), 3)
            if name.endswith("coverage"):
                line[name + "_se"] = round(float(values.std(ddof=1) / np.sqrt(len(values))), 3) if len(values) > 1 else None
        line["divergences"] = int(sum(r["divergences"] for r in group))
        line["flagged"] = sum(bool(r["problems"]) for r in group)
        line["seconds"] = round(float(np.mean([r["seconds"] for r in group])), 1)
        summary.append(line)
    return summary


if __name__ == "__main__":
    main(parse_args())
