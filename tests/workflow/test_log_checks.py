"""The across-row checks of call logs against a row-by-row reference on random small arrays."""

import numpy as np
import pytest

from bayes_rmab.workflow.log_checks import first_over_budget, first_repeat


def _repeat_row_by_row(ids, weeks):
    seen = {}
    for row, pair in enumerate(zip(ids.tolist(), weeks.tolist())):
        if pair in seen:
            return row, seen[pair]
        seen[pair] = row
    return None


def _over_row_by_row(weeks, calls, budget):
    count = {}
    for row, (week, called) in enumerate(zip(weeks.tolist(), calls.tolist())):
        if called:
            count[week] = count.get(week, 0) + 1
            if count[week] > budget:
                return row
    return None


@pytest.mark.parametrize("seed", range(40))
def test_the_same_rows_as_the_row_by_row_checks(seed):
    rng = np.random.default_rng(seed)
    rows = int(rng.integers(0, 40))
    ids = rng.integers(0, int(rng.integers(1, 30)), rows).astype(np.int32)
    weeks = rng.integers(-3, int(rng.integers(-2, 6)), rows).astype(np.int64) * (10**15 if seed % 5 == 0 else 1)
    calls = (rng.random(rows) < rng.random()).astype(np.int8)
    budget = int(rng.integers(0, 5))
    assert first_repeat(ids, weeks) == _repeat_row_by_row(ids, weeks)
    assert first_over_budget(weeks, calls, budget) == _over_row_by_row(weeks, calls, budget)


def test_found_and_not_found():
    assert first_repeat(np.array([0, 1, 0, 1]), np.array([5, 5, 6, 5])) == (3, 1)
    assert first_repeat(np.array([0, 1, 0]), np.array([5, 5, 6])) is None
    assert first_over_budget(np.array([1, 2, 1, 1, 2]), np.array([1, 1, 0, 1, 1]), 1) == 3
    assert first_over_budget(np.array([1, 2, 1]), np.array([1, 1, 0]), 1) is None
