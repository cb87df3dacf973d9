"""scripts/sweep.py: the first-vs-last table it writes from runs' files, and its refusals."""

import json
import os

import pytest

from scripts import sweep


def _fake_run(directory, rows, best_iteration):
    os.makedirs(directory)
    config = {"algorithm": "mdgps", "conditions": 4}
    json.dump({"task": "pointmass", "seed": 3, "start": "zero", "config": config},
              open(os.path.join(directory, "run.json"), "w"))
    with open(os.path.join(directory, "metrics.jsonl"), "w") as handle:
        for row in rows:
            handle.write(json.dumps(row) + "\n")
    json.dump({"iteration": best_iteration, "score": 0.5}, open(os.path.join(directory, "best.json"), "w"))


def _row(i, error, fallbacks):
    h = "final_distance"
    return {"iteration": i, "seconds": 2.0, "trajopt_fallbacks": fallbacks, "invalid_samples": 0,
            f"local_{h}": error, f"policy_train_{h}": 2 * error, f"policy_test_{h}": 3 * error,
            "policy_test_cost": 10.0 * error}


def test_summary_reports_first_and_last_iteration_and_summed_failures(tmp_path):
    directory = str(tmp_path / "run")
    _fake_run(directory, [_row(0, 1.0, 0), _row(1, 0.5, 2), _row(2, 0.25, 1)], best_iteration=1)
    row = sweep.summarise(directory, "run", 0, 12.0)
    assert (row["first_local"], row["last_local"]) == (1.0, 0.25)
    assert (row["first_policy_test"], row["last_policy_test"]) == (3.0, 0.75)
    assert (row["first_policy_test_cost"], row["last_policy_test_cost"]) == (10.0, 2.5)
    assert row["failures"] == {"trajopt_fallbacks": 3}  # non-zero counters only, summed
    assert (row["best_iteration"], row["best_policy_test"]) == (2, 1.5)
    assert (row["algorithm"], row["start"], row["seed"], row["iterations"]) == ("mdgps", "zero", 3, 3)
    text = sweep.table([row])
    assert "| run | mdgps | zero | 4 | 3 | 3 | 1 -> 0.25 | 2 -> 0.5 | 3 -> 0.75 | 10 -> 2.5 | 2 (1.5) |" in text
    assert "trajopt_fallbacks 3" in text


def test_a_run_that_wrote_nothing_still_gets_its_row(tmp_path):
    row = sweep.summarise(str(tmp_path / "missing"), "missing", 1, 3.0)
    assert row == {"run": "missing", "returncode": 1, "wall_seconds": 3.0}
    assert "| missing |" in sweep.table([row])


@pytest.mark.parametrize("argv", [["--output", "x"], ["--output", "x", "--run", "no-equals"],
                                  ["--output", "x", "--run", "a=--seed 1", "--run", "a=--seed 2"],
                                  ["--output", "x", "--run", "../up=--seed 1"]])
def test_bad_runs_are_one_line_and_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        sweep.main(argv)
    assert exit_info.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_repeatability_names_every_differing_metric_but_seconds():
    from scripts import repeatability

    a = [{"iteration": 0, "seconds": 1.0, "eta": [1.0, 2.0]}, {"iteration": 1, "seconds": 1.0, "kl": 0.5}]
    b = [{"iteration": 0, "seconds": 9.0, "eta": [1.0, 2.0000001]}, {"iteration": 1, "seconds": 2.0, "kl": 0.5}]
    assert repeatability.differing_metrics(a, b) == ["iteration 0: eta"]
    assert repeatability.differing_metrics(a, a[:1]) == ["2 rows against 1"]
    assert repeatability.differing_metrics(a, [dict(r, seconds=0.0) for r in a]) == []


def test_existing_runs_are_tabulated_and_plotted_without_starting_any(tmp_path, capsys):
    first, second = str(tmp_path / "a"), str(tmp_path / "b")
    _fake_run(first, [_row(0, 1.0, 0), _row(1, 0.5, 0)], best_iteration=1)
    _fake_run(second, [_row(0, 2.0, 0), _row(1, 0.1, 1)], best_iteration=0)
    output = str(tmp_path / "table")
    assert sweep.main(["--output", output, "--existing", first, "--existing", second]) == 0
    text = open(os.path.join(output, "summary.md")).read()
    assert "| a | mdgps | zero | 4 | 3 | 2 | 1 -> 0.5 | 2 -> 1 | 3 -> 1.5 |" in text
    assert "| b | mdgps | zero | 4 | 3 | 2 | 2 -> 0.1 |" in text and "trajopt_fallbacks 1" in text
    assert [r["run"] for r in json.load(open(os.path.join(output, "summary.json")))] == ["a", "b"]
    with open(os.path.join(output, "curves.png"), "rb") as handle:
        assert handle.read(8) == b"\x89PNG\r\n\x1a\n"
    assert not os.path.exists(os.path.join(output, "a"))  # nothing was trained
    # A second call would overwrite the table: refused in one line.
    with pytest.raises(SystemExit) as exit_info:
        sweep.main(["--output", output, "--existing", first])
    assert exit_info.value.code == 2 and "already holds a summary" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep.main(["--output", str(tmp_path / "t2"), "--existing", str(tmp_path / "none")])
    assert "not a run directory" in capsys.readouterr().err


def _refused(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        sweep.main(argv)
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and len(err.splitlines()) == 1, err
    return err


def test_a_sweep_never_overwrites_an_earlier_one_and_refuses_bad_flags_in_one_line(tmp_path, capsys):
    output = tmp_path / "sweep"
    output.mkdir()
    (output / "a.log").write_text("an earlier sweep's log\n")
    # A second --run sweep into the same folder would rewrite a.log (and a's run): refused
    # before anything starts, the log kept.
    assert "already exists" in _refused(["--output", str(output), "--run", "a=--task pointmass"], capsys)
    assert (output / "a.log").read_text() == "an earlier sweep's log\n"
    (output / "summary.md").write_text("| earlier |\n")
    assert "already holds a summary" in _refused(["--output", str(output), "--run", "b=--task pointmass"], capsys)
    a_file = tmp_path / "afile"
    a_file.write_text("x")
    assert "is not a directory" in _refused(["--output", str(a_file), "--run", "a=--task pointmass"], capsys)
    for timeout in ("-5", "0", "nan", "soon"):
        assert "--timeout" in _refused(["--output", str(tmp_path / "t"), "--timeout", timeout,
                                        "--run", "a=--task pointmass"], capsys)
    assert not (tmp_path / "t").exists()
    assert "--output is empty" in _refused(["--output", "", "--run", "a=--task pointmass"], capsys)


def test_an_existing_run_without_an_iteration_is_refused(tmp_path, capsys):
    empty = str(tmp_path / "empty")
    _fake_run(empty, [], best_iteration=0)
    err = _refused(["--output", str(tmp_path / "table"), "--existing", empty], capsys)
    assert "no iteration" in err and not (tmp_path / "table").exists()


def test_a_failed_runs_reason_reaches_the_console(tmp_path):
    log = tmp_path / "a.log"
    log.write_text("python train.py --task nosuch\ntrain.py: error: unknown task 'nosuch'\n")
    assert sweep._last_error(str(log)) == ": train.py: error: unknown task 'nosuch'"
    log.write_text("python train.py\niteration 3: cost=1\n")
    assert sweep._last_error(str(log)) == ""
    # A finished run's last line names its plot: an output called error-scale is no error.
    log.write_text("python train.py\nplot: sweeps/error-scale/a/learning_curve.png\n")
    assert sweep._last_error(str(log)) == ""
    log.write_text("python train.py\nTraceback (most recent call last):\nRuntimeError: boom\n")
    assert sweep._last_error(str(log)) == ": RuntimeError: boom"
    assert sweep._last_error(str(tmp_path / "missing.log")) == ""


def test_a_run_given_resume_continues_in_place_and_appends_to_its_log(tmp_path, monkeypatch):
    output = tmp_path / "sweep"
    (output / "a").mkdir(parents=True)
    (output / "a.log").write_text("the first part's log\n")
    started = []

    class Finished:  # stands in for train.py's process: records its command, exits 0 at once
        def __init__(self, command, stdout, **_):
            started.append(command)
            self.returncode = 0

        def poll(self):
            return 0

        def terminate(self):
            pass

    monkeypatch.setattr(sweep.subprocess, "Popen", Finished)
    assert sweep.main(["--output", str(output), "--run", "a=--task pointmass --resume"]) == 0
    log = (output / "a.log").read_text()
    assert log.startswith("the first part's log\n") and "--resume" in log.splitlines()[1]
    assert started[0][-3:] == ["--task", "pointmass", "--resume"]
