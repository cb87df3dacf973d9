"""Tests of the global policy (thesis section 3.5) against independent references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from gpsjax.core import policy as P

# One jitted train for the whole file: network, num_steps and batch_size are static.
train = jax.jit(P.train, static_argnums=(0, 7, 8))


def _linear_teacher_data(rng, num, obs_dim, A, b):
    """Observations with very different scales and offsets per dimension, u = A o + b."""
    scale = np.array([0.1, 1.0, 10.0, 0.5, 3.0])[:obs_dim]
    offset = np.array([1.0, -2.0, 5.0, 0.0, 0.3])[:obs_dim]
    obs = offset + scale * rng.standard_normal((num, obs_dim))
    return obs.astype(np.float32), (obs @ A.T + b).astype(np.float32)


def test_training_recovers_linear_teacher_on_held_out_data():
    rng = np.random.default_rng(0)
    dO, dU = 5, 3
    A = rng.standard_normal((dU, dO)) / np.array([0.1, 1.0, 10.0, 0.5, 3.0])
    b = rng.standard_normal(dU)
    obs, u = _linear_teacher_data(rng, 1024, dO, A, b)
    obs_test, u_test = _linear_teacher_data(rng, 256, dO, A, b)
    prec = np.broadcast_to(np.eye(dU, dtype=np.float32), (1024, dU, dU))

    net = P.PolicyNetwork(action_dim=dU, hidden=(32, 32))
    state = net.init(jax.random.key(0), dO, learning_rate=1e-2)
    state, metrics = train(net, state, obs, u, prec, np.ones(1024, np.float32),
                           jax.random.key(1), 1500, 100)

    assert int(metrics["num_skipped_steps"]) == 0
    assert float(metrics["final_loss"]) < 0.1 * float(metrics["initial_loss"])
    pred = np.asarray(net.mean(state, obs_test))
    rel = np.linalg.norm(pred - u_test) / np.linalg.norm(u_test - u_test.mean(0))
    assert rel < 0.05, rel


def _weighted_least_squares(obs, y, prec, w):
    """argmin_B sum_i w_i (y_i - B phi_i)^T P_i (y_i - B phi_i), phi = [o; 1] (float64)."""
    phi = np.concatenate([obs, np.ones((len(obs), 1))], axis=1).astype(np.float64)
    dU, D = y.shape[1], phi.shape[1]
    H = np.einsum("i,iac,ib,id->abcd", w, prec, phi, phi).reshape(dU * D, dU * D)
    g = np.einsum("i,iac,ic,ib->ab", w, prec, y, phi).reshape(dU * D)
    return np.linalg.solve(H, g).reshape(dU, D), phi


def test_precision_weighting_matches_weighted_least_squares():
    """Two teachers disagree; each sample's precision trusts one action dimension.

    A pure linear policy (hidden=()) trained to convergence must equal the generalised
    least-squares solution, with the sample weights normalised to mean 1 and capped at 2x
    their median (computed here independently).
    """
    rng = np.random.default_rng(1)
    S, dO, dU = 400, 3, 2
    obs = (rng.standard_normal((S, dO)) * [1.0, 2.0, 0.5] + [0.5, -1.0, 2.0]).astype(np.float32)
    A1, A2 = rng.standard_normal((2, dU, dO))
    group = np.arange(S) < S // 2
    u = np.where(group[:, None], obs @ A1.T + 1.0, obs @ A2.T - 1.0).astype(np.float32)
    prec = np.where(group[:, None, None], np.diag([10.0, 0.1]), np.diag([0.1, 10.0]))
    prec = prec.astype(np.float32)
    w = rng.uniform(0.5, 1.5, S)
    w[S // 2::9] = 20.0  # outliers (all in one group) that the 2x-median cap must clip
    w = w.astype(np.float32)

    w_ref = w / w.mean()
    w_ref = np.minimum(w_ref, 2.0 * np.median(w_ref))
    B, phi = _weighted_least_squares(obs, u, prec, w_ref)
    B_ols, _ = _weighted_least_squares(obs, u, np.broadcast_to(np.eye(dU), prec.shape),
                                       np.ones(S))
    expected, unweighted = phi @ B.T, phi @ B_ols.T

    net = P.PolicyNetwork(action_dim=dU, hidden=())
    state = net.init(jax.random.key(0), dO, learning_rate=1e-2)
    for i, lr in enumerate([1e-2, 1e-3, 1e-4]):
        state = P.set_learning_rate(state, lr)
        state, metrics = train(net, state, obs, u, prec, w, jax.random.key(i), 1000, 200)
    pred = np.asarray(net.mean(state, obs))

    # Without the cap the solution would move by ~0.02 on this scale.
    assert np.linalg.norm(pred - expected) < 0.005 * np.linalg.norm(expected - unweighted)
    # Dimension 0 follows the teacher its precision trusts, dimension 1 the other one.
    err_dim0 = np.abs(pred[group, 0] - u[group, 0]).mean()
    err_dim1 = np.abs(pred[group, 1] - u[group, 1]).mean()
    assert err_dim0 < 0.1 * err_dim1


def test_invalid_samples_change_nothing():
    """Weight-0 rows full of NaN, and a weight-1 row with NaN data, are ignored."""
    rng = np.random.default_rng(2)
    S, extra, dO, dU = 200, 40, 4, 2
    obs = rng.standard_normal((S, dO)).astype(np.float32)
    u = rng.standard_normal((S, dU)).astype(np.float32)
    L = rng.standard_normal((S, dU, dU)).astype(np.float32)
    prec = L @ np.swapaxes(L, -1, -2) + np.eye(dU, dtype=np.float32)
    w = rng.uniform(0.5, 1.5, S).astype(np.float32)

    keep = np.sort(rng.choice(S + extra, S, replace=False))
    bad = np.setdiff1d(np.arange(S + extra), keep)
    obs_x = np.full((S + extra, dO), np.nan, np.float32)
    u_x = np.full((S + extra, dU), np.nan, np.float32)
    prec_x = np.full((S + extra, dU, dU), np.nan, np.float32)
    w_x = np.zeros(S + extra, np.float32)
    obs_x[keep], u_x[keep], prec_x[keep], w_x[keep] = obs, u, prec, w
    w_x[bad[0]] = 1.0  # positive weight but NaN data: must be dropped and counted
    w_x[bad[1]] = np.nan

    net = P.PolicyNetwork(action_dim=dU, hidden=(32, 32))
    state0 = net.init(jax.random.key(0), dO)
    ref, aug = state0, state0
    for call in range(2):  # first call sets the normaliser, second is a warm start
        key = jax.random.key(10 + call)
        ref, m_ref = train(net, ref, obs, u, prec, w, key, 200, 32)
        aug, m_aug = train(net, aug, obs_x, u_x, prec_x, w_x, key, 200, 32)
        assert int(m_aug["num_valid"]) == S and int(m_aug["num_dropped"]) == 1
        for name in ("initial_loss", "final_loss"):
            np.testing.assert_allclose(m_aug[name], m_ref[name], rtol=1e-5)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
                     (aug.params, aug.obs_mean, aug.obs_std),
                     (ref.params, ref.obs_mean, ref.obs_std))
    assert np.all(np.isfinite(np.asarray(net.mean(aug, obs))))


def test_non_finite_steps_are_skipped_and_counted():
    rng = np.random.default_rng(3)
    S, dO, dU = 200, 4, 2  # the shapes of the reference run above: no new compile
    obs = rng.standard_normal((S, dO)).astype(np.float32)
    prec = np.broadcast_to(np.eye(dU, dtype=np.float32), (S, dU, dU))
    # Finite targets whose squared residual overflows float32: every step is non-finite.
    u = np.full((S, dU), 1e30, np.float32)
    net = P.PolicyNetwork(action_dim=dU, hidden=(32, 32))
    state = net.init(jax.random.key(0), dO)
    new, metrics = train(net, state, obs, u, prec, np.ones(S, np.float32),
                         jax.random.key(1), 200, 32)
    assert int(metrics["num_skipped_steps"]) == 200
    assert not np.isfinite(float(metrics["initial_loss"]))
    jax.tree.map(np.testing.assert_array_equal, (new.params, new.opt_state),
                 (state.params, state.opt_state))

    new, metrics = train(net, state, obs, np.zeros((S, dU), np.float32), prec,
                         np.ones(S, np.float32), jax.random.key(1), 200, 32)
    assert int(metrics["num_skipped_steps"]) == 0


def _random_precisions(rng, n, dU):
    L = rng.standard_normal((n, dU, dU))
    return L @ np.swapaxes(L, -1, -2) + 0.1 * np.eye(dU)


def _cov_objective(S, prec, w):
    """sum_t w_t (tr(C_t^{-1} S) - log|S|), the covariance part of eq. (16)."""
    return np.sum(w * (np.einsum("tij,ji->t", prec, S) - np.linalg.slogdet(S)[1]))


def test_policy_covariance_is_the_minimiser_of_the_kl_objective():
    rng = np.random.default_rng(4)
    T, dU = 6, 3
    prec = _random_precisions(rng, T, dU)
    w = rng.uniform(0.2, 3.0, T)
    # An invalid step: weight 0 and NaN precision must be ignored.
    prec_x = np.concatenate([prec, np.full((1, dU, dU), np.nan)])
    w_x = np.concatenate([w, [0.0]])

    tril = np.tril_indices(dU)

    def from_chol(theta):
        L = np.zeros((dU, dU))
        L[tril] = theta
        return L @ L.T

    best = scipy.optimize.minimize(lambda th: _cov_objective(from_chol(th), prec, w),
                                   np.eye(dU)[tril], method="BFGS", options={"gtol": 1e-10})
    cov = np.asarray(P.policy_covariance(jnp.asarray(prec_x, jnp.float32),
                                         jnp.asarray(w_x, jnp.float32)))
    np.testing.assert_allclose(cov, from_chol(best.x), rtol=1e-3, atol=1e-4)
    np.linalg.cholesky(cov)

    # diagonal=True is the minimiser over diagonal covariances.
    best_d = scipy.optimize.minimize(
        lambda ld: _cov_objective(np.diag(np.exp(ld)), prec, w), np.zeros(dU),
        method="BFGS", options={"gtol": 1e-10})
    cov_d = np.asarray(P.policy_covariance(jnp.asarray(prec_x, jnp.float32),
                                           jnp.asarray(w_x, jnp.float32), diagonal=True))
    np.testing.assert_allclose(cov_d, np.diag(np.exp(best_d.x)), rtol=1e-3, atol=1e-5)


def test_policy_covariance_is_always_positive_definite():
    dU = 3
    # Rank-one precisions: the weighted mean is singular and must be regularised.
    v = np.array([1.0, 2.0, -1.0], np.float32)
    singular = np.broadcast_to(np.outer(v, v), (4, dU, dU))
    cov = np.asarray(P.policy_covariance(singular, np.ones(4, np.float32)))
    assert np.all(np.isfinite(cov)) and np.linalg.eigvalsh(cov).min() > 0
    # Nothing valid: the default comes back.
    default = 0.1 * np.eye(dU, dtype=np.float32)
    cov = P.policy_covariance(np.full((4, dU, dU), np.nan, np.float32), np.zeros(4),
                              default=default)
    np.testing.assert_array_equal(cov, default)


def test_badmm_targets():
    rng = np.random.default_rng(5)
    M, T, dX, dU = 3, 4, 5, 2
    K = rng.standard_normal((T, dU, dX)).astype(np.float32)
    k = rng.standard_normal((T, dU)).astype(np.float32)
    cov = np.linalg.inv(_random_precisions(rng, T, dU)).astype(np.float32)
    X = rng.standard_normal((M, T, dX)).astype(np.float32)

    # MDGPS: lagrange = 0, nu = 1 gives the controller mean and its precision.
    targets, prec = P.badmm_targets(K, k, cov, X, np.zeros((T, dU), np.float32),
                                    np.ones(T, np.float32))
    np.testing.assert_allclose(targets, np.einsum("tux,mtx->mtu", K, X) + k, rtol=1e-5,
                               atol=1e-5)
    np.testing.assert_allclose(prec, np.linalg.inv(cov), rtol=1e-4, atol=1e-4)

    # BADMM: the target is the stationary point of
    # nu (mu - mu_zeta)^T C^-1 (mu - mu_zeta) + 2 lambda^T mu.
    lam = rng.standard_normal((T, dU)).astype(np.float32)
    nu = rng.uniform(0.1, 5.0, T).astype(np.float32)
    targets, prec = P.badmm_targets(K, k, cov, X, lam, nu)
    np.testing.assert_allclose(prec, nu[:, None, None] * np.linalg.inv(cov), rtol=1e-4)

    def objective(mu, mu_zeta, inv_c, lam_t, nu_t):
        d = mu - mu_zeta
        return nu_t * d @ inv_c @ d + 2.0 * lam_t @ mu

    grad = jax.vmap(jax.vmap(jax.grad(objective), (0, 0, None, None, None)),
                    (1, 1, 0, 0, 0))
    mu_zeta = np.einsum("tux,mtx->mtu", K, X) + k
    g = grad(jnp.asarray(targets, jnp.float64) if jax.config.x64_enabled else targets,
             mu_zeta, np.linalg.inv(cov), lam, nu)
    assert np.max(np.abs(g)) < 1e-3 * np.max(np.abs(lam))
    assert np.max(np.abs(targets - mu_zeta)) > 0.1  # the multiplier really moved them


def test_learning_rate_and_data_are_traced_and_normaliser_is_frozen():
    rng = np.random.default_rng(6)
    S, dO, dU = 128, 4, 2
    obs = rng.standard_normal((S, dO)).astype(np.float32) * 3.0 + 1.0
    obs[:, 2] = 7.0  # constant column: its std must be floored
    u = rng.standard_normal((S, dU)).astype(np.float32)
    prec = np.broadcast_to(np.eye(dU, dtype=np.float32), (S, dU, dU))
    w = np.ones(S, np.float32)
    w[:8] = 0.0
    obs[:8] = 1e6  # invalid rows must not enter the statistics

    net = P.PolicyNetwork(action_dim=dU, hidden=(8,))
    # A wrapper of its own: jit caches are shared by every jax.jit of the same function.
    fn = jax.jit(lambda *args: P.train(*args), static_argnums=(0, 7, 8))
    state = net.init(jax.random.key(0), dO, learning_rate=1e-3)
    state, _ = fn(net, state, obs, u, prec, w, jax.random.key(1), 20, 16)
    np.testing.assert_allclose(state.obs_mean, obs[8:].mean(0), rtol=1e-5)
    np.testing.assert_allclose(state.obs_std, np.maximum(obs[8:].std(0), 1e-3), rtol=1e-4)
    assert bool(state.normalizer_frozen)

    frozen = P.set_learning_rate(state, 0.0)
    new, _ = fn(net, frozen, obs + 1.0, 2.0 * u, prec, w, jax.random.key(2), 20, 16)
    new2, _ = fn(net, P.set_learning_rate(state, 1e-2), obs + 1.0, 2.0 * u, prec, w,
                 jax.random.key(2), 20, 16)
    assert fn._cache_size() == 1
    # The traced learning rate is really used: 0 freezes the weights, 1e-2 moves them.
    jax.tree.map(np.testing.assert_array_equal, new.params, state.params)
    moved = jax.tree.map(lambda a, b: np.abs(a - b).max(), new2.params, state.params)
    assert max(jax.tree.leaves(moved)) > 1e-3
    # The z-score was set once and not recomputed from the shifted data.
    np.testing.assert_array_equal(new2.obs_mean, state.obs_mean)
    np.testing.assert_array_equal(new2.obs_std, state.obs_std)


def test_grouped_z_score_pools_each_range_and_keeps_a_silent_taxel_off_the_floor():
    """obs_groups: the entries of a range share sqrt(mean of their variances), computed here
    with NumPy from the valid rows; entries outside keep their own std. A "taxel" that never
    moved in training (entry 3) gets its group's scale, so a later unit force on it has
    |z| = 1 / pooled (about 1), where the per-entry z-score puts it at 1 / 1e-3."""
    rng = np.random.default_rng(16)
    S, dO, dU = 128, 6, 2
    obs = (rng.standard_normal((S, dO)) * np.array([2.0, 0.5, 0.8, 0.0, 1.5, 3.0])).astype(np.float32)
    u = rng.standard_normal((S, dU)).astype(np.float32)
    prec = np.broadcast_to(np.eye(dU, dtype=np.float32), (S, dU, dU))
    w = np.ones(S, np.float32)
    w[:8] = 0.0
    obs[:8] = 1e6  # invalid rows must not enter the statistics
    groups = ((1, 4), (4, 6))

    fn = jax.jit(lambda *args: P.train(*args), static_argnums=(0, 7, 8))
    grouped = P.PolicyNetwork(action_dim=dU, hidden=(8,), obs_groups=groups)
    state, _ = fn(grouped, grouped.init(jax.random.key(0), dO), obs, u, prec, w, jax.random.key(1), 4, 16)
    valid = obs[8:].astype(np.float64)
    var = valid.var(0)
    expected = np.sqrt(var)
    for start, stop in groups:
        expected[start:stop] = np.sqrt(var[start:stop].mean())
    np.testing.assert_allclose(state.obs_std, expected, rtol=1e-4)
    np.testing.assert_allclose(state.obs_mean, valid.mean(0), rtol=1e-5, atol=1e-6)

    per_entry = P.PolicyNetwork(action_dim=dU, hidden=(8,))
    thesis, _ = fn(per_entry, per_entry.init(jax.random.key(0), dO), obs, u, prec, w, jax.random.key(1), 4, 16)
    touch = np.zeros(dO, np.float32)
    touch[3] = 1.0
    z_grouped = (touch - state.obs_mean) / state.obs_std
    z_thesis = (touch - thesis.obs_mean) / thesis.obs_std
    assert float(thesis.obs_std[3]) == pytest.approx(P.OBS_STD_FLOOR)
    assert abs(float(z_thesis[3])) == pytest.approx(1e3, rel=1e-3)
    assert abs(float(z_grouped[3])) < 2.0


def test_set_covariance_and_vmapped_mean():
    net = P.PolicyNetwork(action_dim=3, hidden=(8, 8))
    state = net.init(jax.random.key(0), 5, init_var=0.1)
    np.testing.assert_allclose(state.cov, 0.1 * np.eye(3), rtol=1e-6)
    cov = np.array([[2.0, 0.5, 0.0], [0.5, 1.0, 0.2], [0.0, 0.2, 0.5]], np.float32)
    state = P.set_covariance(state, cov)
    np.testing.assert_allclose(state.chol @ state.chol.T, cov, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(state.inv_cov @ cov, np.eye(3), atol=1e-5)
    obs = np.random.default_rng(0).standard_normal((4, 7, 5)).astype(np.float32)
    batched = net.mean(state, obs)
    mapped = jax.jit(jax.vmap(jax.vmap(net.mean, (None, 0)), (None, 0)))(state, obs)
    assert batched.shape == (4, 7, 3)
    np.testing.assert_allclose(batched, mapped, rtol=1e-5, atol=1e-6)


def test_weight_decay_shrinks_what_the_data_do_not_constrain_by_the_closed_form():
    """Decoupled weight decay: an input that never varies (z-scored to 0) gives its row of
    the first kernel a zero gradient, so Adam leaves it where it is and the decay alone
    moves it: theta_n = theta_0 (1 - lr wd)^n. The rows the data do constrain still fit."""
    rng = np.random.default_rng(5)
    S, dO, dU, steps, lr, wd = 256, 3, 2, 300, 1e-2, 0.5
    obs = rng.standard_normal((S, dO)).astype(np.float32)
    obs[:, 2] = 4.0  # constant input
    u = (obs[:, :2] @ rng.standard_normal((2, dU))).astype(np.float32)
    prec = np.broadcast_to(np.eye(dU, dtype=np.float32), (S, dU, dU))
    net = P.PolicyNetwork(action_dim=dU, hidden=(16,))
    state0 = net.init(jax.random.key(0), dO, learning_rate=lr)

    def first_kernel(state):
        kernels = [leaf for path, leaf in jax.tree_util.tree_leaves_with_path(state.params)
                   if "kernel" in jax.tree_util.keystr(path) and leaf.shape[0] == dO]
        assert len(kernels) == 1
        return np.asarray(kernels[0])

    plain, _ = train(net, state0, obs, u, prec, np.ones(S, np.float32), jax.random.key(1), steps, 64)
    decayed, metrics = train(net, state0, obs, u, prec, np.ones(S, np.float32), jax.random.key(1), steps, 64,
                             wd)
    k0 = first_kernel(state0)
    np.testing.assert_array_equal(first_kernel(plain)[2], k0[2])
    np.testing.assert_allclose(first_kernel(decayed)[2], k0[2] * (1 - lr * wd) ** steps, rtol=1e-4, atol=1e-7)
    assert np.abs(k0[2]).max() > 0.1 and (1 - lr * wd) ** steps < 0.25  # a visible shrink
    assert float(metrics["final_loss"]) < 0.2 * float(metrics["initial_loss"])


def test_iterate_averaging_is_the_mean_of_the_last_steps_parameters():
    """With one valid sample every minibatch is that sample, so a run of n steps is the
    first n steps of a longer one: the averaged fit of N steps must equal the mean of the
    parameters after steps N-m+1 .. N, each taken from its own plain run of that length."""
    rng = np.random.default_rng(2)
    S, dO, dU, N, m = 16, 3, 2, 8, 3
    obs = rng.standard_normal((S, dO)).astype(np.float32)
    u = rng.standard_normal((S, dU)).astype(np.float32)
    prec = np.broadcast_to(np.eye(dU, dtype=np.float32), (S, dU, dU))
    weights = np.zeros(S, np.float32)
    weights[5] = 1.0
    net = P.PolicyNetwork(action_dim=dU, hidden=(8,))
    state0 = net.init(jax.random.key(0), dO, learning_rate=5e-2)
    ends = [train(net, state0, obs, u, prec, weights, jax.random.key(n), n, 4)[0].params
            for n in range(N - m + 1, N + 1)]
    expected = jax.tree.map(lambda *p: np.mean(np.stack(p), axis=0), *ends)
    averaged, _ = train(net, state0, obs, u, prec, weights, jax.random.key(9), N, 4, 0.0, m / N)
    jax.tree.map(lambda a, e: np.testing.assert_allclose(a, e, rtol=1e-5, atol=1e-6), averaged.params, expected)
    # The parameters did move over those steps (the mean is not the last step's), and the
    # optimiser state goes on from the last step, as in a plain run of N steps.
    last = ends[-1]
    assert max(float(np.max(np.abs(a - b))) for a, b in
               zip(jax.tree.leaves(averaged.params), jax.tree.leaves(last))) > 1e-3
    plain, _ = train(net, state0, obs, u, prec, weights, jax.random.key(9), N, 4)
    jax.tree.map(np.testing.assert_array_equal, averaged.opt_state, plain.opt_state)
    # 0 keeps the last step's parameters exactly, traced or not; a concrete 0 (the static
    # config field's) builds the Adam loop without the running mean's carry.
    jax.tree.map(np.testing.assert_array_equal, plain.params, last)
    traced_zero, _ = train(net, state0, obs, u, prec, weights, jax.random.key(9), N, 4, 0.0, 0.0)
    jax.tree.map(np.testing.assert_array_equal, traced_zero.params, plain.params)

    def loop_carry(fraction):
        jaxpr = jax.make_jaxpr(lambda: P.train(net, state0, obs, u, prec, weights, jax.random.key(9), N, 4,
                                               0.0, fraction))()
        return max(e.params["num_carry"] for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan")

    assert loop_carry(0.5) - loop_carry(0) >= len(jax.tree.leaves(state0.params))


def test_input_noise_fits_the_errors_in_variables_regression_in_closed_form():
    """With Gaussian noise of std s (diagonal D = diag(s^2)) added to the inputs of every
    minibatch, the least-squares affine fit converges to the regression on the noisy input:
    B = C_uo (C_oo + D)^-1, c = mean_u - B mean_o (C: the data's covariances, float64
    here). Noise on input 0 alone shrinks what the fit takes from it and shifts the weight
    onto the correlated input 1; input 2, uncorrelated, keeps its slope."""
    rng = np.random.default_rng(6)
    S, dO, dU = 512, 3, 2
    z = rng.standard_normal((S, dO))
    obs = np.stack([z[:, 0], 0.6 * z[:, 0] + 0.8 * z[:, 1], 2.0 * z[:, 2]], axis=1) + [1.0, -0.5, 0.2]
    obs = obs.astype(np.float32)
    A = np.array([[2.0, 0.5, -1.0], [-1.0, 1.5, 0.3]])
    u = (obs @ A.T + [0.3, -0.2]).astype(np.float32)
    prec = np.broadcast_to(np.eye(dU, dtype=np.float32), (S, dU, dU))
    std = np.array([0.8, 0.0, 0.0], np.float32)

    o64, u64 = obs.astype(np.float64), u.astype(np.float64)
    C_oo = np.cov(o64.T, bias=True)
    C_uo = (u64 - u64.mean(0)).T @ (o64 - o64.mean(0)) / S
    B = C_uo @ np.linalg.inv(C_oo + np.diag(std.astype(np.float64) ** 2))
    expected = o64 @ B.T + (u64.mean(0) - B @ o64.mean(0))

    net = P.PolicyNetwork(action_dim=dU, hidden=())
    state = net.init(jax.random.key(0), dO, learning_rate=1e-2)
    # Large batches late: the fit then averages the noise over many draws per step.
    for i, (lr, steps, batch) in enumerate([(1e-2, 1000, 256), (1e-3, 1000, 512), (1e-4, 1000, 512)]):
        state = P.set_learning_rate(state, lr)
        state, metrics = train(net, state, obs, u, prec, np.ones(S, np.float32), jax.random.key(i), steps,
                               batch, 0.0, 0.0, jnp.asarray(std))
    pred = np.asarray(net.mean(state, obs))
    clean = obs @ A.T + [0.3, -0.2]
    # The noise-free fit would be exact (u is affine in o): the shrink is several times the
    # tolerance, and the fit lands on the closed form.
    assert np.abs(expected - clean).mean() > 0.3
    np.testing.assert_allclose(pred, expected, atol=0.05)
    # Loss metrics stay those of the noise-free data: the noisy fit is not exact on them.
    assert float(metrics["final_loss"]) > 0.05


def test_proximal_targets_fold_the_pull_to_the_previous_fit_into_one_quadratic():
    """(mu - mu*)^T L (mu - mu*) + p ||mu - b||^2, p = w tr(L) / dU, and the folded
    (mu - mu')^T L' (mu - mu') differ by a constant in mu (checked at random mu, in float64
    NumPy against the float32 fold), so their minimiser is one; a sample the S-step does not
    weigh (L = 0) keeps its target and its zero precision."""
    rng = np.random.default_rng(11)
    S, dU, w = 6, 3, 0.7
    A = rng.standard_normal((S, dU, dU))
    L = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(dU)
    L[2] = 0.0
    target, previous = rng.standard_normal((S, dU)), rng.standard_normal((S, dU))
    folded_target, folded_precision = map(np.asarray, P.proximal_targets(
        jnp.asarray(target, jnp.float32), jnp.asarray(L, jnp.float32), jnp.asarray(previous, jnp.float32),
        jnp.float32(w)))

    def quadratic(mu, t, precision):
        d = mu - t
        return np.einsum("su,suv,sv->s", d, precision, d)

    pull = w * np.trace(L, axis1=1, axis2=2) / dU
    differences = np.array([quadratic(mu, folded_target, folded_precision)
                            - (quadratic(mu, target, L) + pull * ((mu - previous) ** 2).sum(-1))
                            for mu in rng.standard_normal((5, S, dU)) * 3.0])
    assert np.ptp(differences, axis=0).max() < 1e-4 * np.abs(differences).max()
    np.testing.assert_array_equal(folded_target[2], np.float32(target[2]))
    np.testing.assert_array_equal(folded_precision[2], 0.0)
    # No pull, no change.
    unchanged, same = P.proximal_targets(jnp.asarray(target, jnp.float32), jnp.asarray(L, jnp.float32),
                                         jnp.asarray(previous, jnp.float32), jnp.float32(0.0))
    np.testing.assert_array_equal(unchanged, np.float32(target))
    np.testing.assert_array_equal(same, np.float32(L))
