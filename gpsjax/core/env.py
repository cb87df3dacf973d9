"""The controlled system, as pure JAX functions the rollout can scan and vmap.

GPS only ever touches a system through this interface, so the same ``gps_iteration``
runs on an MJX system (``gpsjax.mjx.sim.make_environment`` builds one) or on a few lines of JAX dynamics
written by a user (see ``tests/systems.py`` for a point mass).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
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
    obs_groups: ((start, stop), ...) disjoint ranges of o whose entries measure one quantity
        in one unit (the taxels of one fingertip): with ``GPSConfig.obs_scale="group"`` the
        policy's input z-score gives each range one shared scale (``gpsjax.core.policy``).

    ``Environment.create`` works dX and dO out from the functions; ``gpsjax.mjx.sim.
    make_environment`` builds one for an MJCF.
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
    obs_groups: tuple = struct.field(pytree_node=False, default=())

    def __post_init__(self):
        check_obs_groups(self.obs_groups, self.dO)

    @classmethod
    def create(cls, params: Any, reset, step, state, observe=None, clip_action=None, *, dU: int,
               condition: Any, obs_groups=()) -> "Environment":
        """An Environment whose dX and dO are read off its functions, not declared.

        condition: an example condition [dC] (an array, or a ``jax.ShapeDtypeStruct``):
        reset, state, observe and one step are traced on it with ``jax.eval_shape``
        (nothing is compiled or run). observe defaults to state (the policy sees the full
        state), clip_action to no limit. Raises a one-line ValueError when a function fails
        to trace or gives other than a 1-D float vector, or a step changes dX.
        """
        observe = observe or state
        clip_action = clip_action or (lambda u: u)
        if not isinstance(dU, int) or isinstance(dU, bool) or dU < 1:
            raise ValueError(f"Environment.create: dU must be a positive int, got {dU!r}")

        x, o, u, stepped = trace_step(params, reset, step, state, observe, clip_action, dU, condition,
                                      failure="Environment.create: reset/step/state/observe failed on the "
                                              "example condition")
        for name, value in (("state", x), ("observation", o), ("clipped action", u)):
            if value.ndim != 1 or not jnp.issubdtype(value.dtype, jnp.floating):
                raise ValueError(f"Environment.create: the {name} must be a 1-D float vector, got "
                                 f"{value.dtype} {tuple(value.shape)}")
        if stepped.shape != x.shape:
            raise ValueError(f"Environment.create: a step changes the state from {tuple(x.shape)} to "
                             f"{tuple(stepped.shape)}")
        if u.shape != (dU,):
            raise ValueError(f"Environment.create: clip_action turns [{dU}] into {tuple(u.shape)}")
        return cls(params=params, reset=reset, step=step, state=state, observe=observe, clip_action=clip_action,
                   dX=int(x.shape[0]), dU=dU, dO=int(o.shape[0]), obs_groups=normalize_obs_groups(obs_groups))


def normalize_obs_groups(obs_groups) -> tuple:
    """((start, stop), ...) as a tuple of int pairs (a hashable static field); slices and
    lists are accepted. Raises a one-line ValueError for anything else."""
    pairs = []
    for group in obs_groups:
        if isinstance(group, slice):
            if group.step not in (None, 1):
                raise ValueError(f"obs_groups: a group must be a contiguous range, got {group!r}")
            group = (group.start or 0, group.stop)
        try:
            start, stop = group
            if any(isinstance(v, bool) or int(v) != v for v in (start, stop)):
                raise TypeError
        except (TypeError, ValueError):
            raise ValueError(f"obs_groups: each group must be a (start, stop) pair of ints, got {group!r}") from None
        pairs.append((int(start), int(stop)))
    return tuple(pairs)


def check_obs_groups(obs_groups: tuple, dO: int) -> None:
    """One-line ValueError unless the groups are disjoint non-empty ranges inside [0, dO)."""
    covered = set()
    for start, stop in obs_groups:
        if not 0 <= start < stop <= dO:
            raise ValueError(f"obs_groups: ({start}, {stop}) is not a non-empty range inside the {dO} observations")
        if covered & set(range(start, stop)):
            raise ValueError(f"obs_groups: ({start}, {stop}) overlaps another group")
        covered |= set(range(start, stop))


def trace_step(params, reset, step, state, observe, clip_action, dU: int, condition, *, failure: str,
               cost=None, reset_state: bool = False) -> tuple:
    """Shapes (``jax.ShapeDtypeStruct``) of x, o, the clipped zero action u and x after one
    step from ``condition``, then of cost(x, u) when a cost is given, then of the reset's
    simulator state (its own pytree type) with ``reset_state``: ``jax.eval_shape``,
    nothing compiled or run. A function that fails to trace raises a one-line ValueError,
    ``failure`` followed by the error's first line. ``Environment.create`` and
    ``gps.check_problem`` both check a system with it."""

    def shapes(params, condition):
        sim_state = reset(params, condition)
        x, o = state(params, sim_state), observe(params, sim_state)
        u = clip_action(jnp.zeros((dU,), x.dtype))
        out = (x, o, u, state(params, step(params, sim_state, u)))
        out = out if cost is None else out + (cost(x, u),)
        return out + (sim_state,) if reset_state else out

    try:
        return jax.eval_shape(shapes, params, condition)
    except Exception as error:  # a user's function failed to trace: say which call
        first = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise ValueError(f"{failure}: {type(error).__name__}: {first}") from None
