"""The suite's guard against running out of memory mappings (tests/conftest.py) rests on
one fact about XLA's CPU backend, checked here against the kernel's own count: a compiled
program holds mappings while a jit cache keeps it, and clearing the caches returns them."""

import gc
import os

import jax
import jax.numpy as jnp
import pytest

from memory_maps import memory_map_count, should_release


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="Linux /proc only")
def test_clearing_the_jit_caches_returns_the_mappings_of_compiled_programs():
    programs = 40
    scaled_sine = jax.jit(lambda x, n: jnp.sin(x) * n, static_argnums=1)
    # The first compiles of a process also map what stays (thread pools, allocator arenas).
    scaled_sine(jnp.ones(4), -1).block_until_ready()
    jax.clear_caches()
    gc.collect()
    before = memory_map_count()
    for n in range(programs):
        scaled_sine(jnp.ones(4), n).block_until_ready()  # one compile per static n
    held = memory_map_count() - before
    jax.clear_caches()
    gc.collect()
    returned = before + held - memory_map_count()
    # Each program holds mappings: 62 775 of them in one CI worker after 30 test files.
    assert held >= programs
    assert returned >= 0.8 * held


def test_the_guard_releases_past_half_the_limit_and_wherever_a_number_is_unknown():
    assert not should_release(1000, 65530)
    assert not should_release(32765, 65530)
    assert should_release(32766, 65530)
    assert should_release(62775, 65530)  # the CI worker that crashed
    assert should_release(None, 65530) and should_release(1000, None)

