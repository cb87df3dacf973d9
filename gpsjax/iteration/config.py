"""GPS configuration: one frozen pytree whose shape-changing fields are static.

``GPSConfig`` is a ``flax.struct.dataclass``: fields marked ``static`` live in the
pytree's treedef (changing them recompiles: they set array shapes, or choose the
program's structure, e.g. the algorithm, the input scale, the S-step's averaging, or are
read only where a run is built, as ``condition_sampling``); every other field is a traced leaf, so a caller can change step sizes, prior strengths
or learning rates between iterations without a recompile.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from flax import struct


def static(default):
    return struct.field(pytree_node=False, default=default)


ALGORITHMS = ("badmm", "mdgps")
STEP_RULES = ("anchor", "controllers")
OBS_SCALES = ("dim", "group")
CONDITION_SAMPLINGS = ("random", "stratified", "thesis")  # gpsjax.run.task.Task.training_conditions


@struct.dataclass
class GPSConfig:
    # --- static: shapes and program structure -------------------------------------
    T: int = static(100)  # control steps per rollout (thesis: 100 x 10 ms)
    conditions: int = static(4)  # N training initial states
    samples: int = static(30)  # M rollouts per condition and iteration
    algorithm: str = static("badmm")  # "badmm" (thesis 3.3) or "mdgps"
    dynamics_clusters: int = static(8)  # fixed GMM size of the dynamics prior
    dynamics_buffer: int = static(150)  # trajectories kept for the dynamics prior (facts §5)
    policy_clusters: int = static(4)
    policy_buffer: int = static(150)
    em_iterations: int = static(10)
    eta_iterations: int = static(50)  # max dual-search steps (facts §6: <= 50)
    # eta values per dual-search round, evaluated at once (1: the thesis' sequential search;
    # K > 1 trades K-fold work per round for fewer sequential rounds, which pays on a GPU;
    # a task's defaults may pin 1, and docs/performance.md has the measurements)
    eta_candidates: int = static(8)
    inner_iterations: int = static(1)  # BADMM inner loop (facts §5: 1)
    policy_hidden: tuple = static((150,) * 6)
    policy_steps: int = static(4000)  # Adam steps per S-step (thesis code: 10k)
    policy_batch: int = static(100)
    smooth_noise: bool = static(False)  # thesis code drew white noise
    noise_smoothing_sigma: float = static(1.0)
    diagonal_policy_cov: bool = static(True)  # thesis code: diagonal Sigma_pi
    # What the step-size rule measures the actual improvement of: "anchor", the C-step's
    # anchor (BADMM: the local controllers; MDGPS: the linearised global policy, cbfinn's
    # rule), or "controllers", the local controllers for both algorithms.
    step_rule: str = static("anchor")
    # The policy's input z-score: "dim", one std per observation entry (floored at 1e-3),
    # set from the first S-step's samples and frozen (thesis code); "group", the same but
    # entries of one ``Environment.obs_groups`` range (one fingertip's taxels) share the
    # pooled std of the range, so a taxel that never fired in training is not scaled by
    # 1/1e-3 when it fires later. Without groups both are the same.
    obs_scale: str = static("dim")
    # How the N training conditions are drawn from the task's distribution (read where a
    # run is built, not by the iteration): "random", independently (the thesis);
    # "stratified", a Latin hypercube of the same distribution (``gpsjax.run.task.StratifiedDraws``);
    # "thesis", the thesis code's own conditions, the same for every seed (tasks that
    # define ``Task.thesis_conditions``). Unseen and validation conditions are always
    # independent draws.
    condition_sampling: str = static("random")
    # Fraction (0-1) of an S-step's last Adam steps whose parameters are averaged into the
    # fitted policy (Polyak-Ruppert; ``policy.train``). The thesis keeps the last step's: 0.
    # Static so that at 0 the Adam loop is built without the running mean (a change recompiles).
    policy_averaging: float = static(0.0)
    # Decay d of the policy the run deploys: the exponential moving average over iterations
    # of the S-steps' fitted parameters, a_k = d a_(k-1) + (1 - d) theta_k (a_1 = theta_1),
    # in ``GPSState.policy_average``. Evaluation, best/, evaluate.py and render.py roll out
    # the average; training never sees it (the C-step's KL term, the S-step's warm start
    # and the policy's linearisation use the last fit), so a run with it differs from one
    # without only in what is evaluated. The thesis deploys the last fit: 0. Static: at 0
    # the state carries no average (the checkpoint's tree is the thesis').
    policy_average_decay: float = static(0.0)
    # Size K of the policy the run deploys as an ensemble: the mean action of the S-steps'
    # last K fits, mu(o) = 1/K sum_k mu_k(o) (of the n < K fits so far in the first
    # iterations), kept in ``GPSState.policy_ensemble``. Unlike the moving average above,
    # it averages what the fits do, not their weights, which successive fits need not share
    # (docs/experiments.md). As the average, only evaluation, best/, evaluate.py and
    # render.py read it. The thesis deploys the last fit: 0 (1 is the same). Static: K
    # parameter sets in the state, K networks per evaluation step.
    policy_ensemble: int = static(0)
    # A pull of the S-step's fit toward the previous fit's actions on the same samples
    # (policy.proximal_targets: + p ||mu(o) - mu_prev(o)||^2 per sample, p this value times
    # the sample's mean precision): a trust region for the policy in action space, against
    # fits that move from one iteration to the next where the new targets leave them free.
    # Off at the first S-step (the initial network is no fit). Not in the thesis: 0. Static:
    # at 0 the S-step's program carries no second pass of the network.
    policy_prox: float = static(0.0)
    # Half-width of a uniform jitter of every sampling rollout's start, in the units of
    # ``GPSProblem.condition_jitter_scale`` (the task's; e.g. metres of the cylinder's
    # placement): each of the M samples of a condition starts from its own draw around the
    # condition, so the S-step sees the local controller from nearby starts too, not
    # from one point. Evaluation rollouts are never jittered. The thesis has none: 0.
    # Static so that at 0 the sampling keeps one start per condition (a change recompiles).
    condition_jitter: float = static(0.0)
    # Std of Gaussian noise added to the S-step's minibatch observations, in the units of
    # ``GPSProblem.policy_input_noise_scale`` (the task's; e.g. metres of the cylinder's
    # placement, 0 on the taxels): the policy is fitted to what the controllers did from a
    # neighbourhood of the observed input, not from one value of it, so it cannot lean on
    # an input's exact value between the training conditions (``policy.train``). The
    # thesis has none: 0. Static so that at 0 the Adam loop draws no noise.
    policy_input_noise: float = static(0.0)
    # Rollouts of the global policy per condition and iteration (its mean action plus noise
    # of its own covariance Sigma^pi, from starts drawn as the sampling rows', jittered alike),
    # added to the S-step's data with the local controllers' actions at the states the
    # policy visited as targets (DAgger-style: the policy is also taught where it drifts
    # to, not only where the controllers go). They feed neither the dynamics fit nor the
    # C-step, nor the policy's input z-score. The thesis samples the controllers only: 0. Static (the batch grows by N x this).
    policy_samples: int = static(0)
    # What the policy sees beyond the task's observation (gpsjax.iteration.policy_inputs; none of
    # them in the thesis, all off by default): the time step t / T; the last
    # ``policy_history`` observations of the task's ``Task.history_entries``; the same
    # entries of the first observation, o_0 (``policy_start_input``); the task's
    # ``Task.privileged_state`` entries of x (a diagnostic ceiling, not a tactile policy);
    # ``memory_states`` continuous memory values the policy reads and writes (Zhang et al.
    # 2016), whose writes cost 1/2 memory_cost ||m'||^2. Static: each changes o's (and the
    # memory x's and u's) shape.
    policy_time_input: bool = static(False)
    policy_history: int = static(0)
    policy_start_input: bool = static(False)
    policy_state_input: bool = static(False)
    memory_states: int = static(0)
    memory_cost: float = static(0.01)

    # --- traced: values that may change without recompiling ----------------------
    kl_step: float = 0.2  # epsilon per time step: target KL = kl_step * step_mult * T
    min_step_mult: float = 0.01
    max_step_mult: float = 10.0
    init_var: float = 1e-4  # initial controller covariance (facts §5: 1e-4 I)
    dynamics_prior_strength: float = 100.0  # facts §5 (thesis code); cbfinn: 1
    policy_prior_strength: float = 1.0
    # GMM size K = clip(floor(points / min points per cluster), 2, clusters) (facts §5).
    dynamics_min_points_per_cluster: float = 1000.0
    policy_min_points_per_cluster: float = 500.0
    regularization: float = 1e-6
    eta_init: float = 1.0
    eta_min: float = 1e-8
    eta_max: float = 1e16
    policy_lr: float = 1e-3
    # Decoupled (AdamW) weight decay in the S-step; the thesis has none (facts §5), cbfinn's
    # default is 0.005 (as an L2 term).
    policy_weight_decay: float = 0.0
    policy_init_var: float = 0.1
    nu_init: float = 0.01  # BADMM policy weight nu_0 (facts §5)
    lagrange_rate: float = 0.0  # BADMM dual rate alpha (facts §5: 0, lambda stays 0)
    policy_kl_target: float = 0.2  # per-step target for the nu_t update (facts §6)
    nu_increase: float = 1.05
    nu_decrease: float = 0.75
    nu_min: float = 1e-6
    # Extra weight on the local controllers' action entropy in the C-step, so its solution
    # keeps a covariance of at least about entropy_bonus * Q_uu^-1 when eta -> 0 (cbfinn's
    # max_ent_traj; the thesis has none: 0). BADMM's nu_t already plays this part.
    entropy_bonus: float = 0.0
    nu_max: float = 1e6

    def __post_init__(self):
        if isinstance(self.policy_hidden, list):
            # A list (run.json's config read back, a user's literal) is a static value unequal
            # to the same tuple: each jitted call would trace and compile its program again.
            object.__setattr__(self, "policy_hidden", tuple(self.policy_hidden))
        problems = []
        for name in ("T", "conditions", "samples", "dynamics_clusters", "dynamics_buffer",
                     "policy_clusters", "policy_buffer", "em_iterations", "eta_iterations",
                     "eta_candidates", "inner_iterations", "policy_steps", "policy_batch"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                problems.append(f"{name} must be a positive integer, got {value!r}")
        for name in ("policy_samples", "policy_history", "memory_states", "policy_ensemble"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                problems.append(f"{name} must be a non-negative integer, got {value!r}")
        for name in ("policy_time_input", "policy_start_input", "policy_state_input"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                problems.append(f"{name} must be true or false, got {getattr(self, name)!r}")
        hidden = self.policy_hidden
        if (not isinstance(hidden, tuple) or not hidden
                or any(not isinstance(h, int) or isinstance(h, bool) or h < 1 for h in hidden)):
            problems.append(f"policy_hidden must be one or more positive layer widths, got {hidden!r}")
        if isinstance(self.T, int) and 1 <= self.T < 2:  # T < 1 is said above already
            problems.append(f"T must be at least 2, got {self.T}")
        if self.algorithm not in ALGORITHMS:
            problems.append(f"algorithm must be one of {ALGORITHMS}, got {self.algorithm!r}")
        if self.obs_scale not in OBS_SCALES:
            problems.append(f"obs_scale must be one of {OBS_SCALES}, got {self.obs_scale!r}")
        if self.condition_sampling not in CONDITION_SAMPLINGS:
            problems.append(f"condition_sampling must be one of {CONDITION_SAMPLINGS}, got {self.condition_sampling!r}")
        if self.step_rule not in STEP_RULES:
            problems.append(f"step_rule must be one of {STEP_RULES}, got {self.step_rule!r}")
        for name, (low, strict, *high) in {**TRACED_RANGES, **STATIC_RANGES}.items():
            value = getattr(self, name)
            if not _is_concrete_number(value):
                continue
            if high and not (_in_range(value, low, strict) and value <= high[0]):
                problems.append(f"{name} must be a number in [{low:g}, {high[0]:g}], got {value!r}")
            elif not high and not _in_range(value, low, strict):
                problems.append(f"{name} must be a finite number {'>' if strict else '>='} {low:g}, got {value!r}")
        if _is_concrete_number(self.noise_smoothing_sigma) and not _in_range(self.noise_smoothing_sigma, 0, False):
            problems.append(f"noise_smoothing_sigma must be a finite number >= 0, got {self.noise_smoothing_sigma!r}")
        for low, high in (("min_step_mult", "max_step_mult"), ("eta_min", "eta_max"), ("nu_min", "nu_max")):
            a, b = getattr(self, low), getattr(self, high)
            if _is_concrete_number(a) and _is_concrete_number(b) and np.isfinite(a) and np.isfinite(b) and a > b:
                problems.append(f"{low} ({a!r}) must not exceed {high} ({b!r})")
        decay = self.policy_average_decay
        if _is_concrete_number(decay) and not (np.isfinite(decay) and 0 <= decay < 1):
            problems.append(f"policy_average_decay must be a number in [0, 1), got {decay!r}")
        if (_is_concrete_number(decay) and decay > 0 and isinstance(self.policy_samples, int)
                and self.policy_samples > 0):
            # The policy's own samples and the evaluation share one batch and one policy.
            problems.append("policy_average_decay and policy_samples cannot both be on: the policy's samples "
                            "would roll out the average, not the policy the S-step fits")
        ensemble = self.policy_ensemble
        if isinstance(ensemble, int) and ensemble > 1:
            if _is_concrete_number(decay) and decay > 0:
                problems.append("policy_ensemble and policy_average_decay cannot both be on: the run deploys "
                                "one policy")
            if isinstance(self.policy_samples, int) and self.policy_samples > 0:
                problems.append("policy_ensemble and policy_samples cannot both be on: the policy's samples "
                                "would roll out the ensemble, not the policy the S-step fits")
        if problems:
            raise ValueError("; ".join(problems))

    def replace(self, **changes) -> "GPSConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return {f.name: to_plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, values: dict) -> "GPSConfig":
        """A stored config (run.json). A field it lacks takes its default, except where the
        default changed after the field was added: a record without it predates the field,
        so the value that reproduces its run is the behaviour of then (``RECORDED_BEFORE``)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - names
        if unknown:
            raise ValueError(f"unknown config fields: {sorted(unknown)}")
        return cls(**{**RECORDED_BEFORE, **values})


# Fields whose default changed after they were added, with the value a run recorded
# without them ran: one eta per dual-search pass before eta_candidates (default 8 since).
RECORDED_BEFORE = {"eta_candidates": 1}

# Every traced field: (lower bound, strictly above it?[, inclusive upper bound]). All must also be finite: an inf
# or NaN here runs to the end with rc 0 and learns nothing (init_var=inf drops every
# policy sample, policy_lr=inf gives a NaN loss, a negative prior strength or
# regularisation fails every fit), so it is refused where the config is built.
TRACED_RANGES = {
    "kl_step": (0, True), "min_step_mult": (0, True), "max_step_mult": (0, True),
    "init_var": (0, True), "dynamics_prior_strength": (0, False), "policy_prior_strength": (0, False),
    "dynamics_min_points_per_cluster": (0, True), "policy_min_points_per_cluster": (0, True),
    "regularization": (0, False), "eta_init": (0, True), "eta_min": (0, True), "eta_max": (0, True),
    "policy_lr": (0, True), "policy_weight_decay": (0, False), "policy_init_var": (0, True),
    "nu_init": (0, True), "lagrange_rate": (0, False),
    "policy_kl_target": (0, True), "nu_increase": (1, False), "nu_decrease": (0, True),
    "nu_min": (0, True), "nu_max": (0, True), "entropy_bonus": (0, False),
}
# Static numeric fields with a range: (lower, strictly above?, inclusive upper).
STATIC_RANGES = {"policy_averaging": (0, False, 1), "condition_jitter": (0, False), "policy_prox": (0, False),
                 "policy_input_noise": (0, False), "memory_cost": (0, False)}


def _is_concrete_number(value) -> bool:
    """A plain Python or NumPy scalar: what a config is built from (task defaults, --set,
    run.json). Not an array: the pytree is rebuilt with tracers inside jit, with JAX
    arrays after a restore and with whatever a tree.map over a state returns, and those
    values were checked when the config was first built."""
    if isinstance(value, (bool, np.bool_)):
        return False
    return isinstance(value, (int, float, np.integer, np.floating))


def _in_range(value, low, strict: bool) -> bool:
    value = float(value)
    return bool(np.isfinite(value) and (value > low if strict else value >= low))


def to_plain(value):
    """A JSON-ready copy: tuples become lists, 0-d arrays Python scalars, arrays lists."""
    if isinstance(value, tuple):
        return list(value)
    if value is None or isinstance(value, (str, bool, int, float)):
        return value
    array = np.asarray(value)
    return array.item() if array.ndim == 0 else array.tolist()
