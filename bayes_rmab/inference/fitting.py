"""``fit``: from expert trajectories to an ArviZ posterior over rewards, by MAP (DF-IRL), NUTS or VI.

The three methods share one model program (see `bayes_rmab.inference.modelling`) and one output: a
`FitResult` (`bayes_rmab.inference.results`) whose ``idata`` is an ``arviz.InferenceData`` laid out as
ArviZ expects (`bayes_rmab.inference.inference_data`).  How to infer is a settings object
(`bayes_rmab.inference.methods`: ``MAP()``, ``VI()``, ``NUTS()``), and each method is a kernel of its
own module with the driver `fit` calls: `bayes_rmab.inference.dfirl` (MAP: the DF-IRL kernel, to
convergence), `bayes_rmab.inference.vi`, `bayes_rmab.inference.nuts`.  This module only dispatches:
data and settings in, the method's draws through the conversion and the diagnostics
(`bayes_rmab.inference.diagnose`), a `FitResult` out.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import warnings
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from bayes_rmab.core.data import RMABDataset
from bayes_rmab.core.likelihood import expert_data, resolve_kind
from bayes_rmab.core.problem import RMAB, Trajectories
from bayes_rmab.core.transition_priors import prior_for_mode
from bayes_rmab.inference.dfirl import run_map
from bayes_rmab.inference.diagnose import diagnose
from bayes_rmab.inference.diagnostics import problems_to_json
from bayes_rmab.inference.inference_data import site_shapes, to_inference_data
from bayes_rmab.inference import memory
from bayes_rmab.inference.memory import check_memory, estimate_memory
from bayes_rmab.inference.methods import MAP, NUTS, VI, as_method, settings
from bayes_rmab.inference.modelling import ModelContext, encode_groups, load_model
from bayes_rmab.inference.nuts import run_nuts
from bayes_rmab.inference.results import FitResult, FitWarning, load_fit
from bayes_rmab.inference.sharding import arm_mesh
from bayes_rmab.inference.storage import Storage, as_storage, storage_plan, vi_draws
from bayes_rmab.inference.tracking import as_callback, progress_mode
from bayes_rmab.inference.uncertain_transitions import (CutTransitions, calls_hurt_problems, fit_cut, resolve_calls_help,
                                                        resolve_transition_mode)
from bayes_rmab.inference.vi import run_vi

# FitResult, FitWarning and load_fit live in `results`; here too, beside the `fit` that makes them
__all__ = ["fit", "FitResult", "FitWarning", "load_fit", "DEFAULT_TEMPERATURE"]

DEFAULT_TEMPERATURE = 0.1


def fit(
    data: RMABDataset | RMAB,
    trajectories: Trajectories | None = None,
    *,
    model: str | Path = "monotone",
    method: MAP | VI | NUTS | str = MAP(),
    temperature: float = DEFAULT_TEMPERATURE,
    kind: str | None = None,
    reward_scale: float = 1.0,
    model_options: dict | None = None,
    seed: int = 0,
    progress_bar: bool | None = None,
    shard_arms: bool | None = None,
    callback: Callable | None = None,
    transition_mode: str | CutTransitions | None = None,
    calls_help: bool | None = None,
    storage: Storage | None = None,
) -> FitResult:
    """Infer per-arm rewards from expert trajectories.

    Parameters
    ----------
    data : an `RMABDataset` (problem, trajectories, and the arm ids, state names, risk groups,
        features and true rewards it holds), or an `RMAB` followed by its `Trajectories` (J, H, N)
    model : built-in name (``"monotone"``, ``"hierarchical"``, ``"features"``, ``"unconstrained"``) or
        the path of a model file
    method : ``MAP(...)`` (the seed's DF-IRL, to convergence; ``MAP.seed()`` is the seed's 30 epochs
        of Adam), ``NUTS(...)`` or ``VI(...)`` (see `bayes_rmab.inference.methods`); ``"map"``, ``"nuts"``,
        ``"vi"`` stand for their defaults
    temperature : soft top-k temperature, reward units; fixing it fixes the reward scale
    kind : ``"exact_k"`` (the observed K-subset of every step) or ``"bernoulli"`` (seed's Eq. 7: each
        arm on its own); None (default): ``"exact_k"`` when every step of the trajectories names
        exactly K arms, as the experts of a programme do, else ``"bernoulli"``
    reward_scale : prior scale of reward differences
    model_options : model-specific options (hashable values), e.g. ``{"increment_prior": "lognormal"}``
    seed : every random choice (initialisation, sampling, draws) follows from it
    progress_bar : a bar on stderr while optimising or sampling; None (default): a bar when stderr is a
        terminal, else a line every minute or so (percent done, elapsed, time left:
        `bayes_rmab.inference.heartbeat`); False: nothing
    shard_arms : MAP and VI: split the arm axis of the data and of the per-arm parameters over the
        devices (`bayes_rmab.inference.sharding`); None (default) does so whenever more than one device is
        present, False never.  NUTS instead runs its chains in parallel, one per device.  With several
        processes (`jax.distributed.initialize`, called by each before anything else touches JAX) the
        devices are every process's, and every process gets the whole posterior back
        (``examples/two_processes.py``).
    callback : MAP and VI: a jittable function of the reward table (N, M) returning a dict of name ->
        array, evaluated inside the compiled loop at the start and after every step (VI: at the
        guide's median); its values go to ``fit_history`` along ``epoch_with_start``.  Give a
        ``jax.tree_util.Partial`` to pass arrays as arguments (then a second fit with same-shaped
        arrays reuses the compiled loop), e.g. `bayes_rmab.core.metrics.soft_k_l2_callback`.
    transition_mode : how to treat transitions estimated from call logs (`bayes_rmab.inference.uncertain_transitions`,
        `bayes_rmab.core.transition_priors`): ``"hierarchical"`` (rewards and transitions inferred
        together, each arm's rows pooled toward its risk group's, the group rows and the pooling
        latent, the logs' counts their likelihood), ``"joint"`` (empirical Bayes: each row with the
        logs' Dirichlet posterior as its prior, the group rows taken as known), ``"cut"`` or
        ``CutTransitions(imputations=D)`` (a reward posterior per draw of the transitions from the logs
        alone, pooled), ``"fixed"`` (taken as known).  None (default): ``"hierarchical"`` when the
        dataset records the logs' counts (as ``bayes-rmab ingest`` writes), else ``"fixed"``.
    calls_help : the structural prior that a call never lowers the chance of moving to a more engaged
        state (``"hierarchical"`` and ``"joint"``); None (default): on whenever the transitions are
        inferred from call logs.  When the logs say otherwise beyond chance, the fit reports a
        ``calls_hurt`` problem (`bayes_rmab.inference.uncertain_transitions.calls_hurt_problems`).
    storage : what the posterior keeps (`bayes_rmab.inference.storage.Storage`); None (default): every
        site and draw of a small cohort, and for a large one the rewards and transitions at a bounded
        number of draws, the pointwise log-likelihood only up to 10,000 beneficiaries; what was left out is
        said in ``idata.posterior.attrs["bayes_rmab_storage"]`` and by ``summary()``.

    A fit that would hold more memory than the machine has available is refused before it starts:
    `bayes_rmab.inference.memory.MemoryRefusal` (a ValueError) names the numbers and what would fit.
    """
    method = as_method(method)
    progress_bar = progress_mode(progress_bar)
    dataset = _dataset(data, trajectories)
    mode = resolve_transition_mode(transition_mode, dataset)
    calls_help = resolve_calls_help(calls_help, mode)
    if isinstance(mode, CutTransitions):
        if callback is not None:
            raise ValueError("callback does not apply with transition_mode='cut' (one fit per imputation)")
        settings_ = dict(model=model, method=method, temperature=temperature, kind=kind, reward_scale=reward_scale,
                         model_options=model_options, progress_bar=progress_bar, shard_arms=shard_arms,
                         storage=storage)
        return _fit_cut(dataset, mode, seed, settings_)
    if not temperature > 0:
        raise ValueError(f"temperature must be positive; got {temperature!r}")
    if callback is not None and isinstance(method, NUTS):
        raise ValueError("callback applies to MAP and VI (it is evaluated after every optimisation step); NUTS has none")
    spec = load_model(model)
    problem = dataset.problem
    data = expert_data(problem, dataset.trajectories, transition_prior=prior_for_mode(mode, dataset, calls_help=calls_help))
    kind = resolve_kind(kind, data)
    group_codes, group_names = encode_groups(dataset.risk_groups, problem.n_arms)
    context = ModelContext(
        temperature=float(temperature),
        kind=kind,
        reward_scale=float(reward_scale),
        groups=group_codes,
        n_groups=len(group_names) if group_names is not None else 0,
        features=dataset.features,  # (N, F) float64, checked by RMABDataset
        options=model_options,
    )
    mesh = _mesh(problem.n_arms, method, shard_arms)
    key = jax.random.key(seed)
    storage = as_storage(storage)
    shapes = site_shapes(spec.model, data, context)
    run_method = _drawn_as_stored(method, shapes, problem.n_arms, storage)
    need, dropped = _check_memory(run_method, shapes, data, problem, kind, storage)
    history, sample_stats = None, None
    if isinstance(method, NUTS):
        samples, sample_stats = run_nuts(spec, data, context, key, method, progress_bar=progress_bar)
    elif isinstance(method, MAP):
        samples, history = run_map(spec, data, context, key, run_method, progress_bar=progress_bar,
                                   callback=as_callback(callback), mesh=mesh)
    else:  # VI says, after its first chunk of steps, how long the rest will take (`bayes_rmab.inference.estimate`)
        samples, history = run_vi(spec, data, context, key, run_method, progress_bar=progress_bar,
                                  callback=as_callback(callback), mesh=mesh, later_bytes=need.total, dropped=dropped)
    chains, n_draws = next(iter(samples.values())).shape[:2]
    if isinstance(method, VI):  # the draws VI did not make count as thinned
        n_draws = method.num_samples
    plan = storage_plan(shapes, chains=chains, n_draws=n_draws, n_arms=problem.n_arms, storage=storage,
                        sampled=isinstance(method, VI))
    convert = functools.partial(to_inference_data, spec, data, context, samples, sample_stats=sample_stats,
                                history=history, dataset=dataset, group_names=group_names, key=key)
    # NUTS's diagnostics read every site at every draw, before the thinning (VI's and MAP's read the loss curve)
    diagnose_before_thinning = isinstance(method, NUTS) and bool(plan.thinned or plan.dropped)
    if diagnose_before_thinning:
        every = plan._replace(draws=np.arange(n_draws), dropped=(), pointwise=False, predictive=False)
        problems = diagnose(convert(plan=every), method.name, skip=spec.unidentified)
    idata = convert(plan=plan)
    if not diagnose_before_thinning:
        problems = diagnose(idata, method.name, skip=spec.unidentified)
    if calls_help:
        problems += calls_hurt_problems(dataset)
    messages, codes = problems_to_json(problems)
    attributes = dict(
        bayes_rmab_method=method.name,
        bayes_rmab_method_settings=json.dumps(settings(method)),
        bayes_rmab_model=spec.name,
        bayes_rmab_model_source=spec.source,
        bayes_rmab_problems=messages,
        bayes_rmab_problem_codes=codes,
        bayes_rmab_transitions=mode,
        bayes_rmab_calls_help=int(calls_help),
        temperature=float(temperature),
        kind=kind,
        reward_scale=float(reward_scale),
        seed=int(seed),
        budget=problem.budget,
        discount=problem.discount,
        bayes_rmab_storage=json.dumps(list(plan.notes)),
    )
    idata.posterior.attrs.update(attributes)
    for problem_text in problems:
        warnings.warn(problem_text, FitWarning, stacklevel=2)
    return FitResult(idata, method.name, spec.name, problems)


def _dataset(data, trajectories) -> RMABDataset:
    """The data as an `RMABDataset` (a problem and trajectories become a bare one)."""
    if isinstance(data, RMABDataset):
        if trajectories is not None:
            raise ValueError("fit(dataset) takes its trajectories from the dataset; pass them only with an RMAB")
        return data
    if not isinstance(data, RMAB):
        raise TypeError(f"fit needs an RMABDataset, or an RMAB and its Trajectories; got {type(data).__name__}")
    if trajectories is None:
        raise ValueError("fit needs expert trajectories (fit(problem, trajectories), or an RMABDataset holding them)")
    return RMABDataset(data, trajectories)


def _fit_cut(dataset, mode: CutTransitions, seed, settings_) -> FitResult:
    """The cut posterior: a fixed-transition fit per imputation (`uncertain_transitions.fit_cut`), pooled."""

    def fit_fixed(imputed, imputation_seed):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FitWarning)  # reported once, pooled, below
            return fit(imputed, seed=imputation_seed, transition_mode="fixed", **settings_)

    idata, results = fit_cut(fit_fixed, dataset, mode, seed=seed)
    problems = [problem.with_message(f"imputation {d + 1} of {mode.imputations}: {problem}")
                for d, result in enumerate(results) for problem in result.problems]
    idata.constant_data["transitions"] = (("arm", "state", "action", "next_state"), dataset.problem.transitions.copy())
    first = idata.posterior.attrs
    messages, codes = problems_to_json(problems)
    first.update(bayes_rmab_problems=messages, bayes_rmab_problem_codes=codes, bayes_rmab_transitions="cut",
                 seed=int(seed))
    for problem_text in problems:
        warnings.warn(problem_text, FitWarning, stacklevel=3)
    return FitResult(idata, first["bayes_rmab_method"], first["bayes_rmab_model"], problems)


def _check_memory(method, shapes, data, problem, kind, storage):
    """Refuse, before it starts, a fit that would hold more than the machine has (`bayes_rmab.inference.memory`);
    else (the estimate, `~bayes_rmab.inference.memory.MemoryEstimate`; the sites the posterior will leave out)."""
    chains = method.num_chains if isinstance(method, NUTS) else 1
    draws = 1 if isinstance(method, MAP) else method.num_samples
    plan = storage_plan(shapes, chains=chains, n_draws=draws, n_arms=problem.n_arms, storage=storage,
                        sampled=isinstance(method, VI))
    itemsize = jax.numpy.zeros(()).dtype.itemsize  # 8 with jax_enable_x64
    need = estimate_memory(shapes, chains=chains, draws=draws, data_shape=tuple(data.shape), pointwise=plan.pointwise,
                           predictive=plan.predictive, nuts=isinstance(method, NUTS), kind=kind, itemsize=itemsize)
    check_memory(need, method=method.name, chains=chains, draws=draws, available=memory.available_memory())
    return need, plan.dropped


def _drawn_as_stored(method, shapes, n_arms, storage):
    """VI with no more draws than the posterior will keep (they are independent: fewer draws is
    thinning); other methods as they are."""
    if not isinstance(method, VI):
        return method
    draws = vi_draws(shapes, n_arms=n_arms, requested=method.num_samples, storage=storage)
    return method if draws == method.num_samples else dataclasses.replace(method, num_samples=draws)


def _mesh(n_arms, method, shard_arms):
    """The arm mesh MAP and VI run on, or None (one device, NUTS, or sharding switched off)."""
    nuts = isinstance(method, NUTS)
    if shard_arms is False or (nuts and shard_arms is None):
        return None
    if nuts:
        raise ValueError("shard_arms=True applies to MAP and VI; NUTS runs its chains in parallel across devices instead")
    mesh = arm_mesh(n_arms)
    if shard_arms and mesh is None and jax.device_count() > 1:
        raise ValueError(f"shard_arms=True, but no device count from 2 to {jax.device_count()} divides N={n_arms} arms")
    if mesh is not None and jax.process_count() > 1:
        # a process with none of the mesh's devices could neither run the fit nor read its result
        spanned = {device.process_index for device in mesh.devices.flat}
        if len(spanned) < jax.process_count():
            raise ValueError(
                f"N={n_arms} arms split over the {mesh.devices.size} devices that divide it leave out "
                f"{jax.process_count() - len(spanned)} of the {jax.process_count()} processes; choose N divisible by "
                f"more devices ({jax.device_count()} in all), or shard_arms=False (each process fits alone)")
    return mesh
