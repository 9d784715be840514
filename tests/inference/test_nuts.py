"""The NUTS kernel (`bayes_rmab.inference.nuts`) on a model with a closed-form posterior: a step-by-step
loop of `nuts_step` is the chain `nuts_chain` runs, and the draws have the posterior's moments.

The model: ``x ~ Normal(0, 1)`` (2,), ``y ~ Normal(1, 0.5)`` (1,), observed ``x`` data through a
Gaussian factor, so the posterior is Gaussian and known exactly; no Whittle solve, so it compiles in
seconds.  Tolerances are stated per check.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest

from bayes_rmab.inference.methods import NUTS
from bayes_rmab.inference.nuts import chain_method, nuts_chain, nuts_init, nuts_start, nuts_step

PRIOR_SCALE, NOISE = 1.0, 0.5
METHOD = NUTS(num_chains=1, num_warmup=150, num_samples=400)


def model(data, context):
    """``theta ~ N(0, 1)`` (2,), ``data ~ N(theta, NOISE)`` per row: the posterior is ``N(m, s^2)``."""
    theta = numpyro.sample("theta", dist.Normal(0.0, PRIOR_SCALE).expand([2]).to_event(1))
    numpyro.factor("data", dist.Normal(theta, NOISE).log_prob(data).sum())


@pytest.fixture(scope="module")
def data():
    return jnp.asarray(np.random.default_rng(0).normal([0.5, -1.0], NOISE, size=(6, 2)))


def exact_posterior(data):
    """Conjugate normal: precision 1 / PRIOR_SCALE^2 + n / NOISE^2, mean sum(data) / NOISE^2 / precision."""
    precision = 1 / PRIOR_SCALE**2 + data.shape[0] / NOISE**2
    return np.asarray(data.sum(0)) / NOISE**2 / precision, np.full(2, 1 / np.sqrt(precision))


@pytest.fixture(scope="module")
def chain(data):
    key = jax.random.key(3)
    start = nuts_start(key, data, None, model=model)
    run = jax.jit(lambda key, start, data: nuts_chain(key, start, data, None, model=model, method=METHOD))
    return key, start, run(key, start, data)


def test_step_by_step_loop_is_the_chain(chain, data):
    """The public one-transition API, looped in Python, gives the compiled chain's draws exactly."""
    key, start, (samples, info) = chain
    state = nuts_init(start, key, data, None, model=model, method=METHOD)
    step = jax.jit(lambda state, data: nuts_step(state, data, None, model=model, method=METHOD))
    draws = []
    for i in range(METHOD.num_warmup + 20):
        state, step_info = step(state, data)
        if i >= METHOD.num_warmup:
            draws.append(np.asarray(state.z["theta"]))
    np.testing.assert_allclose(np.stack(draws), np.asarray(samples["theta"][:20]), rtol=1e-10, atol=1e-12)
    assert float(step_info.step_size) == pytest.approx(float(info.step_size[19]), rel=1e-12)


def test_draws_have_the_closed_form_moments(chain, data):
    """Mean within 4 Monte Carlo standard errors (sd / sqrt(draws / 2), allowing an ESS of half the
    draws: about 1 in 15,000 per coordinate to fail when right), sd within 25%."""
    _, _, (samples, info) = chain
    draws = np.asarray(samples["theta"])
    mean, sd = exact_posterior(data)
    error = sd / np.sqrt(draws.shape[0] / 2)
    assert np.all(np.abs(draws.mean(0) - mean) < 4 * error), (draws.mean(0), mean, error)
    np.testing.assert_allclose(draws.std(0), sd, rtol=0.25)
    assert not np.asarray(info.diverging).any()
    assert 0.6 < float(np.mean(info.accept_prob)) <= 1.0  # the adaptation's target is 0.8


def test_chain_method_falls_back_without_devices():
    """One device here: parallel chains run one after another (as numpyro's MCMC does)."""
    assert jax.local_device_count() == 1
    assert chain_method(NUTS(num_chains=2)) == "vectorized"
    assert chain_method(NUTS(num_chains=2, chain_method="parallel")) == "sequential"
    assert chain_method(NUTS(num_chains=1)) == "vectorized"


def test_dense_mass_blocks_the_group_level_sites():
    """``mass_matrix="groups"``: one dense block over the sites without an arm axis, none when all have one."""
    from bayes_rmab.inference.nuts import dense_mass

    position = {"z": jnp.zeros((5, 1)), "group_log_increment": jnp.zeros((3, 1)), "rows": jnp.zeros((5, 2, 1)),
                "scale": jnp.zeros(())}
    assert dense_mass(NUTS(), position, 5) == [("group_log_increment", "scale")]
    assert dense_mass(NUTS(), {"z": jnp.zeros((5, 1))}, 5) is False
    assert dense_mass(NUTS(mass_matrix="diagonal"), position, 5) is False
    assert dense_mass(NUTS(mass_matrix="dense"), position, 5) is True
    with pytest.raises(ValueError, match="mass_matrix"):
        NUTS(mass_matrix="full")
