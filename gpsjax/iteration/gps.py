"""One GPS iteration as one compiled program (thesis Figure 2).

``gps_iteration(problem, state, key)`` runs the phases of ``gpsjax.iteration.phases`` in the order
of the flowchart, with the C-step, S-step and dual updates of the configured algorithm
(``gpsjax.iteration.algorithms``: BADMM or MDGPS). It is ``jax.jit``-compiled once: the config
inside ``state`` has static shape fields and traced hyperparameters, so changing e.g.
``kl_step`` between iterations does not recompile. Everything impure (progress, files,
plots, evaluation on unseen conditions) lives in the caller. Here too: the state's
initialisation and placement, and ``evaluate``.
"""

from __future__ import annotations

import functools
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax.iteration import algorithms, phases, policy_inputs
from gpsjax.core import prior as prior_lib
from gpsjax.iteration.config import GPSConfig
from gpsjax.core.env import trace_step
from gpsjax.core.rollout import Starts, start_conditions
from gpsjax.iteration.state import SCALED_OPTIONS, GPSProblem, GPSState, PreviousIteration
from gpsjax.core.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost



@functools.partial(jax.jit, static_argnums=(1, 2))
def init_controllers(config: GPSConfig, dX: int, dU: int, K: Optional[jax.Array] = None,
                     k: Optional[jax.Array] = None) -> LinearGaussianController:
    """Initial local controllers N(K x + k, init_var I) for every condition.

    K: [N, T, dU, dX] and k: [N, T, dU] default to zero (the thesis' start: zero torque
    with small exploration); a task may pass a PD- or LQR-style start instead.
    """
    N, T = config.conditions, config.T
    K = jnp.zeros((N, T, dU, dX)) if K is None else jnp.broadcast_to(K, (N, T, dU, dX))
    k = jnp.zeros((N, T, dU)) if k is None else jnp.broadcast_to(k, (N, T, dU))
    cov = config.init_var * jnp.broadcast_to(jnp.eye(dU), (N, T, dU, dU))
    return LinearGaussianController.from_cov(K, k, cov)


def check_problem(problem: GPSProblem) -> Any:
    """Raises a one-line ValueError where the problem's pieces do not fit together: the
    conditions must be a float array [N, dC]; reset, step, state and observe must give
    the Environment's declared dX and dO; the cost must map (x [dX], u [dU]) to a scalar.
    Shapes only (``jax.eval_shape``): nothing is compiled or run. Returns the shapes of the
    reset's simulator state (a pytree of ``jax.ShapeDtypeStruct`` of the reset's own type),
    so a caller asking more of it need not trace the reset again (an MJX settle takes
    seconds to trace)."""
    env, conditions = problem.env, problem.conditions
    if not callable(problem.cost_fn):
        raise ValueError(f"cost_fn must be a function (x [dX], u [dU]) -> scalar, got {problem.cost_fn!r}"[:200])
    if not hasattr(conditions, "ndim"):
        raise ValueError(f"conditions must be a float array [N, dC] (jnp.asarray it), got a {type(conditions).__name__}")
    if conditions.ndim != 2 or not jnp.issubdtype(conditions.dtype, jnp.floating):
        raise ValueError(f"conditions must be a float array [N, dC], got {conditions.dtype} {tuple(conditions.shape)}")
    if conditions.shape[0] == 0:
        raise ValueError("conditions must hold at least one condition, got [0, dC]")
    if not isinstance(conditions, jax.core.Tracer):
        # A NaN start makes every sample of its condition invalid: a run that never learns.
        bad = np.flatnonzero(~np.all(np.isfinite(np.asarray(conditions)), axis=1))
        if bad.size:
            raise ValueError(f"conditions must be finite; row(s) {', '.join(map(str, bad[:5]))} hold NaN or inf")
    for name, shape in (("condition_jitter_scale", tuple(conditions.shape[1:])),
                        ("policy_input_noise_scale", (env.dO,))):
        scale = getattr(problem, name)
        if scale is not None and (tuple(jnp.shape(scale)) != shape
                                  or not bool(jnp.all(jnp.isfinite(scale) & (jnp.asarray(scale) >= 0)))):
            raise ValueError(f"{name} must be finite, non-negative and of shape {shape}, "
                             f"got {tuple(jnp.shape(scale))}")

    x, o, _, stepped, cost, reset_state = trace_step(
        env.params, env.reset, env.step, env.state, env.observe, env.clip_action, env.dU, conditions[0],
        failure="the environment or cost failed on a condition", cost=problem.cost_fn, reset_state=True)
    for name, got, want in (("state", x.shape, (env.dX,)), ("state after a step", stepped.shape, (env.dX,)),
                            ("observation", o.shape, (env.dO,))):
        if tuple(got) != want:
            raise ValueError(f"the environment's {name} has shape {tuple(got)}, but it declares {want}")
    if not isinstance(cost, jax.ShapeDtypeStruct) or tuple(cost.shape) != ():
        got = f"shape {tuple(cost.shape)}" if isinstance(cost, jax.ShapeDtypeStruct) else f"a {type(cost).__name__}"
        raise ValueError(f"cost_fn(x, u) must return a scalar, got {got}")
    return reset_state


def init_gps_state(problem: GPSProblem, config: GPSConfig, key: jax.Array,
                   controllers: Optional[LinearGaussianController] = None) -> GPSState:
    """A fresh GPS state for ``problem`` (checked first: ``check_problem``)."""
    reset_state = check_problem(problem)
    if problem.conditions.shape[0] != config.conditions:
        raise ValueError(f"config.conditions={config.conditions} but the problem has "
                         f"{problem.conditions.shape[0]} training conditions")
    if controllers is not None:
        check_controllers(controllers, config, problem.env.dX, problem.env.dU)
    # A config asking for policy inputs the environment does not give would run without them.
    if policy_inputs.requested(config) and not isinstance(reset_state, policy_inputs.AugmentedState):
        raise ValueError("the config asks for policy inputs (time, history, memory or state input) but the "
                         "environment is not wrapped with them: use gpsjax.iteration.policy_inputs.augment(env, cost, "
                         "policy_inputs.from_config(config, ...))")
    # Without its scale either option would be ignored silently.
    for option in SCALED_OPTIONS:
        if getattr(config, option) > 0 and getattr(problem, option + "_scale") is None:
            raise ValueError(f"config.{option}={getattr(config, option)} needs problem.{option}_scale "
                             f"(which entries it moves, and in what unit)")
    # One compiled program: built op by op, the state cost about a hundred small
    # compilations, several seconds of start-up on a GPU.
    return place_state(_init_gps_state(problem, config, key, controllers))


def check_controllers(controllers: LinearGaussianController, config: GPSConfig, dX: int, dU: int,
                      what: str = "controllers") -> None:
    """A one-line ValueError where ``controllers`` are not [N, T, ...] for this config and
    environment (a shape error deep in the first iteration otherwise)."""
    N, T = config.conditions, config.T
    for name, want in (("K", (N, T, dU, dX)), ("k", (N, T, dU)), ("chol", (N, T, dU, dU))):
        got = tuple(jnp.shape(getattr(controllers, name)))
        if got != want:
            raise ValueError(f"{what}.{name} has shape {got}, but this config and environment need {want} "
                             f"([N, T, dU{', dX' if name == 'K' else ', dU' if name == 'chol' else ''}])")


def check_fits(problem: GPSProblem, state: GPSState, test_conditions: Optional[jax.Array] = None) -> None:
    """A one-line ValueError where ``state`` was not made for ``problem`` (another number
    of conditions, another system's dimensions) or ``test_conditions`` are not [P, dC] of
    the training conditions' width. Shapes only, so it runs while the program is traced:
    an iteration, an evaluation or their one program refuses before anything is computed
    (e.g. evaluate would cut another problem's rows out of its batch without a word)."""
    conditions, config = problem.conditions, state.config
    if conditions.ndim != 2 or conditions.shape[0] != config.conditions:
        raise ValueError(f"the problem has training conditions of shape {tuple(conditions.shape)}, but the state "
                         f"was made for config.conditions={config.conditions}")
    check_controllers(state.controllers, config, problem.env.dX, problem.env.dU, what="state.controllers")
    _check_states_match(problem.initial_states, conditions.shape[0], "problem.initial_states",
                        "the training conditions")
    if test_conditions is not None:
        tests = start_conditions(test_conditions)
        if jnp.ndim(tests) != 2 or jnp.shape(tests)[1] != conditions.shape[1]:
            raise ValueError(f"test_conditions must be [P, dC={conditions.shape[1]}], the training conditions' "
                             f"width, got {tuple(jnp.shape(tests))}")
        if isinstance(test_conditions, Starts):
            _check_states_match(test_conditions.states, tests.shape[0], "test_conditions.states",
                                "its conditions")


def _check_states_match(states, rows: int, what: str, of: str) -> None:
    """A one-line ValueError where settled states (leaves [R, ...]) are not one per
    condition: e.g. a problem whose conditions were replaced after ``with_initial_states``
    would otherwise start its rollouts from another set's states."""
    if states is None:
        return
    counts = {int(jnp.shape(leaf)[0]) if jnp.ndim(leaf) else None for leaf in jax.tree.leaves(states)}
    if counts != {rows}:
        raise ValueError(f"{what} hold {sorted(counts, key=str)} rows, not one per row of {of} ({rows}): "
                         f"settle them again (GPSProblem.with_initial_states)")


@jax.jit
def _init_gps_state(problem: GPSProblem, config: GPSConfig, key: jax.Array,
                    controllers: Optional[LinearGaussianController]) -> GPSState:
    env = problem.env
    N, T, dX, dU = config.conditions, config.T, env.dX, env.dU
    controllers = init_controllers(config, dX, dU) if controllers is None else controllers
    # The first of three keys, as when the two priors drew keys too (same seed, same policy).
    policy_key = jax.random.split(key, 3)[0]
    network = phases.policy_network(config, env)
    policy_state = network.init(policy_key, env.dO, config.policy_lr, config.policy_init_var)

    transition_dim = dX + dU + dX
    stack = lambda prior: jax.tree.map(lambda a: jnp.broadcast_to(a, (N,) + a.shape), prior)
    dynamics_prior = stack(prior_lib.init(config.dynamics_buffer, T - 1, transition_dim,
                                                  config.dynamics_clusters))
    policy_prior = stack(prior_lib.init(config.policy_buffer, T, dX + dU, config.policy_clusters))

    zero_dynamics = LinearGaussianDynamics(
        Fm=jnp.zeros((N, T, dX, dX + dU)), fv=jnp.zeros((N, T, dX)),
        cov=jnp.zeros((N, T, dX, dX)), x0_mean=jnp.zeros((N, dX)), x0_cov=jnp.zeros((N, dX, dX)))
    zero_cost = QuadraticCost(Cm=jnp.zeros((N, T, dX + dU, dX + dU)), cv=jnp.zeros((N, T, dX + dU)),
                              cc=jnp.zeros((N, T)))
    # Traced hyperparameters become float32 arrays now, so the first call and every later
    # one (whose config comes back from jit as arrays) share one compiled program.
    config = jax.tree.map(lambda value: jnp.asarray(value, jnp.float32), config)
    return GPSState(
        config=config,
        iteration=jnp.zeros((), jnp.int32),
        controllers=controllers,
        eta=jnp.full((N,), config.eta_init, jnp.float32),
        step_mult=jnp.ones((N,), jnp.float32),
        nu=jnp.full((N, T), config.nu_init, jnp.float32),
        lagrange=jnp.zeros((N, T, dU), jnp.float32),
        policy=policy_state,
        dynamics_prior=dynamics_prior,
        policy_prior=policy_prior,
        previous=PreviousIteration(anchor=controllers, dynamics=zero_dynamics, cost=zero_cost,
                                   available=jnp.zeros((), bool)),
        # A placeholder of the right tree until the first S-step's fit replaces it.
        policy_average=policy_state.params if config.policy_average_decay else None,
        policy_ensemble=phases.empty_ensemble(config, policy_state.params),
    )


def place_state(state: GPSState) -> GPSState:
    """Commits every array of the state to a device, keeping the placement it has.

    jit keys its cache on whether an argument is committed to a device; a freshly built
    or restored state mixes committed and uncommitted arrays, and without this the second
    iteration would compile the whole program again. Arrays already committed (those of a
    state ``gpsjax.iteration.sharding.shard_state`` spread over several devices, say) stay where
    they are; the others go where those are (replicated over their devices), or to the
    default device when none is committed."""
    arrays = [leaf for leaf in jax.tree.leaves(state) if isinstance(leaf, jax.Array)]
    device_sets = {frozenset(leaf.sharding.device_set) for leaf in arrays if leaf.committed}
    if len(device_sets) > 1:
        raise ValueError(f"the GPS state's arrays are committed to {len(device_sets)} different sets of devices; "
                         "place them on one (gpsjax.iteration.sharding.shard_state)")
    devices = sorted(device_sets.pop(), key=lambda d: d.id) if device_sets else [jax.devices()[0]]
    if len(devices) == 1:
        target = jax.sharding.SingleDeviceSharding(devices[0])
    else:
        mesh = jax.sharding.Mesh(np.array(devices), ("devices",))
        target = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    keep = lambda leaf: isinstance(leaf, jax.Array) and leaf.committed
    return jax.tree.map(lambda leaf: leaf if keep(leaf) else jax.device_put(leaf, target), state)


def _gps_iteration(problem: GPSProblem, state: GPSState, key: jax.Array):
    new_state, metrics, _ = _iterate(problem, state, key)
    return new_state, metrics


def _gps_iteration_evaluating(problem: GPSProblem, state: GPSState, key: jax.Array, test_conditions: jax.Array):
    return _iterate(problem, state, key, test_conditions)


def _full_float32_products(fn):
    """Traces ``fn`` with every float32 matrix product at full float32 precision.

    JAX's default lets a GPU compute float32 dot products in TF32 (10 mantissa bits on
    Ampere and Hopper; CPUs ignore it). The dynamics regression, the GMM priors and the LQR
    backward pass subtract large products from each other (the anchor term's K^T P K, the
    normal equations) and cannot afford that: where the thesis code ran float64 numpy,
    this keeps at least float32. The MJX physics and the policy MLP are traced the same
    way; their matrices are small, so the cost on a GPU should be slight (not yet measured)."""
    @functools.wraps(fn)
    def traced(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return traced



@_full_float32_products
def _iterate(problem: GPSProblem, state: GPSState, key: jax.Array, test_conditions: Optional[jax.Array] = None):
    """One iteration (Figure 2); with ``test_conditions`` [P, dC] also the evaluation of
    the state it starts from, simulated in the same batch as its samples."""
    check_fits(problem, state, test_conditions)
    config = state.config
    algorithm = algorithms.ALGORITHMS[config.algorithm]
    sample_key, dynamics_key, policy_prior_key, train_key = jax.random.split(key, 4)

    # 1. Sample the local controllers on every condition (and, beyond the thesis, the
    # global policy for the S-step: config.policy_samples).
    if test_conditions is None and not config.policy_samples:
        samples, policy_samples, evaluation = phases.sample(problem, config, state.controllers, sample_key), None, None
    else:
        samples, policy_samples, evaluation = phases.sample_and_evaluate(problem, state, sample_key, test_conditions)
    policy_sample_costs = None
    if policy_samples is not None:
        policy_samples, policy_sample_costs = phases.with_finite_costs(problem, policy_samples)

    # 2. Quadratic cost expansion along the samples (autodiff); a sample whose cost is
    # not finite is invalid from here on, as one whose states are not.
    samples, sample_costs, cost = phases.expand_cost(problem, samples)
    training = phases.training_samples(samples, policy_samples)

    # 3. Dynamics with a GMM prior.
    dynamics_prior, dynamics, dynamics_prior_info, dynamics_info = phases.fit_dynamics(
        config, state.dynamics_prior, samples, dynamics_key)

    # 4. Linearise the global policy on the new samples.
    linearization = phases.linearize_policy(problem, config, state.policy, state.policy_prior, samples,
                                            key=policy_prior_key)

    # 5. The C-step's anchor, and the step size from the last C-step's predicted vs
    # actual improvement measured from its anchor.
    anchor = algorithm.anchor(state, linearization)
    measured = anchor if config.step_rule == "anchor" else state.controllers
    step_mult = phases.adapt_step_size(config, state.previous, state.controllers, measured, dynamics, cost,
                                       state.step_mult)

    # 6-8. C-step, S-step and dual updates of the algorithm.
    update = algorithm.update(problem, config, state, samples, training, cost, dynamics, anchor, step_mult,
                              linearization, train_key)

    metrics = phases.iteration_metrics(problem, state, samples, sample_costs, update.c_step, update.s_step,
                                       step_mult, update.policy_kl, update.nu, dynamics_prior_info, dynamics_info,
                                       linearization, policy_samples, policy_sample_costs)
    new_state = state.replace(
        iteration=state.iteration + 1,
        controllers=update.c_step.controllers,
        eta=update.c_step.warm_start,
        step_mult=step_mult,
        nu=update.nu,
        lagrange=update.lagrange,
        policy=update.s_step.policy,
        dynamics_prior=dynamics_prior,
        policy_prior=linearization.prior,
        previous=PreviousIteration(anchor=anchor, dynamics=dynamics, cost=cost,
                                   available=jnp.ones((), bool)),
        # 9. The policy the run deploys (beyond the thesis; training does not read it).
        policy_average=phases.average_policy(config, state.policy_average, update.s_step.policy.params,
                                             first=state.iteration == 0),
        policy_ensemble=phases.ensemble_with(state.policy_ensemble, update.s_step.policy.params, state.iteration),
    )
    return new_state, metrics, evaluation


gps_iteration = jax.jit(_gps_iteration)
gps_iteration.__doc__ = """One GPS iteration: (problem, state, key) -> (state, metrics).

Compiled once per problem structure and config shape; metrics are arrays ([N] per
condition where it applies) for the caller to log."""



def _checked_evaluate(problem: GPSProblem, state: GPSState, test_conditions: jax.Array):
    check_fits(problem, state, test_conditions)
    return phases.evaluate(problem, state, test_conditions)


# Noise-free rollouts of the local controllers and the policy (``phases.evaluate``).
_evaluate = _full_float32_products(functools.wraps(phases.evaluate)(_checked_evaluate))


evaluate = jax.jit(_evaluate)

rollout_rows = jax.jit(phases.rollout_rows, static_argnames=("policy_noise",))
rollout_rows.__doc__ = """Noise-free (or noisy) rollouts of chosen rows, each its own condition:
(problem, state, conditions [R, dC], controllers (leading axis R), use_policy [R], noise
[R, 1, T, dU]) -> Samples [R, 1, ...]; row r acts with the global policy's mean where
use_policy[r], else with its controller and its noise (``policy_noise=True``, static:
the policy rows add theirs through the policy's covariance too). For diagnostics beyond
``evaluate`` (a training condition's controller from a shifted start:
scripts/sensitivity.py)."""

gps_iteration_evaluating = jax.jit(_gps_iteration_evaluating)
gps_iteration_evaluating.__doc__ = """``gps_iteration`` and ``evaluate`` of the state it starts from, in one program:
(problem, state, key, test_conditions [P, dC]) -> (state, metrics, evaluation of the
input state). The iteration's samples and the evaluation rollouts are one MJX batch
(issue 16's lever: one rollout per iteration instead of two); the new state and metrics
are those of ``gps_iteration`` with the same key. A loop using it evaluates each state
one call late, so its last state needs one more call (or an ``evaluate``)."""
