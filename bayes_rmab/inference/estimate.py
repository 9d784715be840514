"""How long a fit will take and what it will hold, from its first compiled chunk of steps, in one line.

`bayes_rmab.inference.memory` refuses, before anything runs, a fit whose draws cannot fit in the
machine.  What it cannot know is the time: that depends on the machine, its load and the model.  So
the VI driver (`bayes_rmab.inference.vi.run_vi`) times its first chunk of steps (250 of the default
2,000), takes the time JAX spent compiling out of it (`compile_seconds`: JAX's own compile-duration
events), and extrapolates to the steps left and VI's own check, in step-equivalents of work
(`VI_CHECK_WORK`)::

    vi: estimated 8 min 31 s more: 1,750 steps at 0.21 s each, then VI's own check (about the work of
    608 steps, and its compiling) (the first 250 took 85 s, 33 s of it compiling); about 2.3 GiB held
    (1.9 GiB so far)

A user who sees "estimated 3 hours" stops the fit then, not after three hours.
"""

from __future__ import annotations

import contextlib
import resource
import sys
from typing import NamedTuple

import jax

__all__ = ["TimeEstimate", "compile_seconds", "peak_resident_bytes", "vi_check_work"]

# JAX's events whose durations are compilation (tracing, lowering, XLA's compile), not running
_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")
# A subset draw of VI's check (the model on 2,000 arms, the guide drawn in full) cost a tenth of an
# SVI step at N = 100,000 (20 s for 1,000 draws against 0.2 s a step); a full model evaluation (the
# group level's, the thresholds') about one step (0.18-0.3 s against 0.2-0.3 s, no gradient but
# `arm_terms`' second threshold solve)
SUBSET_DRAW_WORK, FULL_DRAW_WORK = 0.1, 1.0


class TimeEstimate(NamedTuple):
    """A fit's time from its first timed chunk (`line` says it in words)."""

    method: str  # "vi"
    steps_done: int  # steps in the timed chunk
    steps_total: int
    seconds: float  # the chunk's wall time, compiling included
    compiling: float  # of which compiling
    later_work: float  # work after the steps (VI's own check), in steps
    held_bytes: int  # peak resident memory so far plus what the fit will still add (its draws)
    peak_bytes: int  # peak resident memory so far

    @property
    def seconds_per_step(self) -> float:
        return max(self.seconds - self.compiling, 0.0) / max(self.steps_done, 1)

    @property
    def later_seconds(self) -> float:
        """The later work at the chunk's pace, and its compiling, counted as long as the chunk's (the check
        compiles the model a few times over, without gradients)."""
        return self.later_work * self.seconds_per_step + self.compiling if self.later_work else 0.0

    @property
    def seconds_left(self) -> float:
        """The steps left at the chunk's pace, then the later work (`later_seconds`)."""
        return (self.steps_total - self.steps_done) * self.seconds_per_step + self.later_seconds

    def line(self) -> str:
        later = (f", then VI's own check (about the work of {self.later_work:,.0f} steps, and its compiling)"
                 if self.later_work else "")
        return (f"{self.method}: estimated {_duration(self.seconds_left)} more: "
                f"{self.steps_total - self.steps_done:,} steps at {self.seconds_per_step:.3g} s each{later} "
                f"(the first {self.steps_done:,} took {_duration(self.seconds)}, {_duration(self.compiling)} of it "
                f"compiling); about {_gib(self.held_bytes)} held ({_gib(self.peak_bytes)} so far)")


def vi_check_work(grid: tuple[int, int, int], *, subset: bool, threshold_draws: int) -> float:
    """VI's own check (`bayes_rmab.inference.vi.diagnostic_grid`'s (draws, group draws, block draws)) in
    SVI steps of work: full model evaluations for the group level and the thresholds, subset ones (or
    full ones, for a cohort small enough to check every arm) for the arms."""
    draws, groups, blocks = grid
    arm_work = draws * (SUBSET_DRAW_WORK if subset else FULL_DRAW_WORK)
    return arm_work + FULL_DRAW_WORK * (groups * blocks + (threshold_draws if subset else 0))


@contextlib.contextmanager
def compile_seconds():
    """Within the block, JAX's compile time so far: ``with compile_seconds() as spent: ...; spent()``."""
    total = [0.0]

    def listen(event, seconds, **_):
        if event in _COMPILE_EVENTS:
            total[0] += seconds

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield lambda: total[0]
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def peak_resident_bytes() -> int:
    """This process's peak resident memory (``ru_maxrss``: KiB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{int(seconds // 60)} min {seconds % 60:02.0f} s"
    return f"{seconds / 3600:.1f} hours"


def _gib(count: int) -> str:
    return f"{count / 2**30:.1f} GiB" if count >= 2**30 / 10 else f"{count / 2**20:.0f} MiB"
