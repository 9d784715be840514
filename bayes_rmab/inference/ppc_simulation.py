"""The simulations of the posterior predictive check (`bayes_rmab.inference.ppc`), in bounded memory.

The draws go through in chunks of a fixed size under ``vmap``, and only a chunk's draws are ever
gathered (the rewards and, when the fit inferred them, the transitions of the draws it simulates),
so the memory of a check does not grow with the number of simulations: at most `CHUNK_ELEMENTS`
simulated ``(J, H, N)`` decisions at a time, plus each chunk's draws.  The chunk size depends only on
the data's shape (the last chunk is padded with repeats of its own draws, whose results are
dropped), so checks of same-shaped data with any number of draws share one compilation.  Each
simulation's key is its own (split once from the seed, whatever the chunks), so the results do not
depend on the chunk size.  What comes back per simulation is small: the call counts of every cell
and the calls of every step.

Exact-K simulations above ``N K = EXACT_K_RECURSION_MAX`` use the O(N) sampler
(`bayes_rmab.core.simulate.sample_k_subset_split`), whose memory does not grow with ``K``, outside the
draws' ``vmap`` (`bayes_rmab.core.simulate.sample_actions_each`: each row's rejection loop stops at its
own acceptance), with the same draws as each simulation alone.  At N = 100,000 (26 weeks, K = 1,000)
that sampler is the check's time: 200 simulations took 73 s of CPU, 45 s since its core's count table
is a recursion of probabilities and its rows are not batched, 27 s since each posterior draw's set-up
is made once for all its simulations and a proposal's uniform numbers are fused (issue 23,
`_simulate_by_draw`).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from bayes_rmab.core.likelihood import ExpertData, arm_indices, index_scores, with_transitions
from bayes_rmab.core.simulate import sample_actions_each, split_draw, split_setup, uses_split
from bayes_rmab.inference.tracking import Progress, progress_mode

__all__ = ["CHUNK_ELEMENTS", "MAX_CHUNK", "chunk_size", "decision_cells", "posterior_transitions", "simulate_checks"]

# simulated (draw, J, H, N) decisions held in memory at once, at most
CHUNK_ELEMENTS = 2**24
MAX_CHUNK = 50  # divides the default num_draws=200: no padded draws


def chunk_size(shape: tuple[int, int, int]) -> int:
    """Simulations run together for data of shape (J, H, N): as many as keep `CHUNK_ELEMENTS`, 1 to `MAX_CHUNK`."""
    j, h, n = shape
    return int(min(MAX_CHUNK, max(1, CHUNK_ELEMENTS // (j * h * n))))


def decision_cells(states, group_codes, n_states) -> tuple[np.ndarray, int]:
    """The cells of every (trajectory, step, arm) decision: its state, then its (group, state).

    Pooled cells are ``0..M-1``; the cell of group ``g`` and state ``s`` is ``M + g M + s``.  A decision
    counts once in each family, so the result is the flattened (J, H, N) cells of one family followed by
    those of the next: ``(families * J * H * N,)``, and the number of cells.
    """
    states = np.asarray(states, np.int32)
    if group_codes is None:
        return states.ravel(), n_states
    n_groups = int(group_codes.max()) + 1
    grouped = n_states + group_codes[None, None, :] * n_states + states
    return np.concatenate([states.ravel(), grouped.ravel()]), n_states * (1 + n_groups)


def posterior_transitions(result, problem) -> np.ndarray | None:
    """(draws, N, M, 2, M) transitions of each posterior draw when the fit inferred them, else None."""
    draws = getattr(result, "transition_draws", lambda: None)()
    if draws is None:
        return None
    draws = np.asarray(draws)
    if draws.shape[1:] != np.shape(problem.transitions):
        raise ValueError(
            f"the posterior's transition draws have shape {draws.shape}; expected (draws, *{np.shape(problem.transitions)}) "
            "to match the problem"
        )
    return draws


def simulate_checks(reward_draws, transition_draws, draws, seed: int, data: ExpertData, cells, temperature, *,
                    kind: str, n_cells: int, chunk: int | None = None):
    """Simulate every requested draw, a chunk at a time.

    Parameters
    ----------
    reward_draws : (available, N, M) NumPy, the posterior's reward draws
    transition_draws : (available, N, M, 2, M) NumPy, each draw's transitions, or None (the data's)
    draws : (D,) int, which posterior draw each simulation uses (repeats allowed)
    seed : simulation ``d`` uses the ``d``-th key split from ``seed``
    data : ExpertData (J, H, N) of the observed states
    cells : (families * J * H * N,) int32, `decision_cells`
    temperature : the fit's temperature
    kind : ``"bernoulli"`` or ``"exact_k"``
    n_cells : the number of cells
    chunk : simulations run together; None: `chunk_size` of the data (the split sampler's path,
        `_simulate_by_draw`, runs a posterior draw at a time and does not read it)

    Returns
    -------
    counts : (D, n_cells) simulated calls per cell
    pulls : (D, J, H) simulated calls per step
    finite : (D,) bool, every index of the draw defined
    """
    draws = np.asarray(draws)
    total = draws.shape[0]
    chunk = chunk_size(data.shape) if chunk is None else int(chunk)
    keys = jax.random.split(jax.random.key(seed), total)
    cells = jnp.asarray(cells)
    outputs = []
    # no bar on a terminal (the command line's own steps show there); off one, a line a minute
    with Progress(total, "heartbeat" if progress_mode(None) == "heartbeat" else None, "predictive check") as bar:
        if kind == "exact_k" and uses_split(data.shape[-1], data.budget):
            return _simulate_by_draw(reward_draws, transition_draws, draws, keys, data, cells, temperature, n_cells, bar)
        for start in range(0, total, chunk):
            mine = np.resize(np.arange(start, min(start + chunk, total)), chunk)  # padded with its own repeats
            rewards = jnp.asarray(reward_draws[draws[mine]])
            transitions = (None if transition_draws is None
                           else jnp.asarray(transition_draws[draws[mine]], rewards.dtype))
            out = jax.device_get(_simulate_chunk(
                rewards, transitions, keys[mine], data, cells, jnp.asarray(temperature, rewards.dtype),
                kind=kind, n_cells=n_cells,
            ))
            used = min(chunk, total - start)
            outputs.append(tuple(np.asarray(part)[:used] for part in out))
            bar.update(used)
    return tuple(np.concatenate([part[k] for part in outputs]) for k in range(3))


def _simulate_by_draw(reward_draws, transition_draws, draws, keys, data, cells, temperature, n_cells, bar):
    """`simulate_checks` for the O(N) exact-K sampler, a posterior draw at a time: the sampler's set-up
    of each step (`bayes_rmab.core.simulate.split_setup`: the threshold, the core and its count tables)
    depends on the draw's scores only, so it is computed once for every simulation of that draw (a
    posterior of 67 draws gives 200 simulations 3 or 2 each), and each simulation draws from it with
    its own key: the same actions as `_simulate_chunk` (`sample_actions_each`), the same keys.  The calls
    per cell are counted here from the calls made (1% of the decisions at N = 100,000, K = 1,000), not by
    XLA's CPU scatter-add over every decision of every family of cells (16 ms a simulation there)."""
    total = draws.shape[0]
    families = np.asarray(cells).reshape(-1, int(np.prod(data.shape)))  # (families, J H N): each decision's cell
    counts = np.zeros((total, n_cells), np.int32)
    pulls = np.zeros((total,) + data.shape[:2], np.int32)
    finite = np.zeros(total, bool)
    for draw in np.unique(draws):
        reward = jnp.asarray(reward_draws[draw])
        transition = None if transition_draws is None else jnp.asarray(transition_draws[draw], reward.dtype)
        finite_draw, setup = _draw_setup(reward, transition, data, jnp.asarray(temperature, reward.dtype))
        for simulation in np.flatnonzero(draws == draw):
            actions, pulls[simulation] = jax.device_get(_draw_simulation(keys[simulation], setup, budget=data.budget,
                                                                         shape=data.shape))
            called = np.flatnonzero(actions)
            counts[simulation] = sum(np.bincount(family[called], minlength=n_cells) for family in families)
            finite[simulation] = finite_draw
            bar.update(1)
    return counts, pulls, finite


@jax.jit
def _draw_setup(reward, transition, data, temperature):
    """One posterior draw: whether its indices are finite, and the sampler's set-up of each step's row,
    (J H) rows of `bayes_rmab.core.simulate.SplitSetup`."""
    scores = _draw_scores(reward, data if transition is None else with_transitions(data, transition))
    rows = scores.reshape(-1, scores.shape[-1]) / temperature
    return jnp.isfinite(scores).all(), jax.lax.map(lambda row: split_setup(row, data.budget), rows)


@partial(jax.jit, static_argnames=("budget", "shape"))
def _draw_simulation(key, setup, *, budget, shape):
    """One simulation from its draw's set-up: its actions (J, H, N) int8 and calls per step (J, H).  Each
    row's key is `sample_actions`'s (the simulation's key split over the rows)."""
    row_keys = jax.random.split(key, setup.rest.shape[0])
    actions = jax.lax.map(lambda row: split_draw(row[0], row[1], budget), (row_keys, setup)).reshape(shape)
    return actions.astype(jnp.int8), actions.sum(-1)


@partial(jax.jit, static_argnames=("kind", "n_cells"))
def _simulate_chunk(rewards, transitions, keys, data, cells, temperature, *, kind, n_cells):
    """A chunk of draws: simulated calls per cell (C, n_cells), calls per step (C, J, H), finite (C,)."""
    if transitions is None:
        scores = jax.vmap(lambda r: _draw_scores(r, data))(rewards)
    else:
        scores = jax.vmap(lambda r, p: _draw_scores(r, with_transitions(data, p)))(rewards, transitions)
    finite = jnp.isfinite(scores).all(axis=(1, 2, 3))
    # the actions outside the draws' vmap: exact-K's rejection loop then runs row by row (`sample_actions_each`)
    actions = sample_actions_each(keys, scores, data.budget, temperature=temperature, sampling=kind)
    return jax.vmap(lambda a: _counts(a, cells, n_cells))(actions), actions.sum(-1), finite


def _draw_scores(rewards, data):
    """One posterior draw's index of every arm in its observed state: (J, H, N)."""
    return index_scores(arm_indices(rewards, data), data.states)


def _counts(actions, cells, n_cells):
    """Simulated calls per cell (n_cells,) of one draw's actions (J, H, N)."""
    flat = actions.ravel()
    flat = jnp.tile(flat, cells.shape[0] // flat.shape[0])  # one copy per family of cells
    return jax.ops.segment_sum(flat, cells, num_segments=n_cells)
