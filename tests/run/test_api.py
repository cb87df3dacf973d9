"""The library's shape: gpsjax imports neither tasks/ nor scripts/ (tasks are handed to
it), and tasks are looked up by name in tasks/ alone."""

import ast
import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_gpsjax_imports_neither_tasks_nor_scripts():
    """Every gpsjax module imported in a fresh interpreter pulls in no tasks or scripts
    module (the old loop: gpsjax.run.experiment -> tasks.finger -> gpsjax)."""
    modules = sorted(f"gpsjax.{p.stem}" for p in (ROOT / "gpsjax").glob("*.py") if p.stem != "__init__")
    code = ("import importlib, sys\n"
            f"for name in {modules!r}: importlib.import_module(name)\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('tasks', 'scripts'))\n"
            "print(','.join(bad))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "", f"gpsjax imported {out.stdout.strip()}"


def test_gpsjax_sources_import_neither_tasks_nor_scripts():
    """Also the imports a fresh import does not run: inside functions, or by name through
    importlib (as experiment.load_task once did)."""
    found = []
    for path in sorted((ROOT / "gpsjax").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
                    "import_module", "__import__"):
                names = [ast.unparse(node.args[0]).strip("f'\"")] if node.args else []
            found += [f"{path.name}: {n}" for n in names if n.split(".")[0] in ("tasks", "scripts")]
    assert not found, found


def test_runs_take_a_task_object(tmp_path):
    """build_run takes a Task (a name is refused with a hint); load_run takes it back as
    the Task itself or as a resolver, and refuses a Task of another name."""
    import tasks
    from gpsjax.run import checkpoint, experiment, run_files, run_config

    pointmass = tasks.get("pointmass")
    with pytest.raises(run_config.RunError, match="takes a gpsjax.run.task.Task.*tasks.get"):
        experiment.build_run(str(tmp_path / "x"), "pointmass", 0, {}, 1)
    sizes = dict(iterations=1, T=3, conditions=1, samples=2, policy_hidden=(4,), dynamics_buffer=4,
                 policy_buffer=4)
    run = experiment.build_run(str(tmp_path / "run"), pointmass, 0, sizes, 1)
    run_files.prepare_directory(run, resume=False)
    checkpoint.save(os.path.join(run.directory, run_files.CHECKPOINTS), 1, run.state)
    for source in (pointmass, tasks.get):
        assert experiment.load_run(run.directory, source).task is pointmass
    import dataclasses

    other = dataclasses.replace(pointmass, name="mine")
    with pytest.raises(run_config.RunError, match="of task 'pointmass', not 'mine'"):
        experiment.load_run(run.directory, other)


def test_wheel_ships_the_models_and_builds_a_finger_iteration(tmp_path):
    """A wheel built from the repo (pip, no build isolation, from a copy of the sources)
    holds the scenes, and gpsjax imported from it outside the source tree loads every
    scene (gpsjax.mjx.sim reads them with importlib.resources) and builds a GPS iteration
    of the finger task (tiny: T = 4, one condition, two samples) down to its StableHLO."""
    import shutil
    import zipfile

    from gpsjax.allegro import hand

    source = tmp_path / "src"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    for name in ("gpsjax", "tasks", "models", "scripts"):
        shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                            "-w", str(tmp_path / "dist"), str(source)], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("gpsjax-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    scenes = sorted(p.name for p in (ROOT / "models").glob("*.xml"))
    assert scenes and all(f"gpsjax/models/{s}" in names for s in scenes), names
    assert "tasks/finger.py" in names and "gpsjax/run/task.py" in names
    # The console commands: each entry point names a main that the wheel holds.
    (entry_points,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
    commands = dict(line.split(" = ") for line in zipfile.ZipFile(wheel).read(entry_points).decode().splitlines()
                    if " = " in line)
    assert commands == {"gpsjax-train": "scripts.train:main", "gpsjax-evaluate": "scripts.evaluate:main",
                        "gpsjax-render": "scripts.render:main"}
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = ("import gpsjax, pathlib\n"
            "from gpsjax.mjx import model\n"
            "from gpsjax.allegro import hand\n"
            f"site = pathlib.Path({str(site)!r})\n"
            "assert pathlib.Path(gpsjax.__file__).is_relative_to(site), gpsjax.__file__\n"
            "assert model.MODELS_DIR.is_relative_to(site), model.MODELS_DIR\n"
            "for name in hand.scene_names():\n"
            "    mj_model, _ = hand.load_hand(hand.scene_path(name))\n"
            "    print(name, mj_model.nq)\n"
            "import jax, numpy as np, tasks\n"
            "from gpsjax import gps_iteration\n"
            "from gpsjax.run import experiment\n"
            "assert pathlib.Path(tasks.__file__).is_relative_to(site), tasks.__file__\n"
            "small = dict(T=4, conditions=1, samples=2, policy_steps=2, policy_batch=4, dynamics_buffer=4,\n"
            "             policy_buffer=4, dynamics_clusters=2, policy_clusters=2, em_iterations=1)\n"
            "run = experiment.build_run(str(site / 'run'), tasks.get('finger'), 0, small, test_conditions=1)\n"
            # Lowered, not compiled: every file the program is built from is read from the wheel
            # by then, and XLA's compile (most of a minute on a 2-core CPU) reads none.
            "lowered = gps_iteration.lower(run.problem, run.state, jax.random.PRNGKey(0))\n"
            "state, metrics = lowered.out_info\n"
            "assert metrics['sample_cost'].shape == (1,) and state.iteration.shape == (), metrics\n"
            "print('lowered', metrics['sample_cost'].shape)\n"
            "import contextlib, io, importlib\n"
            "for target in ('scripts.train:main', 'scripts.evaluate:main', 'scripts.render:main'):\n"
            "    module, function = target.split(':')\n"
            "    module = importlib.import_module(module)\n"
            "    assert pathlib.Path(module.__file__).is_relative_to(site), module.__file__\n"
            "    try:\n"
            "        with contextlib.redirect_stdout(io.StringIO()):\n"
            "            getattr(module, function)(['--help'])\n"
            "    except SystemExit as done:\n"
            "        assert done.code == 0, (target, done.code)\n"
            "    print('command', target)\n")
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(site)}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=900,
                         env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert [line.split()[0] for line in out.stdout.split("\n") if line] == [*hand.scene_names(), "lowered", *["command"] * 3]


def test_public_api():
    """``from gpsjax import gps_iteration`` and the rest of __all__ work, are the defining
    modules' objects, and a bare ``import gpsjax`` loads none of them (nor JAX)."""
    import gpsjax
    from gpsjax import (Environment, GPSConfig, GPSProblem, GPSState, Task, evaluate, gps_iteration,  # noqa: F401
                        init_gps_state)
    from gpsjax.core import env
    from gpsjax.iteration import gps
    from gpsjax.run import task

    assert gps_iteration is gps.gps_iteration and Task is task.Task and Environment is env.Environment
    for name in gpsjax.__all__:
        assert getattr(gpsjax, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        gpsjax.nothing  # noqa: B018
    out = subprocess.run([sys.executable, "-c", "import sys, gpsjax; print('jax' in sys.modules)"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "False", out.stderr[-2000:]


def test_fresh_conditions_are_none_of_a_runs_streams():
    """evaluate.py and render.py draw 'fresh unseen' conditions from a stream of their own:
    for every seed pair, disjoint from a run's training, test and validation conditions
    (render.py used to draw the validation stream)."""
    import numpy as np

    import tasks

    task = tasks.get("pointmass")
    for run_seed in range(3):
        used = np.concatenate([task.training_conditions(run_seed, 8), task.test_conditions(run_seed, 8),
                               task.validation_conditions(run_seed, 8)])
        for seed in range(3):
            fresh = task.fresh_conditions(seed, 8)
            assert not np.any(np.all(np.isclose(fresh[:, None], used[None]), axis=-1))


def test_algorithm_defaults_apply_only_to_their_algorithm_and_overrides_win():
    import dataclasses

    from gpsjax.run import run_config
    from tasks import pointmass

    task = dataclasses.replace(pointmass.TASK, algorithm_defaults={"mdgps": {"entropy_bonus": 0.25, "kl_step": 3.0}})
    badmm, _ = run_config.make_config(task, {})
    mdgps, _ = run_config.make_config(task, {"algorithm": "mdgps"})
    chosen, _ = run_config.make_config(task, {"algorithm": "mdgps", "kl_step": 0.5, "entropy_bonus": None})
    assert badmm.entropy_bonus == 0.0 and badmm.kl_step == pointmass.TASK.defaults["kl_step"]
    assert (mdgps.entropy_bonus, mdgps.kl_step) == (0.25, 3.0)
    assert (chosen.entropy_bonus, chosen.kl_step) == (0.25, 0.5)


def test_start_defaults_apply_only_to_their_start_over_the_algorithm_ones_and_overrides_win(tmp_path):
    import dataclasses

    from gpsjax.iteration.config import GPSConfig
    from gpsjax.run import experiment, run_config
    from tasks import pointmass

    task = dataclasses.replace(pointmass.TASK, algorithm_defaults={"mdgps": {"init_var": 0.5, "kl_step": 3.0}},
                               start_defaults={"zero": {"init_var": 0.25}})
    zero, _ = run_config.make_config(task, {}, start="zero")
    zero_mdgps, _ = run_config.make_config(task, {"algorithm": "mdgps"}, start="zero")
    chosen, _ = run_config.make_config(task, {"init_var": 0.125}, start="zero")
    assert zero.init_var == 0.25 and (zero_mdgps.init_var, zero_mdgps.kl_step) == (0.25, 3.0)
    assert chosen.init_var == 0.125
    # "task" names the start it builds: zero gains for a task without its own controllers
    # (so the zero start's defaults), the task's controllers (so not them) for one with.
    assert pointmass.TASK.initial_controllers is None
    assert run_config.make_config(task, {})[0].init_var == 0.25
    own = dataclasses.replace(task, initial_controllers=lambda config, env, conditions: None)
    assert run_config.make_config(own, {})[0].init_var == pointmass.TASK.defaults.get(
        "init_var", GPSConfig.init_var)
    # build_run applies them: the run's config (and so run.json) holds the start's value.
    sizes = dict(T=3, samples=2, conditions=2, policy_hidden=(4,), dynamics_buffer=4, policy_buffer=4,
                 dynamics_clusters=2, policy_clusters=2)
    assert experiment.build_run(str(tmp_path), task, 0, sizes, 2, start="zero").config.init_var == 0.25


def test_a_task_whose_functions_return_what_cannot_work_is_refused_naming_the_function(tmp_path):
    """Each was found late and deep: an Environment for make_env as an unhashable-array
    TypeError, a headline the metrics lack or a metric that is no [B] at the first report,
    a sampler's extra row blamed on config.conditions."""
    import dataclasses

    from gpsjax.run import experiment
    from tasks import pointmass

    task, sizes = pointmass.TASK, dict(T=3, samples=2, conditions=2, policy_hidden=(4,))
    cases = [
        (dict(make_env=experiment.environment(task)), "make_env must be a function returning the Environment"),
        (dict(headline="nope"), "metrics(X, U) returned no 'nope' (its headline): ['final_distance']"),
        (dict(metrics=lambda X, U: {"final_distance": np.float32(0.0)}),
         "'final_distance' has shape () for B = 2"),
        (dict(sample_conditions=lambda rng, n: task.sample_conditions(rng, n + 1)),
         "sample_conditions(rng, 2) returned training conditions of shape (3, 2), not [2, dC]"),
        (dict(sample_unseen_conditions=lambda rng, n: task.sample_conditions(rng, n)[:, :1]),
         "sample_unseen_conditions(rng, 2) returned unseen conditions of shape (2, 1), not [2, dC] with the "
         "training ones' dC = 2"),
    ]
    for change, message in cases:
        with pytest.raises(experiment.RunError, match=re.escape(message)):
            experiment.build_run(str(tmp_path), dataclasses.replace(task, **change), 0, sizes, 2)
