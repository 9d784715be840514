"""A report for health partners: one self-contained HTML file and a CSV of the numbers in it.

`write_report` explains a fit to someone who has never heard of Whittle indices: what the
programme's experts seem to value (the learned reward of each engagement state, as a *difference*
from the least engaged state, since only differences are identified), per risk group and per
beneficiary with 90% credible intervals; a forest plot; whether the fit can be trusted, in plain
words; a posterior predictive check; and how the learned priorities would change who gets called
next week compared with the programme's current rule.

The HTML has no external assets (plots are base64 PNG ``data:`` URIs, styles are inline, no
scripts), so it can be mailed or opened offline.  Every user-supplied string (ids, group and state
names, provenance, messages) is HTML-escaped.  Both files are written atomically.

CSV columns (`CSV_COLUMNS`): ``level`` (``"all"``, ``"group"`` or ``"beneficiary"``), ``id`` (the
group name, or the beneficiary id), ``risk_group``, ``state`` and ``compared_with`` (the reward of
``state`` minus that of ``compared_with``, the lowest state), ``mean``, ``median``, ``q05``, ``q95``
(5% and 95% posterior quantiles: the 90% credible interval; empty for a MAP point estimate),
``draws``, and, the same on every row, ``verdict`` (``"trusted"`` or ``"not yet"``: the fit's
diagnostics and the posterior predictive check, `bayes_rmab.inference.diagnostics.verdict`) and ``reasons``
(the codes behind a "not yet", ``;``-separated, e.g. ``"rhat;ppc_failed"``; empty when trusted).  A
group's (or the cohort's) value in each draw is the mean over its beneficiaries of their
differences in that draw; its quantiles are taken over draws.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
from collections import Counter
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from bayes_rmab.inference.diagnostics import plain_words, verdict
from bayes_rmab.core.data import group_order
from bayes_rmab.core.files import atomic_path

__all__ = [
    "CSV_COLUMNS",
    "call_rates",
    "current_rule_allocation",
    "reward_differences",
    "uncertainty_sources",
    "forest_plot",
    "write_report",
]

_DIFFERENCE_COLUMNS = ("level", "id", "risk_group", "state", "compared_with", "mean", "median", "q05", "q95", "draws")
CSV_COLUMNS = _DIFFERENCE_COLUMNS + ("verdict", "reasons")
ALL = "all"
# beneficiaries shown by name in the forest plot: all of them up to this many, else the top and bottom half of it
_FOREST_ARMS = 30


# ---------------------------------------------------------------------------------------------------
# numbers


def reward_differences(result, dataset) -> pd.DataFrame:
    """Posterior summaries of reward differences, per cohort, risk group and beneficiary (`CSV_COLUMNS`
    up to ``draws``; `write_report` adds the verdict).

    ``result`` is a `~bayes_rmab.inference.fitting.FitResult` (``reward_draws()`` (D, N, M), ``method``);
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
    point = _is_point_estimate(result, draws)
    ids = _arm_ids(dataset)
    groups = _groups(dataset)
    states = _state_names(dataset)
    differences = draws[:, :, 1:] - draws[:, :, :1]  # (D, N, M-1)
    rows = []

    def add(level, name, group, values):  # values: (D, M-1)
        for s in range(n_states - 1):
            column = values[:, s]
            rows.append(
                dict(
                    level=level,
                    id=name,
                    risk_group=group,
                    state=states[s + 1],
                    compared_with=states[0],
                    mean=float(column.mean()),
                    median=float(np.median(column)),
                    q05=math.nan if point else float(np.quantile(column, 0.05)),
                    q95=math.nan if point else float(np.quantile(column, 0.95)),
                    draws=int(column.size),
                )
            )

    add(ALL, ALL, ALL, differences.mean(axis=1))
    for group in group_order(groups):
        add("group", group, group, differences[:, groups == group].mean(axis=1))
    for i in range(n_arms):
        add("beneficiary", ids[i], groups[i], differences[:, i])
    return pd.DataFrame(rows, columns=list(_DIFFERENCE_COLUMNS))


def uncertainty_sources(result, dataset) -> pd.DataFrame | None:
    """How much of each group's uncertainty the call logs account for, or None (transitions fixed).

    Columns ``risk_group``, ``state``, ``share_from_call_logs`` (the mean over the group's
    beneficiaries of `~bayes_rmab.inference.uncertain_transitions.transition_share`: the part of a
    beneficiary's posterior variance explained by their own transition rows) and ``share_from_experts``
    (the rest).  Needs a posterior whose ``transitions`` vary across draws (``transitions="joint"`` or
    ``"cut"``).
    """
    from bayes_rmab.inference.uncertain_transitions import transition_share

    posterior = result.idata.posterior
    if "transitions" not in posterior or _is_point_estimate(result, result.reward_draws()):
        return None
    draws = np.asarray(result.reward_draws(), dtype=np.float64)
    transitions = np.asarray(posterior["transitions"].stack(sample=("chain", "draw")).transpose("sample", ...))
    share = transition_share(draws[:, :, 1:] - draws[:, :, :1], transitions)  # (N, M-1)
    groups, states = _groups(dataset), _state_names(dataset)
    rows = [
        dict(risk_group=group, state=states[s + 1], share_from_call_logs=float(share[groups == group, s].mean()),
             share_from_experts=float(1 - share[groups == group, s].mean()))
        for group in group_order(groups) for s in range(share.shape[1])
    ]
    return pd.DataFrame(rows)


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
# plots


def forest_plot(table: pd.DataFrame, *, state=None, title: str | None = None):
    """A forest plot of `reward_differences`: groups on top, then beneficiaries (top and bottom ones if many).

    Points are posterior means, bars 90% credible intervals (none for a MAP point estimate).
    Returns a matplotlib ``Figure`` (no pyplot state).
    """
    from matplotlib.figure import Figure

    if state is None:
        state = table["state"].iloc[-1]
    rows = table[table["state"] == state]
    groups = rows[rows["level"].isin(["group", ALL])]
    arms = rows[rows["level"] == "beneficiary"].sort_values("mean", ascending=False)
    note = ""
    if len(arms) > _FOREST_ARMS:
        half = _FOREST_ARMS // 2
        note = f" (top and bottom {half} of {len(arms)})"
        arms = pd.concat([arms.head(half), arms.tail(half)])
    height = 1.2 + 0.22 * (len(groups) + len(arms)) + 0.6
    figure = Figure(figsize=(7.5, height), layout="constrained")
    axes = figure.subplots(2, 1, height_ratios=[max(len(groups), 1) + 1, max(len(arms), 1) + 1], sharex=True)
    compared = str(table["compared_with"].iloc[0])
    for ax, part, label in ((axes[0], groups, "risk groups"), (axes[1], arms, "beneficiaries" + note)):
        y = np.arange(len(part))[::-1]
        colour = "tab:blue" if label == "risk groups" else "tab:gray"
        low, high = part["q05"].to_numpy(float), part["q95"].to_numpy(float)
        has_interval = np.isfinite(low) & np.isfinite(high)
        mean = part["mean"].to_numpy(float)
        if has_interval.any():
            ax.hlines(y[has_interval], low[has_interval], high[has_interval], color=colour, linewidth=2.5, alpha=0.6)
        ax.scatter(mean, y, color="black" if label == "risk groups" else colour, s=18, zorder=3)
        names = [
            str(name) if level != "beneficiary" else f"{name} ({group})"
            for name, group, level in zip(part["id"], part["risk_group"], part["level"])
        ]
        ax.set_yticks(y, names, fontsize=8)
        ax.set_ylim(-0.8, max(len(part), 1) - 0.2)
        ax.axvline(0.0, color="black", linewidth=0.6, linestyle=":")
        ax.set_title(label, fontsize=9, loc="left")
    axes[1].set_xlabel(
        f"value of {state!s} rather than {compared} (reward difference)\nbars: 90% credible interval", fontsize=9
    )
    figure.suptitle(title or "What the experts seem to value", fontsize=11)
    return figure


def _png(figure, dpi: int = 90) -> str:
    """A figure as a base64 ``data:`` URI."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


# ---------------------------------------------------------------------------------------------------
# the report


def write_report(
    path: str | os.PathLike,
    result,
    dataset,
    *,
    ppc=None,
    plan=None,
    current_rule_plan=None,
    overwrite: bool = False,
    title: str | None = None,
) -> tuple[Path, Path]:
    """Write the report: ``path`` (HTML) and, beside it, the same name with ``.csv`` (the numbers).

    Parameters
    ----------
    path : the HTML file; the CSV is ``path`` with its suffix replaced by ``.csv``
    result : FitResult
    dataset : RMABDataset the posterior was fitted on
    ppc : PPCResult, optional; adds the posterior predictive check section
    plan : CallPlan, optional (`bayes_rmab.workflow.planning.plan_calls`); adds next week's call list
    current_rule_plan : what the programme would do instead: a ``{risk group: calls}`` mapping (e.g.
        `current_rule_allocation`), or a CallPlan / DataFrame with ``risk_group`` and ``call`` columns
    overwrite : replace existing files; without it an existing HTML or CSV is a ``FileExistsError``
    title : the page title

    Returns
    -------
    (html_path, csv_path)
    """
    html_path = Path(path)
    csv_path = html_path.with_suffix(".csv")
    if html_path == csv_path:
        raise ValueError(f"the report path {str(html_path)!r} must not end in .csv; give the .html path")
    for target in (html_path, csv_path):
        if target.exists() and not overwrite:
            raise FileExistsError(f"{str(target)!r} already exists; pass overwrite=True (--force) to replace it")
    table = reward_differences(result, dataset)
    page = render_html(result, dataset, table, ppc=ppc, plan=plan, current_rule_plan=current_rule_plan, title=title)
    decided = verdict(result.problems, ppc)
    table = table.assign(verdict=decided.label, reasons=";".join(decided.codes))
    with atomic_path(csv_path, overwrite=overwrite) as temporary:
        table.to_csv(temporary, index=False)
    with atomic_path(html_path, overwrite=overwrite) as temporary:
        temporary.write_text(page, encoding="utf-8")
    return html_path, csv_path


def render_html(result, dataset, table, *, ppc=None, plan=None, current_rule_plan=None, title=None) -> str:
    """The report page as a string (see `write_report`)."""
    states = _state_names(dataset)
    point = bool(np.isnan(table["q05"].to_numpy(float)).all())
    posterior = result.idata.posterior
    temperature = posterior.attrs.get("temperature", "?")
    n_draws = int(posterior.sizes.get("chain", 1) * posterior.sizes.get("draw", 1))
    title = title or "What the programme's experts seem to value"
    top, lowest = states[-1], states[0]
    parts = [f"<h1>{_e(title)}</h1>"]
    parts.append(
        "<p class='meta'>"
        + _e(
            f"{dataset.problem.n_arms} beneficiaries, {dataset.trajectories.n_trajectories} expert trajectory(ies) of "
            f"{dataset.trajectories.horizon} weeks, {dataset.problem.budget} calls a week; fit: method "
            f"{result.method!r}, model {result.model!r}, {n_draws} posterior draw(s)"
        )
        + "</p>"
    )

    # 1. plain-language introduction
    parts.append("<h2>What this report is about</h2>")
    parts.append(
        "<p>Each week the programme can call only a few beneficiaries. Health experts showed, week by week, "
        "whom they would call. This report works backwards from those choices to <b>what the experts seem to "
        f"value</b>: how much it is worth to them that a beneficiary is <i>{_e(top)}</i> rather than "
        f"<i>{_e(lowest)}</i>. A larger number means the experts act as if keeping that beneficiary "
        f"{_e(top)} matters more, so calls go to them first.</p>"
        "<p>The numbers are on a relative scale: only comparisons between beneficiaries and groups mean "
        f"something, not the absolute size (the scale is fixed by the model's 'temperature', {_e(temperature)}, "
        "which says how consistently the experts are assumed to follow their own priorities). "
        + (
            "Each number comes with a <b>90% credible interval</b>: given the data and the model, there is a 90% "
            "chance the true value lies in it. Wide intervals mean the data say little.</p>"
            if not point
            else "This fit is a <b>single best estimate</b> (MAP): it comes without credible intervals, so it "
            "cannot say how sure it is. Refit with <code>--method nuts</code> to get intervals.</p>"
        )
    )

    # 2. diagnostics, early: whether to read on with confidence
    parts.append("<h2>Can this fit be trusted?</h2>")
    parts.append(_diagnostics_html(verdict(result.problems, ppc), result, point))

    # 3. reward differences per group and beneficiary
    parts.append("<h2>What the experts seem to value, by risk group</h2>")
    groups = table[table["level"].isin([ALL, "group"])]
    parts.append(_differences_table(groups, point, first_column="risk group"))
    group_rows = table[table["level"] == "group"]
    for state in group_rows["state"].unique():
        ranked = group_rows[group_rows["state"] == state].sort_values("mean", ascending=False)
        if len(ranked) >= 2:
            first, last = ranked.iloc[0], ranked.iloc[-1]
            parts.append(
                "<p>"
                + _e(
                    f"Being {state} rather than {lowest} is valued most for the {first['id']!s} group "
                    f"({_number(first['mean'])}) and least for the {last['id']!s} group ({_number(last['mean'])})."
                )
                + (" " + _e(_overlap_sentence(first, last)) if not point else "")
                + "</p>"
            )
    figure = forest_plot(table, title="What the experts seem to value")
    parts.append(f"<img alt='forest plot of reward differences' src='{_png(figure)}'>")
    parts.append(
        "<p class='note'>Forest plot: dots are best estimates, bars 90% credible intervals; the top panel shows "
        "risk groups (and the whole cohort), the bottom panel individual beneficiaries.</p>"
    )
    parts.append("<h2>Per beneficiary</h2>")
    arms = table[table["level"] == "beneficiary"].sort_values("mean", ascending=False)
    parts.append(
        "<details><summary>"
        + _e(f"All {dataset.problem.n_arms} beneficiaries, highest first (also in the CSV file)")
        + "</summary>"
        + _differences_table(arms, point, first_column="beneficiary", with_group=True)
        + "</details>"
    )

    sources = uncertainty_sources(result, dataset)
    if sources is not None:
        parts.append("<h2>Where the uncertainty comes from</h2>")
        parts.append(_sources_html(sources, lowest))

    # 4. posterior predictive check
    parts.append("<h2>Does the learned picture reproduce the experts' choices?</h2>")
    if ppc is None:
        parts.append("<p>No posterior predictive check was run for this report.</p>")
    else:
        parts.append(_ppc_html(ppc, states))

    # 5. planning
    parts.append("<h2>Who would be called next week</h2>")
    parts.append(_plan_html(plan, current_rule_plan, dataset))

    # 6. provenance
    parts.append("<h2>Where the data came from</h2>")
    provenance = {**{str(k): v for k, v in dataset.attrs.items()}}
    provenance.update({f"fit {k}": v for k, v in posterior.attrs.items()
                       if k not in ("bayes_rmab_problems", "bayes_rmab_problem_codes")})
    parts.append(
        "<details><summary>Provenance (dataset and fit settings)</summary><table>"
        + "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in provenance.items())
        + "</table></details>"
    )
    return _PAGE.replace("@TITLE@", _e(title)).replace("@STYLE@", _STYLE).replace("@BODY@", "\n".join(parts))


def _sources_html(sources: pd.DataFrame, lowest: str) -> str:
    """Plain words and a small table for `uncertainty_sources`."""
    overall = float(sources["share_from_call_logs"].mean())
    lines = [
        "<p>The intervals above include two kinds of not-knowing: how beneficiaries respond to a call, which the "
        "programme's call logs estimate from few calls each, and what the experts value, which their choices "
        "show only imperfectly. "
        + _e(f"About {100 * overall:.0f}% of the uncertainty comes from the call logs and "
             f"{100 * (1 - overall):.0f}% from the experts' choices. ")
        + ("More call logs would narrow the intervals most." if overall >= 0.5
           else "More expert trajectories would narrow the intervals most.")
        + "</p><table><tr><th>risk group</th><th>value of</th><th>from the call logs</th>"
        "<th>from the experts' choices</th></tr>"
    ]
    for row in sources.itertuples():
        lines.append(
            f"<tr><td>{_e(row.risk_group)}</td><td>{_e(f'{row.state} rather than {lowest}')}</td>"
            f"<td>{100 * row.share_from_call_logs:.0f}%</td><td>{100 * row.share_from_experts:.0f}%</td></tr>"
        )
    lines.append(
        "</table><p class='note'>Share of each beneficiary's posterior variance explained by their own transition "
        "probabilities (a linear regression across posterior draws), averaged over the group.</p>"
    )
    return "".join(lines)


def _diagnostics_html(decided, result, point: bool) -> str:
    """The verdict (`bayes_rmab.inference.diagnostics.verdict`: the fit's diagnostics and the model check), worded
    from the problems' codes; each problem's own sentence follows as the technical note."""
    problems = list(decided.problems)
    lines = []
    if problems:
        lines.append(
            "<p class='bad'><b>Not yet.</b> The checks found "
            + _e(f"{len(problems)} reason(s)")
            + " not to rely on these numbers as they stand:</p><ul>"
        )
        for problem in problems:
            lines.append(f"<li>{_e(plain_words(problem))}<br><span class='note'>technical: {_e(problem)}</span></li>")
        lines.append("</ul>")
    else:
        lines.append("<p class='good'><b>No warning signs.</b> The automatic checks found no problem with this fit.</p>")
    if point:
        lines.append(
            "<p>This is a point estimate (MAP): the single most likely set of values. It says nothing about "
            "how uncertain they are, and the checks for a sampler (do independent runs agree, are there enough "
            "draws) do not apply. Treat small differences between groups or beneficiaries with caution.</p>"
        )
    elif result.method == "vi":
        lines.append(
            "<p>This fit uses a fast approximation (variational inference), which tends to make intervals "
            "too narrow; for decisions, confirm with <code>--method nuts</code>.</p>"
        )
    lines.append(
        "<p class='note'>The checks cannot tell whether the experts' trajectories represent what the programme "
        "wants, or whether the model's assumptions fit the programme; the section below checks the second in part.</p>"
    )
    return "".join(lines)


def _overlap_sentence(first, last) -> str:
    if first["q05"] > last["q95"]:
        return "Their 90% credible intervals do not overlap: the data clearly separate the two groups."
    return "Their 90% credible intervals overlap: the data do not clearly separate the two groups."


def _differences_table(rows: pd.DataFrame, point: bool, *, first_column: str, with_group: bool = False) -> str:
    head = [first_column] + (["risk group"] if with_group else []) + ["state", "compared with", "estimate"]
    head += [] if point else ["90% credible interval"]
    body = []
    for _, row in rows.iterrows():
        cells = [row["id"]] + ([row["risk_group"]] if with_group else []) + [row["state"], row["compared_with"]]
        cells.append(_number(row["mean"]))
        if not point:
            cells.append(f"{_number(row['q05'])} to {_number(row['q95'])}")
        body.append("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in cells) + "</tr>")
    return (
        "<table><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>" + "".join(body) + "</table>"
    )


def _ppc_html(ppc, states) -> str:
    rates = ppc.rates
    flagged = ppc.flagged()
    parts = [
        "<p>A check of the model against the data it learned from: with the learned values, how often would an "
        "expert call a beneficiary in each situation? If the learned picture is right, the experts' actual "
        "call rates (black dots) fall inside the ranges the model predicts (blue bars, 90%).</p>"
    ]
    if flagged.empty:
        parts.append("<p class='good'>Every checked call rate lies within what the model predicts.</p>")
    else:
        parts.append(
            "<p class='bad'>"
            + _e(
                f"{len(flagged)} of {len(ppc.table)} checked numbers lie outside what the model predicts "
                "(about 1 in 20 would by chance): "
            )
            + _e("; ".join(_ppc_row_words(row) for _, row in flagged.iterrows()))
            + ".</p>"
        )
    head = ["risk group", "state", "decisions", "observed call rate", "predicted", "90% range", "p-value"]
    body = []
    for _, row in rates.iterrows():
        cells = [row["group"], row["state"], int(row["decisions"]), _number(row["observed"]),
                 _number(row["predictive_mean"]), f"{_number(row['q05'])} to {_number(row['q95'])}",
                 _number(row["p_value"])]
        body.append("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in cells) + "</tr>")
    parts.append("<table><tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr>" + "".join(body) + "</table>")
    over = ppc.table[ppc.table["check"] == "steps over budget"]
    if len(over):
        row = over.iloc[0]
        parts.append(
            "<p class='note'>"
            + _e(
                f"Weeks with more calls than the budget: observed {_number(row['observed'])}, the model predicts "
                f"{_number(row['predictive_mean'])} (the model treats each call as a separate yes/no choice, so it "
                "sometimes exceeds the budget; the plan below never does)."
            )
            + "</p>"
        )
    parts.append(f"<img alt='posterior predictive check' src='{_png(ppc.plot())}'>")
    return "".join(parts)


def _ppc_row_words(row) -> str:
    where = ", ".join(str(row[k]) for k in ("group", "state") if not pd.isna(row[k]))
    if not pd.isna(row["time"]):
        where += f", week {int(row['time']) + 1}"
    return f"{row['check']} ({where}): observed {_number(row['observed'])}, predicted {_number(row['q05'])} to {_number(row['q95'])}"


def _plan_html(plan, current_rule_plan, dataset) -> str:
    if plan is None:
        return "<p>No call plan was made for this report.</p>"
    table = plan.table
    called = table[table["call"].astype(bool)]
    budget = int(len(called))
    learned = Counter(str(g) for g in called["risk_group"])
    group_names = group_order(_groups(dataset))
    parts = [
        "<p>"
        + _e(
            f"Using the learned values, the {budget} beneficiaries to call next week are those whose call is worth "
            "most given their current state. Each one's 'chance of being among the calls' is the share of the "
            "plausible value sets (posterior draws) in which they would be called."
        )
        + "</p>"
    ]
    current = _current_counts(current_rule_plan)
    head = ["risk group", "calls with learned priorities"]
    if current is not None:
        head += ["calls under the current rule", "change"]
    body = []
    for group in group_names:
        cells = [group, learned.get(group, 0)]
        if current is not None:
            before = current.get(group, 0.0)
            cells += [_count(before), _signed(learned.get(group, 0) - before)]
        body.append("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in cells) + "</tr>")
    parts.append("<table><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>" + "".join(body) + "</table>")
    if current is None:
        parts.append("<p>No current rule was given, so no comparison is made.</p>")
    else:
        moves = _moves(current, learned, group_names)
        if moves["moved"] < 0.5:
            parts.append("<p><b>The learned priorities call about the same groups as the current rule.</b></p>")
        else:
            parts.append(
                "<p><b>"
                + _e(
                    f"Compared with the programme's current rule, about {_count(moves['moved'])} of next week's "
                    f"{budget} calls would move: " + "; ".join(moves["sentences"]) + "."
                )
                + "</b></p>"
            )
        parts.append(
            "<p class='note'>The current rule's numbers are the expected calls per group if the programme kept "
            "calling as in its logs, given each beneficiary's current state; they need not be whole numbers.</p>"
        )
    head = ["beneficiary", "risk group", "current state", "chance of being among the calls", "priority (index) estimate"]
    body = []
    states = _state_names(dataset)
    for _, row in called.iterrows():
        state = int(row["state"])
        cells = [row["id"], row["risk_group"], states[state] if 0 <= state < len(states) else state,
                 f"{100 * float(row['probability_in_top_k']):.0f}%", _number(row["index_mean"])]
        body.append("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in cells) + "</tr>")
    parts.append(
        "<details><summary>" + _e(f"The {budget} beneficiaries to call") + "</summary><table><tr>"
        + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>" + "".join(body) + "</table></details>"
    )
    return "".join(parts)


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


def _moves(current: Mapping[str, float], learned: Mapping[str, int], groups) -> dict[str, Any]:
    """How many calls move, and from which groups to which, in words."""
    change = {g: learned.get(g, 0) - current.get(g, 0.0) for g in groups}
    gain = {g: c for g, c in change.items() if c >= 0.5}
    loss = {g: -c for g, c in change.items() if c <= -0.5}
    sentences = [f"{_count(v)} fewer to the {g} group" for g, v in sorted(loss.items(), key=lambda x: -x[1])]
    sentences += [f"{_count(v)} more to the {g} group" for g, v in sorted(gain.items(), key=lambda x: -x[1])]
    return {"moved": sum(c for c in change.values() if c > 0), "sentences": sentences, "change": change}


# ---------------------------------------------------------------------------------------------------
# small helpers


def _is_point_estimate(result, draws) -> bool:
    return result.method == "map" or draws.shape[0] < 2


def _arm_ids(dataset) -> list[str]:
    n = dataset.problem.n_arms
    return [str(a) for a in dataset.arm_ids] if dataset.arm_ids is not None else [str(i) for i in range(n)]


def _groups(dataset) -> np.ndarray:
    n = dataset.problem.n_arms
    return np.asarray(dataset.risk_groups).astype(str) if dataset.risk_groups is not None else np.full(n, ALL)


def _state_names(dataset) -> list[str]:
    m = dataset.problem.n_states
    return [str(s) for s in dataset.state_names] if dataset.state_names is not None else [f"state {s}" for s in range(m)]


def _number(value) -> str:
    value = float(value)
    return "n/a" if not math.isfinite(value) else f"{value:.3g}"


def _count(value) -> str:
    value = float(value)
    return f"{value:.0f}" if abs(value - round(value)) < 1e-9 else f"{value:.1f}"


def _signed(value) -> str:
    text = _count(abs(value))
    return "0" if text in ("0", "0.0") else ("+" if value > 0 else "−") + text


def _e(value) -> str:
    if isinstance(value, (dict, list)):
        value = json.dumps(value)
    return html.escape(str(value), quote=True)


_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 60em; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.45; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 1.8em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
img { max-width: 100%; display: block; margin: 0.8em 0; }
.meta, .note { color: #555; font-size: 0.9em; }
.good { color: #1a6b1a; } .bad { color: #a31515; }
details summary { cursor: pointer; margin: 0.5em 0; }
"""

_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>@TITLE@</title>
<style>@STYLE@</style>
</head>
<body>
@BODY@
<p class="note">Made by bayes-rmab.</p>
</body>
</html>
"""
