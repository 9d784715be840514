"""Several processes: one fit with its arm axis split over the devices of two JAX processes.

JAX's distributed runtime (`jax.distributed.initialize`; on CPU its collectives go through gloo)
joins the processes; `fit` then splits the arms over every process's devices, and each process gets
the whole posterior back.  This script is both halves:

    python examples/two_processes.py                  # starts 2 processes on this machine, compares
    python examples/two_processes.py --processes 4 --devices-per-process 2

Without ``--process-id`` it is the launcher: it picks a free port, starts ``--processes`` copies of
itself as workers, waits for them (``--timeout``; on a failure or a timeout it stops them all and
shows the end of each one's log), runs the same fits in one process on one device, and writes
``summary.json``: the largest difference between each process's posterior and the one-process one,
and the times.  With ``--process-id`` it is one worker, as it would run on each host of a cluster:

    python examples/two_processes.py --coordinator host0:1234 --processes 2 --process-id 0   # on host0
    python examples/two_processes.py --coordinator host0:1234 --processes 2 --process-id 1   # on host1

The fits: MAP with a fixed number of L-BFGS epochs (no stopping rule, so every run makes the same
steps) and VI with a fixed number of steps, float64, same seed, on the seed's synthetic problem.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arms", type=int, default=1000, help="N, beneficiaries (arms); split over all devices")
    parser.add_argument("--states", type=int, default=2, help="M, engagement states per arm")
    parser.add_argument("--budget", type=int, default=100, help="K, calls per step")
    parser.add_argument("--trajectories", type=int, default=3, help="J, expert trajectories")
    parser.add_argument("--horizon", type=int, default=10, help="H, steps per trajectory")
    parser.add_argument("--map-epochs", type=int, default=50, help="MAP: L-BFGS epochs, all of them made")
    parser.add_argument("--vi-steps", type=int, default=200, help="VI: Adam steps")
    parser.add_argument("--vi-samples", type=int, default=100, help="VI: posterior draws")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--devices-per-process", type=int, default=1, help="CPU devices of each process")
    parser.add_argument("--timeout", type=float, default=600, help="launcher: seconds before the workers are stopped")
    parser.add_argument("--out", type=Path, default=Path("two_processes_out"), help="folder for the results")
    parser.add_argument("--process-id", type=int, default=None, help="run as this worker (0 .. processes - 1)")
    parser.add_argument("--coordinator", default=None, help="worker: host:port of process 0's coordinator")
    return parser.parse_args(argv)


def _methods(args):
    import bayes_rmab as br

    return {
        "map": br.MAP(max_epochs=args.map_epochs, tolerance=None, loss_tolerance=None),
        "vi": br.VI(num_steps=args.vi_steps, num_samples=args.vi_samples),
    }


def _fits(args, *, shard_arms) -> tuple[dict, dict]:
    """Each method's reward draws (chain, draw, N, M) and its time in seconds."""
    import warnings

    import jax

    import bayes_rmab as br

    keys = jax.random.split(jax.random.key(args.seed), 3)
    problem = br.random_rmab(keys[0], args.arms, args.states, budget=args.budget, discount=0.9)
    truth = br.random_rewards(keys[1], args.arms, args.states)
    expert = br.rollout(keys[2], problem, truth, n_trajectories=args.trajectories, horizon=args.horizon,
                        temperature=0.1)
    draws, seconds = {}, {}
    for name, method in _methods(args).items():
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # few steps: the fits may say they have not converged
            result = br.fit(problem, expert, method=method, seed=args.seed, shard_arms=shard_arms, progress_bar=False)
        draws[name] = np.asarray(result.idata.posterior["rewards"].values)  # every arm, on every process
        seconds[name] = time.perf_counter() - start
    return draws, seconds


def worker(args) -> dict:
    """One process of the distributed run: join, fit with the arms over every process's devices, save."""
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.processes,
                               process_id=args.process_id, initialization_timeout=120)
    from bayes_rmab.inference.sharding import arm_mesh

    mesh = arm_mesh(args.arms)
    spans = sorted({device.process_index for device in mesh.devices.flat}) if mesh is not None else [0]
    draws, seconds = _fits(args, shard_arms=None)
    args.out.mkdir(parents=True, exist_ok=True)
    np.savez(args.out / f"process{args.process_id}.npz", **draws)
    report = dict(process=args.process_id, processes=jax.process_count(), devices=jax.device_count(),
                  local_devices=jax.local_device_count(), mesh_processes=spans,
                  mesh_devices=0 if mesh is None else int(mesh.devices.size), seconds=seconds)
    (args.out / f"process{args.process_id}.json").write_text(json.dumps(report))
    jax.distributed.shutdown()
    return report


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        return probe.getsockname()[1]


def launch(args) -> dict:
    """Start the workers, wait for them (never past ``args.timeout``), fit in one process, compare."""
    import jax

    jax.config.update("jax_enable_x64", True)
    args.out.mkdir(parents=True, exist_ok=True)
    coordinator = f"localhost:{_free_port()}"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    if args.devices_per_process > 1:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={args.devices_per_process}"
    forwarded = ["--arms", args.arms, "--states", args.states, "--budget", args.budget, "--trajectories",
                 args.trajectories, "--horizon", args.horizon, "--map-epochs", args.map_epochs, "--vi-steps",
                 args.vi_steps, "--vi-samples", args.vi_samples, "--seed", args.seed, "--processes", args.processes,
                 "--out", args.out, "--coordinator", coordinator]
    workers, logs = [], []
    start = time.perf_counter()
    try:
        for process in range(args.processes):
            log = open(args.out / f"process{process}.log", "w")
            logs.append(log)
            command = [sys.executable, "-u", str(Path(__file__).resolve()), *map(str, forwarded), "--process-id", str(process)]
            # a session of its own: on a failure the whole worker (and anything it started) is stopped
            workers.append(subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
        deadline = start + args.timeout
        while any(worker.poll() is None for worker in workers):
            failed = [w for w in workers if w.poll() not in (None, 0)]
            if failed or time.perf_counter() > deadline:
                break  # a worker that died leaves the others waiting on it: stop them all
            time.sleep(0.2)
    finally:
        for worker in workers:
            if worker.poll() is None:
                os.killpg(worker.pid, signal.SIGKILL)
                worker.wait()
        for log in logs:
            log.close()
    distributed_seconds = time.perf_counter() - start
    codes = [worker.returncode for worker in workers]
    if any(code != 0 for code in codes):
        tails = "\n".join(f"--- process {p} (exit {code}) ---\n{_tail(args.out / f'process{p}.log')}"
                          for p, code in enumerate(codes))
        why = "timed out" if time.perf_counter() - start > args.timeout else "failed"
        raise RuntimeError(f"the {args.processes}-process run {why} after {distributed_seconds:.0f} s "
                           f"(exit codes {codes}; -9: stopped here)\n{tails}")
    reports = [json.loads((args.out / f"process{p}.json").read_text()) for p in range(args.processes)]
    results = [dict(np.load(args.out / f"process{p}.npz")) for p in range(args.processes)]
    reference, reference_seconds = _fits(args, shard_arms=False)
    summary = dict(
        processes=args.processes, devices=reports[0]["devices"], mesh_processes=reports[0]["mesh_processes"],
        mesh_devices=reports[0]["mesh_devices"], arms=args.arms,
        # largest |difference| relative to the largest |value|, over every process's draws
        largest_relative_difference={name: max(_relative(result[name], reference[name]) for result in results)
                                     for name in reference},
        processes_identical={name: all(np.array_equal(result[name], results[0][name]) for result in results)
                             for name in reference},
        shapes={name: list(reference[name].shape) for name in reference},
        seconds=dict(distributed_wall=distributed_seconds, per_process=[r["seconds"] for r in reports],
                     one_process=reference_seconds),
    )
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _relative(a, b) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _tail(path: Path, lines: int = 25) -> str:
    """The end of a worker's log, without the runtime's routine lines (W/I-prefixed, stack frames)."""
    text = path.read_text(errors="replace").splitlines() if path.exists() else ["(no log)"]
    kept = [line for line in text if not line.startswith(("I0000", "W0000", "    @"))]
    return "\n".join(kept[-lines:])


def main(args: argparse.Namespace) -> dict:
    if args.process_id is not None:
        try:
            return worker(args)
        except BaseException:
            # at once, with the traceback in the log: a normal exit would wait at JAX's shutdown
            # barrier for peers that wait on this process in a collective
            traceback.print_exc()
            sys.stdout.flush()
            os._exit(1)
    summary = launch(args)
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    main(parse_args())
