"""Repeated fits in one process: does each fit after the first stay cheap, and does memory plateau?

A user's cross-validation or bootstrap fits the same-shaped data many times.  This fits one small
dataset (the seed's random RMAB: N arms, M = 2, K, J trajectories of H steps, soft-Whittle experts at
temperature 0.1) ``--fits`` times per method, each with its own seed, and prints for each method the
first fit's time (compilation included), the median time of the fits after the first, the tracings
and XLA compilations after the first fit (counted through `jax.monitoring`: zero when the compiled
programs are reused), and the resident memory (RSS) after fits 1, 10, 100 and the last.

    python benchmarks/bench_repeated_fits.py                          # 200 NUTS fits, 200 MAP fits
    python benchmarks/bench_repeated_fits.py --fits 20 --methods nuts
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CHECKPOINTS = (1, 10, 100)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fits", type=int, default=200, help="fits per method")
    parser.add_argument("--methods", nargs="+", default=["nuts", "map"], choices=["nuts", "map", "vi"])
    parser.add_argument("--arms", type=int, default=10)
    parser.add_argument("--budget", type=int, default=2)
    parser.add_argument("--trajectories", type=int, default=2)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--chains", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--json", type=Path, default=None, help="write the rows here")
    return parser.parse_args(argv)


def resident_mib() -> float:
    """Resident memory of this process now (Linux ``/proc``; elsewhere the peak, from ``getrusage``)."""
    try:
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


class CompileCounter:
    """Tracings and XLA compilations while active, from `jax.monitoring`'s duration events."""

    def __init__(self):
        import jax

        self.traces = self.compiles = 0
        jax.monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, **kwargs):
        self.traces += event == "/jax/core/compile/jaxpr_trace_duration"
        self.compiles += event == "/jax/core/compile/backend_compile_duration"

    def close(self):
        import jax

        jax.monitoring.unregister_event_duration_listener(self._listen)


def main(args):
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(ROOT))
    import bayes_rmab as br

    problem = br.random_rmab(jax.random.key(0), args.arms, 2, budget=args.budget, discount=0.9)
    truth = br.random_rewards(jax.random.key(1), args.arms, 2)
    trajectories = br.rollout(jax.random.key(2), problem, truth, n_trajectories=args.trajectories,
                              horizon=args.horizon, temperature=0.1)
    methods = {"nuts": br.NUTS(num_chains=args.chains, num_warmup=args.warmup, num_samples=args.samples),
               "map": br.MAP(), "vi": br.VI(num_steps=500, num_samples=200)}
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"N={args.arms} M=2 K={args.budget} J={args.trajectories} H={args.horizon}; {args.fits} fits per method; "
          f"NUTS {args.chains} x ({args.warmup} + {args.samples}); {jax.local_device_count()} device(s), "
          f"load {load:.1f} at the start")
    checkpoints = [c for c in CHECKPOINTS if c < args.fits] + [args.fits]
    header = "".join(f"{f'RSS@{c}':>10}" for c in checkpoints)
    print(f"{'method':<7}{'first s':>9}{'median s':>10}{'traces':>8}{'compiles':>9}{header}  (MiB; traces and "
          "compiles after the first fit)")
    rows = []
    for name in args.methods:
        seconds, memory, counter = [], {}, None
        for i in range(args.fits):
            if i == 1:
                counter = CompileCounter()
            start = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                br.fit(problem, trajectories, method=methods[name], seed=i, progress_bar=False)
            seconds.append(time.perf_counter() - start)
            if i + 1 in checkpoints:
                memory[i + 1] = resident_mib()
        if counter is not None:
            counter.close()
        row = dict(method=name, fits=args.fits, first_seconds=seconds[0],
                   median_seconds=float(np.median(seconds[1:])) if len(seconds) > 1 else float("nan"),
                   traces_after_first=counter.traces if counter else 0,
                   compiles_after_first=counter.compiles if counter else 0,
                   rss_mib={str(k): round(v, 1) for k, v in memory.items()})
        rows.append(row)
        print(f"{name:<7}{row['first_seconds']:>9.2f}{row['median_seconds']:>10.3f}{row['traces_after_first']:>8}"
              f"{row['compiles_after_first']:>9}" + "".join(f"{memory[c]:>10.0f}" for c in checkpoints), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main(parse_args())
