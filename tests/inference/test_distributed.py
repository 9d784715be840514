"""Several JAX processes (`jax.distributed`, gloo on CPU) give the one-process posterior, whole on each.

The two-process run is `examples/two_processes.py`'s launcher: it starts two worker processes on a
port chosen at run time (each stopped, with its log shown, on a failure or after the timeout), each
fits MAP (fixed L-BFGS epochs) and VI (fixed steps) with the arms split over both processes' devices,
and the launcher fits the same in one process on one device.  About a minute of CPU (three processes
compile MAP and VI): slow-marked.  The cause of the first failure seen here (each process compiled a
different ELBO, and gloo aborted) has a cheap test of its own in `tests/inference/test_elbo.py`.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TOLERANCE = 1e-8


def load_example(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_two_processes_equal_one_process(tmp_path):
    """N = 16 over 2 processes of one CPU device each: MAP (10 epochs) and VI (20 steps, 10 draws)."""
    example = load_example("two_processes")
    args = example.parse_args(["--arms", "16", "--budget", "3", "--trajectories", "2", "--horizon", "3",
                               "--map-epochs", "10", "--vi-steps", "20", "--vi-samples", "10",
                               "--timeout", "400", "--out", str(tmp_path)])
    summary = example.main(args)
    assert summary == json.loads((tmp_path / "summary.json").read_text())
    assert summary["devices"] == 2 and summary["mesh_processes"] == [0, 1]  # the arms really span both
    assert summary["shapes"] == {"map": [1, 1, 16, 1], "vi": [1, 10, 16, 1]}  # every arm, on every process
    for name in ("map", "vi"):
        assert summary["processes_identical"][name], name
        assert summary["largest_relative_difference"][name] <= TOLERANCE, name
