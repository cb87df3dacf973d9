"""The controlled system, as pure JAX functions the rollout can scan and vmap.

GPS only ever touches a system through this interface, so the same ``gps_iteration``
runs on an MJX hand (``gpsjax.sim.MJXEnvironment``) or on a few lines of JAX dynamics
written by a user (see ``tests/systems.py`` for a point mass).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
from flax import struct

SimState = Any  # any pytree: an mjx.Data with cached sensor readings, or a plain array


@struct.dataclass
class Environment:
    """A system with one control step per call.

    params: pytree of traced system parameters (e.g. an ``mjx.Model``); passed to every
        function so that it is an argument of the compiled program, not a constant.
    reset(params, condition) -> SimState: the initial state of a condition;
        condition: [dC] task-defined condition parameters (joint angles, object pose).
    step(params, sim_state, u) -> SimState: advances one control step under the applied
        action u [dU] (already clipped by ``clip_action``).
    state(params, sim_state) -> x [dX]: the full state the local controllers see.
    observe(params, sim_state) -> o [dO]: what the global policy sees.
    clip_action(u) -> u [dU]: the actuator limits; the rollout records the clipped action.
    """

    params: Any
    reset: Callable[[Any, jax.Array], SimState] = struct.field(pytree_node=False)
    step: Callable[[Any, SimState, jax.Array], SimState] = struct.field(pytree_node=False)
    state: Callable[[Any, SimState], jax.Array] = struct.field(pytree_node=False)
    observe: Callable[[Any, SimState], jax.Array] = struct.field(pytree_node=False)
    clip_action: Callable[[jax.Array], jax.Array] = struct.field(pytree_node=False)
    dX: int = struct.field(pytree_node=False)
    dU: int = struct.field(pytree_node=False)
    dO: int = struct.field(pytree_node=False)
