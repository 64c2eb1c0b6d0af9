"""Atomic outputs: write under a temporary name, rename into place only on success."""

from __future__ import annotations

import contextlib
import os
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
    """
    path = Path(path)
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


@contextlib.contextmanager
def staged_dir(outdir: str | os.PathLike) -> Iterator[Path]:
    """Yield a fresh sibling folder; on success it replaces ``outdir`` whole.

    Nothing of a stage appears unless the whole stage succeeded, and the previous result
    stays in place until the new one is complete: the new folder is swapped in by renames
    (the old one renamed aside, the new one renamed in, the old one deleted), so the
    folder never holds old and new files side by side.

    Parameters
    ----------
    outdir : str or os.PathLike
        The final folder (its parents are created). An existing one is replaced only if
        it is empty or an earlier ctfix output (it holds a ``manifest.json``).

    Raises
    ------
    InputError
        ``outdir`` holds files that are not a ctfix output, which the swap would delete.
    """
    outdir = Path(outdir)
    parent = outdir.parent
    parent.mkdir(parents=True, exist_ok=True)
    if outdir.is_dir() and any(outdir.iterdir()) and not (outdir / "manifest.json").is_file():
        raise InputError(
            outdir, "holds files that are not a ctfix output (no manifest.json); give a new or empty folder"
        )
    tmp = Path(tempfile.mkdtemp(prefix=f".{outdir.name}.", suffix=".tmp", dir=parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp creates 0700; give what mkdir would
        if outdir.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{outdir.name}.", suffix=".old.tmp", dir=parent))
            os.rmdir(old)
            os.rename(outdir, old)
            try:
                os.rename(tmp, outdir)
            except BaseException:
                os.rename(old, outdir)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, outdir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
