"""Small systems with known answers, written as a user would write their own model.

``point_mass`` is a 2-D double integrator with drag: linear dynamics, so with a quadratic
cost the optimal controller and its cost follow from a Riccati recursion (``lqr_optimum``,
written here in numpy, independently of gpsjax). Its observation is a nonlinear but
invertible map of the state, so the global policy has something to learn.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax.env import Environment

DT = 0.05
DRAG = 0.5
TARGET = np.array([0.5, -0.3])
ACTION_WEIGHT = 0.01


def point_mass_matrices():
    """x' = A x + B u with x = [p (2), v (2)], u = force (2)."""
    A = np.eye(4)
    A[:2, 2:] = DT * np.eye(2)
    A[2:, 2:] = (1 - DRAG * DT) * np.eye(2)
    B = np.zeros((4, 2))
    B[2:, :] = DT * np.eye(2)
    return A, B


def point_mass(torque_limit: float = 100.0) -> Environment:
    A, B = (jnp.asarray(m, jnp.float32) for m in point_mass_matrices())

    def reset(params, condition):
        return jnp.concatenate([condition, jnp.zeros(2)])

    def step(params, x, u):
        return params["A"] @ x + params["B"] @ u

    def observe(params, x):
        # Nonlinear, invertible: the policy must undo the squashing to act linearly in x.
        return jnp.concatenate([jnp.tanh(2.0 * x[:2]), x[:2] ** 3, x[2:]])

    return Environment(params={"A": A, "B": B}, reset=reset, step=step, state=lambda params, x: x,
                       observe=observe, clip_action=lambda u: jnp.clip(u, -torque_limit, torque_limit),
                       dX=4, dU=2, dO=6)


def point_mass_cost(x, u):
    return jnp.sum((x[:2] - TARGET) ** 2) + ACTION_WEIGHT * jnp.sum(u ** 2)


def lqr_optimum(x0: np.ndarray, T: int):
    """Optimal open-loop-equivalent cost of ``point_mass_cost`` from x0 over T recorded steps.

    The rollout records x_0..x_{T-1} and u_0..u_{T-1}; u_{T-1} influences nothing recorded,
    so its optimum is 0. Returns (total cost, gains K [T, dU, dX], offsets k [T, dU])."""
    A, B = point_mass_matrices()
    Q = np.zeros((4, 4))
    Q[:2, :2] = np.eye(2)
    q = np.zeros(4)
    q[:2] = -TARGET
    R = ACTION_WEIGHT * np.eye(2)
    const = float(TARGET @ TARGET)
    # V_t(x) = 1/2 x^T P x + p^T x + c; stage cost l = x^T Q x + 2 q^T x + const + u^T R u.
    P, p, c = 2 * Q, 2 * q, const
    K = np.zeros((T, 2, 4))
    k = np.zeros((T, 2))
    for t in range(T - 2, -1, -1):
        Qxx = 2 * Q + A.T @ P @ A
        Quu = 2 * R + B.T @ P @ B
        Qux = B.T @ P @ A
        Qx = 2 * q + A.T @ p
        Qu = B.T @ p
        K[t] = -np.linalg.solve(Quu, Qux)
        k[t] = -np.linalg.solve(Quu, Qu)
        P = Qxx + Qux.T @ K[t]
        P = 0.5 * (P + P.T)
        p = Qx + Qux.T @ k[t]
        c = const + c + 0.5 * k[t] @ Qu
    total = 0.5 * x0 @ P @ x0 + p @ x0 + c
    return float(total), K, k
