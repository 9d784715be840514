"""Exact, differentiable Whittle indices, batched over arms.

For one arm, raise the passive subsidy ``m`` from ``-inf``: at first pulling is optimal everywhere,
and (for an indexable arm) states leave the active set one at a time, each at its Whittle index.
While the active set ``A`` is fixed the value function is affine in ``m``,
``V = a + b m`` with ``(I - gamma P_A) [a, b] = [R, 1_{not A}]``, so the subsidy at which an active
state ``u`` becomes indifferent is a ratio of two linear functionals of ``(a, b)``.  The next state to
leave is the one with the smallest such subsidy; that subsidy is its index (the adaptive-greedy
scheme of Gast, Gaujal & Khun 2023).  Only ``D a`` and ``D b`` enter, ``D = P_passive - P_pull``, so
the solver carries ``H = D (I - gamma P_A)^{-1}``: one linear solve per arm, then, as each state
leaves, a Sherman-Morrison (rank-one) update of ``H``, ``D a`` and ``D b``; O(M^3) per arm in all.

The search only picks *which* state leaves (an ``argmin``, no gradient); the value of each index is an
exact algebraic function of the solution of a linear system (the rank-one updates are identities, not
approximations), so reverse- and forward-mode derivatives with respect to rewards and transitions are
exact; the one solve is differentiated implicitly (`jax.lax.custom_linear_solve`).  Afterwards every
policy of the sequence is checked to be optimal on its whole subsidy interval; an arm that fails is
not indexable, and its indices are NaN rather than a number that means nothing.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

__all__ = [
    "WhittleResult",
    "whittle",
    "whittle_indices",
    "non_indexable_arms",
    "two_state_tables",
    "two_state_indices",
]


class WhittleResult(NamedTuple):
    """Whittle indices of every arm and state."""

    indices: Array  # (N, M), subsidy units; NaN on arms that are not indexable
    indexable: Array  # (N,), bool


def whittle(transitions: Array, rewards: Array, discount: float) -> WhittleResult:
    """Whittle indices and an indexability certificate for every arm.

    Parameters
    ----------
    transitions : (N, M, 2, M) array, ``[arm, state, action, next_state]``
    rewards : (N, M) array
    discount : float in (0, 1)

    Returns
    -------
    WhittleResult
        ``indices`` (N, M), NaN where ``indexable`` (N,) is False.
    """
    transitions = jnp.asarray(transitions)
    rewards = jnp.asarray(rewards)
    dtype = jnp.result_type(transitions.dtype, rewards.dtype, jnp.float32)
    transitions, rewards = transitions.astype(dtype), rewards.astype(dtype)
    if transitions.ndim != 4 or transitions.shape[2] != 2 or transitions.shape[1] != transitions.shape[3]:
        raise ValueError(f"transitions must have shape (N, M, 2, M); got {transitions.shape}")
    if rewards.shape != transitions.shape[:2]:
        raise ValueError(
            f"rewards must have shape (N, M) = {transitions.shape[:2]} to match transitions; got {rewards.shape}"
        )
    return _whittle(transitions, rewards, discount)


# On CPU, arms go through in blocks of this many so that each block's work stays in cache (about 2x
# faster at N = 10,000, M = 10 than one vmap over all arms).  Elsewhere one vmap over all arms.
_CPU_BLOCK = 512


@jax.jit
def _whittle(transitions, rewards, discount) -> WhittleResult:
    n_arms = transitions.shape[0]
    per_block = jax.vmap(_arm_indices, in_axes=(0, 0, None))
    if jax.default_backend() == "cpu" and n_arms > _CPU_BLOCK:
        blocks = -(-n_arms // _CPU_BLOCK)
        padding = blocks * _CPU_BLOCK - n_arms  # filled with copies of arm 0, dropped afterwards

        def blocked(array):
            filler = jnp.broadcast_to(array[:1], (padding,) + array.shape[1:])
            return jnp.concatenate([array, filler]).reshape((blocks, _CPU_BLOCK) + array.shape[1:])

        indices, indexable = jax.lax.map(
            lambda block: per_block(block[0], block[1], discount), (blocked(transitions), blocked(rewards))
        )
        indices = indices.reshape((-1,) + indices.shape[2:])[:n_arms]
        indexable = indexable.reshape(-1)[:n_arms]
    else:
        indices, indexable = per_block(transitions, rewards, discount)
    return WhittleResult(jnp.where(indexable[:, None], indices, jnp.nan), indexable)


def whittle_indices(transitions: Array, rewards: Array, discount: float) -> Array:
    """Whittle indices ``(N, M)`` of every arm and state; NaN on arms that are not indexable.

    transitions: (N, M, 2, M), rewards: (N, M) -> (N, M).  Differentiable in both arrays.
    """
    return whittle(transitions, rewards, discount).indices


def non_indexable_arms(transitions: Array, rewards: Array, discount: float) -> Array:
    """Arm numbers (a NumPy-compatible int array) of the arms that are not indexable for ``rewards``."""
    indexable = whittle(transitions, rewards, discount).indexable
    return jnp.flatnonzero(~indexable)


def _arm_indices(transitions: Array, rewards: Array, discount) -> tuple[Array, Array]:
    """One arm.  transitions: (M, 2, M), rewards: (M,) -> indices (M,), indexable ()."""
    n_states = rewards.shape[0]
    dtype = rewards.dtype
    passive, pull = transitions[:, 0, :], transitions[:, 1, :]
    difference = passive - pull  # (M, M): row u is P(u, 0, .) - P(u, 1, .)
    identity = jnp.eye(n_states, dtype=dtype)
    scale = (jnp.max(rewards) - jnp.min(rewards)) / (1 - discount)
    tolerance = jnp.sqrt(jnp.finfo(dtype).eps) * (1 + scale)
    states = jnp.arange(n_states)

    # The loop carries h = D (I - discount P_A)^{-1} (M, M), da = D a and db = D b (M,), for the active
    # set A; at the start A = all states, so a = values of 'always pull' and b = 0.  h stays bounded as
    # discount -> 1 (D annihilates constant vectors).  Transposed, the system is dominant by columns.
    h = _solve_implicit((identity - discount * pull).T, difference.T).T
    da = h @ rewards
    db = jnp.zeros(n_states, dtype)

    def optimal_at(active, da, db, subsidy):
        """True if the policy 'pull on ``active``' is optimal at ``subsidy`` (or ``subsidy`` is infinite)."""
        g = jax.lax.stop_gradient(subsidy * (1 + discount * db) + discount * da)  # Q(s, 0) - Q(s, 1)
        fine = jnp.where(active, g <= tolerance, g >= -tolerance)
        return jnp.all(fine) | ~jnp.isfinite(subsidy)

    def step(carry, _):
        active, previous, indices, ok, h, da, db = carry
        slope = 1 + discount * db  # d gap / d m for each state
        candidate = active & (jax.lax.stop_gradient(slope) > tolerance / (1 + scale))
        crossing = -discount * da / jnp.where(candidate, slope, 1)
        leaving = jnp.argmin(jnp.where(candidate, jax.lax.stop_gradient(crossing), jnp.inf))
        chosen = (states == leaving).astype(dtype)  # one-hot: cheaper than a gather when batched
        index = jnp.sum(crossing * chosen)
        ok = ok & jnp.any(candidate) & (jax.lax.stop_gradient(index) >= previous - tolerance)
        ok = ok & optimal_at(active, da, db, previous) & optimal_at(active, da, db, jax.lax.stop_gradient(index))
        indices = jnp.where(states == leaving, index, indices)
        active = active & (states != leaving)
        # Row u of P_A becomes passive: (I - discount P_A) gains -discount e_u D[u].  Sherman-Morrison;
        # the denominator is det(new system) / det(old system) > 0.
        column, row = h @ chosen, chosen @ h  # H[:, u], H[u, :]
        denominator = 1 - discount * jnp.sum(column * chosen)
        da = da + column * (discount * jnp.sum(da * chosen) / denominator)
        db = db + column * ((1 + discount * jnp.sum(db * chosen)) / denominator)  # 1_{not A} gains e_u
        h = h + jnp.outer(column, row * (discount / denominator))
        return (active, jax.lax.stop_gradient(index), indices, ok, h, da, db), None

    start = (
        jnp.ones(n_states, dtype=bool),
        jnp.array(-jnp.inf, dtype),
        jnp.zeros(n_states, dtype),
        jnp.array(True),
        h,
        da,
        db,
    )
    (active, last, indices, ok, _, da, db), _ = jax.lax.scan(step, start, None, length=n_states)
    ok = ok & optimal_at(active, da, db, last)  # never pull: optimal from the largest index on
    return indices, ok


def _solve_implicit(matrix: Array, rhs: Array) -> Array:
    """``matrix^{-1} rhs`` by `_solve_diagonally_dominant`, differentiated implicitly.  (M, M), (M, K) -> (M, K).

    Derivatives need only solves with the matrix and its transpose, instead of differentiating
    through every step of the elimination (much faster to compile and run in reverse mode).
    """
    fixed = jax.lax.stop_gradient(matrix)
    return jax.lax.custom_linear_solve(
        lambda x: matrix @ x,
        rhs,
        solve=lambda _, b: _solve_diagonally_dominant(fixed, b),
        transpose_solve=lambda _, b: _solve_diagonally_dominant(fixed.T, b),
    )


def _solve_diagonally_dominant(matrix: Array, rhs: Array) -> Array:
    """Gaussian elimination without pivoting, unrolled over the (static, small) size.  (M, M), (M, K) -> (M, K).

    ``I - gamma P`` is strictly diagonally dominant by rows (``gamma < 1``, rows of ``P`` sum to 1),
    and its transpose by columns, so elimination without pivoting is stable for both.  Unrolled
    elementwise updates compile and run faster than a batched LAPACK call for the tiny systems of one
    arm, and differentiate like any other ops.
    """
    size = matrix.shape[0]
    for pivot in range(size - 1):
        factors = matrix[pivot + 1 :, pivot] / matrix[pivot, pivot]
        matrix = matrix.at[pivot + 1 :].add(-factors[:, None] * matrix[pivot])
        rhs = rhs.at[pivot + 1 :].add(-factors[:, None] * rhs[pivot])
    rows = [None] * size
    for row in reversed(range(size)):
        known = sum((matrix[row, column] * rows[column] for column in range(row + 1, size)), jnp.zeros_like(rhs[row]))
        rows[row] = (rhs[row] - known) / matrix[row, row]
    return jnp.stack(rows)


def two_state_tables(transitions: Array, discount: float) -> WhittleResult:
    """Index tables for 2-state arms, in closed form.  transitions: (N, 2, 2, 2) -> indices (N, 2, 2).

    ``indices[i, 0]`` are arm ``i``'s indices with rewards (0, 1) and ``indices[i, 1]`` with rewards
    (1, 0).  Whittle indices are unchanged by a shift of the rewards and positively homogeneous, so
    every reward vector of a 2-state arm follows from these two (see `two_state_indices`).

    The tables are explicit rational functions of the transitions (`_unit_reward_indices`): O(N), no
    linear solve, and differentiable in the transitions, so a likelihood whose transitions are latent
    variables (sampled by NUTS or VI) recomputes them at every evaluation for almost nothing.  A
    2-state arm is always indexable (the passive set only grows with the subsidy); ``indexable``
    (N, 2) is True wherever the tables are finite.
    """
    transitions = jnp.asarray(transitions)
    if transitions.ndim != 4 or transitions.shape[1:] != (2, 2, 2):
        raise ValueError(f"two_state_tables needs 2-state arms, transitions (N, 2, 2, 2); got {transitions.shape}")
    transitions = transitions.astype(jnp.result_type(transitions.dtype, jnp.float32))
    to_one = transitions[..., 1]  # (N, state, action): probability of moving to state 1
    increasing = _unit_reward_indices(to_one, discount)
    # rewards (1, 0) are rewards (0, 1) with the states relabelled 0 <-> 1
    decreasing = _unit_reward_indices(1 - to_one[:, ::-1], discount)[:, ::-1]
    indices = jnp.stack([increasing, decreasing], axis=1)
    return WhittleResult(indices, jnp.all(jnp.isfinite(indices), axis=-1))


def _unit_reward_indices(to_one: Array, discount) -> Array:
    """Whittle indices of 2-state arms with rewards (0, 1).  to_one: (N, state, action) -> (N, 2).

    The adaptive-greedy scheme of `whittle` written out for two states.  With ``p[s, a]`` the
    probability of moving to state 1 and ``d[s] = p[s, 1] - p[s, 0]`` the call's effect: while both
    states are pulled, ``V(1) - V(0) = 1 / (1 - gamma (p[1, 1] - p[0, 1]))`` and state ``u`` is
    indifferent at ``c[u] = gamma d[u] (V(1) - V(0))``; the smaller ``c`` is the first state's index.
    The other state ``v`` is then pulled alone (``u`` passive), and is indifferent at
    ``gamma d[v] / (1 - gamma (p[1, 0] - p[0, 0]))`` — the same denominator for either order.
    """
    effect = to_one[:, :, 1] - to_one[:, :, 0]  # (N, 2)
    both_pulled = discount * effect / (1 - discount * (to_one[:, 1, 1] - to_one[:, 0, 1]))[:, None]
    other_alone = discount * effect / (1 - discount * (to_one[:, 1, 0] - to_one[:, 0, 0]))[:, None]
    state_0_first = (both_pulled[:, 0] <= both_pulled[:, 1])[:, None]
    first = jnp.array([True, False])  # state 0 leaves first: its index is both_pulled, state 1's other_alone
    return jnp.where(state_0_first == first, both_pulled, other_alone)


@jax.jit
def two_state_indices(tables: Array, rewards: Array) -> Array:
    """Exact Whittle indices of 2-state arms from `two_state_tables`.  tables: (N, 2, 2), rewards: (N, 2) -> (N, 2).

    ``W(R) = (r1 - r0)^+ W(0, 1) + (r0 - r1)^+ W(1, 0)``.  At ``r1 = r0`` the derivative taken is the
    one for ``r1 > r0`` (the monotone side), so a fit started at zero rewards does not stall.
    """
    difference = rewards[:, 1] - rewards[:, 0]
    direction = jnp.where(difference[:, None] >= 0, tables[:, 0], -tables[:, 1])
    return difference[:, None] * direction
