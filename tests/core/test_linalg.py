"""The CPU factorisations that replace LAPACK (gpsjax/core/linalg.py), and the hang they prevent.

Truth: numpy's LAPACK in float64 for the values; for the hang, the compiled programs
themselves (no LAPACK custom call may be left in the GPS iteration on CPU) and a stress
run in a subprocess with a timeout. The stress run's pattern (three threads keeping
programs with batched factorisations in flight) wedges jaxlib 0.10.2's CPU runtime within
seconds on a 2-core machine when it uses jnp.linalg.cholesky and
jax.scipy.linalg.solve_triangular (seen here, 2026-12-15: killed by `timeout 60`).
"""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax.core import linalg
from gpsjax.iteration.config import GPSConfig
from gpsjax.iteration.state import GPSProblem
from gpsjax.iteration.gps import gps_iteration, init_gps_state
from systems import point_mass, point_mass_cost

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _pd_batch(seed, batch, n):
    a = np.random.default_rng(seed).normal(size=(batch, n, n))
    return a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(n)


@pytest.mark.parametrize("n", [1, 3, 17])
def test_cholesky_matches_lapack(n):
    A = _pd_batch(n, 5, n)
    L = np.asarray(jax.jit(linalg.cholesky)(jnp.asarray(A, jnp.float32)))
    np.testing.assert_allclose(L, np.linalg.cholesky(A), rtol=2e-3, atol=2e-4)
    assert np.all(np.triu(L, 1) == 0)


def test_cholesky_of_a_non_pd_matrix_is_not_finite():
    A = np.diag([1.0, -1.0, 2.0]).astype(np.float32)
    assert not np.all(np.isfinite(np.asarray(linalg.cholesky(jnp.asarray(A)))))


def test_triangular_solves_match_numpy():
    A = _pd_batch(0, 4, 6)
    B = np.random.default_rng(1).normal(size=(4, 6, 3))
    chol = linalg.cholesky(jnp.asarray(A, jnp.float32))
    X = np.asarray(linalg.cho_solve(chol, jnp.asarray(B, jnp.float32)))
    np.testing.assert_allclose(X, np.linalg.solve(A, B), rtol=2e-3, atol=2e-3)


def test_gps_iteration_on_cpu_calls_no_lapack():
    """Every batched factorisation and solve of the iteration avoids LAPACK on CPU (the
    lowered program names each custom call it would make)."""
    config = GPSConfig(T=5, conditions=2, samples=3, dynamics_buffer=4, policy_buffer=4, dynamics_clusters=2,
                       policy_clusters=2, em_iterations=1, policy_hidden=(8,), policy_steps=2, policy_batch=4)
    problem = GPSProblem(env=point_mass(), conditions=jnp.zeros((2, 2)), cost_fn=point_mass_cost)
    state = init_gps_state(problem, config, jax.random.PRNGKey(0))
    for algorithm in ("badmm", "mdgps"):
        state = state.replace(config=state.config.replace(algorithm=algorithm))
        text = gps_iteration.lower(problem, state, jax.random.PRNGKey(1)).as_text()
        assert "lapack" not in text.lower(), algorithm


STRESS = textwrap.dedent("""
    import threading
    import jax, jax.numpy as jnp
    from gpsjax.core import linalg

    @jax.jit
    def program(a):
        c = linalg.cholesky(a)
        return c.sum() + linalg.solve_triangular(c, a, lower=True).sum() + linalg.cholesky(2.0 * a).sum()

    a = jax.random.normal(jax.random.PRNGKey(0), (8, 100, 20, 20))
    a = a @ jnp.swapaxes(a, -1, -2) + 20.0 * jnp.eye(20)
    program(a).block_until_ready()

    def work(offset):
        for i in range(60):
            program(a + i + offset).block_until_ready()

    threads = [threading.Thread(target=work, args=(k,)) for k in range(3)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    print("finished")
""")


def test_concurrent_factorisations_do_not_wedge_the_cpu_runtime():
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    result = subprocess.run([sys.executable, "-c", STRESS], env=env, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0 and "finished" in result.stdout, result.stderr[-2000:]


def test_tiny_training_run_finishes_in_a_subprocess(tmp_path):
    """The issue's tiny configuration (one sample, horizon 5; it hung most often) for
    several iterations in its own process with a timeout: a wedged runtime fails the
    test instead of the CI job."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", GPSJAX_COMPILE_CACHE="")
    result = subprocess.run(
        [sys.executable, os.path.join(ROOT, "scripts", "train.py"), "--task", "pointmass", "--iterations", "6",
         "--samples", "1", "--horizon", "5", "--test-conditions", "2", "--validation-conditions", "2",
         "--no-progress", "--output", str(tmp_path / "run")],
        env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "iteration 6:" in result.stdout
