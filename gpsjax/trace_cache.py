"""A persistent cache of traced programs, so a warm start skips Python tracing too.

JAX's compile cache keys a program by its lowered form, so every start traces it first:
for the contact scenes about 90 s of a resumed run's first iteration (cuboid, one H200,
2026-12-21) and most of a warm CPU start (docs/performance.md). This cache stores the
traced program itself (``jax.export``: StableHLO, serialised) with the tree structure of
its outputs; a later process with the same key calls the stored program, whose compile
the compile cache then serves.

The key must cover everything tracing reads, since a stale program would run silently:
  * the program's name, the structure of its arguments (``str`` of the treedef, which
    holds the config's static fields and the environment's and cost's functions by name)
    and every argument's shape and dtype;
  * the source of gpsjax, of the directory of each module that defines one of the
    problem's static functions (for tasks/: the whole package) and the scene files
    (models/), as bytes;
  * the versions of Python, jax, jaxlib, mujoco, mujoco-mjx, flax and optax, the backend,
    its device kind and the jax options that change tracing (x64, matmul precision).
Functions defined outside those directories are not covered: the cache is for the
scripts' tasks (``scripts/train.py``), and a caller with its own task keeps it off or
clears the directory after changing code the task imports from elsewhere.

Arguments placed on more than one device are never cached (an exported program is tied
to its device count). A missing or unreadable entry is traced afresh and rewritten; the
entry is written atomically, so an interrupted write leaves no half file.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.metadata
import inspect
import os
import pathlib
import pickle
import re
import sys
import time
from typing import Callable, Iterable, Optional

import jax
import jax.numpy as jnp
import numpy as np

_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")
# Programs this process has read or traced, by entry path: a second TraceCache on the same
# directory (a second run in one process) reuses the jitted program instead of compiling it again.
_LOADED: dict = {}
_PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax")


def available() -> bool:
    """Whether jax.export can serialise here (it needs the flatbuffers package)."""
    try:
        from jax._src.export import serialization  # noqa: F401
    except ImportError:
        return False
    return True


def _files_digest(directories: Iterable[pathlib.Path]) -> str:
    digest = hashlib.sha256()
    for directory in sorted(set(directories)):
        for path in sorted(directory.rglob("*")):
            if path.suffix in (".py", ".xml", ".urdf", ".obj", ".stl") and "__pycache__" not in path.parts:
                digest.update(str(path.relative_to(directory)).encode())
                digest.update(path.read_bytes())
    return digest.hexdigest()


def _defining_directory(function) -> Optional[pathlib.Path]:
    function = inspect.unwrap(function)
    function = getattr(function, "func", function)  # functools.partial
    try:
        return pathlib.Path(inspect.getsourcefile(function)).resolve().parent
    except TypeError:  # a builtin or C function: nothing to hash
        return None


def _static_functions(tree, seen=None) -> list:
    """The callables among the fields of the dataclasses in a pytree (the environment's
    and the cost's functions of a GPSProblem), searched through dataclass fields only."""
    seen = set() if seen is None else seen
    if not dataclasses.is_dataclass(tree) or isinstance(tree, type) or id(tree) in seen:
        return []
    seen.add(id(tree))
    found = []
    for field in dataclasses.fields(tree):
        value = getattr(tree, field.name, None)
        if callable(value) and not isinstance(value, type) and not dataclasses.is_dataclass(value):
            found.append(value)
        else:
            found.extend(_static_functions(value, seen))
    return found


class TraceCache:
    """Wraps jitted GPS programs so their traced form is stored in and read from
    ``directory``. ``hits`` / ``misses`` count programs read back / traced and stored in
    this process, ``seconds_traced`` the time spent exporting on misses.

        cache = TraceCache(directory, sources=[...])
        iteration = cache.wrap("gps_iteration", gps._gps_iteration)
        state, metrics = iteration(problem, state, key)   # same results as gps_iteration
    """

    def __init__(self, directory: str, sources: Iterable[pathlib.Path] = ()):
        self.directory = pathlib.Path(directory)
        self.sources = {pathlib.Path(__file__).resolve().parent, *map(pathlib.Path, sources)}
        self.hits = self.misses = self.failures = 0
        self.seconds_traced = 0.0
        self._programs: dict = {}
        self._source_digests: dict = {}

    def _environment_key(self, functions) -> str:
        directories = set(self.sources)
        for function in functions:
            directory = _defining_directory(function)
            if directory is not None:
                directories.add(directory)
        directories = frozenset(directories)
        if directories not in self._source_digests:
            self._source_digests[directories] = _files_digest(directories)
        versions = []
        for package in _PACKAGES:
            try:
                versions.append(f"{package}={importlib.metadata.version(package)}")
            except importlib.metadata.PackageNotFoundError:
                versions.append(f"{package}=none")
        device = jax.devices()[0]
        return "|".join([sys.version, *versions, device.platform, getattr(device, "device_kind", ""),
                         str(jax.config.jax_enable_x64), str(jax.config.jax_default_matmul_precision),
                         self._source_digests[directories]])

    def wrap(self, name: str, function: Callable) -> Callable:
        """``function`` (the un-jitted body of a GPS program) as a jitted callable that
        stores its traced program under this cache's directory."""

        @functools.wraps(function)
        def call(*args):
            leaves, treedef = jax.tree.flatten(args)
            if any(len(getattr(leaf, "sharding", None).device_set) > 1
                   for leaf in leaves if isinstance(leaf, jax.Array)):
                return jax.jit(function)(*args)
            specs = [jax.ShapeDtypeStruct(np.shape(leaf), jnp.result_type(leaf)) for leaf in leaves]
            signature = (treedef, tuple((s.shape, s.dtype) for s in specs))
            if signature not in self._programs:
                self._programs[signature] = self._program(name, function, args, treedef, specs)
            program, out_treedef = self._programs[signature]
            return jax.tree.unflatten(out_treedef, program(*leaves))

        return call

    def _key(self, name: str, args, treedef, specs) -> str:
        functions = [f for arg in args for f in _static_functions(arg)]
        text = "\n".join([name, _ADDRESS.sub("", str(treedef)),
                          ";".join(f"{s.shape}{s.dtype}" for s in specs), self._environment_key(functions)])
        return hashlib.sha256(text.encode()).hexdigest()

    def _program(self, name, function, args, treedef, specs):
        path = self.directory / f"{name}-{self._key(name, args, treedef, specs)}.exported"
        if path in _LOADED:
            self.hits += 1
            return _LOADED[path]
        _LOADED[path] = self._load_or_trace(path, function, treedef, specs)
        return _LOADED[path]

    def _load_or_trace(self, path, function, treedef, specs):
        if path.is_file():
            try:
                with open(path, "rb") as handle:
                    serialized, out_treedef = pickle.load(handle)
                exported = jax.export.deserialize(serialized)
                self.hits += 1
                return jax.jit(exported.call), out_treedef
            except Exception:  # corrupt or from an incompatible jax: trace afresh below
                self.failures += 1
        began = time.perf_counter()
        box = {}

        def flat(*leaves):
            outputs, box["treedef"] = jax.tree.flatten(function(*jax.tree.unflatten(treedef, leaves)))
            return outputs

        exported = jax.export.export(jax.jit(flat))(*specs)
        self.seconds_traced += time.perf_counter() - began
        self.misses += 1
        self.directory.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(f".{os.getpid()}.partial")
        with open(partial, "wb") as handle:
            pickle.dump((exported.serialize(), box["treedef"]), handle)
        os.replace(partial, path)
        return jax.jit(exported.call), box["treedef"]

    def describe(self) -> str:
        """One phrase for the progress line."""
        programs = lambda n: f"{n} traced program{'' if n == 1 else 's'}"
        parts = []
        if self.hits:
            parts.append(f"{programs(self.hits)} read back, tracing skipped")
        if self.misses:
            parts.append(f"{programs(self.misses)} stored")
        if self.failures:
            parts.append(f"{self.failures} unreadable entr{'y' if self.failures == 1 else 'ies'} traced afresh")
        return "; ".join(parts)
