"""`diagnose`: reasons not to trust a fit, read from its InferenceData (ArviZ's R-hat and ESS for
NUTS, the loss curve for MAP and VI), as `bayes_rmab.inference.diagnostics.Problem` values."""

from __future__ import annotations

import numpy as np
import xarray as xr

from bayes_rmab.inference._arviz import az
from bayes_rmab.inference.diagnostics import Problem
from bayes_rmab.inference.results import identified

__all__ = ["diagnose", "khat_problems", "KHAT_BAD", "KHAT_SHARE"]

KHAT_BAD = 0.7  # Yao et al. (2018): above it importance sampling cannot repair the guide
# VI is "not yet" when more than this share of the arms have k above KHAT_BAD.  Not 0: each arm's k is
# estimated from `vi.DIAGNOSTIC_DRAWS` = 1000 draws to about +-0.13, so an arm whose true k is 0.5 (a
# good guide) reads above 0.7 about one time in ten
KHAT_SHARE = 0.2


def diagnose(idata, method: str, *, skip=()) -> list[Problem]:
    """Reasons not to trust a fit, each a `~bayes_rmab.inference.diagnostics.Problem` (a plain sentence with a
    ``code`` and the ``quantity`` it concerns); empty when nothing is wrong.

    Codes: ``"rhat"``, ``"one_chain"``, ``"ess_bulk"``, ``"ess_tail"``, ``"divergences"`` (NUTS; the
    quantity is the worst parameter, as ``az.summary`` labels it), ``"nonfinite_loss"``,
    ``"map_unconverged"``, ``"vi_unconverged"`` (quantity ``"loss"``), ``"vi_khat"`` (`khat_problems`).

    Checked: every posterior variable except those in ``skip`` (sites a model marks unidentified); the
    posterior holds no anchored reward.

    NUTS: R-hat above 1.01, any divergence, bulk or tail ESS below 100 per chain.  MAP: a loss that
    is not finite, a stopping rule that never held within ``max_epochs`` (with what the loss was
    doing: rising, oscillating or still falling); without a stopping rule (`MAP.seed`), a loss that
    rose, oscillated or still fell by more than 1% over the last tenth of the epochs.  VI: a loss that
    is not finite, or an ELBO whose mean over the last tenth of the steps differs from the tenth
    before by more than its Monte Carlo noise allows (3 standard errors) and by more than 0.1%; or a
    per-arm Pareto k (``fit_history["pareto_k"]``) above 0.7 for more than 20% of the arms, or a
    group-level one (``group_pareto_k``) above 0.7, or, after ``VI(correction="importance")`` or
    ``"laplace"``, the correction's (``correction_pareto_k``) above 0.7.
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
    problems = _diagnose_vi(loss)
    if "pareto_k" in history:
        arms = [str(a) for a in history["pareto_k"]["arm"].values] if "arm" in history["pareto_k"].coords else None
        group = float(history["group_pareto_k"]) if "group_pareto_k" in history else None
        problems += khat_problems(np.asarray(history["pareto_k"]), arms, group,
                                  of_arms=history.attrs.get("pareto_arms_total"))
    if "correction_pareto_k" in history and not float(history["correction_pareto_k"]) <= KHAT_BAD:
        k = float(history["correction_pareto_k"])
        problems.append(Problem(
            "vi_khat", f"VI's group-level correction fails its own check (Pareto k {k:.2f} > {KHAT_BAD}): its "
            "intervals are not to be trusted; fit with NUTS", "correction_pareto_k"))
    return problems


def khat_problems(khat, arms=None, group_khat=None, *, of_arms: int | None = None) -> list[Problem]:
    """A ``"vi_khat"`` problem when more than `KHAT_SHARE` of the arms' Pareto k (VI's per-arm
    importance ratios given the group level, `bayes_rmab.inference.importance`) exceed `KHAT_BAD`
    (quantity: the worst arm), or when the group level's does (quantity ``"group_pareto_k"``); a k that
    is not finite counts as above.  khat: (N,), or (m,) of a random subset of ``of_arms`` arms
    (`bayes_rmab.inference.vi.diagnostic_arms`, said in the sentence); group_khat: a number or None (not
    checked)."""
    khat = np.asarray(khat, dtype=float)
    bad = ~(khat <= KHAT_BAD)
    problems = []
    if group_khat is not None and not group_khat <= KHAT_BAD:
        problems.append(Problem(
            "vi_khat",
            f"VI's approximation of the group-level values fails its own check (Pareto k {group_khat:.2f} > {KHAT_BAD}): "
            "its intervals are not to be trusted; fit with NUTS", "group_pareto_k"))
    if khat.size and bad.mean() > KHAT_SHARE:
        worst = int(np.argmax(np.where(np.isnan(khat), np.inf, khat)))
        label = f"pareto_k[{arms[worst] if arms is not None else worst}]"
        checked = f"{khat.size:,} arms"
        if of_arms is not None and of_arms > khat.size:
            checked += f" checked at random among {int(of_arms):,}"
        problems.append(Problem(
            "vi_khat",
            f"VI's approximation fails its own check for {int(bad.sum())} of {checked} (Pareto k above "
            f"{KHAT_BAD} in {100 * bad.mean():.0f}% of them, > {100 * KHAT_SHARE:.0f}% allowed; up to "
            f"{np.max(khat):.2f}): its intervals are not to be trusted; fit with NUTS", label))
    return problems


def _diagnose_nuts(idata, skip):
    problems = []
    posterior = identified(idata.posterior)
    checked = posterior[[name for name in posterior.data_vars if name not in skip]]
    chains = posterior.sizes["chain"]
    if chains > 1:
        worst_rhat, worst = _extreme(az.rhat(checked), largest=True)
        if not worst_rhat <= 1.01:
            problems.append(Problem(
                "rhat", f"R-hat up to {worst_rhat:.3f} (> 1.01), at {worst}: the chains disagree; run longer or "
                "reparameterise", worst))
    else:
        problems.append(Problem("one_chain", "only one chain: R-hat cannot detect non-convergence; use num_chains >= 2"))
    for method_name in ("bulk", "tail"):
        lowest, worst = _extreme(az.ess(checked, method=method_name), largest=False)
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
        if "largest_gradient_at" in attrs:
            rule = f" at {attrs['largest_gradient_at']}" + rule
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
