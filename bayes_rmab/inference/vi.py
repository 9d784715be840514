"""VI as a kernel: ``vi_init`` / ``vi_step`` / ``vi_run``, pure and jittable, on NumPyro's SVI.

The objective is a one-particle ELBO (NumPyro's ``Trace_ELBO``, its terms added in a fixed order:
`bayes_rmab.inference.elbo`) of the model under a Gaussian guide in the unconstrained space
(``guide``: a name of `VI`'s), or, with an arm guide and ``particles`` > 1, each arm's
importance-weighted bound (`bayes_rmab.inference.arm_elbo`); Adam optimises it
(``learning_rate``, ``b1 = 0.9``).  The state is NumPyro's ``SVIState``; the guide is rebuilt inside
each compiled function (so no tracer outlives its trace), and ``svi.init`` there only sets up the
guide's sites: the state always comes from the caller.  The model, the settings and ``arm_sites``
(the latent sites with a leading arm axis, `ModelSpec.arm_sites`: the blocks of ``guide="arm_blocks"``
and ``"coupled"``), ``group_sites`` (a leading group axis: what ``"coupled"`` couples each arm to),
``arm_factors``, ``particles``, the guide and the step size are static, and only they: a second fit
of same-shaped data reuses every compiled program, whatever its ``num_steps``.

`run_vi` is what ``fit(method=VI())`` runs: `vi_run` in compiled chunks with a progress bar between
them, then `vi_samples`' draws (a batch at a time onto the host, `vi_keyed_samples`), then (``guide="arm_blocks"`` or ``"coupled"``) VI's own diagnostic: the per-arm Pareto k of
`vi_log_weights` on a grid of guide draws (`diagnostic_grid`, `bayes_rmab.inference.importance`), kept
in the history as ``pareto_k`` (one per arm: above `DIAGNOSTIC_ARMS` arms, one per arm of a random subset,
``fit_history.attrs["pareto_subset"]``) and ``group_pareto_k`` and judged by
`bayes_rmab.inference.diagnose`.  After its first chunk of steps it says how long the rest will take
(`bayes_rmab.inference.estimate`).
"""

from __future__ import annotations

import functools
import time
from functools import partial

import jax
import numpy as np
import numpyro
from numpyro.infer import SVI, init_to_median, init_to_value
from numpyro.infer.autoguide import AutoLowRankMultivariateNormal, AutoNormal

from bayes_rmab.core.compiler import CPU_OPTIONS
from bayes_rmab.inference.arm_elbo import ArmImportanceELBO
from bayes_rmab.inference.arm_laplace import (ADAPT_ROUNDS, group_newton, held_proposal, held_terms, held_weights,
                                              nested_proposal_terms, nested_terms,
                                              weighted_moments)
from bayes_rmab.inference.arm_terms import ArmSplitError
from bayes_rmab.inference.elbo import OrderedTraceELBO
from bayes_rmab.inference.estimate import TimeEstimate, compile_seconds, peak_resident_bytes, vi_check_work
from bayes_rmab.inference.group_resample import (cholesky_or, laplace, marginal_terms, proposal_terms, refit_conditionals,
                                                 resample, resampled_latents, t_draws, t_log_density)
from bayes_rmab.inference.guides import AutoArmBlockNormal, AutoArmCoupledNormal
from bayes_rmab.inference.importance import (arm_log_weights, draw_thresholds, group_log_weights, pareto_k,
                                             subset_log_weights)
from bayes_rmab.inference.methods import VI
from bayes_rmab.inference.modelling import ModelSpec, trace_model
from bayes_rmab.inference.sharding import shard_inputs, shard_leading_arms, to_host
from bayes_rmab.inference.tracking import Progress, callback_values

__all__ = ["vi_init", "vi_step", "vi_run", "vi_rewards", "vi_samples", "vi_keyed_samples", "vi_log_weights",
           "vi_correction_terms", "vi_corrected_samples", "vi_laplace_terms", "vi_held_terms", "vi_joined_samples", "run_vi",
           "diagnostic_grid", "diagnostic_arms", "DIAGNOSTIC_DRAWS", "DIAGNOSTIC_ARMS"]

# VI's own check at a default fit (2,000 steps): 1,000 guide draws for the arms' k (each then known to
# about 0.13: its tail holds the largest 3 sqrt(1000) = 95 ratios), and 200 group-level draws by 4 draws
# of the blocks for the group level's: 1,800 forward passes, no gradients, under a third of the fit's work
DIAGNOSTIC_DRAWS, DIAGNOSTIC_GROUPS, DIAGNOSTIC_BLOCKS = 1000, 200, 4
_DIAGNOSTIC_STEPS = 2000
# Above this many arms the arms' k is that of this many arms drawn at random (`diagnostic_arms`), the
# model evaluated on them alone (`importance.subset_log_weights`).  The rule reads the share of arms
# above 0.7 (`diagnose.KHAT_SHARE`, 20%); from 2,000 random arms that share is known to within 0.9
# points (its standard error sqrt(0.2 x 0.8 / 2000)), so the subset changes the verdict of all arms
# only for a cohort within about 3 points (3 standard errors) of the line.  Their draws' decisions are
# taken at the mean thresholds of `THRESHOLD_DRAWS` full guide draws (a draw's own thresholds need
# every arm; `fit_history.attrs["pareto_threshold_spread"]` keeps how far they moved between those
# draws, in temperatures: 0.024 after the default fit at N = 100,000, `benchmarks/bench_cli_scale.py`)
DIAGNOSTIC_ARMS, THRESHOLD_DRAWS = 2000, 8
# The group level's ratios sum every arm, a full model evaluation per group draw and block draw: above
# this many arm evaluations (G x L x N; 800 x 50,000) the group draws are fewer, down to the 100 a
# 1,000-step fit gets (`diagnostic_grid`), where its k is known to about 0.3 (a tail of 20 ratios)
_GROUP_WORK, _MIN_GROUPS = 4 * 10**7, 100
# `vi_samples` (and `run_vi`, through `vi_keyed_samples`) draws this many arms' worth of draws at a time (4 draws at N = 10^6)
_SAMPLE_BATCH_VALUES = 2**22
_GUIDES = {"normal": AutoNormal, "lowrank": AutoLowRankMultivariateNormal}
_BLOCK_GUIDES = ("coupled", "arm_blocks")  # guides with per-arm pieces, so VI's own check applies


def diagnostic_grid(method: VI, n_arms: int | None = None) -> tuple[int, int, int]:
    """(draws, group draws, block draws) of VI's check: the defaults above, scaled down for a fit of
    fewer than 2,000 steps (the check stays a fraction of its work); an arm check needs 100 draws (a
    fit of 200 steps), a group-level one 100 group draws (1,000 steps), else 0 (not checked).  With
    ``n_arms``, the group draws are also held to ``_GROUP_WORK`` arm evaluations (not below 100)."""
    share = min(1.0, method.num_steps / _DIAGNOSTIC_STEPS)
    draws, groups = int(DIAGNOSTIC_DRAWS * share), int(DIAGNOSTIC_GROUPS * share)
    if n_arms is not None and groups >= _MIN_GROUPS:
        groups = max(_MIN_GROUPS, min(groups, _GROUP_WORK // (DIAGNOSTIC_BLOCKS * n_arms)))
    if draws < 100:
        return 0, 0, 0
    return (draws, groups, DIAGNOSTIC_BLOCKS) if groups >= 100 else (draws, 0, 0)


def diagnostic_arms(key, n_arms: int, max_arms: int | None = None) -> np.ndarray | None:
    """The arms VI's per-arm check evaluates: None (every arm) up to ``max_arms``, else ``max_arms`` of
    them drawn without replacement by ``key``, in increasing order (the same under the same seed);
    ``max_arms`` None: `DIAGNOSTIC_ARMS`."""
    max_arms = DIAGNOSTIC_ARMS if max_arms is None else max_arms
    if n_arms <= max_arms:
        return None
    return np.sort(np.asarray(jax.random.choice(key, n_arms, (max_arms,), replace=False))).astype(np.int32)


def _svi(model, options, data, context, init_values=None):
    guide_name, learning_rate, arm_sites, group_sites, arm_factors, particles = options
    init = init_to_value(values=init_values) if init_values is not None else init_to_median
    if guide_name == "coupled":
        guide = AutoArmCoupledNormal(model, arm_sites=arm_sites, n_arms=data.shape[-1], groups=_group_codes(data, context),
                                     group_sites=group_sites, init_loc_fn=init)
    elif guide_name == "arm_blocks":
        guide = AutoArmBlockNormal(model, arm_sites=arm_sites, n_arms=data.shape[-1], init_loc_fn=init)
    else:
        guide = _GUIDES[guide_name](model, init_loc_fn=init)
    if particles > 1 and guide_name in _BLOCK_GUIDES:
        loss = ArmImportanceELBO(particles, arm_sites=arm_sites, arm_factors=arm_factors)
    else:
        loss = OrderedTraceELBO()
    return SVI(model, guide, _adam(learning_rate), loss), guide


def _group_codes(data, context):
    """Each arm's risk-group code (N,): the model's, else the transition prior's; None without groups."""
    if getattr(context, "groups", None) is not None:
        return context.groups
    return getattr(data.transition_prior, "groups", None)


@functools.lru_cache(maxsize=None)
def _adam(learning_rate: float):
    """One optimiser object per step size: it is part of the compiled programs' static structure."""
    return numpyro.optim.Adam(learning_rate, b1=0.9)


def _with_sites(model, options, data, context):
    """An SVI whose guide knows its sites (``svi.init``'s state is discarded: the caller holds the state)."""
    svi, guide = _svi(model, options, data, context)
    svi.init(jax.random.key(0), data, context)
    return svi, guide


def _median_rewards(model, guide, params, data, context):
    return trace_model(model, guide.median(params), data, context)["rewards"]["value"]


_STATIC = ("model", "guide", "learning_rate", "arm_sites", "group_sites", "arm_factors", "particles")


@partial(jax.jit, static_argnames=_STATIC, compiler_options=CPU_OPTIONS)
def vi_init(key, data, context, init_values=None, *, model, guide: str = "arm_blocks", learning_rate: float = 0.02,
            arm_sites: tuple = (), group_sites: tuple = (), arm_factors: tuple = (), particles: int = 1):
    """The SVI state at the guide's start: centred on ``init_values`` (site -> constrained value), else
    on the prior median."""
    svi, _ = _svi(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context, init_values)
    return svi.init(key, data, context)


@partial(jax.jit, static_argnames=_STATIC, compiler_options=CPU_OPTIONS)
def vi_step(state, data, context, *, model, guide: str = "arm_blocks", learning_rate: float = 0.02,
            arm_sites: tuple = (), group_sites: tuple = (), arm_factors: tuple = (), particles: int = 1):
    """One Adam step on the ELBO.  -> (state, loss), the loss (negative ELBO) before the step."""
    svi, _ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    return svi.update(state, data, context)


@partial(jax.jit, static_argnames=_STATIC + ("num_steps",), donate_argnames=("state",), compiler_options=CPU_OPTIONS)
def vi_run(state, data, context, callback=None, *, model, guide: str = "arm_blocks", learning_rate: float = 0.02,
           arm_sites: tuple = (), group_sites: tuple = (), arm_factors: tuple = (), particles: int = 1,
           num_steps: int):
    """``num_steps`` steps in one ``lax.scan``.  -> (state, (losses (num_steps,), tracked)): ``tracked``
    holds the callback's values (name -> (num_steps, ...), `callback_values`) at the guide's median
    after every step, ``{}`` without a callback.  ``state`` is donated: the new state takes its memory
    (at N = 10^6 a copy of the guide and Adam's moments less), and the one passed in cannot be read again."""
    svi, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)

    def body(state, _):
        state, loss = svi.update(state, data, context)
        rewards = _median_rewards(model, guide_, svi.get_params(state), data, context) if callback is not None else None
        return state, (loss, callback_values(callback, rewards))

    return jax.lax.scan(body, state, None, length=num_steps)


@partial(jax.jit, static_argnames=_STATIC, compiler_options=CPU_OPTIONS)
def vi_rewards(state, data, context, *, model, guide: str = "arm_blocks", learning_rate: float = 0.02,
               arm_sites: tuple = (), group_sites: tuple = (), arm_factors: tuple = (), particles: int = 1):
    """The reward table at the guide's median.  -> (N, M)"""
    svi, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    return _median_rewards(model, guide_, svi.get_params(state), data, context)


@partial(jax.jit, static_argnames=_STATIC + ("num_samples", "dropped"), compiler_options=CPU_OPTIONS)
def vi_samples(key, state, data, context, *, model, guide: str = "arm_blocks", learning_rate: float = 0.02,
               arm_sites: tuple = (), group_sites: tuple = (), arm_factors: tuple = (), particles: int = 1,
               num_samples: int, dropped: tuple = ()) -> dict:
    """``num_samples`` draws of the latent sites from the guide: site -> (num_samples, ...), but the
    sites named in ``dropped`` (those the posterior will not keep, `bayes_rmab.inference.storage`:
    never made, at N = 10^6 half the draws' memory).  Draw ``i`` comes from the ``i``-th of
    ``num_samples`` keys split from ``key``, a few draws at a time: drawing all at once held about ten
    times the draws themselves in temporaries (2 GiB at N = 10^6)."""
    svi, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    params = svi.get_params(state)
    batch = max(1, min(num_samples, _SAMPLE_BATCH_VALUES // data.shape[-1]))

    def one(draw_key):
        return {name: value for name, value in guide_.sample_posterior(draw_key, params).items() if name not in dropped}

    return jax.lax.map(one, jax.random.split(key, num_samples), batch_size=batch)


@partial(jax.jit, static_argnames=_STATIC + ("dropped",), compiler_options=CPU_OPTIONS)
def vi_keyed_samples(keys, state, data, context, *, model, guide: str = "arm_blocks", learning_rate: float = 0.02,
                     arm_sites: tuple = (), group_sites: tuple = (), arm_factors: tuple = (), particles: int = 1,
                     dropped: tuple = ()) -> dict:
    """One guide draw per key of ``keys`` (B,), as `vi_samples` makes them: site -> (B, ...)."""
    svi, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    params = svi.get_params(state)

    def one(draw_key):
        return {name: value for name, value in guide_.sample_posterior(draw_key, params).items() if name not in dropped}

    return jax.vmap(one)(keys)


def _host_samples(key, state, data, context, num_samples: int, dropped: tuple, static: dict) -> dict:
    """`vi_samples`' draws (the same keys), made a batch at a time and each batch moved to the host:
    the device never holds more than a batch (at N = 10^6 the 20 draws and the program's copy of them
    held 1.3 GiB at once).  The last batch is padded with its last key and cut: one compiled program."""
    batch = max(1, min(num_samples, _SAMPLE_BATCH_VALUES // data.shape[-1]))
    keys = jax.random.split(key, num_samples)
    padded = -(-num_samples // batch) * batch
    keys = jax.numpy.concatenate([keys] + [keys[-1:]] * (padded - num_samples))
    out = {}
    for start in range(0, num_samples, batch):
        stop = min(start + batch, num_samples)
        drawn = to_host(vi_keyed_samples(keys[start:start + batch], state, data, context, dropped=dropped, **static))
        for name, value in drawn.items():
            if name not in out:
                out[name] = np.empty((num_samples,) + value.shape[1:], value.dtype)
            out[name][start:stop] = value[:stop - start]
    return out


@partial(jax.jit, static_argnames=_STATIC + ("grid",), compiler_options=CPU_OPTIONS)
def vi_log_weights(key, state, data, context, arms=None, *, model, guide: str = "arm_blocks", learning_rate: float = 0.02,
                   arm_sites: tuple = (), group_sites: tuple = (), arm_factors: tuple = (), particles: int = 1,
                   grid: tuple):
    """Log importance ratios of an ``"arm_blocks"`` guide against the posterior, ``grid`` = (draws,
    group draws, block draws) (`diagnostic_grid`).  -> (arm, group, threshold spread):

    ``arm`` (draws, N) at independent guide draws, each given its group-level values
    (`bayes_rmab.inference.importance.arm_log_weights`); with ``arms`` (m,) (`diagnostic_arms`) the
    ratios of those arms alone (draws, m), the model evaluated on them only, at the mean thresholds of
    `THRESHOLD_DRAWS` full draws (`~bayes_rmab.inference.importance.subset_log_weights`), and the
    threshold spread: the largest standard deviation over the steps of those draws' thresholds over the
    temperature (None without ``arms``).  ``group`` (group draws,), the arms integrated out
    (`~bayes_rmab.inference.importance.group_log_weights`; None without group draws or group-level
    sites)."""
    num_draws, num_groups, num_blocks = grid
    arm_key, group_key = jax.random.split(key)
    svi, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    params = svi.get_params(state)
    terms = dict(arm_sites=arm_sites, arm_factors=arm_factors)
    spread = None
    if arms is None:
        flat = guide_.get_posterior(params).sample(arm_key, (num_draws,))
        arm = arm_log_weights(flat, guide_, params, model, data, context, **terms).log_weights
    else:
        threshold_key, arm_key = jax.random.split(arm_key)
        thresholds = draw_thresholds(threshold_key, guide_, params, model, data, context, num_draws=THRESHOLD_DRAWS,
                                     **terms)  # (T, J, H)
        spread = jax.numpy.max(jax.numpy.std(thresholds, axis=0)) / context.temperature
        arm = subset_log_weights(arm_key, guide_, params, model, data, context, arms=arms, num_draws=num_draws,
                                 thresholds=thresholds.mean(0), **terms)
    group = None
    if num_groups and guide_.split(guide_._init_latent)[1].shape[-1]:  # a group level to check
        group = group_log_weights(group_key, guide_, params, model, data, context, num_groups=num_groups,
                                  num_blocks=num_blocks, **terms)
    return arm, group, spread


# The correction's group-level proposal: the Laplace approximation's Gaussian widened into a t with this
# many degrees of freedom, so that a tail the Laplace approximation puts too low still gets draws
CORRECTION_DOF = 7.0
# The conditionals' refit draws the group level from the proposal widened this much (standard deviations),
# so that they fit wherever the next proposal may reach
CORRECTION_WIDEN, REFIT_LEARNING_RATE = 2.0, 0.01
CORRECTION_STEP = 0.25  # the Laplace approximation's difference steps, in the guide's standard deviations


def _group_moments(guide, params):
    """The guide's group-level mean (G,) and Cholesky factor (G, G)."""
    values = guide._values(params)
    scale = values[-1]
    return values[-2], scale if isinstance(guide, AutoArmCoupledNormal) else jax.numpy.diag(scale)


@partial(jax.jit, static_argnames=_STATIC + ("grid",), compiler_options=CPU_OPTIONS)
def vi_correction_terms(key, state, data, context, *, model, guide: str = "arm_blocks", learning_rate: float = 0.02,
                        arm_sites: tuple = (), group_sites: tuple = (), arm_factors: tuple = (), particles: int = 1,
                        grid: tuple) -> dict:
    """The group-level correction's proposal and weights (`bayes_rmab.inference.group_resample`), ``grid``
    = (proposal draws S, block draws L, the t's degrees of freedom, refit steps per round, rounds).

    Each round (``"coupled"`` only) refits the conditionals with the group level drawn from the current
    proposal, widened by `CORRECTION_WIDEN` (the first round's: the guide's ``q(g)``), then takes the
    Laplace approximation of ``f`` under them as the next.  -> dict: ``draws`` (S, G), ``log_weights``
    (S,), ``choices`` (S, N), ``standard`` (L, N, d), ``params`` (the guide's, conditionals refitted),
    the Laplace ``mode`` (G,) and ``covariance`` (G, G), BFGS's ``iterations``, the guide's group mean
    ``guide_loc`` and standard deviations ``guide_sd`` (G,)."""
    num_draws, num_blocks, dof, refit_steps, rounds = grid
    svi, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    params = svi.get_params(state)
    terms = dict(arm_sites=arm_sites, arm_factors=arm_factors)
    block_key, draw_key, choice_key, refit_key = jax.random.split(key, 4)
    standard, _ = guide_.split(jax.random.normal(block_key, (num_blocks, guide_.latent_dim)))

    loc, tril = _group_moments(guide_, params)
    sd = jax.numpy.sqrt(jax.numpy.sum(tril**2, axis=1))
    mode, proposal_tril, iterations = loc, tril, 0
    covariance = tril @ tril.T
    guide_precision = jax.numpy.linalg.inv(covariance)
    for round_key in jax.random.split(refit_key, max(rounds, 1)):
        if rounds and refit_steps and isinstance(guide_, AutoArmCoupledNormal):
            params = refit_conditionals(round_key, guide_, params, mode, CORRECTION_WIDEN * proposal_tril, dof, model, data,
                                        context, num_steps=refit_steps, learning_rate=REFIT_LEARNING_RATE, **terms)

        def log_marginal(group_values, params=params):
            return marginal_terms(group_values, standard, guide_, params, model, data, context, **terms)[0]

        # steps of a quarter of the guide's standard deviations: a whole one reached, at N = 999, group
        # values where some arm is not indexable (a gradient that is not finite)
        mode, covariance, iterations = laplace(log_marginal, mode, CORRECTION_STEP * sd, fallback=guide_precision)
        proposal_tril = cholesky_or(covariance, CORRECTION_WIDEN * tril)
    draws = t_draws(draw_key, mode, proposal_tril, dof, num_draws)
    log_weights, choices = proposal_terms(choice_key, draws, t_log_density(draws, mode, proposal_tril, dof), standard,
                                          guide_, params, model, data, context, **terms)
    return dict(draws=draws, log_weights=log_weights, choices=choices, standard=standard, params=params, mode=mode,
                covariance=covariance, iterations=iterations, guide_loc=loc, guide_sd=sd)


@partial(jax.jit, static_argnames=_STATIC + ("grid",), compiler_options=CPU_OPTIONS)
def vi_laplace_terms(key, state, data, context, *, model, guide: str = "arm_blocks", learning_rate: float = 0.02,
                     arm_sites: tuple = (), group_sites: tuple = (), arm_factors: tuple = (), particles: int = 1,
                     grid: tuple) -> dict:
    """The nested Laplace correction's proposal and weights (`bayes_rmab.inference.arm_laplace`), ``grid``
    = (proposal draws S, block draws per arm L, the t's degrees of freedom, both for the group level's
    proposal and for each arm's).  -> dict: ``draws`` (S, G), ``log_weights`` (S,), ``blocks`` (S, N, d)
    (each arm's chosen draw) of the last round's proposal (the Laplace t, then `ADAPT_ROUNDS` t's each
    fitted to the previous round's weighted draws, `~bayes_rmab.inference.arm_laplace.weighted_moments`),
    the first round's ``first_log_weights`` (S,), the group-level Laplace ``mode`` (G,) and
    ``covariance`` (G, G) (Newton, `~bayes_rmab.inference.arm_laplace.group_newton`), the Newton steps
    taken ``iterations`` and the precision's eigenvalues there that are not positive ``negative``, at the
    mode every arm's gradient norm ``arm_gradient_norm`` (N,) and the arms' Newton steps ``arm_iterations``,
    the guide's group mean ``guide_loc`` and standard deviations ``guide_sd`` (G,),
    and at the mode every arm's Laplace ``log_evidence`` and importance estimate ``log_marginal`` (N,) of
    its marginal likelihood."""
    num_draws, num_blocks, dof = grid
    svi, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    params = svi.get_params(state)
    terms = dict(arm_sites=arm_sites, arm_factors=arm_factors, dof=dof)
    block_key, mix_key, draw_key = jax.random.split(key, 3)
    standard, _ = guide_.split(jax.random.normal(block_key, (num_blocks, guide_.latent_dim)))  # (L, N, d)
    mix = (jax.numpy.ones(standard.shape[:-1], standard.dtype) if np.isinf(dof) else
           dof / (2.0 * jax.random.gamma(mix_key, dof / 2.0, standard.shape[:-1], standard.dtype)))
    loc, tril = _group_moments(guide_, params)
    sd = jax.numpy.sqrt(jax.numpy.sum(tril**2, axis=1))

    def log_marginal(group_values):
        return nested_terms(group_values, standard, mix, guide_, params, model, data, context, **terms)[0]

    mode, covariance, iterations, negative = group_newton(log_marginal, loc, CORRECTION_STEP * sd,
                                                          fallback=jax.numpy.linalg.inv(tril @ tril.T))
    fallback_tril = CORRECTION_WIDEN * tril

    def one_round(carry, round_key):  # the Laplace t, then `ADAPT_ROUNDS` t's refitted to the weighted draws
        centre, scale_tril = carry
        draw_key, choice_key = jax.random.split(round_key)
        draws = t_draws(draw_key, centre, scale_tril, dof, num_draws)
        log_weights, blocks = nested_proposal_terms(choice_key, draws, t_log_density(draws, centre, scale_tril, dof),
                                                    standard, mix, guide_, params, model, data, context, **terms)
        next_centre, next_covariance = weighted_moments(draws, log_weights, centre, scale_tril @ scale_tril.T)
        return (next_centre, cholesky_or(next_covariance, scale_tril)), (draws, log_weights, blocks)

    _, (draws, log_weights, blocks) = jax.lax.scan(one_round, (mode, cholesky_or(covariance, fallback_tril)),
                                                   jax.random.split(draw_key, ADAPT_ROUNDS + 1))
    _, arms, _, at_mode = nested_terms(mode, standard, mix, guide_, params, model, data, context, **terms)
    return dict(draws=draws[-1], log_weights=log_weights[-1], blocks=blocks[-1], first_log_weights=log_weights[0],
                mode=mode, covariance=covariance, iterations=iterations, negative=negative, guide_loc=loc, guide_sd=sd,
                arm_gradient_norm=at_mode.gradient_norm, arm_iterations=at_mode.iterations,
                log_evidence=at_mode.log_evidence, log_marginal=jax.nn.logsumexp(arms, axis=0) - jax.numpy.log(num_blocks))


# ``correction="laplace_held"``: rounds of (every arm's Laplace t at the current group value, held; the
# group level's Laplace approximation of ``f`` under them).  The guide's group mean was hundreds of nats
# below ``f``'s mode at N = 999 (programme dataset 2), so each round's arm proposals are refitted where
# the last round put the mode (there the mode moved 4.1, 2.8 and 7.7 standard deviations in 3 rounds:
# not settled)
HELD_ROUNDS = 3


@partial(jax.jit, static_argnames=_STATIC, compiler_options=CPU_OPTIONS)
def vi_group_moments(state, data, context, *, model, guide: str = "arm_blocks", learning_rate: float = 0.02,
                     arm_sites: tuple = (), group_sites: tuple = (), arm_factors: tuple = (), particles: int = 1):
    """The guide's group-level mean (G,) and Cholesky factor (G, G)."""
    svi, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    return _group_moments(guide_, svi.get_params(state))


@partial(jax.jit, static_argnames=_STATIC + ("num_blocks", "dof"), compiler_options=CPU_OPTIONS)
def vi_held_proposal(key, state, data, context, group_values, *, num_blocks: int, dof: float, model,
                     guide: str = "arm_blocks", learning_rate: float = 0.02, arm_sites: tuple = (), group_sites: tuple = (),
                     arm_factors: tuple = (), particles: int = 1):
    """Every arm's ``num_blocks`` draws of its Laplace t at ``group_values`` (G,) (`arm_laplace.held_proposal`)."""
    svi, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    standard, _ = guide_.split(jax.random.normal(key, (num_blocks, guide_.latent_dim)))  # (L, N, d)
    mix = (jax.numpy.ones(standard.shape[:-1], standard.dtype) if np.isinf(dof) else
           dof / (2.0 * jax.random.gamma(jax.random.fold_in(key, 1), dof / 2.0, standard.shape[:-1], standard.dtype)))
    return held_proposal(group_values, standard, mix, guide_, svi.get_params(state), model, data, context, dof=dof,
                         arm_sites=arm_sites, arm_factors=arm_factors)


@partial(jax.jit, static_argnames=_STATIC, compiler_options=CPU_OPTIONS)
def vi_held_laplace(state, data, context, proposal, start, steps, fallback, *, model, guide: str = "arm_blocks",
                    learning_rate: float = 0.02, arm_sites: tuple = (), group_sites: tuple = (), arm_factors: tuple = (),
                    particles: int = 1):
    """The Laplace approximation of `arm_laplace.held_terms`' ``f`` (`group_resample.laplace`: BFGS from
    ``start`` (G,), central differences of the gradient with ``steps`` (G,), ``fallback`` (G, G) a
    precision).  -> (mode (G,), covariance (G, G), BFGS's iterations ())"""
    svi, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    params = svi.get_params(state)

    def log_marginal(group_values):
        return held_terms(group_values, proposal, guide_, params, model, data, context, arm_sites=arm_sites,
                          arm_factors=arm_factors)[0]

    return laplace(log_marginal, start, steps, fallback=fallback)


@partial(jax.jit, static_argnames=_STATIC + ("num_draws", "dof"), compiler_options=CPU_OPTIONS)
def vi_held_weights(key, state, data, context, proposal, loc, scale_tril, *, num_draws: int, dof: float, model,
                    guide: str = "arm_blocks", learning_rate: float = 0.02, arm_sites: tuple = (), group_sites: tuple = (),
                    arm_factors: tuple = (), particles: int = 1) -> dict:
    """``num_draws`` group-level draws of the t (``loc`` (G,), ``scale_tril`` (G, G), ``dof``), their log
    weights and each arm's chosen held draw (`arm_laplace.held_weights`).  -> dict: ``draws`` (S, G),
    ``log_weights`` (S,), ``blocks`` (S, N, d)"""
    svi, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    draw_key, choice_key = jax.random.split(key)
    draws = t_draws(draw_key, loc, scale_tril, dof, num_draws)
    log_weights, blocks = held_weights(choice_key, draws, t_log_density(draws, loc, scale_tril, dof), proposal, guide_,
                                       svi.get_params(state), model, data, context, arm_sites=arm_sites,
                                       arm_factors=arm_factors)
    return dict(draws=draws, log_weights=log_weights, blocks=blocks)


def vi_held_terms(key, state, data, context, *, grid: tuple, **static) -> dict:
    """The held-proposal correction's weights, ``grid`` = (proposal draws S, block draws per arm L, the t's
    degrees of freedom), in `HELD_ROUNDS` rounds (each a few compiled calls, not one: one compiled
    function of the whole nested correction at N = 999 never returned here, its threads all waiting).
    -> dict: ``draws`` (S, G), ``log_weights`` (S,), ``blocks`` (S, N, d), the last round's ``mode`` (G,)
    and ``covariance`` (G, G), BFGS's ``iterations`` and each round's move of the mode ``shifts``
    (in the round's own standard deviations, largest coordinate), ``guide_loc`` and ``guide_sd``."""
    num_draws, num_blocks, dof = grid
    proposal_key, draw_key = jax.random.split(key)
    loc, tril = vi_group_moments(state, data, context, **static)
    guide_sd = jax.numpy.sqrt(jax.numpy.sum(tril**2, axis=1))
    fallback = jax.numpy.linalg.inv(tril @ tril.T)
    mode, iterations, shifts = loc, [], []
    for _ in range(HELD_ROUNDS):
        proposal = vi_held_proposal(proposal_key, state, data, context, mode, num_blocks=num_blocks, dof=dof, **static)
        new, covariance, taken = vi_held_laplace(state, data, context, proposal, mode, CORRECTION_STEP * guide_sd, fallback,
                                                 **static)
        # the Hessian again with steps in the approximation's own standard deviations (the guide's were
        # 4-60 times the posterior's at N = 999)
        new, covariance, again = vi_held_laplace(state, data, context, proposal, new,
                                                 CORRECTION_STEP * jax.numpy.sqrt(jax.numpy.diag(covariance)), fallback,
                                                 **static)
        sd = np.sqrt(np.diag(np.asarray(covariance)))
        shifts.append(float(np.max(np.abs(np.asarray(new) - np.asarray(mode)) / sd)))
        iterations.append(int(taken) + int(again))
        mode = new
    out = vi_held_weights(draw_key, state, data, context, proposal, mode, cholesky_or(covariance, CORRECTION_WIDEN * tril),
                          num_draws=num_draws, dof=dof, **static)
    return dict(out, mode=mode, covariance=covariance, iterations=np.asarray(iterations), shifts=np.asarray(shifts),
                guide_loc=loc, guide_sd=guide_sd)


@partial(jax.jit, static_argnames=_STATIC, compiler_options=CPU_OPTIONS)
def vi_joined_samples(state, data, context, blocks, group_values, *, model, guide: str = "arm_blocks",
                      learning_rate: float = 0.02, arm_sites: tuple = (), group_sites: tuple = (), arm_factors: tuple = (),
                      particles: int = 1) -> dict:
    """The latent sites (site -> (D, ...), constrained) of arm blocks ``blocks`` (D, N, d) joined with
    group-level values ``group_values`` (D, G)."""
    svi, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    return guide_._unpack_and_constrain(guide_.join(blocks, group_values), svi.get_params(state))


@partial(jax.jit, static_argnames=_STATIC, compiler_options=CPU_OPTIONS)
def vi_corrected_samples(params, data, context, draws, choices, standard, *, model, guide: str = "arm_blocks",
                         learning_rate: float = 0.02, arm_sites: tuple = (), group_sites: tuple = (),
                         arm_factors: tuple = (), particles: int = 1) -> dict:
    """The latent sites (site -> (D, ...), constrained) of resampled group draws ``draws`` (D, G) with
    each arm's chosen block draw ``choices`` (D, N) of ``standard`` (L, N, d), the guide at ``params``."""
    _, guide_ = _with_sites(model, (guide, learning_rate, arm_sites, group_sites, arm_factors, particles), data, context)
    return guide_._unpack_and_constrain(resampled_latents(draws, choices, standard, guide_, params), params)


def _resampled_terms(key, label: str, num_samples: int, progress_bar: bool, terms):
    """A correction's weights (``terms(key)``, on the host, as one progress stage) and ``num_samples``
    of them resampled.  -> (the terms, the resampling's uniform, (indices, Pareto k, ESS))"""
    terms_key, resample_key = jax.random.split(key)
    with Progress(1, progress_bar, label) as bar:
        out = to_host(terms(terms_key))
        bar.update(1)
    u = float(jax.random.uniform(resample_key))
    return out, u, resample(u, out["log_weights"], num_samples)


def _correct_laplace(key, state, data, context, method: VI, static: dict, progress_bar: bool) -> tuple[dict, dict]:
    """`_correct` for ``correction="laplace"``."""
    grid = (method.correction_draws, method.correction_blocks, CORRECTION_DOF)
    start = time.perf_counter()
    out, u, (index, k, ess) = _resampled_terms(
        key, "vi's nested Laplace correction", method.num_samples, progress_bar,
        lambda terms_key: vi_laplace_terms(terms_key, state, data, context, grid=grid, **static))
    gap = np.abs(np.asarray(out["log_evidence"]) - np.asarray(out["log_marginal"]))
    _, first_k, first_ess = resample(u, out["first_log_weights"], method.num_samples)  # the Laplace proposal's own
    attrs = dict(correction="laplace", correction_draws=grid[0], correction_blocks=grid[1], correction_dof=grid[2],
                 laplace_iterations=int(out["iterations"]), laplace_negative_eigenvalues=int(out["negative"]),
                 arm_newton_iterations=int(out["arm_iterations"]),
                 arm_gradient_norm_max=round(float(np.max(out["arm_gradient_norm"])), 6),
                 laplace_sd_over_guide_median=round(float(np.median(np.sqrt(np.diag(np.asarray(out["covariance"])))
                                                                 / np.asarray(out["guide_sd"]))), 3),
                 arm_laplace_gap_median=round(float(np.median(gap)), 4), arm_laplace_gap_max=round(float(np.max(gap)), 4),
                 adapt_rounds=ADAPT_ROUNDS, laplace_proposal_pareto_k=round(first_k, 4) if np.isfinite(first_k) else first_k,
                 laplace_proposal_ess=round(first_ess, 1))
    return _joined(out, index, k, ess, attrs, start, state, data, context, static)


def _correct_held(key, state, data, context, method: VI, static: dict, progress_bar: bool) -> tuple[dict, dict]:
    """`_correct` for ``correction="laplace_held"``."""
    grid = (method.correction_draws, method.correction_blocks, CORRECTION_DOF)
    start = time.perf_counter()
    out, u, (index, k, ess) = _resampled_terms(
        key, "vi's held-proposal Laplace correction", method.num_samples, progress_bar,
        lambda terms_key: vi_held_terms(terms_key, state, data, context, grid=grid, **static))
    attrs = dict(correction="laplace_held", correction_draws=grid[0], correction_blocks=grid[1], correction_dof=grid[2],
                 held_rounds=HELD_ROUNDS, laplace_iterations=int(np.sum(out["iterations"])),
                 held_mode_shifts=";".join(f"{shift:.3g}" for shift in np.asarray(out["shifts"])),
                 laplace_sd_over_guide_median=round(float(np.median(np.sqrt(np.diag(np.asarray(out["covariance"])))
                                                                 / np.asarray(out["guide_sd"]))), 3))
    return _joined(out, index, k, ess, attrs, start, state, data, context, static)


def _joined(out, index, k, ess, attrs, start, state, data, context, static) -> tuple[dict | None, dict]:
    """The nested corrections' resampled draws joined into the model's sites, and their record."""
    if not np.isfinite(k):  # no proposal draw inside the support: the guide's draws stay, and the check says so
        attrs.update(correction_pareto_k=k, correction_ess=0.0, correction_seconds=round(time.perf_counter() - start, 3))
        return None, attrs
    samples = vi_joined_samples(state, data, context, out["blocks"][index], out["draws"][index], **static)
    samples = {name: np.asarray(value)[None] for name, value in to_host(samples).items()}
    attrs.update(correction_pareto_k=round(k, 4), correction_ess=round(ess, 1),
                 correction_seconds=round(time.perf_counter() - start, 3))
    return samples, attrs


def _correct(key, state, data, context, method: VI, static: dict, progress_bar: bool) -> tuple[dict, dict]:
    """``method.num_samples`` corrected draws (name -> (1, D, ...)) and what the history keeps of it."""
    if method.correction == "laplace":
        return _correct_laplace(key, state, data, context, method, static, progress_bar)
    if method.correction == "laplace_held":
        return _correct_held(key, state, data, context, method, static, progress_bar)
    grid = (method.correction_draws, method.correction_blocks, CORRECTION_DOF, method.correction_refit_steps,
            method.correction_rounds)
    start = time.perf_counter()
    out, _, (index, k, ess) = _resampled_terms(
        key, "vi's group-level correction", method.num_samples, progress_bar,
        lambda terms_key: vi_correction_terms(terms_key, state, data, context, grid=grid, **static))
    if not np.isfinite(k):  # no proposal draw inside the support: the guide's draws stay, and the check says so
        return None, dict(correction="importance", correction_pareto_k=k, correction_ess=0.0,
                          correction_seconds=round(time.perf_counter() - start, 3))
    samples = vi_corrected_samples(out["params"], data, context, out["draws"][index], out["choices"][index], out["standard"],
                                   **static)
    samples = {name: np.asarray(value)[None] for name, value in to_host(samples).items()}
    laplace_sd = np.sqrt(np.diag(np.asarray(out["covariance"])))
    attrs = dict(correction="importance", correction_draws=grid[0], correction_blocks=grid[1], correction_dof=grid[2],
                 correction_refit_steps=grid[3], correction_rounds=grid[4],
                 correction_pareto_k=round(k, 4), correction_ess=round(ess, 1),
                 laplace_iterations=int(out["iterations"]),
                 laplace_sd_over_guide_median=round(float(np.median(laplace_sd / np.asarray(out["guide_sd"]))), 3),
                 correction_seconds=round(time.perf_counter() - start, 3))
    return samples, attrs


# --- the driver of fit(method=VI()) ----------------------------------------------------------------------
_CHUNK = 250  # equal chunks: one compilation, a moving bar


def run_vi(spec: ModelSpec, data, context, key, method: VI, *, progress_bar: bool, callback=None, mesh=None,
           later_bytes: int = 0, dropped: tuple = ()):
    """VI: ``method.num_steps`` steps, then ``method.num_samples`` draws.  Returns (latent sites, name ->
    (1, num_samples, ...) arrays; history: ``loss`` per step, the callback's values at the start and
    after every step in ``tracked``, the settings in ``attrs``).  Every result is read through `to_host`:
    whole on every process, also when the arms are split over several.

    After the first chunk of steps, a fit with more to do says what is left (`bayes_rmab.inference.estimate`:
    the time from that chunk's, compiling taken out, and the memory held so far plus ``later_bytes``,
    what the draws will add), on stderr when ``progress_bar`` shows anything, and keeps it in ``attrs``
    beside the seconds the steps and the check took.  ``dropped``: sites the posterior will not keep
    (`bayes_rmab.inference.storage.StoragePlan.dropped`), never drawn (`vi_samples`)."""
    init_values = spec.start_values(data, context)
    data, (context, init_values) = shard_inputs(data, (context, init_values), mesh)
    init_key, sample_key, check_key = jax.random.split(key, 3)
    correct_key = jax.random.fold_in(key, 3)  # not a fourth split: the other keys stay those of earlier fits
    static = dict(model=spec.model, guide=method.guide, learning_rate=method.learning_rate, arm_sites=spec.arm_sites(data),
                  group_sites=spec.group_sites(data), arm_factors=spec.arm_factors(data), particles=method.particles)
    state = shard_leading_arms(vi_init(init_key, data, context, init_values, **static), mesh, data.shape[-1])
    losses, tracked = [], []
    if callback is not None:
        tracked.append({name: np.asarray(value)[None] for name, value in
                        to_host(callback_values(callback, vi_rewards(state, data, context, **static))).items()})
    n_arms = data.shape[-1]
    grid = diagnostic_grid(method, n_arms) if method.guide in _BLOCK_GUIDES else (0, 0, 0)
    chunk = min(method.num_steps, _CHUNK)
    estimate = None
    started = time.perf_counter()
    with Progress(method.num_steps, progress_bar, "vi") as bar:
        for done in range(0, method.num_steps, chunk):
            size = min(chunk, method.num_steps - done)
            with compile_seconds() as compiling:
                chunk_start = time.perf_counter()
                state, (chunk_losses, values) = vi_run(state, data, context, callback, num_steps=size, **static)
                losses.append(to_host(chunk_losses))  # waits for the chunk
                chunk_seconds = time.perf_counter() - chunk_start
            tracked.append(to_host(values))
            bar.update(size)
            if done == 0 and size < method.num_steps:
                later = vi_check_work(grid, subset=n_arms > DIAGNOSTIC_ARMS, threshold_draws=THRESHOLD_DRAWS)
                peak = peak_resident_bytes()
                estimate = TimeEstimate("vi", size, method.num_steps, chunk_seconds, compiling(), later,
                                        peak + later_bytes, peak)
                bar.note(estimate.line())
    steps_seconds = time.perf_counter() - started
    samples = _host_samples(sample_key, state, data, context, method.num_samples, tuple(dropped), static)
    samples = {name: value[None] for name, value in samples.items()}
    history = {"loss": np.concatenate(losses), "attrs": dict(num_steps=method.num_steps, guide=method.guide,
                                                             steps_seconds=round(steps_seconds, 3))}
    if estimate is not None:  # kept beside the time it took, so that the estimate can be judged
        history["attrs"].update(estimate=estimate.line(), estimated_seconds_left=round(estimate.seconds_left, 1))
    if grid[0]:
        check_key, subset_key = jax.random.split(check_key)
        arms = diagnostic_arms(subset_key, n_arms)
        check_start = time.perf_counter()
        try:  # a stage of its own: at 10^5 arms it took minutes, and a log must not go silent meanwhile
            foreseen = estimate.later_seconds if estimate is not None else None
            with Progress(1, progress_bar, "vi's own check", expected_seconds=foreseen) as bar:
                arm, group, spread = to_host(vi_log_weights(check_key, state, data, context, arms, grid=grid,
                                                            **static))  # waits for the check
                bar.update(1)
        except ArmSplitError:  # a model whose density does not split by arm: no check
            arm = None
        history["attrs"].update(check_seconds=round(time.perf_counter() - check_start, 3))
        if arm is not None:
            history["pareto_k"] = pareto_k(arm)
            if group is not None:
                history["group_pareto_k"] = float(pareto_k(np.asarray(group)[:, None])[0])
            history["attrs"].update(pareto_draws=grid[0], pareto_group_draws=grid[1], pareto_block_draws=grid[2])
            if arms is not None:  # said wherever the k are read: `diagnose.khat_problems`, the file's attrs
                history["pareto_arms"] = arms
                history["attrs"].update(
                    pareto_arms_checked=int(arms.size), pareto_arms_total=int(n_arms),
                    pareto_subset=(f"k of {arms.size:,} of {n_arms:,} arms, drawn at random; their decisions at the "
                                   f"mean thresholds of {THRESHOLD_DRAWS} guide draws"),
                    pareto_threshold_spread=float(spread))
    if method.correction in ("importance", "laplace", "laplace_held"):
        # the guide's draws replaced.  Its group-level k stays what the check judges, with the correction's
        # beside it: the correction's k compares its proposal with the marginal as the guide's conditionals
        # estimate it, so it cannot see those conditionals' own error (on the programme study it passed
        # fits that undercovered, where the guide's k failed them)
        corrected, attrs = _correct(correct_key, state, data, context, method, static, progress_bar)
        samples = samples if corrected is None else corrected
        history["attrs"].update(attrs)
        history["correction_pareto_k"] = attrs["correction_pareto_k"]
    if callback is not None:
        history["tracked"] = {name: np.concatenate([np.asarray(t[name]) for t in tracked]) for name in tracked[0]}
    return samples, history
