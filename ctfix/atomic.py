"""Atomic outputs: write under a temporary name, rename into place only on success."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from ctfix.errors import InputError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _umask_mode() -> int:
    return 0o666 & ~_umask()


def _suffix(path: Path) -> str:
    # Keep compound suffixes (".nii.gz") so writers that pick a format by extension still work.
    return "".join(path.suffixes)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds.

    Parameters
    ----------
    path : str or os.PathLike
        The final file name. Its folder must exist.

    Yields
    ------
    pathlib.Path
        Where to write. Removed if the block raises.

    Raises
    ------
    InputError
        ``path`` is a folder.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(path, "is a folder; give a file name")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name.split('.')[0]}.", suffix=f".tmp{_suffix(path)}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        # mkstemp creates 0600; give the result the permissions a plain open() would.
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def is_ctfix_output(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` holds a ``manifest.json`` that ctfix wrote (a record with its
    ``stage`` and ``versions``), not merely a file of that name."""
    path = Path(folder) / "manifest.json"
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(record, dict) and isinstance(record.get("stage"), str) and "versions" in record


def check_not_input(output: str | os.PathLike, inputs=()) -> None:
    """Refuse an output that is, or (a folder) holds, one of the command's inputs.

    Parameters
    ----------
    output : str or os.PathLike
        A file or folder about to be written or replaced.
    inputs : iterable of path or None
        The files the command reads (None entries are skipped).

    Raises
    ------
    InputError
        Writing ``output`` would destroy an input.
    """
    output = resolved(output)
    for given in inputs:
        if given is None:
            continue
        path = resolved(given)
        if path == output or path.is_relative_to(output):
            raise InputError(output, f"is or holds the input {given}; writing it would destroy it: give another name")


def resolved(path: str | os.PathLike) -> Path:
    """``path`` made absolute with its symbolic links followed.

    Raises
    ------
    InputError
        The links loop (``Path.resolve`` raises RuntimeError, or OSError from Python 3.13).
    """
    try:
        return Path(path).resolve()
    except (RuntimeError, OSError):
        raise InputError(path, "is a loop of symbolic links") from None


def check_output_folder(outdir: str | os.PathLike, inputs=()) -> None:
    """Refuse an output folder whose replacement would lose something the user owns.

    Call it before long work, so a refusal comes first; :func:`staged_dir` calls it too.

    Parameters
    ----------
    outdir : str or os.PathLike
        Acceptable when it does not exist, is an empty folder, or is an earlier ctfix
        output (:func:`is_ctfix_output`).
    inputs : iterable of path or None
        The command's inputs: ``outdir`` must not hold one (:func:`check_not_input`).

    Raises
    ------
    InputError
        ``outdir`` is a file, a symbolic link or anything else that is not a folder, a
        folder holding files ctfix did not write, or one holding an input.
    """
    outdir = Path(outdir)
    check_not_input(outdir, inputs)
    if outdir.is_symlink():
        raise InputError(outdir, "is a symbolic link; ctfix replaces its output folder whole: give a plain folder")
    if not outdir.exists():
        return
    if not outdir.is_dir():
        raise InputError(outdir, "exists and is not a folder; ctfix will not replace it: give a new folder name")
    if any(outdir.iterdir()) and not is_ctfix_output(outdir):
        raise InputError(
            outdir, "holds files that are not a ctfix output (no ctfix manifest.json); give a new or empty folder"
        )


def _staging_pattern(outdir: Path) -> re.Pattern:
    # mkdtemp's random part is 8 characters of [a-z0-9_]; nothing else of the user's matches.
    return re.compile(rf"\.{re.escape(outdir.name)}\.[a-z0-9_]{{8}}\.(old\.)?tmp")


def _lock(folder: Path) -> int | None:
    """An exclusive, non-blocking ``flock`` on ``folder``: its descriptor, or None when
    another process holds it (the lock dies with its process, so a held lock means a
    live run)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def remove_stale_staging(outdir: str | os.PathLike) -> None:
    """Remove the staging folders (``.<name>.XXXXXXXX.tmp``) a killed run into ``outdir``
    left beside it; a run in progress holds a lock on its own and is left alone.

    A run killed between its two renames leaves no ``outdir`` and the previous result as
    ``.<name>.XXXXXXXX.old.tmp``: that one is renamed back, not deleted.
    """
    outdir = Path(outdir)
    if not outdir.parent.is_dir():
        return
    pattern = _staging_pattern(outdir)
    for entry in sorted(outdir.parent.iterdir()):
        if not pattern.fullmatch(entry.name) or entry.is_symlink() or not entry.is_dir():
            continue
        fd = _lock(entry)
        if fd is None:
            continue
        try:
            if entry.name.endswith(".old.tmp") and not outdir.exists() and not outdir.is_symlink():
                os.rename(entry, outdir)
            else:
                shutil.rmtree(entry, ignore_errors=True)
        finally:
            os.close(fd)


@contextlib.contextmanager
def staging_folder(outdir: str | os.PathLike) -> Iterator[Path]:
    """A fresh hidden folder beside ``outdir`` (``.<name>.XXXXXXXX.tmp``), locked while
    the block runs and removed after it, so that a later run knows it from a stale one.

    Yields
    ------
    pathlib.Path
        The folder (its parents are created).
    """
    outdir = Path(outdir)
    outdir.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = Path(tempfile.mkdtemp(prefix=f".{outdir.name}.", suffix=".tmp", dir=outdir.parent))
        fd = os.open(tmp, os.O_RDONLY)
        fcntl.flock(fd, fcntl.LOCK_EX)
        if tmp.is_dir():
            break
        os.close(fd)  # another run's cleaning took it before the lock: make another
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        os.close(fd)


@contextlib.contextmanager
def staged_dir(outdir: str | os.PathLike) -> Iterator[Path]:
    """Yield a fresh sibling folder; on success it replaces ``outdir`` whole.

    Nothing of a stage appears unless the whole stage succeeded, and the previous result
    stays in place until the new one is complete: the new folder is swapped in by renames
    (the old one renamed aside, the new one renamed in, the old one deleted), so the
    folder never holds old and new files side by side. Staging folders a killed run
    left beside ``outdir`` are removed first (:func:`remove_stale_staging`).

    Parameters
    ----------
    outdir : str or os.PathLike
        The final folder (its parents are created). An existing one is replaced only if
        it is empty or an earlier ctfix output (:func:`check_output_folder`).

    Raises
    ------
    InputError
        ``outdir`` is not a folder, or holds files that are not a ctfix output, which the
        swap would delete.
    """
    outdir = Path(outdir)
    check_output_folder(outdir)
    remove_stale_staging(outdir)
    with staging_folder(outdir) as tmp:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp creates 0700; give what mkdir would
        check_output_folder(outdir)  # again: the block may have run for minutes
        if not outdir.exists():
            os.rename(tmp, outdir)
            return
        old = Path(tempfile.mkdtemp(prefix=f".{outdir.name}.", suffix=".old.tmp", dir=outdir.parent))
        os.rmdir(old)
        # Locked before it is renamed aside, so no other run takes it for stale.
        fd = os.open(outdir, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            os.rename(outdir, old)
            try:
                os.rename(tmp, outdir)
            except BaseException:
                os.rename(old, outdir)
                raise
            shutil.rmtree(old, ignore_errors=True)
        finally:
            os.close(fd)
