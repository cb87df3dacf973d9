"""A run's directory and its files: run.json, metrics.jsonl, checkpoints/, best/.

A run directory holds
  run.json        what produced it (task, seed, config, iteration count), written first
  metrics.jsonl   one JSON object per finished iteration (its ``iteration`` counts from 0,
                  the console's from 1)
  .lock           while a process writes the run (RunLock)
  learning_curve.png  cost and the task's headline metric per iteration (thesis Fig. 11;
                  gpsjax.run.report draws it)
  checkpoints/    orbax checkpoints of the full GPS state, one per iteration
  best/           the checkpoint of the iteration whose policy did best on the validation
                  conditions (held out from training and from the unseen test set): a
                  verified copy of that step of checkpoints/
  best.json       which iteration best/ holds and its validation score, written after it;
                  the one record of the choice (summary, plot and evaluate --best read it)
Every checkpoint is sealed with checksums (gpsjax.run.checkpoint). A resumed run repairs
whatever a kill at any point left behind (unfinished saves, a partial metrics line, a
best/ or best.json one step behind), so the files always agree with each other and with
an uninterrupted run.

Here: creating and reopening a directory (``prepare_directory``), the settings to resume
a run with (``resume_settings``), the resume step, reading and repairing metrics.jsonl,
and choosing, saving and repairing best/. The loop that writes an iteration's files is
``gpsjax.run.experiment.record_iteration``.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import shutil
import socket
import sys
import time
from typing import Optional

import numpy as np

from gpsjax.run import checkpoint
from gpsjax.iteration.config import GPSConfig, to_plain
from gpsjax.iteration.gps import place_state
from gpsjax.run.run_config import Run, RunError, RunSettings, TaskSource, resolve_task


RUN_RECORD = "run.json"
METRICS = "metrics.jsonl"
PLOT = "learning_curve.png"
CHECKPOINTS = "checkpoints"
BEST = "best"
BEST_RECORD = "best.json"
LOCK = ".lock"  # held (fcntl.flock) while a process writes the run; names its holder


def is_run_directory(directory: str) -> bool:
    """Whether ``directory`` holds a run (its run.json)."""
    return os.path.exists(os.path.join(directory, RUN_RECORD))


def warn(message: str) -> None:
    """One line on stderr: something was repaired or is suspect, and the run goes on."""
    print(f"warning: {message}", file=sys.stderr, flush=True)


class RunLock:
    """An exclusive lock on a run directory for as long as one process writes it, so two
    writers (two ``--resume`` of one run) cannot interleave their iterations.

    ``fcntl.flock`` on DIR/.lock, which holds who took it (pid, host, time) for the
    refusal to name; the kernel lets it go when the process dies, even by kill -9, so a
    stale file never blocks a resume. The file is removed on release."""

    def __init__(self, directory: str):
        self.path = os.path.join(directory, LOCK)
        self._handle = None

    def acquire(self) -> "RunLock":
        while True:
            handle = open(self.path, "a+")
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                handle.seek(0)
                holder = handle.read().strip() or "another process"
                handle.close()
                raise RunError(f"{os.path.dirname(self.path)} is being written by {holder}; wait for it to end "
                               f"or choose another --output") from None
            # The holder before us may have removed the file between our open and our lock:
            # then we hold a lock on a file nobody else can see. Start over on the new one.
            try:
                same = os.stat(self.path).st_ino == os.fstat(handle.fileno()).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            handle.close()
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()} on {socket.gethostname()} since "
                     f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        handle.flush()
        self._handle = handle
        return self

    def release(self) -> None:
        if self._handle is not None:
            try:
                # Only our own file: a failed start may have removed the directory with it,
                # and another writer may since hold a new one under the same name.
                if os.stat(self.path).st_ino == os.fstat(self._handle.fileno()).st_ino:
                    os.remove(self.path)
            except OSError:
                pass
            self._handle.close()  # closing drops the flock
            self._handle = None

    def __enter__(self) -> "RunLock":
        return self if self._handle is not None else self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def lock_directory(directory: str) -> RunLock:
    """Creates ``directory`` if needed and locks it for this process (RunLock); RunError,
    one line, when another process holds it or the directory cannot be made or written
    (a file in the way, a read-only file system, no permission)."""
    if os.path.exists(directory) and not os.path.isdir(directory):
        raise RunError(f"{directory} exists and is not a directory")
    try:
        os.makedirs(directory, exist_ok=True)
        return RunLock(directory).acquire()
    except OSError as error:
        raise RunError(f"cannot write the run directory {directory}: "
                       f"{error.strerror or error} ({error.filename or directory})") from None


def holds_nothing(directory: str) -> bool:
    """Whether ``directory`` is empty but for a run lock (a missing one counts as empty)."""
    return not os.path.isdir(directory) or not [name for name in os.listdir(directory) if name != LOCK]


def remove_if_created_and_empty(directory: str, created: bool) -> None:
    """Removes ``directory`` where this start made it (``created``) and it holds nothing
    but the lock: a refused or failed start leaves no empty directory behind."""
    if created and os.path.isdir(directory) and holds_nothing(directory):
        shutil.rmtree(directory, ignore_errors=True)


def finished_nothing(directory: str) -> bool:
    """Whether a run directory holds no finished iteration: no checkpoint, no best/ or
    best.json and no metrics row (a start that failed or was stopped before its first
    iteration ended)."""
    if checkpoint.steps(os.path.join(directory, CHECKPOINTS)) or checkpoint.steps(os.path.join(directory, BEST)):
        return False
    if os.path.exists(os.path.join(directory, BEST_RECORD)):
        return False
    path = os.path.join(directory, METRICS)
    return not os.path.exists(path) or not open(path).read().strip()


def discard_unstarted(directory: str, created: bool) -> bool:
    """After a start that failed before its first iteration finished: removes what it
    wrote (run.json, an empty checkpoints/, the directory itself if ``created`` and now
    empty), so the corrected command into the same --output is not refused. Touches
    nothing of a run that finished an iteration. Returns whether anything was removed."""
    if not is_run_directory(directory) or not finished_nothing(directory):
        return False
    for name in (RUN_RECORD, METRICS, PLOT):
        path = os.path.join(directory, name)
        if os.path.isfile(path):
            os.remove(path)
    for name in (CHECKPOINTS, BEST):
        path = os.path.join(directory, name)
        if os.path.isdir(path) and not checkpoint.steps(path):
            shutil.rmtree(path, ignore_errors=True)
    remove_if_created_and_empty(directory, created)
    return True


def _plain(value):
    return json.loads(json.dumps(to_plain(value)))


MAX_SEED = 2 ** 32 - 1  # as train.py's --seed: a JAX PRNG key holds 32 bits a word
# A run record's fields besides its config: (default for a record from before the field
# existed, smallest value). Each is an int.
_COUNTS = {"iterations": (1, 1), "test_conditions": (1, 1), "validation_conditions": (0, 0)}


def read_run_record(path: str) -> dict:
    """A run record (run.json) read and checked: {"task", "start": str, "seed",
    "iterations", "test_conditions", "validation_conditions": int, "config": GPSConfig}.
    CheckpointError where the file is missing or unreadable, RunError naming the first
    field that is missing or of the wrong type or range (an edited file: a seed of 1.5 or
    "3" would otherwise be rounded or parsed into another run without a word)."""
    record = checkpoint.read_sidecar(path)

    def malformed(why: str) -> RunError:
        return RunError(f"run record {path} is malformed: {why}")

    if not isinstance(record, dict):
        raise malformed("it holds no mapping")

    def integer(name: str, default, smallest: int, largest: Optional[int] = None) -> int:
        value = record.get(name, default)
        if value is None or isinstance(value, bool) or not isinstance(value, int):
            raise malformed(f"{name} is {value!r}, not an integer" if name in record else f"it has no {name}")
        if value < smallest or (largest is not None and value > largest):
            raise malformed(f"{name} is {value}, outside [{smallest}, {largest if largest is not None else 'inf'}]")
        return value

    stored = {"seed": integer("seed", None, 0, MAX_SEED)}
    stored.update({name: integer(name, default, smallest) for name, (default, smallest) in _COUNTS.items()})
    for name, default in (("task", None), ("start", "task")):
        value = record.get(name, default)
        if not isinstance(value, str):
            raise malformed(f"{name} is {value!r}, not a name" if name in record else f"it has no {name}")
        stored[name] = value
    if "config" not in record:
        raise malformed("it has no config")
    try:
        stored["config"] = GPSConfig.from_dict(record["config"])
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise malformed(f"config: {error}") from None
    return stored


def resume_settings(directory: str, tasks: TaskSource, task: Optional[str] = None, seed: Optional[int] = None,
                    overrides: Optional[dict] = None, test_conditions: Optional[int] = None,
                    validation_conditions: Optional[int] = None, flags: Optional[dict] = None,
                    start: Optional[str] = None) -> RunSettings:
    """The settings to resume ``directory``'s run with, from its run.json, so that no
    original flag has to be retyped. A value given (not None) must agree with the stored
    one, else RunError naming the field and the flag that set it (``flags``: field ->
    flag, default ``--set FIELD``): a different config is a different run. Only
    ``iterations`` may differ (to extend a run); not given, the stored count is kept.

    ``tasks``: the stored task's Task, or a resolver name -> Task (``tasks.get``); ``task``:
    the task name given on the command line, if any, checked like the other values.

    Returns the stored settings, the task resolved to its Task."""
    flags = flags or {}
    stored = read_run_record(os.path.join(directory, RUN_RECORD))
    stored_config, stored_iterations = stored.pop("config"), stored.pop("iterations")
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
    values["iterations"] = stored_iterations if iterations is None else iterations
    return RunSettings(task=resolve_task(stored["task"], tasks, os.path.join(directory, RUN_RECORD)),
                       seed=stored["seed"], overrides=values,
                       test_conditions=stored["test_conditions"],
                       validation_conditions=stored["validation_conditions"], start=stored["start"])


def prepare_directory(run: Run, resume: bool) -> int:
    """Creates or reopens the run directory; returns the iteration to start from.

    Never overwrites: a directory holding another run is refused unless ``resume`` and
    its record matches this run's task, seed and config (the first field that differs is
    named); only a run that never finished an iteration (a failed or stopped start) is
    replaced, with a warning. A resumed run continues from its last checkpoint whose
    iterations all have their metrics rows; the checkpoints are the truth and the rest is
    repaired to match them, with a one-line warning each: unfinished saves are removed,
    an unsealed last step (killed before its seal) is dropped, later, duplicate and
    unreadable metrics lines are dropped (a checkpoint whose rows are gone is dropped
    too, and its iterations run again), best/ and best.json are rebuilt from the metrics
    where a kill left them behind. A corrupt last checkpoint is refused, naming the last
    intact one, and so are metrics without any checkpoint: falling back silently would
    throw iterations away. Call it holding the directory's lock (``lock_directory``)."""
    directory = run.directory
    if os.path.exists(directory) and not os.path.isdir(directory):
        raise RunError(f"{directory} exists and is not a directory")
    misplaced = _of_the_wrong_kind(directory)
    if misplaced:
        raise RunError(f"{misplaced}: the run writes it; move it away or choose another --output")
    if is_run_directory(directory) and not resume and finished_nothing(directory):
        warn(f"replacing the record of a run in {directory} that never finished an iteration")
        discard_unstarted(directory, created=False)
    if is_run_directory(directory):
        if not resume:
            raise RunError(f"{directory} already holds a run; pass --resume to continue it or choose "
                           f"another --output")
        saved = checkpoint.read_sidecar(os.path.join(directory, RUN_RECORD))
        saved.setdefault("start", "task")  # runs recorded before starts were selectable
        if isinstance(saved.get("config"), dict):
            # A field added to GPSConfig since the run was recorded takes its default (or,
            # where that default changed since, GPSConfig.from_dict's RECORDED_BEFORE value), as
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
        def restore(step: int) -> None:
            _, restored = checkpoint.restore(os.path.join(directory, CHECKPOINTS), run.state, step, run.identity)
            run.state = place_state(restored)

        step, rows = repair_metrics(directory, resume_step(directory), run.iterations, restore)
        note = reconcile_best(directory, run.task, rows)
        if note:
            warn(note)
        _write_record(directory, {**saved, "iterations": run.iterations})
        return step
    if resume:
        raise RunError(f"nothing to resume: {directory} holds no run")
    if not holds_nothing(directory):
        raise RunError(f"{directory} is not empty and holds no run; choose another --output")
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError as error:
        raise RunError(f"cannot create the run directory {directory}: {error.strerror or error}") from None
    _write_record(directory, run.record)
    return 0


def _of_the_wrong_kind(directory: str) -> Optional[str]:
    """"PATH is a directory, not a file" (or the reverse) for the first of the run's own
    files and folders in ``directory`` that exists as the other kind, else None: found
    before an iteration, not as a traceback when its files are written."""
    for names, is_kind, kind, other in (((RUN_RECORD, METRICS, PLOT, BEST_RECORD), os.path.isfile, "a file",
                                         "a directory"),
                                        ((CHECKPOINTS, BEST), os.path.isdir, "a directory", "a file")):
        for name in names:
            path = os.path.join(directory, name)
            if os.path.lexists(path) and not is_kind(path):
                return f"{path} is {other}, not {kind}"
    return None


def _write_record(directory: str, record: dict) -> None:
    try:
        checkpoint.write_sidecar(os.path.join(directory, RUN_RECORD), record)
    except OSError as error:
        raise RunError(f"cannot write {os.path.join(directory, RUN_RECORD)}: {error.strerror or error}") from None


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


def _numeric(value) -> bool:
    """Whether a metrics value is what a row holds: a number (bool, int, float: NaN too,
    counted apart) or a list of them, nested or not."""
    if isinstance(value, list):
        return all(_numeric(item) for item in value)
    return isinstance(value, (bool, int, float))


def _parse_metrics(path: str) -> tuple[list[dict], list[int], bool]:
    """The readable rows of a metrics file, the numbers of its unreadable lines but the
    last, and whether the last line was unreadable (a process died while writing it). A
    line that is JSON but holds a value no iteration writes (a string, null, an object)
    is unreadable too: the tables, the plot and the choice of best/ would fail on it."""
    with open(path) as handle:
        lines = handle.read().split("\n")
    numbered = [(number, line) for number, line in enumerate(lines, 1) if line.strip()]
    rows, unreadable, cut = [], [], []
    for number, line in numbered:
        try:
            row = json.loads(line)
        except ValueError:
            unreadable.append(number)
            cut.append(number)
            continue
        if (not isinstance(row, dict) or not isinstance(row.get("iteration"), int)
                or not all(_numeric(value) for value in row.values())):
            unreadable.append(number)
            continue
        rows.append(row)
    # Only a last line that is not even JSON is one a kill cut short.
    partial = bool(numbered) and cut[-1:] == [numbered[-1][0]]
    return rows, unreadable[:-1] if partial else unreadable, partial


def repair_metrics(directory: str, step: int, iterations: Optional[int] = None,
                   restore=None) -> tuple[int, list[dict]]:
    """Makes metrics.jsonl hold one row for each of the first iterations and returns (the
    step to resume from, those rows): ``step`` (the last intact checkpoint) when the rows
    of iterations 1..step are all there, else the last checkpoint up to which they are,
    the later checkpoints dropped so that their iterations run again (with one seed, the
    same numbers). Unreadable, duplicate and later lines are dropped; each repair is a
    warning naming the file.

    Nothing is removed before the step to go back to is known to be good: it must be
    sealed and intact, within ``iterations`` (the run's count, if given), and ``restore``
    (called with it, if given) must succeed. RunError, with every file as it was, if rows
    exist without any checkpoint beyond the one row a kill before the first checkpoint
    leaves (checkpoints/ was removed: resuming would silently start over), if best/ or
    best.json exist without a checkpoint, or if the step to go back to is missing or
    corrupt."""
    path = os.path.join(directory, METRICS)
    checkpoints = os.path.join(directory, CHECKPOINTS)
    rows, unreadable, partial = _parse_metrics(path) if os.path.exists(path) else ([], [], False)
    first = {}
    for row in rows:
        first.setdefault(row["iteration"], row)
    have = 0
    while have in first:
        have += 1
    if step == 0:
        best_left = os.path.exists(os.path.join(directory, BEST_RECORD)) or checkpoint.steps(
            os.path.join(directory, BEST))
        # A kill between iteration 1's metrics line and its checkpoint leaves that one row.
        if len(first) > 1 or best_left or (first and 0 not in first):
            what = f"metrics of {len(first)} iteration(s)" if first else f"{BEST}/"
            raise RunError(f"{directory} holds {what} but no checkpoint in {checkpoints}: the run cannot "
                           f"continue; move {METRICS} and {BEST}/ away to start it over, or choose another "
                           f"--output")
    back = step
    if have < step:
        back = max([s for s in checkpoint.steps(checkpoints) if s <= have], default=0)
        if back == 0:  # going back to nothing would delete every checkpoint
            raise RunError(f"{path} lacks the row of iteration {have + 1} and no checkpoint before it is left "
                           f"to go back to; restore the file or start a new run")
        reason = checkpoint.check(checkpoints, back)
        if reason is not None and not (reason == checkpoint.NOT_SEALED and not checkpoint.is_sealed(checkpoints)):
            raise RunError(f"{path} lacks the row of iteration {have + 1}, and checkpoint {back}, the one to go "
                           f"back to, is corrupt ({reason}); restore the file or start a new run")
    if iterations is not None and back > iterations:
        raise RunError(f"{directory} already ran {back} iterations, more than --iterations {iterations}")
    if restore is not None and back > 0:
        restore(back)
    # Only now, with the step to go back to known good, is anything changed.
    if partial:
        warn(f"dropped the unreadable last line of {path} (the run was stopped while writing it)")
    if unreadable:
        warn(f"dropped unreadable line(s) {', '.join(map(str, unreadable))} of {path}")
    if len(first) < len(rows):
        warn(f"dropped {len(rows) - len(first)} repeated line(s) of {path} (two processes wrote the run)")
    if step == 0 and first:
        warn(f"dropped the metrics line of iteration 1 in {path}: the run was stopped before its checkpoint "
             f"was written")
    if back < step:
        for later in checkpoint.steps(checkpoints):
            if later > back:
                checkpoint.discard(checkpoints, later, "rollback")
        again = f"iteration {step} runs" if back + 1 == step else f"iterations {back + 1}..{step} run"
        warn(f"{path} lacks the row of iteration {have + 1}: went back to checkpoint {back}; {again} again")
    kept = [first[i] for i in range(back)]
    if kept != rows or unreadable or partial:
        with open(path + ".tmp", "w") as handle:
            handle.writelines(json.dumps(row) + "\n" for row in kept)
        os.replace(path + ".tmp", path)
    return back, kept


def read_metrics(directory: str) -> list[dict]:
    """The metrics rows of a run (an unreadable last line, from a process killed while
    writing it, left out: a resume drops it for good)."""
    path = os.path.join(directory, METRICS)
    if not os.path.exists(path):
        return []
    rows, unreadable, _ = _parse_metrics(path)
    if unreadable:
        raise RunError(f"{path} line {unreadable[0]} is unreadable; --resume repairs the file")
    return rows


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
    record = checkpoint.read_sidecar(path, "best-iteration record")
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
    finished = set(checkpoint.steps(os.path.join(directory, CHECKPOINTS)))
    held = {s for s in checkpoint.steps(best) if checkpoint.check(best, s) is None}  # best/'s intact steps
    # A run with --keep-checkpoints deleted its older steps (all but the one best/ holds): a
    # row whose step is in neither place cannot be served, so the choice is among the rest.
    kept = finished | held
    servable = [row for row in rows if row["iteration"] + 1 in kept]
    choice = best_choice(task, servable)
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
    intact = step in held or (not sealed and os.path.isdir(os.path.join(best, str(step))))
    if record == {"iteration": iteration, "score": score} and intact and checkpoint.steps(best) == [step]:
        return None
    if step in finished:
        save_best(directory, step, score)
    else:  # pruned from checkpoints/: best/'s intact copy is the one left
        checkpoint.write_sidecar(record_path, {"iteration": iteration, "score": score})
        checkpoint.remove_steps(best, keep=step)
    why = "an unfinished save removed, " if removed else ""
    among = (f" of the {len(servable)} iterations whose checkpoint is kept" if len(servable) < len(rows) else " so far")
    return (f"repaired {BEST}/ and {BEST_RECORD} of {directory} ({why}the run was stopped while writing them or "
            f"best/ was damaged): they now hold iteration {step}, the best validation score{among}")
