"""Tests of gpsjax.core.prior: the ring buffer, the refit rule for K, and the per-step query."""

import functools

import jax
import numpy as np

from gpsjax.core import prior as P

_update = jax.jit(P.update, static_argnames=("em_iterations",))
_eval = jax.jit(P.niw)


def test_mixture_prior_ring_buffer_and_refit():
    rng = np.random.default_rng(5)
    b, t, d, k = 3, 4, 2, 4
    prior = P.init(b, t, d, k)
    # Before any fit the prior is null.
    niw0 = _eval(prior, np.zeros((2, d), np.float32), np.ones(2, np.float32), 100.0)
    assert float(niw0.m) == 0.0 and float(niw0.n0) == 0.0 and np.all(np.asarray(niw0.Phi) == 0)

    tr = rng.normal(size=(6, t, d)).astype(np.float32)
    tr[1] = np.nan  # marked invalid, must not be written
    tr[2, 1, 0] = np.nan  # marked valid but non-finite: skipped too
    update = functools.partial(_update, em_iterations=5)
    p1, i1 = update(prior, tr[:3], np.array([True, False, True]), jax.random.PRNGKey(1), min_points_per_cluster=5.0)
    np.testing.assert_array_equal(p1.buffer_valid, [True, False, False])
    np.testing.assert_array_equal(p1.buffer[0], tr[0])
    assert int(p1.write_index) == 1 and bool(p1.initialized) and bool(i1["reinitialized"])
    # clip(floor(4 points / 5), 2, K) = 2 active components.
    assert int(i1["num_active"]) == 2 and int(np.isfinite(np.asarray(p1.gmm.log_weights)).sum()) == 2
    # Three more valid trajectories into a buffer of 3: the oldest (tr[0]) is evicted.
    p2, i2 = update(p1, tr[3:], np.array([True, True, True]), jax.random.PRNGKey(2), min_points_per_cluster=5.0)
    assert int(p2.write_index) == 1 and np.all(np.asarray(p2.buffer_valid))
    stored = {tuple(np.asarray(p2.buffer[i]).ravel()) for i in range(3)}
    assert stored == {tuple(tr[i].ravel()) for i in (3, 4, 5)}
    assert float(i2["num_points"]) == 12.0 and int(i2["num_active"]) == 2
    assert not bool(i2["reinitialized"]) and not bool(i2["failed"])  # warm start, same K
    # Nothing valid pushed, fewer points per cluster: K = floor(12 / 3) = 4 -> reseeded.
    p3, i3 = update(p2, tr[:3], np.zeros(3, bool), jax.random.PRNGKey(3), min_points_per_cluster=3.0)
    np.testing.assert_array_equal(p3.buffer, p2.buffer)
    assert int(i3["num_active"]) == 4 and bool(i3["reinitialized"]) and not bool(i3["failed"])
    niw = _eval(p3, tr[3, :2], np.ones(2, np.float32), 2.0)
    assert float(niw.m) == 2.0 and np.isclose(float(niw.n0), 2.0 * (12 - 2 - d) / 12)
    assert np.all(np.linalg.eigvalsh(np.asarray(niw.Phi)) > 0)


def test_step_priors_follow_each_steps_data():
    # Buffered trajectories whose point at step t lies near (10 t, -10 t): a mixture with
    # one component per step, queried with fresh points of each step, must centre each
    # step's prior on that step's cluster, not on the blend of all steps.
    rng = np.random.default_rng(7)
    b, t, d = 40, 3, 2
    centres = np.array([[10.0 * s, -10.0 * s] for s in range(t)], np.float32)
    trajectories = (centres + 0.1 * rng.normal(size=(b, t, d))).astype(np.float32)
    prior, info = _update(P.init(b, t, d, t), trajectories, np.ones(b, bool), jax.random.PRNGKey(0),
                          em_iterations=10, min_points_per_cluster=b)
    assert not bool(info["failed"]) and int(info["num_active"]) == t
    fresh = (centres + 0.1 * rng.normal(size=(5, t, d))).astype(np.float32)
    weights = np.ones(5, np.float32)
    weights[0] = 0.0  # an invalid sample, holding NaN, must not move the query
    fresh[0] = np.nan
    step = jax.jit(P.step_priors)(prior, fresh, weights, 3.0)
    assert step.mu0.shape == (t, d) and step.Phi.shape == (t, d, d) and step.m.shape == (t,)
    np.testing.assert_allclose(step.mu0, centres, atol=0.1)
    # Each step's covariance is its own cluster's (variance 0.01), not the blend's (~67).
    phi = np.asarray(step.Phi) / 3.0
    assert np.all(np.diagonal(phi, axis1=1, axis2=2) < 0.05), phi


def _three_priors_in_three_states():
    """Three conditions' priors, each about to be refitted from a different state: one
    never fitted (reseeds), one fitted whose K stays (warm start), one fitted whose K
    changes with its new points (reseeds)."""
    rng = np.random.default_rng(11)
    b, t, d, k = 4, 5, 2, 4
    empty = P.init(b, t, d, k)
    first = functools.partial(_update, em_iterations=5, min_points_per_cluster=5.0)
    fitted, _ = first(empty, rng.normal(size=(4, t, d)).astype(np.float32), np.array([1, 1, 0, 0], bool),
                      jax.random.PRNGKey(1))  # 10 points: K = 2
    priors = jax.tree.map(lambda *leaves: np.stack(leaves), empty, fitted, fitted)
    points = rng.normal(size=(3, 2, t, d)).astype(np.float32)
    # The second pushes nothing (10 points, K stays 2); the third pushes two (20 points, K 4).
    valid = np.array([[True, True], [False, False], [True, True]])
    return priors, points, valid


def test_refitting_conditions_together_gives_each_its_refit_alone():
    priors, points, valid = _three_priors_in_three_states()
    key = jax.random.PRNGKey(4)
    options = dict(em_iterations=5, min_points_per_cluster=5.0)
    together, info, _ = jax.jit(functools.partial(P.condition_step_priors, **options))(
        priors, points, valid, 1.0, key)
    np.testing.assert_array_equal(info["reinitialized"], [True, False, True])
    for n, condition_key in enumerate(jax.random.split(key, 3)):
        prior_n = jax.tree.map(lambda leaf: leaf[n], priors)
        alone, info_n = _update(prior_n, points[n], valid[n], condition_key, **options)
        assert bool(info_n["reinitialized"]) == bool(info["reinitialized"][n])
        for got, want in zip(jax.tree.leaves(jax.tree.map(lambda leaf: leaf[n], together)), jax.tree.leaves(alone)):
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_the_reseed_is_one_branch_for_all_conditions_not_a_select_under_vmap():
    # Under vmap a per-condition lax.cond computes both branches (k-means every iteration);
    # the refit decides once for all N, so its program holds a real conditional.
    priors, points, valid = _three_priors_in_three_states()
    jaxpr = jax.make_jaxpr(functools.partial(P.condition_step_priors, em_iterations=5, min_points_per_cluster=5.0))(
        priors, points, valid, 1.0, jax.random.PRNGKey(0))
    def loops(closed):
        return any(eq.primitive.name in ("scan", "while") or any(loops(sub) for sub in eq.params.get("branches", ()))
                   for eq in closed.jaxpr.eqns)

    # The reseed: a conditional with a branch that runs k-means' loops and one that keeps
    # the mixtures as they are (no equation).
    reseeds = [eq for eq in jaxpr.jaxpr.eqns if eq.primitive.name == "cond"
               and any(not branch.jaxpr.eqns for branch in eq.params["branches"])
               and any(loops(branch) for branch in eq.params["branches"])]
    assert len(reseeds) == 1
