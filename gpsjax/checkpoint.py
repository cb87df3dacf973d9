"""Orbax checkpoints of the whole GPS state, one per iteration, with a JSON sidecar.

The sidecar (``run.json`` beside the checkpoints) records what produced the run (task,
seed, config); restoring into a different config is refused with one clear line rather
than a shape error deep inside orbax.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable or from a different run."""


def _manager(directory: str, keep: int | None = None) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options)


def save(directory: str, step: int, state: Any, keep: int | None = None) -> None:
    """Writes ``state`` as checkpoint ``step`` (atomically: orbax finalises a temporary
    directory, so an interrupted save leaves the previous checkpoints intact); ``keep``
    bounds how many of the newest checkpoints stay (None: all)."""
    with _manager(directory, keep) as manager:
        manager.save(step, args=ocp.args.StandardSave(state))
        manager.wait_until_finished()


def latest_step(directory: str) -> int | None:
    if not os.path.isdir(directory):
        return None
    with _manager(directory) as manager:
        return manager.latest_step()


def restore(directory: str, template: Any, step: int | None = None) -> tuple[int, Any]:
    """Restores checkpoint ``step`` (default: the latest) into the structure of ``template``.

    Raises CheckpointError with a one-line reason when there is none, it is unreadable,
    or its arrays do not match the template (a different task or config)."""
    if not os.path.isdir(directory):
        raise CheckpointError(f"no checkpoint directory at {directory}")
    abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype), template)
    with _manager(directory) as manager:
        step = manager.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {directory}")
        try:
            restored = manager.restore(step, args=ocp.args.StandardRestore(abstract))
        except Exception as error:  # orbax raises many types; the reason is what matters
            reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise CheckpointError(f"checkpoint {step} in {directory} is unreadable or does not match "
                                  f"this run ({reason[:200]})") from error
    # Compare leaf by leaf: orbax may silently cast or broadcast a mismatched array.
    for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(abstract)):
        if np.shape(got) != want.shape:
            raise CheckpointError(f"checkpoint {step} in {directory} holds an array of shape "
                                  f"{np.shape(got)} where this run expects {want.shape}")
    restored = jax.tree.map(lambda got, want: jax.numpy.asarray(got, dtype=np.asarray(want).dtype),
                            restored, template)
    return step, restored


def write_sidecar(path: str, record: dict) -> None:
    temporary = path + ".tmp"
    with open(temporary, "w") as handle:
        json.dump(record, handle, indent=2, sort_keys=True)
    os.replace(temporary, path)


def read_sidecar(path: str) -> dict:
    try:
        with open(path) as handle:
            return json.load(handle)
    except FileNotFoundError:
        raise CheckpointError(f"no run record at {path}") from None
    except (OSError, json.JSONDecodeError) as error:
        raise CheckpointError(f"run record {path} is unreadable: {error}") from None
