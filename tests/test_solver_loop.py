"""sim.unrolled_solver: MJX's constraint solver as straight-line code gives MJX's numbers.

References: the same physics steps with MJX's own while loop, and MuJoCo C (mj_step) on
the same model, from a pose where the index fingertip presses the cuboid (contact rows
active, so the solver's iterations matter).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sim_fixtures as sf
from gpsjax import sim

STEPS = 10  # physics steps: one control step
QPOS_TOL, QVEL_TOL = 2e-5, 2e-3  # as tests/test_sim.py (float32 MJX vs float64 C)


def _compiled(solver_loop):
    mj_model, mjx_model = sf.scene("cuboid")

    def one(qpos, ctrl):
        data = sim.set_joint_state(mjx_model, qpos).data.replace(ctrl=ctrl)
        step = lambda _, d: sim.physics_step(mjx_model, d, solver_loop=solver_loop)  # noqa: E731
        data = jax.lax.fori_loop(0, STEPS, step, data)
        return data.qpos, data.qvel

    args = (jnp.zeros((sf.B, mj_model.nq)), jnp.zeros((sf.B, mj_model.nu)))
    return jax.jit(jax.vmap(one)).lower(*args).compile(compiler_options=sf.FAST_COMPILE)


@pytest.fixture(scope="module")
def runs():
    mj_model, _ = sf.scene("cuboid")
    qpos = np.stack([sf.full_qpos(mj_model, sf.INDEX_PRESS)] * sf.B)
    ctrl = np.zeros((sf.B, mj_model.nu))
    ctrl[0, 5:8] = 0.08  # index flexes into the cuboid, harder in sample 1
    ctrl[1, 5:8] = 0.2
    out = {}
    for loop in ("while", "unrolled"):
        compiled = _compiled(loop)
        qpos_end, qvel_end = compiled(jnp.asarray(qpos, jnp.float32), jnp.asarray(ctrl, jnp.float32))
        out[loop] = (np.asarray(qpos_end), np.asarray(qvel_end), compiled.as_text().count(" while("))
    return mj_model, qpos, ctrl, out


def test_unrolled_equals_mjx_while_loop(runs):
    _, _, _, out = runs
    (q_w, v_w, _), (q_u, v_u, _) = out["while"], out["unrolled"]
    assert np.isfinite(q_u).all() and np.isfinite(v_u).all()
    # Same operations in the same order, only without the loop: equal up to XLA's
    # reassociation inside fusions.
    assert np.abs(q_u - q_w).max() < 1e-6
    assert np.abs(v_u - v_w).max() < 1e-4


def test_unrolled_matches_mujoco_c(runs):
    mj_model, qpos, ctrl, out = runs
    q_u, v_u, _ = out["unrolled"]
    moved = 0.0
    for b in range(sf.B):
        d = mujoco.MjData(mj_model)
        d.qpos[:] = qpos[b]
        d.ctrl[:] = ctrl[b]
        mujoco.mj_forward(mj_model, d)
        assert d.ncon > 0  # the fingertip touches the cuboid: the solver has work to do
        for _ in range(STEPS):
            mujoco.mj_step(mj_model, d)
        moved = max(moved, np.abs(d.qpos - qpos[b]).max())
        assert np.abs(q_u[b] - d.qpos).max() < QPOS_TOL
        assert np.abs(v_u[b] - d.qvel).max() < QVEL_TOL
    assert moved > 10 * QPOS_TOL  # the comparison is not of two resting states


def test_unrolled_program_has_no_solver_loop(runs):
    # The substep fori_loop is the only loop left; MJX's solver while loop and its line
    # search scan are gone (if MJX's layout changed, the swap silently did nothing).
    _, _, _, out = runs
    assert out["unrolled"][2] < out["while"][2]
    assert out["unrolled"][2] == 1


def test_bad_solver_loop_rejected():
    mj_model, mjx_model = sf.scene("finger")
    with pytest.raises(ValueError, match="solver_loop"):
        sim.make_environment(mj_model, mjx_model, reset=sim.hand_reset_fn(mj_model), solver_loop="scan")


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
