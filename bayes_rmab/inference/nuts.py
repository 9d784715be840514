"""NUTS as a kernel on NumPyro's public functional API: ``nuts_start`` / ``nuts_init`` / ``nuts_step``,
one chain at a time, pure and jittable; ``nuts_chain`` runs a whole chain (warm-up, then draws).

The sampler is NumPyro's (``numpyro.infer.hmc.hmc(potential_fn_gen=..., algo="NUTS")``, the potential
``numpyro.infer.util.potential_energy`` of the model with the data as arguments), with the settings
``numpyro.infer.NUTS`` uses by default and those of the `NUTS` settings object.  No ``MCMC`` object
is involved: `run_nuts` (what ``fit(method=NUTS())`` runs) compiles one program per model, settings
and data shapes, with the chains mapped over by ``vmap`` (vectorised), ``lax.map`` (sequential) or
``pmap`` (parallel, one chain per device), so a second fit of same-shaped data compiles nothing and
keeps no memory from the first.  The simulation-based calibration (`bayes_rmab.inference.calibration`)
runs the same `nuts_chain`.

Example: two chains by hand::

    keys = jax.random.split(jax.random.key(0), 2)
    starts = jax.vmap(lambda k: nuts_start(k, data, context, model=spec.model))(keys)
    samples, info = jax.vmap(lambda k, p: nuts_chain(k, p, data, context, model=spec.model, method=NUTS()))(keys, starts)
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from numpyro.infer import init_to_median
from numpyro.infer.hmc import hmc
from numpyro.infer.util import ParamInfo, constrain_fn, initialize_model, potential_energy

from bayes_rmab.inference.methods import NUTS
from bayes_rmab.inference.modelling import ModelSpec
from bayes_rmab.inference.tracking import Progress, report_progress

__all__ = ["NUTSInfo", "MEDIAN_START", "nuts_start", "nuts_init", "nuts_step", "nuts_chain", "run_nuts", "dense_mass"]

# numpyro's median initialisation, one object (an argument of the compiled start: its identity is its hash)
MEDIAN_START = init_to_median(num_samples=15)


class NUTSInfo(NamedTuple):
    """Statistics of one transition of one chain (stacked along the draws by `nuts_chain`)."""

    diverging: Array  # (), bool
    num_steps: Array  # (), leapfrog steps
    accept_prob: Array  # ()
    energy: Array  # (), Hamiltonian at the new point
    potential_energy: Array  # (), minus the log joint density (unconstrained space)
    step_size: Array  # (), the adapted step size


def _potential(model):
    """``potential_fn_gen`` for numpyro's ``hmc``: (data, context) -> the potential of unconstrained values."""
    return lambda data, context: partial(potential_energy, model, (data, context), {})


def _kernels(model, method: NUTS, position: ParamInfo, key, data, context):
    """numpyro's (initial state, sample_kernel) for these settings.  Its ``sample_kernel`` reads what
    its ``init_kernel`` recorded (warm-up length, tree depth), so a trace that samples calls
    ``init_kernel`` first; where only the kernel is wanted, the unused state is compiled away."""
    init_kernel, sample_kernel = hmc(potential_fn_gen=_potential(model), algo="NUTS")
    state = init_kernel(
        position, method.num_warmup, target_accept_prob=method.target_accept_prob, trajectory_length=None,
        max_tree_depth=method.max_tree_depth, model_args=(data, context), rng_key=key,
        dense_mass=dense_mass(method, position, _n_arms(data)),
    )
    return state, sample_kernel


def _n_arms(data) -> int | None:
    transitions = getattr(data, "transitions", None)  # an `ExpertData`; a plain model's arguments have none
    return None if transitions is None else transitions.shape[0]


def dense_mass(method: NUTS, position, n_arms: int | None):
    """numpyro's ``dense_mass`` for ``method.mass_matrix``: False (diagonal), True (dense) or, for
    ``"groups"``, one dense block over the sites without an arm axis (a site whose first axis is not
    ``n_arms``) when there are any (diagonal when ``n_arms`` is None: no arms to tell apart)."""
    if method.mass_matrix != "groups":
        return method.mass_matrix == "dense"
    if n_arms is None:
        return False
    values = position.z if isinstance(position, ParamInfo) else position
    shared = tuple(name for name, value in values.items() if jnp.shape(value)[:1] != (n_arms,))
    return [shared] if shared else False


@partial(jax.jit, static_argnames=("model", "init_strategy"))
def nuts_start(key, data, context, *, model, init_strategy=MEDIAN_START) -> ParamInfo:
    """One chain's starting point: unconstrained values, potential energy and its gradient, found by
    ``init_strategy`` (numpyro's ``initialize_model``: up to 100 tries; check that they are finite)."""
    return initialize_model(key, model, init_strategy=init_strategy, dynamic_args=True,
                            model_args=(data, context)).param_info


def nuts_init(position: ParamInfo, key, data, context, *, model, method: NUTS = NUTS()):
    """The sampler's state (numpyro's ``HMCState``) at ``position`` (a `nuts_start` result, or
    unconstrained values: site -> array), before warm-up."""
    return _kernels(model, method, position, key, data, context)[0]


def nuts_step(state, data, context, *, model, method: NUTS = NUTS()):
    """One NUTS transition (adapting the step size and mass matrix during the first
    ``method.num_warmup``).  -> (state, NUTSInfo)"""
    position = ParamInfo(state.z, state.potential_energy, state.z_grad)
    _, sample_kernel = _kernels(model, method, position, state.rng_key, data, context)
    state = sample_kernel(state, model_args=(data, context))
    info = NUTSInfo(state.diverging, state.num_steps, state.accept_prob, state.energy, state.potential_energy,
                    state.adapt_state.step_size)
    return state, info


def nuts_chain(key, position, data, context, *, model, method: NUTS = NUTS(), progress_offset=None):
    """A whole chain from ``position``: ``method.num_warmup`` transitions, then ``method.num_samples``
    draws.  -> (latent sites in their constrained space, site -> (num_samples, ...); NUTSInfo of the
    draws, fields (num_samples,)).

    ``progress_offset``: with an int (traced), the chain reports ``offset + steps done`` to the open
    progress bar after every transition (`bayes_rmab.inference.tracking.report_progress`).
    """
    state, sample_kernel = _kernels(model, method, position, key, data, context)
    warm, total = method.num_warmup, method.num_warmup + method.num_samples

    def record(state):
        info = NUTSInfo(state.diverging, state.num_steps, state.accept_prob, state.energy, state.potential_energy,
                        state.adapt_state.step_size)
        return constrain_fn(model, (data, context), {}, state.z), info

    # one loop over warm-up and draws (one copy of the sampler in the compiled program, not two: half
    # the compilation), each transition written into the draws' buffer, warm-up ones to slot 0, which
    # the first draw overwrites
    def transition(carry, done):
        state, draws = carry
        state = sample_kernel(state, model_args=(data, context))
        if progress_offset is not None:
            report_progress(progress_offset + done + 1)
        slot = jnp.maximum(done - warm, 0)
        draws = jax.tree_util.tree_map(lambda buffer, value: jax.lax.dynamic_update_index_in_dim(buffer, value, slot, 0),
                                       draws, record(state))
        return (state, draws), None

    shapes = jax.eval_shape(record, state)
    draws = jax.tree_util.tree_map(lambda s: jnp.zeros((method.num_samples,) + s.shape, s.dtype), shapes)
    (_, draws), _ = jax.lax.scan(transition, (state, draws), jnp.arange(total))
    return draws


# --- the driver of fit(method=NUTS()) --------------------------------------------------------------------


def chain_method(method: NUTS) -> str:
    """``"parallel"`` (one chain per device), ``"vectorized"`` or ``"sequential"``: the setting, or for
    None parallel when there are enough devices for several chains, else vectorised.  Parallel without
    enough devices runs sequentially, as numpyro's ``MCMC`` does."""
    if method.chain_method is None:
        return "parallel" if 1 < method.num_chains <= jax.local_device_count() else "vectorized"
    if method.chain_method == "parallel" and jax.local_device_count() < method.num_chains:
        return "sequential"
    return method.chain_method


@partial(jax.jit, static_argnames=("model",))
def _starts(keys, data, context, *, model):
    # one chain after another: under vmap the prior draws of init_to_median gain an axis, and XLA's CPU
    # compiler takes longer on the random numbers of every extra axis (`bayes_rmab.core.simulate.flat_draws`)
    return jax.lax.map(lambda key: nuts_start(key, data, context, model=model), keys)


def _chains(keys, starts, data, context, offsets, model, method, progress):
    """Every chain, vectorised (keys, starts, offsets with a leading chain axis)."""
    return jax.vmap(
        lambda key, start, offset: nuts_chain(key, start, data, context, model=model, method=method,
                                              progress_offset=offset if progress else None)
    )(keys, starts, offsets)


def _sequential(keys, starts, data, context, offsets, model, method, progress):
    def one(inputs):
        key, start, offset = inputs
        return nuts_chain(key, start, data, context, model=model, method=method,
                          progress_offset=offset if progress else None)

    return jax.lax.map(one, (keys, starts, offsets))


def _one(key, start, data, context, offset, model, method, progress):
    return nuts_chain(key, start, data, context, model=model, method=method,
                      progress_offset=offset if progress else None)


# built once: every fit of the same model, settings and shapes finds its compiled program here
_RUNNERS = {
    "vectorized": jax.jit(_chains, static_argnums=(5, 6, 7)),
    "sequential": jax.jit(_sequential, static_argnums=(5, 6, 7)),
    "parallel": jax.pmap(_one, in_axes=(0, 0, None, None, 0), static_broadcasted_argnums=(5, 6, 7)),
}


def run_nuts(spec: ModelSpec, data, context, key, method: NUTS, *, progress_bar: bool):
    """``method.num_chains`` chains.  Returns (latent sites, name -> (chain, draw, ...) arrays; sample
    stats: ``diverging``, ``n_steps``, ``acceptance_rate``, ``energy``, ``lp``, ``step_size``, each
    (chain, draw))."""
    how = chain_method(method)
    chains, total = method.num_chains, method.num_warmup + method.num_samples
    start_keys, chain_keys = jnp.swapaxes(jax.vmap(jax.random.split)(jax.random.split(key, chains)), 0, 1)
    starts = _starts(start_keys, data, context, model=spec.model)
    if not (np.isfinite(np.asarray(starts.potential_energy)).all()
            and all(np.isfinite(np.asarray(g)).all() for g in jax.tree_util.tree_leaves(starts.z_grad))):
        raise RuntimeError(f"NUTS found no starting point with a finite log density and gradient for model "
                           f"{spec.name!r} (100 tries from the prior median and near it); check the model and the data")
    # the progress reports: chains one after another count on from each other
    offsets = jnp.arange(chains) * total if how == "sequential" else jnp.zeros(chains, jnp.int32)
    with Progress(total * (chains if how == "sequential" else 1), progress_bar, "nuts"):
        samples, info = _RUNNERS[how](chain_keys, starts, data, context, offsets, spec.model, method, bool(progress_bar))
        samples, info = jax.device_get((samples, info))
    stats = {
        "diverging": np.asarray(info.diverging),
        "n_steps": np.asarray(info.num_steps),
        "acceptance_rate": np.asarray(info.accept_prob),
        "energy": np.asarray(info.energy),
        "lp": -np.asarray(info.potential_energy),
        "step_size": np.asarray(info.step_size),
    }
    return {name: np.asarray(value) for name, value in samples.items()}, stats
