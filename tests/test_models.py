"""The built-in models: each prior is what its docstring says, and each model does what it is for.

Prior draws come from ``numpyro.infer.Predictive`` on the model program itself (the expert factor
is ignored by prior predictive sampling), so these tests check the programs that `fit` runs, not a
re-derivation of them.

Statistical checks state their error rate: each fails with probability < 1e-4 when the code is right
(two-sided normal quantile at 1 - 1e-4 / 2 on a mean, a variance or a proportion of independent
draws, or a Kolmogorov-Smirnov p-value below 1e-4).
"""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import pytest
from numpyro.infer import Predictive
from scipy import stats

from bayes_rmab.core.data import RMABDataset
from bayes_rmab.inference.fitting import FitWarning, fit
from bayes_rmab.core.likelihood import expert_data
from bayes_rmab.inference.methods import MAP, NUTS, VI
from bayes_rmab.core.metrics import inverted_fraction
from bayes_rmab.inference.modelling import ModelContext, encode_groups, load_model
from bayes_rmab.core.simulate import random_rewards, random_rmab, rollout

ALPHA = 1e-4
Z = stats.norm.ppf(1 - ALPHA / 2)  # 3.89
N_DRAWS = 4000
SCALE = 0.7  # a reward_scale other than 1, so that a forgotten scale shows
N_ARMS, N_STATES = 3, 3


@pytest.fixture(scope="module")
def data():
    """A small 3-state problem: prior draws still run the likelihood, so the problem must be real."""
    problem_key, reward_key, rollout_key = jax.random.split(jax.random.key(7), 3)
    problem = random_rmab(problem_key, N_ARMS, N_STATES, budget=1, discount=0.9)
    rewards = random_rewards(reward_key, N_ARMS, N_STATES)
    trajectories = rollout(rollout_key, problem, rewards, n_trajectories=2, horizon=3, temperature=0.1)
    return expert_data(problem, trajectories)


def prior_draws(name, data, context, n=N_DRAWS, seed=0):
    spec = load_model(name)
    draws = Predictive(spec.model, num_samples=n, parallel=True)(jax.random.key(seed), data, context)
    return {site: np.asarray(value) for site, value in draws.items()}


def assert_mean(values, mean, sd, what):
    """Sample mean of independent draws within Z standard errors of ``mean``."""
    values = np.ravel(values)
    error = abs(values.mean() - mean) / (sd / math.sqrt(values.size))
    assert error < Z, f"{what}: mean {values.mean():.4f}, expected {mean:.4f} ({error:.1f} standard errors off)"


def assert_variance(values, variance, central_fourth_moment, what):
    """Sample variance within Z standard errors; s.e. = sqrt((mu4 - sigma^4) / n) (large-sample)."""
    values = np.ravel(values)
    se = math.sqrt((central_fourth_moment - variance**2) / values.size)
    error = abs(values.var(ddof=1) - variance) / se
    assert error < Z, f"{what}: variance {values.var(ddof=1):.4f}, expected {variance:.4f} ({error:.1f} s.e. off)"


# --- monotone -----------------------------------------------------------------------------------------


def test_monotone_halfnormal_increments_have_the_halfnormal_law(data):
    """increments = scale * |z|, z ~ N(0, 1): mean scale*sqrt(2/pi), variance scale^2 (1 - 2/pi), and the KS test."""
    context = ModelContext(temperature=0.1, reward_scale=SCALE)
    increments = prior_draws("monotone", data, context)["increments"]
    assert increments.shape == (N_DRAWS, N_ARMS, N_STATES - 1)
    m2 = 2 / math.pi
    # central moments of |Z|: variance 1 - 2/pi, fourth 3 - 2 m^2 - 3 m^4 with m^2 = 2/pi
    assert_mean(increments, SCALE * math.sqrt(m2), SCALE * math.sqrt(1 - m2), "half-normal increments")
    assert_variance(increments, SCALE**2 * (1 - m2), SCALE**4 * (3 - 2 * m2 - 3 * m2**2), "half-normal increments")
    assert stats.kstest(increments.ravel() / SCALE, stats.halfnorm.cdf).pvalue > ALPHA
    # independent across arms and steps: the prior correlation matrix is the identity
    correlation = np.corrcoef(increments.reshape(N_DRAWS, -1), rowvar=False)
    off_diagonal = correlation[~np.eye(correlation.shape[0], dtype=bool)]
    assert np.abs(off_diagonal).max() < Z / math.sqrt(N_DRAWS)


def test_monotone_lognormal_option(data):
    """increment_prior='lognormal': log increments ~ N(log(scale / 2), 1)."""
    context = ModelContext(temperature=0.1, reward_scale=SCALE, options={"increment_prior": "lognormal"})
    log_increments = np.log(prior_draws("monotone", data, context)["increments"])
    assert_mean(log_increments, math.log(SCALE / 2), 1.0, "log-normal log increments")
    assert_variance(log_increments, 1.0, 3.0, "log-normal log increments")
    assert stats.kstest(log_increments.ravel() - math.log(SCALE / 2), stats.norm.cdf).pvalue > ALPHA


@pytest.mark.parametrize("prior", ["halfnormal", "lognormal"])
def test_monotone_rewards_are_anchored_and_non_decreasing_in_every_draw(data, prior):
    context = ModelContext(temperature=0.1, reward_scale=SCALE, options={"increment_prior": prior})
    draws = prior_draws("monotone", data, context, n=1000)
    rewards, increments = draws["rewards"], draws["increments"]
    assert rewards.shape == (1000, N_ARMS, N_STATES)
    np.testing.assert_array_equal(rewards[..., 0], 0.0)
    assert (np.diff(rewards, axis=-1) >= 0).all()
    np.testing.assert_allclose(np.diff(rewards, axis=-1), increments, rtol=1e-12, atol=1e-12)
    assert float(jnp.max(inverted_fraction(rewards))) == 0.0


def test_monotone_unknown_prior_is_a_clear_error(data):
    context = ModelContext(temperature=0.1, options={"increment_prior": "uniform"})
    with pytest.raises(ValueError, match="increment_prior must be one of"):
        prior_draws("monotone", data, context, n=2)


def test_monotone_marks_the_sign_of_z_unidentified():
    """Half-normal increments are scale * |z|: z and -z give the same data, so diagnostics must skip z."""
    assert load_model("monotone").unidentified == ("z",)


# --- hierarchical -------------------------------------------------------------------------------------


def test_groups_are_coded_in_order_of_first_appearance():
    """As the user wrote them: "10" before "2" only when the data list it first; ints become labels."""
    codes, names = encode_groups(np.array(["2", "10", "2", "b", "10"]), 5)
    assert names == ["2", "10", "b"] and codes.tolist() == [0, 1, 0, 2, 1]
    codes, names = encode_groups(np.array([10, 2, 2]), 3)
    assert names == ["10", "2"] and codes.tolist() == [0, 1, 1]
    assert encode_groups(None, 3) == (None, None)


def test_hierarchical_needs_groups(data):
    with pytest.raises(ValueError, match="needs a risk group for every arm"):
        prior_draws("hierarchical", data, ModelContext(temperature=0.1), n=2)


def test_hierarchical_without_groups_fails_in_fit_before_fitting():
    problem = random_rmab(jax.random.key(0), 3, 2, budget=1, discount=0.9)
    trajectories = rollout(jax.random.key(1), problem, np.array([[0, 1.0]] * 3), n_trajectories=1, horizon=2,
                           temperature=0.1)
    with pytest.raises(ValueError, match="groups"):
        fit(problem, trajectories, model="hierarchical", method=MAP(max_epochs=2), progress_bar=False)


def test_hierarchical_prior_pools_arms_within_groups(data):
    """increments[i] = exp(mu[g(i)] + sigma[g(i)] z[i]), mu ~ N(log(scale/2), 1), sigma ~ 0.5 Beta(2, 2)."""
    groups = np.array([0, 1, 0])
    context = ModelContext(temperature=0.1, reward_scale=SCALE, groups=groups, n_groups=2)
    draws = prior_draws("hierarchical", data, context)
    mu, sigma, z = draws["group_log_increment"], draws["group_spread"], draws["z"]
    assert mu.shape == sigma.shape == (N_DRAWS, 2, N_STATES - 1)
    assert z.shape == (N_DRAWS, N_ARMS, N_STATES - 1)
    np.testing.assert_allclose(np.log(draws["increments"]), mu[:, groups] + sigma[:, groups] * z, atol=1e-10)
    np.testing.assert_array_equal(draws["rewards"][..., 0], 0.0)
    assert (np.diff(draws["rewards"], axis=-1) >= 0).all()
    assert_mean(mu, math.log(SCALE / 2), 1.0, "group log increments")
    assert stats.kstest(sigma.ravel() / 0.5, stats.beta(2, 2).cdf).pvalue > ALPHA
    # arms 0 and 2 share a group: their log increments are correlated through mu (prior correlation
    # Var(mu) / Var(log increment) = 1 / (1 + E[sigma^2]), E[sigma^2] = 0.5^2 E[x^2] = 0.25 (1/20 + 1/4)
    # for x ~ Beta(2, 2)); arms 0 and 1 are independent
    log_increments = np.log(draws["increments"][..., 0])
    same = np.corrcoef(log_increments[:, 0], log_increments[:, 2])[0, 1]
    different = np.corrcoef(log_increments[:, 0], log_increments[:, 1])[0, 1]
    assert abs(same - 1 / (1 + 0.25 * 0.3)) < 0.02  # s.e. of a correlation near 0.92 with 4000 draws: about 0.003
    assert abs(different) < Z / math.sqrt(N_DRAWS)


@pytest.mark.parametrize("name", ["hierarchical", "features"])
def test_spread_is_max_spread_times_beta_2_2(data, name):
    """The spread is ``max_spread * Beta(2, 2)``: inside (0, max_spread), where NUTS did not diverge, with a
    density that vanishes at both bounds (so MAP's mode is interior).  Reference: the closed form
    ``6 x (1 - x) / max_spread``, ``x = spread / max_spread``, and a KS test of the draws."""
    sites = {"hierarchical": "group_spread", "features": "spread"}
    context = ModelContext(temperature=0.1, reward_scale=SCALE, groups=np.array([0, 1, 0]), n_groups=2,
                           features=np.array([[0.5], [0.0], [-1.2]]), options={"max_spread": 0.2})
    spread = prior_draws(name, data, context)[sites[name]]
    assert spread.min() > 0 and spread.max() < 0.2
    assert stats.kstest(spread.ravel() / 0.2, stats.beta(2, 2).cdf).pvalue > ALPHA
    with numpyro.handlers.seed(rng_seed=0), numpyro.handlers.trace() as trace:
        load_model(name).model(data, context)
    prior = trace[sites[name]]["fn"]
    values = jnp.array([1e-4, 0.05, 0.1, 0.17, 0.2 - 1e-4])
    x = values / 0.2
    grid = jnp.broadcast_to(values.reshape((5,) + (1,) * len(prior.batch_shape)), (5,) + prior.batch_shape)
    got = np.asarray(prior.log_prob(grid)).reshape(5, -1)  # every group and increment has the same prior
    np.testing.assert_allclose(got, np.broadcast_to(np.log(6 * x * (1 - x) / 0.2)[:, None], got.shape), rtol=1e-4)
    assert prior.support.lower_bound == 0.0 and prior.support.upper_bound == 0.2  # NUTS's transform keeps it inside
    with pytest.raises(ValueError, match="max_spread must be a positive number"):
        prior_draws(name, data, context._replace(options={"max_spread": 0.0}), n=2)


# --- features -----------------------------------------------------------------------------------------


def test_features_needs_features(data):
    with pytest.raises(ValueError, match="needs a feature table"):
        prior_draws("features", data, ModelContext(temperature=0.1), n=2)


def test_features_prior_moments(data):
    """intercept ~ N(log(scale/2), 1), weights ~ N(0, 0.5), spread ~ 0.5 Beta(2, 2)."""
    features = np.array([[0.5, -1.0], [0.0, 0.3], [-1.2, 2.0]])
    context = ModelContext(temperature=0.1, reward_scale=SCALE, features=features)
    draws = prior_draws("features", data, context)
    assert_mean(draws["intercept"], math.log(SCALE / 2), 1.0, "intercept")
    assert_variance(draws["weights"], 0.25, 3 * 0.5**4, "weights")
    assert stats.kstest(draws["spread"].ravel() / 0.5, stats.beta(2, 2).cdf).pvalue > ALPHA
    log_increments = draws["intercept"][:, None, :] + np.einsum("nf,dfm->dnm", features, draws["weights"])
    log_increments = log_increments + draws["spread"][:, None, :] * draws["z"]
    np.testing.assert_allclose(np.log(draws["increments"]), log_increments, atol=1e-10)


def test_features_predict_shapes_and_monotone_rewards(data):
    features = np.array([[0.5, -1.0], [0.0, 0.3], [-1.2, 2.0]])
    context = ModelContext(temperature=0.1, reward_scale=SCALE, features=features)
    spec = load_model("features")
    posterior = prior_draws("features", data, context, n=50)
    new_features = np.random.default_rng(0).normal(size=(7, 2))
    predicted = np.asarray(spec.predict(posterior, new_features, jax.random.key(1)))
    assert predicted.shape == (50, 7, N_STATES)
    np.testing.assert_array_equal(predicted[..., 0], 0.0)
    assert (np.diff(predicted, axis=-1) > 0).all()
    # predicting the fitted arms' own features with the noise set to their z reproduces the model's rewards
    weights_part = posterior["intercept"][:, None, :] + np.einsum("nf,dfm->dnm", features, posterior["weights"])
    increments = np.exp(weights_part + posterior["spread"][:, None, :] * posterior["z"])
    np.testing.assert_allclose(np.diff(posterior["rewards"], axis=-1), increments, rtol=1e-10)


@pytest.mark.parametrize(
    "method, settings",
    [
        pytest.param("vi", VI(num_steps=1500, num_samples=400), marks=pytest.mark.slow),
        pytest.param("nuts", NUTS(num_chains=2, num_warmup=200, num_samples=200), marks=pytest.mark.slow),
    ],
)
def test_features_model_predicts_held_out_arms_better_than_the_population_prior(method, settings):
    """Log increments follow the feature strongly (weight 1.2 on a standard-normal feature): after a fit
    on 10 arms, the posterior predictive median of 30 new arms' log increments must be much closer
    to the truth than the prior predictive (which cannot know the feature's effect): RMSE below half.

    The prior-predictive RMSE is about 1.2 (the feature's effect, unknown to the prior); a working
    fit gets it well under 0.5.  The data and the fit are seeded, so the check is deterministic; the
    margin is wide enough that other seeds pass too.  NUTS is the slow variant (about a minute on an
    idle 2-core machine).
    """
    rng = np.random.default_rng(3)
    n_train, n_test, weight, intercept = 10, 30, 1.2, math.log(0.5)
    x = rng.normal(size=(n_train + n_test, 1))
    log_increments = intercept + weight * x[:, 0] + 0.05 * rng.normal(size=n_train + n_test)
    true_rewards = np.stack([np.zeros(n_train), np.exp(log_increments[:n_train])], axis=1)
    problem = random_rmab(jax.random.key(11), n_train, 2, budget=3, discount=0.9)
    trajectories = rollout(jax.random.key(12), problem, true_rewards, n_trajectories=10, horizon=10,
                           temperature=0.1, initial_states="uniform")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        result = fit(RMABDataset(problem, trajectories, features=x[:n_train]), model="features", method=settings,
                     seed=0, progress_bar=False)
    spec = load_model("features")
    posterior = {name: result.idata.posterior[name].stack(sample=("chain", "draw")).transpose("sample", ...).values
                 for name in ("intercept", "weights", "spread")}
    context = ModelContext(temperature=0.1, features=x[:n_train])
    prior = prior_draws("features", expert_data(problem, trajectories), context, n=400)
    truth = log_increments[n_train:]

    def rmse(draws):
        predicted = np.asarray(spec.predict(draws, x[n_train:], jax.random.key(5)))  # (D, n_test, 2)
        return float(np.sqrt(np.mean((np.median(np.log(predicted[..., 1]), axis=0) - truth) ** 2)))

    posterior_rmse, prior_rmse = rmse(posterior), rmse(prior)
    assert prior_rmse > 0.8
    assert posterior_rmse < 0.5 * prior_rmse, (posterior_rmse, prior_rmse)


# --- unconstrained ------------------------------------------------------------------------------------


def test_unconstrained_prior_allows_inversions(data):
    """R[:, 0] = 0 and R[:, 1:] iid N(0, scale): with M = 3 an arm is monotone with probability
    P(0 <= R1 <= R2) = integral_0^inf phi(r) (1 - Phi(r)) dr = 1/8."""
    context = ModelContext(temperature=0.1, reward_scale=SCALE)
    draws = prior_draws("unconstrained", data, context)
    rewards = draws["rewards"]
    np.testing.assert_array_equal(rewards[..., 0], 0.0)
    np.testing.assert_array_equal(rewards[..., 1:], draws["free_rewards"])
    monotone = 1 - np.asarray(inverted_fraction(rewards))  # per draw, the share of monotone arms
    share = monotone.mean()
    se = math.sqrt((1 / 8) * (7 / 8) / (N_DRAWS * N_ARMS))
    assert abs(share - 1 / 8) < Z * se, share
    assert_mean(draws["free_rewards"], 0.0, SCALE, "free rewards")
    assert_variance(draws["free_rewards"], SCALE**2, 3 * SCALE**4, "free rewards")


# --- NUTS geometry ------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", ["hierarchical", "features"])
def test_nuts_has_no_divergences_where_the_unbounded_spread_had_some(name):
    """30 arms in three groups whose increments (0.05, 0.1, 0.2) sit well below the prior's typical
    0.5, one trajectory of 26 steps, like the demo cohort: the regime where the earlier HalfNormal(0.5)
    spread diverged (1 divergence in 2 x 300 draws of the hierarchical model on this seed and the next;
    `benchmarks/bench_nuts_geometry.py` has the full-size table).  About 20 s per model."""
    n_arms = 30
    keys = jax.random.split(jax.random.key(0), 3)
    groups = np.arange(n_arms) % 3
    problem = random_rmab(keys[0], n_arms, 2, budget=3, discount=0.95)
    truth = np.stack([np.zeros(n_arms), np.array([0.05, 0.1, 0.2])[groups]], axis=1)
    trajectories = rollout(keys[2], problem, truth, n_trajectories=1, horizon=26, temperature=0.1)
    features = np.stack([groups - 1.0, np.random.default_rng(0).normal(size=n_arms)], axis=1)
    dataset = RMABDataset(problem, trajectories, risk_groups=np.array([f"g{g}" for g in groups]), features=features)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        result = fit(dataset, model=name, method=NUTS(num_chains=2, num_warmup=300, num_samples=300),
                     progress_bar=False)
    assert int(result.idata.sample_stats["diverging"].sum()) == 0
