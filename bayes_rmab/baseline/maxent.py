"""Maximum (causal) entropy IRL on the joint MDP of all arms: the baseline of the seed paper.

The joint MDP has the ``M^N`` tuples of arm states as states and, as actions, the subsets of arms of
size exactly ``K`` (or, with ``at_most_budget=True``, of size at most ``K``).  The reward of a joint
state is linear in one-hot per-arm state features, ``r_theta(s) = sum_i theta[i, s_i]``, so ``theta``
is an ``(N, M)`` table directly comparable with per-arm rewards.

Ziebart's max causal entropy program, finite horizon ``H`` (the number of decision steps of the
trajectories), with discount ``gamma``:

* soft value iteration backwards over the horizon,
  ``V_{H-1}(s) = r(s) + log C``, ``V_h(s) = r(s) + log sum_A exp(gamma E[V_{h+1}(s') | s, A])``,
  with ``C`` the number of joint actions;
* the causal soft policy ``pi_h(A | s) = exp(gamma E[V_{h+1} | s, A]) / sum_B exp(gamma E[V_{h+1} | s, B])``;
* forward propagation of the state-visitation frequencies ``D_h`` from the *empirical* start
  distribution ``D_0`` of the trajectories;
* gradient of the (concave) dual objective
  ``g(theta) = theta . f_emp - sum_s D_0(s) V_0(s)``: empirical minus expected feature counts,
  ``f_emp - f_exp``.

Horizon convention.  A trajectory has ``H`` decision steps ``h = 0 .. H-1``, with observed states
``s_0 .. s_{H-1}``.  The reward ``r(s_h)`` of *every* observed state, discounted by ``gamma^h``,
enters; the state after the last action is not observed and carries no reward (``V_H = 0``), so the
last action carries no information and its policy is uniform.  Feature counts are
``f[i, m] = sum_{h=0}^{H-1} gamma^h 1[s_{h,i} = m]`` (per trajectory, averaged over trajectories),
so each row of ``f`` sums to ``sum_h gamma^h``.  Only states enter: with state-only rewards the
count-matching estimator does not look at the recorded actions.

Identification.  Every joint state has each arm in exactly one state, so adding ``c_i`` to
``theta[i, :]`` adds ``sum_i c_i`` to every joint reward, which changes no policy.  Only the
within-arm differences ``theta[i, m] - theta[i, 0]`` are identified.  The gradient is orthogonal to
these shifts, and the optimiser here keeps every arm's mean reward at its initial value (zero by
default).

Existence and the L2 penalty.  The dual objective is concave, so its maximiser is where the counts
match, if it exists.  With few trajectories it often does not: an arm never seen in some state
(empirical count 0, while every policy reaches it with positive probability) has no finite reward
there that matches, and the fit's rewards grow without bound.  ``l2 > 0`` maximises instead
``g(theta) - (l2 / 2) ||theta - mean_m theta||^2``, the penalty on each arm's rewards centred on their
mean (so it sees only identified quantities): strongly concave on the identified differences, hence
one maximiser for every data set, where ``f_emp - f_exp = l2 (theta - mean_m theta)``.  As a MAP
estimate it is a Gaussian prior of precision ``J l2`` on the centred rewards (``g`` is a mean over the
``J`` trajectories).  ``l2 = 0`` (the default) is the seed's unpenalised ME-IRL, kept as the faithful
baseline; a fit whose optimum does not exist then says so.

Convergence.  `maxent_irl` stops when every centred gradient entry (count mismatch, plus the
penalty's pull) is at most ``tolerance x sum_h gamma^h`` (the discounted count of one trajectory's
states per arm), and otherwise reports ``converged=False`` with a problem sentence and a
`~bayes_rmab.FitWarning`.  A relative change of the objective is not used as a stopping rule: when
the optimum lies at infinity the objective flattens too while the rewards keep growing.

Cost.  The joint transition factorises over arms, so ``E[V(s') | s, A]`` for *all* joint actions is
built by contracting the ``M^N`` value tensor arm by arm along a prefix tree of partial actions:
arm ``i``'s contraction is done once per distinct choice for arms ``0 .. i-1`` (pruned to choices
that can still end in a valid subset), not once per joint action.  A tree pass costs
``M^(N+1) sum_i P_i`` multiply-adds, ``P_i`` the prefixes kept after arm ``i``; for exactly ``K``
pulls ``sum_i P_i`` is about ``C N / (K + 1)`` against ``C N`` for a contraction per joint action
(``C = binom(N, K)``), and a dense joint transition would cost ``M^(2N) C``.  A gradient evaluation
is ``2 (H - 1)`` passes when the per-step policies ``(H - 1, C, M^N)`` fit in memory and are kept for
the forward pass, else ``3 (H - 1)`` (they are recomputed from the stored values).  Sizes whose
working arrays would not fit are refused with a ``ValueError`` before anything is allocated (see
`memory_estimate_gb`).
"""

from __future__ import annotations

import functools
import math
import os
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from bayes_rmab.inference.diagnostics import Problem
from bayes_rmab.core.problem import RMAB, Trajectories

__all__ = [
    "MaxEntStatistics",
    "MaxEntState",
    "MaxEntInfo",
    "MaxEntResult",
    "maxent_irl",
    "maxent_init",
    "maxent_step",
    "maxent_gradient",
    "empirical_statistics",
    "expected_feature_counts",
    "soft_values",
    "soft_policy",
    "visitation_frequencies",
    "joint_actions",
    "memory_estimate_gb",
]

# Arrays of (joint actions x joint states) alive at once in a gradient evaluation: the tree's
# current and next level, the scores and the policy (backward) or policy x visitation (forward),
# and XLA's temporaries: 8 matches the peak RSS measured at N = 16..20 with a little to spare.
_WORKING_COPIES = 8


class MaxEntStatistics(NamedTuple):
    """What ME-IRL uses of the trajectories: the start distribution and the feature counts."""

    start_distribution: Array  # (M^N,), empirical distribution of the joint start state, arm 0 most significant
    feature_counts: Array  # (N, M), discounted per-trajectory state counts; each row sums to sum_h gamma^h


class MaxEntState(NamedTuple):
    """Optimiser state (Adam's moments are unused by plain gradient ascent)."""

    rewards: Array  # (N, M), theta
    first_moment: Array  # (N, M)
    second_moment: Array  # (N, M)
    step: Array  # (), int


class MaxEntInfo(NamedTuple):
    """Diagnostics of one step (or, stacked, of every step): evaluated at the rewards *before* the update."""

    objective: Array  # dual objective theta . f_emp - E_{D_0} V_0 (minus the L2 penalty); concave
    gradient_norm: Array  # ||f_emp - f_exp - l2 (theta - mean_m theta)||_2
    reward_span: Array  # max over arms of max_m theta - min_m theta: grows without bound when no optimum exists


class MaxEntResult(NamedTuple):
    """Fitted ME-IRL rewards, the optimisation history and whether it converged."""

    rewards: Array  # (N, M), theta; only within-arm differences are identified
    empirical_counts: Array  # (N, M)
    expected_counts: Array  # (N, M), under the fitted rewards
    info: MaxEntInfo  # each field (steps evaluated,): one per update, or up to the converged point
    converged: bool  # the stopping rule was met at the returned rewards
    problems: tuple[str, ...]  # reasons not to trust the fit: `Problem`s (code "maxent_unconverged"); empty when converged


# --------------------------------------------------------------------------------------------------
# Joint actions and the prefix tree


def _n_joint_actions(n_arms: int, budget: int, at_most: bool) -> int:
    if at_most:
        return sum(math.comb(n_arms, k) for k in range(budget + 1))
    return math.comb(n_arms, budget)


class _Tree(NamedTuple):
    """Prefix tree of joint actions, grouped by the number of pulls.

    Level ``i`` (after arms ``0 .. i-1``) holds, for each pull count ``j`` in ``counts[i]``, a block of
    all ``binom(i, j)`` prefixes with ``j`` pulls; a prefix is kept when it can still end as a valid
    joint action (at most ``K`` pulls and, unless ``at_most``, enough arms left to reach ``K``).  The
    block ``(i+1, j)`` is the block ``(i, j)`` with arm ``i`` passive, followed by the block
    ``(i, j-1)`` with arm ``i`` pulled (each part only when it exists), so every block is a
    contiguous slab and no gather is needed.
    """

    counts: tuple[tuple[int, ...], ...]  # counts[i]: the pull counts j kept at level i, i = 0 .. N
    leaves: np.ndarray  # (C, N) 0/1, the joint actions in the order of the last level's blocks


@functools.lru_cache(maxsize=32)
def _action_tree(n_arms: int, budget: int, at_most: bool) -> _Tree:
    def kept(level):
        low = 0 if at_most else max(0, budget - (n_arms - level))
        return tuple(range(low, min(level, budget) + 1))

    counts = tuple(kept(level) for level in range(n_arms + 1))
    prefixes = {0: np.zeros((1, 0), np.int8)}
    for arm in range(n_arms):
        grown = {}
        for j in counts[arm + 1]:
            parts = []
            if j in prefixes:
                parts.append(np.pad(prefixes[j], ((0, 0), (0, 1)), constant_values=0))
            if j - 1 in prefixes:
                parts.append(np.pad(prefixes[j - 1], ((0, 0), (0, 1)), constant_values=1))
            grown[j] = np.concatenate(parts)
        prefixes = grown
    leaves = np.concatenate([prefixes[j] for j in counts[n_arms]]).astype(np.int32)
    leaves.setflags(write=False)
    return _Tree(counts, leaves)


def joint_actions(n_arms: int, budget: int, *, at_most: bool = False) -> np.ndarray:
    """The joint actions as a ``(C, N)`` 0/1 matrix, in the order used by `soft_policy`.

    Subsets of exactly ``budget`` arms (``at_most=True``: of at most ``budget`` arms).  The order is
    the tree's (see `_Tree`), not lexicographic.
    """
    return np.array(_action_tree(int(n_arms), int(budget), bool(at_most)).leaves)


# The per-arm contractions are written as M broadcast multiply-adds on contiguous slabs rather than
# an einsum: with the small M of an RMAB, XLA fuses each into one vectorised pass over memory, while
# a dot_general with an M x M operand spends its time transposing.


def _apply_arm(block: Array, rows: Array, arm: int, n_arms: int) -> Array:
    """``out[b, .., s_arm, ..] = sum_t rows[s, t] block[b, .., t, ..]``.  block: (B, M^N), rows: (M, M)."""
    n_states = rows.shape[0]
    split = block.reshape(block.shape[0], n_states**arm, n_states, n_states ** (n_arms - arm - 1))
    out = sum(rows[None, None, :, t, None] * split[:, :, t, None, :] for t in range(n_states))
    return out.reshape(block.shape)


def _contract_all_actions(values: Array, transitions: Array, tree: _Tree) -> Array:
    """``E[values(s') | s, A]`` for every joint action.  values: (M^N,) -> (C, M^N), rows as ``tree.leaves``."""
    n_arms = transitions.shape[0]
    blocks = {0: values.reshape(1, -1)}
    for arm in range(n_arms):
        grown = {}
        for j in tree.counts[arm + 1]:
            parts = []
            if j in blocks:
                parts.append(_apply_arm(blocks[j], transitions[arm, :, 0, :], arm, n_arms))
            if j - 1 in blocks:
                parts.append(_apply_arm(blocks[j - 1], transitions[arm, :, 1, :], arm, n_arms))
            grown[j] = parts[0] if len(parts) == 1 else jnp.concatenate(parts)
        blocks = grown
    final = [blocks[j] for j in tree.counts[n_arms]]
    return final[0] if len(final) == 1 else jnp.concatenate(final)


def _contract_all_actions_transposed(weights: Array, transitions: Array, tree: _Tree) -> Array:
    """Adjoint of `_contract_all_actions`: ``sum_A sum_s weights[A, s] P(s' | s, A)``.  (C, M^N) -> (M^N,)."""
    n_arms = transitions.shape[0]
    blocks, offset = {}, 0
    for j in tree.counts[n_arms]:
        blocks[j] = weights[offset : offset + math.comb(n_arms, j)]
        offset += math.comb(n_arms, j)
    for arm in reversed(range(n_arms)):
        shrunk = {}
        for j in tree.counts[arm]:
            total = 0
            if j in blocks:  # the first part of child block j: this block, arm passive
                part = blocks[j][: math.comb(arm, j)]
                total = total + _apply_arm(part, transitions[arm, :, 0, :].T, arm, n_arms)
            if j + 1 in blocks:  # the last part of child block j + 1: this block, arm pulled
                start = math.comb(arm, j + 1) if j + 1 in tree.counts[arm] else 0
                part = blocks[j + 1][start : start + math.comb(arm, j)]
                total = total + _apply_arm(part, transitions[arm, :, 1, :].T, arm, n_arms)
            shrunk[j] = total
        blocks = shrunk
    return blocks[0].reshape(-1)


def _joint_rewards(rewards: Array) -> Array:
    """``r(s) = sum_i rewards[i, s_i]`` for every joint state.  (N, M) -> (M^N,), arm 0 most significant."""
    n_arms, n_states = rewards.shape
    total = jnp.zeros((1,) * n_arms, rewards.dtype)
    for arm in range(n_arms):
        shape = [1] * n_arms
        shape[arm] = n_states
        total = total + rewards[arm].reshape(shape)
    return total.reshape(-1)


def _marginals(distribution: Array, n_arms: int, n_states: int) -> Array:
    """Per-arm marginals of a joint distribution.  (M^N,) -> (N, M)."""
    rows = []
    for arm in range(n_arms):
        rows.append(distribution.reshape(n_states**arm, n_states, -1).sum(axis=(0, 2)))
    return jnp.stack(rows)


# --------------------------------------------------------------------------------------------------
# The jitted core


def _backward(transitions, rewards, discount, horizon, tree, store):
    """Soft value iteration.

    Returns ``V_0`` (M^N,) and, for the forward pass, either the policies ``pi_0 .. pi_{H-2}``
    (H-1, C, M^N) when ``store``, or the values ``V_1 .. V_{H-1}`` (H-1, M^N) to recompute them from.
    """
    n_actions = len(tree.leaves)
    joint_reward = _joint_rewards(rewards)
    last = joint_reward + jnp.log(jnp.asarray(n_actions, rewards.dtype))  # V_{H-1}: V_H = 0, uniform policy

    def step(next_values, _):
        scores = discount * _contract_all_actions(next_values, transitions, tree)  # (C, M^N)
        normaliser = jax.nn.logsumexp(scores, axis=0)
        values = joint_reward + normaliser
        return values, (jnp.exp(scores - normaliser) if store else next_values)

    # reverse=True runs h = H-2 .. 0 and stacks each step's output at position h: no reversed copy
    first, later = jax.lax.scan(step, last, None, length=horizon - 1, reverse=True)
    return first, later


def _forward(transitions, discount, start_distribution, later, tree, store, keep_visitation):
    """Visitation from ``D_0``: discounted per-arm counts (N, M) and, if asked, ``D_0 .. D_{H-1}`` (H, M^N).

    ``later`` is what `_backward` returned for the same ``store``.
    """
    n_arms, n_states = transitions.shape[:2]
    counts = _marginals(start_distribution, n_arms, n_states)

    def step(carry, policy_or_values):
        distribution, counts, weight = carry
        if store:
            policy = policy_or_values
        else:
            policy = jax.nn.softmax(discount * _contract_all_actions(policy_or_values, transitions, tree), axis=0)
        distribution = _contract_all_actions_transposed(policy * distribution, transitions, tree)
        weight = weight * discount
        counts = counts + weight * _marginals(distribution, n_arms, n_states)
        return (distribution, counts, weight), (distribution if keep_visitation else None)

    start = (start_distribution, counts, jnp.ones((), start_distribution.dtype))
    (_, counts, _), visited = jax.lax.scan(step, start, later)
    visitation = jnp.concatenate([start_distribution[None], visited]) if keep_visitation else None
    return counts, visitation


_TRACE_COUNT = {"gradient": 0, "fit": 0}  # read by the tests: each jitted core traces once per shape


@functools.partial(jax.jit, static_argnames=("budget", "at_most", "horizon", "store"))
def _gradient_core(
    rewards, transitions, start_distribution, feature_counts, discount, l2, *, budget, at_most, horizon, store
):
    _TRACE_COUNT["gradient"] += 1
    return _objective_and_gradient(
        rewards, transitions, start_distribution, feature_counts, discount, budget, at_most, horizon, store, l2
    )


def _objective_and_gradient(
    rewards, transitions, start_distribution, feature_counts, discount, budget, at_most, horizon, store, l2=0.0
):
    tree = _action_tree(transitions.shape[0], budget, at_most)
    first, later = _backward(transitions, rewards, discount, horizon, tree, store)
    expected, _ = _forward(transitions, discount, start_distribution, later, tree, store, False)
    objective = jnp.sum(rewards * feature_counts) - jnp.dot(start_distribution, first)
    centred = rewards - rewards.mean(axis=1, keepdims=True)
    objective = objective - 0.5 * l2 * jnp.sum(centred**2)
    return objective, feature_counts - expected - l2 * centred, expected


def _mismatch(gradient: Array) -> Array:
    """The stopping rule's measure: the largest entry of the gradient's identified (per-arm centred) part."""
    return jnp.max(jnp.abs(gradient - gradient.mean(axis=1, keepdims=True)))


def _span(rewards: Array) -> Array:
    return jnp.max(jnp.max(rewards, axis=1) - jnp.min(rewards, axis=1))


# --------------------------------------------------------------------------------------------------
# Checks


def _machine_memory_gb() -> float:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        return 24.0


def memory_estimate_gb(
    n_arms: int,
    n_states: int,
    budget: int,
    horizon: int,
    *,
    at_most: bool = False,
    store_policies: bool | None = None,
    max_memory_gb: float | None = None,
) -> float:
    """Working memory of one ME-IRL gradient evaluation in GB (GiB), in JAX's default float precision.

    ``store_policies``: the ``H - 1`` per-step policies ``(C, M^N)`` are kept for the forward pass
    (a third fewer tree passes) instead of being recomputed; ``None`` (default) estimates what the
    gradient will do under the limit ``max_memory_gb`` (default: a third of physical memory).
    """
    if store_policies is None:
        limit = _machine_memory_gb() / 3 if max_memory_gb is None else float(max_memory_gb)
        store_policies = _estimate(n_arms, n_states, budget, horizon, at_most, True) <= limit
    return _estimate(n_arms, n_states, budget, horizon, at_most, store_policies)


def _estimate(n_arms, n_states, budget, horizon, at_most, store_policies) -> float:
    itemsize = jnp.dtype(_dtype()).itemsize
    n_joint = n_states**n_arms
    n_actions = _n_joint_actions(n_arms, budget, at_most)
    copies = _WORKING_COPIES + (max(horizon - 1, 0) if store_policies else 0)
    return itemsize * (copies * n_actions * n_joint + (horizon + 4) * n_joint) / 2**30


def _plan(n_arms, n_states, budget, horizon, at_most, max_memory_gb) -> bool:
    """Whether to store the policies; raises when even recomputing them would not fit."""
    machine = _machine_memory_gb()
    limit = machine / 3 if max_memory_gb is None else float(max_memory_gb)
    if _estimate(n_arms, n_states, budget, horizon, at_most, True) <= limit:
        return True
    need = _estimate(n_arms, n_states, budget, horizon, at_most, False)
    if need <= limit:
        return False
    n_actions = _n_joint_actions(n_arms, budget, at_most)
    source = f"a third of this machine's {machine:.3g} GB" if max_memory_gb is None else "max_memory_gb"
    raise ValueError(
        f"ME-IRL on the joint MDP with N={n_arms} arms, M={n_states} states, budget K={budget} needs about "
        f"{need:.3g} GB of working arrays ({n_actions} joint actions x M^N={n_states**n_arms} joint states x "
        f"{_WORKING_COPIES} copies), more than the limit of {limit:.3g} GB ({source}); use fewer arms, or pass "
        f"max_memory_gb=... if you know the memory is there"
    )


def _check_l2(l2) -> float:
    l2 = float(l2)
    if not (np.isfinite(l2) and l2 >= 0.0):
        raise ValueError(f"l2 must be a non-negative number; got {l2!r}")
    return l2


def _check_discount(discount) -> float:
    discount = float(discount)
    if not 0.0 < discount <= 1.0:
        raise ValueError(f"discount must lie in (0, 1]; got {discount!r}")
    return discount


def _dtype():
    return jnp.result_type(float)


def _prepare(rewards, transitions, discount, budget, horizon, at_most, max_memory_gb):
    """Check and convert the arguments of the public functions; returns arrays and the static options."""
    transitions = jnp.asarray(transitions, _dtype())
    rewards = jnp.asarray(rewards, _dtype())
    if transitions.ndim != 4 or transitions.shape[2] != 2 or transitions.shape[1] != transitions.shape[3]:
        raise ValueError(f"transitions must have shape (N, M, 2, M); got {transitions.shape}")
    if rewards.shape != transitions.shape[:2]:
        raise ValueError(f"rewards must have shape (N, M) = {transitions.shape[:2]}; got {rewards.shape}")
    n_arms, n_states = rewards.shape
    budget, horizon, at_most = int(budget), int(horizon), bool(at_most)
    if not 1 <= budget <= n_arms:
        raise ValueError(f"budget must be between 1 and N={n_arms}; got {budget}")
    if horizon < 1:
        raise ValueError(f"horizon must be at least 1; got {horizon}")
    store = _plan(n_arms, n_states, budget, horizon, at_most, max_memory_gb)
    discount = jnp.asarray(_check_discount(discount), _dtype())
    return rewards, transitions, discount, dict(budget=budget, at_most=at_most, horizon=horizon, store=store)


# --------------------------------------------------------------------------------------------------
# Public functions


def empirical_statistics(trajectories: Trajectories, n_states: int, *, discount: float) -> MaxEntStatistics:
    """Empirical start distribution ``(M^N,)`` and discounted feature counts ``(N, M)`` of the trajectories.

    ``feature_counts[i, m] = (1/J) sum_j sum_{h=0}^{H-1} discount^h 1[states[j, h, i] = m]``.
    """
    states = np.asarray(trajectories.states)
    n_trajectories, horizon, n_arms = states.shape
    if states.max() >= n_states:
        raise ValueError(f"states reach {states.max()}, outside 0..{n_states - 1} (M={n_states})")
    discount = _check_discount(discount)
    start = np.ravel_multi_index(tuple(states[:, 0, :].T), (n_states,) * n_arms)
    start_distribution = np.bincount(start, minlength=n_states**n_arms) / n_trajectories
    weights = discount ** np.arange(horizon)
    one_hot = states[..., None] == np.arange(n_states)  # (J, H, N, M)
    counts = np.einsum("h,jhnm->nm", weights, one_hot.astype(np.float64)) / n_trajectories
    return MaxEntStatistics(jnp.asarray(start_distribution, _dtype()), jnp.asarray(counts, _dtype()))


def maxent_gradient(
    rewards: Array,
    transitions: Array,
    statistics: MaxEntStatistics,
    *,
    budget: int,
    horizon: int,
    discount: float,
    at_most_budget: bool = False,
    max_memory_gb: float | None = None,
    l2: float = 0.0,
) -> tuple[Array, Array]:
    """One evaluation of the ME-IRL objective and its gradient (jitted; compiled once per shape).

    rewards: (N, M), transitions: (N, M, 2, M), statistics from `empirical_statistics` ->
    ``(objective (), gradient (N, M))`` with ``gradient = f_emp - f_exp``, the ascent direction of
    the concave dual objective ``theta . f_emp - E_{D_0} V_0``.  With ``l2 > 0`` both are those of
    the penalised objective (module docstring): ``- (l2 / 2) ||theta_c||^2`` and ``- l2 theta_c``,
    ``theta_c`` the rewards centred per arm.
    """
    rewards, transitions, discount, static = _prepare(
        rewards, transitions, discount, budget, horizon, at_most_budget, max_memory_gb
    )
    start, counts = (jnp.asarray(x, _dtype()) for x in statistics)
    l2 = jnp.asarray(_check_l2(l2), _dtype())
    objective, gradient, _ = _gradient_core(rewards, transitions, start, counts, discount, l2, **static)
    return objective, gradient


def expected_feature_counts(
    rewards: Array,
    transitions: Array,
    start_distribution: Array,
    *,
    budget: int,
    horizon: int,
    discount: float,
    at_most_budget: bool = False,
    max_memory_gb: float | None = None,
) -> Array:
    """Discounted per-arm state counts ``(N, M)``: the soft policy of ``rewards`` from ``start_distribution`` (M^N,)."""
    rewards, transitions, discount, static = _prepare(
        rewards, transitions, discount, budget, horizon, at_most_budget, max_memory_gb
    )
    start = jnp.asarray(start_distribution, _dtype())
    zero = jnp.zeros((), _dtype())
    _, _, expected = _gradient_core(rewards, transitions, start, jnp.zeros_like(rewards), discount, zero, **static)
    return expected


@functools.partial(jax.jit, static_argnames=("budget", "at_most", "horizon", "store"))
def _values_core(rewards, transitions, discount, *, budget, at_most, horizon, store):
    del store  # the values are all that is returned
    tree = _action_tree(transitions.shape[0], budget, at_most)
    first, later = _backward(transitions, rewards, discount, horizon, tree, False)
    return jnp.concatenate([first[None], later])


def soft_values(
    rewards: Array, transitions: Array, *, budget: int, horizon: int, discount: float, at_most_budget: bool = False
) -> Array:
    """Soft values ``V_0 .. V_{H-1}`` over joint states: ``(H, M^N)``, arm 0 most significant (``V_H = 0``)."""
    rewards, transitions, discount, static = _prepare(
        rewards, transitions, discount, budget, horizon, at_most_budget, None
    )
    return _values_core(rewards, transitions, discount, **static)


def soft_policy(
    rewards: Array, transitions: Array, *, budget: int, horizon: int, discount: float, at_most_budget: bool = False
) -> Array:
    """The causal soft policy ``pi[h, s, A]``: ``(H, M^N, C)``, actions ordered as `joint_actions`.

    Materialises ``H x M^N x C`` numbers: meant for small problems, inspection and sampling.
    """
    rewards, transitions, discount, static = _prepare(
        rewards, transitions, discount, budget, horizon, at_most_budget, None
    )
    values = _values_core(rewards, transitions, discount, **static)
    tree = _action_tree(transitions.shape[0], static["budget"], static["at_most"])
    n_actions = len(tree.leaves)

    def policy(next_values):
        return jax.nn.softmax(discount * _contract_all_actions(next_values, transitions, tree), axis=0).T

    later = jax.jit(jax.vmap(policy))(values[1:])  # pi_0 .. pi_{H-2}
    uniform = jnp.full((1, values.shape[1], n_actions), 1.0 / n_actions, values.dtype)  # pi_{H-1}: V_H = 0
    return jnp.concatenate([later, uniform])


def visitation_frequencies(
    rewards: Array,
    transitions: Array,
    start_distribution: Array,
    *,
    budget: int,
    horizon: int,
    discount: float,
    at_most_budget: bool = False,
) -> Array:
    """State-visitation frequencies ``D_0 .. D_{H-1}`` over joint states, ``(H, M^N)``, from ``start_distribution``."""
    rewards, transitions, discount, static = _prepare(
        rewards, transitions, discount, budget, horizon, at_most_budget, None
    )
    return _visitation_core(rewards, transitions, jnp.asarray(start_distribution, _dtype()), discount, **static)


@functools.partial(jax.jit, static_argnames=("budget", "at_most", "horizon", "store"))
def _visitation_core(rewards, transitions, start_distribution, discount, *, budget, at_most, horizon, store):
    tree = _action_tree(transitions.shape[0], budget, at_most)
    _, later = _backward(transitions, rewards, discount, horizon, tree, store)
    _, visitation = _forward(transitions, discount, start_distribution, later, tree, store, True)
    return visitation


# --------------------------------------------------------------------------------------------------
# Optimiser


def maxent_init(rewards: Array) -> MaxEntState:
    """Optimiser state at ``rewards`` (N, M)."""
    rewards = jnp.asarray(rewards, _dtype())
    zeros = jnp.zeros_like(rewards)
    return MaxEntState(rewards, zeros, zeros, jnp.zeros((), jnp.int32))


def _update(state: MaxEntState, gradient: Array, learning_rate, optimizer: str) -> MaxEntState:
    """Ascent step on the dual objective; the per-arm mean of the update is removed (it is not identified)."""
    if optimizer == "gradient":
        update = learning_rate * gradient
        first, second = state.first_moment, state.second_moment
    else:  # Adam (Kingma & Ba 2015) with the usual constants
        beta1, beta2, epsilon = 0.9, 0.999, 1e-8
        step = state.step + 1
        first = beta1 * state.first_moment + (1 - beta1) * gradient
        second = beta2 * state.second_moment + (1 - beta2) * gradient**2
        first_hat = first / (1 - beta1**step)
        second_hat = second / (1 - beta2**step)
        update = learning_rate * first_hat / (jnp.sqrt(second_hat) + epsilon)
    update = update - update.mean(axis=1, keepdims=True)
    return MaxEntState(state.rewards + update, first, second, state.step + 1)


def maxent_step(
    state: MaxEntState,
    transitions: Array,
    statistics: MaxEntStatistics,
    *,
    budget: int,
    horizon: int,
    discount: float,
    learning_rate: float = 0.05,
    optimizer: str = "adam",
    at_most_budget: bool = False,
    max_memory_gb: float | None = None,
    l2: float = 0.0,
) -> tuple[MaxEntState, MaxEntInfo]:
    """One optimiser step: one `maxent_gradient` evaluation and an Adam (or plain gradient-ascent) update."""
    _check_optimizer(optimizer)
    objective, gradient = maxent_gradient(
        state.rewards,
        transitions,
        statistics,
        budget=budget,
        horizon=horizon,
        discount=discount,
        at_most_budget=at_most_budget,
        max_memory_gb=max_memory_gb,
        l2=l2,
    )
    new_state = _update(state, gradient, learning_rate, optimizer)
    return new_state, MaxEntInfo(objective, jnp.linalg.norm(gradient), _span(state.rewards))


def _check_optimizer(optimizer):
    if optimizer not in ("adam", "gradient"):
        raise ValueError(f"optimizer must be 'adam' or 'gradient'; got {optimizer!r}")


@functools.partial(jax.jit, static_argnames=("budget", "at_most", "horizon", "store", "n_steps", "optimizer"))
def _fit_core(
    state, transitions, statistics, discount, learning_rate, l2, threshold, *, budget, at_most, horizon, store,
    n_steps, optimizer,
):
    """Up to ``n_steps`` updates, stopping at the first rewards whose `_mismatch` is at most ``threshold``.

    Returns the final state, the info of the evaluated steps (the rest NaN), their number, and the
    expected counts and gradient at the final rewards.
    """
    _TRACE_COUNT["fit"] += 1
    options = (discount, budget, at_most, horizon, store, l2)

    def body(carry):
        state, info, index, _ = carry
        objective, gradient, _ = _objective_and_gradient(state.rewards, transitions, *statistics, *options)
        done = _mismatch(gradient) <= threshold
        recorded = (objective, jnp.linalg.norm(gradient), _span(state.rewards))
        info = MaxEntInfo(*(field.at[index].set(value) for field, value in zip(info, recorded)))
        # at a point that meets the rule the rewards stay: they are the answer the info describes
        updated = _update(state, gradient, learning_rate, optimizer)
        state = jax.tree_util.tree_map(lambda new, old: jnp.where(done, old, new), updated, state)
        return state, info, index + 1, done

    def keep_going(carry):
        _, _, index, done = carry
        return (index < n_steps) & ~done

    empty = jnp.full((n_steps,), jnp.nan, state.rewards.dtype)
    start = (state, MaxEntInfo(empty, empty, empty), jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    state, info, evaluated, _ = jax.lax.while_loop(keep_going, body, start)
    _, gradient, expected = _objective_and_gradient(state.rewards, transitions, *statistics, *options)
    return state, info, evaluated, expected, gradient


def maxent_irl(
    problem: RMAB,
    trajectories: Trajectories,
    *,
    n_steps: int = 500,
    learning_rate: float = 0.05,
    optimizer: str = "adam",
    l2: float = 0.0,
    tolerance: float = 1e-5,
    discount: float | None = None,
    at_most_budget: bool = False,
    init_rewards: Array | None = None,
    statistics: MaxEntStatistics | None = None,
    max_memory_gb: float | None = None,
    warn: bool = True,
) -> MaxEntResult:
    """Fit rewards by maximum causal entropy IRL on the joint MDP (Ziebart et al. 2008; Ziebart 2010).

    Parameters
    ----------
    problem : RMAB
        Known transitions ``(N, M, 2, M)`` and budget ``K``.
    trajectories : Trajectories
        ``(J, H, N)`` expert states; ``H`` is the horizon of the joint MDP (see the module docstring
        for the horizon convention).  The actions are not used: with state-only rewards, count
        matching looks only at the states.
    n_steps, learning_rate : int, float
        At most this many optimiser steps (one gradient evaluation each, all inside one compiled
        loop) and the step size.
    optimizer : {"adam", "gradient"}
        Adam, or plain gradient ascent on the dual objective.
    l2 : float >= 0
        Penalty ``(l2 / 2) ||theta - mean_m theta||^2`` on the mean objective, which makes the optimum
        exist for every data set (module docstring; a Gaussian prior of precision ``J l2`` on the
        centred rewards).  Default 0: the seed's unpenalised ME-IRL, the faithful baseline (and the
        README's Fig. 2 numbers); when its optimum does not exist the result says so.  On the Fig. 2
        problems (N = 2, H = 10, 80 data sets) 29 of 80 unpenalised fits converge in 500 steps, and
        all 80 with ``l2 = 1`` (a prior standard deviation of ``1 / sqrt(J)`` on the centred rewards;
        a smaller ``l2`` is weaker but flatter, and needs more steps).
    tolerance : float >= 0
        Stop once every centred gradient entry is at most ``tolerance * sum_h discount^h`` (an
        expected count within this fraction of a trajectory's discounted count of its states);
        ``0`` runs all ``n_steps`` unless the gradient vanishes exactly.
    discount : float in (0, 1], optional
        Discount of rewards and feature counts over the horizon; defaults to ``problem.discount``.
        ``1.0`` is Ziebart's undiscounted finite-horizon form.
    at_most_budget : bool
        Joint actions are the subsets of *at most* ``K`` arms instead of exactly ``K``.
    init_rewards : (N, M) array, optional
        Starting point, zeros by default.  Every arm keeps its initial mean reward.
    statistics : MaxEntStatistics, optional
        Use these instead of the trajectories' own (e.g. exact expected counts as fractional data).
    max_memory_gb : float, optional
        Refuse problems whose working arrays exceed this (default: a third of physical memory).
    warn : bool
        Raise a `~bayes_rmab.FitWarning` for each problem (they are in ``result.problems`` either way).

    Returns
    -------
    MaxEntResult
        ``rewards`` (N, M), the empirical and fitted expected counts, per-step ``info`` (one entry
        per evaluated step: ``n_steps``, or fewer when the stopping rule was met), ``converged`` and
        ``problems``.
    """
    _check_optimizer(optimizer)
    trajectories.check_against(problem)
    discount = _check_discount(problem.discount if discount is None else discount)
    l2 = _check_l2(l2)
    tolerance = float(tolerance)
    if not (np.isfinite(tolerance) and tolerance >= 0.0):
        raise ValueError(f"tolerance must be a non-negative number; got {tolerance!r}")
    if int(n_steps) < 1:
        raise ValueError(f"n_steps must be at least 1; got {n_steps}")
    init = jnp.zeros((problem.n_arms, problem.n_states)) if init_rewards is None else init_rewards
    init, transitions, discount_array, static = _prepare(
        init, problem.transitions, discount, problem.budget, trajectories.horizon, at_most_budget, max_memory_gb
    )
    if statistics is None:
        statistics = empirical_statistics(trajectories, problem.n_states, discount=discount)
    statistics = MaxEntStatistics(*(jnp.asarray(x, _dtype()) for x in statistics))
    # the unit of the counts: each arm's row of feature counts sums to this
    threshold = tolerance * float(np.sum(discount ** np.arange(trajectories.horizon)))
    state, info, evaluated, expected, gradient = _fit_core(
        maxent_init(init),
        transitions,
        statistics,
        discount_array,
        jnp.asarray(learning_rate, _dtype()),
        jnp.asarray(l2, _dtype()),
        jnp.asarray(threshold, _dtype()),
        **static,
        n_steps=int(n_steps),
        optimizer=optimizer,
    )
    evaluated = int(evaluated)
    info = MaxEntInfo(*(field[:evaluated] for field in info))
    mismatch = float(_mismatch(gradient))
    converged = bool(mismatch <= threshold)
    problems = () if converged else (Problem(
        "maxent_unconverged",
        _unconverged_problem(state.rewards, statistics.feature_counts, expected, info, mismatch, threshold, l2),
        "rewards"),
    )
    if warn and problems:
        from bayes_rmab.inference.results import FitWarning  # not at import: it pulls in NumPyro and ArviZ

        for text in problems:
            warnings.warn(text, FitWarning, stacklevel=2)
    return MaxEntResult(state.rewards, statistics.feature_counts, expected, info, converged, problems)


def _unconverged_problem(rewards, empirical, expected, info, mismatch, threshold, l2) -> str:
    """Why the fit stopped short, in words: the optimum cannot exist, seems not to, or needs more steps."""
    steps = int(info.objective.shape[0])
    text = (
        f"ME-IRL did not converge: after {steps} steps the expected state counts still differ from the "
        f"empirical ones by up to {mismatch:.2g} (stopping rule {threshold:.2g})"
    )
    empirical, expected = np.asarray(empirical), np.asarray(expected)
    # a state an arm is never seen in, but reaches under the fitted policy: no finite reward matches
    # a zero count, so the concave objective has no maximiser (sufficient, not necessary)
    unseen = np.argwhere((empirical == 0) & (expected > 0))
    remedy = "pass l2 > 0 (e.g. l2=1) for a defined answer"
    if l2 == 0 and unseen.size:
        listed = ", ".join(f"arm {arm} in state {state}" for arm, state in unseen[:5])
        listed += ", ..." if len(unseen) > 5 else ""
        return (
            f"{text}; the maximum-likelihood reward does not exist for these data: the trajectories never show "
            f"{listed}, and no finite reward matches a zero count, so the rewards grow without bound; {remedy}"
        )
    span = np.asarray(info.reward_span)
    final_span = float(_span(rewards))
    earlier = float(span[(3 * steps) // 4])
    if l2 == 0 and final_span > 1.05 * earlier:
        return (
            f"{text}; the rewards are still growing (largest within-arm difference {earlier:.3g} -> "
            f"{final_span:.3g} over the last {steps - (3 * steps) // 4} steps): the maximum-likelihood reward "
            f"may not exist for these data; {remedy}, or more steps (n_steps)"
        )
    return f"{text}; use more steps (n_steps) or another learning_rate"
