"""Test-wide settings: CPU JAX (as in CI), XLA's fast-compile options, a persistent
compile cache that lives for this test run only, and the compiled programs released
between test files once a worker nears Linux's limit on memory mappings."""

import gc
import importlib.metadata
import json
import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# No persistent cache from earlier runs can hide a compile: until pytest_configure names
# this run's own (empty) directory, the cache is off.
os.environ["GPSJAX_COMPILE_CACHE"] = ""
# train.py's cache of traced programs off: it would compile a second form of each program
# the other tests compile in-process (tests/run/test_trace_cache.py turns it on where it tests it).
os.environ["GPSJAX_TRACE_CACHE"] = "0"
# XLA's LLVM backend optimisations off for every program the suite compiles, here and in
# the processes its tests start (they inherit XLA_FLAGS): compiling is most of the suite's
# time on a 2-core CPU, and its programs are too small for the speed of the generated code
# to matter. The HLO passes are unchanged, so every test sees the same program; measured
# here, one tiny pointmass GPS iteration compiles in 25 s against 39 s.
FAST_COMPILE_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
# And XLA's newer CPU fusion emitters off: with them off, alone on this machine, a pointmass
# GPS iteration compiled in 5.5 s against 11.5 s and the cuboid's test rollout in 25 s
# against 34 s, with the same numbers (docs/performance.md, "The test suite"). An XLA that
# does not know a flag in XLA_FLAGS aborts, so this one is set only for the jaxlib releases
# it was measured on.
if importlib.metadata.version("jaxlib").startswith("0.10."):
    FAST_COMPILE_FLAGS += " --xla_cpu_use_fusion_emitters=false"
if FAST_COMPILE_FLAGS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + FAST_COMPILE_FLAGS).strip()

import jax  # noqa: E402  (after the settings above, which JAX reads when it starts)
import pytest  # noqa: E402

from memory_maps import memory_map_count, memory_map_limit, should_release  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Every program XLA compiles for the CPU keeps a few memory mappings for its code
    while a jit cache holds it, and one pytest worker runs many test files: on 2026-12-19
    a CI worker reached Linux's default limit of 65530 mappings (vm.max_map_count) in
    tests/tasks/test_finger.py, and XLA's next compile died with a segfault (reproduced by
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


# --------------------------------------------------------------------------- compile cache
# One persistent compile cache per test run, empty at its start and shared by the pytest
# workers and the training processes they start in-process: a program dropped by the
# release above, or compiled in the other worker, or by an earlier test file, is read back
# in a second instead of compiled again (an MJX step takes minutes on a 2-core CPU). It is
# deleted when the run ends. The hang test, which must compile, and the cylinder and
# cuboid training children, whose programs no other test compiles, turn it off.
_CACHE_KEY = "gpsjax_xla_cache"


# The files that take minutes on the 2-core CI machine (an MJX training run or a float64
# rerun in a fixture or subprocess), the MJX training fixtures first. With --dist loadfile
# each worker takes the next file when it is free: sent out first, they run side by side
# while the short files fill in the gaps at the end, instead of one worker finishing a
# 6-minute file alone while the other idles (the collected order put tests/tasks/, the
# heaviest folder, last). The order also decides which programs one file finds in the
# compile cache that another compiled, so it is the order measured best, not the files
# sorted by their own times (docs/performance.md, "The test suite").
LONGEST_FIRST = ("tasks/test_cylinder.py", "tasks/test_cuboid.py", "tasks/test_finger.py", "iteration/test_gps.py",
                 "run/test_reliability.py", "core/test_x64.py", "run/test_train_cli.py", "mjx/test_sim.py",
                 "iteration/test_policy_inputs.py", "run/test_api.py", "iteration/test_sharding.py")


def pytest_collection_modifyitems(session, config, items):
    tests = os.path.dirname(os.path.abspath(__file__))
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    # Stable: within a file, and among the files not named, the collected order stays.
    items.sort(key=lambda item: rank.get(os.path.relpath(str(item.path), tests).replace(os.sep, "/"), len(rank)))


def pytest_configure(config):
    workerinput = getattr(config, "workerinput", None)
    if workerinput is None:  # the controller, or a run without pytest-xdist
        directory = config.stash.setdefault(_cache_stash, tempfile.mkdtemp(prefix="gpsjax-test-xla-"))
    else:
        directory = workerinput[_CACHE_KEY]
    os.environ["GPSJAX_COMPILE_CACHE"] = directory
    jax.config.update("jax_compilation_cache_dir", directory)
    config.stash[_counter_stash] = _CacheCounter(directory, workerinput.get("workerid") if workerinput else "main")


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node):  # pytest-xdist: hand the controller's directory to each worker
    node.workerinput[_CACHE_KEY] = node.config.stash[_cache_stash]


@pytest.hookimpl(tryfirst=True)
def pytest_sessionfinish(session):  # a worker's, before it reports to the controller
    counter = session.config.stash.get(_counter_stash, None)
    if counter is not None:
        counter.save()


def pytest_unconfigure(config):
    if getattr(config, "workerinput", None) is None and _cache_stash in config.stash:
        shutil.rmtree(config.stash[_cache_stash], ignore_errors=True)


def pytest_terminal_summary(terminalreporter, config):
    """One line: how many programs this run read back from its cache, and the compile time
    JAX estimates that saved (each worker writes its counts when its session finishes)."""
    directory = config.stash.get(_cache_stash, None)
    if directory is None:
        return
    config.stash[_counter_stash].save()
    hits = misses = 0
    saved = 0.0
    for name in os.listdir(directory):
        if name.startswith("counts-"):
            with open(os.path.join(directory, name)) as handle:
                c = json.load(handle)
            hits, misses, saved = hits + c["hits"], misses + c["misses"], saved + c["seconds_saved"]
    terminalreporter.write_line(f"compile cache of this run: {hits} programs read back, {misses} compiled and "
                                f"stored, ~{saved:.0f} s of compiling saved")


class _CacheCounter:
    """This worker's ``experiment.CompileCacheCounter``, written to the run's directory."""

    def __init__(self, directory, name):
        from gpsjax.run.experiment import CompileCacheCounter

        self.path = os.path.join(directory, f"counts-{name}.json")
        self.counter = CompileCacheCounter().start()

    def save(self):
        if os.path.isdir(os.path.dirname(self.path)):
            c = self.counter
            with open(self.path, "w") as handle:
                json.dump({"hits": c.hits, "misses": c.misses, "seconds_saved": c.seconds_saved}, handle)


_cache_stash = pytest.StashKey[str]()
_counter_stash = pytest.StashKey[_CacheCounter]()
