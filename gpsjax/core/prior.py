"""The GMM prior of the linear-Gaussian fits (thesis 3.4): its buffer, its update, its query.

The thesis fits a mixture of Gaussians to points of the current and earlier samples and
turns it, at every time step, into a Normal-Inverse-Wishart prior for that step's fit.
GPS keeps two such priors per condition: the dynamics prior over (x_t, u_t, x_{t+1})
(``dynamics.dynamics_points``, T-1 points per trajectory) and the policy prior over
(x_t, E[pi_theta(u | o_t)]) (``dynamics.policy_points``, T per trajectory).

This module is the prior's one owner: ``update`` pushes the new samples into a ring buffer
of recent trajectories and refits the mixture (``gmm.gmm_init`` / ``gmm.gmm_em``;
``refit_many`` for all conditions at once);
``step_priors`` turns the mixture into the NIW prior of every time step's fit
(``gmm.niw_prior_from_gmm``), which ``gpsjax.core.dynamics`` then consumes as plain arrays.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from gpsjax.core.gmm import gmm_em, gmm_init, niw_prior_from_gmm
from gpsjax.core.types import GaussianMixture, NormalInverseWishart


@struct.dataclass
class MixturePrior:
    """A GMM fitted on a ring buffer of the most recent trajectories (one per condition;
    vmap over conditions).

    buffer: [B, T, D] trajectories of points; buffer_valid: [B] bool; write_index: []
    int32, next slot to overwrite; gmm: mixture over D (K components, some inactive);
    initialized: [] bool, a fit has succeeded; num_points: [] valid points of the last
    successful fit (N of the n0 normalisation); num_active: [] int32 components in use.
    """

    buffer: jax.Array
    buffer_valid: jax.Array
    write_index: jax.Array
    gmm: GaussianMixture
    initialized: jax.Array
    num_points: jax.Array
    num_active: jax.Array


def init(buffer_size: int, horizon: int, dim: int, num_clusters: int, dtype=jnp.float32) -> MixturePrior:
    """An empty prior: buffer [buffer_size, horizon, dim], K = num_clusters (static maximum;
    thesis: 50); the placeholders are deterministic (EM seeds itself on the first update)."""
    gmm = GaussianMixture(
        log_weights=jnp.full((num_clusters,), -math.log(num_clusters), dtype),
        means=jnp.zeros((num_clusters, dim), dtype),
        covs=jnp.broadcast_to(jnp.eye(dim, dtype=dtype), (num_clusters, dim, dim)),
    )
    return MixturePrior(
        buffer=jnp.zeros((buffer_size, horizon, dim), dtype),
        buffer_valid=jnp.zeros((buffer_size,), bool),
        write_index=jnp.zeros((), jnp.int32),
        gmm=gmm,
        initialized=jnp.zeros((), bool),
        num_points=jnp.zeros((), dtype),
        num_active=jnp.zeros((), jnp.int32),
    )


def push(prior: MixturePrior, trajectories: jax.Array, valid: jax.Array) -> MixturePrior:
    """Writes the valid ones of ``trajectories`` [S, T, D] (``valid`` [S]) into the ring
    buffer, oldest overwritten first; invalid or non-finite trajectories are skipped so
    they never evict good data. If more than B are valid, the last B are kept."""
    b = prior.buffer.shape[0]
    valid = valid & jnp.all(jnp.isfinite(trajectories), axis=(1, 2))
    rank = jnp.cumsum(valid) - 1
    n_valid = jnp.sum(valid)
    keep = valid & (rank >= n_valid - b)
    pos = jnp.where(keep, (prior.write_index + rank) % b, b)  # b: out of range, dropped
    buffer = prior.buffer.at[pos].set(trajectories.astype(prior.buffer.dtype), mode="drop")
    buffer_valid = prior.buffer_valid.at[pos].set(True, mode="drop")
    write_index = ((prior.write_index + n_valid) % b).astype(jnp.int32)
    return prior.replace(buffer=buffer, buffer_valid=buffer_valid, write_index=write_index)


def refit(prior: MixturePrior, key: jax.Array, **refit_options):
    """Refits one mixture on all its valid buffered points (no push): ``refit_many`` on a
    batch of one (its keyword options pass through). Returns (prior, info)."""
    priors, info = refit_many(jax.tree.map(lambda leaf: leaf[None], prior), key[None], **refit_options)
    return jax.tree.map(lambda leaf: leaf[0], (priors, info))


def refit_many(
    priors: MixturePrior,
    keys: jax.Array,
    em_iterations: int = 10,
    min_points_per_cluster: float = 1000.0,
    regularization: float = 1e-6,
    num_kmeans_iterations: int = 10,
    relative_regularization: float = 1e-5,
):
    """Refits N mixtures, each on all its valid buffered points (no push).

    The number of active components follows cbfinn:
    clip(floor(num_points / min_points_per_cluster), 2, K) (thesis: 1000 points/cluster
    for dynamics, 500 for the policy). A mixture is reseeded with ``gmm_init`` on its
    first fit and whenever that number changes (as cbfinn re-initialises when K changes),
    otherwise EM is warm-started from its previous mixture. A failed fit keeps the
    previous mixture. For the policy prior, cbfinn re-evaluates the current policy on all
    buffered observations before every refit: replace ``priors.buffer`` accordingly and
    call this.

    The reseed decision is taken for all N together, outside the vmap over conditions:
    under vmap a ``lax.cond`` with a per-condition predicate becomes a select that
    computes both branches, so k-means would run in every iteration; here it runs only in
    an iteration where some condition reseeds (once its buffer has filled, in none).
    (Under a further vmap, over seeds say, the choice is batched again and becomes a
    select: the results stay the same, the saving is lost.)

    Args:
      priors: MixturePrior with a leading [N] axis; keys: [N] PRNG keys (k-means++ draws).
    Returns:
      (priors, info): info [N] per entry is ``gmm_em``'s plus ``num_points``,
      ``num_active``, ``reinitialized`` (bool); ``failed`` also covers an empty buffer.
    """
    n, b, t, d = priors.buffer.shape
    k_max = priors.gmm.means.shape[1]
    dtype = priors.buffer.dtype
    points = priors.buffer.reshape(n, b * t, d)
    # A buffered trajectory is finite (``push`` skips the others); the check is for a
    # buffer a caller replaced, as the policy prior's re-evaluation does.
    usable = jnp.repeat(priors.buffer_valid, t, axis=1) & jnp.all(jnp.isfinite(points), axis=-1)
    points = jnp.where(usable[..., None], points, 0.0)
    weights = usable.astype(dtype)
    num_points = jnp.sum(weights, axis=1)
    k_eff = jnp.floor(num_points / min_points_per_cluster).astype(jnp.int32)
    k_eff = jnp.clip(k_eff, min(2, k_max), k_max)
    reinit = ~priors.initialized | (k_eff != priors.num_active)

    def reseeded():
        seeded = jax.vmap(lambda pts, w, key, k: gmm_init(
            pts, w, k_max, key, k, num_kmeans_iterations, regularization,
            relative_regularization=relative_regularization))(points, weights, keys, k_eff)
        return jax.tree.map(lambda new, kept: jnp.where(_along(reinit, new), new, kept), seeded, priors.gmm)

    start = jax.lax.cond(jnp.any(reinit), reseeded, lambda: priors.gmm)
    gmm, info = jax.vmap(lambda initial, pts, w: gmm_em(
        initial, pts, w, em_iterations, regularization,
        relative_regularization=relative_regularization))(start, points, weights)
    ok = ~info["failed"]
    new = priors.replace(
        gmm=jax.tree.map(lambda fitted, kept: jnp.where(_along(ok, fitted), fitted, kept), gmm, priors.gmm),
        initialized=priors.initialized | ok,
        num_points=jnp.where(ok, num_points, priors.num_points),
        num_active=jnp.where(ok, k_eff, priors.num_active),
    )
    info = dict(info, num_points=num_points, num_active=k_eff, reinitialized=reinit)
    return new, info


def _along(flags: jax.Array, leaf: jax.Array) -> jax.Array:
    """``flags`` [N] shaped to broadcast against ``leaf`` [N, ...]."""
    return flags.reshape(flags.shape + (1,) * (leaf.ndim - flags.ndim))


def update(prior: MixturePrior, trajectories: jax.Array, valid: jax.Array, key: jax.Array, **refit_options):
    """Pushes S trajectories [S, T, D] (``valid`` [S]) and refits the mixture: ``push``
    then ``refit`` (whose keyword options, e.g. the static em_iterations, pass through).
    Returns (prior, info)."""
    return refit(push(prior, trajectories, valid), key, **refit_options)


def condition_step_priors(
    priors: MixturePrior,
    points: jax.Array,
    valid: jax.Array,
    strength: jax.Array | float,
    key: jax.Array | None = None,
    **refit_options,
):
    """Both of an iteration's uses of a per-condition prior, over N conditions at once:
    with ``key`` each condition's mixture is first updated with its samples' points
    (``push``, then ``refit_many`` for all N), then each step's NIW prior is formed from
    those points (``step_priors``).

    Args:
      priors: a MixturePrior with a leading [N] axis; points: [N, M, T, D]; valid: [N, M];
      strength: [] prior strength; key: one key for all conditions, or None to reuse the
        mixtures as they are (as after an S-step); refit_options: see ``refit_many``.
    Returns:
      (priors, info or None, NIW priors with leading [N, T] axes).
    """
    info = None
    if key is not None:
        keys = jax.random.split(key, valid.shape[0])
        priors, info = refit_many(jax.vmap(push)(priors, points, valid), keys, **refit_options)
    weights = valid.astype(points.dtype)
    niws = jax.vmap(step_priors, in_axes=(0, 0, 0, None))(priors, points, weights, strength)
    return priors, info, niws


def niw(prior: MixturePrior, points: jax.Array, weights: jax.Array, strength: jax.Array | float) -> NormalInverseWishart:
    """The NIW prior for a fit on ``points`` [Q, D] (``weights`` [Q]); see
    ``gmm.niw_prior_from_gmm``. Before the first successful fit it is the null prior
    (m = n0 = 0, Phi = 0), under which ``dynamics.conditional_gaussian_fit`` is plain
    regression."""
    strength = jnp.where(prior.initialized, jnp.asarray(strength, prior.buffer.dtype), 0.0)
    return niw_prior_from_gmm(prior.gmm, points, weights, strength, prior.num_points)


def step_priors(
    prior: MixturePrior, points: jax.Array, weights: jax.Array, strength: jax.Array | float
) -> NormalInverseWishart:
    """One NIW prior per time step, each from that step's points of the current samples.

    Args:
      points: [M, S, D] (M samples, S steps; the same layout as the buffer's);
      weights: [M] (0 = invalid sample); strength: [] prior strength.
    Returns:
      NormalInverseWishart with a leading [S] axis: mu0 [S, D], Phi [S, D, D], m [S], n0 [S].
    """
    return jax.vmap(lambda step_points: niw(prior, step_points, weights, strength), in_axes=1)(points)
