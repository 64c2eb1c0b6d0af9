"""Atomic outputs: write under a temporary name, rename into place only on success."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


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
    """Yield a fresh temporary folder; on success move its contents into ``outdir``.

    Nothing appears in ``outdir`` unless the block succeeds, so a failed or interrupted
    stage leaves no half-written output. Files already in ``outdir`` with other names
    are kept; files with the same names are replaced one by one with ``os.replace``.

    Parameters
    ----------
    outdir : str or os.PathLike
        The final folder; created (with parents) only on success.
    """
    outdir = Path(outdir)
    parent = outdir.parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{outdir.name}.", suffix=".tmp", dir=parent))
    try:
        yield tmp
        outdir.mkdir(exist_ok=True)
        for src in sorted(tmp.rglob("*")):
            if src.is_file():
                dst = outdir / src.relative_to(tmp)
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
