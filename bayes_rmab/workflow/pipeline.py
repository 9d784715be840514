"""The programme's path as library calls: what ``bayes-rmab ingest``, ``fit``, ``report`` and ``plan`` do.

From read call logs (`bayes_rmab.workflow.ingest.read_logs`) to a dataset, a fit, the report and next week's
call list, without the command line::

    logs = read_logs("logs.csv", "beneficiaries.csv")
    dataset = build_dataset(logs, EditWeeks(move_from="low", move_to="high", rate=0.5), budget=10, discount=0.95)
    result = fit(dataset, model=default_model(dataset), method=NUTS())
    outputs = write_outputs(dataset, result, "report.html")   # the check, the plan and the report
    outputs.plan.to_csv("plan.csv")

The dataset records the programme's rule as logged (the share of beneficiary-weeks called per risk group
and state) and each beneficiary's last logged state, so that the plan and the comparison with the current
rule need nothing but the dataset and the posterior.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple

import numpy as np

from bayes_rmab.core.data import RMABDataset, group_order
from bayes_rmab.core.problem import RMAB
from bayes_rmab.workflow.experts import ExpertTrajectories, edit_weeks, ideal_patterns
from bayes_rmab.workflow.ingest import CallLogs, estimate_transitions, logs_to_dataset, read_expert_decisions

__all__ = [
    "DEFAULT_METHOD_RULE", "DecisionsFile", "EditWeeks", "IdealPatterns", "NUTS_MAX_ARMS", "ReportOutputs",
    "build_dataset", "call_rates", "current_rule_allocation", "current_rule_plan",
    "default_method", "default_model", "last_states", "plan_next_week", "reviewed_in_full", "write_outputs",
]


class EditWeeks(NamedTuple):
    """Experts edit the logged weeks: a share ``rate`` of the calls to ``move_from`` go to ``move_to``
    (`bayes_rmab.workflow.experts.edit_weeks`)."""

    move_from: str = "low"
    move_to: str = "high"
    rate: float = 0.5
    prefer_state: int | None = 0
    segment_weeks: int | None = None


class IdealPatterns(NamedTuple):
    """Experts state a call priority per (risk group, state); trajectories are simulated on the estimated
    transitions (`bayes_rmab.workflow.experts.ideal_patterns`).  ``weeks=None``: as many as the logs."""

    patterns: Mapping[str, Any]
    weeks: int | None = None
    n_trajectories: int = 1


class DecisionsFile(NamedTuple):
    """The experts' own decisions, a CSV of id, week, called (`bayes_rmab.workflow.ingest.read_expert_decisions`)."""

    path: str | os.PathLike


def build_dataset(
    logs: CallLogs,
    experts: EditWeeks | IdealPatterns | DecisionsFile | ExpertTrajectories,
    *,
    budget: int,
    discount: float,
    state_names=None,
    prior_strength: float | str = "estimate",
    seed: int = 0,
    attrs: Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> RMABDataset:
    """The dataset ``bayes-rmab ingest`` writes: estimated transitions, expert trajectories, the current rule.

    Parameters
    ----------
    logs : CallLogs, states and calls ``(T, N)``
    experts : how the expert trajectories are made, or trajectories already made
    budget : calls a week, ``K``
    discount : ``gamma`` of the programme's objective
    state_names : ``(M,)`` names of the states, least engaged first
    prior_strength : pseudo-observations of the group rows, or ``"estimate"`` (`estimate_transitions`)
    seed : for the edit's and the patterns' random draws
    attrs : more provenance for ``dataset.attrs``
    progress : called with a sentence before each stage
    """
    say = progress or (lambda message: None)
    say("estimating transitions (smoothed, pooled within risk groups)")
    estimate = estimate_transitions(logs, prior_strength=prior_strength)
    if isinstance(experts, ExpertTrajectories):
        trajectories = experts
    else:
        say(f"building expert trajectories ({_EXPERT_WORDS.get(type(experts), 'given')})")
        trajectories = _expert_trajectories(logs, experts, estimate.transitions, budget, discount, seed)
    rule = {
        # the programme's rule as logged, for the report's comparison, and where next week starts
        "current_rule_call_rates": json.dumps(call_rates(logs.states, logs.calls, logs.risk_groups, logs.n_states)),
        "current_rule": "as logged: share of beneficiary-weeks called per (risk group, state)",
        "last_logged_week": int(logs.weeks[-1]),
        "last_logged_states": json.dumps([int(s) for s in logs.states[-1]]),
    }
    return logs_to_dataset(
        logs, estimate, budget=budget, discount=discount, trajectories=trajectories, state_names=state_names,
        attrs={**rule, **(attrs or {})},
    )


_EXPERT_WORDS = {EditWeeks: "edit", IdealPatterns: "ideal", DecisionsFile: "file"}


def _expert_trajectories(logs, experts, transitions, budget, discount, seed) -> ExpertTrajectories:
    if isinstance(experts, DecisionsFile):
        return ExpertTrajectories(
            read_expert_decisions(experts.path, logs, budget=budget),
            {"expert_method": "the experts' decisions file", "expert_source": str(experts.path)},
        )
    if isinstance(experts, EditWeeks):
        return edit_weeks(logs, budget=budget, key=seed, **experts._asdict())
    if isinstance(experts, IdealPatterns):
        if not experts.patterns:
            raise ValueError("patterns must give the priorities of every risk group")
        return ideal_patterns(
            RMAB(transitions, budget, discount), logs.risk_groups, patterns=experts.patterns,
            weeks=experts.weeks or len(logs.weeks), n_trajectories=experts.n_trajectories, key=seed,
        )
    raise TypeError(
        f"experts must be EditWeeks, IdealPatterns, DecisionsFile or ExpertTrajectories; got {type(experts).__name__}"
    )


# ``bayes-rmab fit --method auto``: NUTS up to this many beneficiaries, VI above.  NUTS's intervals are the
# ones that cover (README, "Do the intervals cover?"); VI's can be too narrow, but at programme scale
# NUTS's time and memory grow past a working day, and VI stays linear in N (README, "Programme scale").
NUTS_MAX_ARMS = 1_000
DEFAULT_METHOD_RULE = f"NUTS for up to {NUTS_MAX_ARMS:,} beneficiaries, VI above"


def default_method(dataset: RMABDataset) -> tuple[str, str]:
    """The method ``bayes-rmab fit`` uses by default (``--method auto``), and why, in words.

    ``("nuts", "100 beneficiaries; VI is used above 1,000")`` up to `NUTS_MAX_ARMS` beneficiaries,
    else ``("vi", "5,000 beneficiaries; NUTS is used up to 1,000")`` (`DEFAULT_METHOD_RULE`).  The one
    place of this rule: the command line calls it, and the library's `fit` keeps its own default, ``MAP()``.
    """
    n_arms = dataset.problem.n_arms
    if n_arms <= NUTS_MAX_ARMS:
        return "nuts", f"{n_arms:,} beneficiaries; VI is used above {NUTS_MAX_ARMS:,}"
    return "vi", f"{n_arms:,} beneficiaries; NUTS is used up to {NUTS_MAX_ARMS:,}"


def default_model(dataset: RMABDataset) -> str:
    """The built-in model the command line fits: ``hierarchical`` when the dataset has risk groups, else
    ``monotone``."""
    return "hierarchical" if dataset.risk_groups is not None else "monotone"


def last_states(dataset: RMABDataset) -> np.ndarray:
    """``(N,)`` each beneficiary's last observed state: the last logged week when the dataset records it,
    else the last step of the last expert trajectory."""
    recorded = dataset.attrs.get("last_logged_states")
    if recorded is not None:
        states = np.asarray(json.loads(recorded), dtype=np.int64)
        if states.shape == (dataset.problem.n_arms,):
            return states
    return np.asarray(dataset.trajectories.states[-1, -1], dtype=np.int64)


def reviewed_in_full(dataset: RMABDataset) -> RMABDataset | None:
    """``dataset`` without the trajectories of review answers (`bayes_rmab.workflow.review.add_reviews`), when
    what remains is reviewed in full; None when it is not.  The posterior predictive check runs on it: its
    statistics (calls per week, share called) read every decision of a week, and an unreviewed one has no call."""
    from dataclasses import replace

    from bayes_rmab.core.problem import Trajectories
    from bayes_rmab.inference.inference_data import review_sources

    trajectories = dataset.trajectories
    original = trajectories.n_trajectories - len(review_sources(dataset))
    if trajectories.observed is not None and not trajectories.observed[:original].all():
        return None
    if original == trajectories.n_trajectories:
        return dataset
    kept = Trajectories(trajectories.states[:original], trajectories.actions[:original], dataset.problem.n_states,
                        dataset.problem.budget, allow_over_budget=trajectories.allow_over_budget)
    attrs = {key: value for key, value in dataset.attrs.items() if not key.startswith("review_")}
    return replace(dataset, trajectories=kept, attrs=attrs)


def plan_next_week(dataset: RMABDataset, result, *, budget: int | None = None, seed: int = 0):
    """Next week's calls from the posterior (`bayes_rmab.workflow.planning.plan_calls`), starting from
    `last_states`, with each draw's transitions when the fit inferred them."""
    from bayes_rmab.workflow.planning import plan_calls
    from bayes_rmab.workflow.report import check_same_arms

    check_same_arms(result, dataset)
    return plan_calls(
        dataset.problem, result.reward_draws(), last_states(dataset), budget=budget, arm_ids=dataset.arm_ids,
        risk_groups=dataset.risk_groups, seed=seed, transition_draws=result.transition_draws(),
        state_names=dataset.state_names,
    )


def current_rule_plan(dataset: RMABDataset, *, budget: int | None = None) -> dict[str, float] | None:
    """Calls per risk group the logged rule would make next week (expected, from `last_states`), or
    ``None`` when the dataset does not record the rule or has no risk groups."""
    rates = dataset.attrs.get("current_rule_call_rates")
    if rates is None or dataset.risk_groups is None:
        return None
    return current_rule_allocation(
        json.loads(rates), dataset.risk_groups, last_states(dataset), budget or dataset.problem.budget
    )


def call_rates(states, calls, groups, n_states: int) -> dict[str, list[float]]:
    """Share of beneficiary-weeks called, per (risk group, state): the programme's rule as observed.

    states, calls : (T, N) (or (J, H, N)); groups : (N,).  -> {group: [rate of state 0, ...]}; a state
    never seen in a group gets the group's overall rate (or 0).
    """
    states = np.asarray(states).reshape(-1, np.shape(states)[-1])
    calls = np.asarray(calls).reshape(states.shape)
    groups = np.asarray(groups).astype(str)
    rates = {}
    for group in group_order(groups):
        mine = groups == group
        s, a = states[:, mine], calls[:, mine]
        overall = float(a.mean()) if a.size else 0.0
        rates[group] = [float(a[s == m].mean()) if (s == m).any() else overall for m in range(n_states)]
    return rates


def current_rule_allocation(rates: Mapping[str, Any], groups, current_states, budget: int) -> dict[str, float]:
    """Expected calls per risk group next week if the programme keeps calling as it did.

    Each beneficiary is weighted by the observed call rate of their (risk group, current state)
    (`call_rates`), and the ``budget`` calls are shared in proportion to the weights: the expected
    allocation of a weighted draw of ``K`` beneficiaries, to first order.  -> {group: expected calls}.
    """
    groups = np.asarray(groups).astype(str)
    states = np.asarray(current_states)
    missing = sorted(set(groups.tolist()) - set(rates))
    if missing:
        raise ValueError(f"the current rule has no call rates for risk groups {missing}")
    weights = np.array([float(rates[g][s]) for g, s in zip(groups, states)])
    if not np.isfinite(weights).all() or (weights < 0).any():
        raise ValueError("current-rule call rates must be finite and non-negative")
    weights = np.ones_like(weights) if weights.sum() <= 0 else weights
    shares = budget * weights / weights.sum()
    return {group: float(shares[groups == group].sum()) for group in group_order(groups)}


class ReportOutputs(NamedTuple):
    """What `write_outputs` wrote and computed."""

    html: Path
    csv: Path
    ppc: Any  # PPCResult
    plan: Any  # CallPlan


def write_outputs(
    dataset: RMABDataset,
    result,
    path: str | os.PathLike,
    *,
    draws: int = 200,
    seed: int = 0,
    overwrite: bool = False,
    progress: Callable[[str], None] | None = None,
    reviews: int = 5,
) -> ReportOutputs:
    """The posterior predictive check (``draws`` simulations), next week's plan and the report at ``path``
    (HTML, and its numbers beside it as CSV): what ``bayes-rmab report`` does.  The report's "what to ask
    the experts next" lists the first ``reviews`` questions of `bayes_rmab.workflow.review.next_reviews`
    (0, or a posterior without draws: no such section)."""
    from bayes_rmab.inference.ppc import posterior_predictive_check
    from bayes_rmab.workflow.report_html import write_report

    say = progress or (lambda message: None)
    result = _DrawsOnce(result)  # every stage below reads the draws: from the file once, not once a stage
    checked = reviewed_in_full(dataset)
    if checked is None:  # the check compares every decision's call with simulated ones: it needs whole weeks
        say("no posterior predictive check: the experts' own trajectories are only partly reviewed")
        ppc = None
    else:
        say(f"posterior predictive check ({draws} simulations)")
        ppc = posterior_predictive_check(result, checked, num_draws=draws, seed=seed)
    say("planning next week's calls")
    plan = plan_next_week(dataset, result, seed=seed)
    questions = None
    # every stage is announced, skipped or not, so that the CLI's "[k/n]" counts add up
    if not reviews:
        say("no questions for the experts (none asked for)")
    elif np.asarray(result.reward_draws()).shape[0] < 2:
        say("no questions for the experts: a point estimate has no uncertainty for their answers to reduce")
    else:
        from bayes_rmab.workflow.review import next_reviews

        say(f"choosing the first {reviews} questions for the experts")
        try:
            questions = next_reviews(dataset, result, queries=reviews, seed=seed, max_draws=200, scenarios=4).table
        except ValueError:  # fewer decisions left to ask about than the section shows
            questions = None
    say("writing the report")
    html, csv = write_report(
        path, result, dataset, ppc=ppc, plan=plan, current_rule_plan=current_rule_plan(dataset), overwrite=overwrite,
        reviews=questions,
    )
    return ReportOutputs(html, csv, ppc, plan)


class _DrawsOnce:
    """``result`` (a `~bayes_rmab.inference.results.FitResult`) whose ``reward_draws()`` and
    ``transition_draws()`` are read once and then handed out again, read-only; everything else is
    ``result``'s own.

    A posterior read from its file is loaded lazily, so each call reads and decompresses its draws again:
    at N = 100,000 (67 draws) the transitions took 1.4 to 1.8 s of CPU a call, and the check, the plan,
    the questions and the report each made one (issue 23).
    """

    def __init__(self, result):
        self._result = result
        self._draws = {}

    def __getattr__(self, name):
        value = getattr(self._result, name)  # a result without the attribute raises as it would
        if name in ("reward_draws", "transition_draws"):
            return lambda: self._once(name, value)
        return value

    def _once(self, name, method):
        if name not in self._draws:
            values = method()
            if values is not None:
                values = np.asarray(values)
                values.flags.writeable = False  # one array for every stage: none may change it
            self._draws[name] = values
        return self._draws[name]
