"""gpsjax: Guided Policy Search for dexterous in-hand manipulation, in JAX + MuJoCo MJX."""

import os as _os

# jaxlib 0.10-0.11 on CPU: a batched LAPACK call (triangular solve, Cholesky) run by the
# concurrent thunk executor fans its batch out into the intra-op thread pool it is
# already running on and blocks; two such calls at once wedge a 2-core machine for good
# (seen here: gps_iteration hung on its 2nd-5th call, both XLAEigen workers parked in
# lapack_strsm's ParallelBatchMap). The legacy CPU runtime runs thunks one after another
# and does not wedge. The flag only concerns the CPU backend; a user's own setting wins.
# XLA reads its flags when jax is first imported: import gpsjax before jax for this to apply.
if "xla_cpu_use_thunk_runtime" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_thunk_runtime=false").strip()

__version__ = "0.1.0"
