"""What the experts' edit does to the fitted values, over several demo cohorts, with intervals.

The demo's experts edit the logged weeks: each call that went to a low-risk beneficiary moves, with
probability ``--rate``, to a high-risk one.  For each seed, the same cohort and logs are fitted twice
(hierarchical model): with the weeks as logged (rate 0) and as edited.  Per risk group we report the
posterior mean and 90% equal-tailed interval of the group's average reward difference (adherent minus
non-adherent, averaged over the group's beneficiaries, per draw), and the plan's calls to each group.

The logged weeks have a known truth: the demo's current rule is the soft Whittle policy under a
reward difference of exactly 1 for every beneficiary, at the fit's temperature, so each logged row
also says whether its group's interval contains 1 (``covers_truth``) and which share of the group's
beneficiaries' intervals do (``arms_covering_truth``).

    python examples/expert_edit_effect.py                        # 5 seeds, NUTS 4 x (500 + 1000), as the demo
    python examples/expert_edit_effect.py --method vi --seeds 10
    python examples/expert_edit_effect.py --seeds 10 --rates 0   # the logged weeks only: coverage of the truth
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _shared import write_csv  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=5, help="cohorts: seeds 0, 1, ...")
    parser.add_argument("--rate", type=float, default=0.8)
    parser.add_argument("--rates", type=float, nargs="+", default=None,
                        help="the edit rates fitted (default: 0, the logged weeks, and --rate)")
    parser.add_argument("--method", choices=("nuts", "vi"), default="nuts")
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=2000, help="VI steps")
    parser.add_argument("--per-group", type=int, nargs=3, default=(30, 40, 30), metavar=("LOW", "MEDIUM", "HIGH"))
    parser.add_argument("--weeks", type=int, default=26)
    parser.add_argument("--out", type=Path, default=Path("docs/results/expert_edit_effect"))
    return parser.parse_args(argv)


def main(args: argparse.Namespace) -> list[dict]:
    import bayes_rmab as br
    from bayes_rmab.workflow.cohort import demo_cohort, write_demo_csvs

    method = (br.NUTS(num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples)
              if args.method == "nuts" else br.VI(num_steps=args.steps, num_samples=args.samples))
    rows = []
    for seed in range(args.seeds):
        cohort = demo_cohort(seed, n_per_group=tuple(args.per_group), weeks=args.weeks)
        with tempfile.TemporaryDirectory() as folder:
            logs = br.read_logs(*write_demo_csvs(folder, cohort, seed + 1), budget=cohort.problem.budget)
        groups = np.asarray(logs.risk_groups).astype(str)
        for rate in args.rates if args.rates is not None else (0.0, args.rate):
            dataset = br.build_dataset(logs, br.EditWeeks(rate=rate), budget=cohort.problem.budget,
                                       discount=cohort.problem.discount, seed=seed)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the problems are recorded in the table
                result = br.fit(dataset, model="hierarchical", method=method, seed=seed, progress_bar=False)
            draws = result.reward_draws()  # (S, N, 2)
            difference = draws[:, :, 1] - draws[:, :, 0]
            plan = br.plan_next_week(dataset, result, seed=seed)
            arm_low, arm_high = np.quantile(difference, [0.05, 0.95], axis=0)
            for group in dict.fromkeys(groups):
                per_draw = difference[:, groups == group].mean(axis=1)
                low, high = np.quantile(per_draw, [0.05, 0.95])
                mine = groups == group
                rows.append(dict(
                    seed=seed, rate=rate, moved=int(dataset.attrs.get("expert_calls_moved", 0)), group=group,
                    mean=float(per_draw.mean()), q05=float(low), q95=float(high),
                    covers_truth=bool(low <= 1 <= high) if rate == 0 else "",
                    arms_covering_truth=float(np.mean((arm_low[mine] <= 1) & (1 <= arm_high[mine]))) if rate == 0 else "",
                    planned_calls=int(plan.called[groups == group].sum()),
                    problems=";".join(problem.code for problem in result.problems),
                ))
                print(f"seed {seed} rate {rate:.1f} {group:>6}: {per_draw.mean():.3f} [{low:.3f}, {high:.3f}], "
                      f"{rows[-1]['planned_calls']} planned calls {rows[-1]['problems'] or ''}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / "expert_edit_effect.csv", rows)
    return rows


if __name__ == "__main__":
    main(parse_args())
