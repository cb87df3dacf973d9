"""Corrupt, partial and interrupted runs, and bad configuration values (issue 12, 2 and 4).

One uninterrupted 3-iteration point-mass run is trained once (the same settings as
test_train_cli's, so the compiled programs are shared with it); each kill point is made
on a copy of it by undoing what the killed process would not have written, and the
resumed copy must equal the uninterrupted run: metrics, best/, best.json, summary and
the final state. Only the Ctrl-C test starts a process of its own.
"""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import tasks
from gpsjax.run import checkpoint, experiment, run_files, report
from gpsjax.iteration.config import GPSConfig
from runs import metric_rows, optimised_env
from scripts import evaluate as evaluate_script
from scripts import train

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _train(*args):
    return train.main(["--task", "pointmass", "--test-conditions", "8", "--no-progress", *args])


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    directory = str(tmp_path_factory.mktemp("reliability") / "straight")
    assert _train("--iterations", "3", "--output", directory) == 0
    # The kill points below matter only if the last iteration becomes the best one.
    assert run_files.read_best(directory)["iteration"] == 2
    return directory


@pytest.fixture
def copy(straight, tmp_path):
    def make(name="run"):
        target = str(tmp_path / name)
        shutil.copytree(straight, target)
        return target
    return make


def _checkpoints(directory):
    return os.path.join(directory, "checkpoints")


def _best_after_two(directory):
    """best/ and best.json as they were after iteration 2 (before iteration 3's writes)."""
    shutil.rmtree(os.path.join(directory, "best"))
    os.remove(os.path.join(directory, "best.json"))
    iteration, score = run_files.best_choice(tasks.get("pointmass"), metric_rows(directory)[:2])
    run_files.save_best(directory, iteration + 1, score)
    return iteration + 1


def _undo_checkpoint_3(directory):
    shutil.rmtree(os.path.join(_checkpoints(directory), "3"))


def _state_leaves(directory, best=False):
    return jax.tree.leaves(jax.device_get(experiment.load_run(directory, tasks.get, best=best).state))


def _assert_same_run(resumed, straight):
    a, b = metric_rows(straight), metric_rows(resumed)
    assert [r["iteration"] for r in b] == [0, 1, 2]
    for row_a, row_b in zip(a, b):
        for key in row_a:
            np.testing.assert_allclose(row_a[key], row_b[key], rtol=1e-5, atol=1e-7, err_msg=key)
    assert run_files.read_best(resumed) == run_files.read_best(straight)
    assert sorted(os.listdir(os.path.join(resumed, "best"))) == ["3"]
    assert checkpoint.steps(_checkpoints(resumed)) == [1, 2, 3]
    for step in (1, 2, 3):
        assert checkpoint.check(_checkpoints(resumed), step) is None
    assert checkpoint.check(os.path.join(resumed, "best"), 3) is None
    for got, want in zip(_state_leaves(resumed), _state_leaves(straight)):
        np.testing.assert_array_equal(got, want)


def _one_line(capsys):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


# --- kill points: every one is repaired on resume and ends equal to the uninterrupted run ---

def _kill_mid_metrics_line(d):
    lines = open(os.path.join(d, "metrics.jsonl")).read().splitlines(keepends=True)
    open(os.path.join(d, "metrics.jsonl"), "w").write("".join(lines[:2]) + lines[2][:len(lines[2]) // 2])
    _undo_checkpoint_3(d)
    _best_after_two(d)
    return "dropped the unreadable last line"


def _kill_during_checkpoint_save(d):
    os.rename(os.path.join(_checkpoints(d), "3"), os.path.join(_checkpoints(d), "3.orbax-checkpoint-tmp-1734"))
    _best_after_two(d)
    return "unfinished checkpoint save"


def _kill_before_seal(d):
    os.remove(os.path.join(_checkpoints(d), "3", checkpoint.SEAL))
    _best_after_two(d)
    return "before it was sealed"


def _kill_before_best(d):
    _best_after_two(d)
    return "repaired best/"


def _kill_during_best_copy(d):
    _best_after_two(d)
    shutil.copytree(os.path.join(_checkpoints(d), "3"), os.path.join(d, "best", "3.orbax-checkpoint-tmp-copy"))
    os.remove(os.path.join(d, "best", "3.orbax-checkpoint-tmp-copy", checkpoint.SEAL))
    return "repaired best/"


def _kill_between_best_and_record(d):
    _best_after_two(d)
    checkpoint.copy_step(_checkpoints(d), 3, os.path.join(d, "best"))
    return "repaired best/"


def _kill_before_old_best_removed(d):
    _best_after_two(d)
    checkpoint.copy_step(_checkpoints(d), 3, os.path.join(d, "best"))
    score = run_files.validation_score(tasks.get("pointmass"), metric_rows(d)[2])
    checkpoint.write_sidecar(os.path.join(d, "best.json"), {"iteration": 2, "score": score})
    return None  # nothing to warn about: only the old step is left to remove


def _kill_before_the_first_checkpoint(d):
    """Iteration 1's metrics line written, its checkpoint not: one row, nothing else."""
    lines = open(os.path.join(d, "metrics.jsonl")).read().splitlines(keepends=True)
    open(os.path.join(d, "metrics.jsonl"), "w").write(lines[0])
    for name in ("checkpoints", "best"):
        shutil.rmtree(os.path.join(d, name))
    os.remove(os.path.join(d, "best.json"))
    return "dropped the metrics line of iteration 1"


KILL_POINTS = [_kill_before_the_first_checkpoint, _kill_mid_metrics_line, _kill_during_checkpoint_save, _kill_before_seal, _kill_before_best,
               _kill_during_best_copy, _kill_between_best_and_record, _kill_before_old_best_removed]


@pytest.mark.parametrize("kill", KILL_POINTS, ids=[k.__name__[1:] for k in KILL_POINTS])
def test_resume_after_a_kill_repairs_and_equals_the_uninterrupted_run(kill, straight, copy, capsys):
    directory = copy()
    warning = kill(directory)
    capsys.readouterr()
    # No flag but --output: the settings come from run.json.
    assert train.main(["--resume", "--output", directory, "--no-progress"]) == 0
    out, err = capsys.readouterr()
    assert (warning is None or warning in err) and "Traceback" not in err
    assert "best validation iteration 3 " in out
    # Where it resumed from, said: a kill before the first checkpoint starts over.
    if kill is _kill_before_the_first_checkpoint:
        assert "holds no checkpoint yet, so training starts at iteration 1" in out
    else:
        assert re.search(r"resuming after iteration [1-3], its last checkpoint", out), out
    _assert_same_run(directory, straight)


@pytest.mark.parametrize("row, field, value", [(2, "seconds", "a"), (2, "policy_validation_final_distance", "x"),
                                              (1, "local_cost", None)])
def test_a_metrics_row_holding_a_value_no_iteration_writes_is_dropped_and_run_again(straight, copy, capsys, row,
                                                                                  field, value):
    """A hand-edited value (a string, null) used to pass as a row and end the resume in a
    TypeError (the choice of best/, the summary's sum of seconds): it is an unreadable line,
    dropped with a warning, its iteration run again from the checkpoint before it."""
    directory = copy()
    path = os.path.join(directory, "metrics.jsonl")
    rows = [json.loads(line) for line in open(path)]
    rows[row][field] = value
    open(path, "w").write("".join(json.dumps(r) + "\n" for r in rows))
    capsys.readouterr()
    assert train.main(["--resume", "--output", directory, "--no-progress"]) == 0
    out, err = capsys.readouterr()
    assert f"dropped unreadable line(s) {row + 1} of" in err and "stopped while writing it" not in err, err
    assert f"resuming after iteration {row}, its last checkpoint" in out
    _assert_same_run(directory, straight)


@pytest.mark.parametrize("name, kind", [("metrics.jsonl", "dir"), ("learning_curve.png", "dir"), ("best", "file"),
                                        ("checkpoints", "file")])
def test_a_run_file_of_the_wrong_kind_is_refused_before_an_iteration(straight, copy, capsys, name, kind):
    # Each was a traceback (IsADirectoryError, FileExistsError), two of them after an iteration ran.
    directory = copy()
    path = os.path.join(directory, name)
    shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
    os.mkdir(path) if kind == "dir" else open(path, "w").close()
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--resume", "--output", directory, "--iterations", "4", "--no-progress"])
    assert exit_info.value.code == 2
    other = "a directory, not a file" if kind == "dir" else "a file, not a directory"
    assert f"{path} is {other}" in _one_line(capsys)
    assert [r["iteration"] for r in metric_rows(directory)] == [0, 1, 2] if name != "metrics.jsonl" else True


def test_best_record_naming_a_step_best_lacks_says_so_and_resume_rebuilds_it(straight, copy, capsys):
    # Was "checkpoint 6 ... is corrupt (it is missing) ... remove best/6 to fall back": nothing to remove.
    directory = copy()
    record = json.load(open(os.path.join(directory, "best.json")))
    json.dump({**record, "iteration": 5}, open(os.path.join(directory, "best.json"), "w"))
    with pytest.raises(SystemExit) as exit_info:
        evaluate_script.main([directory, "--best", "--conditions", "5"])
    assert exit_info.value.code == 2
    line = _one_line(capsys)
    assert f"no checkpoint 6 in {os.path.join(directory, 'best')}" in line and "rebuilds best/" in line
    assert train.main(["--resume", "--output", directory, "--no-progress"]) == 0
    assert run_files.read_best(directory)["iteration"] == record["iteration"]
    assert evaluate_script.main([directory, "--best", "--conditions", "5"]) == 0


def test_kill_between_best_and_its_record_keeps_summary_and_evaluate_in_agreement(straight, copy, capsys):
    directory = copy()
    _kill_between_best_and_record(directory)  # best/ holds 2 steps, best.json names the older one
    named = run_files.read_best(directory)["iteration"] + 1
    assert named != 3
    assert f"best validation iteration {named} " in report.summary_table(
        tasks.get("pointmass"), run_files.read_metrics(directory), directory)
    assert evaluate_script.main([directory, "--best", "--conditions", "5"]) == 0
    assert f"after {named} iterations" in capsys.readouterr().out


# --- corrupt files ---------------------------------------------------------------------

def _data_file(step_directory):
    files = [os.path.join(root, f) for root, _, names in os.walk(step_directory) for f in names]
    return max(files, key=os.path.getsize)


def test_corrupt_latest_checkpoint_is_refused_naming_the_last_intact_one(straight, copy, capsys):
    directory = copy()
    with open(_data_file(os.path.join(_checkpoints(directory), "3")), "r+b") as handle:
        handle.seek(64)
        handle.write(b"\xff" * 64)
    for command in (lambda: train.main(["--resume", "--output", directory]), lambda: evaluate_script.main([directory])):
        with pytest.raises(SystemExit) as exit_info:
            command()
        assert exit_info.value.code == 2
        err = _one_line(capsys)
        assert "checkpoint 3" in err and "corrupt (checksum mismatch in default/" in err
        assert f"the last intact one is 2: remove {os.path.join(_checkpoints(directory), '3')}" in err
    # Doing what the line says resumes from checkpoint 2 and reproduces the run.
    shutil.rmtree(os.path.join(_checkpoints(directory), "3"))
    assert train.main(["--resume", "--output", directory, "--no-progress"]) == 0
    _assert_same_run(directory, straight)


def test_truncated_best_is_one_line_and_rebuilt_on_resume(straight, copy, capsys):
    directory = copy()
    path = _data_file(os.path.join(directory, "best", "3"))
    os.truncate(path, os.path.getsize(path) // 2)
    with pytest.raises(SystemExit) as exit_info:
        evaluate_script.main([directory, "--best", "--conditions", "5"])
    assert exit_info.value.code == 2
    err = _one_line(capsys)
    assert "checkpoint 3" in err and "corrupt" in err and "rebuilds best/" in err
    assert train.main(["--resume", "--output", directory, "--no-progress"]) == 0
    assert "repaired best/" in capsys.readouterr().err
    _assert_same_run(directory, straight)


def test_unsealed_truncated_checkpoint_and_edited_run_record_are_one_line(straight, copy, capsys):
    directory = copy()
    for step in (1, 2, 3):  # as written before checksums: orbax's own error, shortened
        os.remove(os.path.join(_checkpoints(directory), str(step), checkpoint.SEAL))
    path = _data_file(os.path.join(_checkpoints(directory), "3"))
    os.truncate(path, 100)
    with pytest.raises(SystemExit) as exit_info:
        evaluate_script.main([directory, "--conditions", "5"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[0]
    assert "checkpoint 3" in err and "unreadable" in err and err.endswith(")")
    edited = copy("edited")
    record = json.load(open(os.path.join(edited, "run.json")))
    record["config"]["policy_hidden"] = [32, 64]
    json.dump(record, open(os.path.join(edited, "run.json"), "w"))
    for command in (lambda: evaluate_script.main([edited, "--conditions", "5"]),
                    lambda: train.main(["--resume", "--output", edited])):
        with pytest.raises(SystemExit) as exit_info:
            command()
        assert exit_info.value.code == 2
        err = _one_line(capsys)
        # The seal names the static field (a checkpoint sealed before identities: the shape).
        assert "config.policy_hidden [64, 64], not [32, 64]" in err and "run.json" in err


@pytest.mark.parametrize("field, value, message", [
    ("seed", 5, "was written by a run with seed 0, not 5 as the run record says"),
    ("test_conditions", 9, "written by a run with test_conditions 8, not 9"),
    # A static config field: no array in the checkpoint, and no shape it changes.
    ("config.condition_sampling", "stratified",
     "written by a run with config.condition_sampling 'random', not 'stratified'"),
    ("seed", 1.5, "seed is 1.5, not an integer"),
    ("seed", 2 ** 40, "seed is 1099511627776, outside [0, 4294967295]"),
    ("seed", -1, "seed is -1, outside"),
    ("iterations", "x", "iterations is 'x', not an integer"),
    ("iterations", None, "iterations is None, not an integer"),
    ("test_conditions", "3", "test_conditions is '3', not an integer"),
    ("start", 3, "start is 3, not a name"),
])
def test_an_edited_run_record_is_refused_before_anything_is_trained_or_scored(straight, copy, capsys, field, value,
                                                                            message):
    """A seed edited in run.json fits the checkpoint's arrays, so it used to train on (and
    evaluate.py to score) other conditions than the run's: the checkpoint's seal names the
    run that wrote it. A value of the wrong type used to be rounded or parsed (1.5 -> 1,
    "3" -> 3) or to end in a traceback. Either way: one line, exit 2, nothing changed."""
    edited = copy()
    path = os.path.join(edited, "run.json")
    record = json.load(open(path))
    *parents, name = field.split(".")
    (record[parents[0]] if parents else record)[name] = value
    json.dump(record, open(path, "w"))
    before = {name: open(os.path.join(edited, name), "rb").read() for name in ("run.json", "metrics.jsonl", "best.json")}
    for command in (lambda: evaluate_script.main([edited, "--conditions", "5"]),
                    lambda: evaluate_script.main([edited, "--conditions", "5", "--best"]),
                    lambda: train.main(["--resume", "--output", edited, "--iterations", "4", "--no-progress"])):
        with pytest.raises(SystemExit) as exit_info:
            command()
        assert exit_info.value.code == 2
        assert message in _one_line(capsys)
    assert before == {name: open(os.path.join(edited, name), "rb").read() for name in before}
    assert checkpoint.steps(_checkpoints(edited)) == [1, 2, 3]


@pytest.mark.parametrize("flags, message", [
    (["--per-condition", ""], "--per-condition needs a file name"),  # wrote nothing, exit 0
    (["--json", ""], "--json needs a file name"),
    (["--json", "/proc/gpsjax-table.json"], "--json /proc/gpsjax-table.json cannot be written"),
    (["--conditions", str(10 ** 11)], "this batch needs more than"),  # numpy's 1.5 TiB MemoryError
])
def test_evaluate_refuses_what_it_cannot_write_or_hold_in_one_line(straight, capsys, flags, message):
    with pytest.raises(SystemExit) as exit_info:
        evaluate_script.main([straight, *flags])
    assert exit_info.value.code == 2 and message in _one_line(capsys)


# --- metrics that lost rows: back to the last checkpoint they cover, and run again --------

def _lose_line(d, index, keep=0):
    """Line ``index`` of metrics.jsonl cut to its first ``keep`` characters (0: garbage)."""
    path = os.path.join(d, "metrics.jsonl")
    lines = open(path).read().splitlines(keepends=True)
    lines[index] = (lines[index][:keep] if keep else "#?!garbage") + "\n"
    open(path, "w").write("".join(lines))


@pytest.mark.parametrize("index, keep, warning", [
    (1, 0, "dropped unreadable line(s) 2"),  # a garbage line between two good ones
    (2, 40, "dropped the unreadable last line"),  # truncated, though checkpoint 3 was written
], ids=["garbage-middle-line", "truncated-last-line-with-its-checkpoint"])
def test_lost_metrics_rows_go_back_to_their_checkpoint_and_run_again(index, keep, warning, straight, copy,
                                                                       capsys):
    directory = copy()
    _lose_line(directory, index, keep)
    capsys.readouterr()
    assert train.main(["--resume", "--output", directory, "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert warning in err and f"went back to checkpoint {index}" in err and "Traceback" not in err
    _assert_same_run(directory, straight)


def _only_best_left(d):
    shutil.rmtree(_checkpoints(d))
    os.remove(os.path.join(d, "metrics.jsonl"))


def _garbage_line_and_corrupt_checkpoint_to_go_back_to(d):
    _lose_line(d, 1)
    with open(_data_file(os.path.join(_checkpoints(d), "1")), "r+b") as handle:
        handle.seek(64)
        handle.write(b"\xff" * 64)


@pytest.mark.parametrize("damage, message", [
    (lambda d: shutil.rmtree(_checkpoints(d)), "holds metrics of 3 iteration(s) but no checkpoint"),
    (lambda d: os.remove(os.path.join(d, "metrics.jsonl")), "lacks the row of iteration 1"),
    (_only_best_left, "holds best/ but no checkpoint"),
    (_garbage_line_and_corrupt_checkpoint_to_go_back_to, "checkpoint 1, the one to go back to, is corrupt"),
], ids=["checkpoints-deleted", "metrics-deleted", "only-best-left", "go-back-target-corrupt"])
def test_resume_never_silently_starts_over(damage, message, straight, copy, capsys):
    directory = copy()
    damage(directory)
    files = {name: open(os.path.join(directory, name), "rb").read() for name in ("metrics.jsonl", "run.json")
             if os.path.exists(os.path.join(directory, name))}
    checkpoints = checkpoint.steps(_checkpoints(directory))
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--resume", "--output", directory])
    assert exit_info.value.code == 2 and message in _one_line(capsys)
    assert files == {name: open(os.path.join(directory, name), "rb").read() for name in files}
    assert checkpoint.steps(_checkpoints(directory)) == checkpoints
    # Nor does a plain start into it replace the run's record.
    with pytest.raises(SystemExit) as exit_info:
        _train("--iterations", "3", "--output", directory)
    assert exit_info.value.code == 2 and "already holds a run" in _one_line(capsys)
    assert files == {name: open(os.path.join(directory, name), "rb").read() for name in files}


# --- one writer per run ------------------------------------------------------------------

def test_a_second_writer_is_refused_naming_the_holder(straight, copy, capsys):
    directory = copy()
    before = open(os.path.join(directory, "metrics.jsonl")).read()
    with run_files.lock_directory(directory):
        for argv in (["--resume", "--output", directory, "--iterations", "4"],
                     ["--task", "pointmass", "--test-conditions", "8", "--output", directory]):
            with pytest.raises(SystemExit) as exit_info:
                train.main(argv)
            assert exit_info.value.code == 2
            assert f"is being written by pid {os.getpid()} on " in _one_line(capsys)
    assert open(os.path.join(directory, "metrics.jsonl")).read() == before
    # The holder gone (its lock file left behind, as by kill -9, which drops the lock
    # itself), the run resumes; done, the lock file is gone.
    open(os.path.join(directory, ".lock"), "w").write("pid 1 on elsewhere since long ago\n")
    assert train.main(["--resume", "--output", directory, "--no-progress"]) == 0
    assert not os.path.exists(os.path.join(directory, ".lock"))
    _assert_same_run(directory, straight)


# --- a start that fails leaves nothing that blocks the corrected command -------------------

def test_a_failed_start_leaves_nothing_behind(straight, tmp_path, monkeypatch, capsys):
    directory = str(tmp_path / "fresh")

    def out_of_memory(*args, **kwargs):
        raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 812.00GiB.\nmore")
        yield  # a generator, as experiment.iterate is

    with monkeypatch.context() as patch:
        patch.setattr(experiment, "iterate", out_of_memory)
        with pytest.raises(SystemExit) as exit_info:
            _train("--iterations", "3", "--output", directory)
    assert exit_info.value.code == 2
    assert "out of memory for this batch (RESOURCE_EXHAUSTED: Out of memory" in _one_line(capsys)
    assert not os.path.exists(directory)
    # A record left by a failed start of an older version: the new command replaces it.
    os.makedirs(directory)
    shutil.copy(os.path.join(straight, "run.json"), directory)
    assert _train("--iterations", "3", "--output", directory) == 0
    assert "replacing the record of a run" in capsys.readouterr().err
    _assert_same_run(directory, straight)


def test_unwritable_outputs_are_one_line_before_any_work(straight, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    for argv, message in [
        (["--task", "pointmass", "--output", str(blocker / "run")], "cannot write the run directory"),
        (["--task", "pointmass", "--output", str(tmp_path / "r"), "--compile-cache", str(blocker)],
         "is not a directory"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            train.main(argv)
        assert exit_info.value.code == 2 and message in _one_line(capsys)
    assert not (tmp_path / "r").exists()
    with pytest.raises(SystemExit) as exit_info:
        evaluate_script.main([straight, "--per-condition", str(blocker / "rows.csv")])
    assert exit_info.value.code == 2 and "cannot be written" in _one_line(capsys)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc stands in for a read-only place")
def test_places_nobody_may_write_are_one_line_before_any_work(straight, capsys):
    """/proc takes no new file or directory, not even from root: the read-only file
    system and no-permission cases of every output, without mounting anything."""
    from scripts import render

    for command, message in [
        (lambda: train.main(["--task", "pointmass", "--output", "/proc/gpsjax-run"]),
         "cannot write the run directory /proc/gpsjax-run"),
        (lambda: train.main(["--task", "pointmass", "--output", "/proc/x", "--compile-cache", "/proc/gpsjax-xla"]),
         "cannot create the compile cache /proc/gpsjax-xla"),
        (lambda: evaluate_script.main([straight, "--per-condition", "/proc/rows.csv"]),
         "its directory /proc is not writable"),
        (lambda: render.main([straight, "--final-frame", "/proc/final.png"]), "cannot write /proc/final.png"),
        (lambda: render.main([straight, "--output", "/proc/policy.gif"]), "cannot write /proc/policy.gif"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            command()
        assert exit_info.value.code == 2 and message in _one_line(capsys)


# --- Ctrl-C -----------------------------------------------------------------------------

@pytest.fixture
def default_sigint():
    """Python's own Ctrl-C handler for the test: a suite started in the background
    (`pytest &`, nohup) inherits SIGINT ignored, and then neither this process nor a
    child would ever see one."""
    saved = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, saved)


def test_interrupts_are_deferred_to_the_end_of_the_block(default_sigint):
    reached = []
    with pytest.raises(KeyboardInterrupt):
        with experiment.interrupts_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            reached.append(True)  # not interrupted inside
    assert reached == [True]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_ctrl_c_says_where_it_stopped_exits_130_and_keeps_the_run(tmp_path, default_sigint):
    directory = str(tmp_path / "interrupted")
    command = [sys.executable, os.path.join(ROOT, "scripts", "train.py"), "--task", "pointmass", "--horizon", "5",
               "--samples", "2", "--conditions", "2", "--iterations", "60", "--test-conditions", "2",
               "--validation-conditions", "1", "--set", "policy_steps=20000", "--no-progress", "--output", directory,
               "--compile-cache", ""]
    env = optimised_env(JAX_PLATFORMS="cpu")  # the Adam steps run faster, the answer stays 0.2 s
    # With default_sigint's handler here the child starts with SIGINT at SIG_DFL (exec
    # resets a handled signal, only an ignored one stays ignored), so its Python installs
    # its own Ctrl-C handler; no preexec_fn, which would fork this multithreaded process.
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        for line in process.stdout:
            if line.startswith("iteration 2:"):
                break
        # Now iteration 3 is running (20k Adam steps: seconds on a 2-core CPU, where the
        # answer took 0.2 s); the answer must not wait
        # for it, neither inside the wait for its result nor at the interpreter's exit.
        process.send_signal(signal.SIGINT)
        sent = time.perf_counter()
        out, err = process.communicate(timeout=120)
        answered = time.perf_counter() - sent
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 130, err
    iteration_seconds = run_files.read_metrics(directory)[1]["seconds"]
    assert answered < 0.5 * iteration_seconds, (answered, iteration_seconds)
    assert "Traceback" not in err and "Event loop" not in err, err
    done = checkpoint.latest_step(_checkpoints(directory))
    assert done >= 2
    assert f"interrupted after iteration {done}; resume with --resume --output {directory}" in err.splitlines()
    # Intact: every checkpoint sealed and verified, one metrics line each, no unfinished
    # save, best/ as best.json names it.
    assert [checkpoint.check(_checkpoints(directory), s) for s in checkpoint.steps(_checkpoints(directory))] \
        == [None] * done
    assert [r["iteration"] for r in run_files.read_metrics(directory)] == list(range(done))
    assert not [n for n in os.listdir(_checkpoints(directory)) if checkpoint.UNFINISHED in n]
    best = run_files.read_best(directory)["iteration"] + 1
    assert os.listdir(os.path.join(directory, "best")) == [str(best)]


# --- bad configuration values ----------------------------------------------------------------

@pytest.mark.parametrize("args, message", [
    (["--set", "init_var=inf"], "init_var must be a finite number > 0, got inf"),
    (["--set", "regularization=-1"], "regularization must be a finite number >= 0, got -1.0"),
    (["--set", "policy_prox=-1"], "policy_prox must be a finite number >= 0, got -1.0"),
    (["--set", "dynamics_prior_strength=-1"], "dynamics_prior_strength must be a finite number >= 0"),
    (["--set", "policy_lr=inf"], "policy_lr must be a finite number > 0"),
    (["--set", "kl_step=inf"], "kl_step must be a finite number > 0"),
    (["--set", "policy_lr=nan"], "policy_lr must be a finite number > 0"),
    (["--set", "nu_decrease=0"], "nu_decrease must be a finite number > 0"),
    (["--set", "eta_min=1e20"], "eta_min (1e+20) must not exceed eta_max"),
    (["--set", "policy_averaging=1.5"], "policy_averaging must be a number in [0, 1], got 1.5"),
    (["--set", "obs_scale=tip"], "obs_scale must be one of ('dim', 'group'), got 'tip'"),
    (["--conditions", "2", "--set", "conditions=3"], "--conditions 2 and --set conditions=3 disagree"),
    (["--horizon", "5", "--set", "T=6"], "--horizon 5 and --set T=6 disagree"),
])
def test_bad_config_values_get_one_line_naming_the_field(args, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        _train(*args, "--output", str(tmp_path / "x"))
    assert exit_info.value.code == 2
    assert message in _one_line(capsys)
    assert not (tmp_path / "x").exists()


def test_config_values_are_checked_only_when_plain_numbers():
    config = GPSConfig()
    assert float(jax.jit(lambda c: c.init_var * 2)(config)) == pytest.approx(2e-4)
    negated = jax.tree.map(lambda a: -jax.numpy.asarray(a), config)  # arrays: not checked
    assert float(negated.init_var) < 0
    with pytest.raises(ValueError, match="init_var"):
        GPSConfig(init_var=np.float32(-1))


def test_resume_flag_that_disagrees_with_the_stored_run_is_named(straight, capsys):
    before = open(os.path.join(straight, "metrics.jsonl")).read()
    for args, message in ((["--horizon", "7"], "different T (40, not 7 from --horizon); drop --horizon"),
                          (["--set", "init_var=3"], "different init_var (0.1, not 3.0 from --set init_var)"),
                          (["--test-conditions", "9"], "different test_conditions (8, not 9 from --test-conditions)")):
        with pytest.raises(SystemExit) as exit_info:
            train.main(["--resume", "--output", straight, *args])
        assert exit_info.value.code == 2
        assert message in _one_line(capsys)
    assert open(os.path.join(straight, "metrics.jsonl")).read() == before


def test_run_recorded_before_a_config_field_existed_resumes_with_its_default(copy, capsys):
    """An upgrade that adds a GPSConfig field must not strand the runs made before it:
    their run.json lacks the field, the checkpoint restore already fills it in, and the
    record comparison must as well (it refused such a run: 'policy_averaging: None stored')."""
    directory = copy()
    path = os.path.join(directory, "run.json")
    record = checkpoint.read_sidecar(path)
    for name in ("policy_averaging", "obs_scale"):
        del record["config"][name]
    checkpoint.write_sidecar(path, record)
    assert train.main(["--resume", "--output", directory, "--no-progress"]) == 0
    config = checkpoint.read_sidecar(path)["config"]
    assert config["policy_averaging"] == 0.0 and config["obs_scale"] == "dim"
