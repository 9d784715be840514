"""Uncertain transitions: the kinds of prior a fit can put on the transition rows, behind one interface.

`ExpertData.transition_prior` is None (the transitions are taken as known) or a *transition prior*: a
pytree (a frozen dataclass of arrays, its structural options static, so it passes through ``jit``) of
one of the kinds in `PRIOR_KINDS`.  Everything outside this module reaches a prior only through the
functions below, so a new kind is one class here and one entry in `PRIOR_KINDS`.  A kind provides

``from_dataset(dataset, *, calls_help)`` (classmethod)
    the prior a dataset records (e.g. the call logs' counts), or a ``ValueError`` saying what it lacks
``prepared(shape, dtype)``
    the prior checked against the transitions' shape (N, M, 2, M), its arrays as ``dtype`` (`expert_data`)
``sample()``
    inside a NumPyro model: its latent sites and prior terms (factors), and the rows (N, M, 2, M) as
    the deterministic site ``"transitions"`` (every kind names its rows so: the posterior, the
    predictive simulations and the plans read them there); returns the rows
``start_values()``
    site -> value where MAP and VI start (the values ``init_to_value`` takes)
``arm_sites``
    the latent sites whose leading axis is the arm axis (VI's per-arm blocks)
``prior_sites``
    the factor sites of its prior terms (not the experts' likelihood: ArviZ's log-likelihood leaves them out)
``dims``
    site -> ArviZ dimension names of its sites (``"arm"``, ``"state"``, ``"action"``, ``"group"``, ...)

`expert_factor` (`bayes_rmab.core.likelihood`) calls `sample`; `fit` calls the rest.

The kinds
---------
`HierarchicalRows` (``transition_mode="hierarchical"``, the default for call logs)
    The group rows and how far arms differ from them are latent, sampled with the rewards, and the
    logs' counts enter as their likelihood.  On the logit scale, state 0 the reference::

        logits[i, s]   = group_logits[g(i), s] + passive_spread[g(i), s] * passive_z[i, s]
        P[i, s, 0, :]  = softmax([0, logits[i, s]])

    every arm partially pooled toward its group's row, non-centred (NUTS).  With ``calls_help`` (the
    default) a call moves a share ``lam`` of the beneficiaries one state up from where they would have
    gone without it::

        lam[i, s]      = sigmoid(group_share[g(i), s] + call_spread[g(i), s] * call_z[i, s])
        P[i, s, 1, :]  = (1 - lam) P[i, s, 0, :] + lam shift_up(P[i, s, 0, :])

    so a call never lowers the chance of reaching any state at least as engaged (first-order
    stochastic dominance); for ``M = 2``, ``P(s -> 1 | call) = p + lam (1 - p)``: the passive row plus
    a share of the gap.  Without it the call rows are pooled like the passive ones.  Priors:
    ``group_logits ~ Normal(0, 2)``, ``group_share ~ Normal(-1.5, 1.5)`` (a share of 0.18 at the median,
    0.02-0.74 in 90% of the prior), spreads ``SPREAD_BOUND * Beta(2, 2)`` (mean 0.5 on the logit scale;
    the density vanishes at both ends, so MAP's mode is interior, as for the reward models' spreads).
`DirichletRows` (``transition_mode="joint"``, empirical Bayes)
    Every row Dirichlet with the logs' posterior parameters, each risk group's row and the pooling
    strength plugged in as if known (``ingest``).  With ``calls_help`` the passive rows keep their
    Dirichlet and each call row is written in the moved-up form above, ``lam ~ Uniform(0, 1)``, its
    Dirichlet density the logs' evidence about it.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = ["DirichletRows", "HierarchicalRows", "PRIOR_KINDS", "SPREAD_BOUND", "prior_for_mode", "as_transition_prior",
           "start_values", "arm_sites", "prior_sites", "site_dims", "moved_up", "spread_prior"]

SPREAD_BOUND = 1.0  # upper bound of the arms' spread around their group's logits
_GROUP_LOGIT_SCALE = 2.0
_SHARE_LOCATION, _SHARE_SCALE = -1.5, 1.5
_START_SHARE = 0.1  # where MAP and VI start every call share


def moved_up(rows: Array, share: Array) -> Array:
    """``(1 - share) rows + share shift_up(rows)``: a share of the mass moved one state up (the top
    state keeps its own).  rows: (..., M), share: (...,) in [0, 1] -> (..., M)."""
    shifted = jnp.concatenate([jnp.zeros_like(rows[..., :1]), rows[..., :-2], rows[..., -2:].sum(-1, keepdims=True)],
                              axis=-1)
    return (1 - share[..., None]) * rows + share[..., None] * shifted


def spread_prior(max_spread):
    """``max_spread * Beta(2, 2)``: mean ``max_spread / 2``, density ``6 x (1 - x) / max_spread``, ``x = spread / max_spread``.

    For a spread around a shared level (the reward models' log increments, the transition rows'
    logits): bounded, and with a density that vanishes at both bounds, so MAP's mode is interior
    (``models/hierarchical.py`` says why)."""
    import numpyro.distributions as dist

    scale = dist.transforms.AffineTransform(0.0, float(max_spread), domain=dist.constraints.unit_interval)
    return dist.TransformedDistribution(dist.Beta(2.0, 2.0), scale)


def _static(default=None):
    return dataclasses.field(default=default, metadata=dict(static=True))


def _check_shape(name, value, shape):
    if value.shape != tuple(shape):
        raise ValueError(f"{name} must have the shape of the transitions (N, M, 2, M) = {tuple(shape)}; got {value.shape}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DirichletRows:
    """Every row ``[i, s, a, :]`` Dirichlet with its own parameters: the call logs' posterior of the
    rows (the ``"joint"`` mode of `bayes_rmab.fit`, empirical Bayes).

    The latent site is ``"transitions_unconstrained"`` (N, M, A, M-1), the rows' stick-breaking
    coordinates (A = 2, or 1 with ``calls_help``: the passive rows), with the Dirichlet density and the
    transform's Jacobian as the factor ``"transitions_prior"`` (one term per arm).  NUTS and VI see
    exactly the density they would for a Dirichlet sample site (they work in these coordinates
    anyway), and MAP (`AutoDelta`, a mode in the sampled coordinates) finds an interior mode: in
    stick-breaking coordinates a Dirichlet's mode is its mean, while in the simplex a row with a
    parameter below 1 has its mode on the boundary, where an optimiser never arrives.  With
    ``calls_help`` the call rows are the passive ones moved up by ``"transitions_call_share"`` (N, M)
    (module docstring).
    """

    concentration: Array  # (N, M, 2, M), positive and finite
    calls_help: bool = _static(False)

    arm_sites = property(lambda self: ("transitions_unconstrained",) + (("transitions_call_share",) if self.calls_help else ()))
    prior_sites = ("transitions_prior",)
    dims = property(lambda self: {"transitions_unconstrained": ["arm", "state", "sampled_action", "next_state_free"],
                                  **({"transitions_call_share": ["arm", "state"]} if self.calls_help else {})})

    @classmethod
    def from_dataset(cls, dataset, *, calls_help: bool = False) -> "DirichletRows":
        if dataset.transition_concentration is None:
            raise ValueError(
                "transition_mode='joint' needs the Dirichlet posterior of the transitions "
                "(RMABDataset.transition_concentration, recorded by 'bayes-rmab ingest' and logs_to_dataset); "
                "this dataset has none, so its transitions can only be taken as known (transition_mode='fixed')"
            )
        return cls(dataset.transition_concentration, calls_help=bool(calls_help))

    def prepared(self, shape, dtype) -> "DirichletRows":
        concentration = np.asarray(self.concentration, dtype=np.float64)
        _check_shape("transition_prior", concentration, shape)
        bad = np.argwhere(~(concentration > 0) | ~np.isfinite(concentration))
        if bad.size:
            arm, state, action, next_state = bad[0]
            raise ValueError(
                f"transition_prior[{arm}, {state}, {action}, {next_state}] = "
                f"{concentration[arm, state, action, next_state]:g}: Dirichlet parameters must be "
                f"positive and finite ({len(bad)} entries like this)"
            )
        return dataclasses.replace(self, concentration=jnp.asarray(concentration, dtype=dtype))

    def _sampled(self):
        """The Dirichlet parameters of the rows sampled in stick-breaking coordinates (all, or the passive ones)."""
        return self.concentration[:, :, :1] if self.calls_help else self.concentration

    def sample(self, name: str = "transitions") -> Array:
        """The rows in a NumPyro model.  -> (N, M, 2, M)"""
        import numpyro
        import numpyro.distributions as dist
        from numpyro.distributions import constraints

        to_simplex = dist.biject_to(constraints.simplex)
        alpha = self._sampled()
        shape = alpha.shape[:-1] + (alpha.shape[-1] - 1,)
        unconstrained = numpyro.sample(f"{name}_unconstrained", dist.ImproperUniform(constraints.real_vector, (), shape))
        rows = to_simplex(unconstrained)
        log_density = dist.Dirichlet(alpha).log_prob(rows) + to_simplex.log_abs_det_jacobian(unconstrained, rows)
        if self.calls_help:
            n_arms, m = alpha.shape[:2]
            share = numpyro.sample(f"{name}_call_share", dist.Uniform(0.0, 1.0).expand((n_arms, m)).to_event(1))
            call = moved_up(rows[:, :, 0], share)
            rows = jnp.stack([rows[:, :, 0], call], axis=2)
            log_density = log_density[:, :, 0] + dist.Dirichlet(self.concentration[:, :, 1]).log_prob(call)
        numpyro.factor(f"{name}_prior", jnp.sum(log_density.reshape(log_density.shape[0], -1), axis=-1))  # (N,)
        return numpyro.deterministic(name, rows)

    def start_values(self) -> dict:
        """The rows' posterior means (the mode in the sampled coordinates); call shares of a tenth."""
        import numpyro.distributions as dist

        alpha = self._sampled()
        mean = alpha / jnp.sum(alpha, axis=-1, keepdims=True)
        values = {"transitions_unconstrained": dist.biject_to(dist.constraints.simplex).inv(mean)}
        if self.calls_help:
            values["transitions_call_share"] = jnp.full(alpha.shape[:2], _START_SHARE, alpha.dtype)
        return values


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HierarchicalRows:
    """Rows pooled within risk groups, the group rows latent, the logs' counts their likelihood (the
    ``"hierarchical"`` mode of `bayes_rmab.fit`; module docstring).

    counts: (N, M, 2, M) observed transitions per arm; groups: (N,) int codes 0..G-1 (one group
    when the dataset has none).
    """

    counts: Array
    groups: Array
    n_groups: int = _static(1)
    calls_help: bool = _static(True)

    prior_sites = ("transitions_logs",)

    @property
    def arm_sites(self) -> tuple:
        return ("transitions_passive_z", "transitions_call_z")

    @property
    def dims(self) -> dict:
        call = ["arm", "state"] if self.calls_help else ["arm", "state", "next_state_free"]
        dims = {
            "transitions_group_logits": ["group", "state", "next_state_free"],
            "transitions_passive_spread": ["group", "state"],
            "transitions_call_spread": ["group", "state"],
            "transitions_passive_z": ["arm", "state", "next_state_free"],
            "transitions_call_z": call,
        }
        if self.calls_help:
            dims["transitions_group_share"] = ["group", "state"]
        else:
            dims["transitions_call_group_logits"] = ["group", "state", "next_state_free"]
        return dims

    @classmethod
    def from_dataset(cls, dataset, *, calls_help: bool = True) -> "HierarchicalRows":
        if dataset.transition_counts is None:
            raise ValueError(
                "transition_mode='hierarchical' needs the call logs' transition counts (RMABDataset.transition_counts, "
                "recorded by 'bayes-rmab ingest' and logs_to_dataset); this dataset has none, so its transitions can "
                "only be taken as known (transition_mode='fixed')"
            )
        from bayes_rmab.core.data import group_order

        n_arms = dataset.problem.n_arms
        if dataset.risk_groups is None:
            codes, n_groups = np.zeros(n_arms, np.int32), 1
        else:
            labels = np.asarray(dataset.risk_groups).astype(str)
            order = group_order(labels)
            codes = np.asarray([order.index(label) for label in labels], np.int32)
            n_groups = len(order)
        return cls(dataset.transition_counts, codes, n_groups=n_groups, calls_help=bool(calls_help))

    def prepared(self, shape, dtype) -> "HierarchicalRows":
        counts = np.asarray(self.counts, dtype=np.float64)
        _check_shape("transition counts", counts, shape)
        bad = np.argwhere(~(counts >= 0) | ~np.isfinite(counts))
        if bad.size:
            arm, state, action, next_state = bad[0]
            raise ValueError(f"transition counts[{arm}, {state}, {action}, {next_state}] = "
                             f"{counts[arm, state, action, next_state]:g}: counts must be non-negative and finite")
        groups = np.asarray(self.groups)
        if groups.shape != shape[:1] or groups.min() < 0 or groups.max() >= self.n_groups:
            raise ValueError(f"groups must be (N,) = ({shape[0]},) codes in 0..{self.n_groups - 1}; got shape {groups.shape}")
        return dataclasses.replace(self, counts=jnp.asarray(counts, dtype=dtype), groups=jnp.asarray(groups, jnp.int32))

    def sample(self, name: str = "transitions") -> Array:
        """The rows in a NumPyro model.  -> (N, M, 2, M)"""
        import numpyro
        import numpyro.distributions as dist

        n_arms, m = self.counts.shape[:2]
        g, groups, free = self.n_groups, self.groups, m - 1
        spread = spread_prior(SPREAD_BOUND)
        group_shape = (g, m)
        passive_spread = numpyro.sample(f"{name}_passive_spread", spread.expand(group_shape).to_event(2))
        call_spread = numpyro.sample(f"{name}_call_spread", spread.expand(group_shape).to_event(2))
        group_logits = numpyro.sample(f"{name}_group_logits",
                                      dist.Normal(0.0, _GROUP_LOGIT_SCALE).expand((g, m, free)).to_event(3))
        # per-arm sites keep the arm axis as their batch: one log-density term per arm
        passive_z = numpyro.sample(f"{name}_passive_z", dist.Normal(0.0, 1.0).expand((n_arms, m, free)).to_event(2))
        # each arm's group values by a one-hot product: XLA's CPU gather (and its scatter-add gradient) is slow
        member = jax.nn.one_hot(groups, g, dtype=passive_z.dtype)  # (N, G)
        of_group = lambda values: jnp.tensordot(member, values, axes=1)  # noqa: E731  (G, ...) -> (N, ...)
        passive = _softmax_rows(of_group(group_logits) + of_group(passive_spread)[..., None] * passive_z)
        if self.calls_help:
            group_share = numpyro.sample(f"{name}_group_share",
                                         dist.Normal(_SHARE_LOCATION, _SHARE_SCALE).expand(group_shape).to_event(2))
            call_z = numpyro.sample(f"{name}_call_z", dist.Normal(0.0, 1.0).expand((n_arms, m)).to_event(1))
            call = moved_up(passive, jax.nn.sigmoid(of_group(group_share) + of_group(call_spread) * call_z))
        else:
            call_logits = numpyro.sample(f"{name}_call_group_logits",
                                         dist.Normal(0.0, _GROUP_LOGIT_SCALE).expand((g, m, free)).to_event(3))
            call_z = numpyro.sample(f"{name}_call_z", dist.Normal(0.0, 1.0).expand((n_arms, m, free)).to_event(2))
            call = _softmax_rows(of_group(call_logits) + of_group(call_spread)[..., None] * call_z)
        rows = jnp.stack([passive, call], axis=2)  # (N, M, 2, M)
        # the logs: every row's counts multinomial (the coefficient does not depend on the rows), one term per arm
        log_rows = jnp.log(jnp.maximum(rows, jnp.finfo(rows.dtype).tiny))
        numpyro.factor(f"{name}_logs", jnp.sum((self.counts * log_rows).reshape(n_arms, -1), axis=-1))
        return numpyro.deterministic(name, rows)

    def start_values(self) -> dict:
        """Every arm at its group's smoothed frequencies, the spreads at their prior mean, call shares of a tenth."""
        counts, groups = self.counts, self.groups
        n_arms, m = counts.shape[:2]
        group_counts = jax.ops.segment_sum(counts, groups, num_segments=self.n_groups)  # (G, M, 2, M)
        frequencies = (group_counts + 0.5) / (jnp.sum(group_counts, -1, keepdims=True) + 0.5 * m)
        log_odds = jnp.log(frequencies[..., 1:]) - jnp.log(frequencies[..., :1])  # (G, M, 2, M-1)
        half = jnp.full((self.n_groups, m), 0.5 * SPREAD_BOUND, counts.dtype)
        values = {
            "transitions_group_logits": log_odds[:, :, 0],
            "transitions_passive_spread": half,
            "transitions_call_spread": half,
            "transitions_passive_z": jnp.zeros((n_arms, m, m - 1), counts.dtype),
        }
        if self.calls_help:
            values["transitions_group_share"] = jnp.full((self.n_groups, m), math.log(_START_SHARE / (1 - _START_SHARE)),
                                                         counts.dtype)
            values["transitions_call_z"] = jnp.zeros((n_arms, m), counts.dtype)
        else:
            values["transitions_call_group_logits"] = log_odds[:, :, 1]
            values["transitions_call_z"] = jnp.zeros((n_arms, m, m - 1), counts.dtype)
        return values


def _softmax_rows(logits: Array) -> Array:
    """Logits of next states 1..M-1 against state 0, (..., M-1) -> rows (..., M)."""
    return jax.nn.softmax(jnp.concatenate([jnp.zeros_like(logits[..., :1]), logits], axis=-1), axis=-1)


# fit(transition_mode=...) -> the kind of prior that mode samples
PRIOR_KINDS = {"hierarchical": HierarchicalRows, "joint": DirichletRows}


def prior_for_mode(mode, dataset, *, calls_help: bool = False):
    """The transition prior a fit in ``mode`` samples (None: the transitions are taken as known)."""
    return PRIOR_KINDS[mode].from_dataset(dataset, calls_help=calls_help) if mode in PRIOR_KINDS else None


def as_transition_prior(prior, shape, dtype):
    """A transition prior for `ExpertData`, checked (``prepared``): None, a prior of one of `PRIOR_KINDS`,
    or an array of Dirichlet parameters of the transitions' ``shape`` (N, M, 2, M), taken as `DirichletRows`."""
    if prior is None:
        return None
    if not isinstance(prior, tuple(PRIOR_KINDS.values())):
        prior = DirichletRows(prior)
    return prior.prepared(shape, dtype)


def start_values(prior) -> dict:
    """Where MAP and VI start the prior's sites (none without a prior)."""
    return {} if prior is None else prior.start_values()


def arm_sites(prior) -> tuple:
    """The prior's latent sites with a leading arm axis."""
    return () if prior is None else tuple(prior.arm_sites)


def prior_sites(prior) -> tuple:
    """The factor sites of the prior's own terms."""
    return () if prior is None else tuple(prior.prior_sites)


def site_dims(prior) -> dict:
    """ArviZ dims of the prior's sites; the rows themselves are always (arm, state, action, next_state)."""
    dims = {"transitions": ["arm", "state", "action", "next_state"]}
    return dims if prior is None else {**dims, **prior.dims}
