"""The training workflow users touch: files, resume, and refusals of bad input.

Runs scripts/train.py in-process on the point-mass task (so compiled programs are
shared with the other tests); the finger task end to end lives in test_finger.py.
"""

import csv
import json
import shutil
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tasks
from gpsjax.run import checkpoint
from runs import fresh_process_outputs, metric_rows
from scripts import evaluate as evaluate_script
from scripts import train

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow


def _train(*args):
    return train.main(["--task", "pointmass", "--test-conditions", "8", "--no-progress", *args])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    straight, resumed = str(root / "straight"), str(root / "resumed")
    assert _train("--iterations", "4", "--output", straight) == 0
    # The resumed run keeps only its newest checkpoint: what it computes must not change.
    assert _train("--iterations", "2", "--output", resumed, "--keep-checkpoints", "1") == 0
    assert _train("--iterations", "4", "--output", resumed, "--resume", "--keep-checkpoints", "1") == 0
    return straight, resumed


def test_run_directory_holds_metrics_plot_config_and_checkpoints(runs):
    straight, _ = runs
    assert sorted(os.listdir(straight)) == ["best", "best.json", "checkpoints", "learning_curve.png",
                                            "metrics.jsonl", "run.json"]
    record = json.load(open(os.path.join(straight, "run.json")))
    assert record["task"] == "pointmass" and record["iterations"] == 4 and record["config"]["T"] == 40
    rows = metric_rows(straight)
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3]
    assert rows[-1]["local_cost"] < rows[0]["local_cost"]  # cost falls
    assert checkpoint.latest_step(os.path.join(straight, "checkpoints")) == 4
    with open(os.path.join(straight, "learning_curve.png"), "rb") as handle:
        assert handle.read(8) == b"\x89PNG\r\n\x1a\n"


def test_keep_checkpoints_leaves_the_newest_and_best_apart(runs):
    """--keep-checkpoints 1: only the last iteration's checkpoint stays (the straight run
    keeps every one), sealed and intact, and best/ still holds its iteration's state,
    equal to the straight run's checkpoint of that iteration."""
    from gpsjax.run import experiment

    straight, resumed = runs
    assert checkpoint.steps(os.path.join(straight, "checkpoints")) == [1, 2, 3, 4]
    kept = os.path.join(resumed, "checkpoints")
    assert checkpoint.steps(kept) == [4] and checkpoint.check(kept, 4) is None
    assert sorted(os.listdir(kept)) == ["4"]
    (best,) = os.listdir(os.path.join(resumed, "best"))
    template = experiment.load_run(straight, tasks.get).state
    _, from_best = checkpoint.restore(os.path.join(resumed, "best"), template, int(best))
    _, from_straight = checkpoint.restore(os.path.join(straight, "checkpoints"), template, int(best))
    for got, want in zip(jax.tree.leaves(from_best), jax.tree.leaves(from_straight)):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_resume_reproduces_an_uninterrupted_run(runs):
    straight, resumed = runs
    a, b = metric_rows(straight), metric_rows(resumed)
    assert len(a) == len(b) == 4
    for row_a, row_b in zip(a, b):
        for key in row_a:
            np.testing.assert_allclose(row_a[key], row_b[key], rtol=1e-5, atol=1e-7, err_msg=key)


def test_settling_in_every_rollout_program_learns_as_settling_once(runs, tmp_path, monkeypatch):
    """--no-settle-once: every rollout program resets its conditions itself (the loop
    before the settle cache); the rows equal the default's, which starts them from states
    simulated once (the point mass's reset is a copy, so up to rounding alone; the
    iteration's equality with a reset that moves the state is test_gps's). The default
    loop settles once per run, both sets together; --no-settle-once never."""
    from gpsjax.run import experiment

    straight, _ = runs
    calls, real = [], experiment.settled

    def settled(problem, tests, trace_cache=None):
        calls.append((problem.conditions.shape[0], tests.shape[0]))
        return real(problem, tests, trace_cache)

    monkeypatch.setattr(experiment, "settled", settled)
    assert _train("--iterations", "1", "--output", str(tmp_path / "once")) == 0
    assert calls == [(4, 8 + 20)]  # 4 training conditions; 8 unseen and 20 validation ones
    inside = str(tmp_path / "inside")
    assert _train("--iterations", "2", "--output", inside, "--no-settle-once") == 0
    assert len(calls) == 1
    for row_a, row_b in zip(metric_rows(straight)[:2], metric_rows(inside), strict=True):
        for key in row_a:
            if key != "seconds":
                np.testing.assert_allclose(row_a[key], row_b[key], rtol=1e-5, atol=1e-7, err_msg=key)


@pytest.fixture(scope="module")
def two_program_runs(tmp_path_factory):
    """The loop of --no-one-rollout: an iteration program and an evaluation program."""
    root = tmp_path_factory.mktemp("two-programs")
    straight, resumed = str(root / "straight"), str(root / "resumed")
    assert _train("--iterations", "3", "--output", straight, "--no-one-rollout") == 0
    assert _train("--iterations", "2", "--output", resumed, "--no-one-rollout") == 0
    assert _train("--iterations", "3", "--output", resumed, "--resume", "--no-one-rollout") == 0
    return straight, resumed


def test_one_rollout_rows_evaluate_their_own_checkpoint_and_resume_equally(runs, two_program_runs):
    """In the default loop (one rollout) a state's evaluation comes from the next
    iteration's program, so each metrics row must still describe its own checkpoint: row
    k's numbers equal ``evaluate`` of checkpoint k + 1; a resumed run equals an
    uninterrupted one; and it learns as the two-program loop does (same rows, same
    falling cost, the same samples in its first iteration)."""
    from gpsjax.run import experiment
    from gpsjax.iteration.gps import evaluate, place_state

    straight, resumed = runs
    a, b = metric_rows(straight), metric_rows(resumed)
    assert [r["iteration"] for r in a] == [r["iteration"] for r in b] == [0, 1, 2, 3]
    for row_a, row_b in zip(a, b):
        for key in row_a:
            np.testing.assert_allclose(row_a[key], row_b[key], rtol=1e-5, atol=1e-7, err_msg=key)
    run = experiment.load_run(straight, tasks.get)
    tests = np.concatenate([run.test_conditions, run.validation_conditions])
    for step in (1, 4):
        _, state = checkpoint.restore(os.path.join(straight, "checkpoints"), run.state, step)
        evaluation = evaluate(run.problem, place_state(state), tests)
        summary = experiment.evaluation_summary(run.task, evaluation, int(run.validation_conditions.shape[0]))
        for key, value in summary.items():
            np.testing.assert_allclose(a[step - 1][key], value, rtol=1e-4, atol=1e-6, err_msg=f"{key} at {step}")
    two_programs = metric_rows(two_program_runs[0])
    assert set(a[0]) == set(two_programs[0])
    # The two loops differ by float rounding, which the iterations after the first amplify.
    for key in ("local_cost", "policy_test_cost"):
        np.testing.assert_allclose(a[2][key], two_programs[2][key], rtol=2e-2, err_msg=key)
    resumed_two = metric_rows(two_program_runs[1])
    assert len(resumed_two) == len(two_programs) == 3
    for row_a, row_b in zip(two_programs, resumed_two):  # the two-program loop resumes equally too
        for key in row_a:
            np.testing.assert_allclose(row_a[key], row_b[key], rtol=1e-5, atol=1e-7, err_msg=key)
    assert a[-1]["local_cost"] < a[0]["local_cost"]
    np.testing.assert_allclose(a[0]["sample_cost"], two_programs[0]["sample_cost"], rtol=1e-5)


@pytest.mark.parametrize("one_rollout", [True, False], ids=["one-rollout", "two-programs"])
def test_overlapping_as_on_a_gpu_writes_the_same_rows(one_rollout, request, tmp_path):
    """On an accelerator the loop dispatches the next call (the one-rollout loop: iteration
    k + 2) before writing row k; forced here on the CPU (one program in flight at a time,
    so no pool starvation), it must write what the sequential order writes."""
    from gpsjax.run import experiment, run_files

    straight = request.getfixturevalue("runs" if one_rollout else "two_program_runs")[0]
    stored = experiment.load_run(straight, tasks.get)
    run = experiment.build_run(str(tmp_path / "overlap"), stored.task, stored.seed,
                               dict(stored.config.to_dict(), iterations=3), 8, 20)
    assert run_files.prepare_directory(run, resume=False) == 0
    # Not by faking jax.default_backend: code that asks it would then build GPU programs on
    # the CPU for every later test in the process.
    rows = list(experiment.iterate(run, 0, one_rollout=one_rollout, overlap=True))
    assert [r["iteration"] for r in rows] == [0, 1, 2]
    written, expected_rows = metric_rows(str(tmp_path / "overlap")), metric_rows(straight)[:3]
    assert len(written) == len(expected_rows) == 3
    for row, expected in zip(written, expected_rows):
        for key in expected:
            np.testing.assert_allclose(row[key], expected[key], rtol=1e-6, atol=1e-8, err_msg=key)


def test_best_holds_the_lowest_validation_iteration(runs, capsys):
    straight, resumed = runs
    for directory in (straight, resumed):
        rows = metric_rows(directory)
        validation = [r["policy_validation_final_distance"] for r in rows]
        assert json.load(open(os.path.join(directory, "run.json")))["validation_conditions"] == 20
        best_step = int(np.argmin(validation)) + 1
        assert os.listdir(os.path.join(directory, "best")) == [str(best_step)]
    # evaluate --best loads the state of that iteration, not the last one.
    assert evaluate_script.main([straight, "--best", "--conditions", "5"]) == 0
    assert f"after {best_step} iterations" in capsys.readouterr().out


def test_best_is_chosen_by_valid_validation_rollouts_and_survives_resume(tmp_path, monkeypatch, capsys):
    from gpsjax.run import experiment

    # Scripted validation (score, diverged rollouts) per iteration: iteration 1 has the lowest
    # score but a diverged rollout, iterations 2-3 (after the resume) are worse than 0.
    scripted = [(1.0, 0), (0.5, 1), (2.0, 0), (3.0, 0)]
    real = experiment.evaluation_summary
    calls = []

    def summary(task, evaluation, num_validation=0):
        out = real(task, evaluation, num_validation)
        if not num_validation:  # evaluate.py's call: no validation rows
            return out
        score, invalid = scripted[len(calls)]
        calls.append(score)
        out.update(policy_validation_final_distance=score, policy_validation_invalid=invalid)
        return out

    monkeypatch.setattr(experiment, "evaluation_summary", summary)
    straight, resumed = str(tmp_path / "straight"), str(tmp_path / "resumed")
    assert _train("--iterations", "4", "--output", straight) == 0
    calls.clear()
    # The resumed run keeps one checkpoint besides the one best/ holds (iteration 1's).
    assert _train("--iterations", "2", "--output", resumed, "--keep-checkpoints", "1") == 0
    assert _train("--iterations", "4", "--output", resumed, "--resume", "--keep-checkpoints", "1") == 0
    for directory in (straight, resumed):
        assert os.listdir(os.path.join(directory, "best")) == ["1"]
        assert json.load(open(os.path.join(directory, "best.json")))["iteration"] == 0
    assert checkpoint.steps(os.path.join(resumed, "checkpoints")) == [1, 4]
    assert "best validation iteration 1 " in capsys.readouterr().out
    assert evaluate_script.main([resumed, "--best", "--conditions", "5"]) == 0
    assert "after 1 iterations" in capsys.readouterr().out


def test_evaluate_checkpoint_k_is_the_policy_after_k_iterations(runs, capsys, tmp_path):
    """evaluate.py --checkpoint K evaluates checkpoints/K: its seen rows are the metrics
    line of iteration K (counted from 1; that line's evaluation is of the state after it,
    a record the training wrote); a checkpoint the run no longer keeps, or --best beside
    it, is refused in one line."""
    straight, resumed = runs
    table_path = str(tmp_path / "k2.json")
    assert evaluate_script.main([straight, "--checkpoint", "2", "--conditions", "3", "--json", table_path]) == 0
    assert "after 2 iterations" in capsys.readouterr().out
    table, row = json.load(open(table_path)), metric_rows(straight)[1]
    assert table["iteration"] == 2
    for key in ("local", "policy_train"):
        assert table["rows"][key]["cost"] == pytest.approx(row[f"{key}_cost"], rel=1e-5), key
        assert table["rows"][key]["final_distance"] == pytest.approx(row[f"{key}_final_distance"], rel=1e-5), key
    assert table["rows"]["policy_train"]["cost"] != pytest.approx(metric_rows(straight)[3]["policy_train_cost"],
                                                                  rel=1e-5)  # not the last checkpoint's
    for argv, message in (([resumed, "--checkpoint", "2"], "no checkpoint after 2 iterations in "),
                          ([resumed, "--checkpoint", "2"], "(it keeps 4; --keep-checkpoints removes older ones)"),
                          ([straight, "--checkpoint", "9"], "(it keeps 1-4)"),
                          ([straight, "--checkpoint", "2", "--best"], "--best and --checkpoint each choose")):
        with pytest.raises(SystemExit) as exit_info:
            evaluate_script.main(argv)
        err = capsys.readouterr().err.strip()
        assert exit_info.value.code == 2 and message in err and len(err.splitlines()) == 1, (argv, err)


def test_evaluate_script_prints_table(runs, capsys):
    straight, _ = runs
    assert evaluate_script.main([straight, "--conditions", "5", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "unseen" in out and "final_distance" in out
    # Which conditions each row used: --conditions and --seed apply to the unseen row only.
    assert "the run's 4 training conditions (its seed 0;" in out and "5 fresh unseen conditions (--seed 3)" in out
    rows = {line[:24].strip(): line[24:].split()[:2] for line in out.splitlines()}
    assert rows["local controllers"] == rows["global policy, seen"] == ["4", "seen"]
    assert rows["global policy, unseen"] == ["5", "unseen"]


def test_evaluate_per_condition_rows_are_the_table_rollouts_and_average_to_the_table(runs, capsys, tmp_path):
    straight, _ = runs
    path = str(tmp_path / "rollouts.csv")
    assert evaluate_script.main([straight, "--conditions", "5", "--seed", "3", "--per-condition", path]) == 0
    out = capsys.readouterr().out
    rows = list(csv.DictReader(open(path)))
    task = tasks.get("pointmass")
    # The run's training conditions (seed 0, 4 of them) for the two seen rows, fresh ones for the unseen.
    expected = {"local": task.training_conditions(0, 4), "policy_seen": task.training_conditions(0, 4),
                "policy_unseen": task.fresh_conditions(3, 5)}
    assert [r["rollouts"] for r in rows] == ["local"] * 4 + ["policy_seen"] * 4 + ["policy_unseen"] * 5
    labels = {"local": "local controllers", "policy_seen": "global policy, seen",
              "policy_unseen": "global policy, unseen"}
    for name, conditions in expected.items():
        group = [r for r in rows if r["rollouts"] == name]
        assert [int(r["condition"]) for r in group] == list(range(len(conditions)))
        np.testing.assert_allclose([[float(r[f"c{j}"]) for j in range(conditions.shape[1])] for r in group],
                                   conditions, rtol=1e-6)
        line = next(line for line in out.splitlines() if line.startswith(labels[name]))
        # Columns: label, conditions (2 words), cost, final_distance, diverged, its median.
        cost, distance, diverged, median = line[24:].split()[2:6]
        assert np.mean([float(r["cost"]) for r in group]) == pytest.approx(float(cost), rel=1e-3)
        assert np.mean([float(r["final_distance"]) for r in group]) == pytest.approx(float(distance), rel=1e-3)
        assert np.median([float(r["final_distance"]) for r in group]) == pytest.approx(float(median), rel=1e-3)
        assert sum(int(r["diverged"]) for r in group) == int(diverged)
    # The local and policy rows of one training condition are different rollouts, not copies.
    assert [r["cost"] for r in rows[:4]] != [r["cost"] for r in rows[4:8]]
    # Never overwritten: a second call with the same file is refused before evaluating.
    before = open(path).read()
    with pytest.raises(SystemExit) as exit_info:
        evaluate_script.main([straight, "--per-condition", path])
    assert exit_info.value.code == 2
    assert f"{path} already exists" in capsys.readouterr().err
    assert open(path).read() == before


def test_evaluate_json_is_the_printed_table_and_the_per_condition_rows(runs, capsys, tmp_path):
    """--json holds the table's numbers unrounded: each row's means and headline median
    are those of the per-condition rows of the same call (an independent record of the
    same rollouts), its printed values are them rounded, and the file is never overwritten."""
    straight, _ = runs
    table_path, rows_path = str(tmp_path / "table.json"), str(tmp_path / "rows.csv")
    assert evaluate_script.main([straight, "--conditions", "5", "--seed", "3", "--json", table_path,
                                 "--per-condition", rows_path, "--best"]) == 0
    out = capsys.readouterr().out
    table = json.load(open(table_path))
    assert (table["task"], table["best"], table["unseen_conditions"], table["unseen_seed"]) == ("pointmass", True, 5, 3)
    assert (table["training_conditions"], table["headline"]) == (4, "final_distance")
    rows = list(csv.DictReader(open(rows_path)))
    for key, rollouts in (("local", "local"), ("policy_train", "policy_seen"), ("policy_test", "policy_unseen")):
        group = [r for r in rows if r["rollouts"] == rollouts]
        row = table["rows"][key]
        assert row["cost"] == pytest.approx(np.mean([float(r["cost"]) for r in group]), rel=1e-5)
        assert row["final_distance"] == pytest.approx(np.mean([float(r["final_distance"]) for r in group]), rel=1e-5)
        assert row["median_final_distance"] == pytest.approx(
            np.median([float(r["final_distance"]) for r in group]), rel=1e-5)
        assert row["diverged"] == sum(int(r["diverged"]) for r in group)
        line = next(line for line in out.splitlines() if line.startswith(row["label"]))
        assert line[24:].split()[2:6] == [f"{row['cost']:.4g}", f"{row['final_distance']:.4g}",
                                          str(row["diverged"]), f"{row['median_final_distance']:.4g}"]
    before = open(table_path).read()
    with pytest.raises(SystemExit) as exit_info:
        evaluate_script.main([straight, "--json", table_path])
    assert exit_info.value.code == 2 and f"{table_path} already exists" in capsys.readouterr().err
    assert open(table_path).read() == before
    with pytest.raises(SystemExit):
        evaluate_script.main([straight, "--json", str(tmp_path / "same"), "--per-condition", str(tmp_path / "same")])
    assert "name the same file" in capsys.readouterr().err


def test_sweep_evaluates_its_runs_on_one_fixed_set(runs, capsys, tmp_path):
    """sweep.py --evaluate: the last iteration and best/ of each run on the same fresh
    conditions, each kept as evaluate.py's own table (the same numbers as evaluate.py run
    directly on that set) and summarised in a column; an evaluation kept is not run again."""
    from scripts import sweep

    straight, _ = runs
    output = str(tmp_path / "table")
    assert sweep.main(["--output", output, "--existing", straight, "--evaluate", "3", "--evaluate-seed", "2"]) == 0
    out = capsys.readouterr().out
    best = json.load(open(os.path.join(straight, "best.json")))["iteration"] + 1
    [row] = json.load(open(os.path.join(output, "summary.json")))
    for which, iteration, flags in (("last", 4, []), ("best", best, ["--best"])):
        kept = json.load(open(os.path.join(output, f"straight-{which}{iteration}-fixed3s2.json")))
        direct = str(tmp_path / f"{which}.json")
        assert evaluate_script.main([straight, "--conditions", "3", "--seed", "2", "--json", direct, *flags]) == 0
        assert kept["rows"]["policy_test"] == json.load(open(direct))["rows"]["policy_test"]
        assert (kept["iteration"], kept["best"]) == (iteration, which == "best")
        unseen = kept["rows"]["policy_test"]
        assert row["fixed"][which] == {"iteration": iteration, "mean": unseen["final_distance"],
                                       "median": unseen["median_final_distance"], "success": None}
    assert "fixed 3 (seed 2): last; best/" in out and "(it 4); " in out and f"(it {best}) |" in out

    assert os.path.exists(os.path.join(output, "straight-last4-fixed3s2.log"))

    def no_evaluation(*args, **kwargs):
        raise AssertionError("evaluated again")

    popen, sweep.subprocess.Popen = sweep.subprocess.Popen, no_evaluation
    try:  # kept and this run's: reused
        targets = sweep.fixed_set_targets(output, {"straight": straight}, 3, 2)
        assert sweep.evaluate_fixed_set(output, targets, 3, 2, dict(os.environ))
        # Another run of the same name (an --existing directory elsewhere) finds the file
        # of this one: named, not reused, not overwritten, and the sweep exits 1.
        other = str(tmp_path / "elsewhere" / "straight")
        shutil.copytree(straight, other)
        before = open(os.path.join(output, "straight-last4-fixed3s2.json")).read()
        targets = sweep.fixed_set_targets(output, {"straight": other}, 3, 2)
        assert not sweep.evaluate_fixed_set(output, targets, 3, 2, dict(os.environ))
        assert "straight: not reused: " in capsys.readouterr().out
        assert sweep.fixed_set_summary(targets, "straight", 3, 2) == {}
        assert open(os.path.join(output, "straight-last4-fixed3s2.json")).read() == before
    finally:
        sweep.subprocess.Popen = popen


def test_sensitivity_rows_at_offset_zero_are_the_evaluation_rollouts(runs, capsys, tmp_path):
    """scripts/sensitivity.py: at offset 0 each training condition's local and policy
    rollouts are evaluate.py's; a shifted row starts from the shifted condition value, and
    shifting a condition's start changes where its rollouts end (one of its two shifts may
    land as near the target as the unshifted start, by chance: a closed loop converges); a
    column the task does not have is refused in one line."""
    from scripts import sensitivity

    straight, _ = runs
    evaluated = str(tmp_path / "evaluated.csv")
    assert evaluate_script.main([straight, "--conditions", "1", "--per-condition", evaluated]) == 0
    reference = {(r["rollouts"], int(r["condition"])): r for r in csv.DictReader(open(evaluated))}
    shifted = str(tmp_path / "shifted.csv")
    assert sensitivity.main([straight, "--column", "0", "--offsets=-0.3,0,0.3", "--csv", shifted]) == 0
    rows = list(csv.DictReader(open(shifted)))
    assert len(rows) == 2 * 4 * 3
    moved = {}
    for row in rows:
        source = reference[("local" if row["actor"] == "local" else "policy_seen", int(row["condition"]))]
        assert float(row["value"]) == pytest.approx(float(source["c0"]) + float(row["offset"]), abs=1e-6)
        if float(row["offset"]) == 0:
            assert float(row["final_distance"]) == pytest.approx(float(source["final_distance"]), rel=1e-4, abs=1e-6)
        else:
            elsewhere = float(row["final_distance"]) != pytest.approx(float(source["final_distance"]), rel=1e-3)
            key = (row["actor"], row["condition"])
            moved[key] = moved.get(key, False) or elsewhere
    assert len(moved) == 2 * 4 and all(moved.values()), moved
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        sensitivity.main([straight, "--column", "99", "--offsets=0"])
    assert exit_info.value.code == 2
    assert "out of range" in capsys.readouterr().err


@pytest.mark.parametrize("args, message", [
    (["--task", "juggling"], "unknown task"),
    (["--task", ""], "--task is empty; the tasks: cuboid"),
    (["--set", "policy_hidden=[64]"], "comma-separated integers, e.g. 64,64"),
    (["--set", "policy_time_input=yes"], "(true, false, 1 or 0)"),
    (["--iterations", "0"], "positive"),
    (["--keep-checkpoints", "0"], "positive"),
    (["--samples", "-3"], "positive"),
    (["--conditions", "two"], "not an integer"),
    (["--kl-step", "nan"], "positive"),
    (["--set", "condition_sampling=thesis"], "not defined for task 'finger'"),
    (["--set", "condition_jitter=0.01"], "condition_jitter is not defined for task 'finger'"),
    (["--set", "condition_jitter=-1"], "condition_jitter must be"),
    (["--set", "policy_input_noise=0.002"], "policy_input_noise is not defined for task 'finger'"),
    (["--set", "policy_input_noise=-1"], "policy_input_noise must be"),
    (["--seed", "99999999999999999999"], "at most 4294967295"),
    (["--set", "policy_hidden=0"], "policy_hidden must be"),
    (["--set", "policy_hidden=-4"], "policy_hidden must be"),
    (["--set", "policy_hidden=,"], "policy_hidden must be"),
    (["--set", "policy_history=-1"], "policy_history must be"),
    (["--set", "memory_states=2.5"], "not a valid int"),
    (["--set", "policy_state_input=true"], "privileged_state"),
    # Batches no machine holds: refused before anything is sampled or compiled.
    (["--samples", "1000000000"], "this batch needs more than"),
    (["--test-conditions", "10000000000"], "this batch needs more than"),
    (["--conditions", "1000000000"], "this batch needs more than"),
])
def test_bad_arguments_get_one_line_and_exit_2(args, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        train.main([*args, "--output", str(tmp_path / "x")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("horizon, problem", [("0", "T must be a positive integer, got 0"),
                                              ("1", "T must be at least 2, got 1")])
def test_a_horizon_below_two_is_one_problem(horizon, problem, capsys, tmp_path):
    with pytest.raises(SystemExit):
        train.main(["--task", "pointmass", "--set", f"T={horizon}", "--output", str(tmp_path / "x")])
    assert capsys.readouterr().err.strip().endswith(f"error: {problem}")


def test_an_empty_output_is_refused_not_replaced_by_the_default(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--task", "pointmass", "--output", ""])
    assert exit_info.value.code == 2 and "--output is empty" in capsys.readouterr().err
    assert not os.listdir(tmp_path)  # no runs/pointmass-seed0 in its place


def test_refuses_to_overwrite_or_mismatched_resume(runs, capsys):
    straight, _ = runs
    before = open(os.path.join(straight, "metrics.jsonl")).read()
    with pytest.raises(SystemExit) as exit_info:
        _train("--iterations", "4", "--output", straight)
    assert exit_info.value.code == 2 and "already holds a run" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _train("--iterations", "5", "--output", straight, "--resume", "--seed", "7")
    assert "different seed" in capsys.readouterr().err
    assert open(os.path.join(straight, "metrics.jsonl")).read() == before


def test_corrupt_or_missing_checkpoint_is_a_one_line_error(runs, tmp_path, capsys):
    straight, _ = runs
    broken = tmp_path / "broken"
    os.makedirs(broken)
    for name in ("run.json", "metrics.jsonl"):
        (broken / name).write_text(open(os.path.join(straight, name)).read())
    with pytest.raises(SystemExit) as exit_info:
        evaluate_script.main([str(broken)])
    assert exit_info.value.code == 2 and "checkpoint" in capsys.readouterr().err
    (broken / "run.json").write_text("{not json")
    with pytest.raises(SystemExit):
        evaluate_script.main([str(broken)])
    assert "unreadable" in capsys.readouterr().err


def test_deterministic_gpu_ops_reach_xla_flags(monkeypatch, capsys, tmp_path):
    from scripts.cli import set_deterministic_gpu_ops

    # Appended to the flags already given, never clobbering them; a repeat replaces itself.
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x --xla_gpu_deterministic_ops=false"}
    assert set_deterministic_gpu_ops(True, env) == "--xla_dump_to=/tmp/x --xla_gpu_deterministic_ops=true"
    assert set_deterministic_gpu_ops(True, env) == env["XLA_FLAGS"] and env["XLA_FLAGS"].count("determin") == 1
    assert set_deterministic_gpu_ops(False, {}) == "--xla_gpu_deterministic_ops=false"
    # train.py sets it from its flag (default off until its GPU cost is measured) before
    # importing jax, i.e. before any later failure: a bad task still gets here.
    for flags, expected in (([], "false"), (["--no-deterministic"], "false"), (["--deterministic"], "true")):
        monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
        with pytest.raises(SystemExit):
            train.main(["--task", "juggling", "--output", str(tmp_path / "x"), *flags])
        assert os.environ["XLA_FLAGS"] == ("--xla_force_host_platform_device_count=1 "
                                           f"--xla_gpu_deterministic_ops={expected}")
    assert train.DETERMINISTIC_DEFAULT is False
    capsys.readouterr()


def test_problem_counters_are_listed_generically():
    from gpsjax.run import report

    healthy = {"iteration": 0, "trajopt_fallbacks": 0, "policy_loss": 0.3, "dynamics_fit_failures": 0,
               "policy_kl_nonfinite": 0, "policy_dropped_samples": 0, "invalid_samples": 0}
    assert report.problems(healthy) == {} and report.problem_status(healthy) == ""
    sick = {"iteration": 1, "trajopt_fallbacks": [1, 2], "policy_loss": float("nan"),
            "policy_dropped_samples": 40, "policy_prior_failures": 3, "cylinder_fit_failures": 1}
    assert report.problems(sick) == {"trajopt_fallbacks": 3, "policy_dropped_samples": 40,
                                         "policy_loss": 1, "policy_prior_failures": 3,
                                         "cylinder_fit_failures": 1}
    assert report.problem_status(sick) == ("fallbacks=3 pol_prior_fail=3 dropped=40 loss_nan=1 "
                                               "cylinder_fit_failures=1")
    lines = report.problem_summary([healthy, sick, {**sick, "iteration": 2}])
    assert lines[0].startswith("WARNING: problems in 2 of 3 iterations")
    assert "  6 dual-search fallbacks (controller kept): in 2 iteration(s), last in iteration 3" in lines
    assert "  non-finite policy loss: in 2 iteration(s), last in iteration 3" in lines
    assert report.problem_summary([healthy])[0].startswith("problem counters: all zero")


def test_problems_compile_phase_and_integer_ticks_on_the_progress_line(tmp_path, monkeypatch, capsys):
    from gpsjax.run import experiment, report, run_files

    # Two diverged unseen rollouts in every iteration, as the evaluation would count them.
    real = experiment.evaluation_summary
    monkeypatch.setattr(experiment, "evaluation_summary",
                        lambda *a, **k: {**real(*a, **k), "policy_test_invalid": 2})
    directory = str(tmp_path / "sick")
    assert train.main(["--task", "pointmass", "--test-conditions", "8", "--iterations", "2",
                       "--output", directory]) == 0
    captured = capsys.readouterr()
    assert "compiling the first iteration" in captured.out
    # The CPU estimate only where the compile cache cannot hold the programs yet.
    assert train.compile_notice(tasks.get("pointmass"), "cpu").startswith(
        "compiling the first iteration (about 30 s on a 2-core CPU")
    (tmp_path / "warm").mkdir()
    (tmp_path / "warm" / "entry").write_text("a stored program")
    assert "reading it from the compile cache" in train.compile_notice(tasks.get("pointmass"), "cpu",
                                                                       str(tmp_path / "warm"))
    assert train.compile_notice(tasks.get("finger"), "gpu") == "compiling the first iteration..."
    assert train.headline_unit("final_angle_error_deg") == "deg" and train.headline_unit("final_distance") == ""
    assert "iteration 1: " in captured.err and "s, compile included" in captured.err  # the bar's line
    assert "PROBLEMS=eval_unseen_invalid=2" in captured.err
    assert "WARNING: problems in 2 of 2 iterations" in captured.out
    assert "  4 diverged policy rollouts, unseen conditions: in 2 iteration(s)" in captured.out
    assert _train("--iterations", "3", "--output", directory, "--resume") == 0
    assert "iteration 3: " in (out := capsys.readouterr().out) and "PROBLEMS=eval_unseen_invalid=2" in out
    # The learning curve's iteration axis has whole numbers only.
    figure = report.learning_curve_figure(tasks.get("pointmass"), run_files.read_metrics(directory))
    for axis in figure.axes:
        ticks = axis.get_xticks()
        assert len(ticks) and all(float(t).is_integer() for t in ticks), ticks


def test_compile_cache_counter_tells_a_compile_from_a_cache_read(tmp_path):
    """A fresh process compiles a program and stores it; a second one reads it back: the
    counter train.py reports after the first iteration sees a miss, then a hit."""
    code = (
        "import jax, jax.numpy as jnp\n"
        "from gpsjax.run import experiment\n"
        f"directory = experiment.enable_compile_cache({str(tmp_path)!r})\n"
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)\n"
        "with experiment.CompileCacheCounter() as counter:\n"
        "    jax.jit(lambda x: jnp.sin(x) * 3 + 1)(jnp.arange(7.0)).block_until_ready()\n"
        "print(counter.hits, counter.misses, '|', counter.describe(directory))\n")
    outputs = [out.strip().splitlines()[-1] for out in fresh_process_outputs(code)]
    (hits, misses), (hits_again, misses_again) = (map(int, o.split("|")[0].split()) for o in outputs)
    assert hits == 0 and misses >= 1 and f"{misses} program" in outputs[0] and "compiled and stored" in outputs[0]
    assert (hits_again, misses_again) == (misses, 0) and "read from the compile cache" in outputs[1], outputs


def test_the_plot_is_redrawn_first_last_and_at_most_every_interval():
    from gpsjax.run import experiment

    directory = "/nonexistent/plot-due"
    interval = experiment.PLOT_INTERVAL_S
    times = [0.0, 1.0, interval - 0.5, interval + 0.5, interval + 1.0, interval + 2.0]
    due = [experiment.plot_due(directory, i, len(times), now) for i, now in enumerate(times)]
    # first, then nothing until the interval has passed since it, then the last one
    assert due == [True, False, False, True, False, True]


def test_the_memory_check_is_a_lower_bound_on_the_trajectories():
    """batch_bytes counts the float32 trajectories of an iteration's larger rollout batch
    (N x M samples, or the local and policy rollouts of the N conditions and the evaluated
    ones), T steps of dX + dU + dO each; check_memory refuses only above the memory it is
    given."""
    from types import SimpleNamespace

    from gpsjax.run import experiment, run_config

    config = SimpleNamespace(conditions=4, samples=30, T=100)
    env = SimpleNamespace(dX=14, dU=6, dO=60)
    expected = 4 * (14 + 6 + 60) * 100 * (2 * 4 + 120)  # the evaluation: 128 rollouts against 120 samples
    assert experiment.batch_bytes(config, env, 120) == expected
    assert experiment.batch_bytes(config, env, 10) == 4 * (14 + 6 + 60) * 100 * (4 * 30)
    experiment.check_memory(config, env, 120, available=expected)  # fits exactly: no error
    with pytest.raises(run_config.RunError, match="4 conditions x 30 samples"):
        experiment.check_memory(config, env, 120, available=expected - 1)
    # A deployed average or ensemble rolls the last fit out beside it: N + 120 more rows.
    for deployed in (dict(policy_average_decay=0.5), dict(policy_ensemble=3)):
        both = SimpleNamespace(conditions=4, samples=30, T=100, **deployed)
        assert experiment.batch_bytes(both, env, 120) == 4 * (14 + 6 + 60) * 100 * (3 * 4 + 2 * 120)
    assert experiment.batch_bytes(SimpleNamespace(conditions=4, samples=30, T=100, policy_ensemble=1),
                                  env, 120) == expected



@pytest.mark.parametrize("deployed_flag, deployed_name", [
    ("policy_average_decay=0.5", "moving average of its fits (decay 0.5)"),
    ("policy_ensemble=2", "mean action of its last 2 fits"),
])
def test_a_run_deploying_the_average_resumes_to_the_same_rows_and_evaluates_either_policy(
        runs, tmp_path, capsys, deployed_flag, deployed_name):
    """With policy_average_decay (or policy_ensemble) the per-iteration rows are the
    average's (the ensemble's): a resumed run writes the rows an uninterrupted one does
    (the checkpoint holds the average or the ensemble), and evaluate.py rolls out the
    deployed policy by default and the last fit with --last-fit, whose table is the one of
    the same run's checkpoint with the deployed policy left out."""
    from gpsjax.iteration.gps import evaluate, place_state
    from gpsjax.iteration.phases import without_deployed
    from gpsjax.run import experiment

    straight, resumed = str(tmp_path / "straight"), str(tmp_path / "resumed")
    average = ("--set", deployed_flag)
    assert _train("--iterations", "3", "--output", straight, *average) == 0
    assert _train("--iterations", "2", "--output", resumed, *average) == 0
    assert _train("--iterations", "3", "--output", resumed, "--resume") == 0
    a, b = metric_rows(straight), metric_rows(resumed)
    assert len(a) == len(b) == 3
    for row_a, row_b in zip(a, b):
        for key in row_a:
            np.testing.assert_allclose(row_a[key], row_b[key], rtol=1e-5, atol=1e-7, err_msg=key)
    # Every row shows the last fit beside the deployed average; a run without one does not.
    assert all(f"last_fit_{part}_final_distance" in row for row in a for part in ("train", "test", "validation"))
    assert not any(key.startswith("last_fit") for key in metric_rows(runs[0])[0])

    capsys.readouterr()
    assert evaluate_script.main([straight, "--conditions", "5"]) == 0
    deployed = capsys.readouterr().out
    assert evaluate_script.main([straight, "--conditions", "5", "--last-fit"]) == 0
    last_fit = capsys.readouterr().out
    assert deployed_name in deployed and "the S-step's last fit" in last_fit
    # The deployed run's table also holds the last fit's rows: those of --last-fit's table.
    lines = lambda out, label: next(line for line in out.splitlines() if line.startswith(label))[24:].split()[2:]
    assert lines(deployed, "last fit, unseen") == lines(last_fit, "global policy, unseen")
    assert not any(line.startswith("last fit") for line in last_fit.splitlines())
    run = experiment.load_run(straight, tasks.get("pointmass"))
    conditions = jnp.asarray(run.task.fresh_conditions(1, 5))
    for state, out in ((run.state, deployed), (without_deployed(run.state), last_fit)):
        cost = float(np.mean(evaluate(run.problem, place_state(state), conditions)["policy_test_cost"]))
        row = next(line for line in out.splitlines() if line.startswith("global policy, unseen"))
        np.testing.assert_allclose(float(row[24:].split()[2]), cost, rtol=1e-3)
    # A run that keeps no average has nothing else to roll out.
    with pytest.raises(SystemExit) as exit_info:
        evaluate_script.main([runs[0], "--last-fit"])
    assert exit_info.value.code == 2 and "keeps no moving average" in capsys.readouterr().err
