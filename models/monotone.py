"""Monotone rewards (the default model).

Each arm's reward is anchored at ``R[i, 0] = 0`` and rises by a non-negative increment per state,
``R[i, m + 1] = R[i, m] + increments[i, m]``: more engaged is never worse, by construction.  The
anchor removes the per-arm shift that the Whittle policy cannot see, so every sampled quantity is
identified (given the temperature).

The increments are written non-centred, from standard normals ``z``: half-normal increments as
``scale * |z|`` (NUTS mixes far better near zero than on ``log(increment)``), log-normal ones as
``exp(log(scale / 2) + z)``.

Options (``context.options``): ``increment_prior``: ``"halfnormal"`` (default) or ``"lognormal"``.
"""

import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

from bayes_rmab.core.likelihood import expert_factor
from bayes_rmab.inference.modelling import rewards_from_increments

DIMS = {"z": ["arm", "increment"], "increments": ["arm", "increment"], "rewards": ["arm", "state"]}
PRIORS = ("halfnormal", "lognormal")
UNIDENTIFIED = ("z",)  # with half-normal increments scale * |z|, the sign of z is free


def increments_from_normal(z, context):
    """Standard normals (N, M-1) -> non-negative increments with the chosen prior."""
    prior = context.option("increment_prior", "halfnormal")
    if prior == "halfnormal":
        return context.reward_scale * jnp.abs(z)
    if prior == "lognormal":
        return jnp.exp(jnp.log(context.reward_scale / 2) + z)
    raise ValueError(f"increment_prior must be one of {PRIORS}; got {prior!r}")


def even_sites(context):
    """With half-normal increments the density depends on ``z`` only through ``|z|``: an arm whose data
    push its increment to zero has its mode on the kink ``z = 0``, which MAP then recognises."""
    return ("z",) if context.option("increment_prior", "halfnormal") == "halfnormal" else ()


def model(data, context):
    n_arms, n_states = data.transitions.shape[:2]
    with numpyro.plate("increment", n_states - 1, dim=-1), numpyro.plate("arm", n_arms, dim=-2):
        z = numpyro.sample("z", dist.Normal(0.0, 1.0))
    increments = numpyro.deterministic("increments", increments_from_normal(z, context))
    rewards = numpyro.deterministic("rewards", rewards_from_increments(increments))
    expert_factor(rewards, data, temperature=context.temperature, kind=context.kind)


def init_values(data, context):
    """Where MAP starts: near zero rewards, as the seed's Algorithm 1, at increments of 10% of the scale."""
    n_arms, n_states = data.transitions.shape[:2]
    start = 0.1 if context.option("increment_prior", "halfnormal") == "halfnormal" else jnp.log(0.2)
    return {"z": jnp.full((n_arms, n_states - 1), start)}
