"""What GPS works on and carries: the problem (system, cost, conditions) and the state
between iterations. Pytrees only; the functions over them are ``gpsjax.iteration.phases`` and
``gpsjax.iteration.gps``."""

from __future__ import annotations

from typing import Any, Optional

import jax
from flax import struct

from gpsjax.core import policy as policy_lib, prior as prior_lib
from gpsjax.iteration.config import GPSConfig
from gpsjax.core.cost import CostFn
from gpsjax.core.env import Environment
from gpsjax.core.rollout import Starts, settle
from gpsjax.core.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost

# The settle as its own program; the training loop's (experiment.settled) is this one too.
SETTLE = jax.jit(settle)

# GPSConfig options that move entries of the problem by a unit the problem gives, in its
# field ``<option>_scale`` (GPSProblem, and Task for a run built from a task).
SCALED_OPTIONS = ("condition_jitter", "policy_input_noise")


@struct.dataclass
class GPSProblem:
    """What GPS is asked to solve: a system, a cost and the training conditions.

    env: the system; cost_fn: l(x [dX], u [dU]) -> [] (static);
    conditions: [N, dC] training condition parameters for ``env.reset``;
    condition_jitter_scale: [dC] or None, the unit of ``GPSConfig.condition_jitter`` per
    condition value (0 where a value is never jittered; None: no value is);
    policy_input_noise_scale: [dO] or None, the unit of ``GPSConfig.policy_input_noise`` per
    observation entry (0 where an entry is never noised; None: no entry is);
    initial_states: None, or ``env.reset``'s states of ``conditions`` (leaves [N, ...]),
    from which every rollout of a training condition then starts without resetting
    again (``with_initial_states``; a jittered sampling start still resets).
    """

    env: Environment
    conditions: jax.Array
    cost_fn: CostFn = struct.field(pytree_node=False)
    condition_jitter_scale: Optional[jax.Array] = None
    policy_input_noise_scale: Optional[jax.Array] = None
    initial_states: Any = None

    @property
    def starts(self):
        """The training conditions [N, dC] as rollouts take them: ``Starts`` where the
        problem keeps their initial states, else the conditions themselves."""
        if self.initial_states is None:
            return self.conditions
        return Starts(conditions=self.conditions, states=self.initial_states)

    def with_initial_states(self, settle_program=None) -> "GPSProblem":
        """This problem with its conditions' initial states computed once (a contact
        task's settle), so that no iteration simulates them again. ``settle_program``:
        (env, conditions) -> ``Starts``, ``jax.jit(gpsjax.core.rollout.settle)`` unless given
        (the training loop passes its trace-cached one)."""
        settle_program = SETTLE if settle_program is None else settle_program
        return self.replace(initial_states=settle_program(self.env, self.conditions).states)


@struct.dataclass
class PreviousIteration:
    """What the step-size rule needs from the last iteration (leading axis N)."""

    anchor: LinearGaussianController  # what the last C-step's KL bound was measured from
    dynamics: LinearGaussianDynamics
    cost: QuadraticCost
    available: jax.Array  # [] bool, False before the first iteration


@struct.dataclass
class GPSState:
    """Everything GPS carries between iterations (a pytree; checkpointed whole)."""

    config: GPSConfig
    iteration: jax.Array  # []
    controllers: LinearGaussianController  # [N, ...]: draws the next samples
    eta: jax.Array  # [N] KL multipliers, warm-starting the dual search
    step_mult: jax.Array  # [N] step-size multipliers: target KL = kl_step * step_mult * T
    nu: jax.Array  # [N, T] BADMM policy weights nu_t
    lagrange: jax.Array  # [N, T, dU] BADMM multipliers lambda_t
    policy: policy_lib.PolicyState
    dynamics_prior: prior_lib.MixturePrior  # [N] one GMM prior per condition
    policy_prior: prior_lib.MixturePrior  # [N]
    previous: PreviousIteration
    # The deployed policy's MLP parameters (the tree of ``policy.params``): the moving
    # average of the S-steps' fits (``GPSConfig.policy_average_decay``); None when off.
    policy_average: Any = None
    # The deployed ensemble's parameters (``GPSConfig.policy_ensemble`` = K > 1): the tree
    # of ``policy.params`` with a leading axis [K]; the fit of iteration i (from 0) in slot
    # i mod K. None when off.
    policy_ensemble: Any = None

