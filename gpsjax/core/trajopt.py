"""KL-constrained local trajectory optimisation (thesis 3.4, eqs. 12-14).

For one condition, finds the linear-Gaussian controller that minimises the expected
(augmented) cost subject to ``KL(new trajectory || anchor trajectory) <= kl_target`` by a
dual search over the KL multiplier ``eta``; the inner problem for fixed ``eta`` is the
max-entropy LQR of ``gpsjax.core.lqr.backward_pass`` on the surrogate cost ``c~``. All
functions are pure and jit/vmap-compatible; callers vmap over conditions.
"""

from __future__ import annotations

import math
from typing import Optional

import jax
import jax.numpy as jnp
from flax import struct

from gpsjax.core.lqr import (
    backward_pass,
    controller_log_prob_cost,
    estimate_cost,
    forward_pass,
    trajectory_kl,
)
from gpsjax.core.types import (
    LinearGaussianController,
    LinearGaussianDynamics,
    QuadraticCost,
    symmetrize,
)

__all__ = [
    "adapt_step_multiplier",
    "augmented_cost",
    "dual_search_eta",
    "entropy_weights",
    "SearchInfo",
    "estimate_cost",
]

_LOG10 = math.log(10.0)


@struct.dataclass
class SearchInfo:
    """How one dual search ended (each field [] per condition; [N] under vmap)."""

    iterations: jax.Array  # int32 evaluations of the backward pass
    repairs: jax.Array  # int32 evaluations whose Q_uu was not PD (eta raised)
    converged: jax.Array  # bool: |KL - target| within tolerance
    inactive: jax.Array  # bool: KL below target already at eta_min (accepted)
    saturated: jax.Array  # bool: KL above target even at eta_max
    non_pd: jax.Array  # bool: the selected pass was non-PD (so the anchor was returned)
    fallback: jax.Array  # bool: no finite PD pass was selected; the anchor was returned


def _tree_where(cond: jax.Array, on_true, on_false):
    return jax.tree.map(lambda a, b: jnp.where(cond, a, b), on_true, on_false)


def augmented_cost(
    cost: QuadraticCost,
    eta: jax.Array,
    anchor: LinearGaussianController,
    nu: Optional[jax.Array] = None,
    policy: Optional[LinearGaussianController] = None,
    lagrange: Optional[jax.Array] = None,
    entropy_bonus: jax.Array = 0.0,
) -> QuadraticCost:
    """Per-step surrogate cost ``c~_t`` of the Lagrangian (14) for fixed eta.

    Thesis eq. (14) and below, with ``c_t = l_t - lagrange_t^T u - nu_t log policy(u|x)``:
    ``c~_t = c_t / (eta + nu_t) + eta / (eta + nu_t) * (-log anchor(u|x))``
    (normalising constants of the Gaussians dropped). The thesis writes one divisor for
    the whole trajectory; with a per-step nu_t, step t is divided by its own entropy
    weight w_t = eta + nu_t, and the max-entropy LQR of ``c~`` solves (14) only when it
    carries V_{t+1} back scaled by w_{t+1} / w_t (``entropy_weights``, ``value_scales``;
    ``dual_search_eta`` does). Dividing keeps the surrogate O(1) when eta reaches 1e16. ``anchor`` is the distribution
    the KL step is measured from: the previous local controller (BADMM, plain trajectory
    optimisation) or the linearised global policy (MDGPS). ``policy`` is the linearised
    global policy of the BADMM policy-KL term, weighted by ``nu``.

    Args:
      cost: Cm [T, dXU, dXU], cv [T, dXU], cc [T].
      eta: [] KL multiplier, > 0.
      anchor: controller K [T, dU, dX], k [T, dU], inv_cov [T, dU, dU].
      nu: [T] policy-KL weights (BADMM); None means 0.
      policy: controller of the policy-KL term; required when ``nu`` is given.
      lagrange: [T, dU] multipliers of the expected-action constraint; None means 0.
      entropy_bonus: [] weight b >= 0 of an extra action-entropy bonus -b H_t per step
        (cbfinn's ``max_ent_traj``): it only adds to the entropy weight w_t, and keeps the
        solution's covariance from shrinking to eta C_uu^-1 as eta -> 0 (MDGPS needs it).

    Returns:
      QuadraticCost with the shapes of ``cost``.
    """
    T = cost.cc.shape[0]
    dU = anchor.k.shape[-1]
    dX = cost.cv.shape[-1] - dU
    Cm, cv, cc = cost.Cm, cost.cv, cost.cc
    if lagrange is not None:
        cv = cv.at[:, dX:].add(-lagrange)
    if nu is None:
        nu = jnp.zeros((T,), dtype=cost.cc.dtype)
    else:
        if policy is None:
            raise ValueError("augmented_cost: `nu` needs the `policy` it weights.")
        nu = jnp.broadcast_to(jnp.asarray(nu, dtype=cost.cc.dtype), (T,))
        pol = controller_log_prob_cost(policy)
        Cm = Cm + nu[:, None, None] * pol.Cm
        cv = cv + nu[:, None] * pol.cv
        cc = cc + nu * pol.cc
    anc = controller_log_prob_cost(anchor)
    # eta > 0 by contract; entropy_weights' floor only keeps a bad caller from producing inf.
    denom = entropy_weights(eta, nu, T, cost.cc.dtype, entropy_bonus)
    w_cost = 1.0 / denom
    w_anchor = eta / denom
    return QuadraticCost(
        Cm=symmetrize(w_cost[:, None, None] * Cm + w_anchor[:, None, None] * anc.Cm),
        cv=w_cost[:, None] * cv + w_anchor[:, None] * anc.cv,
        cc=w_cost * cc + w_anchor * anc.cc,
    )


def entropy_weights(eta: jax.Array, nu: Optional[jax.Array], T: int, dtype=jnp.float32,
                    entropy_bonus: jax.Array = 0.0) -> jax.Array:
    """w_t = eta + nu_t + b [T]: the weight of the step-t action entropy in the Lagrangian
    (b the optional ``entropy_bonus``, 0 in the thesis).

    Expanding (14) with KL(zeta || pi) = -H_t - E[log pi] per step and
    eta KL(zeta || anchor) = -eta H - eta E[log anchor] gives
    ``sum_t E[c_t - eta log anchor_t] - sum_t (eta + nu_t) H_t``: each step's entropy has
    its own weight once nu_t varies over t, so dividing step t by w_t (``augmented_cost``)
    is the same problem only if V_{t+1} is carried back scaled by w_{t+1} / w_t
    (``value_scales``)."""
    nu = jnp.zeros((T,), dtype) if nu is None else jnp.broadcast_to(jnp.asarray(nu, dtype), (T,))
    return jnp.maximum(eta + nu + jnp.asarray(entropy_bonus, dtype), jnp.finfo(dtype).tiny)


def value_scales(weights: jax.Array) -> jax.Array:
    """w_{t+1} / w_t [T] for ``lqr.backward_pass(value_scale=)``; the last entry is unused (1)."""
    return jnp.concatenate([weights[1:] / weights[:-1], jnp.ones((1,), weights.dtype)])


def _solve_at_eta(log_eta, cost, dynamics, anchor, nu, policy, lagrange, entropy_bonus=0.0):
    """Controller, KL to the anchor and non-PD flag for the surrogate at exp(log_eta):
    the minimiser of the Lagrangian (14) over linear-Gaussian controllers."""
    eta = jnp.exp(log_eta)
    surrogate = augmented_cost(cost, eta, anchor, nu=nu, policy=policy, lagrange=lagrange,
                               entropy_bonus=entropy_bonus)
    weights = entropy_weights(eta, nu, cost.cc.shape[0], cost.cc.dtype, entropy_bonus)
    controller, non_pd = backward_pass(surrogate, dynamics, value_scale=value_scales(weights))
    traj = forward_pass(controller, dynamics)
    kl = jnp.sum(trajectory_kl(controller, anchor, traj))
    return controller, kl, non_pd


def dual_search_eta(
    cost: QuadraticCost,
    dynamics: LinearGaussianDynamics,
    anchor: LinearGaussianController,
    kl_target: jax.Array,
    eta_init: jax.Array,
    *,
    nu: Optional[jax.Array] = None,
    policy: Optional[LinearGaussianController] = None,
    lagrange: Optional[jax.Array] = None,
    entropy_bonus: jax.Array = 0.0,
    eta_min: float = 1e-8,
    eta_max: float = 1e16,
    tolerance: float = 0.1,
    max_iterations: int = 50,
    candidates: int = 1,
):
    """Dual search over eta so that ``KL(new || anchor) ~= kl_target`` (thesis eq. 13).

    ``KL`` is the trajectory KL ``sum_t trajectory_kl`` under ``dynamics``, measured under
    the new controller's own marginals; it decreases monotonically in eta. The search is
    a bracket ``[lo, hi]`` in log(eta) kept inside a ``lax.while_loop``:

    * KL above target, or a non-PD backward pass (eta too small; counted as a repair):
      ``lo = eta``;  KL at or below target: ``hi = eta``.
    * With only one end evaluated, eta moves by a factor 10 (warm start from
      ``eta_init``) and snaps to ``eta_min``/``eta_max`` when that is closer; with both
      evaluated, the next point interpolates log(KL / target) linearly in log(eta),
      kept within the inner 80% of the bracket (plain bisection if ``lo`` was non-PD).
    * Stops when ``|KL - kl_target| <= tolerance * kl_target`` (converged), when the
      constraint is inactive (KL below target already at ``eta_min``: accepted), when
      eta reaches ``eta_max`` with KL still above target (saturated), when the bracket
      collapses, or after ``max_iterations`` rounds. Unconverged, it returns the
      evaluated ``hi`` point (smallest eta known to satisfy the constraint) when there
      is one.

    With ``candidates = K > 1`` each round evaluates K values of eta at once (one vmapped
    backward + forward pass instead of K sequential ones; on a GPU, where a pass of T tiny
    steps is latency-bound, K cost about as much as one): the warm start and
    0.5, 1, 2, 4, ... decades either side of it in the first round; K decades beyond the
    known end while only one end is known; inside the bracket, the interpolated point of the
    sequential rule plus K - 1 evenly spaced points (K evenly spaced ones where lo's KL is
    unknown), so that the bracket shrinks by K or more per round. The bracket then takes
    the smallest eta whose KL met the target and the largest below it whose KL was too big,
    and among points within tolerance the one nearest the target is kept; the search is
    saturated only where no eta is known to meet the target. Same stopping rules and
    fallback; ``info.iterations`` counts rounds (sequential passes), ``info.repairs`` the
    non-PD evaluations (a point clipped to a bound twice counted once).

    The result is always finite and PD: if the selected solution is not finite, or came
    from a pass whose Q_uu needed a repair (which only says "raise eta": it is the
    solution of a shifted problem, and one at eta_max is round-off, not a controller),
    the anchor itself is returned with ``eta = eta_max`` and ``kl = 0``
    (``info['fallback']``). The anchor is what the solution tends to as eta grows. Before
    this rule a cylinder condition whose search saturated with a repaired pass at
    eta = 1e16 took a controller with K up to 27 and covariance eigenvalues of 2e-35, and
    its policy KL was NaN from then on.

    Args:
      cost, dynamics: the condition's quadratic cost and linear-Gaussian dynamics.
      anchor: controller the KL step is measured from (see ``augmented_cost``).
      kl_target: [] total KL bound epsilon (cbfinn: ``base_kl_step * step_mult * T``).
      eta_init: [] warm start, clipped to ``[eta_min, eta_max]``.
      nu, policy, lagrange, entropy_bonus: augmentation terms, see ``augmented_cost``.
      eta_min, eta_max, tolerance, max_iterations: search settings (Python numbers or
        traced scalars, so changing them does not recompile under jit).
      candidates: static number K of eta values evaluated per round (1: the sequential
        search).

    Returns:
      ``(controller, eta, kl, info)``; eta [], kl [] the KL of the returned controller;
      info: a ``SearchInfo``.
    """
    # Everything in the inputs' common dtype, so the loop carry keeps one (a float32 cost
    # may meet a float64 anchor under jax_enable_x64).
    dtype = jnp.result_type(*jax.tree.leaves((cost, dynamics, anchor, policy)))
    cast = lambda tree: jax.tree.map(lambda a: jnp.asarray(a, dtype), tree)
    cost, dynamics, anchor, policy, nu, lagrange = cast((cost, dynamics, anchor, policy, nu, lagrange))
    if not isinstance(candidates, int) or candidates < 1:
        raise ValueError(f"candidates must be a positive integer, got {candidates!r}")
    log_min = jnp.log(jnp.asarray(eta_min, dtype))
    log_max = jnp.log(jnp.asarray(eta_max, dtype))
    tolerance = jnp.asarray(tolerance, dtype)
    kl_target = jnp.asarray(kl_target, dtype)
    log_target = jnp.log(jnp.maximum(kl_target, jnp.finfo(dtype).tiny))
    log_eta0 = jnp.clip(jnp.log(jnp.asarray(eta_init, dtype)), log_min, log_max)
    log_eta0 = jnp.where(jnp.isfinite(log_eta0), log_eta0, 0.0)
    entropy_bonus = jnp.asarray(entropy_bonus, dtype)
    solve = lambda le: _solve_at_eta(le, cost, dynamics, anchor, nu, policy, lagrange, entropy_bonus)
    # One candidate is solved without vmap, so the sequential search keeps its exact numbers.
    solve_all = (lambda points: jax.tree.map(lambda a: a[None], solve(points[0]))) if candidates == 1 \
        else jax.vmap(solve)
    zero = jnp.asarray(0.0, dtype)
    empty = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(solve, log_eta0)[0])
    nothing = _Evaluation(empty, log_eta0, zero, jnp.asarray(False))
    false, true_ = jnp.asarray(False), jnp.asarray(True)
    first_offsets = jnp.asarray(_first_round_offsets(candidates), dtype) * _LOG10

    def body(carry: _SearchCarry) -> _SearchCarry:
        first = ~(carry.bracket.has_lo | carry.bracket.has_hi)
        points = jnp.where(first, jnp.clip(log_eta0 + first_offsets, log_min, log_max),
                           _round_points(carry.bracket, candidates, log_min, log_max))  # [K]
        controllers, raw_kls, non_pd = solve_all(points)
        kl_ok = jnp.isfinite(raw_kls) & ~non_pd
        kls = jnp.where(kl_ok, raw_kls, zero)
        too_big = ~kl_ok | (kls > kl_target)  # eta too small: raise it
        f = jnp.log(jnp.maximum(kls, jnp.finfo(dtype).tiny)) - log_target
        within = kl_ok & (jnp.abs(kls - kl_target) <= tolerance * kl_target)
        # The bracket's new ends: the smallest eta within the target, and the largest below
        # it whose KL was too big (a too-big point above a feasible one, where the KL was not
        # monotone in eta or a pass near eta_max failed in round-off, says nothing).
        i_hi = jnp.argmin(jnp.where(too_big, jnp.inf, points))
        new_hi = ~too_big[i_hi] & (~carry.bracket.has_hi | (points[i_hi] < carry.bracket.hi))
        hi_now = jnp.where(new_hi, points[i_hi], jnp.where(carry.bracket.has_hi, carry.bracket.hi, jnp.inf))
        below = too_big & (points < hi_now)
        i_lo = jnp.argmax(jnp.where(below, points, -jnp.inf))
        new_lo = below[i_lo] & (~carry.bracket.has_lo | (points[i_lo] > carry.bracket.lo))
        bracket = carry.bracket
        bracket = _narrow(bracket, points[i_lo], f[i_lo], true_, kl_ok[i_lo], where=new_lo)
        bracket = _narrow(bracket, points[i_hi], f[i_hi], false, kl_ok[i_hi], where=new_hi)
        any_within = jnp.any(within)
        at_min = ~too_big & (points <= log_min + _SNAP)
        at_max = too_big & (points >= log_max - _SNAP)
        inactive = ~any_within & jnp.any(at_min)
        # Saturated only where no eta is known to meet the target.
        saturated = ~any_within & ~inactive & jnp.any(at_max) & ~new_hi & ~carry.bracket.has_hi
        # The round's evaluation that the search would return if it stopped here.
        i_chosen = jnp.select(
            [any_within, inactive, saturated, new_hi],
            [jnp.argmin(jnp.where(within, jnp.abs(f), jnp.inf)), jnp.argmax(at_min), jnp.argmax(at_max), i_hi],
            i_lo)
        # The raw KL, so that a non-finite one is caught as unusable below.
        evaluation = lambda i: _Evaluation(jax.tree.map(lambda a: a[i], controllers), points[i], raw_kls[i], non_pd[i])
        # A point clipped to a bound more than once is one evaluation, one repair.
        first_of_its_value = ~jnp.any(jnp.tril(points[:, None] == points[None, :], k=-1), axis=1)
        it = carry.it + 1
        collapsed = bracket.has_lo & bracket.has_hi & (bracket.hi - bracket.lo <= _SNAP)
        return _SearchCarry(
            it=it,
            repairs=carry.repairs + jnp.sum(non_pd & first_of_its_value, dtype=jnp.int32),
            bracket=bracket,
            done=any_within | inactive | saturated | collapsed | (it >= max_iterations),
            converged=any_within, inactive=inactive, saturated=saturated,
            last=evaluation(i_chosen),
            feasible=_tree_where(new_hi, evaluation(i_hi), carry.feasible),
            has_feasible=carry.has_feasible | new_hi,
        )

    start = _SearchCarry(
        it=jnp.asarray(0, jnp.int32), repairs=jnp.asarray(0, jnp.int32),
        bracket=_Bracket(lo=log_min, hi=log_max, has_lo=false, has_hi=false, f_lo=zero, f_lo_known=false, f_hi=zero),
        done=false, converged=false, inactive=false, saturated=false,
        last=nothing, feasible=nothing, has_feasible=false,
    )
    end = jax.lax.while_loop(lambda carry: ~carry.done, body, start)

    # Unconverged: the smallest eta known to satisfy the constraint, when there is one.
    settled = end.converged | end.inactive | end.saturated
    chosen = _tree_where(~settled & end.has_feasible, end.feasible, end.last)
    usable = jnp.isfinite(chosen.kl) & jnp.isfinite(chosen.log_eta) & ~chosen.non_pd
    for leaf in jax.tree.leaves(chosen.controller):
        usable = usable & jnp.all(jnp.isfinite(leaf))
    controller = _tree_where(usable, chosen.controller, anchor)
    eta = jnp.where(usable, jnp.exp(chosen.log_eta), jnp.asarray(eta_max, dtype))
    kl = jnp.where(usable, chosen.kl, zero)
    info = SearchInfo(
        iterations=end.it,
        repairs=end.repairs,
        converged=end.converged,
        inactive=end.inactive,
        saturated=end.saturated,
        non_pd=chosen.non_pd,
        fallback=~usable,
    )
    return controller, eta, kl, info


# Endpoints snap to the bounds within this margin (in log eta), so "at eta_min" is testable.
_SNAP = 1e-4


@struct.dataclass
class _Evaluation:
    """One backward pass of the search: its controller, log(eta), KL (as computed: a
    non-finite one makes the evaluation unusable) and whether Q_uu needed repair."""

    controller: LinearGaussianController
    log_eta: jax.Array
    kl: jax.Array
    non_pd: jax.Array


@struct.dataclass
class _Bracket:
    """[lo, hi] in log(eta): lo has KL above target (or a non-PD pass), hi at or below.
    f_* = log(KL / target) at each end; f_lo_known is False where lo's pass was non-PD."""

    lo: jax.Array
    hi: jax.Array
    has_lo: jax.Array
    has_hi: jax.Array
    f_lo: jax.Array
    f_lo_known: jax.Array
    f_hi: jax.Array


@struct.dataclass
class _SearchCarry:
    it: jax.Array
    repairs: jax.Array
    bracket: _Bracket
    done: jax.Array
    converged: jax.Array
    inactive: jax.Array
    saturated: jax.Array
    last: _Evaluation
    feasible: _Evaluation  # the evaluation at the bracket's hi: the smallest eta known to meet the target
    has_feasible: jax.Array


def _narrow(bracket: _Bracket, log_eta, f, too_big, kl_ok, where=True) -> _Bracket:
    """The bracket with log_eta as its new lo (KL too big) or hi; unchanged where
    ``where`` is False."""
    narrowed = _Bracket(
        lo=jnp.where(too_big, log_eta, bracket.lo),
        hi=jnp.where(too_big, bracket.hi, log_eta),
        has_lo=bracket.has_lo | too_big,
        has_hi=bracket.has_hi | ~too_big,
        f_lo=jnp.where(too_big, f, bracket.f_lo),
        f_lo_known=jnp.where(too_big, kl_ok, bracket.f_lo_known),
        f_hi=jnp.where(too_big, bracket.f_hi, f),
    )
    return _tree_where(where, narrowed, bracket)


def _first_round_offsets(candidates: int) -> list:
    """Decades from the warm start for the first round: 0, -0.5, 0.5, -1, 1, -2, 2, ..."""
    offsets, scale = [0.0], 0.5
    while len(offsets) < candidates:
        offsets += [-scale, scale]
        scale *= 2
    return offsets[:candidates]


def _snap_to_bounds(log_eta, log_min, log_max):
    snap = jnp.asarray(_SNAP, log_min.dtype)
    log_eta = jnp.where(log_max - log_eta <= snap, log_max, log_eta)
    return jnp.where(log_eta - log_min <= snap, log_min, log_eta)


def _round_points(bracket: _Bracket, candidates: int, log_min, log_max):
    """The [K] log(eta) points of a round after the first: K = 1 is the sequential rule
    (``_next_log_eta``); otherwise 1..K decades beyond the one known end, or the
    interpolated point and K - 1 evenly spaced points inside a known bracket."""
    if candidates == 1:
        return _next_log_eta(bracket, log_min, log_max)[None]
    steps = _LOG10 * jnp.arange(1, candidates + 1, dtype=log_min.dtype)
    up = _snap_to_bounds(jnp.minimum(bracket.lo + steps, log_max), log_min, log_max)
    down = _snap_to_bounds(jnp.maximum(bracket.hi - steps, log_min), log_min, log_max)
    width = bracket.hi - bracket.lo
    fractions = jnp.arange(1, candidates, dtype=log_min.dtype) / candidates
    interpolated = jnp.concatenate([_next_log_eta(bracket, log_min, log_max)[None], bracket.lo + fractions * width])
    # Without lo's KL the sequential rule bisects, which one of the K - 1 evenly spaced
    # points already is for even K: then K evenly spaced points instead.
    sections = bracket.lo + jnp.arange(1, candidates + 1, dtype=log_min.dtype) / (candidates + 1) * width
    inside = jnp.where(bracket.f_lo_known, interpolated, sections)
    both = bracket.has_lo & bracket.has_hi
    return jnp.clip(jnp.where(both, inside, jnp.where(bracket.has_lo, up, down)), log_min, log_max)


def _next_log_eta(bracket: _Bracket, log_min, log_max):
    """Factor-10 steps (snapping to a bound when within reach) until both ends are known,
    then log(KL / target) interpolated linearly in log(eta), kept in the inner 80% of the
    bracket (bisection when lo's KL is unknown)."""
    snap = jnp.asarray(_SNAP, log_min.dtype)
    up = jnp.minimum(bracket.lo + _LOG10, log_max)
    up = jnp.where(log_max - up <= snap, log_max, up)
    down = jnp.maximum(bracket.hi - _LOG10, log_min)
    down = jnp.where(down - log_min <= snap, log_min, down)
    denom = bracket.f_lo - bracket.f_hi
    frac = jnp.where(denom > 0, bracket.f_lo / jnp.where(denom > 0, denom, 1.0), 0.5)
    frac = jnp.where(bracket.f_lo_known, jnp.clip(frac, 0.1, 0.9), 0.5)
    inside = bracket.lo + frac * (bracket.hi - bracket.lo)
    both = bracket.has_lo & bracket.has_hi
    return jnp.clip(jnp.where(both, inside, jnp.where(bracket.has_lo, up, down)), log_min, log_max)


def adapt_step_multiplier(
    step_mult: jax.Array,
    predicted_improvement: jax.Array,
    actual_improvement: jax.Array,
    min_mult: float = 0.01,
    max_mult: float = 10.0,
) -> jax.Array:
    """New KL step multiplier from predicted vs. actual cost improvement (cbfinn rule).

    Models the improvement as a function of the KL step ``e`` as
    ``I(e) = (pred / e0) e + ((act - pred) / e0^2) e^2`` (exact at the last step ``e0``)
    and moves to its maximiser ``e* = pred / (2 (pred - act)) e0``:
    ``factor = clip(pred / (2 max(1e-4, pred - act)), 0.1, 5)``,
    ``new = clip(factor * step_mult, min_mult, max_mult)``. So prediction as good as or
    better than reality grows the step 5x (for pred > 0), no actual improvement halves
    it, and a predicted worsening shrinks it 10x. Improvements are
    ``previous cost - new cost`` (positive = better). A non-finite input keeps
    ``step_mult`` (clipped to the bounds).

    Args:
      step_mult, predicted_improvement, actual_improvement: [] (or broadcastable).

    Returns:
      The new multiplier, same shape.
    """
    step_mult = jnp.asarray(step_mult)
    pred = jnp.asarray(predicted_improvement, step_mult.dtype)
    act = jnp.asarray(actual_improvement, step_mult.dtype)
    ok = jnp.isfinite(pred) & jnp.isfinite(act)
    pred_s = jnp.where(ok, pred, 0.0)
    act_s = jnp.where(ok, act, 0.0)
    factor = pred_s / (2.0 * jnp.maximum(1e-4, pred_s - act_s))
    factor = jnp.clip(factor, 0.1, 5.0)
    factor = jnp.where(ok, factor, 1.0)
    old = jnp.where(jnp.isfinite(step_mult), step_mult, 1.0)
    return jnp.clip(factor * old, min_mult, max_mult)
