"""What a fit will hold in memory, estimated before it starts, and a refusal in words when that is
more than the machine has (rather than an out-of-memory kill an hour later, or at once and silent).

`estimate_memory` counts what the method holds: every site (latent and derived) of every draw of every
chain, twice for NUTS (the compiled loop's buffer and its copy on the host), plus the pointwise
log-likelihood and the predictive actions that the storage plan keeps.  `check_memory` compares it with
``MemAvailable`` of ``/proc/meminfo``, or the room left under the process's address-space limit where
that is less (`available_memory`; no check where neither can be read), and
raises `MemoryRefusal` naming the numbers and the settings that would fit.  The sampler's own state
(one draw's worth per chain and its gradients) is small beside the draws and is not counted.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from bayes_rmab.inference.inference_data import extras_sizes

__all__ = ["MemoryEstimate", "MemoryRefusal", "Available", "estimate_memory", "available_memory", "check_memory"]

_GIB = 2**30


class MemoryRefusal(ValueError):
    """A fit that would hold more memory than the machine has: refused before it starts."""


class MemoryEstimate(NamedTuple):
    """Bytes a fit will hold (`estimate_memory`)."""

    draws: int  # every site of every draw, the method's copies included
    pointwise: int  # the pointwise log-likelihood
    predictive: int  # the posterior predictive actions (int8)
    values_per_draw: int  # values of one draw, all sites
    copies: int  # copies of the draws the method holds at once (NUTS: 2)
    itemsize: int  # bytes of one value

    @property
    def total(self) -> int:
        return self.draws + self.pointwise + self.predictive


def estimate_memory(site_shapes: dict, *, chains: int, draws: int, data_shape: tuple, pointwise: bool,
                    predictive: bool, nuts: bool, kind: str = "bernoulli", itemsize: int = 4) -> MemoryEstimate:
    """The bytes of a fit of ``chains`` x ``draws`` (per chain) draws of ``site_shapes`` (site -> shape of
    one draw) on data of shape (J, H, N), with the storage plan's ``pointwise`` (float64 values, as
    `bayes_rmab.inference.inference_data.extras_sizes` counts them) and ``predictive`` (int8)."""
    values = sum(math.prod(shape) for shape in site_shapes.values())
    copies = 2 if nuts else 1
    pointwise_values, predictive_values = extras_sizes(chains=chains, draws=draws, data_shape=data_shape, kind=kind)
    return MemoryEstimate(chains * draws * values * itemsize * copies, pointwise_values * 8 if pointwise else 0,
                          predictive_values if predictive else 0, values, copies, itemsize)


class Available(NamedTuple):
    """Memory a process can still take (`available_memory`)."""

    bytes: int | None  # None where it cannot be read
    source: str  # where the number comes from, in words ("this machine has available (MemAvailable)")


def available_memory() -> Available:
    """The bytes this process can still take: ``MemAvailable`` of ``/proc/meminfo``, or less where the
    process's address space is limited (``RLIMIT_AS``, e.g. ``ulimit -v`` or a benchmark's cap: the
    limit less what the process maps already, ``VmSize``; beyond it an allocation fails, JAX's
    ``RESOURCE_EXHAUSTED``), with which of the two it is; bytes None where neither can be read (not Linux)."""
    free = _meminfo_available()
    room = _address_space_room()
    if room is not None and (free is None or room < free):
        return Available(room, "this process may still map (its address-space limit, RLIMIT_AS, less what it maps)")
    return Available(free, "this machine has available (MemAvailable)")


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo", encoding="ascii") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _address_space_room() -> int | None:
    """``RLIMIT_AS`` less ``VmSize`` (bytes, at least 0), or None where the address space is not limited
    or that cannot be read."""
    try:
        import resource

        limit = resource.getrlimit(resource.RLIMIT_AS)[0]
        if limit == resource.RLIM_INFINITY:
            return None
        with open("/proc/self/status", encoding="ascii") as status:
            mapped = next(int(line.split()[1]) * 1024 for line in status if line.startswith("VmSize:"))
    except (ImportError, OSError, ValueError, IndexError, StopIteration):
        return None
    return max(0, limit - mapped)


def check_memory(need: MemoryEstimate, *, method: str, chains: int, draws: int,
                 available: Available | int | None = None) -> None:
    """Raise `MemoryRefusal` when ``need`` is more than ``available`` (default: `available_memory`; bytes
    alone are named "available"; bytes None: no check), with the numbers, where the available number
    comes from, and what would fit: fewer stored draws (``--samples``), one chain, VI in place of NUTS."""
    if available is None:
        available = available_memory()
    elif not isinstance(available, Available):
        available = Available(available, "available")
    available, source = available
    if available is None or need.total <= available:
        return
    copies = " (held twice while sampling)" if need.copies > 1 else ""
    parts = [f"{chains:,} chain(s) x {draws:,} draws x {need.values_per_draw:,} values x {need.itemsize} bytes"
             f"{copies} = {_gib(need.draws)}"]
    if need.pointwise:
        parts.append(f"pointwise log-likelihood {_gib(need.pointwise)}")
    if need.predictive:
        parts.append(f"predictive actions {_gib(need.predictive)}")
    per_draw = chains * need.values_per_draw * need.itemsize * need.copies
    room = available - need.pointwise - need.predictive
    fits = []
    if room >= per_draw:
        fits.append(f"--samples {room // per_draw:,} (fewer stored draws)")
    if method == "nuts":
        if chains > 1 and need.draws // chains + need.pointwise + need.predictive <= available:
            fits.append("--chains 1")
        fits.append("--method vi (its draws are bounded by what the file keeps)")
    advice = "; what would fit: " + ", ".join(fits) if fits else "; nothing would fit on this machine"
    raise MemoryRefusal(
        f"this {method.upper()} fit would hold about {_gib(need.total)} ({'; '.join(parts)}), more than the "
        f"{_gib(available)} {source}{advice}")


def _gib(count: int) -> str:
    """Bytes in words: GiB from a tenth of one, then MiB, then KiB."""
    for unit, size in (("GiB", _GIB), ("MiB", 2**20)):
        if count >= size / 10:
            return f"{count / size:.2f} {unit}"
    return f"{count / 1024:.1f} KiB"
