"""A run's directory and its files: run.json, metrics.jsonl, checkpoints/, best/.

A run directory holds
  run.json        what produced it (task, seed, config, iteration count), written first
  metrics.jsonl   one JSON object per finished iteration
  learning_curve.png  cost and the task's headline metric per iteration (thesis Fig. 11;
                  gpsjax.report draws it)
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

Here: creating and reopening a directory (``prepare_directory``), the settings to resume
a run with (``resume_settings``), the resume step, reading and repairing metrics.jsonl,
and choosing, saving and repairing best/. The loop that writes an iteration's files is
``gpsjax.experiment.record_iteration``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
from typing import Optional

import numpy as np

from gpsjax import checkpoint
from gpsjax.config import GPSConfig, to_plain
from gpsjax.gps import place_state
from gpsjax.run_config import Run, RunError, TaskSource, resolve_task


RUN_RECORD = "run.json"
METRICS = "metrics.jsonl"
PLOT = "learning_curve.png"
CHECKPOINTS = "checkpoints"
BEST = "best"
BEST_RECORD = "best.json"


def is_run_directory(directory: str) -> bool:
    """Whether ``directory`` holds a run (its run.json)."""
    return os.path.exists(os.path.join(directory, RUN_RECORD))


def warn(message: str) -> None:
    """One line on stderr: something was repaired or is suspect, and the run goes on."""
    print(f"warning: {message}", file=sys.stderr, flush=True)


def _plain(value):
    return json.loads(json.dumps(to_plain(value)))


def resume_settings(directory: str, tasks: TaskSource, task: Optional[str] = None, seed: Optional[int] = None,
                    overrides: Optional[dict] = None, test_conditions: Optional[int] = None,
                    validation_conditions: Optional[int] = None, flags: Optional[dict] = None,
                    start: Optional[str] = None) -> dict:
    """The settings to resume ``directory``'s run with, from its run.json, so that no
    original flag has to be retyped. A value given (not None) must agree with the stored
    one, else RunError naming the field and the flag that set it (``flags``: field ->
    flag, default ``--set FIELD``): a different config is a different run. Only
    ``iterations`` may differ (to extend a run); not given, the stored count is kept.

    ``tasks``: the stored task's Task, or a resolver name -> Task (``tasks.get``); ``task``:
    the task name given on the command line, if any, checked like the other values.

    Returns build_run's keyword arguments: task (the Task), seed, overrides,
    test_conditions, validation_conditions, start."""
    record = checkpoint.read_sidecar(os.path.join(directory, RUN_RECORD))
    flags = flags or {}
    try:
        stored_config = GPSConfig.from_dict(record["config"])
        stored = {"task": record["task"], "seed": int(record["seed"]),
                  "test_conditions": int(record.get("test_conditions", 1)),
                  "validation_conditions": int(record.get("validation_conditions", 0)),
                  "start": str(record.get("start", "task"))}
    except (KeyError, TypeError, ValueError) as error:
        raise RunError(f"run record {os.path.join(directory, RUN_RECORD)} is malformed: {error}") from None
    given = {"task": task, "seed": seed, "test_conditions": test_conditions,
             "validation_conditions": validation_conditions, "start": start}
    values = {f.name: getattr(stored_config, f.name) for f in dataclasses.fields(GPSConfig)}
    for name, value in (overrides or {}).items():
        if value is not None and name != "iterations":
            if name not in values:
                raise RunError(f"unknown config field {name!r}")
            given[name] = value
    for name, value in given.items():
        want = stored[name] if name in stored else values[name]
        if value is not None and _plain(value) != _plain(want):
            flag = flags.get(name, f"--{name.replace('_', '-')}" if name in stored else f"--set {name}")
            raise RunError(f"{directory} holds a run with a different {name} ({_plain(want)!r}, not "
                           f"{_plain(value)!r} from {flag}); drop {flag.split()[0]} to resume it as stored, "
                           f"or choose another --output")
    iterations = (overrides or {}).get("iterations")
    values["iterations"] = int(record.get("iterations", 1)) if iterations is None else iterations
    return {"task": resolve_task(stored["task"], tasks), "seed": stored["seed"], "overrides": values,
            "test_conditions": stored["test_conditions"],
            "validation_conditions": stored["validation_conditions"], "start": stored["start"]}


def prepare_directory(run: Run, resume: bool) -> int:
    """Creates or reopens the run directory; returns the iteration to start from.

    Never overwrites: a directory holding another run is refused unless ``resume`` and
    its record matches this run's task, seed and config (the first field that differs is
    named). A resumed run continues from its last checkpoint; the checkpoints are the
    truth and the rest is repaired to match them, with a one-line warning each: unfinished
    saves are removed, an unsealed last step (killed before its seal) is dropped, later
    and partial metrics lines are dropped, best/ and best.json are rebuilt from the
    metrics where a kill left them behind. A corrupt last checkpoint is refused, naming
    the last intact one: falling back silently would throw iterations away."""
    directory = run.directory
    if os.path.exists(directory) and not os.path.isdir(directory):
        raise RunError(f"{directory} exists and is not a directory")
    if is_run_directory(directory):
        if not resume:
            raise RunError(f"{directory} already holds a run; pass --resume to continue it or choose "
                           f"another --output")
        saved = checkpoint.read_sidecar(os.path.join(directory, RUN_RECORD))
        saved.setdefault("start", "task")  # runs recorded before starts were selectable
        if isinstance(saved.get("config"), dict):
            # A field added to GPSConfig since the run was recorded takes its default, as
            # the checkpoint's restore does (checkpoint._leaf_differences): a run made
            # before an upgrade stays resumable. Unreadable values stay as stored, and the
            # comparison below names them.
            try:
                saved["config"] = _plain(GPSConfig.from_dict(saved["config"]).to_dict())
            except (TypeError, ValueError):
                pass
        mine = run.record
        for key in ("task", "seed", "start", "config", "test_conditions", "validation_conditions"):
            if saved.get(key, 0) != _plain(mine[key]):
                if key == "config" and isinstance(saved.get(key), dict):
                    fields = sorted(k for k in set(saved[key]) | set(mine[key])
                                    if saved[key].get(k) != _plain(mine[key].get(k)))
                    key = f"{key} ({', '.join(f'{k}: {saved[key].get(k)!r} stored' for k in fields)})"
                raise RunError(f"{directory} holds a run with a different {key}; resume it with the same "
                               f"settings or choose another --output")
        step = resume_step(directory)
        if step > run.iterations:
            raise RunError(f"{directory} already ran {step} iterations, more than --iterations {run.iterations}")
        if step > 0:
            _, restored = checkpoint.restore(os.path.join(directory, CHECKPOINTS), run.state, step)
            run.state = place_state(restored)
        rows = repair_metrics(directory, step)
        note = reconcile_best(directory, run.task, rows)
        if note:
            warn(note)
        checkpoint.write_sidecar(os.path.join(directory, RUN_RECORD), {**saved, "iterations": run.iterations})
        return step
    if resume:
        raise RunError(f"nothing to resume: {directory} holds no run")
    if os.path.isdir(directory) and os.listdir(directory):
        raise RunError(f"{directory} is not empty and holds no run; choose another --output")
    os.makedirs(directory, exist_ok=True)
    checkpoint.write_sidecar(os.path.join(directory, RUN_RECORD), run.record)
    return 0


def resume_step(directory: str) -> int:
    """The checkpoint a resumed run starts from (0: none was finished), after removing
    what a kill left unfinished in checkpoints/; CheckpointError if it is corrupt."""
    checkpoints = os.path.join(directory, CHECKPOINTS)
    removed = checkpoint.remove_unfinished(checkpoints)
    if removed:
        warn(f"removed {len(removed)} unfinished checkpoint save(s) in {checkpoints} ({', '.join(removed)}): "
             f"the run was stopped while saving")
    step = checkpoint.latest_step(checkpoints)
    if step is None:
        return 0
    reason = checkpoint.check(checkpoints, step)
    if reason == checkpoint.NOT_SEALED and (checkpoint.is_sealed(checkpoints) or checkpoint.steps(checkpoints) == [step]):
        # Orbax had finished it but the seal was not written: the run was killed in between.
        shutil.rmtree(os.path.join(checkpoints, str(step)))
        warn(f"dropped checkpoint {step} in {checkpoints}: the run was stopped before it was sealed; "
             f"iteration {step} runs again")
        return resume_step(directory)
    if reason == checkpoint.NOT_SEALED:
        warn(f"the checkpoints in {checkpoints} carry no checksums (written by an older gpsjax): "
             f"resuming from {step} unverified")
    elif reason is not None:
        raise checkpoint.CheckpointError(checkpoint.corrupt_message(checkpoints, step, reason))
    return step


def _parse_metrics(path: str) -> tuple[list[dict], bool]:
    """The rows of a metrics file and whether its last line was partial (dropped: the
    process died while writing it). Any other unreadable line is a RunError naming it."""
    with open(path) as handle:
        lines = handle.read().split("\n")
    numbered = [(number, line) for number, line in enumerate(lines, 1) if line.strip()]
    rows, partial = [], False
    for index, (number, line) in enumerate(numbered):
        try:
            row = json.loads(line)
            if not isinstance(row, dict) or not isinstance(row.get("iteration"), int):
                raise ValueError("no iteration")
        except ValueError as error:
            if index == len(numbered) - 1:
                partial = True
                break
            raise RunError(f"{path} line {number} is unreadable ({error}); remove that line or the run") from None
        rows.append(row)
    return rows, partial


def repair_metrics(directory: str, iterations: int) -> list[dict]:
    """Keeps the metrics rows of the first ``iterations`` iterations (the checkpointed
    ones) and returns them; a partial last line is dropped with a warning naming the file.
    RunError if a checkpointed iteration has no row (the file was edited or lost)."""
    path = os.path.join(directory, METRICS)
    rows, partial = _parse_metrics(path) if os.path.exists(path) else ([], False)
    if partial:
        warn(f"dropped the partial last line of {path}: the run was stopped while writing it")
    kept = [row for row in rows if row["iteration"] < iterations]
    if [row["iteration"] for row in kept] != list(range(iterations)):
        have = sorted({row["iteration"] + 1 for row in kept})
        raise RunError(f"{path} lacks rows of iterations its checkpoints hold (checkpoint {iterations}; "
                       f"rows for iterations {have or 'none'}); restore the file or start a new run")
    if partial or len(kept) != len(rows):
        with open(path + ".tmp", "w") as handle:
            handle.writelines(json.dumps(row) + "\n" for row in kept)
        os.replace(path + ".tmp", path)
    return kept


def read_metrics(directory: str) -> list[dict]:
    """The metrics rows of a run (a partial last line, from a process killed while
    writing it, left out: a resume drops it for good)."""
    path = os.path.join(directory, METRICS)
    if not os.path.exists(path):
        return []
    return _parse_metrics(path)[0]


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
    if not os.path.exists(path):
        return None
    record = checkpoint.read_sidecar(path)
    if not isinstance(record, dict) or not isinstance(record.get("iteration"), int) or "score" not in record:
        raise checkpoint.CheckpointError(f"{path} is malformed: {record!r}"[:200])
    return record


def best_row(rows: list[dict], directory: Optional[str]) -> Optional[dict]:
    """The metrics row of the iteration best/ holds, as ``directory``'s best.json names it
    (the one record of the choice, so table, plot and best/ cannot disagree); None if
    there is no directory, no best.json or no such row."""
    record = read_best(directory) if directory is not None else None
    if record is None:
        return None
    matching = [r for r in rows if r["iteration"] == record["iteration"]]
    return matching[0] if matching else None


def save_best(directory: str, step: int, score: float) -> None:
    """Makes checkpoint ``step`` the run's best: a verified copy into best/ (the same
    bytes as checkpoints/, no second serialisation), best.json naming it (atomically),
    then the previous best step removed."""
    best = os.path.join(directory, BEST)
    checkpoint.copy_step(os.path.join(directory, CHECKPOINTS), step, best)
    checkpoint.write_sidecar(os.path.join(directory, BEST_RECORD), {"iteration": step - 1, "score": score})
    checkpoint.remove_steps(best, keep=step)


def best_choice(task, rows: list[dict]) -> Optional[tuple[int, float]]:
    """(iteration, score) that an uninterrupted run over ``rows`` keeps as its best: the
    first strictly lowest finite validation score; None if none is finite."""
    chosen, best = None, np.inf
    for row in rows:
        score = validation_score(task, row)
        if score < best:
            chosen, best = (row["iteration"], score), score
    return chosen


def reconcile_best(directory: str, task, rows: list[dict]) -> Optional[str]:
    """Makes best/ and best.json hold what an uninterrupted run over ``rows`` (the
    checkpointed iterations' metrics) would hold, after a kill between or during their
    writes, or a corrupt best/; returns a line saying what was repaired, or None.

    Derived from the metrics, not from best.json: a kill after the checkpoint but before
    best/ leaves an iteration whose better score nothing else remembers."""
    best = os.path.join(directory, BEST)
    record_path = os.path.join(directory, BEST_RECORD)
    removed = checkpoint.remove_unfinished(best)
    choice = best_choice(task, rows)
    if choice is None:
        stale = os.path.exists(record_path) or checkpoint.steps(best)
        if os.path.exists(record_path):
            os.remove(record_path)
        shutil.rmtree(best, ignore_errors=True)
        return (f"removed {BEST}/ and {BEST_RECORD} of {directory}: no checkpointed iteration has a "
                f"finite validation score") if stale else None
    iteration, score = choice
    step = iteration + 1
    try:
        record = read_best(directory)
    except checkpoint.CheckpointError:
        record = None
    sealed = checkpoint.is_sealed(best) or checkpoint.is_sealed(os.path.join(directory, CHECKPOINTS))
    intact = checkpoint.check(best, step) is None or (not sealed and os.path.isdir(os.path.join(best, str(step))))
    if record == {"iteration": iteration, "score": score} and intact and checkpoint.steps(best) == [step]:
        return None
    save_best(directory, step, score)
    why = "an unfinished save removed, " if removed else ""
    return (f"repaired {BEST}/ and {BEST_RECORD} of {directory} ({why}the run was stopped while writing them or "
            f"best/ was damaged): they now hold iteration {step}, the best validation score so far")
