"""Conditions sharded over every local device.

GPS is data-parallel over initial conditions: rollouts, cost expansions, dynamics fits,
GMM priors and C-steps of different conditions never interact, and the S-step is a mean
over all conditions' samples. So the state's per-condition arrays (leading axis N) are
placed with ``NamedSharding(mesh, P("conditions"))`` on a 1-D mesh of all local devices
and everything else is replicated; ``gps_iteration`` is the same jitted function, and
XLA's SPMD partitioner splits the per-condition work and turns the policy gradient's
mean over samples into a cross-device all-reduce. One device is a mesh of size one: the
same code path.

Several hosts: call ``jax.distributed.initialize()`` first in every process; then
``jax.devices()`` spans all hosts and the same mesh shards across them (see
docs/performance.md).
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "conditions"


def condition_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``conditions`` over ``devices`` (default: all of ``jax.devices()``)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (AXIS,))


def usable_mesh(num_conditions: int, devices=None) -> Mesh:
    """The largest mesh over a prefix of the devices whose size divides N (conditions
    must split evenly; with N = 4 on 8 devices this uses 4)."""
    devices = list(jax.devices() if devices is None else devices)
    size = max(d for d in range(1, len(devices) + 1) if num_conditions % d == 0)
    return condition_mesh(devices[:size])


def _place(tree, mesh: Mesh, num_conditions: int, per_condition: bool):
    shard = NamedSharding(mesh, PartitionSpec(AXIS))
    replicate = NamedSharding(mesh, PartitionSpec())

    def place(leaf):
        leading = np.ndim(leaf) > 0 and np.shape(leaf)[0] == num_conditions
        return jax.device_put(leaf, shard if per_condition and leading else replicate)

    return jax.tree.map(place, tree)


def shard_state(state, mesh: Mesh):
    """Per-condition fields of a GPSState sharded over ``mesh``; the policy and the
    config replicated."""
    n = state.config.conditions
    per_condition = dict(controllers=state.controllers, eta=state.eta, step_mult=state.step_mult,
                         nu=state.nu, lagrange=state.lagrange, dynamics_prior=state.dynamics_prior,
                         policy_prior=state.policy_prior, previous=state.previous)
    placed = {k: _place(v, mesh, n, True) for k, v in per_condition.items()}
    shared = dict(config=state.config, iteration=state.iteration, policy=state.policy)
    placed.update({k: _place(v, mesh, n, False) for k, v in shared.items()})
    return state.replace(**placed)


def shard_problem(problem, mesh: Mesh):
    """Training conditions (and their initial states, where settled once) sharded like the
    state; the system parameters replicated."""
    n = problem.conditions.shape[0]
    states = problem.initial_states
    return problem.replace(conditions=_place(problem.conditions, mesh, n, True),
                           initial_states=None if states is None else _place(states, mesh, n, True),
                           env=problem.env.replace(params=_place(problem.env.params, mesh, n, False)))
