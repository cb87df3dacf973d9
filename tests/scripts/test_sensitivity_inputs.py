"""scripts/sensitivity.py's refusals of bad input: one line, exit status 2, before the run is
loaded (the tests stop it, should it start). Its rollouts are tested in
tests/run/test_train_cli.py."""

import sys

import pytest

from scripts import sensitivity


@pytest.fixture
def no_loading(monkeypatch):
    monkeypatch.setattr(sensitivity, "load_run_or_fail",
                        lambda *args: pytest.fail("loaded a run for a refused input"))


def _refused(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        sensitivity.main(argv)
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and ": error: " in lines[0], lines
    return lines[0]


@pytest.mark.parametrize("offsets, bad", [
    # Each was accepted: every rollout from such a start was reported "diverged", exit 0.
    ("nan,0", "nan"),
    ("0,inf", "inf"),
    ("-inf,0.1,NaN", "-inf, NaN"),
    ("1e999", "1e999"),  # a number, but float() makes it inf
])
def test_offsets_that_are_not_finite_are_refused(tmp_path, capsys, no_loading, offsets, bad):
    line = _refused([str(tmp_path), "--column", "0", f"--offsets={offsets}"], capsys)
    assert f"offsets must be finite numbers, got {bad}" in line


def test_a_csv_that_cannot_be_written_is_refused_before_the_rollouts(tmp_path, capsys, no_loading):
    # A missing directory was a FileNotFoundError traceback after all the rollouts.
    run = str(tmp_path)
    missing = tmp_path / "nodir" / "x.csv"
    line = _refused([run, "--column", "0", "--offsets=0", "--csv", str(missing)], capsys)
    assert f"--csv {missing} cannot be written: its directory {tmp_path / 'nodir'} does not exist" in line
    (tmp_path / "afile").write_text("keep")
    line = _refused([run, "--column", "0", "--offsets=0", "--csv", str(tmp_path / "afile" / "x.csv")], capsys)
    assert f"{tmp_path / 'afile'} is a file, not a directory" in line
    assert (tmp_path / "afile").read_text() == "keep"
    assert "--csv needs a file name" in _refused([run, "--column", "0", "--offsets=0", "--csv="], capsys)
    assert "exists; choose another --csv file" in _refused([run, "--column", "0", "--offsets=0",
                                                            "--csv", str(tmp_path / "afile")], capsys)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc takes no new files on Linux only")
def test_a_csv_in_a_read_only_directory_is_refused(tmp_path, capsys, no_loading):
    # /proc, not a chmod: the suite may run as root, whom a file mode does not stop.
    line = _refused([str(tmp_path), "--column", "0", "--offsets=0", "--csv", "/proc/gpsjax-x.csv"], capsys)
    assert "--csv /proc/gpsjax-x.csv cannot be written: its directory /proc is not writable" in line
