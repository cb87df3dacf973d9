"""gpsjax.mjx.solver_patch.unrolled_solver: MJX's constraint solver as straight-line code gives MJX's numbers.

References: the same physics steps with MJX's own while loop, and MuJoCo C (mj_step) on
the same model, from a pose where the index fingertip presses the cuboid (contact rows
active, so the solver's iterations matter).
"""

import jax
import mujoco
import numpy as np
import pytest

import sim_fixtures as sf
from gpsjax.mjx import sim

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow

QPOS_TOL, QVEL_TOL = 2e-5, 2e-3  # as tests/mjx/test_sim.py (float32 MJX vs float64 C)


@pytest.fixture(scope="module")
def runs():
    # The while-loop program is test_sim's cuboid rollout (shared compile: on CPU 'auto'
    # is MJX's loop); only the unrolled one is compiled here.
    mj_model, mjx_model = sf.scene("cuboid")
    assert sim.resolve_solver_loop("auto", mjx_model) == "while"
    conds = np.stack([np.concatenate([sf.full_qpos(mj_model, sf.INDEX_PRESS),
                                      np.zeros(3 * mj_model.nmocap)])] * sf.B)
    us = np.zeros((sf.B, sf.T, mj_model.nu))
    us[0, :, 5:8] = 0.08  # index flexes into the cuboid, harder in sample 1
    us[1, :, 5:8] = 0.2
    out = {}
    for loop in ("auto", "unrolled"):
        out[loop] = sf.rollout("cuboid", loop)(conds, us)
        # Counted in the program JAX builds: XLA's CPU passes add loops of their own (90 with
        # its older fusion emitters, which the suite's fast-compile flags select).
        out[loop]["while_ops"] = sf.lowered_rollout("cuboid", loop).as_text().count("stablehlo.while")
    return mj_model, conds, us, out


def test_unrolled_equals_mjx_while_loop(runs):
    _, _, _, out = runs
    loop, unrolled = out["auto"], out["unrolled"]
    assert np.isfinite(unrolled["qpos"]).all() and np.isfinite(unrolled["qvel"]).all()
    # Same operations in the same order, only without the loop: equal up to XLA's
    # reassociation inside fusions.
    assert np.abs(unrolled["qpos"] - loop["qpos"]).max() < 1e-6
    assert np.abs(unrolled["qvel"] - loop["qvel"]).max() < 1e-4
    assert np.abs(unrolled["taxels"] - loop["taxels"]).max() < 1e-4


def test_unrolled_matches_mujoco_c(runs):
    mj_model, conds, us, out = runs
    moved = 0.0
    for b in range(sf.B):
        start = mujoco.MjData(mj_model)
        start.qpos[:] = conds[b, :mj_model.nq]
        mujoco.mj_forward(mj_model, start)
        assert start.ncon > 0  # the fingertip presses the cuboid: the solver has work to do
        ref, _ = sf.c_rollout(mj_model, conds[b], us[b])
        moved = max(moved, np.abs(ref["qpos"][-1] - conds[b, :mj_model.nq]).max())
        assert np.abs(out["unrolled"]["qpos"][b] - ref["qpos"]).max() < QPOS_TOL
        assert np.abs(out["unrolled"]["qvel"][b] - ref["qvel"]).max() < QVEL_TOL
    assert moved > 10 * QPOS_TOL  # the comparison is not of two resting states


def test_unrolled_program_has_no_solver_loop(runs):
    # Gone from every physics step: MJX's solver while loop and its line-search scan (if
    # MJX's layout changed, the swap would silently do nothing). Left: the control-step
    # scan, the substep loop and the reset's mjx.forward, which keeps MJX's loops.
    _, _, _, out = runs
    assert out["auto"]["while_ops"] - out["unrolled"]["while_ops"] == 2
    assert out["unrolled"]["while_ops"] == 4


def test_auto_solver_loop_rule(monkeypatch):
    _, finger = sf.scene("finger")
    _, cuboid = sf.scene("cuboid")
    assert finger.nv == finger.nu and cuboid.nv > cuboid.nu
    assert sim.resolve_solver_loop("auto", cuboid) == "while"  # CPU (conftest)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert sim.resolve_solver_loop("auto", cuboid) == "unrolled"  # an object in the hand
    assert sim.resolve_solver_loop("auto", finger) == "while"  # the hand alone
    assert sim.resolve_solver_loop("unrolled", finger) == "unrolled"


@pytest.mark.parametrize("argv, message", [
    (["--sizes", "4x0"], "--sizes"),
    (["--sizes", "4"], "NxM"),
    (["--unroll-substeps", "0"], "positive"),
    (["--solver-loop", "scan"], "--solver-loop"),
])
def test_bench_sim_bad_input_exits_2(argv, message, capsys):
    from scripts import bench_sim

    with pytest.raises(SystemExit) as err:
        bench_sim.main(argv)
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]


def test_untested_mjx_falls_back_to_its_own_loop_with_a_warning(monkeypatch):
    """On an MJX the patch was not tested with, unrolled_solver leaves MJX's solver alone
    (its while loop stays in the traced step) and says so once per trace."""
    from gpsjax.mjx import solver_patch as mjx_solver_patch

    assert mjx_solver_patch.patch_problem() is None  # the installed MJX is a tested one
    monkeypatch.setattr(mjx_solver_patch, "_mjx_version", lambda: "9.9.0")
    assert "9.9.0" in mjx_solver_patch.patch_problem()
    saved = mjx_solver_patch._mjx_solver.jax
    with pytest.warns(RuntimeWarning, match="9.9.0.*own while loop"):
        with mjx_solver_patch.unrolled_solver(4):
            assert mjx_solver_patch._mjx_solver.jax is saved
