"""Rolling a fixed cylinder (thesis 4.3): thumb and index roll it by 180 deg either way.

Scene ``models/cylinder.xml``: the cylinder (r 0.025 m, length 0.2 m, 0.005 kg, the thesis'
inertia) turns on an unlimited hinge about world z (frictionloss 1e-5 N m: the thesis'
weak velocity motor) under a mocap base that a condition places; gravity off.

Controls (6): torques on the proximal, middle and distal joints of thumb and index
(``CONTROLLED``), clipped to +-0.7 N m. Every other joint (the two twists, middle and
small finger) is held by the thesis' weak position servo (``hand.hold_servo``: 0.05 N m at
most, toward the settle targets, which are 0 for all of them); it is part of the
environment, not of the learned policy.

State of the local controllers (14): the 6 controlled angles, their 6 velocities, the
cylinder angle (unwrapped: the hinge's qpos) and its angular velocity. Policy input (60,
thesis 4.3): the 12 joint values, the 2 x 23 taxels of the thumb and index tips and the
cylinder's position on the plane (object frame x, y; constant within a rollout), never the
cylinder angle. So dO != dX: the library feeds the policy ``samples.O`` in the rollout,
the S-step, the policy linearisation and the evaluation, and the controllers, the
dynamics and the cost ``samples.X`` (tests/tasks/test_cylinder.py checks both).

A condition (10) is the initial angles of thumb and index (actuator order, twist first)
and the cylinder's object-frame (x, y); the other fingers start and stay at 0.
Reset, as the thesis code: joints to the initial angles at zero velocity, the cylinder
placed; a settle phase with every joint servoed (0.05 N m) toward the thesis' targets
(thumb (0, 1.3, 0.35, 1.0), index (0, 0.7, 0.9, 0.8): past the cylinder surface, so the
fingers close on it); then the cylinder angle is set to 0, every velocity to 0, and torque
control starts from rest: x0 is the state after the settle. Initial angles ~ N(mean,
0.01 I) with the thesis' means (thumb (0, 1.3, -0.3, 0.9), index (0, 0.3, 0.7, 0.6));
placement uniform in the thesis code's training range (x 0.095-0.105, y -0.06-0.02), and
in its narrower policy-only range (x 0.097-0.103, y -0.05-0) for the unseen, validation
and fresh conditions (the thesis tested its policy on those).

Cost (the thesis code's ``tar`` variant, half the thesis' action term as everywhere in
its code):
    l(x, u) = 1/2 ||u||^2 + min over theta* in {pi, -pi} of sqrt(0.01 + (theta - theta*)^2).
The thesis text writes the squared angle error; we use the code's form because the
thesis' numbers (17.73 deg local, 21.98 / 49.71 deg global seen / unseen after 50
iterations) were produced with it. It is a smooth absolute value: about |theta - theta*|
away from the target (a constant pull, where the square would pull 2 pi at the start and
reward hard flicks) and 0.1 + 5 (theta - theta*)^2 near it (curvature 10, so the LQR's
cost Hessian is well defined at the goal). Headline metric: the final absolute angle
error to the nearer target, in degrees (thesis Fig. 13); theta is unwrapped as in the
cost, so a cylinder spun more than a whole turn past reads above 180 deg.

Differences from the thesis code, and why:
  * Settle length ``SETTLE_STEPS`` = 30 control steps (thesis 15): our joints carry
    Drake's damping, which slows a finger under the 0.05 N m servo so much that after 15
    steps neither tip has reached the cylinder (docs/model.md, "The cylinder's settle").
  * Both tips touch after the settle only where the cylinder sits between them; with the
    thesis code's 8 cm placement range in y most placements are touched by one tip alone
    (docs/model.md has the shares). That is the thesis code's kinematics and range, kept;
    the tests check contact of both tips on its first training placement.
  * Velocities (and the cylinder angle) are zeroed after the settle ("torque control from
    rest"); the thesis code switched the motors without touching the state.
  * Torques are clipped to +-0.7 N m, the hardware limit (thesis code: min(u, 0.1), the
    negative side unbounded), as for finger (docs/model.md).
  * Initial angles are clipped 0.01 rad inside the joint ranges: the thesis' thumb middle
    mean -0.3 lies below its -0.189 limit, and a start beyond a limit would begin with a
    large constraint impulse.
  * Tactile: our 23 taxels per tip (tactile.py: the thesis code's 20 plus apex and sides),
    read from the last physics step of each control step; the thesis code's observation
    lost the cylinder position (58 inputs, facts sheet §3), ours has it (60, as the thesis).
  * The servo is a saturated PD (kp 5, kd 0.05, +-0.05 N m), our stand-in for pybullet's
    velocity motor with a 0.05 N m force limit.
  * Contact model, friction and solver are the scene's (docs/model.md): MuJoCo soft
    contacts on a collision capsule of the cylinder's radius, Bullet's friction products
    (tip 1.2, link 0.75), Newton 2 x 4 iterations. The settle costs 30 control steps of
    physics per rollout (30 % on top of T = 100).
  * MJX does not move the children of a mocap body (the hinged cylinder under its base);
    ``sim.with_mocap_pose`` makes it, so that a condition's placement takes effect as in
    MuJoCo C (tests/mjx/test_sim.py, tests/tasks/test_cylinder.py compare the two).

GPS settings that differ from the thesis code (the first two are the finger task's,
carried over; docs/experiments.md has runs with them and with the thesis' values beside):
  * init_var = 1e-3 (thesis 1e-4): exploration std 0.03 N m against our +-0.7 N m range.
  * nu_min = 5e-3 (thesis: no floor): keeps BADMM's policy-KL term tying the local
    controllers to the policy (finger lost its generality without it).
  * obs_scale = "group" (thesis code: a z-score per input entry): each fingertip's 23
    taxels share one input scale, set at the first S-step, so a taxel that never fired
    in the first rollouts is not divided by the 1e-3 std floor and blown up on unseen
    placements (docs/experiments.md has the measurement).
  * What the policy sees besides o (the thesis: o alone): the time step
    (``policy_time_input``), the last 3 observations of joints and taxels
    (``policy_history = 3``, entries ``history_entries``) and 4 memory states that it
    writes and reads (``memory_states = 4``; GPS with memory states, Zhang et al. 2016).
    The cylinder is axisymmetric: no taxel says how far it has turned, and without these
    the policy cannot follow time-varying controllers that act on the angle. A 10-step
    history and 8 memory states were each tried over three seeds and kept neither
    (docs/results.md).
  * 16 training conditions (thesis 4, from its narrow placement range). 64 were worse:
    the policy could no longer fit its own training placements (docs/results.md).
  * finger's S-step regularisers, as the cuboid's: entropy_bonus = 5e-3, policy_steps =
    1000 (thesis code 10 000, our former default 4000) and policy_weight_decay = 0.1,
    against the policy's late drift; docs/results.md has the runs that chose them.
``--set init_var=1e-4 --set nu_min=1e-6 --set obs_scale=dim --set entropy_bonus=0 --set
policy_weight_decay=0 --set policy_steps=10000`` restores the thesis' GPS values, ``--set policy_time_input=false --set policy_history=0 --set memory_states=0`` its
policy input; ``--task cylinder-thesis`` is the thesis code's setting in full.
Further options, none a default (docs/algorithm.md explains each and docs/experiments.md has
the runs):
  * ``condition_jitter`` (metres of placement): each sample starts near its condition;
  * ``policy_input_noise`` (metres): the S-step fits from a blurred position;
  * ``policy_samples``: rollouts of the policy itself, labelled by the controllers;
  * ``policy_start_input``: the first observation's joints and taxels at every step
    (worse than the defaults on three seeds, docs/results.md);
  * ``policy_state_input``: the cylinder's angle and angular velocity
    (``privileged_state``), a diagnostic ceiling, never a tactile result.

Initial controllers: the thesis' zero start (K = 0, k = 0, Sigma = init_var I) is the
default; ``--start press`` is a PD law toward the settle targets (the fingers keep pressing
on the cylinder as in the settle), for comparison.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax.mjx import sim
from gpsjax.allegro import hand, tactile
from gpsjax.run.task import RenderView, Task

TORQUE_LIMIT = hand.HARDWARE_TORQUE_LIMIT  # symmetric; see docs/model.md
SUBSTEPS = 10  # 1 ms physics, 10 ms control (thesis)
SETTLE_STEPS = 30  # control steps of the settle (thesis 15; see the module docstring)
CONTROLLED = ("thumb_proximal", "thumb_middle", "thumb_distal", "index_proximal", "index_middle", "index_distal")
CONTROLLED_INDEX = np.array([hand.HAND_JOINTS.index(name) for name in CONTROLLED])  # actuator order
USED_FINGERS = 8  # thumb and index, (twist, proximal, middle, distal) each: the condition's angles
# Thesis code (facts sheet §4), actuator order: thumb, index (twist, proximal, middle, distal).
INITIAL_MEAN = np.array([0.0, 1.3, -0.3, 0.9, 0.0, 0.3, 0.7, 0.6])
SETTLE_TARGET = np.concatenate([[0.0, 1.3, 0.35, 1.0, 0.0, 0.7, 0.9, 0.8], np.zeros(8)])  # [16]
INITIAL_VARIANCE = 0.01  # the code's "sigma" is a variance
LIMIT_MARGIN = 0.01
TRAIN_RANGE = ((0.095, 0.105), (-0.06, 0.02))  # object-frame x, y of the cylinder axis
POLICY_RANGE = ((0.097, 0.103), (-0.05, 0.0))  # the thesis code's policy-only conditions
TARGETS = (np.pi, -np.pi)
SUCCESS_DEG = 20.0  # a rollout succeeds with a final angle error within this (issue 40)
ANGLE_SMOOTHING = 0.01  # the 0.01 in sqrt(0.01 + (theta - theta*)^2)
# The "press" start: u = KP (q_settle - q) - KD qdot on the controlled joints (finger's gains).
KP = 1.0
KD = 0.05
# Layout of x and o.
ANGLE = 12  # x[ANGLE] = cylinder angle, x[ANGLE + 1] its velocity
OBS_TAXELS = slice(12, 58)  # o: thumb taxels 12-34, index taxels 35-57
OBS_POSITION = slice(58, 60)  # o: cylinder (x, y) in the object frame


@functools.lru_cache(maxsize=None)
def _model():
    return hand.load_hand(hand.scene_path("cylinder"), torque_limit=TORQUE_LIMIT)


def joint_ranges() -> np.ndarray:
    """[16, 2] hand joint ranges in actuator order."""
    mj_model, _ = _model()
    return np.array([mj_model.joint(name).range for name in hand.HAND_JOINTS])


def cylinder_height() -> float:
    """Object-frame z of the cylinder's centre (the mocap base's default position)."""
    mj_model, _ = _model()
    origin, rotation = hand.object_frame(mj_model)
    return float((rotation.T @ (mj_model.body("cylinder_base").pos - origin))[2])


def _layout(mj_model):
    """Index arrays the environment functions close over."""
    qidx, vidx = hand.hand_qpos_index(mj_model), hand.hand_dof_index(mj_model)
    hinge = mj_model.joint("cylinder_hinge")
    origin, rotation = hand.object_frame(mj_model)
    return dict(qidx=qidx, vidx=vidx, q_used=qidx[:USED_FINGERS], q_ctrl=qidx[CONTROLLED_INDEX],
                v_ctrl=vidx[CONTROLLED_INDEX], hinge_q=int(hinge.qposadr[0]), hinge_v=int(hinge.dofadr[0]),
                origin=np.asarray(origin, np.float32), rotation=np.asarray(rotation, np.float32))


def _settle_parts(mj_model, solver_loop: str):
    """(start(params, condition) -> SimState before the settle, physics(params, data) ->
    data one physics step of the settle later): what reset and settle_taxels_fn share."""
    lay = _layout(mj_model)
    qpos0 = np.array(mj_model.qpos0, np.float32)
    z = cylinder_height()
    settle = hand.hold_servo(mj_model, np.ones(16, bool), SETTLE_TARGET)

    def start(params, condition):
        qpos = jnp.asarray(qpos0, condition.dtype).at[lay["q_used"]].set(condition[:USED_FINGERS])
        centre = jnp.concatenate([condition[USED_FINGERS:USED_FINGERS + 2], jnp.full((1,), z, condition.dtype)])
        mocap = jnp.asarray(lay["origin"]) + jnp.asarray(lay["rotation"]) @ centre
        return sim.set_joint_state(params, qpos, mocap_pos=mocap[None])

    def physics(params, data):
        return sim.physics_step(params, settle(params, data), solver_loop=solver_loop)

    return start, physics


def settle_taxels_fn(mj_model, settle_steps: int = SETTLE_STEPS, solver_loop: str = "auto"):
    """settle_taxels(params, condition [10]) -> taxels [settle_steps, n_tips * 23], read at the
    end of every control step of the settle (the last row is the reset's): when the tips
    reach the cylinder. Not part of training (reset runs the settle without reading)."""
    start, physics = _settle_parts(mj_model, solver_loop)

    def settle_taxels(params, condition):
        def control_step(data, _):
            data = jax.lax.fori_loop(0, SUBSTEPS, lambda _, d: physics(params, d), data)
            return data, hand.read_taxels(params, data)

        return jax.lax.scan(control_step, start(params, condition).data, length=settle_steps)[1]

    return settle_taxels


def reset_fn(mj_model, settle_steps: int = SETTLE_STEPS, solver_loop: str = "auto"):
    """reset(params, condition [10]) -> SimState after the settle (see the module docstring)."""
    lay = _layout(mj_model)
    start, physics = _settle_parts(mj_model, solver_loop)

    def reset(params, condition):
        data = jax.lax.fori_loop(0, settle_steps * SUBSTEPS, lambda _, d: physics(params, d),
                                 start(params, condition).data)
        # Torque control from rest, the cylinder at angle 0. The taxels the environment
        # reads next (and the contacts they come from) are the settle's last step's:
        # zeroing velocities and turning the axisymmetric cylinder move no geometry.
        data = data.replace(qpos=data.qpos.at[lay["hinge_q"]].set(0.0), qvel=jnp.zeros_like(data.qvel))
        return sim.SimState(data=data)

    return reset


def state_fn(mj_model):
    """x [14] = [q (6 controlled), qdot (6), cylinder angle, cylinder angular velocity]."""
    lay = _layout(mj_model)

    def state(params, s):
        d = s.data
        return jnp.concatenate([d.qpos[lay["q_ctrl"]], d.qvel[lay["v_ctrl"]],
                                d.qpos[lay["hinge_q"]][None], d.qvel[lay["hinge_v"]][None]])

    return state


def observe_fn(mj_model):
    """o [60] = [q (6), qdot (6), thumb taxels (23), index taxels (23), cylinder (x, y)]."""
    lay = _layout(mj_model)
    n = 2 * tactile.TAXELS_PER_TIP  # TIP_GEOMS starts with thumb, index

    def observe(params, s):
        d = s.data
        position = jnp.asarray(lay["rotation"]).T @ (d.mocap_pos[0] - jnp.asarray(lay["origin"]))
        return jnp.concatenate([d.qpos[lay["q_ctrl"]], d.qvel[lay["v_ctrl"]], s.readings[:n], position[:2]])

    return observe


def action_to_ctrl(params, s, u):
    """The 6 torques into their actuators; the held ones are overwritten by the servo."""
    return jnp.zeros((len(hand.HAND_JOINTS),), u.dtype).at[CONTROLLED_INDEX].set(u)


def make_env(settle_steps: int = SETTLE_STEPS, solver_loop: str = "auto"):
    mj_model, mjx_model = _model()
    held = np.ones(16, bool)
    held[CONTROLLED_INDEX] = False
    return sim.make_environment(mj_model, mjx_model, reset=reset_fn(mj_model, settle_steps, solver_loop),
                                state=state_fn(mj_model), observe=observe_fn(mj_model), substeps=SUBSTEPS,
                                action_to_ctrl=action_to_ctrl, dU=len(CONTROLLED),
                                pre_substep=hand.hold_servo(mj_model, held, SETTLE_TARGET), sense=hand.read_taxels,
                                solver_loop=solver_loop, obs_groups=hand.taxel_obs_groups(OBS_TAXELS.start, 2))


def angle_cost(theta):
    """min over theta* = +-pi of sqrt(0.01 + (theta - theta*)^2)."""
    return jnp.minimum(*(jnp.sqrt(ANGLE_SMOOTHING + (theta - target) ** 2) for target in TARGETS))


def cost(x, u):
    return 0.5 * jnp.sum(u ** 2) + angle_cost(x[ANGLE])


def angle_error(theta: np.ndarray) -> np.ndarray:
    """|theta - nearer of +-pi| in rad."""
    theta = np.asarray(theta, np.float64)
    return np.minimum(np.abs(theta - np.pi), np.abs(theta + np.pi))


def _initial_angles(rng, n: int) -> np.ndarray:
    """[n, USED_FINGERS] initial angles of thumb and index ~ N(mean, INITIAL_VARIANCE I) from
    ``rng`` (a Generator, ``StratifiedDraws`` or the thesis' legacy ``RandomState``), clipped
    inside the ranges."""
    ranges = joint_ranges()[:USED_FINGERS]
    angles = INITIAL_MEAN + np.sqrt(INITIAL_VARIANCE) * rng.standard_normal((n, USED_FINGERS))
    return np.clip(angles, ranges[:, 0] + LIMIT_MARGIN, ranges[:, 1] - LIMIT_MARGIN)


def sample_conditions(rng: np.random.Generator, n: int, placement=TRAIN_RANGE) -> np.ndarray:
    """[n, 10]: thumb and index angles ~ N(mean, 0.01 I) clipped inside the ranges, then the
    cylinder's (x, y) ~ U(placement)."""
    angles = _initial_angles(rng, n)
    (x0, x1), (y0, y1) = placement
    position = np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)], axis=-1)
    return np.concatenate([angles, position], axis=-1).astype(np.float32)


def thesis_conditions(n: int) -> np.ndarray:
    """[n, 10]: the thesis code's own training conditions (facts sheet §4): the joint angles
    from numpy's legacy ``RandomState(0)``, one 4-vector per used finger (thumb, index),
    condition by condition, clipped as ours; the placements from ``RandomState(1)``,
    (x, y, z) condition by condition in the training range (z's range is the single value
    -0.1, but its draw still advances the stream). n = 4 gives the facts sheet's c0-c3,
    whose y (-0.0024, -0.0483, -0.0324, -0.0265; y decides which tips touch) all lie inside
    the policy-only range and span most of it, where four independent draws from the wider
    training range need not (seed 2's y lie within -0.025-0.009)."""
    angles = _initial_angles(np.random.RandomState(0), n)
    (x0, x1), (y0, y1) = TRAIN_RANGE
    unit = np.random.RandomState(1).random_sample((n, 3))  # x, y, z per condition
    position = np.stack([x0 + (x1 - x0) * unit[:, 0], y0 + (y1 - y0) * unit[:, 1]], axis=-1)
    return np.concatenate([angles, position], axis=-1).astype(np.float32)


def sample_policy_conditions(rng: np.random.Generator, n: int) -> np.ndarray:
    return sample_conditions(rng, n, POLICY_RANGE)


def metrics(X: np.ndarray, U: np.ndarray) -> dict:
    """Final absolute angle error to the nearer of +-180 deg (thesis Fig. 13; unwrapped
    theta, as the cost) and how far the cylinder turned, in degrees."""
    theta = np.asarray(X[:, -1, ANGLE])
    error = np.degrees(angle_error(theta))
    return {"final_angle_error_deg": error, "final_abs_angle_deg": np.degrees(np.abs(theta)),
            # 1 where the final error is within SUCCESS_DEG: its mean is the success rate.
            "success": (error <= SUCCESS_DEG).astype(np.float64)}


def press_controllers(config, env, conditions):
    """u = KP (q_settle - q) - KD qdot on the 6 controlled joints, zero on the cylinder."""
    from gpsjax.iteration.gps import init_controllers

    K = np.zeros((len(CONTROLLED), env.dX))
    K[:, :6] = -KP * np.eye(6)
    K[:, 6:12] = -KD * np.eye(6)
    k = KP * SETTLE_TARGET[CONTROLLED_INDEX]
    return init_controllers(config, env.dX, env.dU, jnp.asarray(K, jnp.float32), jnp.asarray(k, jnp.float32))


def render_target(mj_model, qpos: np.ndarray):
    """The ghost: the cylinder's stripe turned to the nearer target (+-180 deg, the same
    place on the cylinder), the hand where it is."""
    hinge = int(mj_model.joint("cylinder_hinge").qposadr[0])
    goal = np.array(qpos, np.float64)
    goal[hinge] = np.pi if goal[hinge] >= 0 else -np.pi
    return goal, ("cylinder_stripe",)


TASK = Task(
    name="cylinder",
    description="rolling a fixed cylinder by 180 deg (thesis 4.3)",
    make_env=make_env,
    cost=cost,
    sample_conditions=sample_conditions,
    # The thesis drew the policy's unseen conditions from a narrower placement range than
    # the training ones: unseen, validation and fresh conditions use it.
    sample_unseen_conditions=sample_policy_conditions,
    thesis_conditions=thesis_conditions,
    # Jitter (GPSConfig.condition_jitter, in metres) moves the placement only: the joints'
    # initial angles are a condition's identity for its local controller.
    condition_jitter_scale=(0.0,) * USED_FINGERS + (1.0, 1.0),
    # Input noise (GPSConfig.policy_input_noise, in metres) on the cylinder's position only:
    # the local controllers hold over a few mm of placement (sensitivity.py), so their
    # actions are the right labels there; noise on joints or taxels has no such evidence.
    policy_input_noise_scale=(0.0,) * OBS_POSITION.start + (1.0, 1.0),
    # The policy's history keeps joints and taxels, not the placement (constant in a rollout).
    history_entries=(0, OBS_POSITION.start),
    # The diagnostic ceiling (policy_state_input): the angle and angular velocity the
    # controllers act on and no taxel can tell on an axisymmetric cylinder.
    privileged_state=(ANGLE, ANGLE + 1),
    metrics=metrics,
    headline="final_angle_error_deg",
    defaults=dict(iterations=50, T=100, conditions=16, samples=30, algorithm="badmm",
                  dynamics_clusters=8, dynamics_buffer=150, policy_clusters=4, policy_buffer=150,
                  init_var=1e-3, nu_min=5e-3, obs_scale="group",
                  policy_time_input=True, policy_history=3, memory_states=4,
                  # finger's S-step regularisers, as the cuboid's (the module docstring).
                  entropy_bonus=5e-3, policy_steps=1000, policy_weight_decay=0.1,
                  # The thesis' one eta per dual-search pass: every cylinder result in
                  # docs/results.md used it; eight at once is measured on finger only.
                  eta_candidates=1),
    starts={"press": press_controllers},
    render=RenderView(hand.scene_path("cylinder"), target=render_target, taxels=True),
    # 2-core CPU with other jobs loading it (load ~7): first iteration 212 s (T = 20), later 13 s
    cpu_compile_seconds=210.0,
)
