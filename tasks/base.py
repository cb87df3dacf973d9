"""Moved: the ``Task`` protocol lives in the library, ``gpsjax.task``; kept for older imports."""

from gpsjax.task import Task  # noqa: F401
