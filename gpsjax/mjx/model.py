"""Loading a MuJoCo model for MJX: any MJCF file or string, with option overrides, and
the library's model folder. The Allegro hand's scenes and conventions are
``gpsjax.allegro.hand``, which loads its scenes through ``load_model``.
"""

from __future__ import annotations

import importlib.resources
import importlib.util
import numbers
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


def check_positive_int(name: str, value) -> int:
    """value as an int; a one-line ValueError naming ``name`` unless it is an int >= 1
    (a bool, 0, -3 or 2.5 is refused, not rounded)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def check_positive_number(name: str, value) -> float:
    """value as a float; a one-line ValueError naming ``name`` unless it is a finite real > 0."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def _choice(name: str, value, choices: dict):
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
    return choices[value]


def _per_joint(name: str, value, joints: tuple) -> Optional[np.ndarray]:
    """armature / damping as one value per ``joints`` entry: finite, non-negative."""
    if value is None:
        return None
    if not joints:
        raise ValueError(f"{name} is given but joints is empty: name the joints it applies to")
    try:
        values = np.asarray(value, float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or one number per joints entry, got {value!r}") from None
    if values.ndim > 1 or (values.ndim == 1 and values.shape[0] != len(joints)):
        raise ValueError(f"{name} must be a scalar or one value per joints entry ({len(joints)}), "
                         f"got shape {values.shape}")
    if not (np.isfinite(values).all() and (values >= 0).all()):
        raise ValueError(f"{name} must be finite and non-negative, got {value!r}")
    return np.broadcast_to(values, (len(joints),))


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
    torque_limit: if given (a positive finite number), every actuator's ctrlrange
        becomes [-limit, limit] (N m); None keeps the model's own (the hand scenes' files
        hold +-0.7 N m, the hardware's).
    joints, armature, damping: the named joints (each must be in the model) get the
        armature (kg m^2) and damping (N m s / rad), each finite, non-negative and a
        scalar or one value per ``joints`` entry; None, and every joint not named, keeps
        the file's value.
    timestep (seconds, > 0), iterations, ls_iterations (ints >= 1), solver ('newton'|
        'cg'), cone ('pyramidal'|'elliptic'), eulerdamp, warmstart (bools; warmstart: the
        solver's start from the last step's accelerations), integrator ('euler'|
        'implicitfast'): MjOption overrides; None keeps the file's value (docs/model.md
        explains the defaults).
    max_contact_points: MJX-only cap on contact slots, an int >= 1 (keeps the closest;
        MuJoCo C ignores it), or -1 for no cap (MJX's own value when a file sets none);
        None keeps the file's (the scenes use 16, 16, 24).
    max_geom_pairs: MJX-only broad phase, an int >= 1 or -1 (no cap): per
        collision-function group, only this many pairs whose bounding spheres are closest
        are tested; None keeps the file's.
    Raises ValueError (one line) for a missing or malformed file or a bad parameter,
    naming the parameter and what it allows (every option is checked before parsing).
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
    if torque_limit is not None:
        torque_limit = check_positive_number("torque_limit", torque_limit)
    if isinstance(joints, str):
        raise ValueError(f"joints must be a sequence of joint names, not the string {joints!r}")
    joints = tuple(joints)
    if not all(isinstance(name, str) for name in joints):
        raise ValueError(f"joints must be joint names (strings), got {joints!r}")
    arm = _per_joint("armature", armature, joints)
    damp = _per_joint("damping", damping, joints)
    if timestep is not None:
        timestep = check_positive_number("timestep", timestep)
    counts = {name: check_positive_int(name, value) for name, value in (
        ("iterations", iterations), ("ls_iterations", ls_iterations)) if value is not None}
    for name, value in (("max_contact_points", max_contact_points), ("max_geom_pairs", max_geom_pairs)):
        if value is not None:  # -1: no cap, which lifts a cap the file sets
            counts[name] = -1 if (isinstance(value, (int, np.integer)) and not isinstance(value, bool)
                                  and value == -1) else check_positive_int(f"{name} (or -1: no cap)", value)
    solver = None if solver is None else _choice("solver", solver, _SOLVERS)
    cone = None if cone is None else _choice("cone", cone, _CONES)
    integrator = None if integrator is None else _choice("integrator", integrator, _INTEGRATORS)
    for name, value in (("eulerdamp", eulerdamp), ("warmstart", warmstart)):
        if value is not None and not isinstance(value, (bool, np.bool_)):
            raise ValueError(f"{name} must be True, False or None, got {value!r}")
    try:
        spec = mujoco.MjSpec.from_string(mjcf) if text else mujoco.MjSpec.from_file(str(path))
    except Exception as err:  # mujoco raises ValueError with a multi-line message
        # Its lines joined into one: the first ("XML parse error 14:") alone does not say
        # what or where; the next ("... Line number=3: XMLElement name=body") does.
        lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
        raise ValueError(f"malformed {what}: {' '.join(lines) or type(err).__name__}") from None

    names = [joint.name for joint in spec.joints]
    missing = [name for name in joints if name not in names]
    if missing:
        known = ", ".join(repr(name) for name in names[:12] if name) + (", ..." if len(names) > 12 else "")
        raise ValueError(f"joints: {what} has no joint named {', '.join(map(repr, missing))} "
                         f"(its named joints: {known or 'none'})")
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
    for name in ("max_contact_points", "max_geom_pairs"):
        if name not in counts:
            continue
        value = counts[name]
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
    if "iterations" in counts:
        opt.iterations = counts["iterations"]
    if "ls_iterations" in counts:
        opt.ls_iterations = counts["ls_iterations"]
    if solver is not None:
        opt.solver = solver
    if cone is not None:
        opt.cone = cone
    if integrator is not None:
        opt.integrator = integrator
    for enabled, bit in ((eulerdamp, mujoco.mjtDisableBit.mjDSBL_EULERDAMP),
                         (warmstart, mujoco.mjtDisableBit.mjDSBL_WARMSTART)):
        if enabled is not None:
            bit = int(bit)
            opt.disableflags = (opt.disableflags & ~bit) if enabled else (opt.disableflags | bit)
    return mj_model, mjx.put_model(mj_model)


def torque_limit(model: mujoco.MjModel) -> float:
    """The symmetric torque limit the model was loaded with: the largest |ctrl| any
    actuator accepts (its ``ctrl_bounds``), inf if an actuator is unlimited (MuJoCo leaves
    its ctrlrange at 0 0, which is no limit, not a zero one)."""
    lo, hi = ctrl_bounds(model)
    return float(max(np.max(-lo), np.max(hi)))


def ctrl_bounds(model, xp=np):
    """(lo [nu], hi [nu]): the ctrlrange of limited actuators, -inf/inf for the others
    (MuJoCo leaves an unlimited actuator's ctrlrange at 0 0)."""
    limited = xp.asarray(model.actuator_ctrllimited, bool)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    return xp.where(limited, lo, -xp.inf), xp.where(limited, hi, xp.inf)
