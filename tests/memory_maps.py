"""The process's memory mappings against Linux's limit on them (vm.max_map_count), for
the suite's guard in tests/conftest.py."""

from __future__ import annotations

from typing import Optional

# Release the jit caches once a worker holds half the limit: one test file has added at
# most a few thousand mappings, so half of the default 65530 leaves ample room.
RELEASE_FRACTION = 0.5


def memory_map_count() -> Optional[int]:
    """How many mappings this process holds (None where /proc is absent)."""
    try:
        with open("/proc/self/maps") as maps:
            return sum(1 for _ in maps)
    except OSError:
        return None


def memory_map_limit() -> Optional[int]:
    """The kernel's limit on one process's mappings (None where unknown)."""
    try:
        with open("/proc/sys/vm/max_map_count") as limit:
            return int(limit.read())
    except (OSError, ValueError):
        return None


def should_release(count: Optional[int], limit: Optional[int]) -> bool:
    """Whether to drop the compiled programs now: past RELEASE_FRACTION of the limit, or
    always where either number is unknown (dropping is safe, only slower)."""
    if count is None or limit is None:
        return True
    return count > RELEASE_FRACTION * limit
