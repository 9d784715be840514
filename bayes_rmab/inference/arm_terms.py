"""A model's log joint density split by arm: each arm's own terms, the group-level ones, the rest.

Given the group-level values and the steps' soft top-k thresholds, the arms of every built-in model
are independent: an arm's reward sites and transition rows enter the joint density only through its
own prior terms, its own call-log counts and its own expert decisions.  For a draw (site ->
unconstrained value) `arm_terms` returns

``arms`` (N,)
    every arm's own terms: the log densities of its arm sites (``ModelSpec.arm_sites``: a leading
    arm axis; the Jacobians of their transforms to the unconstrained space included), its per-arm
    factors (the transition prior's ``prior_sites``: the logs' counts), and its expert decisions'
    Bernoulli terms ``log P(a | sigmoid((x - lam) / t))`` at the step's threshold ``lam`` (given, or
    the draw's own soft top-k threshold, `bayes_rmab.core.topk.topk_threshold`), summed over steps;
``shared`` ()
    the log densities of every other latent site (the group-level ones), Jacobians included;
``rest`` ()
    the model's expert factor minus the arms' Bernoulli terms.  Under ``kind="bernoulli"`` at the
    draw's own thresholds it is zero.  Under ``kind="exact_k"`` it is ``-log P(sum_i Bernoulli(p_i)
    = K)`` per step, since the exact-K probability of the chosen set is the product of the
    Bernoulli terms at any ``lam`` over that probability; at the soft top-k threshold it changes by
    O(1/N) when one arm moves.  That identity holds for the terms as they are, so under ``"exact_k"``
    they are not clamped (``"bernoulli"``'s likelihood clamps its probabilities at 1e-10, and its
    terms here with it): clamped, every decision more than 23 temperatures on the wrong side of its
    threshold lost its excess from its arm's terms to ``rest`` (on programme dataset 2, N = 45, 190 such
    decisions at a draw of the fitted guide, ``rest`` -108 at group values 4 guide standard deviations
    out, where it is a sum of positive terms), so an arm's terms were flat in its own block exactly
    where they should fall, and an importance estimate over its blocks was too high there.

so that ``arms.sum() + shared + rest`` is the model's log joint density in the unconstrained space
(numpyro's ``-potential_energy``).  A model whose observed or factor sites are anything else than
`expert_factor`'s ``"expert_actions"`` and the per-arm factors has no such split (`ArmSplitError`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from numpyro import handlers
import numpyro.distributions as dist
from numpyro.distributions import biject_to
from numpyro.distributions.transforms import IndependentTransform

from bayes_rmab.core.likelihood import arm_indices, at_drawn_transitions, index_scores
from bayes_rmab.core.topk import topk_threshold

__all__ = ["ArmTerms", "ArmSplitError", "arm_terms", "EXPERT_SITE"]

EXPERT_SITE = "expert_actions"  # the factor `expert_factor` adds
_MIN_PROBABILITY = 1e-10  # `trajectory_log_likelihood`'s clamp, so the terms add up to the model's factor


class ArmSplitError(ValueError):
    """The model's density does not split by arm (a likelihood site other than `expert_factor`'s)."""


class ArmTerms(NamedTuple):
    """One draw's log joint density, split (module docstring)."""

    arms: Array  # (N,)
    shared: Array  # ()
    rest: Array  # ()
    thresholds: Array  # (J, H) the soft top-k thresholds the arms' likelihood terms used


def arm_terms(model, unconstrained: dict, data, context, *, arm_sites: tuple, arm_factors: tuple = (),
              thresholds: Array | None = None, clamp: bool | None = None) -> ArmTerms:
    """The split of the log joint density at ``unconstrained`` (site -> unconstrained value).

    thresholds : (J, H) the steps' thresholds for the arms' Bernoulli terms; None: the draw's own.
    clamp : the Bernoulli terms' probabilities clamped at 1e-10 (as ``kind="bernoulli"``'s likelihood);
        None: unless ``context.kind`` is ``"exact_k"`` (module docstring).
    """
    n_arms = data.shape[-1]

    def constrain(site):
        if site["type"] == "sample" and not site["is_observed"] and site["name"] in unconstrained:
            return biject_to(site["fn"].support)(unconstrained[site["name"]])
        return None

    trace = handlers.trace(handlers.substitute(handlers.seed(model, 0), substitute_fn=constrain)).get_trace(data, context)
    arms = jnp.zeros(n_arms)
    shared = jnp.zeros(())
    expert = None
    for name, site in trace.items():
        if site["type"] != "sample":
            continue
        log_prob = _log_prob(site["fn"], site["value"], name in arm_sites)
        if site.get("scale") is not None:
            log_prob = site["scale"] * log_prob
        if not site["is_observed"]:
            transform = biject_to(site["fn"].support)
            while name in arm_sites and isinstance(transform, IndependentTransform):
                transform = transform.base_transform  # keep the arm axis of the Jacobian's terms
            jacobian = transform.log_abs_det_jacobian(unconstrained[name], site["value"])
            if name in arm_sites:
                arms = arms + _per_arm(log_prob, n_arms, name) + _per_arm(jacobian, n_arms, name)
            else:
                shared = shared + jnp.sum(log_prob) + jnp.sum(jacobian)
        elif name in arm_factors:
            arms = arms + _per_arm(log_prob, n_arms, name)
        elif name == EXPERT_SITE:
            expert = jnp.sum(log_prob)
        else:
            raise ArmSplitError(f"site {name!r} is a likelihood term that is neither the experts' factor nor a per-arm "
                                "factor: the model's density does not split by arm")
    if expert is None:
        raise ArmSplitError(f"the model has no {EXPERT_SITE!r} factor (`expert_factor`): its likelihood does not split by arm")
    sites = {name: site["value"] for name, site in trace.items() if site["type"] == "deterministic"}
    clamp = context.kind != "exact_k" if clamp is None else clamp
    decisions, thresholds = bernoulli_terms(sites["rewards"], at_drawn_transitions(data, sites),
                                            temperature=context.temperature, thresholds=thresholds, clamp=clamp)
    own = jnp.sum(decisions.reshape(-1, n_arms), axis=0)
    return ArmTerms(arms + own, shared, expert - jnp.sum(own), thresholds)


def bernoulli_terms(rewards: Array, data, *, temperature, thresholds: Array | None = None,
                    clamp: bool = True) -> tuple[Array, Array]:
    """Every decision's ``log P(a | sigmoid((x - lam) / t))``, x the arm's index in its state, and the
    thresholds used; ``clamp``: the probability held in [1e-10, 1 - 1e-10].  rewards: (N, M) ->
    ((J, H, N), (J, H)); ``-inf`` terms where an arm is not indexable."""
    indices = arm_indices(rewards, data)
    indexable = jnp.all(jnp.isfinite(indices), axis=-1)  # (N,)
    scores = index_scores(jnp.where(jnp.isfinite(indices), indices, 0), data.states)  # (J, H, N)
    temperature = jnp.asarray(temperature, scores.dtype)
    budget, n_arms = data.budget, scores.shape[-1]
    if thresholds is None:
        thresholds = (topk_threshold(scores, budget, temperature) if budget < n_arms
                      else jnp.full(scores.shape[:-1], -jnp.inf, scores.dtype))
    bound = float(np.log((1 - _MIN_PROBABILITY) / _MIN_PROBABILITY))
    z = (scores - thresholds[..., None]) / temperature
    z = jnp.clip(z, -bound, bound) if clamp else z
    terms = jnp.where(data.actions > 0, jax.nn.log_sigmoid(z), jax.nn.log_sigmoid(-z))
    if budget == n_arms:
        terms = jnp.zeros_like(terms)  # every arm pulled: certain
    if data.observed is not None:
        terms = jnp.where(data.observed > 0, terms, 0)  # an unreviewed decision has no term
    return jnp.where(indexable, terms, -jnp.inf), thresholds


def _log_prob(fn, value, per_arm: bool):
    """A site's log density; for an arm site, before any ``to_event`` sums the arm axis away (an
    improper flat site: zero)."""
    if per_arm:
        while isinstance(fn, dist.Independent):
            fn = fn.base_dist
        if isinstance(fn, dist.ImproperUniform):
            return jnp.zeros(jnp.shape(value)[: max(jnp.ndim(value) - len(fn.event_shape), 1)])
    return fn.log_prob(value)


def _per_arm(values: Array, n_arms: int, name: str) -> Array:
    """A site's log-density terms (N, ...) summed to one per arm (N,)."""
    values = jnp.asarray(values)
    if values.ndim == 0 or values.shape[0] != n_arms:
        raise ArmSplitError(f"site {name!r} has log-density terms of shape {values.shape}; a per-arm site needs a "
                            f"leading arm axis of N={n_arms} (a plate over arms, or the arm axis as its batch)")
    return jnp.sum(values.reshape(n_arms, -1), axis=-1)
