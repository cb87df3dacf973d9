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
