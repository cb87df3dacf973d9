"""Random linear-Gaussian problems for the LQR and trajectory-optimisation tests.

Arrays are float64 numpy holding float32-representable values (``f32``), so a numpy
reference computes with exactly the values JAX sees; ``jax_dynamics`` / ``jax_cost`` /
``jax_controller`` turn them into the library's structs.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from gpsjax.core.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost


def f32(a):
    """Rounds to float32 and back."""
    return np.asarray(a, np.float32).astype(np.float64)


def spd(rng, n, scale=1.0, floor=0.3):
    """A random symmetric positive-definite [n, n], eigenvalues >= scale * floor."""
    m = rng.normal(size=(n, n))
    return f32(scale * (m @ m.T / n + floor * np.eye(n)))


def random_dynamics(rng, T, dX, dU, noise=0.02, jitter=0.02):
    """Stable-ish x' = [A B] [x; u] + fv + N(0, cov), [A B] jittered per step by ``jitter``
    (0: one matrix for all steps): dict Fm [T, dX, dX+dU], fv, cov, x0_mean, x0_cov."""
    A = np.eye(dX) + 0.15 * rng.normal(size=(dX, dX))
    B = 0.5 * rng.normal(size=(dX, dU))
    AB = np.concatenate([A, B], 1)
    if jitter:
        Fm = np.stack([AB + jitter * rng.normal(size=AB.shape) for _ in range(T)])
    else:
        Fm = np.stack([AB] * T)
    fv = f32(0.1 * rng.normal(size=(T, dX)))
    cov = np.stack([spd(rng, dX, noise) for _ in range(T)])
    x0_mean = f32(rng.normal(size=dX))
    x0_cov = spd(rng, dX, 0.05)
    return dict(Fm=f32(Fm), fv=fv, cov=cov, x0_mean=x0_mean, x0_cov=x0_cov)


def random_cost(rng, T, dXU, drive=1.0, constant=True):
    """A positive-definite quadratic cost per step: dict Cm [T, dXU, dXU], cv (scaled by
    ``drive``, which pulls the optimum away from 0), cc (random, or zeros)."""
    Cm = np.stack([spd(rng, dXU) for _ in range(T)])
    cv = f32(drive * rng.normal(size=(T, dXU)))
    cc = f32(rng.normal(size=T)) if constant else np.zeros(T)
    return dict(Cm=Cm, cv=cv, cc=cc)


def random_controller(rng, T, dX, dU, gain=0.3, cov_scale=0.2):
    """dict K [T, dU, dX], k [T, dU], cov [T, dU, dU]."""
    K = f32(gain * rng.normal(size=(T, dU, dX)))
    k = f32(0.3 * rng.normal(size=(T, dU)))
    cov = np.stack([spd(rng, dU, cov_scale) for _ in range(T)])
    return dict(K=K, k=k, cov=cov)


def jax_dynamics(d) -> LinearGaussianDynamics:
    return LinearGaussianDynamics(**{n: jnp.asarray(v, jnp.float32) for n, v in d.items()})


def jax_cost(c) -> QuadraticCost:
    return QuadraticCost(**{n: jnp.asarray(v, jnp.float32) for n, v in c.items()})


def jax_controller(c) -> LinearGaussianController:
    return LinearGaussianController.from_cov(*(jnp.asarray(c[n], jnp.float32) for n in ("K", "k", "cov")))
