"""How good are learned rewards?  Policy agreement, reward error, and the value of the plan they give.

Three kinds of metric, each about an *identified* quantity (Whittle indices, and hence every policy
below, are unchanged by a per-arm shift of the rewards; with a fixed temperature the scale is
identified too):

* **Policy agreement** (the seed's metric): `soft_k_l2`, the distance between the soft Whittle
  policies of the true and the learned rewards, averaged over a set of joint states.
* **Reward error**: `reward_difference_error` on the differences ``R[i, m] - R[i, 0]``, and
  `inverted_fraction`, the share of arms whose rewards are not monotone in the state.
* **Decision quality**: `policy_value`, the expected discounted *true* reward earned by the strict
  Whittle top-K policy planned with the learned rewards, against the policy planned with the true
  rewards and a uniformly random choice of K arms, by Monte Carlo with common random numbers.
  Report the normalised ratio ``(V_learned - V_random) / (V_true - V_random)``: on the seed's
  synthetic problems the random policy already earns most of the raw value.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from bayes_rmab.core.problem import RMAB, Trajectories
from bayes_rmab.core.topk import soft_topk, top_k_mask
from bayes_rmab.core.simulate import start_states
from bayes_rmab.core.whittle import whittle

__all__ = [
    "soft_pull_probabilities",
    "soft_k_l2",
    "soft_k_l2_from_probabilities",
    "soft_k_l2_callback",
    "SoftKL2Callback",
    "all_joint_states",
    "RewardError",
    "reward_difference_error",
    "inverted_fraction",
    "PolicyValue",
    "policy_value",
    "normalised_value",
]

MAX_JOINT_STATES = 2**20


# --------------------------------------------------------------------------------------------------
# Policy agreement: the seed's soft-k L2 metric


@partial(jax.jit, static_argnames=("budget",))
def soft_pull_probabilities(
    transitions: Array, rewards: Array, states: Array, *, budget: int, discount: float, temperature
) -> Array:
    """The soft Whittle policy ``soft_topk(W_R[i, s_i], K)`` at each joint state.

    Parameters
    ----------
    transitions : (N, M, 2, M) array
    rewards : (N, M) array
    states : (..., N) int array, joint states (e.g. (J, H, N) visited states, or `all_joint_states`)
    budget : int, ``K`` (static under ``jit``)
    discount : float in (0, 1)
    temperature : positive float, reward units

    Returns
    -------
    (..., N) pull probabilities, summing to ``K`` over the last axis.  NaN where an arm is not
    indexable for ``rewards``.  Jit- and grad-friendly; use it to precompute the true policy once
    for `soft_k_l2_from_probabilities`.
    """
    indices = whittle(transitions, rewards, discount).indices
    states = jnp.asarray(states).astype(jnp.int32)
    scores = indices[jnp.arange(indices.shape[0]), states]  # (..., N): each arm's index in its state
    return soft_topk(scores, budget, temperature=temperature)


def soft_k_l2_from_probabilities(true_probabilities: Array, learned_probabilities: Array) -> Array:
    """Mean over joint states of the L2 distance over arms.  (..., N), (..., N) -> scalar.

    ``mean_s || p_true(s) - p_learned(s) ||_2``: the norm runs over the last (arm) axis, the mean over
    every leading axis, so each joint state given counts once (a state visited twice counts twice).
    Pure ``jnp``: use it inside a jitted training loop with the true probabilities precomputed by
    `soft_pull_probabilities`.  For the per-state distances, take
    ``jnp.linalg.norm(true_probabilities - learned_probabilities, axis=-1)`` directly.
    """
    difference = jnp.asarray(true_probabilities) - jnp.asarray(learned_probabilities)
    # sqrt of a sum of squares written out: jnp.linalg.norm has a NaN gradient at exactly 0
    squared = jnp.sum(difference**2, axis=-1)
    safe = jnp.where(squared > 0, squared, 1.0)
    return jnp.mean(jnp.where(squared > 0, jnp.sqrt(safe), 0.0))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SoftKL2Callback:
    """A `fit` callback: ``{"soft_k_l2": ...}`` of a reward table (N, M), against precomputed true
    probabilities.  A pytree (the arrays are leaves, the budget static), so the compiled fit loop takes
    it as an argument: a second fit with same-shaped arrays does not recompile.  Build it with
    `soft_k_l2_callback`."""

    transitions: Array  # (N, M, 2, M)
    true_probabilities: Array  # (..., N), the soft Whittle policy of the true rewards at ``states``
    states: Array  # (..., N) int joint states
    temperature: Array  # ()
    budget: int = dataclasses.field(metadata=dict(static=True))
    discount: float = dataclasses.field(metadata=dict(static=True))

    def __call__(self, rewards: Array) -> dict:
        learned = soft_pull_probabilities(self.transitions, rewards, self.states, budget=self.budget,
                                          discount=self.discount, temperature=self.temperature)
        return {"soft_k_l2": soft_k_l2_from_probabilities(self.true_probabilities, learned)}


def soft_k_l2_callback(problem: RMAB, true_rewards, states, *, temperature: float) -> SoftKL2Callback:
    """Record the seed's soft-k L2 metric (`soft_k_l2`) at every step of a MAP or VI fit.

    ``br.fit(dataset, method=br.MAP.seed(), callback=br.soft_k_l2_callback(problem, truth, held_out.states,
    temperature=0.1))`` puts ``soft_k_l2`` (at the start and after every epoch) in ``fit_history``.

    Parameters
    ----------
    problem : RMAB
    true_rewards : (N, M)
    states : (..., N) int joint states, or a `Trajectories` (its states): e.g. held-out expert states
    temperature : the fit's temperature
    """
    if isinstance(states, Trajectories):
        states = states.states
    transitions = np.asarray(problem.transitions)
    n_arms, n_states = transitions.shape[:2]
    true_rewards = _check_rewards(true_rewards, (n_arms, n_states), "true_rewards")
    states = jnp.asarray(_check_states(states, n_arms, n_states))
    transitions = jnp.asarray(transitions)
    true_probabilities = soft_pull_probabilities(transitions, jnp.asarray(true_rewards), states, budget=problem.budget,
                                                 discount=problem.discount, temperature=temperature)
    return SoftKL2Callback(transitions, true_probabilities, states, jnp.asarray(temperature, transitions.dtype),
                           int(problem.budget), float(problem.discount))


@jax.jit
def _whittle_pair(transitions, first_rewards, second_rewards, discount):
    """Whittle results of two reward tables on the same arms, stacked: indices (2, N, M), indexable (2, N)."""
    rewards = jnp.stack([first_rewards, second_rewards])
    return jax.vmap(whittle, in_axes=(None, 0, None))(transitions, rewards, discount)


@partial(jax.jit, static_argnames=("budget",))
def _soft_k_l2(indices, states, budget, temperature):
    """indices (2, N, M) for (true, learned), states (..., N) -> the metric."""
    scores = indices[:, jnp.arange(indices.shape[1]), states]  # (2, ..., N)
    probabilities = soft_topk(scores, budget, temperature=temperature)
    return soft_k_l2_from_probabilities(probabilities[0], probabilities[1])


def soft_k_l2(
    transitions, true_rewards, learned_rewards, states, *, budget: int, discount: float, temperature: float
) -> float:
    """The seed's accuracy metric ``||pi_soft(R_true)(s) - pi_soft(R_learned)(s)||_2``, averaged over states.

    ``pi_soft(R)(s) = soft_topk(W_R[i, s_i], K)`` is the N-vector of pull probabilities of the soft
    Whittle policy at joint state ``s``.  The value returned is

        ``(1 / |S|) * sum_{s in S} sqrt( sum_i (pi_soft(R_true)(s)_i - pi_soft(R_learned)(s)_i)^2 )``

    over the joint states ``S`` given (every row of ``states``, duplicates included).  Which states:
    for N = 2 all of them (``all_joint_states(2, M)``, as the seed's Fig. 2); for larger N the states
    visited by held-out expert trajectories, ``trajectories.states`` of shape (J, H, N).

    Zero when the learned rewards equal the true ones up to a per-arm shift.  Not invariant to
    scaling: the temperature is fixed in reward units, so ``2 R`` gives a sharper policy than ``R``.

    Parameters
    ----------
    transitions : (N, M, 2, M) array
    true_rewards, learned_rewards : (N, M) arrays
    states : (..., N) int array of joint states, or a `Trajectories` (its ``states`` are used)
    budget, discount : the problem's ``K`` and ``gamma``
    temperature : positive float, the soft top-k temperature in reward units

    Returns
    -------
    float.  Raises ``ValueError`` if an arm is not indexable under either reward table.
    """
    if isinstance(states, Trajectories):
        states = states.states
    transitions = np.asarray(transitions)
    n_arms, n_states = transitions.shape[:2]
    true_rewards = _check_rewards(true_rewards, (n_arms, n_states), "true_rewards")
    learned_rewards = _check_rewards(learned_rewards, (n_arms, n_states), "learned_rewards")
    states = _check_states(states, n_arms, n_states)
    result = _whittle_pair(jnp.asarray(transitions), jnp.asarray(true_rewards), jnp.asarray(learned_rewards), discount)
    _raise_if_not_indexable(np.asarray(result.indexable), ("true_rewards", "learned_rewards"), "soft Whittle policy")
    return float(_soft_k_l2(result.indices, jnp.asarray(states), int(budget), temperature))


def all_joint_states(n_arms: int, n_states: int, *, max_states: int = MAX_JOINT_STATES) -> np.ndarray:
    """Every joint state of N arms with M states each.  -> (M^N, N) int32.

    Rows in lexicographic order with arm 0 the most significant digit (as ``itertools.product``):
    row ``r`` is ``r`` written in base ``M``.  Meant for small problems (the seed's N = 2); raises
    ``ValueError`` when ``M^N`` exceeds ``max_states``.
    """
    if not (isinstance(n_arms, (int, np.integer)) and n_arms >= 1):
        raise ValueError(f"n_arms must be a positive integer; got {n_arms!r}")
    if not (isinstance(n_states, (int, np.integer)) and n_states >= 1):
        raise ValueError(f"n_states must be a positive integer; got {n_states!r}")
    count = int(n_states) ** int(n_arms)
    if count > max_states:
        raise ValueError(
            f"{n_states}^{n_arms} = {count:.3g} joint states is more than max_states={max_states}; enumerate "
            "joint states only for small problems, and evaluate larger ones at visited states "
            "(e.g. the states (J, H, N) of held-out expert trajectories)"
        )
    rows = np.arange(count, dtype=np.int64)[:, None]
    powers = int(n_states) ** np.arange(n_arms - 1, -1, -1, dtype=np.int64)
    return ((rows // powers) % n_states).astype(np.int32)


# --------------------------------------------------------------------------------------------------
# Reward error on the identified quantities


class RewardError(NamedTuple):
    """Errors of the identified reward differences ``R[i, m] - R[i, 0]``, ``m = 1..M-1``."""

    rmse: Array  # (...,) root mean square error over arms and states m >= 1
    mean_absolute_error: Array  # (...,)
    max_absolute_error: Array  # (...,)


def reward_difference_error(true_rewards, learned_rewards) -> RewardError:
    """RMSE, mean and max absolute error of the reward differences ``R[i, m] - R[i, 0]`` for ``m >= 1``.

    The per-arm shift of the rewards is not identified (Whittle indices ignore it), so only these
    ``N (M - 1)`` differences are compared.  Their scale *is* identified when the likelihood's
    temperature is fixed.

    Parameters
    ----------
    true_rewards : (N, M) array
    learned_rewards : (..., N, M) array; leading axes (e.g. posterior draws (S, N, M)) are kept

    Returns
    -------
    RewardError with fields of shape (...,): over the arms and states of each leading index.
    """
    true_rewards = jnp.asarray(true_rewards)
    learned_rewards = jnp.asarray(learned_rewards)
    if true_rewards.ndim != 2 or true_rewards.shape[1] < 2:
        raise ValueError(f"true_rewards must have shape (N, M) with M >= 2; got {true_rewards.shape}")
    if learned_rewards.shape[-2:] != true_rewards.shape:
        raise ValueError(
            f"learned_rewards must have shape (..., N, M) with (N, M) = {true_rewards.shape}; "
            f"got {learned_rewards.shape}"
        )
    error = _differences(learned_rewards) - _differences(true_rewards)  # (..., N, M-1)
    absolute = jnp.abs(error)
    return RewardError(
        rmse=jnp.sqrt(jnp.mean(error**2, axis=(-2, -1))),
        mean_absolute_error=jnp.mean(absolute, axis=(-2, -1)),
        max_absolute_error=jnp.max(absolute, axis=(-2, -1)),
    )


def _differences(rewards: Array) -> Array:
    return rewards[..., 1:] - rewards[..., :1]


def inverted_fraction(rewards, *, tolerance: float = 0.0) -> Array:
    """Fraction of arms whose rewards are not non-decreasing in the state.  (..., N, M) -> (...,).

    Arm ``i`` is inverted when ``R[i, m+1] < R[i, m] - tolerance`` for some ``m``; equal neighbours
    are not an inversion.  Monotone priors give 0 by construction; unconstrained fits often do not.
    """
    rewards = jnp.asarray(rewards)
    if rewards.ndim < 2:
        raise ValueError(f"rewards must have shape (..., N, M); got {rewards.shape}")
    inverted = jnp.any(jnp.diff(rewards, axis=-1) < -tolerance, axis=-1)  # (..., N)
    return jnp.mean(inverted, axis=-1)


# --------------------------------------------------------------------------------------------------
# Decision quality: the value, under the true rewards, of the plan made with the learned rewards


class PolicyValue(NamedTuple):
    """Monte Carlo values of three policies under the true rewards, with common random numbers.

    Every value is an expected total discounted true reward (see `policy_value` for the convention);
    every ``*_se`` is a Monte Carlo standard error over the ``J`` simulated trajectories.
    """

    learned: float  # V_learned: Whittle top-K planned with the planning rewards
    true: float  # V_true: Whittle top-K planned with the true rewards
    random: float  # V_random: K arms uniformly at random
    learned_se: float
    true_se: float
    random_se: float
    true_minus_learned_se: float  # paired: sd_j(v_true - v_learned) / sqrt(J)
    true_minus_random_se: float
    learned_minus_random_se: float
    ratio: float  # V_learned / V_true
    ratio_se: float
    normalised: float  # (V_learned - V_random) / (V_true - V_random); NaN when V_true == V_random
    normalised_se: float
    returns: np.ndarray  # (3, J): per-trajectory discounted returns of (learned, true, random)
    n_trajectories: int


def policy_value(
    key: Array,
    problem: RMAB,
    planning_rewards,
    true_rewards,
    *,
    horizon: int,
    n_trajectories: int,
    initial_states=None,
) -> PolicyValue:
    """Value under the true rewards of the strict Whittle top-K policy planned with ``planning_rewards``.

    Three policies run on the same ``J = n_trajectories`` simulated trajectories of ``H = horizon``
    decision steps:

    * *learned*: at each step pull the ``K`` arms with the largest ``W_plan[i, s_i]``, the Whittle
      indices ``whittle_indices(P, planning_rewards)``;
    * *true*: the same with the indices of ``true_rewards``;
    * *random*: ``K`` arms uniformly at random.

    **Value convention.**  ``V = E[ sum_{h=0}^{H-1} gamma^h sum_i R_true[i, s_{h,i}] ]``: the true
    reward of the state of every arm at each decision step ``h = 0..H-1``, before that step's
    action, discounted by ``gamma^h`` (``gamma = problem.discount``); ``s_0`` is the initial state.
    The action at the last step therefore moves no reward, and ``s_0`` earns the same for every
    policy: with ``H`` steps, ``H - 1`` decisions matter.

    **Common random numbers.**  For trajectory ``j``, step ``h`` and arm ``i`` one uniform ``u`` drives
    the arm's transition under every policy, by inverse CDF: the next state is the number of
    cumulative-probability entries ``P(s' <= t | s, a)``, ``t = 0..M-2``, that are below ``u``.  Ties
    among equal indices in the top-K are broken at random by 32 random bits per ``(j, h, i)``, shared
    by the learned and the true policy (all-equal planning rewards thus give a random policy).  The
    random policy takes the K arms with the largest of its own 32 random bits per ``(j, h, i)``,
    from its own key.  (Two arms drawing the same 32 bits at the K-th place, about ``N / 2^32`` per
    step, fall back to the lower arm number.)  All keys
    derive from ``key``, so the same ``key`` gives the same numbers in every call: comparing several
    learned reward tables with one ``key`` keeps ``V_true`` and ``V_random`` identical across calls,
    and planning with the true rewards gives ``ratio == normalised == 1`` exactly.

    **Standard errors.**  ``*_se`` of a value is ``sd_j(v_j) / sqrt(J)`` of the per-trajectory returns
    ``v_j``; differences use the paired per-trajectory differences.  The ratios are ratios of means;
    their standard errors come from the delta method on the paired per-trajectory values:
    ``se(A / B) = sd_j(a_j - (A / B) b_j) / (sqrt(J) |B|)``, with ``a_j = v_learned - v_random`` and
    ``b_j = v_true - v_random`` for the normalised ratio (``a_j = v_learned``, ``b_j = v_true`` for the
    raw one).  The paired form is what makes the normalised ratio precise.

    **Posteriors.**  To score a posterior, pass the posterior mean of the rewards (anchored with
    ``R[i, 0] = 0`` by the monotone models, so the mean of the draws is meaningful) as
    ``planning_rewards``; or call once per draw with the same ``key`` to get the distribution of the
    value over the posterior with common random numbers.

    Parameters
    ----------
    key : JAX PRNG key
    problem : RMAB (transitions, budget ``K``, discount ``gamma``)
    planning_rewards : (N, M) rewards the learned policy plans with (e.g. a MAP or a posterior mean)
    true_rewards : (N, M) rewards the value is measured in
    horizon : ``H >= 1``, decision steps per trajectory
    n_trajectories : ``J >= 2``
    initial_states : None (every arm starts in state 0, as in the seed and `rollout`), ``"uniform"``
        (independent uniform states, drawn from ``key``), or an int array (N,) or (J, N)

    Returns
    -------
    PolicyValue
    """
    n, m = problem.n_arms, problem.n_states
    if not (isinstance(horizon, (int, np.integer)) and horizon >= 1):
        raise ValueError(f"horizon must be a positive integer; got {horizon!r}")
    if not (isinstance(n_trajectories, (int, np.integer)) and n_trajectories >= 2):
        raise ValueError(f"n_trajectories must be an integer >= 2 (standard errors need two); got {n_trajectories!r}")
    planning_rewards = _check_rewards(planning_rewards, (n, m), "planning_rewards")
    true_rewards = _check_rewards(true_rewards, (n, m), "true_rewards")
    dtype = jnp.asarray(problem.transitions).dtype
    transitions = jnp.asarray(problem.transitions, dtype)
    indices = _whittle_pair(
        transitions, jnp.asarray(planning_rewards, dtype), jnp.asarray(true_rewards, dtype), problem.discount
    )
    _raise_if_not_indexable(np.asarray(indices.indexable), ("planning_rewards", "true_rewards"), "Whittle policy")
    start_key, simulation_key = jax.random.split(key)
    start = start_states(start_key, initial_states, int(n_trajectories), n, m)
    returns = _simulate_returns(
        simulation_key,
        transitions,
        indices.indices,
        jnp.asarray(true_rewards, dtype),
        start,
        jnp.asarray(problem.discount, dtype),
        horizon=jnp.asarray(horizon, jnp.int32),
        budget=problem.budget,
    )
    return _summarise(np.asarray(returns, dtype=np.float64))


def normalised_value(
    key: Array,
    problem: RMAB,
    planning_rewards,
    true_rewards,
    *,
    horizon: int,
    n_trajectories: int,
    initial_states=None,
) -> float:
    """``(V_learned - V_random) / (V_true - V_random)`` from `policy_value` (same arguments): 1 is the
    true-reward plan, 0 is no better than random."""
    return policy_value(
        key, problem, planning_rewards, true_rewards,
        horizon=horizon, n_trajectories=n_trajectories, initial_states=initial_states,
    ).normalised


@partial(jax.jit, static_argnames=("budget",))
def _simulate_returns(key, transitions, indices, true_rewards, start, discount, *, horizon, budget):
    """Discounted true returns of (learned, true, random) on common random numbers.

    transitions (N, M, 2, M), indices (2, N, M) for (learned, true), true_rewards (N, M),
    start (J, N) -> (3, J).
    """
    n_trajectories, n = start.shape
    n_states = transitions.shape[1]
    dtype = transitions.dtype
    arms = jnp.arange(n)
    # P(s' <= t | s, a) for t = 0..M-2; the last entry (1 up to round-off) is never needed
    cumulative = jnp.cumsum(transitions, axis=-1)[..., :-1]  # (N, M, 2, M-1)
    # The top-K only compares indices, so it runs on their ranks among all N M values of the same
    # table: order-preserving, equal values share a rank (-0.0 and 0.0 included), and small integers.
    flat = indices.reshape(2, n * n_states)
    ranks = jax.vmap(jnp.searchsorted)(jnp.sort(flat, axis=-1), flat).reshape(2, n, n_states)
    ranks = ranks.astype(jnp.uint32)
    rank_bits = max(1, math.ceil(math.log2(n * n_states)))
    transition_key, tie_key, random_key = jax.random.split(key, 3)
    no_preference = jnp.zeros((n_trajectories, n), jnp.uint32)

    def step(h, carry):
        states, total = carry  # (3, J, N), (3, J)
        reward = jnp.sum(true_rewards[arms, states], axis=-1)  # (3, J)
        total = total + discount**h * reward
        # learned and true share the tie-breaking bits; the random policy is "all tied", own bits
        tie_bits = jax.random.bits(jax.random.fold_in(tie_key, h), (n_trajectories, n), jnp.uint32)
        scores = ranks[jnp.arange(2)[:, None, None], arms, states[:2]]  # (2, J, N)
        planned = top_k_mask(scores, budget, tie_break=jnp.broadcast_to(tie_bits, scores.shape), score_bits=rank_bits)
        random_bits = jax.random.bits(jax.random.fold_in(random_key, h), (n_trajectories, n), jnp.uint32)
        random = top_k_mask(no_preference, budget, tie_break=random_bits, score_bits=0)
        actions = jnp.concatenate([planned, random[None]]).astype(jnp.int32)  # (3, J, N)
        # inverse CDF with one uniform per (j, h, i), the same for every policy
        uniforms = jax.random.uniform(
            jax.random.fold_in(transition_key, h), (n_trajectories, n), dtype, minval=jnp.finfo(dtype).tiny
        )
        below = cumulative[arms, states, actions] < uniforms[..., None]  # (3, J, N, M-1)
        next_states = jnp.sum(below, axis=-1, dtype=jnp.int32)
        return next_states, total

    states = jnp.broadcast_to(start, (3, n_trajectories, n))
    total = jnp.zeros((3, n_trajectories), dtype)
    # a loop with a traced length: one compilation serves every horizon (nothing differentiates it)
    _, total = jax.lax.fori_loop(0, horizon, step, (states, total))
    return total


def _summarise(returns: np.ndarray) -> PolicyValue:
    learned, true, random = returns
    count = returns.shape[1]

    def se(values):
        return float(np.std(values, ddof=1) / math.sqrt(count))

    def ratio_and_se(numerator, denominator):
        a, b = numerator.mean(), denominator.mean()
        if b == 0:
            return math.nan, math.nan
        ratio = a / b
        return float(ratio), float(np.std(numerator - ratio * denominator, ddof=1) / (math.sqrt(count) * abs(b)))

    ratio, ratio_se = ratio_and_se(learned, true)
    normalised, normalised_se = ratio_and_se(learned - random, true - random)
    return PolicyValue(
        learned=float(learned.mean()),
        true=float(true.mean()),
        random=float(random.mean()),
        learned_se=se(learned),
        true_se=se(true),
        random_se=se(random),
        true_minus_learned_se=se(true - learned),
        true_minus_random_se=se(true - random),
        learned_minus_random_se=se(learned - random),
        ratio=ratio,
        ratio_se=ratio_se,
        normalised=normalised,
        normalised_se=normalised_se,
        returns=returns,
        n_trajectories=count,
    )


# --------------------------------------------------------------------------------------------------
# checks shared by the metrics


def _check_rewards(rewards, shape, name) -> np.ndarray:
    array = np.asarray(rewards, dtype=np.float64)
    if array.shape != tuple(shape):
        raise ValueError(f"{name} must have shape (N, M) = {tuple(shape)}; got {array.shape}")
    bad = np.argwhere(~np.isfinite(array))
    if bad.size:
        arm, state = bad[0]
        raise ValueError(f"{name}[{arm}, {state}] = {array[arm, state]} is not finite ({len(bad)} entries like this)")
    return array


def _check_states(states, n_arms, n_states) -> np.ndarray:
    array = np.asarray(states)
    if array.ndim < 1 or array.shape[-1] != n_arms:
        raise ValueError(f"states must have shape (..., N) with N={n_arms} arms on the last axis; got {array.shape}")
    if array.size == 0:
        raise ValueError(f"states is empty: shape {array.shape}")
    if not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"states must be an integer array; got dtype {array.dtype}")
    bad = np.argwhere((array < 0) | (array >= n_states))
    if bad.size:
        where = tuple(int(x) for x in bad[0])
        raise ValueError(f"states{list(where)} = {array[where]} is outside 0..{n_states - 1} (M={n_states})")
    return array.astype(np.int32)


def _raise_if_not_indexable(indexable: np.ndarray, names, policy: str) -> None:
    """indexable: (len(names), N) bool, one row per reward table."""
    for row, name in zip(indexable, names):
        bad = np.flatnonzero(~row)
        if bad.size:
            raise ValueError(
                f"arms {bad[:10].tolist()} ({bad.size} in all) are not indexable for {name}; "
                f"the {policy} is undefined for them"
            )
