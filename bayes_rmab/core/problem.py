"""The RMAB and its expert trajectories, validated at construction.

Both are frozen dataclasses holding NumPy arrays: they describe *data*, so they are checked once,
eagerly, with messages that name the offending arm, state, step or field.  The jitted numerical core
(`whittle`, `topk`, `likelihood`) takes the plain arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["RMAB", "Trajectories", "parse_initial_states", "show_value"]

_ROW_TOLERANCE = 1e-6


@dataclass(frozen=True, eq=False)
class RMAB:
    """A restless multi-armed bandit with known dynamics and unknown rewards.

    Parameters
    ----------
    transitions : (N, M, 2, M) array
        ``transitions[i, s, a, t]`` is the probability that arm ``i`` in state ``s`` moves to state ``t``
        under action ``a`` (0 passive, 1 pull).  Every row ``[i, s, a, :]`` sums to 1.
    budget : int
        ``K``, the number of arms that may be pulled at each step, ``1 <= K <= N``.
    discount : float
        ``gamma`` in the open interval (0, 1).
    """

    transitions: np.ndarray
    budget: int
    discount: float

    def __post_init__(self):
        # a copy: the read-only flag set below must not reach the caller's array
        transitions = np.array(self.transitions, copy=True)
        if transitions.dtype.kind not in "biuf":
            raise ValueError(f"transitions must be a real-valued numeric array; got dtype {transitions.dtype}")
        if transitions.ndim != 4 or transitions.shape[2] != 2 or transitions.shape[1] != transitions.shape[3]:
            raise ValueError(
                f"transitions must have shape (N, M, 2, M) indexed [arm, state, action, next_state]; "
                f"got shape {transitions.shape}"
            )
        if not np.issubdtype(transitions.dtype, np.floating):
            transitions = transitions.astype(np.float64)
        n_arms, n_states = transitions.shape[:2]
        if n_arms < 1 or n_states < 2:
            raise ValueError(f"need at least 1 arm and 2 states; got N={n_arms}, M={n_states}")
        _check_entries(transitions)
        _check_rows(transitions)
        budget = self.budget
        if not _is_real_number(budget) or not float(budget).is_integer():
            raise ValueError(f"budget must be an integer number of arms; got {show_value(budget)}")
        budget = int(budget)
        if not 1 <= budget <= n_arms:
            raise ValueError(f"budget must be between 1 and the number of arms N={n_arms}; got {budget}")
        if not _is_real_number(self.discount):
            raise ValueError(f"discount must be a number strictly between 0 and 1; got {show_value(self.discount)}")
        discount = float(self.discount)
        if not 0.0 < discount < 1.0:
            raise ValueError(f"discount must lie strictly between 0 and 1; got {show_value(self.discount)}")
        transitions.setflags(write=False)
        object.__setattr__(self, "transitions", transitions)
        object.__setattr__(self, "budget", budget)
        object.__setattr__(self, "discount", discount)

    @property
    def n_arms(self) -> int:
        """``N``."""
        return self.transitions.shape[0]

    @property
    def n_states(self) -> int:
        """``M``."""
        return self.transitions.shape[1]

    def __repr__(self) -> str:
        return f"RMAB(N={self.n_arms}, M={self.n_states}, budget={self.budget}, discount={self.discount})"


def _is_real_number(value) -> bool:
    """A real scalar (Python, NumPy, JAX or 0-d array), but not a bool or a string."""
    try:
        array = np.asarray(value)
    except Exception:
        return False
    return array.ndim == 0 and array.dtype.kind in "iuf"


def show_value(value) -> str:
    """``repr`` without NumPy 2's ``np.float64(...)`` wrapper, for error messages."""
    return repr(value.item()) if isinstance(value, np.generic) else repr(value)


def parse_initial_states(initial_states, n_trajectories: int, n_arms: int, n_states: int):
    """Check an ``initial_states`` argument.  -> None, ``"uniform"``, or (J, N) int32 array.

    ``initial_states`` : None (the caller's default), ``"uniform"`` (the caller draws uniform states),
    or an int array (N,), one state per arm for every trajectory, or (J, N).  Only the array is
    resolved here: how None and ``"uniform"`` are drawn (JAX key or NumPy generator, which default)
    is the caller's.
    """
    if initial_states is None:
        return None
    if isinstance(initial_states, str):
        if initial_states != "uniform":
            raise ValueError(f"initial_states must be None, 'uniform' or an array; got {initial_states!r}")
        return initial_states
    start = np.asarray(initial_states)
    if start.shape not in ((n_arms,), (n_trajectories, n_arms)):
        raise ValueError(
            f"initial_states must have shape (N,) = ({n_arms},) or (J, N) = {(n_trajectories, n_arms)}; "
            f"got {start.shape}"
        )
    if not np.issubdtype(start.dtype, np.integer) or start.min() < 0 or start.max() >= n_states:
        raise ValueError(f"initial_states must be integers in 0..{n_states - 1}")
    return np.broadcast_to(start.astype(np.int32), (n_trajectories, n_arms)).copy()


def _check_entries(transitions: np.ndarray) -> None:
    bad = np.argwhere(~np.isfinite(transitions) | (transitions < 0))
    if bad.size:
        arm, state, action, nxt = bad[0]
        raise ValueError(
            f"transitions[{arm}, {state}, {action}, {nxt}] = {show_value(transitions[arm, state, action, nxt])} is "
            f"{'negative' if np.isfinite(transitions[arm, state, action, nxt]) else 'not finite'} "
            f"({len(bad)} entries like this); transition probabilities must be finite and >= 0"
        )


def _check_rows(transitions: np.ndarray) -> None:
    sums = transitions.sum(-1)
    bad = np.argwhere(np.abs(sums - 1) > _ROW_TOLERANCE)
    if bad.size:
        arm, state, action = bad[0]
        raise ValueError(
            f"transitions[{arm}, {state}, {action}, :] sums to {sums[arm, state, action]:.6f}, not 1 "
            f"({len(bad)} rows like this); each row is a distribution over next states"
        )


@dataclass(frozen=True, eq=False)
class Trajectories:
    """Expert trajectories: the state of every arm and the expert's action at each decision step.

    Parameters
    ----------
    states : (J, H, N) int array
        ``states[j, h, i]`` is the state of arm ``i`` when the expert of trajectory ``j`` made decision
        ``h``.  Every one of the ``H`` steps is a decision step.
    actions : (J, H, N) int array of 0/1
        ``actions[j, h, i] = 1`` when arm ``i`` was pulled at step ``h``.
    n_states : int, optional
        ``M``; when given, states are checked to lie in ``0..M-1``.
    budget : int, optional
        ``K``; when given, a step that pulls more than ``K`` arms is an error unless
        ``allow_over_budget=True``.
    allow_over_budget : bool
        Accept steps that pull more than ``budget`` arms (for logs that broke the budget).
    observed : (J, H, N) bool array, optional
        ``observed[j, h, i]`` is False where the experts did not review that decision (a partial
        review): its action is unknown, not "not pulled", and every likelihood leaves it out.  The
        action stored there must be 0 (a placeholder; an unreviewed 1 is an error).  None: every
        decision was reviewed.  An all-True mask is stored as None.
    """

    states: np.ndarray
    actions: np.ndarray
    n_states: int | None = None
    budget: int | None = None
    allow_over_budget: bool = field(default=False, kw_only=True)
    observed: np.ndarray | None = field(default=None, kw_only=True)

    def __post_init__(self):
        states = _as_int_array(self.states, "states")
        actions = _as_int_array(self.actions, "actions")
        if states.ndim != 3:
            raise ValueError(f"states must have shape (J, H, N) [trajectory, step, arm]; got shape {states.shape}")
        if actions.shape != states.shape:
            raise ValueError(
                f"actions must have the same shape as states (J, H, N) = {states.shape}; got {actions.shape}"
            )
        if states.size == 0:
            raise ValueError(f"trajectories are empty: shape (J, H, N) = {states.shape}")
        bad = np.argwhere((actions != 0) & (actions != 1))
        if bad.size:
            j, h, i = bad[0]
            raise ValueError(
                f"actions[{j}, {h}, {i}] = {actions[j, h, i]}; actions must be 0 (passive) or 1 (pull) "
                f"({len(bad)} entries like this)"
            )
        low = np.argwhere(states < 0)
        if low.size:
            j, h, i = low[0]
            raise ValueError(f"states[{j}, {h}, {i}] = {states[j, h, i]} is negative; states are 0..M-1")
        if self.n_states is not None:
            high = np.argwhere(states >= self.n_states)
            if high.size:
                j, h, i = high[0]
                raise ValueError(
                    f"states[{j}, {h}, {i}] = {states[j, h, i]} is outside 0..{self.n_states - 1} "
                    f"(M={self.n_states}; {len(high)} entries like this)"
                )
        if self.budget is not None and not self.allow_over_budget:
            pulls = actions.sum(-1)
            over = np.argwhere(pulls > self.budget)
            if over.size:
                j, h = over[0]
                raise ValueError(
                    f"trajectory {j}, step {h} pulls {pulls[j, h]} arms, more than the budget K={self.budget} "
                    f"({len(over)} steps like this); pass allow_over_budget=True to accept such logs"
                )
        observed = _observed_mask(self.observed, actions)
        states.setflags(write=False)
        actions.setflags(write=False)
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "actions", actions)
        object.__setattr__(self, "observed", observed)

    @classmethod
    def for_problem(cls, problem: RMAB, states, actions, *, allow_over_budget: bool = False,
                    observed=None) -> "Trajectories":
        """Trajectories checked against ``problem``: arm count, state range and budget."""
        # arm count first: with the wrong N, a state-range or budget message would mislead
        unchecked = cls(states, actions, allow_over_budget=allow_over_budget, observed=observed)
        unchecked.check_against(problem)
        return cls(
            unchecked.states, unchecked.actions, problem.n_states, problem.budget, allow_over_budget=allow_over_budget,
            observed=unchecked.observed,
        )

    def check_against(self, problem: RMAB) -> None:
        """Raise ``ValueError`` if these trajectories do not fit ``problem``."""
        if self.n_arms != problem.n_arms:
            raise ValueError(
                f"trajectories have N={self.n_arms} arms (last axis of states (J, H, N) = {self.states.shape}) "
                f"but the problem has N={problem.n_arms}"
            )
        Trajectories(
            self.states, self.actions, problem.n_states, problem.budget, allow_over_budget=self.allow_over_budget,
            observed=self.observed,
        )

    @property
    def observed_mask(self) -> np.ndarray:
        """``observed`` as a (J, H, N) bool array, all True when every decision was reviewed."""
        if self.observed is None:
            return np.ones(self.states.shape, bool)
        return self.observed

    @property
    def fully_observed_steps(self) -> np.ndarray:
        """(J, H) bool: the steps whose every decision was reviewed (the only ones a K-subset law can use)."""
        return self.observed_mask.all(-1)

    def pulls_exactly(self, budget: int) -> bool:
        """Whether these are experts who name exactly ``budget`` arms a step: every fully reviewed
        step pulls exactly ``budget``, and at least one step is fully reviewed (the rule by which a fit
        picks the exact-K likelihood, `bayes_rmab.core.likelihood.resolve_kind`)."""
        full = self.fully_observed_steps
        return bool(full.any() and (self.actions.sum(-1)[full] == budget).all())

    @property
    def n_trajectories(self) -> int:
        """``J``."""
        return self.states.shape[0]

    @property
    def horizon(self) -> int:
        """``H``, the number of decision steps per trajectory."""
        return self.states.shape[1]

    @property
    def n_arms(self) -> int:
        """``N``."""
        return self.states.shape[2]

    def __repr__(self) -> str:
        reviewed = "" if self.observed is None else f", {int(self.observed.sum())} of {self.observed.size} decisions reviewed"
        return f"Trajectories(J={self.n_trajectories}, H={self.horizon}, N={self.n_arms}{reviewed})"


def _observed_mask(observed, actions: np.ndarray) -> np.ndarray | None:
    """The checked, read-only (J, H, N) bool mask of reviewed decisions, or None when all are reviewed."""
    if observed is None:
        return None
    mask = np.array(observed, copy=True)
    if mask.shape != actions.shape:
        raise ValueError(f"observed must have the shape of actions (J, H, N) = {actions.shape}; got {mask.shape}")
    if mask.dtype != bool:
        if mask.dtype.kind not in "biuf":
            raise ValueError(f"observed must be a bool (or 0/1) array; got dtype {mask.dtype}")
        bad = np.argwhere((mask != 0) & (mask != 1))
        if bad.size:
            j, h, i = bad[0]
            raise ValueError(f"observed[{j}, {h}, {i}] = {show_value(mask[j, h, i])}; observed is 0/1 (False/True)")
        mask = mask.astype(bool)
    guessed = np.argwhere(~mask & (actions != 0))
    if guessed.size:
        j, h, i = guessed[0]
        raise ValueError(
            f"actions[{j}, {h}, {i}] = 1 but observed[{j}, {h}, {i}] is False ({len(guessed)} entries like this); "
            "an unreviewed decision has no action: store 0 there"
        )
    if not mask.any():
        raise ValueError("observed is False everywhere: no decision was reviewed, so there is nothing to learn from")
    if mask.all():
        return None
    mask.setflags(write=False)
    return mask


def _as_int_array(values, name: str) -> np.ndarray:
    array = np.asarray(values)
    if array.dtype == bool:
        return array.astype(np.int32)
    if np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating):
        if np.issubdtype(array.dtype, np.floating):
            not_whole = np.argwhere(~np.isfinite(array) | (array != np.round(array)))
            if not_whole.size:
                where = tuple(int(x) for x in not_whole[0])
                raise ValueError(f"{name}{list(where)} = {show_value(array[where])} is not a whole number")
        # checked before the cast, which would wrap such values silently into range
        limits = np.iinfo(np.int32)
        too_big = np.argwhere((array < limits.min) | (array > limits.max))
        if too_big.size:
            where = tuple(int(x) for x in too_big[0])
            raise ValueError(f"{name}{list(where)} = {show_value(array[where])} does not fit in a 32-bit integer")
        return array.astype(np.int32, copy=True)
    raise ValueError(f"{name} must be an integer array; got dtype {array.dtype}")
