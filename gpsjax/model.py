"""The MuJoCo model: loading an MJCF (any model, or the Allegro hand's scenes) and the
hand's index conventions. ``gpsjax.sim`` builds the MJX environment on it and re-exports
every name here.

Scenes live in ``models/`` (see docs/model.md). Order conventions, shared by every scene:

* actuators / ctrl = the thesis's action order: fingers (thumb, index, middle, small) x
  roles (twist, proximal, middle, distal); ``HAND_JOINTS`` names them (actuator i drives
  joint ``HAND_JOINTS[i]``). For the thumb, "proximal" is its first (base, -x axis) joint
  and "twist" its second, so in qpos (kinematic-tree order) the thumb's first two joints
  are swapped with respect to the actuator order; use ``hand_qpos_index``.
* taxels: per fingertip in ``TIP_GEOMS`` order (thumb, index, middle, small), 23 each.
"""

from __future__ import annotations

import importlib.resources
import importlib.util
import pathlib
from typing import Optional, Sequence, Union

import mujoco
import numpy as np

from gpsjax import tactile
from gpsjax._quiet import mjx  # MJX without its Warp probe messages

SCENES = {
    "hand": "allegro_right.xml",
    "finger": "finger.xml",
    "cylinder": "cylinder.xml",
    "cuboid": "cuboid.xml",
}


def _models_dir() -> pathlib.Path:
    """The scenes' directory: the installed package ``gpsjax.models`` (a wheel ships the
    top-level models/ there, see pyproject.toml; an editable install maps it to models/),
    else, for a checkout on sys.path, the source tree's models/ beside gpsjax/. (A file's
    parent, since ``gpsjax.models`` has no __init__.py and resources gives a namespace
    package's directory as a MultiplexedPath, not a path.)"""
    if importlib.util.find_spec("gpsjax.models") is not None:
        scene = importlib.resources.files("gpsjax.models").joinpath(SCENES["hand"])
        if scene.is_file():
            return pathlib.Path(str(scene)).parent
    return pathlib.Path(__file__).resolve().parent.parent / "models"


MODELS_DIR = _models_dir()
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

_SOLVERS = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}
_CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
_INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
                "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}


def scene_path(name: str) -> pathlib.Path:
    """Path of a scene by short name: 'hand', 'finger', 'cylinder' or 'cuboid'."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; choose from {sorted(SCENES)}")
    return MODELS_DIR / SCENES[name]


def load_model(
    mjcf: Union[str, pathlib.Path],
    *,
    torque_limit: Optional[float] = None,
    armature: Union[float, Sequence[float]] = DEFAULT_ARMATURE,
    damping: Union[float, Sequence[float]] = DEFAULT_DAMPING,
    timestep: Optional[float] = None,
    iterations: Optional[int] = None,
    ls_iterations: Optional[int] = None,
    solver: Optional[str] = None,
    cone: Optional[str] = None,
    eulerdamp: Optional[bool] = None,
    warmstart: Optional[bool] = None,
    integrator: Optional[str] = None,
    max_contact_points: Optional[int] = None,
    max_geom_pairs: Optional[int] = None,
) -> tuple[mujoco.MjModel, mjx.Model]:
    """Compiles an MJCF model; returns (MjModel, mjx.Model).

    mjcf: a path to an MJCF file, or the MJCF text itself (a string starting with "<").
    torque_limit: if given, every actuator's ctrlrange becomes [-limit, limit] (N m);
        None keeps the model's own (the hand scenes' files hold +-0.7 N m, the hardware's).
    armature, damping: scalar or one value per ``HAND_JOINTS`` entry (actuator order),
        applied to the hand joints only (object joints, and any model without the hand's
        joint names, keep the file's values).
    timestep, iterations, ls_iterations, solver ('newton'|'cg'), cone ('pyramidal'|
        'elliptic'), eulerdamp, warmstart (the solver's start from the last step's
        accelerations), integrator ('euler'|'implicitfast'): MjOption overrides;
        None keeps the file's value (docs/model.md explains the defaults).
    max_contact_points: MJX-only cap on contact slots (keeps the closest; MuJoCo C
        ignores it); None keeps the file's (the scenes use 16, 16, 24).
    max_geom_pairs: MJX-only broad phase: per collision-function group, only this
        many pairs whose bounding spheres are closest are tested; None keeps the file's.
    Raises ValueError (one line) for a missing or malformed file or a bad parameter.
    """
    text = isinstance(mjcf, str) and mjcf.lstrip().startswith("<")
    path = None if text else pathlib.Path(mjcf)
    if path is not None and not path.is_file():
        raise ValueError(f"model file not found: {path}")
    what = "MJCF string" if text else f"model file {path}"
    if torque_limit is not None and not (np.isfinite(torque_limit) and torque_limit > 0):
        raise ValueError(f"torque_limit must be a positive number, got {torque_limit}")
    try:
        spec = mujoco.MjSpec.from_string(mjcf) if text else mujoco.MjSpec.from_file(str(path))
    except Exception as err:  # mujoco raises ValueError with a multi-line message
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"malformed {what}: {first}") from None

    arm = np.broadcast_to(np.asarray(armature, float), (len(HAND_JOINTS),))
    damp = np.broadcast_to(np.asarray(damping, float), (len(HAND_JOINTS),))
    if (arm < 0).any() or (damp < 0).any():
        raise ValueError("armature and damping must be non-negative")
    for joint in spec.joints:
        if joint.name in HAND_JOINTS:
            k = HAND_JOINTS.index(joint.name)
            joint.armature = float(arm[k])
            joint.damping = np.array([float(damp[k]), 0.0, 0.0])  # (linear, higher-order terms)
    if torque_limit is not None:
        for act in spec.actuators:
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.ctrlrange = np.array([-torque_limit, torque_limit])
    for name, value in (("max_contact_points", max_contact_points),
                        ("max_geom_pairs", max_geom_pairs)):
        if value is None:
            continue
        for num in list(spec.numerics):
            if num.name == name:
                spec.delete(num)
        spec.add_numeric(name=name, data=[float(value)])
    try:
        mj_model = spec.compile()
    except Exception as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{what} does not compile: {first}") from None

    opt = mj_model.opt
    if timestep is not None:
        opt.timestep = timestep
    if iterations is not None:
        opt.iterations = iterations
    if ls_iterations is not None:
        opt.ls_iterations = ls_iterations
    if solver is not None:
        opt.solver = _SOLVERS[solver]
    if cone is not None:
        opt.cone = _CONES[cone]
    if integrator is not None:
        opt.integrator = _INTEGRATORS[integrator]
    for enabled, bit in ((eulerdamp, mujoco.mjtDisableBit.mjDSBL_EULERDAMP),
                         (warmstart, mujoco.mjtDisableBit.mjDSBL_WARMSTART)):
        if enabled is not None:
            bit = int(bit)
            opt.disableflags = (opt.disableflags & ~bit) if enabled else (opt.disableflags | bit)
    return mj_model, mjx.put_model(mj_model)


# --------------------------------------------------------------------------- indices
def _joint_ids(model: mujoco.MjModel) -> np.ndarray:
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in HAND_JOINTS]
    if min(ids) < 0:
        raise ValueError("model lacks some Allegro joints")
    return np.asarray(ids)


def hand_qpos_index(model: mujoco.MjModel) -> np.ndarray:
    """qpos addresses [16] of the hand joints in actuator (thesis) order."""
    return np.asarray(model.jnt_qposadr[_joint_ids(model)])


def hand_dof_index(model: mujoco.MjModel) -> np.ndarray:
    """qvel addresses [16] of the hand joints in actuator (thesis) order."""
    return np.asarray(model.jnt_dofadr[_joint_ids(model)])


def torque_limit(model: mujoco.MjModel) -> float:
    """The symmetric torque limit the model was loaded with."""
    return float(np.max(model.actuator_ctrlrange[:, 1]))


def _ctrl_bounds(model, xp=np):
    """(lo [nu], hi [nu]): the ctrlrange of limited actuators, -inf/inf for the others
    (MuJoCo leaves an unlimited actuator's ctrlrange at 0 0)."""
    limited = xp.asarray(model.actuator_ctrllimited, bool)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    return xp.where(limited, lo, -xp.inf), xp.where(limited, hi, xp.inf)


def object_frame(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(position [3], rotation matrix [3, 3]) of the thesis's object frame in the world."""
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "object_frame")
    if sid < 0:
        raise ValueError("model has no object_frame site")
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, model.site_quat[sid])
    return np.array(model.site_pos[sid]), mat.reshape(3, 3)


def object_to_world(model: mujoco.MjModel, pos_obj, quat_obj=None):
    """Object-frame pose -> world: (pos [3], quat wxyz [4] or None)."""
    origin, mat = object_frame(model)
    pos = origin + mat @ np.asarray(pos_obj, float)
    if quat_obj is None:
        return pos, None
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "object_frame")
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, model.site_quat[sid], np.asarray(quat_obj, float))
    return pos, quat
