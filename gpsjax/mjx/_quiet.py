"""Imports MuJoCo MJX without its "Failed to import warp / mujoco_warp" lines.

MJX probes its optional Warp backend at import and print()s the ImportError to stdout
when Warp is absent: two lines at every start that read like an error, although gpsjax
never uses that backend. Import this module before ``from mujoco import mjx`` (gpsjax.mjx.sim
and gpsjax.allegro.tactile do): it imports MJX once with exactly those lines held back; anything
else MJX prints still comes through. Where the Warp backend is asked for
(MJX_GPU_DEFAULT_WARP=true, MJX's own switch), or once MJX is already imported, it
changes nothing, so a real Warp problem stays visible. No file of MuJoCo is changed.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys

# The prefixes of the two lines mujoco/mjx/warp/__init__.py prints.
PROBE_MESSAGES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def warp_requested(environ=None) -> bool:
    """Whether MJX was told to use its Warp backend (its MJX_GPU_DEFAULT_WARP variable)."""
    environ = os.environ if environ is None else environ
    return environ.get("MJX_GPU_DEFAULT_WARP", "").strip().lower() == "true"


def import_mjx():
    """``mujoco.mjx``, imported with MJX's Warp probe messages dropped (see the module doc)."""
    if "mujoco.mjx" in sys.modules or warp_requested():
        from mujoco import mjx

        return mjx
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured):
            from mujoco import mjx
    finally:
        kept = [line for line in captured.getvalue().splitlines(keepends=True)
                if not line.startswith(PROBE_MESSAGES)]
        sys.stdout.write("".join(kept))
    return mjx


mjx = import_mjx()
