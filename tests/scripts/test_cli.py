"""scripts/cli.py's Heartbeat: a long first iteration is never silent, a short one adds nothing."""

import io
import time

from scripts.cli import Heartbeat


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def _until_beats(beat, n: int, timeout: float = 10.0) -> None:
    # Polled rather than slept for a fixed time: a loaded CI machine may delay the thread.
    deadline = time.monotonic() + timeout
    while beat.beats < n and time.monotonic() < deadline:
        time.sleep(0.01)


def test_a_log_gets_a_line_per_beat_and_a_short_block_nothing():
    log = io.StringIO()
    with Heartbeat("compiling", stream=log, log_every=0.05) as beat:
        _until_beats(beat, 3)
    lines = log.getvalue().splitlines()
    assert beat.beats == len(lines) >= 3, lines
    assert all(line.startswith("  compiling: ") and line.endswith(" s so far") for line in lines), lines
    quiet = io.StringIO()
    with Heartbeat("compiling", stream=quiet, log_every=5.0):
        pass
    assert quiet.getvalue() == ""


def test_a_terminal_line_is_rewritten_in_place_and_ended_once():
    terminal = _Terminal()
    beat = Heartbeat("first iteration", stream=terminal, tty_every=0.05)
    with beat:
        _until_beats(beat, 3)
    beat.stop()  # a second stop (train.py's loop may stop it twice) adds nothing
    text = terminal.getvalue()
    assert text.count("\r") == beat.beats >= 3 and text.endswith("\n") and text.count("\n") == 1, repr(text)
    # No beat after the stop: the thread has ended.
    time.sleep(0.12)
    assert terminal.getvalue() == text


def test_a_beat_callback_replaces_the_printed_line():
    # train.py redraws its progress bar at each beat: the callback, and nothing printed.
    terminal, calls = _Terminal(), []
    with Heartbeat("iteration 2", stream=terminal, tty_every=0.05, beat=lambda: calls.append(1)) as beat:
        _until_beats(beat, 3)
    assert len(calls) == beat.beats >= 3
    assert terminal.getvalue() == ""


def test_train_puts_every_iteration_under_a_heartbeat():
    # The first row (the compile) under the first heartbeat, each later iteration under its
    # own, started once the loop body has handled the row before it and stopped on the next.
    from scripts.train import _beating

    started, stopped = [], []

    class Recording:
        def __init__(self, what):
            self.what = what

        def start(self):
            started.append(self.what)
            return self

        def stop(self):
            stopped.append(self.what)

    def rows():
        for iteration in range(3):
            assert started[-1] == ("first" if iteration == 0 else f"after {iteration - 1}")
            assert stopped.count(started[-1]) == 0  # still beating while the iteration runs
            yield {"iteration": iteration}

    seen = [row["iteration"] for row in _beating(rows(), Recording("first"), lambda row: Recording(f"after {row['iteration']}"))]
    assert seen == [0, 1, 2]
    assert started == ["first", "after 0", "after 1", "after 2"]
    assert all(what in stopped for what in started)  # none left beating once the loop ends


def test_bench_says_the_compile_and_the_run_of_a_program(capsys):
    import jax.numpy as jnp

    from scripts.bench_gps import compile_then_run

    x = jnp.arange(4.0)
    out, compile_seconds, run_seconds = compile_then_run("square", lambda v: v * v, 2, x)
    assert out.tolist() == [0.0, 1.0, 4.0, 9.0]
    assert compile_seconds > 0 and run_seconds > 0
    said = capsys.readouterr().err.splitlines()
    assert said[0].startswith("  square: compiled in ") and said[1].startswith("  square: ") and "a run (mean of 2)" in said[1], said


def test_unwritable_reason_says_why_a_new_file_cannot_be_written(tmp_path):
    from scripts.cli import unwritable_reason

    afile = tmp_path / "afile"
    afile.write_text("")
    assert unwritable_reason(str(tmp_path / "new.json")) is None
    assert unwritable_reason(str(afile / "new.json")) == f"{afile} is a file, not a directory"
    assert unwritable_reason(str(tmp_path / "missing" / "new.json")).endswith("missing does not exist")


def test_directory_problem_probes_the_directory_or_its_nearest_existing_parent(tmp_path):
    """The one check that sweep, repeatability and profile_sim ask before their work: a
    missing directory is fine where the nearest directory above it takes a file, and
    nothing is made by asking."""
    import os

    from scripts.cli import directory_problem

    afile = tmp_path / "afile"
    afile.write_text("")
    assert directory_problem("--out", str(tmp_path), "trace") is None
    assert directory_problem("--out", str(tmp_path / "a" / "b"), "trace") is None
    assert not os.path.exists(tmp_path / "a")
    assert directory_problem("--out", "  ", "trace") == "--out is empty"
    assert directory_problem("--out", str(afile), "trace") == f"--out {afile} exists and is not a directory"
    assert directory_problem("--out", str(afile / "a" / "b"), "trace") == \
        f"--out {afile / 'a' / 'b'} cannot be made: {afile} is not a directory"
    # /proc takes no new file, for root too: the probe, not a permission bit, answers.
    assert directory_problem("--out", "/proc/gpsjax-x/y", "trace").startswith(
        "--out /proc/gpsjax-x/y cannot be written: its directory /proc is not writable")


def test_write_new_json_writes_whole_files_of_json_and_never_overwrites(tmp_path):
    import json
    import math

    import pytest

    from scripts.cli import write_new_json

    path = tmp_path / "table.json"
    write_new_json(str(path), {"mean": math.nan, "rows": [1.5, math.inf], "n": 3})
    # Strict JSON (no NaN token): a reader outside Python takes it.
    assert json.loads(path.read_text(), parse_constant=lambda name: pytest.fail(name)) == \
        {"mean": None, "rows": [1.5, None], "n": 3}
    with pytest.raises(FileExistsError):
        write_new_json(str(path), {"n": 4})
    assert json.loads(path.read_text())["n"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.json"]  # no temporary file left


def test_write_new_csv_writes_whole_files_and_never_overwrites(tmp_path, monkeypatch):
    """A table is linked into place whole: a write that fails halfway leaves no file (and
    no temporary one), and an existing file is never replaced."""
    import csv

    import pytest

    from scripts import cli

    path = tmp_path / "rows.csv"
    cli.write_new_csv(str(path), [{"a": 1, "b": 2.5}, {"a": 3, "b": 4.5}])
    assert list(csv.DictReader(open(path))) == [{"a": "1", "b": "2.5"}, {"a": "3", "b": "4.5"}]
    with pytest.raises(FileExistsError):
        cli.write_new_csv(str(path), [{"a": 9}])
    assert open(path).read().count("\n") == 3
    broken = tmp_path / "broken.csv"
    with pytest.raises(ValueError):  # a row with a field the header lacks: DictWriter refuses it mid-write
        cli.write_new_csv(str(broken), [{"a": 1}, {"a": 2, "c": 3}])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rows.csv"]
