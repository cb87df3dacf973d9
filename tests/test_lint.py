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


def _lint_imports(root):
    linter = shutil.which("lint-imports") or os.path.join(os.path.dirname(sys.executable), "lint-imports")
    return subprocess.run([linter, "--no-cache"], cwd=root, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(root)})


def test_the_wings_keep_their_import_rules():
    """import-linter over gpsjax/ with pyproject.toml's contracts: the pure-JAX core imports
    no MuJoCo, file I/O or other wing; the iteration no MuJoCo, simulator or run shell;
    the MJX wing nothing of the hand, the iteration or the shell; the hand neither the
    iteration nor the shell; the shell no simulator, and it is layered."""
    result = _lint_imports(ROOT)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-1000:]
    assert "0 broken" in result.stdout


def test_a_core_module_importing_the_simulator_breaks_a_contract(tmp_path):
    """The contracts can fail: a copy of the package whose LQR imports the MJX wing (even
    inside a function) is refused, and the report names that import."""
    shutil.copytree(os.path.join(ROOT, "gpsjax"), tmp_path / "gpsjax",
                    ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(os.path.join(ROOT, "pyproject.toml"), tmp_path / "pyproject.toml")
    lqr = tmp_path / "gpsjax" / "core" / "lqr.py"
    lqr.write_text(lqr.read_text() + "\n\ndef _leak():\n    from gpsjax.mjx import sim  # noqa: F401\n")
    result = _lint_imports(tmp_path)
    assert result.returncode != 0
    assert "0 broken" not in result.stdout and "gpsjax.core.lqr -> gpsjax.mjx.sim" in result.stdout
