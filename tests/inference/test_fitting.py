"""``fit`` end to end on a tiny problem: the InferenceData it returns, files, seeds, warnings, model lookup, errors.

One N = 4, M = 2, K = 1 problem with J = 3 trajectories of H = 5 steps serves every test; each fit
is a module-scoped fixture shared by the tests that read it, so the whole file compiles a handful of
programs.  The references: the library's own `trajectory_log_likelihood` (tested against brute force
in ``test_likelihood.py``) for the pointwise log-likelihood, and `bayes_rmab.core.metrics` (tested in
``test_metrics.py``) for the soft-k L2 history.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

from bayes_rmab.inference import modelling
from bayes_rmab.inference._arviz import az
from bayes_rmab.core.data import RMABDataset
from bayes_rmab.inference.fitting import FitWarning, fit, load_fit
from bayes_rmab.core.likelihood import expert_data, trajectory_log_likelihood
from bayes_rmab.inference.methods import MAP, METHODS, NUTS, VI
from bayes_rmab.core.metrics import soft_k_l2_callback, soft_pull_probabilities
from bayes_rmab.inference.modelling import BUILTIN_MODELS, load_model
from bayes_rmab.core.problem import Trajectories
from bayes_rmab.core.simulate import random_rewards, random_rmab, rollout

REPOSITORY = Path(__file__).resolve().parents[2]
N_ARMS, N_STATES, BUDGET, DISCOUNT = 4, 2, 1, 0.9
J, H = 3, 5
TEMPERATURE = 0.1
ARM_IDS = ["b01", "b02", "b03", "b04"]
STATE_NAMES = ["silent", "engaged"]
SHORT_NUTS = NUTS(num_warmup=5, num_samples=20, num_chains=2)  # far too short: the fit must say so
SHORT_VI = VI(num_steps=300, num_samples=40)
EPOCHS = 30


def quiet_fit(*args, **kwargs):
    """``fit`` with its warnings recorded, not shown: (result, [FitWarning messages])."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fit(*args, progress_bar=False, **kwargs)
    return result, [str(w.message) for w in caught if issubclass(w.category, FitWarning)]


@pytest.fixture(scope="module")
def problem():
    return random_rmab(jax.random.key(0), N_ARMS, N_STATES, budget=BUDGET, discount=DISCOUNT)


@pytest.fixture(scope="module")
def true_rewards():
    return random_rewards(jax.random.key(1), N_ARMS, N_STATES)


@pytest.fixture(scope="module")
def trajectories(problem, true_rewards):
    return rollout(jax.random.key(2), problem, true_rewards, n_trajectories=J, horizon=H, temperature=TEMPERATURE)


@pytest.fixture(scope="module")
def named(problem, trajectories, true_rewards):
    """The data with arm ids, state names and the true rewards."""
    return RMABDataset(problem, trajectories, arm_ids=ARM_IDS, state_names=STATE_NAMES, true_rewards=true_rewards)


@pytest.fixture(scope="module")
def map_fit(named, problem, trajectories, true_rewards):
    """The seed's 30 epochs of Adam, with the soft-k L2 metric recorded at the observed states."""
    callback = soft_k_l2_callback(problem, true_rewards, trajectories.states, temperature=TEMPERATURE)
    result, _ = quiet_fit(named, method=MAP.seed(EPOCHS), temperature=TEMPERATURE, callback=callback)
    return result


@pytest.fixture(scope="module")
def vi_fit(problem, trajectories):
    """No names and no true rewards: the defaults."""
    result, _ = quiet_fit(problem, trajectories, method=SHORT_VI, temperature=TEMPERATURE, seed=0)
    return result


class counting_compiles:
    """Count JAX's tracings and XLA compilations inside the block (``.traces``, ``.compiles``), through
    `jax.monitoring`'s events: a program served from the caches emits neither."""

    def __enter__(self):
        self.traces = self.compiles = 0
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def _listen(self, event, duration, **kwargs):
        self.traces += event == "/jax/core/compile/jaxpr_trace_duration"
        self.compiles += event == "/jax/core/compile/backend_compile_duration"

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._listen)


@pytest.fixture(scope="module")
def nuts_runs(named):
    """Three far-too-short NUTS runs (seeds 0, 0 again, and 1): each must warn, and they test the seed.
    The second and third runs' tracings and compilations are counted (`nuts_repeat_compiles`)."""
    runs = _Runs([quiet_fit(named, method=SHORT_NUTS, temperature=TEMPERATURE, seed=0)])
    with counting_compiles() as counter:
        runs += [quiet_fit(named, method=SHORT_NUTS, temperature=TEMPERATURE, seed=seed) for seed in (0, 1)]
    runs.counter = counter
    return runs


@pytest.fixture(scope="module")
def nuts_fit(nuts_runs):
    """The seed-0 run serves the structural tests too (2 x 20 draws are plenty for those)."""
    return nuts_runs[0][0]


class _Runs(list):
    """A list that can carry the compile counter."""


FITS = {"map": "map_fit", "nuts": "nuts_fit", "vi": "vi_fit"}
DRAWS = {"map": (1, 1), "nuts": (SHORT_NUTS.num_chains, SHORT_NUTS.num_samples), "vi": (1, SHORT_VI.num_samples)}


# --- the InferenceData --------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_inference_data_has_the_documented_groups(method, request, problem, trajectories):
    result = request.getfixturevalue(FITS[method])
    idata = result.idata
    assert result.method == method and result.model == "monotone"
    groups = {"posterior", "log_likelihood", "posterior_predictive", "observed_data", "constant_data"}
    assert groups <= set(idata.groups())
    chains, draws = DRAWS[method]
    # the posterior holds the free rewards only; the anchored state-0 column is a constant
    assert idata.posterior["rewards"].dims == ("chain", "draw", "arm", "reward_state")
    assert idata.posterior["rewards"].shape == (chains, draws, N_ARMS, N_STATES - 1)
    np.testing.assert_array_equal(idata.constant_data["anchored_rewards"], np.zeros(N_ARMS))
    assert idata.posterior["increments"].dims == ("chain", "draw", "arm", "increment")
    log_lik = idata.log_likelihood["actions"]  # one value per decision, named as the observations
    assert log_lik.dims == ("chain", "draw", "trajectory", "time", "arm")
    assert log_lik.shape == (chains, draws, J, H, N_ARMS)
    assert np.isfinite(log_lik.values).all() and (log_lik.values < 0).all()
    predictive = idata.posterior_predictive["actions"]
    assert predictive.dims == ("chain", "draw", "trajectory", "time", "arm") and predictive.sizes["chain"] == chains
    assert set(np.unique(predictive.values)) <= {0, 1}
    assert set(predictive["draw"].values) <= set(idata.posterior["draw"].values)  # names the draws it used
    assert list(idata.observed_data.data_vars) == ["actions"]  # the observations; the states are given
    np.testing.assert_array_equal(idata.observed_data["actions"], trajectories.actions)
    assert idata.constant_data["states"].dims == ("trajectory", "time", "arm")
    np.testing.assert_array_equal(idata.constant_data["states"], trajectories.states)
    assert idata.constant_data["transitions"].dims == ("arm", "state", "action", "next_state")
    np.testing.assert_allclose(idata.constant_data["transitions"], problem.transitions)
    assert ("sample_stats" in idata.groups()) == (method == "nuts")
    assert ("fit_history" in idata.groups()) == (method != "nuts")
    assert idata.posterior.attrs["bayes_rmab_method"] == method
    assert json.loads(idata.posterior.attrs["bayes_rmab_method_settings"]) == dataclasses.asdict(
        {"map": MAP.seed(EPOCHS), "nuts": SHORT_NUTS, "vi": SHORT_VI}[method])
    assert idata.posterior.attrs["temperature"] == TEMPERATURE


def test_nuts_sample_stats(nuts_fit):
    stats = nuts_fit.idata.sample_stats
    assert stats["diverging"].dims == ("chain", "draw")
    assert stats["diverging"].dtype == bool
    for name in ("acceptance_rate", "energy", "lp", "step_size", "n_steps"):
        assert stats[name].shape == (SHORT_NUTS.num_chains, SHORT_NUTS.num_samples), name
    assert ((stats["acceptance_rate"] >= 0) & (stats["acceptance_rate"] <= 1)).all()


def test_named_dims_and_coords(map_fit, nuts_fit):
    for result in (map_fit, nuts_fit):
        posterior = result.idata.posterior
        assert list(posterior["arm"].values) == ARM_IDS
        assert list(posterior["state"].values) == STATE_NAMES
        assert list(posterior["reward_state"].values) == STATE_NAMES[1:]
        assert list(posterior["increment"].values) == ["silent->engaged"]
        assert list(result.idata.log_likelihood["trajectory"].values) == list(range(J))
        assert list(result.idata.log_likelihood["time"].values) == list(range(H))  # no logged weeks: steps
        assert list(result.idata.observed_data["arm"].values) == ARM_IDS
        transitions = result.idata.constant_data["transitions"]
        assert list(transitions["action"].values) == ["passive", "call"]
        assert list(transitions["next_state"].values) == STATE_NAMES


def test_default_coords_are_integers(vi_fit):
    result = vi_fit
    assert list(result.idata.posterior["arm"].values) == list(range(N_ARMS))
    assert list(result.idata.posterior["state"].values) == list(range(N_STATES))
    assert list(result.idata.posterior["reward_state"].values) == list(range(1, N_STATES))
    assert list(result.idata.posterior["increment"].values) == ["0->1"]
    assert "soft_k_l2" not in result.idata.fit_history  # no true rewards, no metric
    assert "true_rewards" not in result.idata.constant_data


def test_pointwise_log_likelihood_is_the_likelihood_of_each_draw(nuts_fit, problem, trajectories):
    """Summed over steps and arms, each draw's pointwise values are the library's trajectory likelihood."""
    data = expert_data(problem, trajectories)
    rewards = nuts_fit.reward_table().values
    log_lik = nuts_fit.idata.log_likelihood["actions"].values
    assert "per decision" in nuts_fit.idata.log_likelihood.attrs["pointwise"]
    for chain, draw in [(0, 0), (1, 17), (0, SHORT_NUTS.num_samples - 1)]:
        want = trajectory_log_likelihood(rewards[chain, draw], data, temperature=TEMPERATURE)
        np.testing.assert_allclose(log_lik[chain, draw].sum(axis=(-2, -1)), want, rtol=1e-10)
    # one decision by hand: the Bernoulli term log p or log(1 - p) of arm 2 at step 3 of trajectory 1
    from bayes_rmab.core.likelihood import policy_probabilities

    pulls = np.asarray(policy_probabilities(rewards[0, 0], data, temperature=TEMPERATURE))[1, 3, 2]
    want = np.log(pulls if trajectories.actions[1, 3, 2] else 1 - pulls)
    np.testing.assert_allclose(log_lik[0, 0, 1, 3, 2], want, rtol=1e-9)


def test_exact_k_pointwise_values_are_per_step(problem, trajectories, true_rewards):
    """``exact_k`` has no per-arm terms: one value per step, summing to the trajectory likelihood;
    its simulated experts pull exactly K arms at every step."""
    from bayes_rmab.core.likelihood import decision_log_likelihood
    from bayes_rmab.inference.inference_data import predicted_actions
    from bayes_rmab.inference.modelling import ModelContext

    exact = _exactly_k(trajectories)
    data = expert_data(problem, exact)
    context = ModelContext(temperature=TEMPERATURE, kind="exact_k")
    values = decision_log_likelihood(true_rewards, data, temperature=TEMPERATURE, kind="exact_k")
    assert values.shape == (J, H)
    want = trajectory_log_likelihood(true_rewards, data, temperature=TEMPERATURE, kind="exact_k")
    np.testing.assert_allclose(np.asarray(values).sum(-1), want, rtol=1e-10)
    table = {"rewards": jax.numpy.asarray(np.stack([true_rewards] * 3))}
    actions = predicted_actions(table, jax.random.split(jax.random.key(0), 3), data, context, batch=3)
    assert actions.shape == (3, J, H, N_ARMS) and (np.asarray(actions).sum(-1) == BUDGET).all()


def test_a_model_with_its_own_likelihood_keeps_numpyros_values(problem, trajectories):
    """A model file whose likelihood is not `expert_factor` at the fit's temperature: the pointwise
    values cannot be rebuilt, so the log-likelihood group holds numpyro's per-site values instead."""
    import jax.numpy as jnp
    import numpyro

    from bayes_rmab.core.likelihood import expert_factor
    from bayes_rmab.inference.inference_data import posterior_extras
    from bayes_rmab.inference.modelling import ModelContext, ModelSpec

    def hotter(data, context):
        free = numpyro.sample("free", numpyro.distributions.Normal(0, 1).expand([N_ARMS, 1]).to_event(2))
        rewards = numpyro.deterministic("rewards", jnp.concatenate([jnp.zeros_like(free), free], axis=1))
        expert_factor(rewards, data, temperature=2 * context.temperature)

    spec = ModelSpec("hotter", hotter, {}, None, None, "", ())
    samples = {"free": np.full((1, 2, N_ARMS, 1), 0.3)}
    data = expert_data(problem, trajectories)
    _, log_lik, _, _, level = posterior_extras(spec, data, ModelContext(temperature=TEMPERATURE), samples,
                                                jax.random.key(0))
    assert level == "site" and list(log_lik) == ["expert_actions"]
    want = trajectory_log_likelihood(np.concatenate([np.zeros((N_ARMS, 1)), np.full((N_ARMS, 1), 0.3)], 1), data,
                                     temperature=2 * TEMPERATURE)
    np.testing.assert_allclose(log_lik["expert_actions"][0, 1], want, rtol=1e-10)


def _exactly_k(trajectories):
    """The trajectories with exactly K pulls at every step (the first K arms where a step has none)."""
    actions = np.asarray(trajectories.actions).copy()
    empty = actions.sum(-1) != BUDGET
    actions[empty] = 0
    actions[empty, :BUDGET] = 1
    return Trajectories(trajectories.states, actions, N_STATES, BUDGET)


def test_rewards_follow_the_monotone_model(map_fit, nuts_fit, vi_fit):
    for result in (map_fit, nuts_fit, vi_fit):
        posterior, table = result.idata.posterior, result.reward_table()
        assert table.dims == ("chain", "draw", "arm", "state") and list(table["state"].values) == list(
            posterior["state"].values)
        np.testing.assert_array_equal(table.values[..., 0], 0.0)
        np.testing.assert_allclose(table.values[..., 1:], posterior["increments"].values, rtol=1e-12)
        np.testing.assert_array_equal(posterior["rewards"].values, table.values[..., 1:])
        assert (posterior["increments"].values >= 0).all()


def test_fit_result_helpers(nuts_fit):
    assert nuts_fit.rewards().shape == (N_ARMS, N_STATES)
    np.testing.assert_allclose(nuts_fit.rewards("median"), np.median(nuts_fit.reward_draws(), axis=0))
    assert nuts_fit.reward_draws().shape == (SHORT_NUTS.num_chains * SHORT_NUTS.num_samples, N_ARMS, N_STATES)
    assert SHORT_NUTS.num_chains > 1  # draws in the order of xarray's stack over (chain, draw), chain by chain
    stacked = nuts_fit.reward_table().stack(sample=("chain", "draw")).transpose("sample", ...).values
    np.testing.assert_array_equal(nuts_fit.reward_draws(), stacked)
    summary = nuts_fit.summary()
    rewards = [label for label in summary.index if label.startswith("rewards[")]
    assert len(rewards) == N_ARMS * (N_STATES - 1)  # the anchored state-0 column is not reported
    assert all("silent" not in label.split(",")[-1] for label in rewards)
    # the rest are the parameters the diagnostics flagged (this short run has some)
    flagged = {p.quantity for p in nuts_fit.problems if p.quantity}
    assert set(summary.index) - set(rewards) == flagged - set(rewards)
    text = str(nuts_fit)
    assert "model='monotone'" in text and "method='nuts'" in text and "2 chain(s) x 20 draw(s)" in text


def test_loo_runs_on_the_result(nuts_fit):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # 40 draws: ArviZ may warn about Pareto k
        loo = az.loo(nuts_fit.idata, pointwise=True)
        waic = az.waic(nuts_fit.idata)
    assert np.isfinite(loo.elpd_loo) and loo.n_data_points == J * H * N_ARMS  # one point per decision
    assert loo.loo_i.shape == (J, H, N_ARMS)
    # elpd_loo cannot beat the in-sample log pointwise predictive density
    lppd = float(np.log(np.exp(nuts_fit.idata.log_likelihood["actions"]).mean(("chain", "draw"))).sum())
    assert loo.elpd_loo <= lppd + 1e-9 and waic.elpd_waic <= lppd + 1e-9


def test_arviz_summary_and_plots_work_as_arviz_users_expect(nuts_fit):
    """``az.summary(idata)`` on the whole posterior: no RuntimeWarning, no NaN (the anchored constant
    is not in the posterior); ``az.plot_ppc`` draws the simulated actions against the observed."""
    import matplotlib

    matplotlib.use("Agg")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        table = az.summary(nuts_fit.idata)
    assert not table.isna().any().any()
    assert len(table) == sum(nuts_fit.idata.posterior[name][0, 0].size for name in nuts_fit.idata.posterior.data_vars)
    axes = az.plot_ppc(nuts_fit.idata, num_pp_samples=10)
    assert np.ravel(axes)[0].figure is not None
    matplotlib.pyplot.close("all")


def test_one_chain_diagnostics_log_nothing(nuts_fit, map_fit, vi_fit):
    """A one-chain NUTS posterior: R-hat is not computed (ArviZ would log "Shape validation failed"
    for every variable), the problem says why; VI's and MAP's summaries log nothing either."""
    from bayes_rmab.inference.diagnose import diagnose

    records = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(record.getMessage())

    handler = Keep()
    logger = az._log if hasattr(az, "_log") else logging.getLogger("arviz")
    logger.addHandler(handler)
    try:
        problems = diagnose(nuts_fit.idata.sel(chain=[0]), "nuts")
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            vi_table, map_table = vi_fit.summary(), map_fit.summary()
    finally:
        logger.removeHandler(handler)
    assert records == []
    assert "one_chain" in {p.code for p in problems} and "rhat" not in {p.code for p in problems}
    assert "r_hat" not in vi_table.columns and "ess_bulk" in vi_table.columns
    assert list(map_table.columns) == ["mean"]  # one draw: the point itself
    np.testing.assert_allclose(map_table["mean"].values, map_fit.rewards()[:, 1], atol=1e-3)


def test_logged_weeks_are_the_time_coordinate(named, map_fit, problem, true_rewards, trajectories):
    """Trajectories that are the call logs' own weeks (the experts' edit, 'source_weeks' a..b) keep the
    week numbers: as ``time`` for one trajectory, as a ``week`` (trajectory, time) coordinate for several."""
    from bayes_rmab.inference.inference_data import coords

    logged = dataclasses.replace(named, attrs={"expert_method": "edit_weeks", "source_weeks": f"40..{40 + J * H - 1}"})
    callback = soft_k_l2_callback(problem, true_rewards, trajectories.states, temperature=TEMPERATURE)
    result, _ = quiet_fit(logged, method=MAP.seed(EPOCHS), temperature=TEMPERATURE, callback=callback)
    weeks = result.idata.log_likelihood["week"]
    assert weeks.dims == ("trajectory", "time")
    np.testing.assert_array_equal(weeks.values, 40 + np.arange(J * H).reshape(J, H))
    np.testing.assert_array_equal(result.idata.observed_data["week"].values, weeks.values)
    single = RMABDataset(problem, Trajectories(trajectories.states[:1], trajectories.actions[:1], N_STATES, BUDGET),
                         attrs={"expert_method": "edit_weeks", "source_weeks": f"7..{7 + H - 1}"})
    assert coords(single, None)["time"] == list(range(7, 7 + H))
    other = dataclasses.replace(single, attrs={"expert_method": "ideal_patterns", "source_weeks": "7..11"})
    assert coords(other, None)["time"] == list(range(H))  # simulated weeks are steps, not logged weeks


# --- files --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["map", "nuts"])
def test_save_and_load_round_trip(method, request, tmp_path):
    result = request.getfixturevalue(FITS[method])
    path = tmp_path / f"{method}.nc"
    assert result.save(path) == path
    loaded = load_fit(path)
    assert (loaded.method, loaded.model, loaded.problems) == (result.method, result.model, result.problems)
    assert set(loaded.idata.groups()) == set(result.idata.groups())
    for group in result.idata.groups():
        original, back = result.idata[group], loaded.idata[group]
        for name in original.data_vars:
            np.testing.assert_array_equal(back[name].values, original[name].values, err_msg=f"{group}/{name}")
            assert back[name].dims == original[name].dims
        for name in original.coords:
            np.testing.assert_array_equal(back[name].values, original[name].values, err_msg=f"{group}/{name}")
    assert loaded.idata.log_likelihood.attrs["pointwise"] == result.idata.log_likelihood.attrs["pointwise"]
    np.testing.assert_array_equal(loaded.reward_draws(), result.reward_draws())
    assert list(loaded.idata.posterior["arm"].values) == ARM_IDS
    assert loaded.idata.posterior.attrs["temperature"] == TEMPERATURE
    np.testing.assert_array_equal(loaded.rewards(), result.rewards())


def test_save_refuses_to_overwrite(map_fit, nuts_fit, tmp_path):
    path = tmp_path / "fit.nc"
    map_fit.save(path)
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="already exists"):
        nuts_fit.save(path)
    assert path.read_bytes() == before  # untouched
    assert load_fit(path).method == "map"
    nuts_fit.save(path, overwrite=True)
    assert load_fit(path).method == "nuts"
    assert [p.name for p in tmp_path.iterdir()] == ["fit.nc"]  # no temporary files left behind


def test_load_fit_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no fit file"):
        load_fit(tmp_path / "missing.nc")
    foreign = tmp_path / "foreign.nc"
    az.from_dict(posterior={"x": np.zeros((1, 3))}).to_netcdf(str(foreign), engine="h5netcdf")
    with pytest.raises(ValueError, match="not one written by bayes-rmab"):
        load_fit(foreign)


# --- seeds and warnings -------------------------------------------------------------------------------


@pytest.mark.parametrize("method", [MAP(max_epochs=5), MAP.seed(5), VI(num_steps=20, num_samples=5)], ids=str)
def test_second_fit_of_same_shaped_data_reuses_the_compiled_programs(method, problem, true_rewards):
    """The model is traced only while compiling: a second fit of other data, another temperature and a
    new callback with the same shapes must not trace it at all (a trace counter in a wrapped model),
    and still gives a different answer (the data really reached the compiled program)."""
    import types

    monotone = load_model("monotone")
    traces = 0

    def counted(data, context):
        nonlocal traces
        traces += 1
        return monotone.model(data, context)

    module = types.ModuleType("counted_monotone")
    module.model, module.DIMS, module.UNIDENTIFIED = counted, monotone.dims, monotone.unidentified
    module.init_values = monotone.init_values
    results = []
    for seed, temperature in ((3, 0.1), (4, 0.2)):
        other = rollout(jax.random.key(seed), problem, true_rewards, n_trajectories=J, horizon=H, temperature=0.1)
        callback = soft_k_l2_callback(problem, true_rewards, other.states, temperature=temperature)
        before = traces
        with counting_compiles() as counter:
            results.append(quiet_fit(problem, other, model=module, method=method, temperature=temperature, seed=seed,
                                     callback=callback)[0])
    assert before > 0 and traces == before  # the first fit traced; the second did not
    assert (counter.traces, counter.compiles) == (0, 0)  # nor anything else
    assert not np.allclose(results[0].rewards(), results[1].rewards())


def test_a_second_nuts_fit_of_same_shaped_data_compiles_nothing(nuts_runs):
    """numpyro's initialisation would recompile on every run (most of a small fit's time, and the
    executables pile up: memory grows fit after fit); `fit` compiles it once per model and shapes."""
    assert (nuts_runs.counter.traces, nuts_runs.counter.compiles) == (0, 0)


def test_same_seed_same_result_other_seed_different(nuts_runs):
    (first, _), (again, _), (other, _) = nuts_runs
    for group in ("posterior", "sample_stats", "log_likelihood", "posterior_predictive"):
        for name in first.idata[group].data_vars:
            np.testing.assert_array_equal(again.idata[group][name].values, first.idata[group][name].values)
    assert not np.allclose(other.idata.posterior["rewards"].values, first.idata.posterior["rewards"].values)


def test_bad_nuts_run_warns_and_lists_its_problems(nuts_runs):
    assert issubclass(FitWarning, UserWarning)  # shown by default, filterable by category
    for result, messages in nuts_runs:
        assert result.problems, "a 5-warmup, 20-draw run must not pass the diagnostics"
        assert messages == result.problems  # one FitWarning per problem, in order
        assert any("ESS" in problem for problem in result.problems)
        assert json.loads(result.idata.posterior.attrs["bayes_rmab_problems"]) == result.problems
        assert "warning:" in str(result)


def test_map_records_loss_and_soft_k_l2_per_epoch(map_fit, problem, trajectories, true_rewards):
    history = map_fit.idata.fit_history
    assert history["loss"].dims == ("epoch",) and history["loss"].size == EPOCHS
    assert history["gradient_norm"].size == EPOCHS and (history["gradient_norm"] > 0).all()
    assert history.attrs["stop"] == "max_epochs" and history.attrs["updates"] == EPOCHS
    assert history["soft_k_l2"].dims == ("epoch_with_start",) and history["soft_k_l2"].size == EPOCHS + 1
    assert np.isfinite(history["loss"]).all() and np.isfinite(history["soft_k_l2"]).all()
    assert float(history["loss"][-1]) < float(history["loss"][0])
    np.testing.assert_allclose(map_fit.idata.constant_data["true_rewards"], true_rewards)

    def metric(rewards):  # the seed's soft-k L2 over the observed joint states, from bayes_rmab.core.metrics
        policy = lambda r: soft_pull_probabilities(  # noqa: E731
            problem.transitions, np.asarray(r, np.float64), trajectories.states, budget=BUDGET, discount=DISCOUNT,
            temperature=TEMPERATURE,
        )
        return float(np.mean(np.linalg.norm(np.asarray(policy(true_rewards)) - np.asarray(policy(rewards)), axis=-1)))

    start = np.zeros((N_ARMS, N_STATES))
    start[:, 1] = 0.1  # the monotone model's MAP start: increments of 10% of the reward scale
    np.testing.assert_allclose(float(history["soft_k_l2"][0]), metric(start), rtol=1e-8)
    np.testing.assert_allclose(float(history["soft_k_l2"][-1]), metric(map_fit.rewards()), rtol=1e-8)


def test_map_is_a_point_and_vi_a_cloud(map_fit, vi_fit):
    assert map_fit.idata.posterior.sizes["draw"] == 1
    assert float(vi_fit.idata.posterior["increments"].std()) > 0
    assert vi_fit.idata.fit_history["loss"].size == SHORT_VI.num_steps


# --- models by name and by path -----------------------------------------------------------------------

TINY_MODEL = '''
"""A user's copy of the monotone contract: half-normal increments, sampled directly."""
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

from bayes_rmab.core.likelihood import expert_factor

DIMS = {"steps": ["arm", "increment"], "rewards": ["arm", "state"]}


def model(data, context):
    n_arms, n_states = data.transitions.shape[:2]
    with numpyro.plate("increment", n_states - 1, dim=-1), numpyro.plate("arm", n_arms, dim=-2):
        steps = numpyro.sample("steps", dist.HalfNormal(context.reward_scale))
    rewards = jnp.concatenate([jnp.zeros_like(steps[:, :1]), jnp.cumsum(steps, axis=1)], axis=1)
    numpyro.deterministic("rewards", rewards)
    expert_factor(rewards, data, temperature=context.temperature, kind=context.kind)


def init_values(data, context):
    n_arms, n_states = data.transitions.shape[:2]
    return {"steps": jnp.full((n_arms, n_states - 1), 0.1)}
'''


def test_model_given_by_file_path(tmp_path, problem, trajectories, map_fit):
    path = tmp_path / "my_model.py"
    path.write_text(TINY_MODEL)
    result, _ = quiet_fit(RMABDataset(problem, trajectories, arm_ids=ARM_IDS), model=path, method=MAP.seed(EPOCHS),
                          temperature=TEMPERATURE)
    assert result.model == "my_model"
    assert result.idata.posterior.attrs["bayes_rmab_model_source"] == str(path)
    assert result.idata.posterior["steps"].dims == ("chain", "draw", "arm", "increment")
    # the same prior, start and likelihood as the built-in monotone model: the same MAP in reward space?
    # Not exactly (AutoDelta's mode depends on the parameterisation), but the data favour the same arms
    assert np.argmax(result.rewards()[:, 1]) == np.argmax(map_fit.rewards()[:, 1])
    assert load_model(str(path)).name == "my_model"  # a str path works too


def test_model_file_name_attribute_and_missing_model(tmp_path):
    named = tmp_path / "named.py"
    named.write_text(TINY_MODEL + '\nNAME = "tiny monotone"\n')
    assert load_model(named).name == "tiny monotone"
    empty = tmp_path / "empty.py"
    empty.write_text("DIMS = {}\n")
    with pytest.raises(ValueError, match="defines no function `model"):
        load_model(empty)
    with pytest.raises(ValueError, match="path of a .py model file"):
        load_model(tmp_path / "absent.py")
    not_python = tmp_path / "model.txt"
    not_python.write_text(TINY_MODEL)
    with pytest.raises(ValueError, match="path of a .py model file"):
        load_model(not_python)


def test_bad_model_name_is_a_clear_error(problem, trajectories):
    with pytest.raises(ValueError, match=r"one of the built-in models \('monotone'.*got 'monotnoe'"):
        fit(problem, trajectories, model="monotnoe", progress_bar=False)


def test_builtin_models_load_from_the_checkout(monkeypatch):
    """With the repository on PYTHONPATH there is no ``bayes_rmab.models`` package: the loader reads ``models/``."""
    if modelling._installed_models() and not (Path(modelling.__file__).parents[2] / "models").is_dir():
        # running against an installed package (as CI does): there is no checkout to fall back on
        assert load_model("monotone").model.__module__ == "bayes_rmab.models.monotone"
        return
    monkeypatch.setattr(modelling, "_installed_models", lambda: False)
    for name in BUILTIN_MODELS:
        spec = load_model(name)
        assert Path(spec.source) == REPOSITORY / "models" / f"{name}.py"
        assert spec.name == name and callable(spec.model)
    assert load_model("monotone").unidentified == ("z",)
    assert callable(load_model("features").predict)


def test_builtin_models_load_from_an_installed_package(tmp_path):
    """The installed layout (pyproject maps ``models/`` to ``bayes_rmab.models``), rebuilt by copying, in a fresh
    interpreter that cannot see the checkout."""
    site = tmp_path / "site"
    ignore = shutil.ignore_patterns("__pycache__")
    shutil.copytree(REPOSITORY / "bayes_rmab", site / "bayes_rmab", ignore=ignore)
    shutil.copytree(REPOSITORY / "models", site / "bayes_rmab" / "models", ignore=ignore)
    code = textwrap.dedent(
        """
        import json
        from bayes_rmab.inference.modelling import BUILTIN_MODELS, _installed_models, load_model
        specs = [load_model(name) for name in BUILTIN_MODELS]
        print(json.dumps([_installed_models(), [[s.name, s.source, s.model.__module__] for s in specs]]))
        """
    )
    environment = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu"}
    completed = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=environment, capture_output=True,
                               text=True, timeout=300)
    assert completed.returncode == 0, completed.stderr
    installed, specs = json.loads(completed.stdout.strip().splitlines()[-1])
    assert installed
    for (name, source, module), builtin in zip(specs, BUILTIN_MODELS):
        assert name == builtin
        assert module == f"bayes_rmab.models.{builtin}"
        assert Path(source) == site / "bayes_rmab" / "models" / f"{builtin}.py"


# --- bad inputs ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("temperature", [-0.1, 0.0, float("nan")])
def test_temperature_must_be_positive(problem, trajectories, temperature):
    with pytest.raises(ValueError, match="temperature must be positive"):
        fit(problem, trajectories, temperature=temperature, progress_bar=False)


def test_unknown_method(problem, trajectories):
    with pytest.raises(ValueError, match=r"method must be MAP\(...\), VI\(...\), NUTS\(...\) or one of \('map', 'nuts', 'vi'\); got 'mcmc'"):
        fit(problem, trajectories, method="mcmc", progress_bar=False)


def test_a_setting_of_another_method_is_an_error(problem, trajectories):
    """Settings belong to their method: MAP has no chains, NUTS no epochs, and fit takes none of them."""
    with pytest.raises(TypeError, match="num_chains"):
        MAP(num_chains=4)
    with pytest.raises(TypeError, match="max_epochs"):
        NUTS(max_epochs=30)
    with pytest.raises(TypeError, match="guide"):
        MAP(guide="normal")
    with pytest.raises(TypeError, match="num_epochs"):
        fit(problem, trajectories, method=MAP(), num_epochs=30, progress_bar=False)
    with pytest.raises(ValueError, match="takes no learning_rate"):
        MAP(learning_rate=0.1)
    with pytest.raises(ValueError, match="warmup_epochs=...\\) applies to optimizer='lbfgs'"):
        MAP(optimizer="adam", learning_rate=0.1, warmup_epochs=5)
    with pytest.raises(ValueError, match=r"MAP\(max_epochs=...\) must be a positive integer"):
        MAP(max_epochs=0)
    with pytest.raises(ValueError, match="target_accept_prob"):
        NUTS(target_accept_prob=1.5)
    with pytest.raises(ValueError, match="callback applies to MAP and VI"):
        fit(problem, trajectories, method=SHORT_NUTS, callback=lambda rewards: {}, progress_bar=False)


def test_method_objects_are_hashable_and_strings_are_their_defaults():
    assert hash(MAP()) == hash(MAP()) and MAP() == MAP() and MAP() != MAP.seed()
    assert {MAP(), MAP(), VI(), NUTS()} == {MAP(), VI(), NUTS()}
    from bayes_rmab.inference.methods import as_method

    assert (as_method("map"), as_method("vi"), as_method("nuts")) == (MAP(), VI(), NUTS())
    assert MAP.seed() == MAP(optimizer="adam", learning_rate=0.1, max_epochs=30, tolerance=None, loss_tolerance=None)


def test_data_side_fields_come_from_the_dataset(problem, trajectories):
    """Groups, features, ids and names are the dataset's: a dataset plus trajectories, or no trajectories, is refused."""
    dataset = RMABDataset(problem, trajectories)
    with pytest.raises(ValueError, match="takes its trajectories from the dataset"):
        fit(dataset, trajectories, progress_bar=False)
    with pytest.raises(TypeError, match="needs an RMABDataset, or an RMAB"):
        fit(trajectories, progress_bar=False)
    with pytest.raises(TypeError, match="groups"):
        fit(problem, trajectories, model="hierarchical", groups=["a", "b", "a", "b"], progress_bar=False)


def test_missing_trajectories_and_unknown_kind(problem, trajectories):
    with pytest.raises(ValueError, match="needs expert trajectories"):
        fit(problem, progress_bar=False)
    with pytest.raises(ValueError, match="kind must be one of"):
        fit(problem, trajectories, kind="softmax", method=MAP(max_epochs=2), progress_bar=False)


def test_inference_does_not_import_metrics():
    """Tracking a metric is the caller's callback: the inference layer stands without the metrics module."""
    code = "import sys, bayes_rmab.inference.fitting; print('bayes_rmab.core.metrics' in sys.modules)"
    completed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                               env={"PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPOSITORY)})
    assert completed.returncode == 0, completed.stderr
    assert completed.stdout.strip().splitlines()[-1] == "False"
