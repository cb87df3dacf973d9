"""A 2-D point mass with drag: the smallest task, for smoke tests and as an example of a
user-defined system in a few lines of JAX (linear dynamics, so the optimum is known)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from gpsjax.core.env import Environment
from gpsjax.run.task import Task

DT = 0.05
DRAG = 0.5
TARGET = np.array([0.5, -0.3])
ACTION_WEIGHT = 0.01


def matrices():
    """x' = A x + B u with x = [p (2), v (2)], u = force (2)."""
    A = np.eye(4)
    A[:2, 2:] = DT * np.eye(2)
    A[2:, 2:] = (1 - DRAG * DT) * np.eye(2)
    B = np.zeros((4, 2))
    B[2:, :] = DT * np.eye(2)
    return A, B


def make_env(force_limit: float = 100.0) -> Environment:
    A, B = (jnp.asarray(m, jnp.float32) for m in matrices())

    def reset(params, condition):
        return jnp.concatenate([condition, jnp.zeros(2)])

    def step(params, x, u):
        return params["A"] @ x + params["B"] @ u

    def observe(params, x):
        # Nonlinear but invertible: the policy must undo the squashing to act linearly in x.
        return jnp.concatenate([jnp.tanh(2.0 * x[:2]), x[:2] ** 3, x[2:]])

    return Environment.create({"A": A, "B": B}, reset, step, state=lambda params, x: x, observe=observe,
                              clip_action=lambda u: jnp.clip(u, -force_limit, force_limit), dU=2,
                              condition=jnp.zeros(2))


def cost(x, u):
    return jnp.sum((x[:2] - TARGET) ** 2) + ACTION_WEIGHT * jnp.sum(u ** 2)


def sample_conditions(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(-0.5, 0.5, size=(n, 2)).astype(np.float32)


def metrics(X: np.ndarray, U: np.ndarray) -> dict:
    return {"final_distance": np.linalg.norm(X[:, -1, :2] - TARGET, axis=-1)}


TASK = Task(
    name="pointmass",
    description="2-D point mass reaching a target (smoke test / example)",
    make_env=make_env,
    cost=cost,
    sample_conditions=sample_conditions,
    metrics=metrics,
    headline="final_distance",
    defaults=dict(iterations=10, T=40, conditions=4, samples=10, policy_hidden=(64, 64), policy_steps=1000,
                  policy_batch=64, dynamics_clusters=2, policy_clusters=2, dynamics_buffer=40,
                  policy_buffer=40, init_var=0.1, kl_step=1.0, dynamics_prior_strength=1.0),
    cpu_compile_seconds=30.0,  # 2-core CPU: first iteration 36 s, later ones under 1 s
)
