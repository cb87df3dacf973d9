"""MuJoCo MJX behind the ``gpsjax.core.env.Environment`` interface, for any MJCF model.

For your own system: ``gpsjax.mjx.model.load_model(mjcf)`` (an MJCF string or file; its
ctrlrange is kept unless ``torque_limit`` is given) and ``make_environment(mj_model,
mjx_model)``, whose defaults are generic: state and observation [qpos, qvel], a condition
that is qpos [nq] (or [qpos, qvel] [nq + nv]). ``examples/own_system.py`` runs GPS on a
model of its own. A system that reads sensors of its own once per control step (the
Allegro hand's taxels, ``gpsjax.allegro.hand.read_taxels``) passes them as the sensing
hook ``sense``; its readings ride in ``SimState.readings`` for ``observe`` to use.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from gpsjax.mjx._quiet import mjx  # MJX without its Warp probe messages

from gpsjax.core.env import Environment, normalize_obs_groups
from gpsjax.mjx.model import check_positive_int, ctrl_bounds
from gpsjax.mjx.solver_patch import unrolled_solver

# sense(mjx_model, data) -> readings [dS]: what a system reads once per control step
Sense = Callable[[mjx.Model, mjx.Data], jax.Array]


# --------------------------------------------------------------------------- state
@struct.dataclass
class SimState:
    """MJX data plus the sensing hook's readings [dS] of it, taken after the last control
    step (None for an environment without a hook, or straight from ``set_joint_state``)."""

    data: mjx.Data
    readings: Any = None


def with_mocap_pose(mjx_model: mjx.Model, data: mjx.Data) -> mjx.Model:
    """The model with each mocap body's ``body_pos`` / ``body_quat`` set to the data's
    ``mocap_pos`` / ``mocap_quat`` (normalised); the model itself if it has no mocap body.

    Why: MJX (mujoco-mjx 4.1.0 at least) computes the kinematic tree from ``body_pos`` and
    only afterwards overwrites the mocap bodies' own poses with ``mocap_pos``, so the
    *children* of a mocap body stay where the model file put them, whatever
    ``mocap_pos`` says; MuJoCo C moves them with it. The cylinder hangs from a mocap base,
    so without this every condition's cylinder sat at the file's default position in MJX.
    Writing the mocap pose into the model first makes MJX's tree pass agree with C (the
    mocap body's own pose is then set to the same value twice). ``physics_step`` and
    ``set_joint_state`` apply it; call it before any other ``mjx`` function you use on
    such a model. Under ``vmap`` over data the returned model is batched too."""
    if not mjx_model.nmocap:
        return mjx_model
    bodies = np.flatnonzero(np.asarray(mjx_model.body_mocapid) >= 0)
    slots = np.asarray(mjx_model.body_mocapid)[bodies]
    quat = data.mocap_quat[slots]
    quat = quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)
    return mjx_model.replace(
        body_pos=mjx_model.body_pos.at[bodies].set(data.mocap_pos[slots].astype(mjx_model.body_pos.dtype)),
        body_quat=mjx_model.body_quat.at[bodies].set(quat.astype(mjx_model.body_quat.dtype)))


def set_joint_state(
    mjx_model: mjx.Model,
    qpos: jax.Array,
    qvel: Optional[jax.Array] = None,
    *,
    mocap_pos: Optional[jax.Array] = None,
    mocap_quat: Optional[jax.Array] = None,
    ctrl: Optional[jax.Array] = None,
) -> SimState:
    """A fresh state at qpos [nq], qvel [nv] (default 0), optional mocap pose; runs
    ``mjx.forward`` so that positions and contacts are current (the environment's reset
    adds the sensing hook's readings)."""
    data = mjx.make_data(mjx_model)
    dtype = data.qpos.dtype
    data = data.replace(qpos=jnp.asarray(qpos, dtype))
    if qvel is not None:
        data = data.replace(qvel=jnp.asarray(qvel, dtype))
    if mocap_pos is not None:
        data = data.replace(mocap_pos=jnp.asarray(mocap_pos, dtype).reshape(data.mocap_pos.shape))
    if mocap_quat is not None:
        data = data.replace(mocap_quat=jnp.asarray(mocap_quat, dtype).reshape(data.mocap_quat.shape))
    if ctrl is not None:
        data = data.replace(ctrl=jnp.asarray(ctrl, dtype))
    return SimState(data=mjx.forward(with_mocap_pose(mjx_model, data), data))


# --------------------------------------------------------------------------- stepping
SOLVER_LOOPS = ("auto", "while", "unrolled")


def resolve_solver_loop(solver_loop: str, mjx_model: Optional[mjx.Model] = None) -> str:
    """'while' or 'unrolled' for a ``solver_loop`` name. 'auto': MJX's loop on CPU (same
    numbers; there a loop costs no host round trip and the unrolled form compiles ~30 %
    slower); on a GPU unrolled when the model has more degrees of freedom than actuators
    (a passive object in the hand, whose contacts keep every solve to its full iteration
    count), else MJX's loop, which ends early when no constraint is active (the hand
    alone). Measured in docs/performance.md."""
    if solver_loop not in SOLVER_LOOPS:
        raise ValueError(f"solver_loop must be one of {SOLVER_LOOPS}, got {solver_loop!r}")
    if solver_loop != "auto":
        return solver_loop
    if jax.default_backend() == "cpu" or mjx_model is None or mjx_model.nv <= mjx_model.nu:
        return "while"
    return "unrolled"


def physics_step(mjx_model: mjx.Model, data: mjx.Data, *, solver_loop: str = "auto") -> mjx.Data:
    """One ``mjx.step`` (of ``with_mocap_pose(mjx_model, data)``, so that the children of
    mocap bodies follow ``data.mocap_pos``). solver_loop: 'while' (MJX's loop),
    'unrolled' (``unrolled_solver``) or 'auto' (``resolve_solver_loop``)."""
    loop = resolve_solver_loop(solver_loop, mjx_model)
    model = with_mocap_pose(mjx_model, data)
    if loop == "while":
        return mjx.step(model, data)
    with unrolled_solver(mjx_model.opt.iterations):
        return mjx.step(model, data)


def control_step(
    mjx_model: mjx.Model,
    sim_state: SimState,
    ctrl: jax.Array,
    substeps: int,
    *,
    pre_substep: Optional[Callable[[mjx.Model, mjx.Data], mjx.Data]] = None,
    sense: Optional[Sense] = None,
    solver_loop: str = "auto",
    unroll_substeps: int = 1,
) -> SimState:
    """One control step: ctrl [nu] clipped to the (limited) actuators' ranges and held for
    ``substeps`` physics steps (``physics_step`` with ``solver_loop``), then ``sense``
    once (readings None without it). ``pre_substep(model, data) -> data`` runs before
    every physics step (e.g. the hand's ``hold_servo``); ``unroll_substeps`` is the unroll
    factor of the substep loop."""
    lo, hi = ctrl_bounds(mjx_model, jnp)
    data = sim_state.data.replace(ctrl=jnp.clip(ctrl, lo, hi))

    def body(_, d):
        if pre_substep is not None:
            d = pre_substep(mjx_model, d)
        return physics_step(mjx_model, d, solver_loop=solver_loop)

    data = jax.lax.fori_loop(0, substeps, body, data, unroll=max(1, int(unroll_substeps)))
    return SimState(data=data, readings=None if sense is None else sense(mjx_model, data))


# --------------------------------------------------------------------------- defaults
def joint_state_fn(mj_model: mujoco.MjModel) -> Callable[[Any, SimState], jax.Array]:
    """state(params, s) -> [qpos (nq), qvel (nv)]: make_environment's generic default."""

    def state(params, s):
        return jnp.concatenate([s.data.qpos, s.data.qvel])

    return state


def joint_reset_fn(mj_model: mujoco.MjModel) -> Callable[[mjx.Model, jax.Array], SimState]:
    """reset(params, condition) with condition = qpos [nq] (zero velocity) or [qpos, qvel]
    [nq + nv]: make_environment's generic default."""
    nq, nv = mj_model.nq, mj_model.nv

    def reset(params, condition):
        if condition.shape != (nq,) and condition.shape != (nq + nv,):
            raise ValueError(f"a condition of this model is qpos [{nq}] or [qpos, qvel] [{nq + nv}], "
                             f"got shape {tuple(condition.shape)}")
        return set_joint_state(params, condition[:nq], condition[nq:] if condition.shape[0] > nq else None)

    return reset


def make_environment(
    mj_model: mujoco.MjModel,
    mjx_model: mjx.Model,
    *,
    reset: Optional[Callable[[Any, jax.Array], SimState]] = None,
    state: Optional[Callable[[Any, SimState], jax.Array]] = None,
    observe: Optional[Callable[[Any, SimState], jax.Array]] = None,
    substeps: int = 10,
    action_to_ctrl: Optional[Callable[[Any, SimState, jax.Array], jax.Array]] = None,
    dU: Optional[int] = None,
    pre_substep: Optional[Callable[[mjx.Model, mjx.Data], mjx.Data]] = None,
    sense: Optional[Sense] = None,
    solver_loop: str = "auto",
    unroll_substeps: int = 1,
    obs_groups=(),
) -> Environment:
    """An Environment whose params are ``mjx_model``.

    reset(params, condition) -> SimState; default ``joint_reset_fn`` (condition = qpos, or
    qpos and qvel); the hand tasks pass ``gpsjax.allegro.hand.hand_reset_fn`` (condition =
    hand joint angles). state / observe default to ``joint_state_fn`` ([qpos, qvel]) / the
    state; the hand tasks pass ``hand_state_fn`` / ``hand_observe_fn`` (with taxels).
    sense(mjx_model, data) -> [dS]: readings taken after every reset and control step,
    in ``SimState.readings`` (the hand's taxels: ``gpsjax.allegro.hand.read_taxels``).
    action_to_ctrl(params, s, u [dU]) -> ctrl [nu] maps a task's action to all motors
    (default: u is ctrl, dU = nu); give dU (an int >= 1) with it. clip_action clips an
    action to the actuators' ``ctrl_bounds`` (ctrlrange; unlimited ones: not at all), or
    with action_to_ctrl, which may send any entry to any actuator, every entry to the
    widest of them, [min lo, max hi] (the hand's: +-its torque limit; no clip at all if an
    actuator is unlimited); step applies ``control_step`` with ``substeps`` (physics steps
    per control step, an int >= 1), ``solver_loop`` and ``unroll_substeps`` (an int >= 1).
    obs_groups: ranges of the observation that share one input scale (``Environment``;
    ``gpsjax.allegro.hand.taxel_obs_groups`` gives the taxels' ranges).
    Raises a one-line ValueError, naming the argument, for a bad one, and for a model with
    no actuators or no degrees of freedom.
    """
    resolve_solver_loop(solver_loop)  # a bad name fails here, not at trace time
    substeps = check_positive_int("make_environment: substeps", substeps)
    unroll_substeps = check_positive_int("make_environment: unroll_substeps", unroll_substeps)
    for name, fn in (("reset", reset), ("state", state), ("observe", observe), ("action_to_ctrl", action_to_ctrl),
                     ("pre_substep", pre_substep), ("sense", sense)):
        if fn is not None and not callable(fn):
            raise ValueError(f"make_environment: {name} must be a function or None, got {fn!r}")
    own_reset = reset or joint_reset_fn(mj_model)
    state = state or joint_state_fn(mj_model)
    observe = observe or state
    if mj_model.nu == 0:  # an action reaches the model only through its actuators' ctrl
        raise ValueError("make_environment: the model has no actuators, so nothing for GPS to control "
                         "(add <actuator> elements to the MJCF)")
    if mj_model.nv == 0:  # MJX cannot step it, and its state would be empty
        raise ValueError("make_environment: the model has no degrees of freedom (no joints), so nothing for "
                         "its actuators to move (give a body a <joint> or <freejoint> in the MJCF)")
    lo, hi = (np.asarray(b, np.float32) for b in ctrl_bounds(mj_model))
    if action_to_ctrl is None:
        if dU is not None and dU != mj_model.nu:
            raise ValueError(f"make_environment: without action_to_ctrl an action is ctrl, so dU is the model's "
                             f"{mj_model.nu} actuators (or None), got {dU!r}")
        dU = mj_model.nu
    else:
        if dU is None:
            raise ValueError("make_environment: give dU with action_to_ctrl")
        dU = check_positive_int("make_environment: dU", dU)
        # u's entries may drive any actuator: the widest bounds (as ctrl_bounds: inf if unlimited).
        lo, hi = lo.min(), hi.max()

    def reset(params, condition):
        s = own_reset(params, condition)
        return s.replace(readings=None if sense is None else sense(params, s.data))

    def clip_action(u):
        return jnp.clip(u, lo, hi)

    def step(params, s, u):
        ctrl = u if action_to_ctrl is None else action_to_ctrl(params, s, u)
        return control_step(params, s, ctrl, substeps, pre_substep=pre_substep, sense=sense,
                            solver_loop=solver_loop, unroll_substeps=unroll_substeps)

    def example_state(m):
        data = mjx.make_data(m)
        return SimState(data=data, readings=None if sense is None else sense(m, data))

    example = jax.eval_shape(example_state, mjx_model)
    dX = int(jax.eval_shape(state, mjx_model, example).shape[0])
    dO = int(jax.eval_shape(observe, mjx_model, example).shape[0])
    return Environment(params=mjx_model, reset=reset, step=step, state=state, observe=observe,
                       clip_action=clip_action, dX=dX, dU=int(dU), dO=dO,
                       obs_groups=normalize_obs_groups(obs_groups))
