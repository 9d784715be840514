"""A report for health partners: one self-contained HTML file and a CSV of the numbers in it.

`bayes_rmab.workflow.report_html.write_report` explains a fit to someone who has never heard of Whittle indices: what the
programme's experts seem to value (the learned reward of each engagement state, as a *difference*
from the least engaged state, since only differences are identified), per risk group and per
beneficiary with 90% credible intervals (every beneficiary up to 200 of them; above, the page lists the
100 valued highest and the 100 lowest, and the CSV holds every one); a forest plot; whether the fit can be trusted, in plain
words; a posterior predictive check; and how the learned priorities would change who gets called
next week compared with the programme's current rule.

Numbers and page are apart, and the page imports the numbers, never the other way round:
`report_numbers` (this module) computes everything the report shows as plain data (a `ReportNumbers`
of NamedTuples and DataFrames); `report_table` turns it into the CSV and
`bayes_rmab.workflow.report_html.render_html` into the page (its plots and HTML, nothing computed
there but formatting); `bayes_rmab.workflow.report_html.write_report` does both and writes the files.  The verdict comes from the
problems' codes (`bayes_rmab.inference.diagnostics.verdict`), never from their wording.

The HTML has no external assets (plots are base64 PNG ``data:`` URIs, styles are inline, no
scripts), so it can be mailed or opened offline; it reads on a phone (a viewport tag, tables that
scroll sideways inside their own box, figures that shrink to the screen).  Every user-supplied
string (ids, group and state names, provenance, messages) is HTML-escaped.  Provenance shows file
names, not local paths.  Both files are written atomically.

CSV columns (`CSV_COLUMNS`): ``level`` (``"all"``, ``"group"`` or ``"beneficiary"``), ``id`` (the
group name, or the beneficiary id), ``risk_group``, ``state`` and ``compared_with`` (the reward of
``state`` minus that of ``compared_with``, the lowest state), ``mean``, ``median``, ``q05``, ``q95``
(5% and 95% posterior quantiles: the 90% credible interval; empty for a MAP point estimate),
``draws``, and, the same on every row, ``verdict`` (``"trusted"`` or ``"not yet"``: the fit's
diagnostics and the posterior predictive check, `bayes_rmab.inference.diagnostics.verdict`) and ``reasons``
(the codes behind a "not yet", ``;``-separated, e.g. ``"rhat;ppc_failed"``; empty when trusted).  A
group's (or the cohort's) value in each draw is the mean over its beneficiaries of their
differences in that draw; its quantiles are taken over draws.  Numbers are written with 7
significant digits (the posterior is single precision).  A text cell a spreadsheet would run as a
formula (an id ``=HYPERLINK(...)``) is written with a leading ``'`` (`bayes_rmab.core.csv_files`).
"""

from __future__ import annotations

import json
import math
import ntpath
import re
from collections import Counter
from typing import Mapping, NamedTuple

import numpy as np
import pandas as pd

from bayes_rmab.core.data import group_order
from bayes_rmab.inference.diagnostics import Verdict, verdict

__all__ = [
    "ALL",
    "CSV_COLUMNS",
    "ModelCheck",
    "Overview",
    "PlanComparison",
    "ReportNumbers",
    "check_same_arms",
    "group_contrasts",
    "model_check",
    "plan_comparison",
    "provenance",
    "report_numbers",
    "report_table",
    "reward_differences",
    "uncertainty_sources",
]

_DIFFERENCE_COLUMNS = ("level", "id", "risk_group", "state", "compared_with", "mean", "median", "q05", "q95", "draws")
CSV_COLUMNS = _DIFFERENCE_COLUMNS + ("verdict", "reasons")
ALL = "all"
# the predictive check flags a number outside the middle 1 - level of its simulations (PPCResult.flagged)
_PPC_LEVEL = 0.05


# ---------------------------------------------------------------------------------------------------
# numbers: plain data, no HTML


class Overview(NamedTuple):
    """What was fitted, to what: the report's header line and its wording choices."""

    n_arms: int
    n_trajectories: int
    horizon: int
    budget: int
    method: str
    model: str
    transition_mode: str  # "fixed", "hierarchical", "joint" or "cut" (`FitResult.transition_mode`)
    calls_help: bool  # the fit assumed that a call never lowers engagement (`FitResult.calls_help`)
    kind: str  # the experts' observation model: "exact_k" or "bernoulli"
    n_draws: int
    temperature: float | None  # the fit's temperature (None when the posterior does not record it)
    point_estimate: bool  # MAP, or a single draw: no credible intervals
    state_names: tuple  # (M,) least engaged first


class ModelCheck(NamedTuple):
    """The posterior predictive check (`bayes_rmab.inference.ppc.PPCResult`) as the report shows it.

    ``rates``: one row per (risk group, state) share of decisions that were calls, columns
    ``risk_group`` (``"all"`` for the pooled rows), ``state``, ``decisions``, ``observed``,
    ``predicted`` (mean of the simulations), ``low`` and ``high`` (the predicted range: an observation
    outside it is flagged, `PPCResult.flagged` at ``level``) and ``position`` (``"inside"``,
    ``"above"``, ``"below"``, or ``"no decisions"``).  ``flagged``: every flagged number of every
    check, columns ``check`` (in words: "share called", "calls per week", "weeks over the budget"),
    ``risk_group``, ``state``, ``week`` (1-based step of the trajectories, or missing), ``observed``,
    ``low``, ``high``, ``position``.  ``checked``: how many numbers were checked.  Both leave out the rows
    the verdict does not count (`PPCResult.counted`).  ``level``: the range is the middle ``1 - level``
    of the simulations.  ``over_budget``: (observed, predicted) share of weeks with more calls than the
    budget under a Bernoulli fit, else None.
    """

    rates: pd.DataFrame
    flagged: pd.DataFrame
    checked: int
    level: float
    simulations: int
    over_budget: tuple[float, float] | None


class PlanComparison(NamedTuple):
    """Next week's calls under the learned priorities, set beside the programme's current rule.

    ``groups``: one row per risk group, columns ``risk_group``, ``learned`` (calls in the plan),
    ``current`` (expected calls under the current rule; NaN without one) and ``change``
    (``learned - current``).  ``moved``: calls that change group (the sum of the gains), None
    without a current rule.  ``moves``: the groups whose count changes by at least half a call,
    columns ``risk_group``, ``change``: losses (largest first), then gains.  ``called``: the
    beneficiaries to call, columns ``id``, ``risk_group``, ``state`` (its name), ``probability`` (of
    being among the calls, over posterior draws) and ``index_mean``.
    """

    budget: int
    groups: pd.DataFrame
    moved: float | None
    moves: pd.DataFrame
    called: pd.DataFrame


class ReportNumbers(NamedTuple):
    """Everything the report shows, as data (`report_numbers`)."""

    overview: Overview
    verdict: Verdict
    differences: pd.DataFrame  # `reward_differences`
    contrasts: pd.DataFrame  # `group_contrasts`
    uncertainty: pd.DataFrame | None  # `uncertainty_sources`
    check: ModelCheck | None  # `model_check`, None when no check was run
    plan: PlanComparison | None  # `plan_comparison`, None when no plan was made
    provenance: pd.DataFrame  # `provenance`
    # the first questions of `bayes_rmab.workflow.review.next_reviews` (its form's table), None when not asked
    reviews: pd.DataFrame | None = None


def report_numbers(result, dataset, *, ppc=None, plan=None, current_rule_plan=None, reviews=None) -> ReportNumbers:
    """Everything the report shows, computed from the fit and its dataset (see `write_report` for the
    arguments)."""
    differences = reward_differences(result, dataset)
    draws = int(differences["draws"].iloc[0])
    point = _is_point_estimate(result, draws)
    temperature = result.idata.posterior.attrs.get("temperature")
    overview = Overview(
        n_arms=dataset.problem.n_arms,
        n_trajectories=dataset.trajectories.n_trajectories,
        horizon=dataset.trajectories.horizon,
        budget=dataset.problem.budget,
        method=str(result.method),
        model=str(result.model),
        transition_mode=str(getattr(result, "transition_mode", "fixed")),
        calls_help=bool(getattr(result, "calls_help", False)),
        kind=str(result.idata.posterior.attrs.get("kind", "bernoulli")),
        n_draws=draws,
        temperature=None if temperature is None else float(temperature),
        point_estimate=point,
        state_names=tuple(_state_names(dataset)),
    )
    return ReportNumbers(
        overview=overview,
        verdict=verdict(result.problems, ppc),
        differences=differences,
        contrasts=group_contrasts(differences, point_estimate=point),
        uncertainty=uncertainty_sources(result, dataset),
        check=None if ppc is None else model_check(ppc, _state_names(dataset)),
        plan=None if plan is None else plan_comparison(plan, current_rule_plan, dataset),
        provenance=provenance(dataset, result),
        reviews=reviews,
    )


def report_table(numbers: ReportNumbers) -> pd.DataFrame:
    """The report's CSV (`CSV_COLUMNS`): the reward differences with the verdict on every row."""
    decided = numbers.verdict
    return numbers.differences.assign(verdict=decided.label, reasons=";".join(decided.codes))[list(CSV_COLUMNS)]


def reward_differences(result, dataset) -> pd.DataFrame:
    """Posterior summaries of reward differences, per cohort, risk group and beneficiary (`CSV_COLUMNS`
    up to ``draws``; `report_table` adds the verdict).

    ``result`` is a `~bayes_rmab.inference.results.FitResult` (``reward_draws()`` (D, N, M), ``method``);
    ``dataset`` an `~bayes_rmab.core.data.RMABDataset` (ids, risk groups, state names).
    """
    draws = np.asarray(result.reward_draws(), dtype=np.float64)  # (D, N, M)
    n_arms, n_states = dataset.problem.n_arms, dataset.problem.n_states
    if draws.ndim != 3 or draws.shape[1:] != (n_arms, n_states):
        raise ValueError(
            f"the posterior's rewards have shape (draws, N, M) = {draws.shape} but the dataset has "
            f"(N, M) = {(n_arms, n_states)}; was this posterior fitted on this dataset?"
        )
    check_same_arms(result, dataset)
    point = _is_point_estimate(result, draws.shape[0])
    ids = _arm_ids(dataset)
    groups = _groups(dataset)
    states = _state_names(dataset)
    differences = draws[:, :, 1:] - draws[:, :, :1]  # (D, N, M-1)
    names = group_order(groups)
    members = (groups[None, :] == np.asarray(names, dtype=str)[:, None]).astype(np.float64)  # (G, N)
    # every summarised series as one (D, S, M-1) array: the cohort, each group, each beneficiary
    series = np.concatenate(
        [
            differences.mean(axis=1, keepdims=True),
            np.einsum("gn,dns->dgs", members, differences) / members.sum(axis=1)[None, :, None],
            differences,
        ],
        axis=1,
    )
    levels = [ALL] + ["group"] * len(names) + ["beneficiary"] * n_arms
    labels = [ALL] + names + ids
    row_groups = [ALL] + names + groups.tolist()
    n_series, n_differences = series.shape[1], n_states - 1
    if point:
        low = high = np.full((n_series, n_differences), math.nan)
    else:
        low, high = np.quantile(series, [0.05, 0.95], axis=0)
    return pd.DataFrame(
        {
            "level": np.repeat(levels, n_differences),
            "id": np.repeat(labels, n_differences),
            "risk_group": np.repeat(row_groups, n_differences),
            "state": np.tile(states[1:], n_series),
            "compared_with": states[0],
            "mean": series.mean(axis=0).ravel(),
            "median": np.median(series, axis=0).ravel(),
            "q05": low.ravel(),
            "q95": high.ravel(),
            "draws": draws.shape[0],
        },
        columns=list(_DIFFERENCE_COLUMNS),
    )


def group_contrasts(differences: pd.DataFrame, *, point_estimate: bool) -> pd.DataFrame:
    """The groups valued most and least, per state (only with two or more groups).

    Columns ``state``, ``highest``, ``highest_mean``, ``lowest``, ``lowest_mean`` and ``separated``
    (the highest group's 5% quantile above the lowest's 95% one: their 90% intervals do not overlap;
    None for a point estimate).
    """
    rows = differences[differences["level"] == "group"]
    out = []
    for state in rows["state"].unique():
        ranked = rows[rows["state"] == state].sort_values("mean", ascending=False, kind="stable")
        if len(ranked) < 2:
            continue
        first, last = ranked.iloc[0], ranked.iloc[-1]
        out.append(dict(state=state, highest=first["id"], highest_mean=float(first["mean"]), lowest=last["id"],
                        lowest_mean=float(last["mean"]),
                        separated=None if point_estimate else bool(first["q05"] > last["q95"])))
    return pd.DataFrame(out, columns=["state", "highest", "highest_mean", "lowest", "lowest_mean", "separated"])


def uncertainty_sources(result, dataset) -> pd.DataFrame | None:
    """How much of each group's uncertainty the call logs account for, or None (transitions fixed).

    Columns ``risk_group``, ``state``, ``share_from_call_logs`` (the mean over the group's
    beneficiaries of `~bayes_rmab.inference.uncertain_transitions.transition_share`: the part of a
    beneficiary's posterior variance explained by their own transition rows) and ``share_from_experts``
    (the rest).  Needs a posterior whose ``transitions`` vary across draws (``transition_mode="joint"`` or
    ``"cut"``).
    """
    from bayes_rmab.inference.uncertain_transitions import transition_share

    transitions = result.transition_draws()
    draws = np.asarray(result.reward_draws(), dtype=np.float64)
    if transitions is None or _is_point_estimate(result, draws.shape[0]):
        return None
    share = transition_share(draws[:, :, 1:] - draws[:, :, :1], np.asarray(transitions))  # (N, M-1)
    groups, states = _groups(dataset), _state_names(dataset)
    rows = [
        dict(risk_group=group, state=states[s + 1], share_from_call_logs=float(share[groups == group, s].mean()),
             share_from_experts=float(1 - share[groups == group, s].mean()))
        for group in group_order(groups) for s in range(share.shape[1])
    ]
    return pd.DataFrame(rows)


def model_check(ppc, state_names=None, *, level: float = _PPC_LEVEL) -> ModelCheck:
    """The report's view of a `~bayes_rmab.inference.ppc.PPCResult`.

    The predicted range of each number is the narrowest interval of simulated values outside which
    ``ppc.flagged(level)`` flags an observation (the ``ceil(level/2 D)``-th smallest and largest of
    the ``D`` simulations), so "inside" in the table and an unflagged row are the same thing.
    ``state_names`` relabels integer states.
    """
    from bayes_rmab.inference.ppc import CHECKS

    words = dict(zip(CHECKS, ("share called", "calls per week", "weeks over the budget")))
    # (rows,), by position; a row the verdict does not count (`PPCResult.counted`) is described, not flagged
    is_flagged = ppc.table.index.isin(ppc.flagged(level).index) & ppc.counted
    table = ppc.table.reset_index(drop=True)
    simulated = np.asarray(ppc.simulated, dtype=np.float64)  # (D, rows)
    observed = table["observed"].to_numpy(float)
    present = np.isfinite(observed)
    low, high = ppc.predicted_range(level)
    low, high = np.where(present, low, math.nan), np.where(present, high, math.nan)
    with np.errstate(invalid="ignore"):
        above = observed > np.where(np.isfinite(high), high, simulated.mean(axis=0))
    position = np.where(~present, "no decisions", np.where(~is_flagged, "inside", np.where(above, "above", "below")))
    frame = pd.DataFrame({
        "check": [words.get(c, str(c)) for c in table["check"]],
        "risk_group": table["group"].astype(str),
        "state": [_state_label(s, state_names) for s in table["state"]],
        "week": pd.array([None if pd.isna(t) else int(t) + 1 for t in table["time"]], dtype="Int64"),
        "decisions": table["decisions"].to_numpy(int),
        "observed": observed,
        "predicted": np.where(present, simulated.mean(axis=0), math.nan),
        "low": low,
        "high": high,
        "position": position,
    })
    is_rate = (table["check"] == CHECKS[0]).to_numpy()
    rates = frame[is_rate][["risk_group", "state", "decisions", "observed", "predicted", "low", "high", "position"]]
    flagged = frame[is_flagged][["check", "risk_group", "state", "week", "observed", "low", "high", "position"]]
    over = frame[(table["check"] == CHECKS[2]).to_numpy()]
    # under exact_k every simulated week keeps the budget, as every observed one must: nothing to say
    over_budget = (None if over.empty or ppc.kind != "bernoulli"
                   else (float(over["observed"].iloc[0]), float(over["predicted"].iloc[0])))
    return ModelCheck(
        rates=rates.reset_index(drop=True), flagged=flagged.reset_index(drop=True),
        checked=int((present & ppc.counted).sum()),
        level=float(level), simulations=int(simulated.shape[0]), over_budget=over_budget,
    )


def plan_comparison(plan, current_rule_plan, dataset) -> PlanComparison:
    """The plan's calls per risk group against the current rule's (see `PlanComparison`).

    ``plan`` is a `~bayes_rmab.workflow.planning.CallPlan`; ``current_rule_plan`` a ``{risk group:
    calls}`` mapping (e.g. `bayes_rmab.workflow.pipeline.current_rule_plan`), a CallPlan or DataFrame with ``risk_group`` and
    ``call`` columns, or None.
    """
    table = plan.table
    called = table[table["call"].astype(bool)]
    learned = Counter(str(g) for g in called["risk_group"])
    names = group_order(_groups(dataset))
    current = _current_counts(current_rule_plan)
    before = np.array([math.nan if current is None else current.get(g, 0.0) for g in names], dtype=float)
    after = np.array([learned.get(g, 0) for g in names], dtype=int)
    groups = pd.DataFrame({"risk_group": names, "learned": after, "current": before, "change": after - before})
    if current is None:
        moved, moves = None, pd.DataFrame({"risk_group": [], "change": []})
    else:
        change = groups.set_index("risk_group")["change"]
        moved = float(change[change > 0].sum())
        losses = change[change <= -0.5].sort_values(kind="stable")
        gains = change[change >= 0.5].sort_values(ascending=False, kind="stable")
        moves = pd.concat([losses, gains]).rename_axis("risk_group").reset_index(name="change")
    states = _state_names(dataset)
    called_rows = pd.DataFrame({
        "id": called["id"].astype(str).to_numpy(),
        "risk_group": called["risk_group"].astype(str).to_numpy(),
        "state": [states[int(s)] if 0 <= int(s) < len(states) else str(s) for s in called["state"]],
        "probability": called["probability_in_top_k"].to_numpy(float),
        "index_mean": called["index_mean"].to_numpy(float),
    })
    return PlanComparison(budget=int(len(called)), groups=groups, moved=moved, moves=moves, called=called_rows)


# posterior attrs the report shows elsewhere (the verdict) or that are machine records
_HIDDEN_FIT_ATTRS = ("bayes_rmab_problems", "bayes_rmab_problem_codes")
# a value longer than this many list items is summarised rather than listed
_LONG_LIST = 12


def provenance(dataset, result) -> pd.DataFrame:
    """Where the data and the fit came from, readable: columns ``source`` (``"dataset"`` or ``"fit"``),
    ``setting`` and ``value`` (a string: floats to 4 significant digits, local paths as file names,
    JSON as ``key: value`` lists, long lists as a count)."""
    rows = [("dataset", str(k), _readable(v)) for k, v in dataset.attrs.items()]
    rows += [
        ("fit", _fit_setting(str(k)), _readable(v))
        for k, v in result.idata.posterior.attrs.items()
        if k not in _HIDDEN_FIT_ATTRS
    ]
    return pd.DataFrame(rows, columns=["source", "setting", "value"])


def _fit_setting(key: str) -> str:
    return key.removeprefix("bayes_rmab_")


def _readable(value) -> str:
    """One provenance value as a short string."""
    if isinstance(value, str):
        text = value.strip()
        if text[:1] in ("[", "{"):
            try:
                return _readable(json.loads(text))
            except ValueError:
                pass
        return _file_name(text)
    if isinstance(value, Mapping):
        return "; ".join(f"{k}: {_readable(v)}" for k, v in value.items() if v is not None)
    if isinstance(value, (list, tuple, np.ndarray)):
        items = list(np.asarray(value, dtype=object).ravel()) if isinstance(value, np.ndarray) else list(value)
        if len(items) > _LONG_LIST:
            return f"{len(items)} values (kept in the file)"
        return ", ".join(_readable(v) for v in items)
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return "n/a" if not math.isfinite(float(value)) else f"{float(value):.4g}"
    return _file_name(str(value))


_ABSOLUTE = re.compile(r"^(/|~[/\\]|[A-Za-z]:[\\/]|\\\\)")


def _file_name(text: str) -> str:
    """An absolute local path (POSIX, home, Windows drive or share) as its file name; other text as is."""
    if _ABSOLUTE.match(text) and "\n" not in text:
        return ntpath.basename(text.replace("/", "\\")) or text
    return text


def _current_counts(current_rule_plan) -> dict[str, float] | None:
    if current_rule_plan is None:
        return None
    if isinstance(current_rule_plan, Mapping):
        return {str(k): float(v) for k, v in current_rule_plan.items()}
    table = getattr(current_rule_plan, "table", current_rule_plan)
    if not isinstance(table, pd.DataFrame) or not {"risk_group", "call"} <= set(table.columns):
        raise TypeError("current_rule_plan must be a {group: calls} mapping, or a CallPlan / DataFrame with risk_group and call")
    called = table[table["call"].astype(bool)]
    return {str(k): float(v) for k, v in Counter(str(g) for g in called["risk_group"]).items()}


def check_same_arms(result, dataset) -> None:
    """A ``ValueError`` unless the posterior's ``arm`` coordinate matches the dataset's ids."""
    posterior = result.idata.posterior
    if "arm" not in posterior.coords or dataset.arm_ids is None:
        return
    fitted = [str(a) for a in posterior.coords["arm"].values]
    own = [str(a) for a in dataset.arm_ids]
    if fitted != own:
        first = next((i for i, (a, b) in enumerate(zip(fitted, own)) if a != b), min(len(fitted), len(own)))
        raise ValueError(
            f"the posterior's beneficiaries do not match the dataset's (first difference at position {first}: "
            f"{fitted[first] if first < len(fitted) else 'none'!r} vs {own[first] if first < len(own) else 'none'!r}); "
            "was this posterior fitted on this dataset?"
        )


# ---------------------------------------------------------------------------------------------------
# small helpers


def _is_point_estimate(result, n_draws: int) -> bool:
    return result.method == "map" or n_draws < 2


def _arm_ids(dataset) -> list[str]:
    n = dataset.problem.n_arms
    return [str(a) for a in dataset.arm_ids] if dataset.arm_ids is not None else [str(i) for i in range(n)]


def _groups(dataset) -> np.ndarray:
    n = dataset.problem.n_arms
    return np.asarray(dataset.risk_groups).astype(str) if dataset.risk_groups is not None else np.full(n, ALL)


def _state_names(dataset) -> list[str]:
    m = dataset.problem.n_states
    return [str(s) for s in dataset.state_names] if dataset.state_names is not None else [f"state {s}" for s in range(m)]


def _state_label(state, names) -> str | None:
    """A check's state label; integer labels become the dataset's state names."""
    if state is None or (not isinstance(state, str) and pd.isna(state)):
        return None
    if names is not None and isinstance(state, (int, np.integer)) and 0 <= int(state) < len(names):
        return str(names[int(state)])
    return str(state)
