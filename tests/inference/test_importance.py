"""VI's own diagnostic: the log joint split by arm, the per-arm Pareto k, and the problem it raises.

References: (a) NumPyro's log joint (``-potential_energy``) at random unconstrained points, which the
split must add up to; (b) importance weights whose tail is known in closed form (exact generalised
Pareto weights of shape k; a Gaussian proposal against a wider or narrower Gaussian target); (c) the
guide's own density, which its per-arm pieces must add up to; (d) a fitted guide against the same
guide with its arm scales shrunk to a fifth (far too narrow: its k must be large and fire the code);
(e) for a guide whose blocks move with the group level, the joint ratio at one draw (NumPyro's
``potential_energy`` and the guide's density), which the group-level ratio and the per-arm
importance bound reduce to with one block draw; (f) the bounded forms (a subset of arms, the group
level streamed) against the one-shot forms at the same draws, written out here with every draw held
at once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import pytest
from numpyro.infer import SVI, Trace_ELBO, init_to_median
from numpyro.infer.util import initialize_model, potential_energy

import bayes_rmab as br
from bayes_rmab.core.likelihood import expert_data
from bayes_rmab.core.simulate import random_transitions
from bayes_rmab.core.transition_priors import prior_for_mode
from bayes_rmab.inference.arm_terms import arm_terms
from bayes_rmab.inference.diagnose import KHAT_BAD, diagnose, khat_problems
from bayes_rmab.inference.diagnostics import verdict
from bayes_rmab.inference.guides import AutoArmBlockNormal
from bayes_rmab.inference.importance import (arm_log_weights, block_log_density, draw_thresholds, group_log_weights,
                                             pareto_k, subset_log_weights, unpack)
from bayes_rmab.inference.results import FitResult
from bayes_rmab.inference.modelling import ModelContext, encode_groups, load_model
from bayes_rmab.workflow.cli import _diagnostics_lines
from bayes_rmab.workflow.ingest import estimate_transitions, logs_to_dataset, simulate_call_logs

N_ARMS = 12


@pytest.fixture(scope="module")
def logged():
    """12 arms in two risk groups, 12 weeks of call logs, 2 expert trajectories of 4 steps naming
    exactly K = 2 arms (so both kinds of likelihood apply)."""
    key = jax.random.key(3)
    transitions = random_transitions(key, N_ARMS, 2)
    groups = np.array(["high", "low", "high"] * (N_ARMS // 3))
    logs = simulate_call_logs(jax.random.fold_in(key, 1), transitions, weeks=12, call_rate=0.3, risk_groups=groups)
    estimate = estimate_transitions(logs)
    problem = br.RMAB(estimate.transitions, 2, 0.9)
    experts = br.rollout(jax.random.fold_in(key, 2), problem, np.tile([0.0, 1.0], (N_ARMS, 1)), n_trajectories=2,
                         horizon=4, temperature=0.1, sampling="exact_k")
    return logs_to_dataset(logs, estimate, budget=2, discount=0.9, trajectories=experts)


def setup(dataset, model, mode, kind):
    spec = load_model(model)
    prior = prior_for_mode(mode, dataset, calls_help=mode == "hierarchical")
    data = expert_data(dataset.problem, dataset.trajectories, transition_prior=prior)
    groups, names = encode_groups(dataset.risk_groups, dataset.problem.n_arms)
    return spec, data, ModelContext(temperature=0.1, kind=kind, groups=groups, n_groups=len(names))


@pytest.mark.parametrize("model, mode, kind", [
    ("monotone", "fixed", "bernoulli"),
    ("monotone", "fixed", "exact_k"),
    ("hierarchical", "fixed", "bernoulli"),
    ("hierarchical", "hierarchical", "bernoulli"),
    ("hierarchical", "hierarchical", "exact_k"),
    ("monotone", "joint", "exact_k"),
])
def test_arm_terms_add_up_to_the_log_joint(logged, model, mode, kind):
    """arms.sum() + shared + rest = -potential_energy at random unconstrained points (3 points, each
    site moved by N(0, 0.7) from the model's initial point); relative tolerance 1e-6 in float64."""
    spec, data, context = setup(logged, model, mode, kind)
    arm_sites, arm_factors = spec.arm_sites(data), spec.arm_factors(data)
    start = initialize_model(jax.random.key(0), spec.model, model_args=(data, context)).param_info.z
    for seed in range(3):
        keys = iter(jax.random.split(jax.random.key(seed + 1), len(start)))
        point = {name: value + 0.7 * jax.random.normal(next(keys), jnp.shape(value), jnp.result_type(value))
                 for name, value in start.items()}
        want = -float(potential_energy(spec.model, (data, context), {}, point))
        terms = arm_terms(spec.model, point, data, context, arm_sites=arm_sites, arm_factors=arm_factors)
        assert terms.arms.shape == (N_ARMS,) and np.all(np.isfinite(terms.arms))
        got = float(terms.arms.sum() + terms.shared + terms.rest)
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-8)
        if kind == "bernoulli":  # at the draw's own thresholds the arms' decision terms are the whole factor
            np.testing.assert_allclose(float(terms.rest), 0.0, atol=1e-8)
        else:
            assert float(terms.rest) > 0  # -log P(sum of Bernoullis = K) > 0


def poisson_binomial(p: np.ndarray, k: int) -> float:
    """P(sum of independent Bernoulli(p_i) = k), by the textbook recursion over the trials in float64."""
    count = np.zeros(len(p) + 1)
    count[0] = 1.0
    for p_i in p:
        count[1:] = count[1:] * (1 - p_i) + count[:-1] * p_i
        count[0] *= 1 - p_i
    return float(count[k])


def test_exact_k_rest_is_minus_log_count_probability_far_from_the_data(logged):
    """Under exact-K, ``rest`` is ``-sum_steps log P(sum_i Bernoulli(p_i) = K)`` at the draw's own
    thresholds (a sum of positive terms) also where decisions lie far beyond the Bernoulli clamp (23
    temperatures), as at a point of `test_arm_terms_add_up_to_the_log_joint` with rewards 6 times
    larger (clamped, ``rest`` came out -310 there).  Reference: the count's
    probability by the Poisson-binomial recursion (`poisson_binomial`) at the probabilities
    ``sigmoid((x - lam) / t)`` (x from `arm_indices` at the draw's transitions, ``lam`` the terms'
    thresholds); relative tolerance 1e-6.  The arms' terms differ from the clamped ones (``clamp=True``) by
    exactly what the clamp takes from their log-sigmoids, written out in NumPy."""
    from numpyro import handlers

    from bayes_rmab.core.likelihood import arm_indices, at_drawn_transitions

    spec, data, context = setup(logged, "hierarchical", "hierarchical", "exact_k")
    start = initialize_model(jax.random.key(0), spec.model, model_args=(data, context)).param_info.z
    keys = iter(jax.random.split(jax.random.key(1), len(start)))
    point = {name: value + 0.7 * jax.random.normal(next(keys), jnp.shape(value), jnp.result_type(value))
             for name, value in start.items()}
    point["group_log_increment"] = point["group_log_increment"] + np.log(6.0)
    terms = arm_terms(spec.model, point, data, context, arm_sites=spec.arm_sites(data), arm_factors=spec.arm_factors(data))
    constrained = {name: numpyro.distributions.biject_to(site["fn"].support)(point[name]) for name, site in
                   handlers.trace(handlers.seed(spec.model, 0)).get_trace(data, context).items()
                   if site["type"] == "sample" and not site["is_observed"]}
    sites = handlers.trace(handlers.substitute(handlers.seed(spec.model, 0), data=constrained)).get_trace(data, context)
    values = {name: site["value"] for name, site in sites.items()}
    indices = np.asarray(arm_indices(values["rewards"], at_drawn_transitions(data, values)))
    states, actions = np.asarray(data.states), np.asarray(data.actions)
    scores = indices[np.arange(N_ARMS), states]  # (J, H, N)
    z = (scores - np.asarray(terms.thresholds)[..., None]) / context.temperature
    assert np.mean(np.abs(z) > 23.1) > 0.1  # far beyond the clamp
    p = 1 / (1 + np.exp(-z))
    want_rest = -sum(np.log(poisson_binomial(p[j, h], data.budget)) for j in range(z.shape[0]) for h in range(z.shape[1]))
    np.testing.assert_allclose(float(terms.rest), want_rest, rtol=1e-6)
    clamped = arm_terms(spec.model, point, data, context, arm_sites=spec.arm_sites(data),
                        arm_factors=spec.arm_factors(data), clamp=True)

    def log_sigmoid_terms(z):  # each arm's decisions, summed over steps
        return np.where(actions > 0, -np.logaddexp(0, -z), -np.logaddexp(0, z)).sum(axis=(0, 1))

    bound = np.log((1 - 1e-10) / 1e-10)
    excess = log_sigmoid_terms(z) - log_sigmoid_terms(np.clip(z, -bound, bound))
    assert excess.min() < -10  # what the clamp took from some arm's own terms
    np.testing.assert_allclose(np.asarray(terms.arms - clamped.arms), excess, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("k", [0.3, 0.6, 0.9])
def test_pareto_k_recovers_the_shape_of_generalised_pareto_weights(k):
    """Weights U^-k, U uniform, are exactly Pareto with shape k.  Over 50 columns of 4000 draws the
    estimates average within 0.08 of k (one column's own error is about 0.1: its tail holds 190
    draws) and none is further than 0.45."""
    u = np.random.default_rng(int(10 * k)).uniform(size=(4000, 50))
    estimated = pareto_k(-k * np.log(u))
    assert estimated.shape == (50,)
    assert abs(np.mean(estimated) - k) < 0.08 and np.max(np.abs(estimated - k)) < 0.45, estimated


def test_pareto_k_of_gaussian_proposals():
    """q = N(0, 1) against p = N(0, s^2): bounded weights for s < 1 (every k < 0.5); for s = 3 a tail
    of shape 1 - 1/s^2 = 0.89, read lower from 4000 draws (the tail is Pareto only up to a log
    factor): their mean over 20 columns above 0.7.  A weight of zero (-inf) is fine, a NaN one is an
    infinite k."""
    x = np.random.default_rng(0).normal(size=(4000, 20))
    narrow_target = -0.5 * (x / 0.7) ** 2 + 0.5 * x**2
    wide_target = -0.5 * (x / 3.0) ** 2 + 0.5 * x**2
    assert np.all(pareto_k(narrow_target) < 0.5)
    assert np.mean(pareto_k(wide_target)) > KHAT_BAD
    weights = narrow_target.copy()
    weights[0, 0], weights[0, 1] = -np.inf, np.nan
    k = pareto_k(weights)
    assert np.isfinite(k[0]) and k[0] < 0.5 and k[1] == np.inf


def test_khat_rule_and_its_verdict():
    """More than 20% of the arms above 0.7 (or not finite) is a 'vi_khat' problem naming the worst arm,
    and the verdict is 'not yet'; 20% or fewer is silent."""
    arms = [f"a{i}" for i in range(20)]
    assert khat_problems(np.r_[np.full(16, 0.3), 0.9, 1.5, 0.71, 0.8], arms) == []  # 4 of 20: 20%
    (problem,) = khat_problems(np.r_[np.full(15, 0.3), 0.9, np.inf, 0.8, 0.75, 0.71], arms)
    assert problem.code == "vi_khat" and problem.quantity == "pareto_k[a16]" and "NUTS" in problem
    assert verdict([problem]).label == "not yet"
    (group,) = khat_problems(np.full(20, 0.3), arms, 0.8)  # the group level alone
    assert (group.code, group.quantity) == ("vi_khat", "group_pareto_k") and "group-level" in group
    assert khat_problems(np.full(20, 0.3), arms, 0.6) == []


@pytest.fixture(scope="module")
def fitted(logged):
    """The default guide fitted to the hierarchical model with fixed transitions (2000 Adam steps)."""
    spec, data, context = setup(logged, "hierarchical", "fixed", "bernoulli")
    guide = AutoArmBlockNormal(spec.model, arm_sites=spec.arm_sites(data), n_arms=N_ARMS, init_loc_fn=init_to_median)
    svi = SVI(spec.model, guide, numpyro.optim.Adam(0.02, b1=0.9), Trace_ELBO())
    params = svi.run(jax.random.key(0), 2000, data, context, progress_bar=False).params
    return spec, data, context, guide, params


def test_guide_pieces_add_up_to_its_density(fitted):
    spec, data, context, guide, params = fitted
    flat = guide.get_posterior(params).sample(jax.random.key(1), (5,))
    blocks, globals_ = guide.split(flat)
    np.testing.assert_array_equal(guide.join(blocks, globals_), flat)
    loc, scale_tril = guide.arm_conditionals(params, globals_)
    pieces = block_log_density(blocks, loc, scale_tril).sum(-1) + guide.global_log_density(params, globals_)
    np.testing.assert_allclose(pieces, guide.get_posterior(params).log_prob(flat), rtol=1e-9)


def test_fitted_guide_passes_and_a_too_narrow_one_fails(fitted):
    """1000 draws: the fitted guide's k stays below 0.7 for all but at most one arm (the rule silent);
    with every arm's scale shrunk to a fifth most arms' k exceed 0.7 and the rule fires."""
    spec, data, context, guide, params = fitted
    narrow = {**params, "auto_block_scale_tril": 0.2 * params["auto_block_scale_tril"]}

    def khat(params):
        flat = guide.get_posterior(params).sample(jax.random.key(1), (1000,))
        weights = arm_log_weights(flat, guide, params, spec.model, data, context, arm_sites=spec.arm_sites(data),
                                  arm_factors=spec.arm_factors(data))
        return pareto_k(weights.log_weights)

    good, bad = khat(params), khat(narrow)
    assert np.sum(good > KHAT_BAD) <= 1 and khat_problems(good) == [], good
    assert np.mean(bad > KHAT_BAD) >= 0.5 and np.median(bad) > np.median(good) + 0.3, bad
    assert [p.code for p in khat_problems(bad)] == ["vi_khat"]


def test_group_level_k_sees_a_too_narrow_or_misplaced_group_level(fitted):
    """The group-level ratios (200 group draws, each arm integrated over the same 4 block draws).
    The fitted mean-field group level is itself borderline here (k 0.55-0.9 with the seed: 6 arms a
    group, skewed spreads), so the good proposal is the fitted one twice as wide (k below 0.7, the rule
    silent); with the group-level scales shrunk to a fifth, or the locations moved by 3 of their
    scales, k is above 0.7 and the rule fires."""
    spec, data, context, guide, params = fitted

    def group_k(params):
        weights = group_log_weights(jax.random.key(2), guide, params, spec.model, data, context,
                                    arm_sites=spec.arm_sites(data), arm_factors=spec.arm_factors(data),
                                    num_groups=200, num_blocks=4)
        assert weights.shape == (200,)
        return pareto_k(weights[:, None])[0]

    wide = {**params, "auto_global_scale": 2.0 * params["auto_global_scale"]}
    good = group_k(wide)
    assert good < KHAT_BAD and khat_problems(np.zeros(N_ARMS), None, good) == []
    narrow = {**params, "auto_global_scale": 0.2 * params["auto_global_scale"]}
    moved = {**params, "auto_global_loc": params["auto_global_loc"] + 3 * params["auto_global_scale"]}
    for bad in (narrow, moved):
        k = group_k(bad)
        assert k > KHAT_BAD
        assert [p.code for p in khat_problems(np.zeros(N_ARMS), None, k)] == ["vi_khat"]


def test_vi_fit_records_pareto_k_per_arm_and_a_bad_one_is_not_yet(logged):
    """fit(method=VI()) keeps one k per arm in fit_history (dims arm) and the group level's, and
    judges them (`khat_problems`); the same fit with every arm's k at 0.9 is 'vi_khat', and the CLI's
    verdict says 'not yet'."""
    result = br.fit(logged, method=br.VI(num_steps=1000, num_samples=20), progress_bar=False)
    khat = result.idata.fit_history["pareto_k"]
    assert khat.dims == ("arm",) and khat.sizes["arm"] == N_ARMS and np.all(~np.isnan(khat.values))
    assert np.isfinite(float(result.idata.fit_history["group_pareto_k"]))
    assert list(khat["arm"].values) == list(result.idata.posterior["arm"].values)
    group = float(result.idata.fit_history["group_pareto_k"])
    assert ("vi_khat" in [p.code for p in result.problems]) == bool(khat_problems(khat.values, None, group))
    idata = result.idata.copy()
    idata.fit_history["pareto_k"] = khat * 0 + 0.9
    idata.fit_history["group_pareto_k"] = idata.fit_history["group_pareto_k"] * 0
    problems = [p for p in diagnose(idata, "vi") if p.code == "vi_khat"]
    assert len(problems) == 1 and problems[0].quantity == f"pareto_k[{khat['arm'].values[0]}]"
    lines = _diagnostics_lines(FitResult(idata, "vi", result.model, problems))
    assert lines[0].startswith("verdict: not yet") and "vi_khat" in lines[0] and "NUTS" in lines[1]


def test_the_check_is_sized_by_the_fit():
    """The default fit gets 1,000 draws and a 200 x 4 group grid; shorter fits a smaller check."""
    from bayes_rmab.inference.vi import diagnostic_grid

    assert diagnostic_grid(br.VI()) == (1000, 200, 4) == diagnostic_grid(br.VI(num_steps=5000))
    assert diagnostic_grid(br.VI(num_steps=1000)) == (500, 100, 4)
    assert diagnostic_grid(br.VI(num_steps=500)) == (250, 0, 0)
    assert diagnostic_grid(br.VI(num_steps=100)) == (0, 0, 0)
    # a large cohort: the group draws held to 4 x 10^7 arm evaluations, not below 100
    assert diagnostic_grid(br.VI(), 50_000) == (1000, 200, 4)
    assert diagnostic_grid(br.VI(), 100_000) == (1000, 100, 4) == diagnostic_grid(br.VI(), 1_000_000)
    assert diagnostic_grid(br.VI(num_steps=500), 1_000_000) == (250, 0, 0)


def test_the_subset_of_arms_follows_the_seed():
    """Every arm up to DIAGNOSTIC_ARMS; above, that many distinct arms in increasing order, the same
    for the same key and others for another."""
    from bayes_rmab.inference.vi import DIAGNOSTIC_ARMS, diagnostic_arms

    assert diagnostic_arms(jax.random.key(0), DIAGNOSTIC_ARMS) is None
    arms = diagnostic_arms(jax.random.key(0), 100_000)
    assert arms.shape == (DIAGNOSTIC_ARMS,) and np.all(np.diff(arms) > 0) and 0 <= arms[0] and arms[-1] < 100_000
    np.testing.assert_array_equal(arms, diagnostic_arms(jax.random.key(0), 100_000))
    assert not np.array_equal(arms, diagnostic_arms(jax.random.key(1), 100_000))
    assert diagnostic_arms(jax.random.key(0), 12, max_arms=5).tolist() == sorted(set(diagnostic_arms(
        jax.random.key(0), 12, max_arms=5).tolist()))


def test_a_subset_of_arms_equals_the_full_ratios_at_the_same_thresholds(logged):
    """`subset_log_weights` (the model on 5 of the 12 arms' data alone: exact-K, the logs' Dirichlet
    rows cut down) = `arm_log_weights` of every arm at the same guide draws and thresholds, those
    arms' columns, for a guide at its start (the identity holds for any); relative tolerance 1e-9
    (float64: only the order of the sums differs)."""
    spec, data, context = setup(logged, "monotone", "joint", "exact_k")
    terms = dict(arm_sites=spec.arm_sites(data), arm_factors=spec.arm_factors(data))
    thresholds = jnp.broadcast_to(jnp.linspace(0.1, 0.5, data.shape[1]), data.shape[:2])  # any: an identity
    arms = jnp.asarray([1, 4, 5, 8, 11])
    key = jax.random.key(5)

    @jax.jit  # one compilation: the guide's set-up and the eager model evaluations cost more than the test
    def both(data, context):
        guide = AutoArmBlockNormal(spec.model, arm_sites=terms["arm_sites"], n_arms=N_ARMS, init_loc_fn=init_to_median)
        svi = SVI(spec.model, guide, numpyro.optim.Adam(0.02), Trace_ELBO())
        params = svi.get_params(svi.init(jax.random.key(0), data, context))
        params = {**params, "auto_block_scale_tril": 3 * params["auto_block_scale_tril"]}  # spread the draws
        got = subset_log_weights(key, guide, params, spec.model, data, context, arms=arms, num_draws=20,
                                 thresholds=thresholds, **terms)
        flat = jax.vmap(guide.get_posterior(params).sample)(jax.random.split(key, 20))  # the same draws, all held
        full = arm_log_weights(flat, guide, params, spec.model, data, context, thresholds=thresholds, batch=1, **terms)
        return got, full.log_weights

    got, want = both(data, context)
    assert got.shape == (20, 5) and np.all(np.isfinite(got))
    np.testing.assert_allclose(got, want[:, arms], rtol=1e-9)


def test_streamed_group_ratios_equal_the_one_shot_form(fitted):
    """`group_log_weights` (one group draw at a time, the block draws accumulated by logaddexp, as at
    large N) = the formula with every (G L) latent vector and the (G, L, N) terms held at once, at the
    same draws; relative tolerance 1e-9 (float64)."""
    spec, data, context, guide, params = fitted
    terms = dict(arm_sites=spec.arm_sites(data), arm_factors=spec.arm_factors(data))
    G, L = 4, 3
    key = jax.random.key(6)

    @jax.jit
    def one_shot(params):
        group_key, block_key = jax.random.split(key)
        posterior = guide.get_posterior(params)
        _, globals_ = guide.split(jax.vmap(posterior.sample)(jax.random.split(group_key, G)))  # (G, Gdim)
        blocks, _ = guide.split(posterior.sample(block_key, (L,)))  # (L, N, d)
        loc, scale_tril = guide.arm_conditionals(params, globals_[:1])
        log_q_blocks = block_log_density(blocks, loc, scale_tril)  # (L, N)
        flat = guide.join(jnp.broadcast_to(blocks[None], (G,) + blocks.shape),
                          jnp.broadcast_to(globals_[:, None], (G, L) + globals_.shape[-1:])).reshape(G * L, -1)
        split = jax.vmap(lambda latent: arm_terms(spec.model, unpack(guide, latent), data, context, **terms))(flat)
        arms = split.arms.reshape(G, L, N_ARMS) - log_q_blocks
        shared = split.shared.reshape(G, L)[:, 0]
        rest = split.rest.reshape(G, L).mean(1)
        return (shared - guide.global_log_density(params, globals_) + rest
                + (jax.scipy.special.logsumexp(arms, axis=1) - jnp.log(L)).sum(-1))

    streamed = jax.jit(lambda params: group_log_weights(key, guide, params, spec.model, data, context, num_groups=G,
                                                        num_blocks=L, batch=1, **terms))
    np.testing.assert_allclose(streamed(params), one_shot(params), rtol=1e-9)


def test_a_too_narrow_guide_fails_on_a_subset_of_arms(fitted):
    """The check of a large cohort, shrunk: 6 of the 12 arms (drawn by the seed), 400 draws, at the mean
    thresholds of 8 full draws (`draw_thresholds`: (draws, J, H)).  The fitted guide's k stay below 0.7 but for at most one arm; with the arm
    scales shrunk to a fifth most exceed it and the rule fires, its sentence saying the arms were a
    random subset."""
    from bayes_rmab.inference.vi import diagnostic_arms

    spec, data, context, guide, params = fitted
    terms = dict(arm_sites=spec.arm_sites(data), arm_factors=spec.arm_factors(data))
    arms = jnp.asarray(diagnostic_arms(jax.random.key(7), N_ARMS, max_arms=6))
    narrow = {**params, "auto_block_scale_tril": 0.2 * params["auto_block_scale_tril"]}

    @jax.jit  # one compilation for both guides
    def log_weights(params):
        thresholds = draw_thresholds(jax.random.key(8), guide, params, spec.model, data, context, num_draws=8, **terms)
        return thresholds, subset_log_weights(jax.random.key(9), guide, params, spec.model, data, context, arms=arms,
                                              num_draws=400, thresholds=thresholds.mean(0), **terms)

    def khat(params):
        thresholds, weights = log_weights(params)
        assert thresholds.shape == (8,) + data.shape[:2]
        return pareto_k(weights)

    good, bad = khat(params), khat(narrow)
    assert good.shape == (6,) and np.sum(good > KHAT_BAD) <= 1 and khat_problems(good, of_arms=N_ARMS) == [], good
    assert np.mean(bad > KHAT_BAD) >= 0.5, bad
    (problem,) = khat_problems(bad, of_arms=N_ARMS)
    assert problem.code == "vi_khat" and "of 6 arms checked at random among 12" in problem


def coupled_guide_with_coupling(spec, data, context):
    """A coupled guide at its start, its couplings moved off zero (0.5 standard normal) so that the arms'
    blocks depend on the group level: (guide, params).  Shared with `test_group_resample`."""
    from numpyro.optim import Adam

    from bayes_rmab.inference.guides import AutoArmCoupledNormal

    guide = AutoArmCoupledNormal(spec.model, arm_sites=spec.arm_sites(data), n_arms=N_ARMS, groups=context.groups,
                                 group_sites=spec.group_sites(data), init_loc_fn=init_to_median)
    svi = SVI(spec.model, guide, Adam(0.01), Trace_ELBO())
    params = svi.get_params(svi.init(jax.random.key(0), data, context))
    rng = np.random.default_rng(4)
    params = {name: value + (0.5 * rng.normal(size=value.shape) if name.endswith("coupling") else 0)
              for name, value in params.items()}
    return guide, params


def test_coupled_guide_ratios_with_one_block_are_the_joint_ratio(logged):
    """With blocks that move with the group level (`AutoArmCoupledNormal` at random couplings), the
    group-level ratio with one block draw, and the per-arm importance bound with one particle, are the
    joint ratio ``log p(theta) - log q(theta)`` at the same draw.  Reference: NumPyro's
    ``potential_energy`` and the guide's own density, at the draw made by its transform from the same
    standard normals (the bound with that particle twice: the same).  The hierarchical reward model with
its transitions known: its group level is the group's reward location and spread."""
    from jax.scipy.linalg import solve_triangular

    from bayes_rmab.inference.arm_elbo import arm_importance_bound
    from bayes_rmab.inference.importance import group_log_weights_at, unpack

    spec, data, context = setup(logged, "hierarchical", "fixed", "bernoulli")
    sites = dict(arm_sites=spec.arm_sites(data), arm_factors=spec.arm_factors(data))
    guide, params = coupled_guide_with_coupling(spec, data, context)
    posterior, transform = guide.get_posterior(params), guide.get_transform(params)
    _, globals_ = guide.split(posterior.sample(jax.random.key(1), (3,)))
    standard, _ = guide.split(jax.random.normal(jax.random.key(2), (1, guide.latent_dim)))
    got = jax.jit(lambda g, e: group_log_weights_at(g, e, guide, params, spec.model, data, context, **sites))(
        globals_, standard)
    eps = solve_triangular(params["auto_global_scale_tril"], (globals_ - params["auto_global_loc"]).T, lower=True).T
    draws = transform(guide.join(jnp.broadcast_to(standard, (3,) + standard.shape[1:]), eps))
    joint = jax.jit(jax.vmap(lambda draw: -potential_energy(spec.model, (data, context), {}, unpack(guide, draw))))
    want = np.asarray(joint(draws) - posterior.log_prob(draws))
    np.testing.assert_allclose(got, want, rtol=1e-7)
    bound = jax.jit(lambda g, e: arm_importance_bound(g, e, guide, params, spec.model, data, context, **sites))
    np.testing.assert_allclose(bound(globals_[0], jnp.concatenate([standard, standard])), want[0], rtol=1e-7)


@pytest.mark.slow  # about 15 s of compiling for an option that is not the default
def test_vi_with_the_coupled_guide_and_arm_particles_runs(logged):
    """``VI(guide="coupled", particles=2)`` reaches the guide (its group level a full Gaussian) and the
    per-arm importance-weighted objective through `fit`."""
    result = br.fit(logged, method=br.VI(num_steps=100, num_samples=10, guide="coupled", particles=2),
                    progress_bar=False)
    assert result.idata.posterior["rewards"].shape[:3] == (1, 10, N_ARMS)
    assert np.isfinite(result.idata.fit_history["loss"].values).all()
    assert result.idata.fit_history.attrs["guide"] == "coupled"
