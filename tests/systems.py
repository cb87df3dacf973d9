"""Small systems with known answers, written as a user would write their own model.

``point_mass`` is a 2-D double integrator with drag: linear dynamics, so with a quadratic
cost the optimal controller and its cost follow from a Riccati recursion (``lqr_optimum``,
written here in numpy, independently of gpsjax). Its observation is a nonlinear but
invertible map of the state, so the global policy has something to learn.
"""

from __future__ import annotations

import numpy as np


from tasks.pointmass import ACTION_WEIGHT, TARGET, cost as point_mass_cost, make_env as point_mass  # noqa: F401 (re-exported to the tests)
from tasks.pointmass import matrices as point_mass_matrices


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
