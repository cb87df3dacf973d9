#!/usr/bin/env python
"""MJX's two backends on the contact scenes: JAX (the project's default) against Warp.

    python scripts/bench_warp.py                      # cylinder, cuboid; 4x30 and 64x30; T = 100 x 10
    python scripts/bench_warp.py --quick              # tiny sizes, for a CPU check
    python scripts/bench_warp.py --json out.json --scenes cuboid --sizes 4x30

For each scene and batch size B = N x M: one jit over a vmap of a ``lax.scan`` of T control
steps of ``substeps`` physics steps, open loop (each world the settle's holding torque plus
its own random torques of 10 % of the torque range, held for a control step), from a state
MuJoCo C settled with the fingertips on the object (``--settle-steps``). Seconds per
batch exclude compilation (reported apart); best of ``--reps``. The JAX backend runs as
training runs it (``sim.physics_step``, its solver loop chosen by ``sim.resolve_solver_loop``);
Warp runs ``mjx.step`` on ``mjx.put_model(m, impl="warp")``; under ``vmap`` its contacts are
one pool shared by all worlds (``naconmax`` = B x ``--contacts-per-world``, each contact
tagged with its world) while its constraint rows are per world (``--constraints-per-world``).

Agreement with MuJoCo C: for the first ``--check-worlds`` worlds, the largest |qpos - qpos_C|
after ``--check-steps`` physics steps of the same controls, for either backend (contacts are
chaotic over long horizons, so this is a short-horizon check of the step itself).

No taxels and no cylinder placement per world here: the bench measures the physics step.
Without mujoco_warp / warp-lang installed the Warp rows say so and only JAX is timed.
"""

from __future__ import annotations

import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from gpsjax.mjx import sim  # noqa: E402
from gpsjax.allegro import hand
from gpsjax.mjx._quiet import mjx  # noqa: E402
from scripts.bench_sim import POSES  # noqa: E402
from scripts.cli import OneLineParser, positive_int  # noqa: E402

def scene_model(scene: str) -> mujoco.MjModel:
    """The scene as its task loads it (its torque limit, the project's solver options)."""
    import importlib

    return importlib.import_module(f"tasks.{scene}")._model()[0]


def settled_state(mj_model: mujoco.MjModel, scene: str, steps: int):
    """(qpos [nq], qvel [nv], hold [nu], contacts): MuJoCo C from the scene's starting hand
    pose, ``steps`` physics steps of bench_sim's PD law toward its target pose, so the
    fingertips press on the object when the bench starts; ``hold`` is the PD torque of the
    last step, ``contacts`` C's contact count there."""
    data = mujoco.MjData(mj_model)
    qi, vi = hand.hand_qpos_index(mj_model), hand.hand_dof_index(mj_model)
    start, target = POSES[scene]
    data.qpos[qi] = start
    mujoco.mj_forward(mj_model, data)
    lo, hi = mj_model.actuator_ctrlrange[:, 0], mj_model.actuator_ctrlrange[:, 1]
    hold = np.zeros(mj_model.nu)
    for _ in range(steps):
        hold = np.clip(0.5 * (target - data.qpos[qi]) - 0.01 * data.qvel[vi], lo, hi)
        data.ctrl[:] = hold
        mujoco.mj_step(mj_model, data)
    return np.array(data.qpos), np.array(data.qvel), hold, int(data.ncon)


def controls(mj_model, B, T, hold, rng) -> np.ndarray:
    """[B, T, nu] the settle's holding torque plus random torques of 10 % of each
    actuator's range, clipped to it."""
    lo, hi = mj_model.actuator_ctrlrange[:, 0], mj_model.actuator_ctrlrange[:, 1]
    return np.clip(hold + 0.1 * rng.uniform(lo, hi, size=(B, T, mj_model.nu)), lo, hi).astype(np.float32)


def _rollout_program(step, model, data0, substeps):
    def world(ctrl_seq):
        def control_step(data, ctrl):
            data = data.replace(ctrl=ctrl)
            data = jax.lax.fori_loop(0, substeps, lambda _, d: step(model, d), data)
            return data, data.qpos
        return jax.lax.scan(control_step, data0, ctrl_seq)[1]

    return jax.jit(jax.vmap(world))


def _timed(program, ctrl, reps):
    start = time.perf_counter()
    compiled = program.lower(ctrl).compile()
    compile_s = time.perf_counter() - start
    best = np.inf
    out = None
    for _ in range(reps):
        start = time.perf_counter()
        out = jax.block_until_ready(compiled(ctrl))
        best = min(best, time.perf_counter() - start)
    return compile_s, best, np.asarray(out)


def c_reference(mj_model, qpos0, qvel0, ctrl, substeps, steps):
    """([W, nq] MuJoCo C's qpos after ``steps`` physics steps of each world's controls,
    [W] its contact count then)."""
    data = mujoco.MjData(mj_model)
    out, contacts = [], []
    for world_ctrl in ctrl:
        mujoco.mj_resetData(mj_model, data)
        data.qpos[:], data.qvel[:] = qpos0, qvel0
        mujoco.mj_forward(mj_model, data)
        for i in range(steps):
            data.ctrl[:] = world_ctrl[i // substeps]
            mujoco.mj_step(mj_model, data)
        out.append(np.array(data.qpos))
        contacts.append(int(data.ncon))
    return np.asarray(out), contacts


def backend_programs(mj_model, qpos0, qvel0, B, substeps, args):
    """{'jax': (program), 'warp': (program) or an error string}."""
    out = {}
    model = mjx.put_model(mj_model)
    data0 = mjx.forward(model, mjx.make_data(model).replace(qpos=jnp.asarray(qpos0, jnp.float32),
                                                             qvel=jnp.asarray(qvel0, jnp.float32)))
    out["jax"] = _rollout_program(sim.physics_step, model, data0, substeps)
    try:
        model_w = mjx.put_model(mj_model, impl="warp")
        data_w = mjx.make_data(mj_model, impl="warp", naconmax=args.contacts_per_world * B,
                               njmax=args.constraints_per_world)
        data_w = mjx.forward(model_w, data_w.replace(qpos=jnp.asarray(qpos0, data_w.qpos.dtype),
                                                     qvel=jnp.asarray(qvel0, data_w.qvel.dtype)))
        out["warp"] = _rollout_program(mjx.step, model_w, data_w, substeps)
    except Exception as err:  # ImportError without the wheels; anything Warp refuses
        out["warp"] = f"{type(err).__name__}: {str(err).strip().splitlines()[0] if str(err).strip() else ''}"
    return out


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes for a CPU check")
    parser.add_argument("--scenes", nargs="+", default=["cylinder", "cuboid"], choices=["finger", "cylinder", "cuboid"])
    parser.add_argument("--sizes", nargs="+", default=None, help="N x M as NxM (default 4x30 64x30)")
    parser.add_argument("--T", type=positive_int, default=None, help="control steps (default 100)")
    parser.add_argument("--substeps", type=positive_int, default=10)
    parser.add_argument("--reps", type=positive_int, default=3)
    parser.add_argument("--contacts-per-world", type=positive_int, default=64)
    parser.add_argument("--constraints-per-world", type=positive_int, default=512)
    parser.add_argument("--settle-steps", type=positive_int, default=300,
                        help="MuJoCo C physics steps of a PD law before the bench starts (contacts)")
    parser.add_argument("--check-worlds", type=positive_int, default=2)
    parser.add_argument("--check-steps", type=positive_int, default=20, help="physics steps compared with C")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    sizes = args.sizes or (["1x2"] if args.quick else ["4x30", "64x30"])
    T = args.T or (2 if args.quick else 100)
    substeps = 2 if args.quick and args.substeps == 10 else args.substeps
    try:
        batches = [(s, int(s.split("x")[0]) * int(s.split("x")[1])) for s in sizes]
    except (ValueError, IndexError):
        parser.error(f"--sizes takes NxM, e.g. 4x30; got {' '.join(sizes)}")
    check_steps = min(args.check_steps, T * substeps)
    if check_steps % substeps:
        parser.error(f"--check-steps must be a multiple of --substeps ({substeps}); got {check_steps}")

    device = jax.devices()[0]
    print(f"device: {device.device_kind} ({jax.default_backend()}), jax {jax.__version__}, "
          f"mujoco {mujoco.__version__}; T = {T} x {substeps} physics steps")
    rows = []
    rng = np.random.default_rng(0)
    for scene in args.scenes:
        mj_model = scene_model(scene)
        qpos0, qvel0, hold, settled_contacts = settled_state(mj_model, scene, args.settle_steps)
        for size, B in batches:
            ctrl = controls(mj_model, B, T, hold, rng)
            programs = backend_programs(mj_model, qpos0, qvel0, B, substeps, args)
            worlds = min(args.check_worlds, B)
            ref, ref_contacts = c_reference(mj_model, qpos0, qvel0, ctrl[:worlds], substeps, check_steps)
            for backend, program in programs.items():
                row = {"scene": scene, "size": size, "B": B, "backend": backend, "T": T, "substeps": substeps,
                       "c_contacts_at_start": settled_contacts, "c_contacts_at_check": ref_contacts}
                if isinstance(program, str):
                    row["error"] = program
                else:
                    compile_s, seconds, qpos = _timed(program, jnp.asarray(ctrl), args.reps)
                    # the scan records qpos after each control step: the same program on
                    # the first check_steps // substeps controls is C's comparison point
                    short = np.asarray(program(jnp.asarray(ctrl[:, :check_steps // substeps])))
                    row.update(compile_s=round(compile_s, 2), seconds=round(seconds, 4),
                               finite=bool(np.all(np.isfinite(qpos))),
                               max_qpos_error_vs_c=float(np.max(np.abs(short[:worlds, -1] - ref))))
                    # float32 rounding of qpos alone is ~1e-7: the backends' gap to each
                    # other tells whether they compute the same step
                    if backend == "jax":
                        jax_short = short
                    else:
                        row["max_qpos_diff_vs_jax"] = float(np.max(np.abs(short[:, -1] - jax_short[:, -1])))
                rows.append(row)
                print(json.dumps(row))
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"device": device.device_kind, "backend": jax.default_backend(), "rows": rows}, handle, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
