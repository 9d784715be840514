"""Helpers shared by the experiment scripts: the seed's DF-IRL settings, the scale-free (oracle)
soft-k L2 metric, the machine's load, and atomic CSV and PNG output."""

from __future__ import annotations

import csv
import os
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np

matplotlib.use("Agg")

from bayes_rmab.core.files import atomic_path  # noqa: E402
from bayes_rmab.core.metrics import soft_k_l2_from_probabilities, soft_pull_probabilities  # noqa: E402
from bayes_rmab.core.topk import soft_topk  # noqa: E402
from bayes_rmab.core.whittle import whittle  # noqa: E402

# The seed's Algorithm 1 has no prior: ``unconstrained`` puts Normal(0, reward_scale) on R[i, 1:] -
# R[i, 0]; at this scale its log density changes by < 1e-10 nats over the rewards reached here
# (|R| < 10), so the MAP is the maximum-likelihood point the seed's gradient ascent climbs to.
FLAT_REWARD_SCALE = 1e6

# Scales tried by `best_scale_soft_k_l2`: 0 (all-equal rewards, the uniform policy) and 241 values
# log-spaced from 1e-3 to 1e3 (a step of 6%).
ORACLE_SCALES = np.concatenate([[0.0], np.logspace(-3, 3, 241)])


def seed_dfirl(max_epochs: int = 30) -> dict:
    """`fit` settings of the seed's DF-IRL: no order constraint, flat prior, Adam from zero rewards,
    ``max_epochs`` epochs (Bernoulli likelihood, the seed's Eq. 7)."""
    from bayes_rmab import MAP

    return dict(model="unconstrained", method=MAP.seed(max_epochs), reward_scale=FLAT_REWARD_SCALE,
                kind="bernoulli")


def best_scale_soft_k_l2(problem, true_rewards, learned_rewards, states, *, temperature: float,
                         scales=ORACLE_SCALES) -> tuple[float, float]:
    """The seed's soft-k L2 with the learned rewards at their best single scale: an oracle.

    ``min_c soft_k_l2(R_true, c R_learned)`` over the grid ``scales`` (c >= 0), with the true
    policy at ``temperature``.  Uses ``W(c R) = c W(R)`` (the Whittle index is positively
    homogeneous in the rewards), so the learned indices are computed once.  The oracle needs the
    true rewards, so it measures how well the *shape* of the rewards was learned, not a usable
    estimate.  states: (..., N) joint states.  -> (the minimum, the scale that attains it).
    """
    transitions = jnp.asarray(problem.transitions)
    states = jnp.asarray(np.asarray(states), jnp.int32)
    result = whittle(transitions, jnp.asarray(learned_rewards, transitions.dtype), problem.discount)
    bad = np.flatnonzero(~np.asarray(result.indexable))
    if bad.size:
        raise ValueError(f"learned_rewards: arms {bad[:10].tolist()} are not indexable; no soft Whittle policy")
    true_probabilities = soft_pull_probabilities(transitions, jnp.asarray(true_rewards, transitions.dtype), states,
                                                 budget=problem.budget, discount=problem.discount,
                                                 temperature=temperature)
    distances = np.asarray(_scaled_distances(true_probabilities, result.indices, states,
                                             jnp.asarray(scales, transitions.dtype), problem.budget,
                                             jnp.asarray(temperature, transitions.dtype)))
    best = int(np.argmin(distances))
    return float(distances[best]), float(scales[best])


@partial(jax.jit, static_argnames=("budget",))
def _scaled_distances(true_probabilities, indices, states, scales, budget, temperature):
    """soft-k L2 at each scale: (C,)."""
    scores = indices[jnp.arange(indices.shape[0]), states]  # (..., N)

    def at(scale):
        return soft_k_l2_from_probabilities(true_probabilities, soft_topk(scale * scores, budget,
                                                                          temperature=temperature))

    return jax.lax.map(at, scales)


def machine_load() -> str:
    """The 1-, 5- and 15-minute load averages (as ``uptime``) and the core count, for captions."""
    one, five, fifteen = os.getloadavg()
    return f"load {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def write_csv(path: Path, rows: list[dict]) -> Path:
    """Write dict rows to ``path`` atomically (replacing an earlier run's file)."""
    with atomic_path(path, overwrite=True) as temporary, open(temporary, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return path


def append_row(path: Path, row: dict, fields) -> None:
    """Append one run's row to the CSV at ``path``, writing the header ``fields`` first when the file is
    new; a file from before a column was added keeps its own header (the new columns are left out).
    Floats are rounded to 4 decimals."""
    new = not path.exists()
    if not new:
        with open(path, newline="") as handle:
            fields = next(csv.reader(handle))
    with open(path, "a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(fields), extrasaction="ignore")
        if new:
            writer.writeheader()
        writer.writerow({key: (round(value, 4) if isinstance(value, float) else value) for key, value in row.items()})


def save_figure(figure, path: Path) -> Path:
    with atomic_path(path, overwrite=True) as temporary:
        figure.savefig(temporary, dpi=120, bbox_inches="tight", format="png")
    return path


def nuts_diagnostics(result, model: str) -> dict:
    """A NUTS fit's own diagnostics, over the variables `fit` checks (every posterior variable but
    the model's unidentified sites): divergent transitions, the largest R-hat (NaN with one chain),
    the smallest bulk and tail ESS, and the codes of the fit's problems (space-separated)."""
    import arviz as az

    from bayes_rmab.inference.modelling import load_model

    skip = set(load_model(model).unidentified)
    posterior = result.idata.posterior
    posterior = posterior[[name for name in posterior.data_vars if name not in skip]]

    def extreme(statistics, reduce):
        values = np.concatenate([np.asarray(v, dtype=float).reshape(-1) for v in statistics.data_vars.values()])
        values = values[np.isfinite(values)]
        return float(reduce(values)) if values.size else float("nan")

    chains = posterior.sizes["chain"]
    return dict(divergences=int(result.idata.sample_stats["diverging"].sum()),
                max_rhat=extreme(az.rhat(posterior), np.max) if chains > 1 else float("nan"),
                min_ess_bulk=extreme(az.ess(posterior, method="bulk"), np.min),
                min_ess_tail=extreme(az.ess(posterior, method="tail"), np.min),
                problem_codes=" ".join(getattr(problem, "code", "unspecified") for problem in result.problems))


def paired_difference(first, second) -> dict:
    """The paired difference ``first - second`` over the same instances (arrays of equal length):
    its mean, standard deviation, standard error ``sd / sqrt(n)`` and paired t (mean / s.e.; NaN
    when every difference is 0, infinite when they are all equal and not 0)."""
    differences = np.asarray(first, dtype=float) - np.asarray(second, dtype=float)
    n = differences.size
    mean = float(differences.mean())
    sd = float(differences.std(ddof=1)) if n > 1 else float("nan")
    se = sd / np.sqrt(n)
    if se > 0:
        t = mean / se
    else:
        t = float("nan") if mean == 0 or not np.isfinite(se) else float(np.sign(mean) * np.inf)
    return dict(n=n, mean=mean, sd=sd, se=float(se), t=float(t))
