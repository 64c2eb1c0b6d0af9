"""The stage registry: every stage a pipeline can run, in the order they run.

Adding a stage is one module that declares a :class:`ctfix.stage.Stage` and one line here.
"""

from __future__ import annotations

from ctfix.covtree.stage import STAGE as BUILD
from ctfix.ct.chain import STAGE as SEGMENT
from ctfix.register.stage import STAGE as REGISTER
from ctfix.sim.stage import STAGE as EVALUATE
from ctfix.stage import Stage
from ctfix.structures.stage import STAGE as STRUCTURES

STAGES: dict[str, Stage] = {s.name: s for s in (SEGMENT, STRUCTURES, BUILD, REGISTER, EVALUATE)}
# What a pipeline file without a ``stages`` list runs: the bone chain, which needs no
# segmentation.
DEFAULT_STAGES = ("segment", "build", "register", "evaluate")
# Artefacts a run is given rather than makes: the scan and, optionally, digitizer points
# and a segmentation of the critical structures.
EXTERNAL = ("ct", "points", "segmentation")


def producer(artefact: str) -> Stage | None:
    """The registered stage that writes ``artefact``."""
    return next((s for s in STAGES.values() if artefact in s.outputs or artefact in s.extras), None)
