"""Linear-Gaussian trajectory algebra: forward pass, max-entropy LQR backward pass, KL.

Every function is written for one condition (arrays ``[T, ...]``) and is pure, so that
callers can ``jit`` it and ``vmap`` it over conditions. Conventions (see
``gpsjax.core.types``): ``xu = [x; u]``, ``x = xu[:dX]``, ``u = xu[dX:]``; the dynamics
``x_{t+1} ~ N(Fm_t xu_t + fv_t, cov_t)`` of the last step are never used; the cost is
``1/2 xu^T Cm_t xu + xu^T cv_t + cc_t``.

Section and equation numbers refer to the thesis "Guided Policy Search for In-Hand
Manipulation" (section 3.4.1), which follows Levine & Abbeel (2014).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gpsjax.core import linalg

from gpsjax.core.types import (
    LinearGaussianController,
    LinearGaussianDynamics,
    QuadraticCost,
    TrajectoryDistribution,
    symmetrize,
)

# Relative diagonal margin of the fallback regularisation of a matrix that is not PD.
# Large enough that the shifted matrix factors in float32.
_REPAIR_MARGIN = 1e-4


def _gershgorin_shift(matrix: jax.Array) -> jax.Array:
    """Smallest diagonal shift that makes ``matrix`` [n, n] strictly diagonally dominant.

    A symmetric strictly diagonally dominant matrix with positive diagonal is PD, so the
    shift certifies positive definiteness without an eigendecomposition; the margin is
    relative to the largest diagonal entry so that it survives round-off.
    """
    abs_m = jnp.abs(matrix)
    diag = jnp.diagonal(matrix)
    off_diag_sum = jnp.sum(abs_m, axis=-1) - jnp.abs(diag)
    lower_bound = jnp.min(diag - off_diag_sum)
    scale = 1.0 + jnp.max(jnp.abs(diag))
    return jnp.maximum(0.0, -lower_bound) + _REPAIR_MARGIN * scale


def safe_cholesky(matrix: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Lower Cholesky factor of a symmetric matrix [n, n] that may not be PD.

    Returns ``(chol, repaired_matrix, failed)``: when the plain factorisation produces a
    non-finite value, ``matrix`` is shifted by a Gershgorin bound (``_gershgorin_shift``)
    and factored again, so ``chol`` is always finite for finite input and
    ``chol @ chol.T == repaired_matrix``. ``failed`` is a bool scalar.
    """
    matrix = symmetrize(matrix)
    chol = linalg.cholesky(matrix)
    failed = ~jnp.all(jnp.isfinite(chol))
    # Both branches are evaluated anyway under vmap, so compute the shift unconditionally.
    eye = jnp.eye(matrix.shape[-1], dtype=matrix.dtype)
    safe_input = jnp.where(jnp.isfinite(matrix), matrix, 0.0)
    shifted = safe_input + _gershgorin_shift(safe_input) * eye
    chol_shifted = linalg.cholesky(shifted)
    chol = jnp.where(failed, chol_shifted, chol)
    repaired = jnp.where(failed, shifted, matrix)
    return chol, repaired, failed


def forward_pass(
    controller: LinearGaussianController, dynamics: LinearGaussianDynamics
) -> TrajectoryDistribution:
    """Gaussian marginals of ``xu_t`` under ``controller`` and ``dynamics``.

    x_1 ~ N(x0_mean, x0_cov), u_t | x_t ~ N(K_t x_t + k_t, S_t),
    x_{t+1} | xu_t ~ N(Fm_t xu_t + fv_t, cov_t); the step from T is computed and dropped.

    Args:
      controller: K [T, dU, dX], k [T, dU], cov [T, dU, dU].
      dynamics: Fm [T, dX, dXU], fv [T, dX], cov [T, dX, dX], x0_mean [dX], x0_cov [dX, dX].

    Returns:
      TrajectoryDistribution with mean [T, dXU], cov [T, dXU, dXU].
    """

    def step(carry, inputs):
        mu_x, sigma_x = carry
        K, k, pol_cov, Fm, fv, dyn_cov = inputs
        mu_u = K @ mu_x + k
        sigma_xu = sigma_x @ K.T
        sigma_uu = K @ sigma_xu + pol_cov
        mu = jnp.concatenate([mu_x, mu_u])
        sigma = symmetrize(
            jnp.block([[sigma_x, sigma_xu], [sigma_xu.T, sigma_uu]])
        )
        mu_next = Fm @ mu + fv
        sigma_next = symmetrize(Fm @ sigma @ Fm.T + dyn_cov)
        return (mu_next, sigma_next), (mu, sigma)

    # The carry takes the inputs' common dtype (float32 controllers may meet float64
    # dynamics under jax_enable_x64).
    dtype = jnp.result_type(controller.K, controller.cov, dynamics.Fm, dynamics.cov, dynamics.x0_mean)
    init = (dynamics.x0_mean.astype(dtype), symmetrize(dynamics.x0_cov).astype(dtype))
    inputs = (controller.K, controller.k, controller.cov, dynamics.Fm, dynamics.fv, dynamics.cov)
    _, (mean, cov) = jax.lax.scan(step, init, inputs)
    return TrajectoryDistribution(mean=mean, cov=cov)


def backward_pass(
    cost: QuadraticCost,
    dynamics: LinearGaussianDynamics,
    *,
    value_scale: jax.Array | None = None,
    return_value: bool = False,
):
    """Maximum-entropy LQR backward pass (thesis 3.4.1, eq. 15 and the recursion below).

    Minimises ``E[sum_t cost_t] - H(trajectory)`` over linear-Gaussian controllers. With
    ``Q_t = cost_t + E[V_{t+1}(x_{t+1})]`` the solution is
    ``K_t = -Q_uu^{-1} Q_ux``, ``k_t = -Q_uu^{-1} Q_u`` (eq. 15) and the controller
    covariance ``S_t = Q_uu^{-1}`` (the max-entropy solution). ``V_t`` keeps only the
    quadratic and linear terms (constants do not change the controller).

    ``value_scale`` [T] (default ones) multiplies ``V_{t+1}`` inside ``Q_t``: it is the
    ratio ``w_{t+1} / w_t`` of the entropy weights when the objective is
    ``sum_t w_t (E[cost_t] - H_t)`` with cost_t already divided by w_t (the BADMM C-step,
    whose w_t = eta + nu_t varies over t; see ``trajopt.entropy_weights``). The value
    function returned is then the one of the scaled problem, V_t / w_t.

    When ``Q_uu`` is not positive definite at some step, that step uses a Gershgorin-
    shifted ``Q_uu`` (``safe_cholesky``) so the returned controller is finite and has a PD
    covariance, and ``non_pd`` is set: the caller should treat the solution as invalid
    (in the KL-constrained problem: raise eta).

    Args:
      cost: Cm [T, dXU, dXU], cv [T, dXU] (cc unused).
      dynamics: Fm [T, dX, dXU], fv [T, dX]; the covariances do not enter.
      value_scale: [T] or None; entry t scales V_{t+1} (the last entry is unused).
      return_value: also return the value function (static).

    Returns:
      ``(controller, non_pd)``, controller K [T, dU, dX], k [T, dU], cov/chol/inv_cov
      [T, dU, dU] (inv_cov = the possibly repaired Q_uu), ``non_pd`` a bool scalar; with
      ``return_value`` a third output ``(Vxx [T, dX, dX], Vx [T, dX])`` for
      ``V_t(x) = 1/2 x^T Vxx_t x + x^T Vx_t + const``.
    """
    dX = dynamics.Fm.shape[-2]

    def step(carry, inputs):
        Vxx_next, Vx_next = carry
        Cm, cv, Fm, fv, scale = inputs
        # At t = T the carry is zero, so the (unused) last dynamics contribute nothing.
        Vxx_next, Vx_next = scale * Vxx_next, scale * Vx_next
        Qm = symmetrize(Cm + Fm.T @ Vxx_next @ Fm)
        qv = cv + Fm.T @ (Vx_next + Vxx_next @ fv)
        Q_xx, Q_xu = Qm[:dX, :dX], Qm[:dX, dX:]
        Q_ux, Q_uu = Qm[dX:, :dX], Qm[dX:, dX:]
        Q_x, Q_u = qv[:dX], qv[dX:]

        # Factor the index-reversed Q_uu: if flip(Q_uu) = L L^T, then
        # Q_uu^-1 = C C^T with C = flip(L^-T) lower triangular, so one Cholesky gives
        # the covariance and its Cholesky factor without a second factorisation.
        chol_f, Q_uu_f, failed = safe_cholesky(Q_uu[::-1, ::-1])
        Q_uu = Q_uu_f[::-1, ::-1]
        eye = jnp.eye(Q_uu.shape[-1], dtype=Q_uu.dtype)
        inv_chol_f = linalg.solve_triangular(chol_f, eye, lower=True)
        chol_cov = inv_chol_f.T[::-1, ::-1]
        pol_cov = chol_cov @ chol_cov.T
        K = -pol_cov @ Q_ux
        k = -pol_cov @ Q_u

        Vxx = symmetrize(Q_xx + Q_xu @ K)
        Vx = Q_x + Q_xu @ k
        out = (K, k, pol_cov, chol_cov, Q_uu, failed, Vxx, Vx)
        return (Vxx, Vx), out

    dtype = jnp.result_type(cost.Cm, cost.cv, dynamics.Fm, dynamics.fv)
    zeros = (
        jnp.zeros((dX, dX), dtype=dtype),
        jnp.zeros((dX,), dtype=dtype),
    )
    T = cost.Cm.shape[0]
    if value_scale is None:
        value_scale = jnp.ones((T,), dtype=cost.Cm.dtype)
    value_scale = jnp.broadcast_to(jnp.asarray(value_scale, cost.Cm.dtype), (T,))
    inputs = (cost.Cm, cost.cv, dynamics.Fm, dynamics.fv, value_scale)
    _, (K, k, cov, chol, inv_cov, failed, Vxx, Vx) = jax.lax.scan(
        step, zeros, inputs, reverse=True
    )
    controller = LinearGaussianController(K=K, k=k, cov=cov, chol=chol, inv_cov=inv_cov)
    non_pd = jnp.any(failed)
    if return_value:
        return controller, non_pd, (Vxx, Vx)
    return controller, non_pd


def _log_det_from_chol(chol: jax.Array) -> jax.Array:
    """log det(A) [...] from the lower Cholesky factor of A [..., n, n]."""
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)


def trajectory_kl(
    new_controller: LinearGaussianController,
    old_controller: LinearGaussianController,
    new_traj: TrajectoryDistribution,
) -> jax.Array:
    """Per-step expected action KL, ``E_{x_t ~ new_traj}[KL(new(u|x_t) || old(u|x_t))]``: [T].

    When ``new_traj`` holds the marginals of ``new_controller`` (``forward_pass``) and both
    controllers share the dynamics and initial state, the trajectory KL factorises over
    time and ``sum(trajectory_kl(...)) = KL(new(tau) || old(tau))``; any other state
    marginal (e.g. the policy KL ``phi^theta_t`` under the local controller's
    trajectory, thesis 3.3) is also valid. With ``D = K_new - K_old``,
    ``d = k_new - k_old`` and the state marginal ``N(mu_x, Sigma_x)`` of ``new_traj``:
    ``1/2 [tr(S_o^-1 S_n) - dU + log|S_o| - log|S_n|
    + (D mu_x + d)^T S_o^-1 (D mu_x + d) + tr(D^T S_o^-1 D Sigma_x)]``.

    Args:
      new_controller, old_controller: K [T, dU, dX], k [T, dU], cov/chol/inv_cov [T, dU, dU].
      new_traj: the state marginals to average over: mean [T, dXU], cov [T, dXU, dXU].

    Returns:
      [T], clipped at 0 against round-off.
    """
    dU, dX = new_controller.K.shape[-2:]
    mu_x = new_traj.mean[:, :dX]
    sigma_x = new_traj.cov[:, :dX, :dX]
    prec_old = old_controller.inv_cov
    dK = new_controller.K - old_controller.K
    dk = new_controller.k - old_controller.k
    dmean = jnp.einsum("tux,tx->tu", dK, mu_x) + dk
    trace_term = jnp.einsum("tuv,tvu->t", prec_old, new_controller.cov)
    log_det_term = _log_det_from_chol(old_controller.chol) - _log_det_from_chol(
        new_controller.chol
    )
    mean_term = jnp.einsum("tu,tuv,tv->t", dmean, prec_old, dmean)
    spread_term = jnp.einsum("tux,tuv,tvy,tyx->t", dK, prec_old, dK, sigma_x)
    kl = 0.5 * (trace_term - dU + log_det_term + mean_term + spread_term)
    return jnp.maximum(kl, 0.0)


def expected_cost(traj: TrajectoryDistribution, cost: QuadraticCost) -> jax.Array:
    """``E[l_t(xu_t)]`` [T] under the Gaussian marginals (exact for a quadratic cost).

    ``cc_t + 1/2 tr(Cm_t Sigma_t) + 1/2 mu_t^T Cm_t mu_t + mu_t^T cv_t``.
    """
    mu, sigma = traj.mean, traj.cov
    return (
        cost.cc
        + 0.5 * jnp.einsum("tij,tji->t", cost.Cm, sigma)
        + 0.5 * jnp.einsum("ti,tij,tj->t", mu, cost.Cm, mu)
        + jnp.einsum("ti,ti->t", mu, cost.cv)
    )


def controller_log_prob_cost(
    controller: LinearGaussianController, *, normalized: bool = False
) -> QuadraticCost:
    """Quadratic form of ``-log controller(u|x)`` over ``xu``.

    ``1/2 (u - K x - k)^T S^-1 (u - K x - k)`` written as
    ``Cm = [[K^T P K, -K^T P], [-P K, P]]``, ``cv = [K^T P k; -P k]``,
    ``cc = 1/2 k^T P k`` with ``P = S^-1``. With ``normalized`` (static) ``cc`` also
    holds ``1/2 log det(2 pi S)``, so the form is exactly ``-log controller(u|x)``.

    Args:
      controller: K [T, dU, dX], k [T, dU], inv_cov/chol [T, dU, dU].

    Returns:
      QuadraticCost with Cm [T, dXU, dXU], cv [T, dXU], cc [T].
    """
    K, k, prec = controller.K, controller.k, controller.inv_cov
    PK = prec @ K  # [T, dU, dX]
    KtPK = jnp.swapaxes(K, -1, -2) @ PK
    Cm = jnp.concatenate(
        [
            jnp.concatenate([KtPK, -jnp.swapaxes(PK, -1, -2)], axis=-1),
            jnp.concatenate([-PK, prec], axis=-1),
        ],
        axis=-2,
    )
    Pk = jnp.einsum("tuv,tv->tu", prec, k)
    cv = jnp.concatenate([jnp.einsum("tux,tu->tx", K, Pk), -Pk], axis=-1)
    cc = 0.5 * jnp.einsum("tu,tu->t", k, Pk)
    if normalized:
        dU = k.shape[-1]
        cc = cc + 0.5 * (dU * jnp.log(2.0 * jnp.pi) + _log_det_from_chol(controller.chol))
    return QuadraticCost(Cm=symmetrize(Cm), cv=cv, cc=cc)


def estimate_cost(
    controller: LinearGaussianController,
    dynamics: LinearGaussianDynamics,
    cost: QuadraticCost,
) -> jax.Array:
    """Expected total cost [] of ``controller`` under ``dynamics`` (Laplace estimate)."""
    return jnp.sum(expected_cost(forward_pass(controller, dynamics), cost))
