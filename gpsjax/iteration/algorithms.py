"""The two ways GPS ties the local controllers to the global policy, as two strategies.

Each strategy gives
  anchor(state, linearization) -> the controllers [N, ...] the C-step's KL bound is
      measured from;
  update(problem, config, state, samples, training, cost, dynamics, anchor, step_mult,
         linearization, key) -> Update: the C-step, the S-step and the dual variables.

BADMM (thesis 3.3, eqs. 11-14): the KL is bounded to the sampling controllers, the
C-step adds the policy's KL term weighted by nu_t (and lambda's first-moment term), the
S-step is weighted by nu_t C^-1, and the duals lambda and nu follow the policy KL.
MDGPS: the KL is bounded to the linearised global policy, the S-step has unit weights,
and there are no duals.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from gpsjax.iteration import phases
from gpsjax.iteration.state import GPSState


@struct.dataclass
class Update:
    """What the C-step, S-step and dual phases of one iteration produced."""

    c_step: phases.CStep
    s_step: phases.SStep
    policy_kl: jax.Array  # [N, T] KL of the new policy to the new controllers
    nu: jax.Array  # [N, T]
    lagrange: jax.Array  # [N, T, dU]


class Algorithm(NamedTuple):
    anchor: Callable
    update: Callable


def _badmm_anchor(state: GPSState, linearization: phases.PolicyLinearization):
    return state.controllers


def _badmm_update(problem, config, state, samples, training, cost, dynamics, anchor, step_mult, linearization,
                  key) -> Update:
    """6-8: C-step anchored at the sampling controllers with the policy KL term, S-step,
    dual update; ``inner_iterations`` times without new samples."""
    policy_state, nu, lagrange, eta = state.policy, state.nu, state.lagrange, state.eta
    policy_controller = linearization.controller
    for inner in range(config.inner_iterations):
        # Each inner C-step warm-starts from the previous inner one's eta.
        c_step = phases.c_step(config, cost, dynamics, anchor, step_mult, eta, nu=nu, policy=policy_controller,
                               lagrange=lagrange)
        eta = c_step.warm_start
        s_step = phases.s_step(problem, config, policy_state, c_step.controllers, training, nu, lagrange,
                               jax.random.fold_in(key, inner), first_fit=(state.iteration == 0) & (inner == 0))
        policy_state = s_step.policy
        policy_controller = phases.linearize_policy(problem, config, policy_state, linearization.prior,
                                                    samples).controller
        policy_kl, gap = phases.policy_divergence(c_step.controllers, policy_controller, dynamics)
        nu, lagrange = phases.dual_update(config, policy_kl, gap, nu, lagrange)
    return Update(c_step=c_step, s_step=s_step, policy_kl=policy_kl, nu=nu, lagrange=lagrange)


def _mdgps_anchor(state: GPSState, linearization: phases.PolicyLinearization):
    # Before the policy has been trained once its linearisation is meaningless: anchor at
    # the sampling controllers instead (cbfinn trains the policy on them first; this is
    # equivalent for the C-step and costs no extra S-step).
    return jax.tree.map(lambda a, b: jnp.where(state.iteration == 0, a, b), state.controllers,
                        linearization.controller)


def _mdgps_update(problem, config, state, samples, training, cost, dynamics, anchor, step_mult, linearization,
                  key) -> Update:
    """6-7: C-step with the KL bounded to the anchor, S-step with unit weights."""
    nu, lagrange = state.nu, state.lagrange
    c_step = phases.c_step(config, cost, dynamics, anchor, step_mult, state.eta)
    s_step = phases.s_step(problem, config, state.policy, c_step.controllers, training, jnp.ones_like(nu),
                           jnp.zeros_like(lagrange), key, first_fit=state.iteration == 0)
    policy_controller = phases.linearize_policy(problem, config, s_step.policy, linearization.prior,
                                                samples).controller
    policy_kl, _ = phases.policy_divergence(c_step.controllers, policy_controller, dynamics)
    return Update(c_step=c_step, s_step=s_step, policy_kl=policy_kl, nu=nu, lagrange=lagrange)


BADMM = Algorithm(anchor=_badmm_anchor, update=_badmm_update)
MDGPS = Algorithm(anchor=_mdgps_anchor, update=_mdgps_update)
ALGORITHMS = {"badmm": BADMM, "mdgps": MDGPS}  # GPSConfig.algorithm (static) picks one
