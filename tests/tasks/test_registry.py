"""The task registry (tasks/__init__.py): a task is a module of the tasks package that
defines TASK, found by its file name; adding one touches nothing else, gpsjax/ least of all."""

import pathlib
import textwrap

import numpy as np
import pytest

import tasks
from gpsjax.run import run_config

ROOT = pathlib.Path(__file__).resolve().parents[2]

# A task of its own, in its own file beside its own scene: a slider on a rail pushed from
# near 0 to x = 0.3, through the generic MJX wing (no Allegro hand anywhere).
TOY_SCENE = """<mujoco><option timestep="0.01"/><worldbody><body><joint name="x" type="slide" axis="1 0 0"
damping="1"/><geom size="0.05" mass="1"/></body></worldbody><actuator><motor joint="x" ctrlrange="-5 5"/>
</actuator></mujoco>
"""
TOY_MODULE = '''
"""A slider pushed to x = 0.3 (a test's toy task)."""
import pathlib

import jax.numpy as jnp
import numpy as np

from gpsjax.mjx import model, sim
from gpsjax.run.task import Task

TARGET = 0.3


def make_env():
    mj_model, mjx_model = model.load_model(pathlib.Path(__file__).with_name("toy_slider.xml"))
    return sim.make_environment(mj_model, mjx_model, substeps=5)


def cost(x, u):
    return 10.0 * (x[0] - TARGET) ** 2 + 1e-3 * jnp.sum(u ** 2)


def sample_conditions(rng, n):
    return rng.uniform(-0.05, 0.05, size=(n, 1)).astype(np.float32)


def metrics(X, U):
    return {"final_error": np.abs(X[:, -1, 0] - TARGET)}


TASK = Task(name="toy-slider", description="slider to x = 0.3", make_env=make_env, cost=cost,
            sample_conditions=sample_conditions, metrics=metrics, headline="final_error",
            defaults=dict(iterations=3, T=12, conditions=2, samples=5, policy_hidden=(16,), policy_steps=50,
                          policy_batch=16, dynamics_clusters=2, policy_clusters=2, dynamics_buffer=20,
                          policy_buffer=20, init_var=0.5, kl_step=2.0, em_iterations=2))
'''


def test_the_names_are_the_modules_of_the_package():
    """Independent truth: the files in tasks/ (names with _ read as -)."""
    files = sorted(p.stem.replace("_", "-") for p in (ROOT / "tasks").glob("*.py") if not p.stem.startswith("_"))
    assert tasks.names() == tuple(files)
    assert {"finger", "cylinder", "cylinder-thesis", "cuboid", "pointmass"} <= set(files)
    assert tasks.get("pointmass").name == "pointmass"


def test_an_unknown_name_is_one_line_and_a_run_error_where_a_run_asks():
    choices = ", ".join(tasks.names())
    with pytest.raises(tasks.UnknownTask, match=rf"^unknown task 'juggling'; choose one of {choices}$"):
        tasks.get("juggling")
    # The run shell turns a resolver's LookupError into its own one-line RunError.
    with pytest.raises(run_config.RunError, match=r"^unknown task 'juggling'; choose one of "):
        run_config.resolve_task("juggling", tasks.get)
    with pytest.raises(run_config.RunError, match=r"^unknown task 'juggling'$"):
        run_config.resolve_task("juggling", {}.__getitem__)
    # A name read from a run's record says where it came from (a task renamed since).
    with pytest.raises(run_config.RunError, match=r"^runs/a/run.json: unknown task 'juggling'; choose one of "):
        run_config.resolve_task("juggling", tasks.get, "runs/a/run.json")


def _add_module(monkeypatch, tmp_path, name: str, source: str) -> None:
    folder = tmp_path / "more_tasks"
    folder.mkdir(exist_ok=True)
    (folder / f"{name}.py").write_text(textwrap.dedent(source))
    monkeypatch.setattr(tasks, "__path__", [*tasks.__path__, str(folder)])
    monkeypatch.delitem(__import__("sys").modules, f"tasks.{name}", raising=False)


def test_a_module_whose_task_has_another_name_is_refused(monkeypatch, tmp_path):
    """run.json keeps the task's own name, and a saved run finds its task by it: a module
    whose TASK is named otherwise would make runs that cannot be reopened."""
    _add_module(monkeypatch, tmp_path, "renamed",
                "import dataclasses\nfrom tasks import pointmass\n"
                "TASK = dataclasses.replace(pointmass.TASK, name='other')\n")
    assert "renamed" in tasks.names()
    with pytest.raises(tasks.UnknownTask, match=r"defines the task 'other', not 'renamed'"):
        tasks.get("renamed")


@pytest.mark.slow  # compiles an MJX step and a GPS iteration (about a minute on 2 cores)
def test_a_new_mjx_task_joins_in_its_own_file_and_trains(monkeypatch, tmp_path):
    """A toy MJX task added as one module and one scene, on the package's path (here a
    folder outside the tree, so the tree stays as it is): it is listed, found by name, and
    GPS brings its slider toward the target."""
    _add_module(monkeypatch, tmp_path, "toy_slider", TOY_MODULE)
    (tmp_path / "more_tasks" / "toy_slider.xml").write_text(TOY_SCENE)
    assert "toy-slider" in tasks.names()
    task = run_config.resolve_task("toy-slider", tasks.get)

    import jax

    from gpsjax.iteration.gps import gps_iteration
    from gpsjax.run import experiment

    run = experiment.build_run(str(tmp_path / "run"), task, 0, {}, test_conditions=2)
    state, costs = run.state, []
    for i in range(run.iterations):
        state, metrics = gps_iteration(run.problem, state, jax.random.PRNGKey(i))
        costs.append(float(np.mean(metrics["sample_cost"])))
    assert np.all(np.isfinite(costs)) and costs[-1] < 0.5 * costs[0], costs
