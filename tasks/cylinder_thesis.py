"""The cylinder as the thesis code ran it: the like-for-like row beside ``tasks.cylinder``.

Everything of ``tasks.cylinder`` (scene, reset and settle, state, cost, metrics), with the
thesis code's settings where ours depart from them:
  * policy input 58: joints and the two tips' taxels, without the cylinder's position
    (the thesis text says 60 with it; its code dropped it: facts sheet §3);
  * training on the thesis code's own four placements (``condition_sampling="thesis"``);
  * its physics: torques clipped at 0.1 N m (``hand.THESIS_TORQUE_LIMIT``; the code
    clipped the positive side only and left the negative unbounded, we clip both as
    everywhere, docs/model.md) and the joint armature of its URDF inertias
    (``hand.THESIS_ARMATURE``);
  * its GPS values: init_var 1e-4, no floor on nu, the per-entry input z-score and
    10,000 Adam steps per S-step, with no entropy bonus nor weight decay.
``python scripts/train.py --task cylinder-thesis`` runs it; every policy-input option of
gpsjax.iteration.policy_inputs applies to it as to the cylinder.
"""

from __future__ import annotations

import dataclasses
import functools

from gpsjax.allegro import hand
from gpsjax.mjx import sim
from tasks import cylinder

OBSERVATIONS = cylinder.OBS_POSITION.start  # 58: the position entries dropped


@functools.lru_cache(maxsize=None)
def _model():
    return hand.load_hand(hand.scene_path("cylinder"), torque_limit=hand.THESIS_TORQUE_LIMIT,
                          armature=hand.THESIS_ARMATURE)


def make_env(settle_steps: int = cylinder.SETTLE_STEPS, solver_loop: str = "auto"):
    import numpy as np

    mj_model, mjx_model = _model()
    observe = cylinder.observe_fn(mj_model)
    held = np.ones(16, bool)
    held[cylinder.CONTROLLED_INDEX] = False
    return sim.make_environment(
        mj_model, mjx_model, reset=cylinder.reset_fn(mj_model, settle_steps, solver_loop),
        state=cylinder.state_fn(mj_model), observe=lambda params, s: observe(params, s)[:OBSERVATIONS],
        substeps=cylinder.SUBSTEPS, action_to_ctrl=cylinder.action_to_ctrl, dU=len(cylinder.CONTROLLED),
        pre_substep=hand.hold_servo(mj_model, held, cylinder.SETTLE_TARGET), sense=hand.read_taxels,
        solver_loop=solver_loop,
        obs_groups=hand.taxel_obs_groups(cylinder.OBS_TAXELS.start, 2))


TASK = dataclasses.replace(
    cylinder.TASK,
    name="cylinder-thesis",
    description="rolling a fixed cylinder as the thesis code did (58 inputs, its placements and physics)",
    make_env=make_env,
    policy_input_noise_scale=None,  # no position input to blur
    history_entries=(0, OBSERVATIONS),
    # The thesis' policy input (o alone) and its four conditions, where the cylinder's
    # defaults add the time step, history and memory and train on 16.
    defaults={**cylinder.TASK.defaults, "init_var": 1e-4, "nu_min": 1e-6, "obs_scale": "dim",
              "condition_sampling": "thesis", "policy_steps": 10000, "conditions": 4,
              "entropy_bonus": 0.0, "policy_weight_decay": 0.0,
              "policy_time_input": False, "policy_history": 0, "memory_states": 0},
)
