"""Batched rollouts: all conditions x samples in one vmapped ``lax.scan``.

One call rolls out N conditions x M samples of T control steps: ``vmap`` over conditions
and over samples, ``lax.scan`` over time, ``env.step`` inside (for MJX, ``substeps``
physics steps). Exploration noise is drawn up front so the compiled program is a pure
function of (controller, noise). This is the one rollout loop: GPS's sampling and
evaluation, ``scripts/render.py`` (which keeps the simulator state through ``record``) and
``scripts/bench_sim.py`` all run it.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

from gpsjax.core.env import Environment
from gpsjax.core.types import LinearGaussianController, Samples

ActionFn = Callable[[jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]  # (t, x, o, eps) -> u


def exploration_noise(key: jax.Array, shape: tuple, smooth: bool = False, sigma: float = 1.0) -> jax.Array:
    """Standard normal noise [..., T, dU]; optionally smoothed in time with a Gaussian
    kernel of width ``sigma`` steps and rescaled to unit marginal variance, so that
    the controller covariance keeps its meaning."""
    noise = jax.random.normal(key, shape)
    if not smooth:
        return noise
    T = shape[-2]
    half = min(int(3 * sigma) + 1, T - 1)
    offsets = jnp.arange(-half, half + 1)
    kernel = jnp.exp(-0.5 * (offsets / sigma) ** 2)
    kernel = kernel / kernel.sum()
    flat = jnp.moveaxis(noise, -2, -1).reshape(-1, T)
    smoothed = jax.vmap(lambda s: jnp.convolve(s, kernel, mode="same"))(flat)
    # Filtered white noise has variance sum(kernel^2): divide it out (exact away from the
    # ends), rather than normalising each draw, which would bias its own scale.
    smoothed = smoothed / jnp.sqrt(jnp.sum(kernel ** 2))
    return jnp.moveaxis(smoothed.reshape(shape[:-2] + (shape[-1], T)), -1, -2)


RecordFn = Callable[[Any], Any]  # sim_state -> pytree kept per step (e.g. qpos for video)


def _rollout_one(env: Environment, condition: jax.Array, act: ActionFn, noise: jax.Array,
                 record: RecordFn | None = None):
    """One rollout. noise: [T, dU] -> X [T, dX], U [T, dU], O [T, dO] and, with ``record``,
    its output on the initial state and after every control step, stacked to [T + 1, ...]."""

    def control_step(sim_state, inputs):
        t, eps = inputs
        x = env.state(env.params, sim_state)
        o = env.observe(env.params, sim_state)
        u = env.clip_action(act(t, x, o, eps))  # record what is applied, not what was asked
        recorded = () if record is None else record(sim_state)
        return env.step(env.params, sim_state, u), (x, u, o, recorded)

    T = noise.shape[0]
    initial = env.reset(env.params, condition)
    final, (X, U, O, recorded) = jax.lax.scan(control_step, initial, (jnp.arange(T), noise))
    if record is not None:
        recorded = jax.tree.map(lambda steps, last: jnp.concatenate([steps, last[None]]), recorded, record(final))
    return X, U, O, recorded


def _finite_or_zero(X, U, O) -> tuple:
    """Flags rollouts with any non-finite value and zeroes them (valid: [...])."""
    finite = lambda a: jnp.all(jnp.isfinite(a), axis=(-2, -1))
    valid = finite(X) & finite(U) & finite(O)
    zero = lambda a: jnp.where(valid[..., None, None], a, 0.0)
    return Samples(X=zero(X), U=zero(U), O=zero(O), valid=valid)


def rollout(env: Environment, conditions: jax.Array, act: Callable[[int], ActionFn] | Any,
            noise: jax.Array, act_args: Any = None, record: RecordFn | None = None):
    """Rolls out every condition x sample.

    conditions: [N, dC] condition parameters for ``env.reset``; noise: [N, M, T, dU];
    act(args_n, t, x, o, eps) -> u with ``act_args`` a pytree with leading axis N (for
    example the per-condition controllers), or None for an action rule shared by all.
    Returns Samples with X [N, M, T, dX], U [N, M, T, dU], O [N, M, T, dO], valid [N, M];
    a rollout with any non-finite value is invalid and zeroed. With ``record``
    (sim_state -> pytree) returns (Samples, recorded): record's output on the initial
    state and after each of the T steps, leaves [N, M, T + 1, ...], left as simulated
    (a viewer may want to see a rollout diverge).
    """

    def per_condition(condition, args_n, noise_n):
        bound = lambda t, x, o, eps: act(args_n, t, x, o, eps)
        return jax.vmap(lambda eps: _rollout_one(env, condition, bound, eps, record))(noise_n)

    args_axis = None if act_args is None else 0
    X, U, O, recorded = jax.vmap(per_condition, in_axes=(0, args_axis, 0))(conditions, act_args, noise)
    samples = _finite_or_zero(X, U, O)
    return samples if record is None else (samples, recorded)


def linear_gaussian_action(controller: LinearGaussianController, t, x, o, eps):
    """u_t = K_t x + k_t + chol_t eps: the local controller of one condition."""
    del o
    return controller.K[t] @ x + controller.k[t] + controller.chol[t] @ eps


def rollout_controllers(env: Environment, conditions: jax.Array, controllers: LinearGaussianController,
                        noise: jax.Array) -> Samples:
    """Samples of the local controllers (leading axis N) under noise [N, M, T, dU]."""
    return rollout(env, conditions, linear_gaussian_action, noise, controllers)


def rollout_policy(env: Environment, conditions: jax.Array, policy_mean: Callable[[jax.Array], jax.Array],
                   noise: jax.Array, policy_chol: jax.Array | None = None, record: RecordFn | None = None):
    """Samples of a global policy u = mean(o) + chol eps, for all conditions [N, dC].

    policy_mean: o [dO] -> u [dU] (a closure over the policy parameters);
    policy_chol: [dU, dU] or None for the mean action (noise is then ignored);
    record: as in ``rollout``.
    """

    def act(_, t, x, o, eps):
        del t, x
        u = policy_mean(o)
        return u if policy_chol is None else u + policy_chol @ eps

    return rollout(env, conditions, act, noise, None, record)
