"""The one place gpsjax reaches into MJX's private code: its constraint solver's loops.

``unrolled_solver(iterations)`` makes MJX's solver run as straight-line code while a step
is traced (why, and what it costs: ``unrolled_solver``'s docstring, docs/performance.md).
MJX has no option for it, so this swaps the ``jax`` name that
``mujoco.mjx._src.solver`` uses for one whose ``lax.while_loop`` and ``lax.scan`` unroll.
That depends on private code, so it is checked before use: the MJX version must be one
the patch was tested with (``TESTED_MJX``) and the module must still hold what the patch
swaps (a module-level ``jax`` whose ``lax.while_loop`` the solver calls). Otherwise the
patch is skipped with a warning and MJX's own loop runs (same numbers, slower on a GPU).
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import inspect
import warnings

import jax
import jax.numpy as jnp

# MJX releases whose solver module this patch was written against and tested with
# (tests/mjx/test_solver_loop.py compares it with MJX's own loop).
TESTED_MJX = ("3.3", "3.4", "3.5", "4.0", "4.1")

try:
    from gpsjax.mjx._quiet import mjx as _mjx  # noqa: F401  (MJX without its Warp probe lines)
    from mujoco.mjx._src import solver as _mjx_solver
except ImportError:  # pragma: no cover - a future MJX layout
    _mjx_solver = None


def _mjx_version() -> str:
    try:
        return importlib.metadata.version("mujoco-mjx")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover
        return "unknown"


def patch_problem() -> str | None:
    """Why the patch cannot be applied to the installed MJX, or None when it can."""
    version = _mjx_version()
    if not any(version == v or version.startswith(v + ".") for v in TESTED_MJX):
        return f"mujoco-mjx {version} is not one the solver patch was tested with ({', '.join(TESTED_MJX)})"
    if _mjx_solver is None or not hasattr(_mjx_solver, "jax"):
        return "mujoco.mjx._src.solver has no module-level jax to swap"
    try:
        source = inspect.getsource(_mjx_solver)
    except (OSError, TypeError):  # pragma: no cover - no source shipped
        return "mujoco.mjx._src.solver's source cannot be read to check it"
    if "jax.lax.while_loop" not in source:
        return "mujoco.mjx._src.solver no longer calls jax.lax.while_loop"
    return None


class _UnrolledLax:
    """``jax.lax`` as MJX's solver module sees it inside ``unrolled_solver``: the solver's
    ``while_loop`` becomes ``iterations`` unrolled guarded copies of its body and the line
    search's ``scan`` is unrolled; every other name is jax.lax's own."""

    def __init__(self, iterations: int):
        self._iterations = iterations

    def __getattr__(self, name):
        return getattr(jax.lax, name)

    def while_loop(self, cond_fun, body_fun, init_val):
        # Exact when the loop's own condition caps it at `iterations` (MJX's does:
        # solver_niter >= opt.iterations ends it): a finished solve keeps its value.
        val = init_val
        for _ in range(self._iterations):
            go = cond_fun(val)
            nxt = body_fun(val)
            val = jax.tree_util.tree_map(lambda a, b: jnp.where(go, a, b), nxt, val)
        return val

    def scan(self, f, init, xs=None, length=None, **kwargs):
        kwargs["unroll"] = True
        return jax.lax.scan(f, init, xs, length=length, **kwargs)


class _JaxForMjxSolver:
    def __init__(self, iterations: int):
        self.lax = _UnrolledLax(iterations)

    def __getattr__(self, name):
        return getattr(jax, name)


@contextlib.contextmanager
def unrolled_solver(iterations: int):
    """While tracing inside this block, MJX's constraint solver runs as straight-line code:
    its ``while_loop`` over at most ``iterations`` Newton/CG iterations is unrolled into
    guarded copies (a finished solve is kept by ``where``), its line-search ``scan`` too.

    Why: at small batches a physics step is latency bound, and a ``while_loop`` with a
    data-dependent predicate ends every iteration with a device-to-host copy of that
    predicate and splits the step into separate launches (docs/performance.md measures
    the effect). The result is the loop's: a finished solve is never updated again, and
    under ``vmap`` a batched ``while_loop`` also runs the body for every lane until all are
    done, selecting per lane, so no work is added where every solve uses its full
    iterations (the contact scenes; the hand alone often needs none). Done by swapping
    the ``jax`` name of MJX's solver module for the duration of the trace, since MJX has no
    option for it; tracing is single-threaded per call, and the name is restored after.
    """
    problem = patch_problem()
    if problem is not None:
        warnings.warn(f"unrolled_solver: {problem}; using MJX's own while loop", RuntimeWarning, stacklevel=3)
        yield
        return
    saved = _mjx_solver.jax
    _mjx_solver.jax = _JaxForMjxSolver(int(iterations))
    try:
        yield
    finally:
        _mjx_solver.jax = saved
