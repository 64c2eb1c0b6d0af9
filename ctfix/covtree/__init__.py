"""Covariance (PD) tree over triangle meshes: exact closest points and feature queries.

The tree of Williams, Taylor and Wolff (1997), as Billings implemented it in cisstICP
(PDTree_Mesh): every node has its own frame from the covariance of its triangles'
centroids and an oriented bounding box in that frame. Queries are numba kernels in
float64 with nearest-child-first descent, exact point-to-box distances, warm start and
no allocation inside the kernels.
"""

from ctfix.covtree.topology import FEATURE_EDGE, FEATURE_FACE, FEATURE_VERTEX, MeshTopology
from ctfix.covtree.tree import ClosestPoint, CovarianceTree, Features

__all__ = [
    "CovarianceTree",
    "ClosestPoint",
    "Features",
    "MeshTopology",
    "FEATURE_FACE",
    "FEATURE_EDGE",
    "FEATURE_VERTEX",
]
