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


class _NoTraining:  # stands in for train.py's process where a sweep must not start one
    def __init__(self, command, **_):
        raise AssertionError(f"a run was started: {command}")


@pytest.mark.parametrize("flags", ["--task pointmass --output elsewhere", "--task pointmass --output=elsewhere",
                                   "--task pointmass --outp elsewhere"])
def test_a_run_given_its_own_output_is_refused(flags, tmp_path, monkeypatch, capsys):
    """The sweep sets each run's --output; a second one in FLAGS would win in train.py, so
    the run would train elsewhere and the table row would be empty with exit status 0."""
    monkeypatch.setattr(sweep.subprocess, "Popen", _NoTraining)
    err = _refused(["--output", str(tmp_path / "sweep"), "--run", f"a={flags}"], capsys)
    assert "--run a" in err and "--output" in err and not (tmp_path / "sweep").exists()


def test_an_output_under_a_file_or_a_name_clashing_with_the_sweeps_files_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sweep.subprocess, "Popen", _NoTraining)
    a_file = tmp_path / "afile"
    a_file.write_text("x")
    assert f"cannot be made: {a_file} is not a directory" in _refused(
        ["--output", str(a_file / "sub"), "--run", "a=--task pointmass"], capsys)
    run = str(tmp_path / "run")
    _fake_run(run, [_row(0, 1.0, 0)], best_iteration=0)
    assert f"cannot be made: {a_file} is not a directory" in _refused(
        ["--output", str(a_file / "sub"), "--existing", run], capsys)
    assert a_file.read_text() == "x"
    for name in ("summary.md", "curves.png", "summary.1.json", "a.log"):
        assert "clash" in _refused(["--output", str(tmp_path / "s"), "--run", f"{name}=--task pointmass"], capsys)
    assert "--existing starts none" in _refused(["--output", str(tmp_path / "s"), "--timeout", "5",
                                                 "--existing", run], capsys)
    assert not (tmp_path / "s").exists()


def _rewrite_json(path, change):
    json.dump(change(json.load(open(path))), open(path, "w"))


def _damage_metrics(directory, change):
    rows = [json.loads(line) for line in open(os.path.join(directory, "metrics.jsonl"))]
    change(rows[-1])
    with open(os.path.join(directory, "metrics.jsonl"), "w") as handle:
        handle.writelines(json.dumps(row) + "\n" for row in rows)


DAMAGES = {
    "a list for a record": (lambda d: _rewrite_json(os.path.join(d, "run.json"), lambda r: [r]), "malformed"),
    "no seed": (lambda d: _rewrite_json(os.path.join(d, "run.json"), lambda r: {k: v for k, v in r.items()
                                                                               if k != "seed"}), "no seed"),
    "a seed '3'": (lambda d: _rewrite_json(os.path.join(d, "run.json"), lambda r: dict(r, seed="3")),
                   "seed is '3', not an integer"),
    "an algorithm 'mdgpss'": (lambda d: _rewrite_json(os.path.join(d, "run.json"),
                                                      lambda r: dict(r, config={"algorithm": "mdgpss"})), "mdgpss"),
    "garbage best.json": (lambda d: open(os.path.join(d, "best.json"), "w").write("garbage"), "best.json"),
    # A value no iteration writes makes the line unreadable to every reader (run_files).
    "seconds a string": (lambda d: _damage_metrics(d, lambda r: r.update(seconds="2")), "line 2 is unreadable"),
    "no local metric": (lambda d: _damage_metrics(d, lambda r: r.pop("local_final_distance")),
                        "iteration 2 has no local_final_distance"),
    "a counter a string": (lambda d: _damage_metrics(d, lambda r: r.update(trajopt_fallbacks="x")),
                           "line 2 is unreadable"),
}


@pytest.mark.parametrize("damage", DAMAGES)
def test_a_damaged_existing_run_is_refused_naming_it_and_writes_nothing(damage, tmp_path, capsys):
    """Refused before anything is written: a table silently missing a run named on the
    command line would pass for the whole comparison, and a half-written one (summary.md
    without curves.png) blocked the rerun into the same --output."""
    good, bad = str(tmp_path / "good"), str(tmp_path / "bad")
    for directory in (good, bad):
        _fake_run(directory, [_row(0, 1.0, 0), _row(1, 0.5, 1)], best_iteration=1)
    damage_files, what = DAMAGES[damage]
    damage_files(bad)
    output = tmp_path / "table"
    err = _refused(["--output", str(output), "--existing", good, "--existing", bad], capsys)
    assert f"--existing {bad} cannot be tabulated" in err and what in err, err
    assert not output.exists()
    # The same run, once its files are damaged after a --run sweep trained it, still gets its row.
    assert sweep.summarise(bad, "bad", 0, 1.0) == {"run": "bad", "returncode": 0, "wall_seconds": 1.0}
    sweep.curves_figure({"good": good, "bad": bad})


def test_a_summary_that_fails_halfway_leaves_nothing_blocking_a_rerun(tmp_path, monkeypatch, capsys):
    run = str(tmp_path / "run")
    _fake_run(run, [_row(0, 1.0, 0)], best_iteration=0)

    def broken(_):
        raise RuntimeError("no figure")

    monkeypatch.setattr(sweep, "curves_figure", broken)
    with pytest.raises(RuntimeError):
        sweep.main(["--output", str(tmp_path / "table"), "--existing", run])
    assert not (tmp_path / "table" / "summary.md").exists()
    monkeypatch.undo()
    assert sweep.main(["--output", str(tmp_path / "table"), "--existing", run]) == 0


class _Process:  # stands in for train.py's process: records its command; with `runs`, ends only when stopped
    started = []

    def __init__(self, command, stdout, **_):
        _Process.started.append(command)
        self.returncode = None if self.runs else 0

    runs = False

    def poll(self):
        return self.returncode

    def terminate(self):
        self.returncode = -15


def test_a_sweep_stopped_by_timeout_continues_in_place_and_keeps_the_earlier_summary(tmp_path, monkeypatch, capsys):
    output = tmp_path / "sweep"
    monkeypatch.setattr(sweep.subprocess, "Popen", _Process)
    monkeypatch.setattr(_Process, "runs", True)
    monkeypatch.setattr(_Process, "started", [])
    assert sweep.main(["--output", str(output), "--timeout", "0.01", "--run", "a=--task pointmass",
                       "--run", "b=--task pointmass --seed 1", "--run", "c=--task pointmass --seed 2 --iterations 5"
                       ]) == 1
    out = capsys.readouterr().out
    # b waits for a's first iteration (the same programs), which the timeout came before.
    assert [command[-2:] for command in _Process.started] == [["--task", "pointmass"], ["--iterations", "5"]]
    assert "b: not started" in out and "not started" in (output / "b.log").read_text()
    # Stopped before a first iteration, a and b hold no run to resume: given again as they were.
    assert "stopped by --timeout: a, b, c" in out and "--run 'a=--task pointmass' --run 'b=--task pointmass --seed 1'" in out
    earlier = (output / "summary.md").read_text()
    assert "| a |" in earlier and "| -15 |" in earlier
    # a and c wrote one iteration each before they were stopped (as if later); a continues,
    # b starts (it has nothing to resume), c keeps its row.
    _fake_run(str(output / "a"), [_row(0, 1.0, 0)], best_iteration=0)
    _fake_run(str(output / "c"), [_row(0, 1.0, 0)], best_iteration=0)
    monkeypatch.setattr(_Process, "runs", False)
    assert sweep.main(["--output", str(output), "--run", "a=--task pointmass --resume",
                       "--run", "b=--task pointmass --seed 1"]) == 0
    assert [command[-3:] for command in _Process.started[-2:]] == [["--task", "pointmass", "--resume"],
                                                                    ["pointmass", "--seed", "1"]]
    assert (output / "summary.1.md").read_text() == earlier and (output / "summary.1.json").exists()
    assert (output / "curves.1.png").exists() and (output / "curves.png").exists()
    rows = json.load(open(output / "summary.json"))
    assert [(r["run"], r["returncode"]) for r in rows] == [("a", 0), ("b", 0), ("c", -15)]
    assert rows[2]["iterations"] == 1
    assert len((output / "a.log").read_text().splitlines()) == 2  # appended, not rewritten
    assert len((output / "b.log").read_text().splitlines()) == 3  # its first command, "not started", this one
    # A run not resumed, or not of that sweep, would still replace what is there: refused.
    assert "give every --run that holds a run --resume" in _refused(["--output", str(output), "--run",
                                                                      "a=--task pointmass"], capsys)
    assert "d is not one of its runs" in _refused(["--output", str(output), "--run", "d=--resume"], capsys)


class _FirstIterationAfter:  # train.py's stand-in whose first metrics row appears after `polls` polls
    polls = 3
    started = []
    sweep = ""

    def __init__(self, command, stdout, **_):
        self.output = command[command.index("--output") + 1]
        self.left = self.polls
        _FirstIterationAfter.started.append((os.path.basename(self.output), self._leader_rows()))
        self.returncode = None

    @staticmethod
    def _leader_rows():
        leader = os.path.join(_FirstIterationAfter.sweep, "a", "metrics.jsonl")
        return sum(1 for _ in open(leader)) if os.path.exists(leader) else 0

    def poll(self):
        self.left -= 1
        if self.left == 0:
            os.makedirs(self.output, exist_ok=True)
            with open(os.path.join(self.output, "metrics.jsonl"), "a") as handle:
                handle.write(json.dumps(_row(0, 1.0, 0)) + "\n")
        if self.left <= -2:
            self.returncode = 0
        return self.returncode

    def terminate(self):
        self.returncode = -15


@pytest.mark.parametrize("stagger", [True, False])
def test_seeds_of_one_setting_start_after_the_first_has_compiled_their_programs(stagger, tmp_path, monkeypatch):
    output = tmp_path / "sweep"
    monkeypatch.setattr(sweep.subprocess, "Popen", _FirstIterationAfter)
    monkeypatch.setattr(sweep.time, "sleep", lambda _: None)
    monkeypatch.setattr(_FirstIterationAfter, "started", [])
    monkeypatch.setattr(_FirstIterationAfter, "sweep", str(output))
    flags = ["--run", "a=--task cylinder --seed 0", "--run", "b=--task cylinder --seed=1",
             "--run", "c=--task cylinder --see 2", "--run", "d=--task cylinder --set memory_states=8"]
    sweep.main(["--output", str(output), *flags, *([] if stagger else ["--no-stagger"])])
    started = dict(_FirstIterationAfter.started)
    assert list(started)[:2] == (["a", "d"] if stagger else ["a", "b"])
    # (The stand-in writes each run's metrics; the table of these fakes is not what is tested.)
    assert started["d"] == 0 and started["a"] == 0
    assert started["b"] == started["c"] == (1 if stagger else 0)


def test_runs_share_programs_when_only_their_seeds_differ_and_the_cache_is_on():
    runs = [("a", ["--task", "cylinder"]), ("b", ["--task", "cylinder", "--seed", "1", "--resume"]),
            ("c", ["--task", "cylinder", "--set", "policy_history=10", "--seed=2"]),
            ("d", ["--task", "cylinder", "--set", "policy_history=10"]),
            ("e", ["--task", "cylinder", "--compile-cache", "", "--seed", "3"]),
            ("f", ["--task", "cuboid", "--seed", "1"])]
    assert sweep.program_leaders(runs) == {"b": "a", "d": "c"}
    # train.py's abbreviations of --compile-cache, its last value, and the environment's
    # default turn the cache off as they do in train.py.
    assert sweep.program_leaders([("a", ["--com", "", "--seed", "0"]), ("b", ["--com", "", "--seed", "1"])]) == {}
    assert sweep.program_leaders([("a", ["--compile-c=", "--seed", "0"]), ("b", ["--compile-c=", "--seed", "1"])]) == {}
    twice = ["--compile-cache", "", "--compile-cache", "/tmp/c"]
    assert sweep.program_leaders([("a", twice), ("b", [*twice, "--seed", "1"])]) == {"b": "a"}


def test_a_run_whose_leader_ended_after_the_timeout_is_not_started(tmp_path, monkeypatch, capsys):
    output = tmp_path / "sweep"
    monkeypatch.setattr(sweep.subprocess, "Popen", _Process)
    monkeypatch.setattr(_Process, "runs", False)  # a ends at its first poll
    monkeypatch.setattr(_Process, "started", [])
    real_sleep = sweep.time.sleep
    monkeypatch.setattr(sweep.time, "sleep", lambda _: real_sleep(0.05))
    assert sweep.main(["--output", str(output), "--timeout", "0.01", "--run", "a=--task pointmass",
                       "--run", "b=--task pointmass --seed 1"]) == 1
    assert len(_Process.started) == 1 and "b: not started" in capsys.readouterr().out
    assert "| not started |" in (output / "summary.md").read_text()


def test_the_environments_empty_compile_cache_turns_the_stagger_off(monkeypatch):
    monkeypatch.setenv("GPSJAX_COMPILE_CACHE", "")
    assert sweep.program_leaders([("a", ["--seed", "0"]), ("b", ["--seed", "1"])]) == {}
    monkeypatch.setenv("GPSJAX_COMPILE_CACHE", "/tmp/c")
    assert sweep.program_leaders([("a", ["--seed", "0"]), ("b", ["--seed", "1"])]) == {"b": "a"}


class _EndsAfterTwoPolls:  # evaluate.py's stand-in: records who else runs when it starts
    started = []
    alive = []

    def __init__(self, command, stdout, **_):
        self.name = os.path.basename(command[command.index("--json") + 1])
        _EndsAfterTwoPolls.started.append((self.name, sorted(p.name for p in _EndsAfterTwoPolls.alive)))
        _EndsAfterTwoPolls.alive.append(self)
        self.left, self.returncode = 2, None

    def poll(self):
        self.left -= 1
        if self.left <= 0 and self.returncode is None:
            self.returncode = 0
            _EndsAfterTwoPolls.alive.remove(self)
        return self.returncode

    def terminate(self):
        self.returncode = -15


@pytest.mark.parametrize("stagger", [True, False])
def test_evaluations_of_one_setting_wait_for_the_first_to_compile(stagger, tmp_path, monkeypatch):
    monkeypatch.setattr(sweep.subprocess, "Popen", _EndsAfterTwoPolls)
    monkeypatch.setattr(sweep.time, "sleep", lambda _: None)
    monkeypatch.setattr(_EndsAfterTwoPolls, "started", [])
    monkeypatch.setattr(_EndsAfterTwoPolls, "alive", [])
    targets = []
    for name, seed, history in (("a", 0, 3), ("b", 1, 3), ("c", 0, 10)):
        directory = tmp_path / name
        directory.mkdir()
        json.dump({"task": "cylinder", "seed": seed, "config": {"policy_history": history}},
                  open(directory / "run.json", "w"))
        targets.append((name, str(directory), "last", 50, str(tmp_path / f"{name}.json")))
    sweep.evaluate_fixed_set(str(tmp_path), targets, 1000, 1, {}, stagger=stagger)
    order = [name for name, _ in _EndsAfterTwoPolls.started]
    started = dict(_EndsAfterTwoPolls.started)
    if stagger:  # c (another setting) runs beside a; b (a's setting, another seed) only after a has ended
        assert order == ["a.json", "c.json", "b.json"] and started["c.json"] == ["a.json"]
        assert "a.json" not in started["b.json"]
    else:
        assert order == ["a.json", "b.json", "c.json"] and started["b.json"] == ["a.json"]
