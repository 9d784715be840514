"""The per-arm block Gaussian guide against a posterior known in closed form.

Reference: a model whose posterior is exactly Gaussian (per-arm correlated pair, plus a global
site), so the ELBO's optimum in a family that contains it is that Gaussian: the guide's per-arm
means and covariances must match the closed form (tolerances sized by the optimiser's noise).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import numpyro
import numpyro.distributions as dist
from numpyro.infer import SVI, Trace_ELBO
from numpyro.optim import Adam

from bayes_rmab.inference.guides import AutoArmBlockNormal

N = 3
COVARIANCE = np.array([[1.0, 0.8], [0.8, 1.0]]) * 0.25  # each arm's posterior covariance of (a, b)


def model(shift):
    with numpyro.plate("arm", N):
        a = numpyro.sample("a", dist.Normal(0.0, 10.0))
    b = numpyro.sample("b", dist.Normal(0.0, 10.0).expand([N, 1]).to_event(2))
    numpyro.sample("g", dist.Normal(0.0, 1.0))
    # a likelihood that pins (a_i, b_i) to N(shift_i, COVARIANCE), up to the flat priors' tiny pull
    pair = jnp.stack([a, b[:, 0]], -1)
    numpyro.factor("pair", dist.MultivariateNormal(shift, COVARIANCE).log_prob(pair).sum())


@pytest.mark.slow  # statistical, about 15 s: the guide itself runs in every default VI fit of the suite
def test_block_guide_recovers_per_arm_correlation():
    shift = jnp.asarray(np.random.default_rng(0).normal(size=(N, 2)))
    guide = AutoArmBlockNormal(model, arm_sites=("a", "b"), n_arms=N)
    svi = SVI(model, guide, Adam(lambda step: 0.05 * 0.998**step), Trace_ELBO(num_particles=4))  # a decaying step settles
    result = svi.run(jax.random.key(0), 2500, shift, progress_bar=False)
    draws = guide.sample_posterior(jax.random.key(1), result.params, sample_shape=(20000,))
    pair = np.stack([draws["a"], draws["b"][..., 0]], -1)  # (D, N, 2)
    # prior variance 100 barely moves the answer: posterior precision = COV^-1 + I/100
    exact = np.linalg.inv(np.linalg.inv(COVARIANCE) + np.eye(2) / 100)
    exact_mean = (exact @ np.linalg.inv(COVARIANCE) @ np.asarray(shift).T).T
    np.testing.assert_allclose(pair.mean(0), exact_mean, atol=0.03)
    for arm in range(N):
        np.testing.assert_allclose(np.cov(pair[:, arm].T), exact, atol=0.03)
    assert np.corrcoef(pair[:, 0].T)[0, 1] > 0.7  # mean-field would give 0
    np.testing.assert_allclose(np.std(draws["g"]), 1.0, atol=0.1)
    median = guide.median(result.params)
    np.testing.assert_allclose(median["a"], exact_mean[:, 0], atol=0.03)
