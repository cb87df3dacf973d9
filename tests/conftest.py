"""Test-wide settings: CPU JAX (as in CI), no persistent compile cache, and the compiled
programs released between test files once a worker nears Linux's limit on memory
mappings."""

import gc
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Tests compile from scratch: no persistent cache from earlier runs can hide a compile.
os.environ["GPSJAX_COMPILE_CACHE"] = ""

import jax  # noqa: E402  (after the settings above, which JAX reads when it starts)
import pytest  # noqa: E402

from memory_maps import memory_map_count, memory_map_limit, should_release  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Every program XLA compiles for the CPU keeps a few memory mappings for its code
    while a jit cache holds it, and one pytest worker runs many test files: on 2026-12-19
    a CI worker reached Linux's default limit of 65530 mappings (vm.max_map_count) in
    tests/test_finger.py, and XLA's next compile died with a segfault (reproduced by
    taking all but 1500 mappings before that test alone: XLA aborts in its compile). So
    once a worker holds half the limit, the programs compiled so far are dropped with the
    jit caches when a test file is done. Not after every file: files share programs (the
    same task's step, the same GPS config), and recompiling them costs minutes on CPU.
    Programs kept on purpose (tests/sim_fixtures.py's compiled rollouts) are held by
    reference and stay."""
    yield
    if should_release(memory_map_count(), memory_map_limit()):
        jax.clear_caches()
        gc.collect()
