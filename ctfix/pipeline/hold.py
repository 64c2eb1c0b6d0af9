"""A test hook that holds a pipeline run at a named step until it is released.

Tests that kill a run, time one out or kill the worker running it need the run to be at a
known point when they act, however fast or loaded the machine is. With
``CTFIX_HOLD=<stage>.<step>:<folder>`` in the environment, a run whose output folder is
named ``N`` stops when stage ``<stage>`` reports step ``<step>`` if ``<folder>/N.hold``
exists: it writes ``<folder>/N.held`` and waits until ``N.hold`` is deleted. Runs without
a ``.hold`` file, and every run when the variable is unset, are not affected.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

ENV = "CTFIX_HOLD"
POLL_S = 0.01


def hold_hook(stage: str, outdir: Path) -> Callable[[str], None] | None:
    """The progress callback that holds ``stage`` of the run writing ``outdir``, or None.

    Parameters
    ----------
    stage : str
        The stage about to run.
    outdir : pathlib.Path
        The run's output folder; its name picks the ``.hold`` file.

    Returns
    -------
    callable or None
        ``progress(step)`` for the stage, or None when no hold is asked for this stage.
    """
    where, _, folder = os.environ.get(ENV, "").partition(":")
    held_stage, _, held_step = where.partition(".")
    if not folder or held_stage != stage:
        return None
    gate = Path(folder) / f"{Path(outdir).name}.hold"

    def progress(step: str) -> None:
        if step != held_step or not gate.exists():
            return
        gate.with_suffix(".held").write_text(f"{os.getpid()}\n")
        while gate.exists():
            time.sleep(POLL_S)

    return progress
