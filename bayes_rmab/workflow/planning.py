"""Next week's call list under posterior uncertainty.

For every posterior draw of the rewards, each beneficiary's Whittle index in their current state is
computed, and the K largest indices are that draw's call list.  A beneficiary's *posterior
probability of being called* is the fraction of draws whose list includes them; the plan calls the
K beneficiaries with the highest such probability (ties broken by the posterior-mean index).
When the fit had uncertain transitions, each draw's indices use that draw's transitions, so the
probabilities include what the call logs leave unknown.

The CSV (`CallPlan.to_csv`) has one row per beneficiary, most likely to be called first: ``id``,
``risk_group``, ``state`` (the current state's name when the plan has ``state_names``, else its
number), ``call`` (True for the K to call), ``probability_in_top_k`` (3 decimals), and
``index_mean``, ``index_5%``, ``index_95%`` (the index in the current state: its posterior mean and
90% interval, in subsidy units, all three with the same fixed decimals, enough for 4 significant
digits on the largest of them).  It is written by `bayes_rmab.core.csv_files.write_csv`: an id or a
name that a spreadsheet would run as a formula gets a leading ``'``.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bayes_rmab.core.csv_files import write_csv
from bayes_rmab.core.problem import RMAB
from bayes_rmab.core.topk import top_k_mask
from bayes_rmab.core.whittle import two_state_indices, two_state_tables, whittle

__all__ = ["CHUNK_VALUES", "CallPlan", "plan_calls"]


class CallPlan(NamedTuple):
    """A call list and the evidence behind it."""

    table: object  # pandas DataFrame, one row per beneficiary, sorted by probability of being called
    called: np.ndarray  # (N,) bool: the K beneficiaries to call
    probability: np.ndarray  # (N,) posterior probability of being among the top K
    index_mean: np.ndarray  # (N,) posterior mean of the index in the current state
    index_interval: np.ndarray  # (N, 2) 5% and 95% posterior quantiles of that index
    state_names: tuple | None = None  # (M,) the CSV's names of the states; None: their numbers

    def to_csv(self, path: str | Path, *, overwrite: bool = False) -> Path:
        """Write the table atomically, numbers in fixed decimals per column, states by name (see the
        module's docstring); an existing file is kept unless ``overwrite``."""
        table = _formatted(self.table)
        if self.state_names is not None:
            table["state"] = [str(self.state_names[int(s)]) for s in self.table["state"]]
        return write_csv(path, list(table.columns), table.itertuples(index=False, name=None), overwrite=overwrite)


PROBABILITY_DECIMALS = 3  # a share of at most 1000 draws (max_draws) needs no more
INDEX_SIGNIFICANT = 4  # digits of the largest index value; the others get the same decimals
_INDEX_COLUMNS = ("index_mean", "index_5%", "index_95%")


def _formatted(table):
    """The plan's table with its numbers as fixed-decimal strings (empty for NaN)."""
    out = table.copy()
    if "probability_in_top_k" in out:
        out["probability_in_top_k"] = _fixed(table["probability_in_top_k"], PROBABILITY_DECIMALS)
    columns = [name for name in _INDEX_COLUMNS if name in out]
    if columns:
        decimals = decimals_for(table[columns].to_numpy(dtype=float), INDEX_SIGNIFICANT)
        for name in columns:
            out[name] = _fixed(table[name], decimals)
    return out


def decimals_for(values, significant: int) -> int:
    """Decimals that give the largest finite ``|value|`` ``significant`` significant digits (0 to 12)."""
    values = np.abs(np.asarray(values, dtype=float))
    values = values[np.isfinite(values) & (values > 0)]
    if not values.size:
        return significant - 1
    return int(np.clip(significant - 1 - np.floor(np.log10(values.max())), 0, 12))


def _fixed(column, decimals: int) -> list[str]:
    texts = [f"{value:.{decimals}f}" if np.isfinite(value) else "" for value in np.asarray(column, dtype=float)]
    # "-0.000" reads as a negative number; it is a zero
    return [text[1:] if text.startswith("-") and not text.strip("-0.") else text for text in texts]


def plan_calls(
    problem: RMAB,
    reward_draws,
    current_states,
    *,
    budget: int | None = None,
    arm_ids=None,
    risk_groups=None,
    max_draws: int = 1000,
    seed: int = 0,
    transition_draws=None,
    state_names=None,
    chunk: int | None = None,
) -> CallPlan:
    """Plan the next step's calls from posterior reward draws.

    Parameters
    ----------
    problem : RMAB
    reward_draws : (D, N, M) posterior draws of the rewards (e.g. ``FitResult.reward_draws()``)
    current_states : (N,) each beneficiary's state now
    budget : calls to make; default ``problem.budget``
    arm_ids, risk_groups : (N,) labels for the table
    max_draws : at most this many draws are used (a seeded random subset)
    transition_draws : (D, N, M, 2, M) the transitions of each draw (``FitResult.transition_draws()``
        of a fit with uncertain transitions); None uses ``problem.transitions`` for every draw
    state_names : (M,) names of the states for the CSV's ``state`` column (the table keeps the numbers)
    chunk : draws whose indices are computed together (memory grows with it, the plan does not change);
        None: as many as keep `CHUNK_VALUES` transition values
    """
    import pandas as pd

    draws = np.asarray(reward_draws, dtype=np.float64)
    n, m = problem.n_arms, problem.n_states
    if draws.ndim != 3 or draws.shape[1:] != (n, m):
        raise ValueError(f"reward_draws must have shape (D, N, M) with (N, M) = {(n, m)}; got {draws.shape}")
    states = np.asarray(current_states)
    if states.shape != (n,) or not np.issubdtype(states.dtype, np.integer):
        raise ValueError(f"current_states must be {n} integer states, one per arm; got shape {states.shape}")
    bad = np.flatnonzero((states < 0) | (states >= m))
    if bad.size:
        raise ValueError(f"current_states[{bad[0]}] = {states[bad[0]]} is outside 0..{m - 1}")
    if state_names is not None and len(state_names) != m:
        raise ValueError(f"state_names must name the M={m} states; got {len(state_names)} names")
    budget = problem.budget if budget is None else int(budget)
    if not 1 <= budget <= n:
        raise ValueError(f"budget must be between 1 and N={n}; got {budget}")
    if transition_draws is not None:
        transition_draws = np.asarray(transition_draws)  # cast a chunk at a time: whole in float64, 0.43 GB at N = 1e5
        if transition_draws.shape != (draws.shape[0], *problem.transitions.shape):
            raise ValueError(
                f"transition_draws must have shape (D, N, M, 2, M) = {(draws.shape[0], *problem.transitions.shape)}, "
                f"one per reward draw; got {transition_draws.shape}"
            )
    if draws.shape[0] > max_draws:
        subset = np.random.default_rng(seed).choice(draws.shape[0], max_draws, replace=False)
        draws = draws[subset]
        transition_draws = None if transition_draws is None else transition_draws[subset]
    scores, called_in = _scores_by_chunk(problem, draws, transition_draws, states, budget, chunk)
    probability = called_in / scores.shape[0]
    index_mean = scores.mean(axis=0)
    interval = np.quantile(scores, [0.05, 0.95], axis=0).T
    order = np.lexsort((-index_mean, -probability))  # by probability, then mean index
    called = np.zeros(n, bool)
    called[order[:budget]] = True
    table = pd.DataFrame(
        {
            "id": np.asarray(arm_ids) if arm_ids is not None else np.arange(n),
            "risk_group": np.asarray(risk_groups) if risk_groups is not None else "",
            "state": states,
            "call": called,
            "probability_in_top_k": probability,
            "index_mean": index_mean,
            "index_5%": interval[:, 0],
            "index_95%": interval[:, 1],
        }
    ).iloc[order]
    names = None if state_names is None else tuple(str(name) for name in state_names)
    return CallPlan(table.reset_index(drop=True), called, probability, index_mean, interval, names)



# transition values (draws x N x M x 2 x M) whose indices are computed together, at most
CHUNK_VALUES = 2**22


def _scores_by_chunk(problem, draws, transition_draws, states, budget, chunk):
    """Each draw's index of every arm in its current state, and how many draws' top K include each arm,
    a chunk of draws at a time (the last one padded with its own repeats: one compilation).

    draws : (D, N, M); transition_draws : (D, N, M, 2, M) or None -> scores (D, N), called_in (N,) int
    """
    total, n, m = draws.shape
    chunk = int(chunk) if chunk is not None else int(max(1, min(total, CHUNK_VALUES // (n * m * 2 * m))))
    states = jnp.asarray(states)
    fixed = jnp.asarray(problem.transitions)
    parts, called_in = [], np.zeros(n, np.int64)
    for start in range(0, total, chunk):
        used = min(chunk, total - start)
        mine = np.resize(np.arange(start, start + used), chunk)
        scores, chosen, indexable = jax.device_get(_chunk_scores(
            jnp.asarray(draws[mine]),
            fixed if transition_draws is None else jnp.asarray(np.asarray(transition_draws[mine], np.float64)),
            states, discount=float(problem.discount), budget=budget, per_draw=transition_draws is not None,
        ))
        if not np.asarray(indexable)[:used].all():
            draw, arm = np.argwhere(~np.asarray(indexable)[:used])[0]
            raise ValueError(f"arm {arm} is not indexable under posterior draw {start + draw}; no Whittle plan "
                             "exists for it")
        parts.append(np.asarray(scores)[:used])
        called_in += np.asarray(chosen)[:used].sum(axis=0, dtype=np.int64)
    return np.concatenate(parts), called_in


@partial(jax.jit, static_argnames=("discount", "budget", "per_draw"))
def _chunk_scores(rewards, transitions, states, *, discount, budget, per_draw):
    """rewards (C, N, M), transitions (C, N, M, 2, M) (``per_draw``) or (N, M, 2, M) -> scores (C, N),
    top-K mask (C, N) (ties to the lower arm number), indexable (C, N)."""
    arms = jnp.arange(rewards.shape[1])

    def one(r, p):
        if r.shape[-1] == 2:  # the closed form (`two_state_tables`): the solver's indices, O(N) with no solve
            tables = two_state_tables(p, discount)
            return two_state_indices(tables.indices, r)[arms, states], tables.indexable.all(axis=-1)
        result = whittle(p, r, discount)
        return result.indices[arms, states], result.indexable

    if per_draw:
        scores, indexable = jax.vmap(one)(rewards, transitions)
    else:
        scores, indexable = jax.vmap(lambda r: one(r, transitions))(rewards)
    return scores, top_k_mask(scores, budget), indexable
