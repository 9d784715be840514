"""L-BFGS with a diagonal initial inverse Hessian, for objectives whose coordinates differ in scale.

Textbook L-BFGS (Nocedal and Wright, Algorithm 7.4; ``optax.lbfgs``) starts its two-loop recursion
from ``gamma I``, one number for every coordinate.  An IRL posterior over many arms is the opposite
of that: an arm the experts called a few times is pinned by its data, one they never called only by
its prior, and the group-level sites sum over every arm, so curvatures differ by orders of magnitude
and ``gamma I`` is wrong for nearly all of them.  Here the start is a diagonal ``D`` fitted to the
stored pairs coordinate by coordinate, ``D_i = sum_k s_ki y_ki / sum_k y_ki^2`` (the least-squares
``s ~ D y`` over the memory; the scalar ``gamma`` is the same fit pooled over coordinates).  Diagonal initial matrices for L-BFGS go back
to Gilbert and Lemarechal (1989, "Some numerical experiments with variable-storage quasi-Newton
algorithms") and Liu and Nocedal (1989); this one is a least-squares fit over the memory.  A coordinate whose pairs show no positive curvature keeps ``gamma``, and ``D`` stays
within ``spread`` of ``gamma`` either way, so one noisy pair cannot make a step blow up.  The
recursion then adds the stored pairs' rank-two corrections to ``D`` exactly as to ``gamma I``: with
one pair it is the BFGS update of ``D`` (tested against the dense update).

On `benchmarks/bench_map_convergence.py`'s and `benchmarks/bench_scale.py`'s problems this is what
`fit(method=MAP())` uses; `diagonal_lbfgs` chains it with Optax's zoom line search as ``optax.lbfgs``
does, so the line search's stored value and gradient are reused the same way.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax import Array

__all__ = ["DiagonalLBFGSState", "scale_by_diagonal_lbfgs", "diagonal_lbfgs"]


class DiagonalLBFGSState(NamedTuple):
    count: Array  # (), int32, updates made
    params: optax.Params  # the parameters at the last update
    gradient: optax.Updates  # the gradient there
    steps: optax.Params  # each leaf (memory, *leaf.shape): parameter differences s_k
    changes: optax.Updates  # each leaf (memory, *leaf.shape): gradient differences y_k
    weights: Array  # (memory,), 1 / (s_k . y_k), 0 for a slot that is empty or had no positive curvature


def scale_by_diagonal_lbfgs(memory_size: int = 10, *, spread: float = 1e3) -> optax.GradientTransformation:
    """The L-BFGS direction ``H g`` (not negated) with a diagonal start (module docstring).

    Parameters
    ----------
    memory_size : how many (s, y) pairs are kept
    spread : each diagonal entry is kept within ``[gamma / spread, gamma * spread]``
    """
    if memory_size < 1 or spread < 1:
        raise ValueError(f"memory_size must be >= 1 and spread >= 1; got {memory_size!r} and {spread!r}")

    def init(params):
        stacked = jax.tree.map(lambda leaf: jnp.zeros((memory_size, *leaf.shape), leaf.dtype), params)
        zeros = jax.tree.map(jnp.zeros_like, params)
        return DiagonalLBFGSState(jnp.zeros((), jnp.int32), zeros, zeros, stacked, stacked, jnp.zeros(memory_size))

    def update(gradient, state, params):
        slot, last = state.count % memory_size, (state.count - 1) % memory_size
        first = state.count == 0
        step = jax.tree.map(lambda new, old: jnp.where(first, 0, new - old), params, state.params)
        change = jax.tree.map(lambda new, old: jnp.where(first, 0, new - old), gradient, state.gradient)
        curvature = optax.tree.vdot(step, change)
        weight = jnp.where(curvature > 0, 1 / jnp.where(curvature > 0, curvature, 1), 0.0)
        steps = jax.tree.map(lambda memory, value: memory.at[last].set(value), state.steps, step)
        changes = jax.tree.map(lambda memory, value: memory.at[last].set(value), state.changes, change)
        weights = state.weights.at[last].set(weight.astype(state.weights.dtype))

        change_norm = optax.tree.norm(change, squared=True)
        gamma = jnp.where((curvature > 0) & (change_norm > 0), curvature / jnp.where(change_norm > 0, change_norm, 1), 1.0)
        # the first step: at most unit length, as optax.lbfgs does
        gamma = jnp.where(first, jnp.minimum(1.0, 1 / optax.tree.norm(gradient)), gamma)
        used = (weights > 0).astype(weights.dtype)

        def diagonal(memory_steps, memory_changes):
            # slot by slot: a sum over the leading (memory) axis is a slow major-axis reduction on CPU
            mask = used.astype(memory_steps.dtype)
            numerator = sum(mask[k] * memory_steps[k] * memory_changes[k] for k in range(memory_size))
            denominator = sum(mask[k] * memory_changes[k] * memory_changes[k] for k in range(memory_size))
            fitted = numerator / jnp.where(denominator > 0, denominator, 1)
            scale = jnp.where((numerator > 0) & (denominator > 0), fitted, gamma)
            return jnp.clip(scale, gamma / spread, gamma * spread).astype(memory_steps.dtype)

        # one pair's coordinate-wise fit is too noisy to start from: gamma until there are two
        two_pairs = jnp.sum(used) >= 2
        start = jax.tree.map(lambda s_k, y_k: jnp.where(two_pairs, diagonal(s_k, y_k), gamma.astype(s_k.dtype)),
                             steps, changes)
        order = (slot + jnp.arange(memory_size)) % memory_size  # oldest first

        def newest_first(vector, k):
            s_k, y_k = (jax.tree.map(lambda memory: memory[k], tree) for tree in (steps, changes))
            alpha = weights[k] * optax.tree.vdot(s_k, vector)
            return jax.tree.map(lambda v, y: v - (alpha * y).astype(v.dtype), vector, y_k), alpha

        vector, alphas = jax.lax.scan(newest_first, gradient, order, reverse=True)
        vector = jax.tree.map(lambda d, v: d * v, start, vector)

        def oldest_first(vector, k_alpha):
            k, alpha = k_alpha
            s_k, y_k = (jax.tree.map(lambda memory: memory[k], tree) for tree in (steps, changes))
            beta = weights[k] * optax.tree.vdot(y_k, vector)
            return jax.tree.map(lambda v, s: v + ((alpha - beta) * s).astype(v.dtype), vector, s_k), beta

        direction, _ = jax.lax.scan(oldest_first, vector, (order, alphas))
        return direction, DiagonalLBFGSState(state.count + 1, params, gradient, steps, changes, weights)

    return optax.GradientTransformation(init, update)


def diagonal_lbfgs(memory_size: int = 10, *, spread: float = 1e3,
                   max_linesearch_steps: int = 20) -> optax.GradientTransformationExtraArgs:
    """`scale_by_diagonal_lbfgs`, negated, then Optax's zoom line search (initial step 1), as
    ``optax.lbfgs`` chains its own; ``update`` needs ``value``, ``grad`` and ``value_fn``."""
    return optax.chain(
        scale_by_diagonal_lbfgs(memory_size, spread=spread),
        optax.scale(-1.0),
        optax.scale_by_zoom_linesearch(max_linesearch_steps=max_linesearch_steps, initial_guess_strategy="one"),
    )
