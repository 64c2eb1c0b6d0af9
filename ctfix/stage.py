"""What a pipeline stage declares about itself, in the module that implements it.

A stage is one module with one typed configuration (:mod:`ctfix.config`), registered
once in :mod:`ctfix.pipeline.stages`. The command line, ``ctfix run``, the resume keys,
the report and the batch summary are all read from these declarations.

Artefacts are named files that flow between stages: a stage's ``outputs`` maps artefact
names to files in its own folder; its ``inputs`` name the artefacts it needs (from an
earlier stage, or given to ``ctfix run``: ``ct`` and ``points``) and ``optional`` the
ones it uses when they exist.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ctfix.manifest import Manifest

# run(config, inputs, folder, progress) -> Manifest; inputs maps artefact names to paths
# (None for an optional artefact that does not exist). The stage writes its folder whole.
RunFunction = Callable[[object, dict, Path, Callable[[str], None] | None], Manifest]


@dataclass(frozen=True)
class Stage:
    """A registered stage.

    Attributes
    ----------
    name : str
        Key in pipeline files and the name of its output folder.
    command : str
        The ``ctfix`` command that runs this stage alone.
    title : str
        Heading of its section in the report.
    config : type
        Its :class:`ctfix.config.Config` subclass.
    run : callable
        ``run(config, inputs, folder, progress) -> Manifest``.
    inputs, optional : tuple of str
        Artefacts it needs, and artefacts it reads when present.
    outputs : dict
        Artefact name to file name in its folder; all must exist for the stage to count
        as complete.
    extras : dict
        Artefacts it writes only in some runs (e.g. a simulated scan's truth).
    figures : tuple of str
        PNG files (or glob patterns) in its folder that the report shows.
    summary : dict
        Batch summary column to a dotted path into its manifest's ``metrics``.
    steps : tuple of str
        Named steps reported to ``progress``, for a progress display.
    """

    name: str
    command: str
    title: str
    config: type
    run: RunFunction
    inputs: tuple[str, ...]
    outputs: dict[str, str]
    optional: tuple[str, ...] = ()
    extras: dict[str, str] = field(default_factory=dict)
    figures: tuple[str, ...] = ()
    summary: dict[str, str] = field(default_factory=dict)
    steps: tuple[str, ...] = ()


def metric(record: dict, dotted: str):
    """``record["a"]["b"]`` for ``"a.b"``; None where any part is missing."""
    for part in dotted.split("."):
        if not isinstance(record, dict):
            return None
        record = record.get(part)
    return record
