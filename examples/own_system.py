#!/usr/bin/env python
"""GPS on your own system: a 2-link planar arm in its own MJCF, its own cost, and a loop
over the jitted gps_iteration, printing the cost as it falls.

    python examples/own_system.py    # 73 s on a 2-core CPU (most of it compiling), 0.8 deg final error
    python examples/own_system.py --iterations 3 --horizon 10 --samples 4 --policy-steps 20

make_environment's generic defaults: the state x (what the local controllers and the cost
see) and the policy's observation are [qpos, qvel]; a condition is an initial qpos. The
torque limits are the MJCF's own ctrlrange.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax import GPSConfig, GPSProblem, evaluate, gps_iteration, init_gps_state, load_model, make_environment

ARM = """
<mujoco model="two_link_arm">
  <option timestep="0.01"><flag contact="disable" gravity="disable"/></option>
  <worldbody>
    <body name="upper">
      <joint name="shoulder" type="hinge" axis="0 0 1" damping="0.05"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.02" mass="0.5"/>
      <body name="fore" pos="0.3 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" damping="0.05"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.02" mass="0.3"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" ctrlrange="-1 1"/>
    <motor joint="elbow" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""
TARGET = jnp.array([0.8, -0.6])  # joint angles to reach and hold (rad)


def cost(x, u):
    """l(x, u) with x = [qpos (2), qvel (2)]: reach the target angles at rest, gently."""
    return jnp.sum((x[:2] - TARGET) ** 2) + 0.01 * jnp.sum(x[2:] ** 2) + 1e-3 * jnp.sum(u ** 2)


def main(argv=None) -> list[float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=8)
    parser.add_argument("--horizon", type=int, default=30, help="control steps T (5 physics steps each)")
    parser.add_argument("--conditions", type=int, default=2)
    parser.add_argument("--samples", type=int, default=8)
    parser.add_argument("--policy-steps", type=int, default=200)
    args = parser.parse_args(argv)

    mj_model, mjx_model = load_model(ARM)
    env = make_environment(mj_model, mjx_model, substeps=5)
    conditions = jnp.asarray(np.random.default_rng(0).uniform(-0.3, 0.3, (args.conditions, 2)), jnp.float32)
    config = GPSConfig(T=args.horizon, conditions=args.conditions, samples=args.samples, policy_hidden=(32,),
                       policy_steps=args.policy_steps, policy_batch=32, dynamics_clusters=2, policy_clusters=2,
                       dynamics_buffer=4 * args.samples, policy_buffer=4 * args.samples, init_var=0.1, kl_step=1.0,
                       dynamics_prior_strength=1.0)
    problem = GPSProblem(env=env, conditions=conditions, cost_fn=cost)
    state = init_gps_state(problem, config, jax.random.PRNGKey(0))  # zero-gain start, noise init_var I

    costs = []
    for i in range(args.iterations):
        state, metrics = gps_iteration(problem, state, jax.random.PRNGKey(i + 1))  # one compiled program
        costs.append(float(np.mean(metrics["sample_cost"])))
        print(f"iteration {i + 1}: mean sample cost {costs[-1]:.3f}", flush=True)

    result = evaluate(problem, state, conditions)  # noise-free, mean actions
    for name in ("local", "policy_train"):
        final = np.asarray(result[name].X[:, 0, -1, :2])
        error = np.degrees(np.abs(final - np.asarray(TARGET)).mean())
        print(f"{name}: cost {float(np.mean(result[f'{name}_cost'])):.3f}, final joint error {error:.2f} deg")
    return costs


if __name__ == "__main__":
    main()
