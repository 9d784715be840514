"""Arms pooled within risk groups.

Each risk group ``g`` has a typical log-increment ``mu[g, m]`` and a spread ``sigma[g, m]``; an arm's
increments are log-normal around its group's, written non-centred for NUTS:
``increments[i, m] = exp(mu[g(i), m] + sigma[g(i), m] * z[i, m])``, ``z ~ Normal(0, 1)``.  When arms of
a group share their rewards and trajectories are few, the group borrows strength across its arms.
Needs ``groups`` (one risk-group label per arm).

Priors: ``mu ~ Normal(log(scale / 2), 1)`` and ``sigma = max_spread * Beta(2, 2)``, ``max_spread = 0.5``
by default (``model_options={"max_spread": ...}``): within a group, arms' increments differ by up to
a factor of about ``exp(2 max_spread)`` (two prior standard deviations of ``z``).

Why a bounded spread.  Under the earlier ``sigma ~ HalfNormal(0.5)`` NUTS diverged on the demo
cohort (59 divergences over seeds 0-4).  Not in a funnel at ``sigma -> 0``: with ``z`` non-centred,
``z`` is simply free there.  The divergent directions are large ``sigma``: it scales every arm's
deviation at once, and the likelihood falls exponentially in an arm's log increment once its index
passes the top-k threshold, so the posterior meets a wall that steepens as ``sigma`` grows (a fit
that learned ``sigma`` with ``mu`` fixed still diverged; one that learned ``mu`` with ``sigma``
fixed did not).  The data hardly identify ``sigma`` (one expert trajectory per arm: its posterior
was its prior), so a prior that excludes the wall costs little.

Why a density that vanishes at both bounds (``Beta(2, 2)``, not ``Uniform``).  MAP maximises the joint
density of ``(mu, sigma, z)``; holding the arms' deviations ``u = sigma z`` fixed, the ``z`` term
``-|u|^2 / (2 sigma^2)`` grows with ``sigma`` without end, so under a flat prior the mode sits on
the upper bound and the optimiser's unconstrained coordinate runs to infinity (MAP never converged on
the demo).  ``log x + log(1 - x)`` (``x = sigma / max_spread``) falls to minus infinity at both ends,
so the mode is interior; for NUTS the unconstrained coordinate ``logit(x)`` has tails ``exp(-2|y|)``
instead of the flat prior's ``exp(-|y|)``.  ``benchmarks/bench_nuts_geometry.py`` and
``benchmarks/bench_map_convergence.py`` measure both.
"""

import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

from bayes_rmab.core.likelihood import expert_factor
from bayes_rmab.inference.modelling import rewards_from_increments, spread_prior

MAX_SPREAD = 0.5  # default upper bound of the within-group spread of log increments

DIMS = {
    "group_log_increment": ["group", "increment"],
    "group_spread": ["group", "increment"],
    "z": ["arm", "increment"],
    "increments": ["arm", "increment"],
    "rewards": ["arm", "state"],
}


def model(data, context):
    if context.groups is None:
        raise ValueError("the hierarchical model needs a risk group for every arm (groups=...)")
    n_arms, n_states = data.transitions.shape[:2]
    max_spread = context.positive_option("max_spread", MAX_SPREAD)
    with numpyro.plate("increment", n_states - 1, dim=-1):
        with numpyro.plate("group", context.n_groups, dim=-2):
            mu = numpyro.sample("group_log_increment", dist.Normal(jnp.log(context.reward_scale / 2), 1.0))
            sigma = numpyro.sample("group_spread", spread_prior(max_spread))
        with numpyro.plate("arm", n_arms, dim=-2):
            z = numpyro.sample("z", dist.Normal(0.0, 1.0))
    groups = jnp.asarray(context.groups)
    increments = numpyro.deterministic("increments", jnp.exp(mu[groups] + sigma[groups] * z))
    rewards = numpyro.deterministic("rewards", rewards_from_increments(increments))
    expert_factor(rewards, data, temperature=context.temperature, kind=context.kind)
