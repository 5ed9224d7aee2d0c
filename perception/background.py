"""What is not the empty container: background subtraction against a capture of the empty bin.

A bin-picking cell can photograph its empty tote once, from the camera it picks
with. Every later pixel whose depth matches that capture (within a tolerance,
for the sensor's noise) is the tote's floor, wall or rim, or the table beside
it: never an object. A detector trained in simulation may still score such
surfaces (a flat, bright rim looks suckable), so candidates are offered only
where the cup's footprint lies mostly on what the empty capture does not show.

Only depth is compared: colour changes with the light between two captures,
and the depth of a rigid tote does not. A pixel the empty capture has no depth
for (a hole: black metal, a grazing wall) cannot be judged and counts as an
object; holes a few pixels wide are filled from their neighbours first.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from perception.encoding import valid_depth

# Two captures of a consumer RGB-D camera at 0.5-1 m differ by a few millimetres (the ARC
# SR300 views of their tote: a median of 2 mm, under 5-8 mm on 90% of its pixels); the
# faces a cup can pick stand higher.
DEFAULT_TOLERANCE_M = 0.01
# A candidate is offered where at least this share of the cup's footprint is object.
MIN_OBJECT_SHARE = 0.5
# Below this share of pixels matching the empty capture, the two views likely differ.
MIN_MATCHING_SHARE = 0.3
_FILL_PIXELS = 5  # holes of the empty capture up to about this wide are filled


@dataclass(frozen=True)
class Background:
    """The empty capture compared with one scene.

    Attributes:
        matches: (H, W) bool, the scene's depth is within the tolerance of (or behind)
            the empty capture's: container or table.
        object_share: (H, W) float, the share of the cup's footprint about each pixel
            that is not background and has depth.
        matching_share: the share of the pixels with depth in both captures whose depths
            agree within the tolerance (low when the camera moved between them).
        K: the camera's intrinsics, for :meth:`offerable_C`.
    """

    matches: np.ndarray
    object_share: np.ndarray
    matching_share: float
    K: np.ndarray

    def offerable(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Per pixel (u, v): whether a candidate there may be offered."""
        h, w = self.matches.shape
        u = np.clip(np.asarray(u, dtype=int), 0, w - 1)
        v = np.clip(np.asarray(v, dtype=int), 0, h - 1)
        return ~self.matches[v, u] & (self.object_share[v, u] >= MIN_OBJECT_SHARE)

    def offerable_C(self, p_C: np.ndarray) -> np.ndarray:
        """Per camera-frame point (N, 3): whether a candidate there may be offered (the
        ``keep_C`` of :func:`perception.postprocess.select_candidates`)."""
        uvw = np.asarray(p_C, dtype=float) @ self.K.T
        return self.offerable(np.rint(uvw[:, 0] / uvw[:, 2]), np.rint(uvw[:, 1] / uvw[:, 2]))


def fill_small_holes(depth_m: np.ndarray, pixels: int = _FILL_PIXELS) -> np.ndarray:
    """A copy of a depth image (0 = none) with holes up to about ``pixels`` wide filled by
    the mean of their neighbours with depth (5x5 windows, at least a quarter with depth)."""
    filled = np.where(valid_depth(depth_m), depth_m, 0.0).astype(np.float32)
    for _ in range(max(1, pixels // 2)):
        hole = filled <= 0
        if not hole.any():
            break
        known = (~hole).astype(np.float32)
        count = cv2.blur(known, (5, 5), borderType=cv2.BORDER_CONSTANT)
        total = cv2.blur(filled, (5, 5), borderType=cv2.BORDER_CONSTANT)
        take = hole & (count >= 0.25)
        filled[take] = total[take] / count[take]
    return filled


class EmptyCapture:
    """The depth (m, 0 = none) of the empty container, seen once from the picking camera:
    checked and hole-filled here, then compared with every later scene (:meth:`compare`).

    Raises ValueError for a tolerance that is not > 0 or a depth without a valid pixel."""

    def __init__(self, depth_m: np.ndarray, *, tolerance_m: float = DEFAULT_TOLERANCE_M):
        depth = np.asarray(depth_m, dtype=np.float32)
        if depth.ndim != 2:
            raise ValueError(f"expected a one-channel depth image, got shape {depth.shape}")
        if not (np.isfinite(tolerance_m) and tolerance_m > 0):
            raise ValueError(f"expected a tolerance > 0 m, got {tolerance_m}")
        if not valid_depth(depth).any():
            raise ValueError("the empty capture's depth has no valid pixel (all zero)")
        self.depth = fill_small_holes(depth)
        self.tolerance_m = float(tolerance_m)

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape

    def compare(self, depth_m: np.ndarray, *, K: np.ndarray, cup_radius_m: float) -> Background:
        """A scene's depth (m, 0 = none) from the same camera (same size, same K) against
        the empty container, for cups of ``cup_radius_m``."""
        depth = np.asarray(depth_m, dtype=np.float32)
        empty, tolerance = self.depth, self.tolerance_m
        if depth.shape != empty.shape:
            raise ValueError(f"expected the empty capture's depth to be {depth.shape} like "
                             f"the scene's, got {empty.shape}")
        seen = valid_depth(depth)
        both = seen & (empty > 0)
        # Nearer than the empty capture by less than the tolerance, or behind it (the sensor
        # saw through where the tote was, or noise): the container.
        matches = both & (empty - depth < tolerance)
        # The views agree where the depths are close either way: a camera moved back would
        # see everything behind the empty capture.
        agree = both & (np.abs(empty - depth) < tolerance)
        matching_share = float(agree.sum() / both.sum()) if both.any() else 0.0
        objects = (seen & ~matches).astype(np.float32)
        # The footprint's radius in pixels at the scene's median depth (a box as wide as
        # the disc, about the same share).
        median_z = float(np.median(depth[seen])) if seen.any() else 1.0
        radius_px = max(1, int(round(float(K[0, 0]) * cup_radius_m / median_z)))
        side = 2 * radius_px + 1
        share = cv2.blur(objects, (side, side), borderType=cv2.BORDER_CONSTANT)
        return Background(matches=matches, object_share=share,
                          matching_share=matching_share, K=np.asarray(K, dtype=float))
