"""The impure shell around ``gps_iteration``: runs, their files, evaluation and plots.

A run directory holds
  run.json        what produced it (task, seed, config, iteration count), written first
  metrics.jsonl   one JSON object per finished iteration
  learning_curve.png  cost and the task's headline metric per iteration (thesis Fig. 11)
  checkpoints/    orbax checkpoints of the full GPS state, one per iteration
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
from gpsjax.config import GPSConfig
from gpsjax.gps import GPSProblem, GPSState, evaluate, gps_iteration, init_gps_state, place_state

TASK_NAMES = ("finger", "cylinder", "cuboid", "pointmass")
RUN_RECORD = "run.json"
METRICS = "metrics.jsonl"
PLOT = "learning_curve.png"
CHECKPOINTS = "checkpoints"


class RunError(RuntimeError):
    """A request that cannot be honoured (bad task, a directory holding another run...)."""


def load_task(name: str):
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

    @property
    def record(self) -> dict:
        return {"task": self.task.name, "seed": self.seed, "iterations": self.iterations,
                "test_conditions": int(self.test_conditions.shape[0]), "config": self.config.to_dict()}


def build_run(directory: str, task_name: str, seed: int, overrides: dict, test_conditions: int) -> Run:
    task = load_task(task_name)
    config, iterations = make_config(task, overrides)
    if test_conditions < 1:
        raise RunError(f"test conditions must be positive, got {test_conditions}")
    env = environment(task)
    conditions = jnp.asarray(task.training_conditions(seed, config.conditions))
    tests = task.test_conditions(seed, test_conditions)
    problem = GPSProblem(env=env, conditions=conditions, cost_fn=task.cost)
    controllers = None
    if task.initial_controllers is not None:
        controllers = task.initial_controllers(config, env, conditions)
    state = init_gps_state(problem, config, jax.random.PRNGKey(seed), controllers)
    return Run(directory, task, config, iterations, seed, tests, problem, state)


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
        for key in ("task", "seed", "config", "test_conditions"):
            if saved.get(key) != json.loads(json.dumps(mine[key])):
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


def _plain(value):
    array = np.asarray(value)
    return array.item() if array.ndim == 0 else array.tolist()


def evaluation_summary(task, evaluation: dict) -> dict:
    """Per-iteration numbers of section 5: cost and the task metrics of the local
    controllers and of the global policy on seen (training) and unseen conditions."""
    summary = {}
    for name in ("local", "policy_train", "policy_test"):
        samples = jax.device_get(evaluation[name])
        costs = np.asarray(evaluation[f"{name}_cost"])
        summary[f"{name}_cost"] = float(np.mean(costs))
        summary[f"{name}_invalid"] = int(np.sum(~np.asarray(samples.valid)))
        for metric, values in task.metrics(np.asarray(samples.X[:, 0]), np.asarray(samples.U[:, 0])).items():
            summary[f"{name}_{metric}"] = float(np.mean(values))
    return summary


def iterate(run: Run, start: int, on_iteration=None) -> Iterable[dict]:
    """Runs iterations start..iterations-1, saving after each; yields each metrics row."""
    base_key = jax.random.PRNGKey(run.seed)
    tests = jnp.asarray(run.test_conditions)
    for iteration in range(start, run.iterations):
        began = time.perf_counter()
        # The key depends only on (seed, iteration), so a resumed run draws what an
        # uninterrupted one would have drawn.
        run.state, metrics = gps_iteration(run.problem, run.state, jax.random.fold_in(base_key, iteration))
        evaluation = evaluate(run.problem, run.state, tests)
        row = {"iteration": iteration}
        row.update({k: _plain(v) for k, v in jax.device_get(metrics).items() if k != "iteration"})
        row.update(evaluation_summary(run.task, evaluation))
        row["seconds"] = time.perf_counter() - began
        checkpoint.save(os.path.join(run.directory, CHECKPOINTS), iteration + 1, run.state)
        with open(os.path.join(run.directory, METRICS), "a") as handle:
            handle.write(json.dumps(row) + "\n")
        plot_learning_curve(run.directory, run.task)
        yield row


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
    axes[0].set_ylabel("cost (mean action rollouts)")
    axes[0].set_yscale("log" if all(r[f"{k}_cost"] > 0 for r in rows for k, _ in CURVES) else "linear")
    axes[1].set_ylabel(task.headline.replace("_", " "))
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


def summary_table(task, rows: list[dict]) -> str:
    """A plain-text table of the last iteration's results."""
    if not rows:
        return "(no iterations)"
    last = rows[-1]
    lines = [f"after iteration {last['iteration'] + 1}, {sum(r['seconds'] for r in rows):.1f} s in total",
             f"{'':24s} {'cost':>12s} {task.headline:>22s}"]
    for key, label in CURVES:
        lines.append(f"{label:24s} {last[f'{key}_cost']:12.4g} {last[f'{key}_{task.headline}']:22.4g}")
    return "\n".join(lines)


def load_run(directory: str) -> Run:
    """Rebuilds a saved run from its record and restores its latest checkpoint."""
    record = checkpoint.read_sidecar(os.path.join(directory, RUN_RECORD))
    try:
        config = GPSConfig.from_dict(record["config"])
        task = load_task(record["task"])
        seed = int(record["seed"])
    except (KeyError, TypeError, ValueError) as error:
        raise RunError(f"run record in {directory} is malformed: {error}") from None
    overrides = config.to_dict()
    overrides["iterations"] = record.get("iterations", 1)
    run = build_run(directory, task.name, seed, overrides, int(record.get("test_conditions", 1)))
    _, restored = checkpoint.restore(os.path.join(directory, CHECKPOINTS), run.state)
    run.state = place_state(restored)
    return run
