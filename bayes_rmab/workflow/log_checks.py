"""The checks of call-log rows that look across rows, on whole arrays (`bayes_rmab.workflow.ingest.read_logs`).

A second row of the same beneficiary and week, and a week with more calls than the budget, were
found row by row with a dict of every (beneficiary, week) seen, which with the rows' Python lists held
over 100 bytes a row: most of the 4.9 GiB that reading 26 million rows held (issue 23).  Here they are found once the rows are read, by
sorting: what they return is the *first* offending row in file order, so the error the reader raises
names the same row as the row-by-row check did.
"""

from __future__ import annotations

import numpy as np

__all__ = ["first_over_budget", "first_repeat"]


def first_repeat(ids: np.ndarray, weeks: np.ndarray) -> tuple[int, int] | None:
    """The first row whose (beneficiary, week) an earlier row already has.

    Parameters
    ----------
    ids, weeks : (rows,) int, each row's beneficiary and week, in file order

    Returns
    -------
    (row, first) positions (0-based, file order) of that row and of the earlier row with the same
    pair, or None when every pair is distinct.
    """
    ids, weeks = np.asarray(ids), np.asarray(weeks)
    if ids.size < 2:
        return None
    order = np.lexsort((weeks, ids))  # stable: the rows of one pair stay in file order
    same = ids[order[1:]] == ids[order[:-1]]
    same &= weeks[order[1:]] == weeks[order[:-1]]
    if not same.any():
        return None
    row = int(order[1:][same].min())  # every row but the first of its pair repeats it; the earliest
    first = int(np.flatnonzero((ids == ids[row]) & (weeks == weeks[row]))[0])
    return row, first


def first_over_budget(weeks: np.ndarray, calls: np.ndarray, budget: int) -> int | None:
    """The first row (0-based, file order) that is call ``budget + 1`` of its week, or None.

    Parameters
    ----------
    weeks, calls : (rows,) int, each row's week and whether it is a call (0/1), in file order
    budget : the most calls a week may have
    """
    called = np.flatnonzero(np.asarray(calls))
    weeks_called = np.asarray(weeks)[called]
    order = np.argsort(weeks_called, kind="stable")  # by week, then file order
    ordered = weeks_called[order]
    rank = np.arange(ordered.size) - np.searchsorted(ordered, ordered, side="left")  # 0-based call of its week
    over = order[rank >= budget]
    return None if over.size == 0 else int(called[over.min()])
