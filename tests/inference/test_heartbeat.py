"""Progress off a terminal (`bayes_rmab.inference.heartbeat`): heartbeat lines with percent, elapsed and
time left when stderr is redirected, from a stage run by `fit`; on a (fake) terminal the bar as before."""

from __future__ import annotations

import io
import re
import sys
import time
import warnings

import jax
import pytest

from bayes_rmab.inference import heartbeat
from bayes_rmab.inference.heartbeat import Heartbeat, heartbeats, interval, progress_mode
from bayes_rmab.inference.tracking import Progress

LINE = re.compile(r"^bayes-rmab (?P<stage>[\w ]+): (?P<percent>\d+)% \([\d,]+ of [\d,]+ steps\), "
                  r"\d+ (?:s|min \d\d s|h \d\d min) elapsed, (?:about .+ left|time left not known yet)$")


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


class FakeTerminal(io.StringIO):
    def isatty(self):
        return True


def test_line_says_percent_elapsed_and_time_left():
    clock = FakeClock()
    beat = Heartbeat(1000, "nuts", every=3600, stream=io.StringIO(), clock=clock)
    try:
        clock.now = 100.0  # compiling: nothing done yet
        assert beat.line() == "bayes-rmab nuts: 0% (0 of 1,000 steps), 1 min 40 s elapsed, time left not known yet"
        beat.advance_to(100)  # the first report
        clock.now = 130.0
        beat.advance_to(400)  # 300 steps in 30 s since then: 600 left at 10 a second
        assert beat.line() == "bayes-rmab nuts: 40% (400 of 1,000 steps), 2 min 10 s elapsed, about 1 min 00 s left"
        beat.advance_to(300)  # late reports never move it back
        assert beat.done == 400
    finally:
        beat.close()
    assert beat.lines == 0  # no line written (every hour), so no closing line either


def test_a_one_step_stage_says_running_and_its_foreseen_time():
    """VI's check is one compiled call: its lines say "running" and the time foreseen from the steps'
    pace (`TimeEstimate.later_seconds`), not "0% (0 of 1 steps)" and "time left not known"."""
    clock = FakeClock()
    beat = Heartbeat(1, "vi's own check", every=3600, stream=io.StringIO(), clock=clock, expected_seconds=150.0)
    try:
        clock.now = 60.0
        assert beat.line() == ("bayes-rmab vi's own check: running, 1 min 00 s elapsed, about 1 min 30 s left "
                               "(foreseen: 2 min 30 s in all)")
        clock.now = 200.0
        assert beat.line() == ("bayes-rmab vi's own check: running, 3 min 20 s elapsed, longer than the 2 min 30 s "
                               "foreseen, time left not known")
        beat.advance_to(1)
        assert beat.line().startswith("bayes-rmab vi's own check: done, 3 min 20 s elapsed")
    finally:
        beat.close()
    unforeseen = Heartbeat(1, "vi's own check", every=3600, stream=io.StringIO(), clock=FakeClock())
    try:
        assert unforeseen.line() == "bayes-rmab vi's own check: running, 0 s elapsed, time left not known yet"
    finally:
        unforeseen.close()


def test_heartbeat_lines_from_a_stage_with_stderr_redirected(capsys):
    with Progress(50, "heartbeat", "stage", every=0.02) as bar:
        for _ in range(5):
            time.sleep(0.05)
            bar.update(10)
    err = capsys.readouterr().err.splitlines()
    beats = [line for line in err if LINE.match(line)]
    assert len(beats) >= 3, err
    assert {LINE.match(line)["stage"] for line in beats} == {"stage"}
    assert int(LINE.match(beats[-1])["percent"]) >= 60
    assert err[-1].startswith("bayes-rmab stage: 100% (50 of 50 steps), done in ")


def test_fit_writes_heartbeats_off_a_terminal(monkeypatch, capsys):
    """`fit`'s default, stderr redirected (capsys: not a terminal), a heartbeat every 50 ms."""
    from bayes_rmab.core.simulate import random_rewards, random_rmab, rollout
    from bayes_rmab.inference.fitting import fit
    from bayes_rmab.inference.methods import VI

    problem = random_rmab(jax.random.key(0), 3, 2, budget=1, discount=0.9)
    trajectories = rollout(jax.random.key(2), problem, random_rewards(jax.random.key(1), 3, 2), n_trajectories=2,
                           horizon=4, temperature=0.1)
    monkeypatch.setenv(heartbeat.ENVIRONMENT_VARIABLE, "0.05")
    assert not sys.stderr.isatty()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit(problem, trajectories, method=VI(num_steps=500, num_samples=10))
    err = capsys.readouterr().err.splitlines()
    beats = [line for line in err if LINE.match(line) and LINE.match(line)["stage"] == "vi"]
    assert beats, err
    assert any(line.startswith("bayes-rmab vi: 100% (500 of 500 steps), done in ") for line in err)
    # VI's check (one compiled call, after the steps): "running" and the time foreseen from the steps' pace
    assert any(line.startswith("bayes-rmab vi's own check: running, ") and "foreseen" in line for line in err), err
    assert any(line.startswith("bayes-rmab vi's own check: done in ") for line in err), err
    # progress_bar=False: nothing
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit(problem, trajectories, method=VI(num_steps=500, num_samples=10), progress_bar=False)
    assert "bayes-rmab vi" not in capsys.readouterr().err


def test_on_a_terminal_the_bar_is_unchanged(monkeypatch):
    terminal = FakeTerminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert progress_mode(None) == "bar" and progress_mode(True) == "bar" and progress_mode(False) is None
    with Progress(20, progress_mode(None), "vi", every=0.01) as bar:
        assert bar.bar is not None and bar.heartbeat is None
        for _ in range(4):
            time.sleep(0.03)
            bar.update(5)
    written = terminal.getvalue()
    assert "vi" in written and "20/20" in written  # tqdm's bar
    assert "elapsed" not in written and "bayes-rmab vi" not in written


def test_off_a_terminal_the_mode_and_quiet(monkeypatch):
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert progress_mode(None) == "heartbeat"
    assert progress_mode(True) == "bar"  # asked for: obeyed
    with heartbeats(False):  # bayes-rmab --quiet
        assert progress_mode(None) is None
        with Progress(3, progress_mode(None), "x") as bar:
            bar.update(3)
            assert bar.heartbeat is None and bar.n == 3
    assert progress_mode(None) == "heartbeat"


def test_interval_from_the_environment(monkeypatch):
    monkeypatch.delenv(heartbeat.ENVIRONMENT_VARIABLE, raising=False)
    assert interval() == 60.0
    monkeypatch.setenv(heartbeat.ENVIRONMENT_VARIABLE, "2.5")
    assert interval() == 2.5
    for bad in ("soon", "0", "-1"):
        monkeypatch.setenv(heartbeat.ENVIRONMENT_VARIABLE, bad)
        with pytest.raises(ValueError, match=heartbeat.ENVIRONMENT_VARIABLE):
            interval()
