"""Test-wide settings: CPU JAX (as in CI), with tests/ importable for shared systems."""

import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
sys.path.insert(0, os.path.dirname(__file__))
