"""Time `bayes_rmab.whittle_indices` against markovianbandit-pkg, side by side, on the same arms.

markovianbandit-pkg (Gast, Gaujal & Khun, "Testing indexability and computing Whittle and Gittins
index in subcubic time") is an exact per-arm implementation: a Python loop over arms, each solved by
its O(M^3) algorithm with an indexability check.  Ours is one jitted, batched call for all arms.
Both certify indexability; the indices of arms that both call indexable are compared.

    python benchmarks/bench_whittle.py              # N in {1000, 10000}, M in {2, 10}, discount 0.9
    python benchmarks/bench_whittle.py --quick      # tiny settings, a few seconds

Needs the ``bench`` extra (``pip install markovianbandit-pkg numba``).  Timings are wall-clock
medians after warm-up (JIT compilation for ours, numba compilation for the peer); the load average
is printed because a busy machine slows both sides.

OpenBLAS is limited to one thread (unless ``OPENBLAS_NUM_THREADS`` is already set): the peer calls
``scipy.linalg.solve`` on tiny matrices once per arm, and a multi-threaded OpenBLAS makes each call
10-30 times slower on a busy machine.  One thread is the peer's best case.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import platform
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy / scipy load OpenBLAS

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bayes_rmab.core.whittle import whittle  # noqa: E402

# Speed-ups asked of us at N = 10,000 (peer time / our time), by number of states.
TARGETS = {2: 200.0, 10: 20.0}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arms", type=int, nargs="+", default=[1000, 10000], help="N values")
    parser.add_argument("--states", type=int, nargs="+", default=[2, 10], help="M values")
    parser.add_argument("--discount", type=float, default=0.9)
    parser.add_argument("--repeats", type=int, default=7, help="timed runs of ours (median reported)")
    parser.add_argument(
        "--peer-budget",
        type=float,
        default=180.0,
        help="seconds the peer may take per setting; beyond that a subset of arms is timed and the time "
        "extrapolated linearly (reported as such)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="tiny settings: N=200, M in {2, 3}, 3 repeats")
    args = parser.parse_args(argv)
    if args.quick:
        args.arms, args.states, args.repeats = [200], [2, 3], 3
    return args


def random_arms(n_arms: int, n_states: int, rng: np.random.Generator):
    """Dense random arms: rows Dirichlet(1), rewards uniform on [0, 1]."""
    transitions = rng.dirichlet(np.ones(n_states), size=(n_arms, n_states, 2))
    rewards = rng.uniform(size=(n_arms, n_states))
    return transitions, rewards


def time_ours(transitions, rewards, discount, dtype, repeats):
    """(median seconds, indices, indexable) of the jitted batched solver, after one warm-up call."""
    solve = jax.jit(whittle)
    transitions = jax.device_put(jnp.asarray(transitions, dtype))
    rewards = jax.device_put(jnp.asarray(rewards, dtype))
    result = jax.block_until_ready(solve(transitions, rewards, discount))  # compile
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(solve(transitions, rewards, discount))
        times.append(time.perf_counter() - start)
    return float(np.median(times)), np.asarray(result.indices, np.float64), np.asarray(result.indexable)


def peer_arm(bandit_module, transitions, rewards, discount):
    """One arm through the peer's public API; rewards are state-only, so R0 = R1 = R."""
    model = bandit_module.RestlessBandit(transitions, np.stack([rewards, rewards], axis=1))
    indices = np.asarray(model.whittle_indices(check_indexability=True, discount=discount), np.float64)
    # model.indexable: False (not indexable), 1 or 2 (indexable, weakly or strongly), -1 (multichain)
    return indices, model.indexable is not False and model.indexable > 0


def time_peer(bandit_module, transitions, rewards, discount, budget):
    """(seconds for all N arms, arms timed, indices (timed, M), indexable (timed,)).

    If timing every arm would exceed ``budget`` seconds (estimated from the first 200), only as many
    arms as fit are timed and the time is scaled linearly to all N.
    """
    n_arms = transitions.shape[0]
    # The peer sets numpy to raise on division by zero at import; keep that while it runs, and only then.
    with np.errstate(divide="raise", invalid="raise"), contextlib.redirect_stdout(io.StringIO()):
        for i in range(min(5, n_arms)):  # numba compilation
            peer_arm(bandit_module, transitions[i], rewards[i], discount)
        probe = min(200, n_arms)
        start = time.perf_counter()
        for i in range(probe):
            peer_arm(bandit_module, transitions[i], rewards[i], discount)
        per_arm = (time.perf_counter() - start) / probe
        timed = n_arms if per_arm * n_arms <= budget else max(probe, int(budget / per_arm))
        indices, indexable = np.empty((timed, transitions.shape[1])), np.empty(timed, bool)
        start = time.perf_counter()
        for i in range(timed):
            indices[i], indexable[i] = peer_arm(bandit_module, transitions[i], rewards[i], discount)
        elapsed = time.perf_counter() - start
    return elapsed * n_arms / timed, timed, indices, indexable


def main(args: argparse.Namespace) -> list[dict]:
    saved = np.geterr()
    import markovianbandit  # noqa: PLC0415  (sets np.seterr globally at import)

    np.seterr(**saved)
    rng = np.random.default_rng(args.seed)
    print(
        f"bayes_rmab.core.whittle vs markovianbandit-pkg; discount {args.discount}; jax {jax.__version__} on "
        f"{jax.devices()[0].platform} ({os.cpu_count()} CPUs, {platform.processor() or platform.machine()}); "
        f"load average {os.getloadavg()[0]:.1f}; OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}"
    )
    rows = []
    for n_states in args.states:
        for n_arms in args.arms:
            transitions, rewards = random_arms(n_arms, n_states, rng)
            ours64, indices64, ok64 = time_ours(transitions, rewards, args.discount, jnp.float64, args.repeats)
            ours32, indices32, ok32 = time_ours(transitions, rewards, args.discount, jnp.float32, args.repeats)
            peer, timed, peer_indices, peer_ok = time_peer(
                markovianbandit, transitions, rewards, args.discount, args.peer_budget
            )
            # Ours again, after the peer, in case the machine's load changed meanwhile.
            ours64 = float(np.median([ours64, time_ours(transitions, rewards, args.discount, jnp.float64, args.repeats)[0]]))
            both = ok64[:timed] & peer_ok
            rows.append(
                dict(
                    N=n_arms,
                    M=n_states,
                    ours64=ours64,
                    ours32=ours32,
                    peer=peer,
                    timed=timed,
                    diff64=float(np.max(np.abs(indices64[:timed][both] - peer_indices[both]), initial=0.0)),
                    diff32=float(np.max(np.abs(indices32[:timed][both & ok32[:timed]] - peer_indices[both & ok32[:timed]]), initial=0.0)),
                    disagree=int(np.sum(ok64[:timed] != peer_ok)),
                    non_indexable=int(np.sum(~ok64)),
                )
            )
            print_row(rows[-1], header=len(rows) == 1)
    print_notes(rows)
    return rows


def print_row(row, header):
    if header:
        print(
            f"{'N':>6} {'M':>3} | {'ours f64':>10} {'ours f32':>10} | {'peer':>10} {'arms timed':>10} | "
            f"{'x f64':>7} {'x f32':>7} {'target':>6} | {'max|diff| f64':>13} {'f32':>9} | {'flags differ':>12} {'non-idx':>7}"
        )
    target = TARGETS.get(row["M"]) if row["N"] >= 10000 else None
    print(
        f"{row['N']:>6} {row['M']:>3} | {row['ours64'] * 1e3:>8.2f}ms {row['ours32'] * 1e3:>8.2f}ms | "
        f"{row['peer']:>9.3f}s {row['timed']:>10} | {row['peer'] / row['ours64']:>6.0f}x {row['peer'] / row['ours32']:>6.0f}x "
        f"{(f'{target:.0f}x' if target else '-'):>6} | {row['diff64']:>13.1e} {row['diff32']:>9.1e} | "
        f"{row['disagree']:>12} {row['non_indexable']:>7}"
    )


def print_notes(rows):
    for row in rows:
        if row["timed"] < row["N"]:
            print(
                f"note: N={row['N']}, M={row['M']}: the peer was timed on its first {row['timed']} arms and its "
                f"time scaled linearly to {row['N']} arms"
            )
    for row in rows:
        target = TARGETS.get(row["M"])
        if target and row["N"] >= 10000:
            verdict = "meets" if row["peer"] / row["ours64"] >= target else "MISSES"
            print(f"N={row['N']}, M={row['M']}: float64 speed-up {row['peer'] / row['ours64']:.0f}x {verdict} the {target:.0f}x target")
    print(
        "ours: one jitted call for all arms (median of repeats after compilation; all CPU threads XLA uses); "
        "peer: Python loop over arms, RestlessBandit(...).whittle_indices(discount) with its indexability check; "
        "'flags differ': arms one side calls indexable and the other not; max|diff| over arms both call indexable."
    )


if __name__ == "__main__":
    main(parse_args())
