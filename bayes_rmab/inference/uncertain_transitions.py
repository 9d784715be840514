"""How a fit treats transitions estimated from call logs: fixed, joint or cut.

A dataset written by ``bayes-rmab ingest`` records, per arm, the Dirichlet posterior of every
transition row given the logs (``RMABDataset.transition_concentration``).  `bayes_rmab.fit` then
takes ``transition_mode=``:

* ``"joint"`` (the default for such a dataset): each row is a latent variable with the logs'
  Dirichlet posterior as its prior (`bayes_rmab.core.transition_priors.DirichletRows`), and the Whittle indices are computed from the sampled rows
  inside the likelihood, so NUTS, VI and MAP infer rewards and transitions together.  The experts'
  actions then also inform the transitions.
* ``CutTransitions(imputations=D)`` or ``"cut"``: ``D`` draws of the transitions from the logs'
  posterior alone, a reward posterior for each (transitions fixed at the draw), all draws pooled
  (multiple imputation).  No feedback from the experts into the transitions: safer when the
  expert model is doubtful, at ``D`` times the cost.
* ``"fixed"``: the posterior means taken as known (what the logs cannot tell is ignored, and the
  intervals are too narrow: see the README's coverage table).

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

__all__ = ["CutTransitions", "TRANSITION_MODES", "resolve_transition_mode", "fit_cut", "transition_share"]

# "fixed", one mode per kind of transition prior the likelihood can sample, and the cut posterior
TRANSITION_MODES = ("fixed", *PRIOR_KINDS, "cut")


class CutTransitions(NamedTuple):
    """The cut posterior: ``imputations`` draws of the transitions from the call logs alone."""

    imputations: int = 8

    @property
    def name(self) -> str:
        return "cut"


def resolve_transition_mode(option, dataset: RMABDataset) -> str | CutTransitions:
    """``"fixed"``, ``"joint"`` or a `CutTransitions` for ``option`` (None: joint when the dataset
    records the logs' Dirichlet posterior, else fixed); errors say what is missing."""
    recorded = dataset.transition_concentration is not None
    if option is None:
        return "joint" if recorded else "fixed"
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
