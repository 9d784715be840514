"""Shared test configuration: the numerical checks compare against float64 references, and compiled
programs are shared across test modules and child processes through one session's compilation cache."""

import atexit
import os
import shutil
import tempfile

import jax
import pytest

jax.config.update("jax_enable_x64", True)

# The suite compiles hundreds of small programs and runs most of them a few times, so compiling is most
# of its CPU time.  Two XLA options make compiling cheaper:
# * LLVM's optimisation passes at level 0: about a seventh less CPU time over the suite;
# * XLA's older elemental emitters instead of its MLIR "fusion emitters"
#   (``--xla_cpu_use_fusion_emitters=false``): on the DF-IRL tests about 40% less CPU time again.
# The programs compute the same operations (no fast math either way); results may differ in the last
# bits, within every test's stated tolerance.  A user's own setting of either option is kept.  Set before
# JAX's first computation, which is when XLA reads them; the child processes of the CLI tests inherit them.
for _option, _value in (("xla_backend_optimization_level", "0"), ("xla_cpu_use_fusion_emitters", "false")):
    if _option not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{_option}={_value}".strip()

# JAX's persistent compilation cache, fresh for each test session (so every run still compiles each
# program once, as a clean clone does) and inherited by the child processes the CLI and sharding tests
# start: a program compiled by one module, or by one child, is read back by the next instead of being
# compiled again.  A user's own JAX_COMPILATION_CACHE_DIR is left alone.
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    _CACHE = tempfile.mkdtemp(prefix="bayes-rmab-tests-jax-cache-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")))


# Linux's limit is 65,530 memory mappings per process (``vm.max_map_count``); each compiled CPU program
# holds some until its cache entry goes.  Core, inference and baseline together reach about 45,000.
_MAPPINGS_BEFORE_CLEARING = 30_000


def _mappings() -> int:
    try:
        with open("/proc/self/maps") as maps:
            return sum(1 for _ in maps)
    except OSError:  # not Linux: clear after every module, as before
        return _MAPPINGS_BEFORE_CLEARING


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's in-memory compiled programs after a test module once the process holds many of them.

    Every compiled CPU program keeps its memory mappings until its cache entry goes, and the library caches
    its programs on purpose (a second fit of the same shapes compiles nothing). Over the whole suite that
    passed Linux's 65,530 mappings per process and XLA crashed in a later compile; clearing after every
    module instead made each module trace and load again what the one before had compiled. So: modules
    share their compiled programs until the mappings pass `_MAPPINGS_BEFORE_CLEARING`; after a clearing
    the persistent cache serves the programs again (traced, not compiled)."""
    yield
    if _mappings() >= _MAPPINGS_BEFORE_CLEARING:
        jax.clear_caches()
