"""Reading call logs (every kind of bad input), estimating transitions, and building a dataset."""

import numpy as np
import pytest

from bayes_rmab.workflow.cohort import demo_cohort, simulate_current_rule, write_demo_csvs
from bayes_rmab.core.data import load_dataset, save_dataset
from bayes_rmab.workflow.experts import edit_weeks
from bayes_rmab.workflow.ingest import CallLogs, InputError, estimate_transitions, logs_to_dataset, read_logs

BENEFICIARIES = "id,risk_group,age\nA,low,1.5\nB,high,-0.5\nC,high,0.0\n"


def _logs_text(rows):
    return "id,week,state,called\n" + "".join(f"{r}\n" for r in rows)


def _good_rows():
    # 3 beneficiaries x weeks 1..3; row r of this list is line r + 2 of the file
    return [f"{i},{w},{(w + k) % 2},{int(k == w % 3)}" for k, i in enumerate("ABC") for w in (1, 2, 3)]


def _write(tmp_path, logs_rows=None, beneficiaries=BENEFICIARIES, logs_text=None):
    logs_path, beneficiaries_path = tmp_path / "logs.csv", tmp_path / "beneficiaries.csv"
    logs_path.write_text(logs_text if logs_text is not None else _logs_text(logs_rows or _good_rows()))
    beneficiaries_path.write_text(beneficiaries)
    return logs_path, beneficiaries_path


def _error(tmp_path, **kwargs) -> InputError:
    budget = kwargs.pop("budget", None)
    logs_path, beneficiaries_path = _write(tmp_path, **kwargs)
    with pytest.raises(InputError) as caught:
        read_logs(logs_path, beneficiaries_path, budget=budget)
    return caught.value


def _check(error: InputError, file: str, row, column, *words):
    message = str(error)
    assert error.file.endswith(file) and file in message, message
    assert error.row == row and (row is None or f"row {row}" in message), message
    assert error.column == column and (column is None or f"column {column!r}" in message), message
    for word in words:
        assert word in message, message


def test_good_files_read_into_a_grid(tmp_path):
    logs = read_logs(*_write(tmp_path), budget=1)
    assert logs.arm_ids.tolist() == ["A", "B", "C"]
    assert logs.weeks.tolist() == [1, 2, 3]
    assert logs.states.shape == logs.calls.shape == (3, 3)
    # arm k, week w: state (w + k) % 2, called iff k == w % 3
    for k in range(3):
        for w in (1, 2, 3):
            assert logs.states[w - 1, k] == (w + k) % 2 and logs.calls[w - 1, k] == int(k == w % 3)
    assert logs.risk_groups.tolist() == ["low", "high", "high"]
    np.testing.assert_array_equal(logs.features, [[1.5], [-0.5], [0.0]])
    assert logs.feature_names.tolist() == ["age"]


def test_rows_in_any_order_and_extra_columns(tmp_path):
    rows = _good_rows()[::-1]
    text = "week,called,id,note,state\n" + "".join(
        f"{w},{c},{i},x,{s}\n" for i, w, s, c in (r.split(",") for r in rows)
    )
    reference = read_logs(*_write(tmp_path))
    (tmp_path / "shuffled").mkdir()
    logs = read_logs(*_write(tmp_path / "shuffled", logs_text=text))
    np.testing.assert_array_equal(logs.states, reference.states)
    np.testing.assert_array_equal(logs.calls, reference.calls)
    assert logs.ignored_columns == ("note",)


def test_missing_log_column(tmp_path):
    text = "id,week,state\nA,1,0\n"
    _check(_error(tmp_path, logs_text=text), "logs.csv", 1, "called", "no column 'called'")


def test_missing_beneficiary_column(tmp_path):
    error = _error(tmp_path, beneficiaries="id,age\nA,1\n")
    _check(error, "beneficiaries.csv", 1, "risk_group", "no column 'risk_group'")


def test_missing_week_in_the_middle(tmp_path):
    rows = _good_rows()
    del rows[4]  # B week 2; B week 1 is line 5
    _check(_error(tmp_path, logs_rows=rows), "logs.csv", 5, "week", "'B'", "no row for week 2", "after week 1")


def test_missing_last_week(tmp_path):
    rows = _good_rows()
    del rows[8]  # C week 3; C week 2 is line 9
    _check(_error(tmp_path, logs_rows=rows), "logs.csv", 9, "week", "'C'", "no row for week 3")


def test_duplicate_row(tmp_path):
    rows = _good_rows()
    rows.insert(3, "A,2,1,0")  # line 5 repeats A week 2 of line 3
    _check(_error(tmp_path, logs_rows=rows), "logs.csv", 5, "week", "second row for week 2", "row 3")


def test_duplicate_beneficiary(tmp_path):
    error = _error(tmp_path, beneficiaries=BENEFICIARIES + "A,high,2\n")
    _check(error, "beneficiaries.csv", 5, "id", "'A' appears again", "row 2")


def test_unknown_id(tmp_path):
    rows = _good_rows() + ["Z,1,0,0"]
    _check(_error(tmp_path, logs_rows=rows), "logs.csv", 11, "id", "'Z' is not in the beneficiary table")


def test_beneficiary_without_logs(tmp_path):
    error = _error(tmp_path, beneficiaries=BENEFICIARIES + "D,low,3\n")
    _check(error, "beneficiaries.csv", 5, "id", "'D' has no rows in")


@pytest.mark.parametrize("value, words", [("2", "outside 0..1"), ("-1", "outside 0..1"), ("1.5", "not a whole number")])
def test_state_out_of_range(tmp_path, value, words):
    rows = _good_rows()
    rows[6] = f"C,1,{value},0"  # line 8
    _check(_error(tmp_path, logs_rows=rows), "logs.csv", 8, "state", words)


def test_called_not_zero_or_one(tmp_path):
    rows = _good_rows()
    rows[2] = "A,3,0,2"  # line 4
    _check(_error(tmp_path, logs_rows=rows), "logs.csv", 4, "called", "must be 0 or 1")


def test_more_calls_than_budget(tmp_path):
    rows = _good_rows()
    rows[3] = "B,1,0,1"  # week 1 now has calls at lines 5 (B) and 8 (C); the second breaks K = 1
    rows[6] = "C,1,1,1"
    _check(_error(tmp_path, logs_rows=rows, budget=1), "logs.csv", 8, "called", "week 1", "budget K=1")


@pytest.mark.parametrize("column, position", [("week", 1), ("state", 2), ("called", 3)])
def test_non_numeric_log_value(tmp_path, column, position):
    rows = _good_rows()
    fields = rows[5].split(",")  # line 7
    fields[position] = "abc"
    rows[5] = ",".join(fields)
    _check(_error(tmp_path, logs_rows=rows), "logs.csv", 7, column, "'abc' is not a number")


def test_non_numeric_feature(tmp_path):
    error = _error(tmp_path, beneficiaries="id,risk_group,age\nA,low,1\nB,high,old\nC,high,2\n")
    _check(error, "beneficiaries.csv", 3, "age", "'old' is not a number")


def test_empty_value(tmp_path):
    rows = _good_rows()
    rows[1] = "A,2,,0"  # line 3
    _check(_error(tmp_path, logs_rows=rows), "logs.csv", 3, "state", "empty")


def test_short_row(tmp_path):
    rows = _good_rows()
    rows[0] = "A,1,0"  # line 2
    _check(_error(tmp_path, logs_rows=rows), "logs.csv", 2, "called", "3 fields")


@pytest.mark.parametrize("which", ["logs", "beneficiaries"])
def test_empty_file(tmp_path, which):
    kwargs = {"logs_text": ""} if which == "logs" else {"beneficiaries": ""}
    _check(_error(tmp_path, **kwargs), f"{which}.csv", 1, None, "empty")


def test_header_only(tmp_path):
    _check(_error(tmp_path, logs_text="id,week,state,called\n"), "logs.csv", 2, None, "no log rows")


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_logs(tmp_path / "nope.csv", tmp_path / "beneficiaries.csv")


def test_blank_lines_are_skipped_and_line_numbers_stay_true(tmp_path):
    rows = _good_rows()
    text = "id,week,state,called\n\n" + "\n".join(rows[:3]) + "\nA,4,7,0\n"  # the bad row is line 6
    _check(_error(tmp_path, logs_text=text), "logs.csv", 6, "state", "outside")


# ---------------------------------------------------------------------------------------------------
# estimation


def _random_logs(seed, transitions, groups, weeks, call_rate=0.3):
    """Logs simulated directly (independent of the cohort code): each arm called with probability call_rate."""
    rng = np.random.default_rng(seed)
    n, m = transitions.shape[:2]
    states = np.zeros((weeks, n), np.int64)
    calls = (rng.random((weeks, n)) < call_rate).astype(np.int64)
    states[0] = rng.integers(0, m, n)
    for t in range(weeks - 1):
        p = transitions[np.arange(n), states[t], calls[t]]
        states[t + 1] = (rng.random((n, 1)) > np.cumsum(p, -1)).sum(-1)
    return CallLogs(
        arm_ids=np.array([f"x{i}" for i in range(n)]),
        weeks=np.arange(1, weeks + 1),
        states=states,
        calls=calls,
        risk_groups=np.asarray(groups),
        n_states=m,
    )


def _random_transitions(rng, n, m):
    return rng.dirichlet(np.ones(m), size=(n, m, 2))


def test_estimate_recovers_known_transitions():
    """Every row has hundreds of observations: each posterior mean is within 4.5 binomial standard
    errors plus the prior's largest pull, w / (n + w), of the truth.  Per entry a 4.5-sigma miss has
    probability < 1e-5, so over the 72 entries this fails with probability < 1e-3 when the code is right."""
    rng = np.random.default_rng(0)
    truth = _random_transitions(rng, 4, 3)
    logs = _random_logs(1, truth, ["a", "a", "b", "b"], 8000)
    estimate = estimate_transitions(logs, prior_strength=1.0)
    n = estimate.counts.sum(-1, keepdims=True)
    assert n.min() > 200
    tolerance = 4.5 * np.sqrt(truth * (1 - truth) / n) + 1.0 / (n + 1.0)
    assert np.all(np.abs(estimate.transitions - truth) <= tolerance)


def test_rows_sum_to_one_and_alpha_is_the_posterior():
    rng = np.random.default_rng(2)
    logs = _random_logs(3, _random_transitions(rng, 6, 3), ["a"] * 3 + ["b"] * 3, 12)
    estimate = estimate_transitions(logs, prior_strength=4.0)
    np.testing.assert_allclose(estimate.transitions.sum(-1), 1.0, atol=1e-12)
    assert np.all(estimate.transitions > 0)
    np.testing.assert_allclose(estimate.alpha.sum(-1), 4.0 + estimate.counts.sum(-1))
    np.testing.assert_allclose(estimate.transitions, estimate.alpha / estimate.alpha.sum(-1, keepdims=True))
    np.testing.assert_array_equal(estimate.group_counts[0], estimate.counts[:3].sum(0))


def test_pooling_shrinks_thin_arms_to_their_group():
    rng = np.random.default_rng(4)
    truth = _random_transitions(rng, 6, 2)
    logs = _random_logs(5, truth, ["a"] * 3 + ["b"] * 3, 400)
    calls = np.array(logs.calls)
    calls[:, 0] = 0  # arm 0 is never called: its call rows are its group's
    calls[-1, 1] = 1  # arm 1 is called only in the last week, which has no outcome: no observation either
    logs = logs._replace(calls=calls)
    estimate = estimate_transitions(logs, prior_strength=5.0)
    assert estimate.counts[0, :, 1].sum() == 0
    group_a = list(estimate.groups).index("a")
    np.testing.assert_allclose(estimate.transitions[0, :, 1], estimate.group_transitions[group_a, :, 1])
    # thin (a few observations): stronger pooling moves an arm's row closer to its group's
    short = logs._replace(states=logs.states[:8], calls=logs.calls[:8], weeks=logs.weeks[:8])
    distances = []
    for strength in (0.5, 5.0, 50.0):
        e = estimate_transitions(short, prior_strength=strength)
        g = [list(e.groups).index(x) for x in short.risk_groups]
        distances.append(np.abs(e.transitions - e.group_transitions[g]).sum())
    assert distances[0] > distances[1] > distances[2]
    # data-rich arms stay near their own frequencies whatever the pooling
    rich = estimate_transitions(logs, prior_strength=5.0).transitions[3:, :, 0]
    frequencies = estimate.counts[3:, :, 0] / estimate.counts[3:, :, 0].sum(-1, keepdims=True)
    np.testing.assert_allclose(rich, frequencies, atol=0.05)


def test_no_calls_from_a_state_falls_back_to_passive_and_says_so():
    rng = np.random.default_rng(6)
    logs = _random_logs(7, _random_transitions(rng, 4, 2), ["a", "a", "b", "b"], 50)
    calls = np.where(logs.states == 1, 0, logs.calls)  # nobody is ever called while in state 1
    estimate = estimate_transitions(logs._replace(calls=calls))
    assert any("state 1" in note and "passive" in note for note in estimate.notes)
    np.testing.assert_allclose(estimate.group_transitions[:, 1, 1], estimate.group_transitions[:, 1, 0], atol=0.2)
    np.testing.assert_allclose(estimate.transitions.sum(-1), 1.0)


def test_a_group_never_called_in_a_state_keeps_its_own_passive_row_moved_by_the_call_effect():
    """Group 'a' almost always moves to state 1, group 'b' rarely; a call raises P(0→1) in both.
    Nobody in 'a' is called in state 0, so that call row has no data: it must stay near 'a''s own passive
    row (raised by the population's effect), not fall to the population's call row, which is mostly 'b''s."""
    n, m = 8, 2
    transitions = np.zeros((n, m, 2, m))
    to_one = np.where(np.arange(n) < 4, 0.9, 0.2)[:, None]  # passive P(s -> 1): 'a' then 'b'
    called = np.minimum(to_one + 0.3 * (1 - to_one), 0.99)
    transitions[:, :, 0, 1], transitions[:, :, 1, 1] = to_one, called
    transitions[..., 0] = 1 - transitions[..., 1]
    logs = _random_logs(13, transitions, ["a"] * 4 + ["b"] * 4, 300, call_rate=0.3)
    calls = np.array(logs.calls)
    calls[:, :4] = np.where(logs.states[:, :4] == 0, 0, calls[:, :4])  # 'a' never called in state 0
    estimate = estimate_transitions(logs._replace(calls=calls), prior_strength=5.0)
    a = list(estimate.groups).index("a")
    assert estimate.group_counts[a, 0, 1].sum() == 0
    passive, call = estimate.group_transitions[a, 0, 0, 1], estimate.group_transitions[a, 0, 1, 1]
    population = estimate.counts.sum(0)
    mu = (population + 1.0) / (population.sum(-1, keepdims=True) + m)
    assert mu[0, 1, 1] < 0.6 < passive  # the population's call row is far below 'a''s passive row
    assert passive <= call <= 1.0  # the call helps, as it does in every group's data
    # its value: 'a''s passive odds times the population's odds ratio of a call (the ratio form, for M = 2)
    odds_ratio = (mu[0, 1, 1] / mu[0, 1, 0]) / (mu[0, 0, 1] / mu[0, 0, 0])
    expected = passive / (1 - passive) * odds_ratio
    np.testing.assert_allclose(call / (1 - call), expected, rtol=1e-10)


def test_logs_without_calls_are_an_error():
    rng = np.random.default_rng(8)
    logs = _random_logs(9, _random_transitions(rng, 3, 2), ["a"] * 3, 10, call_rate=0.0)
    with pytest.raises(InputError, match="effect of a call cannot be estimated"):
        estimate_transitions(logs)


def test_min_observations_names_the_thin_group_row():
    rng = np.random.default_rng(10)
    logs = _random_logs(11, _random_transitions(rng, 4, 2), ["a", "a", "b", "b"], 6)
    with pytest.raises(InputError, match="risk group 'a'|risk group 'b'"):
        estimate_transitions(logs, min_observations=1000)


# ---------------------------------------------------------------------------------------------------
# round trip and dataset


def test_demo_csvs_round_trip(tmp_path):
    cohort = demo_cohort(0, n_per_group=(4, 5, 3), budget=3, weeks=7, current_rule="weighted")
    logs_path, beneficiaries_path = write_demo_csvs(tmp_path, cohort, 1)
    logs = read_logs(logs_path, beneficiaries_path, budget=3)
    states, calls = simulate_current_rule(cohort, 1)
    np.testing.assert_array_equal(logs.states, states)
    np.testing.assert_array_equal(logs.calls, calls)
    np.testing.assert_array_equal(logs.arm_ids, cohort.arm_ids)
    np.testing.assert_array_equal(logs.risk_groups, cohort.risk_groups)
    np.testing.assert_allclose(logs.features, cohort.features, atol=1e-6)
    assert logs.weeks.tolist() == list(range(1, 8))
    with pytest.raises(FileExistsError):
        write_demo_csvs(tmp_path, cohort, 1)


def test_logs_to_dataset_records_provenance(tmp_path):
    cohort = demo_cohort(0, n_per_group=(4, 5, 3), budget=3, weeks=8, current_rule="weighted")
    logs = read_logs(*write_demo_csvs(tmp_path, cohort, 1), budget=3)
    estimate = estimate_transitions(logs)
    experts = edit_weeks(logs, key=2)
    dataset = logs_to_dataset(
        logs, estimate, budget=3, discount=0.95, trajectories=experts, state_names=list(cohort.state_names)
    )
    save_dataset(dataset, tmp_path / "data.nc")
    loaded = load_dataset(tmp_path / "data.nc")
    np.testing.assert_allclose(loaded.problem.transitions, estimate.transitions)
    np.testing.assert_array_equal(loaded.trajectories.actions, experts.trajectories.actions)
    np.testing.assert_array_equal(loaded.arm_ids, cohort.arm_ids)
    assert loaded.attrs["expert_method"] == "edit_weeks" and loaded.attrs["expert_seed"] == 2
    assert loaded.attrs["source_logs"].endswith("logs.csv")
    assert loaded.attrs["transitions_prior_strength"] == estimate.prior_strength


@pytest.mark.parametrize("strength", [1.0, 8.0, 60.0])
def test_prior_strength_grid_point_by_point_is_the_broadcast_form(strength):
    """`estimate_prior_strength` evaluates its grid one value at a time (the (grid, rows, M) arrays were
    1 GiB each at N = 10^6); against the broadcast form it replaced, written here: the same grid value
    picked, on Dirichlet-multinomial counts of a known strength."""
    from jax.scipy.special import gammaln

    from bayes_rmab.workflow.ingest import _STRENGTH_GRID, estimate_prior_strength

    rng = np.random.default_rng(int(strength))
    prior = rng.dirichlet([2.0, 2.0], size=(400, 2, 2))
    rows = np.stack([rng.dirichlet(strength * p) for p in prior.reshape(-1, 2)]).reshape(prior.shape)
    counts = np.stack([rng.multinomial(rng.integers(0, 9), r) for r in rows.reshape(-1, 2)]).reshape(prior.shape)
    totals = counts.sum(-1)
    keep = totals >= 2
    n, m, w = counts[keep].astype(float), prior[keep], _STRENGTH_GRID[:, None, None]
    broadcast = (gammaln(w[..., 0]) - gammaln(w[..., 0] + totals[keep])).sum(-1) + (
        gammaln(w * m + n) - gammaln(w * m)).sum((-1, -2))
    assert estimate_prior_strength(counts, prior) == float(_STRENGTH_GRID[int(np.argmax(np.asarray(broadcast)))])


# ---------------------------------------------------------------------------------------------------
# the streamed reader (issue 23: 26 million rows in bounded memory) against a whole-file reference


def _reference_grid(logs_path, beneficiaries_path):
    """The logs read the plain way, independently of `read_logs`: every row of the whole file decoded at
    once, ids looked up in the beneficiary table, the values put in a (weeks, N) grid."""
    import csv
    import io

    beneficiaries = list(csv.DictReader(io.StringIO(beneficiaries_path.read_bytes().decode("utf-8-sig"), newline="")))
    index = {row["id"]: i for i, row in enumerate(beneficiaries)}
    rows = [row for row in csv.DictReader(io.StringIO(logs_path.read_bytes().decode("utf-8-sig"), newline=""))
            if any(value.strip() for value in row.values())]
    weeks = [int(row["week"]) for row in rows]
    states = np.zeros((max(weeks) - min(weeks) + 1, len(index)), np.int64)
    calls = np.zeros_like(states)
    for row, week in zip(rows, weeks):
        states[week - min(weeks), index[row["id"]]] = int(row["state"])
        calls[week - min(weeks), index[row["id"]]] = int(row["called"])
    return [row["id"] for row in beneficiaries], np.arange(min(weeks), max(weeks) + 1), states, calls


def test_streamed_reading_gives_the_whole_file_reading(tmp_path, monkeypatch):
    """A file of several of the reader's blocks (the UTF-8 check's shrunk to 7 bytes, the text reader's
    8 KiB), with a BOM, CRLF line ends, blank lines, an ignored column and rows in random order: the
    same grid as the whole file read at once, the dataset built from it the same as from that grid."""
    import bayes_rmab.workflow.ingest as ingest

    monkeypatch.setattr(ingest, "_UTF8_BLOCK", 7)
    rng = np.random.default_rng(3)
    n, weeks = 150, 12
    states, calls = rng.integers(0, 3, (weeks, n)), (rng.random((weeks, n)) < 0.1).astype(int)
    ids = [f"b{i:03d}" for i in range(n)]
    order = rng.permutation(weeks * n)
    lines = [f"{ids[k % n]},{5 + k // n},{states[k // n, k % n]},{calls[k // n, k % n]},\"note, {k}\"" for k in order]
    for position in rng.choice(len(lines), 20, replace=False):
        lines[position] += "\r\n"  # a blank line after it
    logs_path, beneficiaries_path = tmp_path / "logs.csv", tmp_path / "beneficiaries.csv"
    logs_path.write_bytes(("\ufeffid,week,state,called,note\r\n" + "\r\n".join(lines) + "\r\n").encode())
    beneficiaries_path.write_text("id,risk_group\n" + "".join(f"{i},g{k % 3}\n" for k, i in enumerate(ids)))
    assert logs_path.stat().st_size > 4 * 8192
    logs = read_logs(logs_path, beneficiaries_path, n_states=3)
    arm_ids, week_numbers, grid_states, grid_calls = _reference_grid(logs_path, beneficiaries_path)
    assert logs.arm_ids.tolist() == arm_ids and logs.ignored_columns == ("note",)
    np.testing.assert_array_equal(logs.weeks, week_numbers)
    np.testing.assert_array_equal(logs.states, grid_states)
    np.testing.assert_array_equal(logs.calls, grid_calls)
    assert logs.states.dtype == logs.calls.dtype == np.int64
    reference = logs._replace(states=grid_states, calls=grid_calls)
    budget = int(grid_calls.sum(1).max())
    ours = logs_to_dataset(logs, estimate_transitions(logs), budget=budget, discount=0.9,
                           trajectories=_logged(logs, budget))
    theirs = logs_to_dataset(reference, estimate_transitions(reference), budget=budget, discount=0.9,
                             trajectories=_logged(reference, budget))
    np.testing.assert_array_equal(ours.problem.transitions, theirs.problem.transitions)
    np.testing.assert_array_equal(ours.transition_counts, theirs.transition_counts)
    np.testing.assert_array_equal(ours.transition_concentration, theirs.transition_concentration)
    assert ours.transition_prior_strength == theirs.transition_prior_strength


def _logged(logs, budget):
    from bayes_rmab.core.problem import Trajectories

    return Trajectories(logs.states[None], logs.calls[None], logs.n_states, budget)


@pytest.mark.parametrize("case, line, column, words", [
    # a repeated (beneficiary, week) at line 5, a bad state after it: the repeat
    ("repeat first", 5, "week", ("second row for week 2", "row 3")),
    # the bad state at line 4, the repeat after it: the state
    ("state first", 4, "state", ("state 7 is outside",)),
    # the second call of week 1 (budget 1) at line 5, the repeat after it: the budget
    ("budget first", 5, "called", ("week 1 has more calls than the budget K=1", "call 2")),
    # the repeat is itself the call over the budget: the repeat, the check the row-by-row reader made first
    ("both on one row", 5, "week", ("second row for week 1", "row 2")),
])
def test_the_first_bad_row_is_named_whichever_check_finds_it(tmp_path, case, line, column, words):
    rows = {
        "repeat first": ["A,1,0,0", "A,2,0,0", "A,3,0,0", "A,2,1,0", "B,1,7,0"],
        "state first": ["A,1,0,0", "A,2,0,0", "B,1,7,0", "A,2,0,0"],
        "budget first": ["A,1,0,1", "A,2,0,0", "A,3,0,0", "B,1,0,1", "A,2,0,0"],
        "both on one row": ["A,1,0,1", "A,2,0,0", "A,3,0,0", "A,1,0,1"],
    }[case]
    _check(_error(tmp_path, logs_rows=rows, budget=1), "logs.csv", line, column, *words)


def test_a_byte_that_is_not_utf8_is_named_across_blocks(tmp_path, monkeypatch):
    import bayes_rmab.workflow.ingest as ingest

    monkeypatch.setattr(ingest, "_UTF8_BLOCK", 5)
    text = _logs_text(_good_rows()).encode()
    bad = text.index(b"C,1")  # line 8; a bad state before it, whose error must not come first
    raw = text[:10] + text[10:bad].replace(b"A,2,1", b"A,2,9") + b"\xff" + text[bad:]
    logs_path, beneficiaries_path = _write(tmp_path)
    logs_path.write_bytes(raw)
    with pytest.raises(InputError) as caught:
        read_logs(logs_path, beneficiaries_path)
    _check(caught.value, "logs.csv", 8, None, f"byte {bad} is not UTF-8")
