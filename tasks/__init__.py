"""The project's named tasks, looked up by the scripts (``--task NAME``); the library never
imports this package (tasks are handed to it as ``gpsjax.Task`` objects).

A task joins by being a module of this package that defines ``TASK``: ``tasks/<name>.py``,
its name with ``_`` read as ``-`` (``tasks/cylinder_thesis.py`` is ``--task
cylinder-thesis``). Nothing else lists it, and a module is imported only when its task is
asked for (finger, cylinder and cuboid load an MJX model). A task of your own needs no
module here: build a ``gpsjax.Task`` and pass it to ``gpsjax.run.experiment.build_run``.
"""

from __future__ import annotations

import importlib
import pkgutil


class UnknownTask(LookupError):
    """A name no module of this package answers to; its message is one line for the CLI."""


def names() -> tuple[str, ...]:
    """Every task name, from the modules of this package (read each call, so a module added
    to the package's path joins at once)."""
    return tuple(sorted(module.name.replace("_", "-") for module in pkgutil.iter_modules(__path__)
                        if not module.name.startswith("_")))


def get(name: str):
    """The ``Task`` called ``name``; ``UnknownTask`` for a name no module answers to."""
    known = names()
    if name not in known:
        raise UnknownTask(f"unknown task {name!r}; choose one of {', '.join(known)}")
    task = importlib.import_module(f"{__name__}.{name.replace('-', '_')}").TASK
    if task.name != name:
        # A module is found by its file name and run.json keeps the task's own name: the two
        # must agree, or a saved run could not find its task again.
        raise UnknownTask(f"tasks/{name.replace('-', '_')}.py defines the task {task.name!r}, not {name!r}")
    return task
