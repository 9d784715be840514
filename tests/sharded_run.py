"""Run by tests/inference/test_sharding.py in a child interpreter with several virtual CPU devices.

Prints one JSON object: for each case the largest relative difference between the sharded and the
single-device result, and how many devices the sharded inputs really span.  Usage:

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/sharded_run.py
"""

from __future__ import annotations

import json
import sys
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import bayes_rmab as br  # noqa: E402
from bayes_rmab.core.likelihood import expert_data, log_likelihood  # noqa: E402
from bayes_rmab.inference.sharding import arm_mesh, shard_along_arms, shard_expert_data  # noqa: E402


def relative(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def case(n_arms, n_states, budget, seed):
    problem = br.random_rmab(jax.random.key(seed), n_arms, n_states, budget=budget, discount=0.9)
    rewards = br.random_rewards(jax.random.key(seed + 1), n_arms, n_states)
    trajectories = br.rollout(jax.random.key(seed + 2), problem, rewards, n_trajectories=2, horizon=3, temperature=0.1)
    return problem, rewards, trajectories


def main() -> dict:
    out = {"devices": jax.device_count()}
    step = jax.jit(jax.value_and_grad(lambda r, data: log_likelihood(r, data, temperature=0.1)))
    for n_states in (2, 3):
        problem, rewards, trajectories = case(16, n_states, 3, n_states)
        data = expert_data(problem, trajectories)
        mesh = arm_mesh(problem.n_arms)
        sharded = shard_expert_data(data, mesh)
        probe = jnp.asarray(rewards) + 0.05  # away from the truth: a gradient worth comparing
        value, gradient = step(probe, data)
        sharded_rewards = shard_along_arms(probe, mesh, 0)
        value_s, gradient_s = step(sharded_rewards, sharded)
        out[f"M{n_states}"] = {
            "value": relative(value_s, value),
            "gradient": relative(gradient_s, gradient),
            "input_devices": len(sharded.states.sharding.device_set),
            "gradient_devices": len(gradient_s.sharding.device_set),
        }
    problem, rewards, trajectories = case(16, 2, 3, 7)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        track = br.soft_k_l2_callback(problem, rewards, trajectories.states, temperature=0.1)
        fits = {
            switch: br.fit(problem, trajectories, method=br.MAP(max_epochs=10), callback=track, shard_arms=switch,
                           progress_bar=False)
            for switch in (False, True)
        }
    from bayes_rmab.inference.fitting import _mesh

    out["map"] = {
        "mesh_devices": int(_mesh(problem.n_arms, br.MAP(), True).devices.size),
        "rewards": relative(fits[True].rewards(), fits[False].rewards()),
        "loss": relative(fits[True].idata.fit_history["loss"], fits[False].idata.fit_history["loss"]),
        "soft_k_l2": relative(fits[True].idata.fit_history["soft_k_l2"], fits[False].idata.fit_history["soft_k_l2"]),
    }
    compiles = []  # tracings and XLA compilations (a persistent cache serves compilations, never tracings)

    def listen(event, duration, **kwargs):
        compiles.append(event in ("/jax/core/compile/backend_compile_duration", "/jax/core/compile/jaxpr_trace_duration"))

    method = br.NUTS(num_chains=2, num_warmup=20, num_samples=20)  # 2 of 4 devices: chains in parallel
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        nuts = br.fit(problem, trajectories, method=method, progress_bar=False)
        jax.monitoring.register_event_duration_secs_listener(listen)
        again = br.fit(problem, trajectories, method=method, progress_bar=False, seed=1)
        jax.monitoring.unregister_event_duration_listener(listen)
    out["nuts_chains"] = int(nuts.idata.posterior.sizes["chain"])
    out["nuts_repeat_compiles"] = int(sum(compiles))
    out["nuts_seeds_differ"] = bool(not np.allclose(nuts.rewards(), again.rewards()))
    return out


if __name__ == "__main__":
    json.dump(main(), sys.stdout)
