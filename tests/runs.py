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
