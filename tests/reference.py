"""Brute-force Whittle indices and indexability, written for the tests.

Plain NumPy and Python loops, one arm and one state at a time, deliberately unlike
`bayes_rmab.core.whittle` (no affine-in-subsidy bookkeeping, no greedy order of states, no JAX):

* `solve_subsidised_mdp` solves the discounted single-arm MDP with passive subsidy ``m`` *exactly*
  by policy iteration: every evaluation is a linear solve, and the loop stops only when no action
  improves by more than round-off, so the returned value is the optimal value of the MDP (to about
  ``1e-13`` relative), not an approximation after a fixed number of sweeps.
* `brute_force_whittle` finds each state's index by bisection on ``m`` over the bracket
  ``|m| <= gamma * span(R) / (1 - gamma)`` (plus a margin), the bound every index obeys, deciding
  each step by the sign of ``Q_m(u, 1) - Q_m(u, 0)`` computed from the exact optimal value.
  Bisection needs only that this sign changes once, which is what indexability means; it runs until
  the bracket is narrower than ``1e-12 * (1 + bound)``.
* `passive_sets` / `indexability_violation` scan a fine grid of subsidies (plus points just either
  side of every bisection index) and check that the set of states where resting is optimal never
  shrinks as ``m`` grows: the definition of indexability, checked directly.

Nothing here is fast; keep the arms few in the tests.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "solve_subsidised_mdp",
    "brute_force_whittle",
    "subsidy_bound",
    "passive_sets",
    "indexability_violation",
    "is_indexable",
]


def subsidy_bound(rewards: np.ndarray, discount: float) -> float:
    """``gamma * span(R) / (1 - gamma)``: no Whittle index of the arm exceeds it in absolute value."""
    rewards = np.asarray(rewards, dtype=np.float64)
    return float(discount * (rewards.max() - rewards.min()) / (1.0 - discount))


def solve_subsidised_mdp(transitions, rewards, discount, subsidy, max_iterations=1000):
    """Optimal values of one arm with passive subsidy ``subsidy``.

    transitions: (M, 2, M), rewards: (M,) -> (values (M,), q (M, 2)),
    ``q[s, a] = subsidy * [a == 0] + R[s] + discount * sum_t P[s, a, t] values[t]``.
    """
    transitions = np.asarray(transitions, dtype=np.float64)
    rewards = np.asarray(rewards, dtype=np.float64)
    n_states = rewards.shape[0]
    identity = np.eye(n_states)
    immediate = np.stack([rewards + subsidy, rewards], axis=1)  # (M, 2)
    policy = np.argmax(immediate, axis=1)
    for _ in range(max_iterations):
        chosen = transitions[np.arange(n_states), policy]  # (M, M)
        values = np.linalg.solve(identity - discount * chosen, immediate[np.arange(n_states), policy])
        q = immediate + discount * np.einsum("sat,t->sa", transitions, values)
        # Switch only on a real improvement, so that ties cannot make the iteration cycle.
        slack = 1e-13 * (1.0 + np.abs(values).max())
        improved = q[np.arange(n_states), 1 - policy] > q[np.arange(n_states), policy] + slack
        if not improved.any():
            return values, q
        policy = np.where(improved, 1 - policy, policy)
    raise RuntimeError("policy iteration did not converge")


def _pull_advantage(transitions, rewards, discount, subsidy, state):
    _, q = solve_subsidised_mdp(transitions, rewards, discount, subsidy)
    return q[state, 1] - q[state, 0]


def brute_force_arm(transitions, rewards, discount, tolerance=1e-12):
    """Whittle indices of one arm by bisection.  transitions: (M, 2, M), rewards: (M,) -> (M,)."""
    transitions = np.asarray(transitions, dtype=np.float64)
    rewards = np.asarray(rewards, dtype=np.float64)
    bound = subsidy_bound(rewards, discount)
    margin = 1.0 + 0.1 * bound
    indices = np.empty(rewards.shape[0])
    for state in range(rewards.shape[0]):
        low, high = -bound - margin, bound + margin
        while high - low > tolerance * (1.0 + bound):
            middle = 0.5 * (low + high)
            if _pull_advantage(transitions, rewards, discount, middle, state) > 0:
                low = middle  # pulling still strictly better: the index lies above
            else:
                high = middle
        indices[state] = 0.5 * (low + high)
    return indices


def brute_force_whittle(transitions, rewards, discount, tolerance=1e-12):
    """Whittle indices of every arm by bisection.  transitions: (N, M, 2, M), rewards: (N, M) -> (N, M).

    Meaningful for indexable arms only (check with `is_indexable`).
    """
    transitions = np.asarray(transitions, dtype=np.float64)
    rewards = np.asarray(rewards, dtype=np.float64)
    return np.stack([brute_force_arm(p, r, discount, tolerance) for p, r in zip(transitions, rewards)])


def passive_sets(transitions, rewards, discount, subsidies):
    """``Q_m(s, 0) - Q_m(s, 1)`` for one arm at each subsidy.  -> (len(subsidies), M)."""
    rows = []
    for subsidy in subsidies:
        _, q = solve_subsidised_mdp(transitions, rewards, discount, subsidy)
        rows.append(q[:, 0] - q[:, 1])
    return np.array(rows)


def indexability_violation(transitions, rewards, discount, grid=400, offset=1e-7):
    """How badly one arm violates indexability; 0 for an indexable arm.

    Subsidies: a uniform grid over the bracket, plus the bisection indices shifted by ``+-offset``
    (where the passive set changes).  Returns the largest ``min(gap(m1), -gap(m2))`` over states and
    over ``m1 < m2``, where ``gap = Q_m(s, 0) - Q_m(s, 1)``: a positive value means some state is
    strictly passive at a lower subsidy and strictly active at a higher one, i.e. the passive set
    shrank, by that margin in value units.
    """
    transitions = np.asarray(transitions, dtype=np.float64)
    rewards = np.asarray(rewards, dtype=np.float64)
    bound = subsidy_bound(rewards, discount) + 1.0
    candidates = brute_force_arm(transitions, rewards, discount)
    subsidies = np.concatenate(
        [np.linspace(-bound, bound, grid), candidates - offset, candidates + offset]
    )
    subsidies = np.sort(subsidies)
    gaps = passive_sets(transitions, rewards, discount, subsidies)  # (K, M)
    # For each state, best "passive before" margin up to each subsidy, then "active after" margin.
    passive_so_far = np.maximum.accumulate(gaps, axis=0)
    violation = np.minimum(passive_so_far[:-1], -gaps[1:])
    return float(max(violation.max(), 0.0))


def is_indexable(transitions, rewards, discount, margin=1e-9, **kwargs) -> bool:
    """True unless the passive set of the arm shrinks somewhere by more than ``margin``."""
    return indexability_violation(transitions, rewards, discount, **kwargs) <= margin
