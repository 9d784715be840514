"""VI as a kernel: ``vi_init`` / ``vi_step`` / ``vi_run``, pure and jittable, on NumPyro's SVI.

The objective is a one-particle ELBO (``Trace_ELBO``) of the model under a Gaussian guide in the
unconstrained space (`VI` names it), optimised by Adam (``b1 = 0.9``).  The state is NumPyro's
``SVIState``; the guide is rebuilt inside each compiled function (so no tracer outlives its trace),
and ``svi.init`` there only sets up the guide's sites: the state always comes from the caller.  The
model, the settings and ``arm_sites`` (the latent sites with a leading arm axis, `ModelSpec.arm_sites`:
the blocks of ``guide="arm_blocks"``) are static; a second fit of same-shaped data reuses every
compiled program.

`run_vi` is what ``fit(method=VI())`` runs: `vi_run` in compiled chunks with a progress bar between
them, then `vi_samples`.
"""

from __future__ import annotations

import functools
from functools import partial

import jax
import numpy as np
import numpyro
from numpyro.infer import SVI, Trace_ELBO, init_to_median, init_to_value
from numpyro.infer.autoguide import AutoLowRankMultivariateNormal, AutoNormal

from bayes_rmab.inference.guides import AutoArmBlockNormal, AutoArmStructuredNormal
from bayes_rmab.inference.arm_terms import ArmSplitError
from bayes_rmab.inference.arm_elbo import ArmImportanceELBO
from bayes_rmab.inference.arm_sampling import arm_resample, group_log_weights, resample_indices
from bayes_rmab.inference.importance import pareto_k
from bayes_rmab.inference.methods import VI
from bayes_rmab.inference.modelling import ModelSpec, trace_model
from bayes_rmab.inference.sharding import shard_inputs, shard_leading_arms
from bayes_rmab.inference.tracking import Progress, callback_values

__all__ = ["vi_init", "vi_step", "vi_run", "vi_rewards", "vi_samples", "vi_group_weights", "vi_arm_draws", "run_vi"]

_GUIDES = {"normal": AutoNormal, "lowrank": AutoLowRankMultivariateNormal}
_ARM_GUIDES = {"arm_blocks": AutoArmBlockNormal, "structured": AutoArmStructuredNormal}


def _svi(model, method: VI, data, arm_sites, init_values=None, arm_factors=()):
    init = init_to_value(values=init_values) if init_values is not None else init_to_median
    if method.guide in _ARM_GUIDES:
        guide = _ARM_GUIDES[method.guide](model, arm_sites=arm_sites, n_arms=data.shape[-1], init_loc_fn=init)
    else:
        guide = _GUIDES[method.guide](model, init_loc_fn=init)
    loss = Trace_ELBO()
    if method.num_candidates > 1:
        loss = ArmImportanceELBO(method.num_candidates, arm_sites=arm_sites, arm_factors=arm_factors)
    return SVI(model, guide, _adam(method.learning_rate), loss), guide


@functools.lru_cache(maxsize=None)
def _adam(learning_rate: float):
    """One optimiser object per step size: it is part of the compiled programs' static structure."""
    return numpyro.optim.Adam(learning_rate, b1=0.9)


def _with_sites(model, method, arm_sites, data, context, arm_factors=()):
    """An SVI whose guide knows its sites (``svi.init``'s state is discarded: the caller holds the state)."""
    svi, guide = _svi(model, method, data, arm_sites, arm_factors=arm_factors)
    svi.init(jax.random.key(0), data, context)
    return svi, guide


def _median_rewards(model, guide, params, data, context):
    return trace_model(model, guide.median(params), data, context)["rewards"]["value"]


@partial(jax.jit, static_argnames=("model", "method", "arm_sites", "arm_factors"))
def vi_init(key, data, context, init_values=None, *, model, method: VI = VI(), arm_sites: tuple = (),
            arm_factors: tuple = ()):
    """The SVI state at the guide's start: centred on ``init_values`` (site -> constrained value), else
    on the prior median."""
    svi, _ = _svi(model, method, data, arm_sites, init_values, arm_factors)
    return svi.init(key, data, context)


@partial(jax.jit, static_argnames=("model", "method", "arm_sites", "arm_factors"))
def vi_step(state, data, context, *, model, method: VI = VI(), arm_sites: tuple = (), arm_factors: tuple = ()):
    """One Adam step on the ELBO.  -> (state, loss), the loss (negative ELBO) before the step."""
    svi, _ = _with_sites(model, method, arm_sites, data, context, arm_factors)
    return svi.update(state, data, context)


@partial(jax.jit, static_argnames=("model", "method", "arm_sites", "arm_factors", "num_steps"))
def vi_run(state, data, context, callback=None, *, model, method: VI = VI(), arm_sites: tuple = (),
           arm_factors: tuple = (), num_steps: int):
    """``num_steps`` steps in one ``lax.scan``.  -> (state, (losses (num_steps,), tracked)): ``tracked``
    holds the callback's values (name -> (num_steps, ...), `callback_values`) at the guide's median
    after every step, ``{}`` without a callback."""
    svi, guide = _with_sites(model, method, arm_sites, data, context, arm_factors)

    def body(state, _):
        state, loss = svi.update(state, data, context)
        rewards = _median_rewards(model, guide, svi.get_params(state), data, context) if callback is not None else None
        return state, (loss, callback_values(callback, rewards))

    return jax.lax.scan(body, state, None, length=num_steps)


@partial(jax.jit, static_argnames=("model", "method", "arm_sites", "arm_factors"))
def vi_rewards(state, data, context, *, model, method: VI = VI(), arm_sites: tuple = (), arm_factors: tuple = ()):
    """The reward table at the guide's median.  -> (N, M)"""
    svi, guide = _with_sites(model, method, arm_sites, data, context)
    return _median_rewards(model, guide, svi.get_params(state), data, context)


@partial(jax.jit, static_argnames=("model", "method", "arm_sites", "arm_factors"))
def vi_samples(key, state, data, context, *, model, method: VI = VI(), arm_sites: tuple = (),
               arm_factors: tuple = ()) -> dict:
    """``method.num_samples`` draws of the latent sites from the guide: site -> (num_samples, ...)."""
    svi, guide = _with_sites(model, method, arm_sites, data, context)
    return guide.sample_posterior(key, svi.get_params(state), sample_shape=(method.num_samples,))


@partial(jax.jit, static_argnames=("model", "method", "arm_sites", "arm_factors"))
def vi_group_weights(key, state, data, context, standard_globals, *, model, method: VI = VI(), arm_sites: tuple = (),
                     arm_factors: tuple = ()):
    """The log ratios (S,) of an arm guide's group-level draws from ``standard_globals`` (S, G), the
    arms integrated out (`bayes_rmab.inference.arm_sampling.group_log_weights`)."""
    svi, guide = _with_sites(model, method, arm_sites, data, context, arm_factors)
    return group_log_weights(key, guide, svi.get_params(state), model, data, context, standard_globals,
                             num_candidates=method.importance_candidates, arm_sites=arm_sites, arm_factors=arm_factors,
                             proposal_scale=method.proposal_scale)


@partial(jax.jit, static_argnames=("model", "method", "arm_sites", "arm_factors"))
def vi_arm_draws(key, state, data, context, standard_globals, *, model, method: VI = VI(), arm_sites: tuple = (),
                 arm_factors: tuple = ()):
    """Draws (site -> (S, ...)) at the group-level draws ``standard_globals`` (S, G), every arm's block
    importance-resampled given them (``method.importance == "resample"``) or a plain guide draw, and the
    plain draws' per-arm log ratios (S, N) (`bayes_rmab.inference.arm_sampling.arm_resample`)."""
    svi, guide = _with_sites(model, method, arm_sites, data, context, arm_factors)
    params = svi.get_params(state)
    flat, log_weights = arm_resample(key, guide, params, model, data, context, standard_globals,
                                     num_candidates=method.importance_candidates, arm_sites=arm_sites,
                                     arm_factors=arm_factors, proposal_scale=method.proposal_scale,
                                     resample=method.importance == "resample")
    return guide._unpack_and_constrain(flat, params), log_weights


def _importance_draws(key, state, data, context, method, static):
    """The draws of an arm guide and its diagnostics (`bayes_rmab.inference.arm_sampling`)."""
    group_key, arm_key, standard_key = jax.random.split(key, 3)
    svi, guide = _with_sites(static["model"], method, static["arm_sites"], data, context)
    n_global = int(guide.split(guide._init_latent)[1].shape[-1])
    standard_globals = jax.random.normal(standard_key, (method.num_samples, n_global))
    log_ratios = np.asarray(vi_group_weights(group_key, state, data, context, standard_globals, **static))
    indices, group_k = resample_indices(int(jax.random.randint(group_key, (), 0, 2**31 - 1)), log_ratios)
    if method.importance != "resample":
        indices = np.arange(method.num_samples)
    samples, arm_log_ratios = vi_arm_draws(arm_key, state, data, context, standard_globals[indices], **static)
    diagnostics = dict(pareto_k=pareto_k(arm_log_ratios), group_pareto_k=group_k, group_log_weights=log_ratios)
    return samples, diagnostics


# --- the driver of fit(method=VI()) ----------------------------------------------------------------------
_CHUNK = 250  # equal chunks: one compilation, a moving bar


def run_vi(spec: ModelSpec, data, context, key, method: VI, *, progress_bar: bool, callback=None, mesh=None):
    """VI: ``method.num_steps`` steps, then ``method.num_samples`` draws.  Returns (latent sites, name ->
    (1, num_samples, ...) arrays; history: ``loss`` per step, the callback's values at the start and
    after every step in ``tracked``, the settings in ``attrs``)."""
    init_values = spec.start_values(data, context)
    data, (context, init_values) = shard_inputs(data, (context, init_values), mesh)
    init_key, sample_key = jax.random.split(key)
    static = dict(model=spec.model, method=method, arm_sites=spec.arm_sites(data), arm_factors=spec.arm_factors(data))
    state = shard_leading_arms(vi_init(init_key, data, context, init_values, **static), mesh, data.shape[-1])
    losses, tracked = [], []
    if callback is not None:
        tracked.append({name: np.asarray(value)[None] for name, value in
                        callback_values(callback, vi_rewards(state, data, context, **static)).items()})
    chunk = min(method.num_steps, _CHUNK)
    with Progress(method.num_steps, progress_bar, "vi") as bar:
        for done in range(0, method.num_steps, chunk):
            size = min(chunk, method.num_steps - done)
            state, (chunk_losses, values) = vi_run(state, data, context, callback, num_steps=size, **static)
            losses.append(np.asarray(chunk_losses))
            tracked.append(jax.device_get(values))
            bar.update(size)
    history = {"loss": np.concatenate(losses), "attrs": dict(num_steps=method.num_steps, guide=method.guide)}
    samples = None
    if method.guide in _ARM_GUIDES:
        try:
            samples, diagnostics = _importance_draws(sample_key, state, data, context, method, static)
        except ArmSplitError as error:  # a model of its own likelihood: no per-arm diagnostic
            history["attrs"]["pareto_k"] = f"not computed: {error}"
        else:
            history.update(pareto_k=diagnostics["pareto_k"], group_log_weights=diagnostics["group_log_weights"])
            history["attrs"]["group_pareto_k"] = diagnostics["group_pareto_k"]
    if samples is None:
        samples = vi_samples(sample_key, state, data, context, **static)
    samples = {name: np.asarray(value)[None] for name, value in samples.items()}
    if callback is not None:
        history["tracked"] = {name: np.concatenate([np.asarray(t[name]) for t in tracked]) for name in tracked[0]}
    return samples, history
