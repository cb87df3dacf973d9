"""Reconfiguring a freely-moving cuboid (thesis 4.4): bring a grasped box to a target pose.

Scene ``models/cuboid.xml``: a free box 0.05 x 0.05 x 0.2 m, 0.005 kg (inertia from the
geom, (1.771e-5, 1.771e-5, 2.083e-6) kg m^2 as the thesis code's recomputed values), the
hand 0.5 m above a floor, gravity on. All 16 joints are torque-controlled (clipped to
+-0.7 N m, the hardware limit, as in the other tasks); no joint is servoed in a rollout.

A condition (22) is the 16 initial joint angles (actuator order), the box's position in
the object frame (3, m) and its roll, pitch, yaw there (3, rad; pybullet's convention,
R = Rz(yaw) Ry(pitch) Rx(roll), as ``models/generate.py``'s target). Reset, as the thesis
code (facts sheet §3): joints to the initial angles at zero velocity, the box placed and
held there (the code welded it to the world; here its free joint's position and velocity
are put back after every physics step), gravity off; ``SETTLE_STEPS`` = 20 control steps
with every joint servoed (``hand.hold_servo``: 0.05 N m at most) toward the thesis' settle
targets (thumb (0.4, 1.7, 0.35, 1.115), fingers (0, 0.75, 0.95, 1.05): past the box
surface, so the fingers close on it); then the box is released, every motor switched to
torque 0 and gravity on: x0 is the state at that moment (the joints keep the velocity
they had, as in the thesis code). Initial angles ~ N(mean, 0.01 I) with the thesis code's
means (thumb (0.4, 1.7, -0.3, 0.9), fingers (0, 0.4, 0.8, 0.7)), clipped inside the ranges;
box pose uniform in the thesis code's ranges (object frame): x 0.1 +- 0.005, y +- 0.01,
z 0; roll +- 0.2, pitch +- 0.03, yaw -pi/16 +- 0.03. Target pose (constant): object
(0.1, 0, 0), RPY (pi/4, 0, -pi/16): in place, rolled by 45 deg about the object x axis
(the palm's normal), so its long axis leans 45 deg from vertical in a plane parallel to
the palm (mean marker error 7.9 cm from the mean start pose).

State of the local controllers (56, thesis): the 16 joint angles, their 16 velocities, the
positions of the four markers (box corners in the facts sheet's order top_ne (+,+,+),
top_sw (-,-,+), bottom_nw (-,+,-), bottom_se (+,-,-) of the half extents (0.025, 0.025,
0.1)) and their linear velocities, all in the object frame (x along the palm normal, z up;
origin at the hand, so z = -0.5 is the floor). Computed from the free joint's qpos and
qvel, not from MJX's site positions (those are the previous physics step's kinematics).
Policy input (124, thesis): 16 angles, 16 velocities, 4 x 23 taxels; never the box pose.

Cost (thesis 4.4 with the code's halves, facts sheet §4):
    l(x, u) = 1/2 ||u||^2 + d + 1e-3 log(d + 1e-6),   d = 1/2 sum_i ||m_i - p_i||^2,
p_i the target pose's markers. The log term is the "spike" of thesis Fig. 10: it keeps
pulling where the quadratic has flattened (d'(cost) = 1 + 1e-3 / (d + 1e-6)).

Metrics at the final state (thesis Fig. 18): ``final_marker_error_cm`` (the headline:
mean over the four markers of ||m_i - p_i||), ``final_position_error_cm`` (box centre =
the markers' mean), ``final_orientation_error_deg`` (angle of R*^T R, R rebuilt from the
markers) and ``dropped_fraction`` (1 per rollout whose box centre ended below
``DROP_Z`` = -0.15 m, i.e. 15 cm below where it started: its upper end, 0.1 m above the
centre, is then below the small fingertip (object z -0.047 after the settle on c0) - the box has fallen
out of the hand. A box touching the floor (centre at most -0.4) is counted by the same
test. The mean over rollouts is the dropped fraction).

Choices where the thesis text and its code disagree (facts sheet §7), and why:
  * Box placement x 0.1 +- 0.005 m (code), not Table 1's 0.1 +- 0.05 m: beyond x = 0.12
    the fingers cannot reach the box at all (docs/model.md, "The cuboid's settle"). The
    thesis' own four training conditions (x 0.0969-0.1004) and its "drawn ... to ensure
    that they are feasible" fit the code's range.
  * Yaw -pi/16 +- 0.03 rad and the target yaw -pi/16 (code), not Table 1's +11.3 deg:
    start and target yaw are equal in both sources (the task is the 45 deg roll), and the
    hand, frames and target (already in the scene) are the code's.
  * The 56-D state of the thesis, not the code's 60 (which appended the four tip-box
    distances): no cost term uses them (the code's tip-distance cost was unused), and
    they are a non-smooth function of the state the dynamics fit already has.

Differences from the thesis code, and why:
  * Torques clipped to +-0.7 N m (thesis code: min(u, 0.1), the negative side unbounded),
    as in finger and cylinder (docs/model.md).
  * Initial angles are clipped 0.01 rad inside the joint ranges (the thumb's proximal mean
    1.7 lies above its 1.396 limit, its middle mean -0.3 below -0.189): a start beyond a
    limit begins with a large constraint impulse. The settle targets are kept as the
    code's (the servo pushes the thumb's proximal joint against its limit, as pybullet's
    enforced limit did).
  * The settle is the thesis' 20 steps, unlike cylinder's 30: here the fingers reach the
    box in time (docs/model.md has how often each number of tips touches).
  * At zero torque the box falls out of the hand in most draws, as the thesis says it
    must ("the object will drop if no action is taken"), but in some it wedges between
    the fingers (docs/model.md); why more often than in pybullet is not established
    (MuJoCo's soft contacts against Bullet's are the obvious suspect).
  * Tactile: our 23 taxels per tip (tactile.py), as the thesis (the committed code has 20),
    read from the settle's last physics step for x0.
  * Contact model, friction and solver are the scene's (docs/model.md): MuJoCo soft
    contacts, Bullet's friction products (tip-box 1.2, link-box 0.75, floor-box 1.5),
    Newton 2 x 4 iterations, at most 24 MJX contact slots.

GPS settings that differ from the thesis code: init_var = 1e-3 (thesis 1e-4) and nu_min =
5e-3 (thesis: no floor), carried over from the finger task; obs_scale = "group" (one input
scale per fingertip's taxels; the code's: one per input); and finger's three S-step
regularisers: entropy_bonus = 5e-3, policy_steps = 1000 (thesis code 10 000, our former
default 4000) and policy_weight_decay = 0.1. Without them the policy of two seeds in three
fitted its four training boxes ever closer after about iteration 20 and lost the unseen
ones (docs/results.md has both sets of runs). ``--set init_var=1e-4 --set nu_min=1e-6
--set obs_scale=dim --set entropy_bonus=0 --set policy_weight_decay=0 --set
policy_steps=10000`` restores the thesis values. Initial controllers: the thesis' zero start (K = 0, k = 0, Sigma = init_var I).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax.allegro import hand
from gpsjax.mjx import sim
from gpsjax.run.task import RenderView, Task

TORQUE_LIMIT = hand.HARDWARE_TORQUE_LIMIT  # symmetric; see docs/model.md
SUBSTEPS = 10  # 1 ms physics, 10 ms control (thesis)
SETTLE_STEPS = 20  # control steps of the settle (thesis code)
# Thesis code (facts sheet §4), actuator order: thumb, index, middle, small (twist,
# proximal, middle, distal).
INITIAL_MEAN = np.array([0.4, 1.7, -0.3, 0.9] + [0.0, 0.4, 0.8, 0.7] * 3)
SETTLE_TARGET = np.array([0.4, 1.7, 0.35, 1.115] + [0.0, 0.75, 0.95, 1.05] * 3)
INITIAL_VARIANCE = 0.01  # the code's "sigma" is a variance
LIMIT_MARGIN = 0.01
# Object-frame box pose ranges (thesis code): position (m), roll / pitch / yaw (rad).
POSITION_RANGE = ((0.095, 0.105), (-0.01, 0.01), (0.0, 0.0))
RPY_RANGE = ((-0.2, 0.2), (-0.03, 0.03), (-np.pi / 16 - 0.03, -np.pi / 16 + 0.03))
TARGET_POSITION = np.array([0.1, 0.0, 0.0])
TARGET_RPY = np.array([np.pi / 4, 0.0, -np.pi / 16])
HALF = np.array([0.025, 0.025, 0.1])  # box half extents (m)
# Marker corners in units of HALF, the facts sheet's (and the state's) order.
MARKER_NAMES = ("top_ne", "top_sw", "bottom_nw", "bottom_se")
MARKER_SIGNS = np.array([(1, 1, 1), (-1, -1, 1), (-1, 1, -1), (1, -1, -1)], float)
MARKERS_BODY = MARKER_SIGNS * HALF  # [4, 3] in the box frame
LOG_WEIGHT = 1e-3
LOG_OFFSET = 1e-6
DROP_Z = -0.15  # object-frame z of the box centre below which it counts as dropped
# A rollout succeeds with the box held (not dropped) and a final mean marker error within
# the thesis' own unseen mean (2.3 cm, thesis 5.3; issue 41's success rate).
SUCCESS_CM = 2.3
# Layout of x (56) and o (124).
JOINTS = slice(0, 32)
MARKER_POS = slice(32, 44)  # 4 x 3, facts-sheet order
MARKER_VEL = slice(44, 56)
OBS_TAXELS = slice(32, 124)
DC = 22  # condition: 16 angles, position (3), roll / pitch / yaw (3)
METRIC_NAMES = ("final_marker_error_cm", "final_position_error_cm", "final_orientation_error_deg",
                "dropped_fraction")  # metrics(); the first is the headline


@functools.lru_cache(maxsize=None)
def _model():
    return hand.load_hand(hand.scene_path("cuboid"), torque_limit=TORQUE_LIMIT)


def joint_ranges() -> np.ndarray:
    """[16, 2] hand joint ranges in actuator order."""
    mj_model, _ = _model()
    return np.array([mj_model.joint(name).range for name in hand.HAND_JOINTS])


# --------------------------------------------------------------------------- rotations
def quat_rpy(rpy, xp=np):
    """Unit quaternion (w, x, y, z) [.., 4] of R = Rz(yaw) Ry(pitch) Rx(roll) for rpy [.., 3]
    (pybullet's getQuaternionFromEuler; the scene's target uses the same)."""
    half = xp.asarray(rpy) / 2
    c, s = xp.cos(half), xp.sin(half)
    cr, cp, cy = c[..., 0], c[..., 1], c[..., 2]
    sr, sp, sy = s[..., 0], s[..., 1], s[..., 2]
    return xp.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)


def quat_mul(a, b, xp=np):
    """Hamilton product a * b of quaternions (w, x, y, z) [.., 4]."""
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return xp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_to_mat(q, xp=np):
    """Rotation matrix [.., 3, 3] of a quaternion (w, x, y, z) [.., 4], normalised first
    (MJX's integrated free-joint quaternion drifts off unit length by rounding)."""
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = (q[..., i] for i in range(4))
    rows = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def markers_of_pose(position, rpy) -> np.ndarray:
    """[.., 4, 3] object-frame marker positions of a box at object-frame pose (position
    [.., 3], rpy [.., 3])."""
    rotation = quat_to_mat(quat_rpy(np.asarray(rpy, float)))
    return np.asarray(position, float)[..., None, :] + np.einsum("...ij,mj->...mi", rotation, MARKERS_BODY)


def target_markers() -> np.ndarray:
    """[4, 3] the target pose's markers p_i (object frame)."""
    return markers_of_pose(TARGET_POSITION, TARGET_RPY)


def frame_quat(mj_model) -> np.ndarray:
    """Quaternion [4] of the object frame in the world."""
    return np.array(mj_model.site_quat[mj_model.site("object_frame").id], float)


def _layout(mj_model):
    """Index arrays and frame constants the environment functions close over."""
    free = mj_model.joint("cuboid_free")
    origin, rotation = hand.object_frame(mj_model)
    return dict(qidx=hand.hand_qpos_index(mj_model), vidx=hand.hand_dof_index(mj_model),
                box_q=int(free.qposadr[0]), box_v=int(free.dofadr[0]),
                origin=np.asarray(origin, np.float32), rotation=np.asarray(rotation, np.float32),
                frame_quat=np.asarray(frame_quat(mj_model), np.float32))


# --------------------------------------------------------------------------- environment
def reset_fn(mj_model, settle_steps: int = SETTLE_STEPS, solver_loop: str = "auto"):
    """reset(params, condition [22]) -> SimState at the release (see the module docstring)."""
    lay = _layout(mj_model)
    qpos0 = np.array(mj_model.qpos0, np.float32)
    settle = hand.hold_servo(mj_model, np.ones(16, bool), SETTLE_TARGET)
    bq, bv = lay["box_q"], lay["box_v"]

    def reset(params, condition):
        dtype = condition.dtype
        position = jnp.asarray(lay["origin"]) + jnp.asarray(lay["rotation"]) @ condition[16:19]
        quat = quat_mul(jnp.asarray(lay["frame_quat"]), quat_rpy(condition[19:22], jnp), jnp)
        box = jnp.concatenate([position, quat]).astype(dtype)
        qpos = jnp.asarray(qpos0, dtype).at[lay["qidx"]].set(condition[:16]).at[bq:bq + 7].set(box)
        # The settle runs without gravity (thesis code: gravity 0 during init); the box is
        # held by putting its free joint back after every physics step (the code's weld).
        still = params.replace(opt=params.opt.replace(gravity=jnp.zeros_like(params.opt.gravity)))
        start = sim.set_joint_state(still, qpos)

        def physics(_, data):
            data = sim.physics_step(still, settle(still, data), solver_loop=solver_loop)
            return data.replace(qpos=data.qpos.at[bq:bq + 7].set(box),
                                qvel=data.qvel.at[bv:bv + 6].set(0.0))

        data = jax.lax.fori_loop(0, settle_steps * SUBSTEPS, physics, start.data)
        # Released: torques 0 (the first action overwrites them), gravity back on (params).
        # The taxels the environment reads next are the settle's last step's, as the
        # contacts they come from.
        return sim.SimState(data=data.replace(ctrl=jnp.zeros_like(data.ctrl)))

    return reset


def box_markers(mj_model):
    """markers(data) -> (positions [4, 3], velocities [4, 3]) in the object frame, from
    the free joint: m_i = p + R r_i, v_i = v + R (omega_body x r_i) (MuJoCo's free-joint
    qvel: linear velocity in the world, angular velocity in the body frame)."""
    lay = _layout(mj_model)
    bq, bv = lay["box_q"], lay["box_v"]
    body = jnp.asarray(MARKERS_BODY, jnp.float32)

    def markers(data):
        frame, origin = jnp.asarray(lay["rotation"]), jnp.asarray(lay["origin"])
        rotation = quat_to_mat(data.qpos[bq + 3:bq + 7], jnp)
        world = data.qpos[bq:bq + 3] + body @ rotation.T
        velocity = data.qvel[bv:bv + 3] + jnp.cross(data.qvel[bv + 3:bv + 6], body) @ rotation.T
        return (world - origin) @ frame, velocity @ frame

    return markers


def state_fn(mj_model):
    """x [56] = [q (16), qdot (16), marker positions (4 x 3), marker velocities (4 x 3)]."""
    joints = hand.hand_state_fn(mj_model)
    markers = box_markers(mj_model)

    def state(params, s):
        position, velocity = markers(s.data)
        return jnp.concatenate([joints(params, s), position.reshape(-1), velocity.reshape(-1)])

    return state


def make_env(settle_steps: int = SETTLE_STEPS, solver_loop: str = "auto"):
    mj_model, mjx_model = _model()
    return sim.make_environment(mj_model, mjx_model, reset=reset_fn(mj_model, settle_steps, solver_loop),
                                state=state_fn(mj_model), observe=hand.hand_observe_fn(mj_model),
                                substeps=SUBSTEPS, sense=hand.read_taxels, solver_loop=solver_loop,
                                obs_groups=hand.taxel_obs_groups(OBS_TAXELS.start, 4))


# --------------------------------------------------------------------------- cost, metrics
def marker_distance(x):
    """d(x) = 1/2 sum_i ||m_i - p_i||^2 (thesis 4.4, the code's half) for x [56]."""
    error = x[MARKER_POS].reshape(4, 3) - jnp.asarray(target_markers(), x.dtype)
    return 0.5 * jnp.sum(error ** 2)


def cost(x, u):
    """1/2 ||u||^2 + d + 1e-3 log(d + 1e-6) (thesis 4.4; d >= 0, so the log is finite)."""
    d = marker_distance(x)
    return 0.5 * jnp.sum(u ** 2) + d + LOG_WEIGHT * jnp.log(d + LOG_OFFSET)


def rotation_of_markers(markers: np.ndarray) -> np.ndarray:
    """[.., 3, 3] the box rotation (object frame) from its markers [.., 4, 3]: the box axes
    are sums and differences of the corner vectors (ne - sw = (2a, 2a, 0), se - nw =
    (2a, -2a, 0), ne + sw - nw - se = (0, 0, 4c) in the box frame), orthonormalised (SVD)."""
    ne, sw, nw, se = (markers[..., i, :] for i in range(4))
    axes = np.stack([(ne - sw) + (se - nw), (ne - sw) - (se - nw), ne + sw - nw - se], axis=-1)
    u, _, vt = np.linalg.svd(axes)
    return u @ vt


def metrics(X: np.ndarray, U: np.ndarray) -> dict:
    """Final-state numbers of thesis Fig. 18 per rollout (X [B, T, 56]): mean marker error
    and box-centre error in cm, orientation error in degrees, dropped (1.0 / 0.0) and
    success (1.0 where held and the marker error is within ``SUCCESS_CM``: its mean is the
    success rate); NaN for a non-finite state, never a silent 'held'."""
    final = np.asarray(X[:, -1], np.float64)
    markers = final[:, MARKER_POS].reshape(-1, 4, 3)
    goal = target_markers()
    finite = np.isfinite(final).all(axis=-1)
    safe = np.where(finite[:, None, None], markers, goal)  # keeps the SVD away from NaN
    centre = markers.mean(axis=1)
    relative = np.swapaxes(rotation_of_markers(goal), -1, -2) @ rotation_of_markers(safe)
    cosine = np.clip((np.trace(relative, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    nan = np.where(finite, 0.0, np.nan)
    marker_error = 100 * np.linalg.norm(markers - goal, axis=-1).mean(axis=-1)
    dropped = centre[:, 2] < DROP_Z
    return {"final_marker_error_cm": marker_error,
            "final_position_error_cm": 100 * np.linalg.norm(centre - goal.mean(axis=0), axis=-1),
            "final_orientation_error_deg": np.degrees(np.arccos(cosine)) + nan,
            "dropped_fraction": dropped.astype(float) + nan,
            "success": ((marker_error <= SUCCESS_CM) & ~dropped).astype(float) + nan}


# --------------------------------------------------------------------------- conditions
def _initial_angles(rng, n: int) -> np.ndarray:
    """[n, 16] initial joint angles ~ N(mean, INITIAL_VARIANCE I) from ``rng`` (a Generator,
    ``StratifiedDraws`` or the thesis' legacy ``RandomState``), clipped inside the ranges."""
    ranges = joint_ranges()
    angles = INITIAL_MEAN + np.sqrt(INITIAL_VARIANCE) * rng.standard_normal((n, 16))
    return np.clip(angles, ranges[:, 0] + LIMIT_MARGIN, ranges[:, 1] - LIMIT_MARGIN)


def sample_conditions(rng: np.random.Generator, n: int, position_range=POSITION_RANGE,
                      rpy_range=RPY_RANGE) -> np.ndarray:
    """[n, 22]: joint angles ~ N(mean, 0.01 I) clipped inside the ranges, then the box's
    object-frame position and roll / pitch / yaw ~ U(ranges) (positions first, as the code)."""
    angles = _initial_angles(rng, n)
    position = np.stack([rng.uniform(lo, hi, n) for lo, hi in position_range], axis=-1)
    rpy = np.stack([rng.uniform(lo, hi, n) for lo, hi in rpy_range], axis=-1)
    return np.concatenate([angles, position, rpy], axis=-1).astype(np.float32)


def thesis_conditions(n: int) -> np.ndarray:
    """[n, 22]: the thesis code's own training conditions (facts sheet §4): the joint angles
    from numpy's legacy ``RandomState(0)``, one 4-vector per finger (thumb, index, middle,
    small), condition by condition, clipped as ours; the box poses from ``RandomState(1)``,
    first (x, y, z) condition by condition (z's range is the single value 0, its draw still
    advancing the stream), then (roll, pitch, yaw) condition by condition. n = 4 gives the
    facts sheet's c0-c3 poses (the angles follow the cylinder's rule, which reproduces its c0;
    the facts sheet lists no cuboid angles to check them against)."""
    angles = _initial_angles(np.random.RandomState(0), n)
    stream = np.random.RandomState(1)
    unit_position, unit_rpy = stream.random_sample((n, 3)), stream.random_sample((n, 3))
    (position_low, position_high), (rpy_low, rpy_high) = (np.array(bounds, np.float64).T
                                                          for bounds in (POSITION_RANGE, RPY_RANGE))
    position = position_low + (position_high - position_low) * unit_position
    rpy = rpy_low + (rpy_high - rpy_low) * unit_rpy
    return np.concatenate([angles, position, rpy], axis=-1).astype(np.float32)


def render_target(mj_model, qpos: np.ndarray):
    """The ghost: the box at the target pose, the hand where it is."""
    free = mj_model.joint("cuboid_free")
    position, _ = hand.object_to_world(mj_model, TARGET_POSITION)
    quat = quat_mul(frame_quat(mj_model), quat_rpy(TARGET_RPY))
    goal = np.array(qpos, np.float64)
    goal[free.qposadr[0]:free.qposadr[0] + 7] = np.concatenate([position, quat])
    return goal, ("cuboid",)


TASK = Task(
    name="cuboid",
    description="reconfiguring a freely-moving cuboid (thesis 4.4)",
    make_env=make_env,
    cost=cost,
    sample_conditions=sample_conditions,
    thesis_conditions=thesis_conditions,
    # The diagnostic ceiling (policy_state_input): the markers' positions and velocities,
    # the box's state that the controllers act on and the policy (joints, taxels) lacks.
    privileged_state=tuple(range(MARKER_POS.start, MARKER_VEL.stop)),
    metrics=metrics,
    headline=METRIC_NAMES[0],
    plot_metrics=METRIC_NAMES[1:],  # one panel each, as thesis Fig. 18
    defaults=dict(iterations=80, T=100, conditions=4, samples=30, algorithm="badmm",
                  dynamics_clusters=8, dynamics_buffer=150, policy_clusters=4, policy_buffer=150,
                  init_var=1e-3, nu_min=5e-3, obs_scale="group",
                  # finger's S-step regularisers (the module docstring has why)
                  entropy_bonus=5e-3, policy_steps=1000, policy_weight_decay=0.1,
                  # The thesis' one eta per dual-search pass: every cuboid result in
                  # docs/results.md used it; eight at once is measured on finger only.
                  eta_candidates=1),
    render=RenderView(hand.scene_path("cuboid"), target=render_target, taxels=True),
    # 2-core CPU with other jobs loading it (load ~8): first iteration 252 s (T = 10), later 12 s
    cpu_compile_seconds=240.0,
)
