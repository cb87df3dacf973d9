"""The Allegro hand on the MJX wing: its index conventions, numbers, scenes and the
functions its tasks build their environments from.

Scenes live in ``models/`` (see docs/model.md). Order conventions, shared by every scene:

* actuators / ctrl = the thesis's action order: fingers (thumb, index, middle, small) x
  roles (twist, proximal, middle, distal); ``HAND_JOINTS`` names them (actuator i drives
  joint ``HAND_JOINTS[i]``). For the thumb, "proximal" is its first (base, -x axis) joint
  and "twist" its second, so in qpos (kinematic-tree order) the thumb's first two joints
  are swapped with respect to the actuator order; use ``hand_qpos_index``.
* taxels: per fingertip in ``TIP_GEOMS`` order (thumb, index, middle, small), 23 each;
  ``read_taxels`` is the hand's sensing hook for ``gpsjax.mjx.sim.make_environment``.
"""

from __future__ import annotations

import pathlib
from typing import Any, Callable, Sequence, Union

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from gpsjax.allegro import tactile
from gpsjax.mjx import model, sim
from gpsjax.mjx._quiet import mjx  # MJX without its Warp probe messages

FINGERS = ("thumb", "index", "middle", "small")
ROLES = ("twist", "proximal", "middle", "distal")
HAND_JOINTS = tuple(f"{f}_{r}" for f in FINGERS for r in ROLES)
TIP_GEOMS = tuple(f"{f}_tip" for f in FINGERS)
N_TAXELS = len(TIP_GEOMS) * tactile.TAXELS_PER_TIP

HARDWARE_TORQUE_LIMIT = 0.7  # N m, SimLab spec
THESIS_TORQUE_LIMIT = 0.1  # N m, what the thesis code allowed (upper side only, a bug)
DEFAULT_ARMATURE = 0.001  # kg m^2, see docs/model.md
DEFAULT_DAMPING = 0.015  # N m s / rad (Drake)
# Per-joint armature (actuator order) equal to the rotational inertia the thesis URDF put on
# the links each joint moves (0.001 kg m^2 per link, tip included): its joint-space
# diagonal without the coupling terms. For reproducing the thesis's sluggish dynamics.
THESIS_ARMATURE = np.array([0.004, 0.005, 0.003, 0.002] + [0.005, 0.004, 0.003, 0.002] * 3)

# The hand alone; every other scene is models/<name>.xml under the name a task calls it by,
# so a new scene needs no entry here.
HAND_SCENE = "allegro_right.xml"


def scene_names() -> tuple[str, ...]:
    """'hand' and the name of every other MJCF file of the models folder (its stem)."""
    stems = sorted(path.stem for path in model.MODELS_DIR.glob("*.xml") if path.name != HAND_SCENE)
    return ("hand", *stems)


def scene_path(name: str) -> pathlib.Path:
    """Path of a scene by name: 'hand' (the hand alone), or 'finger', 'cylinder', 'cuboid'
    and any other models/<name>.xml."""
    if name not in scene_names():
        raise ValueError(f"unknown scene {name!r}; choose from {', '.join(scene_names())}")
    return model.MODELS_DIR / (HAND_SCENE if name == "hand" else f"{name}.xml")


def load_hand(
    mjcf: Union[str, pathlib.Path],
    *,
    armature: Union[float, Sequence[float]] = DEFAULT_ARMATURE,
    damping: Union[float, Sequence[float]] = DEFAULT_DAMPING,
    **options,
) -> tuple[mujoco.MjModel, mjx.Model]:
    """``gpsjax.mjx.model.load_model`` of a hand scene, with the hand's armature and
    damping (scalar or one value per ``HAND_JOINTS`` entry, actuator order) on its joints;
    ``options``: load_model's other keywords (torque_limit, timestep, solver, ...)."""
    return model.load_model(mjcf, joints=HAND_JOINTS, armature=armature, damping=damping, **options)


# --------------------------------------------------------------------------- indices
def _joint_ids(mj_model: mujoco.MjModel) -> np.ndarray:
    ids = [mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in HAND_JOINTS]
    if min(ids) < 0:
        raise ValueError("model lacks some Allegro joints")
    return np.asarray(ids)


def hand_qpos_index(mj_model: mujoco.MjModel) -> np.ndarray:
    """qpos addresses [16] of the hand joints in actuator (thesis) order."""
    return np.asarray(mj_model.jnt_qposadr[_joint_ids(mj_model)])


def hand_dof_index(mj_model: mujoco.MjModel) -> np.ndarray:
    """qvel addresses [16] of the hand joints in actuator (thesis) order."""
    return np.asarray(mj_model.jnt_dofadr[_joint_ids(mj_model)])


def object_frame(mj_model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(position [3], rotation matrix [3, 3]) of the thesis's object frame in the world."""
    sid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, "object_frame")
    if sid < 0:
        raise ValueError("model has no object_frame site")
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, mj_model.site_quat[sid])
    return np.array(mj_model.site_pos[sid]), mat.reshape(3, 3)


def object_to_world(mj_model: mujoco.MjModel, pos_obj, quat_obj=None):
    """Object-frame pose -> world: (pos [3], quat wxyz [4] or None)."""
    origin, mat = object_frame(mj_model)
    pos = origin + mat @ np.asarray(pos_obj, float)
    if quat_obj is None:
        return pos, None
    sid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, "object_frame")
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, mj_model.site_quat[sid], np.asarray(quat_obj, float))
    return pos, quat


# --------------------------------------------------------------------------- taxels
def tip_geoms(mjx_model: mjx.Model) -> tuple[int, ...]:
    """Geom ids of the ``TIP_GEOMS`` the model has (a one-finger scene has one)."""
    names = [n for n in TIP_GEOMS if mjx.name2id(mjx_model, mujoco.mjtObj.mjOBJ_GEOM, n) >= 0]
    return tactile.tip_geom_ids(mjx_model, names)


def read_taxels(mjx_model: mjx.Model, data: mjx.Data) -> jax.Array:
    """Taxel readings [n_tips * 23] for the model's fingertip geoms: the hand's sensing
    hook (``make_environment(sense=read_taxels)``), read once per control step."""
    return tactile.taxel_readings(mjx_model, data, tip_geoms(mjx_model))


def taxel_obs_groups(first: int, num_tips: int) -> tuple:
    """((start, stop), ...): one group of ``tactile.TAXELS_PER_TIP`` per fingertip for an
    observation whose taxels run from index ``first``, tip after tip."""
    n = tactile.TAXELS_PER_TIP
    return tuple((first + i * n, first + (i + 1) * n) for i in range(num_tips))


# --------------------------------------------------------------------------- environment pieces
def hold_servo(
    mj_model: mujoco.MjModel,
    held: Sequence[bool],
    target: Sequence[float],
    *,
    kp: float = 5.0,
    kd: float = 0.05,
    max_torque: float = 0.05,
) -> Callable[[mjx.Model, mjx.Data], mjx.Data]:
    """A ``pre_substep`` that overrides the held actuators (bool [16], actuator order) with
    tau = clip(kp (target - q) - kd qdot, +-max_torque) every physics step: the thesis held
    its unused joints with a 0.05 N m position servo (its velocity motor, approximated)."""
    qidx, vidx = hand_qpos_index(mj_model), hand_dof_index(mj_model)
    held = np.asarray(held, bool)
    target = np.asarray(target, float)

    def pre(mjx_model, data):
        q, qd = data.qpos[qidx], data.qvel[vidx]
        tau = jnp.clip(kp * (target - q) - kd * qd, -max_torque, max_torque)
        return data.replace(ctrl=jnp.where(held, tau.astype(data.ctrl.dtype), data.ctrl))

    return pre


def hand_state_fn(mj_model: mujoco.MjModel) -> Callable[[Any, sim.SimState], jax.Array]:
    """state(params, s) -> [q(16), qdot(16)] of the hand joints in actuator order."""
    qidx, vidx = hand_qpos_index(mj_model), hand_dof_index(mj_model)

    def state(params, s):
        return jnp.concatenate([s.data.qpos[qidx], s.data.qvel[vidx]])

    return state


def hand_observe_fn(mj_model: mujoco.MjModel) -> Callable[[Any, sim.SimState], jax.Array]:
    """observe(params, s) -> [q(16), qdot(16), taxels(92)] (the thesis's 124-D input;
    the taxels are the readings of ``read_taxels``, the environment's sensing hook)."""
    state = hand_state_fn(mj_model)

    def observe(params, s):
        return jnp.concatenate([state(params, s), s.readings])

    return observe


def hand_reset_fn(mj_model: mujoco.MjModel) -> Callable[[mjx.Model, jax.Array], sim.SimState]:
    """reset(params, condition) with condition = hand joint angles [16] (actuator order):
    the model's qpos0 elsewhere, zero velocity (the finger-positioning task's reset)."""
    qidx = hand_qpos_index(mj_model)
    qpos0 = np.array(mj_model.qpos0)

    def reset(params, condition):
        qpos = jnp.asarray(qpos0, condition.dtype).at[qidx].set(condition)
        return sim.set_joint_state(params, qpos)

    return reset
