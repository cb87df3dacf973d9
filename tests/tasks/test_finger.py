"""The finger-positioning task end to end on CPU with a tiny horizon: the files a run
writes, resume equal to an uninterrupted run, cost falling, one compile for the lot."""

import json

import jax
import os

import numpy as np
import pytest

from gpsjax.run import checkpoint
from gpsjax.iteration.gps import evaluate, gps_iteration, gps_iteration_evaluating
from runs import metric_rows
from scripts import train

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow

# The PD start with the thesis' exploration noise (init_var 1e-4, no nu floor), not the
# finger defaults. In 8 steps from zero gains (the default start) the cost is the initial
# offset and gravity's pull, which no controller undoes that fast: it stayed at 2.01-2.02
# over 4 iterations. From the PD law it falls, with the thesis noise; the defaults' 1e-3
# made it drift up (seen at T = 8 to 100). The zero start end to end: test_cylinder.
TINY = ["--start", "pd", "--set", "init_var=1e-4", "--set", "nu_min=1e-6",
        "--horizon", "8", "--samples", "4", "--conditions", "2", "--test-conditions", "2",
        "--set", "policy_hidden=16", "--set", "policy_steps=20", "--set", "policy_batch=16",
        "--set", "dynamics_buffer=8", "--set", "policy_buffer=8", "--set", "dynamics_clusters=2",
        "--set", "policy_clusters=2", "--set", "em_iterations=2", "--no-progress"]


@pytest.fixture(scope="module")
def finger_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("finger")
    straight, resumed = str(root / "straight"), str(root / "resumed")
    programs = (gps_iteration, evaluate, gps_iteration_evaluating)
    compiled = [program._cache_size() for program in programs]
    assert train.main(["--task", "finger", "--iterations", "4", "--output", straight, *TINY]) == 0
    assert train.main(["--task", "finger", "--iterations", "2", "--output", resumed, *TINY]) == 0
    assert train.main(["--task", "finger", "--iterations", "4", "--output", resumed, "--resume", *TINY]) == 0
    new_programs = tuple(program._cache_size() - before for program, before in zip(programs, compiled))
    return straight, resumed, new_programs


def test_finger_run_writes_its_files_and_cost_falls(finger_runs):
    straight, _, _ = finger_runs
    assert sorted(os.listdir(straight)) == ["best", "best.json", "checkpoints", "learning_curve.png", "metrics.jsonl",
                                            "run.json"]
    record = json.load(open(os.path.join(straight, "run.json")))
    assert record["task"] == "finger" and record["config"]["T"] == 8
    rows = metric_rows(straight)
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3]
    assert rows[-1]["local_cost"] < rows[0]["local_cost"]
    assert all(r["invalid_samples"] == 0 and r["trajopt_fallbacks"] == 0 for r in rows)
    assert all(np.isfinite(r["policy_test_final_joint_error_deg"]) for r in rows)
    assert checkpoint.latest_step(os.path.join(straight, "checkpoints")) == 4


def test_finger_resume_matches_uninterrupted_run(finger_runs):
    straight, resumed, _ = finger_runs
    a, b = metric_rows(straight), metric_rows(resumed)
    assert len(a) == len(b) == 4
    for row_a, row_b in zip(a, b):
        for key in row_a:
            np.testing.assert_allclose(row_a[key], row_b[key], rtol=1e-5, atol=1e-6, err_msg=key)


def test_three_runs_and_a_resume_compile_each_program_once(finger_runs):
    """The default loop is one program (the iteration with its evaluation batch): compiled
    once for three runs and a resume, and neither two-program half at all."""
    _, _, new_programs = finger_runs
    assert new_programs == (0, 0, 1)


def test_a_loaded_run_evaluates_with_the_training_runs_program(finger_runs):
    """A run read back from disk (run.json's config, the checkpoint) is the same static
    signature as the state training produced: a resume without the --set flags reuses the
    compiled iteration program (run.json stores policy_hidden as a JSON list; as a list it
    was a different static value and the program compiled again)."""
    import tasks
    from gpsjax.run import experiment

    straight, _, _ = finger_runs
    run = experiment.load_run(straight, tasks.get)
    assert run.config.policy_hidden == (16,)
    compiled = gps_iteration_evaluating._cache_size()
    problem, tests = experiment.loop_inputs(run)  # train.py's batch, as its loop passes it
    _, _, evaluation = gps_iteration_evaluating(problem, run.state, jax.random.PRNGKey(0), tests)
    assert gps_iteration_evaluating._cache_size() == compiled
    assert np.isfinite(np.asarray(evaluation["policy_test"].X)).all()


def test_zero_start_is_the_thesis_start_and_the_default(tmp_path):
    """--start zero (and the default start) gives the thesis' controllers (K = 0, k = 0,
    Sigma = init_var I), --start pd finger's PD law, and the choice is kept in run.json
    for resume."""
    import tasks
    from gpsjax.run import experiment, run_config

    sizes = dict(T=8, samples=4, conditions=2, policy_hidden=(16,), dynamics_buffer=8, policy_buffer=8,
                 dynamics_clusters=2, policy_clusters=2, init_var=1e-4, iterations=1)
    zero = experiment.build_run(str(tmp_path / "z"), tasks.get("finger"), 0, dict(sizes), 2, 0, start="zero")
    pd = experiment.build_run(str(tmp_path / "p"), tasks.get("finger"), 0, dict(sizes), 2, 0, start="pd")
    c = jax.device_get(zero.state.controllers)
    assert np.all(c.K == 0) and np.all(c.k == 0)
    np.testing.assert_allclose(c.cov, np.broadcast_to(1e-4 * np.eye(16), c.cov.shape), rtol=1e-6)
    # The named PD start: u = KP (q* - q) - KD qdot, so K holds -KP on the angles.
    from tasks import finger

    K = jax.device_get(pd.state.controllers.K)
    np.testing.assert_allclose(K[0, 0, :, :16], -finger.KP * np.eye(16))
    np.testing.assert_allclose(K[0, 0, :, 16:], -finger.KD * np.eye(16))
    assert zero.record["start"] == "zero" and pd.record["start"] == "pd"
    # The task's own start is the thesis' zero gains. Without an explicit init_var each
    # start explores with its own: zero gains with 10 % of the torque range (the thesis'
    # relative noise), the PD law with 1e-3.
    del sizes["init_var"]
    run = experiment.build_run(str(tmp_path / "task"), tasks.get("finger"), 0, dict(sizes), 2, 0, start="task")
    c = jax.device_get(run.state.controllers)
    assert np.all(c.K == 0) and np.all(c.k == 0) and run.config.init_var == pytest.approx(5e-3)
    # The same choice of init_var for the named starts (make_config is where build_run makes it).
    for start, init_var in (("zero", 5e-3), ("pd", 1e-3)):
        config, _ = run_config.make_config(tasks.get("finger"), dict(sizes), start)
        assert config.init_var == pytest.approx(init_var), start
    with pytest.raises(run_config.RunError, match="unknown start"):
        experiment.build_run(str(tmp_path / "x"), tasks.get("finger"), 0, dict(sizes), 2, 0, start="pd-ish")
