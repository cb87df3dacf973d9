"""How far a truncated constraint solve drifts from a converged one, in MuJoCo C.

The scenes use Newton with few iterations because MJX's cost per physics step grows with
them (docs/model.md, docs/performance.md). This measures what that costs in fidelity: the
closed-loop rollouts of scripts/bench_sim.py (same starting poses, PD controller and noise)
stepped by MuJoCo C in float64 under each (iterations, ls_iterations) setting and under a
converged reference (100 iterations, 50 line-search steps, tolerance 1e-10); it prints the
largest joint-angle difference from the reference after 0.1 s and over the whole rollout,
and the deepest penetration seen.

  python scripts/solver_accuracy.py --scenes cylinder cuboid --settings 2x4 1x4 3x2
  python scripts/solver_accuracy.py --solver cg --settings 2x4 4x4
  python scripts/solver_accuracy.py --no-warmstart --settings 2x4 3x4
"""

from __future__ import annotations

import os
import sys

import mujoco
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from gpsjax.allegro import hand  # noqa: E402
from gpsjax.mjx import model  # noqa: E402
from scripts import bench_sim  # noqa: E402
from scripts.cli import OneLineParser, positive_int  # noqa: E402

REFERENCE = (100, 50)


def rollout(scene: str, iterations: int, ls_iterations: int, n: int, T: int, substeps: int,
            solver: str = "newton", warmstart: bool = True):
    """Joint positions [n, T, nq] and the deepest penetration (m) of n closed-loop rollouts."""
    mj_model, _ = hand.load_hand(hand.scene_path(scene), iterations=iterations,
                                 ls_iterations=ls_iterations, solver=solver, warmstart=warmstart)
    if (iterations, ls_iterations) == REFERENCE:
        mj_model.opt.tolerance = 1e-10
    rng = np.random.default_rng(0)
    conds = bench_sim.conditions(mj_model, scene, n, rng)
    K, k, noise = bench_sim.controller(scene, T, 32, 0.01, n, rng)
    lim = model.torque_limit(mj_model)
    qi, vi = hand.hand_qpos_index(mj_model), hand.hand_dof_index(mj_model)
    Q = np.zeros((n, T, mj_model.nq))
    deepest = 0.0
    for b in range(n):
        d = bench_sim._c_initial(mj_model, conds[b])
        for t in range(T):
            bench_sim.c_feedback(d, K[t], k[t], noise[b, t], qi, vi, lim)
            for _ in range(substeps):
                mujoco.mj_step(mj_model, d)
                if d.ncon:
                    deepest = max(deepest, -float(d.contact.dist[: d.ncon].min()))
            Q[b, t] = d.qpos
    return Q, deepest


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=["finger", "cylinder", "cuboid"],
                   choices=sorted(bench_sim.POSES), metavar="SCENE",
                   help=f"of {', '.join(sorted(bench_sim.POSES))} (the scenes bench_sim has starting poses for)")
    p.add_argument("--settings", nargs="+", default=["2x4", "1x4"],
                   help="solver iterations x line-search iterations, e.g. 2x4 1x4")
    p.add_argument("--solver", choices=["newton", "cg"], default="newton",
                   help="solver of the truncated settings (the reference is always Newton)")
    p.add_argument("--no-warmstart", action="store_true",
                   help="truncated settings start each solve cold (the reference keeps the warm start)")
    p.add_argument("--rollouts", type=positive_int, default=4)
    p.add_argument("--T", type=positive_int, default=100, help="control steps")
    p.add_argument("--substeps", type=positive_int, default=10)
    a = p.parse_args(argv)
    try:
        settings = [tuple(int(v) for v in s.lower().split("x")) for s in a.settings]
        if any(len(s) != 2 or min(s) < 1 for s in settings):
            raise ValueError
    except ValueError:
        p.fail(f"--settings takes ITERATIONSxLS_ITERATIONS with positive integers, got {a.settings}")
    steps_01 = max(1, round(0.1 / (0.001 * a.substeps)))  # control steps in 0.1 s (1 ms physics)
    print("| scene | iterations x ls | max dq after 0.1 s (rad) | max dq over the rollout (rad) "
          "| deepest penetration (mm) |")
    print("|---|---|---|---|---|")
    for scene in a.scenes:
        ref, ref_pen = rollout(scene, *REFERENCE, a.rollouts, a.T, a.substeps)
        print(f"| {scene} | {REFERENCE[0]} x {REFERENCE[1]} (reference) | 0 | 0 | {1e3 * ref_pen:.2f} |",
              flush=True)
        for it, ls in settings:
            Q, pen = rollout(scene, it, ls, a.rollouts, a.T, a.substeps, a.solver, not a.no_warmstart)
            err = np.abs(Q - ref)
            cold = ", no warm start" if a.no_warmstart else ""
            print(f"| {scene} | {a.solver} {it} x {ls}{cold} | {err[:, :steps_01].max():.1e} | {err.max():.1e} | "
                  f"{1e3 * pen:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
