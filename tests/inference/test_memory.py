"""The memory pre-check (`bayes_rmab.inference.memory`): the estimate's arithmetic, a refusal in words
with a small fake limit (through `fit` and the command line), and no refusal where the memory is there;
and the time estimate of a VI fit (`bayes_rmab.inference.estimate`)."""

from __future__ import annotations

import re
import warnings

import jax
import pytest

from bayes_rmab.core.data import RMABDataset, save_dataset
from bayes_rmab.core.simulate import random_rewards, random_rmab, rollout
from bayes_rmab.inference import memory
from bayes_rmab.inference.fitting import fit
from bayes_rmab.inference.memory import Available, MemoryRefusal, available_memory, check_memory, estimate_memory
from bayes_rmab.inference.methods import NUTS, VI

SHAPES = {"rewards": (1000, 2), "transitions": (1000, 2, 2, 2), "z": (1000,)}


def test_estimate_counts_draws_pointwise_and_predictive():
    need = estimate_memory(SHAPES, chains=4, draws=500, data_shape=(1, 26, 1000), pointwise=True, predictive=True,
                           nuts=True)
    assert need.values_per_draw == 11_000
    assert need.draws == 4 * 500 * 11_000 * 4 * 2  # float32, held twice by NUTS
    assert need.pointwise == 4 * 500 * 26 * 8  # 52 million decisions: per step (float64)
    assert need.predictive == 100 * 26 * 1000  # 100 draws of int8 actions
    assert need.total == need.draws + need.pointwise + need.predictive
    vi = estimate_memory(SHAPES, chains=1, draws=10, data_shape=(1, 26, 1000), pointwise=False, predictive=False,
                         nuts=False, itemsize=8)
    assert (vi.draws, vi.pointwise, vi.predictive) == (10 * 11_000 * 8, 0, 0)


def test_refusal_names_the_numbers_and_what_would_fit():
    need = estimate_memory(SHAPES, chains=4, draws=1000, data_shape=(1, 26, 1000), pointwise=False, predictive=False,
                           nuts=True)
    check_memory(need, method="nuts", chains=4, draws=1000, available=need.total)  # exactly enough: runs
    with pytest.raises(MemoryRefusal) as refused:
        check_memory(need, method="nuts", chains=4, draws=1000, available=Available(need.total // 3, "as measured"))
    words = str(refused.value)
    assert isinstance(refused.value, ValueError)
    assert "4 chain(s) x 1,000 draws x 11,000 values x 4 bytes (held twice while sampling)" in words
    assert "about 0.33 GiB" in words and "more than the 0.11 GiB as measured;" in words
    assert "--samples 333 (fewer stored draws)" in words and "--method vi" in words
    assert "--chains 1" in words  # a quarter of the draws fits in a third of the memory
    with pytest.raises(MemoryRefusal, match="more than the 0.0 KiB available; nothing would fit"):
        check_memory(need, method="vi", chains=1, draws=1000, available=10)  # bytes alone: named "available"


def test_available_memory_is_read():
    available = available_memory()
    assert available.bytes is None or available.bytes > 0
    assert "MemAvailable" in available.source or "RLIMIT_AS" in available.source


def test_an_address_space_limit_is_the_memory_there_is():
    """Under ``RLIMIT_AS`` (a benchmark's cap, ``ulimit -v``) an allocation beyond the limit fails in the
    process, whatever the machine has free: the room under it is what `available_memory` says, and a
    refusal names it.  In a child process, the limit 2 GiB above what it maps once imported."""
    code = """if True:
        import resource
        from bayes_rmab.inference import memory
        mapped = next(int(line.split()[1]) * 1024 for line in open("/proc/self/status") if line.startswith("VmSize:"))
        resource.setrlimit(resource.RLIMIT_AS, (mapped + 2 * 2**30, resource.RLIM_INFINITY))
        room, source = memory.available_memory()
        assert 1.9 * 2**30 < room <= 2 * 2**30 or room == memory._meminfo_available(), room
        need = memory.estimate_memory({"x": (2**30,)}, chains=1, draws=3, data_shape=(1, 1, 1), pointwise=False,
                                      predictive=False, nuts=False, itemsize=1)
        try:
            memory.check_memory(need, method="vi", chains=1, draws=3)
        except memory.MemoryRefusal as refusal:
            print(refusal)
    """
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "this VI fit would hold about 3.00 GiB" in out.stdout
    assert "RLIMIT_AS" in out.stdout or "MemAvailable" in out.stdout  # the latter on a machine with under 2 GiB free


@pytest.fixture(scope="module")
def small():
    problem = random_rmab(jax.random.key(0), 3, 2, budget=1, discount=0.9)
    trajectories = rollout(jax.random.key(2), problem, random_rewards(jax.random.key(1), 3, 2), n_trajectories=2,
                           horizon=4, temperature=0.1)
    return RMABDataset(problem, trajectories)


def test_fit_refuses_before_it_starts(small, monkeypatch):
    monkeypatch.setattr(memory, "available_memory", lambda: Available(1000, "fake"))  # a small fake limit
    ran = []
    monkeypatch.setattr("bayes_rmab.inference.fitting.run_nuts", lambda *a, **k: ran.append(1))
    with pytest.raises(MemoryRefusal, match=r"this NUTS fit would hold about .* more than the 1.0 KiB"):
        fit(small, method=NUTS(num_warmup=5, num_samples=50, num_chains=2), progress_bar=False)
    assert not ran  # refused before sampling
    # enough memory: the fit runs
    monkeypatch.setattr(memory, "available_memory", lambda: Available(2**40, "fake"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = fit(small, method=VI(num_steps=20, num_samples=5), progress_bar=False)
    assert result.idata.posterior.sizes["draw"] == 5


def test_cli_fit_refuses_in_words(small, tmp_path, monkeypatch, capsys):
    from bayes_rmab.workflow.cli import EXIT_BAD_INPUT, main

    data = tmp_path / "data.nc"
    save_dataset(small, data)
    monkeypatch.setattr(memory, "available_memory", lambda: Available(25_000, "fake"))  # the pointwise values fit, not 100 draws
    code = main(["fit", str(data), "--out", str(tmp_path / "p.nc"), "--method", "vi", "--samples", "100", "--quiet"])
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT
    assert "bayes-rmab fit: error: this VI fit would hold about" in err and "24.4 KiB" in err
    assert "1 chain(s) x 100 draws x" in err and "what would fit: --samples" in err
    assert not (tmp_path / "p.nc").exists()


def test_cli_fit_says_how_long_the_rest_will_take(small, tmp_path, capsys):
    """Off a terminal, after its first chunk of 250 steps a VI fit says in one line how long the rest
    will take (compiling taken out) and what it will hold, and its file keeps that line beside the
    seconds the steps and the check took."""
    from bayes_rmab.inference.results import load_fit
    from bayes_rmab.workflow.cli import EXIT_OK, main

    data = tmp_path / "data.nc"
    save_dataset(small, data)
    code = main(["fit", str(data), "--out", str(tmp_path / "p.nc"), "--method", "vi", "--steps", "500",
                 "--samples", "20"])
    err = capsys.readouterr().err
    assert code == EXIT_OK
    (line,) = [line for line in err.splitlines() if line.startswith("vi: estimated")]
    assert re.search(r"more: 250 steps at [0-9.e-]+ s each, then VI's own check \(about the work of 250 steps, "
                     r"and its compiling\) "
                     r"\(the first 250 took \d+ s, \d+ s of it compiling\); about [0-9.]+ [MG]iB held", line), line
    attrs = load_fit(tmp_path / "p.nc").idata.fit_history.attrs
    assert attrs["estimate"] == line and attrs["estimated_seconds_left"] >= 0
    assert attrs["steps_seconds"] > 0 and attrs["check_seconds"] > 0  # to the millisecond: never 0 for 500 steps and a check
