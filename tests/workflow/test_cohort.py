"""The demo cohort: published group dynamics, per-arm variation, features and the current rule."""

import numpy as np
import pytest

from bayes_rmab.workflow.cohort import GROUPS, KANG_PASSIVE, call_effect, demo_cohort, simulate_current_rule


@pytest.fixture(scope="module")
def cohort():
    return demo_cohort(0, n_per_group=(30, 40, 30), budget=10)


def test_group_table_is_the_published_one(cohort):
    want = np.array([KANG_PASSIVE[g] for g in GROUPS])  # (G, from, to)
    np.testing.assert_allclose(cohort.group_transitions[:, :, 0, :], want, rtol=0, atol=1e-15)
    np.testing.assert_allclose(want[1:], [[[0.731, 0.269], [0.172, 0.828]], [[0.766, 0.234], [0.334, 0.666]]])
    np.testing.assert_allclose(want[0], [[0.020, 0.980], [0.050, 0.950]])
    pulled = cohort.group_transitions[:, :, 1, 1]
    # the default effect: a call closes a fifth of the gap to adherence, from every row
    np.testing.assert_allclose(pulled, want[:, :, 1] + 0.2 * (1 - want[:, :, 1]))
    np.testing.assert_allclose(cohort.group_transitions.sum(-1), 1.0)
    herlihy = demo_cohort(0, n_per_group=(30, 40, 30), budget=10, call_effect="herlihy").group_transitions[:, :, 1, 1]
    # x1.1 where that stays below 1 (medium, high); halfway to 1 otherwise (both low rows)
    np.testing.assert_allclose(herlihy[1:], 1.1 * want[1:, :, 1])
    np.testing.assert_allclose(herlihy[0], [(1 + 0.98) / 2, (1 + 0.95) / 2])


@pytest.mark.parametrize("kind", ["reengage", "herlihy"])
def test_call_effect_is_below_one_and_never_harms(kind):
    p = np.linspace(0.0, 0.999, 1000)
    q = call_effect(p, kind)
    assert np.all(q >= p) and np.all(q < 1)
    if kind == "herlihy":
        np.testing.assert_allclose(q[p < 0.8], 1.1 * p[p < 0.8])
    else:  # the gain shrinks as p grows: largest for who is least likely to become adherent unaided
        assert np.all(np.diff(q - p) < 0)


def test_unknown_call_effect_is_an_error():
    with pytest.raises(ValueError, match="call_effect"):
        demo_cohort(0, call_effect="x1.1")


def test_arm_means_match_the_table():
    """Passive P(s->1) per arm ~ Beta(c p, c (1 - p)): the mean of n arms is within 4.5 standard errors
    sqrt(p (1 - p) / ((c + 1) n)) of p; 6 checks, fails with probability < 1e-4 when the code is right
    (the clip to [0.001, 0.999] moves the low group's mean by about 1e-5, far inside the tolerance)."""
    n, c = 3000, 50.0
    big = demo_cohort(1, n_per_group=(n, n, n), budget=1, concentration=c)
    for g, group in enumerate(GROUPS):
        arms = big.risk_groups == group
        p = np.array(KANG_PASSIVE[group])[:, 1]
        got = big.problem.transitions[arms, :, 0, 1].mean(0)
        assert np.all(np.abs(got - p) < 4.5 * np.sqrt(p * (1 - p) / ((c + 1) * n))), (group, got, p)
        spread = big.problem.transitions[arms, :, 0, 1].std(0)
        assert np.all(spread > 0.5 * np.sqrt(p * (1 - p) / (c + 1)))  # the per-arm variation is real


def test_every_arm_is_better_off_called(cohort):
    t = cohort.problem.transitions
    assert np.all(t[:, :, 1, 1] >= t[:, :, 0, 1]) and np.all(t[:, :, 1, 1] < 1)


def test_ids_groups_features(cohort):
    assert cohort.arm_ids[0] == "B0001" and cohort.arm_ids[-1] == "B0100" and len(set(cohort.arm_ids)) == 100
    assert [int((cohort.risk_groups == g).sum()) for g in GROUPS] == [30, 40, 30]
    assert cohort.features.shape == (100, 2) and cohort.feature_names.tolist() == ["age_std", "gestational_week_std"]
    np.testing.assert_allclose(cohort.features.mean(0), 0.0, atol=1e-12)
    np.testing.assert_allclose(cohort.features.std(0), 1.0)
    assert cohort.problem.budget == 10 and cohort.problem.discount == 0.95
    assert demo_cohort(0, n_per_group=(5, 5, 10)).problem.budget == 2  # a tenth of the cohort by default


def test_reproducible_by_key(cohort):
    again = demo_cohort(0, n_per_group=(30, 40, 30), budget=10)
    np.testing.assert_array_equal(again.problem.transitions, cohort.problem.transitions)
    np.testing.assert_array_equal(again.features, cohort.features)
    other = demo_cohort(1, n_per_group=(30, 40, 30), budget=10)
    assert not np.array_equal(other.problem.transitions, cohort.problem.transitions)


def test_weighted_rule_calls_k_a_week_favouring_non_adherent():
    cohort = demo_cohort(0, n_per_group=(30, 40, 30), budget=10, current_rule="weighted")
    states, calls = simulate_current_rule(cohort, 3, 60)
    assert states.shape == calls.shape == (60, 100)
    assert np.all(calls.sum(1) == 10)
    # weight 3 against 1: a non-adherent beneficiary is clearly more often called than an adherent one
    rate_non_adherent = calls[states == 0].mean()
    rate_adherent = calls[states == 1].mean()
    assert rate_non_adherent > 1.8 * rate_adherent
    a, b = simulate_current_rule(cohort, 3, 60), simulate_current_rule(cohort, 4, 60)
    np.testing.assert_array_equal(a[1], calls)
    assert not np.array_equal(a[1], b[1])


@pytest.mark.parametrize("sampler", ["recursion", "split"])
def test_planner_rule_is_the_soft_whittle_policy_under_equal_rewards(sampler, monkeypatch):
    """Two beneficiaries, one call a week: P(call arm 0) = sigmoid((W_0 - W_1) / 0.1) in the current
    states, W from the brute-force reference (bisection on the subsidy, tests/reference.py) under
    rewards (0, 1).  Each of the four state pairs seen at least 200 times is within 4.5 binomial
    standard errors: fails with probability < 1e-4 when the code is right.  ``split``: the sampler of
    large cohorts (above ``N K = EXACT_K_RECURSION_MAX``, lowered here to 1)."""
    from reference import brute_force_whittle

    if sampler == "split":
        monkeypatch.setattr("bayes_rmab.core.topk.EXACT_K_RECURSION_MAX", 1)
    cohort = demo_cohort(2, n_per_group=(0, 1, 1), budget=1)
    assert cohort.current_rule == "planner"  # the default
    assert "soft Whittle" in cohort.attrs["cohort_current_rule"]
    states, calls = simulate_current_rule(cohort, 5, 2500)
    assert np.all(calls.sum(1) == 1)
    indices = brute_force_whittle(cohort.problem.transitions, np.tile([0.0, 1.0], (2, 1)), 0.95)  # (2, M)
    checked = 0
    for pair in ((0, 0), (0, 1), (1, 0), (1, 1)):
        weeks = np.all(states == pair, axis=1)
        if weeks.sum() < 200:
            continue
        want = 1 / (1 + np.exp(-(indices[0, pair[0]] - indices[1, pair[1]]) / 0.1))
        got = calls[weeks, 0].mean()
        assert abs(got - want) < 4.5 * np.sqrt(want * (1 - want) / weeks.sum()), (pair, got, want)
        checked += 1
    assert checked >= 2


def test_unknown_rule_is_an_error():
    with pytest.raises(ValueError, match="current_rule must be one of"):
        demo_cohort(0, current_rule="random")
