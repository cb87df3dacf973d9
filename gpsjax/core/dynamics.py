"""Linear-Gaussian fits under a GMM-derived Normal-Inverse-Wishart prior (thesis 3.4).

Per time step, a joint Gaussian over [input; output] is fitted to that step's samples as
the MAP estimate under a given NIW prior (one per step; ``prior.step_priors`` makes them
from the GMM prior) and then conditioned on the input block. With inputs (x_t, u_t) and
output x_{t+1} this is the dynamics estimate d_t(x' | x, u); with input x_t and output E[pi_theta(u | o_t)] it is the
linearisation of the global policy pi_theta(u | x) used in the KL terms of thesis (12).
Follows cbfinn/gps ``gauss_fit_joint_prior``, ``DynamicsLRPrior`` and ``PolicyPriorGMM``.

Point layouts (the prior buffers must be filled with the same helpers):
  dynamics: ``dynamics_points(X, U)`` -> (x_t, u_t, x_{t+1}), D = dX + dU + dX;
  policy:   ``policy_points(X, U_policy)`` -> (x_t, pi(o_t)), D = dX + dU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gpsjax.core import linalg
from gpsjax.core.types import LinearGaussianDynamics, NormalInverseWishart, symmetrize


def dynamics_points(X: jax.Array, U: jax.Array) -> jax.Array:
    """X: [..., T, dX], U: [..., T or T-1, dU] -> [..., T-1, dX + dU + dX] tuples
    (x_t, u_t, x_{t+1}); an action at the last step (no successor) is dropped."""
    t = X.shape[-2]
    return jnp.concatenate([X[..., :-1, :], U[..., : t - 1, :], X[..., 1:, :]], axis=-1)


def policy_points(X: jax.Array, U_policy: jax.Array) -> jax.Array:
    """X: [..., T, dX], U_policy: [..., T, dU] policy mean actions -> [..., T, dX + dU]."""
    return jnp.concatenate([X, U_policy], axis=-1)


def _safe(x: jax.Array) -> jax.Array:
    return jnp.where(x > 0, x, 1.0)


def conditional_gaussian_fit(
    points: jax.Array,
    weights: jax.Array,
    prior: NormalInverseWishart,
    dim_in: int,
    regularization: float = 1e-6,
    relative_regularization: float = 1e-6,
):
    """Linear-Gaussian fit y ~ N(F z + f, cov) of points [z; y] under an NIW prior.

    The joint covariance is the cbfinn MAP form
      sigma = (n emp + Phi + n m / (n + m) (mu_hat - mu0)(mu_hat - mu0)^T) / (n + n0),
    with mu_hat, emp the weighted mean and (1/sum w normalised) covariance of the valid
    points and n their effective count (sum w)^2 / sum w^2 (= Q for equal weights, as
    cbfinn's dwts = 1/N). The mean is mu_hat, as cbfinn's (the thesis code shrank it
    toward the prior as (m mu0 + n0 mu_hat) / (m + n0), facts sheet §6; not reproduced).
    The input block gets regularization + relative_regularization * sigma_zz[i, i] on its diagonal: a
    ridge. This is not the reference's regulariser: cbfinn's ``sig_reg[it, it] = reg``
    assigns the scalar to every entry of the [x, u] block (numpy slice assignment), a
    rank-one all-ones term that lifts only the direction (1, ..., 1) and leaves a
    singular block singular; the ridge lifts every direction, which a float32 fit of
    constant or collinear inputs (joints at their limits) needs. The relative part is a
    ridge of 1e-6 in standardised units. Then
    F = sigma_zz^-1 sigma_zy (Cholesky), f = mu_y - F mu_z,
    cov = sigma_yy - sigma_yz sigma_zz^-1 sigma_zy. With a null prior
    (m = n0 = 0, Phi = 0) and tiny regularisation this is least squares with intercept,
    cov being the maximum-likelihood residual covariance.

    Args:
      points: [Q, D] rows [z (dim_in); y (D - dim_in)]; weights: [Q] (0 = invalid,
        such rows may hold NaN).
      prior: NIW over D (``prior.niw``); n0 should be >= 0.
      dim_in: static size of z.
    Returns:
      F [D-dim_in, dim_in], f [D-dim_in], cov [D-dim_in, D-dim_in] (symmetric, PSD up to
      round-off; not regularised), info {``failed`` [] bool, ``num_samples`` [] n}. On
      failure (no data and no prior, or a non-PD input block) F = 0, f = mu_y and cov =
      sigma_yy + regularization I, or 0 / I where even those are not finite.
    """
    d = points.shape[-1]
    dtype = points.dtype
    valid = jnp.all(jnp.isfinite(points), axis=-1) & jnp.isfinite(weights) & (weights > 0)
    w = jnp.where(valid, weights, 0.0).astype(dtype)
    pts = jnp.where(valid[:, None], points, 0.0)
    wsum = jnp.sum(w)
    wn = w / _safe(wsum)
    n = jnp.where(wsum > 0, wsum**2 / _safe(jnp.sum(w**2)), 0.0)
    mu_hat = wn @ pts
    diff = jnp.where(valid[:, None], pts - mu_hat, 0.0)
    emp = symmetrize((diff * wn[:, None]).T @ diff)

    m = jnp.asarray(prior.m, dtype)
    n0 = jnp.asarray(prior.n0, dtype)
    dev = mu_hat - prior.mu0
    shrink = n * m / _safe(n + m)
    sigma = (n * emp + prior.Phi + shrink * jnp.outer(dev, dev)) / _safe(n + n0)
    sigma = symmetrize(sigma)
    mu = mu_hat

    sig_zz = sigma[:dim_in, :dim_in]
    sig_zz = sig_zz + jnp.diag(regularization + relative_regularization * jnp.diagonal(sig_zz))
    sig_zy = sigma[:dim_in, dim_in:]
    sig_yy = sigma[dim_in:, dim_in:]
    chol = linalg.cholesky(sig_zz)
    half = linalg.solve_triangular(chol, sig_zy, lower=True)  # L^-1 sigma_zy
    F = linalg.solve_triangular(chol.T, half, lower=False).T
    f = mu[dim_in:] - F @ mu[:dim_in]
    cov = symmetrize(sig_yy - half.T @ half)

    ok = (n + n0 > 0) & jnp.all(jnp.isfinite(F)) & jnp.all(jnp.isfinite(f)) & jnp.all(jnp.isfinite(cov))
    d_out = d - dim_in
    eye_out = jnp.eye(d_out, dtype=dtype)
    fb_f = jnp.where(jnp.all(jnp.isfinite(mu[dim_in:])), mu[dim_in:], 0.0)
    fb_cov = sig_yy + regularization * eye_out
    fb_cov = jnp.where(jnp.all(jnp.isfinite(fb_cov)), fb_cov, eye_out)
    F = jnp.where(ok, F, 0.0)
    f = jnp.where(ok, f, fb_f)
    cov = jnp.where(ok, cov, fb_cov)
    return F, f, cov, {"failed": ~ok, "num_samples": n}


def _per_step_fit(points, weights, step_priors, dim_in, regularization):
    """points: [M, S, D], step_priors: NIW [S] -> per-step fits stacked over S."""
    fit = lambda pts, niw: conditional_gaussian_fit(pts, weights, niw, dim_in, regularization)
    return jax.vmap(fit, in_axes=(1, 0))(points, step_priors)


def fit_dynamics(
    X: jax.Array,
    U: jax.Array,
    valid: jax.Array,
    step_priors: NormalInverseWishart,
    regularization: float = 1e-6,
    min_initial_var: float = 1e-6,
):
    """Time-varying linear-Gaussian dynamics x_{t+1} ~ N(Fm_t [x_t; u_t] + fv_t, cov_t).

    Each step t < T-1 is fitted by ``conditional_gaussian_fit`` on that step's points
    (x_t, u_t, x_{t+1}) under ``step_priors[t]`` (``prior.step_priors`` of a dynamics
    prior on ``dynamics_points(X, U)``; a null prior gives plain regression). The unused
    last step T-1 is a copy of step T-2 (finite, so downstream sums stay finite).

    x0_mean / x0_cov: weighted mean and diag(max(var, min_initial_var)) of X[:, 0]
    (cbfinn ``_update_dynamics``; diagonal because M samples rarely determine a full
    dX x dX covariance). cbfinn's optional prior on x_0 from buffered samples is not
    used: every condition starts from one known state, so the samples' x_0 agree.

    Args:
      X: [M, T, dX] states; U: [M, T, dU] applied actions (the last is unused);
      valid: [M] bool sample mask (invalid samples may hold NaN);
      step_priors: NIW with a leading [T-1] axis, over D = dX + dU + dX.
    Returns:
      (LinearGaussianDynamics(Fm [T, dX, dX+dU], fv [T, dX], cov [T, dX, dX],
      x0_mean [dX], x0_cov [dX, dX]), info {``failed`` [] bool, ``failed_steps``
      [T-1] bool, ``num_samples`` []}).
    """
    dx = X.shape[-1]
    du = U.shape[-1]
    dtype = X.dtype
    w = valid.astype(dtype)
    Fm, fv, cov, info = _per_step_fit(dynamics_points(X, U), w, step_priors, dx + du, regularization)
    Fm = jnp.concatenate([Fm, Fm[-1:]], axis=0)
    fv = jnp.concatenate([fv, fv[-1:]], axis=0)
    cov = jnp.concatenate([cov, cov[-1:]], axis=0)

    x0 = X[:, 0, :]
    ok0 = valid & jnp.all(jnp.isfinite(x0), axis=-1)
    w0 = jnp.where(ok0, 1.0, 0.0).astype(dtype)
    x0 = jnp.where(ok0[:, None], x0, 0.0)
    n = jnp.sum(w0)
    x0_mean = w0 @ x0 / _safe(n)
    var = w0 @ (jnp.where(ok0[:, None], x0 - x0_mean, 0.0) ** 2) / _safe(n)
    x0_cov = jnp.diag(jnp.maximum(var, min_initial_var))

    dyn = LinearGaussianDynamics(Fm=Fm, fv=fv, cov=cov, x0_mean=x0_mean, x0_cov=x0_cov)
    failed_steps = info["failed"]
    return dyn, {
        "failed": jnp.any(failed_steps) | (n <= 0),
        "failed_steps": failed_steps,
        "num_samples": n,
    }


def fit_policy_linearization(
    X: jax.Array,
    U_policy: jax.Array,
    valid: jax.Array,
    step_priors: NormalInverseWishart,
    regularization: float = 1e-6,
):
    """Per-step linearisation pi_theta(u | x) ~ N(K_t x + k_t, cov_t) (thesis 3.4;
    cbfinn ``PolicyPriorGMM.fit``), from points (x_t, pi(o_t)) of the current samples
    under ``step_priors`` (``prior.step_priors`` of a policy prior on
    ``policy_points(X, U_policy)``).

    ``cov`` is only the fit residual (how far the policy mean is from linear in x,
    ~0 for a linear policy); the caller adds the policy's own covariance Sigma_pi, as
    cbfinn's ``pol_S += pol_sig``. ``regularization`` enters the x block only (cbfinn
    uses 1e-8 at t = 0 and 0 elsewhere).

    Args:
      X: [M, T, dX]; U_policy: [M, T, dU] policy mean actions at the sampled o_t;
      valid: [M] bool; step_priors: NIW with a leading [T] axis, over D = dX + dU.
    Returns:
      K [T, dU, dX], k [T, dU], cov [T, dU, dU], info {``failed`` [] bool,
      ``failed_steps`` [T] bool, ``num_samples`` [T]}.
    """
    dx = X.shape[-1]
    w = valid.astype(X.dtype)
    K, k, cov, info = _per_step_fit(policy_points(X, U_policy), w, step_priors, dx, regularization)
    return K, k, cov, {
        "failed": jnp.any(info["failed"]),
        "failed_steps": info["failed"],
        "num_samples": info["num_samples"],
    }
