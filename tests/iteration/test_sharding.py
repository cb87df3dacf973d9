"""A sharded gps_iteration equals an unsharded one (4 forced CPU devices).

Runs in a subprocess because the device count is fixed when JAX starts."""

import json
import os
import subprocess
import sys
import textwrap
import pytest

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

SCRIPT = textwrap.dedent("""
    import json, jax, jax.numpy as jnp, numpy as np
    import gpsjax
    from gpsjax.iteration import sharding
    from gpsjax.iteration.config import GPSConfig
    from gpsjax.iteration.gps import GPSProblem, gps_iteration, init_gps_state
    from tasks import pointmass

    assert len(jax.devices()) == 4, jax.devices()
    ITERATIONS = 1
    config = GPSConfig(T=10, conditions=4, samples=4, policy_hidden=(8,), policy_steps=10, policy_batch=16,
                       dynamics_clusters=2, policy_clusters=2, dynamics_buffer=8, policy_buffer=8,
                       em_iterations=2, init_var=0.1, kl_step=1.0, dynamics_prior_strength=1.0)
    problem = GPSProblem(env=pointmass.make_env(), conditions=jnp.asarray(pointmass.TASK.training_conditions(0, 4)),
                         cost_fn=pointmass.cost)
    state = init_gps_state(problem, config, jax.random.PRNGKey(0))
    mesh = sharding.usable_mesh(4)
    runs = {}
    for name, (p, s) in {"single": (problem, state),
                         "sharded": (sharding.shard_problem(problem, mesh), sharding.shard_state(state, mesh))}.items():
        for i in range(ITERATIONS):
            s, metrics = gps_iteration(p, s, jax.random.PRNGKey(i))
        runs[name] = (s, metrics)
    devices = len(runs["sharded"][0].controllers.K.sharding.device_set)
    # place_state (run on every fresh or restored state) keeps a sharded state's placement,
    # and puts an uncommitted leaf beside it, on the same devices.
    from gpsjax.iteration.gps import place_state
    sharded = sharding.shard_state(state, mesh)
    placed = place_state(sharded.replace(iteration=np.int32(3)))
    kept = placed.controllers.K.sharding == sharded.controllers.K.sharding
    beside = placed.iteration.sharding.device_set == sharded.controllers.K.sharding.device_set
    assert kept and beside, (placed.controllers.K.sharding, placed.iteration.sharding)
    # Initial states settled once are per condition: spread like the conditions.
    settled = sharding.shard_problem(problem.with_initial_states(), mesh)
    assert settled.initial_states.sharding == settled.conditions.sharding, settled.initial_states.sharding
    assert len(settled.initial_states.sharding.device_set) == 4
    a, b = jax.device_get(runs["single"]), jax.device_get(runs["sharded"])
    diff = max(float(np.max(np.abs(x - y))) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
               if np.issubdtype(np.asarray(x).dtype, np.floating))
    scale = max(float(np.max(np.abs(x))) for x in jax.tree.leaves(a[1]))
    print(json.dumps({"devices": devices, "diff": diff, "scale": scale,
                      "cost_single": np.asarray(a[1]["sample_cost"]).tolist(),
                      "cost_sharded": np.asarray(b[1]["sample_cost"]).tolist()}))
""")


def test_sharded_iteration_equals_unsharded():
    # Beside conftest's fast-compile flags, not instead of them (two iterations to compile).
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT, XLA_FLAGS=flags)
    result = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, cwd=ROOT,
                            timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["devices"] == 4  # the per-condition state really is spread over 4 devices
    assert report["cost_sharded"] == report["cost_single"] or all(
        abs(x - y) <= 1e-4 * max(1.0, abs(x)) for x, y in zip(report["cost_single"], report["cost_sharded"]))
    # Same program up to the order of floating-point reductions (one iteration: over
    # several, the float32 dual search amplifies reduction-order differences in eta).
    assert report["diff"] <= 1e-3 * max(1.0, report["scale"]), report
