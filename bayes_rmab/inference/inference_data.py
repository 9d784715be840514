"""A fit's draws as an ArviZ InferenceData, with the posterior extras computed from them.

The extras, compiled and batched over draws: every draw's deterministic sites, the pointwise
log-likelihood (`bayes_rmab.core.likelihood.decision_log_likelihood`: per decision, or per step), and
expert actions simulated at the observed states (`bayes_rmab.core.simulate.sample_actions`) as the
posterior predictive.  The layout is `bayes_rmab.inference.results.FitResult`'s.
"""

from __future__ import annotations

import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr
from numpyro.infer.util import log_likelihood as numpyro_log_likelihood

from bayes_rmab.core.data import RMABDataset
from bayes_rmab.core.likelihood import arm_indices, at_drawn_transitions, decision_log_likelihood, index_scores
from bayes_rmab.core.simulate import sample_actions
from bayes_rmab.core.transition_priors import prior_sites, site_dims
from bayes_rmab.inference._arviz import az
from bayes_rmab.inference.modelling import ModelSpec, trace_model
from bayes_rmab.inference.storage import StoragePlan

__all__ = ["to_inference_data", "coords", "logged_weeks", "review_sources", "posterior_extras", "predicted_actions", "site_shapes",
           "extras_sizes"]

# The pointwise log-likelihood is stored per decision (trajectory, step, arm) when it fits in this many
# values (float64: 64 MiB), else per step; the posterior predictive group holds at most this many draws,
# and at most this many simulated actions (int8) in all.
_POINTWISE_PER_ARM_VALUES = 2**23
_PREDICTIVE_DRAWS = 100
_PREDICTIVE_VALUES = 2**25
# (draw, J, H, N) intermediate values of one compiled batch of draws, at most
_EXTRAS_BATCH_VALUES = 2**22


def coords(dataset: RMABDataset, group_names) -> dict:
    """The ArviZ coordinates of a fit of ``dataset``: arm ids, state names, trajectory, time (the logged
    weeks, `logged_weeks`, of a single trajectory), increment, action, next_state, group, feature."""
    problem, trajectories = dataset.problem, dataset.trajectories
    n, m = problem.n_arms, problem.n_states
    values = {
        "arm": list(dataset.arm_ids) if dataset.arm_ids is not None else list(range(n)),
        "state": list(dataset.state_names) if dataset.state_names is not None else list(range(m)),
        "trajectory": list(range(trajectories.n_trajectories)),
        "time": list(range(trajectories.horizon)),
    }
    weeks = logged_weeks(dataset)
    if weeks is not None and weeks.shape[0] == 1:
        values["time"] = weeks[0].tolist()
    states = values["state"]
    values["increment"] = [f"{states[i]}->{states[i + 1]}" for i in range(m - 1)]
    values["action"] = ["passive", "call"]
    values["next_state"] = states
    if group_names is not None:
        values["group"] = list(group_names)
    if dataset.feature_names is not None:
        values["feature"] = list(dataset.feature_names)
    return values


def logged_weeks(dataset: RMABDataset) -> np.ndarray | None:
    """The logged week of every (trajectory, step), (J, H), when the trajectories are the call logs'
    own weeks (``ingest`` with the experts' edit: ``expert_method`` ``"edit_weeks"``, the logs' weeks
    ``a..b`` in ``source_weeks``, cut into trajectories of ``H`` consecutive weeks, and after them any
    trajectories of review answers, each on the weeks of its source, `review_sources`); else None."""
    attrs = dataset.attrs
    if attrs.get("expert_method") != "edit_weeks":
        return None
    first, _, last = str(attrs.get("source_weeks", "")).partition("..")
    try:
        first, last = int(first), int(last)
    except ValueError:
        return None
    sources = review_sources(dataset)
    j, h = dataset.trajectories.n_trajectories - len(sources), dataset.trajectories.horizon
    if last - first + 1 != j * h:
        return None
    weeks = first + np.arange(j * h).reshape(j, h)
    return np.concatenate([weeks, weeks[sources]]) if sources else weeks


def review_sources(dataset: RMABDataset) -> list[int]:
    """For each trajectory of review answers (appended after the original ones by
    `bayes_rmab.workflow.review.add_reviews`, attribute ``review_sources``), the original trajectory whose
    states it repeats; [] when there are none."""
    import json

    text = dataset.attrs.get("review_sources")
    if not text:
        return []
    sources = json.loads(str(text))
    n_original = dataset.trajectories.n_trajectories - len(sources)
    if not (isinstance(sources, list) and all(isinstance(s, int) and 0 <= s < n_original for s in sources)):
        raise ValueError(f"dataset attribute 'review_sources' = {text!r} must list, for each of the last "
                         f"{len(sources)} trajectories, an original trajectory 0..{n_original - 1}")
    return sources


def extras_sizes(*, chains: int, draws: int, data_shape: tuple, kind: str) -> tuple[int, int]:
    """(pointwise log-likelihood values, predictive actions) that `posterior_extras` stores for
    ``chains`` x ``draws`` draws on data of shape (J, H, N): for a memory estimate before a fit."""
    j, h, n = data_shape
    pointwise = chains * draws * j * h * (n if _per_decision(kind, chains * draws, j * h * n) else 1)
    return pointwise, chains * _predictive_per_chain(chains, draws, j * h * n) * j * h * n


def _per_decision(kind, samples, decisions):
    return kind == "bernoulli" and samples * decisions <= _POINTWISE_PER_ARM_VALUES


def _predictive_per_chain(chains, n_draws, decisions):
    return int(max(1, min(n_draws, _PREDICTIVE_DRAWS // chains, _PREDICTIVE_VALUES // (chains * decisions))))


def site_shapes(model, data, context) -> dict:
    """site -> shape of one draw, for every latent and deterministic site of ``model`` (traced
    abstractly: nothing is computed; a second call with same-shaped data traces nothing)."""
    return {name: tuple(value.shape) for name, value in _site_values.eval_shape(data, context, model=model).items()}


@partial(jax.jit, static_argnames=("model",))
def _site_values(data, context, *, model):
    import numpyro

    def zeros(site):  # no draw from the prior (an improper site has none): only the shapes matter here
        if site["type"] != "sample" or site["is_observed"]:
            return None
        return jnp.zeros(site["fn"].shape(site["kwargs"].get("sample_shape", ())))

    seeded = numpyro.handlers.seed(numpyro.handlers.substitute(model, substitute_fn=zeros), jax.random.key(0))
    traced = numpyro.handlers.trace(seeded).get_trace(data, context)
    return {name: site["value"] for name, site in traced.items()
            if site["type"] == "deterministic" or (site["type"] == "sample" and not site["is_observed"])}


def to_inference_data(spec: ModelSpec, data, context, samples, *, sample_stats, history, dataset, group_names, key,
                      plan: StoragePlan | None = None):
    """The InferenceData of a fit: ``samples`` (site -> (chain, draw, ...)) and their extras, NUTS's
    ``sample_stats`` or MAP's and VI's ``history`` (or None), named by ``dataset`` and ``group_names``.

    ``plan`` (`bayes_rmab.inference.storage.storage_plan`): only its draws and sites are kept, and the
    pointwise log-likelihood and predictive actions only when it says so; None keeps everything."""
    if plan is not None:
        samples = _kept_draws(samples, plan.draws)
        if sample_stats is not None:
            sample_stats = _kept_draws(sample_stats, plan.draws)
    deterministic, log_lik, predictive, predictive_draws, level = posterior_extras(
        spec, data, context, samples, key, dropped=() if plan is None else plan.dropped,
        pointwise=plan is None or plan.pointwise, predictive=plan is None or plan.predictive)
    labels = coords(dataset, group_names)
    posterior = {name: value for name, value in {**samples, **deterministic}.items()
                 if plan is None or name not in plan.dropped}
    # the anchored reward (state 0, zero in every draw: the per-arm shift the policy cannot see) is a
    # constant of the model, not a quantity with a posterior: constant_data, and the posterior keeps
    # the rewards of the other states (ArviZ's summaries of a constant are NaN and warnings)
    rewards = np.asarray(posterior.pop("rewards"))
    anchored = bool(np.all(rewards[..., 0] == 0))
    states = labels["state"]
    posterior["rewards"] = rewards[..., 1:] if anchored else rewards
    labels["reward_state"] = states[1:] if anchored else states
    dims = {name: list(spec.dims[name]) for name in posterior if name in spec.dims}
    steps = ["trajectory", "time", "arm"]
    dims.update({name: steps[: np.ndim(value) - 2] if level != "site" else ["trajectory"]
                 for name, value in (log_lik or {}).items()})
    dims.update(rewards=["arm", "reward_state"], states=steps, actions=steps, observed=steps, true_rewards=["arm", "state"],
                anchored_rewards=["arm"], **site_dims(data.transition_prior))
    constant = {"states": np.asarray(data.states), "transitions": np.asarray(data.transitions)}
    if data.observed is not None:  # a partial review: observed_data's actions are placeholders where this is 0
        constant["observed"] = np.asarray(data.observed, dtype=np.int8)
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
            coords=labels,
            dims=dims,
        )
    # the posterior keeps the state labels even where no variable has a state axis (fixed transitions)
    idata.posterior = idata.posterior.assign_coords(state=states)
    if plan is not None and plan.thinned:  # the draw coordinate names each kept draw by its place in the chain
        for group in ("posterior", "sample_stats"):
            if group in idata.groups():
                setattr(idata, group, idata[group].assign_coords(draw=plan.draws))
    idata.posterior["rewards"].attrs["anchored_state"] = str(states[0]) if anchored else ""
    if log_lik is not None:
        idata.log_likelihood.attrs["pointwise"] = {
            "decision": "one value per decision: (trajectory, time, arm)",
            "step": "one value per decision step: (trajectory, time), summed over arms",
            "site": "the model's own likelihood sites, per trajectory",
        }[level]
    if predictive is not None:
        kept = predictive_draws if plan is None else plan.draws[predictive_draws]
        idata.posterior_predictive = idata.posterior_predictive.assign_coords(draw=kept)
        idata.posterior_predictive.attrs["bayes_rmab_predictive"] = (
            "expert actions simulated at the observed states, at the posterior draws of the draw coordinate")
    if anchored:
        idata.constant_data["anchored_rewards"].attrs["state"] = str(states[0])
    weeks = logged_weeks(dataset)
    if weeks is not None and weeks.shape[0] > 1:
        for group in ("log_likelihood", "posterior_predictive", "observed_data", "constant_data"):
            if "trajectory" in idata[group].dims and "time" in idata[group].dims:
                setattr(idata, group, idata[group].assign_coords(week=(("trajectory", "time"), weeks)))
    if history is not None:
        variables = {name: ("epoch", history[name]) for name in ("loss", "gradient_norm") if name in history}
        if "pareto_k" in history:  # VI's per-arm diagnostic (`bayes_rmab.inference.importance`)
            # above `vi.DIAGNOSTIC_ARMS` arms, those of a random subset (`fit_history.attrs["pareto_subset"]`)
            checked = labels["arm"] if "pareto_arms" not in history else np.asarray(labels["arm"])[history["pareto_arms"]]
            variables["pareto_k"] = xr.DataArray(np.asarray(history["pareto_k"]), dims=["arm"], coords={"arm": checked})
        for name in ("group_pareto_k", "correction_pareto_k"):  # the second: VI's group-level correction's
            if name in history:
                variables[name] = ((), float(history[name]))
        for name, values in history.get("tracked", {}).items():
            values = np.asarray(values)
            variables[name] = (("epoch_with_start",) + tuple(f"{name}_dim_{i}" for i in range(values.ndim - 1)), values)
        idata.add_groups({"fit_history": xr.Dataset(variables, attrs=history.get("attrs", {}))})
    return idata


def _kept_draws(values: dict, draws: np.ndarray) -> dict:
    """name -> (chain, draw, ...) arrays at ``draws`` only: views when those are the first draws (VI's
    plan, or every draw kept), so that the fit's draws are not held twice (1.1 GiB at N = 10^6)."""
    if np.array_equal(draws, np.arange(draws.size)):
        return {name: np.asarray(value)[:, :draws.size] for name, value in values.items()}
    return {name: np.asarray(value)[:, draws] for name, value in values.items()}


def posterior_extras(spec: ModelSpec, data, context, samples, key, *, dropped=(), pointwise=True, predictive=True):
    """Deterministic sites, the pointwise log-likelihood and simulated expert actions, compiled.

    samples: name -> (chain, draw, ...).  Returns (deterministic, log_likelihood, predictive, draws,
    level): the first two with the samples' leading axes; ``predictive`` holds ``actions`` (chain,
    selected draw, J, H, N) int8 at the posterior draws ``draws`` of each chain (evenly spaced);
    ``level`` says what one pointwise value is (``"decision"``, ``"step"`` or ``"site"``).  Deterministic
    sites in ``dropped`` are not kept; ``pointwise=False`` / ``predictive=False``: None for those.
    """
    chains, n_draws = next(iter(samples.values())).shape[:2]
    # sites the draws hold already (a guide's or NUTS's deterministic ones) are not made again: at N = 10^6
    # VI's rewards and transitions would have been 0.8 GiB more
    skipped = tuple(sorted(set(dropped) | set(samples)))
    if not pointwise and not predictive and set(site_shapes(spec.model, data, context)) <= set(skipped):
        # nothing left to compute (a large cohort's VI fit): no copy of the draws for the model (0.8 GiB at 10^6)
        return {}, None, None, None, None
    flat = {name: jnp.asarray(value).reshape((chains * n_draws,) + value.shape[2:]) for name, value in samples.items()}
    j, h, n = data.shape
    per_arm = _per_decision(context.kind, chains * n_draws, j * h * n)
    batch = int(max(1, min(64, chains * n_draws, _EXTRAS_BATCH_VALUES // (j * h * n))))
    (sites, pointwise_values), factor = _extras(flat, data, context, model=spec.model, per_arm=per_arm, batch=batch,
                                                dropped=skipped, pointwise=bool(pointwise))

    def unflatten(value, draws=n_draws):
        value = np.asarray(value)
        return value.reshape((chains, draws) + value.shape[1:])

    deterministic = {name: unflatten(value) for name, value in sites.items()}
    if not pointwise:
        log_lik, level = None, None
    else:
        log_lik, level = _pointwise(spec, data, context, flat, pointwise_values, factor, per_arm, unflatten)
    if not predictive:
        return deterministic, log_lik, None, None, level
    per_chain = _predictive_per_chain(chains, n_draws, j * h * n)
    draws = np.unique(np.linspace(0, n_draws - 1, per_chain).round().astype(int))
    chosen = (np.arange(chains)[:, None] * n_draws + draws[None, :]).reshape(-1)
    drawn = {**flat, **sites}
    table = {name: jnp.asarray(np.asarray(drawn[name])[chosen]) for name in ("rewards", "transitions") if name in drawn}
    keys = jax.random.split(jax.random.fold_in(key, 1), chosen.size)
    actions = predicted_actions(table, keys, data, context, batch=int(min(batch, chosen.size)))
    return deterministic, log_lik, {"actions": unflatten(actions, draws.size)}, draws, level


def _pointwise(spec, data, context, flat, pointwise, factor, per_arm, unflatten):
    """The log-likelihood group's values and their level (`posterior_extras`)."""
    j = data.shape[0]
    # The pointwise values are `expert_factor`'s terms at the fit's temperature and kind; a model whose
    # likelihood is something else (its own factor, another temperature) differs from them by far more
    # than rounding (1000 ulps of the data's precision): then numpyro's values of its own sites
    first = np.asarray(pointwise[0], np.float64).reshape(j, -1).sum(-1)
    tolerance = 1e3 * float(jnp.finfo(jnp.asarray(pointwise).dtype).eps)
    if factor is not None and np.allclose(first, np.asarray(factor, np.float64), rtol=tolerance, atol=tolerance):
        return {"actions": unflatten(pointwise)}, "decision" if per_arm else "step"
    log_lik = {name: unflatten(value) for name, value in numpyro_log_likelihood(spec.model, flat, data, context).items()
               if name not in prior_sites(data.transition_prior)}
    return log_lik, "site"


@partial(jax.jit, static_argnames=("model", "per_arm", "batch", "dropped", "pointwise"))
def _extras(flat, data, context, *, model, per_arm, batch, dropped=(), pointwise=True):
    """Every draw's deterministic sites (but ``dropped``) and pointwise log-likelihood (J, H, N) or (J, H)
    (None without ``pointwise``), in batches of draws (memory stays O(batch x J x H x N)), and the
    model's own factor at the first draw."""

    def one(latent):
        traced = trace_model(model, latent, data, context)
        every = {name: site["value"] for name, site in traced.items() if site["type"] == "deterministic"}
        sites = {name: value for name, value in every.items() if name not in dropped}
        if not pointwise:
            return sites, None
        values = decision_log_likelihood(traced["rewards"]["value"], at_drawn_transitions(data, every),
                                         temperature=context.temperature, kind=context.kind)
        if values.ndim == 3 and not per_arm:
            values = jnp.sum(values, axis=-1)
        return sites, values

    first = {name: value[0] for name, value in flat.items()}
    factor = _model_factor(first, data, context, model=model) if pointwise else None
    return jax.lax.map(one, flat, batch_size=batch), factor


def _model_factor(latent, data, context, *, model):
    """The model's own ``expert_actions`` factor (J,) at one draw, or None when it has none: the
    reference the pointwise values must sum to."""
    site = trace_model(model, latent, data, context).get("expert_actions")
    if site is None or site["type"] != "sample":
        return None
    return site["fn"].log_prob(site["value"])


@partial(jax.jit, static_argnames="batch")
def predicted_actions(table, keys, data, context, *, batch):
    """Expert actions simulated at the observed states (J, H, N) for each draw of ``table`` (site ->
    (draws, ...): ``rewards`` and, when inferred, ``transitions``), int8; the fit's observation model."""

    def one(inputs):
        sites, key = inputs
        scores = index_scores(arm_indices(sites["rewards"], at_drawn_transitions(data, sites)), data.states)
        temperature = jnp.asarray(context.temperature, scores.dtype)
        return sample_actions(key, scores, data.budget, temperature=temperature, sampling=context.kind).astype(jnp.int8)

    return jax.lax.map(one, (table, keys), batch_size=batch)
