"""gpsjax: Guided Policy Search for dexterous in-hand manipulation, in JAX + MuJoCo MJX.

The user-facing surface, importable from the package itself (``from gpsjax import
gps_iteration``). Names are loaded lazily, on first use, so ``import gpsjax`` stays cheap
(JAX, Flax and MuJoCo are imported only by the names that need them):

    gps_iteration(problem, state, key) -> (state, metrics)   one jitted GPS iteration
    init_gps_state(problem, config, key, controllers=None)   the state before iteration 0
    evaluate(problem, state, test_conditions) -> dict         noise-free evaluation rollouts
    init_controllers, policy_network                          initial controllers, the policy net
    GPSConfig, GPSProblem, GPSState                           configuration, problem, state
    Environment                                               a system as pure JAX functions
    Task                                                      a system + cost + conditions + metrics
    LinearGaussianController, Samples                         the controllers and rollouts
    rollout_controllers, rollout_policy                       batched rollouts (gpsjax.core.rollout)
    settle, Starts                                            conditions' initial states, simulated once
    load_model, make_environment                              an MJCF system (gpsjax.mjx)
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> the module that defines it
_EXPORTS = {
    "gps_iteration": "gpsjax.iteration.gps",
    "init_gps_state": "gpsjax.iteration.gps",
    "evaluate": "gpsjax.iteration.gps",
    "init_controllers": "gpsjax.iteration.gps",
    "policy_network": "gpsjax.iteration.phases",
    "GPSProblem": "gpsjax.iteration.state",
    "GPSState": "gpsjax.iteration.state",
    "GPSConfig": "gpsjax.iteration.config",
    "Environment": "gpsjax.core.env",
    "Task": "gpsjax.run.task",
    "LinearGaussianController": "gpsjax.core.types",
    "Samples": "gpsjax.core.types",
    "rollout_controllers": "gpsjax.core.rollout",
    "rollout_policy": "gpsjax.core.rollout",
    "settle": "gpsjax.core.rollout",
    "Starts": "gpsjax.core.rollout",
    "load_model": "gpsjax.mjx.model",
    "make_environment": "gpsjax.mjx.sim",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module 'gpsjax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
