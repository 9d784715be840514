"""Soft top-k, its Sinkhorn forms and the exact k-subset probability, against independent references.

References used here, each written differently from `bayes_rmab.core.topk`:

* `reference_threshold`: the root of ``sum_i sigmoid((x_i - lam) / t) = k`` by SciPy's Brent method
  on a bracket where the sum is provably above and below ``k``, one row at a time in NumPy (no Newton
  step, no JAX, no custom derivative rule).
* central finite differences in float64 for every derivative (reverse and forward mode).
* `brute_force_subset_log_prob`: the k-subset law by listing every subset with `itertools`.
* the hard top-k against `np.lexsort` on (score descending, tie-break descending, arm ascending).
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.special import expit, logsumexp

from bayes_rmab.core.topk import (
    k_subset_log_prob,
    log_elementary_symmetric,
    log_elementary_symmetric_prefixes,
    sinkhorn_topk,
    soft_topk,
    top_k_mask,
    topk_threshold,
    xie_soft_topk,
)


# --- references -------------------------------------------------------------------------------------


def reference_threshold(scores: np.ndarray, k: int, temperature: float) -> np.ndarray:
    """``lam`` for every row of ``scores`` (..., N) by Brent's method.  -> (...,)."""
    scores = np.asarray(scores, dtype=np.float64)
    flat = scores.reshape(-1, scores.shape[-1])
    out = []
    for row in flat:
        excess = lambda lam: expit((row - lam) / temperature).sum() - k  # noqa: E731
        # excess > 0 far left, < 0 far right: sigmoid tails beyond 40 t are below 1e-17
        low, high = row.min() - 40 * temperature, row.max() + 40 * temperature
        out.append(brentq(excess, low, high, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=500))
    return np.array(out).reshape(scores.shape[:-1])


def reference_probabilities(scores, k, temperature):
    lam = reference_threshold(scores, k, temperature)
    return expit((np.asarray(scores, np.float64) - lam[..., None]) / temperature)


def central_difference(f, x, step=1e-6):
    """d f / d x for scalar-valued ``f`` of a float64 array ``x``, one coordinate at a time."""
    x = np.asarray(x, dtype=np.float64)
    grad = np.zeros_like(x)
    for index in np.ndindex(x.shape):
        up, down = x.copy(), x.copy()
        up[index] += step
        down[index] -= step
        grad[index] = (float(f(up)) - float(f(down))) / (2 * step)
    return grad


def brute_force_subset_log_prob(scores, chosen, temperature):
    """log P(chosen) for the law P(A) ∝ exp(sum_{i in A} x_i / t) over all |A| = k, by listing subsets."""
    scores = np.asarray(scores, dtype=np.float64)
    n, k = scores.shape[-1], int(np.sum(chosen))
    weights = [scores[list(subset)].sum() / temperature for subset in itertools.combinations(range(n), k)]
    return scores[np.asarray(chosen) > 0].sum() / temperature - logsumexp(weights)


# jitted once per (shape, k): eager dispatch of the Newton loop is what would make this file slow
soft = jax.jit(lambda scores, k, temperature: soft_topk(scores, k, temperature=temperature), static_argnums=1)
subset_log_prob = jax.jit(
    lambda scores, chosen, k, temperature: k_subset_log_prob(scores, chosen, k, temperature=temperature),
    static_argnums=2,
)


@pytest.fixture(scope="module")
def batched_scores():
    return np.random.default_rng(0).normal(size=(3, 4, 9))


# --- threshold form ---------------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 3, 8])
def test_threshold_sums_to_k_and_matches_brent(batched_scores, k):
    """Leading axes are batch axes: each of the 3 x 4 rows sums to k and equals the Brent reference."""
    p = soft_topk(batched_scores, k, temperature=0.3)
    assert p.shape == (3, 4, 9)
    np.testing.assert_allclose(p.sum(-1), k, rtol=0, atol=1e-12)
    np.testing.assert_allclose(p, reference_probabilities(batched_scores, k, 0.3), rtol=0, atol=1e-12)
    lam = topk_threshold(jnp.asarray(batched_scores), k, 0.3)
    np.testing.assert_allclose(lam, reference_threshold(batched_scores, k, 0.3), rtol=0, atol=1e-11)


def test_threshold_is_translation_equivariant(batched_scores):
    """p depends on the scores only through differences (a shift moves lam by the same amount)."""
    p = soft_topk(batched_scores, 3, temperature=0.3)
    np.testing.assert_allclose(soft_topk(batched_scores + 7.5, 3, temperature=0.3), p, rtol=0, atol=1e-12)


@pytest.mark.parametrize("temperature", [0.2, 1.0])
def test_threshold_matches_sinkhorn_at_convergence(batched_scores, temperature):
    """Entropic OT onto anchors {0, 1} with regularisation 2t converges to the threshold form.

    Sinkhorn's contraction rate depends on t relative to the score spread; 1,000 iterations bring
    the (3, 4, 9) batch of N(0, 1) scores to within 1e-10 at these temperatures (measured error: ~1e-15).
    """
    sinkhorn = sinkhorn_topk(batched_scores, 3, temperature=temperature, n_iterations=1000)
    threshold = soft_topk(batched_scores, 3, temperature=temperature)
    np.testing.assert_allclose(sinkhorn, threshold, rtol=0, atol=1e-10)
    np.testing.assert_allclose(sinkhorn.sum(-1), 3, rtol=0, atol=1e-10)
    via_option = soft_topk(batched_scores, 3, temperature=temperature, method="sinkhorn", n_iterations=1000)
    np.testing.assert_allclose(via_option, sinkhorn, rtol=0, atol=1e-14)


def test_sinkhorn_is_not_converged_after_few_iterations(batched_scores):
    """The agreement above is a property of convergence: after 3 iterations at t = 0.2 they still differ."""
    sinkhorn = sinkhorn_topk(batched_scores, 3, temperature=0.2, n_iterations=3)
    assert np.abs(sinkhorn - soft_topk(batched_scores, 3, temperature=0.2)).max() > 1e-4


@pytest.mark.parametrize("epsilon", [0.05, 0.3])
def test_xie_equals_threshold_with_normalised_temperature(epsilon):
    """Xie et al.'s form (cost / max C, regularisation epsilon) is the threshold with t = epsilon max(C) / 2."""
    scores = np.random.default_rng(1).uniform(-0.5, 2.0, size=(2, 8))
    xie = xie_soft_topk(scores, 3, epsilon=epsilon, n_iterations=2000)
    anchors = np.array([0.0, 1.0])
    max_cost = ((scores[..., :, None] - anchors) ** 2).max(axis=(-2, -1))  # (2,), one per row
    for row in range(2):
        want = reference_probabilities(scores[row], 3, epsilon * max_cost[row] / 2)
        np.testing.assert_allclose(xie[row], want, rtol=0, atol=1e-9)
    # the level of the scores changes Xie's softness (max C changes), not the threshold form's
    shifted = xie_soft_topk(scores + 3.0, 3, epsilon=epsilon, n_iterations=2000)
    assert np.abs(shifted - xie).max() > 1e-3


# --- derivatives ------------------------------------------------------------------------------------

SCORES = np.array([0.3, -1.2, 0.8, 0.75, 2.0, -0.1, 0.05])
WEIGHTS = np.array([0.5, -1.0, 2.0, 0.3, -0.7, 1.1, 0.2])


def weighted(scores, temperature, k=3):
    return jnp.sum(jnp.asarray(WEIGHTS) * soft(jnp.asarray(scores), k, temperature))


def weighted_reference(scores, temperature, k=3):
    return np.sum(WEIGHTS * reference_probabilities(scores, k, temperature))


@pytest.mark.parametrize("scores", [SCORES, np.zeros(7)], ids=["distinct", "all-equal"])
@pytest.mark.parametrize("k", [1, 3, 6])
def test_reverse_mode_gradient_matches_finite_differences(scores, k):
    """jax.grad wrt scores and temperature, against float64 central differences (step 1e-6, atol 1e-7)."""
    t = 0.4
    g_scores, g_temperature = jax.grad(lambda x, t: weighted(x, t, k), argnums=(0, 1))(jnp.asarray(scores), t)
    want_scores = central_difference(lambda x: weighted_reference(x, t, k), scores)
    want_temperature = central_difference(lambda t: weighted_reference(scores, t[()], k), np.array(t))
    np.testing.assert_allclose(g_scores, want_scores, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(g_temperature, want_temperature, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("scores", [SCORES, np.zeros(7)], ids=["distinct", "all-equal"])
def test_forward_mode_matches_finite_differences(scores):
    """jax.jvp of the whole probability vector along a direction in (scores, temperature)."""
    t = 0.4
    direction = np.random.default_rng(2).normal(size=7)
    d_temperature = 0.3
    f = lambda x, t: soft_topk(x, 3, temperature=t)  # noqa: E731
    jvp = jax.jit(lambda x, t, dx, dt: jax.jvp(f, (x, t), (dx, dt)))
    _, tangent = jvp(jnp.asarray(scores), t, jnp.asarray(direction), d_temperature)
    h = 1e-6
    up = reference_probabilities(scores + h * direction, 3, t + h * d_temperature)
    down = reference_probabilities(scores - h * direction, 3, t - h * d_temperature)
    np.testing.assert_allclose(tangent, (up - down) / (2 * h), rtol=1e-6, atol=1e-7)
    # forward and reverse mode agree on the full Jacobian
    forward, reverse = jax.jit(lambda x: (jax.jacfwd(f)(x, t), jax.jacrev(f)(x, t)))(jnp.asarray(scores))
    np.testing.assert_allclose(forward, reverse, rtol=1e-12, atol=1e-12)


def test_batched_gradient_matches_finite_differences(batched_scores):
    scores = batched_scores[:2, :2]  # (2, 2, 9)
    weights = np.random.default_rng(3).normal(size=scores.shape)
    got = jax.jit(jax.grad(lambda x: jnp.sum(weights * soft_topk(x, 4, temperature=0.5))))(jnp.asarray(scores))
    want = central_difference(lambda x: np.sum(weights * reference_probabilities(x, 4, 0.5)), scores)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


def test_all_equal_scores_give_k_over_n_and_finite_gradients():
    """At equal scores p = k / N, and the Jacobian is d (I - 11^T / N) / t with d = (k/N)(1 - k/N)."""
    n, k, t = 6, 2, 0.1
    p = soft_topk(jnp.zeros(n), k, temperature=t)
    np.testing.assert_allclose(p, k / n, rtol=0, atol=1e-14)
    jacobian = jax.jit(jax.jacrev(lambda x: soft_topk(x, k, temperature=t)))(jnp.zeros(n))
    d = (k / n) * (1 - k / n)
    np.testing.assert_allclose(jacobian, d * (np.eye(n) - 1 / n) / t, rtol=1e-12, atol=1e-12)
    assert np.isfinite(jax.jit(jax.grad(lambda t: soft_topk(jnp.zeros(n), k, temperature=t)[0]))(t))


# --- extremes and errors ----------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_stable_at_one_hundred_thousand_arms(dtype):
    """N = 100,000, k = 1,000: finite, sums to k (float32: within 1e-4 relative), finite gradient."""
    n, k = 100_000, 1_000
    scores = jnp.asarray(np.random.default_rng(4).normal(size=n), dtype)
    p = soft_topk(scores, k, temperature=0.05)
    assert p.dtype == dtype and p.shape == (n,)
    assert np.isfinite(np.asarray(p)).all() and (np.asarray(p) >= 0).all() and (np.asarray(p) <= 1).all()
    total = np.sum(np.asarray(p, np.float64))
    np.testing.assert_allclose(total, k, rtol=1e-4 if dtype == jnp.float32 else 1e-10)
    weights = jnp.sin(jnp.arange(n, dtype=dtype))
    grad = jax.jit(jax.grad(lambda x: jnp.sum(weights * soft_topk(x, k, temperature=0.05))))(scores)
    assert np.isfinite(np.asarray(grad)).all()
    if dtype == jnp.float64:  # the threshold itself, against Brent
        np.testing.assert_allclose(topk_threshold(scores, k, 0.05), reference_threshold(scores, k, 0.05), atol=1e-10)


@pytest.mark.parametrize("shape", ["normal", "cauchy", "two_clusters", "k_near_n"])
def test_threshold_from_a_subsample_start_is_the_threshold(shape):
    """Above 2^14 arms the solve starts from every 32nd arm's threshold; the result is still the root
    (against Brent, 1e-10, float64), on heavy tails, two clusters and K near N as on a normal row."""
    from bayes_rmab.core.topk import _WARM_START_MIN_ARMS

    n = _WARM_START_MIN_ARMS + 123  # a remainder after the stride
    rng = np.random.default_rng(7)
    rows = {"normal": rng.normal(size=(3, n)) * 0.2,
            "cauchy": np.abs(rng.standard_cauchy(size=(3, n))) * 0.2,
            "two_clusters": np.where(rng.random((3, n)) < 0.3, 0.6, 0.0) + 0.06 * rng.normal(size=(3, n)),
            "k_near_n": rng.normal(size=(3, n))}[shape]
    k = n - 40 if shape == "k_near_n" else n // 100
    lam = jax.jit(topk_threshold, static_argnums=1)(jnp.asarray(rows), k, 0.1)
    np.testing.assert_allclose(lam, reference_threshold(rows, k, 0.1), rtol=0, atol=1e-10)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("shape", ["normal", "cauchy", "two_clusters", "few_pulls", "small_row", "cold"])
def test_predicted_stop_lands_within_the_tolerance(shape, dtype):
    """`solve_threshold(predicted=True)` skips the pass that checks its last Newton step: the count at
    its result, summed in float64 here, still misses k by at most the tolerance, and in float64 the
    threshold is Brent's to 1e-10."""
    from bayes_rmab.core.topk import _WARM_START_MIN_ARMS, solve_threshold, threshold_guess, threshold_tolerance

    rng = np.random.default_rng(11)
    n = 200 if shape == "small_row" else _WARM_START_MIN_ARMS + 123
    rows = {"normal": rng.normal(size=(4, n)) * 0.2, "small_row": rng.normal(size=(4, n)) * 0.2,
            "cold": rng.normal(size=(4, n)) * 0.2,
            "cauchy": np.abs(rng.standard_cauchy(size=(4, n))) * 0.2,
            "few_pulls": rng.normal(size=(4, n)),
            "two_clusters": np.where(rng.random((4, n)) < 0.3, 0.6, 0.0) + 0.06 * rng.normal(size=(4, n))}[shape]
    k = 3 if shape == "few_pulls" else max(1, n // 100)
    t = 0.005 if shape == "cold" else 0.1
    scores = jnp.asarray(rows, dtype)
    temperature = jnp.asarray(t, dtype)

    @jax.jit
    def solve(scores):
        guess = threshold_guess(scores, k, temperature)
        return solve_threshold(scores, k, temperature, guess, threshold_tolerance(scores), predicted=True)

    lam = np.asarray(solve(scores), np.float64)
    counts = expit((np.asarray(scores, np.float64) - lam[:, None]) / t).sum(axis=-1)
    assert np.all(np.abs(counts - k) <= threshold_tolerance(scores)), counts - k
    if dtype == jnp.float64:
        np.testing.assert_allclose(lam, reference_threshold(np.asarray(scores), k, t), rtol=0, atol=1e-10)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_tiny_temperature_converges_to_hard_top_k(dtype):
    """t = 1e-4 with scores 1 apart: the threshold lies between the k-th and (k+1)-th score, p is the hard top-k."""
    scores = np.random.default_rng(5).permutation(10).astype(np.float64)
    p = soft(jnp.asarray(scores, dtype), 3, 1e-4)
    lam = float(jax.jit(topk_threshold, static_argnums=1)(jnp.asarray(scores, dtype), 3, 1e-4))
    assert 6.0 < lam < 7.0
    np.testing.assert_allclose(p, (scores >= 7).astype(float), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.sum(np.asarray(p, np.float64)), 3, rtol=0, atol=1e-5)
    grad = jax.jit(jax.grad(lambda x: jnp.sum(jnp.arange(10.0, dtype=dtype) * soft_topk(x, 3, temperature=1e-4))))
    assert np.isfinite(np.asarray(grad(jnp.asarray(scores, dtype)))).all()


@pytest.mark.parametrize("method", ["threshold", "sinkhorn"])
def test_k_zero_and_k_n(method):
    scores = jnp.asarray(SCORES)
    np.testing.assert_array_equal(soft_topk(scores, 0, temperature=0.3, method=method), np.zeros(7))
    np.testing.assert_array_equal(soft_topk(scores, 7, temperature=0.3, method=method), np.ones(7))
    batch = jnp.zeros((2, 5))
    np.testing.assert_array_equal(soft_topk(batch, 5, temperature=0.3, method=method), np.ones((2, 5)))
    grad = jax.grad(lambda x: jnp.sum(jnp.asarray(WEIGHTS) * soft_topk(x, 7, temperature=0.3, method=method)))(scores)
    np.testing.assert_array_equal(grad, np.zeros(7))


@pytest.mark.parametrize("k", [-1, 8, 2.0, 1.5, "2", None])
def test_bad_k_raises(k):
    with pytest.raises(ValueError, match="k must be an integer between 0 and N=7"):
        soft_topk(jnp.asarray(SCORES), k, temperature=0.3)
    with pytest.raises(ValueError, match="k must be an integer between 0 and N=7"):
        k_subset_log_prob(jnp.asarray(SCORES), jnp.zeros(7), k, temperature=0.3)


def test_bool_k_raises():
    with pytest.raises(ValueError, match="k must be an integer"):
        soft_topk(jnp.asarray(SCORES), True, temperature=0.3)


def test_numpy_integer_k_is_accepted():
    """A budget computed with NumPy (np.int64) is an integer too."""
    np.testing.assert_allclose(
        soft_topk(jnp.asarray(SCORES), np.int64(3), temperature=0.3), soft_topk(jnp.asarray(SCORES), 3, temperature=0.3)
    )


def test_unknown_method_and_stray_options_raise():
    with pytest.raises(ValueError, match="method must be"):
        soft_topk(jnp.asarray(SCORES), 3, temperature=0.3, method="sort")
    with pytest.raises(TypeError, match="takes no options"):
        soft_topk(jnp.asarray(SCORES), 3, temperature=0.3, n_iterations=5)


# --- exact k-subset probability ---------------------------------------------------------------------


@pytest.mark.parametrize("n, k", [(5, 2), (6, 3), (6, 1)])
def test_k_subset_log_prob_matches_enumeration_and_sums_to_one(n, k):
    scores = np.random.default_rng(n + k).normal(size=n)
    t = 0.3
    subsets = list(itertools.combinations(range(n), k))
    chosen = np.zeros((len(subsets), n))
    for row, subset in enumerate(subsets):
        chosen[row, list(subset)] = 1
    got = subset_log_prob(jnp.broadcast_to(jnp.asarray(scores), chosen.shape), jnp.asarray(chosen), k, t)
    want = [brute_force_subset_log_prob(scores, row, t) for row in chosen]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert len(subsets) == math.comb(n, k)
    np.testing.assert_allclose(np.exp(np.asarray(got)).sum(), 1.0, rtol=0, atol=1e-12)


def test_k_subset_log_prob_is_stable_at_large_logits():
    """Logits of order 1e4 (t = 1e-4): logaddexp keeps it finite and exact."""
    scores = np.array([0.3, 1.1, -0.4, 0.9, 0.2])
    chosen = np.array([0, 1, 0, 1, 0])
    got = subset_log_prob(jnp.asarray(scores), jnp.asarray(chosen), 2, 1e-4)
    np.testing.assert_allclose(got, brute_force_subset_log_prob(scores, chosen, 1e-4), rtol=1e-12, atol=1e-9)
    assert abs(float(got)) < 1e-8  # the top-2 subset has probability 1 to within e^{-2000}
    worst = subset_log_prob(jnp.asarray(scores), jnp.asarray([1, 0, 1, 0, 0]), 2, 1e-4)
    np.testing.assert_allclose(worst, brute_force_subset_log_prob(scores, [1, 0, 1, 0, 0], 1e-4), rtol=1e-12)


def test_k_subset_log_prob_batched():
    rng = np.random.default_rng(7)
    scores = rng.normal(size=(2, 3, 5))
    chosen = np.zeros((2, 3, 5))
    for index in np.ndindex(2, 3):
        chosen[index][rng.choice(5, 2, replace=False)] = 1
    got = subset_log_prob(jnp.asarray(scores), jnp.asarray(chosen), 2, 0.7)
    assert got.shape == (2, 3)
    for index in np.ndindex(2, 3):
        want = brute_force_subset_log_prob(scores[index], chosen[index], 0.7)
        np.testing.assert_allclose(got[index], want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("scores", [SCORES[:6], np.zeros(6)], ids=["distinct", "all-equal"])
def test_k_subset_log_prob_gradient(scores):
    """Reverse mode wrt scores and temperature against central differences of the brute-force law."""
    chosen = np.array([1, 0, 0, 1, 1, 0])
    t = 0.5
    f = lambda x, t: subset_log_prob(x, jnp.asarray(chosen), 3, t)  # noqa: E731
    g_scores, g_temperature = jax.jit(jax.grad(f, argnums=(0, 1)))(jnp.asarray(scores), t)
    assert np.isfinite(np.asarray(g_scores)).all() and np.isfinite(float(g_temperature))
    np.testing.assert_allclose(
        g_scores, central_difference(lambda x: brute_force_subset_log_prob(x, chosen, t), scores), rtol=1e-6, atol=1e-7
    )
    np.testing.assert_allclose(
        g_temperature,
        central_difference(lambda t: brute_force_subset_log_prob(scores, chosen, t[()]), np.array(t)),
        rtol=1e-6,
        atol=1e-7,
    )
    if not scores.any():  # equal scores: d log P / d x_i = (1[i in A] - k / N) / t, log P = -log C(6, 3)
        np.testing.assert_allclose(g_scores, (chosen - 0.5) / t, rtol=0, atol=1e-12)
        np.testing.assert_allclose(f(jnp.asarray(scores), t), -np.log(20), rtol=0, atol=1e-12)


def test_k_subset_log_prob_edge_k():
    """k = 0 and k = N: one subset each, log-probability 0."""
    scores = jnp.asarray(SCORES)
    np.testing.assert_allclose(subset_log_prob(scores, jnp.zeros(7), 0, 0.3), 0.0, atol=1e-12)
    np.testing.assert_allclose(subset_log_prob(scores, jnp.ones(7), 7, 0.3), 0.0, atol=1e-12)


def test_log_elementary_symmetric_and_prefixes_match_enumeration():
    logits = np.array([0.4, -1.0, 2.2, 0.1, -0.3])
    k = 3
    final, before = jax.jit(log_elementary_symmetric_prefixes, static_argnums=1)(jnp.asarray(logits), k)
    assert final.shape == (k + 1,) and before.shape == (5, k + 1)

    def brute(values, j):
        if j == 0:
            return 0.0
        if j > len(values):
            return -np.inf
        return logsumexp([values[list(s)].sum() for s in itertools.combinations(range(len(values)), j)])

    elementary = jax.jit(log_elementary_symmetric, static_argnums=1)
    for j in range(k + 1):
        np.testing.assert_allclose(final[j], brute(logits, j), rtol=0, atol=1e-12)
        np.testing.assert_allclose(elementary(jnp.asarray(logits), j), brute(logits, j), atol=1e-12)
        for i in range(5):
            want = brute(logits[:i], j)
            if np.isfinite(want):
                np.testing.assert_allclose(before[i, j], want, rtol=0, atol=1e-12)
            else:  # e_j of fewer than j arms is 0: a huge negative stand-in for log 0
                assert before[i, j] < -1e300


@pytest.mark.parametrize("dtype, tolerance", [(jnp.float64, 1e-10), (jnp.float32, 2e-4)])
def test_log_elementary_symmetric_and_its_gradient_at_extreme_and_tied_logits(dtype, tolerance):
    """The count-probability form against enumeration where the log-space one is easy and where a
    naive linear one over- or underflows: logits spread over +-300, ties, and one row of equal logits.
    The gradient is each arm's inclusion probability under the K-subset law, enumerated.  Tolerances:
    float64 to 1e-10; float32 to 2e-4 (its epsilon times the logits' 300)."""
    rng = np.random.default_rng(3)
    logits = np.stack([rng.normal(size=8) * 100, np.repeat([250.0, -300.0, 1.0, 1.0], 2), np.zeros(8)])
    subsets = list(itertools.combinations(range(8), 3))
    sums = np.stack([logits[:, list(s)].sum(axis=1) for s in subsets], axis=1)  # (3, 56)
    want = logsumexp(sums, axis=1)
    weights = np.exp(sums - want[:, None])
    inclusion = np.stack([weights[:, [i in s for s in subsets]].sum(axis=1) for i in range(8)], axis=1)
    value, gradient = jax.vmap(jax.value_and_grad(lambda x: log_elementary_symmetric(x, 3)))(jnp.asarray(logits, dtype))
    np.testing.assert_allclose(np.asarray(value), want, rtol=tolerance, atol=0)
    np.testing.assert_allclose(np.asarray(gradient), inclusion, rtol=0, atol=tolerance)


def test_a_nan_score_spoils_only_its_own_row():
    """A non-indexable arm's NaN index makes its step's probabilities NaN; other rows are untouched."""
    rng = np.random.default_rng(7)
    scores = jnp.asarray(rng.normal(size=(3, 50)))
    spoiled = scores.at[0, 4].set(jnp.nan)
    p = soft_topk(spoiled, 5, temperature=0.2)
    assert np.isnan(np.asarray(p[0])).all()
    np.testing.assert_allclose(p[1:], soft_topk(scores[1:], 5, temperature=0.2), rtol=0, atol=1e-12)


# --- hard top-k -------------------------------------------------------------------------------------


def test_top_k_mask_matches_lexicographic_sort():
    """Reference: np.lexsort on (primary desc, secondary desc, arm asc); small values force ties and collisions."""
    rng = np.random.default_rng(0)
    for primary_high, secondary_high in ((4, 4), (1000, 2**32)):
        primary = rng.integers(0, primary_high, size=(2, 6, 12)).astype(np.uint32)
        secondary = rng.integers(0, secondary_high, size=(2, 6, 12), dtype=np.uint64).astype(np.uint32)
        got = np.asarray(top_k_mask(jnp.asarray(primary), 4, tie_break=jnp.asarray(secondary), score_bits=10))
        want = np.zeros_like(got)
        for index in np.ndindex(primary.shape[:-1]):
            order = np.lexsort((np.arange(12), -secondary[index].astype(np.int64), -primary[index].astype(np.int64)))
            want[index + (order[:4],)] = True
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("k", [0, 1, 4, 12])
def test_top_k_mask_without_tie_break_prefers_the_lower_arm(k):
    """Reference: a stable sort on the negated scores (equal scores keep arm order); few values force ties."""
    rng = np.random.default_rng(1)
    scores = rng.integers(0, 3, size=(3, 5, 12)).astype(np.float64) - 1.0
    got = np.asarray(top_k_mask(jnp.asarray(scores), k))
    assert got.dtype == bool and got.shape == scores.shape
    want = np.zeros(scores.shape, bool)
    for index in np.ndindex(scores.shape[:-1]):
        want[index + (np.argsort(-scores[index], kind="stable")[:k],)] = True
    np.testing.assert_array_equal(got, want)


def test_top_k_mask_tie_break_needs_integer_ranks():
    with pytest.raises(TypeError, match="unsigned integer ranks"):
        top_k_mask(jnp.zeros((2, 4)), 1, tie_break=jnp.zeros((2, 4), jnp.uint32))


def test_k_subset_log_prob_bernoulli_form_is_close_to_the_recursion():
    """The O(N) form used above `EXACT_K_RECURSION_MAX` (`log_count_probability`'s Edgeworth
    expansion): the same law, within 1e-5 once the count's variance passes 15, and an exact
    identity otherwise but for that one term."""
    from bayes_rmab.core.topk import EXACT_K_RECURSION_MAX, log_count_probability

    rng = np.random.default_rng(3)
    scores = jnp.asarray(rng.normal(size=400))
    k, t = 60, 1.0
    chosen = np.zeros(400)
    chosen[rng.choice(400, k, replace=False)] = 1
    exact = k_subset_log_prob(scores, jnp.asarray(chosen), k, temperature=t, method="recursion")
    fast = k_subset_log_prob(scores, jnp.asarray(chosen), k, temperature=t, method="bernoulli")
    np.testing.assert_allclose(fast, exact, rtol=0, atol=1e-5)
    # the default switches at N k = EXACT_K_RECURSION_MAX
    assert 400 * k <= EXACT_K_RECURSION_MAX
    np.testing.assert_array_equal(k_subset_log_prob(scores, jnp.asarray(chosen), k, temperature=t), exact)
    # the count term against the exact count distribution of a few Bernoulli trials
    p = np.array([0.2, 0.5, 0.7, 0.6])  # sums to 2
    pmf = np.array([1.0])
    for q in p:
        pmf = np.convolve(pmf, [1 - q, q])
    np.testing.assert_allclose(log_count_probability(jnp.asarray(p)), np.log(pmf[2]), atol=0.05)
    with pytest.raises(ValueError, match="method"):
        k_subset_log_prob(scores, jnp.asarray(chosen), k, temperature=t, method="other")
