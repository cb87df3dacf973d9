"""The cuboid reconfiguration task (thesis 4.4): its reset (the held box, the settle, the
release), state and observation against an independent MuJoCo C implementation, the drop
at zero torque, its cost and metrics against closed forms, its conditions, the render
ghost and the task end to end through scripts/train.py.

One compiled MJX program serves every reset / state test (module fixture ``rollout``: the
thesis code's four box poses at the mean angles with zero torque, and c0 with random
torques, ``T_LONG`` control steps after the settle); the end-to-end tests share one child
process that compiles one GPS iteration.
"""

import json
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sim_fixtures as sf
from runs import straight_and_resumed_driver
from gpsjax.allegro import hand, tactile
from tasks import cuboid

T_LONG = 50  # control steps: c1 and c3 fall more than 0.4 m within 0.5 s (MuJoCo C)
T_COMPARE = 3  # steps over which MJX must follow C (contacts make later steps chaotic)
SETTLE_TOL = 2e-5  # rad / m after the settle (float32 MJX vs float64 C; measured <= 6.4e-7)
# Over the first steps after the release: a free box sliding under four fingertips
# separates faster than the cylinder on its hinge (measured on c2, the box that wedges:
# 4.1e-5 and 4.3e-3 after 3 steps; 2.1e-6 / 9.6e-5 on c0).
QPOS_TOL = 1e-4
QVEL_TOL = 1e-2
# The thesis code's four training poses (facts sheet §4): object-frame (x, y), roll, pitch, yaw.
THESIS_POSES = np.array([[0.0992, 0.0044, -0.1182, 0.0227, -0.2247],
                         [0.0980, -0.0071, 0.0682, -0.0050, -0.1928],
                         [0.0969, -0.0031, -0.1438, -0.0181, -0.1783],
                         [0.1004, -0.0016, 0.1873, -0.0112, -0.1848]])


def _conditions():
    ranges = cuboid.joint_ranges()
    angles = np.clip(cuboid.INITIAL_MEAN, ranges[:, 0] + 0.01, ranges[:, 1] - 0.01)
    rows = [np.concatenate([angles, [p[0], p[1], 0.0], p[2:]]) for p in THESIS_POSES]
    rows.append(rows[0])
    return np.array(rows, np.float32)


def _controls():
    us = np.zeros((5, T_LONG, 16))
    us[4] = np.random.default_rng(0).normal(0.0, 0.4, (T_LONG, 16))  # some beyond +-0.7: clipped
    return us.astype(np.float32)


@pytest.fixture(scope="module")
def rollout(cuboid_child):
    # Asks for the training child first: it compiles its GPS iteration on the other core
    # while this process compiles the rollout (2 cores: the two compiles overlap).
    env = cuboid.make_env()
    mj_model, mjx_model = cuboid._model()
    conds, us = _conditions(), _controls()
    out = sf.open_loop_records(env, mjx_model, conds, us)
    # x and o with the reset state first: [B, T_LONG + 1, ..]
    for key in ("qpos", "qvel", "x", "o", "taxels"):
        out["all_" + key] = np.concatenate([out["reset"][key][:, None], out[key]], axis=1)
    return env, mj_model, conds, us, out


# --------------------------------------------------------------------------- C reference
def _joint_addresses(mj_model, names):
    return (np.array([mj_model.joint(n).qposadr[0] for n in names]),
            np.array([mj_model.joint(n).dofadr[0] for n in names]))


def _world_pose(mj_model, position, rpy):
    """The box's world pose from an object-frame pose, with MuJoCo's own Euler conversion."""
    quat = np.zeros(4)
    mujoco.mju_euler2Quat(quat, np.asarray(rpy, float), "XYZ")  # extrinsic x, y, z = Rz Ry Rx
    return hand.object_to_world(mj_model, position, quat)


def c_reference(mj_model, cond, us):
    """The thesis reset and a rollout in MuJoCo C, from the task's description rather than
    its code: angles by joint name, the box at its pose and held (qpos and qvel put back
    after every step) while every joint is servoed (clip(5 (q* - q) - 0.05 qdot, +-0.05))
    to the thesis' targets for 20 x 10 ms with gravity off; then gravity on and the torques."""
    d = mujoco.MjData(mj_model)
    q, v = _joint_addresses(mj_model, hand.HAND_JOINTS)
    free = mj_model.joint("cuboid_free")
    bq, bv = free.qposadr[0], free.dofadr[0]
    d.qpos[q] = cond[:16]
    position, quat = _world_pose(mj_model, cond[16:19], cond[19:22])
    d.qpos[bq:bq + 3], d.qpos[bq + 3:bq + 7] = position, quat
    box = d.qpos[bq:bq + 7].copy()
    target = np.array([0.4, 1.7, 0.35, 1.115] + [0.0, 0.75, 0.95, 1.05] * 3)
    gravity = mj_model.opt.gravity.copy()
    try:
        mj_model.opt.gravity[:] = 0.0
        mujoco.mj_forward(mj_model, d)
        for _ in range(20 * 10):
            d.ctrl[:] = np.clip(5.0 * (target - d.qpos[q]) - 0.05 * d.qvel[v], -0.05, 0.05)
            mujoco.mj_step(mj_model, d)
            d.qpos[bq:bq + 7], d.qvel[bv:bv + 6] = box, 0.0
    finally:
        mj_model.opt.gravity[:] = gravity
    tips = tactile.tip_geom_ids(mj_model, hand.TIP_GEOMS)
    cub = mj_model.geom("cuboid").id
    touching = lambda: {mj_model.geom(t).name for t in tips
                        if any(cub in c.geom and t in c.geom for c in d.contact[:d.ncon])}
    out = dict(qpos=[d.qpos.copy()], qvel=[d.qvel.copy()], taxels=[tactile.taxel_readings_numpy(mj_model, d, tips)],
               tips0=touching())
    d.ctrl[:] = 0.0
    for u in us:
        d.ctrl[:] = np.clip(u, -0.7, 0.7)
        for _ in range(10):
            mujoco.mj_step(mj_model, d)
        out["qpos"].append(d.qpos.copy())
        out["qvel"].append(d.qvel.copy())
        out["taxels"].append(tactile.taxel_readings_numpy(mj_model, d, tips))
    return {k: (np.array(val) if isinstance(val, list) else val) for k, val in out.items()}


@pytest.fixture(scope="module")
def references(rollout):
    _, mj_model, conds, us, _ = rollout
    return [c_reference(mj_model, conds[b].astype(np.float64), us[b]) for b in range(len(conds))]


def c_markers(mj_model, qpos, qvel):
    """MuJoCo C's box-corner sites (positions and linear velocities, object frame) for a state."""
    d = mujoco.MjData(mj_model)
    d.qpos[:], d.qvel[:] = qpos, qvel
    mujoco.mj_forward(mj_model, d)
    origin, rotation = hand.object_frame(mj_model)
    position, velocity = [], []
    for name in cuboid.MARKER_NAMES:
        site = mj_model.site(name).id
        res = np.zeros(6)
        mujoco.mj_objectVelocity(mj_model, d, mujoco.mjtObj.mjOBJ_SITE, site, res, 0)  # [angular, linear], world
        position.append(rotation.T @ (d.site_xpos[site] - origin))
        velocity.append(rotation.T @ res[3:])
    return np.concatenate(position), np.concatenate(velocity)


# --------------------------------------------------------------------------- reset
@pytest.mark.slow  # MJX compile
def test_reset_and_first_steps_match_mujoco_c(rollout, references):
    _, _, _, _, out = rollout
    for b, ref in enumerate(references):
        dq = np.abs(out["all_qpos"][b, :T_COMPARE + 1] - ref["qpos"][:T_COMPARE + 1]).max(axis=-1)
        dv = np.abs(out["all_qvel"][b, :T_COMPARE + 1] - ref["qvel"][:T_COMPARE + 1]).max(axis=-1)
        print(f"row {b}: |qpos err| after the settle {dq[0]:.1e}, then {dq[1:].max():.1e}; |qvel err| {dv.max():.1e}")
        assert dq[0] < SETTLE_TOL and dq.max() < QPOS_TOL and dv.max() < QVEL_TOL
        np.testing.assert_allclose(out["all_taxels"][b, :T_COMPARE + 1], ref["taxels"][:T_COMPARE + 1],
                                   atol=1e-3, rtol=1e-2)


@pytest.mark.slow  # MJX compile
def test_settle_holds_the_box_and_closes_the_fingers_on_it(rollout, references):
    """At the release the box is exactly at its condition's pose and at rest; >= 3 fingertips
    touch it (MuJoCo C lists the tip-box contacts) and their taxels read > 0 in MJX."""
    env, mj_model, conds, _, out = rollout
    free = mj_model.joint("cuboid_free")
    bq, bv = free.qposadr[0], free.dofadr[0]
    for b, ref in enumerate(references):
        position, quat = _world_pose(mj_model, conds[b, 16:19], conds[b, 19:22])
        np.testing.assert_allclose(out["reset"]["qpos"][b, bq:bq + 3], position, atol=1e-6)
        np.testing.assert_allclose(out["reset"]["qpos"][b, bq + 3:bq + 7], quat, atol=1e-6)
        assert (out["reset"]["qvel"][b, bv:bv + 6] == 0).all() and (out["reset"]["ctrl"][b] == 0).all()
        per_tip = out["reset"]["o"][b, cuboid.OBS_TAXELS].reshape(4, 23).sum(-1)
        # The policy's scale groups (obs_scale="group") are the four tips' taxels, tip by tip.
        per_group = [out["reset"]["o"][b, start:stop].sum() for start, stop in env.obs_groups]
        np.testing.assert_array_equal(per_group, per_tip)
        touching = {name for name, f in zip(hand.TIP_GEOMS, per_tip) if f > 0}
        print(f"row {b}: tips on the box (C) {sorted(ref['tips0'])}, taxel sums (MJX) {np.round(per_tip, 2)}")
        assert len(ref["tips0"]) >= 3 and ref["tips0"] <= touching


@pytest.mark.slow  # MJX compile
def test_zero_torque_drops_the_box_and_the_metric_sees_it(rollout, references):
    """Released with zero torque the box slides out of the hand: the thesis code's c1 and c3
    have fallen more than 0.4 m after 0.5 s (MJX and C; the floor is 0.5 m down), which the
    task's metric calls dropped; at the release no rollout counts as dropped."""
    _, _, _, _, out = rollout
    X = out["all_x"][:4]
    start = cuboid.metrics(X[:, :1], None)["dropped_fraction"]
    end = cuboid.metrics(X, None)["dropped_fraction"]
    z = X[..., cuboid.MARKER_POS].reshape(4, -1, 4, 3)[..., 2].mean(-1)  # box centre height
    z_c = [r["qpos"][:, 18] - 0.5 for r in references[:4]]
    print("box centre z at 0.1 / 0.3 / 0.5 s, MJX:", np.round(z[:, [10, 30, 50]], 3).tolist(),
          "C:", [np.round(zc[[10, 30, 50]], 3).tolist() for zc in z_c])
    assert (start == 0).all()
    assert end[1] == 1 and end[3] == 1
    assert z[1, -1] < -0.4 and z[3, -1] < -0.4  # measured -0.434 / -0.413 (C -0.447 / -0.419)
    assert z_c[1][-1] < -0.4 and z_c[3][-1] < -0.4
    assert (z[:, 10] < z[:, 0] - 0.005).all()  # every box has begun to slide down after 0.1 s


@pytest.mark.slow  # MJX compile
def test_state_layout_and_markers_are_the_box_corners_of_mujoco_c(rollout):
    """x = [q, qdot (actuator order, by joint name), 4 marker positions, 4 marker velocities]:
    the markers equal MuJoCo C's corner sites (top_ne, top_sw, bottom_nw, bottom_se; object
    frame) for the same qpos / qvel at every recorded step, falling and resting ones
    included; o = [q, qdot, 92 taxels]: no box pose."""
    env, mj_model, conds, _, out = rollout
    assert (env.dX, env.dU, env.dO) == (56, 16, 124)
    q, v = _joint_addresses(mj_model, hand.HAND_JOINTS)
    x, o = out["all_x"], out["all_o"]
    np.testing.assert_array_equal(x[..., :16], out["all_qpos"][..., q])
    np.testing.assert_array_equal(x[..., 16:32], out["all_qvel"][..., v])
    np.testing.assert_array_equal(o[..., :32], x[..., :32])
    np.testing.assert_array_equal(o[..., 32:], out["all_taxels"])
    worst = np.zeros(2)
    for b in range(len(conds)):
        for t in range(0, T_LONG + 1, 5):
            position, velocity = c_markers(mj_model, out["all_qpos"][b, t], out["all_qvel"][b, t])
            np.testing.assert_allclose(x[b, t, cuboid.MARKER_POS], position, atol=2e-6)
            np.testing.assert_allclose(x[b, t, cuboid.MARKER_VEL], velocity, atol=1e-4, rtol=1e-4)
            worst = np.maximum(worst, [np.abs(x[b, t, cuboid.MARKER_POS] - position).max(),
                                       np.abs(x[b, t, cuboid.MARKER_VEL] - velocity).max()])
        # at the release: the condition's pose (the box is held during the settle)
        pose = cuboid.markers_of_pose(conds[b, 16:19], conds[b, 19:22]).reshape(-1)
        np.testing.assert_allclose(x[b, 0, cuboid.MARKER_POS], pose, atol=2e-6)
        assert (x[b, 0, cuboid.MARKER_VEL] == 0).all()
    print(f"markers vs C sites: |position err| {worst[0]:.1e} m, |velocity err| {worst[1]:.1e} m/s; "
          f"max |marker velocity| {np.abs(x[..., cuboid.MARKER_VEL]).max():.2f} m/s")
    assert np.abs(x[..., cuboid.MARKER_VEL]).max() > 0.5  # the comparison covered a moving box


@pytest.mark.slow  # MJX compile
def test_torques_reach_all_16_motors_clipped(rollout):
    _, _, _, us, out = rollout
    np.testing.assert_allclose(out["ctrl"], np.clip(us, -0.7, 0.7), atol=1e-7)
    assert np.abs(us[4]).max() > 0.7


# --------------------------------------------------------------------------- cost, metrics
def _states(markers):
    """x [B, 56] with the given markers [B, 4, 3] and random joint values."""
    x = np.random.default_rng(1).normal(size=(markers.shape[0], 56))
    x[:, cuboid.MARKER_POS] = markers.reshape(-1, 12)
    return x


def test_cost_is_the_closed_form():
    rng = np.random.default_rng(0)
    goal = cuboid.target_markers()
    markers = goal + np.concatenate([np.zeros((1, 4, 3)), 1e-4 * rng.normal(size=(5, 4, 3)),
                                     0.05 * rng.normal(size=(20, 4, 3))])
    x, u = _states(markers), rng.normal(0.0, 0.3, (markers.shape[0], 16))
    d = 0.5 * ((markers - goal) ** 2).sum((-2, -1))
    expect = 0.5 * (u ** 2).sum(-1) + d + 1e-3 * np.log(d + 1e-6)
    got = np.asarray(jax.vmap(cuboid.cost)(jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32)))
    np.testing.assert_allclose(got, expect, rtol=1e-5, atol=2e-5)
    assert got[0] == pytest.approx(1e-3 * np.log(1e-6) + 0.5 * (u[0] ** 2).sum(), rel=1e-5)  # at the target
    # Derivatives the LQR takes stay finite, at the target too (d = 0).
    grad = jax.grad(cuboid.cost)(jnp.asarray(x[0], jnp.float32), jnp.asarray(u[0], jnp.float32))
    hess = jax.hessian(cuboid.cost)(jnp.asarray(x[1], jnp.float32), jnp.asarray(u[1], jnp.float32))
    assert np.isfinite(np.asarray(grad)).all() and np.isfinite(np.asarray(hess)).all()


def test_metrics_of_known_poses():
    """Target: all zero; shifted 1 cm along x: 1 cm marker and position error, 0 deg; turned
    30 deg about the box's long axis in place: 0 cm position, 30 deg; the box on the floor:
    dropped; a non-finite final state: NaN, never counted as held."""
    position, rpy = cuboid.TARGET_POSITION, cuboid.TARGET_RPY
    turn = np.zeros(4)
    mujoco.mju_axisAngle2Quat(turn, np.array([0.0, 0.0, 1.0]), np.radians(30.0))
    target_rotation = cuboid.quat_to_mat(cuboid.quat_rpy(rpy))
    turned = position + cuboid.MARKERS_BODY @ (target_rotation @ cuboid.quat_to_mat(turn)).T
    poses = np.stack([cuboid.markers_of_pose(position, rpy), cuboid.markers_of_pose(position + [0.01, 0, 0], rpy),
                      turned, cuboid.markers_of_pose([0.1, 0.0, -0.475], [np.pi / 2, 0.0, 0.0]),
                      cuboid.markers_of_pose([0.1, 0.0, -0.14], rpy), np.full((4, 3), np.nan)])
    X = np.zeros((len(poses), 3, 56))
    X[:, -1] = _states(poses)
    X[:, 0] = _states(cuboid.markers_of_pose([0.1, 0.0, -0.475], rpy)[None].repeat(len(poses), 0))
    m = cuboid.metrics(X, np.zeros((len(poses), 3, 16)))
    np.testing.assert_allclose(m["final_marker_error_cm"][:2], [0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(m["final_position_error_cm"][:3], [0.0, 1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(m["final_orientation_error_deg"][:3], [0.0, 0.0, 30.0], atol=1e-5)
    np.testing.assert_array_equal(m["dropped_fraction"][:5], [0, 0, 0, 1, 0])
    assert all(np.isnan(values[5]) for values in m.values())
    assert 40 < m["final_position_error_cm"][3] < 50 and m["final_orientation_error_deg"][3] > 40


def test_success_is_held_and_within_the_thesis_unseen_mean():
    """Shifted 2.2 cm along y: a success; 2.4 cm: not; 10 cm lower (held, far off): not;
    30 cm lower (dropped): not; non-finite: NaN."""
    position, rpy = cuboid.TARGET_POSITION, cuboid.TARGET_RPY
    poses = np.stack([cuboid.markers_of_pose(position + [0, 0.022, 0], rpy),
                      cuboid.markers_of_pose(position + [0, 0.024, 0], rpy),
                      cuboid.markers_of_pose(position + [0, 0, -0.1], rpy),
                      cuboid.markers_of_pose(position + [0, 0, -0.3], rpy), np.full((4, 3), np.nan)])
    X = np.zeros((len(poses), 2, 56))
    X[:, -1] = _states(poses)
    m = cuboid.metrics(X, None)
    np.testing.assert_allclose(m["final_marker_error_cm"][:4], [2.2, 2.4, 10.0, 30.0], atol=1e-9)
    np.testing.assert_array_equal(m["dropped_fraction"][:4], [0, 0, 0, 1])
    np.testing.assert_array_equal(m["success"][:4], [1, 0, 0, 0])
    assert np.isnan(m["success"][4])


def test_conditions_follow_the_thesis_code_distributions():
    task = cuboid.TASK
    streams = [task.training_conditions(0, 4000), task.test_conditions(0, 4000),
               task.validation_conditions(0, 4000), task.fresh_conditions(0, 4000)]
    ranges = cuboid.joint_ranges()
    for c in streams:
        assert c.shape == (4000, 22) and c.dtype == np.float32
        assert (c[:, :16] >= ranges[:, 0] + 0.0099).all() and (c[:, :16] <= ranges[:, 1] - 0.0099).all()
        # index, middle, small: ~ N(mean, 0.01 I) where the ranges leave them alone
        free = c[:, 4:16].reshape(-1, 3, 4)[..., 1:]
        np.testing.assert_allclose(free.mean((0, 1)), [0.4, 0.8, 0.7], atol=0.01)
        np.testing.assert_allclose(free.std((0, 1)), 0.1, rtol=0.05)
        for k, (lo, hi) in enumerate(cuboid.POSITION_RANGE + cuboid.RPY_RANGE):
            column = c[:, 16 + k].astype(float)
            assert lo - 1e-6 <= column.min() and column.max() <= hi + 1e-6
            if hi > lo:
                assert column.min() < lo + 0.02 * (hi - lo) and column.max() > hi - 0.02 * (hi - lo)
    rows = [{r.tobytes() for r in c} for c in streams]  # four disjoint streams
    assert sum(map(len, rows)) == len(set().union(*rows)) == 4 * 4000


def test_table1_variant_trains_on_table1_poses_and_is_measured_on_the_cuboids_set():
    import tasks
    from tasks import cuboid_table1

    table1 = tasks.get("cuboid-table1")
    train = table1.training_conditions(0, 4000).astype(float)
    # Table 1 of the thesis, in degrees and metres, yaw in this scene's sign (-pi/16 target).
    table = [(0.05, 0.15), (-0.01, 0.01), (0.0, 0.0), (-11.5, 11.5), (-1.7, 1.7), (-13.0, -9.6)]
    for k, (lo, hi) in enumerate(table):
        column = train[:, 16 + k] if k < 3 else np.rad2deg(train[:, 16 + k])
        assert lo - 1e-5 <= column.min() and column.max() <= hi + 1e-5
        if hi > lo:
            assert column.min() < lo + 0.02 * (hi - lo) and column.max() > hi - 0.02 * (hi - lo)
    # x is the one real difference: a tenth of the draws lies in the code's range.
    in_code_range = np.mean(np.abs(train[:, 16] - 0.1) <= 0.005)
    assert 0.08 < in_code_range < 0.12
    # The joint angles come first from the same stream: equal to the cuboid's draws.
    np.testing.assert_array_equal(train[:, :16], cuboid.TASK.training_conditions(0, 4000)[:, :16])
    stratified = table1.training_conditions(3, 4, "stratified")[:, 16]
    assert sorted(np.floor((stratified - 0.05) / 0.025).astype(int)) == [0, 1, 2, 3]
    # One fixed evaluation set for every cuboid setting.
    for stream in ("test_conditions", "validation_conditions", "fresh_conditions"):
        np.testing.assert_array_equal(getattr(table1, stream)(1, 100), getattr(cuboid.TASK, stream)(1, 100))
    assert table1.defaults == cuboid.TASK.defaults and table1.cost is cuboid.TASK.cost
    assert table1.metrics is cuboid.TASK.metrics and table1.make_env is cuboid.TASK.make_env
    with pytest.raises(ValueError, match="not known"):
        table1.training_conditions(0, 4, "thesis")
    assert cuboid_table1.TASK is table1


def test_target_markers_are_the_scene_target_sites():
    mj_model, _ = cuboid._model()
    d = mujoco.MjData(mj_model)
    mujoco.mj_kinematics(mj_model, d)
    origin, rotation = hand.object_frame(mj_model)
    sites = np.array([rotation.T @ (d.site(f"target_{n}").xpos - origin) for n in cuboid.MARKER_NAMES])
    np.testing.assert_allclose(cuboid.target_markers(), sites, atol=1e-9)


# --------------------------------------------------------------------------- render
def test_render_shows_the_box_and_its_target_ghost():
    """render.py's view of the cuboid scene: the orange box where it is, and the task's ghost
    (the transparent target box; the scene has no target geom of its own) in every frame,
    apart from the box at its start pose and on it once the box is at the target."""
    from scripts import render

    if render._probe(os.environ.get("MUJOCO_GL", "").strip().lower() or "egl") is not None:
        pytest.skip("no offscreen OpenGL here")
    render.select_gl_backend()
    mj_model = render.lit_model(hand.scene_path("cuboid"))
    qpos = np.tile(mj_model.qpos0, (2, 1))  # the file's box pose (object (0.1, 0, 0), yaw -pi/16)
    qpos[1] = cuboid.render_target(mj_model, qpos[1])[0]  # the box at its target

    def frames(target):
        return [np.asarray(f, int) for f in render.render_frames(mj_model, qpos, width=160, height=120,
                                                                  progress=False, target=target)]

    plain, ghost = frames(None), frames(cuboid.TASK.render.target)
    orange = [(f[..., 0] > f[..., 2] + 60) & (f[..., 0] > f[..., 1] + 20) for f in plain]
    greener = [(g - f)[..., 1] - np.maximum((g - f)[..., 0], (g - f)[..., 2]) > 15 for f, g in zip(plain, ghost)]
    on_box = [int((g & o).sum()) for g, o in zip(greener, orange)]
    print("orange box pixels", [int(o.sum()) for o in orange], "ghost pixels", [int(g.sum()) for g in greener],
          "ghost on the box", on_box)
    assert orange[0].sum() > 100 and (orange[0] != orange[1]).sum() > 50  # the box is drawn where it is
    assert greener[0].sum() > 100 and greener[1].sum() > 100  # the ghost is drawn in both frames
    # Apart from the box at the start (same centre, 45 deg of roll between them: the two
    # overlap in part), on it once the box is at the target.
    assert on_box[0] < 0.6 * greener[0].sum() and on_box[1] > 0.95 * greener[1].sum()


# --------------------------------------------------------------------------- plot
def test_plot_has_one_panel_per_metric():
    from gpsjax.run import report

    rows = [{"iteration": i, **{f"{k}_{name}": 1.0 + i for k, _ in report.CURVES
                                for name in ("cost",) + tuple(cuboid.METRIC_NAMES)},
             **{f"policy_validation_{name}": 1.0 for name in cuboid.METRIC_NAMES}} for i in range(3)]
    figure = report.learning_curve_figure(cuboid.TASK, rows)
    labels = [axis.get_ylabel() for axis in figure.axes]
    assert len(labels) == 1 + len(cuboid.METRIC_NAMES)
    assert all(any(name.replace("_", " ") == label for label in labels) for name in cuboid.METRIC_NAMES)


# --------------------------------------------------------------------------- end to end
# scripts/train.py three times in one child process (one compile serves all three, as in
# test_cylinder): a straight run, and a run stopped after one iteration then resumed, in
# the background while this file's other tests run. It inherits conftest's XLA_FLAGS.
E2E_ITERATIONS = 2  # each iteration costs ~12 s on a loaded 2-core CPU (the 20-step settle included)
TINY = ["--horizon", "10", "--samples", "4", "--conditions", "2", "--test-conditions", "2",
        "--validation-conditions", "1", "--set", "policy_hidden=16", "--set", "policy_steps=20",
        "--set", "policy_batch=16", "--set", "dynamics_buffer=8", "--set", "policy_buffer=8",
        "--set", "dynamics_clusters=2", "--set", "policy_clusters=2", "--set", "em_iterations=2", "--no-progress"]


@pytest.fixture(scope="module")
def cuboid_child(tmp_path_factory):
    """The training child, started (not awaited): (root, process, stdout path, stderr path).
    Killed at the module's end if still running (e.g. only the rollout tests were chosen)."""
    import subprocess
    import sys

    root = str(tmp_path_factory.mktemp("cuboid"))
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = dict(os.environ, JAX_PLATFORMS="cpu", GPSJAX_COMPILE_CACHE="")
    out, err = os.path.join(root, "stdout.txt"), os.path.join(root, "stderr.txt")
    with open(out, "w") as stdout, open(err, "w") as stderr:  # files, not pipes: nothing can block
        driver = straight_and_resumed_driver(repo, "cuboid", resume_after=E2E_ITERATIONS - 1)
        child = subprocess.Popen([sys.executable, "-c", driver, root, json.dumps(TINY),
                                  str(E2E_ITERATIONS)], env=env, cwd=repo, stdout=stdout, stderr=stderr, text=True)
    yield root, child, out, err
    if child.poll() is None:
        child.kill()
        child.wait()


@pytest.fixture(scope="module")
def cuboid_runs(cuboid_child):
    root, child, out, err = cuboid_child
    returncode = child.wait(timeout=1200)
    assert returncode == 0, open(err).read()[-3000:]
    return root + "/straight", root + "/resumed", open(out).read()


@pytest.mark.slow  # training processes
def test_cuboid_run_writes_its_files_and_stays_finite(cuboid_runs):
    from gpsjax.run import checkpoint
    from runs import metric_rows

    straight, _, stdout = cuboid_runs
    assert sorted(os.listdir(straight)) == ["best", "best.json", "checkpoints", "learning_curve.png", "metrics.jsonl",
                                            "run.json"]
    record = json.load(open(os.path.join(straight, "run.json")))
    assert record["task"] == "cuboid" and record["config"]["T"] == 10 and record["start"] == "task"
    rows = metric_rows(straight)
    assert [r["iteration"] for r in rows] == list(range(E2E_ITERATIONS))
    for key in ("local", "policy_train", "policy_test", "policy_validation"):
        for name in cuboid.METRIC_NAMES:
            assert all(np.isfinite(r[f"{key}_{name}"]) and r[f"{key}_{name}"] >= 0 for r in rows), (key, name)
    print("local cost per iteration", [round(r["local_cost"], 4) for r in rows],
          "marker error (cm)", [round(r["local_final_marker_error_cm"], 3) for r in rows])
    assert all(r["invalid_samples"] == 0 for r in rows)
    assert all(np.isfinite(r["local_cost"]) and np.isfinite(r["policy_loss"]) for r in rows)
    assert checkpoint.latest_step(os.path.join(straight, "checkpoints")) == E2E_ITERATIONS
    assert "final_marker_error_cm" in stdout and "global policy, unseen" in stdout


@pytest.mark.slow  # training processes
def test_cuboid_resume_matches_uninterrupted_run(cuboid_runs):
    from runs import metric_rows

    straight, resumed, _ = cuboid_runs
    a, b = metric_rows(straight), metric_rows(resumed)
    assert len(a) == len(b) == E2E_ITERATIONS
    for row_a, row_b in zip(a, b):
        for key in row_a:
            np.testing.assert_allclose(row_a[key], row_b[key], rtol=1e-5, atol=1e-6, err_msg=key)


@pytest.mark.slow
def test_policy_input_options_shape_the_cuboid_run(tmp_path):
    """Every policy-input option on the cuboid (shapes only): o = [124 joints and taxels,
    2 x 124 of them back (the cuboid keeps all of o), t / T, the 4 markers' positions and
    velocities (24), 3 memory values], x' = [x, m], u' = [u, m']; each past step's four
    taxel groups get their own input scale."""
    from gpsjax.run import experiment

    overrides = dict(T=4, conditions=2, samples=2, policy_state_input=True, policy_time_input=True,
                     policy_history=2, memory_states=3, iterations=1)
    run = experiment.build_run(str(tmp_path / "run"), cuboid.TASK, 0, overrides, 2)
    env = run.problem.env
    assert (env.dX, env.dU, env.dO) == (56 + 3, 16 + 3, 124 + 2 * 124 + 1 + 24 + 3)
    tips = [(32 + 23 * i, 55 + 23 * i) for i in range(4)]
    assert env.obs_groups == tuple(tips + [(a + 124 * (j + 1), b + 124 * (j + 1)) for j in range(2) for a, b in tips])
    assert np.asarray(run.state.controllers.K).shape == (2, 4, 16 + 3, 56 + 3)
    assert cuboid.TASK.privileged_state == tuple(range(cuboid.MARKER_POS.start, cuboid.MARKER_VEL.stop))
