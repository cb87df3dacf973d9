"""The impure shell around ``gps_iteration``: building and loading runs, and the loop
that trains them, writing each iteration's files.

Its jobs are split over modules, each name imported from where it is defined:
  gpsjax.run.run_config  the task, config and start of a run (override parsing, task
                     resolution), Run (a run in memory) and RunError
  gpsjax.run.run_files   the run directory and its files (run.json, metrics.jsonl,
                     checkpoints/, best/), resume and its repairs; its docstring lists
                     what a run directory holds
  gpsjax.run.report      problem counters, the learning-curve plot, the summary table
This module keeps ``build_run``, ``load_run``, ``iterate`` (the loop) with
``record_iteration`` and ``evaluation_summary``, and the compile cache.
The scripts in scripts/ are thin command lines over these functions.

Tasks are handed in (``build_run(directory, task, ...)`` takes a ``gpsjax.run.task.Task``):
this module never looks one up by name. run.json keeps the task's name, so ``load_run``
and ``resume_settings`` take the task back from their caller, as a ``Task`` or as a
resolver name -> Task (the scripts pass ``tasks.get``, which finds a task by its module's
file name).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from typing import Callable, Iterable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax.core import rollout as rollout_lib
from gpsjax.run import checkpoint
from gpsjax.iteration import gps
from gpsjax.iteration.config import to_plain
from gpsjax.iteration.state import SETTLE, GPSProblem, GPSState, SCALED_OPTIONS
from gpsjax.iteration.gps import evaluate, gps_iteration, gps_iteration_evaluating, init_gps_state, place_state
from gpsjax.run.report import plot_learning_curve
from gpsjax.run.run_config import (Run, RunError, TaskSource, check_task, make_config, resolve_start,
                                   resolve_task, start_choices)
from gpsjax.run.run_files import (BEST, BEST_RECORD, CHECKPOINTS, METRICS, RUN_RECORD, read_best, read_run_record,
                                  save_best, validation_score, warn)
from gpsjax.run.task import Task


DEFAULT_COMPILE_CACHE = os.path.join(os.path.expanduser("~"), ".cache", "gpsjax", "xla")


def enable_compile_cache(directory: Optional[str] = None) -> Optional[str]:
    """Turns on JAX's persistent compilation cache in ``directory`` (None: the
    GPSJAX_COMPILE_CACHE variable, else ~/.cache/gpsjax/xla; "" leaves it off). The first
    iteration's compile dominates a short run; a rerun with the same shapes reads it back."""
    default = directory is None and "GPSJAX_COMPILE_CACHE" not in os.environ
    if directory is None:
        directory = os.environ.get("GPSJAX_COMPILE_CACHE", DEFAULT_COMPILE_CACHE)
    if not directory:
        return None
    try:
        return _checked_cache(directory)
    except RunError as error:
        if not default:
            raise
        # Nobody asked for this place: a read-only home costs the cache, not the run.
        warn(f"{error}; running without it")
        return None


def _checked_cache(directory: str) -> str:
    # Checked here, not when the first program is stored: JAX would then raise deep inside
    # the first compile, or skip storing it while the run reports it stored.
    if os.path.exists(directory) and not os.path.isdir(directory):
        raise RunError(f"compile cache {directory} is not a directory; pass --compile-cache DIR, or '' to "
                       f"turn the cache off")
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError as error:
        raise RunError(f"cannot create the compile cache {directory}: {error.strerror or error}; pass "
                       f"--compile-cache DIR, or '' to turn the cache off") from None
    if not os.access(directory, os.W_OK | os.X_OK):
        raise RunError(f"compile cache {directory} is not writable; pass --compile-cache DIR, or '' to turn "
                       f"the cache off")
    jax.config.update("jax_compilation_cache_dir", directory)
    return directory


def make_trace_cache(compile_cache: Optional[str], sources=()):
    """The cache of traced programs beside the compile cache (``<compile_cache>/traced``),
    for ``iterate``'s ``trace_cache``; None where the compile cache is off or jax.export
    cannot serialise here. Its key covers gpsjax, the task's package and the folders in
    ``sources`` (the scenes' folder: train.py passes it; gpsjax.run.trace_cache says what
    exactly)."""
    from gpsjax.run import trace_cache

    if not compile_cache or not trace_cache.available():
        return None
    return trace_cache.TraceCache(os.path.join(compile_cache, "traced"), sources=sources)


class CompileCacheCounter:
    """Counts the persistent compile cache's hits and misses from JAX's monitoring events
    (every program compiled while the cache is on asks it first), so a run can say
    whether its first iteration compiled or read its programs back.

        with CompileCacheCounter() as counter:
            ...  # first iteration
        counter.hits, counter.misses, counter.seconds_saved
    """

    def __init__(self):
        self.hits = self.misses = 0
        self.seconds_saved = 0.0

    def _event(self, event: str, **kwargs) -> None:
        if event == "/jax/compilation_cache/cache_hits":
            self.hits += 1
        elif event == "/jax/compilation_cache/cache_misses":
            self.misses += 1

    def _duration(self, event: str, duration_secs: float, **kwargs) -> None:
        if event == "/jax/compilation_cache/compile_time_saved_sec":
            self.seconds_saved += duration_secs

    def start(self) -> "CompileCacheCounter":
        jax.monitoring.register_event_listener(self._event)
        jax.monitoring.register_event_duration_secs_listener(self._duration)
        return self

    def stop(self) -> None:
        jax.monitoring.unregister_event_listener(self._event)
        jax.monitoring.unregister_event_duration_listener(self._duration)

    def __enter__(self) -> "CompileCacheCounter":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def describe(self, directory: Optional[str]) -> str:
        """One phrase for the progress line: what the cache did."""
        programs = lambda n: f"{n} program{'' if n == 1 else 's'}"
        if not directory:
            return "compile cache off"
        if self.hits and not self.misses:
            return (f"{programs(self.hits)} read from the compile cache, "
                    f"{max(self.seconds_saved, 0.0):.0f} s of compiling "
                    f"saved")
        if self.hits:
            return f"{programs(self.hits)} read from the compile cache, {programs(self.misses)} compiled and stored"
        return f"{programs(self.misses)} compiled and stored in the compile cache {directory}"


_ENVIRONMENTS: dict = {}


def environment(task):
    """The task's Environment, built once per process (per ``task.make_env``): its
    functions are static parts of the compiled program, so a rebuilt (equal but new)
    closure would compile it again."""
    if task.make_env not in _ENVIRONMENTS:
        _ENVIRONMENTS[task.make_env] = task.make_env()
    return _ENVIRONMENTS[task.make_env]


_AUGMENTED: dict = {}


def augmented_environment(task, inputs):
    """(Environment, cost) of ``task`` with the policy inputs ``inputs`` (a
    ``gpsjax.iteration.policy_inputs.PolicyInputs``), built once per process for the same reason as
    ``environment``; the task's own pair where no input option is on."""
    from gpsjax.iteration import policy_inputs

    key = (task.make_env, task.cost, inputs)
    if key not in _AUGMENTED:
        _AUGMENTED[key] = policy_inputs.augment(environment(task), task.cost, inputs)
    return _AUGMENTED[key]


def batch_bytes(config, env, evaluated: int) -> int:
    """A lower bound on the memory an iteration holds at once: the float32 trajectories
    [.., T, dX + dU + dO] of the larger of its two rollout batches, the N x M samples or
    the evaluation's (local and policy on the N training conditions, the policy on
    ``evaluated`` more; where the run deploys a moving average or an ensemble of its fits,
    the last fit on those N + ``evaluated`` too). The default loop simulates both as one
    batch, which holds their sum; the two-program loop (``one_rollout=False``) one after the
    other. The simulator's own state per rollout, the dynamics fit and the S-step come on top."""
    per_rollout = 4 * (env.dX + env.dU + env.dO) * config.T
    return per_rollout * max(config.conditions * config.samples, evaluation_rollouts(config, evaluated))


def evaluation_rollouts(config, evaluated: int) -> int:
    """The evaluation's rollouts: 2N + ``evaluated``, and N + ``evaluated`` more of the last
    fit where the run deploys a moving average or an ensemble of its fits."""
    rollouts = 2 * config.conditions + evaluated
    if getattr(config, "policy_average_decay", 0) > 0 or getattr(config, "policy_ensemble", 0) > 1:
        rollouts += config.conditions + evaluated
    return rollouts


def device_memory_bytes() -> Optional[int]:
    """What the default device can hold: an accelerator's allocator limit, the machine's
    physical memory for the CPU; None where neither is known."""
    device = jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        return stats.get("bytes_limit")
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(config, env, evaluated: int, available: Optional[int] = None,
                 advice: str = "use fewer --conditions, --samples or --test-conditions, or a shorter --horizon") -> None:
    """RunError, before anything is sampled or compiled, where even ``batch_bytes``'s lower
    bound exceeds the device's memory (``available``: ``device_memory_bytes()``): such a
    batch would end minutes later in an out-of-memory error, or compile for as long.
    ``advice`` ends the message: what the caller's user can change."""
    available = device_memory_bytes() if available is None else available
    needed = batch_bytes(config, env, evaluated)
    if available and needed > available:
        gib = lambda n: f"{n / 2 ** 30:,.1f} GiB"
        raise RunError(f"this batch needs more than {gib(needed)} ({config.conditions} conditions x "
                       f"{config.samples} samples, or {evaluation_rollouts(config, evaluated)} evaluation rollouts, "
                       f"of T = {config.T}), the {jax.devices()[0].platform} has {gib(available)}; {advice}")


def _check_task_outputs(task: Task, env, config, drawn: dict) -> None:
    """RunError naming the task's function where what it returned cannot work: a draw of
    conditions of another count or width than asked ({what: (conditions, n)}), or metrics
    without the headline or not one number per rollout (found at the first evaluation's
    report otherwise, minutes later, as a KeyError)."""
    width = np.shape(drawn["training"][0])[1:]
    for what, (conditions, n) in drawn.items():
        shape = np.shape(conditions)
        if len(shape) != 2 or shape[0] != n or shape[1:] != width:
            sampler = "sample_conditions" if what == "training" or task.sample_unseen_conditions is None \
                else "sample_unseen_conditions"
            raise RunError(f"task {task.name!r}: {sampler}(rng, {n}) returned {what} conditions of shape {shape}, "
                           f"not [{n}, dC]" + (f" with the training ones' dC = {width[0]}"
                                               if what != "training" and width else ""))
    with np.errstate(all="ignore"):  # the numbers of zero states mean nothing; their shapes do
        metrics = task.metrics(np.zeros((2, config.T, env.dX), np.float32), np.zeros((2, config.T, env.dU), np.float32))
    if not isinstance(metrics, dict) or task.headline not in metrics:
        raise RunError(f"task {task.name!r}: metrics(X, U) returned no {task.headline!r} (its headline): "
                       f"{sorted(metrics) if isinstance(metrics, dict) else type(metrics).__name__}"[:300])
    wrong = [name for name, value in metrics.items() if np.shape(value) != (2,)]
    if wrong:
        raise RunError(f"task {task.name!r}: metrics(X [B, T, dX], U) must give one number per rollout ([B]); "
                       f"{wrong[0]!r} has shape {np.shape(metrics[wrong[0]])} for B = 2")


def build_run(directory: str, task: Task, seed: int, overrides: dict, test_conditions: int,
              validation_conditions: int = 0, start: str = "task") -> Run:
    """A run of ``task`` (a ``gpsjax.run.task.Task``: one of tasks/ via ``tasks.get``, or your
    own) in memory: config from the task's defaults and ``overrides``, conditions drawn
    with ``seed``, the initial GPS state. Nothing is written (prepare_directory does)."""
    task = check_task(task, "build_run")
    if start not in start_choices(task):
        raise RunError(f"unknown start {start!r} for task {task.name}; choose one of "
                       f"{', '.join(start_choices(task))}")
    config, iterations = make_config(task, overrides, start)
    if not callable(task.make_env):
        raise RunError(f"task {task.name!r}: make_env must be a function returning the Environment "
                       f"(make_env=lambda: env), got {type(task.make_env).__name__}")
    if test_conditions < 1:
        raise RunError(f"test conditions must be positive, got {test_conditions}")
    if validation_conditions < 0:
        raise RunError(f"validation conditions must be non-negative, got {validation_conditions}")
    from gpsjax.iteration import policy_inputs

    try:
        inputs = policy_inputs.from_config(config, task.history_entries, task.privileged_state)
        task_env = environment(task)
        env, cost = augmented_environment(task, inputs)
    except ValueError as error:
        raise RunError(f"task {task.name!r}: {error}") from None
    check_memory(config, env, test_conditions + validation_conditions)
    # The memory check first: a batch no machine holds is refused before it is sampled.
    conditions = jnp.asarray(task.training_conditions(seed, config.conditions, config.condition_sampling))
    tests = task.test_conditions(seed, test_conditions)
    validation = task.validation_conditions(seed, validation_conditions)
    _check_task_outputs(task, env, config, {"training": (conditions, config.conditions),
                                                 "unseen": (tests, test_conditions),
                                                 "validation": (validation, validation_conditions)})
    # An option at 0 gives the problem no scale, so the problem (and so the program) stays
    # as without the option.
    scales = {}
    for option in SCALED_OPTIONS:
        if getattr(config, option) > 0:
            if getattr(task, option + "_scale") is None:
                raise RunError(f"{option} is not defined for task {task.name!r} "
                               f"(it gives no {option}_scale)")
            scales[option + "_scale"] = jnp.asarray(getattr(task, option + "_scale"), conditions.dtype)
    if "policy_input_noise_scale" in scales:
        scales["policy_input_noise_scale"] = policy_inputs.pad_observation_scale(
            scales["policy_input_noise_scale"], task_env, env)
    problem = GPSProblem(env=env, conditions=conditions, cost_fn=cost, **scales)
    controllers = None  # init_gps_state's default is the zero start
    built = resolve_start(task, start)
    # A task's own start is a law on its own state; with memory states it writes none.
    if built == "task":
        controllers = task.initial_controllers(config, task_env, conditions)
    elif built in task.starts:
        controllers = task.starts[built](config, task_env, conditions)
    if controllers is not None:
        controllers = policy_inputs.pad_controllers(controllers, inputs.memory, config.init_var)
    state = init_gps_state(problem, config, jax.random.PRNGKey(seed), controllers)
    return Run(directory, task, config, iterations, seed, tests, problem, state, validation, start)


def rollout_metrics(task, samples) -> dict:
    """The task's metrics of each noise-free rollout, {name: [P]} as numpy arrays
    (samples: [P, 1, T, ...], one rollout per condition, on the device or the host)."""
    samples = jax.device_get(samples)
    metrics = task.metrics(np.asarray(samples.X[:, 0]), np.asarray(samples.U[:, 0]))
    return {name: np.asarray(values) for name, values in metrics.items()}


def evaluation_summary(task, evaluation: dict, num_validation: int = 0) -> dict:
    """Per-iteration numbers of section 5: cost and the task metrics of the local
    controllers and of the global policy on seen (training) and unseen conditions; where
    the run keeps a moving average of its policy, the same of the S-step's last fit
    (``last_fit_*``: the deployed policy is the average).

    With ``num_validation`` > 0 the last that many rows of ``evaluation['policy_test']``
    (and ``['last_fit_test']``) are validation conditions, summarised apart as
    ``policy_validation_*`` (``last_fit_validation_*``)."""
    evaluation = dict(evaluation)
    names = ["local"]
    for prefix in ("policy", "last_fit"):
        if f"{prefix}_test" not in evaluation:
            continue
        names += [f"{prefix}_train", f"{prefix}_test"]
        if num_validation:
            tests, costs = evaluation[f"{prefix}_test"], evaluation[f"{prefix}_test_cost"]
            split = costs.shape[0] - num_validation
            evaluation[f"{prefix}_test"] = jax.tree.map(lambda a: a[:split], tests)
            evaluation[f"{prefix}_test_cost"] = costs[:split]
            evaluation[f"{prefix}_validation"] = jax.tree.map(lambda a: a[split:], tests)
            evaluation[f"{prefix}_validation_cost"] = costs[split:]
            names.append(f"{prefix}_validation")
    summary = {}
    for name in names:
        samples = jax.device_get(evaluation[name])
        costs = np.asarray(evaluation[f"{name}_cost"])
        summary[f"{name}_cost"] = float(np.mean(costs))
        summary[f"{name}_invalid"] = int(np.sum(~np.asarray(samples.valid)))
        for metric, values in rollout_metrics(task, samples).items():
            summary[f"{name}_{metric}"] = float(np.mean(values))
    return summary


class TrainingPrograms(NamedTuple):
    """The loop's three compiled programs (the same signatures as gpsjax.iteration.gps')."""
    iteration: Callable  # gps_iteration
    evaluate: Callable  # evaluate
    iteration_evaluating: Callable  # gps_iteration_evaluating


def training_programs(trace_cache=None) -> TrainingPrograms:
    """The loop's three compiled programs, through ``trace_cache`` (a
    gpsjax.run.trace_cache.TraceCache) when one is given, so a warm start reads their
    traced form back."""
    if trace_cache is None:
        return TrainingPrograms(gps_iteration, evaluate, gps_iteration_evaluating)
    return TrainingPrograms(trace_cache.wrap("gps_iteration", gps._gps_iteration),
                            trace_cache.wrap("evaluate", gps._evaluate),
                            trace_cache.wrap("gps_iteration_evaluating", gps._gps_iteration_evaluating))


def iterate(run: Run, start: int, one_rollout: bool = True, overlap: Optional[bool] = None,
            trace_cache=None, keep_checkpoints: Optional[int] = None, settle_once: bool = True) -> Iterable[dict]:
    """Runs iterations start..iterations-1, saving after each; yields each metrics row.

    On an accelerator the next iteration is dispatched (JAX runs it asynchronously) before
    this one's checkpoint, metrics line and plot are written, so the file work overlaps
    the device's; on CPU it is dispatched after them.
    ``seconds`` in a row is the wall-clock time between consecutive rows.

    ``one_rollout`` (default): one program per iteration (``gps_iteration_evaluating``), whose
    samples and the evaluation of the state it starts from are one MJX batch, so a
    state's evaluation arrives with the next iteration: row k is written once iteration
    k + 1 is done, and the run ends with one iteration computed only for the evaluation
    of its last state. Same files and resume; numbers equal to the two-program loop's up
    to float rounding. ``overlap``: dispatch ahead of the file work (default: off the CPU).
    ``keep_checkpoints``: how many of the newest checkpoints stay (default None: every
    iteration's; best/ is a copy of its own and stays either way).
    ``settle_once`` (default): the training and evaluation conditions' initial states
    (``env.reset``: the contact tasks' settle) are simulated once, before the first
    iteration, in a program of their own, and every rollout starts from them
    (``gpsjax.core.rollout.Starts``); off, every rollout program resets its conditions
    itself, as before. Numbers equal up to float rounding either way.
    ``trace_cache``: a gpsjax.run.trace_cache.TraceCache for the programs (default none: each
    start traces them; a program read back is the program traced, so its numbers equal
    a traced one's up to how XLA compiles it: identical in every run measured)."""
    if overlap is None:
        # On CPU nothing is dispatched ahead: there a program in flight beside another one can
        # wedge jaxlib's thread pool inside LAPACK (MJX factors its mass matrix with it; see
        # gpsjax/core/linalg.py), and the overlap saves ~1 s of an iteration that takes minutes.
        overlap = jax.default_backend() != "cpu"
    base_key = jax.random.PRNGKey(run.seed)
    num_validation = int(run.validation_conditions.shape[0])
    # A finished run (resumed at its last iteration) has nothing to settle for.
    problem, tests = loop_inputs(run, settle_once and start < run.iterations, trace_cache)
    # The score of what best/ holds, from its own record (prepare_directory made it agree
    # with best/ and the metrics on resume).
    record = read_best(run.directory) if start > 0 else None
    best = record["score"] if record is not None else np.inf

    iteration_program, evaluate_program, evaluating_program = training_programs(trace_cache)
    # Each call does iteration i from its state: (state after it, its metrics, an evaluation).
    # The key depends only on (seed, iteration), so a resumed run draws what an
    # uninterrupted one would have drawn.
    if one_rollout:
        def call(state, i):
            # The evaluation it brings is of the state it starts from.
            return evaluating_program(problem, state, jax.random.fold_in(base_key, i), tests)
        lead = 1  # row i's evaluation, of the state after iteration i, comes with call i + 1
    else:
        def call(state, i):
            state, metrics = iteration_program(problem, state, jax.random.fold_in(base_key, i))
            return state, metrics, evaluate_program(problem, state, tests)
        lead = 0  # row i's evaluation comes with call i

    calls = {}

    def dispatch(i, state):
        # One-rollout runs end with one call more than there are iterations, computed only
        # for the evaluation of the last state.
        if i not in calls and i < run.iterations + lead:
            calls[i] = call(state, i)

    began = time.perf_counter()
    if start < run.iterations:
        dispatch(start, run.state)
    for iteration in range(start, run.iterations):
        state, metrics, evaluation = calls.pop(iteration)
        if lead:
            # Its own evaluation was of the state before it: this row's comes with the next call.
            dispatch(iteration + 1, state)
            evaluation = calls[iteration + 1][2]
        row = _metrics_row(run, iteration, metrics, evaluation, num_validation)
        if overlap:
            # Dispatched ahead of this row's file work, which then overlaps the device's.
            dispatch(iteration + 1 + lead, calls[iteration + 1][0] if lead else state)
        now = time.perf_counter()
        row["seconds"] = now - began
        began = now
        with interrupts_deferred():
            best = record_iteration(run, iteration, state, row, best, keep_checkpoints)
        if not overlap:
            dispatch(iteration + 1, state)
        yield row


def loop_inputs(run: Run, settle_once: bool = True, trace_cache=None):
    """(problem, evaluation batch) as ``iterate`` hands them to its programs: the batch is
    ``evaluation_conditions``; with ``settle_once`` both are ``settled``. Whatever runs a
    run's programs outside the loop (plot_touch, bench_gps) passes these, so it reuses the
    program training compiled."""
    tests = jnp.asarray(evaluation_conditions(run))
    return settled(run.problem, tests, trace_cache) if settle_once else (run.problem, tests)


def settled(problem: GPSProblem, tests, trace_cache=None):
    """(problem with its training conditions' initial states, ``Starts`` of the test
    conditions [P, dC]): each condition's reset (a contact task's settle) simulated once,
    both sets in one batch of one program of its own (through ``trace_cache`` when
    given), for rollouts that then start from the states (``iterate``'s ``settle_once``)."""
    settle_program = SETTLE if trace_cache is None else trace_cache.wrap("settle", rollout_lib.settle)
    # Both sets in one batch: one program to compile (a contact settle's compile is tens of
    # seconds on a CPU), not one per set's shape.
    N = problem.conditions.shape[0]
    tests = jnp.asarray(tests, problem.conditions.dtype)
    every = settle_program(problem.env, jnp.concatenate([problem.conditions, tests]))
    _warn_unsettled(every.states, N)
    rows = lambda part: jax.tree.map(lambda a: a[part], every.states)
    return (problem.replace(initial_states=rows(slice(0, N))),
            rollout_lib.Starts(conditions=tests, states=rows(slice(N, None))))


def unsettled_rows(states) -> np.ndarray:
    """[R] bool: the rows of settled states (leaves [R, ...]) with a non-finite float."""
    leaves = jax.tree.leaves(states)
    bad = np.zeros(np.shape(leaves[0])[0], bool)
    for leaf in leaves:
        if jnp.issubdtype(leaf.dtype, jnp.inexact):
            bad |= ~np.isfinite(np.asarray(leaf)).reshape(bad.shape[0], -1).all(axis=1)
    return bad


def _warn_unsettled(states, num_training: int) -> None:
    """A warning where a condition's settle diverged: every rollout from it then counts as
    diverged in every iteration (the metrics' invalid counts), so the user hears it once
    here rather than reading the same count in every row."""
    bad = unsettled_rows(states)
    if bad.any():
        warn(f"the settle diverged (a non-finite state) for {int(bad[:num_training].sum())} of {num_training} "
             f"training and {int(bad[num_training:].sum())} of {bad.shape[0] - num_training} evaluation "
             f"conditions; their rollouts count as diverged in every iteration")


def evaluation_conditions(run: Run) -> np.ndarray:
    """[P + V, dC]: the batch a run's ``evaluate`` takes, its unseen test conditions then
    its validation ones (validation rows ride in the unseen-test batch: one rollout call
    either way); ``loop_inputs`` gives it as the training loop passes it."""
    if run.validation_conditions.shape[0] == 0:
        return np.asarray(run.test_conditions)
    return np.concatenate([run.test_conditions, run.validation_conditions])


def _metrics_row(run: Run, iteration: int, metrics: dict, evaluation: dict, num_validation: int) -> dict:
    """An iteration's metrics row (without ``seconds``), once its device work is done."""
    wait_interruptibly((metrics, evaluation))
    row = {"iteration": iteration}
    row.update({k: to_plain(v) for k, v in jax.device_get(metrics).items() if k != "iteration"})
    row.update(evaluation_summary(run.task, evaluation, num_validation))
    return row


def record_iteration(run: Run, iteration: int, state: GPSState, row: dict, best: float,
                     keep_checkpoints: Optional[int] = None) -> float:
    """Writes a finished iteration's files; returns the best validation score so far.
    ``keep_checkpoints``: the newest checkpoints that stay (None: all), and the one best/
    holds; the older ones go last, once best/ and best.json are settled.

    Metrics line first, checkpoint second: a kill between them resumes from the previous
    checkpoint and drops this line, so every kept line has its checkpoint. best/ comes
    from that checkpoint, then best.json names it, then the older best step goes: a kill
    anywhere leaves best.json naming an intact step of best/, and a resume re-scores
    from the metrics whatever did not finish (reconcile_best)."""
    with open(os.path.join(run.directory, METRICS), "a") as handle:
        handle.write(json.dumps(row) + "\n")
    checkpoint.save(os.path.join(run.directory, CHECKPOINTS), iteration + 1, state, run.identity)
    score = validation_score(run.task, row)
    if score < best:
        best = score
        save_best(run.directory, iteration + 1, score)
    if keep_checkpoints is not None:
        try:
            record = read_best(run.directory)
        except checkpoint.CheckpointError:  # damaged: best/'s own copy is what a resume serves
            record = None
        checkpoint.prune(os.path.join(run.directory, CHECKPOINTS), keep_checkpoints,
                         protect=None if record is None else record["iteration"] + 1)
    run.state = state
    if plot_due(run.directory, iteration, run.iterations):
        plot_learning_curve(run.directory, run.task)
    return best


# The plot is redrawn from metrics.jsonl, so skipping one loses nothing; redrawing it every
# iteration cost 0.2-0.5 s (bench_gps --phases), more than a point-mass iteration.
PLOT_INTERVAL_S = 10.0
_LAST_PLOT: dict = {}


def plot_due(directory: str, iteration: int, iterations: int, now: Optional[float] = None) -> bool:
    """Whether iteration ``iteration`` (0-based) of ``iterations`` redraws the learning
    curve: its first iteration in this process, its last, and otherwise at most once per
    ``PLOT_INTERVAL_S`` seconds. Records the time when it says yes."""
    now = time.monotonic() if now is None else now
    last = _LAST_PLOT.get(directory)
    due = last is None or iteration + 1 >= iterations or now - last >= PLOT_INTERVAL_S
    if due:
        _LAST_PLOT[directory] = now
    return due


def wait_interruptibly(tree, poll_s: float = 0.01) -> None:
    """Waits until every array of ``tree`` is computed, in short sleeps: a Ctrl-C lands
    within ``poll_s``. (A blocking ``device_get`` holds the signal back until the program
    ends, a whole cuboid iteration on a CPU: a minute between Ctrl-C and its answer.)"""
    leaves = [leaf for leaf in jax.tree.leaves(tree) if isinstance(leaf, jax.Array)]
    while not all(leaf.is_ready() for leaf in leaves):
        time.sleep(poll_s)


@contextlib.contextmanager
def interrupts_deferred():
    """Holds a Ctrl-C (SIGINT) back until the block ends, then raises it: an iteration's
    files are written whole or not at all, and no KeyboardInterrupt lands inside orbax,
    whose half-done save printed its own traceback and an asyncio one. Outside the main
    thread, or where SIGINT is not Python's default handler, it changes nothing."""
    caught = []
    previous = None
    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
            if caught:
                raise KeyboardInterrupt


def load_run(directory: str, tasks: TaskSource, best: bool = False, after: Optional[int] = None) -> Run:
    """Rebuilds a saved run from its record and restores its latest checkpoint (with
    ``best``, the checkpoint of its best validation iteration; with ``after`` = K, the
    checkpoint after K iterations, ``checkpoints/K``). ``tasks``: the run's Task, or a
    resolver name -> Task for the name run.json stores (``tasks.get``)."""
    if best and after is not None:
        raise RunError("load_run takes best or after, not both")
    path = os.path.join(directory, RUN_RECORD)
    stored = read_run_record(path)
    task = resolve_task(stored["task"], tasks, path)
    overrides = stored["config"].to_dict()
    overrides["iterations"] = stored["iterations"]
    run = build_run(directory, task, stored["seed"], overrides, stored["test_conditions"],
                    stored["validation_conditions"], stored["start"])
    if best:
        chosen = read_best(directory)
        if chosen is None:
            raise RunError(f"{directory} has no best iteration ({BEST_RECORD} is missing: no validation "
                           f"conditions, or none scored yet)")
        try:
            _, restored = checkpoint.restore(os.path.join(directory, BEST), run.state, int(chosen["iteration"]) + 1,
                                             run.identity)
        except checkpoint.IdentityError:
            raise
        except checkpoint.CheckpointError as error:
            raise checkpoint.CheckpointError(f"{error}; python scripts/train.py --resume --output {directory} "
                                             f"rebuilds {BEST}/ from checkpoints/") from None
    else:
        kept = os.path.join(directory, CHECKPOINTS)
        steps = checkpoint.steps(kept) if after is not None else []
        if after is not None and os.path.isdir(kept) and after not in steps:
            have = f"{steps[0]}-{steps[-1]}" if len(steps) > 2 and steps == list(range(steps[0], steps[-1] + 1)) \
                else ", ".join(map(str, steps))
            raise checkpoint.CheckpointError(
                f"no checkpoint after {after} iterations in {kept} (it keeps {have or 'none'}"
                f"{'; --keep-checkpoints removes older ones' if steps and after < steps[0] else ''})")
        _, restored = checkpoint.restore(kept, run.state, after, identity=run.identity)
    run.state = place_state(restored)
    return run
