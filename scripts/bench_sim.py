"""Closed-loop batched rollouts of the Allegro scenes: MJX (one jit of training's
``rollout``: a lax.scan over time of the vmapped env.step) against MuJoCo C on a thread
pool over all host cores.

Every control step evaluates a linear feedback controller u = clip(K_t x + k_t + noise)
on the hand state x = [q, qdot] (32), as GPS's local controllers do; T control steps of
``substeps`` physics steps each. Seconds per batch exclude compilation (reported apart).

  python scripts/bench_sim.py                # N x M = 4 x 30 and 64 x 30, T = 100 x 10
  python scripts/bench_sim.py --quick        # tiny sizes, for a CPU check
  python scripts/bench_sim.py --json out.json --scenes cuboid --iterations 1

MuJoCo C baselines: "C rollout": ``mujoco.rollout`` (C++ thread pool, nthread = cores)
called once per control step on the whole batch (controls and the cylinder's mocap
position as its control vector); its state is mjSTATE_FULLPHYSICS, so the solver
warmstart restarts every control step. "C threads": a Python ThreadPoolExecutor over
per-thread chunks of MjData, each thread evaluating the controller and calling mj_step;
it only scales if mj_step releases the GIL (compare it with --c-threads 1).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from gpsjax.mjx import model, sim  # noqa: E402
from gpsjax.allegro import hand  # noqa: E402
from gpsjax.core.rollout import rollout  # noqa: E402
from scripts.cli import OneLineParser, new_file_problem, positive_int  # noqa: E402

# Starting hand poses (actuator order), near the thesis's initial means; the PD gains of
# the controller pull toward its targets.
FPOS = np.array([0.3, 0.25, 0.25, 0.25] + [0.0, 0.25, 0.25, 0.25] * 3)
CYL_INIT = np.array([0.0, 1.3, -0.3, 0.9] + [0.0, 0.3, 0.7, 0.6] + [0.0] * 8)
CYL_TARGET = np.array([0.0, 1.3, 0.35, 1.0] + [0.0, 0.7, 0.9, 0.8] + [0.0] * 8)
CUB_INIT = np.array([0.4, 1.396, -0.3, 0.9] + [0.0, 0.4, 0.8, 0.7] * 3)
CUB_TARGET = np.array([0.4, 1.396, 0.35, 1.115] + [0.0, 0.75, 0.95, 1.05] * 3)
POSES = {"finger": (FPOS, FPOS), "cylinder": (CYL_INIT, CYL_TARGET), "cuboid": (CUB_INIT, CUB_TARGET)}


def conditions(mj_model, scene, n, rng):
    """[n, nq + 3 nmocap]: perturbed initial hand poses (and cylinder positions)."""
    init, _ = POSES[scene]
    qi = hand.hand_qpos_index(mj_model)
    out = []
    for _ in range(n):
        qpos = np.array(mj_model.qpos0)
        qpos[qi] = init + rng.normal(0.0, 0.1, 16)
        mocap = np.array(mj_model.body_pos[mj_model.body_mocapid >= 0]).ravel()
        if scene == "cylinder":
            mocap += np.array([rng.uniform(-0.005, 0.005), rng.uniform(-0.04, 0.04), 0.0])
        out.append(np.concatenate([qpos, mocap]))
    return np.array(out)


def controller(scene, T, dX, noise_std, B, rng):
    """Time-invariant PD gains as a time-varying linear controller, plus white noise."""
    _, target = POSES[scene]
    kp, kd = 0.5, 0.01
    K = np.zeros((T, 16, dX))
    K[:, :, :16] = -kp * np.eye(16)
    K[:, :, 16:32] = -kd * np.eye(16)
    k = np.tile(kp * target, (T, 1))
    noise = rng.normal(0.0, noise_std, (B, T, 16))
    return K, k, noise


def make_env(mj_model, mjx_model, substeps, solver_loop="auto", unroll_substeps=1):
    nq, nmocap = mj_model.nq, mj_model.nmocap

    def reset(params, cond):
        mocap = cond[nq:].reshape(nmocap, 3) if nmocap else None
        return sim.set_joint_state(params, cond[:nq], mocap_pos=mocap)

    return sim.make_environment(mj_model, mjx_model, reset=reset, state=hand.hand_state_fn(mj_model),
                                observe=hand.hand_observe_fn(mj_model), substeps=substeps,
                                sense=hand.read_taxels, solver_loop=solver_loop, unroll_substeps=unroll_substeps)


def mjx_rollout_fn(env):
    """The rollout GPS samples with (``gpsjax.core.rollout.rollout``: B conditions x 1 sample)
    under the benchmark's law u_t = K_t x_t + k_t + noise_t, one K, k for the batch.
    (params, conds [B, dC], K [T, dU, dX], k [T, dU], noise [B, T, dU]) -> X, U, O, valid."""

    def batch(params, conds, K, k, noise):
        act = lambda _, t, x, o, eps: K[t] @ x + k[t] + eps
        samples = rollout(env.replace(params=params), conds, act, noise[:, None])
        return samples.X[:, 0], samples.U[:, 0], samples.O[:, 0], samples.valid[:, 0]

    return jax.jit(batch)


def compile_mjx(mj_model, mjx_model, conds_b, K, k, noise, substeps, compiler_options=None,
                solver_loop="auto", unroll_substeps=1):
    """(compiled rollout, its arguments, compile seconds), warmed up by one call."""
    env = make_env(mj_model, mjx_model, substeps, solver_loop, unroll_substeps)
    fn = mjx_rollout_fn(env)
    args = (mjx_model, jnp.asarray(conds_b, jnp.float32), jnp.asarray(K, jnp.float32),
            jnp.asarray(k, jnp.float32), jnp.asarray(noise, jnp.float32))
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile(compiler_options=compiler_options)
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up
    return compiled, args, compile_s


def bench_mjx(mj_model, mjx_model, conds_b, K, k, noise, substeps, reps, compiler_options=None,
              solver_loop="auto", unroll_substeps=1):
    compiled, args, compile_s = compile_mjx(mj_model, mjx_model, conds_b, K, k, noise, substeps,
                                            compiler_options, solver_loop, unroll_substeps)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        X, U, O, valid = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    finite = bool(np.asarray(valid).all())
    return min(times), compile_s, finite, np.asarray(X)


def _c_initial(mj_model, cond):
    d = mujoco.MjData(mj_model)
    d.qpos[:] = cond[: mj_model.nq]
    if mj_model.nmocap:
        d.mocap_pos[:] = cond[mj_model.nq:].reshape(mj_model.nmocap, 3)
    mujoco.mj_forward(mj_model, d)
    return d


def bench_c_rollout(mj_model, conds_b, K, k, noise, substeps, nthread):
    """Closed loop through mujoco.rollout, one call per control step for the batch."""
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
    nstate = mujoco.mj_stateSize(mj_model, spec)
    B, T = noise.shape[:2]
    state = np.zeros((B, nstate))
    for b in range(B):
        mujoco.mj_getState(mj_model, _c_initial(mj_model, conds_b[b]), state[b], spec)
    qi, vi = hand.hand_qpos_index(mj_model), hand.hand_dof_index(mj_model)
    xidx = np.concatenate([1 + qi, 1 + mj_model.nq + vi])  # state = [time, qpos, qvel, ...]
    ctrl_spec = mujoco.mjtState.mjSTATE_CTRL.value
    mocap = conds_b[:, mj_model.nq:]
    if mj_model.nmocap:
        ctrl_spec |= mujoco.mjtState.mjSTATE_MOCAP_POS.value
    lim = model.torque_limit(mj_model)
    datas = [mujoco.MjData(mj_model) for _ in range(nthread)]
    X = np.zeros((B, T, K.shape[2]))
    with mujoco.rollout.Rollout(nthread=nthread) as pool:
        t0 = time.perf_counter()
        for t in range(T):
            x = state[:, xidx]
            X[:, t] = x
            u = np.clip(np.einsum("ij,bj->bi", K[t], x) + k[t] + noise[:, t], -lim, lim)
            control = np.concatenate([u, mocap], axis=1)[:, None, :]
            out, _ = pool.rollout(mj_model, datas, state, control, control_spec=ctrl_spec,
                                  nstep=substeps)
            state = out[:, -1]
        seconds = time.perf_counter() - t0
    return seconds, X


def c_feedback(d, K_t, k_t, noise_t, qi, vi, lim):
    """Sets d.ctrl by the benchmark's control law on the hand state: the MJX scan's
    clip(K_t x + k_t + noise_t), for MuJoCo C stepping one MjData."""
    x = np.concatenate([d.qpos[qi], d.qvel[vi]])
    d.ctrl[:] = np.clip(K_t @ x + k_t + noise_t, -lim, lim)


def bench_c_threads(mj_model, conds_b, K, k, noise, substeps, nthread):
    """Closed loop with a ThreadPoolExecutor over chunks of MjData (needs a GIL-free mj_step)."""
    B, T = noise.shape[:2]
    datas = [_c_initial(mj_model, c) for c in conds_b]
    qi, vi = hand.hand_qpos_index(mj_model), hand.hand_dof_index(mj_model)
    lim = model.torque_limit(mj_model)
    chunks = np.array_split(np.arange(B), nthread)

    def run_chunk(idx):
        for t in range(T):
            for b in idx:
                c_feedback(datas[b], K[t], k[t], noise[b, t], qi, vi, lim)
                for _ in range(substeps):
                    mujoco.mj_step(mj_model, datas[b])

    with ThreadPoolExecutor(nthread) as ex:
        t0 = time.perf_counter()
        list(ex.map(run_chunk, chunks))
        seconds = time.perf_counter() - t0
    return seconds


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CPU check")
    p.add_argument("--scenes", nargs="+", default=["finger", "cylinder", "cuboid"],
                   choices=["finger", "cylinder", "cuboid"])
    p.add_argument("--sizes", nargs="+", default=None, help="N x M as NxM, e.g. 4x30 64x30")
    p.add_argument("--T", type=positive_int, default=None)
    p.add_argument("--substeps", type=positive_int, default=10)
    p.add_argument("--reps", type=positive_int, default=3)
    p.add_argument("--iterations", type=positive_int, default=None, help="solver iterations override")
    p.add_argument("--ls-iterations", type=positive_int, default=None)
    p.add_argument("--max-contact-points", type=positive_int, default=None)
    p.add_argument("--max-geom-pairs", type=positive_int, default=None)
    p.add_argument("--solver", choices=["newton", "cg"], default=None)
    p.add_argument("--solver-loop", choices=sim.SOLVER_LOOPS, default="auto",
                   help="MJX's solver while loop, or unrolled (solver_patch.unrolled_solver); auto: "
                        "sim.resolve_solver_loop (unrolled on GPU for scenes with an object)")
    p.add_argument("--unroll-substeps", type=positive_int, default=1, help="unroll factor of the substep loop")
    p.add_argument("--c-threads", type=positive_int, default=os.cpu_count())
    p.add_argument("--skip-c", action="store_true")
    p.add_argument("--skip-c-threads", action="store_true", help="skip the ThreadPoolExecutor baseline")
    p.add_argument("--fast-compile", action="store_true", help="XLA backend optimisations off")
    p.add_argument("--json", default=None, metavar="FILE", help="the rows as JSON, to a file that does not exist yet")
    a = p.parse_args(argv)
    problem = new_file_problem("--json", a.json)  # refused now, not once the benchmark's minutes are spent
    if problem:
        p.fail(problem)

    sizes = a.sizes or (["1x2", "2x2"] if a.quick else ["4x30", "64x30"])
    try:
        sizes = [tuple(positive_int(v) for v in s.lower().split("x")) for s in sizes]
    except argparse.ArgumentTypeError as e:
        p.fail(f"--sizes: {e}")
    if any(len(nm) != 2 for nm in sizes):
        p.fail("--sizes: give N x M as NxM, e.g. 4x30")
    T = a.T or (4 if a.quick else 100)
    reps = 1 if a.quick else a.reps
    opts = dict(xla_backend_optimization_level=0, xla_llvm_disable_expensive_passes=True) if a.fast_compile else None
    device = jax.devices()[0]
    print(f"# bench_sim: JAX {jax.__version__} on {device.platform} ({device.device_kind}); "
          f"MuJoCo {mujoco.__version__}; host cores {os.cpu_count()}, C threads {a.c_threads}; "
          f"T={T} x {a.substeps} substeps", flush=True)

    rows = []
    for scene in a.scenes:
        overrides = dict(iterations=a.iterations, ls_iterations=a.ls_iterations,
                         max_contact_points=a.max_contact_points,
                         max_geom_pairs=a.max_geom_pairs, solver=a.solver)
        mj_model, mjx_model = hand.load_hand(hand.scene_path(scene), **overrides)
        for N, M in sizes:
            B = N * M
            rng = np.random.default_rng(0)
            conds = conditions(mj_model, scene, N, rng)
            conds_b = np.repeat(conds, M, axis=0)
            K, k, noise = controller(scene, T, 32, 0.01, B, rng)
            steps = B * T * a.substeps
            row = dict(scene=scene, N=N, M=M, T=T, substeps=a.substeps, physics_steps=steps,
                       solver_iterations=int(mj_model.opt.iterations),
                       ls_iterations=int(mj_model.opt.ls_iterations),
                       solver=mujoco.mjtSolver(mj_model.opt.solver).name,
                       solver_loop=sim.resolve_solver_loop(a.solver_loop, mjx_model),
                       unroll_substeps=a.unroll_substeps,
                       xla_flags=os.environ.get("XLA_FLAGS", ""), device=str(device.device_kind))
            s, c, finite, X_mjx = bench_mjx(mj_model, mjx_model, conds_b, K, k, noise, a.substeps, reps,
                                            opts, a.solver_loop, a.unroll_substeps)
            row.update(mjx_s=s, mjx_compile_s=c, mjx_steps_per_s=steps / s, mjx_finite=finite)
            if not a.skip_c:
                s_c, X_c = bench_c_rollout(mj_model, conds_b, K, k, noise, a.substeps, a.c_threads)
                row.update(c_rollout_s=s_c, c_rollout_steps_per_s=steps / s_c,
                           mjx_vs_c_max_dq=float(np.abs(X_mjx[:, :, :16] - X_c[:, :, :16]).max()))
                if not a.skip_c_threads:
                    s_t = bench_c_threads(mj_model, conds_b, K, k, noise, a.substeps, a.c_threads)
                    row.update(c_threads_s=s_t, c_threads_steps_per_s=steps / s_t)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)

    def fmt(v, spec):
        return "-" if v is None else format(v, spec)

    print("\n| scene | N x M | MJX s/batch | MJX steps/s | MJX compile s | C rollout s/batch | "
          "C rollout steps/s | C threads s/batch | C threads steps/s | max dq MJX-C |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scene']} | {r['N']} x {r['M']} | {fmt(r['mjx_s'], '.3f')} | "
              f"{fmt(r['mjx_steps_per_s'], '.3g')} | {fmt(r['mjx_compile_s'], '.1f')} | "
              f"{fmt(r.get('c_rollout_s'), '.3f')} | {fmt(r.get('c_rollout_steps_per_s'), '.3g')} | "
              f"{fmt(r.get('c_threads_s'), '.3f')} | {fmt(r.get('c_threads_steps_per_s'), '.3g')} | "
              f"{fmt(r.get('mjx_vs_c_max_dq'), '.1e')} |")
    if a.json is not None:
        with open(a.json, "x") as f:  # never an earlier result overwritten
            json.dump(dict(device=str(device.device_kind), platform=device.platform,
                           host_cores=os.cpu_count(), rows=rows), f, indent=2)
    return 0 if all(r["mjx_finite"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
