"""Uncertain transitions: the kinds of prior a fit can put on the transition rows, behind one interface.

`ExpertData.transition_prior` is None (the transitions are taken as known) or a *transition prior*: a
pytree (a NamedTuple of arrays, so it passes through ``jit``) of one of the kinds in `PRIOR_KINDS`.
Everything outside this module reaches a prior only through the functions below, so a new kind is
one class here and one entry in `PRIOR_KINDS`.  A kind provides

``from_dataset(dataset)`` (classmethod)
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
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = ["DirichletRows", "PRIOR_KINDS", "prior_for_mode", "as_transition_prior", "start_values", "arm_sites", "prior_sites",
           "site_dims"]


class DirichletRows(NamedTuple):
    """Every row ``[i, s, a, :]`` Dirichlet with its own parameters: the call logs' posterior of the
    rows (the ``"joint"`` mode of `bayes_rmab.fit`).

    The latent site is ``"transitions_unconstrained"`` (N, M, 2, M-1), the rows' stick-breaking
    coordinates, with the Dirichlet density and the transform's Jacobian as the factor
    ``"transitions_prior"``.  NUTS and VI see exactly the density they would for a Dirichlet sample
    site (they work in these coordinates anyway), and MAP (`AutoDelta`, a mode in the sampled
    coordinates) finds an interior mode: in stick-breaking coordinates a Dirichlet's mode is its mean,
    while in the simplex a row with a parameter below 1 has its mode on the boundary, where an
    optimiser never arrives.
    """

    concentration: Array  # (N, M, 2, M), positive and finite

    arm_sites = ("transitions_unconstrained",)
    prior_sites = ("transitions_prior",)
    dims = {"transitions_unconstrained": ["arm", "state", "action", "next_state_free"]}

    @classmethod
    def from_dataset(cls, dataset) -> "DirichletRows":
        if dataset.transition_concentration is None:
            raise ValueError(
                "transition_mode='joint' needs the Dirichlet posterior of the transitions "
                "(RMABDataset.transition_concentration, recorded by 'bayes-rmab ingest' and logs_to_dataset); "
                "this dataset has none, so its transitions can only be taken as known (transition_mode='fixed')"
            )
        return cls(dataset.transition_concentration)

    def prepared(self, shape, dtype) -> "DirichletRows":
        concentration = np.asarray(self.concentration, dtype=np.float64)
        if concentration.shape != tuple(shape):
            raise ValueError(
                f"transition_prior must have the shape of the transitions (N, M, 2, M) = {tuple(shape)}; "
                f"got {concentration.shape}"
            )
        bad = np.argwhere(~(concentration > 0) | ~np.isfinite(concentration))
        if bad.size:
            arm, state, action, next_state = bad[0]
            raise ValueError(
                f"transition_prior[{arm}, {state}, {action}, {next_state}] = "
                f"{concentration[arm, state, action, next_state]:g}: Dirichlet parameters must be "
                f"positive and finite ({len(bad)} entries like this)"
            )
        return DirichletRows(jnp.asarray(concentration, dtype=dtype))

    def sample(self, name: str = "transitions") -> Array:
        """The rows in a NumPyro model.  -> (N, M, 2, M)"""
        import numpyro
        import numpyro.distributions as dist
        from numpyro.distributions import constraints

        to_simplex = dist.biject_to(constraints.simplex)
        shape = self.concentration.shape[:-1] + (self.concentration.shape[-1] - 1,)
        unconstrained = numpyro.sample(f"{name}_unconstrained", dist.ImproperUniform(constraints.real_vector, (), shape))
        rows = to_simplex(unconstrained)
        log_density = dist.Dirichlet(self.concentration).log_prob(rows) + to_simplex.log_abs_det_jacobian(unconstrained, rows)
        numpyro.factor(f"{name}_prior", jnp.sum(log_density))
        return numpyro.deterministic(name, rows)

    def start_values(self) -> dict:
        """The rows' posterior means (the mode in the sampled coordinates)."""
        import numpyro.distributions as dist

        mean = self.concentration / jnp.sum(self.concentration, axis=-1, keepdims=True)
        return {"transitions_unconstrained": dist.biject_to(dist.constraints.simplex).inv(mean)}


# fit(transition_mode=...) -> the kind of prior that mode samples
PRIOR_KINDS = {"joint": DirichletRows}


def prior_for_mode(mode, dataset):
    """The transition prior a fit in ``mode`` samples (None: the transitions are taken as known)."""
    return PRIOR_KINDS[mode].from_dataset(dataset) if mode in PRIOR_KINDS else None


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
