"""Global policy pi_theta(u|o) = N(mu^pi(o), Sigma^pi) and its supervised optimisation.

Thesis section 3.5: the policy is fitted to the local controllers by minimising eq. (16).
Its mean mu^pi(o) is a ReLU network trained by precision-weighted regression (3.5.1), its
covariance Sigma^pi is observation-independent and has a closed form (3.5.2).

Everything here is a pure function of pytrees with static shapes, so the whole policy
update can sit inside one jitted GPS iteration. Symbols: S training samples (usually the
flattened N x M x T), dO observation, dU action, dX state, T steps, M samples.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from gpsjax.core.types import gaussian_factors, symmetrize

# Floor on the per-dimension observation std: a dimension that did not move in the first
# batch of samples would otherwise be scaled by 1/0 (thesis code and cbfinn/gps use 1e-3).
OBS_STD_FLOOR = 1e-3


class MLP(nn.Module):
    """Fully connected ReLU network with a linear output layer: [..., dO] -> [..., dU].

    The input is the already-normalised observation. ``hidden=()`` gives a pure affine map.
    """

    action_dim: int
    hidden: tuple[int, ...] = (150,) * 6

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.action_dim)(x)


@struct.dataclass
class PolicyState:
    """Everything about the global policy that changes during learning.

    params: MLP parameters; opt_state: Adam state (inject_hyperparams, so the learning rate
    is ``opt_state.hyperparams['learning_rate']``, a traced scalar); obs_mean, obs_std: [dO]
    z-score applied before the MLP; normalizer_frozen: [] bool, False until the first
    ``train`` sets the z-score; cov, chol, inv_cov: [dU, dU] state-independent Sigma^pi,
    its lower Cholesky factor and its inverse.
    """

    params: Any
    opt_state: Any
    obs_mean: jax.Array
    obs_std: jax.Array
    normalizer_frozen: jax.Array
    cov: jax.Array
    chol: jax.Array
    inv_cov: jax.Array


@struct.dataclass
class PolicyNetwork:
    """Static configuration of the policy (hashable, not traced).

    action_dim: dU; hidden: widths of the ReLU layers (thesis: six layers of 150);
    obs_groups: ((start, stop), ...) ranges of the observation whose entries share one
    z-score scale (``pooled_std``); () gives every entry its own (the thesis).
    """

    action_dim: int = struct.field(pytree_node=False)
    hidden: tuple[int, ...] = struct.field(pytree_node=False, default=(150,) * 6)
    obs_groups: tuple = struct.field(pytree_node=False, default=())

    @property
    def module(self) -> MLP:
        return MLP(action_dim=self.action_dim, hidden=tuple(self.hidden))

    @property
    def optimizer(self) -> optax.GradientTransformation:
        # The learning rate given here is never used: inject_hyperparams reads it from the
        # optimizer state, which is how a new value avoids recompiling the iteration.
        return optax.inject_hyperparams(optax.adam)(learning_rate=1e-3)

    def init(
        self,
        key: jax.Array,
        obs_dim: int,
        learning_rate: float | jax.Array = 1e-3,
        init_var: float | jax.Array = 0.1,
    ) -> PolicyState:
        """Fresh policy: random MLP, identity z-score (not frozen), Sigma^pi = init_var I."""
        params = self.module.init(key, jnp.zeros((obs_dim,), jnp.float32))
        tx = optax.inject_hyperparams(optax.adam)(
            learning_rate=jnp.asarray(learning_rate, jnp.float32)
        )
        cov = jnp.asarray(init_var, jnp.float32) * jnp.eye(self.action_dim, dtype=jnp.float32)
        state = PolicyState(
            params=params,
            opt_state=tx.init(params),
            obs_mean=jnp.zeros((obs_dim,), jnp.float32),
            obs_std=jnp.ones((obs_dim,), jnp.float32),
            normalizer_frozen=jnp.asarray(False),
            cov=cov,
            chol=cov,
            inv_cov=cov,
        )
        return set_covariance(state, cov)

    def mean(self, state: PolicyState, obs: jax.Array) -> jax.Array:
        """mu^pi(o): obs [..., dO] -> [..., dU] (z-scores with the state's statistics)."""
        return self._apply(state.params, state, obs)

    def _apply(self, params: Any, state: PolicyState, obs: jax.Array) -> jax.Array:
        return self.module.apply(params, (obs - state.obs_mean) / state.obs_std)


def set_covariance(state: PolicyState, cov: jax.Array) -> PolicyState:
    """Stores Sigma^pi [dU, dU] (must be PD) together with its Cholesky factor and inverse."""
    cov, chol, inv_cov = gaussian_factors(cov)
    return state.replace(cov=cov, chol=chol, inv_cov=inv_cov)


def set_learning_rate(state: PolicyState, learning_rate: float | jax.Array) -> PolicyState:
    """Returns ``state`` with a new Adam learning rate (a traced value: no recompile)."""
    opt_state = state.opt_state
    hyperparams = dict(opt_state.hyperparams)
    hyperparams["learning_rate"] = jnp.asarray(learning_rate, jnp.float32)
    return state.replace(opt_state=opt_state._replace(hyperparams=hyperparams))


def _finite_rows(x: jax.Array, num_batch_dims: int) -> jax.Array:
    """[batch...] bool: every entry of the trailing (per-sample) axes is finite."""
    axes = tuple(range(num_batch_dims, x.ndim))
    return jnp.all(jnp.isfinite(x), axis=axes) if axes else jnp.isfinite(x)


def normalize_weights(weights: jax.Array, valid: jax.Array) -> jax.Array:
    """Sample weights [S] rescaled to mean 1 over valid samples, then capped at 2x median.

    The median is taken over the valid samples only (the mean-1 weights of those with
    weight > 0 and finite data), as cbfinn/gps takes it over non-negligible weights. The cap
    keeps a few heavily weighted samples from dominating the regression. Invalid samples get
    exactly 0.
    """
    w = jnp.where(valid, weights, 0.0)
    num_valid = jnp.sum(valid)
    w = w * jnp.maximum(num_valid, 1) / jnp.maximum(jnp.sum(w), jnp.finfo(w.dtype).tiny)
    median = jnp.nanmedian(jnp.where(valid, w, jnp.nan))
    # All-invalid data gives a NaN median; the weights are all 0 then anyway.
    median = jnp.where(num_valid > 0, median, 1.0)
    return jnp.where(valid, jnp.minimum(w, 2.0 * median), 0.0)


def pooled_std(var: jax.Array, obs_groups: tuple) -> jax.Array:
    """Per-entry z-score scale [dO] from per-entry variances var [dO]: sqrt(var_i) outside
    the groups, and inside each (start, stop) group the pooled sqrt(mean var) of its
    entries (each about its own mean), all floored at ``OBS_STD_FLOOR``.

    Why pool: the taxels of one fingertip read one force in one unit, but in a few
    training rollouts most of them never fire, and a per-entry std puts those at the
    floor, so one later touch on them reaches |z| in the tens of thousands (measured on
    the cylinder) and the network extrapolates wildly. A shared scale keeps a taxel's z
    proportional to its force.
    """
    std = jnp.sqrt(var)
    for start, stop in obs_groups:
        std = std.at[start:stop].set(jnp.sqrt(jnp.mean(var[start:stop])))
    return jnp.maximum(std, OBS_STD_FLOOR)


def _sample_losses(
    network: PolicyNetwork,
    params: Any,
    state: PolicyState,
    obs: jax.Array,
    target_actions: jax.Array,
    precision: jax.Array,
) -> jax.Array:
    """[S] (u* - mu(o))^T W (u* - mu(o)), the per-sample term of section 3.5.1."""
    residual = target_actions - network._apply(params, state, obs)
    return jnp.einsum("su,suv,sv->s", residual, precision, residual)


def train(
    network: PolicyNetwork,
    state: PolicyState,
    obs: jax.Array,
    target_actions: jax.Array,
    precision: jax.Array,
    weights: jax.Array,
    key: jax.Array,
    num_steps: int,
    batch_size: int,
    weight_decay: float | jax.Array = 0.0,
    average_fraction: float | jax.Array = 0.0,
    input_noise: jax.Array | None = None,
    normalizer_rows: jax.Array | None = None,
) -> tuple[PolicyState, dict[str, jax.Array]]:
    """Fits mu^pi by precision-weighted regression (thesis section 3.5.1).

    Minimises the mean over samples of w_s (u*_s - mu(o_s))^T W_s (u*_s - mu(o_s)) with Adam,
    ``num_steps`` (static) minibatches of ``batch_size`` (static) samples drawn with
    replacement from the valid samples, warm-starting from ``state.params`` and
    ``state.opt_state``. On the first call (``normalizer_frozen`` False) the observation
    z-score is set from the valid samples (std floored at 1e-3, pooled over each of
    ``network.obs_groups``: ``pooled_std``) and frozen, so that later fits and the
    rollouts keep seeing the same input scaling.

    Args:
      obs: [S, dO] observations.
      target_actions: [S, dU] targets u* (``badmm_targets``; K x + k for MDGPS).
      precision: [S, dU, dU] W_s (nu_t C_t^{-1} from ``badmm_targets``).
      weights: [S] sample weights; 0 marks an invalid sample, whose arrays may hold NaN.
        Valid weights go through ``normalize_weights`` (mean 1, capped at 2x median).
      key: PRNG key for the minibatches.
      weight_decay: [] decoupled weight decay (AdamW): each applied step also moves every
        parameter by -learning_rate * weight_decay * theta. 0 (the thesis) is plain Adam.
      average_fraction: [] in [0, 1]: the fitted parameters are the mean of the parameters
        after each of the last ``round(average_fraction * num_steps)`` steps (Polyak-Ruppert
        iterate averaging), not the last step's, so the minibatch noise of the final steps
        does not decide the policy; Adam goes on from the last step's moments. 0 (the
        thesis) keeps the last step's parameters; a concrete (Python) 0 builds the loop
        without the running mean.
      input_noise: [dO] or None: the std of Gaussian noise added to each minibatch's
        observations (raw units, before the z-score; a fresh draw every step), so that the
        fit is the regression E[u* | o + noise]: an input whose noise is large against its
        spread is trusted less (a linear fit's slope on an input uncorrelated with the
        others shrinks by var / (var + std^2)).
        None (the thesis) adds none; the loss metrics are always of the noise-free data.
      normalizer_rows: [S] bool or None: the rows the first call's z-score is taken from
        (valid ones among them); None: every valid row. The S-step passes the local
        controllers' samples here when the policy's own samples are in the data, so the
        input scaling stays that of the controllers' states (the policy's first rollouts,
        of an untrained net, would set it for good otherwise).

    Returns:
      The new state (Sigma^pi untouched: see ``policy_covariance``) and metrics:
      ``initial_loss``, ``final_loss`` (full-data weighted loss before / after, mean over
      valid samples), ``num_skipped_steps`` (steps with a non-finite loss or gradient, not
      applied), ``num_valid`` and ``num_dropped`` (samples with weight > 0 whose data or
      weight were non-finite and were therefore treated as invalid).
    """
    positive = jnp.where(jnp.isnan(weights), False, weights > 0)
    data_finite = (
        jnp.isfinite(weights)
        & _finite_rows(obs, 1)
        & _finite_rows(target_actions, 1)
        & _finite_rows(precision, 1)
    )
    valid = positive & data_finite
    num_valid = jnp.sum(valid)
    # Zero the invalid rows so that no NaN ever enters an arithmetic op (a masked NaN still
    # poisons sums and gradients).
    obs = jnp.where(valid[:, None], obs, 0.0)
    target_actions = jnp.where(valid[:, None], target_actions, 0.0)
    precision = jnp.where(valid[:, None, None], precision, 0.0)
    w = normalize_weights(jnp.where(valid, weights, 0.0), valid)

    # Observation z-score from the valid samples (of ``normalizer_rows``), set once.
    count = jnp.maximum(num_valid, 1).astype(obs.dtype)
    scaled = valid if normalizer_rows is None else valid & normalizer_rows
    num_scaled = jnp.sum(scaled)
    scaled_count = jnp.maximum(num_scaled, 1).astype(obs.dtype)
    mean = jnp.sum(jnp.where(scaled[:, None], obs, 0.0), axis=0) / scaled_count
    var = jnp.sum(jnp.where(scaled[:, None], (obs - mean) ** 2, 0.0), axis=0) / scaled_count
    std = pooled_std(var, network.obs_groups)
    set_now = jnp.logical_and(~state.normalizer_frozen, num_scaled > 0)
    state = state.replace(
        obs_mean=jnp.where(set_now, mean, state.obs_mean),
        obs_std=jnp.where(set_now, std, state.obs_std),
        normalizer_frozen=jnp.logical_or(state.normalizer_frozen, set_now),
    )

    def full_loss(params):
        losses = _sample_losses(network, params, state, obs, target_actions, precision)
        return jnp.sum(jnp.where(valid, w * losses, 0.0)) / count

    # Position p < num_valid in ``order`` is the p-th valid sample: minibatches index only
    # valid samples, so invalid ones cannot change which data a given key draws.
    order = jnp.argsort(~valid, stable=True)
    tx = network.optimizer

    def batch_loss(params, idx, noise_key):
        batch_obs = obs[idx]
        if input_noise is not None:
            batch_obs = batch_obs + input_noise * jax.random.normal(noise_key, batch_obs.shape, batch_obs.dtype)
        losses = _sample_losses(
            network, params, state, batch_obs, target_actions[idx], precision[idx]
        )
        return jnp.mean(w[idx] * losses)

    # A concrete 0 (GPSConfig.policy_averaging is static) builds the loop without the
    # running mean and its copy of the parameters, so the thesis' S-step does not carry it.
    averaging = isinstance(average_fraction, jax.Array) or float(average_fraction) != 0
    first_averaged = num_steps - jnp.round(average_fraction * num_steps).astype(jnp.int32)

    def step(carry, inputs):
        params, opt_state, skipped, average, averaged = carry
        step_key, index = inputs
        # Without input noise the minibatch draw uses the step key itself, as before noise
        # existed, so that a run without it is unchanged.
        noise_key = None
        if input_noise is not None:
            step_key, noise_key = jax.random.split(step_key)
        pos = jax.random.randint(step_key, (batch_size,), 0, jnp.maximum(num_valid, 1))
        loss, grads = jax.value_and_grad(batch_loss)(params, order[pos], noise_key)
        finite = jnp.isfinite(loss) & jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)])
        )
        updates, new_opt_state = tx.update(grads, opt_state, params)
        # Decoupled from Adam's normalisation (AdamW), so the pull toward zero does not
        # depend on the loss scale; it bounds the random walk that Adam's normalised steps
        # make in directions the data no longer constrain once the fit has converged.
        # Written out rather than as optax.add_decayed_weights(-shrink): XLA fuses that
        # form differently, which moved every finger run's numbers in the last float bits,
        # and optax.adamw would also change the optimizer state the checkpoints hold.
        shrink = opt_state.hyperparams["learning_rate"] * weight_decay
        updates = jax.tree.map(lambda u, p: u - shrink * p, updates, params)
        new_params = optax.apply_updates(params, updates)
        # A non-finite step is dropped whole, Adam moments included, so it cannot linger.
        # With no valid data every step is dropped: Adam's momentum would move a warm start.
        apply = finite & (num_valid > 0)
        params, opt_state = jax.tree.map(
            lambda new, old: jnp.where(apply, new, old),
            (new_params, new_opt_state),
            (params, opt_state),
        )
        if averaging:
            include = index >= first_averaged
            averaged = averaged + include.astype(jnp.int32)
            # Running mean: average += (params - average) / n over the included steps.
            rate = jnp.where(include, 1.0 / jnp.maximum(averaged, 1), 0.0)
            average = jax.tree.map(lambda a, p: a + rate * (p - a), average, params)
        return (params, opt_state, skipped + (~finite).astype(jnp.int32), average, averaged), None

    initial_loss = full_loss(state.params)
    (params, opt_state, skipped, average, averaged), _ = jax.lax.scan(
        step,
        (state.params, state.opt_state, jnp.zeros((), jnp.int32), state.params if averaging else (),
         jnp.zeros((), jnp.int32)),
        (jax.random.split(key, num_steps), jnp.arange(num_steps)),
    )
    if averaging:
        params = jax.tree.map(lambda a, p: jnp.where(averaged > 0, a, p), average, params)
    state = state.replace(params=params, opt_state=opt_state)
    metrics = {
        "initial_loss": initial_loss,
        "final_loss": full_loss(params),
        "num_skipped_steps": skipped,
        "num_valid": num_valid,
        "num_dropped": jnp.sum(positive & ~data_finite),
    }
    return state, metrics


def policy_covariance(
    precisions: jax.Array,
    weights: jax.Array,
    diagonal: bool = False,
    min_eig_ratio: float = 1e-6,
    default: jax.Array | None = None,
) -> jax.Array:
    """Closed-form Sigma^pi of section 3.5.2: (sum w) (sum w C^{-1})^{-1}.

    It minimises sum_s w_s (tr(C_s^{-1} Sigma) - log|Sigma|), the covariance part of eq. (16).

    Args:
      precisions: [..., dU, dU] local-controller precisions C^{-1} (without nu).
      weights: [...] nu_t times validity; entries <= 0 or non-finite, or whose precision is
        non-finite, are ignored.
      diagonal: if True return diag(1 / diag(A)), A = sum w C^{-1} / sum w, as the thesis
        code (and cbfinn/gps) did. This is the exact minimiser of the same objective over
        diagonal Sigma; it is <= diag(A^{-1}) elementwise.
      min_eig_ratio: regularisation: eigenvalues of A are floored at min_eig_ratio times its
        largest one, which bounds the condition number and keeps the result PD. A no-op
        for well-conditioned A.
      default: [dU, dU] returned when no sample has positive weight (identity if None).

    Returns:
      [dU, dU] symmetric positive-definite Sigma^pi.
    """
    dU = precisions.shape[-1]
    precisions = precisions.reshape((-1, dU, dU))
    weights = weights.reshape((-1,))
    valid = (
        jnp.where(jnp.isnan(weights), False, weights > 0)
        & jnp.isfinite(weights)
        & _finite_rows(precisions, 1)
    )
    w = jnp.where(valid, weights, 0.0)
    precisions = jnp.where(valid[:, None, None], precisions, 0.0)
    total = jnp.sum(w)
    A = symmetrize(jnp.einsum("s,suv->uv", w, precisions) / jnp.maximum(total, 1e-30))
    tiny = jnp.finfo(A.dtype).tiny
    if diagonal:
        d = jnp.diagonal(A)
        d = jnp.maximum(d, jnp.maximum(min_eig_ratio * jnp.max(d), tiny))
        cov = jnp.diag(1.0 / d)
    else:
        eigvals, eigvecs = jnp.linalg.eigh(A)
        eigvals = jnp.maximum(eigvals, jnp.maximum(min_eig_ratio * eigvals[-1], tiny))
        cov = symmetrize((eigvecs / eigvals) @ eigvecs.T)
    if default is None:
        default = jnp.eye(dU, dtype=A.dtype)
    return jnp.where(total > 0, cov, default)


def proximal_targets(targets: jax.Array, precision: jax.Array, previous: jax.Array,
                     weight: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Folds a pull toward the previous policy into the S-step's quadratic (not in the
    thesis; ``GPSConfig.policy_prox``).

    Per sample, (mu - mu*)^T L (mu - mu*) + p ||mu - b||^2 with p = weight * tr(L) / dU
    (the prox relative to the sample's own precision) equals, up to a constant in mu,
    (mu - mu')^T L' (mu - mu') with L' = L + p I and mu' = L'^-1 (L mu* + p b): the same
    regression, its targets and precisions changed. Where L = 0 (a step the S-step does
    not weigh) p = 0 and the sample is left as it was.

    Args:
      targets: [S, dU] mu*; precision: [S, dU, dU] L; previous: [S, dU] b, the previous
        fit's mean action on the same observations; weight: [] or [S] prox >= 0.

    Returns:
      targets [S, dU] mu', precision [S, dU, dU] L'.
    """
    dU = targets.shape[-1]
    pull = weight * jnp.trace(precision, axis1=-2, axis2=-1) / dU  # [S]
    eye = jnp.eye(dU, dtype=precision.dtype)
    folded = precision + pull[:, None, None] * eye
    pulled = (pull > 0)[:, None]
    # Where there is no pull the solve would be of L alone (maybe singular): solve I instead.
    system = jnp.where(pulled[..., None], folded, eye)
    right = jnp.einsum("suv,sv->su", precision, targets) + pull[:, None] * previous
    solved = jnp.linalg.solve(system, right[..., None])[..., 0]
    return jnp.where(pulled, solved, targets), folded


def badmm_targets(
    K: jax.Array,
    k: jax.Array,
    cov: jax.Array,
    X: jax.Array,
    lagrange: jax.Array,
    nu: jax.Array,
    inv_cov: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Regression targets and precisions of section 3.5.1 for one condition.

    Completing the square in nu (mu - mu^zeta)^T C^{-1} (mu - mu^zeta) + 2 lambda^T mu gives
    nu (mu - mu^zeta + C lambda / nu)^T C^{-1} (mu - ...), whose minimiser is
    mu* = mu^zeta - (1/nu) C lambda with mu^zeta = K x + k: the thesis' expression
    mu^pi - mu^zeta + (1/nu) C lambda vanishes there, hence the minus sign. (cbfinn/gps
    drops the 1/nu, a TODO in its code.) MDGPS: lagrange = 0, nu = 1.

    Args:
      K: [T, dU, dX], k: [T, dU], cov: [T, dU, dU] local controller zeta.
      X: [M, T, dX] sampled states.
      lagrange: [T, dU] lambda_t. nu: [T] nu_t >= 0; where nu_t = 0 the step carries no
        weight (precision 0) and its target is K x + k.
      inv_cov: [T, dU, dU] optional C^{-1} (computed from ``cov`` if None).

    Returns:
      targets [M, T, dU] mu*, precision [T, dU, dU] nu_t C_t^{-1}. Since nu is folded into
      the precision, pass ``train`` weights that do not contain nu again (validity only).
    """
    if inv_cov is None:
        inv_cov = gaussian_factors(cov)[2]
    inv_nu = jnp.where(nu > 0, 1.0 / jnp.where(nu > 0, nu, 1.0), 0.0)
    offset = inv_nu[:, None] * jnp.einsum("tuv,tv->tu", cov, lagrange)
    targets = jnp.einsum("tux,mtx->mtu", K, X) + (k - offset)
    precision = nu[:, None, None] * inv_cov
    return targets, precision
