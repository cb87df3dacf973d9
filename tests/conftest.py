"""Test-wide settings: CPU JAX (as in CI), with tests/ importable for shared systems."""

import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Must be set before jax is first imported (XLA reads its flags once); see
# gpsjax/__init__.py for the jaxlib CPU deadlock this avoids.
if "xla_cpu_use_thunk_runtime" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_thunk_runtime=false").strip()
sys.path.insert(0, os.path.dirname(__file__))
