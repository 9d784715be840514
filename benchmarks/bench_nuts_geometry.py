"""NUTS geometry of the built-in models: divergences, R-hat, ESS and time, model x problem (issue 12).

Problems, at the demo's and the seed's settings (temperature 0.1, Bernoulli likelihood):

* ``demo``: the cohort of ``bayes-rmab demo`` (100 beneficiaries in three risk groups, 26 weeks of
  logs under the current rule ``--demo-rule``, by default the demo's, transitions estimated with the estimated prior strength and inferred
  jointly, the experts' edit moving calls low -> high at rate 0.5), built with
  `bayes_rmab.workflow.pipeline.build_dataset` exactly as ``bayes-rmab demo`` does, for each
  ``--demo-seeds`` (the demo's ``--seed``); its default fit is the ``hierarchical`` model.
* ``seed``: the seed paper's N = 100, M = 2, K = 20, J = 3, H = 10, discount 0.99 problem
  (`random_rmab`, `random_rewards`, `rollout`), with three risk groups (arm i in group i mod 3) and
  two standard-normal features, so that every model can be fitted.

Each fit is ``fit(dataset, model=..., method="nuts")`` with the demo's 4 chains x (500 + 1000), and
reports its divergences, the largest R-hat and smallest bulk / tail ESS over every identified site
(the sites `bayes_rmab.inference.diagnose.diagnose` checks), the wall time (compilation included for the
first fit of a model and shape), and the problems ``fit`` reported.  ``--model-dir`` fits the model
files of another folder under the same names (e.g. an earlier version, for a before/after table).

    python benchmarks/bench_nuts_geometry.py                        # 4 models x 2 problems + demo seeds 1-4
    python benchmarks/bench_nuts_geometry.py --models hierarchical --problems demo --demo-seeds 0 1 2 3 4
    python benchmarks/bench_nuts_geometry.py --quick                # tiny settings (for a test)
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

# No JAX import at module level: the CPU device count (one per chain) must be set before JAX starts.

ROOT = Path(__file__).resolve().parent.parent
MODELS = ("monotone", "hierarchical", "features", "unconstrained")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
    parser.add_argument("--problems", nargs="+", choices=("demo", "seed"), default=["demo", "seed"])
    parser.add_argument("--demo-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4],
                        help="demo cohort seeds; seeds after the first are fitted with --demo-model only")
    parser.add_argument("--demo-model", default="hierarchical", help="the model fitted on every demo seed")
    parser.add_argument("--demo-rule", default=None, choices=("planner", "weighted"),
                        help="the demo cohort's current rule (`demo_cohort(current_rule=...)`); default: the demo's")
    parser.add_argument("--seed", type=int, default=0, help="the seed problem's seed, and every fit's")
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--temperature", type=float, default=0.1)
    parser.add_argument("--model-dir", type=Path, default=None,
                        help="fit NAME.py from this folder instead of the built-in model NAME")
    parser.add_argument("--quick", action="store_true", help="N = 12, one demo seed, 2 chains x (30 + 30)")
    args = parser.parse_args(argv)
    if args.quick:
        args.chains, args.warmup, args.samples = 2, 30, 30
        args.demo_seeds = args.demo_seeds[:1]
    return args


def demo_dataset(seed: int, quick: bool = False, rule: str | None = None):
    """The dataset ``bayes-rmab demo --seed SEED`` fits (its defaults: rate 0.5, estimated prior strength)."""
    from bayes_rmab.workflow.cohort import demo_cohort, write_demo_csvs
    from bayes_rmab.workflow.ingest import read_logs
    from bayes_rmab.workflow.pipeline import EditWeeks, build_dataset

    sizes, weeks = ((4, 4, 4), 8) if quick else ((30, 40, 30), 26)
    cohort = demo_cohort(seed, n_per_group=sizes, weeks=weeks, **({"current_rule": rule} if rule else {}))
    with tempfile.TemporaryDirectory() as folder:
        logs_path, beneficiaries_path = write_demo_csvs(folder, cohort, seed + 1)
        logs = read_logs(logs_path, beneficiaries_path, budget=cohort.problem.budget)
    return build_dataset(logs, EditWeeks(move_from="low", move_to="high", rate=0.5, prefer_state=0),
                         budget=cohort.problem.budget, discount=cohort.problem.discount,
                         state_names=list(cohort.state_names), seed=seed, attrs=dict(cohort.attrs))


def seed_dataset(seed: int, temperature: float, quick: bool = False):
    """The seed paper's Fig. 3 problem, with risk groups and features added for the models that need them."""
    import jax
    import numpy as np

    import bayes_rmab as br

    n_arms, budget = (12, 2) if quick else (100, 20)
    keys = jax.random.split(jax.random.key(seed), 3)
    problem = br.random_rmab(keys[0], n_arms, 2, budget=budget, discount=0.99)
    truth = br.random_rewards(keys[1], n_arms, 2)
    trajectories = br.rollout(keys[2], problem, truth, n_trajectories=3, horizon=10, temperature=temperature)
    features = np.random.default_rng(seed).standard_normal((n_arms, 2))
    return br.RMABDataset(problem, trajectories, risk_groups=np.array([f"g{i % 3}" for i in range(n_arms)]),
                          features=features, true_rewards=np.asarray(truth))


def nuts_fit(dataset, model, args):
    """``fit(..., method="nuts")`` with the chain settings, under either form of `fit`'s signature:
    keyword settings (``num_chains=...``) or a method object (``method=NUTS(num_chains=...)``)."""
    import bayes_rmab as br

    settings = dict(num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples)
    if "num_chains" in inspect.signature(br.fit).parameters:
        method = dict(method="nuts", **settings)
    else:
        method = dict(method=br.NUTS(**settings))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the problems are in the table
        return br.fit(dataset, model=model, temperature=args.temperature, seed=args.seed, progress_bar=False,
                      **method)


def diagnostics(result, model) -> dict:
    """Divergences, worst R-hat and ESS over the identified sites (those `diagnose` checks)."""
    import arviz as az
    import numpy as np
    import xarray as xr

    from bayes_rmab.inference.modelling import load_model

    posterior = result.idata.posterior
    skip = load_model(model).unidentified
    identified = xr.Dataset({
        # the anchored state of the rewards is constant (R-hat undefined); newer posteriors leave it out
        name: posterior[name].isel(state=slice(1, None)) if "state" in posterior[name].dims and name == "rewards"
        else posterior[name]
        for name in posterior.data_vars if name not in skip
    })

    rhat = {name: float(np.max(value)) for name, value in az.rhat(identified).data_vars.items()}
    worst = max(rhat, key=rhat.get)

    def lowest(method):
        return min(float(np.min(value)) for value in az.ess(identified, method=method).data_vars.values())

    return dict(
        divergences=int(result.idata.sample_stats["diverging"].sum()),
        rhat=rhat[worst],
        rhat_site=worst,
        ess_bulk=lowest("bulk"),
        ess_tail=lowest("tail"),
    )


def _short(problems) -> str:
    """Each problem up to its colon: what is wrong, without the advice."""
    return "; ".join(problem.split(":")[0] for problem in problems) or "none"


def main(args: argparse.Namespace) -> dict:
    import numpyro

    numpyro.set_host_device_count(args.chains)  # as the CLI: one CPU device per chain
    try:
        import jax

        jax.config.update("jax_num_cpu_devices", args.chains)
    except Exception:  # noqa: BLE001: an older JAX, or JAX already running (then the chains vectorise)
        pass
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))

    runs = []  # (model, problem label, dataset factory)
    if "demo" in args.problems:
        for index, seed in enumerate(args.demo_seeds):
            for model in (args.models if index == 0 else [m for m in args.models if m == args.demo_model]):
                runs.append((model, f"demo seed {seed}", ("demo", seed)))
    if "seed" in args.problems:
        runs += [(model, f"seed N={12 if args.quick else 100} seed {args.seed}", ("seed", args.seed))
                 for model in args.models]
    datasets = {}
    rows = []
    print(f"NUTS {args.chains} chains x ({args.warmup} + {args.samples}), temperature {args.temperature}, "
          f"models from {args.model_dir or 'the package'}; load average {os.getloadavg()[0]:.1f}")
    header = f"{'model':<14} {'problem':<22} {'divergences':>11} {'max R-hat':>9} {'(site)':<20} " \
             f"{'min ESS bulk':>12} {'min ESS tail':>12} {'seconds':>8}  problems"
    print(header)
    print("-" * len(header))
    for model, label, (kind, seed) in runs:
        if (kind, seed) not in datasets:
            datasets[kind, seed] = (demo_dataset(seed, args.quick, args.demo_rule) if kind == "demo"
                                    else seed_dataset(seed, args.temperature, args.quick))
        model_arg = str(args.model_dir / f"{model}.py") if args.model_dir else model
        start = time.perf_counter()
        result = nuts_fit(datasets[kind, seed], model_arg, args)
        seconds = time.perf_counter() - start
        row = dict(model=model, problem=label, **diagnostics(result, model_arg), seconds=seconds,
                   problems=len(result.problems))
        rows.append(row)
        print(f"{model:<14} {label:<22} {row['divergences']:>11d} {row['rhat']:>9.3f} {row['rhat_site']:<20} "
              f"{row['ess_bulk']:>12.0f} "
              f"{row['ess_tail']:>12.0f} {seconds:>8.1f}  {_short(result.problems)}", flush=True)
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return {"rows": rows}


if __name__ == "__main__":
    main(parse_args())
