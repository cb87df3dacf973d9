"""Quadratic expansion of a task cost along samples, by automatic differentiation.

The task gives l(x, u) as a JAX function; nothing here is hand-derived. Each sample is
expanded at its own (x_t, u_t) and the expansions are averaged in absolute form, so for
a cost that is already quadratic the result is exact whatever the samples are
(thesis 3.4.1: c_t ~ 1/2 xu^T c_xu,xu xu + xu^T c_xu + const).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from gpsjax.core.types import QuadraticCost, symmetrize

CostFn = Callable[[jax.Array, jax.Array], jax.Array]  # l(x [dX], u [dU]) -> []


def trajectory_costs(cost_fn: CostFn, X: jax.Array, U: jax.Array) -> jax.Array:
    """l(x_t, u_t) for every sample and step. X: [..., T, dX], U: [..., T, dU] -> [..., T]."""
    flat = jax.vmap(cost_fn)(X.reshape(-1, X.shape[-1]), U.reshape(-1, U.shape[-1]))
    return flat.reshape(X.shape[:-1])


def quadratic_expansion(cost_fn: CostFn, X: jax.Array, U: jax.Array, valid: jax.Array) -> QuadraticCost:
    """Average second-order expansion of the cost over the valid samples of one condition.

    X: [M, T, dX], U: [M, T, dU], valid: [M] bool -> QuadraticCost with Cm [T, dXU, dXU],
    cv [T, dXU], cc [T].
    """
    dX = X.shape[-1]

    def joint_cost(xu):
        return cost_fn(xu[:dX], xu[dX:])

    XU = jnp.concatenate([X, U], axis=-1)  # [M, T, dXU]
    value_grad_hess = jax.vmap(jax.vmap(lambda xu: (joint_cost(xu), jax.grad(joint_cost)(xu),
                                                    jax.hessian(joint_cost)(xu))))
    l, g, H = value_grad_hess(XU)
    # Re-centre each local expansion at xu = 0 so that expansions taken at different
    # points can be averaged: l(z) = l0 + g.(z - xu) + 1/2 (z - xu)^T H (z - xu).
    Hxu = jnp.einsum("mtij,mtj->mti", H, XU)
    cv = g - Hxu
    cc = l - jnp.einsum("mti,mti->mt", g, XU) + 0.5 * jnp.einsum("mti,mti->mt", XU, Hxu)

    weights = valid.astype(XU.dtype)
    weights = weights / jnp.maximum(weights.sum(), 1.0)

    def average(a):
        # jnp.where, not a product, so a NaN in an invalid sample cannot leak through.
        mask = valid.reshape((-1,) + (1,) * (a.ndim - 1))
        return jnp.tensordot(weights, jnp.where(mask, a, 0.0), axes=1)

    return QuadraticCost(Cm=symmetrize(average(H)), cv=average(cv), cc=average(cc))
