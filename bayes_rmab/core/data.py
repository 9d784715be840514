"""Dataset files: an RMAB, its expert trajectories and optional arm metadata in one NetCDF file.

The file is an ordinary NetCDF-4 file written through xarray (engine ``h5netcdf``), so it opens with
``xarray.open_dataset`` like an ArviZ posterior does::

    dimensions   arm, state, action, next_state, trajectory, time, feature
    variables    transitions  (arm, state, action, next_state)  float
                 states       (trajectory, time, arm)           int
                 actions      (trajectory, time, arm)           int, 0/1
                 observed     (trajectory, time, arm)           int8, 0/1  optional: 0 where the experts
                                                                did not review the decision (partial review)
                 risk_group   (arm,)                            str      optional
                 features     (arm, feature)                    float    optional
                 true_rewards (arm, state)                      float    optional
                 transition_counts (arm, state, action, next_state)         int    optional
                 transition_concentration (arm, state, action, next_state)  float  optional
                 group_transitions (group, state, action, next_state)       float  optional
    coordinates  arm (arm ids), state and next_state (state names), feature (feature names),
                 group (risk groups in order of first appearance); all optional
    attributes   format = "bayes-rmab-dataset/1", budget, discount, allow_over_budget (0/1),
                 transition_prior_strength (optional), and the dataset's own ``attrs`` (provenance)

The three ``transition*`` variables record what the call logs say about the transitions (written by
``bayes-rmab ingest``): the observed counts, the Dirichlet posterior parameters of every row (the
stored ``transitions`` are their means) and the group rows each arm was shrunk toward.  A dataset
that holds ``transition_concentration`` is fitted with uncertain transitions by default.

Writes are atomic: the file is written beside the target under a temporary name, flushed to disk and
then renamed over it, so a crash leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from bayes_rmab.core.files import atomic_path
from bayes_rmab.core.problem import RMAB, Trajectories, show_value

__all__ = ["FORMAT_VERSION", "RMABDataset", "group_order", "load_dataset", "save_dataset"]

FORMAT_VERSION = "bayes-rmab-dataset/1"

_ENGINE = "h5netcdf"
_FORMAT_KEY = "format"
_RESERVED_ATTRS = (_FORMAT_KEY, "budget", "discount", "allow_over_budget", "transition_prior_strength")
# variable name -> dims, in the order they are stored
_DIMS = {
    "transitions": ("arm", "state", "action", "next_state"),
    "states": ("trajectory", "time", "arm"),
    "actions": ("trajectory", "time", "arm"),
    "observed": ("trajectory", "time", "arm"),
    "risk_group": ("arm",),
    "features": ("arm", "feature"),
    "true_rewards": ("arm", "state"),
    "transition_counts": ("arm", "state", "action", "next_state"),
    "transition_concentration": ("arm", "state", "action", "next_state"),
    "group_transitions": ("group", "state", "action", "next_state"),
}
_COORDS = ("arm", "state", "next_state", "feature", "group")
_TRANSITION_FIELDS = ("transition_counts", "transition_concentration", "group_transitions")
_INT64 = np.iinfo(np.int64)


@dataclass(frozen=True, eq=False)
class RMABDataset:
    """An RMAB, expert trajectories on it, and what is known about its arms.

    Every array is copied and made read-only at construction, and every shape is checked against the
    problem, so a dataset that exists is a consistent one.

    Parameters
    ----------
    problem : RMAB
        Transitions ``(N, M, 2, M)``, budget and discount.
    trajectories : Trajectories
        States and actions ``(J, H, N)``; checked against ``problem`` (arm count, state range, budget).
    arm_ids : (N,) strings or integers, optional
        A unique label per arm (beneficiary id); the ``arm`` coordinate of the file.
    state_names : (M,) strings, optional
        A unique name per state (``"engaging"``, ...); the ``state`` coordinate of the file.
    risk_groups : (N,) strings, optional
        Each arm's risk group.
    features : (N, F) float array, optional
        Finite covariates per arm.
    feature_names : (F,) strings, optional
        A unique name per feature column; only with ``features``.
    true_rewards : (N, M) float array, optional
        The rewards that generated synthetic data, for checking a posterior against.
    transition_counts : (N, M, 2, M) non-negative integers, optional
        Observed transitions ``[arm, state, action, next_state]`` in the call logs.
    transition_concentration : (N, M, 2, M) positive floats, optional
        Dirichlet posterior parameters of each transition row; the problem's transitions must be
        their means (row / row sum), and at least the counts where both are given.
    group_transitions : (G, M, 2, M), optional
        The rows each risk group's arms were shrunk toward, groups in order of first appearance in
        ``risk_groups`` (needs ``risk_groups``).
    transition_prior_strength : positive float, optional
        Pseudo-observations of the group row in each arm's Dirichlet prior.
    attrs : dict of str to str, int or float
        Provenance, e.g. ``{"expert": "whittle policy, temperature 0.1", "seed": 3}``.  Keys
        ``format``, ``budget``, ``discount`` and ``allow_over_budget`` are reserved.
    """

    problem: RMAB
    trajectories: Trajectories
    arm_ids: np.ndarray | None = None
    state_names: np.ndarray | None = None
    risk_groups: np.ndarray | None = None
    features: np.ndarray | None = None
    feature_names: np.ndarray | None = None
    true_rewards: np.ndarray | None = None
    transition_counts: np.ndarray | None = None
    transition_concentration: np.ndarray | None = None
    group_transitions: np.ndarray | None = None
    transition_prior_strength: float | None = None
    attrs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.problem, RMAB):
            raise TypeError(f"problem must be an RMAB; got {type(self.problem).__name__}")
        if not isinstance(self.trajectories, Trajectories):
            raise TypeError(f"trajectories must be Trajectories; got {type(self.trajectories).__name__}")
        self.trajectories.check_against(self.problem)
        n_arms, n_states = self.problem.n_arms, self.problem.n_states
        arm_ids = self.arm_ids
        if arm_ids is not None:
            arm_ids = _labels(arm_ids, "arm_ids", allow_int=True)
            _check_length(arm_ids, "arm_ids", n_arms, f"the problem has N={n_arms} arms")
            _check_unique(arm_ids, "arm_ids")
        state_names = self.state_names
        if state_names is not None:
            state_names = _labels(state_names, "state_names")
            _check_length(state_names, "state_names", n_states, f"the problem has M={n_states} states")
            _check_unique(state_names, "state_names")
        risk_groups = self.risk_groups
        if risk_groups is not None:
            risk_groups = _labels(risk_groups, "risk_groups")
            _check_length(risk_groups, "risk_groups", n_arms, f"the problem has N={n_arms} arms")
        features = self.features
        if features is not None:
            features = _finite_matrix(features, "features", "(N, F)")
            if features.shape[0] != n_arms:
                raise ValueError(
                    f"features has {features.shape[0]} rows but the problem has N={n_arms} arms; "
                    f"features are (N, F), one row per arm"
                )
        feature_names = self.feature_names
        if feature_names is not None:
            if features is None:
                raise ValueError("feature_names is given but features is None; names need the (N, F) features")
            feature_names = _labels(feature_names, "feature_names")
            n_features = features.shape[1]
            _check_length(feature_names, "feature_names", n_features, f"features has F={n_features} columns")
            _check_unique(feature_names, "feature_names")
        true_rewards = self.true_rewards
        if true_rewards is not None:
            true_rewards = _finite_matrix(true_rewards, "true_rewards", "(N, M)")
            if true_rewards.shape != (n_arms, n_states):
                raise ValueError(
                    f"true_rewards has shape {true_rewards.shape} but the problem has (N, M) = {(n_arms, n_states)}"
                )
        counts, concentration, group_rows = _check_transition_record(self, risk_groups)
        strength = self.transition_prior_strength
        if strength is not None:
            if isinstance(strength, (bool, np.bool_)) or not isinstance(strength, (int, float, np.integer, np.floating)) \
                    or not (np.isfinite(strength) and strength > 0):
                raise ValueError(f"transition_prior_strength must be a positive number; got {strength!r}")
            object.__setattr__(self, "transition_prior_strength", float(strength))
        for name, value in [
            ("arm_ids", arm_ids),
            ("state_names", state_names),
            ("risk_groups", risk_groups),
            ("features", features),
            ("feature_names", feature_names),
            ("true_rewards", true_rewards),
            ("transition_counts", counts),
            ("transition_concentration", concentration),
            ("group_transitions", group_rows),
        ]:
            if value is not None:
                value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "attrs", _clean_attrs(self.attrs))

    def to_xarray(self) -> xr.Dataset:
        """This dataset as an ``xarray.Dataset`` in the file layout (writable copies of the arrays)."""
        problem, trajectories = self.problem, self.trajectories
        data_vars = {
            "transitions": (_DIMS["transitions"], problem.transitions.copy()),
            "states": (_DIMS["states"], trajectories.states.copy()),
            "actions": (_DIMS["actions"], trajectories.actions.copy()),
        }
        if trajectories.observed is not None:
            # NetCDF has no boolean type: 1 reviewed, 0 not reviewed (the action there is a placeholder 0)
            data_vars["observed"] = (_DIMS["observed"], trajectories.observed.astype(np.int8))
        if self.risk_groups is not None:
            data_vars["risk_group"] = (_DIMS["risk_group"], self.risk_groups.copy())
        if self.features is not None:
            data_vars["features"] = (_DIMS["features"], self.features.copy())
        if self.true_rewards is not None:
            data_vars["true_rewards"] = (_DIMS["true_rewards"], self.true_rewards.copy())
        for name in _TRANSITION_FIELDS:
            if getattr(self, name) is not None:
                data_vars[name] = (_DIMS[name], getattr(self, name).copy())
        coords = {}
        if self.group_transitions is not None:
            coords["group"] = group_order(self.risk_groups)
        if self.arm_ids is not None:
            coords["arm"] = self.arm_ids.copy()
        if self.state_names is not None:
            coords["state"] = self.state_names.copy()
            coords["next_state"] = self.state_names.copy()
        if self.feature_names is not None:
            coords["feature"] = self.feature_names.copy()
        attrs = {
            _FORMAT_KEY: FORMAT_VERSION,
            "budget": problem.budget,
            "discount": problem.discount,
            # NetCDF has no boolean attributes
            "allow_over_budget": int(trajectories.allow_over_budget),
            **({} if self.transition_prior_strength is None else {"transition_prior_strength": self.transition_prior_strength}),
            **self.attrs,
        }
        return xr.Dataset(data_vars, coords=coords, attrs=attrs)

    @classmethod
    def from_xarray(cls, ds: xr.Dataset) -> "RMABDataset":
        """Read the file layout back; every field is validated as at construction.

        Variables stored with their dims in another order are transposed.  Variables this format does not
        know are ignored with a warning.
        """
        if not isinstance(ds, xr.Dataset):
            raise TypeError(f"expected an xarray.Dataset; got {type(ds).__name__}")
        version = ds.attrs.get(_FORMAT_KEY)
        if version is None:
            raise ValueError(
                f"not a bayes-rmab dataset: attribute {_FORMAT_KEY!r} is missing (expected {FORMAT_VERSION!r})"
            )
        if version != FORMAT_VERSION:
            raise ValueError(
                f"dataset format {version!r} is not supported; this version of bayes-rmab reads {FORMAT_VERSION!r}"
            )
        for name in ("budget", "discount"):
            if name not in ds.attrs:
                raise ValueError(f"dataset attribute {name!r} is missing")
        unknown = sorted(str(name) for name in ds.variables if name not in _DIMS and name not in _COORDS)
        if unknown:
            warnings.warn(f"ignoring variables that a {FORMAT_VERSION} dataset does not hold: {unknown}", stacklevel=2)
        problem = RMAB(_variable(ds, "transitions"), ds.attrs["budget"], ds.attrs["discount"])
        trajectories = Trajectories.for_problem(
            problem,
            _variable(ds, "states"),
            _variable(ds, "actions"),
            allow_over_budget=_flag(ds.attrs.get("allow_over_budget", 0), "allow_over_budget"),
            observed=_variable(ds, "observed", required=False),
        )
        state_names = _coordinate(ds, "state")
        next_state_names = _coordinate(ds, "next_state")
        if next_state_names is not None and (state_names is None or not np.array_equal(state_names, next_state_names)):
            raise ValueError(
                f"coordinate 'next_state' {next_state_names.tolist()} does not match coordinate 'state' "
                f"{None if state_names is None else state_names.tolist()}; both name the same states"
            )
        return cls(
            problem,
            trajectories,
            arm_ids=_coordinate(ds, "arm"),
            state_names=state_names,
            risk_groups=_variable(ds, "risk_group", required=False),
            features=_variable(ds, "features", required=False),
            feature_names=_coordinate(ds, "feature"),
            true_rewards=_variable(ds, "true_rewards", required=False),
            **{name: _variable(ds, name, required=False) for name in _TRANSITION_FIELDS},
            transition_prior_strength=ds.attrs.get("transition_prior_strength"),
            attrs={key: value for key, value in ds.attrs.items() if key not in _RESERVED_ATTRS},
        )

    def __repr__(self) -> str:
        optional = [
            name
            for name in ("arm_ids", "state_names", "risk_groups", "features", "feature_names", "true_rewards",
                         *_TRANSITION_FIELDS)
            if getattr(self, name) is not None
        ]
        return f"RMABDataset({self.problem!r}, {self.trajectories!r}, with={optional}, attrs={sorted(self.attrs)})"


def save_dataset(dataset: RMABDataset, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write ``dataset`` to the NetCDF file ``path``, atomically.

    The file is written under a temporary name in the same directory and renamed to ``path`` only once
    complete; on any error the temporary file is removed and an existing ``path`` is left as it was.

    Parameters
    ----------
    dataset : RMABDataset
    path : str or path-like
    overwrite : bool
        Replace an existing file at ``path``; without it that is a ``FileExistsError``.

    Returns
    -------
    Path
        ``path``.
    """
    if not isinstance(dataset, RMABDataset):
        raise TypeError(f"dataset must be an RMABDataset; got {type(dataset).__name__}")
    ds = dataset.to_xarray()
    encoding = {name: {"zlib": True, "complevel": 4} for name in ("states", "actions", "observed") if name in ds}
    with atomic_path(path, overwrite=overwrite) as temporary:
        ds.to_netcdf(temporary, engine=_ENGINE, encoding=encoding)
    return Path(path)


def load_dataset(path: str | os.PathLike) -> RMABDataset:
    """Read a dataset written by `save_dataset`; validated as at construction."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no dataset file at {str(path)!r}")
    try:
        with xr.open_dataset(path, engine=_ENGINE) as ds:
            ds.load()
    except PermissionError:
        raise
    except OSError as error:
        from bayes_rmab.core.files import describe_file

        _, words = describe_file(path)
        raise ValueError(f"could not read {str(path)!r} as a NetCDF-4 (HDF5) file: it is {words}") from error
    try:
        return RMABDataset.from_xarray(ds)
    except ValueError as error:
        from bayes_rmab.core.files import describe_file

        # the file's name in the message, and the likeliest mistake (the posterior given for the dataset) named
        kind, words = describe_file(path)
        hint = f"; it is {words}, and the dataset comes from 'bayes-rmab ingest' or 'simulate'" if kind in (
            "posterior", "inferencedata") else ""
        raise ValueError(f"{str(path)!r}: {error}{hint}") from error


def group_order(groups) -> list:
    """The distinct risk groups (N,) -> list of G, in order of first appearance, as the user wrote them.

    The library's one group order: group codes (`bayes_rmab.inference.modelling.encode_groups`), the ``group``
    coordinate of datasets and posteriors, and the report's tables all follow it.
    """
    groups = np.asarray(groups)
    _, first = np.unique(groups, return_index=True)
    return groups[np.sort(first)].tolist()  # Python values: "10" stays a str, not np.str_


def _check_transition_record(dataset: RMABDataset, risk_groups):
    """Validate the call logs' record of the transitions; (counts, concentration, group rows) copies or None."""
    shape = dataset.problem.transitions.shape
    counts = concentration = group_rows = None
    if dataset.transition_counts is not None:
        counts = _array_of_shape(dataset.transition_counts, "transition_counts", shape, "(N, M, 2, M)")
        _first_bad(counts < 0, counts, "transition_counts", "is negative; counts of observed transitions are >= 0")
        _first_bad(counts != np.round(counts), counts, "transition_counts", "is not a whole number")
        counts = counts.astype(np.int64)
    if dataset.transition_concentration is not None:
        concentration = _array_of_shape(dataset.transition_concentration, "transition_concentration", shape, "(N, M, 2, M)")
        _first_bad(~(concentration > 0), concentration, "transition_concentration",
                   "is not positive; Dirichlet parameters are > 0")
        means = concentration / concentration.sum(-1, keepdims=True)
        off = np.abs(means - dataset.problem.transitions).max(-1) > 1e-6
        if off.any():
            arm, state, action = np.argwhere(off)[0]
            raise ValueError(
                f"transition_concentration[{arm}, {state}, {action}, :] has mean "
                f"{np.round(means[arm, state, action], 6).tolist()} but transitions[{arm}, {state}, {action}, :] = "
                f"{np.round(dataset.problem.transitions[arm, state, action], 6).tolist()} ({int(off.sum())} rows "
                "like this); the stored transitions must be the Dirichlet means"
            )
        if counts is not None:
            _first_bad(concentration < counts, concentration, "transition_concentration",
                       "is below the observed count there; a posterior parameter is prior + count")
    if dataset.group_transitions is not None:
        if risk_groups is None:
            raise ValueError("group_transitions is given but risk_groups is None; group rows need the groups")
        n_groups = len(group_order(risk_groups))
        group_rows = _array_of_shape(dataset.group_transitions, "group_transitions", (n_groups, *shape[1:]),
                                     f"(G, M, 2, M) with G={n_groups} risk groups")
        _first_bad((group_rows < 0) | (np.abs(group_rows.sum(-1, keepdims=True) - 1) > 1e-6) | ~np.isfinite(group_rows),
                   group_rows, "group_transitions", "is not in a row of probabilities summing to 1")
    return counts, concentration, group_rows


def _array_of_shape(values, name: str, shape: tuple, words: str) -> np.ndarray:
    array = np.array(values, copy=True)
    if array.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be a numeric array; got dtype {array.dtype}")
    if array.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {words} = {tuple(shape)}; got {array.shape}")
    array = array.astype(np.float64)
    _first_bad(~np.isfinite(array), array, name, "is not finite")
    return array


def _first_bad(bad: np.ndarray, array: np.ndarray, name: str, problem: str) -> None:
    """Raise naming the first flagged entry (for transition arrays: arm, state, action, next state)."""
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name}[{', '.join(map(str, where))}] = {array[where]:g} {problem} ({int(bad.sum())} entries like this)"
        )


def _labels(values, name: str, *, allow_int: bool = False) -> np.ndarray:
    """A 1-d array of strings (or, with ``allow_int``, of integers)."""
    # a list goes through dtype=object so that np.asarray cannot turn ["a", 1] into ["a", "1"]
    array = values if isinstance(values, np.ndarray) else np.array(values, dtype=object)
    if array.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional; got shape {array.shape}")
    if array.dtype.kind == "U":
        return array.copy()
    if allow_int and array.dtype.kind in "iu":
        return array.astype(np.int64)
    if array.dtype == object:
        if all(isinstance(value, str) for value in array):
            return array.astype(str)
        if allow_int and all(isinstance(value, (int, np.integer)) and not isinstance(value, bool) for value in array):
            return array.astype(np.int64)
    what = "strings or integers" if allow_int else "strings"
    raise ValueError(f"{name} must be {what}; got dtype {array.dtype}")


def _check_length(array: np.ndarray, name: str, expected: int, because: str) -> None:
    if len(array) != expected:
        raise ValueError(f"{name} has {len(array)} entries but {because}")


def _check_unique(array: np.ndarray, name: str) -> None:
    values, counts = np.unique(array, return_counts=True)
    repeated = values[counts > 1]
    if repeated.size:
        raise ValueError(
            f"{name} must be unique; {repeated[0].item()!r} appears {counts[counts > 1][0]} times "
            f"({repeated.size} values like this)"
        )


def _finite_matrix(values, name: str, shape: str) -> np.ndarray:
    array = np.array(values, copy=True)
    if array.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be a real-valued numeric array; got dtype {array.dtype}")
    if array.ndim != 2:
        raise ValueError(f"{name} must have shape {shape}; got shape {array.shape}")
    array = array.astype(np.float64)
    bad = np.argwhere(~np.isfinite(array))
    if bad.size:
        row, column = bad[0]
        raise ValueError(
            f"{name}[{row}, {column}] = {array[row, column].item()!r} is not finite ({len(bad)} entries like this)"
        )
    return array


def _clean_attrs(attrs) -> dict[str, Any]:
    """A copy of ``attrs`` holding Python str, int and float only, the values a NetCDF attribute round-trips."""
    if not isinstance(attrs, dict):
        raise TypeError(f"attrs must be a dict of str to str or number; got {type(attrs).__name__}")
    clean = {}
    for key, value in attrs.items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"attrs keys must be non-empty strings; got {key!r}")
        if key in _RESERVED_ATTRS:
            raise ValueError(f"attrs key {key!r} is reserved for the dataset file ({', '.join(_RESERVED_ATTRS)})")
        if key.startswith("_"):
            raise ValueError(f"attrs key {key!r} starts with '_', which NetCDF reserves for itself")
        if isinstance(value, (bool, np.bool_)):
            raise ValueError(f"attrs[{key!r}] = {value!r} is a bool, which NetCDF cannot store; use 0/1 or a string")
        if isinstance(value, (str, np.str_)):
            clean[key] = str(value)
        elif isinstance(value, (int, np.integer)):
            if not _INT64.min <= int(value) <= _INT64.max:
                raise ValueError(f"attrs[{key!r}] = {value!r} does not fit in a 64-bit integer")
            clean[key] = int(value)
        elif isinstance(value, (float, np.floating)):
            clean[key] = float(value)
        else:
            raise ValueError(f"attrs[{key!r}] must be a str, int or float; got {type(value).__name__}")
    return clean


def _variable(ds: xr.Dataset, name: str, *, required: bool = True) -> np.ndarray | None:
    if name not in ds.variables:
        if required:
            raise ValueError(f"dataset variable {name!r} {_DIMS[name]} is missing")
        return None
    variable = ds.variables[name]
    if set(variable.dims) != set(_DIMS[name]) or len(variable.dims) != len(_DIMS[name]):
        raise ValueError(f"dataset variable {name!r} has dims {variable.dims}; expected {_DIMS[name]}")
    return np.array(variable.transpose(*_DIMS[name]).values, copy=True)


def _coordinate(ds: xr.Dataset, name: str) -> np.ndarray | None:
    if name not in ds.variables:
        return None
    variable = ds.variables[name]
    if variable.dims != (name,):
        raise ValueError(f"dataset coordinate {name!r} has dims {variable.dims}; expected ({name!r},)")
    return np.array(variable.values, copy=True)


def _flag(value, name: str) -> bool:
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, (int, np.integer)) and int(value) in (0, 1)):
        return bool(value)
    raise ValueError(f"dataset attribute {name!r} must be 0 or 1; got {show_value(value)}")
