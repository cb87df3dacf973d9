"""Helpers shared by the tests that drive scripts/train.py."""

import os
import subprocess
import sys

from gpsjax.run import run_files


def metric_rows(directory):
    """A run's metrics rows without the wall-clock field (which differs between runs)."""
    rows = run_files.read_metrics(directory)
    for row in rows:
        row.pop("seconds")
    return rows


def optimised_env(**extra) -> dict:
    """os.environ for a child process that runs many iterations, with ``extra`` set: XLA's
    backend optimisations back on (conftest turns them off for the suite), the costly LLVM
    passes still off. A compile-once test gains from the fast compile; a training child that
    runs many iterations loses by it (the measurement: docs/performance.md, "The test suite")."""
    flags = os.environ.get("XLA_FLAGS", "").replace("--xla_backend_optimization_level=0", "")
    return dict(os.environ, XLA_FLAGS=" ".join(flags.split()), **extra)


def fresh_process_outputs(code: str, times: int = 2) -> list:
    """stdout of ``python -c code`` run ``times`` times, each in a fresh CPU process (what
    a second start of train.py would see: caches on disk, nothing in memory)."""
    outputs = []
    for _ in range(times):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                             env={**os.environ, "JAX_PLATFORMS": "cpu"})
        assert out.returncode == 0, out.stderr[-2000:]
        outputs.append(out.stdout)
    return outputs


def straight_and_resumed_driver(repo: str, task: str, resume_after: int) -> str:
    """Python source for a child process that runs scripts/train.py three times (one compile
    serves all three): ``task`` for n iterations into ROOT/straight, and for
    ``resume_after`` iterations into ROOT/resumed, then resumed there to n. Its argv: ROOT,
    train.py's further flags as a JSON list, n. A test appends what else the child does."""
    return f"""
import json, sys
sys.path.insert(0, {repo!r})
from scripts import train
root, tiny, n = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])
assert train.main(["--task", {task!r}, "--iterations", str(n), "--output", root + "/straight", *tiny]) == 0
assert train.main(["--task", {task!r}, "--iterations", "{resume_after}", "--output", root + "/resumed", *tiny]) == 0
assert train.main(["--task", {task!r}, "--iterations", str(n), "--output", root + "/resumed", "--resume", *tiny]) == 0
"""
