"""Cholesky factorisation and triangular solves that cannot wedge jaxlib's CPU runtime.

On CPU, jaxlib 0.10-0.11 runs a batched LAPACK factorisation or triangular solve
(spotrf, strsm) by fanning the batch out into the intra-op thread pool it is already
running on and blocking until the pieces are done; two such calls running at once (two
independent ones inside one program, or two programs in flight) can each hold a worker
while waiting for work only the other worker could run, which wedges a 2-core machine
for good (gdb: both XLAEigen workers in ParallelBatchMap's BlockingCounter::Wait, under
lapack_strsm and later lapack_spotrf; training hung after iteration 1 or 2, CI too).
On CPU these functions therefore never call LAPACK: the factorisation is the
column-by-column Cholesky-Banachiewicz recurrence and the solves plain substitution,
each a ``fori_loop`` of vector operations (the matrices here are at most ~150 wide, so
the O(n^3) loop costs little). On GPU and elsewhere, cuSOLVER/LAPACK as usual.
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


def _cholesky_columns(A):
    """Lower Cholesky factor of one symmetric A [n, n] by columns; NaN where A is not PD,
    as LAPACK's result is (callers test ``isfinite``)."""
    n = A.shape[-1]
    rows = jnp.arange(n)

    def body(j, L):
        # Columns >= j of L are still zero, so L @ L[j] sums over k < j only.
        v = A[:, j] - L @ L[j]
        pivot = jnp.sqrt(v[j])  # NaN for a non-positive pivot
        column = jnp.where(rows > j, v / pivot, jnp.where(rows == j, pivot, 0.0))
        return L.at[:, j].set(column)

    return jax.lax.fori_loop(0, n, body, jnp.zeros_like(A))


def cholesky(A: jax.Array) -> jax.Array:
    """Lower Cholesky factor of symmetric A [..., n, n] (symmetrised first, as
    jnp.linalg.cholesky does). Not PD: non-finite entries, as jnp.linalg.cholesky."""

    def cpu(A):
        # jnp.linalg.cholesky symmetrises its input the same way.
        A = 0.5 * (A + jnp.swapaxes(A, -1, -2))
        flat = A.reshape((-1,) + A.shape[-2:])
        return jax.vmap(_cholesky_columns)(flat).reshape(A.shape)

    return jax.lax.platform_dependent(A, cpu=cpu, default=jnp.linalg.cholesky)


def solve_triangular(T: jax.Array, B: jax.Array, lower: bool) -> jax.Array:
    """T^-1 B for a triangular T [..., n, n] and B [..., n] or [..., n, k]."""
    vector = B.ndim == T.ndim - 1
    # One dtype for both (a float32 factor may meet float64 data under jax_enable_x64).
    dtype = jnp.result_type(T, B)
    T, B = T.astype(dtype), B.astype(dtype)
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
