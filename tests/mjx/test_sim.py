"""MJX rollouts against MuJoCo C, and the Environment built by gpsjax.mjx.sim.

Tolerance (float32 MJX vs float64 MuJoCo C, same model and controls, 3 control steps of
10 physics steps): joint / object positions within QPOS_TOL, velocities within QVEL_TOL.
Measured on CPU (solver iterations=2): hand alone 1.7e-7 / 1.2e-6 (rad, rad/s), even with
saturated torques; index tip pressing the cuboid 2.4e-6 / 2.4e-4 (the 5 g cuboid's velocity
is the most sensitive coordinate). With iterations=1 MJX's and C's unconverged solves
differ by ~1.5e-3 rad/s per step, which is why the scenes use 2 (docs/model.md).
"""

import numpy as np
import pytest

import sim_fixtures as sf
from gpsjax.mjx import model, sim
from gpsjax.allegro import hand

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow

QPOS_TOL = 2e-5  # rad or m
QVEL_TOL = 2e-3  # rad/s or m/s


def _conds(mj_model, hand_q, mocap=None):
    qpos = sf.full_qpos(mj_model, hand_q)
    mocap = np.zeros(3 * mj_model.nmocap) if mocap is None else np.ravel(mocap)
    return np.stack([np.concatenate([qpos, mocap])] * sf.B)


def _controls(mj_model, seed, scale=0.05):
    rng = np.random.default_rng(seed)
    return rng.normal(0.0, scale, (sf.B, sf.T, mj_model.nu))


@pytest.fixture(scope="module")
def finger_run():
    mj_model, _ = sf.scene("finger")
    conds = _conds(mj_model, np.array([0.3, 0.5, 0.3, 0.3] + [0.0, 0.25, 0.25, 0.25] * 3))
    us = _controls(mj_model, 0)
    us[1] *= 40.0  # sample 1 asks for up to ~4x the torque limit: clipped
    return mj_model, conds, us, sf.rollout("finger")(conds, us)


@pytest.fixture(scope="module")
def cuboid_run():
    mj_model, _ = sf.scene("cuboid")
    conds = _conds(mj_model, sf.INDEX_PRESS)
    us = _controls(mj_model, 1)
    us[:, :, 5:8] += 0.05  # index flexes into the cuboid
    return mj_model, conds, us, sf.rollout("cuboid")(conds, us)


@pytest.mark.parametrize("run", ["finger_run", "cuboid_run"])
def test_mjx_matches_mujoco_c(run, request):
    mj_model, conds, us, out = request.getfixturevalue(run)
    for b in range(sf.B):
        ref, _ = sf.c_rollout(mj_model, conds[b], us[b])
        dq = np.abs(out["qpos"][b] - ref["qpos"]).max()
        dv = np.abs(out["qvel"][b] - ref["qvel"]).max()
        print(f"{run} sample {b}: max |qpos err| {dq:.2e}, max |qvel err| {dv:.2e}")
        assert dq < QPOS_TOL and dv < QVEL_TOL
        assert np.abs(out["taxels"][b] - ref["taxels"]).max() < 1e-3 + 1e-2 * ref["taxels"].max()


def test_cuboid_run_has_contact(cuboid_run):
    """The comparison above is only meaningful if the fingertip really is in contact."""
    *_, out = cuboid_run
    assert out["taxels0"][:, 23:46].sum(axis=1).min() > 0  # index tip


def test_rollout_finite_and_torque_limited(finger_run):
    mj_model, _, us, out = finger_run
    limit = model.torque_limit(mj_model)
    assert limit == pytest.approx(hand.HARDWARE_TORQUE_LIMIT)
    for key in ("qpos", "qvel", "taxels", "x", "o"):
        assert np.isfinite(out[key]).all(), key
    assert np.abs(out["u"]).max() <= limit + 1e-7
    assert np.abs(out["u"][1]).max() == pytest.approx(limit)  # saturated sample
    np.testing.assert_allclose(out["u"], np.clip(us, -limit, limit), atol=1e-7)


def test_cylinder_rollout_finite():
    mj_model, _ = sf.scene("cylinder")
    centre = mj_model.body_pos[mj_model.body("cylinder_base").id]
    conds = _conds(mj_model, np.array([0.0, 0.3, 0.0, 0.0] + [0.0] * 12), centre)
    conds[1, mj_model.nq:] += np.array([0.004, -0.02, 0.0])  # another condition
    out = sf.rollout("cylinder")(conds, _controls(mj_model, 2))
    for key in ("qpos", "qvel", "taxels", "x", "o"):
        assert np.isfinite(out[key]).all(), key


def test_moved_cylinder_matches_mujoco_c():
    """A condition moves the cylinder through its mocap base: MJX must move the hinged
    cylinder (the mocap body's child) with it, as MuJoCo C does (sim.with_mocap_pose).
    Row 0 presses the index tip on the cylinder at its default place; row 1 moves the
    cylinder 3 mm toward the tip, so it presses harder there (C says by how much)."""
    from test_tactile import TIP_PRESS

    mj_model, _ = sf.scene("cylinder")
    centre = mj_model.body_pos[mj_model.body("cylinder_base").id]
    conds = _conds(mj_model, TIP_PRESS, centre)
    tip = sf.c_rollout(mj_model, conds[0], np.zeros((0, mj_model.nu)))[1].geom("index_tip").xpos
    toward = (tip - centre) * np.array([1.0, 1.0, 0.0])
    conds[1, mj_model.nq:] += 0.003 * toward / np.linalg.norm(toward)
    us = np.zeros((sf.B, sf.T, mj_model.nu))
    out = sf.rollout("cylinder")(conds, us)
    refs = [sf.c_rollout(mj_model, conds[b], us[b])[0] for b in range(sf.B)]
    assert refs[1]["taxels0"].sum() > 1.5 * refs[0]["taxels0"].sum() > 0  # the move matters
    for b in range(sf.B):
        np.testing.assert_allclose(out["taxels0"][b], refs[b]["taxels0"], atol=2e-4, rtol=2e-3)
        assert np.abs(out["qpos"][b] - refs[b]["qpos"]).max() < QPOS_TOL
        assert np.abs(out["qvel"][b] - refs[b]["qvel"]).max() < QVEL_TOL


def test_environment_dims_and_state(finger_run):
    mj_model, _, _, out = finger_run
    env = sf.environment("finger")
    assert (env.dX, env.dU, env.dO) == (32, 16, 124)
    qi, vi = hand.hand_qpos_index(mj_model), hand.hand_dof_index(mj_model)
    np.testing.assert_array_equal(out["x"], np.concatenate([out["qpos"][..., qi], out["qvel"][..., vi]], -1))
    np.testing.assert_array_equal(out["o"][..., 32:], out["taxels"])


def test_clip_action_symmetric():
    env = sf.environment("finger")
    u = np.linspace(-2.0, 2.0, 16)
    clipped = np.asarray(env.clip_action(u))
    np.testing.assert_allclose(clipped, np.clip(u, -0.7, 0.7))
    np.testing.assert_allclose(np.asarray(env.clip_action(-u)), -clipped)


def test_action_to_ctrl_needs_du():
    mj_model, mjx_model = sf.scene("finger")
    with pytest.raises(ValueError):
        sim.make_environment(mj_model, mjx_model, reset=hand.hand_reset_fn(mj_model),
                             action_to_ctrl=lambda p, s, u: u)


def test_control_step_clips_ctrl_and_hold_servo():
    """Eager, without physics steps: the ctrl written is clipped; the servo overrides only
    the held actuators, saturating at its torque."""
    import mujoco
    from mujoco import mjx

    mj_model, mjx_model = sf.scene("finger")
    d = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, d)
    state = sim.SimState(data=mjx.put_data(mj_model, d))
    out = sim.control_step(mjx_model, state, np.full(16, 5.0), substeps=0)
    np.testing.assert_allclose(np.asarray(out.data.ctrl), 0.7)
    held = np.zeros(16, bool)
    held[:4] = True
    servo = hand.hold_servo(mj_model, held, np.full(16, 1.0))
    data = servo(mjx_model, out.data)
    ctrl = np.asarray(data.ctrl)
    np.testing.assert_allclose(ctrl[4:], 0.7)
    q = d.qpos[hand.hand_qpos_index(mj_model)][:4]
    np.testing.assert_allclose(ctrl[:4], np.clip(5.0 * (1.0 - q), -0.05, 0.05), rtol=1e-5)
