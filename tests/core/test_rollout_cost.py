"""Batched rollouts and the autodiff cost expansion, against hand-written numpy truth."""

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax.core.cost import quadratic_expansion, trajectory_costs
from gpsjax.core.rollout import exploration_noise, rollout_controllers, rollout_policy
from gpsjax.core.types import LinearGaussianController
from systems import lqr_optimum, point_mass, point_mass_cost, point_mass_matrices

T, N, M = 12, 3, 5


def _controllers(key):
    k1, k2 = jax.random.split(key)
    K = 0.3 * jax.random.normal(k1, (N, T, 2, 4))
    k = jax.random.normal(k2, (N, T, 2))
    cov = jnp.broadcast_to(jnp.diag(jnp.array([0.04, 0.09])), (N, T, 2, 2))
    return LinearGaussianController.from_cov(K, k, cov)


def test_rollout_matches_numpy_loop_and_shapes():
    env = point_mass(force_limit=1.5)
    conditions = jnp.array([[0.0, 0.0], [1.0, -1.0], [-0.5, 0.2]])
    controllers = _controllers(jax.random.PRNGKey(0))
    noise = exploration_noise(jax.random.PRNGKey(1), (N, M, T, 2))
    samples = jax.jit(rollout_controllers, static_argnums=())(env, conditions, controllers, noise)
    assert samples.X.shape == (N, M, T, 4) and samples.U.shape == (N, M, T, 2)
    assert samples.O.shape == (N, M, T, 6) and samples.valid.shape == (N, M)
    assert bool(samples.valid.all())
    A, B = point_mass_matrices()
    K, k, chol = (np.asarray(a) for a in (controllers.K, controllers.k, controllers.chol))
    for n in range(N):
        for m in range(M):
            x = np.concatenate([np.asarray(conditions[n]), np.zeros(2)])
            for t in range(T):
                np.testing.assert_allclose(samples.X[n, m, t], x, rtol=1e-4, atol=1e-4)
                u = np.clip(K[n, t] @ x + k[n, t] + chol[n, t] @ np.asarray(noise[n, m, t]), -1.5, 1.5)
                np.testing.assert_allclose(samples.U[n, m, t], u, rtol=1e-4, atol=1e-4)
                x = A @ x + B @ u
    assert float(jnp.abs(samples.U).max()) <= 1.5 + 1e-6  # the recorded action is the applied one


def test_diverged_rollout_is_flagged_and_zeroed():
    env = point_mass()
    conditions = jnp.array([[0.0, 0.0], [jnp.nan, 0.0], [0.1, 0.1]])
    controllers = _controllers(jax.random.PRNGKey(2))
    samples = rollout_controllers(env, conditions, controllers, jnp.zeros((N, M, T, 2)))
    assert samples.valid.tolist() == [[True] * M, [False] * M, [True] * M]
    assert bool(jnp.isfinite(samples.X).all())


def test_policy_rollout_uses_observation():
    env = point_mass()
    conditions = jnp.array([[0.3, -0.2]])
    samples = rollout_policy(env, conditions, lambda o: -o[:2], jnp.zeros((1, 2, T, 2)))
    np.testing.assert_allclose(samples.U[0, 0], -np.tanh(2.0 * np.asarray(samples.X[0, 0, :, :2])),
                               rtol=1e-5, atol=1e-6)


def test_smoothed_noise_has_unit_variance_and_is_correlated():
    noise = exploration_noise(jax.random.PRNGKey(3), (200, 50, 2), smooth=True, sigma=2.0)
    assert abs(float(noise.std()) - 1.0) < 0.05
    lag1 = float(jnp.mean(noise[:, 1:] * noise[:, :-1]))
    assert lag1 > 0.5  # white noise would give ~0


def test_quadratic_expansion_is_exact_for_quadratic_cost():
    key = jax.random.PRNGKey(4)
    X = jax.random.normal(key, (M, T, 4))
    U = jax.random.normal(jax.random.fold_in(key, 1), (M, T, 2))
    valid = jnp.array([True, True, False, True, True])
    X = X.at[2].set(jnp.nan)  # an invalid sample must not leak
    cost = quadratic_expansion(point_mass_cost, X, U, valid)
    # Hand-derived expansion of |p - target|^2 + w |u|^2 in xu = [p, v, u].
    Cm = np.zeros((6, 6))
    Cm[:2, :2] = 2 * np.eye(2)
    Cm[4:, 4:] = 2 * 0.01 * np.eye(2)
    target = np.array([0.5, -0.3])
    cv = np.concatenate([-2 * target, np.zeros(4)])
    np.testing.assert_allclose(cost.Cm, np.broadcast_to(Cm, (T, 6, 6)), atol=1e-5)
    np.testing.assert_allclose(cost.cv, np.broadcast_to(cv, (T, 6)), atol=1e-4)
    np.testing.assert_allclose(cost.cc, np.full(T, target @ target), atol=1e-4)
    # And it reproduces the cost at arbitrary points.
    xu = np.asarray(jnp.concatenate([X[0], U[0]], -1))
    quad = 0.5 * np.einsum("ti,tij,tj->t", xu, np.asarray(cost.Cm), xu) + np.einsum("ti,ti->t", xu, cost.cv) + cost.cc
    np.testing.assert_allclose(quad, trajectory_costs(point_mass_cost, X[0], U[0]), rtol=1e-4, atol=1e-4)


def test_lqr_optimum_reference_is_a_minimum():
    """The numpy Riccati reference (used by the end-to-end tests) beats perturbed gains."""
    x0 = np.array([0.2, 0.4, 0.0, 0.0])
    best, K, k = lqr_optimum(x0, T)
    A, B = point_mass_matrices()

    def simulate(K, k):
        x, total = x0.copy(), 0.0
        for t in range(T):
            u = K[t] @ x + k[t]
            total += float(point_mass_cost(jnp.asarray(x), jnp.asarray(u)))
            x = A @ x + B @ u
        return total

    np.testing.assert_allclose(simulate(K, k), best, rtol=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(5):
        assert simulate(K, k + 0.05 * rng.normal(size=k.shape)) > best


def test_record_hook_keeps_every_state_and_the_last():
    # record(sim_state) sees the state before each of the T actions and the one after the
    # last: [T + 1], the first T equal to X, the last one the numpy step of the last action.
    # A diverged rollout's record is left as simulated, while its Samples are zeroed.
    env = point_mass(force_limit=1.5)
    conditions = jnp.array([[0.0, 0.0], [1.0, -1.0], [jnp.nan, 0.0]])
    controllers = _controllers(jax.random.PRNGKey(3))
    noise = exploration_noise(jax.random.PRNGKey(4), (N, M, T, 2))
    from gpsjax.core.rollout import linear_gaussian_action, rollout
    samples, recorded = jax.jit(
        lambda c, k, e: rollout(env, c, linear_gaussian_action, e, k, record=lambda s: {"x": env.state(env.params, s)})
    )(conditions, controllers, noise)
    assert recorded["x"].shape == (N, M, T + 1, 4)
    np.testing.assert_array_equal(recorded["x"][:2, :, :T], samples.X[:2])
    A, B = point_mass_matrices()
    last = np.einsum("ij,nmj->nmi", A, np.asarray(samples.X[:2, :, -1])) + np.einsum(
        "ij,nmj->nmi", B, np.asarray(samples.U[:2, :, -1]))
    np.testing.assert_allclose(recorded["x"][:2, :, T], last, rtol=1e-4, atol=1e-4)
    assert samples.valid.tolist()[2] == [False] * M and bool(jnp.isnan(recorded["x"][2]).any())
