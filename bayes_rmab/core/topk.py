"""Soft top-k: pull probabilities that sum to ``k``, and the exact probability of a ``k``-subset.

The default is the logistic threshold ``p_i = sigmoid((x_i - lam) / temperature)`` with the scalar
``lam`` chosen so that ``sum_i p_i = k``.  It is what the entropic optimal-transport top-k of
Xie et al. (2020) converges to, with an explicit temperature in the units of the scores.  ``lam`` is
found by safeguarded Newton iteration and differentiated implicitly (``jax.custom_jvp``), so the
gradient is exact, costs O(N), and works in forward and reverse mode.  The Sinkhorn form is kept for
fidelity with the seed paper and tested against the threshold.
"""

from __future__ import annotations

import numbers
from functools import partial

import jax
import jax.numpy as jnp
from jax import Array

__all__ = [
    "soft_topk",
    "topk_threshold",
    "solve_threshold",
    "threshold_guess",
    "threshold_tolerance",
    "sinkhorn_topk",
    "xie_soft_topk",
    "k_subset_log_prob",
    "log_count_probability",
    "EXACT_K_RECURSION_MAX",
    "log_elementary_symmetric",
    "log_elementary_symmetric_prefixes",
    "top_k_mask",
]


def top_k_mask(scores: Array, k: int, *, tie_break: Array | None = None, score_bits: int = 32) -> Array:
    """The hard top-k: the ``k`` largest entries of each row.  scores: (..., N) -> (..., N) bool.

    Order: ``scores`` descending, then ``tie_break`` descending (e.g. random bits, to break ties at
    random), then the lower arm number.

    Parameters
    ----------
    scores : (..., N) array.  With ``tie_break``, unsigned integers below ``2**score_bits`` (ranks).
    k : int, ``0 <= k <= N``
    tie_break : None, or (..., N) uint32
    score_bits : with ``tie_break``, a bound on the bits of ``scores``: fewer bits, fewer passes

    Without ``tie_break`` this is `jax.lax.top_k`.  With it, a radix select (one pass over the row
    per bit) instead of a sort, which is several times slower on CPU for large N; the ``tie_break``
    stage runs only when some row has a tie at its ``k``-th entry.
    """
    scores = jnp.asarray(scores)
    k = _check_k(k, scores.shape[-1])
    if tie_break is None:
        if k == 0:
            return jnp.zeros(scores.shape, bool)
        _, top = jax.lax.top_k(scores, k)  # lax.top_k puts the lower index first among equals
        rows = top.reshape(-1, k)
        mask = jnp.zeros((rows.shape[0], scores.shape[-1]), bool).at[jnp.arange(rows.shape[0])[:, None], rows].set(True)
        return mask.reshape(scores.shape)
    if not jnp.issubdtype(scores.dtype, jnp.unsignedinteger):
        raise TypeError(f"with tie_break, scores must be unsigned integer ranks; got dtype {scores.dtype}")
    return _lexicographic_top_k(scores, jnp.asarray(tie_break, jnp.uint32), k, score_bits)


def _lexicographic_top_k(primary: Array, secondary: Array, k: int, primary_bits: int) -> Array:
    need = jnp.full(primary.shape[:-1], k, jnp.int32)
    everything = jnp.ones(primary.shape, bool)
    threshold = _radix_select(primary, everything, need, primary_bits)
    above = primary > threshold[..., None]
    tied = primary == threshold[..., None]
    need = need - jnp.sum(above, axis=-1, dtype=jnp.int32)

    def break_ties(_):
        tie_threshold = _radix_select(secondary, tied, need, 32)
        above_tie = tied & (secondary > tie_threshold[..., None])
        still_tied = tied & (secondary == tie_threshold[..., None])
        remaining = need - jnp.sum(above_tie, axis=-1, dtype=jnp.int32)
        first = still_tied & (jnp.cumsum(still_tied, axis=-1, dtype=jnp.int32) <= remaining[..., None])
        return above | above_tie | first

    untied = jnp.all(jnp.sum(tied, axis=-1, dtype=jnp.int32) == need)
    return jax.lax.cond(untied, lambda _: above | tied, break_ties, None)


def _radix_select(values: Array, candidates: Array, need: Array, n_bits: int) -> Array:
    """Per row, the largest ``t`` with ``#{candidates with value >= t} >= need``.

    values (..., N) uint32 below ``2**n_bits``, candidates (..., N) bool, need (...,) -> (...,) uint32.
    Built from the top bit down; requires ``need <= #candidates``, so that ``t = 0`` qualifies.
    """

    def set_bit(position, threshold):
        bit = jnp.left_shift(jnp.uint32(1), (n_bits - 1 - position).astype(jnp.uint32))
        trial = threshold | bit
        count = jnp.sum(candidates & (values >= trial[..., None]), axis=-1, dtype=jnp.int32)
        return jnp.where(count >= need, trial, threshold)

    return jax.lax.fori_loop(0, n_bits, set_bit, jnp.zeros(need.shape, jnp.uint32))


def soft_topk(scores: Array, k: int, *, temperature: float | Array, method: str = "threshold", **options) -> Array:
    """Pull probabilities over the last axis that sum to ``k``.  scores: (..., N) -> (..., N).

    Parameters
    ----------
    scores : (..., N) array
    k : int, ``0 <= k <= N``
    temperature : positive float, in the units of ``scores``
    method : ``"threshold"`` (exact, default) or ``"sinkhorn"`` (iterative; ``n_iterations=`` option)
    """
    if method == "threshold":
        if options:
            raise TypeError(f"method='threshold' takes no options; got {sorted(options)}")
        return _threshold_probabilities(jnp.asarray(scores), k, temperature)
    if method == "sinkhorn":
        return sinkhorn_topk(scores, k, temperature=temperature, **options)
    raise ValueError(f"method must be 'threshold' or 'sinkhorn'; got {method!r}")


def _threshold_probabilities(scores: Array, k: int, temperature) -> Array:
    n = scores.shape[-1]
    k = _check_k(k, n)
    if k == 0 or k == n:
        return jnp.full_like(scores, float(k == n))
    lam = topk_threshold(scores, k, temperature)
    return jax.nn.sigmoid((scores - lam[..., None]) / temperature)


def _check_k(k, n) -> int:
    # NumPy integers count (a budget computed with NumPy is an integer); bools do not
    if isinstance(k, bool) or not isinstance(k, numbers.Integral) or not 0 <= k <= n:
        raise ValueError(f"k must be an integer between 0 and N={n}; got {k!r}")
    return int(k)


# Above this many arms the solve starts from the threshold of every `_WARM_STRIDE`-th arm (with the
# budget scaled to them): Newton's first steps from the mean-based guess are the slow ones (the count
# falls like an exponential in the tail), and on the subsample they cost 1/32 of a pass.  At N = 1e5,
# K = 1e3 that takes the full passes from 6 to 3-4 (`benchmarks/bench_likelihood.py`).
_WARM_START_MIN_ARMS, _WARM_STRIDE = 2**14, 32


def topk_threshold(scores: Array, k: int, temperature) -> Array:
    """The ``lam`` with ``sum_i sigmoid((x_i - lam) / temperature) = k``.  scores: (..., N) -> (...,).

    Requires ``0 < k < N``.  More than one leading axis is solved as one of rows: XLA's CPU reductions
    over the last axis of a (1, 1, N) array took 5 times as long as over (N,) or (1, N), those of (1, 26,
    N) twice as long as (26, N), at N = 100,000 (issue 23: the experts' questions, a week at a time).
    """
    scores = jnp.asarray(scores)
    if scores.ndim > 2 and jnp.ndim(temperature) == 0:
        return _topk_threshold(scores.reshape(-1, scores.shape[-1]), k, temperature).reshape(scores.shape[:-1])
    return _topk_threshold(scores, k, temperature)


@partial(jax.custom_jvp, nondiff_argnums=(1,))
def _topk_threshold(scores: Array, k: int, temperature) -> Array:
    """`topk_threshold` of (N,) or (R, N) scores, differentiated implicitly."""
    temperature = jnp.asarray(temperature, scores.dtype)
    return solve_threshold(scores, k, temperature, threshold_guess(scores, k, temperature), threshold_tolerance(scores))


def threshold_tolerance(scores: Array) -> float:
    """How far ``sum p`` may miss ``k`` at a solved threshold: a few roundings of the sum."""
    return 8 * float(jnp.finfo(scores.dtype).eps) * scores.shape[-1]


def threshold_guess(scores: Array, k: int, temperature) -> Array | None:
    """A start for `solve_threshold`: above ``_WARM_START_MIN_ARMS`` arms the threshold of every
    ``_WARM_STRIDE``-th arm (budget scaled to them), else None (the mean-based start).  (..., N) -> (...,)."""
    n = scores.shape[-1]
    if n < _WARM_START_MIN_ARMS:
        return None
    sample = scores[..., ::_WARM_STRIDE]
    k_sample = k * sample.shape[-1] / n
    # the subsample's threshold is only a start: its count is known to about sqrt(k_sample)
    tolerance = 0.5 * min(k_sample, sample.shape[-1] - k_sample) ** 0.5
    return solve_threshold(sample, k_sample, temperature, None, tolerance)


def solve_threshold(scores, k, temperature, guess, tolerance, *, predicted=False):
    """Safeguarded Newton iteration on ``f(lam) = sum p - k`` from ``guess`` (None: the mean-based one).
    scores: (..., N) -> (...,).

    Stops when ``|f| <= tolerance`` or the bracket is at rounding.  With ``predicted=True`` it stops
    one pass earlier, after a Newton step that lands within ``tolerance / 4`` by the second-order
    Taylor expansion of ``f``, its curvature the secant of the last two slopes when the last step was
    shorter than ``temperature / 4`` (the error of a Newton step is half the curvature times the
    step squared): that saves the pass that would only confirm the landing.
    """
    n = scores.shape[-1]
    dtype = scores.dtype
    # sum p <= N e^{-c} on the right end and >= N (1 - e^{-c'}) on the left: a guaranteed bracket
    low = jnp.min(scores, axis=-1) - temperature * (jnp.log(n / (n - k)) + 1)
    high = jnp.max(scores, axis=-1) + temperature * (jnp.log(n / k) + 1)
    if guess is None:
        guess = jnp.mean(scores, axis=-1) - temperature * jnp.log(k / (n - k))  # exact when all scores are equal
    guess = jnp.clip(guess, low, high)
    resolution = 4 * jnp.finfo(dtype).eps * (jnp.abs(low) + jnp.abs(high) + temperature)

    def excess(lam):
        # the tanh form is about twice as fast as the logistic on CPU; absolute accuracy is all a sum needs
        p = 0.5 + 0.5 * jnp.tanh((scores - lam[..., None]) / (2 * temperature))
        return jnp.sum(p, axis=-1) - k, jnp.sum(p * (1 - p), axis=-1) / temperature

    def body(state):
        lam, low, high, _, iteration, last_lam, last_slope = state
        value, slope = excess(lam)
        low = jnp.where(value > 0, lam, low)  # too many pulls: the threshold must rise
        high = jnp.where(value > 0, high, lam)
        step = value / jnp.maximum(slope, jnp.finfo(dtype).tiny)
        newton = lam + step
        inside = (newton > low) & (newton < high)
        lam_next = jnp.where(inside, newton, 0.5 * (low + high))
        # a row with a NaN score (a non-indexable arm) cannot converge: stop it rather than iterate 200 times
        converged = (jnp.abs(value) <= tolerance) | (high - low <= resolution) | ~jnp.isfinite(value)
        lam_next = jnp.where(converged, lam, lam_next)
        if predicted:
            # the secant is the local curvature only over a short last step (the count bends on the scale t)
            last_step = lam - last_lam
            curvature = (slope - last_slope) / jnp.where(last_step == 0, jnp.inf, last_step)
            landing = 0.5 * jnp.abs(curvature) * step * step
            local = (iteration > 0) & (jnp.abs(last_step) <= temperature / 4) & inside
            converged = converged | (local & (landing <= tolerance / 4))
        return lam_next, low, high, converged, iteration + 1, lam, slope

    def keep_going(state):
        converged, iteration = state[3:5]
        return (iteration < 200) & ~jnp.all(converged)

    state = (guess, low, high, jnp.zeros(guess.shape, bool), 0, guess, jnp.zeros_like(guess))
    lam = jax.lax.while_loop(keep_going, body, state)[0]
    return lam


@_topk_threshold.defjvp
def _topk_threshold_jvp(k, primals, tangents):
    scores, temperature = primals
    d_scores, d_temperature = tangents
    lam = _topk_threshold(scores, k, temperature)
    centred = scores - lam[..., None]
    p = jax.nn.sigmoid(centred / temperature)
    weight = p * (1 - p)  # d_i
    total = jnp.maximum(jnp.sum(weight, axis=-1), jnp.finfo(scores.dtype).tiny)
    # implicit differentiation of sum_i sigmoid((x_i - lam) / t) = k
    d_lam = jnp.sum(weight * d_scores, axis=-1) / total
    d_lam = d_lam - d_temperature * jnp.sum(weight * centred, axis=-1) / (total * temperature)
    return lam, d_lam


def sinkhorn_topk(scores: Array, k: int, *, temperature, n_iterations: int = 200) -> Array:
    """Soft top-k by entropic optimal transport of the scores onto two anchors (Xie et al. 2020).

    scores: (..., N) -> (..., N).  Anchors 0 (not chosen, mass ``(N-k)/N``) and 1 (chosen, mass ``k/N``),
    squared-distance cost, entropic regularisation ``2 * temperature`` and no cost normalisation,
    so that at convergence it equals ``soft_topk(..., method="threshold")``.  Log-domain updates, a
    fixed number of iterations (differentiable by unrolling).
    """
    scores = jnp.asarray(scores)
    n = scores.shape[-1]
    k = _check_k(k, n)
    if k == 0 or k == n:
        return jnp.full_like(scores, float(k == n))
    return _sinkhorn(scores, k, 2 * jnp.asarray(temperature, scores.dtype), n_iterations, False)


def xie_soft_topk(scores: Array, k: int, *, epsilon: float, n_iterations: int = 200) -> Array:
    """The soft top-k exactly as Xie et al. (2020): cost normalised by its maximum, regularisation ``epsilon``.

    At convergence this equals the threshold form with ``temperature = epsilon * max(C) / 2``, where
    ``C_ij = (x_i - y_j)^2`` for anchors ``y = (0, 1)``: the softness depends on the level of the scores.
    """
    scores = jnp.asarray(scores)
    k = _check_k(k, scores.shape[-1])
    return _sinkhorn(scores, k, jnp.asarray(epsilon, scores.dtype), n_iterations, True)


@partial(jax.jit, static_argnums=(1, 3, 4))
def _sinkhorn(scores, k, regularisation, n_iterations, normalise):
    n = scores.shape[-1]
    anchors = jnp.array([0.0, 1.0], scores.dtype)
    cost = (scores[..., :, None] - anchors) ** 2  # (..., N, 2)
    if normalise:
        cost = cost / jnp.max(cost, axis=(-2, -1), keepdims=True)
    log_mu = -jnp.log(n)
    log_nu = jnp.log(jnp.array([(n - k) / n, k / n], scores.dtype))
    g = jnp.zeros(scores.shape[:-1] + (2,), scores.dtype)

    def update(g, _):
        f = regularisation * (log_mu - jax.nn.logsumexp((g[..., None, :] - cost) / regularisation, axis=-1))
        g = regularisation * (log_nu - jax.nn.logsumexp((f[..., :, None] - cost) / regularisation, axis=-2))
        return g, None

    g, _ = jax.lax.scan(update, g, None, length=n_iterations)
    f = regularisation * (log_mu - jax.nn.logsumexp((g[..., None, :] - cost) / regularisation, axis=-1))
    log_plan_chosen = (f + g[..., 1:2] - cost[..., 1]) / regularisation
    return jnp.exp(log_plan_chosen - log_mu)


# Above this many arms times budget in a row, `k_subset_log_prob` computes its normaliser from the
# Bernoulli form (`log_count_probability`) instead of the O(N k) recursion, whose reverse-mode
# residuals are (..., N, k + 1) values: 10 GB at N = 100,000, k = 1,000 and 26 steps.
EXACT_K_RECURSION_MAX = 2**17


def k_subset_log_prob(scores: Array, chosen: Array, k: int, *, temperature, method: str | None = None) -> Array:
    """Log-probability of the chosen ``k``-subset among all subsets of size ``k``.

    ``P(A) = exp(sum_{i in A} x_i / t) / e_k(exp(x / t))`` with ``e_k`` the elementary symmetric
    polynomial: the law of independent Bernoulli pulls conditioned on pulling exactly ``k`` arms.
    scores: (..., N), chosen: (..., N) of 0/1, each row summing to ``k`` (the caller checks) -> (...,).

    ``method``: ``"recursion"`` (the normaliser by a log-space recursion over arms, O(N k) time and
    memory: exact) or ``"bernoulli"`` (O(N): the same law written as independent pulls at the soft
    top-k probabilities ``p`` conditioned on their count, ``log P(A) = sum_i log p_i^{a_i} (1 -
    p_i)^{1 - a_i} - log P(sum of pulls = k)``, an identity, with the last term by its Edgeworth
    expansion, `log_count_probability`: within 1e-5 of the recursion once ``sum p (1 - p) >= 15``,
    1e-3 at 2).  None (default): the recursion up to ``N k = EXACT_K_RECURSION_MAX``, else ``"bernoulli"``.
    """
    scores = jnp.asarray(scores)
    n = scores.shape[-1]
    k = _check_k(k, n)
    if method is None:
        method = "recursion" if n * k <= EXACT_K_RECURSION_MAX else "bernoulli"
    if method == "recursion" or k == 0 or k == n:
        logits = scores / temperature
        return jnp.sum(jnp.where(chosen > 0, logits, 0), axis=-1) - log_elementary_symmetric(logits, k)
    if method != "bernoulli":
        raise ValueError(f"method must be 'recursion', 'bernoulli' or None; got {method!r}")
    lam = topk_threshold(scores, k, temperature)
    z = (scores - lam[..., None]) / temperature
    pulls = jnp.sum(jnp.where(chosen > 0, jax.nn.log_sigmoid(z), jax.nn.log_sigmoid(-z)), axis=-1)
    return pulls - log_count_probability(jax.nn.sigmoid(z))


def log_count_probability(p: Array) -> Array:
    """``log P(S = sum_i p_i)`` for ``S`` the number of successes of independent Bernoulli(``p_i``)
    trials whose expected count ``sum_i p_i`` is a whole number (the soft top-k's ``k``).  p: (..., N) -> (...,).

    The local Edgeworth expansion at the mean: with ``v = sum p (1 - p)`` and the third and fourth
    cumulants ``c3 = sum p (1 - p) (1 - 2 p)``, ``c4 = sum p (1 - p) (1 - 6 p (1 - p))``,
    ``P(S = k) ~ (2 pi v)^(-1/2) (1 + c4 / (8 v^2) - 5 c3^2 / (24 v^3))``, with an error of order ``v^-2``
    relative (measured against the exact count distribution: 1e-5 at ``v = 17``, 5e-9 at ``v = 250``).
    """
    w = p * (1 - p)
    tiny = jnp.finfo(p.dtype).tiny
    v = jnp.maximum(jnp.sum(w, axis=-1), tiny)
    c3 = jnp.sum(w * (1 - 2 * p), axis=-1)
    c4 = jnp.sum(w * (1 - 6 * w), axis=-1)
    correction = c4 / (8 * v**2) - 5 * c3**2 / (24 * v**3)
    # below v ~ 1 the expansion means little; the clamp only keeps the value finite there
    return -0.5 * jnp.log(2 * jnp.pi * v) + jnp.log1p(jnp.maximum(correction, -0.5))


def log_elementary_symmetric(logits: Array, k: int) -> Array:
    """``log e_k(exp(logits))`` over the last axis.  logits: (..., N) -> (...,).

    By the identity ``e_k(exp(x)) = exp(k lam) P(S = k) / prod_i (1 - p_i)`` with ``p = sigmoid(x -
    lam)`` and ``S`` the count of independent Bernoulli(``p``) pulls, true for every ``lam``.  At the
    soft top-k threshold (``sum p = k``) ``P(S = k)`` is the count's mode, at least ``1 / (N + 1)``, so
    its O(N k) recursion runs on probabilities, with no logarithm or exponential in the loop (2-3x
    faster than the log-space recursion, value and gradient) and positive terms only (relative
    error of order ``N`` times the machine epsilon).  ``lam`` carries no gradient: the value does not
    depend on it.
    """
    logits = jnp.asarray(logits)
    n = logits.shape[-1]
    k = _check_k(k, n)
    if k == 0:
        return jnp.zeros(logits.shape[:-1], logits.dtype)
    if k == n:
        return jnp.sum(logits, axis=-1)
    lam = jax.lax.stop_gradient(topk_threshold(logits, k, 1.0))
    z = logits - lam[..., None]
    count = _count_probabilities(jax.nn.sigmoid(z), jax.nn.sigmoid(-z), k)
    return k * lam + jnp.log(count[..., k]) - jnp.sum(jax.nn.log_sigmoid(-z), axis=-1)


def _count_probabilities(p: Array, q: Array, k: int) -> Array:
    """``P(S = j)`` for ``j = 0..k``, ``S`` the count of independent trials with success probabilities
    ``p`` and failure probabilities ``q`` (``1 - p``, given apart so neither loses digits near 1) over
    the last axis.  p, q: (..., N) -> (..., k + 1)."""
    lead = p.shape[:-1]
    start = jnp.zeros(lead + (k + 1,), p.dtype).at[..., 0].set(1.0)
    none = jnp.zeros(lead + (1,), p.dtype)

    def add_arm(count, arm):
        p_arm, q_arm = arm
        pulled = jnp.concatenate([none, count[..., :-1]], axis=-1)
        return count * q_arm[..., None] + pulled * p_arm[..., None], None

    return jax.lax.scan(add_arm, start, (jnp.moveaxis(p, -1, 0), jnp.moveaxis(q, -1, 0)))[0]


def log_elementary_symmetric_prefixes(logits: Array, k: int) -> tuple[Array, Array]:
    """``log e_j`` of growing prefixes of the last axis, for ``j = 0..k``.

    logits: (..., N) -> final (..., k+1) over all N arms, and before (N, ..., k+1) where
    ``before[i]`` covers arms ``0..i-1``.
    """
    lead = logits.shape[:-1]
    # a finite stand-in for log 0: -inf would make logaddexp's gradient NaN
    log_zero = jnp.finfo(logits.dtype).min / 4
    start = jnp.full(lead + (k + 1,), log_zero, logits.dtype).at[..., 0].set(0.0)
    pad = jnp.full(lead + (1,), log_zero, logits.dtype)

    def add_arm(log_e, logit):
        shifted = jnp.concatenate([pad, log_e[..., :-1]], axis=-1)
        return jnp.logaddexp(log_e, shifted + logit[..., None]), log_e

    return jax.lax.scan(add_arm, start, jnp.moveaxis(logits, -1, 0))
