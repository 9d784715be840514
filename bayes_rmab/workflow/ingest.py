"""Field data in: weekly call logs and a beneficiary table (CSV) to arrays, transitions and a dataset.

Files
-----
``logs``: one row per beneficiary per week, columns ``id, week, state, called`` (other columns are
ignored and listed in ``CallLogs.ignored_columns``).  ``week`` is an integer; every beneficiary needs a
row for every week from the first to the last week in the file.  ``state`` is in ``0..M-1`` (more
engaged is higher) and ``called`` is 0 or 1.

``beneficiaries``: one row per beneficiary, columns ``id, risk_group`` and any number of numeric
feature columns.  Every beneficiary needs logs and every logged id needs a row here.

``experts`` (optional, `read_expert_decisions`): the experts' own decisions on logged weeks, columns
``id, week, called`` and optionally ``trajectory`` (a label; one trajectory when absent).  Each
trajectory covers consecutive logged weeks, all trajectories equally many, with one row per
beneficiary per week; ``called`` says whom the experts would have called that week.  The states
are the logged ones.

A *partial review* (experts who looked at some beneficiaries of a week, not all) says so with a
``reviewed`` column, 1 or 0 on every row: where it is 0 the decision is unknown (``called`` must then
be empty), and a beneficiary with no row in a covered week is not reviewed either.  Without a
``reviewed`` column every beneficiary needs a row every week and an empty ``called`` is an error: a
blank is never read as "not called".  The dataset records the mask (`Trajectories.observed`).

Every field is read through `bayes_rmab.core.csv_files.read_cell`: a leading ``'`` before ``=``, ``+``,
``-``, ``@``, a tab, a carriage return or another ``'`` is dropped (the quote the program's own CSV
files put there so that no spreadsheet runs such a cell as a formula, and a spreadsheet's own "this
is text" mark), so ``'=x`` is the id ``=x``, and the ids of a file the program wrote come back as
they were.

Bad input raises `InputError`, a ``ValueError`` whose message starts with ``FILE, row R, column C:``,
``R`` being the 1-based line number in the file (the header is row 1).  Rows are never dropped; only
completely blank lines are skipped.

Transitions
-----------
`estimate_transitions` counts each arm's observed transitions ``(s, a) -> s'`` (week ``t`` to ``t+1``;
the last week's call has no observed outcome and is not counted) and smooths them in three levels,
each a Dirichlet posterior mean:

* population: ``mu[s, a] = (n_pop[s, a] + 1) / (N_pop[s, a] + M)``.  A call row nobody in the whole
  cohort was ever called from, ``(s, 1)``, falls back to the passive row ``mu[s, 0]``: without data
  we assume the call changes nothing, and say so in ``notes``.
* risk group: passive ``m_g[s, 0] = (w · mu[s, 0] + n_g[s, 0]) / (w + N_g[s, 0])`` with ``w =
  prior_strength``; call ``m_g[s, 1] = (w · c_g[s] + n_g[s, 1]) / (w + N_g[s, 1])``, whose prior mean
  ``c_g[s] ∝ m_g[s, 0] · mu[s, 1] / mu[s, 0]`` is the group's own passive row moved by the population's
  call effect (a ratio per next state).  Shrinking a group's call row toward the *population's* call row
  instead would, for a group rarely called in some state, borrow the other groups' passive behaviour
  and make a call look harmful (the demo's low-risk group, whose ``P(0→1)`` is about 0.98 with or
  without a call, got an estimated call effect of -0.2 to -0.5 that way).
* arm: ``alpha_i[s, a] = w · m_g[s, a] + n_i[s, a]``, posterior mean ``alpha / sum(alpha)``.

So an arm's row is its own frequencies once it has many more than ``w`` observations of that row,
and its group's row when it has none (an arm never called gets the group's call rows); the Dirichlet
parameters ``alpha`` carry the remaining uncertainty.  ``w`` counts in pseudo-observations.
"""

from __future__ import annotations

import codecs
import csv
import math
from array import array
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from bayes_rmab.core.csv_files import read_cell
from bayes_rmab.core.data import RMABDataset
from bayes_rmab.core.problem import RMAB, Trajectories
from bayes_rmab.workflow.log_checks import first_over_budget, first_repeat

__all__ = [
    "CallLogs",
    "simulate_call_logs",
    "InputError",
    "TransitionEstimate",
    "estimate_transitions",
    "estimate_prior_strength",
    "logs_to_dataset",
    "read_logs",
    "read_expert_decisions",
]

LOG_COLUMNS = ("id", "week", "state", "called")
BENEFICIARY_COLUMNS = ("id", "risk_group")
EXPERT_COLUMNS = ("id", "week", "called")


class InputError(ValueError):
    """Bad input data; ``file``, ``row`` (1-based line, header = 1) and ``column`` say where."""

    def __init__(self, file, row: int | None, column: str | None, message: str):
        self.file, self.row, self.column, self.detail = str(file), row, column, message
        where = [self.file]
        if row is not None:
            where.append(f"row {row}")
        if column is not None:
            where.append(f"column {column!r}")
        super().__init__(f"{', '.join(where)}: {message}")

    def __reduce__(self):  # pickles (multiprocessing, caching) with all four fields
        return type(self), (self.file, self.row, self.column, self.detail)


class CallLogs(NamedTuple):
    """Weekly call logs on a grid of weeks × beneficiaries, in the beneficiary table's order."""

    arm_ids: np.ndarray  # (N,) str
    weeks: np.ndarray  # (T,) int, consecutive
    states: np.ndarray  # (T, N) int in 0..n_states-1
    calls: np.ndarray  # (T, N) int 0/1
    risk_groups: np.ndarray  # (N,) str
    features: np.ndarray | None = None  # (N, F) float
    feature_names: np.ndarray | None = None  # (F,) str
    n_states: int = 2
    budget: int | None = None
    logs_path: str = ""
    beneficiaries_path: str = ""
    ignored_columns: tuple[str, ...] = ()


class TransitionEstimate(NamedTuple):
    """Transitions estimated from call logs, with their Dirichlet posterior (module docstring)."""

    transitions: np.ndarray  # (N, M, 2, M) posterior mean; rows sum to 1
    counts: np.ndarray  # (N, M, 2, M) observed transitions per arm
    group_counts: np.ndarray  # (G, M, 2, M) observed transitions per risk group
    alpha: np.ndarray  # (N, M, 2, M) Dirichlet posterior parameters of each row
    groups: np.ndarray  # (G,) risk group names in order of first appearance; the order of group_counts
    group_transitions: np.ndarray  # (G, M, 2, M) the rows each group's arms are shrunk toward
    prior_strength: float
    pooled_within_groups: bool
    notes: tuple[str, ...]  # fallbacks taken, in words


# ---------------------------------------------------------------------------------------------------
# reading


def read_logs(
    logs_path: str | os.PathLike,
    beneficiaries_path: str | os.PathLike,
    *,
    n_states: int = 2,
    budget: int | None = None,
) -> CallLogs:
    """Read and check the two CSV files (module docstring).  Raises `InputError` on bad input.

    Parameters
    ----------
    logs_path, beneficiaries_path : the two files; neither is modified
    n_states : ``M``; states must lie in ``0..M-1``
    budget : ``K``; when given, a week with more than ``K`` calls is an error
    """
    if not (isinstance(n_states, (int, np.integer)) and n_states >= 2):
        raise ValueError(f"n_states must be an integer >= 2; got {n_states!r}")
    if budget is not None and not (isinstance(budget, (int, np.integer)) and budget >= 1):
        raise ValueError(f"budget must be None or a positive integer; got {budget!r}")
    arm_ids, risk_groups, features, feature_names, id_rows = _read_beneficiaries(beneficiaries_path)
    index = {arm_id: i for i, arm_id in enumerate(arm_ids)}
    logs = _read_log_rows(logs_path, index, beneficiaries_path, n_states=n_states, budget=budget)
    ids, weeks, states, calls, lines, ignored = logs
    name = str(logs_path)

    seen = np.zeros(len(arm_ids), bool)
    seen[ids] = True
    if not seen.all():
        first = int(np.flatnonzero(~seen)[0])
        raise InputError(
            beneficiaries_path,
            id_rows[first],
            "id",
            f"beneficiary {arm_ids[first]!r} has no rows in {name} "
            f"({_count(int((~seen).sum()), 'beneficiary', 'beneficiaries')} like this); "
            f"every beneficiary needs one row per week",
        )
    first_week, last_week = int(weeks.min()), int(weeks.max())
    n_weeks = last_week - first_week + 1
    per_arm = np.bincount(ids, minlength=len(arm_ids))
    short = np.flatnonzero(per_arm < n_weeks)
    if short.size:
        # checked before the (T, N) grid is allocated: a mistyped week must not ask for a huge array
        arm = int(short[0])
        mine = np.flatnonzero(ids == arm)
        mine = mine[np.argsort(weeks[mine])]
        own = weeks[mine]
        gaps = np.flatnonzero(np.diff(own) > 1)
        if own[0] > first_week:
            missing, near, context = first_week, mine[0], f"its first row is week {own[0]} (this row)"
        elif gaps.size:
            g = gaps[0]
            missing, near = own[g] + 1, mine[g]
            context = f"after week {own[g]} (this row) its next row is week {own[g + 1]}"
        else:
            missing, near, context = own[-1] + 1, mine[-1], f"its last row is week {own[-1]} (this row)"
        raise InputError(
            name,
            int(lines[near]),
            "week",
            f"beneficiary {arm_ids[arm]!r} has no row for week {int(missing)}: {context}; every beneficiary "
            f"needs a row for each week {first_week}..{last_week} "
            f"({_count(n_weeks - int(per_arm[arm]), 'week', 'weeks')} missing for this beneficiary, "
            f"{_count(int(short.size), 'beneficiary', 'beneficiaries')} with missing weeks)",
        )
    grid_states = np.zeros((n_weeks, len(arm_ids)), np.int64)
    grid_calls = np.zeros((n_weeks, len(arm_ids)), np.int64)
    grid_states[weeks - first_week, ids] = states
    grid_calls[weeks - first_week, ids] = calls
    return CallLogs(
        arm_ids=np.array(arm_ids),
        weeks=np.arange(first_week, last_week + 1),
        states=grid_states,
        calls=grid_calls,
        risk_groups=np.array(risk_groups),
        features=features,
        feature_names=feature_names,
        n_states=int(n_states),
        budget=None if budget is None else int(budget),
        logs_path=name,
        beneficiaries_path=str(beneficiaries_path),
        ignored_columns=ignored,
    )


def _open_rows(path):
    """(header, iterator of (line, fields), column index) of a CSV file; errors for empty files.

    The file is streamed, never held whole (it was, three times: its bytes, their text and a StringIO
    of it; the logs at N = 10^6 are 385 MB, issue 23)."""
    name = str(path)
    _require_utf8(path, name)
    reader_rows = _streamed_records(path, name)
    header_line, header = next(reader_rows, (1, None))
    if header is None:
        raise InputError(name, 1, None, "the file is empty; expected a header row and one row per record")
    header = [read_cell(column.strip()) for column in header]
    for position, column in enumerate(header):
        if not column:
            raise InputError(name, header_line, f"#{position + 1}", "the header has an empty column name")
        if header.index(column) != position:
            raise InputError(name, header_line, column, f"column {column!r} appears twice in the header")
    return header_line, header, reader_rows


_UTF8_BLOCK = 1 << 22  # bytes decoded at a time by the UTF-8 check


def _require_utf8(path, name) -> None:
    """`InputError` naming the first byte that is not UTF-8 and its line; a missing file or a folder too.

    Checked before any row is read, so a file that is not text is said as such, not as a bad value
    on some row before the bad byte."""
    decoder = codecs.getincrementaldecoder("utf-8-sig")()
    try:
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(_UTF8_BLOCK), b""):
                decoder.decode(block)
            decoder.decode(b"", final=True)
        return
    except FileNotFoundError:
        raise InputError(name, None, None, "file not found") from None
    except IsADirectoryError:
        raise InputError(name, None, None, "is a directory, not a CSV file") from None
    except UnicodeDecodeError:
        pass
    # rare: the whole file once more, for the byte's position and line as the whole-file decode gives them
    raw = Path(path).read_bytes()
    try:
        raw.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        line = raw[: error.start].count(b"\n") + 1
        raise InputError(name, line, None, f"byte {error.start} is not UTF-8 text; save the file as UTF-8 CSV") from None
    raise AssertionError(f"{name}: the streamed UTF-8 check failed where the whole-file decode did not")


def _streamed_records(path, name):
    """(line, fields) of every non-blank record, the file read as it goes (`_records`)."""
    with open(path, encoding="utf-8-sig", newline="") as handle:
        yield from _records(csv.reader(handle, strict=True), name)


def _records(reader, name):
    try:
        for fields in reader:
            if not fields or all(not field.strip() for field in fields):
                continue  # a blank line holds no data
            yield reader.line_num, fields
    except csv.Error as error:
        raise InputError(name, reader.line_num, None, f"not valid CSV: {error}") from None


def _require(name, header_line, header, required):
    for column in required:
        if column not in header:
            raise InputError(
                name,
                header_line,
                column,
                f"the header has no column {column!r}; it has {', '.join(header)} "
                f"(required: {', '.join(required)})" + _delimiter_hint(header),
            )


def _count(n: int, singular: str, plural: str) -> str:
    return f"{n} {singular if n == 1 else plural}"


def _delimiter_hint(header) -> str:
    """A suggestion when the header looks split by another delimiter (Excel writes ';' in many locales)."""
    for delimiter, name in ((";", "semicolons"), ("\t", "tabs"), ("|", "'|'")):
        if len(header) == 1 and delimiter in header[0]:
            return f"; the file seems to be separated by {name}: save it as comma-separated CSV"
    return ""


def _fields(name, line, fields, header):
    if len(fields) < len(header):
        raise InputError(
            name, line, header[len(fields)], f"the row has {len(fields)} fields but the header has {len(header)} columns"
        )
    if len(fields) > len(header):
        extra = [f for f in fields[len(header):] if f.strip()]
        if extra:
            raise InputError(
                name,
                line,
                f"#{len(header) + 1}",
                f"the row has {len(fields)} fields but the header has {len(header)} columns",
            )
    return {column: read_cell(fields[i].strip()) for i, column in enumerate(header)}


def _integer(name, line, column, text) -> int:
    if not text:
        raise InputError(name, line, column, "the value is empty; a whole number is required")
    try:
        number = int(text)
    except ValueError:
        try:
            value = float(text)
        except ValueError:
            raise InputError(name, line, column, f"{text!r} is not a number") from None
        if not math.isfinite(value) or not value.is_integer():
            raise InputError(name, line, column, f"{text!r} is not a whole number")
        number = int(value)
    if not -(2**63) <= number < 2**63:  # stored as 64-bit integers
        raise InputError(name, line, column, f"{text!r} is out of range (whole numbers from -2^63 to 2^63 - 1)")
    return number


def _number(name, line, column, text) -> float:
    if not text:
        raise InputError(name, line, column, "the value is empty; a number is required")
    try:
        value = float(text)
    except ValueError:
        raise InputError(name, line, column, f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise InputError(name, line, column, f"{text!r} is not a finite number")
    return value


def _read_beneficiaries(path):
    name = str(path)
    header_line, header, rows = _open_rows(path)
    _require(name, header_line, header, BENEFICIARY_COLUMNS)
    feature_names = [column for column in header if column not in BENEFICIARY_COLUMNS]
    arm_ids, groups, features, lines, first_line = [], [], [], [], {}
    for line, fields in rows:
        record = _fields(name, line, fields, header)
        arm_id = record["id"]
        if not arm_id:
            raise InputError(name, line, "id", "the id is empty")
        if arm_id in first_line:
            raise InputError(name, line, "id", f"beneficiary {arm_id!r} appears again (first at row {first_line[arm_id]})")
        first_line[arm_id] = line
        if not record["risk_group"]:
            raise InputError(name, line, "risk_group", f"beneficiary {arm_id!r} has an empty risk group")
        features.append([_number(name, line, column, record[column]) for column in feature_names])
        arm_ids.append(arm_id)
        groups.append(record["risk_group"])
        lines.append(line)
    if not arm_ids:
        raise InputError(name, header_line + 1, None, "no beneficiaries after the header")
    if feature_names:
        return arm_ids, groups, np.array(features, np.float64), np.array(feature_names), lines
    return arm_ids, groups, None, None, lines


def _read_log_rows(path, index, beneficiaries_path, *, n_states, budget):
    """Every log row, checked: (ids, weeks, states, calls, lines) arrays in file order, and the ignored columns.

    Rows go into typed buffers as they are read (22 bytes a row; Python lists, their integers and a
    dict of every (beneficiary, week) held over 100: at N = 100,000, 2.6 million rows, the reading
    peaked at 0.72 GiB, now 0.22 GiB, README "Programme scale", ``run6``).  A row's own values are checked as it is read;
    a second row of a beneficiary and week and a week over the budget are found on the arrays
    (`bayes_rmab.workflow.log_checks`), on the rows before a bad row too, so the error names the
    first bad row of the file whichever check finds it, as the row-by-row checks did.
    """
    name = str(path)
    header_line, header, rows = _open_rows(path)
    _require(name, header_line, header, LOG_COLUMNS)
    ignored = tuple(column for column in header if column not in LOG_COLUMNS)
    buffers = dict(ids=array("i" if len(index) < 2**31 else "q"), weeks=array("q"),
                   states=array("b" if n_states <= 127 else "q"), calls=array("b"), lines=array("q"))
    for line, fields in rows:
        try:
            row = _log_row(name, line, fields, header, index, beneficiaries_path, n_states)
        except InputError:
            _check_across_rows(name, _as_arrays(buffers), index, budget)  # an earlier row's error comes first
            raise
        for buffer, value in zip(buffers.values(), (*row, line)):
            buffer.append(value)
    if not buffers["ids"]:
        raise InputError(name, header_line + 1, None, "no log rows after the header")
    arrays = _as_arrays(buffers)
    _check_across_rows(name, arrays, index, budget)
    return (*arrays.values(), ignored)


def _log_row(name, line, fields, header, index, beneficiaries_path, n_states) -> tuple[int, int, int, int]:
    """(arm, week, state, called) of one log row, its own values checked."""
    record = _fields(name, line, fields, header)
    arm_id = record["id"]
    if not arm_id:
        raise InputError(name, line, "id", "the id is empty")
    if arm_id not in index:
        raise InputError(
            name, line, "id", f"beneficiary {arm_id!r} is not in the beneficiary table {str(beneficiaries_path)}"
        )
    week = _integer(name, line, "week", record["week"])
    state = _integer(name, line, "state", record["state"])
    if not 0 <= state < n_states:
        raise InputError(name, line, "state", f"state {state} is outside 0..{n_states - 1} (M={n_states} states)")
    called = _integer(name, line, "called", record["called"])
    if called not in (0, 1):
        raise InputError(name, line, "called", f"called is {record['called']!r}; it must be 0 or 1")
    return index[arm_id], week, state, called


def _as_arrays(buffers: dict) -> dict:
    """The buffers as NumPy arrays, without a copy (the buffers are not appended to afterwards)."""
    return {key: np.frombuffer(buffer, np.dtype(buffer.typecode)) if buffer else np.zeros(0, np.int64)
            for key, buffer in buffers.items()}


def _check_across_rows(name, arrays: dict, index, budget) -> None:
    """`InputError` at the first row that repeats a (beneficiary, week) or is a call over ``budget``
    (None: no limit); at a row that is both, the repeat, the check the row-by-row reader made first."""
    ids, weeks, calls, lines = arrays["ids"], arrays["weeks"], arrays["calls"], arrays["lines"]
    repeat = first_repeat(ids, weeks)
    over = None if budget is None else first_over_budget(weeks, calls, budget)
    if repeat is not None and (over is None or repeat[0] <= over):
        row, first = repeat
        arm_id = next(arm_id for arm_id, arm in index.items() if arm == ids[row])
        raise InputError(
            name,
            int(lines[row]),
            "week",
            f"beneficiary {arm_id!r} has a second row for week {int(weeks[row])} (the first is row {int(lines[first])})",
        )
    if over is not None:
        raise InputError(
            name,
            int(lines[over]),
            "called",
            f"week {int(weeks[over])} has more calls than the budget K={budget} (this is call {budget + 1})",
        )


def read_expert_decisions(path: str | os.PathLike, logs: CallLogs, *, budget: int) -> Trajectories:
    """The experts' decisions file (module docstring) as `Trajectories` (J, H, N) on the logged states,
    with the mask of reviewed decisions when the file has a ``reviewed`` column.

    Raises `InputError` naming the row and column of a bad value, an unknown beneficiary or week, a
    repeated or missing row, a trajectory of other weeks than the rest, or a week over ``budget``.
    """
    name = str(path)
    header_line, header, rows = _open_rows(path)
    _require(name, header_line, header, EXPERT_COLUMNS)
    index = {str(arm_id): i for i, arm_id in enumerate(logs.arm_ids)}
    first_week, n_weeks, n_arms = int(logs.weeks[0]), len(logs.weeks), len(logs.arm_ids)
    labels: dict[str, int] = {}
    partial = "reviewed" in header
    decisions: dict[tuple[int, int, int], tuple[int, int]] = {}  # (trajectory, week, arm) -> (called, line); -1: not reviewed
    for line, fields in rows:
        record = _fields(name, line, fields, header)
        label = record.get("trajectory", "")
        if "trajectory" in header and not label:
            raise InputError(name, line, "trajectory", "the trajectory label is empty")
        trajectory = labels.setdefault(label, len(labels))
        arm_id = record["id"]
        if arm_id not in index:
            raise InputError(name, line, "id", f"beneficiary {arm_id!r} is not in the beneficiary table {logs.beneficiaries_path}")
        week = _integer(name, line, "week", record["week"])
        if not first_week <= week < first_week + n_weeks:
            raise InputError(name, line, "week", f"week {week} is not a logged week ({first_week}..{first_week + n_weeks - 1}); "
                             "the states of the experts' weeks come from the logs")
        called = _decision(name, line, record, partial)
        key = (trajectory, week - first_week, index[arm_id])
        if key in decisions:
            raise InputError(name, line, "week", f"beneficiary {arm_id!r} has a second row for week {week}"
                             + (f" in trajectory {label!r}" if label else "") + f" (the first is row {decisions[key][1]})")
        decisions[key] = (called, line)
    if not decisions:
        raise InputError(name, header_line + 1, None, "no decision rows after the header")
    keys = np.array(list(decisions), np.int64)  # (rows, 3)
    values = np.array([called for called, _ in decisions.values()], np.int64)
    if partial and not (values >= 0).any():
        raise InputError(name, header_line, "reviewed", "no row has reviewed = 1: the file reviews no decision")
    last_line = {trajectory: line for (trajectory, _, _), (_, line) in decisions.items()}
    weeks_of = [np.unique(keys[keys[:, 0] == t, 1]) for t in range(len(labels))]
    names = list(labels)
    for t, weeks in enumerate(weeks_of):
        what = f"trajectory {names[t]!r}" if names[t] else "the experts' decisions"
        if np.any(np.diff(weeks) != 1):
            gap = int(weeks[np.flatnonzero(np.diff(weeks) != 1)[0]]) + first_week
            raise InputError(name, last_line[t], "week", f"{what} skips the week after week {gap}; a trajectory covers consecutive weeks")
        if len(weeks) != len(weeks_of[0]):
            raise InputError(name, last_line[t], "week", f"{what} covers {len(weeks)} weeks but trajectory {names[0]!r} "
                             f"covers {len(weeks_of[0])}; every trajectory needs the same number of weeks")
        per_week = np.bincount(keys[keys[:, 0] == t, 1] - weeks[0], minlength=len(weeks))
        if not partial and np.any(per_week != n_arms):
            week = int(np.flatnonzero(per_week != n_arms)[0])
            raise InputError(name, last_line[t], "id", f"{what} has {int(per_week[week])} rows for week "
                             f"{int(weeks[week]) + first_week} but there are N={n_arms} beneficiaries; each needs one row per week")
    horizon = len(weeks_of[0])
    states = np.stack([np.asarray(logs.states)[weeks[0]: weeks[0] + horizon] for weeks in weeks_of])  # (J, H, N)
    actions = np.zeros_like(states)
    observed = np.zeros(states.shape, bool)
    where = (keys[:, 0], keys[:, 1] - np.array([w[0] for w in weeks_of])[keys[:, 0]], keys[:, 2])
    actions[where] = np.maximum(values, 0)  # an unreviewed decision stores the placeholder 0, masked out
    observed[where] = values >= 0
    over = np.argwhere(actions.sum(-1) > budget)
    if over.size:
        t, h = over[0]
        raise InputError(name, last_line[t], "called", f"{int(actions[t, h].sum())} calls in week {int(weeks_of[t][h]) + first_week}"
                         + (f" of trajectory {names[t]!r}" if names[t] else "") + f", more than the budget K={budget}")
    return Trajectories(states, actions, logs.n_states, budget, observed=observed if partial else None)


def _decision(name, line, record, partial: bool) -> int:
    """A row's decision: 1 called, 0 not called, -1 not reviewed (only with a ``reviewed`` column)."""
    text = record["called"]
    if partial:
        reviewed = _integer(name, line, "reviewed", record["reviewed"])
        if reviewed not in (0, 1):
            raise InputError(name, line, "reviewed", f"reviewed is {record['reviewed']!r}; it must be 1 (reviewed) "
                             "or 0 (not reviewed)")
        if not reviewed:
            if text:
                raise InputError(name, line, "called", f"called is {text!r} but reviewed is 0; leave called empty "
                                 "for a decision nobody reviewed, or set reviewed to 1")
            return -1
        if not text:
            raise InputError(name, line, "called", "called is empty but reviewed is 1; give 1 (called) or 0 (not "
                             "called), or set reviewed to 0")
    elif not text:
        raise InputError(name, line, "called", "called is empty; a decision nobody reviewed needs a 'reviewed' "
                         "column with 0 on its row (a blank is never read as 'not called')")
    called = _integer(name, line, "called", text)
    if called not in (0, 1):
        raise InputError(name, line, "called", f"called is {text!r}; it must be 0 or 1")
    return called


# ---------------------------------------------------------------------------------------------------
# estimation


def transition_counts(logs: CallLogs) -> np.ndarray:
    """Observed transitions per arm.  -> (N, M, 2, M) int: ``[i, s, a, s']`` counts weeks t -> t+1."""
    states, calls = np.asarray(logs.states), np.asarray(logs.calls)
    n_weeks, n_arms = states.shape
    counts = np.zeros((n_arms, logs.n_states, 2, logs.n_states), np.int64)
    arms = np.broadcast_to(np.arange(n_arms), (n_weeks - 1, n_arms))
    np.add.at(counts, (arms, states[:-1], calls[:-1], states[1:]), 1)
    return counts


def estimate_transitions(
    logs: CallLogs,
    *,
    prior_strength: float | str = "estimate",
    pool_within_groups: bool = True,
    min_observations: int = 0,
) -> TransitionEstimate:
    """Dirichlet-smoothed transitions, pooled within risk groups (module docstring).

    Parameters
    ----------
    logs : CallLogs
    prior_strength : ``w > 0``, pseudo-observations of the group row in each arm's prior (and of the
        population row in each group's), or ``"estimate"``: the arm-level ``w`` that maximises the
        marginal (Dirichlet-multinomial) likelihood of every arm's counts given its group rows, on a
        grid from 0.5 to 1,000 (`estimate_prior_strength`).  How far arms of a group differ is then
        learnt from the logs instead of assumed, which is what makes the Dirichlet posterior's
        intervals honest when arms differ more than 10 pseudo-observations allow; the group rows
        still use 10 pseudo-observations of the population row.
    pool_within_groups : False shrinks every arm straight to the population rows, ignoring groups
    min_observations : each (risk group, state, action) row needs at least this many observed
        transitions, else `InputError` naming the row; 0 accepts thin groups and lets the fallbacks act
    """
    estimated = isinstance(prior_strength, str) and prior_strength == "estimate"
    if not estimated and not (isinstance(prior_strength, (int, float, np.integer, np.floating))
                              and math.isfinite(prior_strength) and prior_strength > 0):
        raise ValueError(
            f"prior_strength must be a positive number of pseudo-observations or 'estimate'; got {prior_strength!r}"
        )
    states = np.asarray(logs.states)
    if states.ndim != 2 or states.shape[0] < 2:
        raise ValueError(
            f"{logs.logs_path or 'the logs'}: need at least two weeks of logs to see a transition; "
            f"got states of shape (T, N) = {states.shape}"
        )
    m = logs.n_states
    counts = transition_counts(logs)
    names = np.asarray(logs.risk_groups).astype(str)
    # groups in the order they first appear in the beneficiary table
    _, first, inverse = np.unique(names, return_index=True, return_inverse=True)
    order = np.argsort(first)
    groups = names[first[order]]
    membership = np.argsort(order)[inverse]
    group_counts = np.zeros((len(groups), m, 2, m), np.int64)
    np.add.at(group_counts, membership, counts)
    if min_observations:
        seen = group_counts.sum(-1)  # (G, M, 2)
        thin = np.argwhere(seen < min_observations)
        if thin.size:
            g, s, a = thin[0]
            raise InputError(
                logs.logs_path or "logs",
                None,
                "called" if a else "state",
                f"risk group {str(groups[g])!r} has {seen[g, s, a]} observed transitions from state {s} "
                f"{'with' if a else 'without'} a call, fewer than min_observations={min_observations} "
                f"({_count(len(thin), 'row', 'rows')} like this)",
            )
    population = counts.sum(0)  # (M, 2, M)
    if population[:, 1].sum() == 0:
        raise InputError(
            logs.logs_path or "logs",
            None,
            "called",
            "no call before the last week: the effect of a call cannot be estimated from these logs",
        )
    notes = []
    seen = population.sum(-1)  # (M, 2)
    mu = (population + 1.0) / (seen[..., None] + m)
    for s in range(m):
        if seen[s, 1] == 0:
            mu[s, 1] = mu[s, 0]
            notes.append(
                f"nobody was called in state {s}: the call rows from state {s} are taken equal to the "
                "passive rows (no effect assumed), with "
                + ("the estimated prior strength" if estimated else f"prior_strength={prior_strength:g} pseudo-observations")
            )
        if seen[s, 0] == 0:
            notes.append(f"no passive week in state {s} anywhere: its passive rows are uniform")
    w = w_group = _GROUP_STRENGTH if estimated else float(prior_strength)
    if pool_within_groups:
        group_seen = group_counts.sum(-1, keepdims=True)
        group_transitions = (w_group * mu + group_counts) / (w_group + group_seen)
        # a group's call rows are shrunk toward its own passive rows moved by the population's call
        # effect, not toward the population's call rows: groups differ in where they go without a call
        tilted = group_transitions[:, :, 0] * (mu[:, 1] / mu[:, 0])
        call_prior = tilted / tilted.sum(-1, keepdims=True)
        group_transitions[:, :, 1] = (w_group * call_prior + group_counts[:, :, 1]) / (w_group + group_seen[:, :, 1])
        for g, s, a in np.argwhere(group_seen[..., 0] == 0):
            notes.append(
                f"risk group {str(groups[g])!r} has no week in state {s} {'with' if a else 'without'} a call: "
                + ("its arms use its passive row moved by the population's call effect" if a
                   else "its arms use the population row")
            )
        prior_rows = group_transitions[membership]
    else:
        group_transitions = np.broadcast_to(mu, group_counts.shape).copy()
        prior_rows = np.broadcast_to(mu, counts.shape)
    if estimated:
        w = estimate_prior_strength(counts, prior_rows)
        notes.append(f"prior strength estimated from the logs: {w:.3g} pseudo-observations of the group row per arm")
    alpha = w * prior_rows + counts
    transitions = alpha / alpha.sum(-1, keepdims=True)
    return TransitionEstimate(
        transitions=transitions,
        counts=counts,
        group_counts=group_counts,
        alpha=alpha,
        groups=groups,
        group_transitions=group_transitions,
        prior_strength=w,
        pooled_within_groups=bool(pool_within_groups),
        notes=tuple(notes),
    )


_GROUP_STRENGTH = 10.0  # pseudo-observations of the population row in a group's row, with prior_strength="estimate"
_STRENGTH_GRID = np.geomspace(0.5, 1000.0, 80)


def estimate_prior_strength(counts: np.ndarray, prior_rows: np.ndarray, *, fallback: float = 10.0) -> float:
    """Maximum marginal-likelihood Dirichlet strength.  counts, prior_rows: (N, M, 2, M) -> ``w``.

    Each arm's row ``[i, s, a, :]`` is Dirichlet(``w * prior_rows[i, s, a]``) and its counts are
    multinomial, so the counts are Dirichlet-multinomial; ``w`` maximises their joint log-likelihood
    over a grid.  Rows with fewer than two observations carry no information about ``w``; when no
    row has two, ``fallback`` is returned.
    """
    import jax.numpy as jnp
    from jax.scipy.special import gammaln  # scipy is not a dependency of the library

    counts = np.asarray(counts, dtype=np.float64)
    totals = counts.sum(-1)
    informative = totals >= 2
    if not informative.any():
        return float(fallback)
    n, m = counts[informative], np.asarray(prior_rows, dtype=np.float64)[informative]  # (R, M)
    n, m, total = jnp.asarray(n), jnp.asarray(m), jnp.asarray(totals[informative])
    # one grid value at a time: the (grid, R, M) arrays whole were 1 GiB each at N = 10^6 (issue 23)
    log_likelihood = [float(jnp.sum(gammaln(w) - gammaln(w + total)) + jnp.sum(gammaln(w * m + n) - gammaln(w * m)))
                      for w in _STRENGTH_GRID]
    return float(_STRENGTH_GRID[int(np.argmax(log_likelihood))])


# ---------------------------------------------------------------------------------------------------
# dataset


def logs_to_dataset(
    logs: CallLogs,
    estimate: TransitionEstimate,
    *,
    budget: int,
    discount: float,
    trajectories,
    state_names=None,
    attrs: dict[str, Any] | None = None,
) -> RMABDataset:
    """An `RMABDataset` of the estimated transitions, expert trajectories and the beneficiary table.

    ``trajectories`` is `Trajectories` ``(J, H, N)`` or an `~bayes_rmab.workflow.experts.ExpertTrajectories`,
    whose provenance attrs are recorded; ``attrs`` adds more.  The dataset's attrs also say where the
    logs came from and how the transitions were estimated, and it records the estimate's counts,
    Dirichlet parameters, group rows and prior strength (so a fit can propagate their uncertainty).
    """
    expert_attrs: dict[str, Any] = {}
    if hasattr(trajectories, "trajectories") and hasattr(trajectories, "attrs"):
        trajectories, expert_attrs = trajectories.trajectories, dict(trajectories.attrs)
    if not isinstance(trajectories, Trajectories):
        raise TypeError(f"trajectories must be Trajectories or ExpertTrajectories; got {type(trajectories).__name__}")
    n_arms = len(logs.arm_ids)
    if estimate.transitions.shape[0] != n_arms:
        raise ValueError(
            f"the estimate has {estimate.transitions.shape[0]} arms but the logs have N={n_arms} beneficiaries"
        )
    problem = RMAB(estimate.transitions, budget, discount)
    provenance = {
        "source_logs": logs.logs_path,
        "source_beneficiaries": logs.beneficiaries_path,
        "source_weeks": f"{int(logs.weeks[0])}..{int(logs.weeks[-1])}",
        "transitions_estimate": "Dirichlet posterior mean of the logged transitions, pooled "
        + ("within risk groups" if estimate.pooled_within_groups else "over the whole cohort"),
        "transitions_prior_strength": float(estimate.prior_strength),
    }
    if estimate.notes:
        provenance["transitions_notes"] = " | ".join(estimate.notes)
    # the observation model `fit` chooses by default (kind=None): experts who name exactly K a week
    exactly_k = trajectories.pulls_exactly(budget)
    provenance["expert_likelihood"] = "exact_k" if exactly_k else "bernoulli"
    provenance["expert_likelihood_reason"] = (
        f"every fully reviewed step of the expert trajectories names exactly K={budget}" if exactly_k
        else f"some steps of the expert trajectories name fewer than K={budget}, or none is reviewed in full")
    if trajectories.observed is not None:
        provenance["expert_reviewed_decisions"] = int(trajectories.observed.sum())
    return RMABDataset(
        problem,
        trajectories,
        arm_ids=np.asarray(logs.arm_ids),
        state_names=state_names,
        risk_groups=np.asarray(logs.risk_groups),
        features=logs.features,
        feature_names=logs.feature_names,
        transition_counts=estimate.counts,
        transition_concentration=estimate.alpha,
        group_transitions=estimate.group_transitions,
        transition_prior_strength=estimate.prior_strength,
        attrs={**provenance, **expert_attrs, **(attrs or {})},
    )


def simulate_call_logs(key, transitions, *, weeks: int, call_rate: float, risk_groups=None):
    """Call logs under a random calling rule.  transitions: (N, M, 2, M) -> `CallLogs`.

    Each week each beneficiary is called independently with probability ``call_rate`` (the rule a
    programme without a planner might follow); first states are uniform.  Beneficiaries are ``b0``,
    ``b1``, ..., weeks ``0..T-1``, all in one risk group ``"all"`` unless ``risk_groups`` (N,) says
    otherwise.  For studies of how well transitions estimated from such logs
    (`estimate_transitions`) serve a fit.
    """
    import jax  # here, not at the top: reading logs must not wait for JAX (the command line's input errors)
    import jax.numpy as jnp

    transitions = np.asarray(transitions, dtype=np.float64)
    if not (isinstance(weeks, (int, np.integer)) and weeks >= 2):
        raise ValueError(f"weeks must be an integer >= 2 (a transition needs two weeks); got {weeks!r}")
    if not 0 < call_rate <= 1:
        raise ValueError(f"call_rate must be in (0, 1]; got {call_rate!r}")
    n_arms, n_states = transitions.shape[:2]
    state_key, call_key, move_key = jax.random.split(key, 3)
    start = jax.random.randint(state_key, (n_arms,), 0, n_states)
    calls = jax.random.bernoulli(call_key, call_rate, (weeks, n_arms)).astype(jnp.int32)
    arms = jnp.arange(n_arms)
    table = jnp.log(jnp.asarray(transitions))

    def week(states, inputs):
        called, week_key = inputs
        following = jax.random.categorical(week_key, table[arms, states, called], axis=-1)
        return following, states

    _, states = jax.lax.scan(week, start, (calls, jax.random.split(move_key, weeks)))
    groups = np.full(n_arms, "all") if risk_groups is None else np.asarray(risk_groups)
    return CallLogs(np.array([f"b{i}" for i in range(n_arms)]), np.arange(weeks), np.asarray(states, dtype=np.int64),
                    np.asarray(calls, dtype=np.int64), groups, n_states=n_states)
