"""XLA compiler options the library's heavy programs are compiled with (``jax.jit(compiler_options=...)``).

``CPU_OPTIONS`` turns off XLA:CPU's YNNPACK fusions (``xla_cpu_experimental_ynn_fusion_type``
empty), on these programs only, never process-wide.  jaxlib 0.10 hands the reductions of a
program's backward pass to YNNPACK, which ran them single-threaded and slowly: VI's step with
uncertain transitions at N = 100,000 (M = 2, float32, 2 cores; `benchmarks/bench_scale.py`'s shape)
took 0.29 s of CPU with them and 0.12 s without, the same program otherwise (profile: one YNN
reduction of 500,000 outputs took 80 ms a step).  The options are XLA:CPU's own; other backends
ignore them.
"""

from __future__ import annotations

__all__ = ["CPU_OPTIONS"]

CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
