"""How a fit treats transitions estimated from call logs: hierarchical, joint, cut or fixed; and
whether the logs contradict the assumption that calls help.

A dataset written by ``bayes-rmab ingest`` records, per arm, the observed transition counts
(``RMABDataset.transition_counts``) and the Dirichlet posterior of every row given the logs
(``transition_concentration``).  `bayes_rmab.fit` then takes ``transition_mode=``:

* ``"hierarchical"`` (the default for such a dataset): the group rows and how far arms differ from
  them are latent, every arm's rows partially pooled toward its group's, and the logs' counts enter
  as their likelihood (`bayes_rmab.core.transition_priors.HierarchicalRows`); the Whittle indices are
  computed from the sampled rows inside the likelihood, so NUTS, VI and MAP infer rewards and
  transitions together, and what the logs leave unknown about a whole group is in the intervals.
* ``"joint"``: empirical Bayes, each row a latent variable with the logs' Dirichlet posterior as its
  prior (`bayes_rmab.core.transition_priors.DirichletRows`), the group rows and the pooling strength
  taken as known.  Kept for comparison: with few calls per group it undercovers (the README's study).
* ``CutTransitions(imputations=D)`` or ``"cut"``: ``D`` draws of the transitions from the logs'
  Dirichlet posterior alone, a reward posterior for each (transitions fixed at the draw), all draws
  pooled (multiple imputation).  No feedback from the experts into the transitions, at ``D`` times
  the cost.
* ``"fixed"``: the posterior means taken as known (what the logs cannot tell is ignored, and the
  intervals are too narrow: see the README's coverage table).

``calls_help`` (`resolve_calls_help`; on by default for ``"hierarchical"`` and ``"joint"``) adds the
structural prior that a call never lowers the chance of moving to a more engaged state;
`calls_hurt_problems` says, in a fit's problems, when the logs contradict it beyond chance.

Datasets without a record of the logs (synthetic ones, with known transitions) are fitted fixed.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import numpy as np
import xarray as xr

from bayes_rmab.core.data import RMABDataset
from bayes_rmab.core.problem import RMAB
from bayes_rmab.core.transition_priors import PRIOR_KINDS

__all__ = ["CutTransitions", "TRANSITION_MODES", "CallsHurt", "calls_hurt_evidence", "calls_hurt_problems",
           "resolve_calls_help", "resolve_transition_mode", "fit_cut", "transition_share"]

# "fixed", one mode per kind of transition prior the likelihood can sample, and the cut posterior
TRANSITION_MODES = ("fixed", *PRIOR_KINDS, "cut")


class CutTransitions(NamedTuple):
    """The cut posterior: ``imputations`` draws of the transitions from the call logs alone."""

    imputations: int = 8

    @property
    def name(self) -> str:
        return "cut"


def resolve_transition_mode(option, dataset: RMABDataset) -> str | CutTransitions:
    """``"fixed"``, ``"hierarchical"``, ``"joint"`` or a `CutTransitions` for ``option`` (None:
    hierarchical when the dataset records the logs' counts, else fixed); errors say what is missing."""
    recorded = dataset.transition_concentration is not None
    if option is None:
        return "hierarchical" if dataset.transition_counts is not None else "fixed"
    if isinstance(option, str) and option == "cut":
        option = CutTransitions()
    if isinstance(option, CutTransitions):
        if isinstance(option.imputations, bool) or not isinstance(option.imputations, int) or option.imputations < 2:
            raise ValueError(f"CutTransitions(imputations=...) must be an integer >= 2; got {option.imputations!r}")
    elif option not in TRANSITION_MODES:
        raise ValueError(f"transition_mode must be one of {TRANSITION_MODES}, a CutTransitions(...) or None; "
                         f"got {option!r}")
    if option in PRIOR_KINDS:
        PRIOR_KINDS[option].from_dataset(dataset)  # says what the dataset lacks for this prior
    elif option != "fixed" and not recorded:
        raise ValueError(
            "transition_mode='cut' needs the Dirichlet posterior of the transitions "
            "(RMABDataset.transition_concentration, recorded by 'bayes-rmab ingest' and logs_to_dataset); "
            "this dataset has none, so its transitions can only be taken as known (transition_mode='fixed')"
        )
    return option


def resolve_calls_help(option: bool | None, mode) -> bool:
    """Whether the fit assumes that calls help: ``option``, or for None, yes whenever the transitions are
    inferred from call logs with a prior that can say so (``"hierarchical"``, ``"joint"``)."""
    supported = isinstance(mode, str) and mode in PRIOR_KINDS
    if option is None:
        return supported
    if not isinstance(option, (bool, np.bool_)):
        raise TypeError(f"calls_help must be True, False or None; got {option!r}")
    if option and not supported:
        raise ValueError(f"calls_help=True applies to transitions inferred from call logs (transition_mode "
                         f"'hierarchical' or 'joint'); this fit's transition_mode is {getattr(mode, 'name', mode)!r}")
    return bool(option)


class CallsHurt(NamedTuple):
    """A (risk group, state) whose logs say that a call lowers engagement, beyond chance."""

    group: str
    state: int
    threshold: int  # the next state m of the comparison P(next >= m)
    called: tuple[int, int]  # (weeks reaching >= m, weeks) after a call from ``state``
    passive: tuple[int, int]  # the same without a call
    p_value: float  # one-sided Fisher exact, before the correction for the comparisons made
    comparisons: int  # how many (group, state, threshold) comparisons were made


def calls_hurt_evidence(group_counts, group_names, *, level: float = 0.01) -> list[CallsHurt]:
    """Where the call logs contradict "a call never lowers engagement".

    group_counts: (G, M, 2, M) observed transitions per risk group.  For each risk group, state ``s``
    and next state ``m = 1..M-1``, a one-sided Fisher exact test of ``P(next >= m | call) <
    P(next >= m | no call)`` on the 2 x 2 table of weeks; a comparison is reported when its p-value is
    below ``level`` divided by the number of comparisons that had both called and passive weeks
    (Bonferroni: when calls never hurt, the chance that anything is reported is at most ``level``).
    """
    counts = np.asarray(group_counts, dtype=np.int64)
    made = []
    for g, s in np.ndindex(counts.shape[:2]):
        called, passive = counts[g, s, 1], counts[g, s, 0]
        if called.sum() == 0 or passive.sum() == 0:
            continue
        for m in range(1, counts.shape[1]):
            up = (int(called[m:].sum()), int(called.sum())), (int(passive[m:].sum()), int(passive.sum()))
            made.append((g, s, m, *up, _fisher_lower_tail(*up[0], *up[1])))
    return [CallsHurt(str(group_names[g]), int(s), int(m), called, passive, p, len(made))
            for g, s, m, called, passive, p in made if p < level / len(made)]


def _fisher_lower_tail(up_called: int, called: int, up_passive: int, passive: int) -> float:
    """P(X <= up_called), X hypergeometric: ``called`` weeks drawn from ``called + passive`` of which
    ``up_called + up_passive`` went up."""
    from math import lgamma

    ups, total = up_called + up_passive, called + passive
    values = np.arange(max(0, ups - passive), up_called + 1)
    log_choose = np.vectorize(lambda n, k: lgamma(n + 1) - lgamma(k + 1) - lgamma(n - k + 1))
    log_pmf = log_choose(called, values) + log_choose(passive, ups - values) - log_choose(total, ups)
    return float(min(1.0, np.exp(log_pmf).sum()))


def calls_hurt_problems(dataset: RMABDataset) -> list:
    """`calls_hurt_evidence` on the dataset's logs (its risk groups, or the whole cohort), as problems
    with code ``calls_hurt``: the fit assumed that calls help, and the logs say otherwise."""
    from bayes_rmab.core.data import group_order
    from bayes_rmab.inference.diagnostics import Problem

    if dataset.transition_counts is None:
        return []
    labels = (np.full(dataset.problem.n_arms, "all") if dataset.risk_groups is None
              else np.asarray(dataset.risk_groups).astype(str))
    names = group_order(labels)
    counts = np.stack([np.asarray(dataset.transition_counts)[labels == name].sum(0) for name in names])
    states = list(dataset.state_names) if dataset.state_names is not None else list(range(counts.shape[1]))
    problems = []
    for row in calls_hurt_evidence(counts, names):
        reach = f"'{states[row.threshold]}'" + (" or higher" if row.threshold < len(states) - 1 else "")
        cohort = "the whole cohort" if row.group == "all" else f"risk group '{row.group}'"
        problems.append(Problem(
            "calls_hurt",
            f"the call logs say a call lowers engagement in {cohort} from state '{states[row.state]}': "
            f"{row.called[0]} of {row.called[1]} called weeks reached {reach}, against {row.passive[0]} of "
            f"{row.passive[1]} without a call (one-sided Fisher p = {row.p_value:.2g}, below 0.01 / "
            f"{row.comparisons} comparisons); the fit assumed that calls never hurt (calls_help=False drops "
            "that assumption)",
            f"transitions[{row.group}, {states[row.state]}]"))
    return problems


def fit_cut(fit_fixed: Callable, dataset: RMABDataset, option: CutTransitions, *, seed: int):
    """Multiple imputation: ``fit_fixed(dataset_d, seed_d)`` for each transition draw, pooled.

    Returns (idata, the imputations' results); every imputation's posterior keeps its chains, the
    draws of all imputations are concatenated along ``draw``, each with its ``transitions``.
    """
    generator = np.random.default_rng([seed, 7193])  # its own stream: the fits' seeds stay seed + d
    draws = _dirichlet_rows(generator, dataset.transition_concentration, option.imputations)
    results = []
    for imputation, transitions in enumerate(draws):
        imputed = dataclasses.replace(
            dataset,
            problem=RMAB(transitions, dataset.problem.budget, dataset.problem.discount),
            transition_counts=None,
            transition_concentration=None,
            group_transitions=None,
        )
        results.append(fit_fixed(imputed, seed + imputation))
    return _pool([r.idata for r in results], draws), results


def _dirichlet_rows(generator, concentration, count):
    """``count`` independent draws of every Dirichlet row.  (N, M, 2, M) -> (count, N, M, 2, M)."""
    gamma = generator.standard_gamma(np.broadcast_to(concentration, (count, *concentration.shape)))
    rows = gamma / gamma.sum(-1, keepdims=True)
    # a row whose Gamma draws all underflow (tiny parameters) falls back to its mean
    mean = concentration / concentration.sum(-1, keepdims=True)
    return np.where(np.isfinite(rows), rows, mean)


def _pool(idatas, transition_draws):
    """One InferenceData from the imputations': draws concatenated, each with its transitions.

    The posterior predictive draws of imputation ``d`` keep naming their posterior draws, shifted by
    the draws of the imputations before it."""
    pooled = idatas[0].copy()
    for group in ("posterior", "log_likelihood", "sample_stats", "posterior_predictive"):
        if group not in idatas[0].groups():
            continue
        parts, offset = [], 0
        for imputation, idata in enumerate(idatas):
            part = getattr(idata, group)
            n_draws = idata.posterior.sizes["draw"]
            if group == "posterior":
                values = np.broadcast_to(transition_draws[imputation], (part.sizes["chain"], n_draws,
                                                                        *transition_draws.shape[1:]))
                part = part.assign(transitions=(("chain", "draw", "arm", "state", "action", "next_state"), values))
            if group == "posterior_predictive":
                part = part.assign_coords(draw=part["draw"].values + offset)
            else:
                part = part.drop_vars("draw")
            parts.append(part)
            offset += n_draws
        combined = xr.concat(parts, dim="draw", combine_attrs="override")
        if group != "posterior_predictive":
            combined = combined.assign_coords(draw=np.arange(combined.sizes["draw"]))
        setattr(pooled, group, combined)
    pooled.posterior.attrs["bayes_rmab_cut_imputations"] = len(idatas)
    pooled.posterior.attrs["bayes_rmab_cut_draws_per_imputation"] = int(idatas[0].posterior.sizes["draw"])
    return pooled


def transition_share(reward_differences: np.ndarray, transitions: np.ndarray) -> np.ndarray:
    """Share of each arm's posterior variance that its transitions account for.

    reward_differences: (D, N, K) draws of the reward differences, transitions: (D, N, M, 2, M) draws
    of that arm's rows -> (N, K) in [0, 1].  The share is the R^2 of a least-squares regression of
    the draws on the arm's own transition parameters: the part of the uncertainty that would go if
    the call logs pinned down that arm's transitions (a linear approximation of
    ``Var(E[r | P]) / Var(r)``); the rest comes from the experts' choices.
    """
    d, n = reward_differences.shape[:2]
    # each row's last entry is one minus the others
    predictors = transitions[..., :-1].reshape(d, n, -1)
    predictors = predictors - predictors.mean(0)  # (D, N, p)
    targets = reward_differences - reward_differences.mean(0)  # (D, N, K)
    gram = np.einsum("dnp,dnq->npq", predictors, predictors)  # (N, p, p): one small regression per arm
    cross = np.einsum("dnp,dnk->npk", predictors, targets)  # (N, p, K)
    coefficients = np.linalg.pinv(gram, hermitian=True) @ cross  # pinv: constant rows make gram singular
    explained = np.einsum("npk,npk->nk", coefficients, cross)  # sum of squares of the fitted values
    total = np.einsum("dnk,dnk->nk", targets, targets)
    share = np.where(total > 0, explained / np.where(total > 0, total, 1.0), 0.0)
    return np.clip(share, 0.0, 1.0)
