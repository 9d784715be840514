"""Ask the experts where it matters: the review form, and the answers read back into the dataset.

The loop: fit, `next_reviews` (``bayes-rmab review-next``) writes a form of the decisions whose answers
would teach the posterior most (`bayes_rmab.inference.design`), the experts fill in its ``called``
column, `add_reviews` (``bayes-rmab add-reviews``) appends the answers to the dataset, and the next fit
uses them.

Candidates are the decisions of the dataset's own trajectories, at their states (the logged weeks, for
the experts' edit of the logs), that no earlier round has asked and, when those trajectories are a
partial review, that the experts have not reviewed yet (`review_candidates`).  The answers become new trajectories,
one per original trajectory asked about, repeating its states, with only the answered decisions
reviewed (`bayes_rmab.core.problem.Trajectories.observed`): a question left blank is unknown, never
"not called".  The dataset attribute ``review_sources`` lists, for each such trajectory, its original.

The form (`ReviewForm.to_csv`, through `bayes_rmab.core.csv_files.write_csv`) has one row per question,
in the order asked: ``id``, ``risk_group``, ``week`` (the logged week, empty when unknown), ``state`` (in
words), ``called`` (empty: for the experts, 1 called or 0 not called), ``why`` (in plain words),
``trajectory`` and ``step`` (where the decision sits in the dataset; `add_reviews` reads these).
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from bayes_rmab.core.csv_files import read_cell, write_csv
from bayes_rmab.core.data import RMABDataset
from bayes_rmab.core.likelihood import expert_data
from bayes_rmab.core.problem import Trajectories
from bayes_rmab.inference.design import Design, choose_review_queries, group_values, next_week_top_k
from bayes_rmab.inference.inference_data import logged_weeks, review_sources
from bayes_rmab.workflow.ingest import InputError

__all__ = ["FORM_COLUMNS", "ReviewForm", "review_candidates", "next_reviews", "add_reviews"]

FORM_COLUMNS = ("id", "risk_group", "week", "state", "called", "why", "trajectory", "step")
_YES, _NO = ("1", "yes", "y"), ("0", "no", "n")


class ReviewForm(NamedTuple):
    """The questions for the experts (one row each, in the order asked) and the design behind them."""

    table: object  # pandas DataFrame with FORM_COLUMNS
    design: Design

    def to_csv(self, path, *, overwrite: bool = False) -> Path:
        """Write the form atomically; every text cell spreadsheet-safe (`bayes_rmab.core.csv_files`)."""
        return write_csv(path, list(FORM_COLUMNS), self.table[list(FORM_COLUMNS)].itertuples(index=False, name=None),
                         overwrite=overwrite)


def review_candidates(dataset: RMABDataset) -> np.ndarray:
    """(J, H, N) bool: the decisions a review may ask about, in the original trajectories (the first
    ``J - len(review_sources)``), less those an earlier round asked.  When the originals are themselves
    a partial review, the decisions the experts already reviewed there are left out too; when they are
    reviewed in full (e.g. the experts' edit of the logged weeks, made by a rule), every decision is a
    candidate: the experts' own answer is new information."""
    sources = review_sources(dataset)
    observed = dataset.trajectories.observed_mask
    n_original = observed.shape[0] - len(sources)
    candidates = np.zeros(observed.shape, bool)
    candidates[:n_original] = True
    if not observed[:n_original].all():
        candidates[:n_original] &= ~observed[:n_original]
    for t, source in enumerate(sources):
        candidates[source] &= ~observed[n_original + t]
    return candidates


def next_reviews(dataset: RMABDataset, result, *, queries: int = 30, objective: str = "information",
                 seed: int = 0, max_draws: int = 1000, scenarios: int = 16) -> ReviewForm:
    """The ``queries`` decisions to ask the experts about next (module docstring).

    ``result`` is a `~bayes_rmab.inference.results.FitResult` with several draws (NUTS or VI; a MAP point
    estimate has no uncertainty to reduce).  At most ``max_draws`` draws are used (a seeded subset);
    ``objective`` and ``scenarios`` as in `bayes_rmab.inference.design.choose_queries`; ``"group_sd"``
    narrows the risk groups' values (`bayes_rmab.inference.design.group_values`; the cohort's, without
    risk groups).
    """
    import pandas as pd

    from bayes_rmab.workflow.pipeline import last_states
    from bayes_rmab.workflow.report import check_same_arms

    check_same_arms(result, dataset)
    rewards = np.asarray(result.reward_draws(), dtype=np.float64)
    if rewards.shape[0] < 2:
        raise ValueError(f"the posterior has {rewards.shape[0]} draw: a {result.method.upper()} point estimate has no "
                         "uncertainty for the experts' answers to reduce; fit with --method nuts or vi")
    transitions = result.transition_draws()
    if rewards.shape[0] > max_draws:
        subset = np.sort(np.random.default_rng(seed).choice(rewards.shape[0], max_draws, replace=False))
        rewards = rewards[subset]
        transitions = None if transitions is None else transitions[subset]
    temperature = result.idata.posterior.attrs.get("temperature")
    if temperature is None:
        raise ValueError("the posterior does not record its temperature; was it written by 'bayes-rmab fit'?")
    candidates = review_candidates(dataset)
    flat = np.flatnonzero(candidates)
    if flat.size < queries:
        raise ValueError(f"--queries {queries} is more than the {flat.size} decisions not yet asked about")
    problem, trajectories = dataset.problem, dataset.trajectories
    data = expert_data(problem, trajectories)
    kind = str(result.idata.posterior.attrs.get("kind", "bernoulli"))
    top = next_week_top_k(rewards, data, last_states(dataset), budget=problem.budget, transition_draws=transitions)
    groups = dataset.risk_groups if dataset.risk_groups is not None else np.zeros(rewards.shape[1], int)
    values = group_values(rewards, groups)  # (D, G): what "group_sd" narrows; the others report it only
    # in chunks of weeks: the (draws, candidates) probabilities whole were 0.7 GB, several times over, at N = 100,000
    design = choose_review_queries(rewards, data, candidates, top, temperature=float(temperature),
                                   transition_draws=transitions, kind=kind, size=queries, objective=objective,
                                   scenarios=scenarios, seed=seed, values=values)
    j, h, i = np.unravel_index(flat[design.queries], candidates.shape)
    weeks = logged_weeks(dataset)
    states = trajectories.states[j, h, i]
    names = dataset.state_names
    table = pd.DataFrame({
        "id": dataset.arm_ids[i] if dataset.arm_ids is not None else i,
        "risk_group": dataset.risk_groups[i] if dataset.risk_groups is not None else "",
        "week": weeks[j, h] if weeks is not None else [""] * len(i),
        "state": [str(names[s]) if names is not None else f"state {s}" for s in states],
        "called": [""] * len(i),
        "why": [_why(rank, queries, design, objective, dataset.risk_groups, i[rank]) for rank in range(len(i))],
        "trajectory": j,
        "step": h,
    })
    return ReviewForm(table, design)


def _why(rank, total, design, objective, groups, arm) -> str:
    bits = design.information[rank] / np.log(2)
    moved = design.decision[rank] / 2  # both answers move next week's chances by this much in all, expected
    who = f"this {groups[arm]}-risk beneficiary" if groups is not None else "this beneficiary"
    lead = {
        "information": f"the plausible reward settings disagree most on whether experts would call {who} "
                       f"that week ({bits:.2f} bits to learn)",
        "decision": f"the answer is expected to change next week's call list most ({moved:.2f} of a call moved; "
                    f"{bits:.2f} bits to learn)",
        "uncertainty": f"the fit is least sure whether experts would call {who} that week ({bits:.2f} bits to learn)",
        "random": f"chosen at random, as a baseline ({bits:.2f} bits to learn)",
        "group_sd": f"the answer is expected to narrow what the fit says about the risk groups' values most "
                    f"(their spreads by {design.group_sd[rank]:.2f} reward units in all; {bits:.2f} bits to learn)",
    }[objective]
    tail = "" if objective == "decision" else f"; the answer is expected to move {moved:.2f} of a call in next week's list"
    return f"Question {rank + 1} of {total}: {lead}{tail}."


def add_reviews(dataset: RMABDataset, path) -> tuple[RMABDataset, int, int]:
    """The dataset with the answers of a filled-in review form appended (module docstring).

    Returns (the new dataset, answers read, questions left blank).  A blank ``called`` is a question
    not answered: it stays unknown.  Raises `bayes_rmab.workflow.ingest.InputError` naming the row and
    column of a bad answer, an unknown beneficiary, trajectory or step, a week that does not match the
    step, a question asked twice, or a week with more "called" answers than the budget K.
    """
    name = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(name, None, None, "the file is not UTF-8 text; save the form as UTF-8 CSV") from None
    reader = csv.reader(io.StringIO(text, newline=""))
    header = [read_cell(cell.strip()) for cell in next(reader, [])]
    for column in ("id", "called", "trajectory", "step"):
        if column not in header:
            raise InputError(name, 1, column, f"the header has no column {column!r}; a review form from "
                             "'bayes-rmab review-next' has " + ", ".join(FORM_COLUMNS))
    trajectories = dataset.trajectories
    sources = review_sources(dataset)
    n_original, horizon = trajectories.n_trajectories - len(sources), trajectories.horizon
    ids = [str(a) for a in (dataset.arm_ids if dataset.arm_ids is not None else range(dataset.problem.n_arms))]
    arm_of = {arm_id: i for i, arm_id in enumerate(ids)}
    weeks = logged_weeks(dataset)
    candidates = review_candidates(dataset)
    answers: dict[tuple[int, int, int], tuple[int, int]] = {}  # (trajectory, step, arm) -> (called, line)
    blank = 0
    for fields in reader:
        line = reader.line_num
        if not any(field.strip() for field in fields):
            continue
        record = {column: read_cell(fields[k].strip()) if k < len(fields) else "" for k, column in enumerate(header)}
        j = _whole(name, line, "trajectory", record["trajectory"], n_original, "an original trajectory")
        h = _whole(name, line, "step", record["step"], horizon, "a step of the trajectories")
        if record["id"] not in arm_of:
            raise InputError(name, line, "id", f"beneficiary {record['id']!r} is not in the dataset")
        arm = arm_of[record["id"]]
        if weeks is not None and record.get("week") and record["week"] != str(weeks[j, h]):
            raise InputError(name, line, "week", f"week {record['week']!r} is not the week of trajectory {j}, step {h} "
                             f"({weeks[j, h]}); was the form edited?")
        answer = record["called"].lower()
        if not answer:
            blank += 1
            continue
        if answer not in _YES + _NO:
            raise InputError(name, line, "called", f"called is {record['called']!r}; give 1 (called) or 0 (not "
                             "called), or leave it empty for a question not answered")
        if (j, h, arm) in answers:
            raise InputError(name, line, "id", f"beneficiary {record['id']!r} is asked twice for trajectory {j}, step "
                             f"{h} (the first is row {answers[(j, h, arm)][1]})")
        if not candidates[j, h, arm]:
            raise InputError(name, line, "id", f"beneficiary {record['id']!r} at trajectory {j}, step {h} was "
                             "answered in an earlier round; a round adds new answers only")
        answers[(j, h, arm)] = (int(answer in _YES), line)
    if not answers:
        return dataset, 0, blank
    asked = sorted({j for j, _, _ in answers})
    shape = (len(asked), horizon, dataset.problem.n_arms)
    actions, observed = np.zeros(shape, np.int64), np.zeros(shape, bool)
    for (j, h, arm), (called, _) in answers.items():
        actions[asked.index(j), h, arm], observed[asked.index(j), h, arm] = called, True
    budget = dataset.problem.budget
    for t, h in np.argwhere(actions.sum(-1) > budget):
        line = max(line for (j, step, _), (_, line) in answers.items() if j == asked[t] and step == h)
        raise InputError(name, line, "called", f"{int(actions[t, h].sum())} 'called' answers for trajectory "
                         f"{asked[t]}, step {h}: more than the budget K={budget}")
    combined = Trajectories(
        np.concatenate([trajectories.states, trajectories.states[asked]]),
        np.concatenate([trajectories.actions, actions]),
        dataset.problem.n_states, budget, allow_over_budget=trajectories.allow_over_budget,
        observed=np.concatenate([trajectories.observed_mask, observed]),
    )
    attrs = {**dataset.attrs, "review_sources": json.dumps(sources + asked),
             "review_rounds": int(dataset.attrs.get("review_rounds", 0)) + 1,
             "review_answers": int(dataset.attrs.get("review_answers", 0)) + len(answers)}
    return replace(dataset, trajectories=combined, attrs=attrs), len(answers), blank


def _whole(name, line, column, text, limit, what) -> int:
    try:
        value = int(text)
    except ValueError:
        raise InputError(name, line, column, f"{text!r} is not a whole number; the form's {column} column "
                         "must stay as written") from None
    if not 0 <= value < limit:
        raise InputError(name, line, column, f"{column} {value} is not {what} (0..{limit - 1})")
    return value
