"""ruff over the code (its rules are pyproject.toml's [tool.ruff]): an unused import, an
undefined name or a syntax error fails CI."""

import os
import shutil
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_ruff_finds_nothing():
    ruff = shutil.which("ruff") or os.path.join(os.path.dirname(sys.executable), "ruff")
    result = subprocess.run([ruff, "check", "gpsjax", "tasks", "scripts", "tests", "examples"], cwd=ROOT,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-1000:]


def test_the_wings_keep_their_import_rules():
    """import-linter over gpsjax/ with pyproject.toml's contracts: the pure-JAX core imports
    no MuJoCo, file I/O, iteration or run shell; the iteration no MuJoCo or run shell; the
    MuJoCo wing neither the iteration nor the shell; the run shell is layered."""
    linter = shutil.which("lint-imports") or os.path.join(os.path.dirname(sys.executable), "lint-imports")
    result = subprocess.run([linter, "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-1000:]
    assert "0 broken" in result.stdout
