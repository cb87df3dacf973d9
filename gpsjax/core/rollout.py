"""Batched rollouts: all conditions x samples in one ``lax.scan`` of vmapped steps.

One call rolls out N conditions x M samples of T control steps: ``lax.scan`` over time
of one control step ``vmap``-ed over conditions and samples, ``env.step`` inside (for
MJX, ``substeps`` physics steps). Exploration noise is drawn up front so the compiled
program is a pure function of (controller, noise). This is the one rollout loop: GPS's sampling and
evaluation, ``scripts/render.py`` (which keeps the simulator state through ``record``) and
``scripts/bench_sim.py`` all run it.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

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


@struct.dataclass
class Starts:
    """Conditions with the simulator states ``env.reset`` made of them, so that rollouts
    from them begin at the states instead of resetting again: a contact task's reset
    settles the hand on the object (the cylinder's 30 control steps are 300 of a
    rollout's 1,300 sequential physics steps, docs/performance.md), and a condition's
    settled state never changes over a run. Accepted wherever a rollout takes conditions.

    conditions: [R, dC]; states: the reset's states, leaves [R, ...]."""

    conditions: jax.Array
    states: Any


def settle(env: Environment, conditions: jax.Array) -> Starts:
    """Starts of conditions [R, dC]: ``env.reset`` of each, once (jit it to run it once
    as its own program).

    Traced with full float32 matrix products, as the iteration program traces the reset
    when it settles inside (``gps._iterate``): on a GPU JAX's default would let the
    settle's physics run its products in TF32, and every rollout of the run would start
    from those states."""
    with jax.default_matmul_precision("highest"):
        states = _reset_each(env, conditions)
    return Starts(conditions=conditions, states=states)


def _reset_each(env: Environment, conditions: jax.Array):
    """``env.reset`` of each condition [R, dC]: states, leaves [R, ...]."""
    return jax.vmap(lambda condition: env.reset(env.params, condition))(conditions)


def start_conditions(starts) -> jax.Array:
    """The conditions [R, dC] of conditions or of ``Starts``."""
    return starts.conditions if isinstance(starts, Starts) else starts


def start_states(env: Environment, starts):
    """The initial simulator states (leaves [R, ...]) of conditions [R, dC] (reset here)
    or of ``Starts`` (their states)."""
    if isinstance(starts, Starts):
        return starts.states
    return _reset_each(env, starts)


def _finite_or_zero(X, U, O) -> tuple:
    """Flags rollouts with any non-finite value and zeroes them (valid: [...])."""
    finite = lambda a: jnp.all(jnp.isfinite(a), axis=(-2, -1))
    valid = finite(X) & finite(U) & finite(O)
    zero = lambda a: jnp.where(valid[..., None, None], a, 0.0)
    return Samples(X=zero(X), U=zero(U), O=zero(O), valid=valid)


def rollout(env: Environment, conditions: jax.Array, act: Callable[[int], ActionFn] | Any,
            noise: jax.Array, act_args: Any = None, record: RecordFn | None = None):
    """Rolls out every condition x sample.

    conditions: [N, dC] condition parameters for ``env.reset``, or ``Starts`` of them
    (rolled out from their states, with no reset); noise: [N, M, T, dU];
    act(args_n, t, x, o, eps) -> u with ``act_args`` a pytree with leading axis N (for
    example the per-condition controllers), or None for an action rule shared by all.
    Returns Samples with X [N, M, T, dX], U [N, M, T, dU], O [N, M, T, dO], valid [N, M];
    a rollout with any non-finite value is invalid and zeroed. With ``record``
    (sim_state -> pytree) returns (Samples, recorded): record's output on the initial
    state and after each of the T steps, leaves [N, M, T + 1, ...], left as simulated
    (a viewer may want to see a rollout diverge).
    """
    N, M, T = noise.shape[:3]
    # The scan over time runs outside the vmaps, on a carry batched [N, M] in every leaf.
    # A scan inside vmap (vmap(scan(step))) makes JAX's batching rule trace the step again
    # until it knows which carry leaves are batched, and the MJX step's own loops do the
    # same inside it; the saving is measured in docs/performance.md.
    initial = start_states(env, conditions)
    initial = jax.tree.map(lambda a: jnp.broadcast_to(a[:, None], (N, M) + a.shape[1:]), initial)

    def control_step(args_n, sim_state, t, eps):
        x = env.state(env.params, sim_state)
        o = env.observe(env.params, sim_state)
        u = env.clip_action(act(args_n, t, x, o, eps))  # record what is applied, not what was asked
        recorded = () if record is None else record(sim_state)
        return env.step(env.params, sim_state, u), (x, u, o, recorded)

    args_axis = None if act_args is None else 0
    per_sample = jax.vmap(control_step, in_axes=(None, 0, None, 0))
    per_condition = jax.vmap(per_sample, in_axes=(args_axis, 0, None, 0))

    def time_step(sim_states, inputs):
        t, eps = inputs  # eps [N, M, dU]
        return per_condition(act_args, sim_states, t, eps)

    final, (X, U, O, recorded) = jax.lax.scan(time_step, initial, (jnp.arange(T), jnp.moveaxis(noise, 2, 0)))
    time_second = lambda a: jnp.moveaxis(a, 0, 2)  # [T, N, M, ...] -> [N, M, T, ...]
    samples = _finite_or_zero(time_second(X), time_second(U), time_second(O))
    if record is None:
        return samples
    last = jax.vmap(jax.vmap(record))(final)
    recorded = jax.tree.map(lambda steps, end: jnp.concatenate([time_second(steps), end[:, :, None]], axis=2),
                            recorded, last)
    return samples, recorded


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
