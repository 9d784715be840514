"""Partial reviews: trajectories with a mask of reviewed decisions, in the likelihood, the dataset file
and the experts' decisions file.

Reference (`masked_reference`), written for this test only: Python loops over every step and every
*reviewed* arm, the soft top-k threshold of the step by SciPy's Brent root over *all* arms (an
unreviewed arm still competes for the K calls), the clamped Bernoulli term ``a log p + (1 - a)
log(1 - p)``; for the exact-K kind, the probability of the step's reviewed decisions by listing every
K-subset with itertools and adding up those that agree with every reviewed decision (on a fully
reviewed step, only the observed one).  It shares no code with `bayes_rmab.core.likelihood`
(no JAX, no Newton iteration, no custom derivative), so agreement to 1e-10 is a real check.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.special import expit, logsumexp

from bayes_rmab.core.data import RMABDataset, load_dataset, save_dataset
from bayes_rmab.core.likelihood import (
    arm_indices, decision_log_likelihood, expert_data, resolve_kind, trajectory_log_likelihood,
)
from bayes_rmab.core.problem import RMAB, Trajectories

TEMPERATURE = 0.05
CLAMP = 1e-10


def masked_reference(indices, states, actions, observed, budget, temperature, kind):
    """Per-trajectory log-likelihood (J,) summed decision by decision over the reviewed ones."""
    n_trajectories, horizon, n_arms = states.shape
    total = np.zeros(n_trajectories)
    subsets = list(itertools.combinations(range(n_arms), budget))
    for j in range(n_trajectories):
        for h in range(horizon):
            scores = np.array([indices[i, states[j, h, i]] for i in range(n_arms)], dtype=np.float64)
            if kind == "exact_k":
                logits = scores / temperature
                agree = [s for s in subsets if all((i in s) == bool(actions[j, h, i])
                                                   for i in range(n_arms) if observed[j, h, i])]
                total[j] += logsumexp([logits[list(s)].sum() for s in agree]) - logsumexp(
                    [logits[list(s)].sum() for s in subsets])
                continue
            lam = brentq(lambda x: expit((scores - x) / temperature).sum() - budget,
                         scores.min() - 50 * temperature, scores.max() + 50 * temperature, xtol=1e-15, maxiter=500)
            for i in range(n_arms):
                if not observed[j, h, i]:
                    continue
                p = min(max(expit((scores[i] - lam) / temperature), CLAMP), 1 - CLAMP)
                total[j] += np.log(p) if actions[j, h, i] else np.log(1 - p)
    return total


@pytest.fixture(scope="module")
def case():
    """N = 5, M = 2, K = 2, J = 2, H = 4; each step calls exactly K of its arms, then some decisions
    are masked: step (0, 1) has one unreviewed arm, (1, 2) three, (1, 3) all but one; the rest are full."""
    rng = np.random.default_rng(3)
    # each arm: P(engaged next) from (state, action), a call always helps; rewards (0, r) with r > 0
    to_engaged = np.sort(rng.uniform(0.05, 0.95, (5, 2, 2)), axis=-1)
    problem = RMAB(np.stack([1 - to_engaged, to_engaged], axis=-1), 2, 0.9)
    rewards = np.stack([np.zeros(5), rng.uniform(0.2, 1.0, 5)], axis=1)
    shape = (2, 4, 5)
    states = rng.integers(0, 2, size=shape)
    truth = (rng.random(shape).argsort(-1) < 2).astype(int)  # what the experts would have done everywhere
    observed = np.ones(shape, bool)
    observed[0, 1, 4] = False
    observed[1, 2, [0, 2, 3]] = False
    observed[1, 3, :4] = False
    actions = np.where(observed, truth, 0)
    trajectories = Trajectories(states, actions, 2, 2, observed=observed)
    # the 2-state closed form the likelihood uses (checked against bisection in test_whittle.py)
    indices = np.asarray(arm_indices(jnp.asarray(rewards), expert_data(problem, trajectories)))
    return problem, rewards, trajectories, truth, indices


def test_masked_likelihood_matches_the_per_decision_reference(case):
    """Both kinds, and the pointwise terms, against `masked_reference`; tolerance 1e-10 relative, 1e-9
    absolute (float64; the Brent root is exact to 1e-15)."""
    problem, rewards, trajectories, _, indices = case
    data = expert_data(problem, trajectories)
    assert data.exactly_k and resolve_kind(None, data) == "exact_k"  # the full steps call exactly K
    rewards = jnp.asarray(rewards)
    for kind in ("bernoulli", "exact_k"):
        got = np.asarray(trajectory_log_likelihood(rewards, data, temperature=TEMPERATURE, kind=kind))
        want = masked_reference(indices, trajectories.states, trajectories.actions, trajectories.observed_mask,
                                problem.budget, TEMPERATURE, kind)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-9)
        terms = np.asarray(decision_log_likelihood(rewards, data, temperature=TEMPERATURE, kind=kind))
        np.testing.assert_allclose(terms.reshape(2, -1).sum(-1), got, rtol=1e-12, atol=1e-12)
        if kind == "bernoulli":
            assert (terms[~trajectories.observed_mask] == 0).all()


def test_masked_gradient_equals_autodiff_of_the_pointwise_terms(case):
    """The summed Bernoulli likelihood's hand-written gradient (custom VJP, with the mask) against JAX's
    autodiff of the pointwise terms (another code path: implicit threshold derivative); 1e-9."""
    problem, rewards, trajectories, _, _ = case
    data = expert_data(problem, trajectories)
    rewards = jnp.asarray(rewards)
    summed = jax.grad(lambda r: jnp.sum(trajectory_log_likelihood(r, data, temperature=TEMPERATURE)))(rewards)
    pointwise = jax.grad(lambda r: jnp.sum(decision_log_likelihood(r, data, temperature=TEMPERATURE)))(rewards)
    np.testing.assert_allclose(summed, pointwise, rtol=1e-9, atol=1e-9)
    assert np.abs(np.asarray(summed)).max() > 1e-3


def test_an_unreviewed_decision_is_never_read_as_not_called(case):
    """Masking a decision gives the same value whether the experts would have called or not (it is not
    in the data), and a different value from reviewing it as "not called"."""
    problem, rewards, trajectories, truth, _ = case
    rewards = jnp.asarray(rewards)
    j, h, i = 1, 2, 0  # unreviewed in the fixture
    values = {}
    for what, called in (("called", 1), ("not called", 0)):
        full = truth.copy()
        full[j, h, i] = called
        observed = trajectories.observed_mask.copy()
        observed[j, h, i] = True
        reviewed = Trajectories(trajectories.states, np.where(observed, full, 0), 2, 2, observed=observed,
                                allow_over_budget=True)
        values[what] = float(trajectory_log_likelihood(rewards, expert_data(problem, reviewed),
                                                       temperature=TEMPERATURE, kind="bernoulli")[j])
    masked = float(trajectory_log_likelihood(rewards, expert_data(problem, trajectories),
                                             temperature=TEMPERATURE, kind="bernoulli")[j])
    assert abs(masked - values["not called"]) > 1e-3 and abs(masked - values["called"]) > 1e-3
    # the masked value is the reviewed ones minus exactly that decision's term, for either answer
    assert masked > values["not called"] and masked > values["called"]


def test_mask_round_trips_through_the_dataset_file(case, tmp_path):
    problem, _, trajectories, _, _ = case
    path = save_dataset(RMABDataset(problem, trajectories), tmp_path / "partial.nc")
    back = load_dataset(path).trajectories
    np.testing.assert_array_equal(back.observed, trajectories.observed)
    np.testing.assert_array_equal(back.actions, trajectories.actions)
    # a fully reviewed dataset stores no mask at all (files written before masks read the same)
    full = Trajectories(trajectories.states, trajectories.actions, 2, 2, observed=np.ones((2, 4, 5), bool))
    assert full.observed is None
    save_dataset(RMABDataset(problem, full), tmp_path / "full.nc")
    assert load_dataset(tmp_path / "full.nc").trajectories.observed is None


def test_bad_masks_name_the_entry(case):
    _, _, trajectories, _, _ = case
    states, actions = trajectories.states, np.array(trajectories.actions)
    observed = trajectories.observed_mask.copy()
    with pytest.raises(ValueError, match=r"observed must have the shape of actions \(J, H, N\) = \(2, 4, 5\)"):
        Trajectories(states, actions, observed=observed[:, :3])
    where = np.argwhere(~observed)[0]
    actions[tuple(where)] = 1
    with pytest.raises(ValueError, match=rf"actions\[{where[0]}, {where[1]}, {where[2]}\] = 1 but "
                                         rf"observed\[{where[0]}, {where[1]}, {where[2]}\] is False"):
        Trajectories(states, actions, observed=observed)
    with pytest.raises(ValueError, match=r"observed\[0, 0, 0\] = 2; observed is 0/1"):
        Trajectories(states, trajectories.actions, observed=np.where(observed, 2, 0))
    with pytest.raises(ValueError, match="no decision was reviewed"):
        Trajectories(states, np.zeros_like(actions), observed=np.zeros_like(observed))


def test_partial_steps_do_not_make_exact_k_the_default_unless_a_full_step_calls_k(case):
    problem, _, trajectories, _, _ = case
    only_partial = trajectories.observed_mask.copy()
    only_partial[..., 0] = False  # no step reviewed in full
    masked = Trajectories(trajectories.states, np.where(only_partial, trajectories.actions, 0), 2, 2,
                          observed=only_partial)
    assert not masked.pulls_exactly(2) and trajectories.pulls_exactly(2)
    data = expert_data(problem, masked)
    assert resolve_kind(None, data) == "bernoulli"
    with pytest.raises(ValueError, match="of a partial review: every step reviewed in full"):
        trajectory_log_likelihood(jnp.zeros((5, 2)), data, temperature=TEMPERATURE, kind="exact_k")


def test_exact_k_gradient_on_partial_steps_matches_finite_differences(case):
    """d/d rewards of the exact-K likelihood (autodiff through the recursion, partial steps included)
    against central differences of `masked_reference` (enumeration), step 1e-6; tolerance 1e-6."""
    problem, rewards, trajectories, _, _ = case
    data = expert_data(problem, trajectories)
    got = jax.grad(lambda r: jnp.sum(trajectory_log_likelihood(r, data, temperature=TEMPERATURE, kind="exact_k")))(
        jnp.asarray(rewards))

    def reference(r):
        indices = np.asarray(arm_indices(jnp.asarray(r), data))
        return masked_reference(indices, trajectories.states, trajectories.actions, trajectories.observed_mask,
                                problem.budget, TEMPERATURE, "exact_k").sum()

    want = np.zeros_like(rewards)
    for index in np.ndindex(rewards.shape):
        up, down = rewards.copy(), rewards.copy()
        up[index] += 1e-6
        down[index] -= 1e-6
        want[index] = (reference(up) - reference(down)) / 2e-6
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    assert np.abs(want).max() > 1e-2
