"""Finger positioning (thesis 4.2): reach and hold a hand configuration under gravity.

Allegro hand, torque control on all 16 joints, no object, tactile off. State and policy
input are the 16 joint angles and 16 velocities (32). Cost per step, as the thesis code
(which halves both terms of the thesis' ||u||^2 + ||q - q*||^2; same optimum):
    l(x, u) = 1/2 ||u||^2 + 1/2 ||q - q*||^2.
Target and initial-state distribution from the thesis code (facts sheet §4): q* = (0,
0.25, 0.25, 0.25) for every finger in (twist, proximal, middle, distal) order; initial
angles ~ N(q*, 0.05 I) (the code's "sigma" is a variance). Two departures, both because
our simulator enforces joint limits: the thumb's proximal target 0.25 lies 0.013 rad below
its 0.263 limit and is clipped to the limit, and initial angles are clipped 0.01 rad inside
the ranges (a start beyond a limit would begin with a large constraint impulse).

Five GPS settings differ from the thesis code; each was kept because runs without it lost
the policy's accuracy on unseen starts (docs/experiments.md has those runs, docs/results.md
the current ones):
  * init_var = 5e-3 (thesis 1e-4): exploration std 0.07 N m, 10 % of our symmetric
    0.7 N m torque range, as the thesis' 0.01 N m was of its 0.1 N m clip. With the
    thesis' value the fingers stay on their joint limits from zero gains.
  * nu_min = 5e-3 (thesis: no floor): BADMM's nu_t otherwise decays by x0.75 per
    iteration to ~3e-4 and the policy-KL term stops tying the local controllers to the
    policy, which then loses its unseen conditions.
  * entropy_bonus = 5e-3 (thesis: none), for BADMM and MDGPS: without it the C-step ->
    S-step loop shrinks the controllers' covariance without bound (precision + R / (eta +
    nu) per iteration; docs/algorithm.md derives it, tests/core/test_cstep.py checks it), so
    the samples cover ever less around the training trajectories. MDGPS diverged without
    it (NaN policy KLs).
  * policy_steps = 1000 (thesis code 10 000): more Adam steps per S-step over one
    iteration's pairs overfit the four training tubes.
  * policy_weight_decay = 0.1 (thesis: none; decoupled, AdamW-style): without it the
    policy, once converged on the training tubes, keeps drifting in directions the data
    no longer constrain (Adam's normalised steps at a flat loss) until some unseen starts
    fall into a second equilibrium at the joint limits.
``--set init_var=1e-4 --set nu_min=1e-6 --set entropy_bonus=0 --set policy_weight_decay=0
--policy-steps 10000`` restores the thesis values.

With ``--algorithm mdgps`` one more default applies (``algorithm_defaults``): eta_min
5e-3, MDGPS' counterpart of BADMM's nu floor (the KL to the policy has no other weight
than eta there).

The default start is the thesis' (K = 0, k = 0, Sigma = init_var I). ``--start pd`` starts
from a PD law toward the target instead, with init_var 1e-3 unless one is given
(``start_defaults``): a helpful start, already under the thesis' final error before GPS
has learned anything.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from gpsjax.allegro import hand
from gpsjax.mjx import sim
from gpsjax.run.task import RenderView, Task

TORQUE_LIMIT = hand.HARDWARE_TORQUE_LIMIT  # symmetric; see docs/model.md
INITIAL_VARIANCE = 0.05
# The named PD start (--start pd; u = KP (q* - q) - KD qdot): keeps the first samples near
# the target instead of letting gravity throw every finger into its joint limits, so GPS
# starts at 0.5 deg and only learns the gravity compensation. The default is the thesis'
# zero-gain start; docs/experiments.md has both.
KP = 1.0  # N m / rad: 0.2 rad error -> 0.2 N m, inside the 0.7 N m limit
KD = 0.05  # N m s / rad: damping ratio ~0.6 with ~0.002 kg m^2 reflected inertia
LIMIT_MARGIN = 0.01


@functools.lru_cache(maxsize=None)
def _model():
    return hand.load_hand(hand.scene_path("finger"), torque_limit=TORQUE_LIMIT)


def joint_ranges() -> np.ndarray:
    """[16, 2] hand joint ranges in actuator order."""
    mj_model, _ = _model()
    return np.array([mj_model.joint(name).range for name in hand.HAND_JOINTS])


def target() -> np.ndarray:
    ranges = joint_ranges()
    return np.clip(np.tile([0.0, 0.25, 0.25, 0.25], 4), ranges[:, 0], ranges[:, 1]).astype(np.float32)



def make_env():
    mj_model, mjx_model = _model()
    state = hand.hand_state_fn(mj_model)
    return sim.make_environment(mj_model, mjx_model, reset=hand.hand_reset_fn(mj_model), state=state,
                                observe=state, substeps=10, sense=hand.read_taxels)


def pd_controllers(config, env, conditions):
    """PD local controllers toward the target for every condition (K: [N, T, 16, 32])."""
    from gpsjax.iteration.gps import init_controllers

    K = np.concatenate([-KP * np.eye(16), -KD * np.eye(16)], axis=1)
    k = KP * target()
    return init_controllers(config, env.dX, env.dU, jnp.asarray(K, jnp.float32), jnp.asarray(k, jnp.float32))


def cost(x, u):
    q_target = jnp.asarray(target())
    return 0.5 * jnp.sum(u ** 2) + 0.5 * jnp.sum((x[:16] - q_target) ** 2)


def sample_conditions(rng: np.random.Generator, n: int) -> np.ndarray:
    ranges = joint_ranges()
    angles = target() + np.sqrt(INITIAL_VARIANCE) * rng.standard_normal((n, 16))
    return np.clip(angles, ranges[:, 0] + LIMIT_MARGIN, ranges[:, 1] - LIMIT_MARGIN).astype(np.float32)


def metrics(X: np.ndarray, U: np.ndarray) -> dict:
    """Mean absolute joint error at the final step, in degrees (thesis Fig. 11)."""
    error = np.abs(X[:, -1, :16] - target())
    return {"final_joint_error_deg": np.degrees(error.mean(axis=-1)),
            "final_max_joint_error_deg": np.degrees(error.max(axis=-1))}


def render_target(mj_model, qpos: np.ndarray):
    """The goal for scripts/render.py's ghost: the frame's qpos with the hand at q*."""
    goal = np.array(qpos, np.float64)
    goal[hand.hand_qpos_index(mj_model)] = target()
    return goal, None


TASK = Task(
    name="finger",
    description="finger positioning under gravity (thesis 4.2)",
    make_env=make_env,
    cost=cost,
    sample_conditions=sample_conditions,
    metrics=metrics,
    headline="final_joint_error_deg",
    defaults=dict(iterations=30, T=100, conditions=4, samples=30, algorithm="badmm",
                  dynamics_clusters=8, dynamics_buffer=150, policy_clusters=4, policy_buffer=150,
                  init_var=5e-3, nu_min=5e-3, entropy_bonus=5e-3, policy_steps=1000,
                  policy_weight_decay=0.1),
    # MDGPS (no nu_t) needs its own floor on the policy-KL weight: without it (and the
    # bonus) it diverged from the PD start (policy loss 7e30, NaN KLs; docs/experiments.md).
    algorithm_defaults={"mdgps": dict(eta_min=5e-3)},
    # The PD law starts near the target and explores less (init_var 5e-3 is for zero gains,
    # whose samples must find the target from the joint limits).
    start_defaults={"pd": dict(init_var=1e-3)},
    initial_controllers=None,  # the thesis' zero-gain start
    starts={"pd": pd_controllers},
    render=RenderView(hand.scene_path("finger"), target=render_target),
    cpu_compile_seconds=70.0,  # 2-core CPU: first iteration 99 s, later ones 28 s (README)
)
