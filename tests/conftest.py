"""Shared test configuration: the numerical checks compare against float64 references."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module.

    Every compiled CPU program keeps its memory mappings until its cache entry goes, and the library caches
    its programs on purpose (a second fit of the same shapes compiles nothing). Over the whole suite that
    passed Linux's 65,530 mappings per process (``vm.max_map_count``) and XLA crashed in a later compile.
    Tests within one module still share their compilations."""
    yield
    jax.clear_caches()
