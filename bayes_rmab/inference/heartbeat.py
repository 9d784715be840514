"""Progress off a terminal: a line every minute or so, so that a job whose stderr goes to a log file
is never silent for an hour.

On a terminal a long stage shows a tqdm bar (`bayes_rmab.inference.tracking.Progress`); a bar's
carriage returns make no sense in a file, so off a terminal the stage writes a `Heartbeat` instead::

    bayes-rmab nuts: 42% (420 of 1,000 steps), 2 min 05 s elapsed, about 2 min 53 s left

every `interval` seconds (60; the environment variable ``BAYES_RMAB_HEARTBEAT_SECONDS`` sets another),
from a timer thread, so that a stage still compiling, or one slow step, is reported too, and a last
line when a stage that wrote one ends.  ``heartbeats(False)`` silences them (``bayes-rmab --quiet``).
Imports nothing heavy: the command line reads it before JAX is loaded.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time

__all__ = ["Heartbeat", "heartbeats", "interval", "progress_mode", "INTERVAL_SECONDS", "ENVIRONMENT_VARIABLE"]

INTERVAL_SECONDS = 60.0
ENVIRONMENT_VARIABLE = "BAYES_RMAB_HEARTBEAT_SECONDS"
_ENABLED = [True]


@contextlib.contextmanager
def heartbeats(enabled: bool):
    """Within the block, stages write heartbeat lines only when ``enabled``."""
    _ENABLED.append(bool(enabled))
    try:
        yield
    finally:
        _ENABLED.pop()


def interval() -> float:
    """Seconds between heartbeat lines: ``BAYES_RMAB_HEARTBEAT_SECONDS`` when set, else 60."""
    value = os.environ.get(ENVIRONMENT_VARIABLE)
    if not value:
        return INTERVAL_SECONDS
    try:
        seconds = float(value)
    except ValueError:
        raise ValueError(f"{ENVIRONMENT_VARIABLE} must be a number of seconds; got {value!r}") from None
    if not seconds > 0:
        raise ValueError(f"{ENVIRONMENT_VARIABLE} must be positive; got {value!r}")
    return seconds


def progress_mode(progress_bar: bool | str | None) -> str | None:
    """How a stage reports its progress: ``"bar"`` (``True``, or None on a terminal), ``"heartbeat"``
    (None off a terminal, unless `heartbeats` is off) or None (``False``: nothing)."""
    if progress_bar in ("bar", "heartbeat"):
        return progress_bar
    if progress_bar is None:
        if _isatty(sys.stderr):
            return "bar"
        return "heartbeat" if _ENABLED[-1] else None
    return "bar" if progress_bar else None


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or not a file
        return False


class Heartbeat:
    """A line on ``stream`` (default: stderr) every ``every`` seconds (default: `interval`) while
    open: percent done, elapsed, estimated time left.  ``advance_to(done)`` moves it; thread-safe
    enough for reports from JAX's callback thread (one int written, read by the timer)."""

    def __init__(self, total: int, description: str, *, every: float | None = None, stream=None, clock=time.monotonic,
                 expected_seconds: float | None = None):
        self.total, self.description, self.done = max(int(total), 0), description, 0
        self.expected_seconds = expected_seconds  # a one-step stage's duration foreseen elsewhere (VI's check)
        self.every = interval() if every is None else float(every)
        self.stream, self.clock = stream, clock
        self.started = clock()
        self.first = None  # (time, done) of the first report: the rate excludes the compilation before it
        self.lines = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name=f"bayes-rmab {description} heartbeat", daemon=True)
        self._thread.start()

    def advance_to(self, done: int) -> None:
        """``done`` steps done in all (reports may arrive out of order: it never moves back)."""
        done = max(self.done, int(done))
        if self.first is None:
            self.first = (self.clock(), done)
        self.done = done

    def close(self) -> None:
        """Stop the timer; a last line (``done in ...``) when any line was written."""
        self._stop.set()
        self._thread.join()
        if self.lines:
            counts = "" if self.total == 1 else f"{self._counts()}, "
            self._write(f"bayes-rmab {self.description}: {counts}done in {_duration(self.clock() - self.started)}")

    def line(self) -> str:
        """The heartbeat line now."""
        now = self.clock()
        words = f"bayes-rmab {self.description}: {self._counts()}, {_duration(now - self.started)} elapsed"
        left = self._left(now)
        if left is None and self.expected_seconds is not None and self.done == 0:
            expected = self.expected_seconds
            left = expected - (now - self.started)
            if left <= 0:
                return words + f", longer than the {_duration(expected)} foreseen, time left not known"
            return words + f", about {_duration(left)} left (foreseen: {_duration(expected)} in all)"
        return words + (f", about {_duration(left)} left" if left is not None else ", time left not known yet")

    def _counts(self) -> str:
        if self.total == 1:  # a stage of one piece of work (VI's check): a percentage would only say 0 or 100
            return "done" if self.done else "running"
        percent = 100.0 * self.done / self.total if self.total else 100.0
        return f"{percent:.0f}% ({self.done:,} of {self.total:,} steps)"

    def _left(self, now):
        """Seconds left at the rate since the first report (or, before a second one, since the start)."""
        if self.first is None or self.done == 0:
            return None
        since, done_then = self.first if self.done > self.first[1] else (self.started, 0)
        rate = (self.done - done_then) / max(now - since, 1e-9)
        return max(self.total - self.done, 0) / rate

    def _beat(self):
        while not self._stop.wait(self.every):
            self._write(self.line())

    def _write(self, text):
        stream = self.stream if self.stream is not None else sys.stderr
        try:
            print(text, file=stream, flush=True)
        except (OSError, ValueError):  # the log went away: the fit goes on
            return
        self.lines += 1


def _duration(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    hours, rest = divmod(seconds, 3600)
    minutes, seconds = divmod(rest, 60)
    if hours:
        return f"{hours} h {minutes:02d} min"
    if minutes:
        return f"{minutes} min {seconds:02d} s"
    return f"{seconds} s"
