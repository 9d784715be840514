"""What a fit keeps: a posterior whose size is bounded at every N, and that says what it left out.

Kept whole, a fit of N = 100,000 beneficiaries with VI's 500 draws holds 3 GB: every draw of every
site, most of them per-arm copies (each arm's transition rows, its non-centred coordinates, its
increments).  What the summary, the report and the plan read is the reward table and, when the fit
inferred them, the transitions of each draw, paired.  So, by `storage_plan`:

* **Sites.** Up to `Storage.arm_sites_max_arms` beneficiaries (10,000) every site is kept.  Above,
  the sites with an arm axis other than ``rewards`` and ``transitions`` are left out (their names are
  recorded): they are the model's coordinates (``z``, ``passive_z``, ...) and quantities that follow
  from the kept ones and the group-level sites, which are all kept.
* **Draws.** The draws of every chain are thinned evenly (the same draws for every site, so rewards
  and transitions stay paired) to the most that keeps the per-arm values of the kept sites under
  `Storage.max_values` (2**26: 256 MiB in float32), and never fewer than `Storage.min_draws` in all
  (a smaller file then loses too much: the plan's probabilities and the report's intervals come from
  these draws).  VI's draws are independent, so VI simply draws that many (`vi_draws`).
* **Per-decision arrays for ArviZ**: the pointwise log-likelihood (``az.loo``) and the posterior
  predictive actions (``az.plot_ppc``) are kept up to `Storage.pointwise_max_arms` beneficiaries
  (10,000), or at any N with ``pointwise=True`` (``bayes-rmab fit --pointwise``).  An exact-K fit's
  predictive actions are drawn by `bayes_rmab.core.simulate.sample_actions`, O(N) memory at every N K.

`StoragePlan.notes` says all of it in words; `fit` records them in the posterior's attrs
(``bayes_rmab_storage``, `storage_notes` reads them back) and the fit's summary prints them.
Diagnostics are computed before anything is thinned.

`write_netcdf` writes the file: every numeric variable of 4 KiB or more through HDF5's byte shuffle
and zlib, which lose nothing, and, for a fit whose plan thinned or left something out (a large
cohort), the draws (posterior, log-likelihood, predictive actions, sampler statistics) as float32:
JAX's default precision already; with ``jax_enable_x64`` the draws are float64, and float32 keeps 7
significant digits of them, where the summary, report and plan print 3.  A small fit's file
round-trips exactly.
"""

from __future__ import annotations

import json
import math
from typing import NamedTuple

import numpy as np


__all__ = ["Storage", "StoragePlan", "storage_plan", "vi_draws", "KEPT_ARM_SITES", "as_storage", "storage_notes",
           "write_netcdf", "COMPRESSION"]

# the per-arm sites the summary, report and plan read
KEPT_ARM_SITES = ("rewards", "transitions")


class Storage(NamedTuple):
    """How much of a fit to keep (`fit(..., storage=...)`; module docstring).

    max_values : per-arm values of the kept sites over all kept draws, at most (float32: 4 bytes each)
    min_draws : never fewer draws in all (then the bound gives way: the file grows with N)
    arm_sites_max_arms : up to this N every per-arm site is kept; above, only `KEPT_ARM_SITES`
    pointwise : the pointwise log-likelihood and predictive actions; None: up to ``pointwise_max_arms``
    pointwise_max_arms : see ``pointwise``
    """

    max_values: int = 2**26
    min_draws: int = 40
    arm_sites_max_arms: int = 10_000
    pointwise: bool | None = None
    pointwise_max_arms: int = 10_000


def as_storage(storage) -> Storage:
    """``None`` -> ``Storage()``; a `Storage` as it is."""
    if storage is None:
        return Storage()
    if not isinstance(storage, Storage):
        raise TypeError(f"storage must be a bayes_rmab Storage (or None); got {type(storage).__name__}")
    for name in ("max_values", "min_draws", "arm_sites_max_arms", "pointwise_max_arms"):
        value = getattr(storage, name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"Storage({name}=...) must be a positive integer; got {value!r}")
    return storage


class StoragePlan(NamedTuple):
    """What `storage_plan` decided for one fit."""

    draws: np.ndarray  # (kept,) indices of the kept draws of each chain, increasing
    n_draws: int  # draws per chain before thinning
    dropped: tuple[str, ...]  # sites left out
    pointwise: bool  # the pointwise log-likelihood is computed and kept
    predictive: bool  # the posterior predictive actions are simulated and kept
    notes: tuple[str, ...]  # what was thinned or left out, in words (empty: everything kept)

    @property
    def thinned(self) -> bool:
        return self.draws.size < self.n_draws


def _per_arm(shape, n_arms) -> bool:
    return len(shape) >= 1 and shape[0] == n_arms


def storage_plan(site_shapes: dict, *, chains: int, n_draws: int, n_arms: int,
                 storage: Storage | None = None, sampled: bool = False) -> StoragePlan:
    """Which sites and draws a fit keeps (module docstring).

    site_shapes : site -> shape of one draw (latent and deterministic sites, ``rewards`` as (N, M))
    chains, n_draws : the draws the method made (per chain)
    sampled : the draws are independent (VI): thinning keeps the first ones, `vi_draws` asks for no more
    """
    storage = as_storage(storage)
    dropped = ()
    if n_arms > storage.arm_sites_max_arms:
        dropped = tuple(sorted(name for name, shape in site_shapes.items()
                               if _per_arm(shape, n_arms) and name not in KEPT_ARM_SITES))
    kept_values = sum(math.prod(shape) for name, shape in site_shapes.items() if name not in dropped)
    per_chain = _kept_per_chain(storage, kept_values, chains, n_draws)
    if sampled:
        draws = np.arange(per_chain)
    else:
        draws = np.unique(np.linspace(0, n_draws - 1, per_chain).round().astype(int))
    pointwise = bool(storage.pointwise) if storage.pointwise is not None else n_arms <= storage.pointwise_max_arms
    notes = []
    if dropped:
        notes.append(f"per-arm sites left out above {storage.arm_sites_max_arms:,} beneficiaries (N = {n_arms:,}): "
                     f"{', '.join(dropped)}; they follow from the kept rewards, transitions and group-level sites")
    if draws.size < n_draws:
        how = ("the first: VI's draws are independent, so it made no more" if sampled
               else "evenly spaced; the diagnostics read every draw")
        notes.append(f"{draws.size:,} of {n_draws:,} draws per chain kept ({how}), so that the kept values "
                     f"stay under {storage.max_values:,} (Storage.max_values)")
    if not pointwise:
        notes.append(f"no pointwise log-likelihood or posterior predictive actions above {storage.pointwise_max_arms:,} "
                     "beneficiaries (fit with pointwise=True, bayes-rmab fit --pointwise, for az.loo and az.plot_ppc)")
    return StoragePlan(draws=draws, n_draws=int(n_draws), dropped=dropped, pointwise=pointwise,
                       predictive=pointwise, notes=tuple(notes))


def _kept_per_chain(storage: Storage, values_per_draw: int, chains: int, n_draws: int) -> int:
    affordable = storage.max_values // max(1, values_per_draw * chains)
    floor = -(-storage.min_draws // chains)
    return int(min(n_draws, max(affordable, floor, 1)))


def vi_draws(site_shapes: dict, *, n_arms: int, requested: int, storage: Storage | None = None) -> int:
    """How many draws VI needs to make: no more than `storage_plan` would keep of ``requested``."""
    plan = storage_plan(site_shapes, chains=1, n_draws=requested, n_arms=n_arms, storage=storage, sampled=True)
    return int(plan.draws.size)


def storage_notes(posterior) -> tuple[str, ...]:
    """What a fit's file left out or thinned, in words (`StoragePlan.notes`), from its posterior's
    attrs; ``()`` when it kept everything (or was written before the attrs existed)."""
    recorded = posterior.attrs.get("bayes_rmab_storage")
    return tuple(json.loads(recorded)) if recorded else ()


# the groups holding draws: float32 in the file (the sampler's own precision)
_FLOAT32_GROUPS = ("posterior", "log_likelihood", "posterior_predictive", "sample_stats", "prior")
# lossless: HDF5's byte shuffle (floats' exponents side by side) then zlib; 21% smaller than the raw
# float32 draws of transitions and rewards at N = 10,000, where zlib alone saves 12%
COMPRESSION = {"zlib": True, "complevel": 4, "shuffle": True}
# a smaller variable is stored contiguous: HDF5's chunk index would cost more than compression saves
_COMPRESS_MIN_BYTES = 4096


def write_netcdf(idata, path, *, compress: bool = True, float32: bool = True) -> None:
    """Write an InferenceData to ``path`` as ArviZ's ``to_netcdf`` lays it out (one NetCDF group per
    ArviZ group; `arviz.from_netcdf` reads it), with ``float32`` the float64 draws as float32 and,
    with ``compress``, every numeric variable of 4 KiB or more shuffled and zlib-compressed
    (`COMPRESSION`).  The encodings a variable read from a file carries are not reused: the file is
    laid out afresh."""
    import xarray as xr

    mode = "w"
    if idata.attrs:
        xr.Dataset(attrs=dict(idata.attrs)).to_netcdf(path, mode=mode, engine="h5netcdf")
        mode = "a"
    for group in idata.groups():
        data = idata[group].copy()
        if float32 and group in _FLOAT32_GROUPS:
            data = data.assign({name: value.astype(np.float32) for name, value in data.data_vars.items()
                                if value.dtype == np.float64})
        for variable in data.variables.values():
            variable.encoding = {}
        encoding = {name: dict(COMPRESSION) for name, value in data.variables.items()
                    if compress and value.ndim > 0 and value.dtype.kind in "biuf" and value.nbytes >= _COMPRESS_MIN_BYTES}
        data.to_netcdf(path, mode=mode, group=group, engine="h5netcdf", encoding=encoding)
        mode = "a"
