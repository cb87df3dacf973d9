"""Triangular solves that cannot wedge jaxlib's CPU runtime.

On CPU, jaxlib 0.10-0.11 runs a batched LAPACK triangular solve (strsm) by fanning the
batch out into the intra-op thread pool it is already running on and blocking; two such
solves running at once wedge a 2-core machine for good (gdb: both XLAEigen workers in
lapack_strsm's ParallelBatchMap; gps_iteration hung on its 2nd-5th call, CI included).
On CPU these functions use plain substitution in a ``fori_loop`` instead (the matrices
here are at most ~100 wide); on GPU and elsewhere, LAPACK/cuSOLVER as usual.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _substitute(T, B, lower: bool):
    """Solves T X = B by substitution. T: [n, n] triangular, B: [n, k]."""
    n = T.shape[-1]
    order = jnp.arange(n) if lower else jnp.arange(n - 1, -1, -1)

    def body(step, X):
        i = order[step]
        # Entries of X not yet solved are zero, so the full row product is the partial sum.
        return X.at[i].set((B[i] - T[i] @ X) / T[i, i])

    return jax.lax.fori_loop(0, n, body, jnp.zeros_like(B))


def solve_triangular(T: jax.Array, B: jax.Array, lower: bool) -> jax.Array:
    """T^-1 B for a triangular T [..., n, n] and B [..., n] or [..., n, k]."""
    vector = B.ndim == T.ndim - 1
    B2 = B[..., None] if vector else B

    def cpu(T, B2):
        batch = T.shape[:-2]
        flat_T = T.reshape((-1,) + T.shape[-2:])
        flat_B = jnp.broadcast_to(B2, batch + B2.shape[-2:]).reshape((-1,) + B2.shape[-2:])
        X = jax.vmap(lambda t, b: _substitute(t, b, lower))(flat_T, flat_B)
        return X.reshape(batch + B2.shape[-2:])

    def default(T, B2):
        return jax.scipy.linalg.solve_triangular(T, B2, lower=lower)

    X = jax.lax.platform_dependent(T, B2, cpu=cpu, default=default)
    return X[..., 0] if vector else X


def cho_solve(chol: jax.Array, B: jax.Array) -> jax.Array:
    """A^-1 B from the lower Cholesky factor of A."""
    return solve_triangular(jnp.swapaxes(chol, -1, -2), solve_triangular(chol, B, lower=True), lower=False)
