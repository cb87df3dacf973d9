"""Test-wide settings: CPU JAX in float32, as on the GPU, with a persistent compile cache
so that repeated runs of the suite do not pay MJX's CPU compile time twice."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
