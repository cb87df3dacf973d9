"""The impure shell around ``gps_iteration``: runs, their files, evaluation and plots.

A run directory holds
  run.json        what produced it (task, seed, config, iteration count), written first
  metrics.jsonl   one JSON object per finished iteration
  learning_curve.png  cost and the task's headline metric per iteration (thesis Fig. 11)
  checkpoints/    orbax checkpoints of the full GPS state, one per iteration
  best/           the checkpoint of the iteration whose policy did best on the validation
                  conditions (held out from training and from the unseen test set): a
                  verified copy of that step of checkpoints/
  best.json       which iteration best/ holds and its validation score, written after it;
                  the one record of the choice (summary, plot and evaluate --best read it)
Every checkpoint is sealed with checksums (gpsjax.checkpoint). A resumed run repairs
whatever a kill at any point left behind (unfinished saves, a partial metrics line, a
best/ or best.json one step behind), so the files always agree with each other and with
an uninterrupted run.
The scripts in scripts/ are thin command lines over these functions.

Tasks are handed in (``build_run(directory, task, ...)`` takes a ``gpsjax.task.Task``):
this module never looks one up by name. run.json keeps the task's name, so ``load_run``
and ``resume_settings`` take the task back from their caller, as a ``Task`` or as a
resolver name -> Task (the scripts pass ``tasks.get``, the registry of ``tasks/``).

Override parsing, task resolution, ``Run`` and ``RunError`` live in gpsjax.run_config,
the run directory's files, resume and best/ in gpsjax.run_files; both are re-exported
here, so ``gpsjax.experiment.X`` keeps working.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import threading
import time
from typing import Iterable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax import checkpoint
from gpsjax.config import GPSConfig, to_plain
from gpsjax.gps import GPSProblem, GPSState, evaluate, gps_iteration, init_gps_state, place_state
from gpsjax.task import Task

# Re-exported: callers use them as gpsjax.experiment.<name>.
from gpsjax.run_config import (START_CHOICES, Run, RunError, TaskSource, check_task,  # noqa: F401
                               make_config, merge_overrides, parse_overrides, resolve_task,
                               start_choices)
from gpsjax.run_files import (BEST, BEST_RECORD, CHECKPOINTS, METRICS, PLOT, RUN_RECORD,  # noqa: F401
                              best_choice, best_row, is_run_directory, prepare_directory, read_best,
                              read_metrics, reconcile_best, repair_metrics, resume_settings, resume_step,
                              save_best, validation_score, warn)


DEFAULT_COMPILE_CACHE = os.path.join(os.path.expanduser("~"), ".cache", "gpsjax", "xla")


def enable_compile_cache(directory: Optional[str] = None) -> Optional[str]:
    """Turns on JAX's persistent compilation cache in ``directory`` (None: the
    GPSJAX_COMPILE_CACHE variable, else ~/.cache/gpsjax/xla; "" leaves it off). The first
    iteration's compile dominates a short run; a rerun with the same shapes reads it back."""
    if directory is None:
        directory = os.environ.get("GPSJAX_COMPILE_CACHE", DEFAULT_COMPILE_CACHE)
    if not directory:
        return None
    jax.config.update("jax_compilation_cache_dir", directory)
    return directory


_ENVIRONMENTS: dict = {}


def environment(task):
    """The task's Environment, built once per process (per ``task.make_env``): its
    functions are static parts of the compiled program, so a rebuilt (equal but new)
    closure would compile it again."""
    if task.make_env not in _ENVIRONMENTS:
        _ENVIRONMENTS[task.make_env] = task.make_env()
    return _ENVIRONMENTS[task.make_env]


def build_run(directory: str, task: Task, seed: int, overrides: dict, test_conditions: int,
              validation_conditions: int = 0, start: str = "task") -> Run:
    """A run of ``task`` (a ``gpsjax.task.Task``: one of tasks/ via ``tasks.get``, or your
    own) in memory: config from the task's defaults and ``overrides``, conditions drawn
    with ``seed``, the initial GPS state. Nothing is written (prepare_directory does)."""
    task = check_task(task, "build_run")
    if start not in start_choices(task):
        raise RunError(f"unknown start {start!r} for task {task.name}; choose one of "
                       f"{', '.join(start_choices(task))}")
    config, iterations = make_config(task, overrides)
    if test_conditions < 1:
        raise RunError(f"test conditions must be positive, got {test_conditions}")
    if validation_conditions < 0:
        raise RunError(f"validation conditions must be non-negative, got {validation_conditions}")
    env = environment(task)
    conditions = jnp.asarray(task.training_conditions(seed, config.conditions))
    tests = task.test_conditions(seed, test_conditions)
    validation = task.validation_conditions(seed, validation_conditions)
    problem = GPSProblem(env=env, conditions=conditions, cost_fn=task.cost)
    controllers = None  # init_gps_state's default is the zero start
    if start == "task" and task.initial_controllers is not None:
        controllers = task.initial_controllers(config, env, conditions)
    elif start in task.starts:
        controllers = task.starts[start](config, env, conditions)
    state = init_gps_state(problem, config, jax.random.PRNGKey(seed), controllers)
    return Run(directory, task, config, iterations, seed, tests, problem, state, validation, start)


def evaluation_summary(task, evaluation: dict, num_validation: int = 0) -> dict:
    """Per-iteration numbers of section 5: cost and the task metrics of the local
    controllers and of the global policy on seen (training) and unseen conditions.

    With ``num_validation`` > 0 the last that many rows of ``evaluation['policy_test']``
    are validation conditions, summarised apart as ``policy_validation_*``."""
    evaluation = dict(evaluation)
    if num_validation:
        tests, costs = evaluation["policy_test"], evaluation["policy_test_cost"]
        split = costs.shape[0] - num_validation
        evaluation["policy_test"] = jax.tree.map(lambda a: a[:split], tests)
        evaluation["policy_test_cost"] = costs[:split]
        evaluation["policy_validation"] = jax.tree.map(lambda a: a[split:], tests)
        evaluation["policy_validation_cost"] = costs[split:]
    names = ("local", "policy_train", "policy_test") + (("policy_validation",) if num_validation else ())
    summary = {}
    for name in names:
        samples = jax.device_get(evaluation[name])
        costs = np.asarray(evaluation[f"{name}_cost"])
        summary[f"{name}_cost"] = float(np.mean(costs))
        summary[f"{name}_invalid"] = int(np.sum(~np.asarray(samples.valid)))
        for metric, values in task.metrics(np.asarray(samples.X[:, 0]), np.asarray(samples.U[:, 0])).items():
            summary[f"{name}_{metric}"] = float(np.mean(values))
    return summary


def iterate(run: Run, start: int) -> Iterable[dict]:
    """Runs iterations start..iterations-1, saving after each; yields each metrics row.

    On an accelerator the next iteration is dispatched (JAX runs it asynchronously) before
    this one's checkpoint, metrics line and plot are written, so the file work overlaps
    the device's; on CPU it is dispatched after them.
    ``seconds`` in a row is the wall-clock time between consecutive rows."""
    base_key = jax.random.PRNGKey(run.seed)
    num_validation = int(run.validation_conditions.shape[0])
    # Validation rows ride in the unseen-test batch: one rollout call either way.
    tests = jnp.asarray(np.concatenate([run.test_conditions, run.validation_conditions])
                        if num_validation else run.test_conditions)
    # The score of what best/ holds, from its own record (prepare_directory made it agree
    # with best/ and the metrics on resume).
    record = read_best(run.directory) if start > 0 else None
    best = record["score"] if record is not None else np.inf

    def dispatch(state, iteration):
        # The key depends only on (seed, iteration), so a resumed run draws what an
        # uninterrupted one would have drawn.
        state, metrics = gps_iteration(run.problem, state, jax.random.fold_in(base_key, iteration))
        return state, metrics, evaluate(run.problem, state, tests)

    # On CPU nothing is dispatched ahead: there a program in flight beside another one can
    # wedge jaxlib's thread pool inside LAPACK (MJX factors its mass matrix with it; see
    # gpsjax/linalg.py), and the overlap saves ~1 s of an iteration that takes minutes.
    overlap = jax.default_backend() != "cpu"
    began = time.perf_counter()
    pending = dispatch(run.state, start) if start < run.iterations else None
    for iteration in range(start, run.iterations):
        state, metrics, evaluation = pending
        row = {"iteration": iteration}
        row.update({k: to_plain(v) for k, v in jax.device_get(metrics).items() if k != "iteration"})
        row.update(evaluation_summary(run.task, evaluation, num_validation))
        if overlap and iteration + 1 < run.iterations:
            pending = dispatch(state, iteration + 1)
        now = time.perf_counter()
        row["seconds"] = now - began
        began = now
        with interrupts_deferred():
            best = record_iteration(run, iteration, state, row, best)
        if not overlap and iteration + 1 < run.iterations:
            pending = dispatch(state, iteration + 1)
        yield row


def record_iteration(run: Run, iteration: int, state: GPSState, row: dict, best: float) -> float:
    """Writes a finished iteration's files; returns the best validation score so far.

    Metrics line first, checkpoint second: a kill between them resumes from the previous
    checkpoint and drops this line, so every kept line has its checkpoint. best/ comes
    from that checkpoint, then best.json names it, then the older best step goes: a kill
    anywhere leaves best.json naming an intact step of best/, and a resume re-scores
    from the metrics whatever did not finish (reconcile_best)."""
    with open(os.path.join(run.directory, METRICS), "a") as handle:
        handle.write(json.dumps(row) + "\n")
    checkpoint.save(os.path.join(run.directory, CHECKPOINTS), iteration + 1, state)
    score = validation_score(run.task, row)
    if score < best:
        best = score
        save_best(run.directory, iteration + 1, score)
    run.state = state
    plot_learning_curve(run.directory, run.task)
    return best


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


# Counters that are zero when every part of an iteration did its job; a non-zero one
# means that part was skipped or patched over (the run goes on, but may learn nothing),
# so the progress line and the summary show them instead of leaving them to
# metrics.jsonl. One place: (metrics key, short label for the progress line, words for the
# summary). A key a row lacks (an older run, a counter added later) is skipped, and any
# other key ending in _failures or _fallbacks is shown under its own name.
PROBLEM_COUNTERS = (
    ("invalid_samples", "invalid", "invalid (diverged) training samples"),
    ("trajopt_fallbacks", "fallbacks", "dual-search fallbacks (controller kept)"),
    ("dynamics_fit_failures", "fit_fail", "dynamics-fit failures"),
    ("dynamics_prior_failures", "dyn_prior_fail", "dynamics-prior failures"),
    ("policy_prior_failures", "pol_prior_fail", "policy-prior failures"),
    ("policy_dropped_samples", "dropped", "dropped policy samples"),
    ("policy_kl_nonfinite", "kl_nan", "time steps with a non-finite policy KL"),
    ("policy_loss", "loss_nan", "non-finite policy loss"),  # counted 1 when NaN/inf
    ("local_invalid", "eval_local_invalid", "diverged local-controller evaluations"),
    ("policy_train_invalid", "eval_seen_invalid", "diverged policy rollouts, seen conditions"),
    ("policy_test_invalid", "eval_unseen_invalid", "diverged policy rollouts, unseen conditions"),
    ("policy_validation_invalid", "eval_val_invalid", "diverged policy rollouts, validation conditions"),
)
_NON_FINITE_COUNTED = ("policy_loss",)  # a value, not a count: 1 when non-finite


def problems(row: dict) -> dict:
    """{metrics key: count} of the row's non-zero problem counters (PROBLEM_COUNTERS, in
    that order, then unlisted *_failures / *_fallbacks keys); empty for a healthy iteration.
    Per-condition lists are summed."""
    known = [key for key, _, _ in PROBLEM_COUNTERS]
    extra = sorted(k for k in row if k.endswith(("_failures", "_fallbacks")) and k not in known)
    found = {}
    for key in known + extra:
        if key not in row or row[key] is None:
            continue
        values = np.asarray(row[key], dtype=float)
        if key in _NON_FINITE_COUNTED:
            count = float(np.sum(~np.isfinite(values)))
        else:
            # A NaN counter still says something went wrong: count it as one.
            count = float(np.sum(np.where(np.isfinite(values), values, 1.0)))
        if count:
            found[key] = int(count) if count == int(count) else count
    return found


def problem_status(row: dict) -> str:
    """The progress line's short form of problems(row): "fallbacks=3 dropped=12", or ""."""
    labels = {key: short for key, short, _ in PROBLEM_COUNTERS}
    return " ".join(f"{labels.get(k, k)}={v}" for k, v in problems(row).items())


def problem_summary(rows: list[dict]) -> list[str]:
    """Summary lines: per counter, its total over the rows, in how many iterations it was
    non-zero and the last one; a single line saying so when every counter stayed zero."""
    words = {key: text for key, _, text in PROBLEM_COUNTERS}
    totals, seen, last = {}, {}, {}
    for row in rows:
        for key, count in problems(row).items():
            totals[key] = totals.get(key, 0) + count
            seen[key] = seen.get(key, 0) + 1
            last[key] = row["iteration"] + 1
    if not totals:
        return ["problem counters: all zero (no fallbacks, fit failures, dropped samples or NaN losses)"]
    lines = [f"WARNING: problems in {len({r['iteration'] for r in rows if problems(r)})} of {len(rows)} "
             f"iterations (details per iteration in {METRICS}):"]
    for key, total in totals.items():
        amount = "" if key in _NON_FINITE_COUNTED else f"{total:g} "
        lines.append(f"  {amount}{words.get(key, key)}: in {seen[key]} iteration(s), last in iteration {last[key]}")
    return lines


CURVES = (("local", "local controllers"), ("policy_train", "global policy, seen"),
          ("policy_test", "global policy, unseen"))


def plot_learning_curve(directory: str, task) -> str:
    """Cost and headline metric per iteration for the three evaluations (thesis Fig. 11)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(directory)
    path = os.path.join(directory, PLOT)
    if not rows:
        return path
    figure = learning_curve_figure(task, rows, best_row(rows, directory))
    figure.savefig(path + ".tmp.png", dpi=110)
    plt.close(figure)
    os.replace(path + ".tmp.png", path)
    return path


def learning_curve_figure(task, rows: list[dict], best: Optional[dict] = None):
    """The matplotlib figure plot_learning_curve saves (``best``: the best_row to mark)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    iterations = [r["iteration"] + 1 for r in rows]
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for key, label in CURVES:
        axes[0].plot(iterations, [r[f"{key}_cost"] for r in rows], marker=".", label=label)
        axes[1].plot(iterations, [r[f"{key}_{task.headline}"] for r in rows], marker=".", label=label)
    if best is not None:
        axes[1].plot(iterations, [r.get(f"policy_validation_{task.headline}", np.nan) for r in rows],
                     linestyle=":", color="gray", label="global policy, validation")
        for axis in axes:
            axis.axvline(best["iteration"] + 1, color="gray", alpha=0.4, linewidth=1)
    axes[0].set_ylabel("cost (mean action rollouts)")
    axes[0].set_yscale("log" if all(r[f"{k}_cost"] > 0 for r in rows for k, _ in CURVES) else "linear")
    axes[1].set_ylabel(task.headline.replace("_", " "))
    # Errors span sub-degree to tens of degrees: a log axis keeps both readable.
    headline_values = [r[f"{k}_{task.headline}"] for r in rows for k, _ in CURVES]
    axes[1].set_yscale("log" if all(v > 0 for v in headline_values) else "linear")
    for axis in axes:
        axis.set_xlabel("iteration")
        axis.xaxis.set_major_locator(MaxNLocator(integer=True))  # no 1.5th iteration
        axis.grid(alpha=0.3)
    axes[1].legend()
    figure.suptitle(f"{task.name}: {task.description}")
    figure.tight_layout()
    return figure


def summary_table(task, rows: list[dict], directory: Optional[str] = None) -> str:
    """A plain-text table of the last iteration's results, the problem counters over all
    rows (so a run whose every update fell back does not read like one that learned), and
    the best validation iteration when ``directory`` (the run's) has one."""
    if not rows:
        return "(no iterations)"
    last = rows[-1]
    lines = [f"after iteration {last['iteration'] + 1}, {sum(r['seconds'] for r in rows):.1f} s in total",
             f"{'':24s} {'cost':>12s} {task.headline:>22s}"]
    for key, label in CURVES:
        lines.append(f"{label:24s} {last[f'{key}_cost']:12.4g} {last[f'{key}_{task.headline}']:22.4g}")
    lines.extend(problem_summary(rows))
    best = best_row(rows, directory)
    if best is not None:
        lines.append(f"best validation iteration {best['iteration'] + 1} (saved in {BEST}/): "
                     f"validation {best[f'policy_validation_{task.headline}']:.4g}, "
                     f"unseen {best[f'policy_test_{task.headline}']:.4g}, "
                     f"seen {best[f'policy_train_{task.headline}']:.4g}")
    return "\n".join(lines)


def load_run(directory: str, tasks: TaskSource, best: bool = False) -> Run:
    """Rebuilds a saved run from its record and restores its latest checkpoint (with
    ``best``, the checkpoint of its best validation iteration). ``tasks``: the run's Task,
    or a resolver name -> Task for the name run.json stores (``tasks.get``)."""
    record = checkpoint.read_sidecar(os.path.join(directory, RUN_RECORD))
    try:
        config = GPSConfig.from_dict(record["config"])
        name = record["task"]
        seed = int(record["seed"])
    except (KeyError, TypeError, ValueError) as error:
        raise RunError(f"run record in {directory} is malformed: {error}") from None
    task = resolve_task(name, tasks)
    overrides = config.to_dict()
    overrides["iterations"] = record.get("iterations", 1)
    run = build_run(directory, task, seed, overrides, int(record.get("test_conditions", 1)),
                    int(record.get("validation_conditions", 0)), str(record.get("start", "task")))
    if best:
        chosen = read_best(directory)
        if chosen is None:
            raise RunError(f"{directory} has no best iteration ({BEST_RECORD} is missing: no validation "
                           f"conditions, or none scored yet)")
        try:
            _, restored = checkpoint.restore(os.path.join(directory, BEST), run.state, int(chosen["iteration"]) + 1)
        except checkpoint.CheckpointError as error:
            raise checkpoint.CheckpointError(f"{error}; python scripts/train.py --resume --output {directory} "
                                             f"rebuilds {BEST}/ from checkpoints/") from None
    else:
        _, restored = checkpoint.restore(os.path.join(directory, CHECKPOINTS), run.state)
    run.state = place_state(restored)
    return run
