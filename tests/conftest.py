"""Test-wide settings: CPU JAX (as in CI), no persistent compile cache."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Tests compile from scratch: no persistent cache from earlier runs can hide a compile.
os.environ["GPSJAX_COMPILE_CACHE"] = ""
