"""The DF-IRL kernel (`bayes_rmab.inference.dfirl`) and the convergence of MAP and VI fits.

References: the documented example loop, run as written; `dfirl_run` against that loop; the optimum
L-BFGS stops at against a long run of a different optimiser (Adam with a decaying step) on the smooth
unconstrained model; and the diagnostics against loss histories built by hand (rising, oscillating,
still falling, flat but noisy), whose verdicts are known by construction.
"""

from __future__ import annotations

import contextlib
import io
import re
import warnings

import jax
import numpy as np
import optax
import pytest

import bayes_rmab as br
from bayes_rmab.inference import dfirl
from bayes_rmab.inference._arviz import az
from bayes_rmab.inference.diagnose import diagnose
from bayes_rmab.inference.modelling import BUILTIN_MODELS


def quiet_fit(*args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return br.fit(*args, progress_bar=False, **kwargs)


def small_dataset(n_arms, *, seed=0, budget=None):
    keys = jax.random.split(jax.random.key(seed), 4)
    budget = budget or max(1, n_arms // 4)
    problem = br.random_rmab(keys[0], n_arms, 2, budget=budget, discount=0.9)
    truth = br.random_rewards(keys[1], n_arms, 2)
    expert = br.rollout(keys[2], problem, truth, n_trajectories=3, horizon=8, temperature=0.1)
    groups = np.array(["a", "b"])[np.arange(n_arms) % 2]
    features = np.asarray(jax.random.normal(keys[3], (n_arms, 2)))
    return br.RMABDataset(problem, expert, risk_groups=groups, features=features, true_rewards=truth)


# --- the kernel ------------------------------------------------------------------------------------------


def test_the_documented_example_loop_runs():
    """The module docstring's user-written loop, executed as printed."""
    code = dfirl.__doc__.split("::", 1)[1]
    code = "\n".join(line[4:] for line in code.splitlines())
    printed = io.StringIO()
    namespace = {}
    with contextlib.redirect_stdout(printed):
        exec(compile(code, "dfirl-example", "exec"), namespace)
    steps, reason, gradient = printed.getvalue().split()
    assert reason in ("gradient", "loss") and 0 < int(steps) < 200
    assert namespace["rewards"].shape == (20, 2)
    assert (np.asarray(namespace["rewards"])[:, 1] >= 0).all()  # the monotone model's increments

    # dfirl_run does the same steps inside one scan, and a stopped state stays where it is
    state = br.dfirl_init(namespace["data"], namespace["context"], model=namespace["spec"].model,
                          method=namespace["method"],
                          init_values=namespace["spec"].init_values(namespace["data"], namespace["context"]))
    state, info = br.dfirl_run(state, namespace["data"], namespace["context"], model=namespace["spec"].model,
                               method=namespace["method"], num_steps=int(steps) + 5, even=namespace["even"])
    assert int(state.step) == int(steps) and br.STOP_REASONS[int(state.stop)] == reason
    np.testing.assert_allclose(br.dfirl_rewards(state, namespace["data"], namespace["context"],
                                                model=namespace["spec"].model), namespace["rewards"], rtol=1e-6)
    assert np.all(np.asarray(info.loss)[int(steps):] == np.asarray(info.loss)[int(steps)])


def test_the_kernel_is_jittable_and_vmappable():
    """Pure functions of arrays: a vmap over two temperatures inside a user's jit runs and differs."""
    dataset = small_dataset(6)
    spec = br.load_model("unconstrained")
    data = br.expert_data(dataset.problem, dataset.trajectories)
    method = br.MAP(max_epochs=40)

    @jax.jit
    def solve(temperature):
        context = br.ModelContext(temperature=temperature)
        state = br.dfirl_init(data, context, model=spec.model, method=method, init_values=spec.init_values(data, context))
        state, _ = br.dfirl_run(state, data, context, model=spec.model, method=method, num_steps=40)
        return br.dfirl_rewards(state, data, context, model=spec.model)

    rewards = jax.vmap(solve)(np.array([0.1, 0.3]))
    assert rewards.shape == (2, 6, 2) and np.isfinite(rewards).all()
    assert not np.allclose(rewards[0], rewards[1])


def test_lbfgs_stops_at_a_minimum_a_long_adam_run_cannot_improve():
    """The soft-top-k likelihood is not convex (different starts can end in different minima), so the
    reference is local: 3,000 Adam steps with a decaying step size, started where L-BFGS stopped by its
    gradient rule, lower the loss by no more than rounding and move the rewards by little."""
    dataset = small_dataset(8, seed=3)
    spec = br.load_model("unconstrained")
    data = br.expert_data(dataset.problem, dataset.trajectories)
    context = br.ModelContext(temperature=0.1)
    state = br.dfirl_init(data, context, model=spec.model, method=br.MAP(), init_values=spec.init_values(data, context))
    state, info = br.dfirl_run(state, data, context, model=spec.model, method=br.MAP(), num_steps=300)
    steps = int(state.step)
    assert br.STOP_REASONS[int(state.stop)] == "gradient" and steps < 100
    lbfgs_loss, lbfgs_rewards = float(info.loss[steps]), br.dfirl_rewards(state, data, context, model=spec.model)
    adam = br.MAP(optimizer=optax.adam(optax.exponential_decay(0.01, 500, 0.5)), max_epochs=3000, tolerance=None,
                  loss_tolerance=None)
    polished = br.dfirl_init(data, context, model=spec.model, method=adam,
                             init_values={"free_rewards": lbfgs_rewards[:, 1:]})
    polished, polished_info = br.dfirl_run(polished, data, context, model=spec.model, method=adam, num_steps=3000)
    assert float(np.min(polished_info.loss)) >= lbfgs_loss - 1e-6
    np.testing.assert_allclose(br.dfirl_rewards(polished, data, context, model=spec.model), lbfgs_rewards, atol=1e-3)


# --- MAP converges by default -----------------------------------------------------------------------------


@pytest.mark.parametrize("n_arms", [2, 12])
@pytest.mark.parametrize("model", BUILTIN_MODELS)
def test_default_map_converges_on_every_builtin_model(model, n_arms):
    result = quiet_fit(small_dataset(n_arms, seed=n_arms), model=model)
    history = result.idata.fit_history
    assert history.attrs["stop"] in ("gradient", "loss"), dict(history.attrs)
    assert history.attrs["updates"] < history.attrs["max_epochs"]
    assert result.problems == []
    assert np.isfinite(result.rewards()).all()


def heuristic_dataset(n_arms, budget, *, seed, n_states=2, n_trajectories=3, horizon=10):
    """Issue 22's problem: random rows with pulling helping, and an expert that pulls the ``budget`` arms
    with the highest ``state + 0.9 * uniform`` (not a Whittle policy: some arms' data push their
    increment below zero)."""
    rng = np.random.default_rng(seed)
    problem = br.random_rmab(jax.random.key(seed), n_arms, n_states, budget=budget, discount=0.9)
    transitions = np.asarray(problem.transitions)
    states = np.zeros((n_trajectories, horizon, n_arms), int)
    actions = np.zeros_like(states)
    for j in range(n_trajectories):
        state = rng.integers(0, n_states, n_arms)
        for h in range(horizon):
            states[j, h] = state
            actions[j, h, np.argsort(-(state + 0.9 * rng.uniform(size=n_arms)))[:budget]] = 1
            rows = transitions[np.arange(n_arms), state, actions[j, h]]
            state = (rows.cumsum(-1) > rng.uniform(size=(n_arms, 1))).argmax(-1)
    return problem, br.Trajectories(states, actions, n_states=n_states, budget=budget)


def test_map_holds_an_increment_the_data_push_to_zero_at_the_kink():
    """Issue 22: with half-normal increments ``scale * |z|`` an arm whose data push its increment below
    zero has its mode at ``z = 0``, a kink where the gradient is ``+-c`` and never vanishes; L-BFGS
    crept towards it (on this problem the loss rule stopped it, gradient 0.037; at N = 1,000 it ran
    out of 1,000 epochs at 4.8).  Now the coordinate is held at exactly zero and the gradient rule
    holds.  Reference for the optimum along it: the loss by hand at ``z = +-1e-4`` is higher."""
    problem, trajectories = heuristic_dataset(5, 1, seed=2)
    result = quiet_fit(problem, trajectories, model="monotone")
    attrs = result.idata.fit_history.attrs
    assert attrs["stop"] == "gradient" and attrs["final_gradient_norm"] <= 1e-3, dict(attrs)
    assert attrs["held_at_zero"] == 1 and result.problems == []
    z = result.idata.posterior["z"].values[0, 0]  # (N, 1)
    (arm,) = np.flatnonzero(z[:, 0] == 0)
    assert result.idata.posterior["increments"].values[0, 0, arm, 0] == 0

    from bayes_rmab.inference.dfirl import _objective

    spec = br.load_model("monotone")
    data = br.expert_data(problem, trajectories)
    context = br.ModelContext(temperature=0.1)
    _, loss, _ = _objective(spec.model, data, context)
    at = {"z_auto_loc": jax.numpy.asarray(z)}
    for step in (1e-4, -1e-4):
        moved = {"z_auto_loc": at["z_auto_loc"].at[arm, 0].set(step)}
        assert float(loss(moved)) > float(loss(at))

    # the lognormal prior has no kink: nothing is held, and Adam (the seed's DF-IRL) is not projected
    assert spec.even_sites(br.ModelContext(0.1, options={"increment_prior": "lognormal"})) == ()
    assert not dfirl._projects(br.MAP.seed(), ("z",)) and dfirl._projects(br.MAP(), ("z",))


def test_a_projected_step_keeps_the_value_and_gradient_at_the_point_it_ends_on():
    """The line search evaluates the loss at the projected point (straight through the projection), so
    what it stores is the value and gradient where the step ends: the next step need not compute them
    again (at 10^6 arms some increment crosses zero at every update).  Reference: the loss and its
    gradient recomputed at the state's parameters, after every step in which a coordinate landed at 0."""
    problem, trajectories = heuristic_dataset(60, 6, seed=3)
    spec = br.load_model("monotone")
    data = br.expert_data(problem, trajectories)
    context = br.ModelContext(temperature=0.1)
    method = br.MAP(warmup_epochs=0)
    even = spec.even_sites(context)
    _, loss, _ = dfirl._objective(spec.model, data, context)
    fresh = jax.jit(jax.value_and_grad(loss))
    step = jax.jit(lambda state: dfirl.dfirl_step(state, data, context, model=spec.model, method=method, even=even))
    state = dfirl.dfirl_init(data, context, model=spec.model, method=method, init_values=spec.init_values(data, context))
    landed = 0
    for _ in range(40):
        before = np.asarray(state.params["z_auto_loc"])
        state, _ = step(state)
        after = np.asarray(state.params["z_auto_loc"])
        if int(state.stop):
            break
        if np.any((after == 0) & (before != 0)):
            landed += 1
            value, gradient = fresh(state.params)
            stored = optax.tree_utils.tree_get(state.optimizer_state, "value")
            stored_gradient = optax.tree_utils.tree_get(state.optimizer_state, "grad")
            np.testing.assert_allclose(float(stored), float(value), rtol=1e-12)
            np.testing.assert_allclose(stored_gradient["z_auto_loc"], gradient["z_auto_loc"], rtol=1e-9, atol=1e-12)
    assert landed >= 1, "no step projected a coordinate to zero: the test does not test the projection"


@pytest.mark.slow  # compiling MAP with joint transitions: 97 s at load 10 on 2 cores
def test_hierarchical_map_spread_is_interior_with_uncertain_transitions(tmp_path):
    """The demo's path (logs, estimated Dirichlet rows, joint transitions).  With ``u = sigma z`` held, MAP's
    ``z`` term ``-|u|^2 / (2 sigma^2)`` grows with the spread without end: under the earlier
    ``Uniform(0, 0.5)`` every group's spread ran onto 0.5 (0.49999 here; on the full demo MAP never
    converged).  ``0.5 Beta(2, 2)``'s log density falls to -inf at both bounds, so the mode is interior."""
    from bayes_rmab.workflow.cohort import demo_cohort, write_demo_csvs
    from bayes_rmab.workflow.ingest import read_logs
    from bayes_rmab.workflow.pipeline import EditWeeks, build_dataset

    cohort = demo_cohort(0, n_per_group=(6, 8, 6), weeks=12, current_rule="weighted")
    logs = read_logs(*write_demo_csvs(tmp_path, cohort, 1), budget=cohort.problem.budget)
    dataset = build_dataset(logs, EditWeeks(), budget=cohort.problem.budget, discount=cohort.problem.discount)
    result = quiet_fit(dataset, model="hierarchical")
    assert "transitions" in result.idata.posterior  # inferred jointly
    assert result.idata.fit_history.attrs["stop"] in ("gradient", "loss") and result.problems == []
    spread = result.idata.posterior["group_spread"].values
    assert np.all((spread > 0.05) & (spread < 0.45)), spread


def test_map_that_runs_out_of_epochs_is_a_problem():
    """Adam with a far too large step on the hierarchical model: it never meets the gradient rule."""
    result = quiet_fit(small_dataset(12, seed=1), model="hierarchical",
                       method=br.MAP(optimizer="adam", learning_rate=2.0, max_epochs=40))
    assert result.idata.fit_history.attrs["stop"] == "max_epochs"
    assert len(result.problems) == 1 and result.problems[0].startswith("MAP did not converge in 40 epochs")
    # and it says where the largest gradient component is (a site and its index)
    where = result.idata.fit_history.attrs["largest_gradient_at"]
    assert re.fullmatch(r"\w+\[[0-9, ]*\]", where) and f"at {where} > tolerance" in result.problems[0]


def fake_idata(loss, **attrs):
    idata = az.from_dict(posterior={"rewards": np.zeros((1, 1, 2, 2))})
    import xarray as xr

    idata.add_groups({"fit_history": xr.Dataset({"loss": ("epoch", np.asarray(loss, float))}, attrs=attrs)})
    return idata


def test_map_diagnostics_read_the_loss_curve():
    epochs = np.arange(100.0)
    settled = 50 + 10 * np.exp(-epochs / 5)
    assert diagnose(fake_idata(settled, stop="max_epochs"), "map") == []  # no rule (seed): a flat end is fine
    assert diagnose(fake_idata(settled, stop="loss", tolerance=1e-3), "map") == []
    rising = np.concatenate([settled[:90], 50 + 0.5 * np.arange(10)])
    assert "rose" in diagnose(fake_idata(rising, stop="max_epochs"), "map")[0]
    oscillating = settled + 5 * (-1.0) ** epochs
    assert "oscillates by up to 10" in diagnose(fake_idata(oscillating, stop="max_epochs"), "map")[0]
    falling = 1000 - 5 * epochs
    assert "still fell" in diagnose(fake_idata(falling, stop="max_epochs"), "map")[0]
    unconverged = diagnose(fake_idata(oscillating, stop="max_epochs", tolerance=1e-3, final_gradient_norm=2.5), "map")
    assert re.search(r"did not converge in 100 epochs: .* 2.5 > tolerance 0.001, and the loss oscillates", unconverged[0])
    assert diagnose(fake_idata(np.r_[settled[:50], np.nan]), "map") == ["the loss became non-finite during optimisation"]


# --- VI: the ELBO's plateau, noise allowed for ------------------------------------------------------------


def test_vi_plateau_check_allows_for_noise():
    """Flat with Monte Carlo noise (sd 5): no problem; the same noise on a slow downward drift: a problem."""
    noise = np.random.default_rng(0).normal(0, 5, 2000)
    assert diagnose(fake_idata(1000 + noise), "vi") == []
    drifting = 1000 + noise - np.linspace(0, 40, 2000)
    (problem,) = diagnose(fake_idata(drifting), "vi")
    assert "fell by" in problem and "has not reached a plateau" in problem


def test_unconverged_vi_is_a_problem_and_a_long_run_is_not():
    dataset = small_dataset(6, seed=2)
    short = quiet_fit(dataset, method=br.VI(num_steps=40, num_samples=10))
    assert any("has not reached a plateau" in p for p in short.problems)
    long = quiet_fit(dataset, method=br.VI(num_steps=4000, num_samples=10))
    assert not any("plateau" in p for p in long.problems)


@pytest.mark.parametrize("guide", ["normal", "lowrank"])
def test_vi_with_numpyros_own_guides_runs(guide):
    """Every guide `VI` accepts builds and draws (the names reach numpyro's guides)."""
    result = quiet_fit(small_dataset(6, seed=4), model="unconstrained",
                       method=br.VI(num_steps=20, num_samples=5, guide=guide))
    assert result.idata.posterior["free_rewards"].shape[:2] == (1, 5)


@pytest.mark.slow  # statistical, about 14 s
def test_vi_low_rank_guide_gives_correlated_draws():
    """``VI(guide="lowrank")``: the draws of two arms' increments are not independent by construction."""
    result = quiet_fit(small_dataset(6, seed=4), model="unconstrained",
                       method=br.VI(num_steps=300, num_samples=200, guide="lowrank"))
    draws = result.idata.posterior["free_rewards"].values.reshape(200, -1)
    assert draws.shape == (200, 6) and np.isfinite(draws).all()
    correlations = np.corrcoef(draws.T)[np.triu_indices(6, 1)]
    assert np.abs(correlations).max() > 0.2  # mean-field draws of 200 would rarely reach this for every seed
