"""Unconstrained rewards: no order between states, kept only to show what the monotone constraint buys.

``R[i, 0] = 0`` (the shift is not identified) and ``R[i, m] ~ Normal(0, scale)`` for ``m >= 1``.

NUTS can diverge here (2 divergences in 4 x 500 draws on the seed's N = 100 problem, seed 0; see
``benchmarks/bench_nuts_geometry.py``), and no reparameterisation removes the cause: where an arm's
rewards cross (``R[i, 1] = R[i, 0]`` for two states) the Whittle index switches from one index table to
the other, so the likelihood has a kink there and, for some arms, a steep ramp just beside it (a
slope change of about 200 nats per reward unit).  ``NUTS(target_accept_prob=0.9)`` removed them on
that problem.
"""

import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

from bayes_rmab.core.likelihood import expert_factor

DIMS = {"free_rewards": ["arm", "increment"], "rewards": ["arm", "state"]}


def model(data, context):
    n_arms, n_states = data.transitions.shape[:2]
    with numpyro.plate("increment", n_states - 1, dim=-1), numpyro.plate("arm", n_arms, dim=-2):
        free = numpyro.sample("free_rewards", dist.Normal(0.0, context.reward_scale))
    rewards = numpyro.deterministic("rewards", jnp.concatenate([jnp.zeros_like(free[:, :1]), free], axis=1))
    expert_factor(rewards, data, temperature=context.temperature, kind=context.kind)


def init_values(data, context):
    """Zero rewards, exactly as the seed's Algorithm 1."""
    n_arms, n_states = data.transitions.shape[:2]
    return {"free_rewards": jnp.zeros((n_arms, n_states - 1))}
