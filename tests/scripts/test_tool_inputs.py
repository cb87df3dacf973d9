"""scripts/repeatability.py's, scripts/bench_sim.py's and scripts/bench_gps.py's refusals of bad
input: one line, exit status 2, before the first training or benchmark (which the tests stop,
should one start)."""

import pytest

from scripts import bench_gps, bench_sim, repeatability


def _one_line(capsys) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and ": error: " in lines[0], lines
    return lines[0]


def _refused(main, argv, capsys) -> str:
    with pytest.raises(SystemExit) as err:
        main(argv)
    assert err.value.code == 2
    return _one_line(capsys)


@pytest.fixture
def no_training(monkeypatch):
    monkeypatch.setattr(repeatability, "_train", lambda *args: pytest.fail("trained into a refused --output"))


def test_repeatability_refuses_an_output_it_cannot_fill(tmp_path, capsys, no_training):
    # A file as OUTPUT was a NotADirectoryError from os.listdir; one under a file went on to train.
    (tmp_path / "afile").write_text("")
    assert "exists and is not a directory" in _refused(repeatability.main, ["--output", str(tmp_path / "afile")],
                                                       capsys)
    line = _refused(repeatability.main, ["--output", str(tmp_path / "afile" / "rep")], capsys)
    assert f"{tmp_path / 'afile'} is not a directory" in line
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "a").mkdir()
    assert "is not empty" in _refused(repeatability.main, ["--output", str(tmp_path / "used")], capsys)


def test_repeatability_passes_on_trains_one_line_error(tmp_path, capsys):
    # Was a RuntimeError traceback around it. train.py refuses the task before building anything.
    output = tmp_path / "rep"
    assert repeatability.main(["--output", str(output), "--", "--task", "nope"]) == 2
    line = _one_line(capsys)
    assert "Traceback" not in line and "train.py: error: unknown task 'nope'" in line
    assert f"train.py --output {output / 'a'} failed" in line


@pytest.fixture
def no_benchmark(monkeypatch):
    monkeypatch.setattr(bench_sim.hand, "load_hand", lambda *args, **kwargs: pytest.fail("benchmarked"))


def test_bench_sim_refuses_a_json_it_would_lose_or_overwrite(tmp_path, capsys, no_benchmark):
    # A missing directory failed only after the benchmark; an existing file was overwritten.
    line = _refused(bench_sim.main, ["--quick", "--json", str(tmp_path / "missing" / "out.json")], capsys)
    assert f"--json {tmp_path / 'missing' / 'out.json'} cannot be written" in line
    earlier = tmp_path / "out.json"
    earlier.write_text("{}")
    assert "already exists" in _refused(bench_sim.main, ["--quick", "--json", str(earlier)], capsys)
    assert earlier.read_text() == "{}"


@pytest.mark.parametrize("flags, message", [
    # Each was a traceback at the end of the benchmark, or a RunError traceback before it.
    (["--json", "{missing}/b.json"], "does not exist"),
    (["--json", "{existing}"], "exists; choose another --json file"),  # was overwritten
    (["--json="], "--json needs a file name"),  # wrote nothing, exit 0
    (["--set", "init_var=inf"], "init_var must be a finite number > 0, got inf"),
    (["--conditions", "2", "4", "--horizon", "1"], "T must be at least 2, got 1"),
    (["--set", "policy_hidden=0"], "policy_hidden must be one or more positive layer widths"),
])
def test_bench_gps_refuses_an_output_or_a_config_before_it_compiles(tmp_path, capsys, monkeypatch, flags, message):
    monkeypatch.setattr(bench_gps, "phases_main", lambda args: pytest.fail("benchmarked a refused input"))
    existing = tmp_path / "old.json"
    existing.write_text("[]")
    argv = ["--task", "pointmass", "--phases"] + [f.format(missing=tmp_path / "missing", existing=existing) for f in flags]
    assert message in _refused(bench_gps.main, argv, capsys)
    assert existing.read_text() == "[]"


@pytest.mark.parametrize("argv, says", [
    (["--task", "finger"], "invalid choice: 'finger'"),  # finger has no settle
    (["--horizon", "0"], "must be a positive integer"),
    (["--solver-loop", "fast"], "invalid choice: 'fast'"),
])
def test_bench_settle_refuses_bad_input_before_building_anything(argv, says, capsys, monkeypatch):
    from scripts import bench_settle

    monkeypatch.setattr("tasks.get", lambda name: pytest.fail("built a task"))
    assert says in _refused(bench_settle.main, argv, capsys)


def test_bench_gps_refuses_warm_iterations_without_phases(capsys):
    # It sets only the state --phases starts from; without --phases it was silently ignored.
    assert "give --phases too" in _refused(bench_gps.main, ["--task", "pointmass", "--warm-iterations", "4"], capsys)
