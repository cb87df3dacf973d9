"""Pytrees shared by every phase of the algorithm.

Shapes are for one condition unless stated; arrays for all conditions carry a leading
``N`` axis (functions are written per condition and ``vmap``-ed over conditions).
Symbols: N conditions, M samples per condition, T control steps, dX state, dU action,
dO observation, dXU = dX + dU, K mixture components, D data dimension.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gpsjax.core import linalg
from flax import struct


def symmetrize(matrix: jax.Array) -> jax.Array:
    """(A + A^T) / 2 over the last two axes: keeps covariances symmetric after round-off."""
    return 0.5 * (matrix + jnp.swapaxes(matrix, -1, -2))


def gaussian_factors(cov: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The factors every Gaussian here carries, from one covariance [..., d, d]: the
    symmetrised covariance, its lower Cholesky factor and its inverse (each [..., d, d]).
    The inverse is symmetrised too: two triangular solves leave it asymmetric by rounding,
    and the KL and the S-step's precision-weighted loss expect a symmetric precision."""
    cov = symmetrize(cov)
    chol = linalg.cholesky(cov)
    eye = jnp.broadcast_to(jnp.eye(cov.shape[-1], dtype=cov.dtype), cov.shape)
    return cov, chol, symmetrize(linalg.cho_solve(chol, eye))


@struct.dataclass
class LinearGaussianController:
    """Time-varying linear-Gaussian controller u_t ~ N(K_t x_t + k_t, cov_t).

    K: [T, dU, dX], k: [T, dU], cov: [T, dU, dU], chol: [T, dU, dU] (lower Cholesky
    factor, cov = chol chol^T), inv_cov: [T, dU, dU].
    """

    K: jax.Array
    k: jax.Array
    cov: jax.Array
    chol: jax.Array
    inv_cov: jax.Array

    @classmethod
    def from_cov(cls, K: jax.Array, k: jax.Array, cov: jax.Array) -> "LinearGaussianController":
        """Builds the controller and its derived factors from a covariance [..., dU, dU]."""
        cov, chol, inv_cov = gaussian_factors(cov)
        return cls(K=K, k=k, cov=cov, chol=chol, inv_cov=inv_cov)


@struct.dataclass
class LinearGaussianDynamics:
    """Time-varying linear-Gaussian dynamics x_{t+1} ~ N(Fm_t [x_t; u_t] + fv_t, cov_t).

    Fm: [T, dX, dXU], fv: [T, dX], cov: [T, dX, dX] (the last step is unused),
    x0_mean: [dX], x0_cov: [dX, dX] (initial-state distribution P_1).
    """

    Fm: jax.Array
    fv: jax.Array
    cov: jax.Array
    x0_mean: jax.Array
    x0_cov: jax.Array


@struct.dataclass
class QuadraticCost:
    """Quadratic expansion l_t(x, u) ~ 1/2 xu^T Cm_t xu + xu^T cv_t + cc_t, xu = [x; u].

    Cm: [T, dXU, dXU], cv: [T, dXU], cc: [T].
    """

    Cm: jax.Array
    cv: jax.Array
    cc: jax.Array


@struct.dataclass
class TrajectoryDistribution:
    """Gaussian marginals over xu_t of a controller under linear-Gaussian dynamics.

    mean: [T, dXU], cov: [T, dXU, dXU].
    """

    mean: jax.Array
    cov: jax.Array


@struct.dataclass
class Samples:
    """A batch of rollouts.

    X: [N, M, T, dX] states, U: [N, M, T, dU] applied actions, O: [N, M, T, dO]
    observations, valid: [N, M] bool, False for a rollout that produced a non-finite value
    (its arrays are zeroed so they cannot poison later sums; every consumer weights by
    ``valid``).
    """

    X: jax.Array
    U: jax.Array
    O: jax.Array
    valid: jax.Array


@struct.dataclass
class GaussianMixture:
    """A Gaussian mixture over D-dimensional points.

    log_weights: [K], means: [K, D], covs: [K, D, D].
    """

    log_weights: jax.Array
    means: jax.Array
    covs: jax.Array


@struct.dataclass
class NormalInverseWishart:
    """Normal-Inverse-Wishart prior over a Gaussian's mean and covariance.

    mu0: [D], Phi: [D, D] scale matrix, m: [] mean pseudo-count, n0: [] covariance
    pseudo-count.
    """

    mu0: jax.Array
    Phi: jax.Array
    m: jax.Array
    n0: jax.Array
