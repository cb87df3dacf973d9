"""Checkpoint restore across a GPSConfig that gained or lost a traced field (plain pytrees, no MJX)."""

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
