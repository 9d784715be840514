"""Does MAP converge?  Every built-in model, default ``MAP()`` against the seed's ``MAP.seed()`` and longer Adam.

The problem of issue 12: N arms in four risk groups with their own passive dynamics (WHIRL-style:
a group's chance of moving to the engaged state, per-arm Beta variation around it, a call raising it
by a fixed amount), group-level rewards with per-arm log-normal spread, and soft-Whittle experts
(temperature 0.1).  For each model and setting it prints the epochs, why it stopped, the largest
gradient component at the end, the final loss, the wall time (one process, compilation included in
the first fit of each setting; ``--repeat`` times it again warm) and the problems the fit reports.

    python benchmarks/bench_map_convergence.py                        # N = 500, K = 60, J = 3, H = 10
    python benchmarks/bench_map_convergence.py --arms 100 --budget 20 --models monotone

``--problem heuristic`` is issue 22's case instead: the seed's random rows (pulling helps), no groups,
and an expert that pulls the K arms with the highest ``state + 0.9 * uniform`` (not a Whittle policy,
so many arms' data push their increment below zero, onto the half-normal's kink ``z = 0``):

    python benchmarks/bench_map_convergence.py --problem heuristic --arms 1000 --budget 10 --x64 \
        --models monotone --settings default

Before the kink was projected the default MAP ran out of 1,000 epochs there (largest gradient
component 4.77, all of it on coordinates at ``z = 1e-12..1e-4``; the others at 0.75); now it stops
by the gradient rule after 40 updates with 773 increments held at zero and a lower loss.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

GROUP_TO_ENGAGED = np.array([[0.05, 0.60], [0.15, 0.75], [0.30, 0.85], [0.50, 0.95]])  # (G, M): passive P(s -> 1)
CALL_EFFECT = 0.15  # a call adds this to P(s -> 1), capped below 1
GROUP_INCREMENT = np.array([0.5, 0.8, 1.1, 1.4])


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--problem", choices=["groups", "heuristic"], default="groups")
    parser.add_argument("--arms", type=int, default=500)
    parser.add_argument("--budget", type=int, default=60)
    parser.add_argument("--trajectories", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--models", nargs="+", default=["hierarchical", "monotone", "features", "unconstrained"])
    parser.add_argument("--settings", nargs="+", default=["default", "seed", "adam300", "adam1000"])
    parser.add_argument("--repeat", action="store_true", help="time each fit a second time, compiled")
    # settings: default = MAP(); nowarmup = L-BFGS from the start; seed = MAP.seed(); adamK = Adam 0.1 for K epochs
    parser.add_argument("--x64", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    return parser.parse_args(argv)


def make_heuristic_dataset(args):
    """Issue 22's problem (see the module docstring)."""
    import jax

    import bayes_rmab as br

    rng = np.random.default_rng(args.seed)
    n, m, k = args.arms, 2, args.budget
    problem = br.random_rmab(jax.random.key(args.seed), n, m, budget=k, discount=0.9)
    transitions = np.asarray(problem.transitions)
    states = np.zeros((args.trajectories, args.horizon, n), int)
    actions = np.zeros_like(states)
    for j in range(args.trajectories):
        state = rng.integers(0, m, n)
        for h in range(args.horizon):
            states[j, h] = state
            actions[j, h, np.argsort(-(state + 0.9 * rng.uniform(size=n)))[:k]] = 1
            rows = transitions[np.arange(n), state, actions[j, h]]
            state = (rows.cumsum(-1) > rng.uniform(size=(n, 1))).argmax(-1)
    return br.RMABDataset(problem, br.Trajectories(states, actions, n_states=m, budget=k))


def make_dataset(args):
    import jax

    import bayes_rmab as br

    if args.problem == "heuristic":
        return make_heuristic_dataset(args)

    rng = np.random.default_rng(args.seed)
    groups = np.arange(args.arms) % 4
    mean = GROUP_TO_ENGAGED[groups]  # (N, M)
    passive = np.clip(rng.beta(50 * mean, 50 * (1 - mean)), 0.001, 0.999)
    pulled = np.minimum(passive + CALL_EFFECT, 0.999)
    to_engaged = np.stack([passive, pulled], axis=-1)  # (N, M, 2)
    transitions = np.stack([1 - to_engaged, to_engaged], axis=-1)  # (N, M, 2, M)
    problem = br.RMAB(transitions, args.budget, 0.95)
    increments = GROUP_INCREMENT[groups] * np.exp(0.2 * rng.standard_normal(args.arms))
    truth = np.stack([np.zeros(args.arms), increments], axis=1)
    expert = br.rollout(jax.random.key(args.seed), problem, truth, n_trajectories=args.trajectories,
                        horizon=args.horizon, temperature=0.1)
    features = np.stack([groups - 1.5, rng.standard_normal(args.arms)], axis=1)
    names = np.array(["g1", "g2", "g3", "g4"])[groups]
    return br.RMABDataset(problem, expert, risk_groups=names, features=features, true_rewards=truth)


def method_for(setting):
    import bayes_rmab as br

    return {
        "default": br.MAP(),
        "nowarmup": br.MAP(warmup_epochs=0),
        "seed": br.MAP.seed(),
        "adam300": br.MAP(optimizer="adam", learning_rate=0.1, max_epochs=300),
        "adam1000": br.MAP(optimizer="adam", learning_rate=0.1, max_epochs=1000),
    }[setting]


def main(args):
    import jax

    jax.config.update("jax_enable_x64", args.x64)
    sys.path.insert(0, str(ROOT))
    import bayes_rmab as br

    dataset = make_dataset(args)
    rows = []
    print(f"N={args.arms} K={args.budget} J={args.trajectories} H={args.horizon}, "
          f"{'four groups' if args.problem == 'groups' else 'heuristic expert'}, "
          f"{'float64' if args.x64 else 'float32'}")
    print(f"{'model':<14}{'setting':<10}{'epochs':>7} {'stop':<11}{'max |grad|':>11}{'loss':>12}{'seconds':>9}"
          f"{'warm s':>8}  problems")
    for model in args.models:
        for setting in args.settings:
            method = method_for(setting)
            timings = []
            for _ in range(2 if args.repeat else 1):
                start = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    result = br.fit(dataset, model=model, method=method, progress_bar=False)
                timings.append(time.perf_counter() - start)
            history = result.idata.fit_history
            row = dict(model=model, setting=setting, epochs=int(history.sizes["epoch"]), stop=history.attrs["stop"],
                       gradient=float(history["gradient_norm"][-1]), loss=float(history["loss"][-1]),
                       seconds=timings[0], warm_seconds=timings[-1] if args.repeat else None,
                       held_at_zero=history.attrs.get("held_at_zero"), problems=result.problems,
                       group_mean_increment=None if dataset.risk_groups is None else [
                           float(np.mean(np.diff(result.rewards(), axis=1)[dataset.risk_groups == g]))
                           for g in ("g1", "g2", "g3", "g4")])
            rows.append(row)
            warm = f"{row['warm_seconds']:>8.1f}" if args.repeat else f"{'':>8}"
            print(f"{model:<14}{setting:<10}{row['epochs']:>7} {row['stop']:<11}{row['gradient']:>11.3g}"
                  f"{row['loss']:>12.3f}{row['seconds']:>9.1f}{warm}  {'; '.join(row['problems'])[:150] or '-'}",
                  flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main(parse_args())
