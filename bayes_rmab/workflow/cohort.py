"""The built-in demo cohort: beneficiaries whose weekly dynamics come from published numbers.

Sources
-------
* Kang et al. (2013, 2016), Markov models of treatment adherence (adherence to continuous positive
  airway pressure therapy for obstructive sleep apnoea); the 2016 paper is Kang et al., "Modelling
  adherence behaviour for the treatment of obstructive sleep apnoea", *European Journal of
  Operational Research* 249(3), 1005-1013.  The three patient clusters' passive transition
  probabilities, as tabulated in issue 5, with state 1 = adherent:

  ================================  ======  ======  ======  ======
  cluster (risk group here)         P(0→0)  P(0→1)  P(1→0)  P(1→1)
  ================================  ======  ======  ======  ======
  adhering (``"low"``)              0.020   0.980   0.050   0.950
  general (``"medium"``)            0.731   0.269   0.172   0.828
  non-adhering (``"high"``)         0.766   0.234   0.334   0.666
  ================================  ======  ======  ======  ======

* Herlihy, Prins, Srinivasan and Dickerson (2023), "Planning to fairly allocate: probabilistic
  fairness in the restless bandit setting", KDD 2023 (arXiv:2106.07677), who built a restless-bandit
  benchmark on these numbers with an intervention that multiplies the probability of moving to the
  adherent state by 1.1 (``call_effect="herlihy"`` here).

What is ours, not the sources'
------------------------------
* The call effect (``call_effect="reengage"``, the default): a call closes a fifth of the gap to
  adherence, ``P(s→1) = p + 0.2 (1 - p)`` for passive ``p = P(s→1)``.  Its gain is largest for the
  beneficiaries least likely to become adherent on their own: +0.15 from the non-adherent state in the
  medium and high groups, +0.03 to +0.07 from the adherent one, +0.004 to +0.01 in the low group (who
  are adherent 98% of the time anyway).  That is the situation a follow-up call is meant for, and it
  makes a non-adherent medium- or high-risk beneficiary's Whittle index 2.6 to 5 times an adherent one's.
  Herlihy et al.'s ×1.1 does the opposite: its gain grows with ``p``, so from the non-adherent state a
  call adds only 0.010 / 0.027 / 0.023 (low / medium / high) against 0.025 / 0.083 / 0.067 from the
  adherent one; every group's index is 2.5-2.7 times larger when adherent, under every increasing
  reward, and effects that small are below what 26 weeks of logs resolve (standard error about 0.08).
  Under it, experts who follow up the non-adherent are outside the model; with the weighted rule the
  demo's check fails on seed 0 (6 of 35 numbers outside their range) but passes on seed 1 (README,
  limits).  Its cap: ``min(1.1 p, (1 + p) / 2)``, below 1 and never below ``p``.
* Per-arm variation: arm ``i`` of group ``g`` has passive ``P_i(s→1) ~ Beta(c·p_g, c·(1 - p_g))``,
  mean ``p_g`` (the table) and standard deviation ``sqrt(p_g(1 - p_g)/(c + 1))``, with concentration
  ``c = 50`` by default, clipped to [0.001, 0.999]; the call effect above is applied per arm.
* Features: age in years (group means 27, 25, 22 for low, medium, high; sd 4; clipped to 16..45) and
  gestational week at enrolment (uniform 8..36), both standardised over the cohort.  Invented for the
  demo, so that a feature-driven prior has something to find; they do not drive the dynamics.
* The programme's current rule, which generates the demo call logs (``current_rule``):

  - ``"planner"`` (default, the demo's): the programme already plans with a restless bandit: each week
    it calls exactly ``K`` beneficiaries, drawn with ``P(A) ∝ exp(sum_{i in A} W_i / 0.1)`` from the
    Whittle indices ``W_i`` of their current states under one reward for everyone (adherent 1,
    non-adherent 0) and the true transitions: a soft Whittle policy, the behaviour the fitted model
    assumes, so experts who edit its weeks stay close to the model.
  - ``"weighted"``: random calls, a non-adherent beneficiary ``non_adherent_weight`` (3) times as
    likely as an adherent one, whatever the risk group.  A low-risk beneficiary gets as many calls as
    anyone though a call barely changes her week, which no soft Whittle policy does.

  First states come from each arm's passive stationary distribution.

The cohort is a stand-in for a maternal-health voice-call programme (tens of thousands of enrolled
women, about a thousand health-worker calls a week, the setting of the seed paper): "adherent" plays
the role of "engaged with the voice calls".
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from bayes_rmab.workflow.experts import numpy_generator, stationary_distribution
from bayes_rmab.core.csv_files import write_csv
from bayes_rmab.core.problem import RMAB

__all__ = [
    "CALL_EFFECT",
    "DemoCohort",
    "GROUPS",
    "KANG_PASSIVE",
    "RULES",
    "STATE_NAMES",
    "demo_cohort",
    "simulate_current_rule",
    "write_demo_csvs",
]

GROUPS = ("low", "medium", "high")
STATE_NAMES = ("non-adherent", "adherent")
# passive P(s -> s') per group, [s, s'], state 1 = adherent (Kang et al. 2013, 2016; see the module docstring)
KANG_PASSIVE = {
    "low": ((0.020, 0.980), (0.050, 0.950)),
    "medium": ((0.731, 0.269), (0.172, 0.828)),
    "high": ((0.766, 0.234), (0.334, 0.666)),
}
CALL_EFFECT = 1.1  # Herlihy et al.'s multiplier of P(s -> 1)
REENGAGE = 0.2  # the default effect: a call closes this share of the gap to P(s -> 1) = 1
CALL_EFFECTS = ("reengage", "herlihy")
RULES = ("planner", "weighted")
PLANNER_TEMPERATURE = 0.1  # the planner rule's soft top-k temperature, reward units (adherence = 1)
_CLIP = (0.001, 0.999)
_AGE_MEAN = {"low": 27.0, "medium": 25.0, "high": 22.0}


class DemoCohort(NamedTuple):
    """The demo cohort: an RMAB and what is known about its beneficiaries."""

    problem: RMAB  # transitions (N, 2, 2, 2), budget, discount
    arm_ids: np.ndarray  # (N,) "B0001", ...
    risk_groups: np.ndarray  # (N,) "low" | "medium" | "high"
    features: np.ndarray  # (N, F) standardised
    feature_names: np.ndarray  # (F,)
    state_names: tuple[str, ...]  # (M,)
    group_transitions: np.ndarray  # (G, M, 2, M): the table and its call effect, GROUPS order
    weeks: int  # default length of the demo logs
    current_rule: str  # "planner" | "weighted" (`simulate_current_rule`)
    non_adherent_weight: float  # the weighted rule's weight of a state-0 beneficiary
    attrs: dict[str, Any]  # provenance


def call_effect(passive_to_adherent, kind: str = "reengage"):
    """``P(s→1)`` under a call from the passive one ``p``: ``p + 0.2 (1 - p)`` (``"reengage"``) or
    ``min(1.1 p, (1 + p) / 2)`` (``"herlihy"``)."""
    p = np.asarray(passive_to_adherent, dtype=np.float64)
    if kind == "herlihy":
        return np.minimum(CALL_EFFECT * p, (1.0 + p) / 2.0)
    return p + REENGAGE * (1.0 - p)


def _with_calls(passive_to_adherent: np.ndarray, kind: str) -> np.ndarray:
    """(..., M) passive P(s→1) -> (..., M, 2, M) transitions for two states."""
    pulled = call_effect(passive_to_adherent, kind)
    to_adherent = np.stack([passive_to_adherent, pulled], axis=-1)  # (..., M, 2)
    return np.stack([1.0 - to_adherent, to_adherent], axis=-1)


def demo_cohort(
    key,
    *,
    n_per_group: tuple[int, int, int] = (30, 40, 30),
    budget: int | None = None,
    discount: float = 0.95,
    weeks: int = 26,
    concentration: float = 50.0,
    current_rule: str = "planner",
    non_adherent_weight: float = 3.0,
    call_effect: str = "reengage",
) -> DemoCohort:
    """The demo cohort of the module docstring.

    Parameters
    ----------
    key : JAX PRNG key or int; the same key gives the same cohort
    n_per_group : beneficiaries in the low, medium and high risk groups
    budget : ``K`` calls a week; by default a tenth of the cohort (at least 1)
    discount : ``gamma``
    weeks : default number of weeks of the demo logs (`write_demo_csvs`)
    concentration : ``c`` of the per-arm Beta variation; larger is closer to the group values
    current_rule : ``"planner"`` or ``"weighted"`` (module docstring; `simulate_current_rule`)
    non_adherent_weight : how much likelier the weighted rule calls a non-adherent beneficiary
    call_effect : ``"reengage"`` or ``"herlihy"`` (module docstring)
    """
    generator, seed = numpy_generator(key)
    counts = tuple(int(n) for n in n_per_group)
    if len(counts) != len(GROUPS) or min(counts) < 0 or sum(counts) < 1:
        raise ValueError(f"n_per_group must be three non-negative counts (low, medium, high), not all 0; got {n_per_group!r}")
    if not (np.isfinite(concentration) and concentration > 0):
        raise ValueError(f"concentration must be a positive number; got {concentration!r}")
    if call_effect not in CALL_EFFECTS:
        raise ValueError(f"call_effect must be one of {CALL_EFFECTS}; got {call_effect!r}")
    if current_rule not in RULES:
        raise ValueError(f"current_rule must be one of {RULES}; got {current_rule!r}")
    if not (np.isfinite(non_adherent_weight) and non_adherent_weight > 0):
        raise ValueError(f"non_adherent_weight must be a positive number; got {non_adherent_weight!r}")
    n_arms = sum(counts)
    if budget is None:
        budget = max(1, round(n_arms / 10))
    groups = np.repeat(np.array(GROUPS), counts)
    group_passive = np.array([[row[1] for row in KANG_PASSIVE[g]] for g in GROUPS])  # (G, M): P(s -> 1)
    mean = group_passive[np.repeat(np.arange(len(GROUPS)), counts)]  # (N, M)
    passive = np.clip(generator.beta(concentration * mean, concentration * (1.0 - mean)), *_CLIP)
    problem = RMAB(_with_calls(passive, call_effect), budget, discount)

    age = np.clip(
        np.array([_AGE_MEAN[g] for g in groups]) + 4.0 * generator.standard_normal(n_arms), 16.0, 45.0
    )
    gestation = generator.uniform(8.0, 36.0, n_arms)
    raw = np.stack([age, gestation], axis=1)
    spread = raw.std(0)
    features = (raw - raw.mean(0)) / np.where(spread > 0, spread, 1.0)
    attrs = {
        "cohort": "bayes-rmab demo cohort",
        "cohort_source": "passive transitions: Kang et al. (2013, 2016), Markov models of treatment adherence; " + (
            "call effect x1.1 as in Herlihy et al. (2023), capped at (1 + p) / 2" if call_effect == "herlihy"
            else f"a call closes {REENGAGE:g} of the gap to adherence (ours)"),
        "cohort_concentration": float(concentration),
        "cohort_current_rule": (
            f"K calls a week by the soft Whittle policy (temperature {PLANNER_TEMPERATURE:g}) under one reward for "
            "everyone (adherent 1)" if current_rule == "planner"
            else f"K random calls a week, non-adherent beneficiaries {non_adherent_weight:g} times as likely"
        ),
        "cohort_seed": seed,
    }
    return DemoCohort(
        problem=problem,
        arm_ids=np.array([f"B{i + 1:04d}" for i in range(n_arms)]),
        risk_groups=groups,
        features=features,
        feature_names=np.array(["age_std", "gestational_week_std"]),
        state_names=STATE_NAMES,
        group_transitions=_with_calls(group_passive, call_effect),
        weeks=int(weeks),
        current_rule=current_rule,
        non_adherent_weight=float(non_adherent_weight),
        attrs=attrs,
    )


def simulate_current_rule(cohort: DemoCohort, key, weeks: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weekly states and calls under the programme's current rule.  -> states (T, N), calls (T, N) int.

    Each week exactly ``K`` beneficiaries are called.  ``"planner"``: with ``P(A) ∝ exp(sum_{i in A} W_i / T)``,
    ``W`` the Whittle indices (discount ``gamma``) of the current states under rewards ``(0, 1)`` for every
    arm, ``T = 0.1`` (the fit's ``kind="exact_k"`` law: `bayes_rmab.core.simulate.sample_k_subset`, and
    above ``N K = EXACT_K_RECURSION_MAX`` its O(N)-memory twin `~bayes_rmab.core.simulate.sample_k_subset_split`).
    ``"weighted"``: drawn without replacement with weight ``non_adherent_weight`` for state 0 and 1 for
    state 1.  The first week's states come from each arm's passive stationary distribution.
    """
    generator, _ = numpy_generator(key)
    weeks = cohort.weeks if weeks is None else weeks
    if not (isinstance(weeks, (int, np.integer)) and weeks >= 1):
        raise ValueError(f"weeks must be a positive integer; got {weeks!r}")
    transitions = cohort.problem.transitions
    n_arms, n_states = transitions.shape[:2]
    budget = cohort.problem.budget
    arms = np.arange(n_arms)
    start = stationary_distribution(transitions[:, :, 0, :])
    current = np.minimum((generator.random((n_arms, 1)) > np.cumsum(start, -1)).sum(-1), n_states - 1)
    states = np.zeros((weeks, n_arms), np.int64)
    calls = np.zeros((weeks, n_arms), np.int64)
    if cohort.current_rule == "planner":
        import jax

        from bayes_rmab.core.simulate import sample_k_subset, sample_k_subset_split
        from bayes_rmab.core.topk import EXACT_K_RECURSION_MAX
        from bayes_rmab.core.whittle import whittle_indices

        rewards = np.stack([np.zeros(n_arms), np.ones(n_arms)], axis=1)  # every beneficiary alike: adherence is 1
        indices = np.asarray(whittle_indices(transitions, rewards, cohort.problem.discount))  # (N, M)
        # the recursion's O(N K) table is 105 s a cohort at N = 100,000, K = 1,000; below the switch the
        # recursion keeps the demo's logs what they were
        sampler = sample_k_subset if n_arms * budget <= EXACT_K_RECURSION_MAX else sample_k_subset_split
        sample = jax.jit(sampler, static_argnums=2)
        week_keys = jax.random.split(jax.random.key(int(generator.integers(2**31))), weeks)
    for week in range(weeks):
        states[week] = current
        if cohort.current_rule == "planner":
            logits = indices[arms, current] / PLANNER_TEMPERATURE
            chosen = np.flatnonzero(np.asarray(sample(week_keys[week], logits, budget)))
        else:
            weight = np.where(current == 0, cohort.non_adherent_weight, 1.0)
            chosen = generator.choice(n_arms, size=budget, replace=False, p=weight / weight.sum())
        calls[week, chosen] = 1
        rows = transitions[arms, current, calls[week]]  # (N, M)
        current = np.minimum((generator.random((n_arms, 1)) > np.cumsum(rows, -1)).sum(-1), n_states - 1)
    return states, calls


def write_demo_csvs(
    folder: str | os.PathLike,
    cohort: DemoCohort,
    key,
    weeks: int | None = None,
    *,
    overwrite: bool = False,
) -> tuple[Path, Path]:
    """Simulate the demo call logs and write ``logs.csv`` and ``beneficiaries.csv`` into ``folder``.

    ``logs.csv`` has one row per beneficiary per week: ``id, week, state, called`` (weeks numbered from
    1); ``beneficiaries.csv`` has ``id, risk_group`` and one column per feature.  Both are written
    atomically (`bayes_rmab.core.csv_files.write_csv`: no cell runs as a spreadsheet formula); an
    existing file is an error unless ``overwrite``.  -> (logs_path, beneficiaries_path)
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    logs_path, beneficiaries_path = folder / "logs.csv", folder / "beneficiaries.csv"
    for path in (logs_path, beneficiaries_path):
        if path.exists() and not overwrite:
            raise FileExistsError(f"{str(path)!r} already exists; pass overwrite=True (--force) to replace it")
    states, calls = simulate_current_rule(cohort, key, weeks)
    write_csv(
        beneficiaries_path, ["id", "risk_group", *cohort.feature_names.tolist()],
        ([arm_id, group, *(f"{x:.6f}" for x in row)]
         for arm_id, group, row in zip(cohort.arm_ids, cohort.risk_groups, cohort.features)),
        overwrite=overwrite,
    )
    write_csv(
        logs_path, ["id", "week", "state", "called"],
        ([arm_id, week + 1, int(states[week, i]), int(calls[week, i])]
         for i, arm_id in enumerate(cohort.arm_ids) for week in range(states.shape[0])),
        overwrite=overwrite,
    )
    return logs_path, beneficiaries_path
