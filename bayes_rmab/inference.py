"""``fit``: from expert trajectories to an ArviZ posterior over rewards, by MAP (DF-IRL), NUTS or VI.

The three methods share one model program (see `bayes_rmab.modelling`) and one output: a
`FitResult` whose ``idata`` is an ``arviz.InferenceData`` with named dims and coords, the posterior,
sample statistics, the observed trajectories and the pointwise log-likelihood per trajectory.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import warnings
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import xarray as xr
from numpyro.infer import MCMC, NUTS, SVI, Trace_ELBO, init_to_median, init_to_value
from numpyro.infer.autoguide import AutoDelta, AutoNormal
from numpyro.infer.util import log_likelihood as numpyro_log_likelihood

from bayes_rmab._arviz import az
from bayes_rmab.data import RMABDataset
from bayes_rmab.files import atomic_path
from bayes_rmab.likelihood import ExpertData, expert_data, policy_probabilities
from bayes_rmab.metrics import soft_k_l2_from_probabilities
from bayes_rmab.modelling import ModelContext, ModelSpec, encode_groups, load_model
from bayes_rmab.problem import RMAB, Trajectories
from bayes_rmab.sharding import arm_mesh, shard_along_arms, shard_expert_data, shard_leading_arms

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
        Groups ``posterior`` (``rewards`` (chain, draw, arm, state) and the model's own sites),
        ``log_likelihood`` (per trajectory), ``observed_data`` (states, actions), ``constant_data``
        (transitions, and true rewards when known), ``sample_stats`` (NUTS) and ``fit_history``
        (MAP and VI: loss, and the soft-k L2 metric when true rewards are known, per epoch).
    method, model : str
    problems : list of str
        Reasons not to trust this fit; empty when the diagnostics are clean.
    """

    idata: Any
    method: str
    model: str
    problems: list[str]

    def rewards(self, statistic: str = "mean") -> np.ndarray:
        """Posterior ``"mean"`` or ``"median"`` of the reward table, (N, M)."""
        posterior = self.idata.posterior["rewards"]
        reduce = {"mean": posterior.mean, "median": posterior.median}[statistic]
        return np.asarray(reduce(dim=("chain", "draw")))

    def reward_draws(self) -> np.ndarray:
        """All posterior draws of the reward table, (draws, N, M)."""
        return np.asarray(self.idata.posterior["rewards"].stack(sample=("chain", "draw")).transpose("sample", ...))

    def summary(self, var_names=("rewards",), **kwargs):
        """ArviZ summary table (identified quantities only: the anchored state-0 column is dropped)."""
        posterior = self.idata.posterior
        data = {name: posterior[name] for name in var_names}
        if "rewards" in data:
            data["rewards"] = data["rewards"].isel(state=slice(1, None))
        kind = "stats" if self.method == "map" else "all"
        return az.summary(xr.Dataset(data), kind=kind, **kwargs)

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


def load_fit(path: str | Path) -> FitResult:
    """Read a `FitResult` written by `FitResult.save`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no fit file at '{path}'")
    idata = az.from_netcdf(str(path), engine="h5netcdf")
    attrs = idata.posterior.attrs
    if "bayes_rmab_method" not in attrs:
        raise ValueError(f"'{path}' is an InferenceData file but not one written by bayes-rmab (no bayes_rmab_method)")
    return FitResult(idata, attrs["bayes_rmab_method"], attrs["bayes_rmab_model"], json.loads(attrs["bayes_rmab_problems"]))


def fit(
    problem: RMAB | RMABDataset,
    trajectories: Trajectories | None = None,
    *,
    model: str | Path = "monotone",
    method: str = "map",
    temperature: float = DEFAULT_TEMPERATURE,
    kind: str = "bernoulli",
    reward_scale: float = 1.0,
    model_options: dict | None = None,
    seed: int = 0,
    num_epochs: int = 30,
    learning_rate: float | None = None,
    optimizer=None,
    num_steps: int = 2000,
    num_chains: int = 4,
    num_warmup: int = 500,
    num_samples: int = 500,
    chain_method: str | None = None,
    progress_bar: bool = True,
    true_rewards=None,
    evaluation_states=None,
    groups=None,
    features=None,
    shard_arms: bool | None = None,
    arm_ids=None,
    state_names=None,
    group_names=None,
    feature_names=None,
) -> FitResult:
    """Infer per-arm rewards from expert trajectories.

    Parameters
    ----------
    problem : RMAB, or an RMABDataset (then ``trajectories``, groups, features, ids, names and true
        rewards come from it)
    trajectories : Trajectories (J, H, N)
    model : built-in name (``"monotone"``, ``"hierarchical"``, ``"features"``, ``"unconstrained"``) or
        the path of a model file
    method : ``"map"`` (SVI with AutoDelta and Adam; the seed's DF-IRL, ``num_epochs`` full-batch
        steps), ``"nuts"`` (``num_chains`` x (``num_warmup`` + ``num_samples``)), or ``"vi"``
        (mean-field Gaussian, ``num_steps`` Adam steps, then ``num_samples`` draws)
    temperature : soft top-k temperature, reward units; fixing it fixes the reward scale
    kind : ``"bernoulli"`` (seed's Eq. 7) or ``"exact_k"``
    reward_scale : prior scale of reward differences
    learning_rate : Adam step size (MAP default 0.1 with ``b1=0.5``, VI 0.02); ``optimizer`` (a ``numpyro.optim``
        optimiser) replaces Adam altogether
    seed : every random choice (initialisation, sampling, draws) follows from it
    true_rewards : (N, M), for synthetic data: the soft-k L2 metric is recorded per epoch
    evaluation_states : (..., N) joint states at which that metric is taken (e.g. states of held-out
        expert trajectories); default the observed states
    groups : (N,) risk-group labels (hierarchical model); features : (N, F) (features model)
    shard_arms : MAP and VI: split the arm axis of the data and of the per-arm parameters over the
        devices (`bayes_rmab.sharding`); None (default) does so whenever more than one device is
        present, False never.  NUTS instead runs its chains in parallel, one per device.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    if isinstance(problem, RMABDataset):
        dataset = problem
        problem, trajectories = dataset.problem, dataset.trajectories
        true_rewards = dataset.true_rewards if true_rewards is None else true_rewards
        groups = dataset.risk_groups if groups is None else groups
        features = dataset.features if features is None else features
        arm_ids = dataset.arm_ids if arm_ids is None else arm_ids
        state_names = dataset.state_names if state_names is None else state_names
        feature_names = dataset.feature_names if feature_names is None else feature_names
    if trajectories is None:
        raise ValueError("fit needs expert trajectories (or an RMABDataset holding them)")
    if not temperature > 0:
        raise ValueError(f"temperature must be positive; got {temperature!r}")
    spec = load_model(model)
    data = expert_data(problem, trajectories)
    group_codes, sorted_names = encode_groups(groups, problem.n_arms)
    group_names = sorted_names if group_names is None else list(group_names)
    context = ModelContext(
        temperature=float(temperature),
        kind=kind,
        reward_scale=float(reward_scale),
        groups=group_codes,
        n_groups=len(group_names) if group_names is not None else 0,
        features=_check_features(features, problem.n_arms),
        options=model_options,
    )
    mesh = _mesh(problem.n_arms, method, shard_arms)
    key = jax.random.key(seed)
    history = None
    if method == "nuts":
        samples, sample_stats = _run_nuts(
            spec, data, context, key, num_chains, num_warmup, num_samples, chain_method, progress_bar
        )
    else:
        if optimizer is None:
            # MAP: large steps with light momentum reach the optimum in about 10 epochs (see README)
            default_rate, momentum = (0.1, 0.5) if method == "map" else (0.02, 0.9)
            optimizer = _adam(learning_rate or default_rate, momentum)
        steps = num_epochs if method == "map" else num_steps
        samples, history = _run_svi(
            spec, data, context, key, method, steps, optimizer, num_samples,
            progress_bar, _evaluation(data, context, true_rewards, evaluation_states), mesh,
        )
        sample_stats = None
    coords = _coords(problem, trajectories, arm_ids, state_names, group_names, feature_names)
    idata = _inference_data(spec, data, context, samples, sample_stats, history, coords, true_rewards)
    problems = diagnose(idata, method, skip=spec.unidentified)
    settings = dict(
        bayes_rmab_method=method,
        bayes_rmab_model=spec.name,
        bayes_rmab_model_source=spec.source,
        bayes_rmab_problems=json.dumps(problems),
        temperature=float(temperature),
        kind=kind,
        reward_scale=float(reward_scale),
        seed=int(seed),
        budget=problem.budget,
        discount=problem.discount,
    )
    idata.posterior.attrs.update(settings)
    for problem_text in problems:
        warnings.warn(problem_text, FitWarning, stacklevel=2)
    return FitResult(idata, method, spec.name, problems)


def _mesh(n_arms, method, shard_arms):
    """The arm mesh MAP and VI run on, or None (one device, NUTS, or sharding switched off)."""
    if shard_arms is False or (method == "nuts" and shard_arms is None):
        return None
    if method == "nuts":
        raise ValueError("shard_arms=True applies to method='map' and 'vi'; NUTS runs its chains in parallel across devices instead")
    mesh = arm_mesh(n_arms)
    if shard_arms and mesh is None and jax.device_count() > 1:
        raise ValueError(f"shard_arms=True, but no device count from 2 to {jax.device_count()} divides N={n_arms} arms")
    return mesh


@functools.lru_cache(maxsize=None)
def _adam(learning_rate: float, momentum: float):
    """One optimiser object per setting: it is a static argument of the compiled SVI programs."""
    return numpyro.optim.Adam(learning_rate, b1=momentum)


def _check_features(features, n_arms):
    if features is None:
        return None
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 2 or features.shape[0] != n_arms:
        raise ValueError(f"features must have shape (N, F) with N={n_arms}; got {features.shape}")
    if not np.isfinite(features).all():
        row, column = np.argwhere(~np.isfinite(features))[0]
        raise ValueError(f"features[{row}, {column}] is not finite")
    return features


def _run_svi(spec: ModelSpec, data, context, key, method, steps, optimizer, num_samples, progress_bar, evaluation, mesh):
    init_values = spec.init_values(data, context) if spec.init_values is not None else None
    init_key, sample_key = jax.random.split(key)
    static = dict(model=spec.model, method=method, optimizer=optimizer)
    n_arms = data.shape[-1]
    data, context, init_values = shard_expert_data(data, mesh), *shard_leading_arms((context, init_values), mesh, n_arms)
    if evaluation is not None:
        evaluation = shard_expert_data(evaluation[0], mesh), shard_along_arms(evaluation[1], mesh, -1)
    state, initial_metric = _svi_start(init_key, data, context, init_values, evaluation, **static)
    state = shard_leading_arms(state, mesh, n_arms)
    losses, metrics = [], [np.asarray(initial_metric)[None]]
    chunk = min(steps, 10 if method == "map" else 250)  # equal chunks: one compilation, a moving bar
    with _progress(steps, progress_bar, method) as bar:
        for done in range(0, steps, chunk):
            size = min(chunk, steps - done)
            state, (chunk_losses, chunk_metrics) = _svi_advance(state, data, context, evaluation, length=size, **static)
            losses.append(np.asarray(chunk_losses))
            metrics.append(np.asarray(chunk_metrics))
            bar.update(size)
    samples = _svi_samples(sample_key, state, data, context, num_samples=num_samples, **static)
    samples = {name: np.asarray(value)[None] for name, value in samples.items()}
    history = {"loss": np.concatenate(losses)}
    if evaluation is not None:
        history["soft_k_l2"] = np.concatenate(metrics)
    return samples, history


# The SVI programs are module-level jitted functions of (state, data, context): a second fit with data
# of the same shapes reuses the compiled program.  Guides are rebuilt inside each trace (so no tracer
# outlives it); ``svi.init`` there only sets up the guide's sites, the state comes from the caller.
_SVI_STATIC = ("model", "method", "optimizer")


def _svi(model, method, optimizer, init_values=None):
    init = init_to_value(values=init_values) if init_values is not None else init_to_median
    guide = (AutoDelta if method == "map" else AutoNormal)(model, init_loc_fn=init)
    return SVI(model, guide, optimizer, Trace_ELBO()), guide


def _rewards_of(model, guide, params, data, context):
    latent = guide.median(params)
    trace = numpyro.handlers.trace(numpyro.handlers.substitute(numpyro.handlers.seed(model, 0), data=latent))
    return trace.get_trace(data, context)["rewards"]["value"]


def _track(model, guide, params, data, context, evaluation):
    """The soft-k L2 metric at the guide's median, or 0 without true rewards."""
    if evaluation is None:
        return jnp.zeros(())
    evaluation_data, true_probabilities = evaluation
    learned = policy_probabilities(_rewards_of(model, guide, params, data, context), evaluation_data,
                                   temperature=context.temperature)
    return soft_k_l2_from_probabilities(true_probabilities, learned)


@partial(jax.jit, static_argnames=_SVI_STATIC)
def _svi_start(key, data, context, init_values, evaluation, *, model, method, optimizer):
    svi, guide = _svi(model, method, optimizer, init_values)
    state = svi.init(key, data, context)
    return state, _track(model, guide, svi.get_params(state), data, context, evaluation)


def _svi_with_sites(model, method, optimizer, data, context):
    """An SVI whose guide knows its sites (``svi.init``'s state is discarded: the caller holds the state)."""
    svi, guide = _svi(model, method, optimizer)
    svi.init(jax.random.key(0), data, context)
    return svi, guide


@partial(jax.jit, static_argnames=(*_SVI_STATIC, "length"))
def _svi_advance(state, data, context, evaluation, *, model, method, optimizer, length):
    svi, guide = _svi_with_sites(model, method, optimizer, data, context)

    def body(state, _):
        state, loss = svi.update(state, data, context)
        return state, (loss, _track(model, guide, svi.get_params(state), data, context, evaluation))

    return jax.lax.scan(body, state, None, length=length)


@partial(jax.jit, static_argnames=(*_SVI_STATIC, "num_samples"))
def _svi_samples(key, state, data, context, *, model, method, optimizer, num_samples):
    """MAP: the point, with a draw axis of 1; VI: ``num_samples`` draws from the guide."""
    svi, guide = _svi_with_sites(model, method, optimizer, data, context)
    params = svi.get_params(state)
    if method == "map":
        return {name: value[None] for name, value in guide.median(params).items()}
    return guide.sample_posterior(key, params, sample_shape=(num_samples,))


def _evaluation(data: ExpertData, context, true_rewards, evaluation_states):
    """(data at the evaluation states, true soft-top-k probabilities there) for the soft-k L2 metric, or None."""
    if true_rewards is None:
        return None
    if evaluation_states is not None:
        states = jnp.asarray(evaluation_states, dtype=data.states.dtype)
        if states.shape[-1] != data.states.shape[-1]:
            raise ValueError(f"evaluation_states must end in the arm axis N={data.states.shape[-1]}; got {states.shape}")
        data = dataclasses.replace(data, states=states, actions=jnp.zeros_like(states))
    true_probabilities = policy_probabilities(jnp.asarray(true_rewards), data, temperature=context.temperature)
    return data, true_probabilities


def _posterior_extras(spec, data, context, samples):
    """Deterministic sites and the pointwise log-likelihood of every draw, in one compiled pass.

    samples: name -> (chain, draw, ...); returns (deterministic, log_likelihood), same leading axes.
    """
    chains, draws = next(iter(samples.values())).shape[:2]
    flat = {name: jnp.asarray(value).reshape((chains * draws,) + value.shape[2:]) for name, value in samples.items()}

    def unflatten(values):
        return {name: np.asarray(value).reshape((chains, draws) + value.shape[1:]) for name, value in values.items()}

    sites, log_lik = _extras(flat, data, context, model=spec.model)
    return {k: v for k, v in unflatten(sites).items() if k not in samples}, unflatten(log_lik)


@partial(jax.jit, static_argnames="model")
def _extras(flat, data, context, *, model):
    def deterministic(latent):
        trace = numpyro.handlers.trace(numpyro.handlers.substitute(numpyro.handlers.seed(model, 0), data=latent))
        sites = trace.get_trace(data, context)
        return {name: site["value"] for name, site in sites.items() if site["type"] == "deterministic"}

    # draws in batches (numpyro's log-likelihood goes one draw at a time): memory stays O(batch x J x H x N)
    batch = min(64, next(iter(flat.values())).shape[0])
    return jax.lax.map(deterministic, flat, batch_size=batch), numpyro_log_likelihood(model, flat, data, context)


def _run_nuts(spec, data, context, key, num_chains, num_warmup, num_samples, chain_method, progress_bar):
    if chain_method is None:
        chain_method = "parallel" if jax.local_device_count() >= num_chains else "vectorized"
    # numpyro's progress-bar loop reuses the compiled sampler across runs; its loop without a bar is
    # recompiled on every run (seconds each, and the executables pile up over many fits), so the bar
    # always runs and is sent to the null device when not wanted
    mcmc = _mcmc(spec.model, num_chains, num_warmup, num_samples, chain_method, _signature(data, context))
    fields = ("diverging", "num_steps", "accept_prob", "energy", "potential_energy", "adapt_state.step_size")
    with warnings.catch_warnings(), contextlib.ExitStack() as stack:
        warnings.filterwarnings("ignore", message="There are not enough devices", category=UserWarning)
        if not progress_bar:
            stack.enter_context(contextlib.redirect_stderr(stack.enter_context(open(os.devnull, "w"))))
        mcmc.run(key, data, context, extra_fields=fields)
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
    return samples, sample_stats


@functools.lru_cache(maxsize=8)
def _mcmc(model, num_chains, num_warmup, num_samples, chain_method, signature):
    """One MCMC object per model, settings and data shapes: with ``jit_model_args`` its compiled
    sampler takes the data as an argument, so a second fit of same-shaped data does not recompile."""
    kernel = NUTS(model, init_strategy=init_to_median(num_samples=15))
    return MCMC(
        kernel,
        num_warmup=num_warmup,
        num_samples=num_samples,
        num_chains=num_chains,
        chain_method=chain_method,
        progress_bar=True,
        jit_model_args=True,
    )


def _signature(*trees):
    """The structure, shapes and dtypes of some pytrees: what a compiled program depends on."""
    leaves, structure = jax.tree_util.tree_flatten(trees)
    return structure, tuple((np.shape(leaf), str(getattr(leaf, "dtype", type(leaf).__name__))) for leaf in leaves)


def _coords(problem, trajectories, arm_ids, state_names, group_names, feature_names):
    n, m = problem.n_arms, problem.n_states
    coords = {
        "arm": list(arm_ids) if arm_ids is not None else list(range(n)),
        "state": list(state_names) if state_names is not None else list(range(m)),
        "trajectory": list(range(trajectories.n_trajectories)),
        "time": list(range(trajectories.horizon)),
    }
    states = coords["state"]
    coords["increment"] = [f"{states[i]}->{states[i + 1]}" for i in range(m - 1)]
    if group_names is not None:
        coords["group"] = list(group_names)
    if feature_names is not None:
        coords["feature"] = list(feature_names)
    return coords


def _inference_data(spec, data, context, samples, sample_stats, history, coords, true_rewards):
    deterministic, log_lik = _posterior_extras(spec, data, context, samples)
    samples = {**samples, **deterministic}
    dims = {name: list(spec.dims[name]) for name in samples if name in spec.dims}
    dims.update({name: ["trajectory"] for name in log_lik})
    dims.update(states=["trajectory", "time", "arm"], actions=["trajectory", "time", "arm"])
    dims.update(transitions=["arm", "state", "action", "next_state"], true_rewards=["arm", "state"])
    constant = {"transitions": np.asarray(data.transitions)}
    if true_rewards is not None:
        constant["true_rewards"] = np.asarray(true_rewards, dtype=np.float64)
    idata = az.from_dict(
        posterior=samples,
        log_likelihood=log_lik,
        observed_data={"states": np.asarray(data.states), "actions": np.asarray(data.actions)},
        constant_data=constant,
        sample_stats=sample_stats,
        coords=coords,
        dims=dims,
    )
    if history is not None:
        variables = {"loss": ("epoch", history["loss"])}
        if "soft_k_l2" in history:
            variables["soft_k_l2"] = ("epoch_with_start", history["soft_k_l2"])
        idata.add_groups({"fit_history": xr.Dataset(variables)})
    return idata


def diagnose(idata, method: str, *, skip=()) -> list[str]:
    """Reasons not to trust a fit, in plain words; empty when nothing is wrong.

    Checked: every posterior variable except those in ``skip`` (sites a model marks unidentified),
    with the anchored state-0 reward column left out.

    NUTS: R-hat above 1.01, any divergence, bulk or tail ESS below 100 per chain.  MAP and VI: a loss
    that is not finite, or still falling fast at the end of the optimisation.
    """
    problems = []
    if method == "nuts":
        posterior = idata.posterior
        identified = xr.Dataset(
            {
                name: (posterior[name].isel(state=slice(1, None)) if name == "rewards" else posterior[name])
                for name in posterior.data_vars
                if name not in skip
            }
        )
        chains = posterior.sizes["chain"]
        rhat = az.rhat(identified)
        worst_rhat = max(float(rhat[name].max()) for name in rhat.data_vars)
        if chains > 1 and not worst_rhat <= 1.01:
            problems.append(f"R-hat up to {worst_rhat:.3f} (> 1.01): the chains disagree; run longer or reparameterise")
        if chains == 1:
            problems.append("only one chain: R-hat cannot detect non-convergence; use num_chains >= 2")
        for method_name in ("bulk", "tail"):
            ess = az.ess(identified, method=method_name)
            lowest = min(float(ess[name].min()) for name in ess.data_vars)
            if not lowest >= 100 * chains:
                problems.append(
                    f"{method_name} ESS as low as {lowest:.0f} (< {100 * chains} = 100 per chain): too few effective "
                    "draws for reliable intervals; draw more samples"
                )
        divergences = int(idata.sample_stats["diverging"].sum())
        if divergences:
            problems.append(f"{divergences} divergent transitions: the sampler missed part of the posterior")
    elif "fit_history" in idata.groups():
        loss = np.asarray(idata.fit_history["loss"])
        if not np.isfinite(loss).all():
            problems.append("the loss became non-finite during optimisation")
        elif loss.size >= 10:
            tail = loss[-max(2, loss.size // 10) :]
            drop = (tail[0] - tail[-1]) / max(abs(tail[-1]), 1.0)
            if drop > 0.01:
                problems.append(
                    f"the loss still fell by {100 * drop:.1f}% over the last {tail.size} steps: the optimisation "
                    "has not converged; use more epochs/steps or a larger learning rate"
                )
    return problems


class _progress:
    """A tqdm bar when asked, else nothing."""

    def __init__(self, total, enabled, description):
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc=description, unit="step")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.close()

    def update(self, n):
        if self.bar is not None:
            self.bar.update(n)
