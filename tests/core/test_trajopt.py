"""gpsjax.core.trajopt: the surrogate cost against log densities, the eta dual search on small
linear-Gaussian problems (active, inactive, saturated, indefinite, non-finite), jit/vmap
over conditions and the step-multiplier rule (CPU, float32)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import multivariate_normal

import builders
from gpsjax.core import lqr, trajopt
from gpsjax.core.types import (
    LinearGaussianController,
)

T, DX, DU = 10, 3, 2
DXU = DX + DU


def make_problem(seed, cost_drive=3.0):
    """Random stable-ish dynamics, a PD cost pulling away from 0, and a zero anchor."""
    rng = np.random.default_rng(seed)
    dyn = builders.jax_dynamics(builders.random_dynamics(rng, T, DX, DU, jitter=0.0))
    cost = builders.jax_cost(builders.random_cost(rng, T, DXU, drive=cost_drive, constant=False))
    anchor = LinearGaussianController.from_cov(
        jnp.zeros((T, DU, DX)), jnp.zeros((T, DU)), jnp.tile(0.1 * jnp.eye(DU), (T, 1, 1))
    )
    return cost, dyn, anchor


def random_controller(rng):
    return builders.jax_controller(builders.random_controller(rng, T, DX, DU))


@functools.partial(jax.jit, static_argnames="candidates")
def _search(cost, dyn, anchor, kl_target, eta_init, eta_max, candidates):
    return trajopt.dual_search_eta(cost, dyn, anchor, kl_target, eta_init, eta_max=eta_max,
                                   candidates=candidates)


def search(cost, dyn, anchor, kl_target, eta_init, eta_max=1e16, candidates=1):
    """One compiled dual search per candidate count (settings are traced arguments)."""
    f32 = jnp.float32
    return _search(cost, dyn, anchor, f32(kl_target), f32(eta_init), f32(eta_max), candidates)


# The sequential search, and the parallel one that evaluates 4 values of eta per round.
CANDIDATES = pytest.mark.parametrize("candidates", [1, 4])


backward = jax.jit(lqr.backward_pass)
forward = jax.jit(lqr.forward_pass)
kl_per_step = jax.jit(lqr.trajectory_kl)
plain_augmented = jax.jit(trajopt.augmented_cost)
expected_total = jax.jit(lqr.estimate_cost)


def total_kl(controller, anchor, dyn):
    return float(jnp.sum(kl_per_step(controller, anchor, forward(controller, dyn))))


def _neg_log(ctrl, t, x, u):
    c = jax.tree.map(np.asarray, ctrl)
    return -multivariate_normal(c.K[t] @ x + c.k[t], c.cov[t]).logpdf(u)


@pytest.mark.parametrize("badmm", [False, True])
def test_augmented_cost_matches_log_densities(badmm):
    """c~ of eqs. (13)-(14) evaluated as a quadratic equals the formula on densities
    (differences of two points per step, since normalisers are dropped)."""
    rng = np.random.default_rng(0)
    cost, _, _ = make_problem(0)
    anchor, policy = random_controller(rng), random_controller(rng)
    eta = 0.37
    nu = rng.uniform(0.01, 2.0, size=T) if badmm else np.zeros(T)
    lam = rng.normal(size=(T, DU)) if badmm else np.zeros((T, DU))
    kwargs = dict(nu=jnp.asarray(nu, jnp.float32), policy=policy, lagrange=jnp.asarray(lam, jnp.float32)) if badmm else {}
    aug = trajopt.augmented_cost(cost, jnp.float32(eta), anchor, **kwargs)

    def quad(q, t, xu):
        Cm, cv, cc = (np.asarray(a, np.float64) for a in (q.Cm[t], q.cv[t], q.cc[t]))
        return 0.5 * xu @ Cm @ xu + xu @ cv + cc

    def direct(t, xu):
        x, u = xu[:DX], xu[DX:]
        c = quad(cost, t, xu) - lam[t] @ u + nu[t] * _neg_log(policy, t, x, u)
        return c / (eta + nu[t]) + eta / (eta + nu[t]) * _neg_log(anchor, t, x, u)

    for t in range(T):
        a, b = rng.normal(size=DXU), rng.normal(size=DXU)
        np.testing.assert_allclose(
            quad(aug, t, a) - quad(aug, t, b), direct(t, a) - direct(t, b), rtol=1e-4, atol=1e-4
        )
    with pytest.raises(ValueError):
        trajopt.augmented_cost(cost, 1.0, anchor, nu=jnp.ones(T))


@CANDIDATES
def test_dual_search_meets_kl_target_and_cost_falls_with_target(candidates):
    cost, dyn, anchor = make_problem(1)
    anchor_cost = float(expected_total(anchor, dyn, cost))
    costs, etas = [], []
    for target in (0.05, 0.5, 5.0):
        ctrl, eta, kl, info = search(cost, dyn, anchor, target, 1.0, candidates=candidates)
        assert bool(info.converged) and not bool(info.inactive | info.saturated)
        assert abs(float(kl) - target) <= 0.1 * target
        # The reported KL is the KL of the returned controller, which is the LQR
        # solution of the surrogate at the returned eta.
        assert abs(total_kl(ctrl, anchor, dyn) - float(kl)) <= 1e-3 * target
        ref, non_pd = backward(plain_augmented(cost, eta, anchor), dyn)
        assert not bool(non_pd)
        np.testing.assert_allclose(ctrl.K, ref.K, rtol=1e-3, atol=1e-5)
        np.testing.assert_allclose(ctrl.k, ref.k, rtol=1e-3, atol=1e-5)
        costs.append(float(expected_total(ctrl, dyn, cost)))
        etas.append(float(eta))
        # Warm-starting from the answer needs a single evaluation.
        _, eta_w, _, info_w = search(cost, dyn, anchor, target, eta, candidates=candidates)
        assert int(info_w.iterations) == 1 and float(eta_w) == pytest.approx(float(eta))
    assert anchor_cost > costs[0] > costs[1] > costs[2]
    assert etas[0] > etas[1] > etas[2]


@CANDIDATES
def test_dual_search_inactive_constraint_accepts_eta_min(candidates):
    cost, dyn, anchor = make_problem(2)
    ctrl, eta, kl, info = search(cost, dyn, anchor, 1e6, 1.0, candidates=candidates)
    assert bool(info.inactive) and not bool(info.converged)
    assert float(eta) == pytest.approx(1e-8, rel=1e-3)
    assert 0 < float(kl) < 1e6
    ctrl5, _, _, info5 = search(cost, dyn, anchor, 5.0, 1.0, candidates=candidates)
    assert bool(info5.converged)
    assert float(expected_total(ctrl, dyn, cost)) < float(expected_total(ctrl5, dyn, cost))


@CANDIDATES
def test_dual_search_saturates_at_eta_max(candidates):
    cost, dyn, anchor = make_problem(3)
    ctrl, eta, kl, info = search(cost, dyn, anchor, 1e-6, 1.0, eta_max=10.0, candidates=candidates)
    assert bool(info.saturated) and not bool(info.converged)
    assert float(eta) == pytest.approx(10.0, rel=1e-3)
    assert float(kl) > 1e-6
    assert np.all(np.isfinite(ctrl.K))


@CANDIDATES
def test_dual_search_repairs_indefinite_cost(candidates):
    cost, dyn, anchor = make_problem(4)
    Cm = np.asarray(cost.Cm).copy()
    Cm[:, DX:, DX:] = -np.eye(DU)  # concave in u: only the KL term can make Q_uu PD
    Cm[:, :DX, DX:] = Cm[:, DX:, :DX] = 0.0
    cost = cost.replace(Cm=jnp.asarray(Cm))
    anchor = LinearGaussianController.from_cov(anchor.K, anchor.k, jnp.tile(jnp.eye(DU), (T, 1, 1)))
    _, non_pd_low = backward(plain_augmented(cost, jnp.float32(1e-3), anchor), dyn)
    assert bool(non_pd_low)

    target = 0.5
    ctrl, eta, kl, info = search(cost, dyn, anchor, target, 1e-6, candidates=candidates)
    for leaf in jax.tree.leaves(ctrl):
        assert np.all(np.isfinite(leaf))
    assert np.all(np.linalg.eigvalsh(np.asarray(ctrl.cov)) > 0)
    assert int(info.repairs) > 0
    assert bool(info.converged) and not bool(info.non_pd | info.fallback)
    assert abs(float(kl) - target) <= 0.1 * target
    _, non_pd = backward(plain_augmented(cost, eta, anchor), dyn)
    assert not bool(non_pd)


@CANDIDATES
def test_dual_search_never_returns_a_repaired_pass(candidates):
    """A cost so concave in u that Q_uu is PD only for eta > 10 (Q_uu = (Cuu + eta P) /
    (eta + ...) with Cuu = -10 I, P = I): with eta_max = 1 every pass needs a repair and the
    search saturates; the repaired controller solves a shifted problem, so the anchor must
    come back (flagged as a fallback), not it. With eta_max = 1e3 a PD solution exists and
    is returned."""
    cost, dyn, anchor = make_problem(4)
    Cm = np.asarray(cost.Cm).copy()
    Cm[:, DX:, DX:] = -10 * np.eye(DU)
    Cm[:, :DX, DX:] = Cm[:, DX:, :DX] = 0.0
    cost = cost.replace(Cm=jnp.asarray(Cm))
    anchor = LinearGaussianController.from_cov(anchor.K + 0.3, anchor.k + 0.1, jnp.tile(jnp.eye(DU), (T, 1, 1)))
    _, non_pd = backward(plain_augmented(cost, jnp.float32(1.0), anchor), dyn)
    assert bool(non_pd)
    ctrl, eta, kl, info = search(cost, dyn, anchor, 1e-3, 0.1, eta_max=1.0, candidates=candidates)
    assert bool(info.saturated) and bool(info.non_pd) and bool(info.fallback)
    jax.tree.map(np.testing.assert_array_equal, ctrl, anchor)
    assert float(eta) == pytest.approx(1.0) and float(kl) == 0.0
    ctrl, eta, kl, info = search(cost, dyn, anchor, 0.05, 0.1, eta_max=1e6, candidates=candidates)
    assert bool(info.converged) and not bool(info.non_pd | info.fallback) and float(eta) > 10.0
    assert np.all(np.linalg.eigvalsh(np.asarray(ctrl.cov)) > 0)
    assert 0.045 <= total_kl(ctrl, anchor, dyn) <= 0.055


@CANDIDATES
def test_dual_search_falls_back_to_anchor_on_nonfinite_dynamics(candidates):
    cost, dyn, anchor = make_problem(5)
    dyn = dyn.replace(Fm=dyn.Fm.at[3, 0, 0].set(jnp.nan))
    ctrl, eta, kl, info = search(cost, dyn, anchor, 0.5, 1.0, candidates=candidates)
    assert bool(info.fallback)
    np.testing.assert_array_equal(ctrl.K, anchor.K)
    np.testing.assert_array_equal(ctrl.cov, anchor.cov)
    assert np.isfinite(float(eta)) and float(kl) == 0.0


def test_parallel_search_meets_the_same_targets_in_fewer_rounds():
    """Evaluating 8 values of eta per round ends in the same state (converged, inactive or
    saturated) as the sequential search on every problem, its controller is the LQR
    solution at its eta with the KL it reports, and it needs at most half the rounds in
    total (rounds are the sequential passes a GPU waits for)."""
    rounds = {1: 0, 8: 0}
    for seed in range(3):
        cost, dyn, anchor = make_problem(seed)
        for target, eta0, eta_max in ((0.05, 1e-6, 1e16), (0.5, 1.0, 1e16), (5.0, 1e4, 1e16),
                                      (1e6, 1e4, 1e16), (1e-6, 1e-6, 10.0)):
            results = {K: search(cost, dyn, anchor, target, eta0, eta_max, candidates=K) for K in rounds}
            flags = {K: [bool(getattr(r[3], f)) for f in ("converged", "inactive", "saturated", "fallback")]
                     for K, r in results.items()}
            assert flags[8] == flags[1], (seed, target, flags)
            ctrl, eta, kl, info = results[8]
            if bool(info.converged):
                assert abs(float(kl) - target) <= 0.1 * target
            assert abs(total_kl(ctrl, anchor, dyn) - float(kl)) <= 1e-3 * max(float(kl), 1.0)
            ref, non_pd = backward(plain_augmented(cost, eta, anchor), dyn)
            assert not bool(non_pd)
            np.testing.assert_allclose(ctrl.K, ref.K, rtol=1e-3, atol=1e-5)
            for K, r in results.items():
                rounds[K] += int(r[3].iterations)
    assert 2 * rounds[8] <= rounds[1], rounds


def _synthetic_solver(kl_of_eta, non_pd_of_log_eta=lambda log_eta: False):
    """A stand-in for the backward pass whose KL is a given function of eta (the anchor
    shifted by log eta as its controller), to put the search's logic in cases a real LQR
    reaches only by round-off."""
    def solve(log_eta, cost, dynamics, anchor, *rest):
        controller = jax.tree.map(lambda a: a + 0.0 * log_eta, anchor).replace(k=anchor.k + log_eta)
        return controller, kl_of_eta(jnp.exp(log_eta)), jnp.asarray(non_pd_of_log_eta(log_eta))
    return solve


@pytest.mark.parametrize("candidates", [1, 3, 4, 8])
def test_a_failed_pass_at_eta_max_does_not_saturate_a_search_that_met_the_target(monkeypatch, candidates):
    """KL = 1 / eta, and only the pass at eta_max = 1e4 needs a repair (round-off). From a
    warm start near eta_max, K > 1 puts a first-round point at eta_max beside feasible
    ones: the search must still converge at eta = 1 / target = 1000, not call itself
    saturated and fall back to the anchor."""
    log_max = float(np.log(np.float32(1e4)))
    monkeypatch.setattr(trajopt, "_solve_at_eta", _synthetic_solver(lambda eta: 1.0 / eta,
                                                                    lambda le: le >= log_max - 1e-3))
    cost, dyn, anchor = make_problem(0)
    ctrl, eta, kl, info = trajopt.dual_search_eta(cost, dyn, anchor, 1e-3, 10 ** 3.6, eta_max=1e4,
                                                  candidates=candidates)
    assert bool(info.converged) and not bool(info.saturated | info.fallback)
    assert abs(float(kl) - 1e-3) <= 1e-4 and float(kl) == pytest.approx(1.0 / float(eta), rel=1e-4)
    np.testing.assert_allclose(ctrl.k, anchor.k + np.log(float(eta)), rtol=1e-5)


@pytest.mark.parametrize("candidates", [1, 4])
def test_a_non_finite_kl_is_never_returned(monkeypatch, candidates):
    """Every pass PD with a finite controller but a NaN KL: the search saturates, and what
    comes back is the anchor with kl = 0, flagged as a fallback, not the last controller."""
    monkeypatch.setattr(trajopt, "_solve_at_eta", _synthetic_solver(lambda eta: jnp.nan * eta))
    cost, dyn, anchor = make_problem(0)
    ctrl, eta, kl, info = trajopt.dual_search_eta(cost, dyn, anchor, 1e-3, 1.0, eta_max=1e4, candidates=candidates)
    assert bool(info.fallback) and float(kl) == 0.0
    jax.tree.map(np.testing.assert_array_equal, ctrl, anchor)


def test_candidates_must_be_a_positive_integer():
    cost, dyn, anchor = make_problem(0)
    with pytest.raises(ValueError, match="candidates"):
        trajopt.dual_search_eta(cost, dyn, anchor, 0.5, 1.0, candidates=0)


def test_vmap_over_conditions_matches_per_condition_calls():
    problems = [make_problem(10 + i) for i in range(3)]
    targets = jnp.array([0.1, 1.0, 3.0])
    eta_inits = jnp.array([1.0, 1e-3, 1e3])
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *problems)
    batched = jax.jit(jax.vmap(trajopt.dual_search_eta))(*stacked, targets, eta_inits)
    fwd = jax.jit(jax.vmap(lqr.forward_pass))
    bwd = jax.jit(jax.vmap(lqr.backward_pass))
    cost_b, dyn_b, anchor_b = stacked
    ctrl_b, non_pd_b = bwd(cost_b, dyn_b)
    traj_b = fwd(anchor_b, dyn_b)
    for i, (cost, dyn, anchor) in enumerate(problems):
        single = search(cost, dyn, anchor, targets[i], eta_inits[i])
        for got, want in zip(jax.tree.leaves(jax.tree.map(lambda a: a[i], batched)), jax.tree.leaves(single)):
            np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
        assert bool(single[3].converged)
        ctrl, non_pd = backward(cost, dyn)
        np.testing.assert_allclose(ctrl_b.K[i], ctrl.K, rtol=1e-5, atol=1e-6)
        assert bool(non_pd_b[i]) == bool(non_pd)
        np.testing.assert_allclose(traj_b.cov[i], forward(anchor, dyn).cov, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize(
    "mult, pred, act, expected",
    [
        (1.0, 1.0, 1.0, 5.0),     # perfect prediction: pred / (2 * 1e-4), clipped to 5x
        (1.0, 1.0, 2.0, 5.0),     # better than predicted: same floor, 5x
        (1.0, 1.0, 0.0, 0.5),     # no actual improvement: halve
        (1.0, 1.0, 0.5, 1.0),     # pred / (2 (pred - act)) = 1
        (2.0, 1.0, 0.75, 4.0),    # factor 2 times the old multiplier
        (1.0, -1.0, -3.0, 0.1),   # predicted worsening: factor clipped to 0.1
        (1.0, 0.0, 0.0, 0.1),     # nothing predicted: 0 -> 0.1
        (5.0, 1.0, 1.0, 10.0),    # 25 clipped to max_mult
        (0.05, -1.0, 0.0, 0.01),  # 0.005 clipped to min_mult
        (0.3, np.nan, 1.0, 0.3),  # non-finite improvement keeps the multiplier
        (0.3, 1.0, np.inf, 0.3),
        (np.nan, 1.0, 0.0, 0.5),  # non-finite multiplier restarts from 1
    ],
)
def test_adapt_step_multiplier(mult, pred, act, expected):
    got = jax.jit(trajopt.adapt_step_multiplier)(jnp.float32(mult), jnp.float32(pred), jnp.float32(act))
    assert float(got) == pytest.approx(expected, rel=1e-5)


def test_adapt_step_multiplier_vectorises_and_respects_bounds():
    got = jax.vmap(functools.partial(trajopt.adapt_step_multiplier, min_mult=0.5, max_mult=2.0))(
        jnp.ones(3), jnp.array([1.0, -1.0, 1.0]), jnp.array([1.0, 0.0, 0.5])
    )
    np.testing.assert_allclose(got, [2.0, 0.5, 1.0])
