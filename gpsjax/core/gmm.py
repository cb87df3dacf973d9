"""Gaussian mixtures fitted by EM, and the GMM-based Normal-Inverse-Wishart prior.

The thesis (section 3.4) fits a mixture of Gaussians to tuples (x_t, u_t, x_{t+1}) from
the current and earlier samples and turns it into a Normal-Inverse-Wishart prior for each
time step's linear-Gaussian dynamics fit; the same construction, on points
(x_t, E[pi_theta(u | o_t)]), gives the prior of the policy linearisation. This module
holds the mixture (``gmm_init``, ``gmm_em``), the query that turns it into a prior
(``gmm_posterior_weights``, ``niw_prior_from_gmm``). The buffer of recent trajectories the
mixture is fitted on, and the per-step priors GPS asks of it, are ``gpsjax.core.prior``.

Static shapes throughout: a mixture always has K components (the static maximum); a
component whose log-weight is ``-inf`` is *inactive* (not part of the mixture, its mean
and covariance are finite placeholders). This is how the cbfinn/gps rule
K = max(2, min(max_clusters, floor(num_points / min_points_per_cluster))) is followed
with a fixed K. Points carry weights; a point with weight 0 (or any non-finite entry)
is invalid and can hold anything, NaN included, without changing a result.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from gpsjax.core import linalg

from gpsjax.core.types import GaussianMixture, NormalInverseWishart, symmetrize


# --------------------------------------------------------------------------- helpers


def _sanitize(points: jax.Array, weights: jax.Array):
    """points: [P, D], weights: [P] -> (points with invalid rows zeroed, weights, valid).

    ``jnp.where`` rather than multiplication: 0 * NaN would still be NaN.
    """
    valid = jnp.all(jnp.isfinite(points), axis=-1) & jnp.isfinite(weights) & (weights > 0)
    points = jnp.where(valid[:, None], points, 0.0)
    weights = jnp.where(valid, weights, 0.0).astype(points.dtype)
    return points, weights, valid


def _safe(x: jax.Array) -> jax.Array:
    """A denominator that is never 0 (the caller masks the result where x was 0)."""
    return jnp.where(x > 0, x, 1.0)


def _weighted_moments(points: jax.Array, weights: jax.Array):
    """Sanitised points [P, D], weights [P] -> mean [D], covariance [D, D], total weight []."""
    total = jnp.sum(weights)
    mean = weights @ points / _safe(total)
    diff = jnp.where(weights[:, None] > 0, points - mean, 0.0)
    cov = (diff * weights[:, None]).T @ diff / _safe(total)
    return mean, symmetrize(cov), total


def _eye_like(d: int, dtype) -> jax.Array:
    return jnp.eye(d, dtype=dtype)


def _jitter(global_cov: jax.Array, regularization, relative_regularization) -> jax.Array:
    """Diagonal [D, D] added to every covariance: ``regularization`` (absolute, as cbfinn)
    plus ``relative_regularization`` times each dimension's data variance. The relative
    part is what keeps float32 Cholesky factors finite when dimensions are constant or
    exactly collinear at scales far from 1 (Cholesky's success depends on the
    diagonally scaled condition number, which this bounds)."""
    return jnp.diag(regularization + relative_regularization * jnp.diagonal(global_cov))


def _tree_where(cond: jax.Array, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(cond, x, y), a, b)


def _is_active(gmm: GaussianMixture) -> jax.Array:
    return jnp.isfinite(gmm.log_weights)


def _component_log_densities(gmm: GaussianMixture, points: jax.Array) -> jax.Array:
    """log N(points_p | mean_k, cov_k): [P, K]; -inf for a component whose covariance is
    not positive definite (so it takes no responsibility and gets reseeded)."""
    d = points.shape[-1]
    chol = linalg.cholesky(gmm.covs)
    diag = jnp.diagonal(chol, axis1=-2, axis2=-1)
    ok = jnp.all(jnp.isfinite(chol), axis=(-2, -1)) & jnp.all(diag > 0, axis=-1)
    chol = jnp.where(ok[:, None, None], chol, _eye_like(d, points.dtype))
    # L^-1 once per component, then one matrix product over all points: a triangular solve
    # with P right-hand sides is D sequential passes over a [D, P] block (on CPU a
    # substitution loop, linalg.py), memory-bound at buffer sizes (15,000 points of D = 80
    # on finger); the product reads the points once. Same accuracy here (float32, against
    # float64 densities: tests/core/test_gmm.py).
    inverse = linalg.solve_triangular(chol, jnp.broadcast_to(_eye_like(d, points.dtype), chol.shape), lower=True)

    def one(mean, inverse_lower, lower):
        whitened = (points - mean) @ inverse_lower.T  # [P, D]: L^-1 (x_p - mean)
        half_logdet = jnp.sum(jnp.log(jnp.diagonal(lower)))
        return -0.5 * (jnp.sum(whitened**2, axis=1) + d * math.log(2 * math.pi)) - half_logdet

    logn = jax.vmap(one)(gmm.means, inverse, chol).T
    return jnp.where(ok[None, :], logn, -jnp.inf)


def _e_step(gmm: GaussianMixture, points: jax.Array, valid: jax.Array):
    """Sanitised points [P, D] -> (log p(x_p) [P], responsibilities [P, K]).

    Responsibilities are 0 for invalid points and for points no component explains
    (log p = -inf), instead of the NaN that -inf - (-inf) would give.
    """
    active = _is_active(gmm)
    log_obs = jnp.where(active[None, :], gmm.log_weights[None, :] + _component_log_densities(gmm, points), -jnp.inf)
    log_p = jax.nn.logsumexp(log_obs, axis=1)
    row_ok = valid & jnp.isfinite(log_p)
    resp = jnp.where(row_ok[:, None], jnp.exp(log_obs - jnp.where(row_ok, log_p, 0.0)[:, None]), 0.0)
    return log_p, resp


def _mean_log_likelihood(log_p: jax.Array, weights: jax.Array) -> jax.Array:
    total = jnp.sum(weights)
    ll = jnp.sum(jnp.where(weights > 0, weights * log_p, 0.0)) / _safe(total)
    return jnp.where(total > 0, ll, -jnp.inf)


def _mixture_is_finite(gmm: GaussianMixture) -> jax.Array:
    # Inactive components legitimately carry log-weight -inf.
    return (
        jnp.all(~jnp.isnan(gmm.log_weights) & (gmm.log_weights < jnp.inf))
        & jnp.all(jnp.isfinite(gmm.means))
        & jnp.all(jnp.isfinite(gmm.covs))
    )


def _normalized_log_weights(mass_fraction: jax.Array, active: jax.Array, min_weight: float) -> jax.Array:
    """Floors active components at ``min_weight`` (an empty cluster keeps ~zero, not zero,
    weight so it can recapture points) and renormalises over the active ones."""
    frac = jnp.where(active, jnp.maximum(mass_fraction, min_weight), 0.0)
    return jnp.where(active, jnp.log(frac / _safe(jnp.sum(frac))), -jnp.inf)


# --------------------------------------------------------------------------- init / EM


def gmm_init(
    points: jax.Array,
    weights: jax.Array,
    num_clusters: int,
    key: jax.Array,
    num_active: jax.Array | int | None = None,
    num_kmeans_iterations: int = 10,
    regularization: float = 1e-6,
    min_cluster_weight: float = 1e-4,
    relative_regularization: float = 1e-5,
) -> GaussianMixture:
    """Seeds a K-component mixture: k-means++ among valid points, then Lloyd iterations.

    The thesis code seeds with sklearn's k-means (facts sheet §6); cbfinn assigns points
    to clusters uniformly at random. k-means++ gives spread-out seeds at static shape.

    Args:
      points: [P, D]; weights: [P] (0 = invalid; invalid rows may hold NaN).
      num_clusters: static K (array size).
      key: PRNG key for the k-means++ draws.
      num_active: number of components actually used (may be traced, 1 <= . <= K);
        the rest get log-weight -inf. Default K.
      num_kmeans_iterations: static number of Lloyd iterations after seeding.
      regularization, relative_regularization: every covariance gets
        regularization + relative_regularization * (data variance) on its diagonal.
      min_cluster_weight: a component's weight is floored at this / K.

    Returns:
      GaussianMixture with log_weights [K], means [K, D], covs [K, D, D]. A cluster with
      no assigned point keeps its seed as mean and the global covariance, at ~zero weight.
    """
    k_max = num_clusters
    points, weights, valid = _sanitize(points, weights)
    p, d = points.shape
    dtype = points.dtype
    n_act = k_max if num_active is None else num_active
    active = jnp.arange(k_max) < jnp.clip(n_act, 1, k_max)
    global_mean, global_cov, total = _weighted_moments(points, weights)
    log_w = jnp.where(valid, jnp.log(jnp.where(valid, weights, 1.0)), -jnp.inf)

    def seed(carry, inputs):
        centers, d2 = carry
        k, gumbel = inputs
        # Draw proportional to weight * squared distance to the nearest chosen centre;
        # fall back to weight alone when every valid point already is a centre.
        logits = jnp.where(valid & (d2 > 0), log_w + jnp.log(jnp.where(d2 > 0, d2, 1.0)), -jnp.inf)
        logits = jnp.where(jnp.any(jnp.isfinite(logits)) & (k > 0), logits, log_w)
        # Gumbel-max draw, with the noise made outside the loop (cheaper to compile).
        idx = jnp.argmax(jnp.where(jnp.any(valid), logits, 0.0) + gumbel)
        center = jnp.where(valid[idx] & active[k], points[idx], global_mean)
        dist = jnp.sum((points - center) ** 2, axis=-1)
        d2 = jnp.where(active[k], jnp.where(k == 0, dist, jnp.minimum(d2, dist)), d2)
        return (centers.at[k].set(center), d2), None

    gumbels = jax.random.gumbel(key, (k_max, p), dtype)
    (centers, _), _ = jax.lax.scan(
        seed, (jnp.zeros((k_max, d), dtype), jnp.zeros((p,), dtype)), (jnp.arange(k_max), gumbels)
    )

    def assign(centers):
        dist = jnp.sum((points[:, None, :] - centers[None]) ** 2, axis=-1)
        dist = jnp.where(active[None, :], dist, jnp.inf)
        onehot = jax.nn.one_hot(jnp.argmin(dist, axis=1), k_max, dtype=dtype)
        return onehot * weights[:, None]  # weights are already 0 at invalid points

    def lloyd(centers, _):
        a = assign(centers)
        mass = jnp.sum(a, axis=0)
        new = (a.T @ points) / _safe(mass)[:, None]
        return jnp.where((mass > 0)[:, None], new, centers), None

    centers, _ = jax.lax.scan(lloyd, centers, None, length=num_kmeans_iterations)
    a = assign(centers)
    mass = jnp.sum(a, axis=0)
    means = jnp.where((mass > 0)[:, None], (a.T @ points) / _safe(mass)[:, None], centers)
    diff = points[:, None, :] - means[None]
    scatter = jnp.einsum("pk,pkd,pke->kde", a, diff, diff)
    # One pseudo-point of the global covariance (in units of the mean valid weight)
    # keeps clusters with fewer than D+1 points positive definite.
    unit = total / _safe(jnp.sum(valid).astype(dtype))
    covs = (scatter + unit * global_cov) / _safe(mass + unit)[:, None, None]
    jitter = _jitter(global_cov, regularization, relative_regularization)
    covs = symmetrize(covs) + jitter
    covs = jnp.where(active[:, None, None], covs, global_cov + jitter)
    means = jnp.where(active[:, None], means, global_mean)
    log_weights = _normalized_log_weights(mass / _safe(total), active, min_cluster_weight / k_max)
    return GaussianMixture(log_weights=log_weights, means=means, covs=covs)


def gmm_em(
    gmm: GaussianMixture,
    points: jax.Array,
    weights: jax.Array,
    num_iterations: int,
    regularization: float = 1e-6,
    min_cluster_weight: float = 1e-4,
    relative_regularization: float = 1e-5,
):
    """Weighted EM from (warm-started) ``gmm``; maximises sum_p w_p log p(x_p).

    Empty clusters (active, mass fraction < min_cluster_weight / K, e.g. placed far from
    all data or with a non-positive-definite covariance) are reseeded, as cbfinn's
    "reboot small clusters", but at the worst-explained valid points (distinct points
    for distinct empty clusters), with the mass-weighted mean covariance of the other
    components and weight min_cluster_weight / K. Inactive components (log-weight -inf) stay inactive and
    unchanged. A step producing non-finite parameters is rejected (parameters kept) and
    reported as a failure.

    Args:
      gmm: initial mixture (K components, from ``gmm_init`` or a previous fit).
      points: [P, D]; weights: [P] (0 = invalid; invalid rows may hold NaN).
      num_iterations: static number of EM iterations.
      regularization, relative_regularization: after each M-step every covariance gets
        regularization + relative_regularization * (data variance) on its diagonal
        (cbfinn: 1e-6 absolute, in float64).
      min_cluster_weight: emptiness threshold and weight floor, relative to 1/K.

    Returns:
      (gmm, info). info: ``log_likelihood`` [] weighted mean log p(x) under the returned
      mixture; ``log_likelihood_history`` [num_iterations] the same before each M-step
      (non-decreasing for EM unless a cluster was reseeded); ``num_reseeded`` [] int
      total reseed events over all iterations; ``num_empty`` [] int empty clusters at the
      last iteration; ``failed`` [] bool (no valid point, a rejected step, or a
      non-finite final likelihood; the returned mixture is then the last finite one or,
      with no valid point, the input).
    """
    points, weights, valid = _sanitize(points, weights)
    k_max, d = gmm.means.shape
    # One dtype for the EM carry (a float32 warm start may meet float64 points under x64).
    dtype = jnp.result_type(points, gmm.means)
    points, weights = points.astype(dtype), weights.astype(dtype)
    gmm = jax.tree.map(lambda a: a.astype(dtype), gmm)
    min_weight = min_cluster_weight / k_max
    global_mean, global_cov, total = _weighted_moments(points, weights)
    jitter = _jitter(global_cov, regularization, relative_regularization)
    k_top = min(k_max, points.shape[0])

    def m_step(gmm, log_p, resp):
        active = _is_active(gmm)
        a = resp * weights[:, None]
        mass = jnp.sum(a, axis=0)
        frac = mass / _safe(total)
        empty = active & (frac < min_weight)
        safe_mass = jnp.where(empty | ~active, 1.0, mass)
        means = (a.T @ points) / safe_mass[:, None]
        diff = points[:, None, :] - means[None]
        covs = jnp.einsum("pk,pkd,pke->kde", a, diff, diff) / safe_mass[:, None, None]
        covs = symmetrize(covs) + jitter
        # The j-th empty cluster goes to the j-th worst-explained valid point.
        _, worst = jax.lax.top_k(jnp.where(valid, -log_p, -jnp.inf), k_top)
        rank = jnp.clip(jnp.cumsum(empty) - 1, 0, k_top - 1)
        idx = worst[rank]
        seeds = jnp.where(valid[idx][:, None], points[idx], global_mean)
        means = jnp.where(empty[:, None], seeds, means)
        # A reseeded cluster gets the typical (mass-weighted) covariance of the others,
        # not the global one: at ~zero weight a broad Gaussian could never win points
        # back from a component that spread over two clusters.
        kept = jnp.where(active & ~empty, mass, 0.0)
        typical = jnp.einsum("k,kde->de", kept, covs) / _safe(jnp.sum(kept))
        typical = jnp.where(jnp.sum(kept) > 0, typical, global_cov + jitter)
        covs = jnp.where(empty[:, None, None], typical, covs)
        means = jnp.where(active[:, None], means, gmm.means)
        covs = jnp.where(active[:, None, None], covs, gmm.covs)
        log_weights = _normalized_log_weights(frac, active, min_weight)
        # int32 whatever jax_enable_x64 says: the count rides in an int32 scan carry.
        return GaussianMixture(log_weights=log_weights, means=means, covs=covs), jnp.sum(empty, dtype=jnp.int32)

    def step(carry, _):
        gmm, failed, reseeded, _ = carry
        log_p, resp = _e_step(gmm, points, valid)
        ll = _mean_log_likelihood(log_p, weights)
        new, n_empty = m_step(gmm, log_p, resp)
        ok = _mixture_is_finite(new)
        gmm = _tree_where(ok, new, gmm)
        return (gmm, failed | ~ok, reseeded + n_empty, n_empty), ll

    zero = jnp.zeros((), jnp.int32)
    (out, failed, reseeded, n_empty), history = jax.lax.scan(
        step, (gmm, jnp.zeros((), bool), zero, zero), None, length=num_iterations
    )
    has_data = total > 0
    out = _tree_where(has_data, out, gmm)
    log_p, _ = _e_step(out, points, valid)
    ll = _mean_log_likelihood(log_p, weights)
    failed = failed | ~has_data | ~jnp.isfinite(ll)
    info = {
        "log_likelihood": ll,
        "log_likelihood_history": history,
        "num_reseeded": reseeded,
        "num_empty": n_empty,
        "failed": failed,
    }
    return out, info


# --------------------------------------------------------------------------- prior query


def gmm_posterior_weights(gmm: GaussianMixture, points: jax.Array, weights: jax.Array) -> jax.Array:
    """Component weights averaged over query points, as cbfinn's ``GMM.clusterwts``.

    Responsibilities p(k | x_q) are formed in log space (log-sum-exp) and averaged with
    the point weights. With no valid query point the mixture's own weights are returned.

    Args:
      points: [Q, D]; weights: [Q] (0 = invalid).
    Returns:
      [K] non-negative weights summing to 1 (0 for inactive components); linear, not log.
    """
    points, weights, valid = _sanitize(points, weights)
    log_p, resp = _e_step(gmm, points, valid)
    w = jnp.where(valid & jnp.isfinite(log_p), weights, 0.0)
    total = jnp.sum(w)
    avg = (w @ resp) / _safe(total)
    own = jnp.exp(gmm.log_weights)
    return jnp.where(total > 0, avg, own / _safe(jnp.sum(own)))


def niw_prior_from_gmm(
    gmm: GaussianMixture,
    points: jax.Array,
    weights: jax.Array,
    strength: jax.Array | float,
    num_fit_points: jax.Array | float | None = None,
) -> NormalInverseWishart:
    """Normal-Inverse-Wishart prior for a Gaussian fit on ``points`` (cbfinn convention).

    With a = gmm_posterior_weights(points): mu0 = sum_k a_k mu_k and the moment-matched
    covariance S = sum_k a_k (Sigma_k + (mu_k - mu0)(mu_k - mu0)^T). Following cbfinn
    (``GMM.inference`` then ``DynamicsPriorGMM.eval``), pseudo-counts are normalised by
    the number N of points the mixture was fitted on, m = N/N = 1 and
    n0 = (N - 2 - D)/N, then multiplied by ``strength``; Phi = strength * S. The prior
    therefore weighs like ``strength`` samples whose covariance is S (the MAP covariance
    (Q*emp + Phi + ...)/(Q + n0) of ``conditional_gaussian_fit`` tends to S as strength
    grows). n0 is clipped at 0, so Q + n0 >= Q > 0: the posterior dof stay positive even
    when N < D + 2. The thesis code instead normalised by D, giving m = 1, n0 = -2/D
    (facts sheet §6), which for strength 100 gives a negative n0; that convention is not
    used here.

    Args:
      points: [Q, D] query points (this time step's samples); weights: [Q].
      strength: [] prior strength (thesis: 100 dynamics, 1 policy); 0 gives a null prior.
      num_fit_points: [] N, number of points the mixture was fitted on; None takes the
        limit N -> inf (n0 = strength).
    Returns:
      NormalInverseWishart(mu0 [D], Phi [D, D], m [], n0 []).
    """
    a = gmm_posterior_weights(gmm, points, weights)
    d = gmm.means.shape[-1]
    dtype = gmm.means.dtype
    a = jnp.where(_is_active(gmm), a, 0.0)
    mu0 = a @ gmm.means
    diff = gmm.means - mu0
    spread = gmm.covs + diff[:, :, None] * diff[:, None, :]
    cov = symmetrize(jnp.einsum("k,kde->de", a, spread))
    if num_fit_points is None:
        ratio = jnp.ones((), dtype)
    else:
        n = jnp.asarray(num_fit_points, dtype)
        ratio = jnp.where(n > 0, jnp.maximum((n - 2.0 - d) / _safe(n), 0.0), 0.0)
    strength = jnp.asarray(strength, dtype)
    return NormalInverseWishart(mu0=mu0, Phi=strength * cov, m=strength, n0=strength * ratio)
