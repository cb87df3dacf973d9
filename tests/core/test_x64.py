"""The numeric tests once more with jax_enable_x64, as a user checking numerics runs them.

In a subprocess, since x64 is process-wide and must be set before JAX starts. The same
truths (closed forms, numpy references, brute-force optima) must hold in float64, and
nothing may break on dtypes: float32 arrays meeting float64 ones is what x64 does to
code that builds arrays without a dtype.
"""

import os
import subprocess
import sys
import pytest

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NUMERIC = ["tests/core/test_gmm.py", "tests/core/test_lqr.py", "tests/core/test_cstep.py", "tests/core/test_trajopt.py",
           "tests/core/test_dynamics.py", "tests/core/test_linalg.py"]


def test_numeric_tests_pass_in_float64():
    env = dict(os.environ, JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu")
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *NUMERIC,
         # Not the lowering of a whole GPS iteration (test_linalg's lapack check: a dtype-free
         # question of which custom calls appear, and 30 s of compiling in float64 too).
         "-k", "not subprocess and not wedge and not calls_no_lapack"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-3000:]
