"""Tests of gpsjax.core.dynamics against independent truth (numpy least squares, known systems)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax.core import dynamics as Dy
from gpsjax.core import prior as P
from gpsjax.core.types import NormalInverseWishart

DX, DU, T = 3, 2, 6
NULL_NIW = NormalInverseWishart(mu0=jnp.zeros(6), Phi=jnp.zeros((6, 6)), m=jnp.zeros(()), n0=jnp.zeros(()))

_cond_fit = jax.jit(functools.partial(Dy.conditional_gaussian_fit, dim_in=4))
_update = jax.jit(P.update, static_argnames=("em_iterations",))


@jax.jit
def _fit_dynamics(X, U, valid, prior, strength):
    """What GPS does per condition: the prior's per-step NIW priors, then the fit."""
    step_priors = P.step_priors(prior, Dy.dynamics_points(X, U), valid.astype(X.dtype), strength)
    return Dy.fit_dynamics(X, U, valid, step_priors)


@jax.jit
def _fit_policy(X, U_policy, valid, prior, strength):
    step_priors = P.step_priors(prior, Dy.policy_points(X, U_policy), valid.astype(X.dtype), strength)
    return Dy.fit_policy_linearization(X, U_policy, valid, step_priors)


def _system(rng, variation):
    """x_{t+1} = A_t x_t + B_t u_t + c_t + L_t eps: A_t, B_t vary by ``variation`` over t."""
    A = 0.8 * np.eye(DX) + 0.2 * rng.normal(size=(DX, DX)) + variation * rng.normal(size=(T - 1, DX, DX))
    B = 0.5 * rng.normal(size=(DX, DU)) + variation * rng.normal(size=(T - 1, DX, DU))
    c = 0.3 * rng.normal(size=(T - 1, DX))
    L = np.tril(0.02 * rng.normal(size=(T - 1, DX, DX)), -1) + 0.05 * np.eye(DX)
    return A, B, c, L


def _rollouts(rng, system, m):
    A, B, c, L = system
    X = np.zeros((m, T, DX))
    U = rng.normal(size=(m, T, DU))
    X[:, 0] = np.array([0.5, -0.5, 1.0]) + 0.7 * rng.normal(size=(m, DX))
    for t in range(T - 1):
        eps = rng.normal(size=(m, DX))
        X[:, t + 1] = X[:, t] @ A[t].T + U[:, t] @ B[t].T + c[t] + eps @ L[t].T
    return X.astype(np.float32), U.astype(np.float32)


def _dynamics_prior(rng, system, trajectories=60, key=0):
    X, U = _rollouts(rng, system, trajectories)
    prior = P.init(trajectories, T - 1, 2 * DX + DU, 4)
    prior, info = _update(
        prior, Dy.dynamics_points(X, U), np.ones(trajectories, bool), jax.random.PRNGKey(key),
        em_iterations=10, min_points_per_cluster=100.0,
    )
    assert not info["failed"] and int(info["num_active"]) == 3
    return prior


def _true_Fm(system):
    A, B, _, _ = system
    return np.concatenate([A, B], axis=-1)


# --------------------------------------------------------------------------- joint fit


def test_dynamics_points_layout():
    X = np.arange(2 * T * DX, dtype=np.float32).reshape(2, T, DX)
    U = -np.arange(2 * T * DU, dtype=np.float32).reshape(2, T, DU)
    pts = np.asarray(Dy.dynamics_points(X, U))
    assert pts.shape == (2, T - 1, 2 * DX + DU)
    np.testing.assert_array_equal(pts[1, 2], np.concatenate([X[1, 2], U[1, 2], X[1, 3]]))


def test_null_prior_is_weighted_least_squares():
    rng = np.random.default_rng(0)
    q = 20
    z = rng.normal(size=(q, 4))
    y = z @ rng.normal(size=(4, 2)) + rng.normal(size=2) + 0.3 * rng.normal(size=(q, 2))
    w = rng.uniform(0.5, 2.0, size=q)
    # Invalid rows: zero weight and NaN, they must not enter.
    pts = np.concatenate([np.c_[z, y], np.full((3, 6), np.nan)]).astype(np.float32)
    wts = np.concatenate([w, np.zeros(3)]).astype(np.float32)
    F, f, cov, info = _cond_fit(pts, wts, NULL_NIW)
    assert not info["failed"]
    np.testing.assert_allclose(info["num_samples"], w.sum() ** 2 / (w**2).sum(), rtol=1e-5)
    # Independent truth: weighted least squares with intercept in float64.
    sw = np.sqrt(w)[:, None]
    coef, *_ = np.linalg.lstsq(np.c_[z, np.ones(q)] * sw, y * sw, rcond=None)
    np.testing.assert_allclose(F, coef[:4].T, atol=2e-4)
    np.testing.assert_allclose(f, coef[4], atol=2e-4)
    res = y - np.c_[z, np.ones(q)] @ coef
    np.testing.assert_allclose(cov, (res * w[:, None]).T @ res / w.sum(), atol=2e-4)


def test_collinear_inputs_in_float32():
    # A constant and a collinear input at scale 100: with only the absolute 1e-6 jitter
    # these float32 fits fail; the fit must stay finite and exact on the data (y is
    # linear in z).
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        z = 100.0 * rng.normal(size=(23, 4))
        z[:, 1] = 3.0
        z[:, 3] = 0.5 * z[:, 0]
        y = z @ rng.normal(size=(4, 2)) + 1.0
        F, f, cov, info = _cond_fit(np.c_[z, y].astype(np.float32), np.ones(23, np.float32), NULL_NIW)
        assert not info["failed"]
        res = y - (z @ np.asarray(F, np.float64).T + np.asarray(f))
        assert np.abs(res).max() < 1e-4 * np.abs(y).max()


def test_strong_prior_gives_the_prior_conditional():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(6, 6))
    sigma, mu0 = a @ a.T + np.eye(6), rng.normal(size=6)
    s = 1e7
    niw = NormalInverseWishart(mu0=jnp.asarray(mu0, jnp.float32), Phi=jnp.asarray(s * sigma, jnp.float32), m=jnp.asarray(s, jnp.float32), n0=jnp.asarray(s, jnp.float32))
    pts = (rng.normal(size=(23, 6)) * 3 + 5).astype(np.float32)  # data from elsewhere
    F, _, cov, info = _cond_fit(pts, np.ones(23, np.float32), niw)
    F_prior = np.linalg.solve(sigma[:4, :4], sigma[:4, 4:]).T
    np.testing.assert_allclose(F, F_prior, atol=1e-3)
    np.testing.assert_allclose(cov, sigma[4:, 4:] - F_prior @ sigma[:4, 4:], rtol=1e-3, atol=1e-3)
    assert not info["failed"]


def test_conditional_fit_recovers_linear_gaussian_system():
    rng = np.random.default_rng(2)
    q = 4000
    F_true, f_true = rng.normal(size=(2, 4)), rng.normal(size=2)
    L = np.array([[0.3, 0.0], [0.1, 0.2]])
    z = rng.normal(size=(q, 4)) * 2 + 1
    y = z @ F_true.T + f_true + rng.normal(size=(q, 2)) @ L.T
    F, f, cov, _ = jax.jit(functools.partial(Dy.conditional_gaussian_fit, dim_in=4))(
        np.c_[z, y].astype(np.float32), np.ones(q, np.float32), NULL_NIW
    )
    np.testing.assert_allclose(F, F_true, atol=0.02)
    np.testing.assert_allclose(f, f_true, atol=0.03)
    np.testing.assert_allclose(cov, L @ L.T, atol=0.01)


# --------------------------------------------------------------------------- dynamics


def test_fit_dynamics_recovers_time_varying_system():
    rng = np.random.default_rng(3)
    system = _system(rng, variation=0.3)
    prior = _dynamics_prior(rng, system)
    X, U = _rollouts(rng, system, 200)
    valid = np.ones(200, bool)
    valid[:5] = False
    X[:5, 2] = np.nan  # invalid samples holding NaN must not poison anything
    # A prior of strength s weighs like s samples of the (time-blended) mixture, so it
    # is kept weak here; its benefit is tested with few samples below.
    dyn, info = _fit_dynamics(X, U, valid, prior, 1e-2)
    assert not info["failed"]
    Fm, fv, cov = np.asarray(dyn.Fm), np.asarray(dyn.fv), np.asarray(dyn.cov)
    assert Fm.shape == (T, DX, DX + DU) and np.all(np.isfinite(Fm))
    np.testing.assert_allclose(Fm[:-1], _true_Fm(system), atol=0.03)
    np.testing.assert_allclose(fv[:-1], system[2], atol=0.03)
    L = system[3]
    np.testing.assert_allclose(cov[:-1], L @ np.swapaxes(L, -1, -2), atol=1e-3)
    np.testing.assert_array_equal(Fm[-1], Fm[-2])  # unused last step: a finite copy
    x0 = X[valid, 0].astype(np.float64)
    np.testing.assert_allclose(dyn.x0_mean, x0.mean(0), atol=1e-5)
    np.testing.assert_allclose(dyn.x0_cov, np.diag(x0.var(0)), atol=1e-5)


def test_prior_helps_with_few_samples():
    rng = np.random.default_rng(4)
    system = _system(rng, variation=0.03)
    prior = _dynamics_prior(rng, system)
    X, U = _rollouts(rng, system, 3)  # M = 3 < dX + dU: plain regression is underdetermined
    valid = np.ones(3, bool)
    err = {}
    for strength in (1e-6, 5.0):
        dyn, info = _fit_dynamics(X, U, valid, prior, strength)
        assert not info["failed"] and np.all(np.isfinite(np.asarray(dyn.cov)))
        err[strength] = np.abs(np.asarray(dyn.Fm)[:-1] - _true_Fm(system)).mean()
    assert err[5.0] < 0.1 and err[5.0] < 0.3 * err[1e-6], err


def test_fit_dynamics_vmaps_over_conditions():
    rng = np.random.default_rng(5)
    systems = [_system(rng, variation=0.2) for _ in range(2)]
    priors = [_dynamics_prior(rng, s, key=i) for i, s in enumerate(systems)]
    data = [_rollouts(rng, s, 3) for s in systems]
    valid = np.array([[True, True, True], [True, False, True]])
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *priors)
    X, U = np.stack([d[0] for d in data]), np.stack([d[1] for d in data])
    batched, binfo = jax.jit(jax.vmap(_fit_dynamics, in_axes=(0, 0, 0, 0, None)))(X, U, valid, stacked, 5.0)
    for i in range(2):
        single, sinfo = _fit_dynamics(X[i], U[i], valid[i], priors[i], 5.0)
        for a, b in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(batched)):
            np.testing.assert_allclose(np.asarray(b)[i], np.asarray(a), rtol=1e-4, atol=1e-5)
        assert bool(sinfo["failed"]) == bool(binfo["failed"][i])


# --------------------------------------------------------------------------- policy


def test_fit_policy_linearization_recovers_teacher():
    rng = np.random.default_rng(6)
    # Time-varying teacher, no prior yet (null prior): exact per-step regression.
    K_true, k_true = rng.normal(size=(T, DU, DX)), rng.normal(size=(T, DU))
    X = rng.normal(size=(10, T, DX)).astype(np.float32)
    U = (np.einsum("tux,mtx->mtu", K_true, X) + k_true).astype(np.float32)
    empty = P.init(8, T, DX + DU, 2)
    K, k, cov, info = _fit_policy(X, U, np.ones(10, bool), empty, 1.0)
    assert not info["failed"]
    np.testing.assert_allclose(K, K_true, atol=1e-3)
    np.testing.assert_allclose(k, k_true, atol=1e-3)
    assert np.abs(np.asarray(cov)).max() < 1e-4  # residual only: a linear teacher leaves none

    # Fixed teacher u = K x + k, prior from buffered teacher points: two samples
    # (fewer than dX + 1) recover it through the prior.
    Kc, kc = K_true[0], k_true[0]
    Xb = rng.normal(size=(8, T, DX)).astype(np.float32)
    prior, pinfo = _update(
        empty, Dy.policy_points(Xb, Xb @ Kc.T + kc), np.ones(8, bool), jax.random.PRNGKey(0),
        em_iterations=10, min_points_per_cluster=20.0,
    )
    assert not pinfo["failed"]
    X2 = np.concatenate([rng.normal(size=(2, T, DX)), np.full((8, T, DX), np.nan)]).astype(np.float32)
    valid = np.arange(10) < 2
    U2 = (X2 @ Kc.T + kc).astype(np.float32)
    K, k, cov, info = _fit_policy(X2, U2, valid, prior, 1.0)
    assert not info["failed"]
    np.testing.assert_allclose(K, np.broadcast_to(Kc, K.shape), atol=1e-3)
    np.testing.assert_allclose(k, np.broadcast_to(kc, k.shape), atol=1e-3)
    K_weak, _, _, _ = _fit_policy(X2, U2, valid, prior, 1e-6)
    assert np.abs(np.asarray(K_weak) - Kc).mean() > 100 * np.abs(np.asarray(K) - Kc).mean()
