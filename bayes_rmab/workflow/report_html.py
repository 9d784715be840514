"""The report's page: `ReportNumbers` (`bayes_rmab.workflow.report`) as self-contained HTML, its plots,
and `write_report`, which writes the page and the CSV of its numbers.

Nothing is computed here beyond formatting.  The plots are sized to stay readable when the page
shrinks them to a phone's width; the page has no external assets and no fixed width (see
`bayes_rmab.workflow.report` for what it shows).
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
from pathlib import Path

import numpy as np
import pandas as pd

from bayes_rmab.core.csv_files import write_csv
from bayes_rmab.core.files import atomic_path
from bayes_rmab.inference.diagnostics import Verdict, plain_words
from bayes_rmab.workflow.report import (
    ALL, ModelCheck, Overview, PlanComparison, ReportNumbers, report_numbers, report_table,
)

__all__ = ["PAGE_BENEFICIARIES", "PAGE_CALLS", "forest_plot", "model_check_plot", "render_html", "write_report"]

# ---------------------------------------------------------------------------------------------------
# plots: sized to stay readable when the page shrinks them to a phone's width (about 390 px)

# beneficiaries shown by name in the forest plot: all of them up to this many, else the top and bottom half of it
# (few enough rows that the figure stays readable at phone width)
_FOREST_ARMS = 20
# beneficiaries listed on the page: all of them up to this many, else the highest and lowest half of it each
# (every one is in the CSV); calls listed in the plan's section, at most (the most certain first)
PAGE_BENEFICIARIES = 200
PAGE_CALLS = 200
_FIGURE_WIDTH = 5.0  # inches; shown at most 36em (576 px) wide, so text is never enlarged past its size
_FONT = 11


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
    arms = rows[rows["level"] == "beneficiary"].sort_values("mean", ascending=False, kind="stable")
    note = ""
    if len(arms) > _FOREST_ARMS:
        half = _FOREST_ARMS // 2
        note = f": top and bottom {half} of {len(arms)}"
        arms = pd.concat([arms.head(half), arms.tail(half)])
    height = 1.6 + 0.26 * (len(groups) + len(arms)) + 0.9
    figure = Figure(figsize=(_FIGURE_WIDTH, height), layout="constrained")
    axes = figure.subplots(2, 1, height_ratios=[max(len(groups), 1) + 1, max(len(arms), 1) + 1], sharex=True)
    compared = str(table["compared_with"].iloc[0])
    for ax, part, label in ((axes[0], groups, "risk groups"), (axes[1], arms, "beneficiaries" + note)):
        y = np.arange(len(part))[::-1]
        colour = "tab:blue" if label == "risk groups" else "tab:gray"
        low, high = part["q05"].to_numpy(float), part["q95"].to_numpy(float)
        has_interval = np.isfinite(low) & np.isfinite(high)
        mean = part["mean"].to_numpy(float)
        if has_interval.any():
            ax.hlines(y[has_interval], low[has_interval], high[has_interval], color=colour, linewidth=3, alpha=0.6)
        ax.scatter(mean, y, color="black" if label == "risk groups" else colour, s=22, zorder=3)
        names = [
            str(name) if level != "beneficiary" else f"{name} ({group})"
            for name, group, level in zip(part["id"], part["risk_group"], part["level"])
        ]
        ax.set_yticks(y, names, fontsize=_FONT - 1)
        ax.tick_params(axis="x", labelsize=_FONT - 1)
        ax.set_ylim(-0.8, max(len(part), 1) - 0.2)
        ax.axvline(0.0, color="black", linewidth=0.6, linestyle=":")
        ax.set_title(label, fontsize=_FONT, loc="left")
    axes[1].set_xlabel(f"value of {state!s} rather than {compared}\nbars: 90% credible interval", fontsize=_FONT)
    figure.suptitle(title or "What the experts seem to value", fontsize=_FONT + 1)
    return figure


def model_check_plot(check: ModelCheck):
    """The share called in each (risk group, state): observed (dots; red outside the range) over the
    predicted range (bars) and the predicted mean (ticks).  One row per number, so labels never
    overlap; the axis spans the data, not 0 to 1 (a range that runs past it is labelled with its end).
    Returns a matplotlib ``Figure``."""
    from matplotlib.figure import Figure

    rows = check.rates
    pooled_only = bool((rows["risk_group"] == ALL).all())
    labels = [str(s) if pooled_only else f"{g}, {s}" for g, s in zip(rows["risk_group"], rows["state"])]
    y = np.arange(len(rows))[::-1]
    figure = Figure(figsize=(_FIGURE_WIDTH, 1.9 + 0.3 * len(rows)), layout="constrained")
    ax = figure.add_subplot()
    low, high = rows["low"].to_numpy(float), rows["high"].to_numpy(float)
    observed = rows["observed"].to_numpy(float)
    shown = np.isfinite(low) & np.isfinite(high)
    ax.hlines(y[shown], low[shown], high[shown], color="tab:blue", linewidth=7, alpha=0.35,
              label=f"predicted range ({100 * (1 - check.level):.0f}%)")
    ax.scatter(rows["predicted"].to_numpy(float), y, marker="|", s=120, color="tab:blue", label="predicted")
    outside = (rows["position"].isin(["above", "below"])).to_numpy()
    ax.scatter(observed[~outside], y[~outside], color="black", s=24, zorder=3, label="observed")
    if outside.any():
        ax.scatter(observed[outside], y[outside], color="tab:red", s=30, zorder=3, label="observed, outside")
    right = _check_axis_end(observed, rows["predicted"].to_numpy(float), high)
    ax.set_xlim(0.0, right)
    for row in np.flatnonzero(shown & (high > right)):  # a range from few decisions runs off the axis: say where to
        ax.annotate(f"to {high[row]:.2g}", (right, y[row]), xytext=(-2, 4), textcoords="offset points", ha="right",
                    va="bottom", fontsize=_FONT - 3, color="tab:blue")
    ax.set_yticks(y, labels, fontsize=_FONT - 1)
    ax.tick_params(axis="x", labelsize=_FONT - 1)
    ax.set_ylim(-0.8, len(rows) - 0.2)
    ax.set_xlabel("share of beneficiary-weeks called", fontsize=_FONT)
    figure.suptitle("Share called: the experts and the model", fontsize=_FONT + 1)
    figure.legend(loc="outside lower center", ncols=2, fontsize=_FONT - 2, frameon=False)
    return figure


def _check_axis_end(observed, predicted, high) -> float:
    """Where the share-called axis ends: past the observed and predicted values and every range that
    stays within twice them, so that a range from a handful of decisions (up to 1) does not squash
    the rest; at most 1."""
    values = np.concatenate([observed, predicted])
    values = values[np.isfinite(values)]
    centre = float(values.max()) if values.size else 0.0
    if centre <= 0:
        return 1.0
    within = high[np.isfinite(high) & (high <= 2 * centre)]
    return min(1.0, 1.15 * max(centre, float(within.max()) if within.size else centre))


def _png(figure, dpi: int = 150) -> str:
    """A figure as a base64 ``data:`` URI (150 dpi: sharp on a phone's dense screen)."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


# ---------------------------------------------------------------------------------------------------
# rendering: ReportNumbers -> HTML, no computation beyond formatting


def render_html(numbers: ReportNumbers, *, title: str | None = None) -> str:
    """The report page as a string (see `write_report`)."""
    overview = numbers.overview
    point = overview.point_estimate
    states = overview.state_names
    title = title or "What the programme's experts seem to value"
    top, lowest = states[-1], states[0]
    temperature = "unknown" if overview.temperature is None else f"{overview.temperature:g}"
    parts = [f"<h1>{_e(title)}</h1>"]
    parts.append(
        "<p class='meta'>"
        + _e(
            f"{_plural(overview.n_arms, 'beneficiary', 'beneficiaries')}, "
            f"{_plural(overview.n_trajectories, 'expert trajectory', 'expert trajectories')} of "
            f"{_plural(overview.horizon, 'week')}, {_plural(overview.budget, 'call')} a week; fit: "
            f"{_METHOD_WORDS.get(overview.method, overview.method)}, model {overview.model!r}, "
            f"{_plural(overview.n_draws, 'posterior draw')}"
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
    parts.append(_verdict_html(numbers.verdict, overview))

    # 3. reward differences per group and beneficiary
    parts.append("<h2>What the experts seem to value, by risk group</h2>")
    differences = numbers.differences
    parts.append(_differences_table(differences[differences["level"].isin([ALL, "group"])], point,
                                    first_column="risk group"))
    for row in numbers.contrasts.itertuples():
        sentence = (f"Being {row.state} rather than {lowest} is valued most for the {row.highest} group "
                    f"({_number(row.highest_mean)}) and least for the {row.lowest} group ({_number(row.lowest_mean)}).")
        if row.separated is not None:
            sentence += (" Their 90% credible intervals do not overlap: the data clearly separate the two groups."
                         if row.separated else
                         " Their 90% credible intervals overlap: the data do not clearly separate the two groups.")
        parts.append(f"<p>{_e(sentence)}</p>")
    figure = forest_plot(differences, title="What the experts seem to value")
    parts.append(_figure(figure, "forest plot of reward differences"))
    parts.append(
        "<p class='note'>Forest plot: dots are best estimates, bars 90% credible intervals; the top panel shows "
        "risk groups (and the whole cohort), the bottom panel individual beneficiaries.</p>"
    )
    parts.append("<h2>Per beneficiary</h2>")
    arms = differences[differences["level"] == "beneficiary"].sort_values("mean", ascending=False, kind="stable")
    parts.append(_beneficiaries_html(arms, point, overview.n_arms))

    if numbers.uncertainty is not None:
        parts.append("<h2>Where the uncertainty comes from</h2>")
        parts.append(_transitions_html(numbers))
        parts.append(_sources_html(numbers.uncertainty, lowest))

    # 4. posterior predictive check
    parts.append("<h2>Does the learned picture reproduce the experts' choices?</h2>")
    if numbers.check is None:
        parts.append("<p>No posterior predictive check was run for this report.</p>")
    else:
        parts.append(_check_html(numbers.check))

    # 5. planning
    parts.append("<h2>Who would be called next week</h2>")
    parts.append(_plan_html(numbers.plan))
    if numbers.reviews is not None and len(numbers.reviews):
        parts.append("<h2>What to ask the experts next</h2>")
        parts.append("<p>The decisions whose review would teach the fit most (the plausible reward settings disagree "
                     "most on what the experts would do there). <code>bayes-rmab review-next</code> writes the whole "
                     "form; <code>bayes-rmab add-reviews</code> reads the answers back for the next fit.</p>")
        rows = numbers.reviews
        parts.append(_table(["beneficiary", "risk group", "week", "state", "why"],
                            [[row["id"], row["risk_group"], row["week"], row["state"], row["why"]]
                             for _, row in rows.iterrows()]))

    # 6. provenance
    parts.append("<h2>Where the data came from</h2>")
    sections = []
    for source, heading in (("dataset", "The dataset"), ("fit", "The fit")):
        rows = numbers.provenance[numbers.provenance["source"] == source]
        if len(rows):
            # two narrow columns, and setting names that can wrap: it reads on a phone without scrolling
            sections.append(f"<h3>{heading}</h3>" + _table(
                ["setting", "value"], [[name.replace("_", " "), value] for name, value in zip(rows["setting"],
                                                                                               rows["value"])]))
    parts.append("<details><summary>Provenance (dataset and fit settings)</summary>" + "".join(sections)
                 + "</details>")
    return _PAGE.replace("@TITLE@", _e(title)).replace("@STYLE@", _STYLE).replace("@BODY@", "\n".join(parts))


_METHOD_WORDS = {"map": "MAP (a single best estimate)", "vi": "VI (an approximation)", "nuts": "NUTS (a sampler)"}


def _verdict_html(decided: Verdict, overview: Overview) -> str:
    """The verdict, worded from the problems' codes (`plain_words`); each problem's own sentence follows as
    the technical note."""
    problems = list(decided.problems)
    lines = []
    if problems:
        lines.append(
            "<p class='bad'><b>Not yet.</b> The checks found "
            + _e(_plural(len(problems), "reason"))
            + " not to rely on these numbers as they stand:</p><ul>"
        )
        for problem in problems:
            lines.append(f"<li>{_e(plain_words(problem))}<br><span class='note'>technical: {_e(problem)}</span></li>")
        lines.append("</ul>")
    else:
        lines.append("<p class='good'><b>No warning signs.</b> The automatic checks found no problem with this fit.</p>")
    if overview.point_estimate:
        lines.append(
            "<p>This is a point estimate (MAP): the single most likely set of values. It says nothing about "
            "how uncertain they are, and the checks for a sampler (do independent runs agree, are there enough "
            "draws) do not apply. Treat small differences between groups or beneficiaries with caution.</p>"
        )
    elif overview.method == "vi":
        lines.append(
            "<p>This fit uses a fast approximation (variational inference), which tends to make intervals "
            "too narrow; for decisions, confirm with <code>--method nuts</code>.</p>"
        )
    lines.append(
        "<p class='note'>The checks cannot tell whether the experts' trajectories represent what the programme "
        "wants, or whether the model's assumptions fit the programme; the section below checks the second in part.</p>"
    )
    return "".join(lines)


def _transitions_html(numbers) -> str:
    """How the fit treated what a call does, in words, and where the call logs contradict it."""
    overview = numbers.overview
    how = {
        "hierarchical": "Each beneficiary's response to a call is estimated from their own logged weeks, pooled "
                        "with the others in their risk group; how each group responds, and how much its "
                        "beneficiaries differ, are themselves uncertain and included.",
        "joint": "Each beneficiary's response to a call is estimated from their own logged weeks, pooled with "
                 "their risk group's, whose own response is taken as known (which makes the intervals narrower "
                 "than the logs allow when a group has few calls).",
        "cut": "Each beneficiary's response to a call is drawn from what the call logs alone say, and the values "
               "are learnt for each draw.",
    }.get(overview.transition_mode, "")
    assumption = (" The model assumes that a call never makes a beneficiary less likely to become more engaged."
                  if overview.calls_help else "")
    hurt = [p for p in numbers.verdict.problems if p.code == "calls_hurt"]
    contradicted = "".join(f"<p class='bad'>{_e(str(p))}.</p>" for p in hurt)
    return f"<p>{_e(how + assumption)}</p>" + contradicted if how or assumption else contradicted


def _sources_html(sources: pd.DataFrame, lowest: str) -> str:
    """Plain words and a small table for `uncertainty_sources`."""
    overall = float(sources["share_from_call_logs"].mean())
    intro = (
        "<p>The intervals above include two kinds of not-knowing: how beneficiaries respond to a call, which the "
        "programme's call logs estimate from few calls each, and what the experts value, which their choices "
        "show only imperfectly. "
        + _e(f"About {100 * overall:.0f}% of the uncertainty comes from the call logs and "
             f"{100 * (1 - overall):.0f}% from the experts' choices. ")
        + ("More call logs would narrow the intervals most." if overall >= 0.5
           else "More expert trajectories would narrow the intervals most.")
        + "</p>"
    )
    rows = [[row.risk_group, f"{row.state} rather than {lowest}", f"{100 * row.share_from_call_logs:.0f}%",
             f"{100 * row.share_from_experts:.0f}%"] for row in sources.itertuples()]
    return (
        intro
        + _table(["risk group", "value of", "from the call logs", "from the experts' choices"], rows)
        + "<p class='note'>Share of each beneficiary's posterior variance explained by their own transition "
        "probabilities (a linear regression across posterior draws), averaged over the group.</p>"
    )


_POSITION_WORDS = {"inside": "inside the range", "above": "above the range", "below": "below the range",
                   "no decisions": "no decisions to check"}


def _check_html(check: ModelCheck) -> str:
    share = f"{100 * (1 - check.level):.0f}%"
    parts = [
        "<p>A check of the model against the data it learned from (a posterior predictive check): with the "
        "learned values, how often would an "
        "expert call a beneficiary in each situation? If the learned picture is right, the share of beneficiaries "
        "the experts actually called (black dots) falls inside the range the model predicts (blue bars: where "
        f"the middle {share} of {check.simulations} simulated experts fall).</p>"
    ]
    if check.flagged.empty:
        parts.append("<p class='good'>Every checked number lies within what the model predicts.</p>")
    else:
        chance = check.level * check.checked
        parts.append(
            "<p class='bad'>"
            + _e(
                f"{len(check.flagged)} of {check.checked} checked numbers {'lies' if len(check.flagged) == 1 else 'lie'} "
                "outside what the model predicts "
                f"(about {chance:.1f} would by chance): "
            )
            + _e("; ".join(_flagged_words(row) for row in check.flagged.itertuples()))
            + ".</p>"
        )
    # five columns, group and state in one: the table fits a phone without scrolling
    rows = [
        [f"{row.risk_group}, {row.state}", row.decisions, _number(row.observed),
         f"{_number(row.predicted)} ({_range(row.low, row.high)})", _POSITION_WORDS[row.position]]
        for row in check.rates.itertuples()
    ]
    parts.append(_table(["risk group, state", "decisions", "share called", f"predicted (range, {share})",
                         "the experts' share is"], rows))
    if check.over_budget is not None:
        observed, predicted = check.over_budget
        parts.append(
            "<p class='note'>"
            + _e(
                f"Weeks with more calls than the budget: observed {_number(observed)}, the model predicts "
                f"{_number(predicted)} (the model treats each call as a separate yes/no choice, so it "
                "sometimes exceeds the budget; the plan below never does).  This number describes that "
                "simplification, not the learned values, and is not counted in the verdict."
            )
            + "</p>"
        )
    parts.append(_figure(model_check_plot(check), "predictive check: share called, observed and predicted"))
    return "".join(parts)


def _flagged_words(row) -> str:
    where = ", ".join(str(v) for v in (row.risk_group, row.state) if not pd.isna(v) and str(v) not in ("", ALL))
    if not pd.isna(row.week):
        where = ", ".join(filter(None, (where, f"week {int(row.week)}")))
    where = f" ({where})" if where else ""
    return f"{row.check}{where}: observed {_number(row.observed)}, predicted {_range(row.low, row.high)}"


def _plan_html(plan: PlanComparison | None) -> str:
    if plan is None:
        return "<p>No call plan was made for this report.</p>"
    parts = [
        "<p>"
        + _e(
            f"Using the learned values, the {plan.budget} beneficiaries to call next week are those whose call is "
            "worth most given their current state. Each one's 'chance of being among the calls' is the share of "
            "the plausible value sets (posterior draws) in which they would be called."
        )
        + "</p>"
    ]
    with_current = plan.moved is not None
    head = ["risk group", "calls with learned priorities"] + (["calls under the current rule", "change"]
                                                              if with_current else [])
    rows = [
        [row.risk_group, int(row.learned)] + ([_count(row.current), _signed(row.change)] if with_current else [])
        for row in plan.groups.itertuples()
    ]
    parts.append(_table(head, rows))
    if not with_current:
        parts.append("<p>No current rule was given, so no comparison is made.</p>")
    else:
        if plan.moved < 0.5:
            parts.append("<p><b>The learned priorities call about the same groups as the current rule.</b></p>")
        else:
            sentences = [f"{_count(abs(row.change))} {'fewer' if row.change < 0 else 'more'} to the {row.risk_group} "
                         "group" for row in plan.moves.itertuples()]
            parts.append(
                "<p><b>"
                + _e(
                    f"Compared with the programme's current rule, about {_count(plan.moved)} of next week's "
                    f"{plan.budget} calls would move: " + "; ".join(sentences) + "."
                )
                + "</b></p>"
            )
        parts.append(
            "<p class='note'>The current rule's numbers are the expected calls per group if the programme kept "
            "calling as in its logs, given each beneficiary's current state; they need not be whole numbers.</p>"
        )
    shown = plan.called.head(PAGE_CALLS)
    rows = [[row.id, row.risk_group, row.state, f"{100 * row.probability:.0f}%", _number(row.index_mean)]
            for row in shown.itertuples()]
    if len(shown) < len(plan.called):
        summary = (f"The {len(shown)} of the {plan.budget} beneficiaries to call most certain to be among the "
                   "calls (all of them: bayes-rmab plan, a CSV file)")
    else:
        summary = f"The {plan.budget} beneficiaries to call"
    parts.append(
        "<details><summary>" + _e(summary) + "</summary>"
        + _table(["beneficiary", "risk group", "current state", "chance of being among the calls",
                  "priority (index) estimate"], rows)
        + "</details>"
    )
    return "".join(parts)


def _beneficiaries_html(arms: pd.DataFrame, point: bool, n_arms: int) -> str:
    """Every beneficiary up to `PAGE_BENEFICIARIES` of them; above, the highest and lowest half of that
    many, and where the rest are (the CSV file): a page one reads, not a table of 100,000 rows."""
    every = _plural(n_arms, "beneficiary", "beneficiaries")
    if len(arms) <= PAGE_BENEFICIARIES:
        return ("<details><summary>" + _e(f"All {every}, highest first (also in the CSV file)") + "</summary>"
                + _differences_table(arms, point, first_column="beneficiary", with_group=True, compact=True)
                + "</details>")
    half = PAGE_BENEFICIARIES // 2
    return (
        "<p>" + _e(f"Of the {every}, the {half} valued highest and the {half} valued lowest are listed here; "
                   f"all {n_arms:,} are in the CSV file beside this page (rows with level 'beneficiary'), "
                   "to sort or search in a spreadsheet.") + "</p>"
        + "<details><summary>" + _e(f"The {half} highest") + "</summary>"
        + _differences_table(arms.head(half), point, first_column="beneficiary", with_group=True, compact=True)
        + "</details><details><summary>" + _e(f"The {half} lowest") + "</summary>"
        + _differences_table(arms.tail(half), point, first_column="beneficiary", with_group=True, compact=True)
        + "</details>"
    )


def _differences_table(rows: pd.DataFrame, point: bool, *, first_column: str, with_group: bool = False,
                       compact: bool = False) -> str:
    """``compact``: one state compared (two states), named above the table instead of on every row, so
    the long per-beneficiary table fits a phone."""
    compact = compact and rows["state"].nunique() == 1 and len(rows) > 0
    states = [] if compact else ["state", "compared with"]
    head = [first_column] + (["risk group"] if with_group else []) + states + ["estimate"]
    head += [] if point else ["90% credible interval"]
    body = []
    for row in rows.itertuples():
        cells = [row.id] + ([row.risk_group] if with_group else [])
        cells += [] if compact else [row.state, row.compared_with]
        cells.append(_number(row.mean))
        if not point:
            cells.append(_range(row.q05, row.q95))
        body.append(cells)
    caption = ""
    if compact:
        first = rows.iloc[0]
        caption = f"<p class='note'>{_e(f'Value of {first.state} rather than {first.compared_with}.')}</p>"
    return caption + _table(head, body)


def _table(head, rows) -> str:
    """An escaped table inside a box that scrolls sideways when the screen is narrower than the table."""
    return (
        "<div class='scroll'><table><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>"
        + "".join("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in cells) + "</tr>" for cells in rows)
        + "</table></div>"
    )


def _figure(figure, alt: str) -> str:
    return f"<img class='figure' alt='{_e(alt)}' src='{_png(figure)}'>"


def _plural(count: int, one: str, many: str | None = None) -> str:
    return f"{count} {one if count == 1 else (many or one + 's')}"


def _number(value) -> str:
    value = float(value)
    return "n/a" if not math.isfinite(value) else f"{value:.3g}"


def _range(low, high) -> str:
    return f"{_number(low)} to {_number(high)}"


def _count(value) -> str:
    value = float(value)
    return f"{value:.0f}" if abs(value - round(value)) < 1e-9 else f"{value:.1f}"


def _signed(value) -> str:
    text = _count(abs(value))
    return "0" if text in ("0", "0.0") else ("+" if value > 0 else "−") + text


def _e(value) -> str:
    return html.escape(str(value), quote=True)


# No width in the page is fixed: the body is at most 60em and shrinks with the screen, tables scroll
# inside their own box, figures shrink to the box (and are never enlarged past 36em).
_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 60em; margin: 1.5em auto;
       padding: 0 0.8em; color: #222; line-height: 1.45; overflow-wrap: break-word; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 1.8em; border-bottom: 1px solid #ddd; }
.scroll { max-width: 100%; overflow-x: auto; margin: 0.8em 0;
          /* a shadow at an edge while more of the table lies beyond it */
          background: linear-gradient(to right, #fff 30%, rgba(255,255,255,0)),
                      linear-gradient(to left, #fff 30%, rgba(255,255,255,0)) 100% 0,
                      radial-gradient(farthest-side at 0 50%, rgba(0,0,0,.18), transparent),
                      radial-gradient(farthest-side at 100% 50%, rgba(0,0,0,.18), transparent) 100% 0;
          background-repeat: no-repeat; background-size: 2.5em 100%, 2.5em 100%, 0.9em 100%, 0.9em 100%;
          background-attachment: local, local, scroll, scroll; }
table { border-collapse: collapse; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
h3 { font-size: 1.05em; margin: 1em 0 0.3em; }
img { max-width: 100%; height: auto; display: block; margin: 0.8em 0; }
img.figure { width: 100%; max-width: 36em; }
.meta, .note { color: #555; font-size: 0.9em; }
.note { overflow-wrap: anywhere; }
.good { color: #1a6b1a; } .bad { color: #a31515; }
details summary { cursor: pointer; margin: 0.5em 0; }
@media (max-width: 30em) {
  body { margin: 0.8em auto; padding: 0 0.6em; }
  h1 { font-size: 1.35em; } h2 { font-size: 1.12em; }
  table { font-size: 0.85em; } th, td { padding: 0.2em 0.4em; }
}
"""

_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>@TITLE@</title>
<style>@STYLE@</style>
</head>
<body>
@BODY@
<p class="note">Made by bayes-rmab.</p>
</body>
</html>
"""


# ---------------------------------------------------------------------------------------------------
# the files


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
    reviews=None,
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
        `bayes_rmab.workflow.pipeline.current_rule_plan`), or a CallPlan / DataFrame with ``risk_group`` and ``call`` columns
    overwrite : replace existing files; without it an existing HTML or CSV is a ``FileExistsError``
    title : the page title
    reviews : DataFrame, optional: the first rows of a review form (`bayes_rmab.workflow.review.next_reviews`);
        adds "What to ask the experts next"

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
    numbers = report_numbers(result, dataset, ppc=ppc, plan=plan, current_rule_plan=current_rule_plan, reviews=reviews)
    page = render_html(numbers, title=title)
    table = report_table(numbers)
    write_csv(csv_path, list(table.columns), table.itertuples(index=False, name=None), overwrite=overwrite,
              float_format="%.7g")
    with atomic_path(html_path, overwrite=overwrite) as temporary:
        temporary.write_text(page, encoding="utf-8")
    return html_path, csv_path
