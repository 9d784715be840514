"""The sharded arm axis gives the single-device answers (float64, relative 1e-8).

JAX fixes its device count when it starts, so the sharded runs happen in a child interpreter with
four virtual CPU devices (``--xla_force_host_platform_device_count=4``), `tests/sharded_run.py`;
within it each sharded result is compared with the same computation on unsharded inputs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from bayes_rmab.inference.sharding import arm_mesh, shard_along_arms, shard_expert_data

HERE = Path(__file__).resolve().parents[1]  # tests/, where the child script lives
TOLERANCE = 1e-8


@pytest.fixture(scope="module")
def sharded():
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    done = subprocess.run(
        [sys.executable, str(HERE / "sharded_run.py")], capture_output=True, text=True, env=env, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout)


def test_the_child_has_four_devices_and_really_shards(sharded):
    assert sharded["devices"] == 4
    for case in ("M2", "M3"):
        assert sharded[case]["input_devices"] == 4 and sharded[case]["gradient_devices"] == 4
    assert sharded["map"]["mesh_devices"] == 4


@pytest.mark.parametrize("case", ["M2", "M3"])
def test_sharded_likelihood_and_gradient_equal_single_device(sharded, case):
    """M = 2 (index tables) and M = 3 (the general Whittle solver), N = 16 over 4 devices."""
    assert sharded[case]["value"] <= TOLERANCE
    assert sharded[case]["gradient"] <= TOLERANCE


def test_sharded_map_fit_equals_single_device(sharded):
    """10 MAP epochs with shard_arms=True and False: rewards, loss and metric histories."""
    for quantity in ("rewards", "loss", "soft_k_l2"):
        assert sharded["map"][quantity] <= TOLERANCE, quantity


def test_nuts_runs_its_chains_across_devices(sharded):
    """Parallel chains (one per device): a second fit of same-shaped data traces and compiles nothing."""
    assert sharded["nuts_chains"] == 2
    assert sharded["nuts_repeat_compiles"] == 0 and sharded["nuts_seeds_differ"]


def test_one_device_is_the_unsharded_path():
    """Here (one CPU device) there is no mesh and the placement functions return their input."""
    assert jax.device_count() == 1
    assert arm_mesh(16) is None
    array = np.arange(6.0)
    assert shard_along_arms(array, None) is array
    data = object()
    assert shard_expert_data(data, None) is data


def test_mesh_uses_the_largest_device_count_dividing_n():
    devices = [jax.devices()[0]] * 6  # a stand-in list: only its length matters to the count
    assert arm_mesh(12, devices).devices.size == 6
    assert arm_mesh(10, devices).devices.size == 5
    assert arm_mesh(7, devices) is None


def test_nuts_refuses_sharded_arms():
    from bayes_rmab.inference.fitting import _mesh
    from bayes_rmab.inference.methods import MAP, NUTS

    with pytest.raises(ValueError, match="NUTS runs its chains in parallel"):
        _mesh(16, NUTS(), True)
    assert _mesh(16, NUTS(), None) is None and _mesh(16, MAP(), False) is None


def test_a_mesh_must_span_every_process(monkeypatch):
    """Several processes: a mesh that leaves one out is refused (that process could not run the fit)."""
    from types import SimpleNamespace

    from bayes_rmab.inference import fitting
    from bayes_rmab.inference.methods import MAP

    devices = np.array([SimpleNamespace(process_index=0)] * 2)  # both of the mesh's devices on process 0
    monkeypatch.setattr(fitting, "arm_mesh", lambda n_arms: SimpleNamespace(devices=devices))
    monkeypatch.setattr(fitting.jax, "process_count", lambda: 2)
    with pytest.raises(ValueError, match="leave out 1 of the 2 processes"):
        fitting._mesh(4, MAP(), None)
