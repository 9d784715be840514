"""Transitions as uncertain quantities: the record of the call logs, the closed-form 2-state indices,
the prior strength learnt from the logs, and the likelihood with latent transitions.

References: the brute-force Whittle bisection of `tests/reference.py` (exact MDP solves), central
finite differences, and a Dirichlet-multinomial log-likelihood written out with `math.lgamma`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference

import bayes_rmab as br
from bayes_rmab.core.data import RMABDataset, load_dataset, save_dataset
from bayes_rmab.workflow.ingest import estimate_prior_strength, estimate_transitions, logs_to_dataset
from bayes_rmab.core.likelihood import expert_data, non_indexable_count, trajectory_log_likelihood, with_transitions
from bayes_rmab.core.simulate import flat_draws, random_transitions
from bayes_rmab.workflow.ingest import simulate_call_logs
from bayes_rmab.core.whittle import two_state_tables, whittle

TEMPERATURE = 0.1


def random_rows(rng, n_arms, n_states, concentration=1.0):
    """Any transitions (pulling may be worse than resting): (N, M, 2, M)."""
    return rng.dirichlet(np.full(n_states, concentration), size=(n_arms, n_states, 2))


# --- closed-form 2-state tables ---------------------------------------------------------------------


@pytest.mark.parametrize("discount", [0.5, 0.9, 0.99])
def test_two_state_closed_form_equals_brute_force(discount):
    """Both tables against the bisection reference, to 1e-8, for arms where a call may help or hurt."""
    transitions = random_rows(np.random.default_rng(0), 12, 2)
    tables = np.asarray(two_state_tables(transitions, discount).indices)
    for arm in range(len(transitions)):
        for direction, rewards in enumerate(([0.0, 1.0], [1.0, 0.0])):
            want = reference.brute_force_whittle(transitions[arm : arm + 1], np.array([rewards]), discount)[0]
            np.testing.assert_allclose(tables[arm, direction], want, rtol=0, atol=1e-8)


def test_two_state_closed_form_gradient_in_transitions():
    """d/dP of the tables equals central finite differences (step 1e-6, tolerance 1e-6) and the general
    solver's implicit gradient (1e-9), for perturbations that keep every row a distribution."""
    rng = np.random.default_rng(1)
    transitions = random_rows(rng, 6, 2, concentration=3.0)
    weights = rng.normal(size=(6, 2, 2))
    direction = rng.normal(size=transitions.shape)
    direction -= direction.mean(-1, keepdims=True)  # rows keep summing to 1

    def total(p):
        return jnp.sum(two_state_tables(p, 0.9).indices * weights)

    gradient = jax.grad(total)(jnp.asarray(transitions))
    step = 1e-6
    numeric = (total(transitions + step * direction) - total(transitions - step * direction)) / (2 * step)
    np.testing.assert_allclose(jnp.sum(gradient * direction), numeric, rtol=1e-6, atol=1e-6)

    def general(p):
        unit = jnp.array([[0.0, 1.0], [1.0, 0.0]])
        return sum(
            jnp.sum(whittle(p, jnp.broadcast_to(unit[d], (6, 2)), 0.9).indices * weights[:, d]) for d in range(2)
        )

    np.testing.assert_allclose(
        jnp.sum(jax.grad(general)(jnp.asarray(transitions)) * direction), jnp.sum(gradient * direction), rtol=1e-9
    )


# --- the record of the call logs in a dataset ---------------------------------------------------------


def logged_dataset(seed=0, n_arms=12, weeks=20, prior_strength="estimate"):
    key = jax.random.key(seed)
    transitions = random_transitions(key, n_arms, 2)
    groups = np.array(["high", "low", "high"] * (n_arms // 3))
    logs = simulate_call_logs(jax.random.fold_in(key, 1), transitions, weeks=weeks, call_rate=0.3, risk_groups=groups)
    estimate = estimate_transitions(logs, prior_strength=prior_strength)
    problem = br.RMAB(estimate.transitions, 2, 0.9)
    experts = br.rollout(jax.random.fold_in(key, 2), problem, np.tile([0.0, 1.0], (n_arms, 1)), n_trajectories=2,
                         horizon=4, temperature=TEMPERATURE)
    return logs_to_dataset(logs, estimate, budget=2, discount=0.9, trajectories=experts), estimate


def test_ingest_records_counts_and_dirichlet_parameters(tmp_path):
    dataset, estimate = logged_dataset()
    np.testing.assert_array_equal(dataset.transition_counts, estimate.counts)
    np.testing.assert_array_equal(dataset.transition_concentration, estimate.alpha)
    np.testing.assert_array_equal(dataset.group_transitions, estimate.group_transitions)
    assert dataset.transition_prior_strength == estimate.prior_strength
    loaded = load_dataset(save_dataset(dataset, tmp_path / "d.nc"))
    for name in ("transition_counts", "transition_concentration", "group_transitions"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(dataset, name))
    assert loaded.transition_prior_strength == dataset.transition_prior_strength
    assert loaded.to_xarray()["group"].values.tolist() == ["high", "low"]  # first appearance, as written


def replaced(dataset, **fields):
    keep = dict(risk_groups=dataset.risk_groups, transition_counts=dataset.transition_counts,
                transition_concentration=dataset.transition_concentration,
                group_transitions=dataset.group_transitions)
    return RMABDataset(dataset.problem, dataset.trajectories, **{**keep, **fields})


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: dict(transition_counts=d.transition_counts - 100), r"transition_counts\[0, 0, 0, 0\] = -\d+ is negative"),
        (lambda d: dict(transition_counts=d.transition_counts + 0.5), "not a whole number"),
        (lambda d: dict(transition_concentration=-d.transition_concentration), r"transition_concentration\[0, 0, 0, 0\].*not positive"),
        (lambda d: dict(transition_concentration=d.transition_concentration * np.array([1.0, 2.0])),
         r"transition_concentration\[0, 0, 0, :\] has mean .* transitions\[0, 0, 0, :\]"),
        (lambda d: dict(transition_counts=d.transition_counts + 1000), "below the observed count"),
        (lambda d: dict(transition_counts=d.transition_counts[:, :1]), r"transition_counts must have shape \(N, M, 2, M\)"),
        (lambda d: dict(group_transitions=d.group_transitions[:1]), "G=2 risk groups"),
        (lambda d: dict(group_transitions=d.group_transitions * 2), "summing to 1"),
        (lambda d: dict(risk_groups=None), "group_transitions is given but risk_groups is None"),
    ],
)
def test_bad_transition_records_are_named(change, message):
    dataset, _ = logged_dataset()
    with pytest.raises(ValueError, match=message):
        replaced(dataset, **change(dataset))


def test_prior_strength_is_the_dirichlet_multinomial_maximum():
    """The grid maximum of a log-likelihood written out with math.lgamma; over-dispersed rows give a
    small strength, rows that agree with their prior a large one; no informative row: the fallback."""
    rng = np.random.default_rng(4)
    prior = np.full((30, 2, 2, 2), 0.5)

    def by_hand(counts, w):
        total = 0.0
        for row, p in zip(counts.reshape(-1, 2), prior.reshape(-1, 2)):
            if row.sum() >= 2:
                total += math.lgamma(w) - math.lgamma(w + row.sum())
                total += sum(math.lgamma(w * q + n) - math.lgamma(w * q) for q, n in zip(p, row))
        return total

    spread = rng.binomial(6, rng.choice([0.05, 0.95], size=(30, 2, 2)))  # arms far from the shared row
    counts = np.stack([6 - spread, spread], -1)
    got = estimate_prior_strength(counts, prior)
    grid = np.geomspace(0.5, 1000.0, 80)
    assert got == grid[np.argmax([by_hand(counts, w) for w in grid])]
    assert got < 2
    alike = rng.binomial(6, 0.5, size=(30, 2, 2))
    assert estimate_prior_strength(np.stack([6 - alike, alike], -1), prior) > 20
    assert estimate_prior_strength(np.zeros((30, 2, 2, 2)), prior, fallback=7.0) == 7.0


def test_simulated_logs_follow_their_transitions():
    """Frequencies of 20,000 simulated moves within 4.5 binomial standard errors (false alarm < 1e-4 per cell)."""
    transitions = np.array([[[[0.9, 0.1], [0.4, 0.6]], [[0.3, 0.7], [0.1, 0.9]]]] * 50)
    logs = simulate_call_logs(jax.random.key(3), transitions, weeks=400, call_rate=0.5)
    states, calls = logs.states, logs.calls
    counts = np.zeros((2, 2, 2))
    np.add.at(counts, (states[:-1].ravel(), calls[:-1].ravel(), states[1:].ravel()), 1)
    frequencies = counts[..., 1] / counts.sum(-1)
    error = np.sqrt(transitions[0, ..., 1] * (1 - transitions[0, ..., 1]) / counts.sum(-1))
    assert np.all(np.abs(frequencies - transitions[0, ..., 1]) < 4.5 * error)
    assert abs(calls.mean() - 0.5) < 0.02


# --- the likelihood with latent transitions ---------------------------------------------------------------


def test_expert_factor_samples_transitions_and_follows_them():
    """With a transition prior the model has the rows as a latent (stick-breaking coordinates); the
    expert factor equals the fixed-transition likelihood at the sampled rows, and the prior factor is
    the Dirichlet log-density (scipy) plus the log-Jacobian (central differences, M = 2)."""
    import numpyro
    from scipy.stats import dirichlet

    dataset, _ = logged_dataset()
    data = expert_data(dataset.problem, dataset.trajectories, transition_prior=dataset.transition_concentration)
    rewards = jnp.tile(jnp.array([0.0, 0.7]), (dataset.problem.n_arms, 1))

    def model():
        br.expert_factor(rewards, data, temperature=TEMPERATURE)

    # flat, then reshaped: the same numbers as a 4-axis draw, compiled in a fraction of the time
    unconstrained = flat_draws(jax.random.normal, jax.random.key(2), dataset.problem.transitions.shape[:-1] + (1,))
    substituted = numpyro.handlers.substitute(model, data={"transitions_unconstrained": unconstrained})
    trace = numpyro.handlers.trace(numpyro.handlers.seed(substituted, 0)).get_trace()
    rows = np.asarray(trace["transitions"]["value"])
    assert trace["transitions"]["type"] == "deterministic" and rows.shape == dataset.problem.transitions.shape
    np.testing.assert_allclose(rows.sum(-1), 1.0, rtol=1e-12)
    want = trajectory_log_likelihood(rewards, with_transitions(data, jnp.asarray(rows)), temperature=TEMPERATURE)
    np.testing.assert_allclose(trace["expert_actions"]["fn"].log_factor, want, rtol=1e-12)

    def first_entry(u):  # a row's first probability as a function of its one coordinate
        substituted = numpyro.handlers.substitute(model, data={"transitions_unconstrained": u})
        return np.asarray(numpyro.handlers.trace(numpyro.handlers.seed(substituted, 0)).get_trace()["transitions"]["value"][..., 0])

    step = 1e-6
    jacobian = np.abs(first_entry(unconstrained + step) - first_entry(unconstrained - step)) / (2 * step)
    concentration = dataset.transition_concentration
    by_hand = sum(dirichlet(concentration[i, s, a]).logpdf(rows[i, s, a]) + np.log(jacobian[i, s, a])
                  for i in range(rows.shape[0]) for s in range(2) for a in range(2))
    # one term per arm
    np.testing.assert_allclose(np.sum(trace["transitions_prior"]["fn"].log_factor), by_hand, rtol=1e-7)


def test_non_indexable_draw_has_zero_likelihood_not_nan():
    """M = 3: an arm without a Whittle index makes every trajectory's log-likelihood -inf (finite gradient
    zero, no NaN), and `non_indexable_count` counts it.  The arm is the non-indexable example of
    `tests/core/test_whittle.py` (found by random search, confirmed by `reference.indexability_violation`)."""
    transitions = np.array([[[0.66, 0.25, 0.09], [0.97, 0.03, 0.00]], [[0.92, 0.00, 0.08], [0.02, 0.02, 0.96]],
                            [[0.00, 0.01, 0.99], [0.00, 0.99, 0.01]]])
    rewards = np.array([0.81, 0.17, 0.82])
    assert reference.indexability_violation(transitions, rewards, 0.9) > 0.2
    good = random_rows(np.random.default_rng(5), 2, 3, concentration=5.0)
    problem = br.RMAB(np.concatenate([good, transitions[None]]), 1, 0.9)
    states = np.zeros((1, 3, 3), np.int64)
    actions = np.zeros((1, 3, 3), np.int64)
    actions[..., 0] = 1
    data = expert_data(problem, br.Trajectories(states, actions, 3, 1))
    all_rewards = jnp.asarray(np.stack([np.array([0.0, 0.5, 1.0])] * 2 + [rewards]))
    assert int(non_indexable_count(all_rewards, data)) == 1
    value = trajectory_log_likelihood(all_rewards, data, temperature=TEMPERATURE)
    assert np.all(np.isneginf(value))
    gradient = jax.grad(lambda r: jnp.sum(jnp.where(jnp.isfinite(v := trajectory_log_likelihood(
        r, data, temperature=TEMPERATURE)), v, 0.0)))(all_rewards)
    assert np.all(np.isfinite(gradient))


# --- the experts' own decisions as a file -----------------------------------------------------------------


def write_logs(directory, n_arms=4, weeks=(10, 11, 12, 13)):
    rng = np.random.default_rng(6)
    logs = ["id,week,state,called"] + [f"b{i},{w},{rng.integers(2)},{int(rng.random() < 0.3)}"
                                       for w in weeks for i in range(n_arms)]
    (directory / "logs.csv").write_text("\n".join(logs) + "\n")
    (directory / "ben.csv").write_text("id,risk_group\n" + "".join(f"b{i},g{i % 2}\n" for i in range(n_arms)))
    return br.read_logs(directory / "logs.csv", directory / "ben.csv")


def test_expert_decisions_file_becomes_trajectories_on_logged_states(tmp_path):
    from bayes_rmab.workflow.ingest import read_expert_decisions

    logs = write_logs(tmp_path)
    rows = ["trajectory,id,week,called"]
    chosen = {("A", 11): "b1", ("A", 12): "b3", ("B", 12): "b0", ("B", 13): "b2"}
    for label, weeks in (("A", (11, 12)), ("B", (12, 13))):
        for week in weeks:
            rows += [f"{label},b{i},{week},{int(chosen[label, week] == f'b{i}')}" for i in range(4)]
    (tmp_path / "experts.csv").write_text("\n".join(rows) + "\n")
    trajectories = read_expert_decisions(tmp_path / "experts.csv", logs, budget=1)
    assert (trajectories.n_trajectories, trajectories.horizon) == (2, 2)
    np.testing.assert_array_equal(trajectories.states[0], logs.states[1:3])  # weeks 11, 12 of the logs
    np.testing.assert_array_equal(trajectories.states[1], logs.states[2:4])
    assert trajectories.actions[0, 0, 1] == 1 and trajectories.actions[1, 1, 2] == 1
    assert trajectories.actions.sum() == 4


@pytest.mark.parametrize(
    "rows, message",
    [
        (["id,week,called", "b9,10,1"], r"row 2, column 'id'.*'b9' is not in the beneficiary table"),
        (["id,week,called", "b0,30,1"], r"row 2, column 'week'.*week 30 is not a logged week \(10..13\)"),
        (["id,week,called", "b0,10,2"], r"row 2, column 'called'.*must be 0 or 1"),
        (["id,week,called", "b0,10,1", "b0,10,0"], r"row 3, column 'week'.*second row for week 10"),
        (["id,week,called", "b0,10,1", "b1,10,0"], r"has 2 rows for week 10 but there are N=4"),
        (["id,week,called"] + [f"b{i},{w},0" for w in (10, 12) for i in range(4)], "skips the week after week 10"),
        (["id,week,called"] + [f"b{i},10,1" for i in range(4)], "4 calls in week 10, more than the budget K=1"),
        (["id;week;called", "b0;10;1"], "separated by semicolons"),
    ],
)
def test_bad_expert_decisions_are_named(tmp_path, rows, message):
    from bayes_rmab.workflow.ingest import InputError, read_expert_decisions

    logs = write_logs(tmp_path)
    (tmp_path / "experts.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(InputError, match=message):
        read_expert_decisions(tmp_path / "experts.csv", logs, budget=1)


def test_transition_share_is_the_regression_r_squared():
    """Against numpy's lstsq per arm: y = b . p + noise has R^2 = var(b . p) / var(y)."""
    from bayes_rmab.inference.uncertain_transitions import transition_share

    rng = np.random.default_rng(8)
    draws = rng.dirichlet(np.ones(2), size=(4000, 3, 2, 2))  # (D, N, M, 2, M)
    signal = draws[..., 0].reshape(4000, 3, 4) @ np.array([1.0, -2.0, 0.5, 0.0])
    noise = rng.normal(size=(4000, 3)) * np.array([0.0, 0.3, 10.0])
    differences = (signal + noise)[..., None]
    got = transition_share(differences, draws)[:, 0]
    for arm in range(3):
        x = draws[:, arm, :, :, 0].reshape(4000, -1)
        x = np.c_[x - x.mean(0)]
        y = differences[:, arm, 0] - differences[:, arm, 0].mean()
        fitted = x @ np.linalg.lstsq(x, y, rcond=None)[0]
        np.testing.assert_allclose(got[arm], fitted @ fitted / (y @ y), rtol=1e-8)
    assert got[0] > 0.999 and got[2] < 0.05


# --- fit with uncertain transitions ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_logged():
    return logged_dataset(seed=3, n_arms=6, weeks=12)[0]


def test_default_is_hierarchical_when_the_dataset_records_the_logs(small_logged):
    """fit(dataset) propagates by default: the transitions are a posterior variable with named dims
    (hierarchical rows, calls help), they move away from the stored means, and a dataset without the
    record is fitted fixed."""
    result = br.fit(small_logged, method=br.VI(num_steps=200, num_samples=50), progress_bar=False)
    assert result.transition_mode == "hierarchical" and result.calls_help
    assert "transitions_group_share" in result.idata.posterior
    assert result.idata.posterior["transitions_call_z"].dims == ("chain", "draw", "arm", "state")
    posterior = result.idata.posterior["transitions"]
    assert posterior.dims == ("chain", "draw", "arm", "state", "action", "next_state")
    assert posterior.coords["action"].values.tolist() == ["passive", "call"]
    draws = result.transition_draws()
    assert draws.shape == (50, 6, 2, 2, 2) and np.allclose(draws.sum(-1), 1.0)
    assert draws.std(0).min() > 1e-3  # uncertain: every row varies across draws
    assert np.all(draws[..., 1, 1] >= draws[..., 0, 1] - 1e-6)  # a call never lowers P(s -> 1)
    # the pointwise log-likelihood of a draw is at that draw's transitions
    data = expert_data(small_logged.problem, small_logged.trajectories)
    want = trajectory_log_likelihood(result.reward_draws()[7], with_transitions(data, jnp.asarray(draws[7])),
                                     temperature=TEMPERATURE)
    got = result.idata.log_likelihood["actions"].values[0, 7].sum(axis=(-2, -1))
    np.testing.assert_allclose(got, want, rtol=1e-9)
    bare = br.RMABDataset(small_logged.problem, small_logged.trajectories)
    fixed = br.fit(bare, method=br.VI(num_steps=50, num_samples=10), progress_bar=False)
    assert fixed.transition_mode == "fixed" and fixed.transition_draws() is None
    with pytest.raises(ValueError, match="needs the Dirichlet posterior of the transitions"):
        br.fit(bare, transition_mode="joint")
    with pytest.raises(ValueError, match="needs the call logs' transition counts"):
        br.fit(bare, transition_mode="hierarchical")
    with pytest.raises(ValueError, match="calls_help=True applies to transitions inferred from call logs"):
        br.fit(bare, calls_help=True)
    with pytest.raises(ValueError, match="transition_mode must be one of"):
        br.fit(small_logged, transition_mode="sometimes")


@pytest.mark.parametrize("mode, calls_help", [("joint", False), ("hierarchical", True)])
def test_map_with_uncertain_transitions_starts_and_stays_interior(small_logged, mode, calls_help):
    """MAP converges to interior rows (joint: the mode in stick-breaking coordinates; hierarchical: the
    spreads' densities vanish at their bounds, the call shares are logistic)."""
    result = br.fit(small_logged, method=br.MAP(), transition_mode=mode, calls_help=calls_help, progress_bar=False)
    rows = result.transition_draws()[0]
    assert result.transition_mode == mode and np.all((rows > 0) & (rows < 1))
    assert not any("converge" in problem for problem in result.problems), result.problems
    if mode == "hierarchical":
        spreads = result.idata.posterior["transitions_passive_spread"].values
        assert np.all((spreads > 0) & (spreads < 1.0))


def test_cut_pools_one_fit_per_imputation(small_logged, tmp_path):
    """cut: D imputations, each with its own transitions (drawn from the recorded Dirichlet), the
    draws pooled along 'draw'; the file round-trips; the same seed gives the same posterior."""
    method = br.VI(num_steps=100, num_samples=20)
    result = br.fit(small_logged, method=method, transition_mode=br.CutTransitions(imputations=3), seed=4,
                    progress_bar=False)
    assert result.transition_mode == "cut"
    assert result.idata.posterior.sizes["draw"] == 60
    draws = result.transition_draws()
    assert np.allclose(draws[:20], draws[0]) and not np.allclose(draws[0], draws[20])
    assert result.idata.log_likelihood.sizes["draw"] == 60
    # each imputation's simulated actions keep naming their (pooled) posterior draws
    np.testing.assert_array_equal(result.idata.posterior_predictive["draw"].values, np.arange(60))
    loaded = br.load_fit(result.save(tmp_path / "cut.nc"))
    assert loaded.transition_mode == "cut"
    np.testing.assert_array_equal(loaded.transition_draws(), draws)
    again = br.fit(small_logged, method=method, transition_mode="cut", seed=4, progress_bar=False)
    assert again.idata.posterior.sizes["draw"] == 8 * 20  # the default imputations
    np.testing.assert_array_equal(again.reward_draws()[:20], result.reward_draws()[:20])
    with pytest.raises(ValueError, match="imputations"):
        br.fit(small_logged, transition_mode=br.CutTransitions(imputations=1))


def test_plan_probabilities_use_each_draws_transitions(small_logged):
    """With transition draws, each draw's plan is the top K of its own indices (checked by hand)."""
    from bayes_rmab.workflow.planning import plan_calls
    from bayes_rmab.core.whittle import whittle_indices

    result = br.fit(small_logged, method=br.VI(num_steps=100, num_samples=30), progress_bar=False)
    states = np.zeros(6, np.int64)
    plan = plan_calls(small_logged.problem, result.reward_draws(), states, transition_draws=result.transition_draws())
    chosen = np.zeros(6)
    for rewards, transitions in zip(result.reward_draws(), result.transition_draws()):
        scores = np.asarray(whittle_indices(transitions, rewards, small_logged.problem.discount))[:, 0]
        chosen[np.argsort(-scores, kind="stable")[:2]] += 1
    np.testing.assert_allclose(plan.probability, chosen / 30)
    with pytest.raises(ValueError, match="one per reward draw"):
        plan_calls(small_logged.problem, result.reward_draws(), states, transition_draws=result.transition_draws()[:3])


@pytest.mark.slow
def test_default_intervals_cover_at_nominal_and_fixed_falls_short(tmp_path):
    """The README's setting, smaller: N = 40, K = 4, 26 weeks of logs (10% called a week), 8 datasets
    drawn from the monotone prior, NUTS.  The default (joint) 90% intervals cover within 3 standard
    errors of 0.90 (taken over datasets, which share nothing; a false alarm about 3 in 1,000 if the
    coverage is nominal and the errors near normal), and fixed transitions cover less than joint."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "transition_study", Path(__file__).resolve().parents[2] / "examples" / "transition_uncertainty.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    args = study.parse_args(["--replications", "8", "--modes", "fixed", "joint", "--warmup", "400",
                             "--samples", "400", "--seed", "7", "--out", str(tmp_path)])
    summary = {row["transitions"]: row for row in study.main(args)["summary"]}
    joint, fixed = summary["joint"], summary["fixed"]
    assert abs(joint["coverage_90"] - 0.90) <= 3 * max(joint["coverage_90_se"], 0.01)
    assert fixed["coverage_90"] < joint["coverage_90"]


# --- calls that help -----------------------------------------------------------------------------------


def test_calls_hurt_p_values_are_fishers():
    """The one-sided p-value of every comparison is SciPy's Fisher exact test (alternative 'less')."""
    from scipy.stats import fisher_exact

    from bayes_rmab.inference.uncertain_transitions import _fisher_lower_tail

    rng = np.random.default_rng(4)
    for _ in range(20):
        called, passive = rng.integers(1, 60, size=2)
        up_called, up_passive = rng.integers(0, called + 1), rng.integers(0, passive + 1)
        want = fisher_exact([[up_called, called - up_called], [up_passive, passive - up_passive]], alternative="less")[1]
        np.testing.assert_allclose(_fisher_lower_tail(up_called, called, up_passive, passive), want, rtol=1e-9)


def _two_state(p_passive, p_call):
    """(1, 2, 2, 2) rows from P(s -> 1) without and with a call, per state."""
    to_one = np.stack([p_passive, p_call], -1)  # (2 states, 2 actions)
    return np.stack([1 - to_one, to_one], -1)[None]


@pytest.mark.parametrize("effect, fires", [(-0.2, True), (0.1, False), (0.0, False)])
def test_calls_hurt_fires_on_logs_where_a_call_hurts_and_is_silent_otherwise(effect, fires):
    """60 beneficiaries, 52 weeks, a third called each week (about 1,000 calls).  A call that lowers
    P(s -> adherent) by 0.2 is found (a difference of about 6 standard errors: missed with probability
    below 1e-6); with a call that helps or does nothing, the Bonferroni rule reports something with
    probability at most 1%."""
    from bayes_rmab.inference.uncertain_transitions import calls_hurt_problems

    passive = np.array([0.5, 0.8])
    transitions = np.repeat(_two_state(passive, passive + effect), 60, axis=0)
    logs = simulate_call_logs(jax.random.key(7), transitions, weeks=52, call_rate=1 / 3,
                              risk_groups=np.repeat(["a", "b"], 30))
    dataset = logs_to_dataset(logs, estimate_transitions(logs), budget=30, discount=0.9,
                              trajectories=br.Trajectories(logs.states[None, :10], logs.calls[None, :10], 2, 30))
    problems = calls_hurt_problems(dataset)
    assert bool(problems) == fires
    if fires:
        assert {p.code for p in problems} == {"calls_hurt"}
        assert all("lowers engagement" in p and "risk group" in p for p in problems)
