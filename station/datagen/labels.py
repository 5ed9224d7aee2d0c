"""Graspable-region labels from ground truth, by the suction model's own rules.

A pixel is graspable (mask 1) iff a suction cup approaching along the
approach axis (vertical by default) and centred on the pixel's surface point
would seal there, as :class:`station.suction.SuctionGripper` decides it, and
could get there:

1. The pixel shows a cylinder, and the point is what the approach sees first
   (the centre ray along -approach hits that cylinder at that point).
2. Its normal is within ``max_seal_angle_deg`` (less a margin) of the approach.
3. The cup's lip fits on that one surface: rays from ``rim_samples`` points on
   the lip circle (at two cup yaws) all hit the same cylinder, the curvature
   estimated from the normals is at least ``min_radius_of_curvature_factor``
   times the cup radius and the lip points lie within ``max_rim_gap`` of their
   best-fit plane (flat end faces pass away from their rim; the side of a
   lying cylinder passes where its curvature allows a seal, never on a
   cylinder that :func:`station.oracle.side_seals` rejects).
4. The approach is clear: seen along the approach, only that cylinder lies in
   the disc of the cup radius plus a margin around the point (nothing else,
   tote walls included, above any part of the footprint). This is the
   oracle's corridor test (:func:`station.oracle.corridor_clear`, spheres up
   the axis) done for every pixel at once on a top-down map.
5. Nothing covers the footprint in the image: every pixel within the cup's
   image radius shows the same cylinder.

The rays are cast analytically against the solid cylinders (and boxes for the
tote), so labels are exact up to the grid used for rule 4. Parameters come from
the scenario's suction section through :meth:`LabelParams.from_suction`.
"""

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from station.oracle import side_seals
from station.suction import SuctionConfig

# Body id used for static obstacles (the tote) in the top-down maps.
STATIC_BODY = -2
_NOTHING = -1


@dataclass(frozen=True)
class LabelParams:
    """What the labels assume about the cup and how conservative they are."""

    cup_radius_m: float = 0.010
    max_seal_angle_deg: float = 20.0
    max_rim_gap_m: float = 0.002
    min_radius_of_curvature_factor: float = 2.0
    rim_samples: int = 8
    # Unit direction from the surface back toward the approaching cup, world frame.
    approach_W: tuple[float, float, float] = (0.0, 0.0, 1.0)
    # Safety margins: labels stay a little inside the gripper's limits.
    tilt_margin_deg: float = 1.0
    # fraction of the minimum radius of curvature: the station's seal check asks 10% too
    # (a network cannot tell a 19 mm cylinder from a 21 mm one, and the cup seals from 20)
    curvature_margin: float = 0.1
    rim_gap_margin: float = 0.1  # fraction of max_rim_gap
    clearance_margin_m: float = 0.002  # corridor radius beyond the cup
    # Resolution of the top-down map for the corridor test (m).
    grid_resolution_m: float = 0.001
    # The centre ray must meet the pixel's point within this (m).
    visible_tolerance_m: float = 0.003
    image_footprint: bool = True

    @classmethod
    def from_suction(cls, config: SuctionConfig, **overrides) -> "LabelParams":
        """Label parameters that follow the scenario's suction section."""
        values = dict(cup_radius_m=config.cup_diameter / 2,
                      max_seal_angle_deg=config.max_seal_angle_deg,
                      max_rim_gap_m=config.max_rim_gap,
                      min_radius_of_curvature_factor=config.min_radius_of_curvature_factor,
                      rim_samples=int(config.rim_samples))
        values.update(overrides)
        return cls(**values)

    def suction_config(self) -> SuctionConfig:
        """The SuctionConfig fields these labels follow (others at their defaults)."""
        return SuctionConfig(cup_diameter=2 * self.cup_radius_m,
                             max_seal_angle_deg=self.max_seal_angle_deg,
                             max_rim_gap=self.max_rim_gap_m,
                             min_radius_of_curvature_factor=self.min_radius_of_curvature_factor,
                             rim_samples=self.rim_samples)


@dataclass(frozen=True)
class SceneCylinder:
    """One solid cylinder of the scene: its body index (as in the label image) and pose.

    X_WO is a 4x4 pose, the axis along O's z, centred at O's origin.
    """

    body_index: int
    radius: float
    length: float
    X_WO: np.ndarray


@dataclass(frozen=True)
class SceneBox:
    """A static box obstacle (a tote wall or floor): pose of its centre and half sizes."""

    X_WB: np.ndarray
    half_size: tuple[float, float, float]


def tote_boxes(*, X_WT: np.ndarray, inner_size: Sequence[float], wall_height: float,
               wall_thickness: float, floor_thickness: float) -> list[SceneBox]:
    """The floor and four walls of an open box whose frame T is at its outer bottom centre."""
    ix, iy = inner_size
    t, f, h = wall_thickness, floor_thickness, wall_height
    ox, oy = ix + 2 * t, iy + 2 * t
    parts = [((0.0, 0.0, f / 2), (ox / 2, oy / 2, f / 2)),
             ((ix / 2 + t / 2, 0.0, f + h / 2), (t / 2, oy / 2, h / 2)),
             ((-ix / 2 - t / 2, 0.0, f + h / 2), (t / 2, oy / 2, h / 2)),
             ((0.0, iy / 2 + t / 2, f + h / 2), (ix / 2, t / 2, h / 2)),
             ((0.0, -iy / 2 - t / 2, f + h / 2), (ix / 2, t / 2, h / 2))]
    boxes = []
    for centre, half in parts:
        X_TB = np.eye(4)
        X_TB[:3, 3] = centre
        boxes.append(SceneBox(X_WB=np.asarray(X_WT, dtype=float) @ X_TB, half_size=half))
    return boxes


def back_project(depth: np.ndarray, *, K: np.ndarray, X_WC: np.ndarray,
                 pixels: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """World points p_W (N, 3) of pixels (rows v, columns u) with metric depth along C's z."""
    v, u = pixels
    z = depth[v, u].astype(float)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    p_C = np.column_stack([x, y, z])
    return p_C @ X_WC[:3, :3].T + X_WC[:3, 3]


def graspable_mask(*, depth: np.ndarray, label: np.ndarray, K: np.ndarray, X_WC: np.ndarray,
                   cylinders: Sequence[SceneCylinder], boxes: Sequence[SceneBox] = (),
                   params: LabelParams) -> np.ndarray:
    """The graspable mask (H, W) uint8, 1 where a suction cup would seal (module docstring).

    Args:
        depth: ground-truth depth (H, W), metres along the camera's z; 0, inf or
            nan where there is none.
        label: body index per pixel (H, W); pixels of other bodies are never graspable.
        K: camera intrinsics (3, 3); X_WC: camera pose (4, 4), Drake's camera frame.
        cylinders: the scene's cylinders (every one that may block the approach).
        boxes: static obstacles (the tote).
        params: cup model and margins.
    """
    depth = np.asarray(depth, dtype=float)
    label = np.asarray(label)
    K, X_WC = np.asarray(K, dtype=float), np.asarray(X_WC, dtype=float)
    mask = np.zeros(depth.shape, np.uint8)
    by_index = {c.body_index: i for i, c in enumerate(cylinders)}
    if not by_index:
        return mask
    valid = np.isin(label, list(by_index)) & np.isfinite(depth) & (depth > 0)
    v, u = np.nonzero(valid)
    if len(v) == 0:
        return mask
    own = _lookup(by_index, label[v, u])

    R_AW = _approach_rotation(np.asarray(params.approach_W, dtype=float))
    p_A = back_project(depth, K=K, X_WC=X_WC, pixels=(v, u)) @ R_AW.T
    geometry = _CylinderArrays.make(cylinders, R_AW)

    keep = _centre_seen_and_within_tilt(p_A, own, geometry=geometry, params=params)
    if params.image_footprint:
        keep[keep] = _image_footprint_clear(label, depth, K=K, pixels=(v[keep], u[keep]),
                                            cup_radius=params.cup_radius_m)
    if keep.any():
        keep[keep] = _corridor_clear(p_A[keep], own[keep], geometry=geometry, boxes=boxes,
                                     R_AW=R_AW, params=params)
    if keep.any():
        keep[keep] = _lip_seals(p_A[keep], own[keep], geometry=geometry, params=params)
    mask[v[keep], u[keep]] = 1
    return mask


# ---------------------------------------------------------------------------
# Geometry in the approach frame A (z_A = approach axis, rays travel along -z_A).


@dataclass(frozen=True)
class _CylinderArrays:
    """The cylinders' poses and sizes in frame A, stacked for vectorised casts."""

    R_AO: np.ndarray  # (M, 3, 3)
    p_AO: np.ndarray  # (M, 3)
    radius: np.ndarray  # (M,)
    half_length: np.ndarray  # (M,)
    body_index: np.ndarray  # (M,)

    @classmethod
    def make(cls, cylinders: Sequence[SceneCylinder], R_AW: np.ndarray) -> "_CylinderArrays":
        X = np.array([np.asarray(c.X_WO, dtype=float) for c in cylinders])
        return cls(R_AO=np.einsum("ij,mjk->mik", R_AW, X[:, :3, :3]),
                   p_AO=X[:, :3, 3] @ R_AW.T,
                   radius=np.array([c.radius for c in cylinders], dtype=float),
                   half_length=np.array([c.length / 2 for c in cylinders], dtype=float),
                   body_index=np.array([c.body_index for c in cylinders]))

    def bounding_radius(self) -> np.ndarray:
        return np.hypot(self.radius, self.half_length)


def _lookup(table: dict[int, int], keys: np.ndarray) -> np.ndarray:
    """table[key] for each key, vectorised."""
    result = np.empty(keys.shape, dtype=int)
    for key, value in table.items():
        result[keys == key] = value
    return result


def _approach_rotation(approach_W: np.ndarray) -> np.ndarray:
    """R_AW: a rotation taking the approach direction to A's +z."""
    z = approach_W / np.linalg.norm(approach_W)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    if np.allclose(z, [0.0, 0.0, 1.0]):
        return np.eye(3)
    return np.vstack([x, np.cross(z, x), z])


def cast_down(xy_A: np.ndarray, *, R_AO: np.ndarray, p_AO: np.ndarray, radius: np.ndarray,
              half_length: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hits of rays along -z_A through xy_A (N, 2) on solid cylinders.

    Each ray has its own cylinder (parameters broadcast to N). Returns (hit (N,),
    z_A of the hit (N,), outward unit normal n_A (N, 3)); rays that miss have
    z = -inf.
    """
    xy_A = np.asarray(xy_A, dtype=float)
    n = len(xy_A)
    R_AO = np.broadcast_to(R_AO, (n, 3, 3))
    origin_A = np.column_stack([xy_A, np.zeros(n)]) - np.broadcast_to(p_AO, (n, 3))
    # p_O(z) = u + z w for the point at height z on the ray.
    u = np.einsum("nji,nj->ni", R_AO, origin_A)
    w = R_AO[:, 2, :]
    r = np.broadcast_to(radius, (n,))
    h = np.broadcast_to(half_length, (n,))
    with np.errstate(divide="ignore", invalid="ignore"):
        # Slab |p_O.z| <= h.
        flat = np.abs(w[:, 2]) < 1e-12
        a_ = (-h - u[:, 2]) / w[:, 2]
        b_ = (h - u[:, 2]) / w[:, 2]
        slab_lo = np.where(flat, np.where(np.abs(u[:, 2]) <= h, -np.inf, np.inf),
                           np.minimum(a_, b_))
        slab_hi = np.where(flat, np.where(np.abs(u[:, 2]) <= h, np.inf, -np.inf),
                           np.maximum(a_, b_))
        # Infinite cylinder p_O.x² + p_O.y² <= r².
        qa = w[:, 0] ** 2 + w[:, 1] ** 2
        qb = 2 * (u[:, 0] * w[:, 0] + u[:, 1] * w[:, 1])
        qc = u[:, 0] ** 2 + u[:, 1] ** 2 - r**2
        vertical = qa < 1e-12
        disc = qb**2 - 4 * qa * qc
        root = np.sqrt(np.maximum(disc, 0.0))
        cyl_lo = np.where(vertical, np.where(qc <= 0, -np.inf, np.inf),
                          np.where(disc >= 0, (-qb - root) / (2 * qa), np.inf))
        cyl_hi = np.where(vertical, np.where(qc <= 0, np.inf, -np.inf),
                          np.where(disc >= 0, (-qb + root) / (2 * qa), -np.inf))
    lo = np.maximum(slab_lo, cyl_lo)
    hi = np.minimum(slab_hi, cyl_hi)
    hit = lo <= hi
    z = np.where(hit, hi, -np.inf)
    on_cap = slab_hi <= cyl_hi
    p_O = u + np.where(hit, z, 0.0)[:, None] * w
    n_O = np.where(on_cap[:, None],
                   np.column_stack([np.zeros(n), np.zeros(n), np.sign(p_O[:, 2])]),
                   np.column_stack([p_O[:, 0], p_O[:, 1], np.zeros(n)]))
    n_O /= np.maximum(np.linalg.norm(n_O, axis=1, keepdims=True), 1e-12)
    n_A = np.einsum("nij,nj->ni", R_AO, n_O)
    return hit, z, n_A


def _cast_boxes(xy_A: np.ndarray, *, boxes: Sequence[SceneBox], R_AW: np.ndarray) -> np.ndarray:
    """Highest z_A where rays along -z_A through xy_A (N, 2) meet any box (-inf if none)."""
    top = np.full(len(xy_A), -np.inf)
    origin_A = np.column_stack([xy_A, np.zeros(len(xy_A))])
    for box in boxes:
        X_WB = np.asarray(box.X_WB, dtype=float)
        R_AB = R_AW @ X_WB[:3, :3]
        u = (origin_A - R_AW @ X_WB[:3, 3]) @ R_AB  # rows: R_AB^T (o - p)
        w = R_AB[2, :]
        lo = np.full(len(xy_A), -np.inf)
        hi = np.full(len(xy_A), np.inf)
        for axis, half in enumerate(box.half_size):
            if abs(w[axis]) < 1e-12:
                inside = np.abs(u[:, axis]) <= half
                lo = np.where(inside, lo, np.inf)
                continue
            a_, b_ = (-half - u[:, axis]) / w[axis], (half - u[:, axis]) / w[axis]
            lo = np.maximum(lo, np.minimum(a_, b_))
            hi = np.minimum(hi, np.maximum(a_, b_))
        top = np.where(lo <= hi, np.maximum(top, hi), top)
    return top


# ---------------------------------------------------------------------------
# The rules.


def _centre_seen_and_within_tilt(p_A: np.ndarray, own: np.ndarray, *,
                                 geometry: _CylinderArrays, params: LabelParams) -> np.ndarray:
    """Rules 1 and 2: the centre ray meets the pixel's own cylinder at the pixel's point,
    where the normal is within the seal angle (less the margin) of the approach."""
    hit, z, n_A = cast_down(p_A[:, :2], R_AO=geometry.R_AO[own], p_AO=geometry.p_AO[own],
                            radius=geometry.radius[own], half_length=geometry.half_length[own])
    max_tilt = math.radians(max(params.max_seal_angle_deg - params.tilt_margin_deg, 0.0))
    seen = hit & (np.abs(z - p_A[:, 2]) <= params.visible_tolerance_m)
    return seen & (n_A[:, 2] >= math.cos(max_tilt))


def _image_footprint_clear(label: np.ndarray, depth: np.ndarray, *, K: np.ndarray,
                           pixels: tuple[np.ndarray, np.ndarray], cup_radius: float
                           ) -> np.ndarray:
    """Rule 5: all pixels within the cup's image radius show the same body."""
    v, u = pixels
    result = np.zeros(len(v), dtype=bool)
    if len(v) == 0:
        return result
    focal = 0.5 * (K[0, 0] + K[1, 1])
    radius_px = np.maximum(np.rint(focal * cup_radius / depth[v, u]).astype(int), 1)
    values = label.astype(np.float32)
    for r in np.unique(radius_px):
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(r) + 1,) * 2)
        low = cv2.erode(values, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=-1e9)
        high = cv2.dilate(values, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=1e9)
        pick = radius_px == r
        result[pick] = (low[v[pick], u[pick]] == values[v[pick], u[pick]]) & (
            high[v[pick], u[pick]] == values[v[pick], u[pick]])
    return result


def _top_map(geometry: _CylinderArrays, *, boxes: Sequence[SceneBox], R_AW: np.ndarray,
             lo: np.ndarray, shape: tuple[int, int], resolution: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """(height, owner) per grid cell; cell (i, j) is centred at lo + resolution (j, i)."""
    rows, cols = shape
    height = np.full(shape, -np.inf)
    owner = np.full(shape, _NOTHING, dtype=int)
    xs = lo[0] + resolution * np.arange(cols)
    ys = lo[1] + resolution * np.arange(rows)
    if boxes:
        gx, gy = np.meshgrid(xs, ys)
        top = _cast_boxes(np.column_stack([gx.ravel(), gy.ravel()]), boxes=boxes,
                         R_AW=R_AW).reshape(shape)
        owner[np.isfinite(top)] = STATIC_BODY
        height = top
    for m, bound in enumerate(geometry.bounding_radius()):
        centre = geometry.p_AO[m, :2]
        j0, j1 = np.searchsorted(xs, [centre[0] - bound, centre[0] + bound])
        i0, i1 = np.searchsorted(ys, [centre[1] - bound, centre[1] + bound])
        if j0 >= j1 or i0 >= i1:
            continue
        gx, gy = np.meshgrid(xs[j0:j1], ys[i0:i1])
        hit, z, _ = cast_down(np.column_stack([gx.ravel(), gy.ravel()]),
                              R_AO=geometry.R_AO[m], p_AO=geometry.p_AO[m],
                              radius=geometry.radius[m], half_length=geometry.half_length[m])
        z = z.reshape(gx.shape)
        window = height[i0:i1, j0:j1]
        higher = hit.reshape(gx.shape) & (z > window)
        window[higher] = z[higher]
        owner[i0:i1, j0:j1][higher] = m
    return height, owner


def _corridor_clear(p_A: np.ndarray, own: np.ndarray, *, geometry: _CylinderArrays,
                    boxes: Sequence[SceneBox], R_AW: np.ndarray, params: LabelParams
                    ) -> np.ndarray:
    """Rule 4: seen along the approach, only the own cylinder lies in the corridor disc."""
    res = params.grid_resolution_m
    clearance = params.cup_radius_m + params.clearance_margin_m
    cells = int(math.ceil(clearance / res))
    lo = p_A[:, :2].min(axis=0) - (cells + 2) * res
    hi = p_A[:, :2].max(axis=0) + (cells + 2) * res
    shape = (int(math.ceil((hi[1] - lo[1]) / res)) + 1, int(math.ceil((hi[0] - lo[0]) / res)) + 1)
    _, owner = _top_map(geometry, boxes=boxes, R_AW=R_AW, lo=lo, shape=shape, resolution=res)
    j = np.rint((p_A[:, 0] - lo[0]) / res).astype(int)
    i = np.rint((p_A[:, 1] - lo[1]) / res).astype(int)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cells + 1,) * 2)
    result = np.zeros(len(p_A), dtype=bool)
    for m in np.unique(own):
        pick = own == m
        alone = cv2.erode((owner == m).astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT,
                          borderValue=0)
        result[pick] = alone[i[pick], j[pick]] > 0
    return result


def _lip_seals(p_A: np.ndarray, own: np.ndarray, *, geometry: _CylinderArrays,
               params: LabelParams) -> np.ndarray:
    """Rule 3: the gripper's seal test on the lip rays, at two cup yaws."""
    a = params.cup_radius_m
    n = params.rim_samples
    result = np.ones(len(p_A), dtype=bool)
    # Sides of cylinders too narrow for the oracle never seal: skip their rays.
    config = params.suction_config()
    for m in np.unique(own):
        if not side_seals(cylinder_radius=float(geometry.radius[m]), config=config):
            pick = own == m
            _, _, n_A = cast_down(p_A[pick, :2], R_AO=geometry.R_AO[m], p_AO=geometry.p_AO[m],
                                  radius=geometry.radius[m], half_length=geometry.half_length[m])
            axis_A = geometry.R_AO[m][:, 2]
            on_side = np.abs(n_A @ axis_A) < 0.5
            result[np.flatnonzero(pick)[on_side]] = False
    min_radius = params.min_radius_of_curvature_factor * a * (1 + params.curvature_margin)
    max_gap = params.max_rim_gap_m * (1 - params.rim_gap_margin)
    for yaw in (0.0, math.pi / n):
        angles = yaw + 2 * math.pi * np.arange(n) / n
        offsets = np.concatenate([[[0.0, 0.0]], a * np.column_stack([np.cos(angles),
                                                                     np.sin(angles)])])
        xy = (p_A[:, None, :2] + offsets[None, :, :]).reshape(-1, 2)
        rep = np.repeat(own, n + 1)
        hit, z, n_A = cast_down(xy, R_AO=geometry.R_AO[rep], p_AO=geometry.p_AO[rep],
                                radius=geometry.radius[rep], half_length=geometry.half_length[rep])
        hit = hit.reshape(-1, n + 1)
        points = np.concatenate([xy, np.where(np.isfinite(z), z, 0.0)[:, None]], axis=1)
        points = points.reshape(-1, n + 1, 3)
        normals = n_A.reshape(-1, n + 1, 3)
        ok = hit.all(axis=1)
        # Curvature: chord / (2 sin(half turn)) >= min radius, centre to each rim hit.
        cos_turn = np.clip(np.einsum("nkj,nj->nk", normals[:, 1:], normals[:, 0]), -1.0, 1.0)
        half_turn = 0.5 * np.arccos(cos_turn)
        chord = np.linalg.norm(points[:, 1:] - points[:, :1], axis=2)
        ok &= ~np.any((half_turn > 1e-9) & (chord < 2 * min_radius * np.sin(half_turn)), axis=1)
        # Leakage: deviation from the best-fit plane.
        centred = points - points.mean(axis=1, keepdims=True)
        plane_normal = np.linalg.svd(centred)[2][:, 2, :]
        gap = np.max(np.abs(np.einsum("nkj,nj->nk", centred, plane_normal)), axis=1)
        ok &= gap <= max_gap
        result &= ok
    return result
