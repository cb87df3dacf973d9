"""scripts/solver_accuracy.py: MuJoCo C only, so it is cheap on CPU."""

import numpy as np
import pytest

from scripts import solver_accuracy


def test_truncated_solve_drifts_from_converged_and_more_iterations_drift_less():
    ref, _ = solver_accuracy.rollout("cuboid", *solver_accuracy.REFERENCE, n=2, T=20, substeps=10)
    again, _ = solver_accuracy.rollout("cuboid", *solver_accuracy.REFERENCE, n=2, T=20, substeps=10)
    np.testing.assert_array_equal(ref, again)  # C is deterministic: the yardstick is stable
    drift = {it: np.abs(solver_accuracy.rollout("cuboid", it, 4, n=2, T=20, substeps=10)[0] - ref).max()
             for it in (1, 2)}
    assert drift[1] > 1e-3  # the fingertips reach the cuboid within 0.2 s: one iteration shows
    assert drift[2] < drift[1] / 3


def test_bad_settings_exit_nonzero(capsys):
    with pytest.raises(SystemExit) as err:
        solver_accuracy.main(["--settings", "2by4"])
    assert err.value.code != 0
    assert "ITERATIONSxLS_ITERATIONS" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--substeps", "0"], ["--T", "0"], ["--T", "-1"], ["--rollouts", "0"],
                                  ["--scenes", "nope"]])
def test_bad_sizes_and_scenes_get_one_line_before_the_table(argv, capsys):
    # Once a ZeroDivisionError, a zero-size or negative array, an unknown scene: all after
    # the table's header was printed.
    with pytest.raises(SystemExit) as err:
        solver_accuracy.main(argv)
    assert err.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert len(captured.err.strip().splitlines()) == 1 and ": error: argument " + argv[0] in captured.err
