"""A persistent cache of traced programs, so a warm start skips Python tracing too.

JAX's compile cache keys a program by its lowered form, so every start traces it first:
for the contact scenes most of a resumed run's first iteration (docs/performance.md has
the figures). This cache stores the
traced program itself (``jax.export``: StableHLO, serialised) with the tree structure of
its outputs; a later process with the same key calls the stored program, whose compile
the compile cache then serves.

The key must cover everything tracing reads, since a stale program would run silently:
  * the program's name, the structure of its arguments (``str`` of the treedef, which
    holds the config's static fields) and every argument's shape, dtype and weak type;
  * each static function of the arguments (the environment's and the cost's) and the
    program's body: module, name, code, defaults and closure values (index arrays, gains,
    settle lengths: what the program bakes in), recursively; a closure value of another
    kind makes the program unkeyable, and it then runs as a plain jit;
  * the source files of gpsjax, of the directory of each module that defines one of
    those functions (for tasks/: the whole package, so module-level constants too) and the
    scene files (models/), as bytes;
  * the versions of Python, jax, jaxlib, mujoco, mujoco-mjx, flax and optax, the backend,
    its device kind and jax's trace context (the options jit keys its own cache on: x64,
    matmul precision, the PRNG implementation, ...).
Not covered: globals of modules outside those directories that a function reads at trace
time, and environment variables read while tracing (e.g. MJX's backend choice). The
cache is for the scripts' tasks (``scripts/train.py``); a caller whose task reads such
state keeps it off or clears the directory when it changes.

Arguments placed on more than one device are run as a plain jit (an exported program is
tied to its device count). A missing, unreadable or foreign (another user's) entry is
traced afresh; an export, write or first compile that fails falls back to a plain jit and
is counted, never stopping a run. Entries are written to a temporary file and renamed,
so an interrupted write leaves no half entry under the entry's name.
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
import tempfile
import time
import types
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


class Unkeyable(TypeError):
    """A static part of a program's arguments whose content the key cannot cover."""


def _fingerprint(value, digest, depth: int = 0) -> None:
    """Feeds what tracing can read of ``value`` into ``digest``: a function's module, name,
    code, defaults and closure values (the environment's functions close over index arrays,
    gains and settle lengths the program bakes in), array bytes, and plain values.
    Raises Unkeyable for anything else, so such a program is never served from the cache."""
    if depth > 20:
        raise Unkeyable("static functions nested too deeply to key")
    if value is None or isinstance(value, (bool, int, float, complex, str, bytes)):
        digest.update(f"{type(value).__name__}:{value!r};".encode())
    elif isinstance(value, (np.ndarray, np.generic, jax.Array)):
        array = np.asarray(value)
        digest.update(f"array:{array.dtype}{array.shape};".encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    elif isinstance(value, (tuple, list)):
        digest.update(f"{type(value).__name__}[{len(value)}];".encode())
        for item in value:
            _fingerprint(item, digest, depth + 1)
    elif isinstance(value, dict):
        digest.update(f"dict[{len(value)}];".encode())
        for key in sorted(value, key=repr):
            _fingerprint(key, digest, depth + 1)
            _fingerprint(value[key], digest, depth + 1)
    elif isinstance(value, functools.partial):
        digest.update(b"partial;")
        for part in (value.func, value.args, value.keywords):
            _fingerprint(part, digest, depth + 1)
    elif isinstance(value, types.FunctionType):
        digest.update(f"function:{value.__module__}.{value.__qualname__};".encode())
        _fingerprint_code(value.__code__, digest)
        _fingerprint(value.__defaults__, digest, depth + 1)
        _fingerprint(value.__kwdefaults__, digest, depth + 1)
        for cell in value.__closure__ or ():
            try:
                contents = cell.cell_contents
            except ValueError:  # an empty cell: a name assigned after the function was made
                contents = None
            _fingerprint(contents, digest, depth + 1)
    else:
        raise Unkeyable(f"cannot key a static {type(value).__name__}")


def _fingerprint_code(code: types.CodeType, digest) -> None:
    """Feeds a code object's bytecode, names and constants (nested code objects too) into
    ``digest``. Not ``marshal.dumps``: marshal marks an object it may meet again by its
    reference count, so one function marshals to other bytes once more of the process
    refers to its constants (a second run in one process missed the cache so)."""
    digest.update(f"code:{code.co_argcount},{code.co_posonlyargcount},{code.co_kwonlyargcount},"
                  f"{code.co_flags};".encode())
    digest.update(code.co_code)
    for names in (code.co_names, code.co_varnames, code.co_freevars, code.co_cellvars):
        digest.update(("names:" + ",".join(names) + ";").encode())
    for constant in code.co_consts:
        _fingerprint_constant(constant, digest)


def _fingerprint_constant(constant, digest) -> None:
    if isinstance(constant, types.CodeType):
        _fingerprint_code(constant, digest)
    elif isinstance(constant, (tuple, frozenset)):
        items = constant if isinstance(constant, tuple) else sorted(constant, key=repr)
        digest.update(f"{type(constant).__name__}[{len(items)}];".encode())
        for item in items:
            _fingerprint_constant(item, digest)
    else:  # None, Ellipsis, bool, int, float, complex, str, bytes: their repr is their value
        digest.update(f"{type(constant).__name__}:{constant!r};".encode())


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


def _trace_context() -> str:
    """The jax options that change what tracing produces (jit keys its own cache on them)."""
    try:
        from jax._src import config as jax_config
        # Outside a trace its axis environment is empty, but repr gives its address.
        return _ADDRESS.sub("", repr(jax_config.trace_context()))
    except (ImportError, AttributeError):  # a jax without it: the options known to matter
        return repr([jax.config.jax_enable_x64, jax.config.jax_default_matmul_precision,
                     jax.config.jax_threefry_partitionable, jax.config.jax_default_prng_impl,
                     jax.config.jax_numpy_dtype_promotion])


class TraceCache:
    """Wraps the bodies of GPS programs so their traced form is stored in and read from
    ``directory``. In this process: ``hits`` counts programs read back (from disk or from
    an earlier TraceCache on the same directory), ``misses`` programs traced and stored,
    ``failures`` entries that could not be read or programs that could not be exported
    or stored (each then traced or run as a plain jit: a failure never stops a run),
    ``seconds_traced`` the time spent exporting.

        cache = TraceCache(directory, sources=[...])
        iteration = cache.wrap("gps_iteration", gps._gps_iteration)
        state, metrics = iteration(problem, state, key)   # gps_iteration's results
    """

    def __init__(self, directory: str, sources: Iterable[pathlib.Path] = ()):
        self.directory = pathlib.Path(directory)
        # the whole gpsjax package, every wing of it
        self.sources = {pathlib.Path(__file__).resolve().parent.parent, *map(pathlib.Path, sources)}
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
                         _trace_context(), self._source_digests[directories]])

    def wrap(self, name: str, function: Callable) -> Callable:
        """``function`` (the un-jitted body of a GPS program) as a callable that runs it
        compiled, from the traced program stored under this cache's directory."""
        plain = jax.jit(function)

        @functools.wraps(function)
        def call(*args):
            leaves, treedef = jax.tree.flatten(args)
            if any(len(leaf.sharding.device_set) > 1 for leaf in leaves if isinstance(leaf, jax.Array)):
                return plain(*args)  # an exported program is tied to its device count
            specs = [jax.ShapeDtypeStruct(np.shape(leaf), jnp.result_type(leaf)) for leaf in leaves]
            signature = (treedef, tuple((s.shape, s.dtype, getattr(leaf, "weak_type", False))
                                        for s, leaf in zip(specs, leaves)))
            if signature not in self._programs:
                self._programs[signature] = self._program(name, function, args, treedef, specs)
                if self._programs[signature] is not None:
                    program, out_treedef = self._programs[signature]
                    try:  # the first call compiles: a stored program that fails to is run plain
                        return jax.tree.unflatten(out_treedef, program(*leaves))
                    except Exception:
                        self.failures += 1
                        self._programs[signature] = None
            if self._programs[signature] is None:
                return plain(*args)
            program, out_treedef = self._programs[signature]
            return jax.tree.unflatten(out_treedef, program(*leaves))

        return call

    def _key(self, name: str, function, args, treedef, specs) -> str:
        functions = [f for arg in args for f in _static_functions(arg)] + [function]
        digest = hashlib.sha256()
        _fingerprint(functions, digest)
        text = "\n".join([name, _ADDRESS.sub("", str(treedef)),
                          ";".join(f"{s.shape}{s.dtype}" for s in specs), digest.hexdigest(),
                          self._environment_key(functions)])
        return hashlib.sha256(text.encode()).hexdigest()

    def _program(self, name, function, args, treedef, specs):
        """(jitted program on the flat leaves, output treedef), or None: run it plain."""
        try:
            key = self._key(name, function, args, treedef, specs)
        except Unkeyable:
            self.failures += 1
            return None
        path = self.directory / f"{name}-{key}.exported"
        if path not in _LOADED:
            loaded = self._load(path)
            if loaded is None:
                loaded = self._trace_and_store(path, function, treedef, specs)
                if loaded is None:
                    return None
            else:
                self.hits += 1
            _LOADED[path] = loaded
        else:
            self.hits += 1
        return _LOADED[path]

    def _load(self, path):
        try:
            if path.stat().st_uid != os.getuid():  # never unpickle another user's file
                self.failures += 1
                return None
        except FileNotFoundError:
            return None
        try:
            with open(path, "rb") as handle:
                serialized, out_treedef = pickle.load(handle)
            return jax.jit(jax.export.deserialize(serialized).call), out_treedef
        except Exception:  # corrupt or from an incompatible jax: traced afresh
            self.failures += 1
            return None

    def _trace_and_store(self, path, function, treedef, specs):
        began = time.perf_counter()
        box = {}

        def flat(*leaves):
            outputs, box["treedef"] = jax.tree.flatten(function(*jax.tree.unflatten(treedef, leaves)))
            return outputs

        try:
            exported = jax.export.export(jax.jit(flat))(*specs)
            serialized = exported.serialize()
        except Exception:  # e.g. a custom call or host callback export refuses: run plain
            self.failures += 1
            return None
        self.seconds_traced += time.perf_counter() - began
        self.misses += 1
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            handle, partial = tempfile.mkstemp(dir=self.directory, prefix=path.name, suffix=".partial")
            try:
                with os.fdopen(handle, "wb") as stream:
                    pickle.dump((serialized, box["treedef"]), stream)
                os.replace(partial, path)
            finally:
                if os.path.exists(partial):
                    os.unlink(partial)
        except OSError:  # a read-only or full disk: the program still runs, unstored
            self.failures += 1
        return jax.jit(exported.call), box["treedef"]

    def describe(self) -> str:
        """One phrase for the progress line."""
        def programs(n):
            return f"{n} traced program{'' if n == 1 else 's'}"

        parts = []
        if self.hits:
            parts.append(f"{programs(self.hits)} read back, tracing skipped")
        if self.misses:
            parts.append(f"{programs(self.misses)} stored")
        if self.failures:
            parts.append(f"{self.failures} program{'' if self.failures == 1 else 's'} not read back or not stored, "
                         f"traced as usual")
        return "; ".join(parts)
