"""What the policy sees beyond the task's observation (gpsjax.iteration.policy_inputs): the layout of
the wrapped observation against the rollout's own records, and GPS with memory states on
a partially observed system whose memoryless optimum is known in closed form."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax.iteration import policy_inputs
from gpsjax.iteration.config import GPSConfig
from gpsjax.core.env import Environment
from gpsjax.iteration.state import GPSProblem
from gpsjax.iteration.gps import evaluate, gps_iteration, init_gps_state
from gpsjax.core.rollout import rollout
from systems import point_mass, point_mass_cost

T = 6
EVERYTHING = dict(policy_time_input=True, policy_history=2, policy_start_input=True, policy_state_input=True,
                  memory_states=2)


def _inputs(**options):
    config = GPSConfig(T=T, **options)
    return policy_inputs.from_config(config, history_entries=(0, 4), privileged_state=(2, 3))


def test_no_option_leaves_the_system_as_it_is():
    env = point_mass()
    assert policy_inputs.augment(env, point_mass_cost, _inputs()) == (env, point_mass_cost)


def test_wrapped_observation_holds_history_time_state_and_memory():
    """Rollouts of the wrapped point mass under random actions: every added block of o
    equals what the rollout itself recorded (the base observation steps earlier, the
    first one, t / T, x's velocity, the memory written one step before), and x = [x, m],
    u = [u, m']."""
    base = point_mass()
    env, cost = policy_inputs.augment(base, point_mass_cost, _inputs(**EVERYTHING))
    assert (env.dX, env.dU, env.dO) == (4 + 2, 2 + 2, 6 + 2 * 4 + 4 + 1 + 2 + 2)
    conditions = jnp.array([[0.1, -0.2], [0.3, 0.4]])
    noise = jax.random.normal(jax.random.PRNGKey(0), (2, 3, T, env.dU))
    samples = rollout(env, conditions, lambda _, t, x, o, eps: eps, noise)
    X, U, O = (np.asarray(a) for a in (samples.X, samples.U, samples.O))
    base_o = O[..., :6]
    # The task's own entries: its observation of its own state.
    np.testing.assert_allclose(base_o, np.asarray(jax.vmap(jax.vmap(jax.vmap(
        lambda x: base.observe(base.params, x))))(jnp.asarray(X[..., :4]))), rtol=1e-6)
    for lag, start in ((1, 6), (2, 10)):  # newest first; before the start, the first observation
        lagged = np.concatenate([np.repeat(base_o[:, :, :1, :4], lag, axis=2), base_o[:, :, :-lag, :4]], axis=2)
        np.testing.assert_allclose(O[..., start:start + 4], lagged, rtol=1e-6)
    np.testing.assert_allclose(O[..., 14:18], np.broadcast_to(base_o[:, :, :1, :4], O.shape[:3] + (4,)), rtol=1e-6)
    assert np.abs(base_o[:, :, -1, :4] - base_o[:, :, 0, :4]).min() > 0  # and o itself moved since
    np.testing.assert_allclose(O[..., 18], np.broadcast_to(np.arange(T) / T, O.shape[:3]), rtol=1e-6)
    np.testing.assert_allclose(O[..., 19:21], X[..., 2:4], rtol=1e-6)
    np.testing.assert_allclose(O[..., 21:], X[..., 4:], rtol=1e-6)
    np.testing.assert_array_equal(X[:, :, 0, 4:], 0.0)
    np.testing.assert_allclose(X[:, :, 1:, 4:], U[:, :, :-1, 2:], rtol=1e-6)
    # The memory's write costs 1/2 w ||m'||^2 on top of the task's cost.
    x, u = jnp.asarray(X[0, 0, 3]), jnp.asarray(U[0, 0, 3])
    w = _inputs(**EVERYTHING).memory_cost
    np.testing.assert_allclose(cost(x, u), point_mass_cost(x[:4], u[:2]) + 0.5 * w * jnp.sum(u[2:] ** 2), rtol=1e-6)


def test_history_copies_the_observation_groups():
    base = point_mass().replace(obs_groups=((0, 2), (4, 6)))
    env, _ = policy_inputs.augment(base, point_mass_cost, _inputs(policy_history=2))
    # (4, 6) lies outside the kept entries (0, 4): only (0, 2) is copied, once per step back.
    assert env.obs_groups == ((0, 2), (4, 6), (6, 8), (10, 12))
    env, _ = policy_inputs.augment(base, point_mass_cost, _inputs(policy_history=2, policy_start_input=True))
    assert env.obs_groups == ((0, 2), (4, 6), (6, 8), (10, 12), (14, 16))  # and once for o_0


def test_an_unwrapped_environment_is_refused_for_an_input_option():
    problem = GPSProblem(env=point_mass(), conditions=jnp.zeros((2, 2)), cost_fn=point_mass_cost)
    with pytest.raises(ValueError, match="not wrapped"):
        init_gps_state(problem, GPSConfig(T=T, conditions=2, policy_history=1), jax.random.PRNGKey(0))


def test_state_input_needs_the_tasks_privileged_entries():
    with pytest.raises(ValueError, match="privileged_state"):
        policy_inputs.from_config(GPSConfig(policy_state_input=True))


def test_pad_controllers_writes_no_memory_and_explores_it():
    from gpsjax.iteration.gps import init_controllers

    config = GPSConfig(T=T, conditions=2, init_var=0.3)
    K = jnp.ones((2, T, 2, 4))
    padded = policy_inputs.pad_controllers(init_controllers(config, 4, 2, K), 3, config.init_var)
    assert padded.K.shape == (2, T, 5, 7)
    np.testing.assert_array_equal(padded.K[..., :2, :4], 1.0)
    np.testing.assert_array_equal(padded.K[..., 2:, :], 0.0)
    np.testing.assert_array_equal(padded.K[..., :, 4:], 0.0)
    np.testing.assert_allclose(padded.cov[0, 0], np.diag([0.3] * 5), rtol=1e-6)


# --------------------------------------------------------------------------- known answers
# Systems that hide from the observation what the action must depend on, each with the
# best that a policy without the option can do in closed form. x = [c, step]: c is the
# condition's cue, step counts the control steps; o = c before the first step, 0 after.
CUE_T = 6


def cue_system() -> Environment:
    def reset(params, condition):
        return jnp.array([condition[0], 0.0])

    def step(params, x, u):
        return jnp.array([x[0], x[1] + 1.0])

    def observe(params, x):
        return x[:1] * (x[1:] == 0.0)

    return Environment.create({}, reset, step, state=lambda params, x: x, observe=observe, dU=1,
                              condition=jnp.zeros(1))


def recall_cost(x, u):
    """u = c at every step after the first (memory: the cue must be kept)."""
    return (x[1] > 0.0) * (u[0] - x[0]) ** 2 + 0.01 * u[0] ** 2


def recall_once_cost(x, u):
    """u = c at the second step only (history: the first observation, one step back)."""
    return (x[1] == 1.0) * (u[0] - x[0]) ** 2 + 0.01 * u[0] ** 2


def clock_cost(x, u):
    """u = step / T at every step (time: o says nothing of it)."""
    return (u[0] - x[1] / CUE_T) ** 2 + 0.01 * u[0] ** 2


def _policy_actions(cost, conditions, iterations: int, seed: int = 0, **options):
    """The policy's noise-free actions [N, T] on the training conditions after GPS."""
    config = GPSConfig(T=CUE_T, conditions=conditions.shape[0], samples=10, policy_hidden=(32, 32),
                       policy_steps=300, policy_batch=32, dynamics_clusters=2, policy_clusters=2,
                       dynamics_buffer=20, policy_buffer=20, init_var=0.1, kl_step=1.0,
                       dynamics_prior_strength=1.0, memory_cost=1e-3, **options)
    env, cost = policy_inputs.augment(cue_system(), cost, policy_inputs.from_config(config))
    problem = GPSProblem(env=env, conditions=conditions, cost_fn=cost)
    state = init_gps_state(problem, config, jax.random.PRNGKey(seed))
    for i in range(iterations):
        state, _ = gps_iteration(problem, state, jax.random.PRNGKey(i + 1))
    return np.asarray(evaluate(problem, state, problem.conditions)["policy_train"].U[:, 0, :, 0])


CUES = jnp.array([[1.0], [-1.0]])


def _plain_observations(conditions):
    """o [N, 2, T, 1] of the cue system's own rollouts under random actions: what a policy
    without an input option sees. Where it is the same, any such policy's action is the
    same, which is what each test's bound rests on (checked here instead of training a
    policy without the option to show it)."""
    noise = jax.random.normal(jax.random.PRNGKey(3), (conditions.shape[0], 2, CUE_T, 1))
    return np.asarray(rollout(cue_system(), conditions, lambda _, t, x, o, eps: eps, noise).O)


@pytest.mark.slow  # trains GPS (seconds each, but three runs)
def test_memory_states_let_the_policy_recall_a_hidden_cue():
    """A memoryless policy sees o = 0 after the first step whatever c is, so on c = +-1 its
    later mean |u - c| is (|a - 1| + |a + 1|) / 2 >= 1 for any one action a. With one
    memory state the trajectory optimisation writes the cue into memory and the S-step
    teaches the policy to write and read it: its error falls far below the bound."""
    error = lambda U: float(np.abs(U[:, 1:] - np.asarray(CUES)).mean())
    O = _plain_observations(CUES)
    np.testing.assert_array_equal(O[:, :, 0, 0], np.broadcast_to(CUES, (2, 2)))  # the cue, once
    np.testing.assert_array_equal(O[:, :, 1:], 0.0)  # then the same for both cues
    assert error(_policy_actions(recall_cost, CUES, 12, memory_states=1)) < 0.2


@pytest.mark.slow
def test_history_shows_the_policy_the_observation_before():
    """At the second step o = 0 for both cues, so without history |u - c| >= 1 there; one
    step of history holds o_0 = c."""
    error = lambda U: float(np.abs(U[:, 1] - np.asarray(CUES[:, 0])).mean())
    O = _plain_observations(CUES)
    np.testing.assert_array_equal(O[:, :, 1], 0.0)  # the second step's o: the same for both cues
    np.testing.assert_array_equal(O[:, :, 0, 0], np.broadcast_to(CUES, (2, 2)))  # one step back: the cue
    assert error(_policy_actions(recall_once_cost, CUES, 10, policy_history=1)) < 0.2


@pytest.mark.slow
def test_start_input_shows_the_policy_the_first_observation_at_every_step():
    """The memory test's task (u = c at every step after the first, o = 0 there for both
    cues, so a policy on o alone has mean |u - c| >= 1) with no memory: the start input
    holds o_0 = c at every step, so the policy needs no memory to act on it."""
    error = lambda U: float(np.abs(U[:, 1:] - np.asarray(CUES)).mean())
    O = _plain_observations(CUES)
    np.testing.assert_array_equal(O[:, :, 1:], 0.0)
    assert error(_policy_actions(recall_cost, CUES, 10, policy_start_input=True)) < 0.2


@pytest.mark.slow
def test_time_input_lets_one_policy_follow_a_clock():
    """o is the same at every step after the first, so without the time input the policy's
    actions there are one value a, and mean |a - t / T| over t = 1..5 is at least
    (2 + 1 + 0 + 1 + 2) / 6 / 5 = 0.2 (a at the median); with t / T it can follow the clock."""
    clock = np.arange(1, CUE_T) / CUE_T
    error = lambda U: float(np.abs(U[:, 1:] - clock).mean())
    zero = jnp.zeros((2, 1))
    np.testing.assert_array_equal(_plain_observations(zero), 0.0)  # o: the same at every step
    assert error(_policy_actions(clock_cost, zero, 10, policy_time_input=True)) < 0.07


def test_the_trace_cache_can_key_a_wrapped_system():
    """The wrapped functions close over the task's functions and plain values only, so the
    cache of traced programs keys them (an Environment in a closure is unkeyable, and every
    such program would be traced afresh), and the key sees each option's value."""
    import hashlib

    from gpsjax.run import trace_cache

    def key(**options):
        env, cost = policy_inputs.augment(point_mass(), point_mass_cost, _inputs(**options))
        problem = GPSProblem(env=env, conditions=jnp.zeros((2, 2)), cost_fn=cost)
        digest = hashlib.sha256()
        for function in trace_cache._static_functions(problem):
            trace_cache._fingerprint(function, digest)
        return digest.hexdigest()

    assert key(**EVERYTHING) == key(**EVERYTHING)
    assert key(**EVERYTHING) != key(**{**EVERYTHING, "memory_states": 3})
    assert key(policy_history=2) != key(policy_history=1)
    assert key(policy_history=2) != key(policy_history=2, policy_start_input=True)
