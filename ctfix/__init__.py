"""ctfix: CT scans to virtual fixtures for a cooperative surgical robot.

Frames and units: every coordinate is in patient LPS millimetres unless its name
says otherwise (``*_ijk`` for voxel indices in x, y, z order).
"""

from ctfix.errors import CtfixError, InputError

__version__ = "0.1.0"
__all__ = ["CtfixError", "InputError", "__version__"]
