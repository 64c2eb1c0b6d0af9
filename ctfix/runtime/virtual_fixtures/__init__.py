"""Virtual fixtures: each kind turns the tick's state into constraint rows on dq.

A fixture (:class:`~ctfix.runtime.virtual_fixtures.base.VirtualFixture`, the one protocol every kind
follows) returns :class:`~ctfix.runtime.virtual_fixtures.base.Rows` (``lower <= A dq <= upper``) and
whether it is *engaged* (a feature within the tool's travel box), which drives the
controller's switch between free motion and fixture mode. Fixtures compose: the
controller stacks the rows of every fixture it holds.
"""

from ctfix.runtime.virtual_fixtures.axis import InsertionAxis
from ctfix.runtime.virtual_fixtures.base import Rows, TickState, VirtualFixture
from ctfix.runtime.virtual_fixtures.limits import JointLimits
from ctfix.runtime.virtual_fixtures.mesh import MeshFixture
from ctfix.runtime.virtual_fixtures.multiplane import MultiPlane
from ctfix.runtime.virtual_fixtures.plane import Plane

__all__ = ["Rows", "TickState", "VirtualFixture", "JointLimits", "InsertionAxis", "Plane", "MultiPlane", "MeshFixture"]
