"""DF-IRL as a kernel: ``dfirl_init`` / ``dfirl_step`` / ``dfirl_run``, pure and jittable.

The objective is the one ``fit(method=MAP())`` minimises: the loss of NumPyro's ``Trace_ELBO`` (its
terms added in a fixed order: `bayes_rmab.inference.elbo`) with an ``AutoDelta`` guide, which is the
negative log joint density ``-log p(theta, actions)`` of the model with its parameters in their
constrained space (increments positive, ...), optimised over the unconstrained parameters (each site's
support mapped by ``biject_to``). The optimiser is an Optax transformation chosen by the `MAP` settings;
L-BFGS gets the loss function for its line search.

Kinks at zero: a model may name sites its density depends on only through ``|value|`` (the
monotone model's ``z``, whose increments are ``scale * |z|``; ``even`` below, from the model file's
``even_sites(context)``).  There the constrained mode often sits on the boundary (an arm whose data
push an increment to zero: ``z = 0``), a kink where the gradient jumps from ``-c`` to ``c`` and never
vanishes, and L-BFGS creeps towards it for ever (``benchmarks/bench_map_convergence.py --problem
heuristic``).  With L-BFGS those coordinates are projected: an update that takes one across zero
leaves it at exactly zero, and a coordinate at zero whose gradient (JAX's, the one-sided derivative
on the positive side) is non-negative is held there, its gradient component taken as zero, because
by symmetry zero is then a minimum along it (the subgradient contains zero).  One whose gradient is
negative is free to leave.  The point is the same mode; it is just reached, and recognised.  The line
search evaluates the loss at the projected point (straight through the projection), so the value and
gradient it stores are those where the step ends, and the next step does not recompute them.

The stopping rule is part of the state: a step at a point where the method's rule holds (gradient
small, loss no longer changing, ``max_epochs`` reached, or a non-finite loss) records why in
``state.stop`` and leaves the state as it is, so a loop may simply run until ``state.stop``.

`run_map` is what ``fit(method=MAP())`` runs: `dfirl_run` in compiled chunks of equal length until
the state stops, with a progress bar between chunks.

Example: a user-written loop (``dfirl_run`` does the same inside one compiled ``lax.scan``)::

    import jax, bayes_rmab as br

    keys = jax.random.split(jax.random.key(0), 3)
    problem = br.random_rmab(keys[0], 20, 2, budget=4, discount=0.9)
    truth = br.random_rewards(keys[1], 20, 2)
    expert = br.rollout(keys[2], problem, truth, n_trajectories=3, horizon=10, temperature=0.1)

    spec = br.load_model("monotone")
    data = br.expert_data(problem, expert)
    context = br.ModelContext(temperature=0.1)
    method = br.MAP(max_epochs=200)
    even = spec.even_sites(context)  # ("z",): held at the kink of |z| (above), as fit does
    state = br.dfirl_init(data, context, model=spec.model, method=method,
                          init_values=spec.init_values(data, context))
    while not state.stop:  # 0 while running; STOP_REASONS[state.stop] says why it stopped
        state, info = br.dfirl_step(state, data, context, model=spec.model, method=method, even=even)
    print(int(state.step), br.STOP_REASONS[int(state.stop)], float(info.gradient_norm))
    rewards = br.dfirl_rewards(state, data, context, model=spec.model)  # (N, M)
"""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import optax
from jax import Array
from numpyro.infer import SVI, init_to_median, init_to_value
from numpyro.infer.autoguide import AutoDelta

from bayes_rmab.inference.elbo import OrderedTraceELBO
from bayes_rmab.inference.lbfgs import diagonal_lbfgs
from bayes_rmab.inference.methods import MAP, settings
from bayes_rmab.inference.modelling import ModelSpec, trace_model
from bayes_rmab.inference.sharding import shard_inputs, shard_leading_arms, to_host
from bayes_rmab.inference.tracking import Progress, callback_values

__all__ = ["DFIRLState", "DFIRLInfo", "RUNNING", "STOP_REASONS", "dfirl_init", "dfirl_step", "dfirl_run",
           "dfirl_latents", "dfirl_rewards", "run_map"]

# "gradient" and "loss" are convergence (the loss rule catches optima on a kink of the parameterisation
# that no model declares, where the gradient never vanishes; declared ones are projected, see above)
STOP_REASONS = ("running", "gradient", "loss", "max_epochs", "non-finite")
RUNNING, GRADIENT, LOSS, MAX_EPOCHS, NON_FINITE = range(len(STOP_REASONS))
CONVERGED = (GRADIENT, LOSS)
# the loss rule looks at the change over this many steps: L-BFGS can make one small step and go on
LOSS_WINDOW = 10


class DFIRLState(NamedTuple):
    """Where the optimisation is."""

    params: dict  # the AutoDelta guide's unconstrained locations, "<site>_auto_loc" -> array
    optimizer_state: Any  # the Optax state
    recent_losses: Array  # (LOSS_WINDOW,), the losses before the last updates, newest last (inf before them)
    step: Array  # (), int32, updates made
    stop: Array  # (), int32, index into STOP_REASONS; 0 while running


class DFIRLInfo(NamedTuple):
    """Diagnostics of one step, at the parameters *before* its update (stacked by `dfirl_run`)."""

    loss: Array  # (), negative log joint density
    gradient_norm: Array  # (), largest absolute component of its gradient (unconstrained parameters;
    # coordinates held at a kink at zero count as zero)
    tracked: Any = None  # `dfirl_run` with a callback: its values *after* the step; else None


def _guide(model, init_values):
    init = init_to_value(values=init_values) if init_values is not None else init_to_median
    return AutoDelta(model, init_loc_fn=init)


def _objective(model, data, context, key=None, init_values=None):
    """(start params, loss of unconstrained params, the SVI whose guide knows its sites)."""
    guide = _guide(model, init_values)
    svi = SVI(model, guide, numpyro.optim.SGD(1.0), OrderedTraceELBO())  # the optimiser here is never used
    svi_state = svi.init(jax.random.key(0) if key is None else key, data, context)
    params = svi.optim.get_params(svi_state.optim_state)
    loss_key = jax.random.key(0)  # AutoDelta draws nothing: the loss is deterministic

    def loss(params):
        return OrderedTraceELBO().loss(loss_key, svi.constrain_fn(params), model, guide, data, context)

    return params, loss, svi


def _seed_adam(learning_rate=None):
    """The seed's Adam: step 0.1, light momentum (large steps reach the optimum's neighbourhood fast)."""
    return optax.adam(learning_rate or 0.1, b1=0.5)


def _transformation(method: MAP) -> optax.GradientTransformationExtraArgs:
    if method.optimizer == "lbfgs":
        return _warm_started(diagonal_lbfgs(), method.warmup) if method.warmup else diagonal_lbfgs()
    if method.optimizer == "adam":
        return optax.with_extra_args_support(_seed_adam(method.learning_rate))
    return optax.with_extra_args_support(method.optimizer)


def _warm_started(main: optax.GradientTransformationExtraArgs, warmup: int) -> optax.GradientTransformationExtraArgs:
    """``warmup`` steps of the seed's Adam, then ``main``.  ``main``'s state is untouched until its
    turn, so its line search starts with no stored value (and recomputes it) and its memory is empty."""
    adam = _seed_adam()

    def init(params):
        return adam.init(params), main.init(params), jnp.zeros((), jnp.int32)

    def update(updates, state, params=None, **extra):
        adam_state, main_state, count = state

        def warm(_):
            out, new = adam.update(updates, adam_state, params)
            return out, (new, main_state, count + 1)

        def proper(_):
            out, new = main.update(updates, main_state, params, **extra)
            return out, (adam_state, new, count + 1)

        return jax.lax.cond(count < warmup, warm, proper, None)

    return optax.GradientTransformationExtraArgs(init, update)


def _projects(method: MAP, even) -> bool:
    """Does this method hold the ``even`` sites' coordinates at their kink (L-BFGS only: Adam, as in
    `MAP.seed`, runs as it always has)?"""
    return bool(even) and method.optimizer == "lbfgs"


def _held_at_zero(params, gradient, even):
    """name -> bool mask: coordinates of the ``even`` sites at exactly zero with a non-negative
    (right-sided) gradient, i.e. at a minimum on the kink."""
    return {name: (value == 0) & (gradient[name] >= 0) for name, value in params.items()
            if name.removesuffix("_auto_loc") in even}


def _value_and_grad(loss, params, optimizer_state):
    """Reuse the value and gradient a line search left in the state (L-BFGS), else compute them."""
    try:
        stored = optax.tree_utils.tree_get(optimizer_state, "value") is not None
    except (KeyError, ValueError):
        stored = False
    if stored:
        return optax.value_and_grad_from_state(loss)(params, state=optimizer_state)
    return jax.value_and_grad(loss)(params)


@partial(jax.jit, static_argnames=("model", "method"))
def dfirl_init(data, context, *, model, method: MAP = MAP(), init_values: dict | None = None, key=None) -> DFIRLState:
    """The state at the model's start: ``init_values`` (site -> constrained value, as a model's
    ``init_values(data, context)`` returns), else the prior median (drawn with ``key``)."""
    params, _, _ = _objective(model, data, context, key, init_values)
    leaf = jax.tree_util.tree_leaves(params)[0]
    return DFIRLState(
        params=params,
        optimizer_state=_transformation(method).init(params),
        recent_losses=jnp.full((LOSS_WINDOW,), jnp.inf, leaf.dtype),
        step=jnp.zeros((), jnp.int32),
        stop=jnp.zeros((), jnp.int32),
    )


def _stop_reason(method: MAP, loss, gradient_norm, recent_losses):
    # the largest change from any of the last LOSS_WINDOW losses, relative to the loss
    change = jnp.max(jnp.abs(recent_losses - loss)) / jnp.maximum(jnp.abs(loss), 1.0)
    reason = jnp.int32(RUNNING)
    if method.loss_tolerance is not None:
        # a change of a few rounding errors is no change (float32 cannot resolve 1e-10 of the loss)
        floor = max(method.loss_tolerance, 10 * float(jnp.finfo(loss.dtype).eps))
        reason = jnp.where(jnp.isfinite(recent_losses[0]) & (change <= floor), LOSS, reason)
    if method.tolerance is not None:
        reason = jnp.where(gradient_norm <= method.tolerance, GRADIENT, reason)
    return jnp.where(jnp.isfinite(loss) & jnp.isfinite(gradient_norm), reason, NON_FINITE).astype(jnp.int32)


@partial(jax.jit, static_argnames=("model", "method", "even"))
def dfirl_step(state: DFIRLState, data, context, *, model, method: MAP = MAP(),
               even: tuple = ()) -> tuple[DFIRLState, DFIRLInfo]:
    """One optimiser update, unless the stopping rule holds at ``state`` (then ``state.stop`` says why
    and nothing else changes; a stopped state stays as it is).

    ``even``: names of sites the model's density depends on only through ``|value|`` (a model's
    `~bayes_rmab.inference.modelling.ModelSpec.even_sites`); with L-BFGS their coordinates are held at
    the kink at zero (module docstring)."""
    _, loss_fn, _ = _objective(model, data, context)
    loss, gradient = _value_and_grad(loss_fn, state.params, state.optimizer_state)
    project = _projects(method, even)
    if project:
        held = _held_at_zero(state.params, gradient, even)
        gradient = {name: jnp.where(held[name], 0, g) if name in held else g for name, g in gradient.items()}
    gradient_norm = jnp.max(jnp.stack([jnp.max(jnp.abs(g)) for g in jax.tree_util.tree_leaves(gradient)]))
    reason = jnp.where(state.stop != RUNNING, state.stop, _stop_reason(method, loss, gradient_norm, state.recent_losses))
    running = reason == RUNNING

    def projected(old, params):
        # across zero, or from zero to the negative side (its mirror image): exactly zero
        crossed = {name: (old[name] * params[name] < 0) | ((old[name] == 0) & (params[name] < 0)) for name in held}
        return {name: jnp.where(crossed[name], 0, p) if name in crossed else p for name, p in params.items()}

    def line_search_loss(params):
        # the loss at the projected point, with the gradient there (straight through the projection):
        # what the line search stores is then the value and gradient at the point the step ends on
        target = projected(state.params, params)
        return loss_fn(jax.tree.map(lambda p, t: p + jax.lax.stop_gradient(t - p), params, target))

    def advance(_):
        updates, optimizer_state = _transformation(method).update(
            gradient, state.optimizer_state, state.params, value=loss, grad=gradient,
            value_fn=line_search_loss if project else loss_fn,
        )
        params = optax.apply_updates(state.params, updates)
        if project:
            params = projected(state.params, params)
        return params, optimizer_state

    params, optimizer_state = jax.lax.cond(running, advance, lambda _: (state.params, state.optimizer_state), None)
    step = state.step + running.astype(jnp.int32)
    reason = jnp.where(running & (step >= method.max_epochs), MAX_EPOCHS, reason).astype(jnp.int32)
    recent_losses = jnp.where(running, jnp.append(state.recent_losses[1:], loss), state.recent_losses)
    return DFIRLState(params, optimizer_state, recent_losses, step, reason), DFIRLInfo(loss, gradient_norm)


@partial(jax.jit, static_argnames=("model", "method", "num_steps", "even"))
def dfirl_run(state: DFIRLState, data, context, callback=None, *, model, method: MAP = MAP(),
              num_steps: int, even: tuple = ()) -> tuple[DFIRLState, DFIRLInfo]:
    """``num_steps`` calls of `dfirl_step` in one ``lax.scan``; info fields (num_steps,).  Entries after
    the stop repeat the stopped point's values: ``state.step`` (+1 when it stopped by a rule) are real.

    ``callback``: None, or a jittable function of the reward table (N, M) returning a pytree (a
    `jax.tree_util.Partial` passes arrays as arguments, so a new one reuses the compiled loop),
    evaluated after every step into ``info.tracked``.
    """

    def body(state, _):
        state, info = dfirl_step(state, data, context, model=model, method=method, even=even)
        if callback is not None:
            info = info._replace(tracked=callback(dfirl_rewards(state, data, context, model=model)))
        return state, info

    return jax.lax.scan(body, state, None, length=num_steps)


@partial(jax.jit, static_argnames="model")
def dfirl_latents(state: DFIRLState, data, context, *, model) -> dict:
    """Every sample site of the model at the state's point, in its constrained space."""
    _, _, svi = _objective(model, data, context)
    return svi.guide.median(svi.constrain_fn(state.params))


@partial(jax.jit, static_argnames="model")
def dfirl_rewards(state: DFIRLState, data, context, *, model) -> Array:
    """The reward table at the state's point.  -> (N, M)"""
    return trace_model(model, dfirl_latents(state, data, context, model=model), data, context)["rewards"]["value"]


# --- the driver of fit(method=MAP()) ---------------------------------------------------------------------
# Chunks of equal length whatever the stopping point (a stopped state stays put), so one compilation
# serves every fit of same-shaped data; between chunks Python checks the stop and moves the bar.
_CHUNK = 10


def run_map(spec: ModelSpec, data, context, key, method: MAP, *, progress_bar: bool, callback=None, mesh=None):
    """MAP by DF-IRL to its stopping rule.  Returns (latent sites, name -> (1, 1, ...) arrays; history:
    ``loss`` and ``gradient_norm`` per epoch, the callback's values at the start and after every
    update in ``tracked``, the stopping rule's record in ``attrs``).  Every result is read through
    `to_host`: whole on every process, also when the arms are split over several."""
    init_values = spec.start_values(data, context)
    data, (context, init_values) = shard_inputs(data, (context, init_values), mesh)
    state = dfirl_init(data, context, model=spec.model, method=method, init_values=init_values, key=key)
    state = shard_leading_arms(state, mesh, data.shape[-1])
    start = to_host(_tracked_at(state, data, context, callback, model=spec.model)) if callback is not None else {}
    tracker = None if callback is None else jax.tree_util.Partial(callback_values, callback)  # values as a dict
    even = spec.even_sites(context)
    infos = []
    with Progress(method.max_epochs, progress_bar, "map") as bar:
        while True:
            state, info = dfirl_run(state, data, context, tracker, model=spec.model, method=method,
                                    num_steps=min(_CHUNK, method.max_epochs), even=even)
            infos.append(to_host(info))
            bar.update(int(state.step) - bar.n)
            if int(state.stop) != RUNNING:
                break
    stop, updates = int(state.stop), int(state.step)
    # one epoch per update, and the evaluation at the final point when a rule stopped it there
    epochs = updates + (STOP_REASONS[stop] != "max_epochs")
    loss = np.concatenate([np.asarray(i.loss) for i in infos])[:epochs]
    gradient = np.concatenate([np.asarray(i.gradient_norm) for i in infos])[:epochs]
    history = {"loss": loss, "gradient_norm": gradient, "attrs": _attrs(method, STOP_REASONS[stop], updates, gradient)}
    if _projects(method, even):
        # how many coordinates ended on the kink (increments exactly zero in the monotone model)
        params = to_host(state.params)
        history["attrs"]["held_at_zero"] = int(sum(np.sum(params[f"{name}_auto_loc"] == 0)
                                                   for name in even if f"{name}_auto_loc" in state.params))
    if STOP_REASONS[stop] == "max_epochs" and method.tolerance is not None:
        # where the largest component is, for the problem's sentence: "z[978, 0]"
        components = to_host(_gradient_components(state, data, context, model=spec.model,
                                                   even=even if _projects(method, even) else ()))
        name, values = max(((n, np.abs(np.asarray(v))) for n, v in components.items()), key=lambda nv: nv[1].max())
        index = np.unravel_index(int(np.argmax(values)), values.shape)
        history["attrs"]["largest_gradient_at"] = f"{name.removesuffix('_auto_loc')}[{', '.join(map(str, index))}]"
    if callback is not None:
        # the values at the start, then after each update (the updates come first; a stopped step repeats)
        history["tracked"] = {
            name: np.concatenate([np.asarray(value)[None]] + [np.asarray(i.tracked[name]) for i in infos])[: 1 + updates]
            for name, value in start.items()
        }
    latents = to_host(dfirl_latents(state, data, context, model=spec.model))
    return {name: np.asarray(value)[None, None] for name, value in latents.items()}, history


def _attrs(method: MAP, stop, updates, gradient):
    attrs = dict(stop=stop, updates=updates, max_epochs=method.max_epochs, optimizer=str(settings(method)["optimizer"]),
                 warmup_epochs=method.warmup)
    attrs.update({name: getattr(method, name) for name in ("tolerance", "loss_tolerance", "learning_rate")
                  if getattr(method, name) is not None})
    if gradient.size:
        attrs["final_gradient_norm"] = float(gradient[-1])
    return attrs


@partial(jax.jit, static_argnames=("model", "even"))
def _gradient_components(state, data, context, *, model, even):
    """The gradient the stopping rule sees at ``state``: "<site>_auto_loc" -> array."""
    _, loss_fn, _ = _objective(model, data, context)
    gradient = jax.grad(loss_fn)(state.params)
    if even:  # the components held at a kink count as zero, as in the stopping rule
        held = _held_at_zero(state.params, gradient, even)
        gradient = {name: jnp.where(held[name], 0, g) if name in held else g for name, g in gradient.items()}
    return gradient


@partial(jax.jit, static_argnames="model")
def _tracked_at(state, data, context, callback, *, model):
    return callback_values(callback, dfirl_rewards(state, data, context, model=model))
