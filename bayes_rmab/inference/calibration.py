"""Simulation-based calibration (SBC) of the ``monotone`` model: does NUTS on our likelihood give honest intervals?

The check (Talts et al. 2018, "Validating Bayesian inference algorithms with simulation-based
calibration"): draw rewards from the prior, simulate expert trajectories from exactly the model the
fit assumes (independent-Bernoulli soft Whittle experts at the fit's temperature), fit with NUTS, and
repeat.  If model, likelihood and sampler are right, the truth is a draw from each posterior, so

* a central ``q`` posterior interval covers the truth in a fraction ``q`` of the datasets, and
* the rank of the truth among independent posterior draws is uniform.

Only the identified parameters are checked: the increments ``rewards[:, 1:] - rewards[:, :-1]``
(``R[:, 0] = 0`` is the anchor; the sign of the monotone model's ``z`` is not identified).

Speed: the whole study is one program: the NUTS chain `fit` runs (`bayes_rmab.inference.nuts`, on
NumPyro's functional ``hmc(potential_fn_gen=...)``) with the data as an argument, compiled once and
run in equal-sized batches.  Inside a batch the chains of a dataset run
under ``jax.vmap`` and the datasets under ``lax.map`` (``vectorize`` of them at a time under
``vmap``): a vmapped NUTS step lasts as long as the largest tree among its lanes, and on CPU, where
the cost grows with the number of lanes, vmapping 20 datasets made each draw cost the largest of 40
trees (about 22 leapfrog steps after warm-up, 50-90 during it) instead of about 8: some 4x slower
than running the datasets one after another.  On an accelerator a larger ``vectorize`` pays.

Example::

    result = run_sbc(jax.random.key(0), 200)
    print(result)                      # coverage with binomial standard errors, rank test, timings
    coverage_test(result)              # exact two-sided binomial p-values, one parameter per dataset
"""

from __future__ import annotations

import dataclasses
import math
import time
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer import init_to_uniform

from bayes_rmab.core.likelihood import ExpertData, expert_data
from bayes_rmab.inference.methods import NUTS
from bayes_rmab.inference.modelling import ModelContext, load_model
from bayes_rmab.inference.nuts import nuts_chain, nuts_start
from bayes_rmab.core.problem import RMAB
from bayes_rmab.core.simulate import flat_draws, random_transitions, rollout

__all__ = ["SBCResult", "run_sbc", "simulate_datasets", "coverage_test", "rank_uniformity_test", "binomial_p_value"]

# numpyro's default start, one object (a static argument of the compiled start: its identity is its hash)
_UNIFORM_START = init_to_uniform(radius=2)


class SBCResult(NamedTuple):
    """The outcome of `run_sbc`; ``D`` datasets, ``N`` arms, ``M - 1`` increments per arm.

    Coverage and rank statistics are given for every parameter, and summarised on *one parameter
    per dataset* (``tested``, fixed before any data are drawn): those ``D`` indicators are
    independent, so their count is exactly Binomial(D, q) when the posterior is right.  Parameters of
    one dataset share data and are not independent.
    """

    true_increments: np.ndarray  # (D, N, M-1) drawn from the prior
    posterior_mean: np.ndarray  # (D, N, M-1)
    posterior_sd: np.ndarray  # (D, N, M-1)
    covered50: np.ndarray  # (D, N, M-1) bool: truth inside the central 50% interval
    covered90: np.ndarray  # (D, N, M-1) bool: truth inside the central 90% interval
    ranks: np.ndarray  # (D, N, M-1) int in 0..n_rank_draws: thinned draws below the truth
    n_rank_draws: int
    tested: np.ndarray  # (D,) flat index into (N, M-1) of the parameter summarised per dataset
    coverage50: float  # over the tested parameters
    coverage90: float
    rhat: np.ndarray  # (D, N, M-1) split R-hat over chains
    divergences: np.ndarray  # (D,) divergent transitions after warmup, all chains
    mean_accept_prob: float
    mean_tree_size: float  # leapfrog steps per draw after warmup
    pulls_per_step: float  # average number of arms the simulated experts pulled per step
    contraction: float  # mean over parameters of 1 - posterior variance / prior variance
    wall_time: float  # seconds, simulation and sampling (compilation included)
    sampling_time: float  # seconds spent in the compiled sampler (compilation included)
    settings: dict

    @property
    def n_datasets(self) -> int:
        return self.true_increments.shape[0]

    def tested_values(self, field: str) -> np.ndarray:
        """``field`` (e.g. ``"ranks"``, ``"covered90"``) at the tested parameter of every dataset, (D,)."""
        values = getattr(self, field)
        return values.reshape(values.shape[0], -1)[np.arange(values.shape[0]), self.tested]

    def __str__(self) -> str:
        d = self.n_datasets
        lines = [f"SBC of the monotone model: {d} datasets, settings {self.settings}"]
        for level, coverage in ((0.5, self.coverage50), (0.9, self.coverage90)):
            se = math.sqrt(level * (1 - level) / d)
            lines.append(
                f"  {int(100 * level)}% intervals cover the truth in {coverage:.3f} of datasets "
                f"(nominal {level}, binomial s.e. {se:.3f}); all parameters pooled: "
                f"{getattr(self, f'covered{int(100 * level)}').mean():.3f}"
            )
        chi2, p_value = rank_uniformity_test(self)
        lines.append(f"  rank uniformity: chi-square {chi2:.1f}, p = {p_value:.3g}")
        lines.append(
            f"  posterior contraction {self.contraction:.2f}, pulls per step {self.pulls_per_step:.2f}, "
            f"max R-hat {np.nanmax(self.rhat):.3f}, divergences {int(self.divergences.sum())}, "
            f"mean accept prob {self.mean_accept_prob:.2f}, mean tree size {self.mean_tree_size:.1f}"
        )
        lines.append(f"  wall time {self.wall_time:.1f} s (sampler {self.sampling_time:.1f} s)")
        return "\n".join(lines)


def simulate_datasets(
    key,
    n_datasets: int,
    *,
    n_arms: int = 3,
    n_states: int = 2,
    budget: int = 1,
    n_trajectories: int = 5,
    horizon: int = 10,
    discount: float = 0.9,
    temperature: float = 0.1,
    context: ModelContext | None = None,
) -> tuple[np.ndarray, ExpertData]:
    """Rewards from the monotone prior and expert trajectories from the model itself.

    Each dataset gets its own random problem (the seed's generator: uniform transitions, pulling
    better), increments ``z ~ Normal(0, 1)`` mapped by the model's own `increments_from_normal`
    (half-normal: ``scale * |z|``), and ``n_trajectories`` trajectories rolled out with
    ``sampling="bernoulli"`` at ``temperature``: exactly the observation model of the default
    likelihood.

    Returns
    -------
    true_increments : (D, N, M-1)
    data : an `ExpertData` whose array leaves have a leading dataset axis D
    """
    context = context or ModelContext(temperature=temperature)
    monotone = _monotone_module()
    z_key, problem_key, rollout_key = jax.random.split(key, 3)
    z = flat_draws(jax.random.normal, z_key, (n_datasets, n_arms, n_states - 1))
    increments = np.asarray(monotone.increments_from_normal(z, context), dtype=np.float64)
    rewards = np.asarray(monotone.rewards_from_increments(jnp.asarray(increments)))
    datasets = []
    for index, (transition_key, trajectory_key) in enumerate(
        zip(jax.random.split(problem_key, n_datasets), jax.random.split(rollout_key, n_datasets))
    ):
        problem = RMAB(random_transitions(transition_key, n_arms, n_states), budget, discount)
        trajectories = rollout(
            trajectory_key,
            problem,
            rewards[index],
            n_trajectories=n_trajectories,
            horizon=horizon,
            temperature=temperature,
            sampling="bernoulli",
        )
        # exactly_k is a static field; it must agree across datasets to stack them (and the
        # Bernoulli likelihood does not use it)
        datasets.append(dataclasses.replace(expert_data(problem, trajectories), exactly_k=False))
    data = jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *datasets)
    return increments, data


def run_sbc(
    key,
    n_datasets: int,
    *,
    n_arms: int = 3,
    n_states: int = 2,
    budget: int = 1,
    n_trajectories: int = 5,
    horizon: int = 10,
    discount: float = 0.9,
    temperature: float = 0.1,
    reward_scale: float = 1.0,
    increment_prior: str = "halfnormal",
    num_chains: int = 2,
    num_warmup: int = 300,
    num_samples: int = 300,
    thin: int = 3,
    batch_size: int = 50,
    vectorize: int = 1,
    max_tree_depth: int = 8,
) -> SBCResult:
    """Simulation-based calibration of the ``monotone`` model fitted with NUTS.

    Parameters
    ----------
    key : JAX PRNG key; the whole study follows from it
    n_datasets : ``D``, the number of simulated datasets
    n_arms, n_states, budget, n_trajectories, horizon, discount : the simulated problems (N, M, K, J, H, gamma)
    temperature : of the simulated experts *and* of the fit
    reward_scale, increment_prior : the monotone prior (`models/monotone.py`), used for both
    num_chains, num_warmup, num_samples : NUTS per dataset (all chains pooled for the intervals)
    thin : every ``thin``-th draw enters the rank statistic, which assumes independent draws;
        ``n_rank_draws = num_chains * (num_samples // thin) - 1``, so that ranks take
        ``num_chains * (num_samples // thin)`` values
    batch_size : datasets per call of the compiled sampler (the last batch is padded, so the sampler
        compiles once); results come back to the host after each batch
    vectorize : datasets run side by side under ``vmap`` inside a batch (the rest run in sequence).
        On CPU 1 is fastest: a vmapped NUTS step costs the longest tree among the lanes.
    max_tree_depth : NUTS tree depth limit (a vmapped batch runs as long as its deepest tree)

    Returns
    -------
    SBCResult
    """
    start = time.perf_counter()
    context = ModelContext(
        temperature=float(temperature),
        kind="bernoulli",
        reward_scale=float(reward_scale),
        options={"increment_prior": increment_prior},
    )
    data_key, tested_key, sample_key = jax.random.split(key, 3)
    truth, data = simulate_datasets(
        data_key,
        n_datasets,
        n_arms=n_arms,
        n_states=n_states,
        budget=budget,
        n_trajectories=n_trajectories,
        horizon=horizon,
        discount=discount,
        temperature=temperature,
        context=context,
    )
    n_parameters = n_arms * (n_states - 1)
    tested = np.asarray(jax.random.randint(tested_key, (n_datasets,), 0, n_parameters))

    sampling_start = time.perf_counter()
    sampler = _sampler(context, data, num_chains, num_warmup, num_samples, max_tree_depth, vectorize)
    batch_size = max(1, min(batch_size, n_datasets))
    keys = jax.random.split(sample_key, n_datasets)
    batches = []
    for first in range(0, n_datasets, batch_size):
        rows = np.arange(first, first + batch_size) % n_datasets  # pad the last batch by wrapping round
        out = sampler(keys[rows], jax.tree_util.tree_map(lambda leaf: leaf[rows], data))
        keep = min(batch_size, n_datasets - first)
        batches.append({name: np.asarray(value)[:keep] for name, value in out.items()})
    sampling_time = time.perf_counter() - sampling_start
    out = {name: np.concatenate([batch[name] for batch in batches]) for name in batches[0]}
    draws = out["increments"]  # (D, chains, samples, N, M-1)

    pooled = draws.reshape((n_datasets, -1) + draws.shape[3:])
    lower50, upper50, lower90, upper90 = np.quantile(pooled, [0.25, 0.75, 0.05, 0.95], axis=1)
    covered50 = (lower50 <= truth) & (truth <= upper50)
    covered90 = (lower90 <= truth) & (truth <= upper90)
    # one thinned draw left out, so that the number of possible ranks is a round C * (S // thin)
    thinned = draws[:, :, thin - 1 :: thin].reshape((n_datasets, -1) + draws.shape[3:])[:, 1:]
    ranks = np.sum(thinned < truth[:, None], axis=1)
    posterior_variance = pooled.var(axis=1)
    flat = lambda values: values.reshape(n_datasets, -1)[np.arange(n_datasets), tested]  # noqa: E731
    pulls = np.asarray(data.actions, dtype=np.float64).sum(-1).mean()
    settings = dict(
        n_arms=n_arms,
        n_states=n_states,
        budget=budget,
        n_trajectories=n_trajectories,
        horizon=horizon,
        discount=discount,
        temperature=temperature,
        reward_scale=reward_scale,
        increment_prior=increment_prior,
        num_chains=num_chains,
        num_warmup=num_warmup,
        num_samples=num_samples,
        thin=thin,
        max_tree_depth=max_tree_depth,
        batch_size=batch_size,
        vectorize=vectorize,
    )
    return SBCResult(
        true_increments=truth,
        posterior_mean=pooled.mean(axis=1),
        posterior_sd=np.sqrt(posterior_variance),
        covered50=covered50,
        covered90=covered90,
        ranks=ranks,
        n_rank_draws=thinned.shape[1],
        tested=tested,
        coverage50=float(flat(covered50).mean()),
        coverage90=float(flat(covered90).mean()),
        rhat=_split_rhat(draws),
        divergences=out["diverging"].sum(axis=(1, 2)),
        mean_accept_prob=float(out["accept_prob"].mean()),
        mean_tree_size=float(out["num_steps"].mean()),
        pulls_per_step=float(pulls),
        contraction=float(np.mean(1 - posterior_variance / _prior_variance(context))),
        wall_time=time.perf_counter() - start,
        sampling_time=sampling_time,
        settings=settings,
    )


def _sampler(context, data, num_chains, num_warmup, num_samples, max_tree_depth, vectorize):
    """One compiled function: (keys (B,), data with leading axis B) -> per dataset (B, C, S, ...) arrays.

    The data are an argument, not a constant, so every batch of the same shape reuses the compiled
    program.  Each chain is `bayes_rmab.inference.nuts.nuts_chain`, the sampler `fit` runs, started
    from NumPyro's default (``init_to_uniform``: the unconstrained ``z`` uniform in [-2, 2]).  Datasets
    run one after another (``lax.map``), ``vectorize`` at a time under ``vmap``, chains under ``vmap``:
    a vmapped NUTS step lasts as long as the longest tree among its lanes.
    """
    model = load_model("monotone").model
    monotone = _monotone_module()
    method = NUTS(num_chains=num_chains, num_warmup=num_warmup, num_samples=num_samples, max_tree_depth=max_tree_depth)

    def one_chain(key, data):
        start_key, chain_key = jax.random.split(key)
        start = nuts_start(start_key, data, context, model=model, init_strategy=_UNIFORM_START)
        draws, info = nuts_chain(chain_key, start, data, context, model=model, method=method)
        return dict(
            increments=monotone.increments_from_normal(draws["z"], context),
            diverging=info.diverging,
            accept_prob=info.accept_prob,
            num_steps=info.num_steps,
        )

    def one_dataset(inputs):
        key, data = inputs
        return jax.vmap(one_chain, in_axes=(0, None))(jax.random.split(key, num_chains), data)

    return jax.jit(lambda keys, data: jax.lax.map(one_dataset, (keys, data), batch_size=vectorize))


def _split_rhat(draws: np.ndarray) -> np.ndarray:
    """Split R-hat (Gelman et al. BDA3).  draws: (D, C, S, ...) -> (D, ...)."""
    half = draws.shape[2] // 2
    chains = np.concatenate([draws[:, :, :half], draws[:, :, half : 2 * half]], axis=1)  # (D, 2C, S/2, ...)
    within = chains.var(axis=2, ddof=1).mean(axis=1)
    between = half * chains.mean(axis=2).var(axis=1, ddof=1)
    pooled = (half - 1) / half * within + between / half
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(pooled / within)


def _prior_variance(context) -> float:
    scale = context.reward_scale
    if context.option("increment_prior", "halfnormal") == "halfnormal":
        return scale**2 * (1 - 2 / math.pi)
    sigma2 = 1.0  # log-normal with log-scale sd 1 around log(scale / 2)
    return (math.exp(sigma2) - 1) * math.exp(2 * math.log(scale / 2) + sigma2)


def _monotone_module():
    """The built-in monotone model's namespace (its prior maps standard normals to increments).

    Read from the model function's globals: the model may come from ``bayes_rmab.models`` or from
    the checkout's ``models/`` folder (see `bayes_rmab.inference.modelling.load_model`).
    """
    return types.SimpleNamespace(**load_model("monotone").model.__globals__)


# --------------------------------------------------------------------------------------------------
# The statistical tests


def binomial_p_value(successes: int, trials: int, probability: float) -> float:
    """Exact two-sided binomial test: the total probability of outcomes no more likely than the observed.

    (SciPy's ``binomtest`` method, written out so that the library does not need SciPy.)
    """
    log_pmf = np.array(
        [
            math.lgamma(trials + 1) - math.lgamma(k + 1) - math.lgamma(trials - k + 1)
            + k * math.log(probability) + (trials - k) * math.log1p(-probability)
            for k in range(trials + 1)
        ]
    )
    observed = log_pmf[successes]
    # the relative tolerance SciPy uses, so that outcomes exactly as likely count
    return float(min(1.0, np.exp(log_pmf[log_pmf <= observed + 1e-7 * abs(observed) + 1e-12]).sum()))


def coverage_test(result: SBCResult) -> dict:
    """Two-sided exact binomial test of the coverage at each level, on the tested parameter per dataset.

    Returns ``{level: (covered, datasets, p_value)}`` for levels 0.5 and 0.9.  Under a correct
    posterior (and independent datasets) the count is Binomial(D, level), so a test at ``alpha``
    fails with probability ``alpha`` (up to the Monte Carlo error of the finite posterior draws).
    """
    out = {}
    for level, field in ((0.5, "covered50"), (0.9, "covered90")):
        covered = int(result.tested_values(field).sum())
        out[level] = (covered, result.n_datasets, binomial_p_value(covered, result.n_datasets, level))
    return out


def rank_uniformity_test(result: SBCResult, n_bins: int | None = None) -> tuple[float, float]:
    """Pearson chi-square test that the tested ranks are uniform on ``0..n_rank_draws``.

    Bins group consecutive ranks into ``n_bins`` equal-width classes (``n_rank_draws + 1`` must be
    divisible by ``n_bins``; by default the largest divisor giving at least 5 expected per bin, at
    most 20 bins).  Returns ``(chi2, p_value)`` with ``n_bins - 1`` degrees of freedom.
    """
    ranks = result.tested_values("ranks")
    values = result.n_rank_draws + 1
    if n_bins is None:
        candidates = [b for b in range(2, 21) if values % b == 0 and len(ranks) / b >= 5]
        n_bins = max(candidates) if candidates else 1
    if values % n_bins:
        raise ValueError(f"n_rank_draws + 1 = {values} ranks cannot be split into {n_bins} equal bins")
    if n_bins < 2:
        return 0.0, 1.0
    counts = np.bincount(ranks * n_bins // values, minlength=n_bins)
    expected = len(ranks) / n_bins
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    p_value = float(jax.scipy.special.gammaincc((n_bins - 1) / 2, chi2 / 2))
    return chi2, p_value
