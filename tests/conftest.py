"""Test-wide settings: CPU JAX (as in CI), with tests/ importable for shared systems."""

import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Tests compile from scratch: no persistent cache from earlier runs can hide a compile.
os.environ["GPSJAX_COMPILE_CACHE"] = ""
sys.path.insert(0, os.path.dirname(__file__))
