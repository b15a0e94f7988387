"""Errors a user can fix, each with a one-line message for the command line.

The CLI prints ``str(error)`` after ``shapematch: error:`` and exits with
status 2 (input) or 1 (a run that failed on valid input); it never shows a
traceback for these.
"""

from __future__ import annotations

import os

__all__ = ["OutputError", "SceneError", "ShapematchError", "SimulationError", "SweepError"]


def _one_line(text: str) -> str:
    # Messages from other libraries (tomllib, trimesh, OS errors) may span lines.
    return " ".join(str(text).split())


class ShapematchError(Exception):
    """Base class of the errors below; ``str()`` is always one line."""


class SceneError(ShapematchError):
    """A scene file cannot be read or holds an invalid value.

    ``str()`` is ``"FILE: KEY: message"``, e.g.
    ``scenes/x.toml: objects[2].mass: must be > 0 [kg], got -1``; the key
    part is left out for errors of the whole file (unreadable, bad TOML).

    Attributes:
        file: the scene file as the user named it (or ``"<scene>"``).
        key: dotted key path, e.g. ``"objects[2].mesh.radius"``, or None.
        message: what is wrong, without the file and key.
    """

    def __init__(self, file: str | os.PathLike | None, key: str | None, message: str):
        self.file = os.fspath(file) if file is not None else "<scene>"
        self.key = key
        self.message = _one_line(message)
        super().__init__(str(self))

    def __str__(self) -> str:
        if self.key:
            return f"{self.file}: {self.key}: {self.message}"
        return f"{self.file}: {self.message}"


class OutputError(ShapematchError):
    """The output file cannot be written (missing folder, bad extension, not writable)."""

    def __init__(self, message: str):
        super().__init__(_one_line(message))


class SimulationError(ShapematchError):
    """A run on valid input failed, e.g. positions became NaN or infinite."""

    def __init__(self, message: str):
        super().__init__(_one_line(message))


class SweepError(ShapematchError):
    """A sweep file, one of its variants or its output folder is invalid: ``"FILE: KEY: message"``."""

    def __init__(self, message: str):
        super().__init__(_one_line(message))
