"""Critical structures: segmentation readers, one closed mesh per structure, phantom structures.

``read_segmentation`` reads a 3D Slicer ``.seg.nrrd``, a TotalSegmentator folder or
multi-label NIfTI, or a label map with a table; ``structure_mesh`` turns one structure
into a closed, outward-facing mesh in LPS mm; ``run_structures`` is the stage that writes
them all; ``phantom_structures`` are temporal-bone structures with exact signed distances
in the bundled phantom head; ``proxy.shaft_proxy`` is a structure's coarse stand-in for
the shaft, with a proven distance bound.
"""

from ctfix.structures.meshing import MeshParams, structure_mesh
from ctfix.structures.model import Segmentation, Structure, file_stems
from ctfix.structures.phantom import AnalyticStructure, phantom_structures, write_phantom_structures
from ctfix.structures.readers import read_segmentation
from ctfix.structures.stage import run_structures

__all__ = [
    "AnalyticStructure",
    "MeshParams",
    "Segmentation",
    "Structure",
    "file_stems",
    "phantom_structures",
    "read_segmentation",
    "run_structures",
    "structure_mesh",
    "write_phantom_structures",
]
