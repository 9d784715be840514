"""Log-likelihood of expert actions under the soft Whittle-index policy, and its NumPyro factor.

At each step the expert pulls arm ``i`` with probability ``soft_topk(W[i, s_i] for all i)``: the
Whittle index of every arm in its current state, passed through the soft top-k with an explicit
temperature (the expert's rationality, in reward units).  Two observation models:

* ``"bernoulli"`` — the seed's Eq. 7: arms independent given the step, every step included.
* ``"exact_k"`` — the observed set of exactly ``K`` pulled arms, ``P(A) ∝ exp(sum_{i in A} W_i / t)``.

Transition terms of Eq. 7 do not depend on the rewards when the transitions are known, so they
are left out: the value is the log-likelihood up to a reward-independent constant.

Partial reviews
---------------
Trajectories may carry a mask of the decisions the experts reviewed (`Trajectories.observed`; the
others are unknown, not "not pulled").  The soft top-k at a step still runs over every arm (the
unreviewed arms compete for the K calls all the same), and:

* ``"bernoulli"`` sums the terms of the reviewed decisions only: with arms independent given the
  step, leaving a decision out is exactly marginalising its unknown action.
* ``"exact_k"``: a step reviewed in full is the probability of its K-subset.  A partly reviewed step
  is the K-subset law's exact marginal over the unreviewed arms: with ``A`` the reviewed pulls (``a``
  of them), ``U`` the unreviewed arms and ``w = x / t``, ``P = exp(sum_A w) e_{K-a}(exp(w_U)) /
  e_K(exp(w))``, by the same log-space recursion as the normaliser (O(N K) a step).  Above
  ``N K = EXACT_K_RECURSION_MAX`` (where the full steps switch to their O(N) form) a partly reviewed
  step falls back to its reviewed decisions' Bernoulli terms, the soft top-k's marginals, which are the
  law's own marginals only approximately.  ``exactly_k`` (the default choice of ``"exact_k"``) asks
  that every fully reviewed step pulls exactly K and that at least one step is fully reviewed.

Unreviewed decisions contribute 0 to `decision_log_likelihood` and nothing to the sums.

Uncertain transitions
---------------------
When `ExpertData` carries a ``transition_prior`` (`bayes_rmab.core.transition_priors`; e.g. the
Dirichlet parameters of each transition row, estimated from call logs), `expert_factor` samples the
transitions from it (the deterministic site ``"transitions"`` ``(N, M, 2, M)``) and computes the
Whittle indices from each sampled value: rewards and transitions are then inferred together (the
``"joint"`` mode of `bayes_rmab.fit`).  Every model that adds the likelihood through `expert_factor`
gets this without a change.  For ``M = 2``
the indices are a closed form in the transitions (`bayes_rmab.core.whittle.two_state_tables`), so a
sampled value costs O(N) more; for ``M > 2`` the exact solver runs at every evaluation.

A draw at which some arm is not indexable has no Whittle policy: its log-likelihood is ``-inf``
(zero posterior mass, so the posterior is restricted to indexable transitions and rewards), never
NaN; samplers count such proposals as divergences, and `non_indexable_count` tells how many arms.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from bayes_rmab.core.problem import RMAB, Trajectories
from bayes_rmab.core.topk import (
    EXACT_K_RECURSION_MAX, k_subset_log_prob, log_elementary_symmetric, log_elementary_symmetric_prefixes, soft_topk,
    solve_threshold, threshold_guess, threshold_tolerance, topk_threshold,
)
from bayes_rmab.core.transition_priors import as_transition_prior
from bayes_rmab.core.whittle import two_state_indices, two_state_tables, whittle_indices

__all__ = [
    "KINDS",
    "resolve_kind",
    "ExpertData",
    "expert_data",
    "index_scores",
    "policy_probabilities",
    "log_likelihood",
    "trajectory_log_likelihood",
    "decision_log_likelihood",
    "decision_log_likelihood_at",
    "expert_factor",
    "arm_indices",
    "with_transitions",
    "with_sampled_transitions",
    "at_drawn_transitions",
    "non_indexable_count",
]

KINDS = ("bernoulli", "exact_k")


def resolve_kind(kind: str | None, data: "ExpertData") -> str:
    """The observation model a fit uses: ``kind`` itself, or for None ``"exact_k"`` when every step of
    the trajectories pulls exactly K arms (experts who name K beneficiaries a week: the Bernoulli
    model would break their budget by design) and ``"bernoulli"`` otherwise."""
    if kind is None:
        return "exact_k" if data.exactly_k else "bernoulli"
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS} or None; got {kind!r}")
    return kind


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ExpertData:
    """What the likelihood needs, as arrays, built once per dataset by `expert_data`.

    ``budget``, ``discount`` and ``exactly_k`` are static: a jitted likelihood compiles once per
    problem, not once per call.
    """

    transitions: Array  # (N, M, 2, M)
    tables: Array | None  # (N, 2, 2) index tables when M == 2, else None
    states: Array  # (J, H, N) int8 or int32
    actions: Array  # (J, H, N) int8
    budget: int = dataclasses.field(metadata=dict(static=True))
    discount: float = dataclasses.field(metadata=dict(static=True))
    exactly_k: bool = dataclasses.field(metadata=dict(static=True))  # every fully reviewed step pulls exactly K arms
    # a prior of the transitions when they are uncertain (`bayes_rmab.core.transition_priors`;
    # `expert_factor` then samples them); None when they are taken as known
    transition_prior: object | None = None
    # (J, H, N) int8, 1 where the experts reviewed the decision; None when every decision was reviewed
    observed: Array | None = None

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(J, H, N)``."""
        return self.states.shape


def expert_data(problem: RMAB, trajectories: Trajectories, *, dtype=None, transition_prior=None) -> ExpertData:
    """Pack a problem and its expert trajectories for the jitted likelihood.

    For 2-state problems the index tables are computed here, once, so that each likelihood
    evaluation costs O(J H N) with no linear solves.  ``transition_prior`` makes the transitions
    uncertain (module docstring): a prior of `bayes_rmab.core.transition_priors`, or an array
    (N, M, 2, M), positive, of the Dirichlet parameters of each transition row; None takes
    ``problem.transitions`` as known.
    """
    trajectories.check_against(problem)
    transitions = jnp.asarray(problem.transitions, dtype=dtype)
    transition_prior = as_transition_prior(transition_prior, transitions.shape, transitions.dtype)
    tables = None
    if problem.n_states == 2:
        result = two_state_tables(transitions, problem.discount)
        bad = np.flatnonzero(~np.asarray(result.indexable).all(axis=1))
        if bad.size:
            raise ValueError(f"arms {bad[:10].tolist()} are not indexable; Whittle indices are undefined for them")
        tables = result.indices
    state_dtype = jnp.int8 if problem.n_states <= 127 else jnp.int32
    return ExpertData(
        transitions=transitions,
        tables=tables,
        states=jnp.asarray(trajectories.states, dtype=state_dtype),
        actions=jnp.asarray(trajectories.actions, dtype=jnp.int8),
        budget=problem.budget,
        discount=problem.discount,
        exactly_k=trajectories.pulls_exactly(problem.budget),
        transition_prior=transition_prior,
        observed=None if trajectories.observed is None else jnp.asarray(trajectories.observed, dtype=jnp.int8),
    )


def with_transitions(data: ExpertData, transitions: Array) -> ExpertData:
    """``data`` at other transitions (N, M, 2, M), e.g. a sampled value; 2-state index tables recomputed.

    The result has no ``transition_prior``: its transitions are the given ones.
    """
    tables = None if data.tables is None else two_state_tables(transitions, data.discount).indices
    return dataclasses.replace(data, transitions=transitions, tables=tables, transition_prior=None)


def with_sampled_transitions(data: ExpertData) -> ExpertData:
    """Inside a NumPyro model: ``data`` at transitions sampled from its ``transition_prior`` (the site
    ``"transitions"``), or unchanged when the transitions are known.  `expert_factor` calls it; a
    model that reads ``data.transitions`` itself calls it first to see the sampled rows."""
    if data.transition_prior is None:
        return data
    return with_transitions(data, data.transition_prior.sample())


def at_drawn_transitions(data: ExpertData, sites: dict) -> ExpertData:
    """``data`` at a posterior draw's transitions (its ``"transitions"`` site) when they were inferred,
    else unchanged.  sites: site name -> value of one draw."""
    if data.transition_prior is None or "transitions" not in sites:
        return data
    return with_transitions(data, sites["transitions"])


@jax.custom_vjp
def index_scores(indices: Array, states: Array) -> Array:
    """Each arm's index in its current state.  indices: (N, M), states: (..., N) -> (..., N)."""
    if indices.shape[1] > 16:
        return indices[jnp.arange(indices.shape[0]), states.astype(jnp.int32)]
    # a select per state: XLA's CPU gather took 25x longer at N = 1e6 than at 1e5
    scores = jnp.broadcast_to(indices[:, 0], states.shape)
    for state in range(1, indices.shape[1]):
        scores = jnp.where(states == state, indices[:, state], scores)
    return scores


def _index_scores_fwd(indices, states):
    return index_scores(indices, states), (states, jnp.zeros((0, indices.shape[1]), indices.dtype))  # M and dtype


def _index_scores_bwd(residuals, cotangent):
    # The transpose of the gather is a scatter-add, and a sum over the leading (J, H) axes is a
    # reduction over major dimensions; both are slow on XLA's CPU backend at N = 100,000 (a sum of a
    # (30, N) array took 35x the time of the same sum as a loop of row additions).  So: one loop
    # over the rows, each adding its cotangent into the column of its arm's state.
    states, template = residuals
    n_arms, (n_states, dtype) = states.shape[-1], (template.shape[1], template.dtype)
    rows = states.reshape(-1, n_arms)
    cotangent = cotangent.reshape(-1, n_arms).astype(dtype)
    columns = jnp.arange(n_states, dtype=rows.dtype)

    def add_row(row, total):
        return total + jnp.where(rows[row][:, None] == columns, cotangent[row][:, None], 0)

    total = jax.lax.fori_loop(0, rows.shape[0], add_row, jnp.zeros((n_arms, n_states), dtype))
    return total, np.zeros(states.shape, jax.dtypes.float0)


index_scores.defvjp(_index_scores_fwd, _index_scores_bwd)


def arm_indices(rewards: Array, data: ExpertData) -> Array:
    """Whittle indices (N, M) at ``data``'s transitions; NaN on arms that are not indexable."""
    if data.tables is not None:
        return two_state_indices(data.tables.astype(rewards.dtype), rewards)
    return whittle_indices(data.transitions.astype(rewards.dtype), rewards, data.discount)


def non_indexable_count(rewards: Array, data: ExpertData) -> Array:
    """How many arms have no Whittle index at these rewards and ``data``'s transitions (a scalar int)."""
    return jnp.sum(~jnp.all(jnp.isfinite(arm_indices(rewards, data)), axis=-1))


def _finite_indices(rewards, data):
    """(indices with NaN rows zeroed, all arms indexable): zeroed so no NaN reaches a gradient."""
    return _finite(arm_indices(rewards, data))


def _finite(indices):
    """`_finite_indices` of indices already computed."""
    finite = jnp.isfinite(indices)
    return jnp.where(finite, indices, 0), jnp.all(finite)


def policy_probabilities(rewards: Array, data: ExpertData, *, temperature) -> Array:
    """Soft Whittle policy at the observed states.  rewards: (N, M) -> (J, H, N) pull probabilities."""
    scores = index_scores(arm_indices(rewards, data), data.states)
    return soft_topk(scores, data.budget, temperature=temperature)


def _checked(rewards, data, kind, name="rewards"):
    """``rewards`` (or the arms' indices) as an array, after the checks `trajectory_log_likelihood` and
    `decision_log_likelihood` share."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}; got {kind!r}")
    rewards = jnp.asarray(rewards)
    if rewards.shape != data.transitions.shape[:2]:
        raise ValueError(f"{name} must have shape (N, M) = {data.transitions.shape[:2]}; got {rewards.shape}")
    if kind == "exact_k" and not data.exactly_k:
        raise ValueError(
            f"kind='exact_k' needs every step to pull exactly K={data.budget} arms (of a partial review: every "
            "step reviewed in full, and at least one such step); these trajectories have steps that pull fewer "
            "(use kind='bernoulli')"
        )
    return rewards


def decision_log_likelihood(
    rewards: Array, data: ExpertData, *, temperature, kind: str = "bernoulli", min_probability: float = 1e-10
) -> Array:
    """Log-likelihood of every expert decision: the terms `trajectory_log_likelihood` sums.

    rewards: (N, M) -> (J, H, N), one value per (trajectory, step, arm) under ``"bernoulli"`` (log p
    or log(1 - p) of that arm's action); (J, H), one per step, under ``"exact_k"`` (the observed
    K-subset has no per-arm terms; a partly reviewed step: the law's marginal of its reviewed decisions).  An unreviewed decision's value is 0.  Same arguments, clamping and ``-inf`` (where some
    arm is not indexable) as `trajectory_log_likelihood`, which equals this summed over every axis but
    the first.
    """
    rewards = _checked(rewards, data, kind)
    return _decision_log_likelihood(rewards, data, temperature, kind, min_probability)


def trajectory_log_likelihood(
    rewards: Array, data: ExpertData, *, temperature, kind: str = "bernoulli", min_probability: float = 1e-10
) -> Array:
    """Log-likelihood of each expert trajectory.  rewards: (N, M) -> (J,).

    Parameters
    ----------
    rewards : (N, M) array
    data : ExpertData from `expert_data`
    temperature : positive float, reward units
    kind : ``"bernoulli"`` (seed's Eq. 7) or ``"exact_k"`` (the observed K-subset)
    min_probability : probabilities are clamped to ``[min_probability, 1 - min_probability]`` before
        the log (Bernoulli model), so one contradicting action cannot send the log-likelihood to -inf.

    Where some arm is not indexable (only possible for M > 2) every trajectory's value is ``-inf``.
    The sum of `decision_log_likelihood` over steps (and arms); the Bernoulli sum has a closed-form
    gradient.
    """
    rewards = _checked(rewards, data, kind)
    return _trajectory_log_likelihood(rewards, data, temperature, kind, min_probability)


def _bound(min_probability) -> float:
    """The clamp of the probabilities as a clamp of the logit: log p = log sigmoid(z) is exact for finite z."""
    return float(np.log((1 - min_probability) / min_probability))


def decision_log_likelihood_at(
    indices: Array, data: ExpertData, *, temperature, kind: str = "bernoulli", min_probability: float = 1e-10
) -> Array:
    """`decision_log_likelihood` from the Whittle indices (N, M) at the rewards (`arm_indices`), computed
    once for several uses: the same values.  A NaN row of ``indices`` is an arm that is not indexable
    (every value ``-inf``).  indices: (N, M) -> (J, H, N) or, under ``"exact_k"``, (J, H)."""
    indices = _checked(indices, data, kind, "indices")
    return _decision_log_likelihood_at(indices, data, temperature, kind, min_probability)


@partial(jax.jit, static_argnums=(3, 4))
def _decision_log_likelihood(rewards, data, temperature, kind, min_probability):
    return _decision_values(arm_indices(rewards, data), data, temperature, kind, min_probability)


@partial(jax.jit, static_argnums=(3, 4))
def _decision_log_likelihood_at(indices, data, temperature, kind, min_probability):
    return _decision_values(indices, data, temperature, kind, min_probability)


def _decision_values(indices, data, temperature, kind, min_probability):
    """`decision_log_likelihood`'s values from the indices (N, M) at the rewards."""
    indices, indexable = _finite(indices)
    scores = index_scores(indices, data.states)  # (J, H, N)
    temperature = jnp.asarray(temperature, scores.dtype)
    if data.budget == scores.shape[-1]:
        values = jnp.zeros(scores.shape[:-1] if kind == "exact_k" else scores.shape, scores.dtype)  # all pulled: certain
    elif kind == "exact_k":
        values = k_subset_log_prob(scores, data.actions, data.budget, temperature=temperature)  # (J, H)
        if data.observed is not None:
            values = jnp.where(jnp.all(data.observed > 0, axis=-1), values,
                               _partial_k_subset(scores, data, temperature, min_probability))
    else:
        values = _bernoulli_terms(scores, data.actions, data.budget, _bound(min_probability), temperature,
                                  data.observed)[0]
    return jnp.where(indexable, values, -jnp.inf)


def _partial_k_subset(scores, data, temperature, min_probability):
    """Each step's log-probability of its reviewed decisions under the K-subset law (module docstring).
    scores: (J, H, N) -> (J, H)."""
    budget, n = data.budget, scores.shape[-1]
    reviewed = data.observed > 0
    if n * budget > EXACT_K_RECURSION_MAX:  # the fallback: the reviewed decisions' Bernoulli terms
        terms = _bernoulli_terms(scores, data.actions, budget, _bound(min_probability), temperature, data.observed)[0]
        return jnp.sum(terms, axis=-1)
    logits = scores / temperature
    pulled = reviewed & (data.actions > 0)
    log_zero = jnp.finfo(logits.dtype).min / 4  # excludes a reviewed arm from e_j(U), finite for the gradient
    unreviewed, _ = log_elementary_symmetric_prefixes(jnp.where(reviewed, log_zero, logits), budget)  # (J, H, K+1)
    need = jnp.clip(budget - jnp.sum(pulled, axis=-1), 0, budget)
    log_e_unreviewed = jnp.take_along_axis(unreviewed, need[..., None], axis=-1)[..., 0]
    return jnp.sum(jnp.where(pulled, logits, 0), axis=-1) + log_e_unreviewed - log_elementary_symmetric(logits, budget)


@partial(jax.jit, static_argnums=(3, 4))
def _trajectory_log_likelihood(rewards, data, temperature, kind, min_probability):
    if kind == "exact_k" or data.budget == data.states.shape[-1]:
        values = _decision_log_likelihood(rewards, data, temperature, kind, min_probability)
        return jnp.sum(values.reshape(values.shape[0], -1), axis=-1)
    indices, indexable = _finite_indices(rewards, data)
    scores = index_scores(indices, data.states)  # (J, H, N)
    temperature = jnp.asarray(temperature, scores.dtype)
    # the same terms, summed per step by a custom-gradient function (O(N) backward per step)
    steps = _bernoulli_step_log_likelihood(scores, data.actions, data.budget, _bound(min_probability), temperature,
                                           data.observed)
    return jnp.where(indexable, jnp.sum(steps, axis=-1), -jnp.inf)


def _bernoulli_terms(scores, actions, budget, bound, temperature, observed=None):
    """Eq. 7's term of every decision, ``log P(a_i | soft top-k)`` (0 where ``observed`` is 0), and the
    logits ``z`` behind it.  scores, actions, observed: (..., N) -> (..., N), (..., N)."""
    lam = topk_threshold(scores, budget, temperature)
    z = (scores - lam[..., None]) / temperature
    # log sigmoid of the signed logit: one transcendental pair per decision, not one per action
    terms = jax.nn.log_sigmoid(jnp.clip(jnp.where(actions > 0, z, -z), -bound, bound))
    if observed is not None:
        terms = jnp.where(observed > 0, terms, 0)
    return terms, z


# CPU blocking of the (J*H, N) rows: a block and its gradient stay in cache (2 MiB of L2 per core here)
# through every Newton iteration of the threshold instead of re-reading a (J, H, N) array that has left
# the cache; at least a few rows per block, because XLA's CPU reductions over a single long row are slow.
_CPU_BLOCK_BYTES = 2**21
_CPU_BLOCK_MIN_ROWS = 4


@partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _bernoulli_step_log_likelihood(scores, actions, budget, bound, temperature, observed=None):
    """Eq. 7 at every step: ``sum_i log P(a_i | soft top-k)`` over the reviewed decisions (all when
    ``observed`` is None).  scores, actions, observed: (..., N) -> (...,)."""
    return _bernoulli_forward(scores, actions, budget, bound, temperature, observed)[0]


def _bernoulli_forward(scores, actions, budget, bound, temperature, observed=None):
    """Value and gradient, block by block of rows.  scores: (..., N) -> (...,), ((..., N), (...,))."""
    batch, n = scores.shape[:-1], scores.shape[-1]
    rows = scores.reshape(-1, n)
    block = rows.shape[0]
    if jax.default_backend() == "cpu":
        block = min(block, max(_CPU_BLOCK_MIN_ROWS, _CPU_BLOCK_BYTES // (n * rows.dtype.itemsize)))
    values, d_scores, d_temperature = jax.lax.map(
        lambda row: _bernoulli_row(row[0], row[1], budget, bound, temperature, row[2]),
        (rows, actions.reshape(-1, n), None if observed is None else observed.reshape(-1, n)),
        batch_size=block,
    )
    values = values.reshape(batch)
    return values, (d_scores.reshape(scores.shape), d_temperature.reshape(batch), observed)


def _bernoulli_row(scores, actions, budget, bound, temperature, observed=None):
    """One row's value, d/d scores and d/d temperature in closed form.  scores: (N,).

    With ``z_i = (x_i - lam) / t`` and ``lam`` the threshold, ``dz_j/dx_i = (delta_ij - w_i / sum w) / t``
    (implicit function theorem on ``sum_i sigmoid(z_i) = K``, ``w = p (1 - p)``), so the gradient of
    ``sum_j f(z_j)`` is ``(g_i - w_i sum g / sum w) / t`` with ``g = f'(z)``: one pass, no transpose.
    """
    pulled = actions > 0
    # the solve stops on a predicted count rather than spend one more pass to check it
    lam = solve_threshold(scores, budget, temperature, threshold_guess(scores, budget, temperature),
                          threshold_tolerance(scores), predicted=True)
    # one exp per decision gives p and p (1 - p), and with one log1p the decision's term
    z = (scores - lam) / temperature
    e = jnp.exp(-jnp.abs(z))
    r = 1 / (1 + e)
    p = jnp.where(z >= 0, r, e * r)
    # log sigmoid(s) = min(s, 0) - log1p(exp(-|s|)), with s the signed logit clamped at the bound
    signed = jnp.clip(jnp.where(pulled, z, -z), -bound, bound)
    terms = jnp.minimum(signed, 0) - jnp.log1p(jnp.maximum(e, float(np.exp(-bound))))
    if observed is not None:
        terms = jnp.where(observed > 0, terms, 0)
    values = jnp.sum(terms, axis=-1)
    g = jnp.where(jnp.abs(z) < bound, pulled - p, 0)  # d log P / dz; zero where the clamp holds
    if observed is not None:
        g = jnp.where(observed > 0, g, 0)  # an unreviewed decision has no term (the threshold still sees its arm)
    w = e * r * r  # p (1 - p)
    total_w = jnp.maximum(jnp.sum(w, axis=-1, keepdims=True), jnp.finfo(scores.dtype).tiny)
    d_scores = (g - w * (jnp.sum(g, axis=-1, keepdims=True) / total_w)) / temperature
    # dz_j/dt = (sum_i w_i z_i / sum w - z_j) / t
    mean_z = jnp.sum(w * z, axis=-1, keepdims=True) / total_w
    d_temperature = jnp.sum(g * (mean_z - z), axis=-1) / temperature
    return values, d_scores, d_temperature


def _bernoulli_bwd(budget, bound, residuals, cotangent):
    d_scores, d_temperature, observed = residuals
    # actions (and the mask) are integers: their cotangent is float0 zeros
    d_actions = np.zeros(d_scores.shape, jax.dtypes.float0)
    d_observed = None if observed is None else np.zeros(d_scores.shape, jax.dtypes.float0)
    return cotangent[..., None] * d_scores, d_actions, jnp.sum(cotangent * d_temperature), d_observed


_bernoulli_step_log_likelihood.defvjp(_bernoulli_forward, _bernoulli_bwd)


def log_likelihood(rewards: Array, data: ExpertData, *, temperature, kind: str = "bernoulli", **options) -> Array:
    """Total log-likelihood of all expert trajectories (a scalar).  rewards: (N, M)."""
    return jnp.sum(trajectory_log_likelihood(rewards, data, temperature=temperature, kind=kind, **options))


def expert_factor(rewards: Array, data: ExpertData, *, temperature, kind: str = "bernoulli", name: str = "expert_actions"):
    """Add the expert-action likelihood to a NumPyro model, one factor per trajectory.

    The factor sits inside ``numpyro.plate("trajectory", J)``, so ArviZ receives a pointwise
    log-likelihood of shape (chain, draw, trajectory) and ``az.loo`` treats trajectories as
    observations.  With ``data.transition_prior`` set, the transitions are first sampled from it as
    the site ``"transitions"`` (N, M, 2, M) (`with_sampled_transitions`), and the indices follow them.
    """
    import numpyro

    data = with_sampled_transitions(data)
    per_trajectory = trajectory_log_likelihood(rewards, data, temperature=temperature, kind=kind)
    with numpyro.plate("trajectory", data.states.shape[0]):
        numpyro.factor(name, per_trajectory)
