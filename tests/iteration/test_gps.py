"""End to end: gps_iteration on a point mass with a nonlinear observation.

Truth: the point mass is linear with a quadratic cost, so the optimal cost from each
initial state comes from a numpy Riccati recursion (tests/systems.py), independent of
gpsjax. Both algorithms must get within a few percent of it in 10 iterations, and the
global policy must do nearly as well on initial states it never trained on.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax.iteration import gps, phases
from gpsjax.iteration.config import GPSConfig
from gpsjax.iteration.state import GPSProblem
from gpsjax.iteration.gps import evaluate, gps_iteration, gps_iteration_evaluating, init_gps_state, place_state
from systems import lqr_optimum, point_mass, point_mass_cost
from tasks import pointmass

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow

ITERATIONS = 10
# MDGPS runs with an entropy bonus: without one its covariances collapse (tested below).
MDGPS_BONUS = 1e-3


def _config(algorithm, **changes):
    values = dict(pointmass.TASK.defaults)
    values.pop("iterations")
    if algorithm == "mdgps":
        values["entropy_bonus"] = MDGPS_BONUS
    return GPSConfig(**values, algorithm=algorithm).replace(**changes)


def _optimum(conditions, T):
    return np.array([lqr_optimum(np.concatenate([np.asarray(c), np.zeros(2)]), T)[0] for c in conditions])


def _train(algorithm, conditions=None, iterations=ITERATIONS, on_iteration=None, **changes):
    config = _config(algorithm, **changes)
    if conditions is None:
        conditions = pointmass.TASK.training_conditions(0, config.conditions)
    problem = GPSProblem(env=point_mass(), conditions=jnp.asarray(conditions), cost_fn=point_mass_cost)
    state = init_gps_state(problem, config, jax.random.PRNGKey(0))
    history = []
    for i in range(iterations):
        if on_iteration is not None:
            state = on_iteration(i, state)
        state, metrics = gps_iteration(problem, state, jax.random.PRNGKey(i))
        history.append(jax.device_get(metrics))
    return problem, state, history


@pytest.fixture(scope="module")
def badmm_run():
    # Changing a traced hyperparameter mid-run must not recompile (checked below).
    def change_kl_step(i, state):
        return state.replace(config=state.config.replace(kl_step=jnp.float32(0.8 if i % 2 else 1.0)))

    before = gps_iteration._cache_size()
    run = _train("badmm", on_iteration=change_kl_step)
    return run, gps_iteration._cache_size() - before


def _policy_variance(state):
    return float(jnp.mean(jnp.diagonal(state.policy.cov, axis1=-2, axis2=-1)))


@pytest.fixture(scope="module")
def mdgps_run():
    variances = []

    def record(i, state):
        variances.append(_policy_variance(state))
        return state

    problem, state, history = _train("mdgps", on_iteration=record)
    return problem, state, history, variances + [_policy_variance(state)]


@pytest.fixture(scope="module")
def sequential_eta_run():
    """BADMM with the thesis' dual search: one value of eta per pass (the default evaluates
    8 per round)."""
    return _train("badmm", eta_candidates=1)


@pytest.mark.parametrize("algorithm", ["badmm", "mdgps", "badmm, one eta per pass"])
def test_reaches_the_optimal_cost_and_generalises(algorithm, request):
    if algorithm == "badmm":
        (problem, state, history), _ = request.getfixturevalue("badmm_run")
        assert state.config.eta_candidates == 8
    elif algorithm == "mdgps":
        problem, state, history, _ = request.getfixturevalue("mdgps_run")
    else:
        problem, state, history = request.getfixturevalue("sequential_eta_run")
        # The default's 8 values per round need fewer sequential rounds than this search.
        (_, _, parallel), _ = request.getfixturevalue("badmm_run")
        rounds = lambda h: np.mean([np.mean(m["eta_iterations"]) for m in h])
        assert rounds(parallel) < 0.6 * rounds(history), (rounds(parallel), rounds(history))
    T = state.config.T
    optimum = _optimum(problem.conditions, T)
    unseen = jnp.asarray(pointmass.TASK.test_conditions(0, 16))
    result = evaluate(problem, state, unseen)
    local = np.asarray(result["local_cost"])
    # Within a few percent of the Riccati optimum on every training condition.
    np.testing.assert_array_less(local, optimum * 1.07)
    # The global policy reproduces the local controllers where it was trained ...
    np.testing.assert_array_less(np.asarray(result["policy_train_cost"]), optimum * 1.10)
    # ... and generalises: on unseen initial states it is close to optimal there too, far
    # better than doing nothing (zero action).
    unseen_optimum = _optimum(unseen, T)
    policy_unseen = np.asarray(result["policy_test_cost"])
    passive = np.array([float(point_mass_cost(jnp.zeros(4).at[:2].set(c), jnp.zeros(2))) * T for c in unseen])
    assert policy_unseen.mean() < 1.2 * unseen_optimum.mean()
    assert policy_unseen.mean() < 0.5 * passive.mean()
    # Cost fell; nothing diverged or needed a fallback.
    assert history[-1]["sample_cost"].mean() < 0.5 * history[0]["sample_cost"].mean()
    assert all(h["invalid_samples"] == 0 and h["trajopt_fallbacks"] == 0 for h in history)


def test_one_rollout_for_samples_and_evaluation_matches_the_two_programs(badmm_run):
    """gps_iteration_evaluating simulates the iteration's samples and the evaluation of the
    state it starts from as one batch: its evaluation equals ``evaluate`` of that state,
    its samples those of ``gps_iteration`` with the same key (their costs), and the state
    it returns performs as gps_iteration's does (batching changes float rounding only)."""
    (problem, state, _), _ = badmm_run
    unseen = jnp.asarray(pointmass.TASK.test_conditions(0, 16))
    key = jax.random.PRNGKey(99)
    fused_state, fused_metrics, fused_evaluation = gps_iteration_evaluating(problem, state, key, unseen)
    new_state, metrics = gps_iteration(problem, state, key)
    evaluation = evaluate(problem, state, unseen)
    for name in ("local", "policy_train", "policy_test"):
        np.testing.assert_allclose(fused_evaluation[f"{name}_cost"], evaluation[f"{name}_cost"], rtol=1e-5)
        np.testing.assert_allclose(fused_evaluation[name].X, evaluation[name].X, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(fused_metrics["sample_cost"], metrics["sample_cost"], rtol=1e-5)
    assert int(fused_metrics["invalid_samples"]) == int(metrics["invalid_samples"]) == 0
    after_fused, after = evaluate(problem, fused_state, unseen), evaluate(problem, new_state, unseen)
    for name in ("local_cost", "policy_train_cost", "policy_test_cost"):
        np.testing.assert_allclose(after_fused[name], after[name], rtol=1e-2)
    # A second call, on the state it returned, compiles nothing new.
    compiled = gps_iteration_evaluating._cache_size()
    jax.block_until_ready(gps_iteration_evaluating(problem, fused_state, jax.random.PRNGKey(100), unseen))
    assert gps_iteration_evaluating._cache_size() == compiled


def test_condition_jitter_moves_each_sampling_start_within_its_bound_and_keeps_the_noise():
    """GPSConfig.condition_jitter: each of a condition's M samples starts from its own
    uniform draw within +-jitter * scale of the condition (only where the scale is > 0);
    the exploration noise is the one without jitter (zero gains: the same actions); the
    one-rollout program samples the same starts."""

    jitter = 0.05
    config = _config("badmm", condition_jitter=jitter)
    conditions = jnp.asarray(pointmass.TASK.training_conditions(0, config.conditions))
    plain = GPSProblem(env=point_mass(), conditions=conditions, cost_fn=point_mass_cost)
    problem = plain.replace(condition_jitter_scale=jnp.array([1.0, 0.0]))
    state = init_gps_state(problem, config, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(3)
    samples = phases.sample(problem, config, state.controllers, key)
    unjittered = phases.sample(plain, config, state.controllers, key)  # no scale: no jitter
    offsets = np.asarray(samples.X[:, :, 0, :2] - conditions[:, None])
    assert np.all(np.abs(offsets[..., 0]) <= jitter) and np.all(offsets[..., 1] == 0)
    assert offsets[..., 0].std() > 0.4 * jitter  # uniform on +-a: std a / sqrt(3)
    np.testing.assert_array_equal(np.asarray(unjittered.X[:, :, 0, :2]),
                                  np.broadcast_to(conditions[:, None], unjittered.X[:, :, 0, :2].shape))
    np.testing.assert_allclose(np.asarray(samples.U), np.asarray(unjittered.U), rtol=1e-6, atol=1e-7)
    together, _, _ = phases.sample_and_evaluate(problem, state, key, conditions[:2])
    np.testing.assert_allclose(np.asarray(together.X), np.asarray(samples.X), rtol=1e-5, atol=1e-6)


def test_policy_samples_act_with_the_policy_and_its_own_noise():
    """GPSConfig.policy_samples: Mp more rows per condition act with the global policy, u =
    mu(o) + chol eps (eps ~ N(0, I)), so u - mu(o) has the policy's (correlated) covariance;
    they start as the sampling rows (jittered alike, by draws of their own), and the
    controllers' samples and the evaluation rows after them are unchanged."""
    from gpsjax.core import policy as policy_lib

    jitter, Mp = 0.05, 20
    config = _config("badmm", condition_jitter=jitter, policy_samples=Mp)
    conditions = jnp.asarray(pointmass.TASK.training_conditions(0, config.conditions))
    problem = GPSProblem(env=point_mass(), conditions=conditions, cost_fn=point_mass_cost,
                         condition_jitter_scale=jnp.array([1.0, 0.0]))
    state = init_gps_state(problem, config, jax.random.PRNGKey(0))
    policy_cov = jnp.array([[0.04, 0.012], [0.012, 0.01]])
    state = state.replace(policy=policy_lib.set_covariance(state.policy, policy_cov))
    key = jax.random.PRNGKey(3)
    samples, policy_samples, evaluation = phases.sample_and_evaluate(problem, state, key)
    assert evaluation is None and policy_samples.X.shape[:2] == (config.conditions, Mp)
    assert bool(jnp.all(policy_samples.valid))
    mean = phases.policy_network(config, problem.env).mean(state.policy, policy_samples.O)
    residual = np.asarray(policy_samples.U - mean).reshape(-1, 2)  # 4 x 20 x 40 draws
    np.testing.assert_allclose(residual.mean(0), 0.0, atol=0.01)
    np.testing.assert_allclose(np.cov(residual.T), np.asarray(policy_cov), rtol=0.1, atol=2e-3)
    offsets = np.asarray(policy_samples.X[:, :, 0, :2] - conditions[:, None])
    assert np.all(np.abs(offsets[..., 0]) <= jitter) and np.all(offsets[..., 1] == 0)
    assert offsets[..., 0].std() > 0.4 * jitter
    both = min(Mp, config.samples)
    sample_offsets = np.asarray(samples.X[:, :both, 0, 0] - conditions[:, None, 0])
    assert not np.allclose(offsets[:, :both, 0], sample_offsets)  # not the controllers' draws
    without = phases.sample(problem, config.replace(policy_samples=0), state.controllers, key)
    np.testing.assert_allclose(np.asarray(samples.X), np.asarray(without.X), rtol=1e-5, atol=1e-6)
    # With evaluation rows after them (the one-rollout program): the same samples, and the
    # evaluation of ``evaluate``.
    tests = conditions[:2] * 0.5
    samples_too, policy_too, evaluation = phases.sample_and_evaluate(problem, state, key, tests)
    np.testing.assert_allclose(np.asarray(policy_too.X), np.asarray(policy_samples.X), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(samples_too.X), np.asarray(samples.X), rtol=1e-5, atol=1e-6)
    alone = evaluate(problem, state, tests)
    for name in ("local", "policy_train", "policy_test"):
        np.testing.assert_allclose(np.asarray(evaluation[name].X), np.asarray(alone[name].X), rtol=1e-5, atol=1e-5)


def test_policy_samples_teach_the_policy_where_it_goes_and_are_counted_when_they_diverge():
    """With policy_samples the S-step fits the controllers' actions at the states the
    policy itself visits (DAgger-style): after one iteration from a random policy, on a
    fresh draw of the old policy's rollouts its error against K x + k there is a fraction
    of the error of a policy trained on the controllers' samples alone. Diverged policy
    samples are counted and kept out of the state."""

    Mp = 10
    conditions = jnp.asarray(pointmass.TASK.training_conditions(0, 4))
    problem = GPSProblem(env=point_mass(), conditions=conditions, cost_fn=point_mass_cost)
    config = _config("badmm", policy_samples=Mp)
    start = init_gps_state(problem, config, jax.random.PRNGKey(0))
    # Controllers that act (a PD law) so that their labels differ from the random policy.
    K = jnp.broadcast_to(jnp.array([[-4.0, 0.0, -2.0, 0.0], [0.0, -4.0, 0.0, -2.0]]), start.controllers.K.shape)
    start = start.replace(controllers=start.controllers.replace(K=K))
    _, fresh, _ = phases.sample_and_evaluate(problem, start, jax.random.PRNGKey(7))
    errors = {}
    for count in (0, Mp):
        state = start.replace(config=start.config.replace(policy_samples=count))
        new_state, metrics = gps_iteration(problem, state, jax.random.PRNGKey(1))
        if count:
            assert int(metrics["invalid_policy_samples"]) == 0
            assert np.all(np.isfinite(np.asarray(metrics["policy_sample_cost"])))
        labels = jnp.einsum("ntux,nmtx->nmtu", new_state.controllers.K, fresh.X) + new_state.controllers.k[:, None]
        fitted = phases.policy_network(config, problem.env).mean(new_state.policy, fresh.O)
        errors[count] = float(jnp.mean(jnp.sum((fitted - labels) ** 2, -1)))
    assert errors[Mp] < 0.5 * errors[0], errors  # 0.0123 against 0.313 when written
    # A policy whose noise factor is NaN diverges on its own rows only: counted, weighted 0,
    # and the S-step sets a finite covariance afresh.
    broken = start.replace(policy=start.policy.replace(chol=jnp.full_like(start.policy.chol, jnp.nan)))
    new_state, metrics = gps_iteration(problem, broken, jax.random.PRNGKey(2))
    assert int(metrics["invalid_policy_samples"]) == 4 * Mp and int(metrics["invalid_samples"]) == 0
    for leaf in jax.tree.leaves(new_state):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf))), "a NaN policy sample leaked into the GPS state"


def test_compiles_once_across_iterations_and_hyperparameters(badmm_run):
    _, new_compilations = badmm_run
    assert new_compilations == 1


def test_diverged_condition_is_counted_not_propagated(badmm_run):
    (problem, state, _), _ = badmm_run
    conditions = np.array(problem.conditions)
    conditions[1] = np.nan
    broken = problem.replace(conditions=jnp.asarray(conditions))  # placed like the original
    new_state, metrics = gps_iteration(broken, state, jax.random.PRNGKey(99))
    assert int(metrics["invalid_samples"]) == state.config.samples
    for leaf in jax.tree.leaves(new_state):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf))), "a NaN sample leaked into the GPS state"


def test_a_sample_whose_cost_overflows_is_invalid_like_a_diverged_one(badmm_run):
    """Finite states whose cost is not (a cost scaled by 1e30, a start 1e5 away: float32's
    3.4e38 exceeded on one condition only) used to be fitted and trained on with a cost of
    inf, counted nowhere. Now they are invalid, counted, weighted 0, reported NaN (no valid
    sample: not a cost of 0), and the evaluation counts the condition's rollouts as
    diverged."""
    (problem, state, _), _ = badmm_run
    conditions = np.array(problem.conditions)
    conditions[1] = 1e5
    far = problem.replace(conditions=jnp.asarray(conditions), cost_fn=lambda x, u: 1e30 * point_mass_cost(x, u))
    sampled = phases.sample(far, state.config, state.controllers, jax.random.PRNGKey(98))
    _, costs = phases.with_finite_costs(far, sampled)
    # The premise: finite rollouts (valid as such) everywhere, infinite costs on condition 1 only.
    assert bool(sampled.valid.all()) and not np.isfinite(np.asarray(costs)[1]).any()
    assert np.isfinite(np.delete(np.asarray(costs), 1, axis=0)).all()
    new_state, metrics = gps_iteration(far, state, jax.random.PRNGKey(98))
    assert int(metrics["invalid_samples"]) == state.config.samples
    sample_cost = np.asarray(metrics["sample_cost"])
    assert np.isnan(sample_cost[1]) and np.isfinite(np.delete(sample_cost, 1)).all()
    for leaf in jax.tree.leaves(new_state):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf))), "an infinite-cost sample leaked into the GPS state"
    result = evaluate(far, state, far.conditions[:1])
    assert not bool(result["local"].valid[1, 0]) and bool(result["local"].valid[0, 0])
    assert np.isinf(np.asarray(result["local_cost"])[1])


def test_a_state_or_conditions_that_do_not_fit_the_problem_are_refused_by_name(badmm_run):
    """Checked on shapes while the program is traced, before anything runs. evaluate with a
    problem of more conditions than the state used to cut the wrong rows out of its batch
    (the unseen rows were a training condition's) and return them without a word."""
    (problem, state, _), _ = badmm_run
    N = state.config.conditions
    more = problem.replace(conditions=jnp.concatenate([problem.conditions, problem.conditions[:1]]))
    for call in (lambda: evaluate(more, state, problem.conditions),
                 lambda: gps_iteration(more, state, jax.random.PRNGKey(0))):
        with pytest.raises(ValueError, match=re.escape(f"the problem has training conditions of shape ({N + 1}, 2), "
                                                       f"but the state was made for config.conditions={N}")):
            call()
    for tests in (jnp.zeros((2, 3)), jnp.zeros((2,))):
        with pytest.raises(ValueError, match=re.escape("test_conditions must be [P, dC=2]")):
            evaluate(problem, state, tests)
    K = state.controllers.K
    wrong = state.replace(controllers=state.controllers.replace(K=jnp.zeros(K.shape[:-1] + (K.shape[-1] + 1,))))
    with pytest.raises(ValueError, match=r"state.controllers.K has shape .* but this config and environment need"):
        evaluate(problem, wrong, problem.conditions)


@pytest.mark.parametrize("change, message", [
    (dict(cost_fn=None), "cost_fn must be a function"),
    (dict(conditions=[[0.0, 0.0], [0.1, 0.0]]), "conditions must be a float array [N, dC] (jnp.asarray it), got a list"),
    (dict(conditions=jnp.zeros((0, 2))), "conditions must hold at least one condition"),
    (dict(conditions=jnp.array([[0.0, 0.0], [jnp.nan, 0.0]])), "conditions must be finite; row(s) 1 hold NaN or inf"),
    (dict(cost_fn=lambda x, u: (point_mass_cost(x, u), 0.0)), "cost_fn(x, u) must return a scalar, got a tuple"),
])
def test_a_problem_that_cannot_work_is_refused_in_one_line(change, message):
    # Were: "not enough values to unpack", AttributeError on a list or a tuple, an
    # IndexError deep in JAX, and a NaN start accepted (its condition reported a cost of 0).
    fields = dict(env=point_mass(), conditions=jnp.zeros((2, 2)), cost_fn=point_mass_cost) | change
    with pytest.raises(ValueError, match=re.escape(message)):
        init_gps_state(GPSProblem(**fields), _config("badmm", conditions=2), jax.random.PRNGKey(0))


def test_initial_controllers_of_another_shape_are_refused():
    # Were a dot_general or scan shape error in the first iteration.
    from gpsjax.iteration.gps import init_controllers

    config = _config("badmm", conditions=2)
    problem = GPSProblem(env=point_mass(), conditions=jnp.zeros((2, 2)), cost_fn=point_mass_cost)
    for controllers in (init_controllers(config, 5, 2), init_controllers(config.replace(T=config.T + 2), 4, 2)):
        with pytest.raises(ValueError, match=r"controllers\.K has shape .* need \(2, \d+, 2, 4\)"):
            init_gps_state(problem, config, jax.random.PRNGKey(0), controllers)


def test_dual_update_keeps_duals_where_the_policy_kl_or_gap_is_nan():
    from gpsjax.iteration.phases import dual_update as _dual_update

    config = _config("badmm").replace(lagrange_rate=0.5)
    nu = jnp.full((2, 3), 0.01)
    lagrange = jnp.zeros((2, 3, 1))
    policy_kl = jnp.array([[1.0, jnp.nan, 0.0], [jnp.inf, 1.0, 0.0]])
    gap = jnp.ones((2, 3, 1)).at[1, 2, 0].set(jnp.nan)
    new_nu, new_lagrange = _dual_update(config, policy_kl, gap, nu, lagrange)
    # nu_t: x1.05 at or above the 0.2 target (inf included), x0.75 below, unchanged where
    # the KL is NaN. lambda_t += alpha nu_t gap_t, unchanged where the gap is NaN.
    np.testing.assert_allclose(np.asarray(new_nu), [[0.0105, 0.01, 0.0075], [0.0105, 0.0105, 0.0075]],
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(new_lagrange)[..., 0], [[0.005, 0.005, 0.005], [0.005, 0.005, 0.0]],
                               rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(new_nu))) and np.all(np.isfinite(np.asarray(new_lagrange)))


def test_policy_lr_takes_effect_without_recompiling(badmm_run):
    """policy_lr is a traced field: 0 freezes the policy's weights, the default moves them,
    and neither change compiles the iteration again."""
    (problem, state, history), _ = badmm_run
    params = lambda s: jax.tree.leaves(s.policy.params)
    # place_state commits every leaf (jit keys its cache on that too, so the first call
    # may compile for this all-committed state; the second, with another lr, must not).
    with_lr = lambda lr: place_state(state.replace(config=state.config.replace(policy_lr=jnp.float32(lr))))
    frozen, _ = gps_iteration(problem, with_lr(0.0), jax.random.PRNGKey(7))
    before = gps_iteration._cache_size()
    moved, _ = gps_iteration(problem, with_lr(1e-3), jax.random.PRNGKey(7))
    assert all(np.array_equal(a, b) for a, b in zip(params(frozen), params(state)))
    assert any(not np.allclose(a, b) for a, b in zip(params(moved), params(state)))
    assert gps_iteration._cache_size() == before
    # The policy prior's EM and the policy linearisation report their failures too.
    assert all(int(h["policy_prior_failures"]) == 0 and int(h["policy_fit_failures"]) == 0 for h in history)


def test_inner_iterations_warm_start_each_dual_search_from_the_last(monkeypatch):
    """With inner_iterations > 1 the second C-step's eta search starts where the first
    ended, not from the iteration's starting eta (traced only: nothing compiles)."""
    from gpsjax.iteration import gps, phases

    calls = []
    real_c_step = phases.c_step

    def spy(config, cost, dynamics, anchor, step_mult, eta_init, **kwargs):
        out = real_c_step(config, cost, dynamics, anchor, step_mult, eta_init, **kwargs)
        calls.append((eta_init, out.warm_start))
        return out

    monkeypatch.setattr(phases, "c_step", spy)
    config = _config("badmm").replace(inner_iterations=2, T=5, samples=3, policy_steps=2)
    problem = GPSProblem(env=point_mass(), conditions=jnp.zeros((config.conditions, 2)), cost_fn=point_mass_cost)
    state = init_gps_state(problem, config, jax.random.PRNGKey(0))
    jax.eval_shape(gps._gps_iteration, problem, state, jax.random.PRNGKey(1))
    assert len(calls) == 2
    assert calls[1][0] is calls[0][1]


def test_a_search_that_fell_back_restarts_from_the_configured_eta():
    """A condition whose dual search fell back (anchor kept, eta = eta_max) starts its next
    search from config.eta_init, not from eta_max: there a pass is non-PD in round-off, and
    on an H200 (cylinder seed 0, 2026-12-20) each later search stopped after that one round
    and fell back again, 40 iterations in a row. The other conditions keep their eta."""
    from builders import jax_controller, jax_cost, jax_dynamics, random_controller, random_cost, random_dynamics

    def problem(seed, T=3, dX=3, dU=2):
        rng = np.random.default_rng(seed)
        return (jax_cost(random_cost(rng, T, dX + dU)), jax_dynamics(random_dynamics(rng, T, dX, dU)),
                jax_controller(random_controller(rng, T, dX, dU)))

    cost, dynamics, anchor = jax.tree.map(lambda *a: jnp.stack(a), *(problem(s) for s in (0, 1)))
    cost = cost.replace(cv=cost.cv.at[1].set(jnp.nan))  # no usable pass for condition 1
    config = GPSConfig(T=3, conditions=2, eta_init=0.25, eta_candidates=1)  # the cylinder's search
    c_step = jax.jit(phases.c_step, static_argnums=0)(config, cost, dynamics, anchor, jnp.ones(2), jnp.array([2.0, 2.0]))
    assert not bool(c_step.search.fallback[0]) and bool(c_step.search.fallback[1])
    assert float(c_step.eta[1]) == pytest.approx(config.eta_max, rel=1e-6)  # reported as before
    assert float(c_step.warm_start[1]) == pytest.approx(0.25)
    assert float(c_step.warm_start[0]) == float(c_step.eta[0]) and float(c_step.eta[0]) != 2.0


def test_every_matrix_product_is_full_float32():
    """The iteration and the evaluation ask for full float32 products (HIGHEST), so a GPU
    does not compute the LQR, dynamics fit and priors in TF32 (JAX's default there). Read
    from the lowered programs: tracing only, nothing compiles."""
    config = _config("badmm").replace(T=5, samples=3, policy_steps=2)
    problem = GPSProblem(env=point_mass(), conditions=jnp.zeros((config.conditions, 2)), cost_fn=point_mass_cost)
    state = init_gps_state(problem, config, jax.random.PRNGKey(0))
    tests = jnp.zeros((2, 2))
    # (gps_iteration_evaluating traces the same _iterate.)
    for lowered in (gps_iteration.lower(problem, state, jax.random.PRNGKey(1)), evaluate.lower(problem, state, tests)):
        dots = [line for line in lowered.as_text().splitlines() if "stablehlo.dot_general" in line]
        assert dots and all("precision = [HIGHEST, HIGHEST]" in line for line in dots), \
            [line for line in dots if "HIGHEST" not in line][:3]


def test_a_config_recorded_before_a_field_keeps_the_behaviour_it_ran_with():
    """eta_candidates' default is 8, but a run.json written before the field existed ran
    one eta per pass: reading it back (resume, evaluate.py) must give 1, and a stored
    value must win over both."""
    stored = GPSConfig().to_dict()
    assert stored["eta_candidates"] == 8
    del stored["eta_candidates"]
    assert GPSConfig.from_dict(stored).eta_candidates == 1
    assert GPSConfig.from_dict(dict(stored, eta_candidates=4)).eta_candidates == 4


@pytest.mark.parametrize("obs_scale, expected", [("dim", ()), ("group", ((0, 2), (2, 6)))])
def test_the_s_step_scales_the_environments_groups_only_with_obs_scale_group(monkeypatch, obs_scale, expected):
    """The policy's z-score pools the env's obs_groups only when the config asks for it (the
    thesis' per-entry scale otherwise); traced only, nothing compiles."""
    from gpsjax.iteration import gps

    seen = []
    real_train = phases.policy_lib.train

    def spy(network, *args, **kwargs):
        seen.append(network.obs_groups)
        return real_train(network, *args, **kwargs)

    monkeypatch.setattr(phases.policy_lib, "train", spy)
    config = _config("badmm").replace(T=5, samples=3, policy_steps=2, obs_scale=obs_scale)
    env = point_mass().replace(obs_groups=((0, 2), (2, 6)))
    problem = GPSProblem(env=env, conditions=jnp.zeros((config.conditions, 2)), cost_fn=point_mass_cost)
    state = init_gps_state(problem, config, jax.random.PRNGKey(0))
    jax.eval_shape(gps._gps_iteration, problem, state, jax.random.PRNGKey(1))
    assert seen == [expected]


def test_mdgps_without_an_entropy_bonus_collapses_the_policy_covariance(mdgps_run):
    """The MDGPS failure seen on finger, on a system whose optimum is known: once the step
    rule lets the KL bound grow, eta falls towards 0 and the C-step's covariance to
    eta C_uu^-1; the policy's covariance (the harmonic mean of the controllers') follows
    within a few iterations. The entropy bonus (entropy_bonus, traced: same program)
    keeps it, and the run still reaches the optimum (test above)."""
    *_, with_bonus = mdgps_run
    without = []

    def record(i, state):
        without.append(_policy_variance(state))
        return state

    _train("mdgps", iterations=5, on_iteration=record, entropy_bonus=0.0)
    initial = with_bonus[0]
    assert min(without) < 1e-3 * initial
    assert min(with_bonus) > 0.1 * initial


def test_mdgps_step_size_follows_the_anchor_not_the_local_controllers(mdgps_run):
    """MDGPS' step rule measures the actual improvement of the C-step's anchor (the
    linearised global policy): if the policy improved as the C-step predicted the step
    grows 5x; if it did not improve on the last anchor at all, the step halves, however
    well the local controllers did."""
    from gpsjax.iteration.phases import adapt_step_size as _adapt_step_size

    problem, state, history, _ = mdgps_run
    previous = state.previous
    mult = np.asarray(state.step_mult)
    config = state.config
    adapt = lambda measured: _adapt_step_size(config, previous, state.controllers, measured, previous.dynamics,
                                              previous.cost, state.step_mult)
    as_predicted, not_better = adapt(state.controllers), adapt(previous.anchor)
    clip = lambda m: np.clip(m, float(config.min_step_mult), float(config.max_step_mult))
    np.testing.assert_allclose(np.asarray(as_predicted), clip(5 * mult), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(not_better), clip(0.5 * mult), rtol=1e-5)


@pytest.mark.parametrize("bonus", [0.0, 0.05])
def test_step_rule_judges_the_objective_the_c_step_minimises(bonus):
    """A C-step that only moves the action covariance from 1e-3 I towards b R^-1 (what an
    entropy bonus b makes it do; the mean unchanged) raises the expected cost by
    tr(R dSigma) / 2 per step and lowers E[cost] - b H, which is convex in Sigma with its
    minimum at b R^-1. With the dynamics and cost unchanged, prediction and outcome agree:
    judged on the bonused objective the step grows (x5, cbfinn's rule for pred = act > 0);
    without a bonus, the same covariance move is a predicted worsening and shrinks it (x0.1)."""
    from gpsjax.iteration import gps as gps_lib
    from gpsjax.core.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost

    T, dX, dU = 4, 2, 2
    R = jnp.eye(dU)
    Cm = jnp.zeros((T, dX + dU, dX + dU)).at[:, dX:, dX:].set(R).at[:, :dX, :dX].set(jnp.eye(dX))
    cost = QuadraticCost(Cm=Cm[None], cv=jnp.zeros((1, T, dX + dU)), cc=jnp.zeros((1, T)))
    Fm = jnp.broadcast_to(jnp.concatenate([0.9 * jnp.eye(dX), 0.1 * jnp.eye(dX)], 1), (1, T, dX, dX + dU))
    dynamics = LinearGaussianDynamics(Fm=Fm, fv=jnp.zeros((1, T, dX)), cov=jnp.full((1, T, dX, dX), 0.0) +
                                      1e-4 * jnp.eye(dX), x0_mean=jnp.ones((1, dX)), x0_cov=1e-4 * jnp.eye(dX)[None])
    gains = lambda var: LinearGaussianController.from_cov(jnp.zeros((1, T, dU, dX)), jnp.zeros((1, T, dU)),
                                                          jnp.broadcast_to(var * jnp.eye(dU), (1, T, dU, dU)))
    before, after = gains(1e-3), gains(0.05)  # b R^-1 for b = 0.05
    previous = gps_lib.PreviousIteration(anchor=before, dynamics=dynamics, cost=cost, available=jnp.ones((), bool))
    config = GPSConfig(T=T, conditions=1, entropy_bonus=bonus)
    # BADMM: the anchor measured now is the last C-step's result (the sampling controllers).
    new = phases.adapt_step_size(config, previous, after, after, dynamics, cost, jnp.ones((1,)))
    assert float(new[0]) == pytest.approx(5.0 if bonus else 0.1)


def test_the_deployed_policy_is_the_moving_average_of_the_fits_and_training_never_reads_it():
    """GPSConfig.policy_average_decay: the state keeps a_k = d a_(k-1) + (1 - d) theta_k of
    the S-steps' fits theta_k (a_1 = theta_1), computed here in NumPy from the fits of a run
    without it; that run's controllers and fits are the same bit for bit (training never
    reads the average); and evaluate rolls out the average, not the last fit."""
    decay, iterations = 0.5, 3
    fits = []

    def record(i, state):
        if i:
            fits.append(jax.device_get(state.policy.params))
        return state

    problem, plain, _ = _train("badmm", iterations=iterations, on_iteration=record)
    fits.append(jax.device_get(plain.policy.params))
    _, averaged, _ = _train("badmm", iterations=iterations, policy_average_decay=decay)
    assert plain.policy_average is None
    for a, b in zip(jax.tree.leaves((plain.controllers, plain.policy.params)),
                    jax.tree.leaves((averaged.controllers, averaged.policy.params))):
        np.testing.assert_array_equal(a, b)
    expected = fits[0]
    for fit in fits[1:]:
        expected = jax.tree.map(lambda a, p: decay * np.asarray(a, np.float64) + (1 - decay) * p, expected, fit)
    for want, got in zip(jax.tree.leaves(expected), jax.tree.leaves(averaged.policy_average)):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)

    unseen = jnp.asarray(pointmass.TASK.test_conditions(0, 6))
    deployed = evaluate(problem, averaged, unseen)
    by_hand = plain.replace(policy=plain.policy.replace(params=jax.tree.map(jnp.asarray, averaged.policy_average)))
    reference, last_fit = evaluate(problem, by_hand, unseen), evaluate(problem, plain, unseen)
    # The same parameters in another program: XLA may fuse (and round) differently, and 40
    # steps of feedback carry that along (up to 3e-6 seen on one CPU), while the average and
    # the last fit differ by about 5 here, so that a few 1e-5 still tells them apart.
    rollout_tolerance = dict(rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(deployed["policy_test"].U, reference["policy_test"].U, **rollout_tolerance)
    # The local controllers are the same (bit for bit, above); their cost, summed in another
    # program, to a float32 rounding.
    np.testing.assert_allclose(deployed["local_cost"], last_fit["local_cost"], rtol=1e-6)
    assert np.abs(np.asarray(deployed["policy_test"].U) - np.asarray(last_fit["policy_test"].U)).max() > 1e-2
    # Beside the average, the same batch rolls out the last fit: the plain run's policy rows.
    assert "last_fit_test" not in last_fit
    for name in ("train", "test"):
        np.testing.assert_allclose(deployed[f"last_fit_{name}"].U, last_fit[f"policy_{name}"].U, **rollout_tolerance)
    # The fused program (samples and evaluation in one batch) evaluates the same rows.
    _, _, fused = gps_iteration_evaluating(problem, averaged, jax.random.PRNGKey(50), unseen)
    for name in ("policy_test", "last_fit_test", "last_fit_train"):
        np.testing.assert_allclose(fused[name].U, deployed[name].U, **rollout_tolerance)


def test_the_deployed_ensemble_acts_with_the_mean_of_the_last_fits_and_training_never_reads_it():
    """GPSConfig.policy_ensemble = K: slot i mod K holds the fit of iteration i; an
    iteration from a state whose ensemble is replaced by garbage trains the same
    controllers and fit bit for bit (training never reads it); the evaluation's policy rows
    act, at every observation they saw, with the mean of the last K fits' actions computed
    here from those fits; after one iteration the ensemble is that one fit."""
    K, iterations = 2, 3
    fits, after_one = [], []

    def record(i, state):
        if i:
            fits.append(jax.device_get(state.policy.params))
        if i == 1:
            after_one.append(state)
        return state

    problem, ensemble, _ = _train("badmm", iterations=iterations, on_iteration=record, policy_ensemble=K)
    fits.append(jax.device_get(ensemble.policy.params))
    assert ensemble.policy_average is None
    for slot, fit in ((0, fits[2]), (1, fits[1])):  # iterations 0, 1, 2 wrote slots 0, 1, 0
        for want, got in zip(jax.tree.leaves(fit), jax.tree.leaves(ensemble.policy_ensemble)):
            np.testing.assert_array_equal(np.asarray(got)[slot], want)

    state, key = after_one[0], jax.random.PRNGKey(1)
    garbage = state.replace(policy_ensemble=jax.tree.map(lambda e: e * 3.0 + 7.0, state.policy_ensemble))
    for a, b in zip(jax.tree.leaves(gps_iteration(problem, state, key)[0].replace(policy_ensemble=None)),
                    jax.tree.leaves(gps_iteration(problem, garbage, key)[0].replace(policy_ensemble=None))):
        np.testing.assert_array_equal(a, b)

    unseen = jnp.asarray(pointmass.TASK.test_conditions(0, 6))
    deployed = evaluate(problem, ensemble, unseen)
    network = phases.policy_network(ensemble.config, problem.env)
    observed = deployed["policy_test"].O[:, 0]  # [P, T, dO]
    act = lambda params: np.asarray(network.mean(ensemble.policy.replace(params=params), observed), np.float64)
    np.testing.assert_allclose(deployed["policy_test"].U[:, 0], (act(fits[1]) + act(fits[2])) / 2,
                               rtol=1e-5, atol=1e-6)
    last_fit = evaluate(problem, phases.without_deployed(ensemble), unseen)
    assert "last_fit_test" not in last_fit
    assert np.abs(np.asarray(deployed["policy_test"].U) - np.asarray(last_fit["policy_test"].U)).max() > 1e-3
    for name in ("train", "test"):  # the same batch rolls out the last fit too
        np.testing.assert_allclose(deployed[f"last_fit_{name}"].U, last_fit[f"policy_{name}"].U,
                                   rtol=1e-4, atol=1e-5)
    early = evaluate(problem, after_one[0], unseen)
    np.testing.assert_allclose(early["policy_test"].U, early["last_fit_test"].U, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("changes, message", [
    (dict(policy_average_decay=1.0), "policy_average_decay must be a number in [0, 1)"),
    (dict(policy_average_decay=0.5, policy_samples=2), "cannot both be on"),
    (dict(policy_ensemble=-1), "policy_ensemble must be a non-negative integer"),
    (dict(policy_ensemble=3, policy_average_decay=0.5), "policy_ensemble and policy_average_decay cannot"),
    (dict(policy_ensemble=3, policy_samples=2), "policy_ensemble and policy_samples cannot"),
])
def test_a_policy_average_that_cannot_work_is_refused(changes, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        _config("badmm", **changes)


def test_a_policy_prox_holds_later_fits_at_the_previous_fits_actions_but_not_the_first():
    """GPSConfig.policy_prox: each S-step after the first also pulls toward the previous
    fit's actions on its samples (policy.proximal_targets). With a pull a thousand times
    the samples' own precision, the second and third fits move the policy's actions on
    the training conditions' trajectories far less than the first fit did, while the
    first fit, on which the pull is off (its starting network is no fit), moves them from
    the initial network's as far as a fit does."""
    policies = []

    def record(i, state):
        policies.append(state.policy)
        return state

    problem, state, history = _train("badmm", iterations=3, on_iteration=record, policy_prox=1e3)
    policies.append(state.policy)
    # Observations where the fits were made: the trained policy's noise-free rollouts.
    probe = evaluate(problem, state, problem.conditions)["policy_train"].O.reshape(-1, problem.env.dO)
    network = phases.policy_network(state.config, problem.env)
    actions = [np.asarray(network.mean(policy, probe)) for policy in policies]
    moved = [np.abs(b - a).mean() for a, b in zip(actions, actions[1:])]
    assert moved[0] > 0.05, moved  # the first fit learns the controllers' actions
    # Measured (CPU): later moves 9 % and 1 % of the first with the pull, 65 % and 30 % without.
    assert max(moved[1:]) < 0.2 * moved[0], moved
    assert all(np.isfinite(h["policy_loss"]) for h in history)


def _settling_point_mass(traces: list):
    """The point mass whose reset "settles": from the condition it is pushed toward the
    origin for 20 steps and stopped, as a contact task's reset settles the hand (so a
    reset's result is no copy of its condition). ``traces`` gets one entry each time the
    reset is traced."""
    env = point_mass()

    def reset(params, condition):
        traces.append(1)
        pushed = jax.lax.fori_loop(0, 20, lambda _, x: env.step(params, x, -0.5 * x[:2]),
                                   env.reset(params, condition))
        return pushed.at[2:].set(0.0)

    return env.replace(reset=reset)


def test_initial_states_start_every_rollout_and_take_the_reset_out_of_the_programs():
    """GPSProblem.with_initial_states: the conditions' reset runs once, in a program of its
    own; the fused iteration (samples of the controllers, the evaluation of training and
    test conditions) then starts every row from those states, whose reset it no longer
    traces, and gives what resetting inside gives. Test conditions given as conditions
    beside a problem with states are reset inside; jittered sampling starts too."""
    from gpsjax.core.rollout import Starts, settle

    traces = []
    config = _config("badmm", conditions=2, samples=3, T=6)
    conditions = jnp.asarray(pointmass.TASK.training_conditions(0, 2))
    tests = jnp.asarray(pointmass.TASK.test_conditions(0, 3))
    problem = GPSProblem(env=_settling_point_mass(traces), conditions=conditions, cost_fn=point_mass_cost)
    cached = problem.with_initial_states()
    np.testing.assert_array_equal(cached.initial_states[:, 2:], 0.0)
    assert np.abs(np.asarray(cached.initial_states[:, :2] - conditions)).min() > 0.01  # it did move
    test_starts = settle(problem.env, tests)
    state = init_gps_state(problem, config, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(5)

    def fused(problem, tests):
        traces.clear()
        out = jax.jit(gps._gps_iteration_evaluating)(problem, state, key, tests)
        return out, len(traces)

    (want_state, want_metrics, want_eval), resets = fused(problem, tests)
    assert resets > 0
    (got_state, got_metrics, got_eval), resets = fused(cached, test_starts)
    assert resets == 0
    (mixed_state, _, mixed_eval), resets = fused(cached, tests)
    assert resets > 0  # the test conditions' reset, inside the program
    for evaluation in (got_eval, mixed_eval):
        for name in ("local", "policy_train", "policy_test"):
            np.testing.assert_allclose(evaluation[name].X, want_eval[name].X, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got_metrics["sample_cost"], want_metrics["sample_cost"], rtol=1e-5)
    np.testing.assert_allclose(got_state.controllers.k, want_state.controllers.k, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(mixed_state.controllers.k, want_state.controllers.k, rtol=1e-4, atol=1e-5)
    # The samples start at the settled states, not at the conditions.
    samples = phases.sample(cached, config, state.controllers, key)
    np.testing.assert_allclose(samples.X[:, :, 0], np.broadcast_to(cached.initial_states[:, None], (2, 3, 4)))
    # A jittered start is a new condition: it is reset, from its own jittered condition.
    jitter = config.replace(condition_jitter=0.05)
    scale = jnp.array([1.0, 0.0])
    jittered = phases.sample(cached.replace(condition_jitter_scale=scale), jitter, state.controllers, key)
    plain = phases.sample(problem.replace(condition_jitter_scale=scale), jitter, state.controllers, key)
    np.testing.assert_allclose(jittered.X, plain.X, rtol=1e-6)
    assert np.asarray(jittered.X[:, :, 0, 0]).std(axis=1).min() > 0
    assert isinstance(cached.starts, Starts) and problem.starts is problem.conditions
    # The training loop settles both sets in one batch: the same states as one set at a time.
    from gpsjax.run import experiment

    loop_problem, loop_tests = experiment.settled(problem, tests)
    np.testing.assert_allclose(loop_problem.initial_states, cached.initial_states, rtol=1e-6)
    np.testing.assert_allclose(loop_tests.states, test_starts.states, rtol=1e-6)
    np.testing.assert_array_equal(loop_tests.conditions, tests)


def _dot_precisions(lowered_text: str) -> set:
    """The precisions of every dot_general in a lowered program's StableHLO."""
    return {line.split("precision = [")[1].split("]")[0] for line in lowered_text.splitlines()
            if "dot_general" in line}


def test_the_settle_runs_its_products_at_full_float32_as_the_iteration_does():
    """A settle run once (rollout.settle, its own program) traces the reset's matrix
    products as the iteration program traces them when it settles inside: at full float32
    (HIGHEST), not the default that lets a GPU use TF32. The lowered StableHLO is the
    truth; the same reset jitted bare shows the default, so the check can tell them."""
    from gpsjax.core.rollout import settle

    env = point_mass()
    mixing = jnp.asarray([[0.9, 0.1], [-0.2, 1.1]])

    def reset(params, condition):
        state = env.reset(params, condition)
        return state.at[:2].set(mixing @ state[:2])

    mixed = env.replace(reset=reset)
    conditions = jnp.asarray(pointmass.TASK.training_conditions(0, 2))
    bare = jax.jit(jax.vmap(lambda c: mixed.reset(mixed.params, c))).lower(conditions).as_text()
    assert _dot_precisions(bare) == {"DEFAULT, DEFAULT"}
    assert _dot_precisions(jax.jit(settle).lower(mixed, conditions).as_text()) == {"HIGHEST, HIGHEST"}
    inside = jax.jit(gps._iterate).lower(GPSProblem(env=mixed, conditions=conditions, cost_fn=point_mass_cost),
                                         init_gps_state(GPSProblem(env=mixed, conditions=conditions,
                                                                   cost_fn=point_mass_cost),
                                                        _config("badmm", conditions=2, samples=2, T=3),
                                                        jax.random.PRNGKey(0)),
                                         jax.random.PRNGKey(1)).as_text()
    assert _dot_precisions(inside) == {"HIGHEST, HIGHEST"}


def test_settled_states_that_do_not_match_their_conditions_are_refused_in_one_line():
    """States settled for one set of conditions, then handed with another (conditions
    replaced after with_initial_states, or Starts cut short), would start rollouts from
    the wrong states: the iteration and the evaluation refuse them, naming the field."""
    from gpsjax.core.rollout import Starts, settle

    config = _config("badmm", conditions=2, samples=2, T=4)
    conditions = jnp.asarray(pointmass.TASK.training_conditions(0, 3))
    problem = GPSProblem(env=point_mass(), conditions=conditions[:2], cost_fn=point_mass_cost)
    state = init_gps_state(problem, config, jax.random.PRNGKey(0))
    stale = problem.with_initial_states().replace(conditions=conditions)  # 3 conditions, 2 states
    three = init_gps_state(problem.replace(conditions=conditions), config.replace(conditions=3),
                           jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"problem.initial_states hold \[2\] rows, not one per row of the "
                                         r"training conditions \(3\)"):
        gps_iteration(stale, three, jax.random.PRNGKey(1))
    tests = settle(problem.env, conditions)
    short = Starts(conditions=tests.conditions, states=tests.states[:2])
    with pytest.raises(ValueError, match=r"test_conditions.states hold \[2\] rows.*its conditions \(3\)"):
        evaluate(problem, state, short)
    evaluate(problem, state, tests)  # the matching ones go through


def test_a_diverged_settle_is_said_once_and_its_rollouts_count_as_diverged(capsys):
    """A condition whose settle ends in a non-finite state (here: a reset that takes the
    square root of a condition value, negative for one training and one test condition)
    is named once, by count, when the loop settles; every rollout from it then counts as
    diverged in the iteration's metrics rather than entering a fit."""
    from gpsjax.run import experiment

    env = point_mass()

    def reset(params, condition):
        state = env.reset(params, condition)
        return state.at[0].set(jnp.sqrt(condition[0]))

    conditions = jnp.asarray([[0.5, 0.2], [-0.5, 0.1]])
    tests = jnp.asarray([[0.3, 0.0], [0.4, -0.1], [-0.2, 0.3]])
    problem = GPSProblem(env=env.replace(reset=reset), conditions=conditions, cost_fn=point_mass_cost)
    settled_problem, settled_tests = experiment.settled(problem, tests)
    assert "warning: the settle diverged (a non-finite state) for 1 of 2 training and 1 of 3 evaluation " \
           "conditions" in capsys.readouterr().err
    np.testing.assert_array_equal(experiment.unsettled_rows(settled_tests.states), [False, False, True])
    config = _config("badmm", conditions=2, samples=3, T=4)
    state = init_gps_state(settled_problem, config, jax.random.PRNGKey(0))
    _, metrics, evaluation = gps_iteration_evaluating(settled_problem, state, jax.random.PRNGKey(1), settled_tests)
    assert int(metrics["invalid_samples"]) == 3  # the second condition's 3 samples
    assert not bool(evaluation["policy_test"].valid[2]) and bool(evaluation["policy_test"].valid[:2].all())
    experiment.settled(problem.replace(conditions=conditions[:1]), tests[:2])
    assert "warning" not in capsys.readouterr().err
