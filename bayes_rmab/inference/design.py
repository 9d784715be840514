"""Which decisions to ask the experts about next: queries ranked by what their answers would teach.

A *query* is one decision the experts could review: would they call beneficiary ``i`` in the logged
week ``(j, h)``, at the logged states?  Every posterior draw ``d`` predicts the answer's probability
``p[d, q]`` (the soft Whittle policy's call probability, `call_probabilities`: the pointwise
log-likelihood of a "called" answer, `bayes_rmab.core.likelihood.decision_log_likelihood`).  With the
draws weighted by ``w`` (uniform: the posterior itself), three scores per query (`query_scores`):

* ``information``: the mutual information between the yes/no answer and the parameters,
  ``H(sum_d w_d p_dq) - sum_d w_d H(p_dq)`` (nats; ``H`` the binary entropy): the entropy of the mean
  predicted call probability minus the mean entropy.  High where the draws disagree about the answer,
  not where each draw is itself unsure (Lopes, Melo and Montesano 2009 query the states whose action
  the posterior is least sure of; this is the Bayesian experimental-design form of that idea).
* ``uncertainty``: ``H(sum_d w_d p_dq)`` alone, "least sure": the baseline the information improves on.
* ``decision``: the expected change of next week's call list, ``E_answer sum_i |P(i in top K | answer)
  - P(i in top K)|``, the draws reweighted by each answer's likelihood (no refit).  With ``c[d, i]``
  the indicator that draw ``d`` puts arm ``i`` in next week's top K, both answers move ``P`` by the same
  amount, and the expectation is ``2 sum_i |sum_d w_d (p_dq - pbar_q) c_di|``: twice the summed absolute
  weighted covariance of the answer's probability with the plan (one matrix product).
* ``group_sd``: the expected reduction of the summed posterior standard deviations of some values,
  ``sum_k [sd_w(v_k) - sum_y P(y) sd_{w(y)}(v_k)]`` with ``v`` (D, G) each draw's values (the groups'
  values, say: `group_values`) and ``w(y)`` the draws reweighted by the answer's likelihood (no refit).
  The information scores what an answer teaches about every parameter, the transitions' included;
  this scores only what it teaches about ``v``.  Standard deviations, not variances: an interval's
  width scales with the standard deviation, so the sum is (for near-normal posteriors) the expected
  narrowing of the values' intervals summed over groups, and a group counts by its width, not its
  width squared.  With ``u = v - sum_d w_d v_d`` centred, ``B_k = sum_d w_d p_d u_dk`` and ``A_k =
  sum_d w_d p_d u_dk^2``, the answers' terms are ``P(yes) sd_yes = sqrt(P(yes) A - B^2)`` and ``P(no)
  sd_no = sqrt(P(no) (Var_w(v) - A) - B^2)``: two (Q, D) x (D, G) products, no division.

`choose_queries` picks a batch greedily.  After each pick the answer is not known, so the draws'
reweighting is averaged over it by Monte Carlo: ``scenarios`` answer sequences, each drawn from the
predictive distribution of its own reweighted draws, each carrying its own weights; the next pick
maximises the score averaged over the scenarios (for the information, the mutual information of the
next answer given the earlier ones).  So a batch does not ask the same thing twice: once one answer
is in, a question whose answer it predicts is worth little.  The first pick's score is exact.  To
keep a batch cheap, the greedy search runs over the ``pool`` queries of highest first-pick score.

`choose_review_queries` is the same batch over every candidate decision of a dataset without holding
the (D, Q) call probabilities: at N = 100,000 and 26 weeks, Q is 2.6 million and D x Q (67 draws)
was 0.7 GB in float32, several times over (issue 23: the report peaked at 5.2 GiB).  Each step's
probabilities need only that step (its soft top-k threshold), so it computes them a fixed-size chunk
of steps at a time (padded: one compilation), scores the chunk's candidates and keeps only the
``pool`` best with their columns; the pool is then that of `choose_queries` and so is the greedy
batch over it.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from bayes_rmab.core.likelihood import arm_indices, decision_log_likelihood_at, index_scores, with_transitions
from bayes_rmab.core.topk import EXACT_K_RECURSION_MAX, log_elementary_symmetric, top_k_mask

__all__ = ["OBJECTIVES", "QueryScores", "Design", "call_probabilities", "next_week_top_k", "group_values",
           "query_scores", "choose_queries", "choose_review_queries"]

OBJECTIVES = ("information", "decision", "uncertainty", "random", "group_sd")
_CLAMP = 1e-10  # the likelihood's own clamp of probabilities


class QueryScores(NamedTuple):
    """Each query's scores under one weighting of the draws.  All (Q,)."""

    information: Array  # mutual information of the answer and the parameters, nats
    uncertainty: Array  # entropy of the mean predicted call probability, nats
    decision: Array  # expected summed absolute change of next week's P(in top K)
    call_probability: Array  # mean predicted probability that the experts answer "called"
    group_sd: Array  # expected reduction of the summed standard deviations of the values (0 without values)


class Design(NamedTuple):
    """A batch of queries in the order picked, with each one's scores at the moment it was picked
    (averaged over the answer scenarios of the earlier picks).  All (B,)."""

    queries: np.ndarray  # int, positions in the candidate axis Q
    information: np.ndarray
    uncertainty: np.ndarray
    decision: np.ndarray
    call_probability: np.ndarray  # under the posterior itself (before any answer)
    group_sd: np.ndarray  # expected reduction of the values' summed standard deviations (0 without values)


def call_probabilities(reward_draws, data, *, temperature, transition_draws=None, kind: str = "bernoulli",
                       batch: int = 64) -> Array:
    """Every draw's probability that the experts call each arm at each observed step, alone: what one
    reviewed decision's answer is predicted to be.

    reward_draws: (D, N, M); data: `bayes_rmab.core.likelihood.ExpertData`; transition_draws: (D, N, M,
    2, M) or None (``data``'s transitions) -> (D, J, H, N).  ``kind="bernoulli"``: the soft top-k
    probability, i.e. the Bernoulli pointwise log-likelihood of "called"
    (`bayes_rmab.core.likelihood.decision_log_likelihood`) everywhere.  ``kind="exact_k"``: the K-subset
    law's inclusion probability ``d log e_K(exp(x / t)) / d (x_i / t)`` (the marginal the exact-K
    likelihood gives a single reviewed decision), by autodiff through the recursion, up to ``N K =
    EXACT_K_RECURSION_MAX``; above it the soft top-k probability, as the likelihood does.
    """
    called = _all_called(data, data.states)
    rewards = jnp.asarray(reward_draws)
    batch = int(max(1, min(batch, rewards.shape[0])))
    indices = _draw_indices(rewards, None if transition_draws is None else jnp.asarray(transition_draws), data,
                            batch=batch)
    return _call_probabilities(indices, called, jnp.asarray(temperature, rewards.dtype), batch=batch,
                               exact=_exact(kind, data))


def _all_called(data, states):
    """``data`` at ``states`` (J', H', N) with every decision a reviewed "called": what `call_probabilities`
    evaluates the likelihood of."""
    return dataclasses.replace(data, states=states, actions=jnp.ones(states.shape, jnp.int8), observed=None,
                               exactly_k=False)


def _exact(kind, data) -> bool:
    """Whether `call_probabilities` uses the K-subset law's inclusion probabilities (its docstring)."""
    n_arms = data.shape[-1]
    return bool(kind == "exact_k" and n_arms * data.budget <= EXACT_K_RECURSION_MAX and data.budget < n_arms)


@partial(jax.jit, static_argnames="batch")
def _draw_indices(rewards, transitions, data, *, batch):
    """Each draw's Whittle indices at its own transitions (``data``'s when None), in the rewards' dtype.
    rewards: (D, N, M), transitions: (D, N, M, 2, M) or None -> (D, N, M).  The transitions are cast a
    draw at a time: all of them in float64 were 0.43 GB at N = 100,000 (67 draws)."""
    def one(inputs):
        reward, transition = inputs
        at = data if transition is None else with_transitions(data, transition.astype(reward.dtype))
        return arm_indices(reward, at)

    return jax.lax.map(one, (rewards, transitions), batch_size=batch)


@partial(jax.jit, static_argnames=("batch", "exact"))
def _call_probabilities(indices, data, temperature, *, batch, exact):
    """`call_probabilities` from each draw's indices (D, N, M) -> (D, J, H, N)."""
    def one(index):
        if exact:
            logits = index_scores(index, data.states) / temperature
            return jax.grad(lambda x: jnp.sum(log_elementary_symmetric(x, data.budget)))(logits)
        return jnp.exp(decision_log_likelihood_at(index, data, temperature=temperature, kind="bernoulli"))

    return jax.lax.map(one, indices, batch_size=batch)


def next_week_top_k(reward_draws, data, current_states, *, budget: int, transition_draws=None) -> Array:
    """Whether each draw puts each arm among next week's ``budget`` calls (the plan's rule: the largest
    Whittle indices in the current states).  current_states: (N,) -> (D, N) float 0/1."""
    rewards = jnp.asarray(reward_draws)
    transitions = None if transition_draws is None else jnp.asarray(transition_draws)
    return _next_week_top_k(rewards, transitions, data, jnp.asarray(current_states, jnp.int32), budget=int(budget))


@partial(jax.jit, static_argnames="budget")
def _next_week_top_k(rewards, transitions, data, states, *, budget):
    def one(inputs):
        reward, transition = inputs
        at = data if transition is None else with_transitions(data, transition.astype(reward.dtype))  # a draw at a time
        return top_k_mask(index_scores(arm_indices(reward, at), states), budget).astype(reward.dtype)

    return jax.lax.map(one, (rewards, transitions), batch_size=min(64, rewards.shape[0]))


def group_values(reward_draws, risk_groups, *, groups=None) -> np.ndarray:
    """Each draw's value of each group: the mean over its beneficiaries of the reward of the highest
    state minus that of the lowest (the report's group value of the highest state), what the
    ``group_sd`` objective narrows.

    reward_draws: (D, N, M); risk_groups: (N,) labels; groups: the labels in the order of the columns
    (default: the sorted distinct labels) -> (D, G).
    """
    rewards = np.asarray(reward_draws)
    labels = np.asarray(risk_groups)
    if rewards.ndim != 3 or labels.shape != rewards.shape[1:2]:
        raise ValueError(f"reward_draws must be (D, N, M) and risk_groups (N,); got {rewards.shape} and {labels.shape}")
    groups = np.unique(labels) if groups is None else list(groups)
    difference = rewards[..., -1] - rewards[..., 0]  # (D, N)
    empty = [g for g in groups if not np.any(labels == g)]
    if empty:
        raise ValueError(f"group {empty[0]!r} has no beneficiary in risk_groups")
    return np.stack([difference[:, labels == g].mean(-1) for g in groups], axis=-1)


def _entropy(p):
    p = jnp.clip(p, _CLAMP, 1 - _CLAMP)
    return -(p * jnp.log(p) + (1 - p) * jnp.log1p(-p))


def query_scores(call_probability, in_top_k, log_weights=None, *, values=None) -> QueryScores:
    """The scores of every query (module docstring) under draws weighted by ``softmax(log_weights)``.

    call_probability: (D, Q); in_top_k: (D, N) 0/1 (`next_week_top_k`); log_weights: (D,) or None
    (uniform); values: (D, G) each draw's values for the ``group_sd`` score (`group_values`), or None
    (that score 0) -> `QueryScores` of (Q,) arrays.
    """
    p = jnp.asarray(call_probability)
    log_weights = jnp.zeros(p.shape[0], p.dtype) if log_weights is None else jnp.asarray(log_weights, p.dtype)
    values = _checked_values(values, p.shape[0], p.dtype)
    return _scores(p, _entropy(p), jnp.asarray(in_top_k, p.dtype), log_weights, values, with_decision=True)


def _checked_values(values, n_draws, dtype, *, needed=False) -> Array:
    """``values`` as a (D, G) array; None as (D, 0), whose ``group_sd`` score is 0 (``needed``: an error)."""
    if values is None:
        if needed:
            raise ValueError("objective 'group_sd' needs values=(D, G), each draw's values to narrow "
                             "(e.g. `group_values`)")
        return jnp.zeros((n_draws, 0), dtype)
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[0] != n_draws or (needed and values.shape[1] == 0):
        raise ValueError(f"values must have shape (D, G) with D={n_draws} draws and G >= 1; got {values.shape}")
    if not np.isfinite(values).all():
        raise ValueError("values must be finite; got NaN or infinity")
    return jnp.asarray(values, dtype)


def _group_sd(p, w, values):
    """The ``group_sd`` score (module docstring).  p: (D, Q), w: (D,) summing to 1, values: (D, G) -> (Q,)."""
    mean = w @ p  # (Q,) P(yes)
    centred = values - w @ values  # (D, G)
    variance = w @ centred**2  # (G,)
    weighted = p * w[:, None]  # (D, Q)
    first, second = weighted.T @ centred, weighted.T @ centred**2  # B, A: (Q, G)
    yes = jnp.sqrt(jnp.maximum(mean[:, None] * second - first**2, 0.0))  # P(yes) sd_yes
    no = jnp.sqrt(jnp.maximum((1 - mean[:, None]) * (variance - second) - first**2, 0.0))  # P(no) sd_no
    return jnp.sum(jnp.sqrt(variance) - yes - no, axis=-1)


def _scores(p, entropy, in_top_k, log_weights, values, *, with_decision):
    """Scores under one weighting.  p, entropy: (D, Q); in_top_k: (D, N); log_weights: (D,); values: (D, G)."""
    w = jax.nn.softmax(log_weights)
    mean = w @ p  # (Q,)
    uncertainty = _entropy(mean)
    information = jnp.maximum(uncertainty - w @ entropy, 0.0)  # >= 0 exactly; rounding can dip below
    if with_decision:
        # sum_d w_d (p_dq - mean_q) c_di for every (q, i): one (Q, D) x (D, N) product
        covariance = ((p - mean) * w[:, None]).T @ in_top_k
        decision = 2 * jnp.sum(jnp.abs(covariance), axis=-1)
    else:
        decision = jnp.zeros_like(mean)
    return QueryScores(information, uncertainty, decision, mean, _group_sd(p, w, values))


def choose_queries(call_probability, in_top_k, *, size: int, objective: str = "information", scenarios: int = 16,
                   pool: int = 512, seed: int = 0, exclude=None, values=None) -> Design:
    """A batch of ``size`` queries, picked greedily (module docstring).

    Parameters
    ----------
    call_probability : (D, Q) each draw's probability of a "called" answer to each candidate query
    in_top_k : (D, N) 0/1, each draw's next-week call list (`next_week_top_k`)
    size : queries in the batch, at most Q
    objective : ``"information"`` (mutual information), ``"decision"`` (expected change of next week's
        P(in top K)), ``"uncertainty"`` (entropy of the mean prediction only), ``"random"``, or
        ``"group_sd"`` (expected reduction of the summed standard deviations of ``values``)
    scenarios : answer sequences the reweighting after each pick is averaged over
    pool : the greedy search runs over the ``pool`` candidates of highest first-pick score (all when Q <= pool)
    seed : the scenarios' answers (and the random objective's choice)
    exclude : (Q,) bool or None, candidates never to pick (e.g. answered already).  Excluding them,
        rather than leaving them out of ``call_probability``, keeps the shapes of round after round of
        queries the same, so the greedy search compiles once; the picks are those of the candidates left.
    values : (D, G) or None, each draw's values that ``objective="group_sd"`` narrows (`group_values`: the
        groups' values); needed by that objective; with another, the picks' ``group_sd`` is still reported
    """
    p = jnp.asarray(call_probability)
    if p.ndim != 2:
        raise ValueError(f"call_probability must have shape (D, Q); got {p.shape}")
    n_candidates = p.shape[1]
    excluded = np.zeros(n_candidates, bool) if exclude is None else np.asarray(exclude)
    if excluded.shape != (n_candidates,) or excluded.dtype != bool:
        raise ValueError(f"exclude must be a bool array of shape ({n_candidates},); got {excluded.dtype} {excluded.shape}")
    top = _checked_batch(in_top_k, p.shape[0], int(n_candidates - excluded.sum()), size, objective, scenarios, p.dtype,
                         excluded=bool(excluded.any()))
    values = _checked_values(values, p.shape[0], p.dtype, needed=objective == "group_sd")
    key = jax.random.key(seed)
    pool = int(min(max(pool, size), n_candidates))
    first = _scores(p, _entropy(p), top, jnp.zeros(p.shape[0], p.dtype), values, with_decision=objective == "decision")
    score = {"information": first.information, "decision": first.decision, "uncertainty": first.uncertainty,
             "random": _random_scores(key, n_candidates) if objective == "random" else None,
             "group_sd": first.group_sd}[objective]
    # excluded candidates rank last and start the search as taken (so the pool keeps its size)
    kept = np.asarray(jax.lax.top_k(jnp.where(jnp.asarray(excluded), -jnp.inf, score), pool)[1])
    return _batch(p[:, kept], kept, np.asarray(first.call_probability)[kept], top, values, key, size=size,
                  objective=objective, scenarios=scenarios, taken=excluded[kept])


def _checked_batch(in_top_k, n_draws, n_candidates, size, objective, scenarios, dtype, *, excluded=False) -> Array:
    """The checks `choose_queries` and `choose_review_queries` share; -> in_top_k's columns that vary
    across the draws, padded (`_padded`), (D, N'): arms on which every draw agrees cannot move, the
    decision score needs only the others.  ``n_candidates``: those that may be picked (``excluded``:
    some others may not)."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}; got {objective!r}")
    top = np.asarray(in_top_k, dtype=np.float64)
    if top.ndim != 2 or top.shape[0] != n_draws:
        raise ValueError(f"in_top_k must have shape (D, N) with D={n_draws} draws; got {top.shape}")
    if not (isinstance(size, (int, np.integer)) and 1 <= size <= n_candidates):
        raise ValueError(f"size must be a whole number from 1 to the {n_candidates} candidate queries"
                         + (" not excluded" if excluded else "") + f"; got {size!r}")
    if not (isinstance(scenarios, (int, np.integer)) and scenarios >= 1):
        raise ValueError(f"scenarios must be a positive whole number; got {scenarios!r}")
    varying = top.min(0) != top.max(0)
    return jnp.asarray(_padded(top[:, varying]), dtype)


def _random_scores(key, n_candidates) -> Array:
    """The random objective's first-pick score of every candidate, (Q,): drawn once for all Q, so a
    chunked search slices the same values."""
    return jax.random.uniform(jax.random.fold_in(key, 1), (n_candidates,))


def _batch(p, kept, call_probability, top, values, key, *, size, objective, scenarios, taken=None) -> Design:
    """The greedy batch over the pool.  p: (D, P) the pool's columns, in the order of ``kept`` (P,)
    (their candidate positions, best first-pick score first); call_probability: (P,) their mean;
    values: (D, G); taken: (P,) bool, never picked (None: none)."""
    taken = jnp.zeros(p.shape[1], bool) if taken is None else jnp.asarray(taken)
    picks, scores = _greedy(p, top, values, taken, jax.random.fold_in(key, 2), size=int(size), objective=objective,
                            scenarios=int(scenarios))
    picks = np.asarray(picks)
    information, uncertainty, decision, group_sd = (np.asarray(v) for v in scores)
    return Design(kept[picks], information, uncertainty, decision, call_probability[picks], group_sd)


def choose_review_queries(reward_draws, data, candidates, in_top_k, *, temperature, size: int,
                          transition_draws=None, kind: str = "bernoulli", objective: str = "information",
                          scenarios: int = 16, pool: int = 512, seed: int = 0, chunk_elements: int = 2**23,
                          values=None) -> Design:
    """`choose_queries` over the candidate decisions of ``data``, in chunks of steps (module docstring).

    The same batch as ``choose_queries(call_probabilities(...)[:, candidates], in_top_k, ...)`` (the
    candidates in (J, H, N) order; the same pool up to rounding of the scores), holding about
    ``chunk_elements`` probabilities at a time instead of D x Q; at least one step's D x N.

    Parameters
    ----------
    reward_draws : (D, N, M)
    data : `bayes_rmab.core.likelihood.ExpertData` of the trajectories, (J, H, N)
    candidates : (J, H, N) bool, the decisions that may be asked about (at least ``size``)
    in_top_k : (D, N) 0/1, each draw's next-week call list (`next_week_top_k`)
    temperature, transition_draws, kind : as in `call_probabilities`
    size, objective, scenarios, pool, seed, values : as in `choose_queries`
    chunk_elements : probabilities per chunk (D x steps x N), at least one step

    Returns
    -------
    Design whose ``queries`` are positions in the candidate axis: ``np.flatnonzero(candidates)[queries]``
    are the decisions, flat in (J, H, N).
    """
    rewards = jnp.asarray(reward_draws)
    candidates = np.asarray(candidates, dtype=bool)
    if candidates.shape != data.shape:
        raise ValueError(f"candidates must have the trajectories' shape (J, H, N) = {data.shape}; got {candidates.shape}")
    n_draws, (n_trajectories, horizon, n_arms) = rewards.shape[0], data.shape
    n_candidates = int(candidates.sum())
    top = _checked_batch(in_top_k, n_draws, n_candidates, size, objective, scenarios, rewards.dtype)
    values = _checked_values(values, n_draws, rewards.dtype, needed=objective == "group_sd")
    key = jax.random.key(seed)
    pool = int(min(max(pool, size), n_candidates))
    batch = int(min(64, n_draws))
    # each draw's indices once, for every chunk (each chunk computed them again: 8 s of CPU at N = 100,000)
    indices = _draw_indices(rewards, None if transition_draws is None else jnp.asarray(transition_draws), data,
                            batch=batch)
    temperature = jnp.asarray(temperature, rewards.dtype)
    random = np.asarray(_random_scores(key, n_candidates)) if objective == "random" else None
    # fixed-size chunks of steps, the last padded with copies of the first step (never candidates)
    n_steps = n_trajectories * horizon
    steps = int(max(1, min(n_steps, chunk_elements // max(1, n_draws * n_arms))))
    n_chunks = -(-n_steps // steps)
    states = np.asarray(data.states).reshape(n_steps, n_arms)
    states = np.concatenate([states, np.repeat(states[:1], n_chunks * steps - n_steps, axis=0)])
    mask = np.concatenate([candidates.reshape(n_steps, n_arms), np.zeros((n_chunks * steps - n_steps, n_arms), bool)])
    cells = steps * n_arms
    block = int(max(1, min(cells, chunk_elements // max(1, n_draws * top.shape[1]))))  # the decision's (B, N') product
    options = dict(batch=batch, exact=_exact(kind, data), objective=objective,
                   keep=int(min(pool, cells)), block=block)
    best = None  # (positions, scores, columns (D, P), mean call probabilities) of the pool so far
    seen = 0  # candidates in the chunks before this one
    for chunk in range(n_chunks):
        rows = slice(chunk * steps, (chunk + 1) * steps)
        here = mask[rows].reshape(-1)
        position = seen + np.cumsum(here) - 1  # each cell's position in the candidate axis (where a candidate)
        noise = np.zeros(cells) if random is None else np.where(here, random[np.clip(position, 0, None)], 0)
        called = _all_called(data, jnp.asarray(states[rows][None]))
        where, score, columns, mean = _chunk_pool(indices, called, temperature, jnp.asarray(here),
                                                  jnp.asarray(noise, rewards.dtype), top, values, **options)
        where = np.asarray(where)
        valid = here[where]
        found = (position[where][valid], np.asarray(score)[valid], np.asarray(columns)[:, valid],
                 np.asarray(mean)[valid])
        best = found if best is None else _top(best, found, pool)
        seen += int(here.sum())
    best = _top(best, None, pool)
    return _batch(jnp.asarray(best[2]), best[0], best[3], top, values, key, size=size, objective=objective,
                  scenarios=scenarios)


def _top(best, found, pool):
    """The ``pool`` highest scores of two candidate lists (positions, scores, (D, P) columns, means),
    ties to the lower position: the order `jax.lax.top_k` gives over the whole candidate axis."""
    if found is not None:
        best = (np.concatenate([best[0], found[0]]), np.concatenate([best[1], found[1]]),
                np.concatenate([best[2], found[2]], axis=1), np.concatenate([best[3], found[3]]))
    order = np.lexsort((best[0], -best[1]))[:pool]
    return best[0][order], best[1][order], best[2][:, order], best[3][order]


@partial(jax.jit, static_argnames=("batch", "exact", "objective", "keep", "block"))
def _chunk_pool(indices, data, temperature, here, noise, top, values, *, batch, exact, objective, keep, block):
    """One chunk of steps: its ``keep`` best cells by first-pick score (non-candidates last).  indices: (D,
    N, M) each draw's (`_draw_indices`); data: the chunk at (1, S, N); here, noise: (S N,); values: (D, G)
    -> cells (keep,), scores (keep,), columns (D, keep), means (keep,)."""
    p = _call_probabilities(indices, data, temperature, batch=batch, exact=exact)
    p = p.reshape(p.shape[0], -1)  # (D, S N)
    log_weights = jnp.zeros(p.shape[0], p.dtype)  # uniform: the posterior itself, as in `choose_queries`
    first = _scores(p, _entropy(p), top, log_weights, values, with_decision=False)
    score = {"information": first.information, "uncertainty": first.uncertainty, "random": noise,
             "group_sd": first.group_sd,
             "decision": _blocked_decision(p, jax.nn.softmax(log_weights), top, block) if objective == "decision" else None}[objective]
    score = jnp.where(here, score, -jnp.inf)
    _, cells = jax.lax.top_k(score, keep)
    return cells, score[cells], p[:, cells], first.call_probability[cells]


def _blocked_decision(p, w, top, block):
    """`_scores`'s decision score, ``block`` candidates at a time: the (Q, D) x (D, N') covariance of
    a chunk whole would be Q x N'.  p: (D, Q), w: (D,), top: (D, N') -> (Q,)."""
    n_draws, n_cells = p.shape
    n_blocks = -(-n_cells // block)
    centred = (p - w @ p) * w[:, None]
    centred = jnp.pad(centred, ((0, 0), (0, n_blocks * block - n_cells))).reshape(n_draws, n_blocks, block)
    moved = jax.lax.map(lambda c: 2 * jnp.sum(jnp.abs(c.T @ top), axis=-1), jnp.moveaxis(centred, 1, 0))
    return moved.reshape(-1)[:n_cells]


def _padded(top):
    """``top`` (D, V) with zero columns added up to a power of two: a column every draw agrees on has
    no covariance with any answer, so the scores are unchanged, and the number of arms the draws
    disagree on, which changes from one posterior to the next, takes few shapes (few compilations)."""
    width = 1 << max(int(top.shape[1]) - 1, 0).bit_length()
    return np.pad(top, ((0, 0), (0, width - top.shape[1])))


@partial(jax.jit, static_argnames=("size", "objective", "scenarios"))
def _greedy(p, top, values, taken, key, *, size, objective, scenarios):
    """Greedy picks over the pool: p (D, Q), values (D, G), taken (Q,) bool (never picked) -> picks (size,),
    (information, uncertainty, decision, group_sd) (size,)."""
    n_draws, n_candidates = p.shape
    entropy = _entropy(p)
    clamped = jnp.clip(p, _CLAMP, 1 - _CLAMP)
    log_yes, log_no = jnp.log(clamped), jnp.log1p(-clamped)
    scores = jax.vmap(partial(_scores, with_decision=objective == "decision"), in_axes=(None, None, None, 0, None))

    def pick(carry, step_key):
        log_weights, taken = carry  # (S, D), (Q,)
        each = scores(p, entropy, top, log_weights, values)  # fields (S, Q)
        mean = jax.tree_util.tree_map(lambda value: value.mean(0), each)
        value = {"information": mean.information, "decision": mean.decision, "uncertainty": mean.uncertainty,
                 "random": jax.random.uniform(jax.random.fold_in(step_key, 1), (n_candidates,)),
                 "group_sd": mean.group_sd}[objective]
        query = jnp.argmax(jnp.where(taken, -jnp.inf, value))
        # the decision score of the pick itself (all S scenarios, one query): the "why" of every objective
        one = jax.vmap(partial(_scores, with_decision=True), in_axes=(None, None, None, 0, None))(
            jax.lax.dynamic_slice_in_dim(p, query, 1, axis=1), jax.lax.dynamic_slice_in_dim(entropy, query, 1, axis=1),
            top, log_weights, values)
        answers = jax.random.uniform(step_key, (scenarios,)) < each.call_probability[:, query]
        log_weights = log_weights + jnp.where(answers[:, None], log_yes[:, query], log_no[:, query])
        out = (query, mean.information[query], mean.uncertainty[query], one.decision.mean(), mean.group_sd[query])
        return (log_weights, taken.at[query].set(True)), out

    start = (jnp.zeros((scenarios, n_draws), p.dtype), taken)
    _, (picks, *scores) = jax.lax.scan(pick, start, jax.random.split(key, size))
    return picks, tuple(scores)
