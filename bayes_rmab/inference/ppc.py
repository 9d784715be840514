"""Posterior predictive checks: would an expert with these rewards have made the observed calls?

For each of ``num_draws`` posterior reward tables the soft Whittle policy is evaluated at the
*observed* state of every (trajectory, step, arm), actions are simulated from it with the fit's
observation model (``"bernoulli"``: independent pulls with the soft top-k probabilities, the seed's
Eq. 7; ``"exact_k"``: exactly ``K`` arms per step), and summary statistics of the simulated actions
are set beside the same statistics of the observed ones:

* the share called (of the decisions, how many were calls) by state, and by (risk group, state) when groups are given;
* the number of calls per step, by time step and pooled, and the share of steps that pull more
  than the budget ``K`` (the budget behaviour: real experts rarely break it, Bernoulli experts do).

The states are held at their observed values, so the check is of the *policy* (which arms get
called in which state), conditional on where the arms were (so every simulated rate has the observed
one's denominator); the transitions are not checked, and a fit that inferred them is simulated at
each draw's own.  Conditioning on the states is an approximation (a pull changes the next state):
under the true rewards the p-values are close to, not exactly, uniform.

A posterior predictive p-value is the share of draws whose simulated statistic is ``>=`` the
observed one: near 0 the experts did this more often than the posterior predicts, near 1 less
often.  Statistics are discrete, so ties push p-values up (a cell where every simulation and the
observation are 0 has p = 1); read them with the interval beside them.

The simulations run a fixed-size chunk of draws at a time, and only the counts per cell and the
calls per step of each come back (`bayes_rmab.inference.ppc_simulation`), so a check's memory is
bounded at any N (1.5 GiB at N = 100,000 with the report and plan, README "Programme scale"); the
chunk size changes no result.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np
import pandas as pd

from bayes_rmab.core.data import RMABDataset
from bayes_rmab.core.csv_files import write_csv
from bayes_rmab.core.likelihood import KINDS, expert_data
from bayes_rmab.core.problem import RMAB, Trajectories
from bayes_rmab.inference.modelling import encode_groups
from bayes_rmab.inference.ppc_simulation import decision_cells, posterior_transitions, simulate_checks

__all__ = ["PPCResult", "posterior_predictive_check", "CHECKS", "COLUMNS"]

CHECKS = ("share called", "calls per step", "steps over the budget")
COLUMNS = ("check", "group", "state", "time", "decisions", "observed", "predictive_mean", "q05", "q95", "p_value")
ALL = "all"  # the group label of rows pooled over every arm


@dataclasses.dataclass(frozen=True, eq=False)
class PPCResult:
    """The outcome of `posterior_predictive_check`.

    Attributes
    ----------
    table : pandas.DataFrame
        One row per checked statistic, columns `COLUMNS`:

        ``check``
            ``"share called"`` (share of decisions that were pulls), ``"calls per step"`` (mean number
            of arms pulled per step) or ``"steps over the budget"`` (share of steps pulling more than K)
        ``group``
            risk group, or ``"all"`` for rows pooled over every arm
        ``state``
            state label (the fit's ``state`` coordinate) of a pull-rate row; missing otherwise
        ``time``
            decision step of a per-step row; missing where pooled over steps
        ``decisions``
            how many arm-decisions (share called) or steps (the other checks) the statistic averages
        ``observed``, ``predictive_mean``, ``q05``, ``q95``
            the observed statistic, and the mean and 5% / 95% quantiles of its simulated values
        ``p_value``
            share of draws with simulated statistic ``>=`` observed

        Cells without decisions (a state never visited) have NaN statistics.
    simulated : (num_draws, len(table)) float array
        The simulated statistic of every draw, column ``r`` for row ``r`` of ``table``.
    observed_pulls : (J, H) int array
        Arms pulled at each observed step.
    simulated_pulls : (num_draws, J, H) int array
        Arms pulled at each step of each simulation.
    draws : (num_draws,) int array
        Which posterior draw (in ``FitResult.reward_draws()`` order) each simulation used; a
        posterior with fewer draws than ``num_draws`` (MAP has one) is cycled through.
    budget : int
    kind, temperature, seed
        The observation model, temperature and seed of the simulations.
    """

    table: pd.DataFrame
    simulated: np.ndarray
    observed_pulls: np.ndarray
    simulated_pulls: np.ndarray
    draws: np.ndarray
    budget: int
    kind: str
    temperature: float
    seed: int

    @property
    def rates(self) -> pd.DataFrame:
        """The ``"share called"`` rows of ``table``."""
        return self.table[self.table["check"] == "share called"]

    @property
    def pulls(self) -> pd.DataFrame:
        """The ``"calls per step"`` rows of ``table`` (per step, then pooled)."""
        return self.table[self.table["check"] == "calls per step"]

    @property
    def counted(self) -> np.ndarray:
        """(rows,) bool: the rows a verdict counts.  Under ``kind="bernoulli"`` every row but ``"steps over
        the budget"``: that observation model (the seed's Eq. 7) decides each arm separately and does not
        keep the budget by design, so the row describes the observation model, not the rewards."""
        counted = np.ones(len(self.table), bool)
        if self.kind == "bernoulli":
            counted &= (self.table["check"] != "steps over the budget").to_numpy()
        return counted

    def flagged(self, level: float = 0.05) -> pd.DataFrame:
        """Rows whose observed statistic lies in either far tail of its predictive distribution.

        Two-sided at ``level``: flagged when ``P(simulated >= observed) < level / 2`` (``p_value``, the
        observation unusually high) or ``P(simulated <= observed) < level / 2`` (unusually low).  The
        second tail is counted separately, rather than as ``1 - p_value``, so that a statistic every
        simulation reproduces exactly (p = 1 by ties, e.g. K pulls per step under ``exact_k``) is
        not flagged.
        """
        observed = self.table["observed"].to_numpy(dtype=float)
        present = np.isfinite(observed)
        with np.errstate(invalid="ignore"):
            high = (self.simulated >= observed).mean(axis=0) < level / 2
            low = (self.simulated <= observed).mean(axis=0) < level / 2
        bottom, top = self.predicted_range(level)
        return self.table.assign(low=bottom, high=top)[present & (high | low)]

    def predicted_range(self, level: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
        """(rows,) each number's range at ``level``: an observation outside it, and only such, is `flagged`.

        The ``ceil(level/2 D)``-th smallest and largest of the ``D`` simulations: the smallest value with
        at least ``level/2`` of them at or below it, and the largest with at least ``level/2`` at or above.
        """
        simulated = np.asarray(self.simulated, dtype=np.float64)
        d = simulated.shape[0]
        k = max(1, math.ceil(level / 2 * d - 1e-9))
        ordered = np.sort(simulated, axis=0)
        return ordered[k - 1], ordered[d - k]

    def to_csv(self, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Write ``table`` as CSV, atomically, group and state names safe for a spreadsheet
        (`bayes_rmab.core.csv_files.write_csv`); refuses to overwrite unless asked."""
        return write_csv(path, list(self.table.columns), self.table.itertuples(index=False, name=None),
                         overwrite=overwrite)

    def plot(self, ax=None):
        """Observed shares called (points) over their 90% predictive intervals, by state and group.

        Draws on ``ax`` when given, else on a new figure (no pyplot state, so any backend works);
        returns the figure.  Observed points outside the interval are drawn in red.
        """
        rows = self.rates
        pooled_only = bool((rows["group"] == ALL).all())
        labels = [f"{state}" if pooled_only else f"{group}\n{state}" for group, state in zip(rows["group"], rows["state"])]
        figure, ax = _axes(ax, width=max(4.0, 0.6 * len(rows) + 1.5))
        _intervals(ax, np.arange(len(rows)), rows)
        ax.set_xticks(np.arange(len(rows)), labels)
        ax.set_xlabel("state" if pooled_only else "risk group / state")
        ax.set_ylabel("share called")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"Posterior predictive check: pull rate ({len(self.draws)} draws, kind={self.kind!r})")
        return figure

    def plot_pulls(self, ax=None):
        """Observed mean calls per step against the predictive interval, by time step, with the budget."""
        rows = self.pulls
        rows = rows[rows["time"].notna()]
        figure, ax = _axes(ax, width=6.0)
        _intervals(ax, rows["time"].to_numpy(dtype=float), rows)
        ax.axhline(self.budget, color="black", linestyle=":", linewidth=1, label=f"budget K={self.budget}")
        ax.set_xlabel("decision step")
        ax.set_ylabel("calls per step (mean over trajectories)")
        ax.set_title("Posterior predictive check: calls per step")
        ax.legend(loc="best", fontsize="small")
        return figure

    def __str__(self) -> str:
        flagged = self.flagged()
        lines = [
            f"bayes-rmab posterior predictive check: {len(self.draws)} draws, kind={self.kind!r}, "
            f"temperature={self.temperature:g}, {len(self.table)} statistics",
        ]
        if flagged.empty:
            lines.append("  no statistic in a far tail (two-sided 5%) of its predictive distribution")
        else:
            lines.append(
                f"  {len(flagged)} of {len(self.table)} statistics in a far tail (two-sided 5%) of their predictive "
                "distributions; about 5% land there by chance"
            )
        for _, row in flagged.iterrows():
            where = ", ".join(
                f"{name}={row[name]}" for name in ("group", "state", "time") if not pd.isna(row[name])
            )
            lines.append(
                f"  flagged: {row['check']} ({where}): observed {row['observed']:.3g}, predicted "
                f"{row['predictive_mean']:.3g} [{row['q05']:.3g}, {row['q95']:.3g}], p = {row['p_value']:.3f}"
            )
        return "\n".join(lines)


def posterior_predictive_check(
    result,
    problem: RMAB | RMABDataset,
    trajectories: Trajectories | None = None,
    *,
    groups=None,
    num_draws: int = 200,
    seed: int = 0,
    chunk: int | None = None,
) -> PPCResult:
    """Simulate expert actions from the posterior at the observed states and compare them with the data.

    Parameters
    ----------
    result : FitResult (anything with ``idata`` and ``reward_draws()``); the temperature and kind
        come from ``result.idata.posterior.attrs``
    problem : RMAB, or an RMABDataset (then ``trajectories`` and ``groups`` default to its
        trajectories and risk groups)
    trajectories : Trajectories (J, H, N); the fitted ones, or held-out ones
    groups : (N,) risk-group labels; adds pull rates by (group, state)
    num_draws : simulations; a posterior with more draws is subsampled without replacement, one with
        fewer (MAP) is cycled through
    seed : the draw subsample and every simulated action follow from it
    chunk : simulations run together (memory grows with it, the results do not change); None: as many as
        keep 2**24 simulated decisions (`bayes_rmab.inference.ppc_simulation`)

    Returns
    -------
    PPCResult
    """
    if isinstance(problem, RMABDataset):
        dataset = problem
        problem = dataset.problem
        trajectories = dataset.trajectories if trajectories is None else trajectories
        groups = dataset.risk_groups if groups is None else groups
    if trajectories is None:
        raise ValueError("posterior_predictive_check needs trajectories (or an RMABDataset holding them)")
    if isinstance(num_draws, bool) or not isinstance(num_draws, (int, np.integer)) or num_draws < 1:
        raise ValueError(f"num_draws must be a positive integer; got {num_draws!r}")
    num_draws, seed = int(num_draws), int(seed)
    temperature, kind = _settings(result)
    n, m = problem.n_arms, problem.n_states
    reward_draws = np.asarray(result.reward_draws())
    if reward_draws.ndim != 3 or reward_draws.shape[1:] != (n, m):
        raise ValueError(
            f"the posterior's reward draws have shape {reward_draws.shape}; expected (draws, N, M) with "
            f"(N, M) = {(n, m)} to match the problem"
        )
    if not np.isfinite(reward_draws).all():
        raise ValueError("the posterior's reward draws contain NaN or infinite values")
    # exactly_k is static in the jitted simulation but unused by it: fixing it shares one compilation
    data = dataclasses.replace(expert_data(problem, trajectories), exactly_k=False)
    group_codes, group_names = _encode_groups(groups, n)
    state_labels = _state_labels(result, m)

    rng = np.random.default_rng(seed)
    available = reward_draws.shape[0]
    if available >= num_draws:
        draws = np.sort(rng.choice(available, size=num_draws, replace=False))
    else:
        draws = np.resize(np.arange(available), num_draws)
    segments, n_segments = decision_cells(data.states, group_codes, m)
    j, h, _ = data.shape
    counts, pulls, finite = simulate_checks(
        reward_draws, posterior_transitions(result, problem), draws, seed, data, segments, temperature,
        kind=kind, n_cells=n_segments, chunk=chunk,
    )
    if not finite.all():
        bad = draws[~finite]
        raise ValueError(
            f"posterior draws {np.unique(bad)[:10].tolist()} make some arms non-indexable (their Whittle "
            "indices are undefined), so the soft Whittle policy cannot be simulated for them"
        )
    if kind == "exact_k" and (pulls != problem.budget).any():
        raise RuntimeError(
            f"the exact-K sampler gave up on {int((pulls != problem.budget).sum())} simulated steps (it pulled "
            f"other than K = {problem.budget} arms; bayes_rmab.core.simulate.sample_k_subset_split); "
            "run the check again with another seed"
        )
    counts = np.asarray(counts, dtype=np.float64)  # (D, segments)
    simulated_pulls = np.asarray(pulls, dtype=np.int32)  # (D, J, H)

    actions = np.asarray(trajectories.actions)
    families = segments.shape[0] // actions.size
    observed_counts = np.bincount(segments, weights=np.tile(actions.ravel(), families), minlength=n_segments)
    decisions = np.bincount(segments, minlength=n_segments)
    observed_pulls = actions.sum(-1).astype(np.int32)  # (J, H)

    rows, observed, simulated = [], [], []

    def add(check, group, state, time, count, observed_value, simulated_values):
        rows.append(dict(check=check, group=group, state=state, time=time, decisions=int(count)))
        observed.append(observed_value)
        simulated.append(simulated_values)

    with np.errstate(invalid="ignore", divide="ignore"):
        rates = counts / decisions  # NaN where a cell has no decisions
        observed_rates = observed_counts / decisions
    for s in range(m):
        add("share called", ALL, state_labels[s], None, decisions[s], observed_rates[s], rates[:, s])
    if group_codes is not None:
        for g, name in enumerate(group_names):
            for s in range(m):
                cell = m + g * m + s
                add("share called", name, state_labels[s], None, decisions[cell], observed_rates[cell], rates[:, cell])
    for t in range(h):
        add("calls per step", ALL, None, t, j, observed_pulls[:, t].mean(), simulated_pulls[:, :, t].mean(axis=1))
    add("calls per step", ALL, None, None, j * h, observed_pulls.mean(), simulated_pulls.mean(axis=(1, 2)))
    budget = problem.budget
    add(
        "steps over the budget", ALL, None, None, j * h,
        (observed_pulls > budget).mean(), (simulated_pulls > budget).mean(axis=(1, 2)),
    )

    simulated = np.stack(simulated, axis=1)  # (D, rows)
    observed = np.asarray(observed, dtype=np.float64)
    table = pd.DataFrame(
        {
            "check": [row["check"] for row in rows],
            "group": [row["group"] for row in rows],
            "state": _state_column([row["state"] for row in rows]),
            "time": pd.array([row["time"] for row in rows], dtype="Int64"),
            "decisions": np.array([row["decisions"] for row in rows], dtype=np.int64),
        }
    )
    empty = ~np.isfinite(observed)
    with np.errstate(invalid="ignore"):
        table["observed"] = observed
        table["predictive_mean"] = simulated.mean(axis=0)
        table["q05"] = np.quantile(simulated, 0.05, axis=0)
        table["q95"] = np.quantile(simulated, 0.95, axis=0)
        table["p_value"] = np.where(empty, np.nan, (simulated >= observed).mean(axis=0))
    return PPCResult(
        table=table[list(COLUMNS)],
        simulated=simulated,
        observed_pulls=observed_pulls,
        simulated_pulls=simulated_pulls,
        draws=draws,
        budget=budget,
        kind=kind,
        temperature=temperature,
        seed=seed,
    )


def _settings(result) -> tuple[float, str]:
    try:
        attrs = result.idata.posterior.attrs
    except AttributeError:
        raise TypeError(
            f"result must be a FitResult (with idata.posterior); got {type(result).__name__}"
        ) from None
    missing = [name for name in ("temperature", "kind") if name not in attrs]
    if missing:
        raise ValueError(
            f"the posterior has no {' or '.join(missing)} attribute: it was not written by bayes_rmab.fit, "
            "which records the temperature and observation model the simulation must reuse"
        )
    temperature, kind = float(attrs["temperature"]), str(attrs["kind"])
    if not temperature > 0:
        raise ValueError(f"the posterior's temperature must be positive; got {temperature!r}")
    if kind not in KINDS:
        raise ValueError(f"the posterior's kind must be one of {KINDS}; got {kind!r}")
    return temperature, kind


def _encode_groups(groups, n_arms):
    """Same codes as `fit` (`encode_groups`), with the pooled-row label reserved."""
    codes, names = encode_groups(groups, n_arms)
    if names is not None and ALL in names:
        raise ValueError(f"a risk group is named {ALL!r}, the label of the rows pooled over every arm; rename it")
    return codes, names


def _state_labels(result, n_states) -> list:
    try:
        labels = result.idata.posterior["state"].values.tolist()
    except (AttributeError, KeyError):
        return list(range(n_states))
    return labels if len(labels) == n_states else list(range(n_states))


def _state_column(values: list):
    """Integer state labels as a nullable integer column; named states as strings, None elsewhere."""
    present = [value for value in values if value is not None]
    if all(isinstance(value, (int, np.integer)) and not isinstance(value, bool) for value in present):
        return pd.array(values, dtype="Int64")
    return pd.array([None if value is None else str(value) for value in values], dtype=object)


def _axes(ax, *, width):
    if ax is not None:
        return ax.figure, ax
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width, 4.0), layout="constrained")
    return figure, figure.add_subplot()


def _intervals(ax, x, rows):
    """Predictive 90% intervals as bars, predictive means as ticks, observations as points."""
    x = np.asarray(x, dtype=float)
    low, high = rows["q05"].to_numpy(float), rows["q95"].to_numpy(float)
    observed = rows["observed"].to_numpy(float)
    ax.vlines(x, low, high, color="tab:blue", linewidth=6, alpha=0.35, label="90% predictive interval")
    ax.scatter(x, rows["predictive_mean"].to_numpy(float), marker="_", s=200, color="tab:blue", label="predictive mean")
    outside = (observed < low) | (observed > high)
    ax.scatter(x[~outside], observed[~outside], color="black", zorder=3, label="observed")
    if outside.any():
        ax.scatter(x[outside], observed[outside], color="tab:red", zorder=3, label="observed, outside interval")
    ax.legend(loc="best", fontsize="small")
