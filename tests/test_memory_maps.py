"""The suite's guard against running out of memory mappings (tests/conftest.py) rests on
one fact about XLA's CPU backend, checked here against the kernel's own count: a compiled
program holds mappings while a jit cache keeps it, and clearing the caches returns them."""

import gc
import os

import jax
import jax.numpy as jnp
import pytest


def memory_map_count() -> int:
    with open("/proc/self/maps") as maps:
        return sum(1 for _ in maps)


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
