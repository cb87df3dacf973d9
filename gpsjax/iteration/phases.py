"""The phases of one GPS iteration (thesis Figure 2), each a pure function.

    sample -> expand_cost -> fit_dynamics -> linearize_policy -> adapt_step_size
    -> c_step -> s_step -> policy_divergence -> dual_update -> iteration_metrics
    (-> average_policy, beyond the thesis)

Each phase takes the config and the arrays it works on (never more of the state than it
needs) and returns arrays or a small named struct; leading axis N (conditions)
throughout. ``gpsjax.iteration.algorithms`` composes the C-step, S-step and dual update into BADMM
and MDGPS; ``gpsjax.iteration.gps`` runs the phases in order as one compiled program, and
``scripts/bench_gps.py --phases`` times each of them. The row batching below puts the
controllers' samples, the policy's own samples and the evaluation rollouts into one MJX
batch.
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
from flax import struct

from gpsjax.core import dynamics as dynamics_fit
from gpsjax.core import lqr, policy as policy_lib, prior as prior_lib, trajopt
from gpsjax.iteration.config import GPSConfig
from gpsjax.core.cost import quadratic_expansion, trajectory_costs
from gpsjax.core.env import Environment
from gpsjax.core.rollout import (Starts, exploration_noise, linear_gaussian_action, rollout, rollout_controllers,
                                 start_conditions, start_states)
from gpsjax.iteration.state import GPSProblem, GPSState, PreviousIteration
from gpsjax.core.types import LinearGaussianController, QuadraticCost, Samples


def policy_network(config: GPSConfig, env: Environment) -> policy_lib.PolicyNetwork:
    obs_groups = env.obs_groups if config.obs_scale == "group" else ()
    return policy_lib.PolicyNetwork(hidden=tuple(config.policy_hidden), action_dim=env.dU, obs_groups=obs_groups)



@struct.dataclass
class CStep:
    """Result of the C-step for every condition."""

    controllers: LinearGaussianController  # [N, T, ...] the new local controllers
    eta: jax.Array  # [N] KL multiplier found by the dual search (eta_max where it fell back)
    warm_start: jax.Array  # [N] where the next search starts: eta, or config.eta_init after a fallback
    kl: jax.Array  # [N] KL(new || anchor) of the new controllers
    kl_target: jax.Array  # [N] the bound epsilon = kl_step * step_mult * T
    search: trajopt.SearchInfo  # [N] how the dual search ended


@struct.dataclass
class SStep:
    """Result of the S-step: the trained policy and what its training reported."""

    policy: policy_lib.PolicyState
    metrics: dict  # policy_lib.train's metrics (losses, skipped steps, dropped samples)


@struct.dataclass
class PolicyLinearization:
    """The global policy linearised around the samples (3.4) and its prior's update."""

    controller: LinearGaussianController  # [N, T, ...] pi(u|x) ~ N(K~ x + k~, S~)
    prior: prior_lib.MixturePrior  # [N]
    prior_info: Optional[dict]  # EM report of the prior update, None when not updated
    fit_info: dict  # the linearisation fit's report



def sample(problem: GPSProblem, config: GPSConfig, controllers: LinearGaussianController, key) -> Samples:
    """All N conditions x M samples of the local controllers, one batched call."""
    shape = (config.conditions, config.samples, config.T, problem.env.dU)
    noise = exploration_noise(key, shape, config.smooth_noise, config.noise_smoothing_sigma)
    if not _jittered(problem, config):
        return rollout_controllers(problem.env, problem.starts, controllers, noise)
    starts, row_controllers, row_noise = _sampling_rows(problem, config, controllers, noise, key)
    rows = rollout(problem.env, starts, linear_gaussian_action, row_noise, row_controllers)
    return jax.tree.map(lambda a: a.reshape(shape[:2] + a.shape[2:]), rows)


def _jittered(problem: GPSProblem, config: GPSConfig) -> bool:
    return problem.condition_jitter_scale is not None and config.condition_jitter > 0


def _sampling_rows(problem: GPSProblem, config: GPSConfig, controllers: LinearGaussianController,
                   noise: jax.Array, key):
    """The N M sampling rollouts as rows of one batch (row n M + m: sample m of condition
    n): starts [N M, dC], controllers (leading axis N M), noise [N M, 1, T, dU]. With
    jitter each start is its condition moved by a uniform draw in +-condition_jitter *
    scale, from a key folded off the sampling key, so the exploration noise is the same as
    without jitter. noise: [N, M, T, dU]."""
    N, M, T, dU = noise.shape
    repeat = lambda a: jnp.repeat(a, M, axis=0)
    if not _jittered(problem, config):
        return (jax.tree.map(repeat, problem.starts), jax.tree.map(repeat, controllers),
                noise.reshape(N * M, 1, T, dU))
    starts = repeat(problem.conditions)  # a jittered start is a new condition: it resets
    offsets = jax.random.uniform(jax.random.fold_in(key, 1), starts.shape, starts.dtype, -1.0, 1.0)
    starts = starts + offsets * (config.condition_jitter * problem.condition_jitter_scale).astype(starts.dtype)
    return starts, jax.tree.map(repeat, controllers), noise.reshape(N * M, 1, T, dU)


def fit_dynamics(config: GPSConfig, dynamics_prior: prior_lib.MixturePrior, samples: Samples, key):
    """GMM prior over (x_t, u_t, x_t+1) of current and buffered samples, then the per-step
    linear-Gaussian fit under its NIW prior (thesis 3.4).
    -> (prior, dynamics, prior EM info, fit info)."""
    points = jax.vmap(dynamics_fit.dynamics_points)(samples.X, samples.U)
    prior, prior_info, step_priors = prior_lib.condition_step_priors(
        dynamics_prior, points, samples.valid, config.dynamics_prior_strength, key,
        em_iterations=config.em_iterations, min_points_per_cluster=config.dynamics_min_points_per_cluster)
    dynamics, fit_info = jax.vmap(
        lambda X, U, v, niw: dynamics_fit.fit_dynamics(X, U, v, niw, config.regularization))(
        samples.X, samples.U, samples.valid, step_priors)
    return prior, dynamics, prior_info, fit_info


def linearize_policy(problem: GPSProblem, config: GPSConfig, policy_state, prior, samples: Samples,
                      key=None) -> PolicyLinearization:
    """pi(u|x) ~ N(K~ x + k~, S~) per step from (x_t, pi(o_t)) pairs of the samples (3.4):
    the policy acts on observations o_t, the linearisation is in the controllers' state x_t.

    With ``key`` the policy's GMM prior is first updated with these pairs (once per
    iteration); without it the existing prior is reused, as after an S-step.
    """
    network = policy_network(config, problem.env)
    U_policy = network.mean(policy_state, samples.O)  # [N, M, T, dU]
    points = dynamics_fit.policy_points(samples.X, U_policy)
    prior, prior_info, step_priors = prior_lib.condition_step_priors(
        prior, points, samples.valid, config.policy_prior_strength, key,
        em_iterations=config.em_iterations, min_points_per_cluster=config.policy_min_points_per_cluster)
    K, k, residual_cov, fit_info = jax.vmap(
        lambda X, Up, v, niw: dynamics_fit.fit_policy_linearization(X, Up, v, niw, config.regularization))(
        samples.X, U_policy, samples.valid, step_priors)
    # The linearisation's noise is the fit residual plus the policy's own covariance.
    controller = LinearGaussianController.from_cov(K, k, residual_cov + policy_state.cov)
    return PolicyLinearization(controller=controller, prior=prior, prior_info=prior_info, fit_info=fit_info)


def adapt_step_size(config: GPSConfig, previous: PreviousIteration, controllers: LinearGaussianController,
                     measured: LinearGaussianController, dynamics, cost, step_mult) -> jax.Array:
    """Step-size multiplier [N] from the last C-step's predicted against its actual
    improvement, both under the Laplace (linear-Gaussian) approximation, of the objective
    the C-step minimises: the expected cost minus ``entropy_bonus`` times the actions'
    entropy (the expected cost alone when the bonus is 0, as cbfinn).

    Improvement is measured from the last C-step's anchor (the distribution its KL bound
    was taken from): predicted is what ``controllers`` (the last C-step's result) promised
    under the old dynamics; actual is what ``measured`` achieves under the new ones. With
    ``step_rule="anchor"`` ``measured`` is this iteration's anchor: for BADMM the sampling
    controllers, so this is the controllers' own improvement; for MDGPS the linearised
    global policy, so the step grows only when the policy, not just the local
    controllers, improved as predicted (cbfinn's MDGPS rule). Measuring the local
    controllers instead (``step_rule="controllers"``) let MDGPS's bound grow while the
    policy lagged, until eta hit its floor and the covariances collapsed
    (docs/algorithm.md).
    """

    def objective(controller, dyn, cst):
        # The C-step minimises E[cost] - b sum_t H_t: with an entropy bonus b it raises the
        # covariance on purpose (towards b R^-1, docs/algorithm.md), which raises E[cost]
        # alone. Judged on E[cost] alone that reads as a predicted worsening, and the step
        # shrank to its floor from the PD start; judge it on what the C-step optimises.
        entropy = jnp.sum(jnp.log(jnp.diagonal(controller.chol, axis1=-2, axis2=-1)))  # + const
        return trajopt.estimate_cost(controller, dyn, cst) - config.entropy_bonus * entropy

    def per_condition(prev_anchor, prev_dyn, prev_cost, ctrl, new, dyn, cst, mult):
        previous_obj = objective(prev_anchor, prev_dyn, prev_cost)
        predicted_obj = objective(ctrl, prev_dyn, prev_cost)
        actual_obj = objective(new, dyn, cst)
        return trajopt.adapt_step_multiplier(mult, previous_obj - predicted_obj, previous_obj - actual_obj,
                                             config.min_step_mult, config.max_step_mult)

    adapted = jax.vmap(per_condition)(previous.anchor, previous.dynamics, previous.cost,
                                      controllers, measured, dynamics, cost, step_mult)
    return jnp.where(previous.available, adapted, step_mult)


def c_step(config: GPSConfig, cost, dynamics, anchor, step_mult, eta_init, nu=None, policy=None,
            lagrange=None) -> CStep:
    """KL-bounded trajectory optimisation for every condition (eqs. 13-15); the dual
    search starts from ``eta_init`` [N]."""
    kl_target = config.kl_step * step_mult * config.T

    def per_condition(c, d, a, target, eta0, n, p, lam):
        return trajopt.dual_search_eta(c, d, a, target, eta0, nu=n, policy=p, lagrange=lam,
                                       entropy_bonus=config.entropy_bonus, eta_min=config.eta_min,
                                       eta_max=config.eta_max, max_iterations=config.eta_iterations,
                                       candidates=config.eta_candidates)

    axes = (0, 0, 0, 0, 0, None if nu is None else 0, None if policy is None else 0,
            None if lagrange is None else 0)
    controllers, eta, kl, search = jax.vmap(per_condition, in_axes=axes)(
        cost, dynamics, anchor, kl_target, eta_init, nu, policy, lagrange)
    # A search that fell back returns the anchor with eta = eta_max, which is no place to
    # start the next one: there the backward pass is non-PD in round-off, so that search
    # stopped saturated after its first round and fell back again, every iteration, the
    # condition's controller frozen and its step size driven to the floor
    # (docs/experiments.md, the cylinder's first GPU run). It starts afresh from the
    # configured eta.
    warm_start = jnp.where(search.fallback, jnp.asarray(config.eta_init, eta.dtype), eta)
    return CStep(controllers=controllers, eta=eta, warm_start=warm_start, kl=kl, kl_target=kl_target,
                 search=search)


def s_step(problem: GPSProblem, config: GPSConfig, policy_state, controllers: LinearGaussianController,
            samples: Samples, nu, lagrange, key, first_fit: jax.Array | bool = False) -> SStep:
    """Supervised policy update: targets K x + k shifted by the lambda term, weighted by
    nu_t C^-1 (3.5.1), regressed from the observations; covariance in closed form (3.5.2).
    samples: [N, M + Mp, ...], the controllers' M samples of each condition first, then
    the policy's own Mp (``config.policy_samples``; labelled alike, but the input z-score
    is taken from the controllers' alone). With ``config.policy_prox`` the regression also
    pulls toward ``policy_state``'s own actions (the previous fit), except where
    ``first_fit`` ([] bool: the state's first S-step, whose network is the initial one)."""
    network = policy_network(config, problem.env)
    # The Adam state holds its learning rate; config.policy_lr (traced) is the truth.
    policy_state = policy_lib.set_learning_rate(policy_state, config.policy_lr)
    targets, precision = jax.vmap(policy_lib.badmm_targets)(
        controllers.K, controllers.k, controllers.cov, samples.X, lagrange, nu)
    N, M, T, dU = targets.shape
    precision = jnp.broadcast_to(precision[:, None], (N, M, T, dU, dU))
    weights = jnp.broadcast_to(samples.valid[:, :, None], (N, M, T)).astype(jnp.float32)
    S = N * M * T
    normalizer_rows = None
    if config.policy_samples:
        from_controllers = jnp.arange(M) < config.samples  # [M + Mp]
        normalizer_rows = jnp.broadcast_to(from_controllers[None, :, None], (N, M, T)).reshape(S)
    targets, precision = targets.reshape(S, dU), precision.reshape(S, dU, dU)
    if config.policy_prox > 0:  # static
        previous = network.mean(policy_state, samples.O.reshape(S, -1))
        weight = jnp.where(first_fit, 0.0, config.policy_prox).astype(precision.dtype)
        targets, precision = policy_lib.proximal_targets(targets, precision, previous, weight)
    input_noise = None  # static: at 0 the Adam loop is built without the draws
    if problem.policy_input_noise_scale is not None and config.policy_input_noise > 0:
        input_noise = config.policy_input_noise * problem.policy_input_noise_scale
    policy_state, train_metrics = policy_lib.train(
        network, policy_state, samples.O.reshape(S, -1), targets, precision, weights.reshape(S), key,
        config.policy_steps, config.policy_batch,
        config.policy_weight_decay, config.policy_averaging, input_noise, normalizer_rows)
    cov = policy_lib.policy_covariance(controllers.inv_cov, nu, diagonal=config.diagonal_policy_cov)
    return SStep(policy=policy_lib.set_covariance(policy_state, cov), metrics=train_metrics)


def _expected_actions(controller: LinearGaussianController, state_mean):
    """E[u_t] under state marginals mean [T, dX]: [T, dU]."""
    return jnp.einsum("tux,tx->tu", controller.K, state_mean) + controller.k


def policy_divergence(new_controllers, policy_linearization, dynamics):
    """Per-step policy KL phi^theta_t = E[KL(pi || zeta)] under the new trajectory
    distribution, and the expected-action gap E_pi[u] - E_zeta[u] the BADMM constraint
    (first moments, 3.3) measures. -> ([N, T], [N, T, dU])."""
    dX = dynamics.Fm.shape[-2]

    def per_condition(ctrl, pol, dyn):
        traj = lqr.forward_pass(ctrl, dyn)
        state_mean = traj.mean[:, :dX]
        gap = _expected_actions(pol, state_mean) - _expected_actions(ctrl, state_mean)
        return lqr.trajectory_kl(pol, ctrl, traj), gap

    return jax.vmap(per_condition)(new_controllers, policy_linearization, dynamics)


def dual_update(config: GPSConfig, policy_kl, gap, nu, lagrange):
    """BADMM dual step (3.3): lambda += alpha nu (E_pi[u] - E_zeta[u]); nu_t grows where
    the policy KL exceeds its target and shrinks elsewhere (thesis code's rule, facts §6)."""
    # A NaN KL or a non-finite gap (a broken policy linearisation) leaves that step's dual
    # as it was instead of spreading NaN into the next C-step; it is counted in the
    # metrics. An infinite KL is still "above target": nu grows, as it should.
    gap_finite = jnp.all(jnp.isfinite(gap), axis=-1)
    lagrange = jnp.where(gap_finite[..., None], lagrange + config.lagrange_rate * nu[..., None] * gap, lagrange)
    stepped = jnp.where(policy_kl >= config.policy_kl_target, nu * config.nu_increase, nu * config.nu_decrease)
    nu = jnp.where(jnp.isnan(policy_kl), nu, stepped)
    return jnp.clip(nu, config.nu_min, config.nu_max), lagrange


def _mean_of_valid(costs: jax.Array, valid: jax.Array) -> jax.Array:
    """[N]: the mean of each condition's valid costs [N, M], NaN where none is valid."""
    total = jnp.sum(jnp.where(valid, costs, 0.0), axis=1)
    return jnp.where(valid.any(1), total / jnp.maximum(valid.sum(1), 1), jnp.nan)


def iteration_metrics(problem: GPSProblem, state: GPSState, samples: Samples, sample_costs, c_step: CStep,
                       s_step: SStep, step_mult, policy_kl, nu, dynamics_prior_info, dynamics_info,
                       linearization: PolicyLinearization, policy_samples: Optional[Samples] = None,
                       policy_sample_costs: Optional[jax.Array] = None) -> dict:
    """What one iteration reports: arrays, [N] per condition where it applies, every
    failure counter included (docs/reliability.md lists them). With the policy's own
    samples [N, Mp, ...] and their costs [N, Mp] (both from ``with_finite_costs``) also
    their count of diverged ones and their mean cost [N] (NaN where all of a condition's
    diverged, as ``sample_cost``: not a cost of 0, which would read as solved)."""
    valid = samples.valid
    search, train = c_step.search, s_step.metrics
    controllers = c_step.controllers
    extra = {}
    if policy_samples is not None:
        extra = {"invalid_policy_samples": jnp.sum(~policy_samples.valid),
                 "policy_sample_cost": _mean_of_valid(policy_sample_costs, policy_samples.valid)}
    return extra | {
        "iteration": state.iteration,
        "sample_cost": _mean_of_valid(sample_costs, valid),
        "invalid_samples": jnp.sum(~valid),
        "eta": c_step.eta,
        "kl": c_step.kl,
        "kl_target": c_step.kl_target,
        "step_mult": step_mult,
        "eta_iterations": search.iterations,
        "eta_converged": search.converged,
        "pd_repairs": search.repairs,  # eta raised because Q_uu was not PD
        "trajopt_fallbacks": jnp.sum(search.fallback),  # non-finite or non-PD solve: kept the anchor
        "policy_kl": policy_kl.sum(-1),  # [N]
        # [N] RMS exploration std of the new controllers (action units): shows when the
        # max-entropy temperature (eta + nu + entropy_bonus) has shrunk the sampling noise.
        "controller_noise_std": jnp.sqrt(jnp.mean(jnp.diagonal(controllers.cov, axis1=-2, axis2=-1),
                                                  axis=(-2, -1))),
        "policy_kl_nonfinite": jnp.sum(~jnp.isfinite(policy_kl)),  # steps whose policy KL is NaN/inf
        "nu_mean": nu.mean(-1),
        "policy_loss_initial": train["initial_loss"],
        "policy_loss": train["final_loss"],
        "policy_skipped_steps": train["num_skipped_steps"],
        "policy_dropped_samples": train["num_dropped"],
        "dynamics_fit_failures": jnp.sum(dynamics_info["failed"]),
        "dynamics_prior_failures": jnp.sum(dynamics_prior_info["failed"]),
        # Policy GMM prior EM failures and failed linearisation fits of the sampled policy.
        "policy_prior_failures": jnp.sum(linearization.prior_info["failed"]),
        "policy_fit_failures": jnp.sum(linearization.fit_info["failed"]),
    }



def with_finite_costs(problem: GPSProblem, samples: Samples) -> tuple[Samples, jax.Array]:
    """(samples, each one's total cost [N, M]), a sample whose cost is not finite made
    invalid (and zeroed) like one whose states are not: a rollout can stay finite (states
    of 1e26 under a huge gear) while its cost overflows, and would otherwise be fitted and
    trained on. An invalid sample's cost is NaN."""
    costs = trajectory_costs(problem.cost_fn, samples.X, samples.U).sum(-1)
    valid = samples.valid & jnp.isfinite(costs)
    zero = lambda a: jnp.where(valid[..., None, None], a, jnp.zeros_like(a))
    return (Samples(X=zero(samples.X), U=zero(samples.U), O=zero(samples.O), valid=valid),
            jnp.where(valid, costs, jnp.nan))


def expand_cost(problem: GPSProblem, samples: Samples) -> tuple[Samples, jax.Array, QuadraticCost]:
    """(the samples, those whose cost is not finite made invalid (``with_finite_costs``),
    each sample's total cost [N, M], the quadratic expansion of l(x, u) along the valid
    samples (autodiff) [N, T, ...])."""
    samples, sample_costs = with_finite_costs(problem, samples)
    cost = jax.vmap(functools.partial(quadratic_expansion, problem.cost_fn))(samples.X, samples.U,
                                                                            samples.valid)
    return samples, sample_costs, cost


def average_policy(config: GPSConfig, average, params, first: jax.Array):
    """The deployed policy's parameters after an S-step: a_k = d a_(k-1) + (1 - d) theta_k,
    the fit theta_k itself at the first iteration (``first``, a [] bool), d =
    ``config.policy_average_decay``. None (no average kept) stays None."""
    if average is None:
        return None
    decay = config.policy_average_decay
    return jax.tree.map(lambda a, p: jnp.where(first, p, decay * a + (1 - decay) * p), average, params)


def empty_ensemble(config: GPSConfig, params):
    """The ensemble's slots before the first fit (``config.policy_ensemble`` = K > 1): K
    copies of the initial ``params`` (tree with leading axis [K]), so that the mean action of
    the one slot in use is the initial network's; None when off."""
    K = config.policy_ensemble
    if K < 2:
        return None
    return jax.tree.map(lambda p: jnp.broadcast_to(p, (K,) + p.shape), params)


def ensemble_with(ensemble, params, iteration: jax.Array):
    """The ensemble after the S-step of iteration ``iteration`` (a [] int, from 0): its fit
    ``params`` replaces slot iteration mod K, the oldest of the last K fits. None stays None."""
    if ensemble is None:
        return None
    K = jax.tree.leaves(ensemble)[0].shape[0]
    return jax.tree.map(lambda e, p: e.at[iteration % K].set(p), ensemble, params)


def deploys_another_policy(state: GPSState) -> bool:
    """Whether the deployed policy differs from the S-step's last fit (a moving average or
    an ensemble is kept; static): then evaluation rolls out both."""
    return state.policy_average is not None or state.policy_ensemble is not None


def deployed_mean(network: policy_lib.PolicyNetwork, state: GPSState):
    """o [dO] -> the mean action [dU] of the global policy a run evaluates and ships: the
    S-step's last fit; the moving average of its fits' parameters where the state keeps
    one; where it keeps an ensemble, the mean of its fits' actions, 1/n sum_k mu_k(o) over
    the n = min(iterations so far, K) slots filled (the initial network's before the
    first fit)."""
    if state.policy_average is not None:
        average = state.policy.replace(params=state.policy_average)
        return lambda o: network.mean(average, o)
    if state.policy_ensemble is None:
        return lambda o: network.mean(state.policy, o)
    K = jax.tree.leaves(state.policy_ensemble)[0].shape[0]
    filled = jnp.clip(state.iteration, 1, K)
    weights = (jnp.arange(K) < filled) / filled

    def mean(o):
        actions = jax.vmap(lambda params: network.mean(state.policy.replace(params=params), o))(state.policy_ensemble)
        return jnp.tensordot(weights.astype(actions.dtype), actions, axes=1)

    return mean


def without_deployed(state: GPSState) -> GPSState:
    """The state whose deployed policy is the S-step's last fit (no average, no ensemble)."""
    return state.replace(policy_average=None, policy_ensemble=None)


def evaluate(problem: GPSProblem, state: GPSState, test_conditions: jax.Array):
    """Noise-free rollouts with the mean action (thesis 5): local controllers and global
    policy (``deployed_mean``) on the training conditions, the global policy on
    ``test_conditions`` [P, dC] (or ``Starts`` of them); where the state keeps a moving average or an ensemble, the S-step's last
    fit on both sets too (``last_fit_train``, ``last_fit_test``), so a run shows what the
    average changed at every iteration.

    All 2N + P (+ N + P) rollouts run as one batch (a rollout's wall time on a GPU hardly
    depends on the batch size, so separate calls would cost that many times as much).
    Returns a dict of Samples (each with M = 1) and their total costs [N or P]."""
    conditions, controllers, use_policy, last_fit = _evaluation_rows(problem, state, test_conditions)
    noise = jnp.zeros((use_policy.shape[0], 1, state.config.T, problem.env.dU))
    samples = rollout_rows(problem, state, conditions, controllers, use_policy, noise, last_fit=last_fit)
    return _evaluation_result(problem, samples, state.config.conditions, start_conditions(test_conditions).shape[0])



def rollout_rows(problem: GPSProblem, state: GPSState, conditions: jax.Array, controllers: LinearGaussianController,
                  use_policy: jax.Array, noise: jax.Array, policy_noise: bool = False,
                  last_fit: Optional[jax.Array] = None) -> Samples:
    """One MJX batch of R rollouts, each its own condition with one sample: row r acts
    with the global policy's mean where ``use_policy[r]`` (``deployed_mean``; the
    S-step's last fit where also ``last_fit[r]``, [R] bool, if the state keeps an average
    or an ensemble),
    else with its local controller and its noise (zero noise: the controller's mean
    action). With ``policy_noise`` (static) the policy rows add their noise too, shaped by
    the policy's covariance: u = mu(o) + chol(Sigma^pi) eps (``config.policy_samples``).
    conditions [R, dC] (or ``Starts``); controllers leading axis R; use_policy [R]; noise [R, 1, T, dU].
    Under vmap every action is computed on every row (the policy is one small MLP per
    step beside the physics). -> Samples [R, 1, ...]."""
    network = policy_network(state.config, problem.env)
    deployed = deployed_mean(network, state)
    # Without an average or an ensemble the deployed policy is the last fit: one MLP,
    # whatever the flags.
    two_policies = last_fit is not None and deploys_another_policy(state)
    fit_rows = last_fit if two_policies else jnp.zeros_like(use_policy)

    def act(args, t, x, o, eps):
        controller, policy_row, fit_row = args
        policy_action = deployed(o)
        if two_policies:  # static
            policy_action = jnp.where(fit_row, network.mean(state.policy, o), policy_action)
        if policy_noise:  # static: the evaluation's program carries no product with zero noise
            policy_action = policy_action + state.policy.chol @ eps
        return jnp.where(policy_row, policy_action, linear_gaussian_action(controller, t, x, o, eps))

    return rollout(problem.env, conditions, act, noise, (controllers, use_policy, fit_rows))


def _evaluation_rows(problem: GPSProblem, state: GPSState, test_conditions: jax.Array):
    """The 2N + P evaluation rollouts, and N + P more of the last fit where the state keeps
    an average or an ensemble: conditions [R, dC], controllers (the local ones for the
    first N rows, zeros never used on the policy rows), the policy-row flags [R] and the
    last-fit flags [R] (all False without either)."""
    N, P = state.config.conditions, start_conditions(test_conditions).shape[0]
    tests = _as_dtype(test_conditions, problem.conditions.dtype)
    conditions = [problem.starts, problem.starts, tests]
    if deploys_another_policy(state):
        conditions += [problem.starts, tests]
    conditions = concatenate_starts(problem.env, conditions)
    R = start_conditions(conditions).shape[0]
    zero_controller = jax.tree.map(lambda a: jnp.zeros((R - N,) + a.shape[1:], a.dtype), state.controllers)
    controllers = jax.tree.map(lambda a, z: jnp.concatenate([a, z]), state.controllers, zero_controller)
    return conditions, controllers, jnp.arange(R) >= N, jnp.arange(R) >= 2 * N + P


def _as_dtype(starts, dtype):
    """Conditions (or ``Starts``' conditions) as ``dtype``."""
    if isinstance(starts, Starts):
        return starts.replace(conditions=starts.conditions.astype(dtype))
    return starts.astype(dtype)


def concatenate_starts(env: Environment, parts: list):
    """Rows of conditions [R_i, dC] or ``Starts`` -> one batch along the rows: conditions
    where every part is conditions, else ``Starts`` (a part without states is reset here,
    inside the program)."""
    if not any(isinstance(part, Starts) for part in parts):
        return jnp.concatenate(parts)
    states = [start_states(env, part) for part in parts]
    return Starts(conditions=jnp.concatenate([start_conditions(part) for part in parts]),
                  states=jax.tree.map(lambda *leaves: jnp.concatenate(leaves), *states))


def _evaluation_result(problem: GPSProblem, samples: Samples, N: int, P: int) -> dict:
    """Samples [2N + P (+ N + P), 1, ...] of the evaluation rows -> evaluate's dict."""
    # A rollout whose cost is not finite counts as diverged, as in training (with_finite_costs).
    samples, costs = with_finite_costs(problem, samples)
    costs = jnp.where(samples.valid, costs, jnp.inf)[:, 0]
    parts = {"local": slice(0, N), "policy_train": slice(N, 2 * N), "policy_test": slice(2 * N, 2 * N + P)}
    if samples.valid.shape[0] > 2 * N + P:
        parts.update(last_fit_train=slice(2 * N + P, 3 * N + P), last_fit_test=slice(3 * N + P, 3 * N + 2 * P))
    result = {}
    for name, rows in parts.items():
        result[name] = jax.tree.map(lambda a: a[rows], samples)
        result[f"{name}_cost"] = costs[rows]
    return result


def _policy_sampling_rows(problem: GPSProblem, state: GPSState, key):
    """The N Mp rollouts of the global policy for the S-step (Mp = config.policy_samples;
    row n Mp + m: policy sample m of condition n): starts [N Mp, dC] drawn as the sampling
    rows' (jittered alike, from draws of their own), controllers with leading axis N Mp
    (never used: these rows act with the policy) and noise [N Mp, 1, T, dU]."""
    config = state.config
    N, Mp, T, dU = config.conditions, config.policy_samples, config.T, problem.env.dU
    policy_key = jax.random.fold_in(key, 2)
    noise = exploration_noise(policy_key, (N, Mp, T, dU), config.smooth_noise, config.noise_smoothing_sigma)
    return _sampling_rows(problem, config, state.controllers, noise, policy_key)


def training_samples(samples: Samples, policy_samples: Optional[Samples]) -> Samples:
    """The S-step's data: the controllers' samples [N, M, ...], followed along the sample
    axis by the policy's own [N, Mp, ...] where there are any -> [N, M + Mp, ...]."""
    if policy_samples is None:
        return samples
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=1), samples, policy_samples)


def sample_and_evaluate(problem: GPSProblem, state: GPSState, key, test_conditions: Optional[jax.Array] = None):
    """``sample`` of the state's controllers, the policy's own samples for the S-step
    (``config.policy_samples`` per condition, none at 0) and, with ``test_conditions``,
    ``_evaluate`` of the state, as one batch of N M + N Mp + 2N + P rollouts (issue 16: one
    MJX rollout per iteration instead of two): the sampling rows carry exploration noise,
    the evaluation rows none.
    Returns (Samples [N, M, ...], Samples [N, Mp, ...] or None, evaluate's dict or None)."""
    config = state.config
    N, M, Mp, T, dU = config.conditions, config.samples, config.policy_samples, config.T, problem.env.dU
    noise = exploration_noise(key, (N, M, T, dU), config.smooth_noise, config.noise_smoothing_sigma)
    starts, sample_controllers, sample_noise = _sampling_rows(problem, config, state.controllers, noise, key)
    groups = [(starts, sample_controllers, jnp.zeros(N * M, bool), sample_noise, jnp.zeros(N * M, bool))]
    if Mp:  # (GPSConfig refuses policy samples beside an average: these act with the fit)
        policy_starts, policy_controllers, policy_noise = _policy_sampling_rows(problem, state, key)
        groups.append((policy_starts, policy_controllers, jnp.ones(N * Mp, bool), policy_noise,
                       jnp.zeros(N * Mp, bool)))
    if test_conditions is not None:
        eval_conditions, eval_controllers, eval_policy, eval_last_fit = _evaluation_rows(problem, state, test_conditions)
        R = eval_policy.shape[0]
        groups.append((eval_conditions, eval_controllers, eval_policy, jnp.zeros((R, 1, T, dU), noise.dtype),
                       eval_last_fit))
    conditions = concatenate_starts(problem.env, [group[0] for group in groups])
    controllers, use_policy, all_noise, last_fit = jax.tree.map(
        lambda *parts: jnp.concatenate(parts), *[group[1:] for group in groups])
    every = rollout_rows(problem, state, conditions, controllers, use_policy, all_noise, policy_noise=bool(Mp),
                         last_fit=last_fit)
    rows = lambda begin, end, shape: jax.tree.map(lambda a: a[begin:end].reshape(shape + a.shape[2:]), every)
    samples = rows(0, N * M, (N, M))
    policy_samples = rows(N * M, N * (M + Mp), (N, Mp)) if Mp else None
    evaluation = None
    if test_conditions is not None:
        evaluation = _evaluation_result(problem, jax.tree.map(lambda a: a[N * (M + Mp):], every), N,
                                        start_conditions(test_conditions).shape[0])
    return samples, policy_samples, evaluation

