"""What `fit` returns and writes: a `FitResult` around an ArviZ InferenceData, its NetCDF file, and
`FitWarning`, the warning of a fit whose numbers should not be trusted as they stand."""

from __future__ import annotations

import contextlib
import dataclasses
import warnings
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from bayes_rmab.core.files import atomic_path
from bayes_rmab.inference._arviz import az
from bayes_rmab.inference.diagnostics import Problem, problems_from_json
from bayes_rmab.inference.storage import storage_notes, write_netcdf

__all__ = ["FitResult", "FitWarning", "load_fit", "identified"]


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
            fixed state-0 reward), ``true_rewards`` when known, and ``observed`` (1 where the experts
            reviewed the decision) for a partial review, where ``actions`` holds a placeholder 0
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
        return _draws(self.reward_table())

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
        return _draws(self.idata.posterior["transitions"])

    @property
    def transition_mode(self) -> str:
        """How the fit treated the transitions: ``"fixed"``, ``"hierarchical"``, ``"joint"`` or ``"cut"``
        (the mode of ``fit(transition_mode=...)``; `transition_draws` holds the transitions themselves)."""
        return str(self.idata.posterior.attrs.get("bayes_rmab_transitions", "fixed"))

    @property
    def calls_help(self) -> bool:
        """Whether the fit assumed that a call never lowers engagement (``fit(calls_help=...)``)."""
        return bool(self.idata.posterior.attrs.get("bayes_rmab_calls_help", 0))

    @property
    def storage_notes(self) -> tuple[str, ...]:
        """What the posterior left out or thinned to keep its file bounded, in words (empty: everything
        kept; `bayes_rmab.inference.storage`).  `summary`'s table carries them in ``attrs["storage"]``."""
        return storage_notes(self.idata.posterior)

    def summary(self, var_names=("rewards",), **kwargs):
        """ArviZ summary table of ``var_names`` and of every parameter a diagnostic flagged.

        Identified quantities only (the posterior holds no anchored reward).  The interval is the
        report's 90% equal-tailed one (columns ``eti_5%`` and ``eti_95%``: the 5% and 95% posterior
        quantiles), in place of ArviZ's 94% HDI unless ``hdi_prob`` is passed.  A flagged parameter
        outside ``var_names`` (``Problem.quantity``, e.g. ``group_spread[high]``) adds its own row, so
        the table shows what the diagnostics complain about.  One chain (VI): no ``r_hat``; MAP (one
        draw): the ``mean`` column only, the point itself.  What the file thinned or left out
        (`storage_notes`) is in the table's ``attrs["storage"]`` and is printed by ``str(result)``.
        """
        posterior = identified(self.idata.posterior)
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

        table = table[[shown(label) for label in table.index]]
        table.attrs["storage"] = list(self.storage_notes)
        return table

    def save(self, path: str | Path, *, overwrite: bool = False) -> Path:
        """Write the InferenceData to NetCDF, atomically, compressed without loss, and the draws as
        float32 when the posterior was thinned (`bayes_rmab.inference.storage.write_netcdf`); refuses
        to overwrite unless asked."""
        with atomic_path(path, overwrite=overwrite) as temporary:
            write_netcdf(self.idata, str(temporary), float32=bool(self.storage_notes))
        return Path(path)

    def __str__(self) -> str:
        posterior = self.idata.posterior
        lines = [
            f"bayes-rmab fit: model={self.model!r}, method={self.method!r}, "
            f"{posterior.sizes['chain']} chain(s) x {posterior.sizes['draw']} draw(s), "
            f"N={posterior.sizes['arm']} arms, M={posterior.sizes['state']} states",
        ]
        lines += [f"  stored: {note}" for note in self.storage_notes]
        lines += [f"  warning: {problem}" for problem in self.problems] or ["  diagnostics: no problems found"]
        return "\n".join(lines)


def _draws(variable) -> np.ndarray:
    """(chain, draw, ...) -> (chain * draw, ...), chain by chain: the order of ``stack(sample=("chain", "draw"))``
    without its index (which took 13 times the array's memory and 8 times its time for the transitions of
    N = 10,000 arms)."""
    values = variable.transpose("chain", "draw", ...).values
    return values.reshape((-1,) + values.shape[2:])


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


def identified(posterior):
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
    ArviZ logs through its own ``Logger("arviz")``, not one from `logging.getLogger`; a filter, not
    its level: such a logger's cache of enabled levels is not cleared by ``setLevel``, so a level
    set after its first warning would not take."""
    import logging

    logger = getattr(az, "_log", None) or logging.getLogger("arviz")
    if not enabled:
        yield
        return
    quiet = _BelowError()
    logger.addFilter(quiet)
    try:
        yield
    finally:
        logger.removeFilter(quiet)


class _BelowError:
    """A logging filter that drops the records below ERROR."""

    def filter(self, record) -> bool:
        import logging

        return record.levelno >= logging.ERROR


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
