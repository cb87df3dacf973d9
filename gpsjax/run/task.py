"""The task protocol: what a user defines to run GPS on their own robot.

A task bundles a system (``gpsjax.core.env.Environment``), a cost l(x, u), how initial
conditions are drawn, and the metrics a person reads (e.g. final joint error in degrees).
Tasks are handed to the library (``gpsjax.run.experiment.build_run(directory, task, ...)``),
never looked up by it: the named tasks of this project live in ``tasks/`` (``tasks.get``),
and a user's own task is just another ``Task``.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
from typing import Callable, Mapping, Optional, Union

import numpy as np

from gpsjax.iteration.config import CONDITION_SAMPLINGS
from gpsjax.core.cost import CostFn
from gpsjax.core.env import Environment


@dataclasses.dataclass(frozen=True)
class RenderView:
    """How scripts/render.py draws a task's rollouts: a view beside the task, which
    training never reads.

    scene: the MJCF file drawn (its qpos the task's); target(mj_model, qpos [nq]) ->
    (ghost qpos [nq], body names or None): the goal, drawn as a transparent ghost over each
    frame (qpos is the frame's, so an object task can keep the hand where it is and move
    only the object to its target; the names pick the bodies whose geoms make the ghost,
    None: every body); taxels: whether the taxel readings are drawn on the fingertips by
    default (tasks whose policy feels them; render.py's --taxels)."""

    scene: Union[str, os.PathLike]
    target: Optional[Callable] = None
    taxels: bool = False


@dataclasses.dataclass(frozen=True)
class Task:
    """name: what run.json records and ``--task`` names (a module of tasks/ is found by it:
    its file name with ``_`` read as ``-``); make_env() -> Environment (built once per process);
    cost: l(x [dX], u [dU]) -> []; sample_conditions(rng, n) -> [n, dC] condition
    parameters (training and unseen test conditions come from the same distribution with
    different seeds, unless ``sample_unseen_conditions`` is given); metrics(X [B, T, dX],
    U [B, T, dU]) -> {name: [B]} per-rollout numbers; headline: the metric the progress bar and summary table lead with;
    defaults: GPSConfig fields and ``iterations`` that reproduce the thesis setting;
    algorithm_defaults: {algorithm: fields} applied over ``defaults`` for that algorithm;
    start_defaults: {start: fields} applied over both for that start ("zero", a name of
    ``starts``, or "task": the task's own initial controllers; a task without them starts
    from zero gains by default and so takes the "zero" entry), e.g. an exploration noise
    that suits it;
    initial_controllers(config, env, conditions) -> controllers [N, ...] or None for the
    zero-gain start; starts: further named initial controllers of that signature, chosen
    with ``build_run(start=name)`` / ``train.py --start NAME``; render: how scripts/render.py
    draws the task's rollouts (a ``RenderView``; None: it has no scene); cpu_compile_seconds:
    the measured compile of one GPS iteration on a 2-core CPU, for train.py's notice;
    plot_metrics: further metric names the learning-curve plot draws one panel each for;
    thesis_conditions(n) -> [n, dC]: the thesis code's own training conditions (its fixed
    random streams), for ``condition_sampling="thesis"``; None where they are not known;
    condition_jitter_scale: [dC] the unit of ``GPSConfig.condition_jitter`` per condition
    value (0: never jittered), or None where the task allows no jitter;
    policy_input_noise_scale: [dO] the unit of ``GPSConfig.policy_input_noise`` per
    observation entry (0: never noised), or None where the task allows no input noise;
    history_entries: (start, stop) of o kept by ``GPSConfig.policy_history`` (None: all);
    privileged_state: indices of x given to the policy by ``GPSConfig.policy_state_input``
    (None: the task defines none; gpsjax.iteration.policy_inputs);
    sample_unseen_conditions(rng, n) -> [n, dC]: the distribution of the unseen, validation
    and fresh conditions where it differs from the training one (None: ``sample_conditions``),
    e.g. the thesis' narrower range for the cylinder's policy."""

    name: str
    description: str
    make_env: Callable[[], Environment]
    cost: CostFn
    sample_conditions: Callable[[np.random.Generator, int], np.ndarray]
    metrics: Callable[[np.ndarray, np.ndarray], dict]
    headline: str
    defaults: dict
    # Further defaults per algorithm, over ``defaults`` when that algorithm runs (e.g. the
    # MDGPS settings a task needs); explicit overrides still win.
    algorithm_defaults: Mapping[str, dict] = dataclasses.field(default_factory=dict)
    # Further defaults per start (a zero-gain start explores with more noise than a PD
    # law); explicit overrides still win.
    start_defaults: Mapping[str, dict] = dataclasses.field(default_factory=dict)
    initial_controllers: Optional[Callable] = None
    starts: Mapping[str, Callable] = dataclasses.field(default_factory=dict)
    render: Optional[RenderView] = None
    cpu_compile_seconds: Optional[float] = None
    # Metrics drawn in panels of their own after the headline's (learning_curve.png).
    plot_metrics: tuple = ()
    thesis_conditions: Optional[Callable[[int], np.ndarray]] = None
    condition_jitter_scale: Optional[tuple] = None
    policy_input_noise_scale: Optional[tuple] = None
    # (start, stop) of the observation that ``GPSConfig.policy_history`` keeps (None: all of it).
    history_entries: Optional[tuple] = None
    # Entries of x that ``GPSConfig.policy_state_input`` hands the policy (None: not defined).
    privileged_state: Optional[tuple] = None
    # Where unseen, validation and fresh conditions come from, if not sample_conditions.
    sample_unseen_conditions: Optional[Callable[[np.random.Generator, int], np.ndarray]] = None

    def training_conditions(self, seed: int, n: int, sampling: str = "random") -> np.ndarray:
        """[n, dC]. ``sampling`` "random": n independent draws (the thesis); "stratified":
        a Latin hypercube of the same distribution, drawn from the same seed stream (other
        values than the random draws; ``StratifiedDraws``), so that n = 4 training
        conditions cannot all fall in one corner of the range an unseen condition comes from;
        "thesis": the thesis code's own n conditions, whatever the seed (``thesis_conditions``)."""
        if sampling == "thesis":
            if self.thesis_conditions is None:
                raise ValueError(f"condition sampling 'thesis' is not defined for task {self.name!r} "
                                 f"(its thesis conditions are not known)")
            return np.asarray(self.thesis_conditions(n), np.float32)
        rng = np.random.default_rng([seed, 0])
        if sampling == "random":
            return self.sample_conditions(rng, n)
        if sampling == "stratified":
            return self.sample_conditions(StratifiedDraws(rng, n), n)
        raise ValueError(f"condition sampling must be one of {CONDITION_SAMPLINGS}, got {sampling!r}")

    def test_conditions(self, seed: int, n: int) -> np.ndarray:
        # A different stream from training: "unseen" conditions are never trained on.
        return self._unseen(np.random.default_rng([seed, 1]), n)

    def validation_conditions(self, seed: int, n: int) -> np.ndarray:
        # A third stream: for choosing the best iteration without looking at the test set.
        return self._unseen(np.random.default_rng([seed, 3]), n)

    def fresh_conditions(self, seed: int, n: int) -> np.ndarray:
        # A fourth stream, for evaluate.py and render.py after training: with any seed,
        # never a run's training, test or validation conditions.
        return self._unseen(np.random.default_rng([seed, 2]), n)

    def _unseen(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return (self.sample_unseen_conditions or self.sample_conditions)(rng, n)


_NORMAL = statistics.NormalDist()


class StratifiedDraws:
    """Stands in for the ``np.random.Generator`` a task's ``sample_conditions(rng, n)``
    draws from, and makes each of its draws of n values a Latin hypercube sample: every
    column of a draw [n, ...] holds exactly one value in each of the n equally likely
    strata of its distribution (a uniform's n equal intervals, a normal's n quantile bins),
    the strata matched across columns by independent random permutations, each value
    uniform within its stratum. Every single value keeps the task's distribution; what
    changes is that n values of a column cannot bunch: of 4 independent uniform draws the
    span max - min is 60 % of the range on average and can be far less (the cuboid's seed-1
    training rolls spanned 26 % of theirs, and the boxes it dropped lay outside that span),
    while stratified it is at least 50 % and 75 % on average.

    Only ``uniform``, ``standard_normal`` and ``normal`` are provided, each with a size whose
    leading dimension is n; a sampler that draws anything else is refused by name rather
    than silently left unstratified."""

    def __init__(self, rng: np.random.Generator, n: int):
        self._rng, self._n = rng, n

    def _probabilities(self, size) -> np.ndarray:
        """[*size] values in (0, 1), a Latin hypercube along the leading axis."""
        shape = () if size is None else (size,) if np.isscalar(size) else tuple(size)
        if not shape or shape[0] != self._n:
            raise ValueError(f"stratified condition sampling needs draws of {self._n} values "
                             f"along the first axis, got size {size!r}")
        columns = int(np.prod(shape[1:], dtype=int))
        strata = np.stack([self._rng.permutation(self._n) for _ in range(columns)], axis=-1)
        within = self._rng.random((self._n, columns))
        return ((strata + within) / self._n).reshape(shape)

    def uniform(self, low=0.0, high=1.0, size=None):
        return np.asarray(low) + (np.asarray(high) - np.asarray(low)) * self._probabilities(size)

    def standard_normal(self, size=None):
        # (0, 1) open: random() may return 0, which inv_cdf refuses; nudge it in by a hair.
        p = np.clip(self._probabilities(size), 1e-12, 1 - 1e-12)
        return np.vectorize(_NORMAL.inv_cdf, otypes=[float])(p)

    def normal(self, loc=0.0, scale=1.0, size=None):
        return np.asarray(loc) + np.asarray(scale) * self.standard_normal(size)

    def __getattr__(self, name):
        raise AttributeError(f"stratified condition sampling supports uniform, standard_normal and "
                             f"normal draws; this task's sample_conditions uses rng.{name}")
