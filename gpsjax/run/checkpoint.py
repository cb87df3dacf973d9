"""Orbax checkpoints of the whole GPS state, one per iteration, each sealed with checksums.

The run record (``run.json`` beside the checkpoints) records what produced the run (task,
seed, config); restoring into a different config is refused with one clear line rather
than a shape error deep inside orbax.

Every step directory gets a seal, ``gpsjax_sha256.json``: the SHA-256 of each of its
files, written after orbax has finalised the save. Orbax itself checks nothing of what it
reads back: 64 bytes overwritten in a data file restored silently into Adam moments of
3e38. So a restore verifies the seal first and refuses a corrupt step in one line that
names the damaged file and the newest intact step to fall back on. A step without a seal
in a directory whose other steps have one is a save that did not finish; a directory
with no seal at all was written before seals existed and restores unverified.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import sys
import threading
from typing import Any, Optional

import jax
import numpy as np
import orbax.checkpoint as ocp

SEAL = "gpsjax_sha256.json"
# Orbax writes a step into "<step>.orbax-checkpoint-tmp-<time>" and renames it when done;
# copy_step uses the same mark, so one rule finds every unfinished write.
UNFINISHED = ".orbax-checkpoint-tmp"


NOT_SEALED = "it has no checksum record: its save did not finish"


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable, corrupt or from a different run."""


class IdentityError(CheckpointError):
    """An intact checkpoint whose seal names another run than the record beside it: no
    copy of the step (best/ from checkpoints/, say) mends that, the record must."""


def _manager(directory: str) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options,
                                 item_handlers=ocp.StandardCheckpointHandler())


def save(directory: str, step: int, state: Any, identity: Optional[dict] = None) -> None:
    """Writes ``state`` as checkpoint ``step`` and seals it (atomically: orbax finalises a
    temporary directory, so an interrupted save leaves the previous checkpoints intact and
    an unsealed or temporary step that ``restore`` will not trust). ``identity``: what
    made the state beside the arrays (the run's task, seed, ...), kept in the seal so that
    ``restore`` can tell a run.json edited since from the run that wrote the step."""
    with _manager(directory) as manager:
        manager.save(step, args=ocp.args.StandardSave(state))
        manager.wait_until_finished()
    seal(os.path.join(directory, str(step)), identity)


def discard(directory: str, step: int, why: str) -> None:
    """Deletes finished step ``step``, renamed first to an unfinished save
    (``{step}{UNFINISHED}-{why}``): a kill inside the deletion leaves what the next resume
    removes (``remove_unfinished``), never a half-deleted step that looks like a checkpoint."""
    doomed = os.path.join(directory, f"{step}{UNFINISHED}-{why}")
    os.rename(os.path.join(directory, str(step)), doomed)
    shutil.rmtree(doomed)


def prune(directory: str, keep: int, protect: Optional[int] = None) -> None:
    """Discards the finished steps older than the newest ``keep``, all but ``protect`` (the
    step best/ holds, which a resume may have to copy again). Called after a save is
    sealed (not orbax's ``max_to_keep``, which deletes before the seal)."""
    if keep < 1:
        raise ValueError(f"keep must be at least 1, got {keep}")
    for old in steps(directory)[:-keep]:
        if old != protect:
            discard(directory, old, "pruned")


def _digests(step_directory: str) -> dict:
    digests = {}
    for root, dirs, files in os.walk(step_directory):
        dirs.sort()
        for name in sorted(files):
            path = os.path.join(root, name)
            relative = os.path.relpath(path, step_directory)
            if relative == SEAL or relative.startswith(SEAL + "."):
                continue
            sha = hashlib.sha256()
            with open(path, "rb") as handle:
                for block in iter(lambda: handle.read(1 << 20), b""):
                    sha.update(block)
            digests[relative] = sha.hexdigest()
    return digests


def seal(step_directory: str, identity: Optional[dict] = None) -> None:
    """Records the SHA-256 of every file of a finished step, and ``identity`` if given
    (atomically: the seal exists whole or not at all)."""
    path = os.path.join(step_directory, SEAL)
    record = {"sha256": _digests(step_directory)}
    if identity is not None:
        record["identity"] = identity
    with open(path + ".tmp", "w") as handle:
        json.dump(record, handle, indent=1, sort_keys=True)
    os.replace(path + ".tmp", path)


def identity_mismatch(directory: str, step: int, identity: dict) -> Optional[str]:
    """The first field whose value in ``identity`` differs from what step ``step``'s seal
    records, as "FIELD STORED, not GIVEN"; None where they agree or the seal records no
    identity (a step written before identities were kept)."""
    try:
        with open(os.path.join(directory, str(step), SEAL)) as handle:
            recorded = json.load(handle).get("identity")
    except (OSError, ValueError, AttributeError):
        return None  # check() reports an unreadable seal
    if not isinstance(recorded, dict):
        return None
    for name in sorted(identity):
        if name in recorded and recorded[name] != identity[name]:
            return f"{name} {recorded[name]!r}, not {identity[name]!r}"
    return None


def steps(directory: str) -> list[int]:
    """The finished (orbax-finalised) steps in ``directory``, oldest first."""
    if not os.path.isdir(directory):
        return []
    return sorted(int(name) for name in os.listdir(directory)
                  if name.isdigit() and os.path.isdir(os.path.join(directory, name)))


def latest_step(directory: str) -> int | None:
    found = steps(directory)
    return found[-1] if found else None


def is_sealed(directory: str) -> bool:
    """Whether any step in ``directory`` carries a seal (else: written before seals)."""
    return any(os.path.exists(os.path.join(directory, str(s), SEAL)) for s in steps(directory))


def check(directory: str, step: int) -> Optional[str]:
    """None when step ``step`` matches its seal, else the reason in a few words."""
    step_directory = os.path.join(directory, str(step))
    if not os.path.isdir(step_directory):
        return "it is missing"
    try:
        with open(os.path.join(step_directory, SEAL)) as handle:
            recorded = json.load(handle)["sha256"]
    except FileNotFoundError:
        return NOT_SEALED
    except (OSError, ValueError, KeyError, TypeError):
        return f"its checksum record {SEAL} is unreadable"
    actual = _digests(step_directory)
    for name in sorted(recorded):
        if name not in actual:
            return f"{name} is missing"
        if actual[name] != recorded[name]:
            return f"checksum mismatch in {name}"
    extra = sorted(set(actual) - set(recorded))
    return f"{extra[0]} is not in its checksum record" if extra else None


def last_intact(directory: str, before: Optional[int] = None) -> Optional[int]:
    """The newest step (below ``before``, if given) that matches its seal, or None."""
    for step in reversed(steps(directory)):
        if (before is None or step < before) and check(directory, step) is None:
            return step
    return None


def corrupt_message(directory: str, step: int, reason: str) -> str:
    """One line: which checkpoint is bad, why, and what the user can do about it."""
    fallback = last_intact(directory, before=step)
    offer = (f"the last intact one is {fallback}: remove {os.path.join(directory, str(step))} to fall back to it"
             if fallback is not None else "no earlier intact checkpoint is left")
    return f"checkpoint {step} in {directory} is corrupt ({reason}); {offer}"


def remove_unfinished(directory: str) -> list[str]:
    """Deletes the temporary directories of saves or copies that were killed (orbax never
    reuses nor removes them); returns their names. Only for the process that owns the
    run: another one's save in progress looks the same."""
    removed = []
    if os.path.isdir(directory):
        for name in sorted(os.listdir(directory)):
            if UNFINISHED in name:
                shutil.rmtree(os.path.join(directory, name), ignore_errors=True)
                removed.append(name)
    return removed


def copy_step(source: str, step: int, destination: str) -> None:
    """Puts a verified copy of ``source``'s step into ``destination`` (replacing any step
    of that number there), atomically by a rename: a kill mid-copy leaves only a temporary
    directory that remove_unfinished clears."""
    reason = check(source, step) if is_sealed(source) else None  # unsealed: an older run
    if reason is not None:
        raise CheckpointError(corrupt_message(source, step, reason))
    os.makedirs(destination, exist_ok=True)
    temporary = os.path.join(destination, f"{step}{UNFINISHED}-copy")
    shutil.rmtree(temporary, ignore_errors=True)
    shutil.copytree(os.path.join(source, str(step)), temporary)
    target = os.path.join(destination, str(step))
    if os.path.exists(target):
        shutil.rmtree(target)
    os.rename(temporary, target)


def remove_steps(directory: str, keep: int) -> None:
    """Deletes every finished step but ``keep``."""
    for step in steps(directory):
        if step != keep:
            shutil.rmtree(os.path.join(directory, str(step)))


def _path_name(path) -> str:
    return "/".join(str(next((getattr(k, a) for a in ("key", "name", "idx") if hasattr(k, a)), k)) for k in path)


def _shape_mismatch(metadata: Any, abstract: Any) -> Optional[str]:
    """Compares the stored arrays' shapes (orbax metadata, read without loading) with the
    template's, so a mismatch is one named line before orbax starts reading."""
    stored = {_path_name(p): getattr(leaf, "shape", None)
              for p, leaf in jax.tree_util.tree_leaves_with_path(metadata)}
    for path, leaf in jax.tree_util.tree_leaves_with_path(abstract):
        name = _path_name(path)
        if name not in stored:
            return f"holds no array {name}"
        if stored[name] is not None and tuple(stored[name]) != tuple(leaf.shape):
            return f"holds {name} of shape {tuple(stored[name])} where this run expects {tuple(leaf.shape)}"
    return None


def _leaf_differences(metadata: Any, abstract: Any) -> tuple[list[str], list[str], Optional[str]]:
    """(added, dropped, extra): traced config fields of the template that the checkpoint
    lacks (fields added to GPSConfig after it was written), stored config leaves the
    template lacks (fields since removed or made static), and a one-line reason naming a
    stored array outside config/ that the template lacks (None if there is none).
    Added fields take the template's value (run.json's config, else the field's default,
    the behaviour the run had); dropped ones live in run.json's config, which the template
    was built from. Either way a run from before the change can still be resumed; an extra
    array is refused (as is a missing one outside config/, by ``_shape_mismatch``)."""
    stored = {_path_name(p) for p, _ in jax.tree_util.tree_leaves_with_path(metadata)}
    wanted = {_path_name(p) for p, _ in jax.tree_util.tree_leaves_with_path(abstract)}
    config = lambda names: sorted(name for name in names if name.startswith("config/"))
    others = sorted(name for name in stored - wanted if not name.startswith("config/"))
    extra = f"holds an array {others[0]} that this run does not have" if others else None
    return config(wanted - stored), config(stored - wanted), extra


def _without(tree: Any, names: list[str]) -> Any:
    return jax.tree_util.tree_map_with_path(lambda p, leaf: None if _path_name(p) in names else leaf, tree)


def _restore_without(manager, step: int, metadata: Any, template: Any) -> Any:
    """Restores the stored arrays as stored, then places them into ``template``'s
    structure by name; leaves the checkpoint lacks keep the template's value, stored
    leaves the template lacks are left out."""
    stored_abstract = jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype), metadata)
    raw = manager.restore(step, args=ocp.args.StandardRestore(stored_abstract))
    by_name = {_path_name(p): leaf for p, leaf in jax.tree_util.tree_leaves_with_path(raw)}
    return jax.tree_util.tree_map_with_path(
        lambda p, value: by_name.get(_path_name(p), value), template)


def _first_sentence(text: str, limit: int = 160) -> str:
    """The first sentence of an error message, cut at a word, never mid-word."""
    line = text.strip().splitlines()[0] if text.strip() else ""
    sentence = line.split(". ")[0].rstrip(".")
    if len(sentence) > limit:
        sentence = sentence[:limit].rsplit(" ", 1)[0] + " ..."
    return sentence


def _from_orbax(exc_traceback, obj=None) -> bool:
    names = []
    code = getattr(obj, "cr_code", None) or getattr(obj, "gi_code", None)
    if code is not None:
        names.append(code.co_filename)
    while exc_traceback is not None:
        names.append(exc_traceback.tb_frame.f_code.co_filename)
        exc_traceback = exc_traceback.tb_next
    return any(part in name for name in names for part in ("orbax", "tensorstore", "asyncio"))


def silence_orbax() -> None:
    """After a failed restore orbax leaves reads in flight in its own event loops; as they
    die they print hundreds of lines of "Event loop is closed" and "Exception ignored in
    <coroutine>" tracebacks after our one-line error (from tensorstore's threads, through
    sys.excepthook, sys.unraisablehook and threading.excepthook). Mutes those (and orbax's loggers);
    anything not from orbax, tensorstore or asyncio is still reported."""
    for name in ("absl", "asyncio", "orbax", "tensorstore"):
        logging.getLogger(name).setLevel(logging.CRITICAL)
    if getattr(sys.unraisablehook, "_gpsjax_quiet", False):
        return
    unraisable, thread_hook, excepthook = sys.unraisablehook, threading.excepthook, sys.excepthook

    def quiet_unraisable(info):
        if not _from_orbax(info.exc_traceback, info.object):
            unraisable(info)

    def quiet_thread(info):
        if not _from_orbax(info.exc_traceback):
            thread_hook(info)

    def quiet_except(kind, value, exc_traceback):  # tensorstore's callbacks print through it
        if not _from_orbax(exc_traceback):
            excepthook(kind, value, exc_traceback)

    quiet_unraisable._gpsjax_quiet = True
    sys.unraisablehook, threading.excepthook, sys.excepthook = quiet_unraisable, quiet_thread, quiet_except


def restore(directory: str, template: Any, step: int | None = None,
            identity: Optional[dict] = None) -> tuple[int, Any]:
    """Restores checkpoint ``step`` (default: the latest) into the structure of ``template``.

    Raises CheckpointError with a one-line reason when there is none, it fails its
    checksums (naming the newest intact step), it is unreadable, its arrays do not
    match the template (a different task or config), or its seal records another
    ``identity`` than the one given (the run's seed, say, edited in run.json since: the
    arrays fit, but they were trained on other conditions)."""
    if not os.path.isdir(directory):
        raise CheckpointError(f"no checkpoint directory at {directory}")
    step = latest_step(directory) if step is None else step
    if step is None:
        raise CheckpointError(f"no checkpoint in {directory}")
    if not os.path.isdir(os.path.join(directory, str(step))):
        # Not "corrupt": a missing step has nothing to remove (best.json naming a step
        # best/ lacks, say).
        raise CheckpointError(f"no checkpoint {step} in {directory}")
    if is_sealed(directory) or os.path.exists(os.path.join(directory, str(step), SEAL)):
        reason = check(directory, step)
        if reason is not None:
            raise CheckpointError(corrupt_message(directory, step, reason))
    differs = identity_mismatch(directory, step, identity) if identity is not None else None
    if differs is not None:
        raise IdentityError(f"checkpoint {step} in {directory} was written by a run with {differs} as the "
                              f"run record says (an edited run.json?): restore the record's value")
    abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype), template)
    try:
        with _manager(directory) as manager:
            metadata = manager.item_metadata(step)
            added, dropped, extra = _leaf_differences(metadata, abstract)
            mismatch = _shape_mismatch(metadata, _without(abstract, added)) or extra
            if mismatch is not None:
                raise CheckpointError(f"checkpoint {step} in {directory} {mismatch}: it was saved "
                                      f"with another config (an edited run.json?)")
            if added or dropped:
                restored = _restore_without(manager, step, metadata, template)
            else:
                restored = manager.restore(step, args=ocp.args.StandardRestore(abstract))
    except CheckpointError:
        raise
    except Exception as error:  # orbax raises many types; the reason is what matters
        silence_orbax()
        raise CheckpointError(f"checkpoint {step} in {directory} is unreadable or does not match this run "
                              f"({_first_sentence(str(error)) or type(error).__name__})") from None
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


def read_sidecar(path: str, what: str = "run record") -> dict:
    """The JSON file at ``path``; ``what`` names it in the CheckpointError of a missing or
    unreadable one."""
    try:
        with open(path) as handle:
            return json.load(handle)
    except FileNotFoundError:
        raise CheckpointError(f"no {what} at {path}") from None
    except (OSError, json.JSONDecodeError) as error:
        raise CheckpointError(f"{what} {path} is unreadable: {error}") from None
