"""The cache of traced programs (gpsjax.run.trace_cache): a program read back gives the
numbers of the program traced afresh without tracing its Python, and anything its key
covers that changes (a source file, a shape) or a corrupt entry makes it trace again."""

import hashlib
import json

import jax
import numpy as np
import pytest

import tasks
from tasks import pointmass
from gpsjax.run import experiment, trace_cache
from gpsjax.iteration import gps
from runs import fresh_process_outputs
from scripts import train

pytestmark = pytest.mark.slow  # MJX-free, but each test compiles a GPS iteration


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run = experiment.build_run(str(tmp_path_factory.mktemp("run")), tasks.get("pointmass"), 0,
                               {"T": 5, "conditions": 2, "samples": 2}, 2)
    return run, (run.problem, run.state, jax.random.PRNGKey(3))


TRACES = {"count": 0}  # a module global: the key covers closure values, not these


def counted_iteration(*args):
    """_gps_iteration that counts how often its Python runs (once per trace)."""
    TRACES["count"] += 1
    return gps._gps_iteration(*args)


class CountingIteration:
    """``counted_iteration`` with the count seen from this test's start."""

    def __init__(self):
        self.start = TRACES["count"]

    @property
    def traces(self):
        return TRACES["count"] - self.start


def _leaves(tree):
    return [np.asarray(leaf) for leaf in jax.tree.leaves(tree)]


def _fresh_process():
    """What a new process has: nothing loaded yet (only the files on disk)."""
    trace_cache._LOADED.clear()


def test_a_program_read_back_gives_the_same_numbers_without_tracing(tiny_run, tmp_path):
    run, args = tiny_run
    reference = gps.gps_iteration(*args)
    body = CountingIteration()
    first = trace_cache.TraceCache(str(tmp_path))
    traced = first.wrap("gps_iteration", counted_iteration)(*args)
    assert body.traces == 1 and (first.hits, first.misses) == (0, 1)
    assert jax.tree.structure(traced) == jax.tree.structure(reference)
    for got, want in zip(_leaves(traced), _leaves(reference)):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    assert "1 traced program stored" in first.describe()

    _fresh_process()
    second = trace_cache.TraceCache(str(tmp_path))
    program = second.wrap("gps_iteration", counted_iteration)
    read_back = program(*args)
    assert body.traces == 1, "the stored program was traced again"
    assert (second.hits, second.misses) == (1, 0) and "read back, tracing skipped" in second.describe()
    for got, want in zip(_leaves(read_back), _leaves(traced)):
        np.testing.assert_array_equal(got, want)
    # The next iteration, from the read-back state, runs without any further trace.
    program(run.problem, read_back[0], jax.random.PRNGKey(4))
    assert body.traces == 1


def test_a_changed_source_file_or_shape_traces_again(tiny_run, tmp_path):
    _, args = tiny_run
    sources = tmp_path / "task_sources"
    sources.mkdir()
    (sources / "cost.py").write_text("WEIGHT = 1.0\n")
    body = CountingIteration()

    def call():
        _fresh_process()
        cache = trace_cache.TraceCache(str(tmp_path / "cache"), sources=[sources])
        cache.wrap("gps_iteration", counted_iteration)(*args)
        return cache

    assert call().misses == 1 and body.traces == 1
    assert call().hits == 1 and body.traces == 1  # unchanged: read back
    (sources / "cost.py").write_text("WEIGHT = 2.0\n")
    assert call().misses == 1 and body.traces == 2  # a changed file: traced afresh

    cache = trace_cache.TraceCache(str(tmp_path / "cache"))
    leaves, treedef = jax.tree.flatten(args)
    specs = [jax.ShapeDtypeStruct(np.shape(leaf), jax.numpy.result_type(leaf)) for leaf in leaves]

    def key(args, specs=specs, name="gps_iteration"):
        return cache._key(name, counted_iteration, args, jax.tree.structure(args), specs)

    wider = list(specs)
    index = next(i for i, s in enumerate(specs) if len(s.shape) >= 2)
    wider[index] = jax.ShapeDtypeStruct(specs[index].shape[:-1] + (specs[index].shape[-1] + 1,), specs[index].dtype)
    assert key(args) != key(args, wider) and key(args) != key(args, name="evaluate")
    # A rebuilt environment (new function objects, as in a new process) keys the same; one
    # whose functions close over another value (the force limit) does not.
    problem, state, rng = args
    rebuilt = problem.replace(env=pointmass.make_env())
    stronger = problem.replace(env=pointmass.make_env(force_limit=50.0))
    assert rebuilt.env.clip_action is not problem.env.clip_action
    assert key((rebuilt, state, rng)) == key(args)
    assert key((stronger, state, rng)) != key(args)


def test_the_key_is_the_same_in_a_new_process(tmp_path):
    """Everything but the arguments' structure, computed in two fresh processes: a part
    of the key that changed between processes (an address, a set order) would make every
    start miss."""
    code = ("import hashlib\n"
            "from gpsjax.iteration import gps\n"
            "from gpsjax.run import trace_cache\n"
            "from tasks import pointmass\n"
            "env = pointmass.make_env()\n"
            "functions = [env.reset, env.step, env.state, env.observe, env.clip_action, pointmass.cost,\n"
            "             gps._gps_iteration]\n"
            "digest = hashlib.sha256()\n"
            "trace_cache._fingerprint(functions, digest)\n"
            f"cache = trace_cache.TraceCache({str(tmp_path)!r})\n"
            "print(digest.hexdigest(), hashlib.sha256(cache._environment_key(functions).encode()).hexdigest())\n")
    keys = [out.split() for out in fresh_process_outputs(code)]
    assert keys[0] == keys[1] and len(keys[0]) == 2


def _compiled_function(source: str):
    namespace = {}
    exec(compile(source, "<trace-cache test>", "exec"), namespace)
    return namespace["f"]


def _function_fingerprint(function) -> str:
    digest = hashlib.sha256()
    trace_cache._fingerprint(function, digest)
    return digest.hexdigest()


def test_a_function_keys_alike_however_much_of_the_process_refers_to_its_constants():
    """A function's part of the key depends on its code, not on the reference counts of
    its constants (which marshal.dumps, the key's former basis, writes into its bytes:
    there a second train.py run in one process missed the cache of the first), and
    changes with its code."""
    source = "def f(x):\n    return (x, 'a string with spaces', 2.5, (1, 'a tuple with spaces'))\n"
    function = _compiled_function(source)
    before = _function_fingerprint(function)
    held = list(function.__code__.co_consts) * 3  # more of the process refers to them
    assert _function_fingerprint(function) == before
    assert _function_fingerprint(_compiled_function(source)) == before
    assert _function_fingerprint(_compiled_function(source.replace("2.5", "2.6"))) != before
    nested = "def f(x):\n    g = lambda y: y * {}\n    return g(x)\n"
    assert _function_fingerprint(_compiled_function(nested.format(3))) != \
        _function_fingerprint(_compiled_function(nested.format(4)))  # a nested code object's constant
    del held


def test_a_program_the_key_cannot_cover_runs_as_a_plain_jit(tiny_run, tmp_path):
    _, args = tiny_run

    class Body:  # a callable object: its state is not a closure the key can read
        def __call__(self, *args):
            return gps._gps_iteration(*args)

    cache = trace_cache.TraceCache(str(tmp_path))
    out = cache.wrap("gps_iteration", Body())(*args)
    assert (cache.hits, cache.misses, cache.failures) == (0, 0, 1) and not list(tmp_path.iterdir())
    for got, want in zip(_leaves(out), _leaves(gps.gps_iteration(*args))):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


def test_a_corrupt_entry_is_traced_afresh_and_rewritten(tiny_run, tmp_path):
    _, args = tiny_run
    body = CountingIteration()
    trace_cache.TraceCache(str(tmp_path)).wrap("gps_iteration", counted_iteration)(*args)
    (entry,) = tmp_path.glob("gps_iteration-*.exported")
    entry.write_bytes(b"not a program")
    _fresh_process()
    cache = trace_cache.TraceCache(str(tmp_path))
    out = cache.wrap("gps_iteration", counted_iteration)(*args)
    assert (cache.failures, cache.misses, body.traces) == (1, 1, 2)
    assert "1 program not read back or not stored" in cache.describe()
    reference = gps.gps_iteration(*args)[1]["sample_cost"]
    np.testing.assert_allclose(np.asarray(out[1]["sample_cost"]), np.asarray(reference), rtol=1e-6)
    _fresh_process()
    again = trace_cache.TraceCache(str(tmp_path))
    again.wrap("gps_iteration", counted_iteration)(*args)
    assert (again.hits, again.failures, body.traces) == (1, 0, 2)  # the rewritten entry reads


def test_train_reads_its_traced_programs_back_with_equal_numbers(tmp_path, monkeypatch, capsys):
    """Two runs of train.py with the test run's compile cache (conftest): the second says
    it skipped tracing, and both write the metrics of a run without the trace cache."""
    monkeypatch.setenv("GPSJAX_TRACE_CACHE", "1")
    common = ["--task", "pointmass", "--horizon", "5", "--conditions", "2", "--samples", "2",
              "--test-conditions", "2", "--validation-conditions", "0", "--iterations", "2", "--no-progress"]
    _fresh_process()
    assert train.main(common + ["--output", str(tmp_path / "a")]) == 0
    assert "2 traced programs stored" in capsys.readouterr().out  # the settle, the one-rollout iteration
    _fresh_process()
    assert train.main(common + ["--output", str(tmp_path / "b")]) == 0
    assert "2 traced programs read back, tracing skipped" in capsys.readouterr().out
    assert train.main(common + ["--output", str(tmp_path / "c"), "--no-trace-cache"]) == 0
    assert "traced program" not in capsys.readouterr().out

    def rows(name):
        with open(tmp_path / name / "metrics.jsonl") as handle:
            return [{k: v for k, v in json.loads(line).items() if k != "seconds"} for line in handle]

    assert rows("a") == rows("b")
    for with_cache, without in zip(rows("a"), rows("c")):
        for key, value in without.items():
            if isinstance(value, float):
                assert with_cache[key] == pytest.approx(value, rel=1e-5, abs=1e-7), key
            else:
                assert with_cache[key] == value, key
