"""Tests of gpsjax.core.gmm against independent truth (known mixtures, scipy densities)."""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import multivariate_normal

from gpsjax.core import gmm as G
from gpsjax.core.types import GaussianMixture

TRUE_MEANS = np.array([[0.0, 0.0, 0.0], [6.0, 6.0, 0.0], [-6.0, 6.0, 6.0]])
TRUE_WEIGHTS = np.array([0.5, 0.3, 0.2])
TRUE_STDS = np.array([0.5, 0.8, 0.3])


def _sample_mixture(rng, n, means=TRUE_MEANS, weights=TRUE_WEIGHTS, stds=TRUE_STDS):
    counts = np.round(np.asarray(weights) * n).astype(int)
    x = np.concatenate([rng.normal(size=(c, means.shape[1])) * s + m for c, m, s in zip(counts, means, stds)])
    return x.astype(np.float32)


# One compiled program per function, shared by the tests (P = 300, D = 3, K = 3).
@jax.jit
def _fit(points, weights, key):
    return G.gmm_em(G.gmm_init(points, weights, 3, key), points, weights, 10)


_em = jax.jit(functools.partial(G.gmm_em, num_iterations=10))


def _np_log_density(gmm, x):
    dens = [
        np.log(np.exp(lw)) + multivariate_normal(np.asarray(m, np.float64), np.asarray(c, np.float64)).logpdf(x)
        for lw, m, c in zip(np.asarray(gmm.log_weights, np.float64), gmm.means, gmm.covs)
        if np.isfinite(lw)
    ]
    return np.logaddexp.reduce(np.stack(dens, 1), axis=1)


def _np_em(gmm, x, iterations, reg=1e-6):
    """Plain EM in float64 (no reseeding), the textbook updates."""
    w = np.exp(np.asarray(gmm.log_weights, np.float64))
    mu, cov = np.asarray(gmm.means, np.float64), np.asarray(gmm.covs, np.float64)
    for _ in range(iterations):
        logp = np.stack([np.log(w[k]) + multivariate_normal(mu[k], cov[k]).logpdf(x) for k in range(len(w))], 1)
        r = np.exp(logp - np.logaddexp.reduce(logp, axis=1, keepdims=True))
        nk = r.sum(0)
        w = nk / nk.sum()
        mu = (r.T @ x) / nk[:, None]
        cov = np.stack([((x - mu[k]).T * r[:, k]) @ (x - mu[k]) / nk[k] + reg * np.eye(x.shape[1]) for k in range(len(w))])
    return w, mu, cov


def test_em_recovers_separated_clusters():
    rng = np.random.default_rng(0)
    x = _sample_mixture(rng, 300)
    gmm, info = _fit(x, np.ones(len(x), np.float32), jax.random.PRNGKey(1))
    assert not info["failed"]
    means, weights = np.asarray(gmm.means), np.exp(np.asarray(gmm.log_weights))
    best = min(itertools.permutations(range(3)), key=lambda p: np.abs(means[list(p)] - TRUE_MEANS).sum())
    p = list(best)
    np.testing.assert_allclose(means[p], TRUE_MEANS, atol=0.3)
    np.testing.assert_allclose(weights[p], TRUE_WEIGHTS, atol=0.02)
    # Clusters this far apart: EM must give each cluster's own sample statistics.
    labels = np.repeat(np.arange(3), np.round(TRUE_WEIGHTS * 300).astype(int))
    for j, k in enumerate(p):
        xs = x[labels == j].astype(np.float64)
        np.testing.assert_allclose(means[k], xs.mean(0), atol=1e-3)
        np.testing.assert_allclose(np.asarray(gmm.covs[k]), np.cov(xs.T, bias=True), atol=1e-3)
        np.testing.assert_allclose(np.asarray(gmm.covs[k]), TRUE_STDS[j] ** 2 * np.eye(3), atol=0.5 * TRUE_STDS[j] ** 2)
    # The reported likelihood is the weighted mean log-density, checked against scipy.
    np.testing.assert_allclose(info["log_likelihood"], _np_log_density(gmm, x).mean(), rtol=1e-4)


def test_log_likelihood_non_decreasing_and_warm_start():
    rng = np.random.default_rng(1)
    # Overlapping clusters so EM needs many iterations, from a poor start.
    means = np.array([[0.0, 0.0, 0.0], [1.5, 0.5, 0.0], [0.5, 2.0, 0.5]])
    x = _sample_mixture(rng, 300, means, [0.4, 0.3, 0.3], [0.7, 0.7, 0.7])
    w = rng.uniform(0.5, 2.0, size=len(x)).astype(np.float32)  # non-uniform weights too
    start = GaussianMixture(
        log_weights=jnp.log(jnp.array([0.8, 0.1, 0.1])), means=jnp.asarray(x[:3]), covs=4.0 * jnp.eye(3)[None].repeat(3, 0)
    )
    g1, i1 = _em(start, x, w)
    g2, i2 = _em(g1, x, w)  # warm start continues where the first call stopped
    np.testing.assert_allclose(i2["log_likelihood_history"][0], i1["log_likelihood"], rtol=1e-6)
    ll = np.concatenate([i1["log_likelihood_history"], i2["log_likelihood_history"], [i2["log_likelihood"]]])
    assert int(i1["num_reseeded"]) == 0 and int(i2["num_reseeded"]) == 0
    assert np.all(np.diff(ll) >= -1e-5 * np.abs(ll[:-1])), ll
    assert ll[-1] > ll[0] + 0.1  # EM actually moved
    ref = np.sum(w * _np_log_density(g2, x)) / w.sum()
    np.testing.assert_allclose(i2["log_likelihood"], ref, rtol=1e-4)


def test_masked_nan_points_change_nothing():
    rng = np.random.default_rng(2)
    x = _sample_mixture(rng, 300)
    w = np.ones(len(x), np.float32)
    mask = rng.uniform(size=len(x)) < 0.2
    w[mask] = 0.0
    x_garbage, x_nan = x.copy(), x.copy()
    x_garbage[mask] = rng.normal(size=(mask.sum(), 3)) * 100  # would wreck the fit if used
    x_nan[mask] = np.nan
    key = jax.random.PRNGKey(3)
    g1, i1 = _fit(x_garbage, w, key)
    g2, i2 = _fit(x_nan, w, key)
    for a, b in zip(jax.tree_util.tree_leaves((g1, i1)), jax.tree_util.tree_leaves((g2, i2))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.isfinite(np.asarray(g2.means))) and not i2["failed"]
    assert np.abs(np.asarray(g2.means)).max() < 10.0
    # A NaN row with positive weight is treated as invalid too.
    w_bad = w.copy()
    w_bad[mask] = 1.0
    g3, _ = _fit(x_nan, w_bad, key)
    np.testing.assert_array_equal(np.asarray(g3.means), np.asarray(g2.means))
    # EM from one start equals a float64 numpy EM on the valid points alone.
    g4, _ = _em(g2, x_nan, w)
    ref_w, ref_mu, ref_cov = _np_em(g2, x[~mask].astype(np.float64), 10)
    np.testing.assert_allclose(np.exp(np.asarray(g4.log_weights)), ref_w, atol=1e-4)
    np.testing.assert_allclose(np.asarray(g4.means), ref_mu, atol=1e-3)
    np.testing.assert_allclose(np.asarray(g4.covs), ref_cov, atol=1e-3)


def test_empty_and_broken_clusters_are_finite_and_reported():
    rng = np.random.default_rng(3)
    x = _sample_mixture(rng, 300)
    w = np.ones(len(x), np.float32)
    good, _ = _fit(x, w, jax.random.PRNGKey(0))
    # One component far from all data, one with a non-positive-definite covariance.
    means, covs = np.asarray(good.means).copy(), np.asarray(good.covs).copy()
    means[0] = [1e3, 1e3, 1e3]
    covs[1] = -np.eye(3)
    bad = GaussianMixture(log_weights=good.log_weights, means=jnp.asarray(means), covs=jnp.asarray(covs))
    gmm, info = _em(bad, x, w)
    assert int(info["num_reseeded"]) == 2 and int(info["num_empty"]) == 0
    assert not info["failed"]
    for leaf in (gmm.means, gmm.covs, gmm.log_weights):
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_allclose(np.exp(np.asarray(gmm.log_weights)).sum(), 1.0, rtol=1e-5)
    # After the reseed (first M-step) EM climbs again from the worst-explained points.
    ll = np.append(np.asarray(info["log_likelihood_history"])[1:], info["log_likelihood"])
    assert np.all(np.diff(ll) >= -1e-5 * np.abs(ll[:-1])) and ll[-1] > ll[0] + 0.5, ll
    assert np.all(np.abs(np.asarray(gmm.means)) < 10.0)  # the far seed was moved onto the data
    # More clusters than distinct points: finite, and no failure.
    y = np.repeat(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], np.float32), 150, axis=0)
    g2, i2 = _fit(y, np.ones(300, np.float32), jax.random.PRNGKey(0))
    assert not i2["failed"]
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in (g2.means, g2.covs, g2.log_weights))


def test_float32_degenerate_dimensions_do_not_break_the_fit():
    # A constant and an exactly collinear dimension at scales far from 1: with only an
    # absolute 1e-6 jitter the float32 Cholesky factors fail (components get reseeded
    # every iteration, or the fit fails); the variance-relative jitter prevents that.
    rng = np.random.default_rng(7)
    for scale in (10.0, 30.0, 100.0):
        x = np.zeros((300, 3))
        x[:, 0] = scale * (rng.normal(size=300) + rng.choice([-3.0, 0.0, 3.0], size=300))
        x[:, 1] = 1.234
        x[:, 2] = 0.7 * x[:, 0]
        gmm, info = _fit(x.astype(np.float32), np.ones(300, np.float32), jax.random.PRNGKey(0))
        assert not info["failed"] and int(info["num_reseeded"]) == 0, (scale, info)
        assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in (gmm.means, gmm.covs, gmm.log_weights))
        means = np.sort(np.asarray(gmm.means)[:, 0]) / scale
        np.testing.assert_allclose(means, [-3.0, 0.0, 3.0], atol=0.3)


def test_no_valid_points_is_a_reported_failure():
    x = np.full((300, 3), np.nan, np.float32)
    gmm, info = _fit(x, np.ones(300, np.float32), jax.random.PRNGKey(0))
    assert info["failed"]
    assert all(np.all(~np.isnan(np.asarray(leaf))) for leaf in jax.tree_util.tree_leaves(gmm))


def test_posterior_weights_and_niw_prior():
    means = np.array([[0.0, 0.0], [3.0, 1.0]])
    covs = np.array([[[1.0, 0.3], [0.3, 0.5]], [[0.4, 0.0], [0.0, 2.0]]])
    gmm = GaussianMixture(
        log_weights=jnp.log(jnp.array([0.7, 0.3])), means=jnp.asarray(means, jnp.float32), covs=jnp.asarray(covs, jnp.float32)
    )
    rng = np.random.default_rng(4)
    q = rng.normal(size=(6, 2)).astype(np.float32) + np.array([1.5, 0.5], np.float32)
    qw = np.ones(6, np.float32)
    qw[-1] = 0.0
    q[-1] = np.nan
    # Independent truth: scipy densities in float64, responsibilities averaged over valid q.
    dens = np.stack([0.7 * multivariate_normal(means[0], covs[0]).pdf(q[:5]), 0.3 * multivariate_normal(means[1], covs[1]).pdf(q[:5])], 1)
    a = (dens / dens.sum(1, keepdims=True)).mean(0)
    np.testing.assert_allclose(jax.jit(G.gmm_posterior_weights)(gmm, q, qw), a, rtol=1e-4)
    strength, n_fit = 10.0, 50.0
    niw_fn = jax.jit(G.niw_prior_from_gmm)
    niw = niw_fn(gmm, q, qw, strength, n_fit)
    # Moment-matched mixture with weights a, by Monte Carlo.
    z = np.concatenate(
        [rng.multivariate_normal(means[k], covs[k], size=int(a[k] * 400000)) for k in range(2)]
    )
    np.testing.assert_allclose(niw.mu0, z.mean(0), atol=1e-2)
    np.testing.assert_allclose(np.asarray(niw.Phi) / strength, np.cov(z.T), atol=2e-2)
    np.testing.assert_allclose(niw.m, strength)
    np.testing.assert_allclose(niw.n0, strength * (n_fit - 2 - 2) / n_fit, rtol=1e-6)
    # n0 is clipped at 0 when the mixture was fitted on fewer than D + 2 points.
    assert float(niw_fn(gmm, q, qw, strength, 3.0).n0) == 0.0


def test_log_densities_keep_float32_accuracy_in_high_dimension_and_poor_conditioning():
    """The E-step's log N(x | mean_k, cov_k) at the dynamics prior's size on finger (D = 80)
    with covariances of condition number 1e5 (the relative jitter's floor), in float32,
    against float64 densities of the same float32-rounded numbers: within 0.02 at each
    point's own component (log densities ~ 10-50) and 1e-3 relative everywhere (other
    components' far tails, ~ -1e6)."""
    rng = np.random.default_rng(3)
    d, k, per = 80, 3, 100
    rotations = [np.linalg.qr(rng.normal(size=(d, d)))[0] for _ in range(k)]
    covs = np.stack([q @ np.diag(np.logspace(-4, 1, d)) @ q.T for q in rotations]).astype(np.float32)
    means = (rng.normal(size=(k, d)) * 3 + 5).astype(np.float32)
    x = np.concatenate([rng.multivariate_normal(means[j], covs[j], size=per) for j in range(k)]).astype(np.float32)
    gmm = G.GaussianMixture(log_weights=jnp.full(k, -np.log(k), jnp.float32), means=jnp.asarray(means),
                            covs=jnp.asarray(covs))
    got = np.asarray(jax.jit(G._component_log_densities)(gmm, jnp.asarray(x)))
    want = np.stack([multivariate_normal(np.float64(means[j]), np.float64(covs[j])).logpdf(np.float64(x))
                     for j in range(k)], 1)
    own = np.repeat(np.arange(k), per)
    np.testing.assert_allclose(got[np.arange(k * per), own], want[np.arange(k * per), own], rtol=0, atol=0.02)
    np.testing.assert_allclose(got, want, rtol=1e-3)
