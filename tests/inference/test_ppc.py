"""Posterior predictive checks: the table against brute force, calibration under the truth, power
against a wrong posterior, and the plot / CSV / InferenceData outputs."""

from functools import partial

import numpy as np
import pandas as pd
import pytest

from bayes_rmab import RMAB, Trajectories, non_indexable_arms
from bayes_rmab.inference._arviz import az
from bayes_rmab.inference.fitting import FitResult
from bayes_rmab.inference.ppc import COLUMNS, posterior_predictive_check
from bayes_rmab.core.whittle import whittle_indices

TEMPERATURE = 0.1


def fake_fit(reward_draws, *, kind="bernoulli", temperature=TEMPERATURE, state_names=None):
    """A FitResult whose posterior is the given reward tables, (S, N, M) or (N, M), in one chain."""
    reward_draws = np.asarray(reward_draws, dtype=np.float64)
    if reward_draws.ndim == 2:
        reward_draws = reward_draws[None]
    coords = {"state": list(state_names)} if state_names is not None else None
    idata = az.from_dict(
        posterior={"rewards": reward_draws[None]}, dims={"rewards": ["arm", "state"]}, coords=coords
    )
    idata.posterior.attrs.update(temperature=temperature, kind=kind)
    return FitResult(idata, "nuts", "monotone", [])


# --- a tiny case, checked cell by cell -------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny():
    """N=3, M=3, J=2, H=4; groups x, y, x; arm 1 (group y) never visits state 2: one empty cell."""
    rng = np.random.default_rng(0)
    problem = RMAB(random_transitions(rng, 3, 3), 1, 0.9)
    states = rng.integers(0, 3, size=(2, 4, 3))
    states[:, :, 1] = rng.integers(0, 2, size=(2, 4))
    actions = rng.integers(0, 2, size=(2, 4, 3))
    trajectories = Trajectories(states, actions, 3, 1, allow_over_budget=True)
    reward_draws = np.sort(rng.random((3, 3, 3)), axis=-1)
    for rewards in reward_draws:  # precondition: the soft Whittle policy exists for every draw
        assert non_indexable_arms(problem.transitions, rewards, problem.discount).size == 0
    return problem, trajectories, reward_draws, np.array(["x", "y", "x"])


def random_transitions(rng, n_arms, n_states):
    """Dirichlet rows; pulling is not made better, which the check does not need.  -> (N, M, 2, M)."""
    return rng.dirichlet(np.ones(n_states), size=(n_arms, n_states, 2))


def soft_topk_by_bisection(scores, k, temperature):
    """p_i = sigmoid((x_i - lam) / t) with sum p = k, lam by 200 bisection steps, over the last axis."""
    scores = np.asarray(scores, dtype=np.float64)
    low = scores.min(-1, keepdims=True) - 50 * temperature
    high = scores.max(-1, keepdims=True) + 50 * temperature
    for _ in range(200):
        middle = (low + high) / 2
        too_many = (1 / (1 + np.exp(-(scores - middle) / temperature))).sum(-1, keepdims=True) > k
        low, high = np.where(too_many, middle, low), np.where(too_many, high, middle)
    return 1 / (1 + np.exp(-(scores - (low + high) / 2) / temperature))


def soft_whittle_policy(problem, rewards, states):
    """Pull probabilities (J, H, N) at ``states``: library Whittle indices, NumPy soft top-k."""
    indices = np.asarray(whittle_indices(problem.transitions, rewards, problem.discount))
    return soft_topk_by_bisection(indices[np.arange(problem.n_arms), states], problem.budget, TEMPERATURE)


def brute_force_cells(states, actions, groups, n_states):
    """Decisions and observed pull rate per (group, state), by explicit loops over every decision."""
    cells = {}
    n_trajectories, horizon, n_arms = states.shape
    for j in range(n_trajectories):
        for h in range(horizon):
            for i in range(n_arms):
                for group in ("all", groups[i]):
                    decisions, pulls = cells.get((group, states[j, h, i]), (0, 0))
                    cells[(group, states[j, h, i])] = (decisions + 1, pulls + actions[j, h, i])
    names = ["all"] + list(dict.fromkeys(groups))  # groups in order of first appearance, as written
    return {(g, s): cells.get((g, s), (0, 0)) for g in names for s in range(n_states)}


def test_observed_rates_and_counts_match_brute_force(tiny):
    problem, trajectories, reward_draws, groups = tiny
    ppc = posterior_predictive_check(fake_fit(reward_draws), problem, trajectories, groups=groups, num_draws=30)
    assert list(ppc.table.columns) == list(COLUMNS)
    rates = ppc.rates
    want = brute_force_cells(trajectories.states, trajectories.actions, groups, 3)
    assert [(g, int(s)) for g, s in zip(rates["group"], rates["state"])] == list(want)
    np.testing.assert_array_equal(rates["decisions"], [d for d, _ in want.values()])
    want_rates = [p / d if d else np.nan for d, p in want.values()]
    np.testing.assert_allclose(rates["observed"], want_rates, rtol=0, atol=1e-15)
    assert rates.loc[rates["group"] == "y"].iloc[2][["observed", "predictive_mean", "p_value"]].isna().all()

    pulls = ppc.pulls
    totals = trajectories.actions.sum(-1)
    np.testing.assert_array_equal(pulls["time"].iloc[:-1], np.arange(4))
    np.testing.assert_allclose(pulls["observed"], [*totals.mean(0), totals.mean()], rtol=0, atol=1e-15)
    over = ppc.table[ppc.table["check"] == "steps over the budget"]
    np.testing.assert_allclose(over["observed"], [(totals > 1).mean()], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(ppc.observed_pulls, totals)


def test_summaries_are_the_stated_functions_of_the_simulations(tiny):
    problem, trajectories, reward_draws, groups = tiny
    ppc = posterior_predictive_check(fake_fit(reward_draws), problem, trajectories, groups=groups, num_draws=40)
    table, simulated = ppc.table, ppc.simulated
    assert simulated.shape == (40, len(table))
    filled = table["decisions"].to_numpy() > 0
    observed = table["observed"].to_numpy()
    for r in np.flatnonzero(filled & table["observed"].notna().to_numpy()):
        column = simulated[:, r]
        assert table["predictive_mean"].iloc[r] == pytest.approx(column.mean(), abs=1e-12)
        assert table["q05"].iloc[r] == pytest.approx(np.quantile(column, 0.05), abs=1e-12)
        assert table["q95"].iloc[r] == pytest.approx(np.quantile(column, 0.95), abs=1e-12)
        assert table["p_value"].iloc[r] == pytest.approx(np.mean(column >= observed[r]), abs=1e-12)
    # simulated pulls per step are consistent with the simulated per-state pull counts
    pooled = ((table["check"] == "share called") & (table["group"] == "all")).to_numpy()
    pulls_from_rates = (simulated[:, pooled] * table.loc[pooled, "decisions"].to_numpy()).sum(1)
    np.testing.assert_allclose(pulls_from_rates, ppc.simulated_pulls.sum((1, 2)), rtol=0, atol=1e-9)


def test_predictive_mean_matches_the_policy_probabilities(tiny):
    """E[simulated rate in a cell] = mean over draws and the cell's decisions of the soft Whittle p.

    3 posterior draws cycled through 3000 simulations; the tolerance is 5 standard errors of the
    Bernoulli average (fails with probability < 1e-5 per cell when the code is right).
    """
    problem, trajectories, reward_draws, groups = tiny
    ppc = posterior_predictive_check(fake_fit(reward_draws), problem, trajectories, groups=groups, num_draws=3000)
    np.testing.assert_array_equal(np.bincount(ppc.draws), [1000, 1000, 1000])
    states = trajectories.states
    p = np.stack([soft_whittle_policy(problem, rewards, states) for rewards in reward_draws])
    rates = ppc.rates
    for group, state, decisions, mean in rates[["group", "state", "decisions", "predictive_mean"]].itertuples(index=False):
        arms = np.array([group in ("all", g) for g in groups])
        mask = (states == state) & arms[None, None, :]
        if decisions == 0:
            assert np.isnan(mean)
            continue
        assert mask.sum() == decisions
        cell = p[:, mask]  # (draws, decisions)
        want = cell.mean()
        standard_error = np.sqrt((cell * (1 - cell)).sum(1).mean() / decisions**2 / 3000)
        assert abs(mean - want) <= 5 * standard_error + 1e-12, (group, state, mean, want)
    # the soft top-k sums to K at every step, so the mean number of pulls per step is K
    pooled = ppc.pulls.iloc[-1]
    assert pooled["predictive_mean"] == pytest.approx(problem.budget, abs=5 * np.sqrt(0.25 * 3 / 8 / 3000))


def test_a_fit_that_inferred_the_transitions_is_simulated_at_each_draws_own(tiny):
    """Two posterior draws, same rewards, different transitions (as a joint fit has): each cell's
    predictive mean is the average of the soft Whittle policy at the two draws' transitions (NumPy soft
    top-k), not at the dataset's.  5 standard errors of the Bernoulli average per cell."""
    problem, trajectories, reward_draws, groups = tiny
    rng = np.random.default_rng(11)
    rewards = reward_draws[0]
    drawn = np.stack([random_transitions(rng, 3, 3) for _ in range(2)])  # (2, N, M, 2, M)
    for transitions in drawn:
        assert non_indexable_arms(transitions, rewards, problem.discount).size == 0
    idata = az.from_dict(
        posterior={"rewards": np.stack([rewards] * 2)[None], "transitions": drawn[None]},
        dims={"rewards": ["arm", "state"], "transitions": ["arm", "state", "action", "next_state"]},
    )
    idata.posterior.attrs.update(temperature=TEMPERATURE, kind="bernoulli")
    ppc = posterior_predictive_check(FitResult(idata, "nuts", "monotone", []), problem, trajectories,
                                     groups=groups, num_draws=3000)
    states = trajectories.states
    p = np.stack([soft_whittle_policy(RMAB(t, problem.budget, problem.discount), rewards, states) for t in drawn])
    at_dataset = soft_whittle_policy(problem, rewards, states)
    far_from_dataset = 0
    for group, state, decisions, mean in ppc.rates[["group", "state", "decisions", "predictive_mean"]].itertuples(index=False):
        if decisions == 0:
            continue
        mask = (states == state) & np.array([group in ("all", g) for g in groups])[None, None, :]
        cell = p[:, mask]
        standard_error = np.sqrt((cell * (1 - cell)).sum(1).mean() / decisions**2 / 3000)
        assert abs(mean - cell.mean()) <= 5 * standard_error + 1e-12, (group, state, mean, cell.mean())
        far_from_dataset += abs(mean - at_dataset[mask].mean()) > 10 * standard_error
    assert far_from_dataset >= 2  # the two answers differ: the test can tell which transitions were used


def assert_softmax_marginals(ppc, problem, trajectories, rewards, *, num_draws):
    """One pull a step: each state's predictive call rate is the mean of softmax(W[i, s_i] / t) over its
    decisions, within 5 standard errors of ``num_draws`` simulations."""
    indices = np.asarray(whittle_indices(problem.transitions, rewards, problem.discount))
    scores = indices[np.arange(3), trajectories.states] / TEMPERATURE  # (J, H, N)
    softmax = np.exp(scores - scores.max(-1, keepdims=True))
    softmax /= softmax.sum(-1, keepdims=True)
    for state, decisions, mean in zip(ppc.rates["state"], ppc.rates["decisions"], ppc.rates["predictive_mean"]):
        cell = softmax[trajectories.states == state]
        standard_error = np.sqrt((cell * (1 - cell)).sum() / decisions**2 / num_draws)
        assert abs(mean - cell.mean()) <= 5 * standard_error + 1e-12


def test_exact_k_simulates_exactly_k_pulls_with_softmax_marginals(tiny):
    """kind='exact_k', K=1: one arm per step, arm i with probability softmax(W[i, s_i] / t)."""
    problem, trajectories, reward_draws, groups = tiny
    rewards = reward_draws[0]
    ppc = posterior_predictive_check(fake_fit(rewards, kind="exact_k"), problem, trajectories, num_draws=3000)
    assert (ppc.simulated_pulls == 1).all()
    over = ppc.table[ppc.table["check"] == "steps over the budget"].iloc[0]
    assert over["predictive_mean"] == 0
    # experts who also pull exactly one arm per step match the budget checks exactly: p = 1 by ties,
    # and nothing flagged
    one_arm = np.eye(3, dtype=int)[np.random.default_rng(1).integers(0, 3, size=(2, 4))]
    exact = posterior_predictive_check(
        fake_fit(rewards, kind="exact_k"), problem, Trajectories(trajectories.states, one_arm), num_draws=100
    )
    # every row counts under exact_k; a Bernoulli fit's budget row describes its observation model only
    assert exact.counted.all()
    bernoulli = posterior_predictive_check(fake_fit(rewards), problem, trajectories, num_draws=10)
    np.testing.assert_array_equal(bernoulli.counted, bernoulli.table["check"] != "steps over the budget")
    budget_rows = exact.table["check"] != "share called"
    assert (exact.table.loc[budget_rows, "p_value"] == 1).all()
    assert not (exact.flagged()["check"] != "share called").any()
    assert_softmax_marginals(ppc, problem, trajectories, rewards, num_draws=3000)


def test_exact_k_above_the_recursion_uses_the_split_sampler_with_the_same_law(tiny, monkeypatch):
    """Above N K = EXACT_K_RECURSION_MAX the check samples exact-K by `sample_k_subset_split` (O(N) memory);
    with the switch moved to 0 the tiny case goes that way (a chunk size of its own, so it is traced
    afresh): one arm per step, marginals softmax(W[i, s_i] / t).  5 standard errors per cell."""
    import bayes_rmab.core.simulate as simulate

    problem, trajectories, reward_draws, groups = tiny
    rewards = reward_draws[0]
    monkeypatch.setattr(simulate, "EXACT_K_RECURSION_MAX", 0)
    ppc = posterior_predictive_check(fake_fit(rewards, kind="exact_k"), problem, trajectories, num_draws=400, chunk=7)
    assert (ppc.simulated_pulls == 1).all()
    assert_softmax_marginals(ppc, problem, trajectories, rewards, num_draws=400)


# --- calibration under the truth, and power against a wrong posterior -------------------------------


@pytest.fixture(scope="module")
def synthetic():
    """Expert decisions from known rewards: N=20 arms in 4 risk groups, M=2, K=5, 300 steps.

    Each step has fresh uniform random states and actions drawn (with NumPy) from the soft Whittle
    policy: given the states the actions are then exactly independent draws from the policy.  In a
    rollout (H > 1) later states also carry information about earlier actions (pulls change the
    transitions), and the check, which conditions on the observed states, is only approximately
    calibrated.
    """
    n_arms, n_steps = 20, 300
    rng = np.random.default_rng(23)
    problem = RMAB(random_transitions(rng, n_arms, 2), 5, 0.9)
    rewards = np.tile([0.0, 1.0], (n_arms, 1)) + np.sort(rng.random((n_arms, 2)), axis=-1) * 0.2
    states = rng.integers(0, 2, size=(n_steps, 1, n_arms))
    p = soft_whittle_policy(problem, rewards, states)
    actions = (rng.random(p.shape) < p).astype(int)
    trajectories = Trajectories(states, actions, 2, 5, allow_over_budget=True)
    return problem, rewards, trajectories, np.repeat(["a", "b", "c", "d"], 5)


def test_true_rewards_reproduce_the_observed_rates(synthetic):
    """Under the true rewards each observed group x state rate falls outside its 90% predictive
    interval with probability about 0.1; the 8 cells hold disjoint decisions, nearly independent, so
    more than 4 outside has probability below 1e-3 when the code is right."""
    problem, rewards, trajectories, groups = synthetic
    ppc = posterior_predictive_check(fake_fit(rewards), problem, trajectories, groups=groups, num_draws=400, seed=1)
    rates = ppc.rates
    cells = rates[rates["group"] != "all"]
    assert len(cells) == 8 and (cells["decisions"] > 500).all()
    outside = (cells["observed"] < cells["q05"]) | (cells["observed"] > cells["q95"])
    assert outside.sum() <= 4, cells
    # the pooled rates lie within 4 predictive standard deviations (about 6e-5 to fail, per state)
    pooled = (rates["group"] == "all").to_numpy()
    spread = ppc.simulated[:, : pooled.size][:, pooled].std(axis=0)
    deviation = np.abs(rates["observed"] - rates["predictive_mean"]).to_numpy()[pooled]
    assert (deviation < 4 * spread).all(), (deviation, spread)


def test_reversed_rewards_are_flagged(synthetic):
    """Reversed rewards (the engaged state becomes the worse one) make pulling harmful, and the
    policy's choice of whom to call changes: the observed per-state rates land in opposite far tails
    (the pulls per step still sum to about K, so one state's excess is the other's shortfall).
    Could fail only if the reversed indices ranked the arms as the true ones do, which the reward
    steps of about 1 (ten temperatures) rule out."""
    problem, rewards, trajectories, groups = synthetic
    wrong = posterior_predictive_check(
        fake_fit(rewards[:, ::-1]), problem, trajectories, groups=groups, num_draws=400, seed=1
    )
    right = posterior_predictive_check(fake_fit(rewards), problem, trajectories, groups=groups, num_draws=400, seed=1)
    pooled = wrong.rates[wrong.rates["group"] == "all"]["p_value"].to_numpy()
    assert sorted(pooled) == [0.0, 1.0], pooled
    assert len(wrong.flagged()) > len(right.flagged())
    assert "flagged: share called" in str(wrong)


def test_budget_check_flags_experts_who_always_pull_exactly_k(synthetic):
    """Experts who pull exactly K arms never go over budget; a Bernoulli posterior predicts that a
    clear share of steps do (20 arms, K=5: P(more than 5 pulls) is far from 0), so p = 1."""
    problem, rewards, trajectories, groups = synthetic
    rng = np.random.default_rng(24)
    chosen = np.argsort(rng.random(trajectories.states.shape), axis=-1) < problem.budget
    exact = Trajectories(trajectories.states, chosen.astype(int), 2, problem.budget)
    ppc = posterior_predictive_check(fake_fit(rewards), problem, exact, groups=groups, num_draws=200)
    over = ppc.table[ppc.table["check"] == "steps over the budget"].iloc[0]
    assert over["observed"] == 0 and over["q05"] > 0.1 and over["p_value"] == 1.0
    assert ppc.flagged()["check"].eq("steps over the budget").any()


# --- draws, seeds, inputs --------------------------------------------------------------------------


def test_draws_are_subsampled_reproducibly(tiny):
    problem, trajectories, reward_draws, groups = tiny
    many = np.concatenate([reward_draws] * 20)  # 60 draws
    check = partial(posterior_predictive_check, fake_fit(many), problem, trajectories, groups=groups, num_draws=25)
    first, again, other = check(seed=3), check(seed=3), check(seed=4)
    assert len(np.unique(first.draws)) == 25 and first.draws.max() < 60
    np.testing.assert_array_equal(first.simulated, again.simulated)
    pd.testing.assert_frame_equal(first.table, again.table)
    assert not np.array_equal(first.simulated_pulls, other.simulated_pulls)


def test_chunks_of_draws_do_not_change_the_results(tiny):
    """The simulations run in chunks of draws (bounded memory); chunks of 4 (the last one padded) give
    what one chunk of all 10 gives (the default here: one chunk of 50, padded), simulation by
    simulation, with each draw's own transitions (a joint fit)."""
    problem, trajectories, reward_draws, groups = tiny
    rng = np.random.default_rng(5)
    drawn = np.stack([random_transitions(rng, 3, 3) for _ in range(3)])  # (3, N, M, 2, M)
    for transitions, rewards in zip(drawn, reward_draws):
        assert non_indexable_arms(transitions, rewards, problem.discount).size == 0
    idata = az.from_dict(
        posterior={"rewards": reward_draws[None], "transitions": drawn[None]},
        dims={"rewards": ["arm", "state"], "transitions": ["arm", "state", "action", "next_state"]},
    )
    idata.posterior.attrs.update(temperature=TEMPERATURE, kind="bernoulli")
    check = partial(posterior_predictive_check, FitResult(idata, "nuts", "monotone", []), problem, trajectories,
                    groups=groups, num_draws=10, seed=2)
    whole, chunked = check(), check(chunk=4)
    assert len(np.unique(whole.draws)) == 3
    np.testing.assert_array_equal(chunked.simulated_pulls, whole.simulated_pulls)
    np.testing.assert_array_equal(chunked.simulated, whole.simulated)
    pd.testing.assert_frame_equal(chunked.table, whole.table)


def test_bad_inputs_say_what_is_wrong(tiny):
    problem, trajectories, reward_draws, groups = tiny
    result = fake_fit(reward_draws)
    del result.idata.posterior.attrs["temperature"]
    with pytest.raises(ValueError, match="no temperature"):
        posterior_predictive_check(result, problem, trajectories)
    with pytest.raises(ValueError, match="expected \\(draws, N, M\\)"):
        posterior_predictive_check(fake_fit(reward_draws[:, :2]), problem, trajectories)
    with pytest.raises(ValueError, match="one entry per arm"):
        posterior_predictive_check(fake_fit(reward_draws), problem, trajectories, groups=["a", "b"])
    with pytest.raises(ValueError, match="num_draws"):
        posterior_predictive_check(fake_fit(reward_draws), problem, trajectories, num_draws=0)
    with pytest.raises(ValueError, match="NaN or infinite"):
        posterior_predictive_check(fake_fit(np.full_like(reward_draws, np.nan)), problem, trajectories)
    with pytest.raises(ValueError, match="named 'all'"):
        posterior_predictive_check(fake_fit(reward_draws), problem, trajectories, groups=["all", "b", "c"])
    other = RMAB(problem.transitions[:2], 1, 0.9)
    with pytest.raises(ValueError, match="N=3 arms"):
        posterior_predictive_check(fake_fit(reward_draws[:, :2]), other, trajectories)


# the non-indexable M = 3 arm of tests/core/test_whittle.py (checked there against the reference)
NON_INDEXABLE_TRANSITIONS = np.array(
    [
        [[0.66, 0.25, 0.09], [0.97, 0.03, 0.00]],
        [[0.92, 0.00, 0.08], [0.02, 0.02, 0.96]],
        [[0.00, 0.01, 0.99], [0.00, 0.99, 0.01]],
    ]
)
NON_INDEXABLE_REWARDS = np.array([0.81, 0.17, 0.82])


def test_draws_without_a_whittle_policy_raise(tiny):
    problem, trajectories, reward_draws, groups = tiny
    transitions = np.concatenate([problem.transitions[:2], NON_INDEXABLE_TRANSITIONS[None]])
    mixed = RMAB(transitions, 1, problem.discount)
    draws = reward_draws.copy()
    draws[1, 2] = NON_INDEXABLE_REWARDS
    assert non_indexable_arms(transitions, draws[1], problem.discount).tolist() == [2]
    assert non_indexable_arms(transitions, draws[0], problem.discount).size == 0
    with pytest.raises(ValueError, match=r"posterior draws \[1\] make some arms non-indexable"):
        posterior_predictive_check(fake_fit(draws[:2]), mixed, trajectories, groups=groups, num_draws=4)


# --- outputs ---------------------------------------------------------------------------------------


def test_plot_csv_and_idata(tiny, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    problem, trajectories, reward_draws, groups = tiny
    result = fake_fit(reward_draws, state_names=["low", "mid", "high"])
    ppc = posterior_predictive_check(result, problem, trajectories, groups=groups, num_draws=50)
    assert ppc.rates["state"].tolist()[:3] == ["low", "mid", "high"]

    figure = ppc.plot()
    figure.savefig(tmp_path / "rates.png")
    ppc.plot_pulls().savefig(tmp_path / "pulls.png")
    for name in ("rates.png", "pulls.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from matplotlib.figure import Figure

    ax = Figure().add_subplot()
    assert ppc.plot(ax=ax) is ax.figure and len(ax.collections) >= 2

    path = ppc.to_csv(tmp_path / "ppc.csv")
    back = pd.read_csv(path)
    assert list(back.columns) == list(COLUMNS)
    np.testing.assert_allclose(back["observed"], ppc.table["observed"], rtol=1e-12)
    np.testing.assert_allclose(back["p_value"], ppc.table["p_value"], rtol=1e-12)
    np.testing.assert_array_equal(back["decisions"], ppc.table["decisions"])
    assert back["state"].iloc[:3].tolist() == ["low", "mid", "high"]
    with pytest.raises(FileExistsError):
        ppc.to_csv(path)
    ppc.to_csv(path, overwrite=True)
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_a_dataset_supplies_trajectories_and_groups(tiny):
    from bayes_rmab.core.data import RMABDataset

    problem, trajectories, reward_draws, groups = tiny
    dataset = RMABDataset(problem, trajectories, risk_groups=groups)
    from_dataset = posterior_predictive_check(fake_fit(reward_draws), dataset, num_draws=20)
    explicit = posterior_predictive_check(fake_fit(reward_draws), problem, trajectories, groups=groups, num_draws=20)
    pd.testing.assert_frame_equal(from_dataset.table, explicit.table)


@pytest.mark.parametrize("kind, split", [("bernoulli", False), ("exact_k", False), ("exact_k", True)])
def test_the_simulations_are_those_of_each_draw_simulated_alone(tiny, monkeypatch, kind, split):
    """The chunk's simulations (the actions drawn outside the draws' vmap since issue 23) against the
    computation before, written out: each draw's scores, `sample_actions` under its own key, counts per
    cell; bit for bit, with each draw's own transitions, for the Bernoulli model, exact-K by the
    recursion, and exact-K by the split sampler (the switch moved to 0; a chunk size of its own, so
    that it is traced afresh)."""
    import jax
    import jax.numpy as jnp

    import bayes_rmab.core.simulate as simulate
    from bayes_rmab.core.likelihood import arm_indices, expert_data, index_scores, with_transitions
    from bayes_rmab.inference.modelling import encode_groups
    from bayes_rmab.inference.ppc_simulation import decision_cells, simulate_checks

    if split:
        monkeypatch.setattr(simulate, "EXACT_K_RECURSION_MAX", 0)
    problem, trajectories, reward_draws, groups = tiny
    rng = np.random.default_rng(8)
    drawn = np.stack([random_transitions(rng, 3, 3) for _ in range(3)]).astype(np.float32)
    data = expert_data(problem, trajectories)
    cells, n_cells = decision_cells(data.states, encode_groups(groups, 3)[0], 3)
    draws, seed = np.array([2, 0, 1, 1, 2]), 4
    counts, pulls, finite = simulate_checks(reward_draws.astype(np.float32), drawn, draws, seed, data, cells,
                                            TEMPERATURE, kind=kind, n_cells=n_cells, chunk=3 if split else 2)
    keys = jax.random.split(jax.random.key(seed), len(draws))
    for d, draw in enumerate(draws):
        at = with_transitions(data, jnp.asarray(drawn[draw]))
        scores = index_scores(arm_indices(jnp.asarray(reward_draws[draw], jnp.float32), at), at.states)
        actions = simulate.sample_actions(keys[d], scores, problem.budget, temperature=jnp.float32(TEMPERATURE),
                                          sampling=kind)
        flat = np.tile(np.asarray(actions).ravel(), cells.size // actions.size)
        np.testing.assert_array_equal(counts[d], np.bincount(cells, weights=flat, minlength=n_cells))
        np.testing.assert_array_equal(pulls[d], np.asarray(actions).sum(-1))
        assert finite[d]
    assert kind == "bernoulli" or (pulls == problem.budget).all()
