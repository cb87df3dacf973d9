"""What a run is made of: its task, its config, where its local controllers start, and
``Run``, the run in memory that holds them with its conditions and GPS state.

The task is handed in (a ``gpsjax.run.task.Task``) or, for a run on disk whose run.json
names it, taken back through a resolver name -> Task (the scripts pass ``tasks.get``):
this module never looks a task up by name itself. The config is the task's defaults,
then its defaults for the chosen algorithm, then the overrides of ``--set FIELD=VALUE``
and named flags. ``RunError``, the one-line error of every run module, lives here, at
the bottom of their layering (run_config <- run_files <- report <- experiment).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Callable, NamedTuple, Optional, Union

import numpy as np

from gpsjax.iteration.config import GPSConfig, to_plain
from gpsjax.iteration.state import GPSProblem, GPSState
from gpsjax.run.task import Task


class RunError(RuntimeError):
    """A request that cannot be honoured (bad task, a directory holding another run...)."""


# What load_run / resume_settings take to get a run's task back from the name in run.json:
# the Task itself, or a resolver name -> Task (e.g. tasks.get).
TaskSource = Union[Task, Callable[[str], Task]]


def check_task(task, where: str) -> Task:
    """``task`` if it is a Task, else a RunError saying what ``where`` takes."""
    if not isinstance(task, Task):
        hint = " (tasks.get(name) looks up the project's tasks by name)" if isinstance(task, str) else ""
        raise RunError(f"{where} takes a gpsjax.run.task.Task, got {task!r}{hint}"[:300])
    return task


def resolve_task(name: str, tasks: TaskSource, source: Optional[str] = None) -> Task:
    """The Task of a run whose record names ``name``: ``tasks`` itself when it is a Task
    (RunError if its name differs), else ``tasks(name)`` (a LookupError from it becomes a
    RunError: scripts pass ``tasks.get``). ``source``: the file the name was read from
    (a run's run.json), named in that RunError."""
    where = f"{source}: " if source else ""
    if isinstance(tasks, Task):
        if tasks.name != name:
            raise RunError(f"the run is of task {name!r}, not {tasks.name!r}")
        return tasks
    if not callable(tasks):
        raise RunError(f"expected a Task or a resolver name -> Task, got {tasks!r}"[:300])
    try:
        task = tasks(name)
    except LookupError as error:
        # A resolver says "no such task" with a LookupError (tasks.get's UnknownTask, or a
        # dict's KeyError); here that is a request that cannot be honoured.
        raise RunError(where + (f"unknown task {name!r}" if isinstance(error, KeyError) or not str(error)
                                else str(error))) from None
    return check_task(task, f"the task resolver for {name!r}")


class RunSettings(NamedTuple):
    """What a run is built from besides its directory (``experiment.build_run(directory,
    **settings._asdict())``), and what its run.json records: the settings arrive from the
    command line or, on resume, from that record (``run_files.resume_settings``), and take
    the same path from there. ``overrides``: GPSConfig fields and ``iterations`` over the
    task's defaults (``make_config`` merges them)."""

    task: Task
    seed: int
    overrides: dict
    test_conditions: int
    validation_conditions: int = 0
    start: str = "task"


# What --set reads for a kind whose syntax is not Python's own literal.
_ACCEPTED = {tuple: " (comma-separated integers, e.g. 64,64)", bool: " (true, false, 1 or 0)"}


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
            raise RunError(f"--set {name}: {text!r} is not a valid {kind.__name__}"
                           f"{_ACCEPTED.get(kind, '')}") from None
    return values


def merge_overrides(flags: dict, assignments: dict, flag_names: Optional[dict] = None) -> dict:
    """Named flags' values (None: not given) with --set's: a field given both ways with
    different values is a RunError (neither silently wins); ``flag_names``: field -> flag."""
    merged = dict(flags)
    for name, value in assignments.items():
        given = flags.get(name)
        if given is not None and json.dumps(to_plain(given)) != json.dumps(to_plain(value)):
            flag = (flag_names or {}).get(name, f"--{name}")
            raise RunError(f"{flag} {given} and --set {name}={to_plain(value)} disagree; give one of them")
        merged[name] = value
    return merged


def make_config(task, overrides: dict, start: str = "task") -> tuple[GPSConfig, int]:
    """The task's defaults, then its defaults for the chosen algorithm, then those for
    ``start``, then ``overrides`` (None values ignored) -> (config, iterations).

    "task" for a task without its own initial controllers builds the zero start, so it
    takes the "zero" start's defaults: one start, one set of defaults, by whichever
    name it was asked for."""
    overrides = {k: v for k, v in overrides.items() if v is not None}
    values = dict(task.defaults)
    algorithm = overrides.get("algorithm", values.get("algorithm", GPSConfig.algorithm))
    values.update(getattr(task, "algorithm_defaults", {}).get(algorithm, {}))
    values.update(getattr(task, "start_defaults", {}).get(resolve_start(task, start), {}))
    values.update(overrides)
    iterations = int(values.pop("iterations"))
    if iterations < 1:
        raise RunError(f"iterations must be positive, got {iterations}")
    try:
        return GPSConfig(**values), iterations
    except (TypeError, ValueError) as error:
        raise RunError(str(error)) from None


# The fields of a run record (run.json) besides its config and iteration count: each
# chooses the conditions a run trains and is scored on, or its start.
IDENTITY_FIELDS = ("task", "seed", "start", "test_conditions", "validation_conditions")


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
    start: str = "task"  # initial local controllers: see START_CHOICES

    @property
    def identity(self) -> dict:
        """What made the run's states beside its config (whose arrays and shapes the
        checkpoint holds itself): kept in every checkpoint's seal, so that a restore
        refuses a run record that says otherwise."""
        record = self.record
        identity = {name: record[name] for name in IDENTITY_FIELDS}
        # The static config fields have no array in the checkpoint, and some change no
        # shape either (condition_sampling: other training conditions of the same shape).
        static = {f.name for f in dataclasses.fields(GPSConfig) if not f.metadata.get("pytree_node", True)}
        identity.update({f"config.{name}": value for name, value in record["config"].items() if name in static})
        return json.loads(json.dumps({name: to_plain(value) for name, value in identity.items()}))  # as the seal holds it

    @property
    def record(self) -> dict:
        return {"task": self.task.name, "seed": self.seed, "iterations": self.iterations, "start": self.start,
                "test_conditions": int(self.test_conditions.shape[0]),
                "validation_conditions": int(self.validation_conditions.shape[0]),
                "config": self.config.to_dict()}


# Where the local controllers start: "task" = the task's own start (Task.initial_controllers;
# zero gains where it has none), "zero" = the thesis' start, K = 0 and k = 0 (zero torque)
# with noise init_var I, or a name from the task's ``starts`` (finger: "pd").
START_CHOICES = ("task", "zero")


def start_choices(task: Task) -> tuple:
    return START_CHOICES + tuple(task.starts)


def resolve_start(task: Task, start: str) -> str:
    """The start that ``start`` builds: "task" is "zero" where the task has no
    initial controllers of its own; every other name is itself."""
    if start == "task" and getattr(task, "initial_controllers", None) is None:
        return "zero"
    return start
