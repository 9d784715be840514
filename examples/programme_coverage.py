"""Do the 90% intervals hold in the programme's own situation?

Each dataset is a programme with a known truth, run through what a user runs (`build_dataset` with
the experts' decisions file, i.e. ``bayes-rmab ingest --expert file``, then `fit`):

* three risk groups of ``--per-group`` beneficiaries; each group's passive ``P(s -> engaged)`` drawn
  at random (from the non-engaged state 0.05-0.6, from the engaged one 0.55-0.95), each
  beneficiary's drawn around its group's (Beta, concentration ``--concentration``), and a call that
  closes a share of the gap to engagement, drawn per group and state (0.1-0.4) and per beneficiary
  around it: calls help.  Not the model's own prior: the arms vary by Beta draws, not logit-normal;
* rewards from the ``hierarchical`` model's prior (group log-increments ``Normal(log 0.5, 1)``, spreads
  ``0.5 Beta(2, 2)``), so every beneficiary's and every group's value is known;
* ``--weeks`` weeks of call logs under the programme's current rule, the soft Whittle policy under one
  reward for everyone on the *group* transitions (what a programme knows), exactly K calls a week, so
  some states are called far more than others (a dozen calls or none from the engaged state);
* the experts' decisions file: on every logged week the experts name exactly K beneficiaries, drawn
  from the soft Whittle policy (exact-K) of the true rewards and the beneficiaries' true transitions,
  at the fit's temperature.

Each configuration is a transition mode (``joint``: empirical Bayes, the group rows plugged in;
``hierarchical``: the group rows latent), with or without the calls-help prior, and an observation
model; ``today`` is the defaults before this study (joint, no calls-help prior, Bernoulli).  Coverage is
of every beneficiary's reward difference (engaged minus not) and of every group's mean difference;
standard errors are over datasets (arms of one dataset share their data).  Each finished fit appends a
row to ``coverage_runs.csv`` and a rerun skips the fits already there, so a long study can be stopped
and resumed, or split over processes (``--worker i --workers n``).  VI rows also hold VI's own
diagnostic: ``khat_share`` (the share of arms whose Pareto k is above 0.7), ``khat_max`` and
``group_khat`` (the group level's k); with ``--vi-correction``, ``correction_khat`` and
``correction_ess``: the Pareto k and effective sample size of the correction's importance weights
(``--vi-correction laplace``: each arm's blocks from its own Laplace approximation at every group value,
`bayes_rmab.inference.arm_laplace`; ``laplace_held``: fitted at the group level's mode and held).

    python examples/programme_coverage.py --datasets 20                  # every configuration, NUTS
    python examples/programme_coverage.py --datasets 20 --methods vi
    python examples/programme_coverage.py --summarise                    # the table from the runs so far
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _shared import append_row, write_csv  # noqa: E402

GROUPS = ("low", "medium", "high")
TEMPERATURE = 0.1
DISCOUNT = 0.95
# name -> (transition mode, calls help, kind)
CONFIGS = {
    "today": ("joint", False, "bernoulli"),
    "joint": ("joint", False, "exact_k"),
    "joint+help": ("joint", True, "exact_k"),
    "hierarchical": ("hierarchical", False, "exact_k"),
    "hierarchical+help": ("hierarchical", True, "exact_k"),  # the default
    "hierarchical+help, bernoulli": ("hierarchical", True, "bernoulli"),
}
DEFAULT = "hierarchical+help"
FIELDS = ("dataset", "method", "config", "transitions", "calls_help", "kind", "arm_coverage", "arm_width",
          "group_coverage", "group_width", "group_values", "divergences", "max_rhat", "problems", "seconds", "calls",
          "calls_engaged", "khat_share", "khat_max", "group_khat", "correction_khat", "correction_ess")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datasets", type=int, default=20)
    parser.add_argument("--first", type=int, default=0, help="seed of the first dataset")
    parser.add_argument("--per-group", type=int, default=15)
    parser.add_argument("--weeks", type=int, default=26)
    parser.add_argument("--budget", type=int, default=None, help="calls a week (default: a tenth of the cohort)")
    parser.add_argument("--concentration", type=float, default=30.0, help="arms' Beta concentration around the group")
    parser.add_argument("--configs", nargs="+", choices=tuple(CONFIGS), default=list(CONFIGS))
    parser.add_argument("--methods", nargs="+", choices=("nuts", "vi"), default=["nuts"])
    parser.add_argument("--vi-guide", choices=("coupled", "arm_blocks", "normal", "lowrank"), default=None,
                        help="VI's guide (default: VI()'s own); VI other than the default is recorded as method 'vi:<guide>/<particles>'")
    parser.add_argument("--vi-particles", type=int, default=None,
                        help="VI's per-arm importance particles (default: VI()'s own); recorded in the method as '<guide>/<particles>'")
    parser.add_argument("--vi-correction", choices=("importance", "laplace", "laplace_held"), default=None,
                        help="VI's group-level correction (VI(correction=...)); recorded in the method as "
                             "'+is(<draws>x<blocks>,r<rounds>)' ('importance'), '+la(<draws>x<blocks>,a<adaptive rounds>)' ('laplace') "
                             "or '+lh(<draws>x<blocks>,r<rounds>)' ('laplace_held')")
    parser.add_argument("--vi-correction-draws", type=int, default=None)
    parser.add_argument("--vi-correction-blocks", type=int, default=None)
    parser.add_argument("--vi-correction-rounds", type=int, default=None)
    parser.add_argument("--chains", type=int, default=2, help="NUTS chains")
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--samples", type=int, default=500, help="NUTS draws per chain (NUTS()'s own: 4 x (500 + 1000))")
    parser.add_argument("--worker", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--summarise", action="store_true", help="only summarise the runs already written")
    parser.add_argument("--out", type=Path, default=Path("out/programme_coverage"))
    return parser.parse_args(argv)


def simulate_programme(seed: int, *, per_group: int = 15, weeks: int = 26, budget: int | None = None,
                       concentration: float = 30.0, folder: Path | None = None):
    """One programme (module docstring).  -> (CallLogs, path of the experts' decisions file, true rewards
    (N, 2), true transitions (N, 2, 2, 2), budget)."""
    import jax

    from bayes_rmab.core.simulate import sample_k_subset
    from bayes_rmab.core.whittle import whittle_indices
    from bayes_rmab.workflow.ingest import CallLogs

    generator = np.random.default_rng([seed, 20])
    n_groups = len(GROUPS)
    n = n_groups * per_group
    budget = budget or max(1, round(n / 10))
    groups = np.repeat(np.arange(n_groups), per_group)
    group_passive = np.stack([generator.uniform(0.05, 0.6, n_groups), generator.uniform(0.55, 0.95, n_groups)], 1)
    group_share = generator.uniform(0.1, 0.4, (n_groups, 2))

    def around(mean):
        return np.clip(generator.beta(concentration * mean, concentration * (1 - mean)), 0.005, 0.995)

    def rows(passive, share):  # P(s -> 1) (..., M) and a share of the gap -> (..., M, 2, M)
        to_engaged = np.stack([passive, passive + share * (1 - passive)], axis=-1)
        return np.stack([1 - to_engaged, to_engaged], axis=-1)

    transitions = rows(around(group_passive[groups]), around(group_share[groups]))
    group_rows = rows(group_passive, group_share)[groups]  # what the programme plans with

    location = generator.normal(np.log(0.5), 1.0, n_groups)
    spread = 0.5 * generator.beta(2.0, 2.0, n_groups)
    increments = np.exp(location[groups] + spread[groups] * generator.standard_normal(n))
    rewards = np.stack([np.zeros(n), increments], axis=1)

    sample = jax.jit(sample_k_subset, static_argnums=2)
    rule_indices = np.asarray(whittle_indices(group_rows, np.stack([np.zeros(n), np.ones(n)], 1), DISCOUNT))
    expert_indices = np.asarray(whittle_indices(transitions, rewards, DISCOUNT))
    arms = np.arange(n)
    current = (generator.random(n) < 0.5).astype(np.int64)
    states, calls, decisions = (np.zeros((weeks, n), np.int64) for _ in range(3))
    for week, week_key in enumerate(jax.random.split(jax.random.key(seed), weeks)):
        rule_key, expert_key = jax.random.split(week_key)
        states[week] = current
        calls[week] = np.asarray(sample(rule_key, rule_indices[arms, current] / TEMPERATURE, budget))
        decisions[week] = np.asarray(sample(expert_key, expert_indices[arms, current] / TEMPERATURE, budget))
        current = (generator.random(n) < transitions[arms, current, calls[week], 1]).astype(np.int64)
    ids = np.array([f"P{i:03d}" for i in range(n)])
    logs = CallLogs(ids, np.arange(1, weeks + 1), states, calls, np.array(GROUPS)[groups], n_states=2, budget=budget,
                    logs_path="simulated logs", beneficiaries_path="simulated beneficiaries")
    folder = Path(folder or tempfile.mkdtemp(prefix="programme_"))
    experts = folder / f"experts_{seed}.csv"
    with open(experts, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["id", "week", "called"])
        writer.writerows([ids[i], week + 1, int(decisions[week, i])] for week in range(weeks) for i in range(n))
    return logs, experts, rewards, transitions, budget


def coverage_row(result, dataset, truth) -> dict:
    """Coverage and mean width of the arms' and groups' 90% intervals of r1 - r0."""
    draws = result.reward_draws()
    difference = draws[:, :, 1] - draws[:, :, 0]  # (D, N)
    true = truth[:, 1] - truth[:, 0]
    low, high = np.quantile(difference, [0.05, 0.95], axis=0)
    groups = np.asarray(dataset.risk_groups)
    group_draws = np.stack([difference[:, groups == g].mean(1) for g in GROUPS], 1)  # (D, G)
    group_truth = np.array([true[groups == g].mean() for g in GROUPS])
    group_low, group_high = np.quantile(group_draws, [0.05, 0.95], axis=0)
    covered = (group_low <= group_truth) & (group_truth <= group_high)
    return dict(arm_coverage=float(np.mean((low <= true) & (true <= high))), arm_width=float(np.mean(high - low)),
                group_coverage=float(covered.mean()), group_width=float(np.mean(group_high - group_low)),
                group_values="; ".join(f"{g} {group_draws[:, k].mean():.2f} [{group_low[k]:.2f}, {group_high[k]:.2f}] "
                                       f"vs {group_truth[k]:.2f}" for k, g in enumerate(GROUPS)))


def khat_columns(result) -> dict:
    """VI's own diagnostic (`bayes_rmab.inference.importance`): the share of arms whose Pareto k exceeds
    0.7 and the largest k; empty for NUTS."""
    history = result.idata.get("fit_history")
    if history is None or "pareto_k" not in history:
        return dict(khat_share="", khat_max="", group_khat="", correction_khat="", correction_ess="")
    khat = np.asarray(history["pareto_k"], dtype=float)
    group = float(history["group_pareto_k"]) if "group_pareto_k" in history else float("nan")
    correction = float(history["correction_pareto_k"]) if "correction_pareto_k" in history else ""
    return dict(khat_share=round(float(np.mean(~(khat <= 0.7))), 3), khat_max=round(float(np.max(khat)), 3),
                group_khat=round(group, 3), correction_khat=correction if correction == "" else round(correction, 3),
                correction_ess=history.attrs.get("correction_ess", ""))


def method_for(name, config, args):
    import bayes_rmab as br

    if name == "vi":
        options = {name: value for name, value in (
            ("guide", args.vi_guide), ("particles", args.vi_particles), ("correction", getattr(args, "vi_correction", None)),
            ("correction_draws", getattr(args, "vi_correction_draws", None)),
            ("correction_blocks", getattr(args, "vi_correction_blocks", None)),
            ("correction_rounds", getattr(args, "vi_correction_rounds", None))) if value is not None}
        return br.VI(**options)
    return br.NUTS(num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples)


def method_label(name, args) -> str:
    """The runs' method column: ``vi:<guide>`` for VI with a guide other than `VI`'s default."""
    import bayes_rmab as br

    default = br.VI()
    guide, particles = getattr(args, "vi_guide", None), getattr(args, "vi_particles", None)
    if getattr(args, "vi_correction", None) is not None and name == "vi":
        method = method_for(name, None, args)
        if method.correction == "laplace_held":
            from bayes_rmab.inference.vi import HELD_ROUNDS

            return f"vi:{method.guide}/{method.particles}+lh({method.correction_draws}x{method.correction_blocks},r{HELD_ROUNDS})"
        if method.correction == "laplace":
            from bayes_rmab.inference.arm_laplace import ADAPT_ROUNDS

            return (f"vi:{method.guide}/{method.particles}+la({method.correction_draws}x{method.correction_blocks},"
                    f"a{ADAPT_ROUNDS})")
        return (f"vi:{method.guide}/{method.particles}+is({method.correction_draws}x{method.correction_blocks},"
                f"r{method.correction_rounds})")
    if name != "vi" or (guide in (None, default.guide) and particles in (None, default.particles)):
        return name
    return f"vi:{guide or default.guide}/{particles or default.particles}"


def _done(path: Path) -> set:
    if not path.exists():
        return set()
    with open(path, newline="") as handle:
        return {(int(r["dataset"]), r["method"], r["config"]) for r in csv.DictReader(handle)}


def main(args: argparse.Namespace) -> dict:
    args.out.mkdir(parents=True, exist_ok=True)
    runs = args.out / "coverage_runs.csv"
    if not args.summarise:
        run_study(args, runs)
    with open(runs, newline="") as handle:
        rows = list(csv.DictReader(handle))
    summary = summarise(rows)
    write_csv(args.out / "coverage.csv", summary)
    for line in summary:
        print(", ".join(f"{k}={v}" for k, v in line.items()))
    return {"runs": rows, "summary": summary}


def run_study(args, runs: Path) -> None:
    import arviz as az

    import bayes_rmab as br

    done = _done(runs)
    for dataset_seed in range(args.first, args.first + args.datasets):
        if dataset_seed % args.workers != args.worker:
            continue
        todo = [(m, c) for m in args.methods for c in args.configs if (dataset_seed, method_label(m, args), c) not in done]
        if not todo:
            continue
        logs, experts, truth, _, budget = simulate_programme(
            dataset_seed, per_group=args.per_group, weeks=args.weeks, budget=args.budget,
            concentration=args.concentration, folder=args.out)
        dataset = br.build_dataset(logs, br.DecisionsFile(experts), budget=budget, discount=DISCOUNT)
        called = np.asarray(logs.calls[:-1]) == 1
        for method_name, config in todo:
            mode, helps, kind = CONFIGS[config]
            start = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result = br.fit(dataset, model="hierarchical", method=method_for(method_name, config, args),
                                temperature=TEMPERATURE, kind=kind, transition_mode=mode, calls_help=helps,
                                seed=dataset_seed, progress_bar=False)
            seconds = time.perf_counter() - start
            stats = result.idata.get("sample_stats")
            posterior = result.idata.posterior
            max_rhat = (float(az.rhat(posterior[["rewards"]])["rewards"].max())
                        if posterior.sizes["chain"] > 1 else float("nan"))
            row = dict(dataset=dataset_seed, method=method_label(method_name, args), config=config, transitions=mode, calls_help=helps,
                       kind=kind, **coverage_row(result, dataset, truth),
                       divergences=int(stats["diverging"].sum()) if stats is not None else 0,
                       max_rhat=round(max_rhat, 4), problems=";".join(p.code for p in result.problems),
                       seconds=round(seconds, 1), calls=int(called.sum()),
                       calls_engaged=int((called & (np.asarray(logs.states[:-1]) == 1)).sum()))
            row.update(khat_columns(result))
            append_row(runs, row, FIELDS)
            print(", ".join(f"{k}={v}" for k, v in row.items()), flush=True)


def summarise(rows) -> list[dict]:
    """Mean coverage per (method, configuration); standard errors over datasets."""
    keys = list(dict.fromkeys((r["method"], r["config"]) for r in rows))
    summary = []
    for method, config in keys:
        group = [r for r in rows if (r["method"], r["config"]) == (method, config)]
        line = dict(method=method, config=config, datasets=len(group))
        for name in ("arm_coverage", "group_coverage", "arm_width", "group_width"):
            values = np.array([float(r[name]) for r in group])
            line[name] = round(float(values.mean()), 3)
            if name.endswith("coverage"):
                line[name + "_se"] = round(float(values.std(ddof=1) / np.sqrt(len(values))), 3) if len(values) > 1 else None
        line["groups_covered"] = f"{int(round(sum(3 * float(r['group_coverage']) for r in group)))} of {3 * len(group)}"
        line["divergences"] = int(sum(int(r["divergences"]) for r in group))
        line["flagged"] = sum(bool(r["problems"]) for r in group)
        shares = [float(r["khat_share"]) for r in group if r.get("khat_share") not in (None, "")]
        line["khat_share"] = round(float(np.mean(shares)), 3) if shares else None
        groups = [float(r["group_khat"]) for r in group if r.get("group_khat") not in (None, "")]
        line["group_khat"] = round(float(np.median(groups)), 3) if groups else None
        line["seconds"] = round(float(np.mean([float(r["seconds"]) for r in group])), 1)
        summary.append(line)
    return summary


if __name__ == "__main__":
    main(parse_args())
