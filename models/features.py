"""Rewards as a function of beneficiary features, able to predict beneficiaries never seen in the data.

``log increments[i, m] = intercept[m] + features[i] @ weights[:, m] + spread[m] * z[i, m]``: a log-linear
regression of each reward step on the (standardised) features, with arm-level noise.  `predict`
draws the rewards of new beneficiaries from their features: the regression part from the posterior,
the arm-level noise from its prior.

Priors: ``intercept ~ Normal(log(scale / 2), 1)``, ``weights ~ Normal(0, 0.5)`` and
``spread = max_spread * Beta(2, 2)``, ``max_spread = 0.5`` by default (``model_options={"max_spread": ...}``).
The spread is bounded, with a density that vanishes at both bounds, for the reasons given in
``hierarchical.py``: large values meet the likelihood's exponential wall in the log increments (NUTS
diverged on the demo cohort under the earlier ``HalfNormal(0.5)``), and under a flat prior MAP's
mode sits on the upper bound (see ``benchmarks/bench_nuts_geometry.py``).
"""

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

from bayes_rmab.core.likelihood import expert_factor
from bayes_rmab.core.simulate import flat_draws
from bayes_rmab.inference.modelling import rewards_from_increments, spread_prior

MAX_SPREAD = 0.5  # default upper bound of the arm-level spread of log increments

DIMS = {
    "intercept": ["increment"],
    "weights": ["feature", "increment"],
    "spread": ["increment"],
    "z": ["arm", "increment"],
    "increments": ["arm", "increment"],
    "rewards": ["arm", "state"],
}


def model(data, context):
    if context.features is None:
        raise ValueError("the features model needs a feature table, shape (N, F) (features=...)")
    n_arms, n_states = data.transitions.shape[:2]
    features = jnp.asarray(context.features)
    max_spread = context.positive_option("max_spread", MAX_SPREAD)
    with numpyro.plate("increment", n_states - 1, dim=-1):
        intercept = numpyro.sample("intercept", dist.Normal(jnp.log(context.reward_scale / 2), 1.0))
        spread = numpyro.sample("spread", spread_prior(max_spread))
        with numpyro.plate("feature", features.shape[1], dim=-2):
            weights = numpyro.sample("weights", dist.Normal(0.0, 0.5))
        with numpyro.plate("arm", n_arms, dim=-2):
            z = numpyro.sample("z", dist.Normal(0.0, 1.0))
    increments = numpyro.deterministic("increments", jnp.exp(intercept + features @ weights + spread * z))
    rewards = numpyro.deterministic("rewards", rewards_from_increments(increments))
    expert_factor(rewards, data, temperature=context.temperature, kind=context.kind)


def predict(posterior, features, rng_key):
    """Rewards of new beneficiaries.  posterior: site -> (draws, ...), features: (N_new, F) -> (draws, N_new, M)."""
    intercept, weights, spread = posterior["intercept"], posterior["weights"], posterior["spread"]
    features = jnp.asarray(features)
    noise = flat_draws(jax.random.normal, rng_key, (intercept.shape[0], features.shape[0], intercept.shape[-1]))
    log_increments = intercept[:, None, :] + jnp.einsum("nf,dfm->dnm", features, weights) + spread[:, None, :] * noise
    return rewards_from_increments(jnp.exp(log_increments))
