"""Bin regions: where an object counts as in the tote or in the drop bin."""

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform

# Objects piled this far above a bin's rim, inside its walls, still count as in it.
PILE_ABOVE_RIM_M = 0.15


@dataclass(frozen=True)
class BinRegion:
    """The inner volume of an open bin, frame B at the centre of its outer bottom, z up."""

    X_WB: RigidTransform
    inner_size: tuple[float, float]
    floor_z: float
    rim_z: float

    def contains(self, p_W: np.ndarray, *, margin: float = 0.0) -> bool:
        """Whether a point is inside the walls, from the floor to a pile above the rim."""
        p_B = self.X_WB.inverse() @ np.asarray(p_W, dtype=float)
        half = np.array(self.inner_size) / 2 + margin
        return bool(np.all(np.abs(p_B[:2]) <= half)
                    and self.floor_z - margin <= p_B[2] <= self.rim_z + PILE_ABOVE_RIM_M + margin)

    def bounding_box_W(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) world corners of the region: floor to the pile height above the rim."""
        hx, hy = (s / 2 for s in self.inner_size)
        top = self.rim_z + PILE_ABOVE_RIM_M
        corners = np.array([self.X_WB @ np.array([sx * hx, sy * hy, z])
                            for sx in (-1, 1) for sy in (-1, 1) for z in (self.floor_z, top)])
        return corners.min(axis=0), corners.max(axis=0)

    def point_above_centre(self, height_above_rim: float) -> np.ndarray:
        """A world point over the bin's centre, the given height above its rim."""
        return self.X_WB @ np.array([0.0, 0.0, self.rim_z + height_above_rim])
