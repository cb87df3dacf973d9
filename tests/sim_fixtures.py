"""Compiled MJX programs shared by test_model / test_tactile / test_sim.

MJX compiles slowly on CPU (a contact-rich step takes most of a minute with default XLA
options), so every scene gets exactly one compiled program, cached for the whole pytest
session: a vmapped rollout that starts from a full qpos (``set_joint_state``, i.e.
``mjx.forward``) and scans ``env.step``. It returns the reset state's taxels too, so the
tactile test reuses it. XLA's backend optimisations are switched off for these tiny
test programs (3x faster compile, no measurable runtime cost at these sizes).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from gpsjax.mjx import sim
from gpsjax.allegro import hand, tactile

FAST_COMPILE = dict(xla_backend_optimization_level=0, xla_llvm_disable_expensive_passes=True)
SUBSTEPS = 10
T = 3  # control steps per test rollout (30 physics steps)
B = 2  # rollouts per batch

# A pose in the cuboid scene (hand joints, actuator order) where the index fingertip
# presses ~1 mm into the cuboid's face and no other index link touches it.
INDEX_PRESS = np.array([0.3, 0.3, 0.0, 0.0, 0.0, 0.5061, 1.1441, 1.4] + [0.0] * 8)


@functools.lru_cache(maxsize=None)
def scene(name: str):
    """(mj_model, mjx_model) of a scene with the default parameters."""
    return hand.load_hand(hand.scene_path(name))


def full_qpos(mj_model, hand_q) -> np.ndarray:
    qpos = np.array(mj_model.qpos0)
    qpos[hand.hand_qpos_index(mj_model)] = hand_q
    return qpos


def _reset(mj_model):
    nq, nmocap = mj_model.nq, mj_model.nmocap

    def reset(params, cond):
        # cond = [qpos (nq), mocap_pos (nmocap * 3)]
        mocap = cond[nq:].reshape(nmocap, 3) if nmocap else None
        return sim.set_joint_state(params, cond[:nq], mocap_pos=mocap)

    return reset


@functools.lru_cache(maxsize=None)
def environment(name: str, solver_loop: str = "auto"):
    mj_model, mjx_model = scene(name)
    return sim.make_environment(mj_model, mjx_model, reset=_reset(mj_model), state=hand.hand_state_fn(mj_model),
                                observe=hand.hand_observe_fn(mj_model), substeps=SUBSTEPS, sense=hand.read_taxels,
                                solver_loop=solver_loop)


@functools.lru_cache(maxsize=None)
def compiled_rollout(name: str, solver_loop: str = "auto"):
    """The compiled program behind ``rollout``."""
    return lowered_rollout(name, solver_loop).compile(compiler_options=FAST_COMPILE)


@functools.lru_cache(maxsize=None)
def lowered_rollout(name: str, solver_loop: str = "auto"):
    """The program behind ``rollout`` as JAX lowers it (StableHLO), before any XLA pass:
    what its loops are does not depend on how XLA compiles it."""
    mj_model, mjx_model = scene(name)
    env = environment(name, solver_loop)

    def one(params, cond, us):
        s0 = env.reset(params, cond)

        def body(s, u):
            u = env.clip_action(u)
            s = env.step(params, s, u)
            out = dict(qpos=s.data.qpos, qvel=s.data.qvel, taxels=s.readings, u=u,
                       x=env.state(params, s), o=env.observe(params, s))
            return s, out

        _, traj = jax.lax.scan(body, s0, us)
        return dict(taxels0=s0.readings, **traj)

    fn = jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))
    dc = mj_model.nq + 3 * mj_model.nmocap
    return fn.lower(mjx_model, jnp.zeros((B, dc)), jnp.zeros((B, T, mj_model.nu)))


def rollout(name: str, solver_loop: str = "auto"):
    """Compiled (conds [B, nq + 3 nmocap], us [B, T, nu]) -> dict of arrays:
    taxels0 [B, 92], qpos [B, T, nq], qvel [B, T, nv], taxels [B, T, 92], u [B, T, nu],
    x [B, T, dX], o [B, T, dO] (after each control step). One compile per (scene, loop)."""
    _, mjx_model = scene(name)
    compiled = compiled_rollout(name, solver_loop)
    return lambda conds, us: jax.tree.map(
        np.asarray, compiled(mjx_model, jnp.asarray(conds, jnp.float32), jnp.asarray(us, jnp.float32)))


def open_loop_records(env, mjx_model, conds, us) -> dict:
    """A task environment's open-loop rollouts, compiled once with FAST_COMPILE: conds
    [B, dC], us [B, T, dU] (clipped by the env) -> numpy dict with qpos, qvel, ctrl,
    taxels, x, o [B, T, ...] after each control step, and the same under ``reset`` [B, ...]
    for the state the reset returns (the task tests compare both with MuJoCo C)."""

    def one(params, cond, controls):
        s0 = env.reset(params, cond)

        def record(s):
            return dict(qpos=s.data.qpos, qvel=s.data.qvel, ctrl=s.data.ctrl, taxels=s.readings,
                        x=env.state(params, s), o=env.observe(params, s))

        def body(s, u):
            s = env.step(params, s, env.clip_action(u))
            return s, record(s)

        _, traj = jax.lax.scan(body, s0, controls)
        return dict(reset=record(s0), **traj)

    conds, us = jnp.asarray(conds, jnp.float32), jnp.asarray(us, jnp.float32)
    fn = jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))
    compiled = fn.lower(mjx_model, conds, us).compile(compiler_options=FAST_COMPILE)
    return jax.tree.map(np.asarray, compiled(mjx_model, conds, us))


def c_rollout(mj_model, cond, us, substeps: int = SUBSTEPS):
    """MuJoCo C reference for one rollout: same reset (mj_forward at qpos) and controls
    (clipped, held for ``substeps`` mj_step calls). Returns the same keys as ``rollout``
    (without x, o) plus the MjData at the end."""
    d = mujoco.MjData(mj_model)
    nq = mj_model.nq
    d.qpos[:] = cond[:nq]
    if mj_model.nmocap:
        d.mocap_pos[:] = np.reshape(cond[nq:], (mj_model.nmocap, 3))
    mujoco.mj_forward(mj_model, d)
    tips = tactile.tip_geom_ids(mj_model, hand.TIP_GEOMS)
    out = dict(taxels0=tactile.taxel_readings_numpy(mj_model, d, tips), qpos=[], qvel=[], taxels=[])
    lo, hi = mj_model.actuator_ctrlrange.T
    for u in us:
        d.ctrl[:] = np.clip(u, lo, hi)
        for _ in range(substeps):
            mujoco.mj_step(mj_model, d)
        out["qpos"].append(d.qpos.copy())
        out["qvel"].append(d.qvel.copy())
        out["taxels"].append(tactile.taxel_readings_numpy(mj_model, d, tips))
    return {k: np.asarray(v) for k, v in out.items()}, d
