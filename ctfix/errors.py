"""Exceptions that carry the offending file, so a front end can print one line."""

from __future__ import annotations

import os
from pathlib import Path


class CtfixError(Exception):
    """An error the user can act on: a file and what is wrong with it.

    ``exit_code`` is the command line's exit status for it (2 unless a subclass says).

    Parameters
    ----------
    path : str or os.PathLike or None
        The file or folder the problem is about.
    message : str
        What is wrong, in one sentence, without the path.
    """

    exit_code = 2

    def __init__(self, path: str | os.PathLike | None, message: str):
        self.path = None if path is None else os.fspath(path)
        self.message = message
        super().__init__(str(self))

    def __str__(self) -> str:
        return self.message if self.path is None else f"{self.path}: {self.message}"


class InputError(CtfixError):
    """The input file or folder cannot be used as given."""


class ProcessingError(CtfixError):
    """A stage ran but its result does not meet its contract (e.g. no bone found)."""


def refuse_special_file(path: str | os.PathLike) -> None:
    """Raise :class:`InputError` when ``path`` exists but is neither a regular file nor a
    folder: reading a pipe waits for a writer, and a device or socket never ends or fails."""
    path = Path(path)
    if path.exists() and not (path.is_file() or path.is_dir()):
        raise InputError(path, "not a regular file or folder (a pipe, socket or device)")
