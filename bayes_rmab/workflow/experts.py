"""Expert trajectories for field data, built the two ways the seed proposes.

* `edit_weeks`: health experts edit the real weeks of the call logs, e.g. "move half of the calls
  that went to low-risk beneficiaries to high-risk ones".  The states are the observed states and
  every week keeps exactly its number of calls.
* `ideal_patterns`: experts state, per risk group, how strongly they want a beneficiary in each
  state to be called; trajectories are simulated on the known (or estimated) transitions with an
  expert who calls, each week, the ``K`` beneficiaries of highest priority.

Both are reproducible from ``key`` (a JAX PRNG key or a non-negative integer seed) and return, beside
the `Trajectories`, a dict of provenance attributes (method, parameters, seed) ready for
``RMABDataset.attrs``; their keys start with ``expert_`` so that they sit beside ingestion attributes.
"""

from __future__ import annotations

import json
from typing import Any, Mapping, NamedTuple

import numpy as np

from bayes_rmab.core.problem import RMAB, Trajectories, parse_initial_states

__all__ = ["ExpertTrajectories", "edit_weeks", "ideal_patterns", "numpy_generator", "stationary_distribution"]


class ExpertTrajectories(NamedTuple):
    """Expert trajectories and how they were made."""

    trajectories: Trajectories  # states and actions (J, H, N)
    attrs: dict[str, Any]  # provenance for RMABDataset.attrs: str, int and float values only


def edit_weeks(
    logs,
    *,
    budget: int | None = None,
    move_from: str = "low",
    move_to: str = "high",
    rate: float = 0.5,
    prefer_state: int | None = 0,
    segment_weeks: int | None = None,
    key,
) -> ExpertTrajectories:
    """The observed weeks with a share of the calls moved from one risk group to another.

    Each call that went to a ``move_from`` beneficiary is moved, independently with probability
    ``rate``, to a ``move_to`` beneficiary who has no call that week.  The receiver is drawn uniformly
    at random among the uncalled ``move_to`` beneficiaries in state ``prefer_state`` (by default 0, the
    non-engaged: that is whom a health worker would follow up first); when none is left, among the
    other uncalled ``move_to`` beneficiaries; when none at all is left, the call stays where it was and
    is counted in ``attrs["expert_calls_blocked"]``.  So every week keeps exactly its number of calls.

    The states are the observed ones: the edit says what the experts *would have done* in each
    observed week, which is what the likelihood of expert actions conditions on.

    Parameters
    ----------
    logs : CallLogs
        From `bayes_rmab.workflow.ingest.read_logs`: states and calls ``(T, N)``, risk groups ``(N,)``.
    budget : int, optional
        ``K`` of the returned trajectories; by default the logs' budget, else the largest number of
        calls in any week.
    move_from, move_to : str
        Risk groups, both present in the logs and different.
    rate : float in [0, 1]
        Probability that each call to a ``move_from`` beneficiary is moved.
    prefer_state : int or None
        State whose ``move_to`` beneficiaries receive moved calls first; None for no preference.
    segment_weeks : int, optional
        Cut the ``T`` weeks into ``J = T / segment_weeks`` trajectories of ``H = segment_weeks`` steps
        (``T`` must be a multiple); by default one trajectory of ``H = T`` steps.
    key : JAX PRNG key or int

    Returns
    -------
    ExpertTrajectories with trajectories ``(J, H, N)`` and provenance attrs.
    """
    generator, seed = numpy_generator(key)
    states = np.asarray(logs.states)
    calls = np.asarray(logs.calls)
    groups = np.asarray(logs.risk_groups).astype(str)
    present = sorted(set(groups.tolist()))
    for name, group in (("move_from", move_from), ("move_to", move_to)):
        if group not in present:
            raise ValueError(f"{name}={group!r} is not a risk group in the logs; the groups are {present}")
    if move_from == move_to:
        raise ValueError(f"move_from and move_to are both {move_from!r}; moving calls within a group changes nothing")
    if not (isinstance(rate, (int, float, np.integer, np.floating)) and 0.0 <= float(rate) <= 1.0):
        raise ValueError(f"rate must be a probability in [0, 1]; got {rate!r}")
    if prefer_state is not None and not (isinstance(prefer_state, (int, np.integer)) and 0 <= prefer_state < logs.n_states):
        raise ValueError(f"prefer_state must be None or a state in 0..{logs.n_states - 1}; got {prefer_state!r}")
    n_weeks = calls.shape[0]
    if budget is None:
        budget = logs.budget if logs.budget is not None else int(max(calls.sum(1).max(), 1))

    source = groups == move_from
    target = groups == move_to
    edited = calls.copy()
    eligible = moved = blocked = 0
    for week in range(n_weeks):
        givers = np.flatnonzero(source & (calls[week] == 1))
        eligible += givers.size
        chosen = givers[generator.random(givers.size) < rate]
        if chosen.size == 0:
            continue
        free = np.flatnonzero(target & (calls[week] == 0))
        if prefer_state is None:
            receivers = generator.permutation(free)
        else:
            preferred = states[week, free] == prefer_state
            receivers = np.concatenate([generator.permutation(free[preferred]), generator.permutation(free[~preferred])])
        n_moves = min(chosen.size, receivers.size)
        edited[week, chosen[:n_moves]] = 0
        edited[week, receivers[:n_moves]] = 1
        moved += n_moves
        blocked += chosen.size - n_moves

    trajectory_states, trajectory_actions = _segments(states, edited, segment_weeks)
    trajectories = Trajectories(trajectory_states, trajectory_actions, logs.n_states, budget)
    attrs = {
        "expert_method": "edit_weeks",
        "expert_description": f"observed weeks; each call to a {move_from!r} beneficiary moved with probability "
        f"{float(rate)} to an uncalled {move_to!r} beneficiary"
        + ("" if prefer_state is None else f", those in state {prefer_state} first"),
        "expert_move_from": move_from,
        "expert_move_to": move_to,
        "expert_rate": float(rate),
        "expert_prefer_state": "none" if prefer_state is None else int(prefer_state),
        "expert_segment_weeks": int(segment_weeks or n_weeks),
        "expert_calls_eligible": int(eligible),
        "expert_calls_moved": int(moved),
        "expert_calls_blocked": int(blocked),
        "expert_seed": seed,
    }
    return ExpertTrajectories(trajectories, attrs)


def ideal_patterns(
    problem: RMAB,
    groups,
    *,
    patterns: Mapping[str, Any],
    weeks: int,
    key,
    n_trajectories: int = 1,
    initial_states=None,
) -> ExpertTrajectories:
    """Trajectories of an expert who calls by a priority per (risk group, state).

    ``patterns[g][s]`` is how strongly the experts want a beneficiary of risk group ``g`` in state
    ``s`` to be called, any real numbers, larger first (e.g. ``{"high": [1.0, 0.2], "medium": [0.6, 0.1],
    "low": [0.3, 0.0]}`` for two states).  Each week the expert calls the ``K = problem.budget``
    beneficiaries of highest priority in their current state, ties broken uniformly at random afresh
    every week; the states then move by ``problem.transitions`` under those calls.

    Parameters
    ----------
    problem : RMAB
        Transitions ``(N, M, 2, M)`` (known, or estimated from the logs) and the budget ``K``.
    groups : (N,) strings
        Risk group of every arm; every group needs an entry in ``patterns``.
    patterns : dict of group -> sequence of M numbers
    weeks : int
        ``H``, steps per trajectory.
    key : JAX PRNG key or int
    n_trajectories : int
        ``J``.
    initial_states : None, "uniform", or int array (N,) or (J, N)
        None draws each arm's first state from the stationary distribution of its passive chain
        (a cohort that has been enrolled a while); ``"uniform"`` draws uniformly.

    Returns
    -------
    ExpertTrajectories with trajectories ``(J, H, N)``, every step calling exactly ``K`` arms.
    """
    generator, seed = numpy_generator(key)
    n_arms, n_states = problem.n_arms, problem.n_states
    groups = np.asarray(groups).astype(str)
    if groups.shape != (n_arms,):
        raise ValueError(f"groups must have shape (N,) = ({n_arms},); got {groups.shape}")
    if not isinstance(patterns, Mapping):
        raise ValueError(f"patterns must be a dict of risk group -> {n_states} priorities; got {type(patterns).__name__}")
    missing = sorted(set(groups.tolist()) - set(patterns))
    if missing:
        raise ValueError(f"patterns has no entry for risk groups {missing}; give {n_states} priorities for each group")
    table = {}
    for group, priorities in patterns.items():
        values = np.asarray(priorities, dtype=object)
        if values.shape != (n_states,) or not all(
            isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and np.isfinite(v) for v in values
        ):
            raise ValueError(
                f"patterns[{group!r}] must be {n_states} finite numbers, one priority per state; got {priorities!r}"
            )
        table[str(group)] = values.astype(np.float64)
    if not (isinstance(weeks, (int, np.integer)) and weeks >= 1):
        raise ValueError(f"weeks must be a positive integer; got {weeks!r}")
    if not (isinstance(n_trajectories, (int, np.integer)) and n_trajectories >= 1):
        raise ValueError(f"n_trajectories must be a positive integer; got {n_trajectories!r}")
    priority = np.stack([table[g] for g in groups])  # (N, M)
    transitions = np.asarray(problem.transitions)
    budget = problem.budget
    arms = np.arange(n_arms)

    current = _initial_states(generator, initial_states, transitions, n_trajectories)  # (J, N)
    states = np.zeros((n_trajectories, weeks, n_arms), np.int32)
    actions = np.zeros((n_trajectories, weeks, n_arms), np.int32)
    for week in range(weeks):
        states[:, week] = current
        for j in range(n_trajectories):
            scores = priority[arms, current[j]]
            # lexsort: last key first; the random key breaks ties among equal priorities
            order = np.lexsort((generator.random(n_arms), -scores))
            actions[j, week, order[:budget]] = 1
        rows = transitions[arms, current, actions[:, week]]  # (J, N, M)
        cumulative = np.cumsum(rows, axis=-1)
        draws = generator.random((n_trajectories, n_arms, 1))
        current = np.minimum((draws > cumulative).sum(-1), n_states - 1)

    trajectories = Trajectories(states, actions, n_states, budget)
    attrs = {
        "expert_method": "ideal_patterns",
        "expert_description": "each week the K beneficiaries of highest priority for their risk group and "
        "state are called (ties at random), simulated on the problem's transitions",
        "expert_patterns": json.dumps({g: table[g].tolist() for g in sorted(table)}),
        "expert_weeks": int(weeks),
        "expert_n_trajectories": int(n_trajectories),
        "expert_initial_states": "stationary" if initial_states is None else (
            initial_states if isinstance(initial_states, str) else "given"
        ),
        "expert_seed": seed,
    }
    return ExpertTrajectories(trajectories, attrs)


def _segments(states: np.ndarray, actions: np.ndarray, segment_weeks: int | None):
    """(T, N) -> (J, H, N)."""
    n_weeks = states.shape[0]
    if segment_weeks is None:
        return states[None], actions[None]
    if not (isinstance(segment_weeks, (int, np.integer)) and 1 <= segment_weeks <= n_weeks):
        raise ValueError(f"segment_weeks must be an integer in 1..T={n_weeks}; got {segment_weeks!r}")
    if n_weeks % segment_weeks:
        raise ValueError(
            f"the logs have T={n_weeks} weeks, not a multiple of segment_weeks={segment_weeks}; "
            f"the last {n_weeks % segment_weeks} weeks would be dropped"
        )
    shape = (n_weeks // segment_weeks, segment_weeks, states.shape[1])
    return states.reshape(shape), actions.reshape(shape)


def _initial_states(generator, initial_states, transitions, n_trajectories) -> np.ndarray:
    """(J, N) int32; None draws each arm's stationary distribution under never being called."""
    n_arms, n_states = transitions.shape[:2]
    start = parse_initial_states(initial_states, n_trajectories, n_arms, n_states)
    if isinstance(start, np.ndarray):
        return start
    if start is None:
        weights = stationary_distribution(transitions[:, :, 0, :])  # (N, M)
    else:  # "uniform"
        weights = np.full((n_arms, n_states), 1.0 / n_states)
    draws = generator.random((n_trajectories, n_arms, 1))
    return np.minimum((draws > np.cumsum(weights, -1)).sum(-1), n_states - 1).astype(np.int32)


def stationary_distribution(chains: np.ndarray) -> np.ndarray:
    """Stationary distribution of each chain.  chains: (N, M, M) row-stochastic -> (N, M).

    Solves ``pi (P - I) = 0`` with one equation replaced by ``sum(pi) = 1``; for a chain with several
    recurrent classes this picks one stationary distribution (the least-squares one).
    """
    n_arms, n_states, _ = chains.shape
    system = np.swapaxes(chains, 1, 2) - np.eye(n_states)  # (N, M, M): rows are equations in pi
    system[:, -1, :] = 1.0
    rhs = np.zeros((n_arms, n_states))
    rhs[:, -1] = 1.0
    pi = np.stack([np.linalg.lstsq(a, b, rcond=None)[0] for a, b in zip(system, rhs)])
    pi = np.clip(pi, 0.0, None)
    return pi / pi.sum(-1, keepdims=True)


def numpy_generator(key) -> tuple[np.random.Generator, int | str]:
    """A NumPy generator from a JAX PRNG key or an integer seed, and the seed as provenance records it."""
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        if key < 0:
            raise ValueError(f"an integer seed must be >= 0; got {key}")
        return np.random.default_rng(int(key)), int(key)
    try:
        import jax

        if hasattr(key, "dtype") and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)
    except ImportError:  # pragma: no cover - jax is a dependency
        pass
    data = np.asarray(key)
    if data.dtype.kind not in "iu" or data.ndim != 1 or data.size == 0:
        raise ValueError(f"key must be a JAX PRNG key or a non-negative integer seed; got {key!r}")
    words = [int(x) for x in data.astype(np.uint64)]
    return np.random.default_rng(words), "jax key " + json.dumps(words)
