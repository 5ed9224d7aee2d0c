"""Graspable-region labels from the gripper's own seal test, for objects of any shape.

A pixel is graspable (mask 1) iff a suction cup approaching the pixel's surface
point (vertically, or, with ``max_tilt_deg``, along the surface normal when it
leans up to that far from vertical, as the planner's ``auto`` approach does)
would seal there on the pixel's object, as :class:`station.suction.SealTester` (the
gripper's rule) decides it with small safety margins, and its approach corridor
is free of other geometry (:func:`station.oracle.corridor_clear`, the oracle's
test). The test runs on a grid of pixels (``stride``) and each result labels
its cell's pixels of the same object, so the mask keeps object boundaries
sharp.
"""

import cv2
import numpy as np
from pydrake.geometry import QueryObject
from pydrake.math import RigidTransform

from station.datagen.labels import LabelParams, back_project
from station.oracle import corridor_clear, rotation_with_z
from station.suction import SealTester, SuctionConfig, strict_seal_config

# The cup's face starts this far short of the surface point (m), inside seal_distance.
_START_GAP_M = 0.001
# The labels' lip is this much wider than the cup's (m).
_LIP_MARGIN_M = 0.0015


def label_tester(config: SuctionConfig, params: LabelParams,
                 geometry_to_body: dict) -> SealTester:
    """The gripper's seal test, a little stricter by the label margins."""
    strict = strict_seal_config(config, lip_margin_m=_LIP_MARGIN_M,
                                tilt_margin_deg=params.tilt_margin_deg,
                                rim_gap_margin=params.rim_gap_margin,
                                curvature_margin=params.curvature_margin)
    return SealTester(strict, geometry_to_body=geometry_to_body)


def label_approach(n_W: np.ndarray | None, *, vertical_W: np.ndarray,
                   max_tilt_deg: float | None) -> np.ndarray:
    """The direction a labelled cup comes from: along the surface normal when it leans at
    most ``max_tilt_deg`` from vertical, else (or with None) vertically."""
    if max_tilt_deg is None or n_W is None:
        return vertical_W
    if float(n_W @ vertical_W) >= np.cos(np.radians(max_tilt_deg)):
        return n_W
    return vertical_W


def physics_mask(*, query: QueryObject, depth: np.ndarray, label: np.ndarray, K: np.ndarray,
                 X_WC: np.ndarray, tester: SealTester, geometries_of: dict[int, set],
                 params: LabelParams, stride: int | None = None,
                 max_tilt_deg: float | None = None,
                 bodies: set[int] | None = None) -> np.ndarray:
    """The graspable mask (uint8, the image's size) of a scene.

    Args:
        query: the scene's geometry at the capture.
        depth: ground-truth depth (m), 0 where none.
        label: per-pixel body index of the objects, -1 elsewhere.
        K, X_WC: the camera intrinsics and pose (4x4).
        tester: the seal test over the objects' geometry (see :func:`label_tester`).
        geometries_of: each object body index's collision geometry ids.
        stride: pixels between two tested pixels, in both directions (default: a
            quarter of a 640-pixel-wide image's 4, so about 160 tests across any image).
        max_tilt_deg: approach along the normal up to this tilt (None: vertical only).
        bodies: test only these objects' pixels (None: every object's); the others stay 0.
    """
    vertical_W = np.asarray(params.approach_W, dtype=float)
    vertical_W /= np.linalg.norm(vertical_W)
    clearance = params.cup_radius_m + params.clearance_margin_m
    mask = np.zeros(label.shape, dtype=np.uint8)
    height, width = label.shape
    stride = stride or max(1, round(width / 160))
    half = stride // 2
    rows, cols = np.arange(half, height, stride), np.arange(half, width, stride)
    v, u = np.meshgrid(rows, cols, indexing="ij")
    v, u = v.ravel(), u.ravel()
    keep = (label[v, u] >= 0) & (depth[v, u] > 0)
    if bodies is not None:
        keep &= np.isin(label[v, u], sorted(bodies))
    v, u = v[keep], u[keep]
    points = back_project(depth, K=K, X_WC=X_WC, pixels=(v, u))
    for vi, ui, p_W in zip(v, u, points, strict=True):
        body = int(label[vi, ui])
        approach_W = label_approach(tester.normal_at(query, p_W, vertical_W),
                                    vertical_W=vertical_W, max_tilt_deg=max_tilt_deg)
        X_WT = RigidTransform(rotation_with_z(-approach_W), p_W + _START_GAP_M * approach_W)
        seal = tester.seal_at(query, X_WT)
        if not seal.sealed or seal.body_index != body:
            continue
        if not corridor_clear(query, p_W, clearance=clearance,
                              own_geometries=geometries_of[body], direction_W=approach_W):
            continue
        v0, u0 = max(vi - half, 0), max(ui - half, 0)
        cell = label[v0:vi - half + stride, u0:ui - half + stride] == body
        mask[v0:vi - half + stride, u0:ui - half + stride][cell] = 1
    # A cell's pixels lie up to half a cell from the tested one: trim one pixel off every
    # positive region, so that no label spills far over a face's edge, while a face only
    # one cell wide (a small box seen from afar) keeps its core. (Eroding by a whole cell
    # erased such faces: labels negative where the cup seals.)
    return cv2.erode(mask, np.ones((3, 3), np.uint8)) if stride > 1 else mask
