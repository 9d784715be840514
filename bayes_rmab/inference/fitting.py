"""``fit``: from expert trajectories to an ArviZ posterior over rewards, by MAP (DF-IRL), NUTS or VI.

The three methods share one model program (see `bayes_rmab.inference.modelling`) and one output: a
`FitResult` whose ``idata`` is an ``arviz.InferenceData`` laid out as ArviZ expects (named dims and
coords; free quantities in the posterior; the pointwise log-likelihood per decision, for ``az.loo``;
simulated expert actions as the posterior predictive, for ``az.plot_ppc``; see `FitResult`).  How
to infer is a settings object (`bayes_rmab.inference.methods`: ``MAP()``, ``VI()``, ``NUTS()``); MAP runs
the DF-IRL kernel of `bayes_rmab.inference.dfirl` to convergence.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import sys
import warnings
from functools import partial
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.infer
import xarray as xr
from numpyro.infer import MCMC, SVI, Trace_ELBO, init_to_median, init_to_value
from numpyro.infer.autoguide import AutoLowRankMultivariateNormal, AutoNormal
from numpyro.infer.util import initialize_model
from numpyro.infer.util import log_likelihood as numpyro_log_likelihood
from numpyro.util import is_prng_key

from bayes_rmab.inference._arviz import az
from bayes_rmab.core.data import RMABDataset
from bayes_rmab.inference.guides import AutoArmBlockNormal
from bayes_rmab.inference.dfirl import RUNNING, STOP_REASONS, dfirl_init, dfirl_latents, dfirl_rewards, dfirl_step
from bayes_rmab.inference.diagnostics import Problem, problems_from_json, problems_to_json
from bayes_rmab.core.files import atomic_path
from bayes_rmab.core.likelihood import ExpertData, arm_indices, expert_data, index_scores, with_transitions
from bayes_rmab.core.simulate import sample_k_subset
from bayes_rmab.core.topk import k_subset_log_prob, soft_topk, topk_threshold
from bayes_rmab.inference.methods import MAP, NUTS, VI, as_method, settings
from bayes_rmab.inference.modelling import ModelContext, ModelSpec, encode_groups, load_model
from bayes_rmab.core.problem import RMAB, Trajectories
from bayes_rmab.inference.sharding import arm_mesh, shard_expert_data, shard_leading_arms
from bayes_rmab.inference.uncertain_transitions import CutTransitions, fit_cut, resolve_transitions

__all__ = ["fit", "FitResult", "FitWarning", "METHODS", "diagnose", "load_fit"]

METHODS = ("map", "nuts", "vi")
DEFAULT_TEMPERATURE = 0.1


class FitWarning(UserWarning):
    """A fit whose numbers should not be trusted as they stand."""


@dataclasses.dataclass
class FitResult:
    """The outcome of `fit`.

    Attributes
    ----------
    idata : arviz.InferenceData
        Laid out as ArviZ expects (see the README's "Working with ArviZ"):

        ``posterior``
            the model's sites and ``rewards`` (chain, draw, arm, reward_state): the rewards of every
            state but the anchored first one (use `reward_table` for the whole table); with uncertain
            transitions, ``transitions`` (arm, state, action, next_state)
        ``log_likelihood``
            ``actions``: the pointwise log-likelihood of every decision (trajectory, time, arm), or of
            every step (trajectory, time) under ``kind="exact_k"`` or when the former would pass
            2**23 values; its ``pointwise`` attribute says which, so ``az.loo`` and ``az.waic`` work
        ``posterior_predictive``
            ``actions`` (chain, draw, trajectory, time, arm): expert actions simulated at the observed
            states, at up to 100 evenly spaced posterior draws (``draw`` names them), for ``az.plot_ppc``
        ``observed_data``
            ``actions``; ``constant_data``: ``states``, ``transitions``, ``anchored_rewards`` (the
            fixed state-0 reward) and ``true_rewards`` when known
        ``sample_stats``, ``fit_history``
            NUTS statistics; MAP: loss and gradient norm per epoch, why it stopped in its attrs; VI:
            loss per step; both: the callback's values at the start and after every step

        ``time`` is the logged week when the trajectories are the call logs' own weeks (one
        trajectory; several: a ``week`` (trajectory, time) coordinate), else the step 0..H-1.
    method, model : str
        ``"map"``, ``"nuts"`` or ``"vi"``, and the model's name.
    problems : list of Problem
        Reasons not to trust this fit; empty when the diagnostics are clean.  Each is the plain
        sentence (a ``str``) with a ``code`` and the ``quantity`` it concerns
        (`bayes_rmab.inference.diagnostics.Problem`).
    """

    idata: Any
    method: str
    model: str
    problems: list[Problem]

    def rewards(self, statistic: str = "mean") -> np.ndarray:
        """Posterior ``"mean"`` or ``"median"`` of the reward table, (N, M)."""
        table = self.reward_table()
        reduce = {"mean": table.mean, "median": table.median}[statistic]
        return np.asarray(reduce(dim=("chain", "draw")))

    def reward_draws(self) -> np.ndarray:
        """All posterior draws of the reward table, (draws, N, M)."""
        return np.asarray(self.reward_table().stack(sample=("chain", "draw")).transpose("sample", ...))

    def reward_table(self):
        """The whole reward table of every draw, anchored state included: an ``xarray.DataArray``
        (chain, draw, arm, state).  The posterior itself holds only the rewards of the other states
        (``rewards`` over ``reward_state``); the anchored one is ``constant_data["anchored_rewards"]``."""
        return _reward_table(self.idata)

    def transition_draws(self) -> np.ndarray | None:
        """The transitions of every draw, (draws, N, M, 2, M), in the order of `reward_draws`; None
        when the fit took the transitions as known."""
        if "transitions" not in self.idata.posterior:
            return None
        return np.asarray(self.idata.posterior["transitions"].stack(sample=("chain", "draw")).transpose("sample", ...))

    @property
    def transitions(self) -> str:
        """How the fit treated the transitions: ``"fixed"``, ``"joint"`` or ``"cut"``."""
        return str(self.idata.posterior.attrs.get("bayes_rmab_transitions", "fixed"))

    def summary(self, var_names=("rewards",), **kwargs):
        """ArviZ summary table of ``var_names`` and of every parameter a diagnostic flagged.

        Identified quantities only (the posterior holds no anchored reward).  The interval is the
        report's 90% equal-tailed one (columns ``eti_5%`` and ``eti_95%``: the 5% and 95% posterior
        quantiles), in place of ArviZ's 94% HDI unless ``hdi_prob`` is passed.  A flagged parameter
        outside ``var_names`` (``Problem.quantity``, e.g. ``group_spread[high]``) adds its own row, so
        the table shows what the diagnostics complain about.  One chain (VI): no ``r_hat``; MAP (one
        draw): the ``mean`` column only, the point itself.
        """
        posterior = _identified(self.idata.posterior)
        flagged = [p.quantity for p in self.problems if getattr(p, "quantity", None)]
        extra = [name for name in dict.fromkeys(q.split("[")[0] for q in flagged)
                 if name in posterior.data_vars and name not in var_names]
        data = xr.Dataset({name: posterior[name] for name in (*var_names, *extra)})
        point = posterior.sizes["chain"] * posterior.sizes["draw"] == 1
        if point:  # MAP: the point itself; a spread or an interval of one draw means nothing
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                table = az.summary(data, kind="stats", **kwargs)[["mean"]]
        else:
            kind = kwargs.pop("kind", "all")
            equal_tailed = "hdi_prob" not in kwargs and "stat_funcs" not in kwargs
            if equal_tailed:
                kwargs.update(stat_funcs={"eti_5%": partial(np.quantile, q=0.05),
                                          "eti_95%": partial(np.quantile, q=0.95)}, extend=True)
            one_chain = posterior.sizes["chain"] == 1
            with _quiet_shape_checks(one_chain):
                table = az.summary(data, kind=kind, **kwargs)
            if one_chain and "r_hat" in table.columns:
                table = table.drop(columns="r_hat")
            if equal_tailed:
                columns = [c for c in table.columns if not c.startswith("hdi_") and not c.startswith("eti_")]
                at = columns.index("sd") + 1 if "sd" in columns else len(columns)
                table = table[columns[:at] + ["eti_5%", "eti_95%"] + columns[at:]]

        def shown(label):  # of an extra variable, only the flagged elements (a per-arm site would swamp the rewards)
            name = label.split("[")[0]
            return name not in extra or label in flagged or name in flagged

        return table[[shown(label) for label in table.index]]

    def save(self, path: str | Path, *, overwrite: bool = False) -> Path:
        """Write the InferenceData to NetCDF, atomically; refuses to overwrite unless asked."""
        with atomic_path(path, overwrite=overwrite) as temporary:
            self.idata.to_netcdf(str(temporary), engine="h5netcdf")
        return Path(path)

    def __str__(self) -> str:
        posterior = self.idata.posterior
        lines = [
            f"bayes-rmab fit: model={self.model!r}, method={self.method!r}, "
            f"{posterior.sizes['chain']} chain(s) x {posterior.sizes['draw']} draw(s), "
            f"N={posterior.sizes['arm']} arms, M={posterior.sizes['state']} states",
        ]
        lines += [f"  warning: {problem}" for problem in self.problems] or ["  diagnostics: no problems found"]
        return "\n".join(lines)


def _reward_table(idata):
    """The reward table of every draw of a bayes-rmab posterior, (chain, draw, arm, state), with the
    anchored state's constant put back (also reads files written before the posterior dropped it)."""
    posterior = idata.posterior
    rewards = posterior["rewards"]
    if "reward_state" not in rewards.dims:
        return rewards
    states = posterior["state"].values if "state" in posterior.coords else np.arange(rewards.sizes["reward_state"] + 1)
    values = rewards.transpose("chain", "draw", "arm", "reward_state").values
    if values.shape[-1] < len(states):  # anchored: state 0 is zero in every draw
        values = np.concatenate([np.zeros(values.shape[:-1] + (1,), values.dtype), values], axis=-1)
    return xr.DataArray(values, dims=("chain", "draw", "arm", "state"),
                        coords={"chain": rewards["chain"].values, "draw": rewards["draw"].values,
                                "arm": rewards["arm"].values, "state": states}, name="rewards")


def _identified(posterior):
    """The posterior without an anchored reward column: as stored, or, in a file written before the
    posterior dropped it (``rewards`` over ``state``), with a state-0 column that is zero in every
    draw removed."""
    rewards = posterior.get("rewards")
    if rewards is None or "state" not in rewards.dims or not bool((rewards.isel(state=0) == 0).all()):
        return posterior
    return posterior.assign(rewards=rewards.isel(state=slice(1, None)))


@contextlib.contextmanager
def _quiet_shape_checks(enabled: bool = True):
    """Silence ArviZ's "Shape validation failed" log lines (one per variable: the R-hat of one chain).
    ArviZ logs through its own ``Logger("arviz")``, not one from `logging.getLogger`."""
    import logging

    logger = getattr(az, "_log", None) or logging.getLogger("arviz")
    if not enabled:
        yield
        return
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def load_fit(path: str | Path) -> FitResult:
    """Read a `FitResult` written by `FitResult.save`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no fit file at '{path}'")
    idata = az.from_netcdf(str(path), engine="h5netcdf")
    attrs = idata.posterior.attrs
    if "bayes_rmab_method" not in attrs:
        raise ValueError(f"'{path}' is an InferenceData file but not one written by bayes-rmab (no bayes_rmab_method)")
    problems = problems_from_json(attrs["bayes_rmab_problems"], attrs.get("bayes_rmab_problem_codes"))
    return FitResult(idata, attrs["bayes_rmab_method"], attrs["bayes_rmab_model"], problems)


def fit(
    data: RMABDataset | RMAB,
    trajectories: Trajectories | None = None,
    *,
    model: str | Path = "monotone",
    method: MAP | VI | NUTS | str = MAP(),
    temperature: float = DEFAULT_TEMPERATURE,
    kind: str = "bernoulli",
    reward_scale: float = 1.0,
    model_options: dict | None = None,
    seed: int = 0,
    progress_bar: bool | None = None,
    shard_arms: bool | None = None,
    callback: Callable | None = None,
    transitions: str | CutTransitions | None = None,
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
    kind : ``"bernoulli"`` (seed's Eq. 7) or ``"exact_k"``
    reward_scale : prior scale of reward differences
    model_options : model-specific options (hashable values), e.g. ``{"increment_prior": "lognormal"}``
    seed : every random choice (initialisation, sampling, draws) follows from it
    progress_bar : a bar on stderr while optimising or sampling; None (default): only when stderr is a
        terminal (a redirected stderr gets no bar)
    shard_arms : MAP and VI: split the arm axis of the data and of the per-arm parameters over the
        devices (`bayes_rmab.inference.sharding`); None (default) does so whenever more than one device is
        present, False never.  NUTS instead runs its chains in parallel, one per device.
    callback : MAP and VI: a jittable function of the reward table (N, M) returning a dict of name ->
        array, evaluated inside the compiled loop at the start and after every step (VI: at the
        guide's median); its values go to ``fit_history`` along ``epoch_with_start``.  Give a
        ``jax.tree_util.Partial`` to pass arrays as arguments (then a second fit with same-shaped
        arrays reuses the compiled loop), e.g. `bayes_rmab.core.metrics.soft_k_l2_callback`.
    transitions : how to treat transitions estimated from call logs (`bayes_rmab.inference.uncertain_transitions`):
        ``"joint"`` (rewards and transitions inferred together, each row with the logs' Dirichlet
        posterior as its prior), ``"cut"`` or ``CutTransitions(imputations=D)`` (a reward posterior
        per draw of the transitions from the logs alone, pooled), ``"fixed"`` (taken as known).
        None (default): ``"joint"`` when the dataset records the logs' Dirichlet posterior
        (``transition_concentration``, as ``bayes-rmab ingest`` writes), else ``"fixed"``.
    """
    method = as_method(method)
    if progress_bar is None:
        progress_bar = sys.stderr.isatty()
    dataset = _dataset(data, trajectories)
    mode = resolve_transitions(transitions, dataset)
    if isinstance(mode, CutTransitions):
        if callback is not None:
            raise ValueError("callback does not apply with transitions='cut' (one fit per imputation)")
        settings_ = dict(model=model, method=method, temperature=temperature, kind=kind, reward_scale=reward_scale,
                         model_options=model_options, progress_bar=progress_bar, shard_arms=shard_arms)
        return _fit_cut(dataset, mode, seed, settings_)
    if not temperature > 0:
        raise ValueError(f"temperature must be positive; got {temperature!r}")
    if callback is not None and isinstance(method, NUTS):
        raise ValueError("callback applies to MAP and VI (it is evaluated after every optimisation step); NUTS has none")
    spec = load_model(model)
    problem = dataset.problem
    expert = _expert_data(dataset, joint=mode == "joint")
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
    history, sample_stats = None, None
    callback = _as_partial(callback)
    if isinstance(method, NUTS):
        samples, sample_stats = _run_nuts(spec, expert, context, key, method, progress_bar)
    elif isinstance(method, MAP):
        samples, history = _run_map(spec, expert, context, key, method, progress_bar, callback, mesh)
    else:
        samples, history = _run_vi(spec, expert, context, key, method, progress_bar, callback, mesh)
    coords = _coords(dataset, group_names)
    idata = _inference_data(spec, expert, context, samples, sample_stats, history, coords, dataset, key)
    problems = diagnose(idata, method.name, skip=spec.unidentified)
    messages, codes = problems_to_json(problems)
    attributes = dict(
        bayes_rmab_method=method.name,
        bayes_rmab_method_settings=json.dumps(settings(method)),
        bayes_rmab_model=spec.name,
        bayes_rmab_model_source=spec.source,
        bayes_rmab_problems=messages,
        bayes_rmab_problem_codes=codes,
        bayes_rmab_transitions=mode,
        temperature=float(temperature),
        kind=kind,
        reward_scale=float(reward_scale),
        seed=int(seed),
        budget=problem.budget,
        discount=problem.discount,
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


def _expert_data(dataset: RMABDataset, *, joint: bool) -> ExpertData:
    """The one place `fit` packs what the likelihood needs from the dataset (with the logs'
    Dirichlet posterior of the transitions when they are inferred jointly)."""
    prior = dataset.transition_concentration if joint else None
    return expert_data(dataset.problem, dataset.trajectories, transition_prior=prior)


def _fit_cut(dataset, mode: CutTransitions, seed, settings_) -> FitResult:
    """The cut posterior: a fixed-transition fit per imputation (`uncertain_transitions.fit_cut`), pooled."""

    def fit_fixed(imputed, imputation_seed):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FitWarning)  # reported once, pooled, below
            return fit(imputed, seed=imputation_seed, transitions="fixed", **settings_)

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


def _as_partial(callback):
    """A callback as a pytree (an argument of the compiled loops), or None: a plain function becomes a
    `jax.tree_util.Partial` without arrays; a callable pytree (a Partial, a registered dataclass) stays."""
    if callback is None:
        return None
    if not callable(callback):
        raise TypeError(f"callback must be a function of the reward table (N, M); got {type(callback).__name__}")
    if jax.tree_util.treedef_is_leaf(jax.tree_util.tree_structure(callback)):
        return jax.tree_util.Partial(callback)
    return callback


def _callback_values(callback, rewards) -> dict:
    if callback is None:
        return {}
    values = callback(rewards)
    return dict(values) if isinstance(values, dict) else {"callback": values}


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
    return mesh


def _place(spec, data, context, mesh):
    """Data, context and MAP/VI start on the arm mesh (unchanged without one)."""
    init_values = spec.init_values(data, context) if spec.init_values is not None else None
    if data.transition_prior is not None:
        # uncertain transitions start at the logs' posterior means (the mode in the sampled coordinates)
        mean = data.transition_prior / jnp.sum(data.transition_prior, axis=-1, keepdims=True)
        start = numpyro.distributions.biject_to(numpyro.distributions.constraints.simplex).inv(mean)
        init_values = {**(init_values or {}), "transitions_unconstrained": start}
    n_arms = data.shape[-1]
    return shard_expert_data(data, mesh), *shard_leading_arms((context, init_values), mesh, n_arms)


# --- MAP: the DF-IRL kernel in compiled chunks ----------------------------------------------------------
# Chunks of equal length whatever the stopping point (a stopped state stays put), so one compilation
# serves every fit of same-shaped data; between chunks Python checks the stop and moves the bar.
_MAP_CHUNK = 10


def _run_map(spec: ModelSpec, data, context, key, method: MAP, progress_bar, callback, mesh):
    data, context, init_values = _place(spec, data, context, mesh)
    state = dfirl_init(data, context, model=spec.model, method=method, init_values=init_values, key=key)
    state = shard_leading_arms(state, mesh, data.shape[-1])
    tracked = [_map_track(state, data, context, callback, model=spec.model)]
    infos, steps = [], []
    chunk = min(_MAP_CHUNK, method.max_epochs)
    with _progress(method.max_epochs, progress_bar, "map") as bar:
        while True:
            state, (info, values, step) = _map_advance(state, data, context, callback, model=spec.model,
                                                       method=method, length=chunk)
            infos.append(info)
            tracked.append(values)
            steps.append(np.asarray(step))
            bar.update(int(state.step) - bar.n)
            if int(state.stop) != RUNNING:
                break
    stop, updates = int(state.stop), int(state.step)
    # one epoch per update, and the evaluation at the final point when a rule stopped it there
    epochs = updates + (STOP_REASONS[stop] != "max_epochs")
    loss = np.concatenate([np.asarray(i.loss) for i in infos])[:epochs]
    gradient = np.concatenate([np.asarray(i.gradient_norm) for i in infos])[:epochs]
    history = {"loss": loss, "gradient_norm": gradient,
               "attrs": _map_attrs(method, STOP_REASONS[stop], updates, gradient)}
    if callback is not None:
        # the values at the start, then after each update (a stopped step repeats them: dropped)
        updated = np.diff(np.concatenate(steps), prepend=0) > 0
        history["tracked"] = {
            name: np.concatenate([np.asarray(start)[None]] + [np.asarray(v[name]) for v in tracked[1:]])[
                np.concatenate([[True], updated])]
            for name, start in tracked[0].items()
        }
    latents = dfirl_latents(state, data, context, model=spec.model)
    return {name: np.asarray(value)[None, None] for name, value in latents.items()}, history


def _map_attrs(method: MAP, stop, updates, gradient):
    attrs = dict(stop=stop, updates=updates, max_epochs=method.max_epochs, optimizer=str(settings(method)["optimizer"]),
                 warmup_epochs=method.warmup)
    attrs.update({name: getattr(method, name) for name in ("tolerance", "loss_tolerance", "learning_rate")
                  if getattr(method, name) is not None})
    if gradient.size:
        attrs["final_gradient_norm"] = float(gradient[-1])
    return attrs


@partial(jax.jit, static_argnames="model")
def _map_track(state, data, context, callback, *, model):
    return _callback_values(callback, dfirl_rewards(state, data, context, model=model))


@partial(jax.jit, static_argnames=("model", "method", "length"))
def _map_advance(state, data, context, callback, *, model, method, length):
    def body(state, _):
        state, info = dfirl_step(state, data, context, model=model, method=method)
        values = _callback_values(callback, dfirl_rewards(state, data, context, model=model))
        return state, (info, values, state.step)

    return jax.lax.scan(body, state, None, length=length)


# --- VI: NumPyro's SVI with a Gaussian guide ------------------------------------------------------------
# The SVI programs are module-level jitted functions of (state, data, context): a second fit with data
# of the same shapes reuses the compiled program.  Guides are rebuilt inside each trace (so no tracer
# outlives it); ``svi.init`` there only sets up the guide's sites, the state comes from the caller.
_VI_CHUNK = 250
_GUIDE_CLASSES = {"normal": AutoNormal, "lowrank": AutoLowRankMultivariateNormal, "arm_blocks": AutoArmBlockNormal}


def _run_vi(spec: ModelSpec, data, context, key, method: VI, progress_bar, callback, mesh):
    data, context, init_values = _place(spec, data, context, mesh)
    init_key, sample_key = jax.random.split(key)
    static = dict(model=spec.model, method=method, arm_sites=_arm_sites(spec, data))
    state, start = _vi_start(init_key, data, context, init_values, callback, **static)
    state = shard_leading_arms(state, mesh, data.shape[-1])
    losses, tracked = [], [{name: np.asarray(value)[None] for name, value in start.items()}]
    chunk = min(method.num_steps, _VI_CHUNK)  # equal chunks: one compilation, a moving bar
    with _progress(method.num_steps, progress_bar, "vi") as bar:
        for done in range(0, method.num_steps, chunk):
            size = min(chunk, method.num_steps - done)
            state, (chunk_losses, values) = _vi_advance(state, data, context, callback, length=size, **static)
            losses.append(np.asarray(chunk_losses))
            tracked.append({name: np.asarray(value) for name, value in values.items()})
            bar.update(size)
    samples = _vi_samples(sample_key, state, data, context, **static)
    samples = {name: np.asarray(value)[None] for name, value in samples.items()}
    history = {"loss": np.concatenate(losses), "attrs": dict(num_steps=method.num_steps, guide=method.guide)}
    if callback is not None:
        history["tracked"] = {name: np.concatenate([t[name] for t in tracked]) for name in start}
    return samples, history


def _vi_svi(model, method: VI, data, arm_sites, init_values=None):
    init = init_to_value(values=init_values) if init_values is not None else init_to_median
    if method.guide == "arm_blocks":
        guide = AutoArmBlockNormal(model, arm_sites=arm_sites, n_arms=data.shape[-1], init_loc_fn=init)
    else:
        guide = _GUIDE_CLASSES[method.guide](model, init_loc_fn=init)
    return SVI(model, guide, _adam(method.learning_rate, 0.9), Trace_ELBO()), guide


@functools.lru_cache(maxsize=None)
def _adam(learning_rate: float, momentum: float):
    return numpyro.optim.Adam(learning_rate, b1=momentum)


def _arm_sites(spec: ModelSpec, data) -> tuple:
    """The latent sites whose leading axis is the arm axis: from the model's ``DIMS``, and the
    uncertain transitions (the blocks of ``VI(guide="arm_blocks")``)."""
    sites = tuple(name for name, names in spec.dims.items() if names and names[0] == "arm")
    return sites + (("transitions_unconstrained",) if data.transition_prior is not None else ())


def _rewards_of(model, guide, params, data, context):
    latent = guide.median(params)
    trace = numpyro.handlers.trace(numpyro.handlers.substitute(numpyro.handlers.seed(model, 0), data=latent))
    return trace.get_trace(data, context)["rewards"]["value"]


@partial(jax.jit, static_argnames=("model", "method", "arm_sites"))
def _vi_start(key, data, context, init_values, callback, *, model, method, arm_sites):
    svi, guide = _vi_svi(model, method, data, arm_sites, init_values)
    state = svi.init(key, data, context)
    return state, _callback_values(callback, _rewards_of(model, guide, svi.get_params(state), data, context))


def _vi_with_sites(model, method, arm_sites, data, context):
    """An SVI whose guide knows its sites (``svi.init``'s state is discarded: the caller holds the state)."""
    svi, guide = _vi_svi(model, method, data, arm_sites)
    svi.init(jax.random.key(0), data, context)
    return svi, guide


@partial(jax.jit, static_argnames=("model", "method", "arm_sites", "length"))
def _vi_advance(state, data, context, callback, *, model, method, arm_sites, length):
    svi, guide = _vi_with_sites(model, method, arm_sites, data, context)

    def body(state, _):
        state, loss = svi.update(state, data, context)
        rewards = _rewards_of(model, guide, svi.get_params(state), data, context) if callback is not None else None
        return state, (loss, _callback_values(callback, rewards))

    return jax.lax.scan(body, state, None, length=length)


@partial(jax.jit, static_argnames=("model", "method", "arm_sites"))
def _vi_samples(key, state, data, context, *, model, method, arm_sites):
    """``num_samples`` draws from the guide."""
    svi, guide = _vi_with_sites(model, method, arm_sites, data, context)
    return guide.sample_posterior(key, svi.get_params(state), sample_shape=(method.num_samples,))


# The pointwise log-likelihood is stored per decision (trajectory, step, arm) when it fits in this many
# values (float64: 64 MiB), else per step; the posterior predictive group holds at most this many draws,
# and at most this many simulated actions (int8) in all.
_POINTWISE_PER_ARM_VALUES = 2**23
_PREDICTIVE_DRAWS = 100
_PREDICTIVE_VALUES = 2**25
# (draw, J, H, N) intermediate values of one compiled batch of draws, at most
_EXTRAS_BATCH_VALUES = 2**22


def _posterior_extras(spec, data, context, samples, key):
    """Deterministic sites, the pointwise log-likelihood and simulated expert actions, compiled.

    samples: name -> (chain, draw, ...).  Returns (deterministic, log_likelihood, predictive, draws,
    level): the first two with the samples' leading axes; ``predictive`` holds ``actions`` (chain,
    selected draw, J, H, N) int8 at the posterior draws ``draws`` of each chain (evenly spaced);
    ``level`` says what one pointwise value is (``"decision"``, ``"step"`` or ``"site"``).
    """
    chains, n_draws = next(iter(samples.values())).shape[:2]
    flat = {name: jnp.asarray(value).reshape((chains * n_draws,) + value.shape[2:]) for name, value in samples.items()}
    j, h, n = data.shape
    per_arm = context.kind == "bernoulli" and chains * n_draws * j * h * n <= _POINTWISE_PER_ARM_VALUES
    batch = int(max(1, min(64, chains * n_draws, _EXTRAS_BATCH_VALUES // (j * h * n))))
    (sites, pointwise), factor = _extras(flat, data, context, model=spec.model, per_arm=per_arm, batch=batch)

    def unflatten(value, draws=n_draws):
        value = np.asarray(value)
        return value.reshape((chains, draws) + value.shape[1:])

    deterministic = {name: unflatten(value) for name, value in sites.items() if name not in samples}
    first = np.asarray(pointwise[0], np.float64).reshape(j, -1).sum(-1)
    # a model off the contract differs by far more than rounding: 1000 ulps of the data's precision
    tolerance = 1e3 * float(jnp.finfo(jnp.asarray(pointwise).dtype).eps)
    if factor is not None and np.allclose(first, np.asarray(factor, np.float64), rtol=tolerance, atol=tolerance):
        log_lik = {"actions": unflatten(pointwise)}
        level = "decision" if per_arm else "step"
    else:  # a model whose likelihood is not `expert_factor` at the fit's temperature and kind: numpyro's values
        log_lik = {name: unflatten(value) for name, value in numpyro_log_likelihood(spec.model, flat, data, context).items()
                   if name != "transitions_prior"}
        level = "site"
    per_chain = int(max(1, min(n_draws, _PREDICTIVE_DRAWS // chains, _PREDICTIVE_VALUES // (chains * j * h * n))))
    draws = np.unique(np.linspace(0, n_draws - 1, per_chain).round().astype(int))
    chosen = (np.arange(chains)[:, None] * n_draws + draws[None, :]).reshape(-1)
    table = {name: jnp.asarray(np.asarray(sites[name])[chosen]) for name in ("rewards", "transitions") if name in sites}
    keys = jax.random.split(jax.random.fold_in(key, 1), chosen.size)
    actions = _predicted_actions(table, keys, data, context, batch=int(min(batch, chosen.size)))
    return deterministic, log_lik, {"actions": unflatten(actions, draws.size)}, draws, level


@partial(jax.jit, static_argnames=("model", "per_arm", "batch"))
def _extras(flat, data, context, *, model, per_arm, batch):
    """Every draw's deterministic sites and pointwise log-likelihood (J, H, N) or (J, H), in batches
    of draws (memory stays O(batch x J x H x N)), and the model's own factor at the first draw."""

    def one(latent):
        trace = numpyro.handlers.trace(numpyro.handlers.substitute(numpyro.handlers.seed(model, 0), data=latent))
        sites = {name: site["value"] for name, site in trace.get_trace(data, context).items()
                 if site["type"] == "deterministic"}
        values = _pointwise_log_likelihood(sites["rewards"], _at_transitions(data, sites), context, per_arm=per_arm)
        return sites, values

    first = {name: value[0] for name, value in flat.items()}
    return jax.lax.map(one, flat, batch_size=batch), _model_factor(first, data, context, model=model)


def _model_factor(latent, data, context, *, model):
    """The model's own ``expert_actions`` factor (J,) at one draw, or None when it has none: the
    reference the pointwise values must sum to."""
    trace = numpyro.handlers.trace(numpyro.handlers.substitute(numpyro.handlers.seed(model, 0), data=latent))
    site = trace.get_trace(data, context).get("expert_actions")
    if site is None or site["type"] != "sample":
        return None
    return site["fn"].log_prob(site["value"])


def _at_transitions(data, sites):
    """The expert data at a draw's transitions when they are inferred, else unchanged."""
    if data.transition_prior is None or "transitions" not in sites:
        return data
    return with_transitions(data, sites["transitions"])


def _pointwise_log_likelihood(rewards, data, context, *, per_arm):
    """The likelihood of `expert_factor`, pointwise.  rewards: (N, M) -> (J, H, N) per decision
    (Bernoulli), or (J, H) per step (summed over arms; ``exact_k`` has no per-arm terms).

    The same terms as `bayes_rmab.core.likelihood.trajectory_log_likelihood` (probabilities clamped to
    [1e-10, 1 - 1e-10], ``-inf`` everywhere when an arm is not indexable), not summed; `fit` checks
    at one draw that they sum to the model's own factor.
    """
    indices = arm_indices(rewards, data)
    indexable = jnp.all(jnp.isfinite(indices))
    scores = index_scores(jnp.where(jnp.isfinite(indices), indices, 0), data.states)  # (J, H, N)
    temperature = jnp.asarray(context.temperature, scores.dtype)
    if context.kind == "exact_k":
        values = k_subset_log_prob(scores, data.actions, data.budget, temperature=temperature)
    elif data.budget == scores.shape[-1]:
        values = jnp.zeros(scores.shape, scores.dtype)
    else:
        bound = float(np.log((1 - 1e-10) / 1e-10))
        z = jnp.clip((scores - topk_threshold(scores, data.budget, temperature)[..., None]) / temperature, -bound, bound)
        values = jnp.where(data.actions > 0, jax.nn.log_sigmoid(z), jax.nn.log_sigmoid(-z))
    if values.ndim == 3 and not per_arm:
        values = jnp.sum(values, axis=-1)
    return jnp.where(indexable, values, -jnp.inf)


@partial(jax.jit, static_argnames="batch")
def _predicted_actions(table, keys, data, context, *, batch):
    """Expert actions simulated at the observed states (J, H, N) for each draw of ``table``, int8.

    Bernoulli: each arm pulled with its soft top-k probability; ``exact_k``: exactly K arms per step."""

    def one(inputs):
        sites, key = inputs
        at = _at_transitions(data, sites)
        scores = index_scores(arm_indices(sites["rewards"], at), data.states)
        temperature = jnp.asarray(context.temperature, scores.dtype)
        if context.kind == "exact_k":
            j, h, n = scores.shape
            step_keys = jax.random.split(key, j * h)
            logits = (scores / temperature).reshape(j * h, n)
            actions = jax.vmap(sample_k_subset, in_axes=(0, 0, None))(step_keys, logits, data.budget).reshape(j, h, n)
        else:
            actions = jax.random.bernoulli(key, soft_topk(scores, data.budget, temperature=temperature))
        return actions.astype(jnp.int8)

    return jax.lax.map(one, (table, keys), batch_size=batch)


def _run_nuts(spec, data, context, key, method: NUTS, progress_bar):
    chain_method = method.chain_method
    if chain_method is None:
        chain_method = "parallel" if jax.local_device_count() >= method.num_chains else "vectorized"
    # numpyro's progress-bar loop reuses the compiled sampler across runs; its loop without a bar is
    # recompiled on every run (seconds each, and the executables pile up over many fits), so the bar
    # always runs and is sent to the null device when not wanted
    mcmc = _mcmc(spec.model, dataclasses.replace(method, chain_method=chain_method), _signature(data, context))
    start = _nuts_start(key, data, context, model=spec.model, num_chains=method.num_chains)
    if not (np.isfinite(np.asarray(start.potential_energy)).all()
            and all(np.isfinite(np.asarray(g)).all() for g in jax.tree_util.tree_leaves(start.z_grad))):
        raise RuntimeError(f"NUTS found no starting point with a finite log density and gradient for model "
                           f"{spec.name!r} (100 tries from the prior median and near it); check the model and the data")
    fields = ("diverging", "num_steps", "accept_prob", "energy", "potential_energy", "adapt_state.step_size")
    with warnings.catch_warnings(), contextlib.ExitStack() as stack:
        warnings.filterwarnings("ignore", message="There are not enough devices", category=UserWarning)
        if not progress_bar:
            stack.enter_context(contextlib.redirect_stderr(stack.enter_context(open(os.devnull, "w"))))
        mcmc.run(key, data, context, extra_fields=fields, init_params=start)
    samples = {name: np.asarray(value) for name, value in mcmc.get_samples(group_by_chain=True).items()}
    extra = mcmc.get_extra_fields(group_by_chain=True)
    sample_stats = {
        "diverging": np.asarray(extra["diverging"]),
        "n_steps": np.asarray(extra["num_steps"]),
        "acceptance_rate": np.asarray(extra["accept_prob"]),
        "energy": np.asarray(extra["energy"]),
        "lp": -np.asarray(extra["potential_energy"]),
        "step_size": np.asarray(extra["adapt_state.step_size"]),
    }
    # the cached MCMC object would otherwise keep this run's draws and data alive until its next run
    mcmc._states = mcmc._states_flat = mcmc._last_state = None
    mcmc._args, mcmc._kwargs = (), {}
    return samples, sample_stats


_NUTS_INIT = init_to_median(num_samples=15)


@partial(jax.jit, static_argnames=("model", "num_chains"))
def _nuts_start(key, data, context, *, model, num_chains):
    """Each chain's starting point (unconstrained values, potential energy, gradient), as numpyro's own
    initialisation finds it (the same keys: numpyro splits ``key`` per chain, then each chain's key in
    two and initialises from the second), but compiled once per model and data shapes: numpyro runs
    it eagerly, and its loop over chains recompiles on every run (most of a small fit's time)."""
    keys = jax.random.split(key, num_chains) if num_chains > 1 else key[None]

    def one(chain_key):
        init_key = jax.random.split(chain_key)[1]
        info = initialize_model(init_key, model, init_strategy=_NUTS_INIT, dynamic_args=True, model_args=(data, context))
        return info.param_info

    start = jax.lax.map(one, keys)
    return start if num_chains > 1 else jax.tree_util.tree_map(lambda value: value[0], start)


class _NUTSKernel(numpyro.infer.NUTS):
    """NumPyro's NUTS, started from `_nuts_start`'s points instead of its own initialisation.

    ``_init_state`` (numpyro's hook that traces the model, builds the potential and finds the starting
    points) runs in full once per kernel, on one chain's key, to build the sampler's functions: they
    take the data as arguments (``dynamic_args``), and `_mcmc` keeps one kernel per model and data
    shapes, so later runs only need the given starting points."""

    _unbatched_sample_fn = None

    def _init_state(self, rng_key, model_args, model_kwargs, init_params):
        if init_params is None:
            return super()._init_state(rng_key, model_args, model_kwargs, init_params)
        if self._init_fn is None:
            single = rng_key if is_prng_key(rng_key) else rng_key[0]
            super()._init_state(single, model_args, model_kwargs, init_params)
            self._unbatched_sample_fn = self._sample_fn
        return init_params

    def init(self, rng_key, num_warmup, init_params=None, model_args=(), model_kwargs={}):
        # numpyro wraps the sampler in one more `vmap` on every vectorised run (a closure per fit that
        # is never called again: the compiled sampler is traced once); start each run from the original
        if self._unbatched_sample_fn is not None:
            self._sample_fn = self._unbatched_sample_fn
        return super().init(rng_key, num_warmup, init_params, model_args, model_kwargs)


@functools.lru_cache(maxsize=8)
def _mcmc(model, method: NUTS, signature):
    """One MCMC object per model, settings and data shapes: with ``jit_model_args`` its compiled
    sampler takes the data as an argument, so a second fit of same-shaped data does not recompile."""
    kernel = _NUTSKernel(model, init_strategy=_NUTS_INIT, target_accept_prob=method.target_accept_prob)
    mcmc = MCMC(
        kernel,
        num_warmup=method.num_warmup,
        num_samples=method.num_samples,
        num_chains=method.num_chains,
        chain_method=method.chain_method,
        progress_bar=True,
        jit_model_args=True,
    )
    mcmc.progress_bar = True  # numpyro turns the bar off when $CI is set: then its loop recompiles every run
    return mcmc


def _signature(*trees):
    """The structure, shapes and dtypes of some pytrees: what a compiled program depends on."""
    leaves, structure = jax.tree_util.tree_flatten(trees)
    return structure, tuple((np.shape(leaf), str(getattr(leaf, "dtype", type(leaf).__name__))) for leaf in leaves)


def _coords(dataset: RMABDataset, group_names):
    problem, trajectories = dataset.problem, dataset.trajectories
    n, m = problem.n_arms, problem.n_states
    coords = {
        "arm": list(dataset.arm_ids) if dataset.arm_ids is not None else list(range(n)),
        "state": list(dataset.state_names) if dataset.state_names is not None else list(range(m)),
        "trajectory": list(range(trajectories.n_trajectories)),
        "time": list(range(trajectories.horizon)),
    }
    weeks = _logged_weeks(dataset)
    if weeks is not None and weeks.shape[0] == 1:
        coords["time"] = weeks[0].tolist()
    states = coords["state"]
    coords["increment"] = [f"{states[i]}->{states[i + 1]}" for i in range(m - 1)]
    coords["action"] = ["passive", "call"]
    coords["next_state"] = states
    if group_names is not None:
        coords["group"] = list(group_names)
    if dataset.feature_names is not None:
        coords["feature"] = list(dataset.feature_names)
    return coords


def _logged_weeks(dataset: RMABDataset) -> np.ndarray | None:
    """The logged week of every (trajectory, step), (J, H), when the trajectories are the call logs'
    own weeks (``ingest`` with the experts' edit: ``expert_method`` ``"edit_weeks"``, the logs' weeks
    ``a..b`` in ``source_weeks``, cut into ``J`` trajectories of ``H`` consecutive weeks); else None."""
    attrs = dataset.attrs
    if attrs.get("expert_method") != "edit_weeks":
        return None
    first, _, last = str(attrs.get("source_weeks", "")).partition("..")
    try:
        first, last = int(first), int(last)
    except ValueError:
        return None
    j, h = dataset.trajectories.n_trajectories, dataset.trajectories.horizon
    if last - first + 1 != j * h:
        return None
    return first + np.arange(j * h).reshape(j, h)


def _inference_data(spec, data, context, samples, sample_stats, history, coords, dataset, key):
    deterministic, log_lik, predictive, predictive_draws, level = _posterior_extras(spec, data, context, samples, key)
    posterior = {**samples, **deterministic}
    # the anchored reward (state 0, zero in every draw: the per-arm shift the policy cannot see) is a
    # constant of the model, not a quantity with a posterior: constant_data, and the posterior keeps
    # the rewards of the other states (ArviZ's summaries of a constant are NaN and warnings)
    rewards = np.asarray(posterior.pop("rewards"))
    anchored = bool(np.all(rewards[..., 0] == 0))
    states = coords["state"]
    posterior["rewards"] = rewards[..., 1:] if anchored else rewards
    coords = {**coords, "reward_state": states[1:] if anchored else states}
    dims = {name: list(spec.dims[name]) for name in posterior if name in spec.dims}
    steps = ["trajectory", "time", "arm"]
    dims.update({name: steps[: np.ndim(value) - 2] if level != "site" else ["trajectory"] for name, value in log_lik.items()})
    dims.update(rewards=["arm", "reward_state"], states=steps, actions=steps, true_rewards=["arm", "state"],
                anchored_rewards=["arm"], transitions=["arm", "state", "action", "next_state"],
                transitions_unconstrained=["arm", "state", "action", "next_state_free"])
    constant = {"states": np.asarray(data.states), "transitions": np.asarray(data.transitions)}
    if anchored:
        constant["anchored_rewards"] = np.zeros(rewards.shape[2], rewards.dtype)
    if dataset.true_rewards is not None:
        constant["true_rewards"] = np.asarray(dataset.true_rewards, dtype=np.float64)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="More chains .* than draws", category=UserWarning)
        idata = az.from_dict(
            posterior=posterior,
            log_likelihood=log_lik,
            posterior_predictive=predictive,
            observed_data={"actions": np.asarray(data.actions)},
            constant_data=constant,
            sample_stats=sample_stats,
            coords=coords,
            dims=dims,
        )
    # the posterior keeps the state labels even where no variable has a state axis (fixed transitions)
    idata.posterior = idata.posterior.assign_coords(state=states)
    idata.posterior["rewards"].attrs["anchored_state"] = str(states[0]) if anchored else ""
    idata.log_likelihood.attrs["pointwise"] = {
        "decision": "one value per decision: (trajectory, time, arm)",
        "step": "one value per decision step: (trajectory, time), summed over arms",
        "site": "the model's own likelihood sites, per trajectory",
    }[level]
    idata.posterior_predictive = idata.posterior_predictive.assign_coords(draw=predictive_draws)
    idata.posterior_predictive.attrs["bayes_rmab_predictive"] = (
        "expert actions simulated at the observed states, at the posterior draws of the draw coordinate")
    if anchored:
        idata.constant_data["anchored_rewards"].attrs["state"] = str(states[0])
    weeks = _logged_weeks(dataset)
    if weeks is not None and weeks.shape[0] > 1:
        for group in ("log_likelihood", "posterior_predictive", "observed_data", "constant_data"):
            if "trajectory" in idata[group].dims and "time" in idata[group].dims:
                setattr(idata, group, idata[group].assign_coords(week=(("trajectory", "time"), weeks)))
    if history is not None:
        variables = {name: ("epoch", history[name]) for name in ("loss", "gradient_norm") if name in history}
        for name, values in history.get("tracked", {}).items():
            values = np.asarray(values)
            variables[name] = (("epoch_with_start",) + tuple(f"{name}_dim_{i}" for i in range(values.ndim - 1)), values)
        idata.add_groups({"fit_history": xr.Dataset(variables, attrs=history.get("attrs", {}))})
    return idata


def diagnose(idata, method: str, *, skip=()) -> list[Problem]:
    """Reasons not to trust a fit, each a `~bayes_rmab.inference.diagnostics.Problem` (a plain sentence with a
    ``code`` and the ``quantity`` it concerns); empty when nothing is wrong.

    Codes: ``"rhat"``, ``"one_chain"``, ``"ess_bulk"``, ``"ess_tail"``, ``"divergences"`` (NUTS; the
    quantity is the worst parameter, as ``az.summary`` labels it), ``"nonfinite_loss"``,
    ``"map_unconverged"``, ``"vi_unconverged"`` (quantity ``"loss"``).

    Checked: every posterior variable except those in ``skip`` (sites a model marks unidentified); the
    posterior holds no anchored reward.

    NUTS: R-hat above 1.01, any divergence, bulk or tail ESS below 100 per chain.  MAP: a loss that
    is not finite, a stopping rule that never held within ``max_epochs`` (with what the loss was
    doing: rising, oscillating or still falling); without a stopping rule (`MAP.seed`), a loss that
    rose, oscillated or still fell by more than 1% over the last tenth of the epochs.  VI: a loss that
    is not finite, or an ELBO whose mean over the last tenth of the steps differs from the tenth
    before by more than its Monte Carlo noise allows (3 standard errors) and by more than 0.1%.
    """
    if method == "nuts":
        return _diagnose_nuts(idata, skip)
    if "fit_history" not in idata.groups():
        return []
    history = idata.fit_history
    loss = np.asarray(history["loss"])
    if not np.isfinite(loss).all():
        return [Problem("nonfinite_loss", "the loss became non-finite during optimisation", "loss")]
    if method == "map":
        return _diagnose_map(loss, history.attrs)
    return _diagnose_vi(loss)


def _diagnose_nuts(idata, skip):
    problems = []
    posterior = _identified(idata.posterior)
    identified = posterior[[name for name in posterior.data_vars if name not in skip]]
    chains = posterior.sizes["chain"]
    if chains > 1:
        worst_rhat, worst = _extreme(az.rhat(identified), largest=True)
        if not worst_rhat <= 1.01:
            problems.append(Problem(
                "rhat", f"R-hat up to {worst_rhat:.3f} (> 1.01), at {worst}: the chains disagree; run longer or "
                "reparameterise", worst))
    else:
        problems.append(Problem("one_chain", "only one chain: R-hat cannot detect non-convergence; use num_chains >= 2"))
    for method_name in ("bulk", "tail"):
        lowest, worst = _extreme(az.ess(identified, method=method_name), largest=False)
        if not lowest >= 100 * chains:
            problems.append(Problem(
                f"ess_{method_name}",
                f"{method_name} ESS as low as {lowest:.0f} (< {100 * chains} = 100 per chain), at {worst}: too few "
                "effective draws for reliable intervals; draw more samples", worst))
    divergences = int(idata.sample_stats["diverging"].sum())
    if divergences:
        problems.append(Problem("divergences", f"{divergences} divergent transitions: the sampler missed part of the "
                                "posterior"))
    return problems


def _extreme(statistics: xr.Dataset, *, largest: bool) -> tuple[float, str]:
    """The largest (or smallest) value of a diagnostic over every variable, and where: labelled as
    ``az.summary`` labels its rows (``"name[coord, coord]"``), so `FitResult.summary` can show it.
    NaN (e.g. a parameter constant across draws) is skipped, as xarray's ``max`` skips it."""
    worst_value, worst_label, worst_badness = float("nan"), "", -np.inf
    for name, values in statistics.data_vars.items():
        array = np.asarray(values, dtype=float)
        if array.size == 0:
            continue
        badness = np.where(np.isnan(array), -np.inf, array if largest else -array)
        flat = int(np.argmax(badness))
        if badness.reshape(-1)[flat] > worst_badness or not worst_label:
            index = np.unravel_index(flat, array.shape)
            where = [str(values[dim].values[i]) if dim in values.coords else str(i) for dim, i in zip(values.dims, index)]
            worst_value, worst_badness = float(array.reshape(-1)[flat]), float(badness.reshape(-1)[flat])
            worst_label = f"{name}[{', '.join(where)}]" if where else str(name)
    return worst_value, worst_label


def _diagnose_map(loss, attrs) -> list[Problem]:
    stop = attrs.get("stop")
    if stop in ("gradient", "loss"):
        return []
    trend = _loss_trend(loss)
    if stop == "max_epochs" and ("tolerance" in attrs or "loss_tolerance" in attrs):
        gradient = attrs.get("final_gradient_norm", float("nan"))
        rule = f" > tolerance {attrs['tolerance']:g}" if "tolerance" in attrs else ""
        return [Problem(
            "map_unconverged",
            f"MAP did not converge in {loss.size} epochs: the largest gradient component is still {gradient:.3g}{rule}"
            + (f", and {trend}" if trend else "") + "; raise MAP(max_epochs=...)", "loss")]
    if trend:  # a fixed number of epochs (no stopping rule): judge the end of the loss curve
        return [Problem("map_unconverged",
                        f"the optimisation has not settled: {trend}; use more epochs or MAP() (which runs to "
                        "convergence)", "loss")]
    return []


def _loss_trend(loss: np.ndarray) -> str | None:
    """What the loss did over the last tenth of the epochs (at least 10), if it did not settle."""
    if loss.size < 10:
        return None
    tail = loss[-max(10, loss.size // 10):]
    scale = max(abs(float(tail[-1])), 1.0)
    steps = np.diff(tail)
    spread = float(tail.max() - tail.min())
    if tail[-1] > tail.min() + 1e-3 * scale:
        return f"the loss rose by {tail[-1] - tail.min():.3g} over the last {tail.size} epochs"
    if (steps > 0).sum() >= max(2, steps.size // 4) and spread > 1e-3 * scale:
        return f"the loss oscillates by up to {spread:.3g} over the last {tail.size} epochs"
    drop = float(tail[0] - tail[-1]) / scale
    if drop > 0.01:
        return f"the loss still fell by {100 * drop:.1f}% over the last {tail.size} epochs"
    return None


def _diagnose_vi(loss) -> list[Problem]:
    if loss.size < 20:
        return []
    window = max(10, loss.size // 10)
    last, before = loss[-window:], loss[-2 * window:-window]
    change = float(before.mean() - last.mean())
    noise = float(np.sqrt(before.var(ddof=1) / before.size + last.var(ddof=1) / last.size))
    scale = max(abs(float(last.mean())), 1.0)
    if abs(change) > 3 * noise and abs(change) > 1e-3 * scale:
        direction = "fell" if change > 0 else "rose"
        return [Problem(
            "vi_unconverged",
            f"the VI loss (negative ELBO) {direction} by {abs(change):.3g} between the last two tenths of the steps "
            f"(noise about {noise:.2g}): the ELBO has not reached a plateau; use VI(num_steps=...) larger", "loss")]
    return []


class _progress:
    """A tqdm bar when asked, else a counter (``n``)."""

    def __init__(self, total, enabled, description):
        self.bar, self.n = None, 0
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc=description, unit="step")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.close()

    def update(self, n):
        self.n += n
        if self.bar is not None:
            self.bar.update(n)
