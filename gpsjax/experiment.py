"""The impure shell around ``gps_iteration``: runs, their files, evaluation and plots.

A run directory holds
  run.json        what produced it (task, seed, config, iteration count), written first
  metrics.jsonl   one JSON object per finished iteration
  learning_curve.png  cost and the task's headline metric per iteration (thesis Fig. 11)
  checkpoints/    orbax checkpoints of the full GPS state, one per iteration
  best/           the checkpoint of the iteration whose policy did best on the validation
                  conditions (held out from training and from the unseen test set)
  best.json       which iteration best/ holds and its validation score, written after it
The scripts in scripts/ are thin command lines over these functions.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import time
from typing import Iterable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from gpsjax import checkpoint
from gpsjax.config import GPSConfig, to_plain
from gpsjax.gps import GPSProblem, GPSState, evaluate, gps_iteration, init_gps_state, place_state

TASK_NAMES = ("finger", "pointmass")
PLANNED_TASKS = ("cylinder", "cuboid")  # thesis 4.3 and 4.4: scenes in models/, no task yet
RUN_RECORD = "run.json"
METRICS = "metrics.jsonl"
PLOT = "learning_curve.png"
CHECKPOINTS = "checkpoints"
BEST = "best"
BEST_RECORD = "best.json"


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


class RunError(RuntimeError):
    """A request that cannot be honoured (bad task, a directory holding another run...)."""


def load_task(name: str):
    if name in PLANNED_TASKS:
        raise RunError(f"task {name!r} is not implemented yet (its scene is in models/); "
                       f"choose one of {', '.join(TASK_NAMES)}")
    if name not in TASK_NAMES:
        raise RunError(f"unknown task {name!r}; choose one of {', '.join(TASK_NAMES)}")
    return importlib.import_module(f"tasks.{name}").TASK


def parse_overrides(assignments: list[str]) -> dict:
    """["init_var=1e-3", "policy_hidden=64,64"] -> {field: value}, typed by GPSConfig's
    defaults; an unknown field or a value of the wrong kind is a RunError."""
    defaults = {f.name: f.default for f in dataclasses.fields(GPSConfig)}
    defaults["iterations"] = 1
    values = {}
    for assignment in assignments:
        name, sep, text = assignment.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or name not in defaults:
            raise RunError(f"--set expects FIELD=VALUE with a GPSConfig field, got {assignment!r}")
        kind = type(defaults[name])
        try:
            if kind is tuple:
                values[name] = tuple(int(v) for v in text.split(",") if v.strip())
            elif kind is bool:
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                values[name] = text.lower() in ("true", "1")
            else:
                values[name] = kind(text)
        except ValueError:
            raise RunError(f"--set {name}: {text!r} is not a valid {kind.__name__}") from None
    return values


_ENVIRONMENTS: dict = {}


def environment(task):
    """The task's Environment, built once per process: its functions are static parts of
    the compiled program, so a rebuilt (equal but new) closure would compile it again."""
    if task.name not in _ENVIRONMENTS:
        _ENVIRONMENTS[task.name] = task.make_env()
    return _ENVIRONMENTS[task.name]


def make_config(task, overrides: dict) -> tuple[GPSConfig, int]:
    """The task's thesis defaults with ``overrides`` (None values ignored) -> (config, iterations)."""
    values = dict(task.defaults)
    values.update({k: v for k, v in overrides.items() if v is not None})
    iterations = int(values.pop("iterations"))
    if iterations < 1:
        raise RunError(f"iterations must be positive, got {iterations}")
    try:
        return GPSConfig(**values), iterations
    except (TypeError, ValueError) as error:
        raise RunError(str(error)) from None


@dataclasses.dataclass
class Run:
    """A run in memory: the task, its problem, test conditions and the GPS state."""

    directory: str
    task: object
    config: GPSConfig
    iterations: int
    seed: int
    test_conditions: np.ndarray
    problem: GPSProblem
    state: GPSState
    validation_conditions: np.ndarray  # [V, dC], V may be 0

    @property
    def record(self) -> dict:
        return {"task": self.task.name, "seed": self.seed, "iterations": self.iterations,
                "test_conditions": int(self.test_conditions.shape[0]),
                "validation_conditions": int(self.validation_conditions.shape[0]),
                "config": self.config.to_dict()}


def build_run(directory: str, task_name: str, seed: int, overrides: dict, test_conditions: int,
              validation_conditions: int = 0) -> Run:
    task = load_task(task_name)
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
    controllers = None
    if task.initial_controllers is not None:
        controllers = task.initial_controllers(config, env, conditions)
    state = init_gps_state(problem, config, jax.random.PRNGKey(seed), controllers)
    return Run(directory, task, config, iterations, seed, tests, problem, state, validation)


def _is_run_directory(directory: str) -> bool:
    return os.path.exists(os.path.join(directory, RUN_RECORD))


def prepare_directory(run: Run, resume: bool) -> int:
    """Creates or reopens the run directory; returns the iteration to start from.

    Never overwrites: a directory holding another run is refused unless ``resume`` and
    its record matches this run's task, seed and config; a resumed run continues from
    its last checkpoint (the metrics of later, unsaved iterations are dropped)."""
    directory = run.directory
    if os.path.exists(directory) and not os.path.isdir(directory):
        raise RunError(f"{directory} exists and is not a directory")
    if _is_run_directory(directory):
        if not resume:
            raise RunError(f"{directory} already holds a run; pass --resume to continue it or choose "
                           f"another --output")
        saved = checkpoint.read_sidecar(os.path.join(directory, RUN_RECORD))
        mine = run.record
        for key in ("task", "seed", "config", "test_conditions", "validation_conditions"):
            if saved.get(key, 0) != json.loads(json.dumps(mine[key])):
                raise RunError(f"{directory} holds a run with a different {key}; resume it with the same "
                               f"settings or choose another --output")
        step = checkpoint.latest_step(os.path.join(directory, CHECKPOINTS))
        if step is None:
            raise RunError(f"{directory} has no checkpoint to resume from")
        if step > run.iterations:
            raise RunError(f"{directory} already ran {step} iterations, more than --iterations {run.iterations}")
        _, restored = checkpoint.restore(os.path.join(directory, CHECKPOINTS), run.state, step)
        run.state = place_state(restored)
        _truncate_metrics(os.path.join(directory, METRICS), step)
        checkpoint.write_sidecar(os.path.join(directory, RUN_RECORD), {**saved, "iterations": run.iterations})
        return step
    if resume:
        raise RunError(f"nothing to resume: {directory} holds no run")
    if os.path.isdir(directory) and os.listdir(directory):
        raise RunError(f"{directory} is not empty and holds no run; choose another --output")
    os.makedirs(directory, exist_ok=True)
    checkpoint.write_sidecar(os.path.join(directory, RUN_RECORD), run.record)
    return 0


def _truncate_metrics(path: str, iterations: int) -> None:
    if not os.path.exists(path):
        return
    with open(path) as handle:
        rows = [line for line in handle if line.strip()]
    kept = [line for line in rows if json.loads(line)["iteration"] < iterations]
    with open(path + ".tmp", "w") as handle:
        handle.writelines(kept)
    os.replace(path + ".tmp", path)


def read_metrics(directory: str) -> list[dict]:
    path = os.path.join(directory, METRICS)
    if not os.path.exists(path):
        return []
    with open(path) as handle:
        return [json.loads(line) for line in handle if line.strip()]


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
    # The score of what best/ holds, from its own record: rebuilding it from the metrics
    # could disagree with best/ after a crash between the two writes.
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
        # Metrics line first, checkpoint second: a crash between them resumes from the
        # previous checkpoint and drops this line, so every kept line has its checkpoint.
        with open(os.path.join(run.directory, METRICS), "a") as handle:
            handle.write(json.dumps(row) + "\n")
        checkpoint.save(os.path.join(run.directory, CHECKPOINTS), iteration + 1, state)
        score = validation_score(run.task, row)
        if score < best:
            best = score
            checkpoint.save(os.path.join(run.directory, BEST), iteration + 1, state, keep=1)
            checkpoint.write_sidecar(os.path.join(run.directory, BEST_RECORD),
                                     {"iteration": iteration, "score": score})
        run.state = state
        plot_learning_curve(run.directory, run.task)
        if not overlap and iteration + 1 < run.iterations:
            pending = dispatch(state, iteration + 1)
        yield row


def validation_score(task, row: dict) -> float:
    """Lower is better (every task headline is an error). A row without validation, with a
    non-finite value, or where any validation rollout diverged scores inf: a diverged
    rollout's states are zeroed, so its metric alone would look finite."""
    value = row.get(f"policy_validation_{task.headline}")
    if value is None or row.get("policy_validation_invalid", 0) > 0 or not np.isfinite(value):
        return np.inf
    return float(value)


def read_best(directory: str) -> Optional[dict]:
    """best.json of a run ({"iteration", "score"}), or None if it has none."""
    path = os.path.join(directory, BEST_RECORD)
    return checkpoint.read_sidecar(path) if os.path.exists(path) else None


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
    iterations = [r["iteration"] + 1 for r in rows]
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for key, label in CURVES:
        axes[0].plot(iterations, [r[f"{key}_cost"] for r in rows], marker=".", label=label)
        axes[1].plot(iterations, [r[f"{key}_{task.headline}"] for r in rows], marker=".", label=label)
    best = best_row(rows, directory)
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
        axis.grid(alpha=0.3)
    axes[1].legend()
    figure.suptitle(f"{task.name}: {task.description}")
    figure.tight_layout()
    figure.savefig(path + ".tmp.png", dpi=110)
    plt.close(figure)
    os.replace(path + ".tmp.png", path)
    return path


def summary_table(task, rows: list[dict], directory: Optional[str] = None) -> str:
    """A plain-text table of the last iteration's results, and of the best validation
    iteration when ``directory`` (the run's) has one."""
    if not rows:
        return "(no iterations)"
    last = rows[-1]
    lines = [f"after iteration {last['iteration'] + 1}, {sum(r['seconds'] for r in rows):.1f} s in total",
             f"{'':24s} {'cost':>12s} {task.headline:>22s}"]
    for key, label in CURVES:
        lines.append(f"{label:24s} {last[f'{key}_cost']:12.4g} {last[f'{key}_{task.headline}']:22.4g}")
    best = best_row(rows, directory)
    if best is not None:
        lines.append(f"best validation iteration {best['iteration'] + 1} (saved in {BEST}/): "
                     f"validation {best[f'policy_validation_{task.headline}']:.4g}, "
                     f"unseen {best[f'policy_test_{task.headline}']:.4g}, "
                     f"seen {best[f'policy_train_{task.headline}']:.4g}")
    return "\n".join(lines)


def best_row(rows: list[dict], directory: Optional[str]) -> Optional[dict]:
    """The metrics row of the iteration best/ holds, as ``directory``'s best.json names it
    (the one record of the choice, so table, plot and best/ cannot disagree); None if
    there is no directory, no best.json or no such row."""
    record = read_best(directory) if directory is not None else None
    if record is None:
        return None
    matching = [r for r in rows if r["iteration"] == record["iteration"]]
    return matching[0] if matching else None


def load_run(directory: str, best: bool = False) -> Run:
    """Rebuilds a saved run from its record and restores its latest checkpoint (with
    ``best``, the checkpoint of its best validation iteration)."""
    record = checkpoint.read_sidecar(os.path.join(directory, RUN_RECORD))
    try:
        config = GPSConfig.from_dict(record["config"])
        task = load_task(record["task"])
        seed = int(record["seed"])
    except (KeyError, TypeError, ValueError) as error:
        raise RunError(f"run record in {directory} is malformed: {error}") from None
    overrides = config.to_dict()
    overrides["iterations"] = record.get("iterations", 1)
    run = build_run(directory, task.name, seed, overrides, int(record.get("test_conditions", 1)),
                    int(record.get("validation_conditions", 0)))
    _, restored = checkpoint.restore(os.path.join(directory, BEST if best else CHECKPOINTS), run.state)
    run.state = place_state(restored)
    return run
