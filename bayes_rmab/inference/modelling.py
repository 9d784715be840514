"""The contract between `fit` and a model program, and how a model is found by name or path.

A model file (see ``models/monotone.py``) is a plain Python module that defines

* ``model(data, context)``: a NumPyro program.  ``data`` is an `ExpertData`, ``context`` a
  `ModelContext`.  It samples the reward parameters, records the ``(N, M)`` table as
  ``numpyro.deterministic("rewards", ...)`` and adds `expert_factor`.  Uncertain transitions need
  nothing more: when the fit infers them (``transition_mode="hierarchical"`` or ``"joint"``), ``data.transition_prior`` holds
  their prior (`bayes_rmab.core.transition_priors`) and `expert_factor` itself adds the transition
  rows as latent variables and computes the indices from them.  A model that uses ``data.transitions``
  directly (rather than through `expert_factor`) sees the logs' posterior means; call
  `bayes_rmab.core.likelihood.with_sampled_transitions` first to see the sampled rows instead.
* ``DIMS``: a dict from site name to ArviZ dimension names (``"arm"``, ``"state"``, ``"group"``,
  ``"feature"``, ``"increment"``), used to label the InferenceData.
* optionally ``UNIDENTIFIED``: names of sites the data cannot pin down by design (e.g. the sign of
  ``z`` when the increment is ``|z|``); convergence diagnostics skip them,
* optionally ``even_sites(context) -> tuple`` of sample sites the density depends on only through
  ``|value|``, elementwise (the monotone model's ``z`` with half-normal increments ``scale * |z|``):
  MAP by L-BFGS holds such a coordinate at the kink at zero when the data push it there
  (`bayes_rmab.inference.dfirl`),
* optionally ``init_values(data, context) -> dict``: where MAP starts (default: the prior median),
* optionally ``predict(posterior, features, rng_key) -> (draws, N_new, M)`` rewards for new arms.

Helpers for model files: `rewards_from_increments` (the anchored, monotone reward table),
`spread_prior` (a bounded prior for the spread of arms around a shared level) and `encode_groups`
(the risk-group codes a model sees in ``context.groups``).  For the methods: `trace_model`, the
model run at given values of its latent sites.
"""

from __future__ import annotations

import functools
import importlib.util
import types
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bayes_rmab.core.data import group_order
from bayes_rmab.core.transition_priors import arm_sites as transition_arm_sites
from bayes_rmab.core.transition_priors import prior_sites as transition_prior_sites
from bayes_rmab.core.transition_priors import site_dims as transition_site_dims
from bayes_rmab.core.transition_priors import spread_prior
from bayes_rmab.core.transition_priors import start_values as transition_start_values

__all__ = ["ModelContext", "ModelSpec", "encode_groups", "load_model", "rewards_from_increments", "spread_prior",
           "trace_model", "BUILTIN_MODELS"]

BUILTIN_MODELS = ("monotone", "hierarchical", "features", "unconstrained")


class ModelContext(NamedTuple):
    """Everything a model needs besides the expert data."""

    temperature: float  # soft top-k temperature, reward units
    kind: str = "bernoulli"  # observation model of the likelihood
    reward_scale: float = 1.0  # prior scale of reward differences
    groups: np.ndarray | None = None  # (N,) int codes 0..G-1 of each arm's risk group
    n_groups: int = 0
    features: np.ndarray | None = None  # (N, F) beneficiary features, best standardised
    options: dict | None = None  # model-specific options, e.g. {"increment_prior": "lognormal"}

    def option(self, name: str, default: Any) -> Any:
        return (self.options or {}).get(name, default)

    def positive_option(self, name: str, default: float) -> float:
        """A model option that must be a positive number (e.g. ``max_spread``)."""
        value = self.option(name, default)
        if not (isinstance(value, (int, float)) and value > 0):
            raise ValueError(f"{name} must be a positive number; got {value!r}")
        return value


def _flatten_context(context: ModelContext):
    options = tuple(sorted((context.options or {}).items()))
    try:
        hash(options)
    except TypeError:
        raise TypeError(f"model options must be hashable values (numbers, strings, tuples); got {context.options!r}") from None
    return (context.temperature, context.reward_scale, context.groups, context.features), (
        context.kind,
        context.n_groups,
        options,
    )


def _unflatten_context(static, leaves) -> ModelContext:
    temperature, reward_scale, groups, features = leaves
    kind, n_groups, options = static
    return ModelContext(temperature, kind, reward_scale, groups, n_groups, features, dict(options) or None)


# temperature, scale, groups and features are traced (a new value reuses a compiled fit); kind,
# n_groups and options are structure
jax.tree_util.register_pytree_node(ModelContext, _flatten_context, _unflatten_context)


class ModelSpec(NamedTuple):
    """A loaded model program."""

    name: str
    model: Callable
    dims: dict
    init_values: Callable | None
    predict: Callable | None
    source: str  # the file it came from
    unidentified: tuple = ()  # sites the diagnostics skip
    even: Callable | None = None  # the model file's even_sites(context), if any

    def even_sites(self, context) -> tuple:
        """Sites the density depends on only through ``|value|`` (with these options); () if none."""
        return () if self.even is None else tuple(self.even(context))

    def start_values(self, data, context) -> dict | None:
        """Where MAP and VI start: the model's ``init_values`` and, with uncertain transitions, their
        prior's start; None: the prior median."""
        values = {**(self.init_values(data, context) if self.init_values is not None else {}),
                  **transition_start_values(data.transition_prior)}
        return values or None

    def arm_sites(self, data) -> tuple:
        """The latent sites whose leading axis is the arm axis: from the model's ``DIMS``, and the
        transition prior's (the blocks of ``VI(guide="arm_blocks")``)."""
        sites = tuple(name for name, names in self.dims.items() if names and names[0] == "arm")
        return sites + transition_arm_sites(data.transition_prior)

    def group_sites(self, data) -> tuple:
        """The latent sites whose leading axis is the risk-group axis: from the model's ``DIMS``, and the
        transition prior's (what ``VI(guide="coupled")`` couples each arm to, its own group's)."""
        dims = {**self.dims, **transition_site_dims(data.transition_prior)}
        return tuple(name for name, names in dims.items() if names and names[0] == "group")

    def arm_factors(self, data) -> tuple:
        """The factor sites with one term per arm: the transition prior's (the call logs' counts)."""
        return transition_prior_sites(data.transition_prior)


def rewards_from_increments(increments):
    """increments: (..., N, M-1) -> rewards (..., N, M) with a zero first column.

    ``R[i, 0] = 0`` removes the per-arm shift the Whittle policy cannot see; non-negative increments
    make the rewards monotone in the state.
    """
    return jnp.concatenate([jnp.zeros_like(increments[..., :1]), jnp.cumsum(increments, axis=-1)], axis=-1)


def trace_model(model: Callable, latent: dict, data, context) -> dict:
    """Every site of ``model(data, context)`` with its latent sites at ``latent`` (site -> constrained
    value): numpyro's trace, an ordered dict of site name -> site (``"value"``, ``"type"``, ``"fn"``, ...)."""
    from numpyro import handlers

    return handlers.trace(handlers.substitute(handlers.seed(model, 0), data=latent)).get_trace(data, context)


def encode_groups(groups, n_arms: int) -> tuple[np.ndarray | None, list[str] | None]:
    """Risk-group labels (N,) -> int codes (N,) and the labels (as strings), or (None, None).

    Code ``g`` is the ``g``-th group in order of first appearance (`bayes_rmab.core.data.group_order`), so
    "2" comes before "10" when the data list it first.
    """
    if groups is None:
        return None, None
    groups = np.asarray(groups)
    if groups.shape != (n_arms,):
        raise ValueError(f"groups must have one entry per arm, shape ({n_arms},); got {groups.shape}")
    labels = groups.astype(str)
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    appearance = np.argsort(np.argsort(first))  # sorted label -> its place in order of first appearance
    return appearance[inverse.reshape(-1)].astype(np.int32), group_order(labels)


def load_model(model: str | Path | types.ModuleType) -> ModelSpec:
    """A built-in model by name (``"monotone"``, ...), a path to a model file, or a module."""
    if isinstance(model, types.ModuleType):
        module = model
    elif isinstance(model, str) and model in BUILTIN_MODELS:
        module = importlib.import_module(f"bayes_rmab.models.{model}") if _installed_models() else _from_path(
            Path(__file__).resolve().parents[2] / "models" / f"{model}.py"
        )
    else:
        path = Path(model)
        if not path.suffix == ".py" or not path.is_file():
            raise ValueError(
                f"model must be one of the built-in models {BUILTIN_MODELS} or the path of a .py model file; "
                f"got {str(model)!r}"
            )
        module = _from_path(path)
    if not callable(getattr(module, "model", None)):
        raise ValueError(f"model file {getattr(module, '__file__', module)} defines no function `model(data, context)`")
    name = getattr(module, "NAME", Path(getattr(module, "__file__", "model")).stem)
    return ModelSpec(
        name=name,
        model=module.model,
        dims=dict(getattr(module, "DIMS", {})),
        init_values=getattr(module, "init_values", None),
        predict=getattr(module, "predict", None),
        source=str(getattr(module, "__file__", "")),
        unidentified=tuple(getattr(module, "UNIDENTIFIED", ())),
        even=getattr(module, "even_sites", None),
    )


def _installed_models() -> bool:
    try:
        return importlib.util.find_spec("bayes_rmab.models") is not None
    except ModuleNotFoundError:
        return False


def _from_path(path: Path) -> types.ModuleType:
    path = path.resolve()
    return _load_file(path, path.stat().st_mtime_ns)


@functools.lru_cache(maxsize=64)
def _load_file(path: Path, modified: int) -> types.ModuleType:
    """One module object per file version: its ``model`` function is a static argument of the compiled
    fits, so loading the same file again must give the same function (an edited file is reloaded)."""
    spec = importlib.util.spec_from_file_location(f"bayes_rmab_user_model_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ValueError(f"cannot load a model from {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
