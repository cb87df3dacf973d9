"""Loading a MuJoCo model for MJX: any MJCF file or string, with option overrides, and
the library's model folder. The Allegro hand's scenes and conventions are
``gpsjax.allegro.hand``, which loads its scenes through ``load_model``.
"""

from __future__ import annotations

import importlib.resources
import importlib.util
import pathlib
from typing import Optional, Sequence, Union

import mujoco
import numpy as np

from gpsjax.mjx._quiet import mjx  # MJX without its Warp probe messages


def _models_dir() -> pathlib.Path:
    """The scenes' directory: the installed package ``gpsjax.models`` (a wheel ships the
    top-level models/ there, see pyproject.toml; an editable install maps it to models/),
    else, for a checkout on sys.path, the source tree's models/ beside gpsjax/. (A file's
    parent, since ``gpsjax.models`` has no __init__.py and resources gives a namespace
    package's directory as a MultiplexedPath, not a path.)"""
    if importlib.util.find_spec("gpsjax.models") is not None:
        for entry in importlib.resources.files("gpsjax.models").iterdir():
            if entry.name.endswith(".xml") and entry.is_file():
                return pathlib.Path(str(entry)).parent
    return pathlib.Path(__file__).resolve().parent.parent.parent / "models"


MODELS_DIR = _models_dir()

_SOLVERS = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}
_CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
_INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
                "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}


def load_model(
    mjcf: Union[str, pathlib.Path],
    *,
    torque_limit: Optional[float] = None,
    joints: Sequence[str] = (),
    armature: Optional[Union[float, Sequence[float]]] = None,
    damping: Optional[Union[float, Sequence[float]]] = None,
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
    joints, armature, damping: the named joints get the armature (kg m^2) and damping
        (N m s / rad), each a scalar or one value per ``joints`` entry; None, and every
        joint not named (or not in the model), keeps the file's value.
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
    if path is not None and not str(mjcf).strip():
        raise ValueError("the model path is empty")
    if path is not None and path.is_dir():
        raise ValueError(f"model path {path} is a directory, not an MJCF file")
    if path is not None and not path.is_file():
        raise ValueError(f"model file not found: {path}")
    what = "MJCF string" if text else f"model file {path}"
    if torque_limit is not None and not (np.isfinite(torque_limit) and torque_limit > 0):
        raise ValueError(f"torque_limit must be a positive number, got {torque_limit}")
    try:
        spec = mujoco.MjSpec.from_string(mjcf) if text else mujoco.MjSpec.from_file(str(path))
    except Exception as err:  # mujoco raises ValueError with a multi-line message
        # Its lines joined into one: the first ("XML parse error 14:") alone does not say
        # what or where; the next ("... Line number=3: XMLElement name=body") does.
        lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
        raise ValueError(f"malformed {what}: {' '.join(lines) or type(err).__name__}") from None

    joints = tuple(joints)
    arm = None if armature is None else np.broadcast_to(np.asarray(armature, float), (len(joints),))
    damp = None if damping is None else np.broadcast_to(np.asarray(damping, float), (len(joints),))
    if (arm is not None and (arm < 0).any()) or (damp is not None and (damp < 0).any()):
        raise ValueError("armature and damping must be non-negative")
    for joint in spec.joints:
        if joint.name in joints:
            k = joints.index(joint.name)
            if arm is not None:
                joint.armature = float(arm[k])
            if damp is not None:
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


def torque_limit(model: mujoco.MjModel) -> float:
    """The symmetric torque limit the model was loaded with."""
    return float(np.max(model.actuator_ctrlrange[:, 1]))


def ctrl_bounds(model, xp=np):
    """(lo [nu], hi [nu]): the ctrlrange of limited actuators, -inf/inf for the others
    (MuJoCo leaves an unlimited actuator's ctrlrange at 0 0)."""
    limited = xp.asarray(model.actuator_ctrllimited, bool)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    return xp.where(limited, lo, -xp.inf), xp.where(limited, hi, xp.inf)
