"""Bin regions: where an object counts as in the tote or in the drop bin."""

import math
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
        return self.point_above(0.0, 0.0, height_above_rim)

    def point_above(self, u: float, v: float, height_above_rim: float) -> np.ndarray:
        """A world point the given height above the rim, over the inner floor's point
        (u, v) in fractions of its half sizes (0, 0: the centre; 1, 1: a corner)."""
        hx, hy = (s / 2 for s in self.inner_size)
        return self.X_WB @ np.array([u * hx, v * hy, self.rim_z + height_above_rim])

    def drop_points(self, count: int, height_above_rim: float, *,
                    spread: float) -> list[np.ndarray]:
        """``count`` release points the given height above the rim, to be used in turn:
        the centre for one; otherwise on an ellipse at ``spread`` of the half sizes,
        ordered so that each is far from the one before."""
        if count == 1:
            return [self.point_above_centre(height_above_rim)]
        angles = [math.pi / 4 + 2 * math.pi * k / count
                  for k in sorted(range(count), key=lambda k: (k % 2, k))]
        return [self.point_above(spread * math.cos(a), spread * math.sin(a), height_above_rim)
                for a in angles]
