"""Checkpoint restore across a GPSConfig that gained or lost a traced field, pruning, and best/'s
repair after pruning (plain pytrees, no MJX)."""

import os
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

from gpsjax.run import checkpoint


def _tree(**config):
    return {"config": {name: jnp.asarray(value, jnp.float32) for name, value in config.items()},
            "x": jnp.arange(3.0, dtype=jnp.float32)}


def test_a_config_field_added_since_the_save_takes_the_templates_value(tmp_path):
    """A run saved before a config field existed resumes with that field at the value the
    template (run.json, else the default) gives it; every stored array comes back."""
    saved = _tree(policy_lr=1.5e-3)
    saved["x"] = saved["x"] + 10.0
    checkpoint.save(str(tmp_path), 1, saved)
    step, restored = checkpoint.restore(str(tmp_path), _tree(policy_lr=0.0, policy_weight_decay=0.0))
    assert step == 1
    np.testing.assert_array_equal(restored["x"], [10.0, 11.0, 12.0])
    assert float(restored["config"]["policy_lr"]) == pytest.approx(1.5e-3)
    assert float(restored["config"]["policy_weight_decay"]) == 0.0


def test_a_config_field_no_longer_traced_is_left_out(tmp_path):
    """A field that was a traced leaf when the run was saved and is static (or gone) now,
    as policy_averaging became, does not block the restore: the rest comes back whole."""
    saved = _tree(policy_lr=1.5e-3, policy_averaging=0.0)
    saved["x"] = saved["x"] + 10.0
    checkpoint.save(str(tmp_path), 1, saved)
    step, restored = checkpoint.restore(str(tmp_path), _tree(policy_lr=0.0))
    assert step == 1 and set(restored["config"]) == {"policy_lr"}
    np.testing.assert_array_equal(restored["x"], [10.0, 11.0, 12.0])
    assert float(restored["config"]["policy_lr"]) == pytest.approx(1.5e-3)
    # Only config leaves may go: a stored array the run no longer has is still refused.
    extra = _tree(policy_lr=1e-3)
    extra["y"] = jnp.zeros(2)
    checkpoint.save(str(tmp_path / "other"), 1, extra)
    with pytest.raises(checkpoint.CheckpointError, match="holds an array y that this run does not have"):
        checkpoint.restore(str(tmp_path / "other"), _tree(policy_lr=0.0))
    with pytest.raises(checkpoint.CheckpointError, match="holds an array y"):  # with an added field too
        checkpoint.restore(str(tmp_path / "other"), _tree(policy_lr=0.0, policy_weight_decay=0.0))


def test_any_other_missing_array_is_still_refused(tmp_path):
    checkpoint.save(str(tmp_path), 1, _tree(policy_lr=1e-3))
    template = _tree(policy_lr=0.0)
    template["y"] = jnp.zeros(2)
    with pytest.raises(checkpoint.CheckpointError, match="holds no array y"):
        checkpoint.restore(str(tmp_path), template)
    shapes = _tree(policy_lr=0.0, policy_weight_decay=0.0)
    shapes["x"] = jnp.zeros(4)  # an added field does not excuse a shape mismatch
    with pytest.raises(checkpoint.CheckpointError, match="shape"):
        checkpoint.restore(str(tmp_path), shapes)


def test_a_damaged_sidecar_is_named_for_what_it_records(tmp_path):
    from gpsjax.run import run_files

    (tmp_path / "best.json").write_text("{not json")
    with pytest.raises(checkpoint.CheckpointError, match=r"^best-iteration record .*best\.json is unreadable"):
        run_files.read_best(str(tmp_path))
    (tmp_path / "run.json").write_text("{not json")
    with pytest.raises(checkpoint.CheckpointError, match=r"^run record .*run\.json is unreadable"):
        checkpoint.read_sidecar(str(tmp_path / "run.json"))
    with pytest.raises(checkpoint.CheckpointError, match="^no run record at"):
        checkpoint.read_sidecar(str(tmp_path / "missing.json"))


def test_prune_keeps_the_newest_and_the_protected_step_and_never_half_deletes(tmp_path, monkeypatch):
    """prune(keep) leaves the newest ``keep`` steps and the protected one (best/'s), each
    intact; a kill inside a deletion leaves an unfinished save (which steps() does not list
    and remove_unfinished clears), never a half-deleted step that looks like a checkpoint."""
    directory = str(tmp_path)
    for step in (1, 2, 3, 4):
        tree = _tree(policy_lr=1e-3)
        tree["x"] = tree["x"] + step
        checkpoint.save(directory, step, tree)
    checkpoint.prune(directory, 2, protect=1)
    assert checkpoint.steps(directory) == [1, 3, 4]
    assert [checkpoint.check(directory, s) for s in (1, 3, 4)] == [None, None, None]
    step, restored = checkpoint.restore(directory, _tree(policy_lr=0.0), 1)
    assert step == 1 and np.asarray(restored["x"]).tolist() == [1.0, 2.0, 3.0]

    def killed(path, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint.shutil, "rmtree", killed)
    with pytest.raises(KeyboardInterrupt):
        checkpoint.prune(directory, 1)
    monkeypatch.undo()
    assert checkpoint.steps(directory) == [3, 4]  # 1 renamed to an unfinished save, then "killed"
    assert checkpoint.remove_unfinished(directory) == [f"1{checkpoint.UNFINISHED}-pruned"]
    assert sorted(os.listdir(directory)) == ["3", "4"]
    with pytest.raises(ValueError, match="keep must be at least 1"):
        checkpoint.prune(directory, 0)


def test_best_is_repaired_from_its_own_copy_once_its_checkpoint_is_pruned(tmp_path):
    """After pruning, best/ may hold the only copy of the best iteration: a lost best.json
    is rebuilt from that copy; with best/ gone too, the choice falls to the best iteration
    whose checkpoint is kept, and the repair line says so."""
    from types import SimpleNamespace

    from gpsjax.run import run_files

    task = SimpleNamespace(headline="final_distance")
    directory, steps_dir = str(tmp_path), str(tmp_path / run_files.CHECKPOINTS)
    for step in (1, 2, 3, 4):
        tree = _tree(policy_lr=1e-3)
        tree["x"] = tree["x"] + step
        checkpoint.save(steps_dir, step, tree)
    rows = [{"iteration": i, "policy_validation_final_distance": v} for i, v in enumerate([3.0, 1.0, 2.0, 2.5])]
    run_files.save_best(directory, 2, 1.0)
    checkpoint.prune(steps_dir, 1)  # unprotected: step 2 now lives in best/ only
    assert checkpoint.steps(steps_dir) == [4]
    os.remove(os.path.join(directory, run_files.BEST_RECORD))
    line = run_files.reconcile_best(directory, task, rows)
    assert "they now hold iteration 2, the best validation score of the 2 iterations whose checkpoint is kept" in line
    assert run_files.read_best(directory) == {"iteration": 1, "score": 1.0}
    assert checkpoint.steps(os.path.join(directory, run_files.BEST)) == [2]
    _, restored = checkpoint.restore(os.path.join(directory, run_files.BEST), _tree(policy_lr=0.0), 2)
    assert np.asarray(restored["x"]).tolist() == [2.0, 3.0, 4.0]
    assert run_files.reconcile_best(directory, task, rows) is None  # now consistent
    shutil.rmtree(os.path.join(directory, run_files.BEST))
    line = run_files.reconcile_best(directory, task, rows)
    assert "iteration 4, the best validation score of the 1 iterations whose checkpoint is kept" in line
    assert run_files.read_best(directory) == {"iteration": 3, "score": 2.5}
    assert checkpoint.steps(os.path.join(directory, run_files.BEST)) == [4]


def test_a_step_sealed_with_another_identity_is_refused_and_an_older_one_restores(tmp_path):
    """The seal keeps what made the state (a run's task, seed, ...): a restore that says
    otherwise is refused by name, arrays that fit notwithstanding; copies carry it along;
    a step sealed without one (before identities were kept) restores as before."""
    identity = {"task": "pointmass", "seed": 0, "test_conditions": 2}
    checkpoint.save(str(tmp_path), 1, _tree(policy_lr=1e-3), identity)
    step, _ = checkpoint.restore(str(tmp_path), _tree(policy_lr=0.0), identity=dict(identity))
    assert step == 1
    with pytest.raises(checkpoint.IdentityError, match=r"written by a run with seed 0, not 5"):
        checkpoint.restore(str(tmp_path), _tree(policy_lr=0.0), identity={**identity, "seed": 5})
    checkpoint.copy_step(str(tmp_path), 1, str(tmp_path / "best"))
    with pytest.raises(checkpoint.IdentityError, match=r"test_conditions 2, not 3"):
        checkpoint.restore(str(tmp_path / "best"), _tree(policy_lr=0.0), identity={**identity, "test_conditions": 3})
    assert checkpoint.check(str(tmp_path), 1) is None  # the identity is no file: the checksums still hold
    checkpoint.save(str(tmp_path / "old"), 1, _tree(policy_lr=1e-3))
    step, _ = checkpoint.restore(str(tmp_path / "old"), _tree(policy_lr=0.0), identity={**identity, "seed": 5})
    assert step == 1
