"""The project's named tasks, looked up by the scripts (``--task NAME``); the library never
imports this package (tasks are handed to it as ``gpsjax.Task`` objects).

``tasks.get(name)`` returns a registered task's ``Task``; ``REGISTRY`` maps each name to
the module whose ``TASK`` it is, imported only when asked for (finger, cylinder and cuboid load an MJX model).
A task of your own needs no entry here: build a ``gpsjax.Task`` and pass it to
``gpsjax.run.experiment.build_run``.
"""

from __future__ import annotations

import importlib

REGISTRY = {"finger": "tasks.finger", "cylinder": "tasks.cylinder", "cylinder-thesis": "tasks.cylinder_thesis",
            "cuboid": "tasks.cuboid", "pointmass": "tasks.pointmass"}
NAMES = tuple(REGISTRY)


def get(name: str):
    """The registered ``Task`` called ``name``; ``gpsjax.run.run_config.RunError`` (one line)
    for an unknown name."""
    if name not in REGISTRY:
        from gpsjax.run.run_config import RunError

        raise RunError(f"unknown task {name!r}; choose one of {', '.join(NAMES)}")
    return importlib.import_module(REGISTRY[name]).TASK
