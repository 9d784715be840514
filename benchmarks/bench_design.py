"""Time the review design (`bayes_rmab.inference.design`) at D = 1,000 and 2,000 posterior draws.

The demo's shape by default: N = 100 beneficiaries, M = 2, K = 10, one trajectory of H = 26 weeks, so
Q = 2,600 candidate queries; a batch of 30 queries with 16 answer scenarios and a pool of 512.  The
reward draws are random (the design's cost does not depend on what they are).  Three stages, each a
median of ``--repeats`` runs after one warm-up run (compilation, timed separately):

* ``probabilities``: every draw's call probability at every candidate (`call_probabilities`) and its
  next-week top K (`next_week_top_k`): D Whittle solves and soft top-k's;
* ``information``, ``decision``, ``group_sd``: `choose_queries` with that objective (the decision score
  of each pick is computed for every objective; ``decision`` also scores every candidate by it;
  ``group_sd`` narrows 3 groups' values, `group_values` of the draws with the arms in 3 groups).

    python benchmarks/bench_design.py            # D in {1000, 2000}
    python benchmarks/bench_design.py --quick    # tiny settings, seconds
    python benchmarks/bench_design.py --objectives information group_sd   # some objectives only
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

try:
    import bayes_rmab  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from bayes_rmab.core.likelihood import expert_data  # noqa: E402
from bayes_rmab.core.problem import Trajectories  # noqa: E402
from bayes_rmab.core.simulate import random_rmab  # noqa: E402
from bayes_rmab.inference.design import call_probabilities, choose_queries, group_values, next_week_top_k  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--draws", type=int, nargs="+", default=[1000, 2000], help="D values")
    parser.add_argument("--arms", type=int, default=100)
    parser.add_argument("--weeks", type=int, default=26)
    parser.add_argument("--budget", type=int, default=10)
    parser.add_argument("--queries", type=int, default=30)
    parser.add_argument("--scenarios", type=int, default=16)
    parser.add_argument("--pool", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--objectives", nargs="+", default=["information", "decision", "group_sd"],
                        choices=["information", "decision", "group_sd"])
    parser.add_argument("--quick", action="store_true", help="D = 50, N = 10, H = 4, 5 queries")
    args = parser.parse_args(argv)
    if args.quick:
        args.draws, args.arms, args.weeks, args.budget, args.queries, args.repeats = [50], 10, 4, 2, 5, 1
    return args


def _timed(function, repeats):
    start = time.perf_counter()
    function()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return first, float(np.median(times))


def main(args: argparse.Namespace) -> dict:
    rng = np.random.default_rng(args.seed)
    problem = random_rmab(jax.random.key(args.seed), args.arms, 2, budget=args.budget, discount=0.95)
    states = rng.integers(0, 2, (1, args.weeks, args.arms))
    actions = (rng.random(states.shape).argsort(-1) < args.budget).astype(int)
    data = expert_data(problem, Trajectories(states, actions, 2, args.budget))
    print(f"load average {os.getloadavg()[0]:.2f}; N = {args.arms}, H = {args.weeks}, Q = {args.arms * args.weeks} "
          f"candidates, {args.queries} queries, {args.scenarios} scenarios, pool {args.pool}")
    print(f"{'draws':>6} {'stage':>14} {'first run s':>12} {'median s':>9}")
    results = {}
    for n_draws in args.draws:
        rewards = np.concatenate([np.zeros((n_draws, args.arms, 1)), rng.uniform(0, 1, (n_draws, args.arms, 1))], -1)
        holder = {}

        def probabilities():
            holder["p"] = np.asarray(call_probabilities(rewards, data, temperature=0.1)).reshape(n_draws, -1)
            holder["top"] = np.asarray(next_week_top_k(rewards, data, states[0, -1], budget=args.budget))

        stages = {"probabilities": probabilities}
        values = group_values(rewards, np.arange(args.arms) % 3)  # (D, 3)
        for objective in args.objectives:
            stages[objective] = lambda objective=objective: choose_queries(
                holder["p"], holder["top"], size=args.queries, objective=objective, scenarios=args.scenarios,
                pool=args.pool, seed=args.seed, values=values).queries
        for stage, function in stages.items():
            first, median = _timed(function, args.repeats)
            results[(n_draws, stage)] = median
            print(f"{n_draws:>6} {stage:>14} {first:>12.2f} {median:>9.2f}")
    return results


if __name__ == "__main__":
    main(parse_args())
