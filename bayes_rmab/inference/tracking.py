"""What a running fit reports: a progress bar on a terminal, a heartbeat line every minute off one
(`bayes_rmab.inference.heartbeat`), moved from Python or from inside a compiled loop, and the user's
callback of the reward table.

The drivers of MAP and VI run their kernels in compiled chunks and move the bar between chunks;
NUTS runs warm-up and sampling in one compiled program and moves the bar from inside it
(`report_progress`, a host callback compiled in only when progress is shown).
"""

from __future__ import annotations

import sys

import jax

from bayes_rmab.inference.heartbeat import Heartbeat, progress_mode

__all__ = ["Progress", "report_progress", "as_callback", "callback_values", "progress_mode"]

# the bars open now, innermost last: `report_progress` moves the innermost
_OPEN: list = []


class Progress:
    """A stage's progress, a context manager: ``enabled`` True or ``"bar"``: a tqdm bar on stderr;
    ``"heartbeat"``: a line every minute or so (`bayes_rmab.inference.heartbeat.Heartbeat`, every
    ``every`` seconds if given; ``expected_seconds``: what a stage of one step is foreseen to take, said
    in its lines); False or None: only a counter (``n``).  `progress_mode` picks one."""

    def __init__(self, total: int, enabled, description: str, *, every: float | None = None,
                 expected_seconds: float | None = None):
        self.bar, self.heartbeat, self.n = None, None, 0
        self.total, self.description, self.every = total, description, every
        self.expected_seconds = expected_seconds
        self.mode = "heartbeat" if enabled == "heartbeat" else ("bar" if enabled else None)

    def __enter__(self):
        if self.mode == "bar":
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.total, desc=self.description, unit="step")
        elif self.mode == "heartbeat":
            self.heartbeat = Heartbeat(self.total, self.description, every=self.every,
                                       expected_seconds=self.expected_seconds)
        _OPEN.append(self)
        return self

    def __exit__(self, *exc):
        if self.mode is not None:
            jax.effects_barrier()  # the compiled loop's last reports, before the bar closes
        _OPEN.remove(self)
        if self.bar is not None:
            self.bar.close()
        if self.heartbeat is not None:
            self.heartbeat.close()

    def update(self, n: int):
        """``n`` more steps done."""
        self.n += n
        if self.bar is not None:
            self.bar.update(n)
        if self.heartbeat is not None:
            self.heartbeat.advance_to(self.n)

    def note(self, line: str):
        """One line on stderr beside the bar or the heartbeats (nothing when the stage shows nothing)."""
        if self.bar is not None:
            self.bar.write(line, file=sys.stderr)
        elif self.mode is not None:
            print(line, file=sys.stderr, flush=True)

    def advance_to(self, done: int):
        """``done`` steps done in all (reports may arrive out of order: the bar never moves back)."""
        if done > self.n:
            self.update(done - self.n)


def report_progress(done) -> None:
    """Inside compiled code: move the innermost open `Progress` to ``done`` steps (a scalar int array)."""
    jax.debug.callback(_advance_innermost, done)


def _advance_innermost(done):
    if _OPEN:
        _OPEN[-1].advance_to(int(done))


def as_callback(callback):
    """A user's callback as a pytree (an argument of the compiled loops, so that a new callback with
    same-shaped arrays reuses them), or None: a plain function becomes a `jax.tree_util.Partial`
    without arrays; a callable pytree (a Partial, a registered dataclass) stays."""
    if callback is None:
        return None
    if not callable(callback):
        raise TypeError(f"callback must be a function of the reward table (N, M); got {type(callback).__name__}")
    if jax.tree_util.treedef_is_leaf(jax.tree_util.tree_structure(callback)):
        return jax.tree_util.Partial(callback)
    return callback


def callback_values(callback, rewards) -> dict:
    """The callback's values at a reward table (N, M) as name -> array (``{}`` without a callback)."""
    if callback is None:
        return {}
    values = callback(rewards)
    return dict(values) if isinstance(values, dict) else {"callback": values}
