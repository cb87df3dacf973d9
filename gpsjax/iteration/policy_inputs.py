"""What the global policy sees beyond the task's observation, as a wrapped ``Environment``.

A time-varying local controller u = K_t x + k_t acts on its time step and on the full
state x; the policy pi(o) sees neither. Where o does not determine what the controllers
act on (the cylinder is axisymmetric: no taxel says how far it has turned), the S-step
asks one function of o to reproduce several different actions, and no amount of data
fixes that. Five ways to give the policy what it lacks, each a ``GPSConfig`` field:

  policy_time_input   o gets t / T: the phase of the motion (static bool).
  policy_history      o gets the last k observations of the task's ``history`` entries
                      (joints and taxels on the hand tasks), so that a motion's progress
                      shows in how the fingers moved (static int k).
  policy_start_input  o also gets the first observation's ``history`` entries, o_0, at every
                      step: where the object rolls under the fingertips, how far the joints
                      have moved since the start says how far it has turned, which a
                      window of the last k steps cannot (static bool).
  memory_states       GPS with memory states (Zhang, McCarthy, Finn, Levine and Abbeel,
                      "Learning deep neural network policies with continuous memory states",
                      ICRA 2016; docs/algorithm.md derives it): dM continuous memory values m
                      that the policy reads (o gets m) and writes (the action gets m', and
                      m_{t+1} = m'_t). The local controllers' state is [x, m] and their action
                      [u, m'], so the dynamics fit, the C-step and the S-step all see the memory
                      with no change of their own: the C-step chooses memory writes that make the
                      policy's later actions easy, the S-step teaches the policy to write them.
                      A quadratic cost 1/2 memory_cost ||m'||^2 keeps the writes bounded.
  policy_state_input  o gets the task's ``privileged_state`` entries of x (the cylinder's
                      angle and angular velocity). A diagnostic, not a tactile policy: it
                      measures the ceiling the options above are judged against.

``augment(env, cost, inputs)`` builds the wrapped environment and cost; with no option on
it returns them unchanged (the same objects, so existing runs compile the same program).
The wrapped observation is laid out as

    o' = [o (dO), history (k x dH, newest first), o_0 (dH), t / T (1), x[privileged] (dP), m (dM)]

and the wrapped state and action as x' = [x, m], u' = [u, m']: the task's own entries keep
their indices, so its metrics and cost read x' and u' unchanged.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gpsjax.core.env import Environment
from gpsjax.core.types import LinearGaussianController


@struct.dataclass
class PolicyInputs:
    """The options of one wrapped environment (all static: they set shapes).

    T: steps per rollout (the time input is t / T); time: bool; history: k past
    observations; history_entries: (start, stop) of o that the history and the start
    input keep; start: whether o gets the first observation's entries;
    privileged: indices of x appended to o; memory: dM; memory_cost: the weight of
    1/2 ||m'||^2 in the cost."""

    T: int = struct.field(pytree_node=False, default=1)
    time: bool = struct.field(pytree_node=False, default=False)
    history: int = struct.field(pytree_node=False, default=0)
    history_entries: Optional[tuple] = struct.field(pytree_node=False, default=None)
    start: bool = struct.field(pytree_node=False, default=False)
    privileged: tuple = struct.field(pytree_node=False, default=())
    memory: int = struct.field(pytree_node=False, default=0)
    memory_cost: float = struct.field(pytree_node=False, default=0.0)

    @property
    def active(self) -> bool:
        return bool(self.time or self.history or self.start or self.privileged or self.memory)


@struct.dataclass
class AugmentedState:
    """The wrapped environment's state: the task's own, the step count, the history
    buffer [k, dH] (newest first), the first observation's entries [dH] (or [0] without
    the start input) and the memory [dM]."""

    inner: Any
    t: jax.Array
    history: jax.Array
    first: jax.Array
    memory: jax.Array


def inner_state(sim_state):
    """The task's own simulator state inside a (possibly) wrapped one: what a viewer reads."""
    return sim_state.inner if isinstance(sim_state, AugmentedState) else sim_state


def requested(config) -> bool:
    """Whether a GPSConfig asks for any policy input beyond the task's observation."""
    return bool(config.policy_time_input or config.policy_history or config.policy_start_input
                or config.policy_state_input or config.memory_states)


def from_config(config, history_entries: Optional[tuple] = None, privileged_state: Optional[tuple] = None) -> PolicyInputs:
    """The PolicyInputs a GPSConfig asks for; ``history_entries`` and ``privileged_state``
    are the task's (None: the whole observation; no privileged entries). A ValueError
    when the config asks for privileged input the task does not define."""
    privileged = ()
    if config.policy_state_input:
        if not privileged_state:
            raise ValueError("policy_state_input needs the task's privileged_state (which entries of x the "
                             "policy may see); this task defines none")
        privileged = tuple(int(i) for i in privileged_state)
    return PolicyInputs(T=int(config.T), time=bool(config.policy_time_input), history=int(config.policy_history),
                        history_entries=None if history_entries is None else tuple(int(i) for i in history_entries),
                        start=bool(config.policy_start_input), privileged=privileged, memory=int(config.memory_states),
                        memory_cost=float(config.memory_cost))


def augment(env: Environment, cost: Callable, inputs: PolicyInputs) -> tuple[Environment, Callable]:
    """(wrapped env, wrapped cost) for ``inputs``; ``(env, cost)`` itself when none is on."""
    if not inputs.active:
        return env, cost
    start, stop = inputs.history_entries or (0, env.dO)
    if not 0 <= start < stop <= env.dO:
        raise ValueError(f"history entries ({start}, {stop}) are not a range inside the {env.dO} observations")
    if any(not 0 <= i < env.dX for i in inputs.privileged):
        raise ValueError(f"privileged state entries {inputs.privileged} are not inside the {env.dX} states")
    k, dH, dM, dU = inputs.history, stop - start, inputs.memory, env.dU
    dS = dH if inputs.start else 0
    privileged = np.asarray(inputs.privileged, int)
    # The closures hold the task's functions and plain values, never the Environment or
    # PolicyInputs objects: the trace cache keys a program on its closures' contents.
    inner_reset, inner_step, inner_state, inner_observe, inner_clip = (
        env.reset, env.step, env.state, env.observe, env.clip_action)
    time_input, horizon, write_cost = bool(inputs.time), int(inputs.T), float(inputs.memory_cost)

    def reset(params, condition):
        inner = inner_reset(params, condition)
        o = inner_observe(params, inner)
        # Before the first step the history repeats the first observation: "no motion yet".
        history = jnp.broadcast_to(o[start:stop], (k, dH))
        return AugmentedState(inner=inner, t=jnp.zeros((), jnp.int32), history=history,
                              first=o[start:start + dS], memory=jnp.zeros((dM,), o.dtype))

    def step(params, s, u):
        history = s.history
        if k:
            newest = inner_observe(params, s.inner)[start:stop]
            history = jnp.concatenate([newest[None], s.history[:-1]])
        return AugmentedState(inner=inner_step(params, s.inner, u[:dU]), t=s.t + 1, history=history,
                              first=s.first, memory=u[dU:].astype(s.memory.dtype))

    def state(params, s):
        return jnp.concatenate([inner_state(params, s.inner), s.memory])

    def observe(params, s):
        o = inner_observe(params, s.inner)
        parts = [o, s.history.reshape(-1), s.first]
        if time_input:
            parts.append((s.t / horizon).astype(o.dtype)[None])
        if len(privileged):
            parts.append(inner_state(params, s.inner)[privileged].astype(o.dtype))
        parts.append(s.memory.astype(o.dtype))
        return jnp.concatenate(parts)

    def clip_action(u):
        return jnp.concatenate([inner_clip(u[:dU]), u[dU:]])

    # A taxel group of the kept entries is a group in every copy of the history (and in
    # the start input, which follows the history) too.
    groups = list(env.obs_groups)
    for copy in range(k + int(inputs.start)):
        offset = env.dO + copy * dH - start
        groups += [(a + offset, b + offset) for a, b in env.obs_groups if start <= a and b <= stop]
    dO = env.dO + k * dH + dS + int(inputs.time) + len(privileged) + dM
    wrapped = Environment(params=env.params, reset=reset, step=step, state=state, observe=observe,
                          clip_action=clip_action, dX=env.dX + dM, dU=dU + dM, dO=dO, obs_groups=tuple(groups))
    if not dM:
        return wrapped, cost
    dX = env.dX

    def memory_cost(x, u):
        # 1/2 w ||m'||^2: without it the C-step's memory writes are bounded only by the KL terms.
        return cost(x[:dX], u[:dU]) + 0.5 * write_cost * jnp.sum(u[dU:] ** 2)

    return wrapped, memory_cost


def pad_controllers(controllers: LinearGaussianController, memory: int, init_var) -> LinearGaussianController:
    """A task's initial controllers [N, T, dU, dX] for the wrapped system [dU + dM, dX + dM]:
    they write no memory (zero gains and offset on m') and explore it with init_var I."""
    if not memory:
        return controllers
    K, k, cov = controllers.K, controllers.k, controllers.cov
    N, T, dU, dX = K.shape
    K = jnp.pad(K, ((0, 0), (0, 0), (0, memory), (0, memory)))
    k = jnp.pad(k, ((0, 0), (0, 0), (0, memory)))
    cov = jnp.pad(cov, ((0, 0), (0, 0), (0, memory), (0, memory)))
    cov = cov.at[..., dU:, dU:].set(init_var * jnp.eye(memory, dtype=cov.dtype))
    return LinearGaussianController.from_cov(K, k, cov)


def pad_observation_scale(scale, env: Environment, wrapped: Environment):
    """A per-observation unit [dO] (``policy_input_noise_scale``) for the wrapped
    observation [dO']: 0 on every added entry (the options add no input noise there)."""
    if scale is None or wrapped is env:
        return scale
    scale = jnp.asarray(scale)
    return jnp.concatenate([scale, jnp.zeros((wrapped.dO - env.dO,), scale.dtype)])
