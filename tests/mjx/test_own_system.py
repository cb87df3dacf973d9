"""GPS on a system of one's own: the generic MuJoCo path (an MJCF string, its own
ctrlrange, [qpos, qvel] state and a qpos condition) and examples/own_system.py end to end."""

import importlib.util
import pathlib

import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax.mjx import model, sim

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow

ROOT = pathlib.Path(__file__).resolve().parents[2]

SLIDER = """
<mujoco><worldbody><body><joint name="x" type="slide" axis="1 0 0"/><geom size="0.1" mass="1"/></body>
</worldbody><actuator><motor joint="x" ctrlrange="-2 3"/><motor joint="x" ctrllimited="false"/></actuator></mujoco>
"""


def test_generic_model_and_environment():
    """An MJCF string loads with its ctrlrange kept (limited and unlimited actuators),
    torque_limit still overrides on request, and make_environment's defaults need none
    of the hand's joints."""
    mj_model, mjx_model = model.load_model(SLIDER)
    np.testing.assert_allclose(mj_model.actuator_ctrlrange[0], [-2, 3])
    assert not mj_model.actuator_ctrllimited[1]
    assert model.load_model(SLIDER, torque_limit=0.5)[0].actuator_ctrlrange.tolist() == [[-0.5, 0.5]] * 2
    env = sim.make_environment(mj_model, mjx_model, substeps=1)
    assert (env.dX, env.dU, env.dO) == (2, 2, 2)
    np.testing.assert_allclose(env.clip_action(jnp.array([-9.0, 9.0])), [-2.0, 9.0])  # unlimited: not clipped
    s = env.reset(env.params, jnp.array([0.25], jnp.float32))
    np.testing.assert_allclose(env.state(env.params, s), [0.25, 0.0])
    s = env.reset(env.params, jnp.array([0.25, -1.0], jnp.float32))  # [qpos, qvel]
    np.testing.assert_allclose(env.observe(env.params, s), [0.25, -1.0])
    # Eager control step: the ctrl written is clipped for the limited actuator only.
    assert np.asarray(sim.control_step(mjx_model, s, jnp.array([5.0, 7.0]), 0).data.ctrl).tolist() == [3.0, 7.0]
    with pytest.raises(ValueError, match=r"qpos \[1\] or \[qpos, qvel\] \[2\]"):
        env.reset(env.params, jnp.zeros(3))
    with pytest.raises(ValueError, match="^malformed MJCF string: "):
        model.load_model("<mujoco><worldbody>")
    # A model without actuators has nothing to control: refused, not an environment with dU = 0.
    passive = model.load_model("<mujoco><worldbody><body><joint type='slide'/><geom size='0.1'/></body>"
                               "</worldbody></mujoco>")
    with pytest.raises(ValueError, match="the model has no actuators"):
        sim.make_environment(*passive, substeps=1)


def test_own_system_example_cost_falls(capsys):
    """examples/own_system.py with tiny sizes: GPS lowers the cost on an arm of its own."""
    spec = importlib.util.spec_from_file_location("own_system", ROOT / "examples" / "own_system.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    costs = example.main(["--iterations", "3", "--horizon", "10", "--samples", "4", "--policy-steps", "20"])
    assert np.all(np.isfinite(costs)) and costs[-1] < 0.7 * costs[0], costs
    out = capsys.readouterr().out
    assert "iteration 3: mean sample cost" in out and "final joint error" in out


@pytest.mark.parametrize("change, message", [
    (dict(dX=5), "state has shape (4,), but it declares (5,)"),
    (dict(dO=3), "observation has shape (6,), but it declares (3,)"),
    ("vector cost", "must return a scalar"),
    ("int conditions", "float array"),
    ("broken step", "failed on a condition"),
    ("short noise scale", "policy_input_noise_scale must be finite, non-negative and of shape (6,), got (5,)"),
    ("negative jitter scale", "condition_jitter_scale must be finite, non-negative and of shape (2,)"),
])
def test_mismatched_problems_are_one_line_errors(change, message):
    """init_gps_state checks the pieces before anything compiles (shapes only)."""
    import jax
    import jax.numpy as jnp

    from gpsjax.iteration.config import GPSConfig
    from gpsjax.iteration.state import GPSProblem
    from gpsjax.iteration.gps import init_gps_state
    from tasks import pointmass

    env, cost, conditions = pointmass.make_env(), pointmass.cost, jnp.zeros((2, 2))
    scales = {}
    if isinstance(change, dict):
        env = env.replace(**change)
    elif change == "vector cost":
        cost = lambda x, u: x
    elif change == "int conditions":
        conditions = jnp.zeros((2, 2), jnp.int32)
    elif change == "short noise scale":
        scales = dict(policy_input_noise_scale=jnp.ones(env.dO - 1))
    elif change == "negative jitter scale":
        scales = dict(condition_jitter_scale=jnp.array([1.0, -1.0]))
    else:
        env = env.replace(step=lambda params, x, u: params["A"] @ x + params["B"] @ jnp.ones(3))
    config = GPSConfig(T=3, conditions=2, samples=2, policy_hidden=(4,), policy_steps=1, policy_batch=2,
                       dynamics_buffer=2, policy_buffer=2, dynamics_clusters=1, policy_clusters=1)
    with pytest.raises(ValueError) as error:
        init_gps_state(GPSProblem(env=env, conditions=conditions, cost_fn=cost, **scales), config,
                       jax.random.PRNGKey(0))
    assert message in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize("option, scale", [("condition_jitter", "condition_jitter_scale"),
                                           ("policy_input_noise", "policy_input_noise_scale")])
def test_an_option_without_its_scale_is_refused_not_ignored(option, scale):
    import jax
    import jax.numpy as jnp

    from gpsjax.iteration.config import GPSConfig
    from gpsjax.iteration.state import GPSProblem
    from gpsjax.iteration.gps import init_gps_state
    from tasks import pointmass

    config = GPSConfig(T=3, conditions=2, samples=2, policy_hidden=(4,), policy_steps=1, policy_batch=2,
                       dynamics_buffer=2, policy_buffer=2, dynamics_clusters=1, policy_clusters=1, **{option: 0.01})
    problem = GPSProblem(env=pointmass.make_env(), conditions=jnp.zeros((2, 2)), cost_fn=pointmass.cost)
    with pytest.raises(ValueError, match=f"^config.{option}=0.01 needs problem.{scale} "):
        init_gps_state(problem, config, jax.random.PRNGKey(0))
    size = problem.conditions.shape[1] if option == "condition_jitter" else problem.env.dO
    init_gps_state(problem.replace(**{scale: jnp.ones(size)}), config, jax.random.PRNGKey(0))  # accepted
