"""The query design: its scores against references written here with loops, and the greedy batch.

References: the mutual information in its Kullback-Leibler form, ``sum_d w_d sum_y p(y | d) log(p(y | d) /
p(y))`` (the module computes the entropy difference instead), and the decision score by reweighting the
draws with each answer's likelihood explicitly, then ``sum_y p(y) sum_i |P(i | y) - P(i)|`` (the module
uses a covariance identity).  Both in NumPy float64 with Python loops over queries and answers.  The
``group_sd`` score likewise: each answer's reweighted draws, their weighted standard deviation of each
value from its definition, ``sum_k [sd(v_k) - sum_y P(y) sd_y(v_k)]`` (the module uses closed forms
without reweighting or division).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bayes_rmab.core.likelihood import expert_data, policy_probabilities
from bayes_rmab.core.problem import RMAB, Trajectories
from bayes_rmab.inference.design import (call_probabilities, choose_queries, choose_review_queries, group_values,
                                         next_week_top_k, query_scores)


def reference_scores(p, top, log_weights):
    w = np.exp(log_weights - log_weights.max())
    w /= w.sum()
    information, decision = [], []
    before = w @ top
    for q in range(p.shape[1]):
        likelihood = {1: p[:, q], 0: 1 - p[:, q]}
        mean = {y: float(w @ likelihood[y]) for y in (0, 1)}
        information.append(sum(float(w @ (likelihood[y] * np.log(likelihood[y] / mean[y]))) for y in (0, 1)))
        moved = 0.0
        for y in (0, 1):
            reweighted = w * likelihood[y] / mean[y]
            moved += mean[y] * np.abs(reweighted @ top - before).sum()
        decision.append(moved)
    return np.array(information), np.array(decision)


def reference_group_sd(p, values, log_weights):
    w = np.exp(log_weights - log_weights.max())
    w /= w.sum()

    def sd(weights, column):
        mean = sum(weights[d] * column[d] for d in range(len(column)))
        return np.sqrt(sum(weights[d] * (column[d] - mean) ** 2 for d in range(len(column))))

    scores = []
    for q in range(p.shape[1]):
        score = 0.0
        for k in range(values.shape[1]):
            after = 0.0
            for likelihood in (p[:, q], 1 - p[:, q]):
                answer = float(w @ likelihood)  # P(y)
                after += answer * sd(w * likelihood / answer, values[:, k])
            score += sd(w, values[:, k]) - after
        scores.append(score)
    return np.array(scores)


def _unrelated_plan(n_draws):
    """(D, 2) next-week indicators driven by a parameter no query sees (every test has this shape: one compilation)."""
    c = np.random.default_rng(9).random(n_draws) < 0.5
    return np.stack([c, ~c], axis=1).astype(float)


def test_scores_match_the_references():
    """Tolerance 1e-10 absolute: float64 sums of a few hundred terms of order 1."""
    rng = np.random.default_rng(0)
    p = rng.uniform(0.02, 0.98, size=(200, 7))
    top = (rng.random((200, 5)) < 0.4).astype(float)
    log_weights = rng.normal(size=200)
    got = query_scores(jnp.asarray(p), jnp.asarray(top), jnp.asarray(log_weights))
    information, decision = reference_scores(p, top, log_weights)
    np.testing.assert_allclose(got.information, information, rtol=0, atol=1e-10)
    np.testing.assert_allclose(got.decision, decision, rtol=0, atol=1e-10)
    assert np.all(np.asarray(got.uncertainty) >= np.asarray(got.information))


def test_group_sd_matches_the_reference():
    """Against the reweighting loop, 1e-10 absolute (float64, a few hundred terms of order 1); never
    negative (an answer's expected standard deviation is at most the current one); 0 without values.
    `group_values` against a loop over groups, exactly."""
    rng = np.random.default_rng(6)
    p = rng.uniform(0.02, 0.98, size=(200, 7))
    values = rng.normal(size=(200, 3)) * [1.0, 0.1, 3.0] + p[:, :3]  # each value tied to one query
    log_weights = rng.normal(size=200)
    top = np.zeros((200, 2))
    got = np.asarray(query_scores(p, top, log_weights, values=values).group_sd)
    np.testing.assert_allclose(got, reference_group_sd(p, values, log_weights), rtol=0, atol=1e-10)
    assert np.all(got >= -1e-12)
    assert np.all(np.asarray(query_scores(p, top, log_weights).group_sd) == 0)
    rewards = rng.normal(size=(4, 5, 3))
    groups = np.array(["b", "a", "b", "c", "a"])
    want = [[np.mean([rewards[d, i, 2] - rewards[d, i, 0] for i in range(5) if groups[i] == g]) for g in "abc"]
            for d in range(4)]
    np.testing.assert_array_equal(group_values(rewards, groups), want)
    assert group_values(rewards, groups, groups=["c", "a"]).shape == (4, 2)


def test_group_sd_prefers_the_query_that_informs_a_group_value():
    """Queries 0 and 1 are equally informative about the parameters (both reveal a coin, p = 0.9 or
    0.1), but only 0's coin moves the group value; 1's answer is about an unrelated parameter (a
    transition, say).  The mutual information cannot tell them apart; ``group_sd`` asks 0 first, and
    after it the value's remaining spread is the noise, which no query reduces.  Deterministic given
    the seeds: 1's score is sampling noise of order 1e-3 against about 0.16 for query 0 (the value's
    sd is sqrt(0.25 + 0.09) = 0.58 before, sqrt(0.9 * 0.1 + 0.09) = 0.42 after either answer)."""
    rng = np.random.default_rng(7)
    a, b = rng.random(400) < 0.5, rng.random(400) < 0.5
    p = np.stack([np.where(a, 0.9, 0.1), np.where(b, 0.9, 0.1), np.full(400, 0.5)], axis=1)
    values = (a + rng.normal(0, 0.3, 400))[:, None]
    top = _unrelated_plan(400)
    first = query_scores(p, top, values=values)
    assert abs(float(first.information[0] - first.information[1])) < 0.02
    assert first.group_sd[0] > 0.12 and first.group_sd[1] < 0.02 and first.group_sd[2] < 1e-12
    design = choose_queries(p, top, size=2, objective="group_sd", values=values)
    assert design.queries[0] == 0 and design.group_sd[0] == pytest.approx(float(first.group_sd[0]), abs=1e-12)


def test_a_batch_does_not_ask_the_same_thing_twice():
    """Query 0 and its twin 1 both reveal the first parameter (p is 0.01 or 0.99 by its sign); query 2
    reveals an independent second one slightly less well.  The greedy batch of two takes 0 (or 1) and
    then 2, not the twin, whose answer the first predicts; ranking by first-pick scores alone would
    take the twins.  Deterministic given the seed; with 16 scenarios the twin's conditional information
    is about 0.01 nats against 0.5 for query 2."""
    rng = np.random.default_rng(1)
    first, second = rng.random(400) < 0.5, rng.random(400) < 0.5
    p = np.stack([np.where(first, 0.99, 0.01), np.where(first, 0.99, 0.01), np.where(second, 0.95, 0.05)], axis=1)
    top = _unrelated_plan(400)
    design = choose_queries(p, top, size=2, objective="information")
    assert design.queries[0] in (0, 1) and design.queries[1] == 2
    assert design.information[1] < query_scores(p, top).information[0]


def test_information_ignores_a_coin_toss_that_uncertainty_asks_first():
    """Query 1 is a coin toss in every draw (p = 0.5: the answer teaches nothing); query 0 reveals a
    parameter.  "Least sure" asks the coin toss first; the mutual information does not."""
    first = np.random.default_rng(4).random(400) < 0.5
    p = np.stack([np.where(first, 0.8, 0.2), np.full(400, 0.5), np.where(first, 0.7, 0.3)], axis=1)
    top = _unrelated_plan(400)
    assert choose_queries(p, top, size=2, objective="uncertainty").queries[0] == 1
    design = choose_queries(p, top, size=2, objective="information")
    assert design.queries[0] == 0 and design.information[0] > 0.15


def test_decision_objective_prefers_the_query_that_moves_the_plan():
    """Queries 0 and 1 are equally informative; only 1's answer predicts who is in next week's top K."""
    rng = np.random.default_rng(2)
    a, b = rng.random(400) < 0.5, rng.random(400) < 0.5
    p = np.stack([np.where(b, 0.9, 0.1), np.where(a, 0.9, 0.1), np.full(400, 0.5)], axis=1)
    top = np.stack([a, ~a], axis=1).astype(float)
    design = choose_queries(p, top, size=2, objective="decision")
    assert design.queries[0] == 1 and design.decision[0] > 0.5


def test_call_probabilities_are_the_policy_probabilities():
    """Against `policy_probabilities` (the soft top-k directly), per draw, 1e-9; the plan indicator
    calls exactly K per draw; the exact-K inclusion probabilities against enumeration, 1e-9."""
    rng = np.random.default_rng(3)
    transitions = np.zeros((4, 2, 2, 2))
    transitions[:, :, 0] = [[0.7, 0.3], [0.4, 0.6]]
    transitions[:, :, 1] = [[0.4, 0.6], [0.2, 0.8]]
    problem = RMAB(transitions, 2, 0.9)
    states = rng.integers(0, 2, size=(1, 3, 4))
    data = expert_data(problem, Trajectories(states, np.zeros_like(states), 2, 2))
    draws = np.concatenate([np.zeros((5, 4, 1)), rng.uniform(0.1, 1, (5, 4, 1))], axis=-1)
    got = np.asarray(call_probabilities(draws, data, temperature=0.1))
    want = jax.jit(jax.vmap(lambda r: policy_probabilities(r, data, temperature=0.1)))(jnp.asarray(draws))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    top = np.asarray(next_week_top_k(draws, data, states[0, -1], budget=2))
    assert top.shape == (5, 4) and (top.sum(-1) == 2).all()
    # exact K: each arm's inclusion probability, against a sum over the K-subsets that hold it
    from itertools import combinations

    from bayes_rmab.core.likelihood import arm_indices, index_scores

    inclusion = np.asarray(call_probabilities(draws, data, temperature=0.1, kind="exact_k"))
    for d in (0, 4):
        logits = np.asarray(index_scores(arm_indices(jnp.asarray(draws[d]), data), data.states)) / 0.1
        for h in range(3):
            weights = {s: np.exp(logits[0, h, list(s)].sum()) for s in combinations(range(4), 2)}
            want = [sum(w for s, w in weights.items() if i in s) / sum(weights.values()) for i in range(4)]
            np.testing.assert_allclose(inclusion[d, 0, h], want, rtol=1e-9, atol=1e-12)


def test_bad_arguments_raise():
    p, top = np.full((3, 4), 0.5), np.zeros((3, 2))
    with pytest.raises(ValueError, match="objective must be one of"):
        choose_queries(p, top, size=1, objective="entropy")
    with pytest.raises(ValueError, match="size must be a whole number from 1 to the 4 candidate queries"):
        choose_queries(p, top, size=5)
    with pytest.raises(ValueError, match=r"in_top_k must have shape \(D, N\) with D=3"):
        choose_queries(p, top[:2], size=1)
    with pytest.raises(ValueError, match="objective 'group_sd' needs values"):
        choose_queries(p, top, size=1, objective="group_sd")
    with pytest.raises(ValueError, match=r"values must have shape \(D, G\) with D=3 draws"):
        choose_queries(p, top, size=1, objective="group_sd", values=np.zeros((2, 1)))


def test_excluded_candidates_are_never_asked_and_keep_one_compilation():
    """Excluding candidates picks what dropping them picks (the same batch and scores, 1e-12), never an
    excluded one; round after round with a growing exclusion and a changing number of arms the draws
    disagree on (3, then 4: one padded width) compiles the greedy search once."""
    from bayes_rmab.inference import design as module

    rng = np.random.default_rng(5)
    p = rng.uniform(0.02, 0.98, size=(300, 12))
    top = (rng.random((300, 6)) < 0.5).astype(float)
    exclude = np.zeros(12, bool)
    exclude[[0, 3, 4]] = True
    values = rng.normal(size=(300, 3)) + p[:, :3]
    for objective in ("information", "decision", "uncertainty", "group_sd"):
        kept = np.flatnonzero(~exclude)
        dropped = choose_queries(p[:, kept], top, size=4, objective=objective, seed=3, values=values)
        excluded = choose_queries(p, top, size=4, objective=objective, seed=3, exclude=exclude, values=values)
        np.testing.assert_array_equal(excluded.queries, kept[dropped.queries])
        np.testing.assert_allclose(excluded.information, dropped.information, rtol=0, atol=1e-12)
        np.testing.assert_allclose(excluded.decision, dropped.decision, rtol=0, atol=1e-12)
        np.testing.assert_allclose(excluded.group_sd, dropped.group_sd, rtol=0, atol=1e-12)
    for objective in ("information", "group_sd"):
        module._greedy.clear_cache()
        asked = np.zeros(12, bool)
        for round_, agreed in enumerate((3, 2)):  # arms every draw agrees on: 6 - 3 and 6 - 2 arms vary
            plan = top.copy()
            plan[:, :agreed] = 1.0
            design = choose_queries(p, plan, size=3, objective=objective, seed=round_, exclude=asked,
                                    values=values + round_)  # new draws each round, the same shapes
            assert not asked[design.queries].any()
            asked[design.queries] = True
        assert module._greedy._cache_size() == 1, objective
    with pytest.raises(ValueError, match="from 1 to the 3 candidate queries not excluded"):
        choose_queries(p[:, :4], top, size=4, exclude=np.array([True, False, False, False]))


@pytest.mark.parametrize("objective", ["information", "decision", "uncertainty", "random", "group_sd"])
@pytest.mark.parametrize("with_transitions", [False, True])
def test_review_queries_in_chunks_are_the_whole_computation(objective, with_transitions):
    """`choose_review_queries` against `choose_queries` on the (D, Q) probabilities whole (the path before
    chunks): 6 steps of 12 arms in chunks of 4, 3, 2 and 1 steps (the last chunks padded), a pool of 7 of
    the 60 candidates, so that the pool is merged across chunks.  The same picks; the scores to 1e-12
    (float64; a chunk's sums over draws are the same sums, rounded in another order at most)."""
    rng = np.random.default_rng(5)
    n_arms, n_draws = 12, 9
    transitions = np.zeros((n_arms, 2, 2, 2))
    transitions[:, :, 0] = [[0.7, 0.3], [0.4, 0.6]]
    transitions[:, :, 1] = [[0.4, 0.6], [0.2, 0.8]]
    states = rng.integers(0, 2, size=(2, 3, n_arms))
    data = expert_data(RMAB(transitions, 3, 0.9), Trajectories(states, np.zeros_like(states), 2, 3))
    draws = np.concatenate([np.zeros((n_draws, n_arms, 1)), rng.uniform(0.1, 1, (n_draws, n_arms, 1))], axis=-1)
    drawn = None
    if with_transitions:
        drawn = np.broadcast_to(transitions, (n_draws, *transitions.shape)).copy()
        drawn[:, :, :, 1, 1] = rng.uniform(0.7, 0.95, (n_draws, n_arms, 2))
        drawn[:, :, :, 1, 0] = 1 - drawn[:, :, :, 1, 1]
    candidates = rng.random(states.shape) < 0.85
    flat = np.flatnonzero(candidates)
    top = np.asarray(next_week_top_k(draws, data, states[-1, -1], budget=3, transition_draws=drawn))
    probability = np.asarray(call_probabilities(draws, data, temperature=0.1, transition_draws=drawn))
    values = group_values(draws, np.arange(n_arms) % 3)
    want = choose_queries(probability.reshape(n_draws, -1)[:, flat], top, size=4, objective=objective, pool=7,
                          scenarios=5, seed=3, values=values)
    for steps in (4, 3, 2, 1):
        got = choose_review_queries(draws, data, candidates, top, temperature=0.1, transition_draws=drawn, size=4,
                                    objective=objective, pool=7, scenarios=5, seed=3,
                                    chunk_elements=steps * n_draws * n_arms, values=values)
        np.testing.assert_array_equal(got.queries, want.queries)
        for name in ("information", "uncertainty", "decision", "call_probability", "group_sd"):
            np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-12, atol=1e-12, err_msg=name)


def test_review_queries_check_their_candidates():
    states = np.zeros((1, 2, 3), int)
    transitions = np.zeros((3, 2, 2, 2))
    transitions[..., 0, :], transitions[..., 1, :] = [0.6, 0.4], [0.3, 0.7]
    data = expert_data(RMAB(transitions, 1, 0.9), Trajectories(states, np.zeros_like(states), 2, 1))
    draws, top = np.full((2, 3, 2), 0.5), np.zeros((2, 3))
    with pytest.raises(ValueError, match=r"candidates must have the trajectories' shape \(J, H, N\) = \(1, 2, 3\)"):
        choose_review_queries(draws, data, np.ones((1, 3, 3), bool), top, temperature=0.1, size=1)
    with pytest.raises(ValueError, match="size must be a whole number from 1 to the 2 candidate queries"):
        choose_review_queries(draws, data, np.eye(2, 3, dtype=bool)[None], top, temperature=0.1, size=3)
