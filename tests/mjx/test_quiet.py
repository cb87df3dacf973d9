"""MJX's "Failed to import warp" probe lines are held back, unless Warp is asked for."""

import importlib.util
import os
import subprocess
import sys

import pytest

from gpsjax.mjx import _quiet

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.mark.skipif(importlib.util.find_spec("warp") is not None, reason="warp is installed: MJX prints nothing")
def test_warp_probe_is_silent_and_other_output_kept():
    # A fresh process (this one has imported MJX already); our own prints around the import.
    script = "print('before'); import gpsjax.mjx.sim; print('after')"
    result = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True,
                            timeout=300, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert result.returncode == 0, result.stderr
    assert "Failed to import" not in result.stdout + result.stderr
    assert result.stdout.split() == ["before", "after"]


def test_warp_backend_request_is_recognised():
    # MJX's own switch for the Warp backend: then its import failure is news, not noise.
    assert _quiet.warp_requested({"MJX_GPU_DEFAULT_WARP": "True"})
    assert not _quiet.warp_requested({"MJX_GPU_DEFAULT_WARP": "false"}) and not _quiet.warp_requested({})
