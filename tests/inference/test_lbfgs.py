"""The diagonally started L-BFGS against a dense BFGS written here, and on a badly scaled quadratic
whose minimum is known in closed form."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from bayes_rmab.inference.lbfgs import diagonal_lbfgs, scale_by_diagonal_lbfgs


def dense_direction(gradient, pairs, spread):
    """H g with H built as a matrix: the diagonal start fitted to the pairs (D_i = sum s y / sum y^2,
    gamma from the newest pair, clipped to gamma x spread^{+-1}), then one BFGS inverse update per
    pair, oldest first: H <- (I - rho s y^T) H (I - rho y s^T) + rho s s^T."""
    n = gradient.size
    s_last, y_last = pairs[-1]
    gamma = s_last @ y_last / (y_last @ y_last)
    if len(pairs) >= 2:
        numerator = sum(s * y for s, y in pairs)
        denominator = sum(y * y for s, y in pairs)
        start = np.where((numerator > 0) & (denominator > 0), numerator / np.where(denominator > 0, denominator, 1), gamma)
        start = np.clip(start, gamma / spread, gamma * spread)
    else:
        start = np.full(n, gamma)
    inverse = np.diag(start)
    for s, y in pairs:
        rho = 1 / (s @ y)
        left = np.eye(n) - rho * np.outer(s, y)
        inverse = left @ inverse @ left.T + rho * np.outer(s, s)
    return inverse @ gradient


@pytest.mark.parametrize("n_pairs", [1, 2, 4])
def test_direction_equals_the_dense_bfgs_update_of_the_diagonal_start(n_pairs):
    """Points and gradients of a random convex quadratic (so every pair has s.y > 0), fed to the
    transformation one by one; its direction at the last is the dense matrix's, to 1e-10 (float64).
    The parameters are split over two leaves, so the pytree handling is checked too (the suite runs
    in float64: tests/conftest.py)."""
    rng = np.random.default_rng(3)
    n = 7
    root = rng.normal(size=(n, n)) * np.logspace(-1, 1, n)
    hessian = root @ root.T + 0.1 * np.eye(n)
    points = [rng.normal(size=n) for _ in range(n_pairs + 1)]
    gradients = [hessian @ x for x in points]
    split = lambda v: {"a": jnp.asarray(v[:3]), "b": jnp.asarray(v[3:].reshape(2, 2))}  # noqa: E731
    transform = scale_by_diagonal_lbfgs(memory_size=5, spread=50.0)
    state = transform.init(split(points[0]))
    for x, g in zip(points, gradients):
        direction, state = transform.update(split(g), state, split(x))
    got = np.concatenate([np.asarray(direction["a"]), np.asarray(direction["b"]).ravel()])
    pairs = [(points[i + 1] - points[i], gradients[i + 1] - gradients[i]) for i in range(n_pairs)]
    np.testing.assert_allclose(got, dense_direction(gradients[-1], pairs, 50.0), rtol=1e-10, atol=1e-12)


def _minimise(optimizer, loss, x0, max_steps=500, tolerance=1e-6):
    value_and_grad = optax.value_and_grad_from_state(loss)

    @jax.jit
    def step(x, state):
        value, gradient = value_and_grad(x, state=state)
        updates, state = optimizer.update(gradient, state, x, value=value, grad=gradient, value_fn=loss)
        return optax.apply_updates(x, updates), state, jnp.max(jnp.abs(gradient))

    x, state = x0, optimizer.init(x0)
    for count in range(max_steps):
        x, state, largest = step(x, state)
        if largest <= tolerance:
            return x, count
    return x, max_steps


def test_reaches_the_minimum_of_a_badly_scaled_quadratic_in_fewer_steps_than_optax_lbfgs():
    """A separable quadratic whose curvatures span 1e-2..1e4 (as an arm pinned by its data beside one
    held only by its prior), plus a weak coupling: the minimiser is the linear solve's, and the
    diagonal start needs fewer steps than optax.lbfgs's ``gamma I`` (float32, gradient 1e-3)."""
    rng = np.random.default_rng(0)
    n = 2000
    curvature = jnp.asarray(np.logspace(-2, 4, n)[rng.permutation(n)], jnp.float32)  # float32 arrays in an x64 run
    target = jnp.asarray(rng.normal(size=n), jnp.float32)
    coupling = 1e-3

    def loss(x):
        return 0.5 * jnp.sum(curvature * (x - target) ** 2) + 0.5 * coupling * jnp.sum(x - target) ** 2

    x0 = jnp.zeros(n, jnp.float32)
    x_diagonal, steps_diagonal = _minimise(diagonal_lbfgs(), loss, x0, tolerance=1e-3)
    x_optax, steps_optax = _minimise(optax.lbfgs(), loss, x0, tolerance=1e-3)
    print(f"steps to a gradient of 1e-3: diagonal start {steps_diagonal}, optax.lbfgs {steps_optax}")
    # the minimum is 0, at ``target``: in float64, the gradient there is the rule's and the gap is small
    error = np.asarray(x_diagonal, np.float64) - np.asarray(target, np.float64)
    gradient = np.asarray(curvature, np.float64) * error + coupling * error.sum()
    assert np.max(np.abs(gradient)) <= 1.5e-3
    assert 0.5 * np.sum(np.asarray(curvature, np.float64) * error**2) + 0.5 * coupling * error.sum() ** 2 <= 1e-3
    assert steps_diagonal < 500, "the diagonal start did not converge"
    assert steps_diagonal < steps_optax / 2, (steps_diagonal, steps_optax)


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="memory_size"):
        scale_by_diagonal_lbfgs(0)
    with pytest.raises(ValueError, match="spread"):
        scale_by_diagonal_lbfgs(5, spread=0.5)
