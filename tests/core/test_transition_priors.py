"""The transition priors: hierarchical rows pooled within risk groups, and calls that help.

References: the rows and the logs' log-likelihood written out in NumPy (softmax, multinomial counts),
the Beta and Normal densities from SciPy, and first-order stochastic dominance checked on the
cumulative sums of the rows.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import pytest
from scipy import stats

from bayes_rmab.core.data import RMABDataset
from bayes_rmab.core.problem import RMAB, Trajectories
from bayes_rmab.core.transition_priors import (SPREAD_BOUND, DirichletRows, HierarchicalRows, moved_up,
                                               prior_for_mode)


def test_moved_up_is_the_passive_row_plus_a_share_of_the_gap_for_two_states():
    """M = 2: ``P(s -> 1 | call) = p + lam (1 - p)`` exactly."""
    rng = np.random.default_rng(0)
    p = rng.uniform(size=(50,))
    share = rng.uniform(size=(50,))
    rows = np.stack([1 - p, p], -1)
    np.testing.assert_allclose(np.asarray(moved_up(jnp.asarray(rows), jnp.asarray(share)))[:, 1], p + share * (1 - p),
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("n_states", [3, 5])
def test_moved_up_dominates_the_row_it_moves(n_states):
    """Every next state at least as engaged is at least as likely, the rows stay distributions, and a
    share of 1 moves every beneficiary one state up."""
    rng = np.random.default_rng(n_states)
    rows = rng.dirichlet(np.ones(n_states), size=200)
    share = rng.uniform(size=200)
    moved = np.asarray(moved_up(jnp.asarray(rows), jnp.asarray(share)))
    np.testing.assert_allclose(moved.sum(-1), 1.0, atol=1e-12)
    at_least = lambda r: np.cumsum(r[:, ::-1], -1)[:, ::-1]  # noqa: E731  P(next >= m)
    assert np.all(at_least(moved) >= at_least(rows) - 1e-12)
    full = np.asarray(moved_up(jnp.asarray(rows), jnp.ones(200)))
    np.testing.assert_allclose(full[:, 1:-1], rows[:, :-2], atol=1e-12)
    np.testing.assert_allclose(full[:, -1], rows[:, -2:].sum(-1), atol=1e-12)


def _softmax_rows(logits):
    full = np.concatenate([np.zeros(logits.shape[:-1] + (1,)), logits], -1)
    full = np.exp(full - full.max(-1, keepdims=True))
    return full / full.sum(-1, keepdims=True)


def _trace(prior, values):
    model = numpyro.handlers.substitute(numpyro.handlers.seed(prior.sample, 0), data=values)
    return numpyro.handlers.trace(model).get_trace()


@pytest.mark.parametrize("calls_help", [True, False])
@pytest.mark.parametrize("n_states", [2, 3])
def test_hierarchical_rows_and_their_logs_term_match_a_numpy_reference(calls_help, n_states):
    """At a random point: the rows (NumPy softmax of group logit + spread * z, the call rows moved up or
    pooled), the logs' multinomial term per arm, and the prior densities (SciPy) of every site."""
    rng = np.random.default_rng(10 * n_states + calls_help)
    n_arms, n_groups, m = 7, 2, n_states
    counts = rng.integers(0, 6, size=(n_arms, m, 2, m)).astype(float)
    groups = np.array([0, 1, 0, 1, 1, 0, 1])
    prior = HierarchicalRows(counts, groups, n_groups=n_groups, calls_help=calls_help).prepared(counts.shape, jnp.float64)
    values = {
        "transitions_group_logits": rng.normal(size=(n_groups, m, m - 1)),
        "transitions_passive_spread": rng.uniform(0.1, 0.9, size=(n_groups, m)),
        "transitions_call_spread": rng.uniform(0.1, 0.9, size=(n_groups, m)),
        "transitions_passive_z": rng.normal(size=(n_arms, m, m - 1)),
    }
    if calls_help:
        values["transitions_group_share"] = rng.normal(size=(n_groups, m))
        values["transitions_call_z"] = rng.normal(size=(n_arms, m))
    else:
        values["transitions_call_group_logits"] = rng.normal(size=(n_groups, m, m - 1))
        values["transitions_call_z"] = rng.normal(size=(n_arms, m, m - 1))
    trace = _trace(prior, {k: jnp.asarray(v) for k, v in values.items()})
    rows = np.asarray(trace["transitions"]["value"])

    passive = _softmax_rows(values["transitions_group_logits"][groups]
                            + values["transitions_passive_spread"][groups][..., None] * values["transitions_passive_z"])
    if calls_help:
        share = 1 / (1 + np.exp(-(values["transitions_group_share"][groups]
                                  + values["transitions_call_spread"][groups] * values["transitions_call_z"])))
        up = np.concatenate([np.zeros((n_arms, m, 1)), passive[..., :-2], passive[..., -2:].sum(-1, keepdims=True)], -1)
        call = (1 - share[..., None]) * passive + share[..., None] * up
    else:
        call = _softmax_rows(values["transitions_call_group_logits"][groups]
                             + values["transitions_call_spread"][groups][..., None] * values["transitions_call_z"])
    np.testing.assert_allclose(rows, np.stack([passive, call], 2), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(trace["transitions_logs"]["fn"].log_factor),
                               (counts * np.log(rows)).reshape(n_arms, -1).sum(-1), rtol=1e-12)

    spread = stats.beta(2, 2, scale=SPREAD_BOUND)
    want = {
        "transitions_group_logits": stats.norm(0, 2).logpdf(values["transitions_group_logits"]).sum(),
        "transitions_passive_spread": spread.logpdf(values["transitions_passive_spread"]).sum(),
        "transitions_call_spread": spread.logpdf(values["transitions_call_spread"]).sum(),
        "transitions_passive_z": stats.norm.logpdf(values["transitions_passive_z"]).sum(),
        "transitions_call_z": stats.norm.logpdf(values["transitions_call_z"]).sum(),
    }
    if calls_help:
        want["transitions_group_share"] = stats.norm(-1.5, 1.5).logpdf(values["transitions_group_share"]).sum()
    for name, value in want.items():
        site = trace[name]
        np.testing.assert_allclose(float(jnp.sum(site["fn"].log_prob(site["value"]))), value, rtol=1e-10, err_msg=name)
    # the per-arm sites keep one log-density term per arm
    assert trace["transitions_passive_z"]["fn"].batch_shape == (n_arms,)
    assert trace["transitions_call_z"]["fn"].batch_shape == (n_arms,)


def _logged(counts, groups=None):
    n_arms, m = counts.shape[:2]
    transitions = np.full(counts.shape, 1.0 / m)
    trajectories = Trajectories(np.zeros((1, 2, n_arms), int), np.zeros((1, 2, n_arms), int), m, 1)
    return RMABDataset(RMAB(transitions, 1, 0.9), trajectories, risk_groups=groups, transition_counts=counts,
                       transition_concentration=counts + 1.0)


def test_groups_come_in_order_of_first_appearance_and_a_cohort_without_groups_is_one_group():
    counts = np.ones((5, 2, 2, 2), int)
    prior = prior_for_mode("hierarchical", _logged(counts, np.array(["b", "a", "b", "c", "a"])), calls_help=True)
    assert prior.n_groups == 3 and np.asarray(prior.groups).tolist() == [0, 1, 0, 2, 1]
    alone = prior_for_mode("hierarchical", _logged(counts), calls_help=False)
    assert alone.n_groups == 1 and not alone.calls_help and np.asarray(alone.groups).tolist() == [0] * 5
    assert isinstance(prior_for_mode("joint", _logged(counts), calls_help=True), DirichletRows)
    assert prior_for_mode("fixed", _logged(counts)) is None


def test_start_values_are_the_groups_smoothed_frequencies():
    """MAP and VI start every arm at its group's log-odds (counts + 0.5), spreads at half their bound."""
    counts = np.zeros((4, 2, 2, 2))
    counts[:2, 0, 0] = [3, 1]  # group 0 from state 0 without a call: 6 to state 0, 2 to state 1
    prior = HierarchicalRows(counts, np.array([0, 0, 1, 1]), n_groups=2).prepared(counts.shape, jnp.float64)
    start = prior.start_values()
    np.testing.assert_allclose(start["transitions_group_logits"][0, 0, 0], np.log(2.5 / 6.5), rtol=1e-12)
    np.testing.assert_allclose(start["transitions_group_logits"][1, 0, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(start["transitions_passive_spread"], 0.5 * SPREAD_BOUND)
    trace = _trace(prior, start)
    assert np.isfinite(float(jnp.sum(trace["transitions_logs"]["fn"].log_factor)))


def test_dirichlet_call_rows_are_the_passive_rows_moved_up_with_their_own_dirichlet_as_evidence():
    """``joint`` with calls help: the call row is the passive row moved up by the call share, and the
    prior factor is the passive rows' Dirichlet in stick-breaking coordinates plus each call row's
    Dirichlet density (SciPy), one term per arm."""
    rng = np.random.default_rng(3)
    alpha = rng.uniform(0.5, 5.0, size=(4, 2, 2, 2))
    prior = DirichletRows(alpha, calls_help=True).prepared(alpha.shape, jnp.float64)
    unconstrained = rng.normal(size=(4, 2, 1, 1))
    share = rng.uniform(size=(4, 2))
    trace = _trace(prior, {"transitions_unconstrained": jnp.asarray(unconstrained), "transitions_call_share": jnp.asarray(share)})
    rows = np.asarray(trace["transitions"]["value"])
    np.testing.assert_allclose(rows[:, :, 1, 1], rows[:, :, 0, 1] + share * rows[:, :, 0, 0], rtol=1e-12)
    p = rows[:, :, 0, 1]
    jacobian = p * (1 - p)  # the logistic stick-breaking map of a 2-entry row
    want = (stats.beta(alpha[:, :, 0, 1], alpha[:, :, 0, 0]).logpdf(p) + np.log(jacobian)
            + stats.beta(alpha[:, :, 1, 1], alpha[:, :, 1, 0]).logpdf(rows[:, :, 1, 1])).sum(-1)
    np.testing.assert_allclose(np.asarray(trace["transitions_prior"]["fn"].log_factor), want, rtol=1e-9)


def test_a_prior_passes_through_jit_with_its_options_static():
    counts = np.ones((3, 2, 2, 2))
    prior = HierarchicalRows(counts, np.zeros(3, int), n_groups=1).prepared(counts.shape, jnp.float32)
    leaves, structure = jax.tree_util.tree_flatten(prior)
    assert len(leaves) == 2  # counts and groups; n_groups and calls_help are structure
    rebuilt = jax.jit(lambda p: p)(prior)
    assert rebuilt.n_groups == 1 and rebuilt.calls_help is True
