"""Shared CLI plumbing: one-line errors, progress display, JSON output."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import warnings
from typing import Iterator

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

from ctfix.errors import CtfixError

err_console = Console(stderr=True)
out_console = Console()


def quiet_libraries() -> None:
    """Silence third-party warnings and logs: ctfix reports what matters itself, in one line."""
    if os.environ.get("CTFIX_DEBUG"):
        return
    warnings.simplefilter("ignore")
    for name in ("pydicom", "trimesh", "numba", "nibabel", "distributed"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


def fail(message: str, code: int = 2) -> None:
    """Print ``ctfix: error: message`` on one line to stderr and exit ``code``."""
    err_console.print(f"ctfix: error: {message}", markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def warn(messages: list[str]) -> None:
    """Each warning on its own ``ctfix: warning:`` line on stderr."""
    for message in messages:
        err_console.print(f"ctfix: warning: {message}", markup=False, highlight=False, soft_wrap=True)


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turn library errors into one-line messages; CTFIX_DEBUG=1 shows tracebacks instead."""
    if os.environ.get("CTFIX_DEBUG"):
        yield
        return
    try:
        yield
    except CtfixError as exc:
        fail(str(exc), code=exc.exit_code)
    except OSError as exc:
        # "path: reason", not "[Errno 20] Not a directory: 'path'".
        fail(f"{exc.filename}: {exc.strerror}" if exc.filename and exc.strerror else str(exc) or type(exc).__name__)
    except ValueError as exc:
        fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    except KeyboardInterrupt:
        fail("interrupted; no partial output was kept", code=130)
    except MemoryError:
        fail("out of memory", code=3)
    except Exception as exc:  # a bug, but still one line; CTFIX_DEBUG=1 for the traceback
        fail(f"internal error {type(exc).__name__}: {exc} (set CTFIX_DEBUG=1 for a traceback)", code=3)


@contextlib.contextmanager
def step_progress(steps: tuple[str, ...], quiet: bool) -> Iterator:
    """A rich progress bar over named steps; yields the callback the library calls."""
    if quiet or not sys.stderr.isatty():
        yield lambda step: None
        return
    with Progress(
        SpinnerColumn(),
        TextColumn("{task.description}"),
        BarColumn(),
        TimeElapsedColumn(),
        console=err_console,
        transient=True,
    ) as bar:
        task = bar.add_task("starting", total=len(steps))
        seen: list[str] = []

        def on_step(step: str) -> None:
            if seen:
                bar.advance(task)
            seen.append(step)
            bar.update(task, description=step)

        yield on_step
        bar.update(task, completed=len(steps))


def print_json(data) -> None:
    sys.stdout.write(json.dumps(data, indent=2, default=str) + "\n")
