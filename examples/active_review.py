"""Does asking the experts where it matters help?  Sequential review rounds on simulated programmes.

Each dataset is a programme with a known truth (`programme_coverage.simulate_programme`: three risk
groups, rewards from the hierarchical model's prior, transitions that differ by beneficiary, call logs
under the programme's own rule), and simulated experts whose decision in every logged week is drawn
from the soft Whittle policy (exact K) of the true rewards and transitions.  The experts first review
``--initial-weeks`` weeks in full; then, in rounds, each strategy asks ``--batch`` more single
decisions (beneficiary, week) from the rest, the simulated experts answer with their decision there,
and the posterior is refitted (NUTS) on everything reviewed so far:

* ``design``: `bayes_rmab.inference.design.choose_queries`, mutual information, greedy batches;
* ``uncertainty``: the same greedy batches by the entropy of the mean prediction only ("least sure");
* ``random``: uniformly among the decisions not yet asked;
* ``group_sd``: the same greedy batches by the expected narrowing of the groups' values
  (``choose_queries(objective="group_sd")``: the summed reduction of their posterior standard
  deviations, the draws reweighted by each answer), what the width measures; the mutual information
  also counts what an answer teaches about the transitions.

After every round: the mean width of the 90% intervals of the groups' values (each group's mean reward
difference, engaged minus not), whether they cover the true values, and the decision value of next
week's plan (the posterior's call list, `plan_calls`) under the true rewards, normalised so that a
random choice of K is 0 and the true rewards' plan is 1 (one-step value: the expected true reward of
next week's states plus the value of each called beneficiary's expected move; see `plan_value`).

``--transitions`` says how every fit treats the transitions, the same for every strategy:

* ``hierarchical``: inferred in the posterior with the rewards (``fit(transition_mode="hierarchical")``,
  the calls-help prior on), from the dataset ``bayes-rmab ingest`` would write (the logs' counts
  recorded): what ``fit`` does by default, the situation users are in.  The design and the plan use
  each draw's own transitions (`FitResult.transition_draws`);
* ``estimated``: estimated from the logs (`estimate_transitions`) and held fixed at their posterior mean;
* ``true``: the true ones, to tell the design's effect on coverage from the transition estimate's.

Every round keeps the shapes of the first fit (the same trajectory, only the mask of reviewed
decisions grows), so NUTS compiles once per process and every later fit reuses the compiled program;
each row records the seconds spent compiling (``compile_seconds``, from `jax.monitoring`).  Rows go
to ``active_review_runs.csv`` as they finish; ``--summarise`` writes ``active_review.csv`` (mean and
standard error over datasets per strategy and number of queries) and the figure.

    python examples/active_review.py --datasets 10                 # the README's fixed-transition run
    python examples/active_review.py --datasets 20 --transitions hierarchical --chains 2 --warmup 400 \
        --samples 500 --out docs/results/active_review/hierarchical_transitions   # inferred transitions
    python examples/active_review.py --datasets 20 --transitions hierarchical --chains 2 --warmup 400 \
        --samples 500 --strategies group_sd --out docs/results/active_review/hierarchical_transitions  # one more
    python examples/active_review.py --datasets 2 --rounds 1 --quick

A strategy can be added to a finished study later (the last command): the runs file keeps every
(dataset, strategy) that reached its last round, and a dataset's first fit, which its strategies
share, is repeated with the same seed (the new strategy's rows at 0 queries are the others').
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _shared import append_row, save_figure, write_csv  # noqa: E402
from programme_coverage import DISCOUNT, GROUPS, TEMPERATURE, simulate_programme  # noqa: E402

STRATEGIES = ("design", "uncertainty", "random", "group_sd")  # new ones last: a strategy's seed is its position
TRANSITIONS = ("estimated", "true", "hierarchical")
OUT = Path(__file__).resolve().parents[1] / "docs" / "results" / "active_review"


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--datasets", type=int, default=10)
    parser.add_argument("--first", type=int, default=0, help="the first dataset's index (to split a study over processes)")
    parser.add_argument("--per-group", type=int, default=5, help="beneficiaries per risk group (3 groups)")
    parser.add_argument("--weeks", type=int, default=20)
    parser.add_argument("--initial-weeks", type=int, default=2, help="weeks the experts review in full first")
    parser.add_argument("--batch", type=int, default=20, help="queries per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--chains", type=int, default=1)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--samples", type=int, default=400)
    parser.add_argument("--strategies", nargs="+", default=list(STRATEGIES), choices=STRATEGIES)
    parser.add_argument("--transitions", choices=TRANSITIONS, default="estimated",
                        help="hierarchical: inferred in the posterior (fit's default); estimated: the logs' "
                             "estimate held fixed (this study's default); true: the true ones, held fixed")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--summarise", action="store_true", help="only summarise the runs file")
    parser.add_argument("--quick", action="store_true", help="tiny settings for the test")
    args = parser.parse_args(argv)
    if args.quick:
        args.per_group, args.weeks, args.initial_weeks, args.batch = 2, 4, 1, 3
        args.chains, args.warmup, args.samples = 1, 50, 50
    return args


def build(seed, args):
    """The programme's dataset with the first weeks reviewed, the experts' answer to every decision, and
    the truth.  -> (RMABDataset, answers (J, H, N), true rewards (N, 2), true transitions (N, 2, 2, 2))."""
    from bayes_rmab.core.data import RMABDataset
    from bayes_rmab.core.problem import RMAB, Trajectories
    from bayes_rmab.workflow.ingest import estimate_transitions, logs_to_dataset, read_expert_decisions

    logs, experts_path, rewards, true_transitions, budget = simulate_programme(seed, per_group=args.per_group,
                                                                               weeks=args.weeks)
    answers = read_expert_decisions(experts_path, logs, budget=budget)  # the experts' decision everywhere
    experts_path.unlink()
    observed = np.zeros(answers.states.shape, bool)
    observed[:, : args.initial_weeks] = True
    reviewed = Trajectories(answers.states, np.where(observed, answers.actions, 0), 2, budget, observed=observed)
    last = {"last_logged_states": "[" + ",".join(map(str, logs.states[-1])) + "]"}
    estimate = estimate_transitions(logs)
    if args.transitions == "hierarchical":  # what `ingest` writes: the logs' counts recorded for the fit to use
        dataset = logs_to_dataset(logs, estimate, budget=budget, discount=DISCOUNT, trajectories=reviewed, attrs=last)
    else:
        transitions = true_transitions if args.transitions == "true" else estimate.transitions
        dataset = RMABDataset(RMAB(transitions, budget, DISCOUNT), reviewed, arm_ids=logs.arm_ids,
                              risk_groups=logs.risk_groups, attrs=last)
    return dataset, np.asarray(answers.actions), rewards, true_transitions


def with_reviews(dataset, answers, observed):
    from dataclasses import replace

    from bayes_rmab.core.problem import Trajectories

    old = dataset.trajectories
    return replace(dataset, trajectories=Trajectories(old.states, np.where(observed, answers, 0), 2, old.budget,
                                                      observed=observed))


def fit_mode(args) -> str:
    """``fit(transition_mode=...)`` of the study's ``--transitions``: inferred, or held fixed."""
    return "hierarchical" if args.transitions == "hierarchical" else "fixed"


def fit_posterior(dataset, args, seed):
    import bayes_rmab as br

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return br.fit(dataset, model="hierarchical", method=br.NUTS(num_chains=args.chains, num_warmup=args.warmup,
                                                                    num_samples=args.samples),
                      temperature=TEMPERATURE, transition_mode=fit_mode(args), seed=seed, progress_bar=False)


def choose(strategy, dataset, result, observed, size, rng, seed):
    """(J, H, N) bool of the ``size`` new decisions a strategy asks about."""
    from bayes_rmab.core.likelihood import expert_data
    from bayes_rmab.inference.design import call_probabilities, choose_queries, group_values, next_week_top_k

    if strategy == "random":
        picked = rng.choice(np.flatnonzero(~observed), size, replace=False)
    else:
        rewards, transitions = result.reward_draws(), result.transition_draws()  # transitions: None when fixed
        data = expert_data(dataset.problem, dataset.trajectories)
        kind = str(result.idata.posterior.attrs.get("kind", "bernoulli"))
        p = np.asarray(call_probabilities(rewards, data, temperature=TEMPERATURE, kind=kind,
                                          transition_draws=transitions))
        p = p.reshape(len(rewards), -1)  # every decision a candidate, the asked ones excluded: same shapes each round
        states = np.asarray(dataset.trajectories.states[-1, -1])
        top = next_week_top_k(rewards, data, states, budget=dataset.problem.budget, transition_draws=transitions)
        objective = {"design": "information", "uncertainty": "uncertainty", "group_sd": "group_sd"}[strategy]
        values = group_values(rewards, dataset.risk_groups, groups=GROUPS)  # (D, 3): what the width measures
        picked = choose_queries(p, top, size=size, objective=objective, seed=seed, exclude=observed.ravel(),
                                values=values).queries
    chosen = np.zeros(observed.shape, bool)
    chosen.flat[picked] = True
    return chosen


def plan_value(dataset, result, truth, true_transitions) -> float:
    """Next week's plan under the truth: (value of the plan - random K) / (true plan - random K), where a
    plan's value is the sum over called beneficiaries of the true reward gained by the call's expected
    move, ``sum_s' (P[i, s, 1, s'] - P[i, s, 0, s']) R[i, s']``: the one-step effect of calling.

    ``truth`` (N, M) rewards; ``true_transitions`` (N, M, 2, M), used for ``P`` with inferred transitions
    (``--transitions hierarchical``); the fixed modes use the fit's own (``dataset.problem``), as in
    their first runs, which is the truth for ``--transitions true``.  The plan uses the posterior's
    draws, with each draw's transitions when the fit inferred them."""
    from bayes_rmab.workflow.planning import plan_calls

    states = np.asarray(dataset.trajectories.states[-1, -1])
    inferred = result.transition_draws()
    transitions = np.asarray(dataset.problem.transitions if inferred is None else true_transitions)
    arms = np.arange(len(states))
    gain = ((transitions[arms, states, 1] - transitions[arms, states, 0]) * truth).sum(-1)  # (N,)
    budget = dataset.problem.budget
    planned = plan_calls(dataset.problem, result.reward_draws(), states, transition_draws=inferred).called
    best = np.sort(gain)[::-1][:budget].sum()
    random = gain.mean() * budget
    return float((gain[planned].sum() - random) / (best - random)) if best > random else float("nan")


def group_intervals(result, dataset, truth) -> dict:
    """The groups' values (mean reward difference, engaged minus not): mean width of their 90% intervals,
    the share that cover the truth, and the fewest effective draws of an interval's tails among them
    (ArviZ's tail ESS over the 5% and 95% quantiles; NaN for VI, whose draws are independent)."""
    import arviz as az

    draws = result.reward_table().transpose("chain", "draw", ...).values  # (chain, draw, N, M)
    difference = draws[..., 1] - draws[..., 0]
    true = truth[:, 1] - truth[:, 0]
    groups = np.asarray(dataset.risk_groups)
    values = np.stack([difference[..., groups == g].mean(-1) for g in GROUPS], -1)  # (chain, draw, G)
    want = np.array([true[groups == g].mean() for g in GROUPS])
    low, high = np.quantile(values.reshape(-1, len(GROUPS)), [0.05, 0.95], axis=0)
    nuts = "diverging" in result.idata.get("sample_stats", {})
    ess = min(float(az.ess(values[..., g], method="tail")) for g in range(len(GROUPS))) if nuts else float("nan")
    return dict(group_width=float(np.mean(high - low)), group_coverage=float(np.mean((low <= want) & (want <= high))),
                group_ess_tail=round(ess) if np.isfinite(ess) else "")


class compile_clock:
    """Seconds XLA spends compiling inside the block (``.seconds``), from `jax.monitoring`'s events: a
    program served from the cache adds nothing, so 0 says the fit reused a compiled one."""

    _EVENT = "/jax/core/compile/backend_compile_duration"

    def __enter__(self):
        import jax

        self.seconds = 0.0
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def _listen(self, event, duration, **kwargs):
        self.seconds += duration if event == self._EVENT else 0.0

    def __exit__(self, *exc):
        import jax

        jax.monitoring.unregister_event_duration_listener(self._listen)


def fit_columns(result) -> dict:
    """What the runs file records of a fit's health: NUTS's divergences and the fit's problem codes."""
    stats = result.idata.get("sample_stats")
    divergences = int(stats["diverging"].sum()) if stats is not None and "diverging" in stats else 0
    return dict(divergences=divergences, problems=";".join(sorted({problem.code for problem in result.problems})))


def measured(dataset, result, truth, true_transitions) -> dict:
    return dict(**group_intervals(result, dataset, truth),
                decision_value=plan_value(dataset, result, truth, true_transitions), **fit_columns(result))


def run_dataset(index, args, runs: Path, done=frozenset()) -> None:
    """Every strategy of ``args.strategies`` not in ``done`` on dataset ``index``, from its first fit."""
    seed = args.seed * 1000 + index
    dataset, answers, truth, true_transitions = build(seed, args)
    start_observed = dataset.trajectories.observed_mask.copy()
    started = time.perf_counter()
    with compile_clock() as clock:
        initial = fit_posterior(dataset, args, seed)
        base = dict(transitions=args.transitions, dataset=index, queries=0,
                    **measured(dataset, initial, truth, true_transitions))
    base.update(seconds=round(time.perf_counter() - started, 1), compile_seconds=round(clock.seconds, 1))
    for strategy in [s for s in args.strategies if s not in done]:
        append_row(runs, dict(strategy=strategy, **base), FIELDS)
        observed, result, current = start_observed.copy(), initial, dataset
        rng = np.random.default_rng([seed, STRATEGIES.index(strategy)])
        for round_ in range(1, args.rounds + 1):
            started = time.perf_counter()
            with compile_clock() as clock:  # the choice, the refit and the measures of one round
                observed = observed | choose(strategy, current, result, observed, args.batch, rng, seed + round_)
                current = with_reviews(dataset, answers, observed)  # same shapes: only the mask grows
                result = fit_posterior(current, args, seed + round_)
                row = dict(strategy=strategy, transitions=args.transitions, dataset=index, queries=round_ * args.batch,
                           **measured(current, result, truth, true_transitions))
            append_row(runs, dict(row, seconds=round(time.perf_counter() - started, 1),
                                  compile_seconds=round(clock.seconds, 1)), FIELDS)


FIELDS = ("strategy", "transitions", "dataset", "queries", "group_width", "group_coverage", "decision_value",
          "group_ess_tail", "divergences", "problems", "seconds", "compile_seconds")


def finished_datasets(runs: Path, args) -> dict:
    """dataset -> the strategies that reached their last round on it in ``runs``; the rows of a strategy
    stopped part-way on a dataset are dropped from the file (it is run again from the dataset's first fit,
    repeated with the same seed).  A file holding another ``--transitions`` mode is refused, not mixed in
    (rows before the column: "estimated" or "true", both fixed)."""
    if not runs.exists():
        return {}
    with open(runs) as handle:
        rows = list(csv.DictReader(handle))
    modes = {row.get("transitions") or "fixed" for row in rows}
    if modes - {args.transitions, "fixed"} or ("fixed" in modes and args.transitions == "hierarchical"):
        raise SystemExit(f"{runs} holds runs with transitions {sorted(modes)}; give --out a folder of its own "
                         f"for --transitions {args.transitions}")
    last = args.rounds * args.batch
    reached = {}  # dataset -> the strategies at their last round
    for row in rows:
        if int(row["queries"]) == last:
            reached.setdefault(int(row["dataset"]), set()).add(row["strategy"])
    kept = [row for row in rows if row["strategy"] in reached.get(int(row["dataset"]), ())]
    if len(kept) < len(rows):
        with open(runs, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(kept)
    return reached


def complete(rows) -> list[dict]:
    """The rows of the (dataset, strategy) pairs that reached the last round in ``rows`` (a run stopped
    part-way leaves rows only some rounds have, which would mix datasets across rounds)."""
    last = max(int(r["queries"]) for r in rows)
    reached = {(r["dataset"], r["strategy"]) for r in rows if int(r["queries"]) == last}
    return [r for r in rows if (r["dataset"], r["strategy"]) in reached]


def reach_against_random(rows, strategy: str):
    """On the datasets ``strategy`` finished (paired with random there): random's width at the last round
    and the queries at which ``strategy``'s mean width reaches it -> (datasets, random's width, queries)."""
    last = max(int(r["queries"]) for r in rows)
    mine = {r["dataset"] for r in rows if r["strategy"] == strategy and int(r["queries"]) == last}
    mine &= {r["dataset"] for r in rows if r["strategy"] == "random" and int(r["queries"]) == last}
    if not mine:
        return 0, None, None
    table = summarise([r for r in rows if r["dataset"] in mine])
    width = next(r["group_width"] for r in table if r["strategy"] == "random" and r["queries"] == last)
    return len(mine), width, queries_to_reach(table, width, strategy)


def summarise(rows) -> list[dict]:
    table = []
    for strategy in STRATEGIES:
        for queries in sorted({int(r["queries"]) for r in rows}):
            mine = [r for r in rows if r["strategy"] == strategy and int(r["queries"]) == queries]
            if not mine:
                continue
            modes = sorted({r.get("transitions") or "fixed" for r in mine})  # files before the column: "fixed"
            row = dict(strategy=strategy, transitions="+".join(modes), queries=queries, datasets=len(mine))
            for name in ("group_width", "group_coverage", "decision_value"):
                values = np.array([float(r[name]) for r in mine])
                row[name] = round(float(np.nanmean(values)), 4)
                row[name + "_se"] = round(float(np.nanstd(values, ddof=1) / np.sqrt(len(values))), 4) if len(values) > 1 else ""
            # the width against random's on the same datasets (paired: the datasets differ far more than strategies)
            random = {r["dataset"]: float(r["group_width"]) for r in rows
                      if r["strategy"] == "random" and int(r["queries"]) == queries}
            paired = np.array([float(r["group_width"]) - random[r["dataset"]] for r in mine if r["dataset"] in random])
            row["width_minus_random"] = round(float(paired.mean()), 4) if paired.size else ""
            row["width_minus_random_se"] = (round(float(paired.std(ddof=1) / np.sqrt(paired.size)), 4)
                                            if paired.size > 1 else "")
            table.append(row)
    return table


def coverage_checks(table, rows, nominal: float = 0.9) -> list[dict]:
    """Per strategy: the rounds (numbers of queries) whose mean coverage is more than two standard errors
    from ``nominal``, and the coverage over every round after the first reviews, each dataset's rounds
    averaged first (its rounds share its data, so the standard error is over datasets)."""
    checks = []
    for strategy in STRATEGIES:
        mine = [r for r in table if r["strategy"] == strategy and r["queries"] > 0]
        if not mine:
            continue
        off = [r["queries"] for r in mine if r["group_coverage_se"] != ""
               and abs(r["group_coverage"] - nominal) > 2 * r["group_coverage_se"]]
        per_dataset = {}
        for r in rows:
            if r["strategy"] == strategy and int(r["queries"]) > 0:
                per_dataset.setdefault(r["dataset"], []).append(float(r["group_coverage"]))
        means = np.array([np.mean(v) for v in per_dataset.values()])
        se = float(means.std(ddof=1) / np.sqrt(means.size)) if means.size > 1 else float("nan")
        checks.append(dict(strategy=strategy, rounds_off_by_more_than_2se=off, pooled_coverage=round(float(means.mean()), 4),
                           pooled_coverage_se=round(se, 4)))
    return checks


def queries_to_reach(table, width: float, strategy: str):
    """The fewest queries (linear interpolation between rounds) at which ``strategy``'s mean width is <= width."""
    points = sorted((r["queries"], r["group_width"]) for r in table if r["strategy"] == strategy)
    for (q0, w0), (q1, w1) in zip(points, points[1:]):
        if w1 <= width:
            return q0 + (q1 - q0) * (w0 - width) / (w0 - w1) if w0 > width else q0
    return None


def figure(table, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for strategy, colour in zip(STRATEGIES, ("C0", "C1", "C7", "C2")):
        mine = [r for r in table if r["strategy"] == strategy]
        if not mine:
            continue
        queries = [r["queries"] for r in mine]
        for axis, name in zip(axes, ("group_width", "group_coverage", "decision_value")):
            values = np.array([r[name] for r in mine])
            errors = np.array([r[name + "_se"] or 0 for r in mine], dtype=float)
            axis.errorbar(queries, values, yerr=errors, label=strategy, color=colour, marker="o", capsize=2)
    axes[0].set_ylabel("mean width of the groups' 90% intervals")
    axes[1].axhline(0.9, color="k", lw=0.8, ls="--")
    axes[1].set_ylabel("coverage of the groups' values")
    axes[2].set_ylabel("decision value of next week's plan")
    for axis in axes:
        axis.set_xlabel("queries answered")
    axes[0].legend()
    fig.tight_layout()
    return save_figure(fig, path)


def main(args: argparse.Namespace) -> dict:
    args.out.mkdir(parents=True, exist_ok=True)
    runs = args.out / "active_review_runs.csv"
    if not args.summarise:
        done = finished_datasets(runs, args)
        for index in range(args.first, args.first + args.datasets):
            if not done.get(index, set()) >= set(args.strategies):
                run_dataset(index, args, runs, done=done.get(index, set()))
    with open(runs) as handle:
        rows = complete(list(csv.DictReader(handle)))
    table = summarise(rows)
    write_csv(args.out / "active_review.csv", table)
    figure(table, args.out / "active_review.png")
    last = max(r["queries"] for r in table)
    random_width = next((r["group_width"] for r in table if r["strategy"] == "random" and r["queries"] == last), None)
    needed = None if random_width is None else queries_to_reach(table, random_width, "design")
    print(f"random's width at {last} queries: {random_width}; the design reaches it at {needed} queries")
    for strategy in ("design", "uncertainty", "group_sd"):
        datasets, width, queries = reach_against_random(rows, strategy)
        if datasets:
            print(f"on the {datasets} datasets {strategy} finished: random's width at {last} queries {width}, "
                  f"{strategy} reaches it at {queries} queries")
    checks = coverage_checks(table, rows)
    for check in checks:
        print(", ".join(f"{key}={value}" for key, value in check.items()))
    return dict(table=table, design_queries_for_random_width=needed, random_width=random_width, coverage=checks)


if __name__ == "__main__":
    main(parse_args())
