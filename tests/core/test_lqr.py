"""gpsjax.core.lqr against independent numpy references: Riccati, a whole-trajectory QP and
Monte Carlo rollouts of the linear-Gaussian system (JAX runs in float32, numpy in
float64 on the same float32-rounded parameters)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import multivariate_normal

import builders
from gpsjax.core import lqr
from gpsjax.core.trajopt import augmented_cost

T, DX, DU = 10, 3, 2
DXU = DX + DU

# Compiled once per module: eager scans would recompile their bodies on every call.
backward = jax.jit(lqr.backward_pass, static_argnames="return_value")
forward = jax.jit(lqr.forward_pass)
kl_per_step = jax.jit(lqr.trajectory_kl)


def make_dynamics(rng, noise=0.02):
    return builders.random_dynamics(rng, T, DX, DU, noise)


def make_cost(rng):
    return builders.random_cost(rng, T, DXU)


def make_controller(rng, gain=0.3, cov_scale=0.2):
    return builders.random_controller(rng, T, DX, DU, gain, cov_scale)


jdyn, jcost, jctrl = builders.jax_dynamics, builders.jax_cost, builders.jax_controller
_f32, _spd = builders.f32, builders.spd


def np_riccati(Cm, cv, Fm, fv):
    """Finite-horizon affine LQR in (A, B, c) notation; returns K, k, S=Quu^-1, P, p."""
    A, B = Fm[:, :, :DX], Fm[:, :, DX:]
    P, p = np.zeros((DX, DX)), np.zeros(DX)
    out = {n: [] for n in ("K", "k", "S", "P", "p")}
    for t in reversed(range(T)):
        Cxx, Cxu, Cuu = Cm[t, :DX, :DX], Cm[t, :DX, DX:], Cm[t, DX:, DX:]
        cx, cu = cv[t, :DX], cv[t, DX:]
        if t == T - 1:  # no successor: the last dynamics are unused
            P, p = np.zeros((DX, DX)), np.zeros(DX)
        g = p + P @ fv[t]
        Qxx = Cxx + A[t].T @ P @ A[t]
        Quu = Cuu + B[t].T @ P @ B[t]
        Qux = Cxu.T + B[t].T @ P @ A[t]
        qx = cx + A[t].T @ g
        qu = cu + B[t].T @ g
        Quu_inv = np.linalg.inv(Quu)
        K = -Quu_inv @ Qux
        k = -Quu_inv @ qu
        P = Qxx - Qux.T @ Quu_inv @ Qux
        p = qx - Qux.T @ Quu_inv @ qu
        for n, v in zip(out, (K, k, Quu_inv, P, p)):
            out[n].append(v)
    return {n: np.stack(v[::-1]) for n, v in out.items()}


def np_rollouts(rng, ctrl, dyn, n):
    """n Monte Carlo trajectories: X [n, T, dX], U [n, T, dU]."""
    x = rng.multivariate_normal(dyn["x0_mean"], dyn["x0_cov"], size=n)
    X, U = [], []
    for t in range(T):
        u = x @ ctrl["K"][t].T + ctrl["k"][t] + rng.multivariate_normal(np.zeros(DU), ctrl["cov"][t], size=n)
        X.append(x)
        U.append(u)
        xu = np.concatenate([x, u], 1)
        x = xu @ dyn["Fm"][t].T + dyn["fv"][t] + rng.multivariate_normal(np.zeros(DX), dyn["cov"][t], size=n)
    return np.stack(X, 1), np.stack(U, 1)


def test_backward_pass_matches_numpy_riccati():
    rng = np.random.default_rng(0)
    dyn, cost = make_dynamics(rng), make_cost(rng)
    ctrl, non_pd, (Vxx, Vx) = backward(jcost(cost), jdyn(dyn), return_value=True)
    ref = np_riccati(cost["Cm"], cost["cv"], dyn["Fm"], dyn["fv"])
    assert not bool(non_pd)
    np.testing.assert_allclose(ctrl.K, ref["K"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ctrl.k, ref["k"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ctrl.cov, ref["S"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(Vxx, ref["P"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(Vx, ref["p"], rtol=1e-4, atol=1e-4)
    # The controller's derived factors are consistent.
    np.testing.assert_allclose(ctrl.chol @ jnp.swapaxes(ctrl.chol, -1, -2), ctrl.cov, atol=1e-5)
    np.testing.assert_allclose(ctrl.inv_cov @ ctrl.cov, np.broadcast_to(np.eye(DU), (T, DU, DU)), atol=1e-4)


def test_backward_pass_mean_is_the_open_loop_optimum():
    """From a fixed x0 the mean actions equal the minimiser of the whole-trajectory QP."""
    rng = np.random.default_rng(1)
    dyn, cost = make_dynamics(rng), make_cost(rng)
    ctrl, _ = backward(jcost(cost), jdyn(dyn))
    K, k = np.asarray(ctrl.K, np.float64), np.asarray(ctrl.k, np.float64)
    x = dyn["x0_mean"]
    u_lqr = []
    for t in range(T):
        u = K[t] @ x + k[t]
        u_lqr.append(u)
        x = dyn["Fm"][t] @ np.concatenate([x, u]) + dyn["fv"][t]
    # xu_t = M_t U + m_t for the stacked actions U [T*dU]; cost is quadratic in U.
    n = T * DU
    Mx, mx = np.zeros((DX, n)), dyn["x0_mean"].copy()
    H, g = np.zeros((n, n)), np.zeros(n)
    for t in range(T):
        Mu = np.zeros((DU, n))
        Mu[:, t * DU:(t + 1) * DU] = np.eye(DU)
        M = np.concatenate([Mx, Mu])
        m = np.concatenate([mx, np.zeros(DU)])
        H += M.T @ cost["Cm"][t] @ M
        g += M.T @ (cost["Cm"][t] @ m + cost["cv"][t])
        Mx = dyn["Fm"][t] @ M
        mx = dyn["Fm"][t] @ m + dyn["fv"][t]
    u_qp = np.linalg.solve(H, -g).reshape(T, DU)
    np.testing.assert_allclose(np.stack(u_lqr), u_qp, rtol=1e-3, atol=1e-4)


def test_backward_pass_with_kl_term_matches_blended_riccati():
    rng = np.random.default_rng(2)
    dyn, cost, anchor = make_dynamics(rng), make_cost(rng), make_controller(rng)
    eta = 0.7
    # -log anchor = 1/2 (G xu - k)^T P (G xu - k) + const with G = [-K, I].
    Cm_b, cv_b = cost["Cm"] / eta, cost["cv"] / eta
    Cm_b, cv_b = Cm_b.copy(), cv_b.copy()
    for t in range(T):
        G = np.concatenate([-anchor["K"][t], np.eye(DU)], 1)
        P = np.linalg.inv(anchor["cov"][t])
        Cm_b[t] += G.T @ P @ G
        cv_b[t] -= G.T @ P @ anchor["k"][t]
    ref = np_riccati(Cm_b, cv_b, dyn["Fm"], dyn["fv"])
    surrogate = augmented_cost(jcost(cost), jnp.float32(eta), jctrl(anchor))
    ctrl, non_pd = backward(surrogate, jdyn(dyn))
    assert not bool(non_pd)
    np.testing.assert_allclose(ctrl.K, ref["K"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ctrl.k, ref["k"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ctrl.cov, ref["S"], rtol=1e-4, atol=1e-6)


def test_forward_pass_matches_monte_carlo():
    rng = np.random.default_rng(3)
    dyn, ctrl = make_dynamics(rng, noise=0.05), make_controller(rng)
    traj = forward(jctrl(ctrl), jdyn(dyn))
    n = 40000
    X, U = np_rollouts(rng, ctrl, dyn, n)
    XU = np.concatenate([X, U], -1)  # [n, T, dXU]
    mean, cov = np.asarray(traj.mean, np.float64), np.asarray(traj.cov, np.float64)
    var = np.diagonal(cov, axis1=1, axis2=2)
    assert np.all(np.abs(XU.mean(0) - mean) <= 5 * np.sqrt(var / n))
    mc_cov = np.einsum("nti,ntj->tij", XU - mean, XU - mean) / n
    # Standard deviation of a Gaussian sample covariance entry (known mean).
    se = np.sqrt((var[:, :, None] * var[:, None, :] + cov**2) / n)
    assert np.all(np.abs(mc_cov - cov) <= 5 * se)
    # The marginals are far from trivial, so the check has teeth.
    assert np.max(np.abs(cov - cov[0])) > 50 * np.max(se)


def test_trajectory_kl_matches_monte_carlo():
    rng = np.random.default_rng(4)
    dyn = make_dynamics(rng)
    new, old = make_controller(rng), make_controller(rng)
    traj = forward(jctrl(new), jdyn(dyn))
    kl = np.asarray(kl_per_step(jctrl(new), jctrl(old), traj), np.float64)
    n = 40000
    X, U = np_rollouts(rng, new, dyn, n)
    # The dynamics and initial-state densities cancel in log new(tau) - log old(tau).
    log_ratio = np.zeros(n)
    for t in range(T):
        for c, sign in ((new, 1.0), (old, -1.0)):
            mean = X[:, t] @ c["K"][t].T + c["k"][t]
            log_ratio += sign * multivariate_normal(np.zeros(DU), c["cov"][t]).logpdf(U[:, t] - mean)
    se = log_ratio.std() / np.sqrt(n)
    assert abs(log_ratio.mean() - kl.sum()) < 4 * se
    assert kl.sum() > 20 * se
    same = kl_per_step(jctrl(new), jctrl(new), traj)
    np.testing.assert_allclose(same, 0.0, atol=1e-5)


def test_expected_cost_matches_monte_carlo():
    rng = np.random.default_rng(5)
    dyn, ctrl, cost = make_dynamics(rng, noise=0.05), make_controller(rng), make_cost(rng)
    jc = jcost(cost)
    traj = forward(jctrl(ctrl), jdyn(dyn))
    exp = np.asarray(lqr.expected_cost(traj, jc), np.float64)
    n = 40000
    X, U = np_rollouts(rng, ctrl, dyn, n)
    XU = np.concatenate([X, U], -1)
    samples = (
        0.5 * np.einsum("nti,tij,ntj->nt", XU, cost["Cm"], XU)
        + np.einsum("nti,ti->nt", XU, cost["cv"])
        + cost["cc"]
    )
    se = samples.std(0) / np.sqrt(n)
    assert np.all(np.abs(samples.mean(0) - exp) < 5 * se)
    np.testing.assert_allclose(
        lqr.estimate_cost(jctrl(ctrl), jdyn(dyn), jc), exp.sum(), rtol=1e-5
    )


def test_controller_log_prob_cost_is_negative_log_density():
    rng = np.random.default_rng(6)
    ctrl = make_controller(rng)
    q = lqr.controller_log_prob_cost(jctrl(ctrl), normalized=True)
    q_plain = lqr.controller_log_prob_cost(jctrl(ctrl))
    xu = rng.normal(size=(T, DXU))
    for quad, const in ((q, 0.0), (q_plain, None)):
        val = (
            0.5 * np.einsum("ti,tij,tj->t", xu, quad.Cm, xu)
            + np.einsum("ti,ti->t", xu, quad.cv)
            + np.asarray(quad.cc)
        )
        ref = np.array([
            -multivariate_normal(ctrl["K"][t] @ xu[t, :DX] + ctrl["k"][t], ctrl["cov"][t]).logpdf(xu[t, DX:])
            for t in range(T)
        ])
        if const is None:  # unnormalised: equal up to 1/2 log det(2 pi S)
            ref -= 0.5 * np.linalg.slogdet(2 * np.pi * ctrl["cov"])[1]
        np.testing.assert_allclose(val, ref, rtol=1e-4, atol=1e-4)


def test_backward_pass_flags_indefinite_quu_and_stays_finite():
    rng = np.random.default_rng(7)
    dyn, cost = make_dynamics(rng), make_cost(rng)
    cost["Cm"][:, DX:, DX:] = -np.eye(DU)
    cost["Cm"][:, :DX, DX:] = 0.0
    cost["Cm"][:, DX:, :DX] = 0.0
    ctrl, non_pd = backward(jcost(cost), jdyn(dyn))
    assert bool(non_pd)
    for leaf in jax.tree.leaves(ctrl):
        assert np.all(np.isfinite(leaf))
    assert np.all(np.linalg.eigvalsh(np.asarray(ctrl.cov, np.float64)) > 0)
    np.testing.assert_allclose(ctrl.chol @ jnp.swapaxes(ctrl.chol, -1, -2), ctrl.cov, rtol=1e-4, atol=1e-6)
    # A PD problem is not flagged.
    _, ok_non_pd = backward(jcost(make_cost(rng)), jdyn(dyn))
    assert not bool(ok_non_pd)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_safe_cholesky_repairs(bad):
    m = jnp.array([[1.0, 2.0], [2.0, 1.0]])  # eigenvalues 3, -1
    chol, repaired, failed = lqr.safe_cholesky(m)
    assert bool(failed)
    np.testing.assert_allclose(chol @ chol.T, repaired, rtol=1e-5)
    assert np.all(np.linalg.eigvalsh(np.asarray(repaired)) > 0)
    chol_bad, _, failed_bad = lqr.safe_cholesky(jnp.array([[1.0, bad], [bad, 1.0]]))
    assert bool(failed_bad) and np.all(np.isfinite(chol_bad))
    chol_ok, same, failed_ok = lqr.safe_cholesky(jnp.array([[2.0, 0.5], [0.5, 1.0]]))
    assert not bool(failed_ok)
    np.testing.assert_allclose(same, [[2.0, 0.5], [0.5, 1.0]])
