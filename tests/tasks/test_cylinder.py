"""The cylinder-rolling task (thesis 4.3): its reset, servo, state and observation against
an independent MuJoCo C implementation, its cost against the closed form, its conditions,
and the task end to end through scripts/train.py (dO = 60 != dX = 14).

One compiled MJX program serves the reset tests (module fixture ``rollout``, three rows of
T = 3 control steps after the settle); the end-to-end runs share one compiled GPS
iteration among themselves.
"""

import json
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sim_fixtures as sf
from runs import optimised_env, straight_and_resumed_driver
from gpsjax.allegro import hand, tactile
from tasks import cylinder

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow

T = 3
QPOS_TOL = 2e-5  # rad (as tests/mjx/test_sim.py: float32 MJX vs float64 C); the settle measured 2e-6
QVEL_TOL = 2e-3  # rad/s
# The thesis code's first training condition (facts sheet §4): thumb, index angles, (x, y).
C0 = np.array([0.1764, 1.34, -0.2021, 1.1241, 0.1868, 0.2023, 0.795, 0.5849, 0.0992, -0.0024])
# Another placement, far along the fingers, where only the index can reach the cylinder.
FAR = np.concatenate([cylinder.INITIAL_MEAN, [0.1, -0.045]])
INDEX_TORQUE = np.array([0.0, 0.0, 0.0, 0.1, 0.1, 0.1])  # index flexes: rolls the cylinder


def _controls():
    us = np.zeros((3, T, 6))
    us[1] = INDEX_TORQUE
    us[2] = np.random.default_rng(0).normal(0.0, 0.05, (T, 6))
    return us


@pytest.fixture(scope="module")
def rollout():
    env = cylinder.make_env()
    mj_model, mjx_model = cylinder._model()
    conds = np.stack([C0, C0, FAR]).astype(np.float32)
    us = _controls().astype(np.float32)
    out = sf.open_loop_records(env, mjx_model, conds, us)
    return env, mj_model, conds, us, out


# --------------------------------------------------------------------------- C reference
def _joint_addresses(mj_model, names):
    q = np.array([mj_model.joint(n).qposadr[0] for n in names])
    v = np.array([mj_model.joint(n).dofadr[0] for n in names])
    return q, v


def _servo(mj_model, d, target):
    """The thesis' weak position servo, written out: clip(5 (q* - q) - 0.05 qdot, +-0.05)."""
    q, v = _joint_addresses(mj_model, hand.HAND_JOINTS)
    return np.clip(5.0 * (target - d.qpos[q]) - 0.05 * d.qvel[v], -0.05, 0.05)


def c_reference(mj_model, cond, us):
    """The thesis reset and rollout in MuJoCo C, from the task's description rather than its
    code: thumb and index angles by joint name, the cylinder centre at object (x, y, 0.025);
    30 x 10 ms of every joint servoed to the thesis' targets; cylinder angle and all
    velocities zeroed; then the 6 torques, the rest servoed to 0."""
    d = mujoco.MjData(mj_model)
    used = [f"{f}_{r}" for f in ("thumb", "index") for r in hand.ROLES]
    d.qpos[_joint_addresses(mj_model, used)[0]] = cond[:8]
    d.mocap_pos[0] = hand.object_to_world(mj_model, [cond[8], cond[9], 0.025])[0]
    mujoco.mj_forward(mj_model, d)
    target = np.zeros(16)
    target[:8] = [0.0, 1.3, 0.35, 1.0, 0.0, 0.7, 0.9, 0.8]
    tips = tactile.tip_geom_ids(mj_model, hand.TIP_GEOMS)
    settle_taxels = []
    for step in range(30 * 10):
        d.ctrl[:] = _servo(mj_model, d, target)
        mujoco.mj_step(mj_model, d)
        if step % 10 == 9:
            settle_taxels.append(tactile.taxel_readings_numpy(mj_model, d, tips))
    out = dict(taxels0=tactile.taxel_readings_numpy(mj_model, d, tips), settle_taxels=np.array(settle_taxels),
               contacts0={frozenset((mj_model.geom(c.geom[0]).name, mj_model.geom(c.geom[1]).name))
                          for c in d.contact[:d.ncon]})
    d.qpos[mj_model.joint("cylinder_hinge").qposadr[0]] = 0.0
    d.qvel[:] = 0.0
    out["qpos0"] = d.qpos.copy()
    controlled = [hand.HAND_JOINTS.index(n) for n in ("thumb_proximal", "thumb_middle", "thumb_distal",
                                                     "index_proximal", "index_middle", "index_distal")]
    held = np.ones(16, bool)
    held[controlled] = False
    qpos, qvel, taxels = [], [], []
    for u in us:
        for _ in range(10):
            ctrl = _servo(mj_model, d, target * held)
            ctrl[controlled] = np.clip(u, -0.7, 0.7)
            d.ctrl[:] = ctrl
            mujoco.mj_step(mj_model, d)
        qpos.append(d.qpos.copy())
        qvel.append(d.qvel.copy())
        taxels.append(tactile.taxel_readings_numpy(mj_model, d, tips))
    out.update(qpos=np.array(qpos), qvel=np.array(qvel), taxels=np.array(taxels))
    return out


@pytest.fixture(scope="module")
def references(rollout):
    _, mj_model, conds, us, _ = rollout
    return [c_reference(mj_model, conds[b].astype(np.float64), us[b]) for b in range(len(conds))]


# --------------------------------------------------------------------------- reset
def test_reset_and_rollout_match_mujoco_c(rollout, references):
    _, _, conds, _, out = rollout
    for b, ref in enumerate(references):
        np.testing.assert_allclose(out["reset"]["qpos"][b], ref["qpos0"], atol=QPOS_TOL)
        assert (out["reset"]["qvel"][b] == 0).all()  # torque control starts from rest
        np.testing.assert_allclose(out["reset"]["taxels"][b], ref["taxels0"], atol=1e-3, rtol=1e-2)
        dq = np.abs(out["qpos"][b] - ref["qpos"]).max()
        dv = np.abs(out["qvel"][b] - ref["qvel"]).max()
        print(f"row {b}: after the settle |qpos err| {np.abs(out['reset']['qpos'][b] - ref['qpos0']).max():.1e}; "
              f"over {T} steps |qpos err| {dq:.1e}, |qvel err| {dv:.1e}")
        assert dq < QPOS_TOL and dv < QVEL_TOL
        np.testing.assert_allclose(out["taxels"][b], ref["taxels"], atol=1e-3, rtol=1e-2)


def test_settle_puts_both_tips_on_the_cylinder(rollout, references):
    """On c0 both fingertips press on the cylinder after the settle (their taxels read > 0,
    and MuJoCo C lists both tip-cylinder contacts); on the far placement only the index can."""
    env, _, _, _, out = rollout
    o0 = out["reset"]["o"]
    thumb, index = o0[:, 12:35].sum(-1), o0[:, 35:58].sum(-1)
    assert thumb[0] > 0.1 and index[0] > 0.1  # newtons, summed over the 23 taxels
    # The policy's scale groups (obs_scale="group") are exactly these two tips' readings,
    # which the MJX taxels (checked against C above) fill in tip order.
    assert env.obs_groups == ((12, 35), (35, 58))
    np.testing.assert_array_equal(o0[:, 12:58], out["reset"]["taxels"][:, :46])
    assert {frozenset(("thumb_tip", "cylinder")), frozenset(("index_tip", "cylinder"))} <= references[0]["contacts0"]
    assert index[2] > 0.1 and thumb[2] == 0
    assert (out["taxels"][0, :, :46].reshape(T, 2, 23).sum(-1) > 0).all()  # still touching at rest


def test_zero_torque_keeps_the_angle_and_index_torque_turns_it(rollout):
    _, _, _, _, out = rollout
    theta = out["x"][:, :, cylinder.ANGLE]
    assert (out["reset"]["x"][:, cylinder.ANGLE] == 0).all()
    still, turned = np.abs(theta[0]).max(), np.abs(theta[1, -1])
    print(f"cylinder angle after {T} steps: zero torque {still:.1e} rad, index torque {turned:.1e} rad")
    assert still < 2e-3 and turned > 10 * still and turned > 0.01


def test_held_joints_stay_at_their_servo_targets(rollout):
    """Twists, middle and small finger are held at 0 by the servo, whatever the torques on
    the 6 controlled joints; those receive exactly the (clipped) actions."""
    env, mj_model, _, us, out = rollout
    held = np.ones(16, bool)
    held[cylinder.CONTROLLED_INDEX] = False
    q = out["qpos"][..., hand.hand_qpos_index(mj_model)]
    assert np.abs(q[..., held]).max() < 0.02
    np.testing.assert_allclose(out["ctrl"][..., cylinder.CONTROLLED_INDEX], np.clip(us, -0.7, 0.7), atol=1e-7)
    assert np.abs(out["ctrl"][..., held]).max() <= 0.05 + 1e-7


def test_state_and_observation_layout(rollout, references):
    """x = [6 angles, 6 velocities, cylinder angle, its velocity] by joint name; o = [the 12
    joint values, thumb and index taxels (as MuJoCo C reads them), the condition's (x, y)]:
    nothing in o is the cylinder angle."""
    env, mj_model, conds, _, out = rollout
    assert (env.dX, env.dU, env.dO) == (14, 6, 60)
    q, v = _joint_addresses(mj_model, cylinder.CONTROLLED + ("cylinder_hinge",))
    for key in ("qpos", "qvel", "x", "o", "taxels"):
        out[key] = np.concatenate([out["reset"][key][:, None], out[key]], axis=1)
    x, o = out["x"], out["o"]
    np.testing.assert_array_equal(x[..., :6], out["qpos"][..., q[:6]])
    np.testing.assert_array_equal(x[..., 6:12], out["qvel"][..., v[:6]])
    np.testing.assert_array_equal(x[..., 12], out["qpos"][..., q[6]])
    np.testing.assert_array_equal(x[..., 13], out["qvel"][..., v[6]])
    np.testing.assert_array_equal(o[..., :12], x[..., :12])
    for b, ref in enumerate(references):
        ref_taxels = np.concatenate([ref["taxels0"][None], ref["taxels"]])[:, :46]
        np.testing.assert_allclose(o[b, :, 12:58], ref_taxels, atol=1e-3, rtol=1e-2)
        np.testing.assert_allclose(o[b, :, 58:60], np.broadcast_to(conds[b, 8:10], (T + 1, 2)), atol=1e-6)


# --------------------------------------------------------------------------- cost, conditions
def test_cost_is_the_closed_form():
    rng = np.random.default_rng(0)
    theta = np.concatenate([[0.0, np.pi, -np.pi, 1e-3, -1e-3, 2 * np.pi, -4.0], rng.uniform(-7, 7, 50)])
    u = rng.normal(0.0, 0.3, (theta.size, 6))
    x = np.zeros((theta.size, 14))
    x[:, 12] = theta
    x[:, :12] = rng.normal(size=(theta.size, 12))  # joint values do not enter the cost
    expect = 0.5 * (u ** 2).sum(-1) + np.minimum(np.sqrt(0.01 + (theta - np.pi) ** 2),
                                                 np.sqrt(0.01 + (theta + np.pi) ** 2))
    got = np.asarray(jax.vmap(cylinder.cost)(jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32)))
    np.testing.assert_allclose(got, expect, rtol=1e-5, atol=1e-6)
    # Smooth and well curved at the targets: gradient 0, second derivative 1/0.1 = 10.
    d2 = jax.grad(jax.grad(cylinder.angle_cost))
    assert float(jax.grad(cylinder.angle_cost)(jnp.float32(np.pi))) == pytest.approx(0.0, abs=1e-5)
    assert float(d2(jnp.float32(np.pi))) == pytest.approx(10.0, rel=1e-3)
    assert float(d2(jnp.float32(-np.pi))) == pytest.approx(10.0, rel=1e-3)


def test_metric_is_the_final_error_to_the_nearer_target():
    theta = np.array([0.0, np.pi, -np.pi, 3.0, -3.5, 2 * np.pi, 0.5])
    X = np.zeros((theta.size, 5, 14))
    X[:, -1, 12] = theta
    X[:, 0, 12] = 1.0  # only the final step counts
    m = cylinder.metrics(X, np.zeros((theta.size, 5, 6)))
    np.testing.assert_allclose(m["final_angle_error_deg"],
                               [180.0, 0.0, 0.0, np.degrees(np.pi - 3.0), np.degrees(3.5 - np.pi), 180.0,
                                np.degrees(np.pi - 0.5)], atol=1e-9)
    np.testing.assert_allclose(m["final_abs_angle_deg"], np.degrees(np.abs(theta)))


def test_conditions_follow_the_thesis_distributions():
    task = cylinder.TASK
    train = task.training_conditions(0, 4000)
    unseen = [task.test_conditions(0, 4000), task.validation_conditions(0, 4000), task.fresh_conditions(0, 4000)]
    ranges = cylinder.joint_ranges()[:8]
    for c in [train] + unseen:
        assert c.shape == (4000, 10) and c.dtype == np.float32
        assert (c[:, :8] >= ranges[:, 0] + 0.0099).all() and (c[:, :8] <= ranges[:, 1] - 0.0099).all()
        # angles ~ N(mean, 0.01 I) where the ranges leave them alone (index finger)
        np.testing.assert_allclose(c[:, 4:8].mean(0), [0.0, 0.3, 0.7, 0.6], atol=0.01)
        np.testing.assert_allclose(c[:, 4:8].std(0), 0.1, rtol=0.05)
    (x0, x1), (y0, y1) = (0.095, 0.105), (-0.06, 0.02)
    assert train[:, 8].min() >= x0 and train[:, 8].max() <= x1 and train[:, 9].min() >= y0 and train[:, 9].max() <= y1
    assert train[:, 9].min() < -0.055 and train[:, 9].max() > 0.015  # the whole training range
    for c in unseen:  # the thesis code's narrower policy-only range
        assert c[:, 8].min() >= 0.097 and c[:, 8].max() <= 0.103 and c[:, 9].min() >= -0.05 and c[:, 9].max() <= 0.0
    rows = [{r.tobytes() for r in c} for c in [train] + unseen]  # four disjoint streams
    assert sum(map(len, rows)) == len(set().union(*rows)) == 4 * 4000


# --------------------------------------------------------------------------- render
def test_render_shows_the_stripe_and_its_target_ghost():
    """render.py's view of the cylinder scene: the red stripe turns with the cylinder, and the
    task's ghost is a green stripe half a turn away (where the stripe should end)."""
    from scripts import render

    if render._probe(os.environ.get("MUJOCO_GL", "").strip().lower() or "egl") is not None:
        pytest.skip("no offscreen OpenGL here")
    render.select_gl_backend()
    mj_model = render.lit_model(hand.scene_path("cylinder"))
    hinge = mj_model.joint("cylinder_hinge").qposadr[0]
    qpos = np.tile(mj_model.qpos0, (2, 1))
    qpos[1, hinge] = np.pi  # at the target: stripe and ghost coincide
    mocap = np.tile(mj_model.body_pos[mj_model.body("cylinder_base").id], (2, 1, 1))
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (2, 1, 1))

    def frames(target):
        return [np.asarray(f, int) for f in render.render_frames(mj_model, qpos, mocap, quat, width=160, height=120,
                                                                  progress=False, target=target)]

    plain, ghost = frames(None), frames(cylinder.TASK.render.target)
    red = [(f[..., 0] > f[..., 1] + 80) & (f[..., 0] > f[..., 2] + 80) for f in plain]
    greener = [(g - f)[..., 1] - np.maximum((g - f)[..., 0], (g - f)[..., 2]) > 20 for f, g in zip(plain, ghost)]
    assert red[0].sum() > 20 and (red[0] != red[1]).sum() > 20  # the stripe turns with the cylinder
    assert greener[0].sum() > 20 and greener[1].sum() > 20  # the ghost stripe is drawn
    # At angle 0 the ghost is half a turn from the stripe; at the target it lies on it.
    print("ghost pixels on the stripe: at 0", (greener[0] & red[0]).sum(), "at pi", (greener[1] & red[1]).sum())
    assert (greener[1] & red[1]).sum() > 2 * (greener[0] & red[0]).sum() + 10


def test_render_draws_the_taxel_readings_on_the_fingertips():
    """render.py's taxel dots: one per taxel that reads >= TAXEL_MIN_N, on the surface of its
    own fingertip (distance from the tip centre 1.05 radius, checked per tip from MuJoCo's
    geom poses), and drawn (the frame changes there, in warm colours)."""
    from scripts import render

    if render._probe(os.environ.get("MUJOCO_GL", "").strip().lower() or "egl") is not None:
        pytest.skip("no offscreen OpenGL here")
    render.select_gl_backend()
    mj_model = render.lit_model(hand.scene_path("cylinder"))
    tips = [name for name in hand.TIP_GEOMS if mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, name) >= 0]
    readings = np.zeros((len(tips), tactile.TAXELS_PER_TIP))
    readings[0] = np.linspace(0.0, 2.0, tactile.TAXELS_PER_TIP)  # thumb: the first reads 0, the rest > 0
    readings[1, :5] = [5e-4, 0.2, 0.5, np.nan, 1.0]  # index: below the threshold, and a NaN, are not drawn
    data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, data)
    positions, radii, rgba = render.taxel_markers(mj_model, data, readings.ravel())
    assert len(positions) == (tactile.TAXELS_PER_TIP - 1) + 3 and len(radii) == len(rgba) == len(positions)
    for tip, rows in ((tips[0], slice(0, 22)), (tips[1], slice(22, 25))):
        geom = mj_model.geom(tip).id
        distance = np.linalg.norm(positions[rows] - data.geom_xpos[geom], axis=-1)
        np.testing.assert_allclose(distance, 1.05 * mj_model.geom_size[geom][0], rtol=1e-6)
    assert rgba[21, 1] < rgba[0, 1]  # stronger readings are redder

    qpos = mj_model.qpos0[None]
    mocap = mj_model.body_pos[mj_model.body("cylinder_base").id][None, None]
    quat = np.array([[[1.0, 0.0, 0.0, 0.0]]])
    full = np.full((1, readings.size), 2.0)
    plain, dotted = (np.asarray(next(render.render_frames(mj_model, qpos, mocap, quat, width=160, height=120,
                                                           progress=False, taxels=t)), int) for t in (None, full))
    changed = np.abs(dotted - plain).sum(-1) > 60
    assert changed.sum() > 20
    assert (dotted[changed, 0] > dotted[changed, 2] + 60).mean() > 0.6  # red / yellow (some specular white)


# --------------------------------------------------------------------------- end to end
# scripts/train.py three times in one child process (so one compile serves all three, as
# in test_finger): a straight run, and a run stopped after 2 iterations then resumed. The
# child takes conftest's XLA_FLAGS with the backend optimisations back on (runs.optimised_env).
E2E_ITERATIONS = 4
# 10 samples (not finger's 4): with 4 the local cost rose 1 % over 4 iterations at T = 20.
# The policy sees o alone (the thesis' input): the defaults' time step, history and memory
# are tested in tests/iteration/test_policy_inputs.py, and leaving them out keeps this compile (the
# suite's slowest) to the plain observation whose layout the tests below check entry by entry.
PLAIN_INPUT = ["--set", "policy_time_input=false", "--set", "policy_history=0", "--set", "memory_states=0"]
TINY = PLAIN_INPUT + ["--horizon", "20", "--samples", "10", "--conditions", "2", "--test-conditions", "2",
        "--validation-conditions", "2", "--set", "policy_hidden=16", "--set", "policy_steps=20",
        "--set", "policy_batch=16", "--set", "dynamics_buffer=20", "--set", "policy_buffer=20",
        "--set", "dynamics_clusters=2", "--set", "policy_clusters=2", "--set", "em_iterations=2", "--no-progress"]
# What the training child does after its three runs (tests/runs.py's driver before it).
AFTER_TRAINING = """
# The straight run's checkpoint evaluated as train.py does (noise-free, unseen and
# validation conditions in one batch, by the training loop's own program), and the
# policy's mean of each recorded observation.
import jax, jax.numpy as jnp, numpy as np, tasks
from gpsjax.run import experiment, run_config
from gpsjax.iteration.gps import evaluate, gps_iteration_evaluating
from gpsjax.iteration.phases import policy_network
run = experiment.load_run(root + "/straight", tasks.get)
state = run.state
tests = np.concatenate([run.test_conditions, run.validation_conditions])
trained_programs = gps_iteration_evaluating._cache_size()
problem, starts = experiment.loop_inputs(run)
_, _, result = gps_iteration_evaluating(problem, state, jax.random.PRNGKey(0), starts)
network = policy_network(state.config, run.problem.env)
mean = jax.jit(jax.vmap(jax.vmap(lambda o: network.mean(state.policy, o))))
out = dict(train_conditions=np.asarray(run.problem.conditions), test_conditions=tests,
           K=np.asarray(state.controllers.K), k=np.asarray(state.controllers.k),
           kernels=np.array([leaf.shape for path, leaf in jax.tree_util.tree_leaves_with_path(state.policy.params)
                             if "kernel" in jax.tree_util.keystr(path)]))
for part in ("local", "policy_train", "policy_test"):
    for key in ("X", "U", "O"):
        out[part + "_" + key] = np.asarray(getattr(result[part], key)[:, 0])
    out[part + "_mean"] = np.asarray(mean(jnp.asarray(out[part + "_O"])))
np.savez(root + "/evaluation.npz", **out)
# The touch plot of the straight run, its trace kept for the test.
from scripts import plot_touch
traced = {}
trace = plot_touch.touch_trace
plot_touch.touch_trace = lambda run, condition, program: traced.setdefault(
    "trace", (condition, trace(run, condition, program)))[1]
assert plot_touch.main([root + "/straight", "--seed", "0"]) == 0
condition, trace = traced["trace"]
# The loaded checkpoint and the touch plot ran the training's program: nothing compiled again.
np.savez(root + "/touch.npz", condition=condition, evaluate_programs=evaluate._cache_size(),
         new_programs=gps_iteration_evaluating._cache_size() - trained_programs, **trace)
"""


@pytest.fixture(scope="module")
def cylinder_runs(tmp_path_factory):
    import subprocess
    import sys

    root = str(tmp_path_factory.mktemp("cylinder"))
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = optimised_env(JAX_PLATFORMS="cpu", GPSJAX_COMPILE_CACHE="")  # ten iterations: runs.optimised_env
    driver = straight_and_resumed_driver(repo, "cylinder", resume_after=2) + AFTER_TRAINING
    result = subprocess.run([sys.executable, "-c", driver, root, json.dumps(TINY),
                             str(E2E_ITERATIONS)], env=env, cwd=repo, capture_output=True, text=True, timeout=1200)
    assert result.returncode == 0, result.stderr[-3000:]
    return root + "/straight", root + "/resumed", result.stdout


def test_cylinder_run_writes_its_files_and_cost_falls(cylinder_runs):
    from gpsjax.run import checkpoint
    from runs import metric_rows

    straight, _, stdout = cylinder_runs
    assert sorted(os.listdir(straight)) == ["best", "best.json", "checkpoints", "learning_curve.png", "metrics.jsonl",
                                            "run.json", "touch.png"]  # touch.png: plot_touch.py, run by the driver
    record = json.load(open(os.path.join(straight, "run.json")))
    assert record["task"] == "cylinder" and record["config"]["T"] == 20 and record["start"] == "task"
    assert record["config"]["init_var"] == pytest.approx(1e-3) and record["config"]["nu_min"] == pytest.approx(5e-3)
    rows = metric_rows(straight)
    assert [r["iteration"] for r in rows] == list(range(E2E_ITERATIONS))
    for key in ("local", "policy_train", "policy_test", "policy_validation"):
        # (above 180 deg where a rollout spun the cylinder past a whole turn: theta is unwrapped)
        assert all(np.isfinite(r[f"{key}_final_angle_error_deg"]) and r[f"{key}_final_angle_error_deg"] >= 0
                   for r in rows), key
    # Cost falls: the samples of the last iteration (drawn from controllers three updates
    # on) cost less than the first iteration's (the zero-gain start). Not the noise-free
    # local cost: rows[0] holds it after the first C-step already, and with this tiny,
    # barely fitted policy BADMM's pull moves it by less than its noise (60.8 -> 60.2 with
    # per-entry input scaling, 60.8 -> 61.0 with per-tip, CPU), while the samples fell in
    # both conditions (61.97 -> 60.94 and 62.36 -> 61.61).
    first, last = np.asarray(rows[0]["sample_cost"]), np.asarray(rows[-1]["sample_cost"])
    assert np.all(last < first), (first, last)
    assert all(r["invalid_samples"] == 0 and r["trajopt_fallbacks"] == 0 for r in rows)
    assert all(np.isfinite(r["local_cost"]) and np.isfinite(r["policy_loss"]) for r in rows)
    assert checkpoint.latest_step(os.path.join(straight, "checkpoints")) == E2E_ITERATIONS
    assert "final_angle_error_deg" in stdout and "global policy, unseen" in stdout


def test_cylinder_resume_matches_uninterrupted_run(cylinder_runs):
    from runs import metric_rows

    straight, resumed, _ = cylinder_runs
    a, b = metric_rows(straight), metric_rows(resumed)
    assert len(a) == len(b) == E2E_ITERATIONS
    for row_a, row_b in zip(a, b):
        for key in row_a:
            np.testing.assert_allclose(row_a[key], row_b[key], rtol=1e-5, atol=1e-6, err_msg=key)


def test_policy_sees_the_observation_and_controllers_the_state(cylinder_runs):
    """dO = 60 != dX = 14 end to end: the trained policy takes 60 inputs and the local
    controllers act on 14; in the evaluation of the checkpoint (noise-free rollouts) each
    policy action is the policy's mean of that step's observation o, whose layout is the
    task's ([x[:12], taxels, the condition's (x, y)]: never the cylinder angle), and each
    local action is K x + k of that step's state. The S-step and the policy linearisation
    cannot have fed the policy x instead: a [.., 14] input to its 60-input first layer
    would not have traced."""
    straight, _, _ = cylinder_runs
    e = dict(np.load(os.path.join(os.path.dirname(straight), "evaluation.npz")))
    assert tuple(e["kernels"][0]) == (60, 16) and e["kernels"][-1][-1] == 6
    assert e["K"].shape == (2, 20, 6, 14)
    for part, conds in (("policy_train", e["train_conditions"]), ("policy_test", e["test_conditions"])):
        X, U, O = e[part + "_X"], e[part + "_U"], e[part + "_O"]
        assert O.shape[-1] == 60 and X.shape[-1] == 14
        np.testing.assert_array_equal(O[..., :12], X[..., :12])
        np.testing.assert_allclose(O[..., 58:], np.broadcast_to(conds[:, None, 8:], O[..., 58:].shape), atol=1e-6)
        np.testing.assert_allclose(U, np.clip(e[part + "_mean"], -0.7, 0.7), rtol=1e-5, atol=1e-6)
    X, U = e["local_X"], e["local_U"]
    np.testing.assert_allclose(U, np.clip(np.einsum("ntux,ntx->ntu", e["K"], X) + e["k"], -0.7, 0.7),
                               rtol=1e-4, atol=1e-5)
    # Not trivially zero: the evaluated policy acts and the taxels of the seen rollouts read.
    assert np.abs(e["policy_train_U"]).max() > 1e-3 and e["policy_train_O"][..., 12:58].max() > 0


def test_touch_plot_reads_the_settle_as_mujoco_c(cylinder_runs):
    """scripts/plot_touch.py on the straight run: the summed thumb and index taxels after each
    settle step equal MuJoCo C's settle of the same condition; the rollout's first row (the
    reset state) reads the settle's last step; the PNG and the per-tip summary appear."""
    straight, _, stdout = cylinder_runs
    trace = dict(np.load(os.path.join(os.path.dirname(straight), "touch.npz")))
    mj_model, _ = cylinder._model()
    reference = c_reference(mj_model, trace["condition"].astype(np.float64), np.zeros((0, 6)))
    summed = reference["settle_taxels"][:, :46].reshape(-1, 2, 23).sum(-1)
    assert trace["settle"].shape == (cylinder.SETTLE_STEPS, 2) and trace["taxels"].shape == (20, 2)
    assert summed.max() > 0.1  # a tip reaches the cylinder during this settle
    # The same settle step brings each tip into contact; the impact's readings (float32
    # MJX against float64 C, the stiffest quantity of the settle) within 10 % (measured: 6.5 %
    # at most, 2 of 60), the settled ones within 2 % as the reset test's taxels.
    first = lambda readings: [int(np.argmax(column > 1e-3)) if (column > 1e-3).any() else -1
                              for column in readings.T]
    assert first(trace["settle"]) == first(summed)
    np.testing.assert_allclose(trace["settle"], summed, atol=1e-2, rtol=0.1)
    np.testing.assert_allclose(trace["settle"][-5:], summed[-5:], atol=1e-2, rtol=2e-2)
    np.testing.assert_allclose(trace["taxels"][0], trace["settle"][-1], rtol=1e-6)
    # Its rollout is a row of the evaluation batch of the program the training compiled
    # (gps_iteration_evaluating), not a program of its own, and no evaluate was compiled.
    assert int(trace["new_programs"]) == 0 and int(trace["evaluate_programs"]) == 0
    assert trace["angle"][0] == 0.0 and np.isfinite(trace["angle"]).all()
    assert os.path.getsize(os.path.join(straight, "touch.png")) > 10_000
    assert "thumb tip: in contact" in stdout and "index tip: in contact" in stdout


def test_touch_plot_refuses_other_tasks_and_keeps_an_existing_png(tmp_path, capsys):
    from scripts import plot_touch

    run = tmp_path / "run"
    run.mkdir()
    from gpsjax.iteration.config import GPSConfig

    # A well-formed record of another task: refused for its task before any rebuild.
    (run / "run.json").write_text(json.dumps({"task": "finger", "seed": 0, "config": GPSConfig().to_dict()}))
    with pytest.raises(SystemExit) as exit_info:
        plot_touch.main([str(run)])
    assert exit_info.value.code == 2 and "'finger' run; the touch plot is for cylinder runs" in capsys.readouterr().err
    (run / "touch.png").write_bytes(b"kept")
    with pytest.raises(SystemExit):
        plot_touch.main([str(run)])
    assert "already exists" in capsys.readouterr().err and (run / "touch.png").read_bytes() == b"kept"


def test_default_start_is_the_thesis_zero_start_and_press_is_named(tmp_path):
    """No task start: the thesis' K = 0, k = 0, Sigma = init_var I; --start press is the PD
    law toward the settle targets on the 6 controlled joints, nothing on the cylinder."""
    import tasks
    from gpsjax.run import experiment

    sizes = dict(T=4, samples=2, conditions=2, policy_hidden=(8,), dynamics_buffer=4, policy_buffer=4,
                 dynamics_clusters=2, policy_clusters=2, iterations=1, memory_states=0)
    task = tasks.get("cylinder")
    assert task.initial_controllers is None and set(task.starts) == {"press"}
    zero = experiment.build_run(str(tmp_path / "z"), task, 0, dict(sizes), 2, 0)
    c = jax.device_get(zero.state.controllers)
    assert np.all(c.K == 0) and np.all(c.k == 0) and c.K.shape == (2, 4, 6, 14)
    np.testing.assert_allclose(c.cov, np.broadcast_to(1e-3 * np.eye(6), c.cov.shape), rtol=1e-6)
    press = jax.device_get(experiment.build_run(str(tmp_path / "p"), task, 0, dict(sizes), 2, 0,
                                                start="press").state.controllers)
    np.testing.assert_allclose(press.K[0, 0, :, :6], -cylinder.KP * np.eye(6))
    np.testing.assert_allclose(press.K[0, 0, :, 6:12], -cylinder.KD * np.eye(6))
    assert np.all(press.K[..., 12:] == 0)
    np.testing.assert_allclose(press.k[0, 0], cylinder.KP * np.array([1.3, 0.35, 1.0, 0.7, 0.9, 0.8]), rtol=1e-6)


def test_touch_trace_of_a_diverged_rollout_is_not_finite(monkeypatch):
    """The evaluation zeroes a rollout that went non-finite (and flags it invalid); the touch
    trace must not pass those zeros off as readings, so plot_touch refuses to plot."""
    from types import SimpleNamespace

    from gpsjax.core.types import Samples
    from scripts import plot_touch

    T, dO = 5, 60
    rows = Samples(X=np.zeros((1, 1, T, 14)), U=np.zeros((1, 1, T, 6)), O=np.zeros((1, 1, T, dO)),
                   valid=np.zeros((1, 1), bool))
    from gpsjax.run import experiment

    monkeypatch.setattr(cylinder, "settle_taxels_fn", lambda mj_model: lambda params, c: np.ones((3, 92)))
    monkeypatch.setattr(experiment, "settled", lambda problem, tests: (problem, tests))  # no simulator here
    run = SimpleNamespace(test_conditions=np.zeros((1, 10)), validation_conditions=np.zeros((0, 10)),
                          problem=SimpleNamespace(env=SimpleNamespace(params=None)), state=None)
    program = lambda problem, state, key, tests: (state, {}, {"policy_test": rows})  # the training's signature
    trace = plot_touch.touch_trace(run, np.ones(10), program)
    assert trace["settle"].shape == (3, 2) and np.isfinite(trace["settle"]).all()
    assert np.isnan(trace["taxels"]).all() and np.isnan(trace["angle"]).all()


def test_policy_input_options_shape_the_cylinder_run(tmp_path):
    """Every policy-input option on the cylinder (shapes only: nothing is compiled but the
    state's initialisation): o = [60 task inputs, 3 x 58 joints and taxels back, the first
    step's 58, t / T, the angle and its velocity, 4 memory values]; each past step's (and
    the first step's) two taxel groups get their own input scale; the press start is
    padded to write no memory."""
    from gpsjax.run import experiment

    overrides = dict(T=4, conditions=2, samples=2, policy_time_input=True, policy_history=3,
                     policy_start_input=True, policy_state_input=True, memory_states=4, iterations=1)
    run = experiment.build_run(str(tmp_path / "run"), cylinder.TASK, 0, overrides, 2, start="press")
    env = run.problem.env
    assert (env.dX, env.dU, env.dO) == (14 + 4, 6 + 4, 60 + 3 * 58 + 58 + 1 + 2 + 4)
    taxels = [(12, 35), (35, 58)]
    assert env.obs_groups == tuple(taxels + [(a + 60 + 58 * j, b + 60 + 58 * j) for j in range(4) for a, b in taxels])
    kernel = jax.tree.leaves(run.state.policy.params)
    assert any(leaf.shape == (env.dO, 150) for leaf in kernel)
    K = np.asarray(run.state.controllers.K)
    assert K.shape == (2, 4, 10, 18)
    np.testing.assert_array_equal(K[:, :, 6:], 0.0)
    np.testing.assert_allclose(K[0, 0, :6, :6], -cylinder.KP * np.eye(6))


def test_the_thesis_preset_drops_the_position_and_takes_the_thesis_physics(tmp_path):
    """cylinder-thesis: 58 policy inputs (the cylinder's observation without its position),
    the 0.1 N m torque limit and URDF armature, the thesis code's four placements."""
    import tasks
    from gpsjax.run import experiment, run_config

    task = tasks.get("cylinder-thesis")
    run = experiment.build_run(str(tmp_path / "run"), task, 0, dict(T=4, samples=2, iterations=1), 2)
    assert (run.problem.env.dX, run.problem.env.dO) == (14, 58)
    np.testing.assert_allclose(run.problem.conditions, cylinder.thesis_conditions(4))
    from tasks import cylinder_thesis

    mj_model, _ = cylinder_thesis._model()
    np.testing.assert_allclose(mj_model.actuator_ctrlrange, [[-hand.THESIS_TORQUE_LIMIT, hand.THESIS_TORQUE_LIMIT]] * 16)
    joints = [mj_model.joint(name) for name in hand.HAND_JOINTS]
    np.testing.assert_allclose([mj_model.dof_armature[j.dofadr[0]] for j in joints], hand.THESIS_ARMATURE)
    assert run.config.init_var == pytest.approx(1e-4) and run.config.policy_steps == 10000
    # The thesis' S-step: no entropy bonus nor weight decay, which the cylinder's defaults add.
    assert (float(run.config.entropy_bonus), float(run.config.policy_weight_decay)) == (0.0, 0.0)
    # The thesis' policy input and its 4 conditions, not the cylinder's time, history and memory.
    assert (run.config.conditions, run.config.policy_time_input, run.config.policy_history,
            run.config.memory_states) == (4, False, 0, 0)
    defaults, _ = run_config.make_config(tasks.get("cylinder"), {})
    assert (defaults.conditions, defaults.policy_time_input, defaults.policy_history, defaults.memory_states) \
        == (16, True, 3, 4)
    assert (defaults.policy_steps, defaults.entropy_bonus, defaults.policy_weight_decay) == (1000, 5e-3, 0.1)
    # Its observation is the cylinder's own without the two position entries, on a state
    # whose every entry differs (the observations only select and rotate, so no settle is
    # needed to compare them, and none is compiled).
    from mujoco import mjx
    from gpsjax.mjx.sim import SimState

    env, rng = run.problem.env, np.random.default_rng(0)
    data = mujoco.MjData(mj_model)
    data.qpos[:], data.qvel[:] = rng.normal(size=mj_model.nq), rng.normal(size=mj_model.nv)
    data.mocap_pos[:] = rng.normal(0.0, 0.05, (mj_model.nmocap, 3))
    readings = rng.normal(size=len(hand.TIP_GEOMS) * tactile.TAXELS_PER_TIP)
    state = SimState(data=mjx.put_data(mj_model, data), readings=jnp.asarray(readings, jnp.float32))
    o = np.asarray(env.observe(env.params, state))
    full = np.asarray(cylinder.observe_fn(mj_model)(env.params, state))
    assert o.shape == (58,) and len(set(o.round(6))) == 58
    np.testing.assert_array_equal(o, full[:58])
