"""The BADMM C-step's controller is the optimum of the whole-trajectory Lagrangian (14).

Truth, independent of gpsjax's LQR algebra: on a tiny linear-Gaussian system the
trajectory tau = (x_1, u_1, ..., x_T, u_T) is one joint Gaussian, built here in numpy as
an affine map of standard normal noise. The objective

    E[sum_t l_t(x_t, u_t) - lambda_t^T u_t] + sum_t nu_t E[KL(zeta_t(.|x) || pi_t(.|x))]
        + eta KL(zeta(tau) || anchor(tau))

is evaluated from those joint Gaussians with the textbook Gaussian KL over whole
vectors (the trajectory KL over all of tau, the policy KL over the joint of (x_t, u_t)),
then minimised over every K_t, k_t and Cholesky factor of Sigma_t by scipy's BFGS. With
a nu_t that varies over t (as BADMM's dual update makes it) and a non-zero lambda, the
C-step's solve at that eta must reach this optimum.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from gpsjax.core import trajopt
from gpsjax.core.lqr import backward_pass
from gpsjax.core.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost

T, DX, DU = 3, 2, 1
DXU = DX + DU


def _system(seed):
    rng = np.random.default_rng(seed)
    A = np.eye(DX) + 0.3 * rng.normal(size=(T, DX, DX))
    B = rng.normal(size=(T, DX, DU))
    c = 0.2 * rng.normal(size=(T, DX))
    W = np.stack([0.05 * np.eye(DX) + 0.02 * np.outer(v, v) for v in rng.normal(size=(T, DX))])
    m0, S0 = rng.normal(size=DX), 0.1 * np.eye(DX)
    G = rng.normal(size=(T, DXU, DXU))
    Cm = G @ np.swapaxes(G, -1, -2) + 0.5 * np.eye(DXU)
    cv = rng.normal(size=(T, DXU))

    def controller():
        L = np.tril(rng.normal(size=(T, DU, DU)), -1) + np.eye(DU) * rng.uniform(0.3, 1.0, size=(T, DU, 1))
        return rng.normal(size=(T, DU, DX)), rng.normal(size=(T, DU)), L @ np.swapaxes(L, -1, -2)

    return dict(A=A, B=B, c=c, W=W, m0=m0, S0=S0, Cm=Cm, cv=cv, anchor=controller(), policy=controller(),
                lam=rng.normal(size=(T, DU)), nu=np.array([0.3, 2.5, 0.04]), eta=0.7)


def _joint(sys, K, k, S):
    """Mean [T*DXU] and covariance of tau under controller (K, k, S) and the system."""
    # tau = mean + M eps, eps ~ N(0, I) stacked as [x0 noise, (u noise, x noise) per step].
    n_eps = DX + T * (DU + DX)
    x_mean, x_map = sys["m0"], np.zeros((DX, n_eps))
    x_map[:, :DX] = np.linalg.cholesky(sys["S0"])
    means, maps = [], []
    for t in range(T):
        u_mean = K[t] @ x_mean + k[t]
        u_map = K[t] @ x_map
        col = DX + t * (DU + DX)
        u_map[:, col:col + DU] += np.linalg.cholesky(S[t])
        means += [x_mean, u_mean]
        maps += [x_map, u_map]
        x_mean = sys["A"][t] @ x_mean + sys["B"][t] @ u_mean + sys["c"][t]
        x_map = sys["A"][t] @ x_map + sys["B"][t] @ u_map
        x_map[:, col + DU:col + DU + DX] += np.linalg.cholesky(sys["W"][t])
    M = np.concatenate(maps)
    return np.concatenate(means), M @ M.T


def _gaussian_kl(m1, S1, m2, S2):
    """KL(N(m1, S1) || N(m2, S2)), the textbook formula."""
    P2 = np.linalg.inv(S2)
    d = m2 - m1
    return 0.5 * (np.trace(P2 @ S1) + d @ P2 @ d - len(m1) + np.linalg.slogdet(S2)[1] - np.linalg.slogdet(S1)[1])


def _step_block(mean, cov, t):
    sl = slice(t * DXU, (t + 1) * DXU)
    return mean[sl], cov[sl, sl]


def _with_other_actions(sys, mean, cov, t, other):
    """Joint of (x_t, u_t) when x_t keeps its marginal and u_t | x_t follows ``other``."""
    m, S = _step_block(mean, cov, t)
    Ko, ko, So = other[0][t], other[1][t], other[2][t]
    mx, Sx = m[:DX], S[:DX, :DX]
    mu = Ko @ mx + ko
    Sxu = Sx @ Ko.T
    return np.concatenate([mx, mu]), np.block([[Sx, Sxu], [Sxu.T, Ko @ Sxu + So]])


def lagrangian(sys, K, k, S):
    mean, cov = _joint(sys, K, k, S)
    # An optional action-entropy bonus b sum_t H(u_t | x_t), H = 1/2 log|2 pi e S_t|.
    total = -sys.get("bonus", 0.0) * sum(0.5 * np.linalg.slogdet(2 * np.pi * np.e * S[t])[1] for t in range(T))
    for t in range(T):
        m, C = _step_block(mean, cov, t)
        total += 0.5 * np.trace(sys["Cm"][t] @ C) + 0.5 * m @ sys["Cm"][t] @ m + m @ sys["cv"][t]
        total -= sys["lam"][t] @ m[DX:]
        if sys["nu"] is not None:
            total += sys["nu"][t] * _gaussian_kl(m, C, *_with_other_actions(sys, mean, cov, t, sys["policy"]))
    anchor_mean, anchor_cov = _joint(sys, *sys["anchor"])
    return total + sys["eta"] * _gaussian_kl(mean, cov, anchor_mean, anchor_cov)


def _unpack(theta):
    K = theta[:T * DU * DX].reshape(T, DU, DX)
    k = theta[T * DU * DX:T * DU * (DX + 1)].reshape(T, DU)
    L = theta[T * DU * (DX + 1):].reshape(T, DU, DU)
    L = np.tril(L, -1) + np.einsum("tii->ti", np.exp(L))[..., None] * np.eye(DU)
    return K, k, L @ np.swapaxes(L, -1, -2)


def brute_force_optimum(sys):
    K, k, S = sys["anchor"]
    theta0 = np.concatenate([K.ravel(), k.ravel(), np.log(np.sqrt(S)).ravel()])  # DU = 1
    result = minimize(lambda th: lagrangian(sys, *_unpack(th)), theta0, method="BFGS",
                      options=dict(gtol=1e-9, maxiter=5000))
    return _unpack(result.x), result.fun


def _jax_problem(sys):
    """The system's cost, dynamics, anchor and policy as gpsjax structs (float32)."""
    f = lambda a: jnp.asarray(a, jnp.float32)
    Fm = np.concatenate([sys["A"], sys["B"]], axis=-1)
    dynamics = LinearGaussianDynamics(Fm=f(Fm), fv=f(sys["c"]), cov=f(sys["W"]), x0_mean=f(sys["m0"]),
                                      x0_cov=f(sys["S0"]))
    cost = QuadraticCost(Cm=f(sys["Cm"]), cv=f(sys["cv"]), cc=f(np.zeros(T)))
    anchor = LinearGaussianController.from_cov(*(f(a) for a in sys["anchor"]))
    policy = LinearGaussianController.from_cov(*(f(a) for a in sys["policy"]))
    return cost, dynamics, anchor, policy


def c_step(sys, value_scale=True):
    """gpsjax's solve of the Lagrangian at the system's eta (the dual search's inner step)."""
    f = lambda a: jnp.asarray(a, jnp.float32)
    cost, dynamics, anchor, policy = _jax_problem(sys)
    eta, lam, bonus = f(sys["eta"]), f(sys["lam"]), f(sys.get("bonus", 0.0))
    nu, policy = (None, None) if sys["nu"] is None else (f(sys["nu"]), policy)
    if value_scale:
        controller, kl, non_pd = trajopt._solve_at_eta(jnp.log(eta), cost, dynamics, anchor, nu, policy, lam,
                                                       bonus)
    else:  # the pre-fix solve: every step divided by its own eta + nu_t, V_{t+1} unscaled
        surrogate = trajopt.augmented_cost(cost, eta, anchor, nu=nu, policy=policy, lagrange=lam)
        controller, non_pd = backward_pass(surrogate, dynamics)
    assert not bool(non_pd)
    return tuple(np.asarray(a, np.float64) for a in (controller.K, controller.k, controller.cov))


def assert_c_step_is_optimal(sys):
    """gpsjax's controller equals the brute-force minimiser and reaches its objective."""
    (K_opt, k_opt, S_opt), best = brute_force_optimum(sys)
    K, k, S = c_step(sys)
    np.testing.assert_allclose(K, K_opt, rtol=2e-3, atol=2e-3)
    np.testing.assert_allclose(k, k_opt, rtol=2e-3, atol=2e-3)
    np.testing.assert_allclose(S, S_opt, rtol=2e-3, atol=1e-4)
    assert lagrangian(sys, K, k, S) <= best + 1e-4 * abs(best) + 1e-5


@pytest.mark.parametrize("seed", [0, 1])
def test_c_step_controller_is_the_lagrangian_optimum_with_time_varying_nu(seed):
    sys = _system(seed)
    assert_c_step_is_optimal(sys)


def test_unscaled_value_function_misses_the_optimum():
    """The check above can fail: the solve without the w_{t+1}/w_t scaling (what the code
    did before) lands measurably above the optimum on the same system."""
    sys = _system(0)
    _, best = brute_force_optimum(sys)
    K, k, S = c_step(sys, value_scale=False)
    assert lagrangian(sys, K, k, S) > best + 1e-2 * abs(best)


def test_constant_nu_needs_no_scaling():
    """With nu_t equal at every step the two solves coincide (the thesis' own case)."""
    sys = dict(_system(1), nu=np.full(T, 0.9))
    for a, b in zip(c_step(sys), c_step(sys, value_scale=False)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("eta", [0.7, 1e-6])
def test_c_step_with_an_entropy_bonus_is_the_optimum_of_the_bonused_objective(eta):
    """MDGPS' C-step (no nu term, KL to the anchor) with the entropy bonus b: the solve
    reaches the brute-force optimum of E[sum l - lambda u] - b sum_t H_t + eta KL. At a
    vanishing eta the covariance does not collapse to eta C_uu^-1 but stays at the
    max-entropy LQR's b Q_uu^-1 scale."""
    sys = dict(_system(0), nu=None, eta=eta, bonus=0.3)
    assert_c_step_is_optimal(sys)
    if eta < 1e-3:
        with_bonus, without = c_step(sys)[2], c_step(dict(sys, bonus=0.0))[2]
        assert np.all(with_bonus > 1e3 * without)


# --------------------------------------------------------------------------- covariance collapse


@pytest.mark.parametrize("bonus", [0.0, 0.02])
def test_badmm_covariance_collapses_without_an_entropy_bonus(bonus):
    """The loop C-step -> S-step covariance -> C-step, at the last step (V_T = 0, so its
    Q_uu is the cost's R plus the KL terms): with the policy and the anchor carrying the
    last controller's covariance Sigma_k (the S-step's closed form 3.5.2 returns it for
    one step), the max-entropy solution of (14) has
        Sigma_{k+1}^-1 = (R + (nu + eta) Sigma_k^-1) / (eta + nu + b).
    Without a bonus (b = 0, the thesis) the precision grows by R / (eta + nu) every
    iteration, without bound: the exploration noise shrinks like 1/sqrt(k), which is what
    the finger runs' ``controller_noise_std`` shows. With b > 0 it converges to the fixed
    point Sigma* = b R^-1 at the rate (eta + nu) / (eta + nu + b)."""
    from gpsjax.core import policy as policy_lib

    rng = np.random.default_rng(3)
    sys = _system(0)
    cost, dynamics, _, _ = _jax_problem(sys)
    R = sys["Cm"][-1][DX:, DX:]
    eta, nu = 1e-3, np.full(T, 5e-3)

    @jax.jit
    def iterate(K, k, cov):
        previous = LinearGaussianController.from_cov(K, k, cov)
        policy_cov = policy_lib.policy_covariance(previous.inv_cov[-1:], jnp.asarray(nu[-1:], jnp.float32))
        policy = LinearGaussianController.from_cov(K, k, jnp.broadcast_to(policy_cov, cov.shape))
        controller, _, non_pd = trajopt._solve_at_eta(jnp.log(jnp.float32(eta)), cost, dynamics, previous,
                                                      jnp.asarray(nu, jnp.float32), policy, None, jnp.float32(bonus))
        return controller, non_pd

    K, k = jnp.asarray(rng.normal(size=(T, DU, DX)), jnp.float32), jnp.asarray(rng.normal(size=(T, DU)), jnp.float32)
    cov = jnp.tile(jnp.eye(DU, dtype=jnp.float32) * 0.5, (T, 1, 1))
    precision = np.linalg.inv(np.asarray(cov[-1], np.float64))
    for _ in range(40):
        controller, non_pd = iterate(K, k, cov)
        assert not bool(non_pd)
        precision = (R + (nu[-1] + eta) * precision) / (eta + nu[-1] + bonus)  # the recursion, in float64
        np.testing.assert_allclose(np.asarray(controller.inv_cov[-1]), precision, rtol=2e-3)
        K, k, cov = controller.K, controller.k, controller.cov
    if bonus == 0.0:
        # 40 iterations: the precision has grown by 40 R / (eta + nu), the noise by ~sqrt(40) less.
        np.testing.assert_allclose(precision, np.linalg.inv(0.5 * np.eye(DU)) + 40 * R / (eta + nu[-1]), rtol=1e-6)
    else:
        np.testing.assert_allclose(np.asarray(cov[-1]), bonus * np.linalg.inv(R), rtol=2e-2)
