"""Argument parsing shared by the scripts: bad input gets one line and exit status 2."""

from __future__ import annotations

import argparse
import csv
import os
import sys
from typing import Callable, Optional


class OneLineParser(argparse.ArgumentParser):
    def error(self, message):  # argparse would print the whole usage first
        self.fail(message)

    def fail(self, message: str):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        sys.exit(2)


def _integer_at_least(minimum: int, description: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{text!r} must be a {description} integer")
        return value

    return parse


positive_int = _integer_at_least(1, "positive")
non_negative_int = _integer_at_least(0, "non-negative")
MAX_SEED = 2 ** 32 - 1  # a JAX PRNG key holds 32 bits a word; a larger int overflows it


def seed_int(text: str) -> int:
    """A seed: an integer in [0, 2^32 - 1]."""
    value = non_negative_int(text)
    if value > MAX_SEED:
        raise argparse.ArgumentTypeError(f"{text!r} must be at most {MAX_SEED} (a 32-bit seed)")
    return value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive finite number")
    return value


def run_directory(text: str) -> str:
    """argparse type of a RUN_DIR argument: an existing directory (what is in it is checked
    where it is read, e.g. by ``load_run_or_fail``)."""
    if not os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"{text} is not a run directory")
    return text


def run_task_name(run_dir: str) -> str:
    """The task RUN_DIR's run.json names, read before the (slow) rebuild of a run so that a
    script can refuse a run of the wrong task early. The record is checked as every load
    checks it (``run_files.read_run_record``): ``CheckpointError`` where the file is missing
    or unreadable, ``RunError`` where it is malformed."""
    from gpsjax.run import run_files

    return run_files.read_run_record(os.path.join(run_dir, run_files.RUN_RECORD))["task"]


def unwritable_reason(path: str) -> Optional[str]:
    """Why a new file at ``path`` could not be written (its directory missing, not a
    directory, read-only, no permission), or None where it can: checked before the work
    that produces it, so a render or an evaluation is not lost at its end. Tried with a
    probe file, which answers for a read-only file system and for root alike."""
    import tempfile

    directory = os.path.dirname(os.path.abspath(path))
    if os.path.exists(directory) and not os.path.isdir(directory):
        return f"{directory} is a file, not a directory"
    if not os.path.isdir(directory):
        return f"its directory {directory} does not exist"
    try:
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".gpsjax-probe-"):
            pass
    except OSError as error:
        return f"its directory {directory} is not writable ({error.strerror or error})"
    return None


def directory_problem(flag: str, path: str, probe: str) -> Optional[str]:
    """Why ``flag``'s directory ``path`` could not be made (with its parents, as
    ``os.makedirs`` makes them) or take a new file ``probe``, or None: asked before the work
    that fills it, so that hours of training or profiling do not end in a traceback. Where
    ``path`` is missing, the nearest directory above it that exists is probed. Whether an
    existing directory's contents are in the way is the caller's to say."""
    if not path.strip():
        return f"{flag} is empty"
    if os.path.exists(path):
        if not os.path.isdir(path):
            return f"{flag} {path} exists and is not a directory"
        nearest = path
    else:
        nearest = os.path.dirname(os.path.abspath(path))
        while not os.path.exists(nearest):
            nearest = os.path.dirname(nearest)
        if not os.path.isdir(nearest):
            return f"{flag} {path} cannot be made: {nearest} is not a directory"
    reason = unwritable_reason(os.path.join(nearest, probe))
    return None if reason is None else f"{flag} {path} cannot be written: {reason}"


def new_file_problem(flag: str, path: Optional[str]) -> Optional[str]:
    """Why ``flag``'s ``path`` cannot become a new file (empty, already there, or
    ``unwritable_reason``), or None (also where the flag was not given): asked before the
    work whose result the file holds, never after."""
    if path is None:
        return None
    if not path.strip():
        return f"{flag} needs a file name"
    if os.path.exists(path):
        return f"{path} already exists; choose another {flag} file"
    reason = unwritable_reason(path)
    return None if reason is None else f"{flag} {path} cannot be written: {reason}"


def add_compile_cache_argument(parser: argparse.ArgumentParser) -> None:
    """--compile-cache, the same for every script that compiles a GPS program: the first
    compile of a finger program takes a minute or more on a CPU, a cached one seconds.
    Pass its value to gpsjax.run.experiment.enable_compile_cache."""
    parser.add_argument("--compile-cache", metavar="DIR",
                        help="persistent XLA compilation cache, so a rerun with the same shapes skips "
                             "compiling (default $GPSJAX_COMPILE_CACHE or ~/.cache/gpsjax/xla; '' disables)")


def trace_cache_default(environ=None) -> bool:
    """Whether a script keeps traced programs beside the compile cache unless told: on
    unless GPSJAX_TRACE_CACHE=0 (train.py's --trace-cache default; plot_touch reads the
    programs train.py stored the same way)."""
    return (os.environ if environ is None else environ).get("GPSJAX_TRACE_CACHE", "1") != "0"


DETERMINISTIC_FLAG = "--xla_gpu_deterministic_ops"


def set_deterministic_gpu_ops(enabled: bool, environ=None) -> str:
    """Puts ``--xla_gpu_deterministic_ops=true|false`` into XLA_FLAGS (``environ``:
    os.environ by default) and returns the new value.

    Without it, GPU reductions (atomics, autotuned kernels) may sum in a different order
    on every run, so two runs with one seed on one GPU drift apart from the first
    iteration. XLA reads XLA_FLAGS once, when its first backend starts: call this before
    anything runs a JAX computation. Other flags in XLA_FLAGS are kept; an earlier setting
    of this one is replaced, so the command-line choice is the one in force. The CPU
    backend ignores it (CPU runs repeat bit for bit without it)."""
    environ = os.environ if environ is None else environ
    kept = [flag for flag in environ.get("XLA_FLAGS", "").split()
            if flag.split("=", 1)[0] != DETERMINISTIC_FLAG]
    environ["XLA_FLAGS"] = " ".join(kept + [f"{DETERMINISTIC_FLAG}={'true' if enabled else 'false'}"])
    return environ["XLA_FLAGS"]


def _write_new(path: str, suffix: str, write) -> None:
    """``write(handle)`` into a file that must not exist yet (never overwrites a result),
    whole or not at all: a temporary file beside it, linked into place, so a reader never
    finds half a table (FileExistsError where the file appeared meanwhile)."""
    import tempfile

    directory = os.path.dirname(os.path.abspath(path))
    with tempfile.NamedTemporaryFile("w", dir=directory, prefix=".gpsjax-", suffix=suffix, delete=False,
                                     newline="") as handle:
        try:
            write(handle)
        except BaseException:
            os.unlink(handle.name)
            raise
    try:
        os.link(handle.name, path)
    finally:
        os.unlink(handle.name)


def write_new_csv(path: str, rows: list[dict]) -> None:
    """Writes rows to a file that must not exist yet, whole or not at all (``_write_new``)."""
    def write(handle):
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)

    _write_new(path, ".csv", write)


def write_new_json(path: str, record: dict) -> None:
    """Writes ``record`` as JSON to a file that must not exist yet, whole or not at all
    (``_write_new``); a value that is not finite is written as null, which every JSON
    reader takes (NaN is no JSON)."""
    import json
    import math

    def finite(value):
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, dict):
            return {key: finite(item) for key, item in value.items()}
        if isinstance(value, (list, tuple)):
            return [finite(item) for item in value]
        return value

    def write(handle):
        json.dump(finite(record), handle, indent=1, allow_nan=False)
        handle.write("\n")

    _write_new(path, ".json", write)


def load_run_or_fail(parser: OneLineParser, run_dir: str, best: bool, compile_cache, after=None):
    """A saved run (its latest checkpoint, best/ with ``best``, or the checkpoint after
    ``after`` iterations) with the compile cache on, or the parser's one-line error for a
    bad run directory or checkpoint."""
    import tasks
    from gpsjax.run import experiment, run_config
    from gpsjax.run.checkpoint import CheckpointError

    try:
        experiment.enable_compile_cache(compile_cache)
        return experiment.load_run(run_dir, tasks.get, best=best, after=after)
    except (run_config.RunError, CheckpointError) as error:
        parser.fail(str(error))


class Heartbeat:
    """While the block runs, says on ``stream`` how long it has been at ``what``: in place
    every ``tty_every`` s on a terminal, as a line every ``log_every`` s elsewhere (a log),
    so that a compile of minutes cannot be taken for a hang and no phase of a run is silent
    for more than 10 s. Silent if the block ends before the first beat. ``beat``, when
    given, is called at each beat instead of printing (train.py redraws its progress bar,
    whose elapsed time then moves during an iteration)."""

    def __init__(self, what: str, stream=None, tty_every: float = 2.0, log_every: float = 10.0,
                 beat: Optional[Callable[[], object]] = None):
        import threading

        self.what, self.stream, self.callback = what, stream or sys.stderr, beat
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every = tty_every if self.tty else log_every
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self.beats = 0

    def _beat(self) -> None:
        import time

        began = time.perf_counter()
        while not self._stop.wait(self.every):
            self.beats += 1
            if self.callback is not None:
                self.callback()
                continue
            text = f"  {self.what}: {time.perf_counter() - began:.0f} s so far"
            print(f"\r{text}" if self.tty else text, end="" if self.tty else "\n", file=self.stream, flush=True)

    def start(self) -> "Heartbeat":
        self._thread.start()
        return self

    def stop(self) -> None:
        """Ends the beats; a second call does nothing."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join()
        if self.tty and self.beats and self.callback is None:
            print(file=self.stream, flush=True)  # end the line the beats overwrote

    def __enter__(self) -> "Heartbeat":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
