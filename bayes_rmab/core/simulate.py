"""Synthetic RMABs (the seed paper's generator) and expert rollouts under the soft Whittle policy."""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from bayes_rmab.core.problem import RMAB, Trajectories, parse_initial_states
from bayes_rmab.core.topk import (
    EXACT_K_RECURSION_MAX, log_elementary_symmetric_prefixes, soft_topk, top_k_mask, topk_threshold,
)
from bayes_rmab.core.whittle import whittle

__all__ = [
    "random_rmab",
    "random_rewards",
    "random_transitions",
    "rollout",
    "start_states",
    "sample_actions",
    "sample_actions_each",
    "sample_k_subset",
    "sample_k_subset_split",
    "SplitSetup",
    "split_setup",
    "split_draw",
    "uses_split",
    "uniform_numbers",
    "flat_draws",
    "SAMPLINGS",
]

SAMPLINGS = ("bernoulli", "exact_k", "top_k")


def flat_draws(draw, key, shape, *args, **kwargs) -> Array:
    """``draw(key, shape, *args, **kwargs)`` (a `jax.random` sampler) drawn as one flat vector, then
    reshaped: the same numbers, bit for bit (threefry's counters are the positions in the flattened
    array), but compiled in a fraction of the time.  XLA's CPU compiler spends seconds to tens of
    seconds on the counters of a multi-axis shape (jax 0.10: 24 s for ``bits`` of shape (50, 3, 8, 12),
    0.5 s for the same 14,400 flat), and every first fit of a new shape paid it."""
    shape = tuple(shape)
    return draw(key, (math.prod(shape),), *args, **kwargs).reshape(shape)


def _bernoulli(key, p) -> Array:
    """``jax.random.bernoulli(key, p)``, drawn flat (`flat_draws`).  p: (...) -> bool (...)."""
    return flat_draws(jax.random.uniform, key, p.shape, p.dtype) < p


def _categorical(key, logits) -> Array:
    """``jax.random.categorical(key, logits, axis=-1)``, drawn flat (`flat_draws`; the Gumbel-max trick
    it uses).  logits: (..., M) -> (...)."""
    return jnp.argmax(logits + flat_draws(jax.random.gumbel, key, logits.shape, logits.dtype), axis=-1)


def random_transitions(key: Array, n_arms: int, n_states: int) -> np.ndarray:
    """Uniformly random transitions where pulling is strictly better.  -> (N, M, 2, M) float64.

    "Better" is first-order stochastic dominance: for every arm, state and threshold ``t``,
    ``P(next >= t | pull) > P(next >= t | passive)``.  Two sorted uniform vectors make the two
    cumulative distributions of each row; the elementwise minimum goes to the pull action.  Drawn
    in float32 so that a key gives the same problem with and without ``jax_enable_x64``.
    """
    cut_points = jnp.sort(flat_draws(jax.random.uniform, key, (2, n_arms, n_states, n_states - 1), jnp.float32), axis=-1)
    cdf = jnp.stack([jnp.max(cut_points, axis=0), jnp.min(cut_points, axis=0)], axis=2)  # (N, M, 2, M-1)
    cdf = np.asarray(cdf, dtype=np.float64)
    edges = np.concatenate([np.zeros(cdf.shape[:-1] + (1,)), cdf, np.ones(cdf.shape[:-1] + (1,))], axis=-1)
    return np.diff(edges, axis=-1)


def random_rmab(key: Array, n_arms: int, n_states: int, *, budget: int, discount: float) -> RMAB:
    """The seed's synthetic problem: uniform transitions with pulling strictly better (see `random_transitions`)."""
    return RMAB(random_transitions(key, n_arms, n_states), budget, discount)


def random_rewards(key: Array, n_arms: int, n_states: int) -> np.ndarray:
    """The seed's rewards: uniform on [0, 1], strictly increasing in the state.  -> (N, M) float64."""
    values = jax.random.uniform(key, (n_arms, n_states), jnp.float32)
    return np.asarray(jnp.sort(values, axis=-1), dtype=np.float64)


def rollout(
    key: Array,
    problem: RMAB,
    rewards,
    *,
    n_trajectories: int,
    horizon: int,
    temperature: float,
    sampling: str = "bernoulli",
    initial_states=None,
) -> Trajectories:
    """Expert trajectories under the soft Whittle policy for ``rewards``.

    Parameters
    ----------
    key : JAX PRNG key; the same key gives the same trajectories
    problem : RMAB
    rewards : (N, M) the expert's rewards
    n_trajectories, horizon : ``J`` and ``H``
    temperature : soft top-k temperature, reward units
    sampling : how the expert acts on the pull probabilities ``p = soft_topk(W, K)``:
        ``"bernoulli"`` pulls each arm independently with ``p_i`` (exactly the default likelihood's
        model; a step may pull more or fewer than K arms), ``"exact_k"`` draws exactly K arms from the
        same scores conditioned on K pulls, ``"top_k"`` pulls the K largest indices (ties at random).
    initial_states : None (every arm starts in state 0, as in the seed), ``"uniform"``, or an int
        array (N,) or (J, N).

    Returns
    -------
    Trajectories with states and actions of shape (J, H, N).
    """
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {SAMPLINGS}; got {sampling!r}")
    if not (isinstance(horizon, int) and horizon >= 1 and isinstance(n_trajectories, int) and n_trajectories >= 1):
        raise ValueError(f"horizon and n_trajectories must be positive integers; got {horizon!r}, {n_trajectories!r}")
    n, m = problem.n_arms, problem.n_states
    rewards = np.asarray(rewards, dtype=np.float64)
    if rewards.shape != (n, m):
        raise ValueError(f"rewards must have shape (N, M) = {(n, m)}; got {rewards.shape}")
    result = whittle(problem.transitions, rewards, problem.discount)
    bad = np.flatnonzero(~np.asarray(result.indexable))
    if bad.size:
        raise ValueError(f"arms {bad[:10].tolist()} are not indexable for these rewards; the Whittle policy is undefined")
    start_key, key = jax.random.split(key)
    start = start_states(start_key, initial_states, n_trajectories, n, m)
    states, actions = _simulate(
        key,
        jnp.asarray(problem.transitions),
        result.indices,
        start,
        jnp.asarray(temperature, result.indices.dtype),
        horizon=horizon,
        budget=problem.budget,
        sampling=sampling,
    )
    return Trajectories(
        np.asarray(states), np.asarray(actions), m, problem.budget, allow_over_budget=sampling == "bernoulli"
    )


def start_states(key: Array, initial_states, n_trajectories: int, n_arms: int, n_states: int) -> Array:
    """First states of ``J`` simulated trajectories.  -> (J, N) int32.

    ``initial_states`` : None (every arm starts in state 0, as in the seed), ``"uniform"``
    (independent uniform states drawn from ``key``), or an int array (N,) or (J, N); checked by
    `bayes_rmab.core.problem.parse_initial_states`.
    """
    start = parse_initial_states(initial_states, n_trajectories, n_arms, n_states)
    if start is None:
        return jnp.zeros((n_trajectories, n_arms), jnp.int32)
    if isinstance(start, str):  # "uniform"
        # int32: the scan carry is int32
        return jax.random.randint(key, (n_trajectories, n_arms), 0, n_states, dtype=jnp.int32)
    return jnp.asarray(start)


@partial(jax.jit, static_argnames=("horizon", "budget", "sampling"))
def _simulate(key, transitions, indices, start, temperature, *, horizon, budget, sampling):
    n = transitions.shape[0]
    arms = jnp.arange(n)

    def step(states, step_key):  # states: (J, N)
        action_key, move_key = jax.random.split(step_key)
        scores = indices[arms, states]
        actions = sample_actions(action_key, scores, budget, temperature=temperature, sampling=sampling)
        next_distribution = transitions[arms, states, actions]  # (J, N, M)
        next_states = _categorical(move_key, jnp.log(next_distribution))
        return next_states.astype(jnp.int32), (states, actions)

    _, (states, actions) = jax.lax.scan(step, start, jax.random.split(key, horizon))
    return jnp.swapaxes(states, 0, 1), jnp.swapaxes(actions, 0, 1)  # (J, H, N)


def sample_actions(key, scores: Array, budget: int, *, temperature, sampling: str = "bernoulli") -> Array:
    """The expert's actions at given index scores: the one sampler of expert actions (rollouts, the
    fit's posterior predictive, the posterior predictive check).  scores: (..., N) -> (..., N) int32.

    ``sampling``: ``"bernoulli"`` (each arm with its soft top-k probability), ``"exact_k"`` (exactly
    ``budget`` arms, ``P(A) ∝ exp(sum_{i in A} scores_i / temperature)``), ``"top_k"`` (the ``budget``
    largest scores, ties at random).  Every row of the leading axes gets its own randomness.

    ``"exact_k"`` samples by the recursion (`sample_k_subset`, O(N K) time and memory) up to ``N K =
    EXACT_K_RECURSION_MAX``, the likelihood's own switch, and above it by `sample_k_subset_split`
    (the same law, O(N) memory).
    """
    if sampling == "bernoulli":
        p = soft_topk(scores, budget, temperature=temperature)
        return _bernoulli(key, p).astype(jnp.int32)
    rows = scores.reshape(-1, scores.shape[-1])
    keys = jax.random.split(key, rows.shape[0])
    if sampling == "top_k":
        # random tie-breaking, drawn afresh for every row (one shared order would make all
        # trajectories break a tie the same way at each step)
        order = jax.vmap(lambda k: jax.random.permutation(k, rows.shape[-1]))(keys)  # (rows, N)
        # the top-k of the shuffled scores prefers the earlier shuffled position: a random arm
        chosen = top_k_mask(jnp.take_along_axis(rows, order, axis=-1), budget)
        index = jnp.arange(rows.shape[0])[:, None]
        actions = jnp.zeros(rows.shape, jnp.int32).at[index, order].set(chosen.astype(jnp.int32))
    elif rows.shape[-1] * budget <= EXACT_K_RECURSION_MAX:
        actions = jax.vmap(sample_k_subset, in_axes=(0, 0, None))(keys, rows / temperature, budget)
    else:
        # one row at a time: each row's rejection loop stops at its own acceptance, not at the slowest row's
        actions = jax.lax.map(lambda row: sample_k_subset_split(row[0], row[1], budget), (keys, rows / temperature))
    return actions.reshape(scores.shape)


def sample_actions_each(keys, scores: Array, budget: int, *, temperature, sampling: str = "bernoulli") -> Array:
    """`sample_actions` of each leading slice with its own key: ``vmap(sample_actions)`` over ``keys``
    (D,) and ``scores`` (D, ..., N) -> (D, ..., N) int32, the same draws.

    Exact-K above ``N K = EXACT_K_RECURSION_MAX`` takes every row of every slice one at a time instead:
    under ``vmap`` a batch's rejection loop (`sample_k_subset_split`) runs until its slowest row is
    accepted, every proposal drawn for the whole batch (at N = 100,000, K = 1,000, 6 slices at a time:
    about 3 proposals a row instead of 1.6, issue 23)."""
    rows = scores.reshape(scores.shape[0], -1, scores.shape[-1])  # (D, R, N)
    if sampling != "exact_k" or rows.shape[-1] * budget <= EXACT_K_RECURSION_MAX:
        return jax.vmap(lambda key, x: sample_actions(key, x, budget, temperature=temperature, sampling=sampling))(
            keys, scores)
    row_keys = jax.vmap(lambda key: jax.random.split(key, rows.shape[1]))(keys)  # `sample_actions`'s own keys
    flat = (row_keys.reshape(-1), rows.reshape(-1, rows.shape[-1]) / temperature)
    # every stage of a row unbatched: batching the rows' set-up and final pass took longer (56 s of CPU
    # against 45 s for the check at N = 100,000), the batched top-k and threshold dearer than the loops saved
    actions = jax.lax.map(lambda row: sample_k_subset_split(row[0], row[1], budget), flat)
    return actions.reshape(scores.shape)


def uses_split(n_arms: int, budget: int) -> bool:
    """Whether `sample_actions` draws exact-K rows of ``n_arms`` by `sample_k_subset_split` (``N K`` above
    ``EXACT_K_RECURSION_MAX``) with ``0 < K < N``, the rows that sampler sets up (`split_setup`)."""
    return n_arms * budget > EXACT_K_RECURSION_MAX and 0 < budget < n_arms


def sample_k_subset(key, logits, k) -> Array:
    """One draw of exactly ``k`` arms with ``P(A) ∝ exp(sum_{i in A} logits_i)``.  logits: (N,) -> (N,).

    Backward sampling through the prefix tables ``log e_j(logits_1..i)``: arm ``i`` is included with
    probability ``exp(logit_i) e_{r-1}(first i-1) / e_r(first i)`` where ``r`` arms remain to pick.
    """
    n = logits.shape[0]
    _, before = log_elementary_symmetric_prefixes(logits, k)  # (N, k+1): log e_j over arms < i
    uniforms = jax.random.uniform(key, (n,), logits.dtype)

    _, chosen = jax.lax.scan(_pick, jnp.int32(k), (logits, before, uniforms), reverse=True)
    return chosen


def _pick(remaining, inputs):
    """One backward step of the recursion's sampler: include arm ``i`` with probability
    ``exp(logit_i) e_{r-1}(arms < i) / e_r(arms <= i)``, ``r = remaining`` arms still to pick."""
    logit, table_before, u = inputs
    total = jnp.logaddexp(table_before[remaining], table_before[jnp.maximum(remaining - 1, 0)] + logit)
    include_log_p = jnp.where(remaining > 0, table_before[jnp.maximum(remaining - 1, 0)] + logit - total, -jnp.inf)
    take = jnp.log(u) < include_log_p
    return remaining - take.astype(jnp.int32), take.astype(jnp.int32)


# arms of the exactly sampled core of `sample_k_subset_split`: a (core, core + 1) recursion table per row
SPLIT_CORE = 512
# proposals before `sample_k_subset_split` gives up (and returns a count other than k, which callers check)
SPLIT_MAX_TRIES = 10_000


def sample_k_subset_split(key, logits, k, *, core: int = SPLIT_CORE, max_tries: int = SPLIT_MAX_TRIES) -> Array:
    """One draw of exactly ``k`` arms with ``P(A) ∝ exp(sum_{i in A} logits_i)``, in O(N) memory.
    logits: (N,) -> (N,) int32.  The law of `sample_k_subset`, not its random numbers.

    The law is that of independent pulls ``x_i ~ Bernoulli(p_i)``, ``p_i = sigmoid(logits_i - lam)``
    for any ``lam``, conditioned on ``sum x = k``; ``lam`` is the soft top-k threshold (``sum p = k``).
    The ``core`` arms with the largest ``p (1 - p)`` (the undecided ones; a choice that depends on
    the logits only) are set apart as ``S``, the rest are ``R``.  Conditioned on the count,
    ``P(x_R) ∝ Bernoulli(x_R) P(sum x_S = k - sum x_R)``, so ``x_R`` is drawn by rejection: propose
    independent pulls, accept with probability ``P_S(k - sum x_R) / max_j P_S(j)`` (``P_S``, the
    count law of the core, exactly by the recursion over its arms).  Then ``x_S`` is drawn given its
    count ``k - sum x_R`` by the recursion (`sample_k_subset`'s backward pass).  Both steps are
    exact.  A proposal is accepted with probability ``P(sum x = k) / max_j P_S(j)``, about the square
    root of the core's share of the count's variance (near 1 when few arms are undecided, 0.1 to 0.5
    otherwise; the core holds at least ``core / N`` of the variance, so at least about
    ``sqrt(core / N)``: 0.07 at N = 100,000).  After ``max_tries`` rejections (probability below 1e-20
    up to N = 10^8) the last proposal is returned as it is, with a count other than ``k``, which a
    caller can check.
    """
    n = logits.shape[0]
    if k <= 0 or k >= n:
        return jnp.full(n, int(k >= n), jnp.int32)
    return split_draw(key, split_setup(logits, k, core=core), k, max_tries=max_tries)


class SplitSetup(NamedTuple):
    """What `sample_k_subset_split` computes from the logits alone, before any random number: every draw
    of the same logits (`split_draw`, each with its own key) shares it.  For a row of N arms, a core of C."""

    members: Array  # (C,) int32, the core's arms, most undecided first
    z_core: Array  # (C,) their logits less the soft top-k threshold
    before: Array  # (C, C + 1) the core's prefix count law, in logs (`_log_count_tables`)
    log_accept: Array  # (C + 1,) log of the acceptance probability of each count the core must make up
    rest: Array  # (N,) the pull probabilities of the arms outside the core (0 on the core)


def split_setup(logits, k, *, core: int = SPLIT_CORE) -> SplitSetup:
    """`sample_k_subset_split`'s set-up of ``logits`` (N,), for ``0 < k < N``: the threshold, the core and its
    count tables (its docstring).  Drawing again from the same logits needs only `split_draw`: at N =
    100,000 the set-up is about half of a draw's time (issue 23)."""
    n = logits.shape[0]
    core = min(int(core), n)
    z = logits - topk_threshold(logits, k, jnp.asarray(1.0, logits.dtype))
    p = jax.nn.sigmoid(z)
    _, members = jax.lax.top_k(p * (1 - p), core)  # (core,)
    z_core = z[members]
    log_count, before = _log_count_tables(z_core)  # (core + 1,), (core, core + 1)
    return SplitSetup(members, z_core, before, log_count - jnp.max(log_count), p.at[members].set(0.0))


def split_draw(key, setup: SplitSetup, k, *, max_tries: int = SPLIT_MAX_TRIES) -> Array:
    """One draw of `sample_k_subset_split` from its set-up (`split_setup`, ``0 < k < N``): the rejection
    of the pulls outside the core, then the core's own.  -> (N,) int32, the same as
    ``sample_k_subset_split(key, logits, k)``."""
    members, z_core, before, log_accept, rest = setup
    n, core = rest.shape[0], members.shape[0]
    dtype = rest.dtype
    propose_key, core_key = jax.random.split(key)

    def propose(state):
        tries, _, _, _ = state
        pulls_key, accept_key = jax.random.split(jax.random.fold_in(propose_key, tries))
        pulls = (uniform_numbers(pulls_key, n, dtype) < rest).astype(jnp.int32)
        need = jnp.int32(k) - jnp.sum(pulls, dtype=jnp.int32)
        possible = (need >= 0) & (need <= core)
        accept = possible & (jnp.log(jax.random.uniform(accept_key, (), dtype)) < log_accept[jnp.clip(need, 0, core)])
        return tries + 1, accept, pulls, need

    def rejected(state):
        tries, accept, _, _ = state
        return ~accept & (tries < max_tries)

    start = (jnp.int32(0), jnp.bool_(False), jnp.zeros(n, jnp.int32), jnp.int32(k))
    _, _, pulls, need = jax.lax.while_loop(rejected, propose, start)
    uniforms = jax.random.uniform(core_key, (core,), dtype)

    _, taken = jax.lax.scan(_pick, jnp.clip(need, 0, core), (z_core, before, uniforms), reverse=True)
    return pulls.at[members].set(taken)


_THREEFRY_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def uniform_numbers(key, n: int, dtype) -> Array:
    """``jax.random.uniform(key, (n,), dtype)``, the same numbers bit for bit, about three times faster on CPU.

    On CPU, JAX lowers its Threefry-2x32 hash as a loop of 5 passes over the whole array (4 rounds
    each), so the numbers cannot fuse with what uses them; here the 20 rounds are written out as
    elementwise operations (Salmon et al. 2011, as `jax.random` does them: the counter of entry ``i``
    is the 64-bit ``i``, the two output words XORed for 32 bits, concatenated for 64), which XLA fuses
    into one pass: at N = 100,000, 0.4 ms instead of 1.1 ms, most of a proposal of
    `sample_k_subset_split` (issue 23).  Used only where it is `jax.random`'s own stream (a Threefry
    key, ``jax_threefry_partitionable``, float32 or float64), else `jax.random.uniform` itself;
    tests/core/test_simulate.py holds the two equal.
    """
    dtype = jnp.dtype(dtype)
    if not jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(key)  # a raw uint32 key: the default implementation's
    if (str(jax.random.key_impl(key)) != "threefry2x32" or not jax.config.jax_threefry_partitionable
            or dtype not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)) or n >= 2**32):
        return jax.random.uniform(key, (n,), dtype)
    k1, k2 = jax.random.key_data(key)
    x1 = jax.lax.iota(jnp.uint32, n)  # the counter's low word; its high word is 0
    x0, x1 = _threefry_2x32(k1, k2, jnp.zeros_like(x1), x1)
    if dtype == jnp.float32:
        bits, mantissa, one = x0 ^ x1, 23, np.float32(1.0)
    else:
        bits, mantissa, one = (x0.astype(jnp.uint64) << np.uint64(32)) | x1.astype(jnp.uint64), 52, np.float64(1.0)
    width = np.dtype(bits.dtype).itemsize * 8
    exponent = bits.dtype.type(one.view(np.dtype(f"uint{width}")))
    floats = jax.lax.bitcast_convert_type((bits >> bits.dtype.type(width - mantissa)) | exponent, dtype) - one
    return jnp.maximum(jnp.zeros((), dtype), floats)  # `jax.random.uniform`'s own clamp at minval 0


def _threefry_2x32(k1, k2, x0, x1):
    """The Threefry-2x32 hash of the counters (x0, x1) under the key (k1, k2), 20 rounds written out."""
    keys = (k1, k2, k1 ^ k2 ^ np.uint32(0x1BD11BDA))
    x0, x1 = x0 + keys[0], x1 + keys[1]
    for block in range(5):
        for rotation in _THREEFRY_ROTATIONS[block % 2]:
            x0 = x0 + x1
            x1 = x0 ^ ((x1 << np.uint32(rotation)) | (x1 >> np.uint32(32 - rotation)))
        x0 = x0 + keys[(block + 1) % 3]
        x1 = x1 + keys[(block + 2) % 3] + np.uint32(block + 1)
    return x0, x1


def _log_count_tables(z) -> tuple[Array, Array]:
    """The count law of independent pulls ``x_i ~ Bernoulli(sigmoid(z_i))`` and of its prefixes, in logs.
    z: (C,) -> ``log P(sum x = j)`` (C + 1,), and (C, C + 1) ``log P(sum_{l < i} x_l = j)`` for each ``i``.

    What `sample_k_subset_split` needs of the core: `_pick` reads the prefix rows as it reads the
    recursion's ``log e_j`` (a row's constant cancels in its ratios), so the draws have the same law.
    The recursion of probabilities, ``q_j <- q_j (1 - p_i) + q_(j-1) p_i``, adds two non-negative terms a
    step: against float64, its logs are within 3e-6 wherever the probability is above 1e-26 (the
    log-space recursion's, `log_elementary_symmetric_prefixes`, within 3e-4), and for a core of 512 it
    takes 0.8 ms where that took 7 ms of the 13 ms a row of the predictive check took at N = 100,000
    (issue 23): two products against a ``logaddexp``.  It differs only where a prefix's probability is
    below float32's smallest (about 1e-38): there it is 0 (``-inf``, never picked), and such a state
    is reached with probability at most 1e-38 over that of the core's count drawn: never, in practice.
    """
    p, not_p = jax.nn.sigmoid(z), jax.nn.sigmoid(-z)  # 1 - p without the rounding of 1 - p near 1
    start = jnp.zeros(z.shape[0] + 1, z.dtype).at[0].set(1.0)

    def add_arm(q, arm):
        p_i, not_p_i = arm
        return q * not_p_i + jnp.concatenate([jnp.zeros(1, q.dtype), q[:-1]]) * p_i, q

    final, before = jax.lax.scan(add_arm, start, (p, not_p))
    return jnp.log(final), jnp.log(before)
