"""From the U-net's 64x64 probability map to suction candidates (Shao & Hu, eq. 3).

The paper smooths the map with a 3x3 Gaussian (eq. 3), min-max normalises it
and takes the maximum as the suction point. `select_candidates` generalises
that to the top k points: pixels in order of smoothed probability, each
mapped to the full image, lifted to 3-D from depth, with a surface normal
from a plane fit over the cup's footprint, and 3-D non-maximum suppression.
"""

from collections.abc import Callable

import cv2
import numpy as np
from pydrake.math import RigidTransform

from perception.candidates import SuctionCandidate
from perception.encoding import Crop, as_matrix, points_near, window_median_depth
from perception.seal_check import SealCheck, footprint_seals

GAUSSIAN_3X3 = np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]], dtype=np.float32) / 16.0
_MIN_PLANE_POINTS = 6
_MAX_SEAL_CHECKS = 300  # footprints checked (seal or tilt) per frame, at most
_REJECT_RADIUS = 0.25  # lower pixels this near (in cup radii) a failed footprint are skipped


def gaussian_smooth(prob: np.ndarray) -> np.ndarray:
    """Eq. 3: convolves a 2-D map with the 3x3 Gaussian (borders replicated)."""
    prob = np.nan_to_num(np.asarray(prob, dtype=np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    return cv2.filter2D(prob, -1, GAUSSIAN_3X3, borderType=cv2.BORDER_REPLICATE)


def minmax_normalise(values: np.ndarray) -> np.ndarray:
    """Scales a map to 0..1; a constant map becomes all zeros."""
    values = np.asarray(values, dtype=np.float32)
    lo, hi = float(values.min()), float(values.max())
    if not hi > lo:
        return np.zeros_like(values)
    return (values - lo) / (hi - lo)


def suction_map(prob: np.ndarray, *, gaussian: bool = True) -> np.ndarray:
    """The paper's processed map: optionally smoothed (eq. 3), then min-max normalised."""
    prob = np.asarray(prob, dtype=np.float32).squeeze()
    return minmax_normalise(gaussian_smooth(prob) if gaussian else prob)


def best_pixel(prob: np.ndarray, *, gaussian: bool = True) -> tuple[int, int]:
    """(row, col) of the maximum of the processed map: the paper's suction point."""
    processed = suction_map(prob, gaussian=gaussian)
    row, col = np.unravel_index(int(np.argmax(processed)), processed.shape)
    return int(row), int(col)


def _ray_points(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Eq. 1 for scattered pixels: p_C (N, 3)."""
    uv1 = np.stack([u, v, np.ones_like(u)], axis=0).astype(float)
    return (np.linalg.solve(K, uv1) * z[None, :]).T


def fit_normal(depth: np.ndarray, *, u: int, v: int, p_C: np.ndarray, K: np.ndarray,
               radius_m: float) -> np.ndarray | None:
    """The least-squares plane normal (camera frame, toward the camera) around p_C.

    Uses the valid points within ``radius_m`` (3-D) of p_C in the pixel window
    that the radius covers; None if fewer than a handful.
    """
    near = points_near(depth, K=K, u=u, v=v, p_C=p_C, radius_m=radius_m)
    return plane_normal(near, p_C=p_C, radius_m=radius_m)


def plane_normal(near_C: np.ndarray, *, p_C: np.ndarray, radius_m: float) -> np.ndarray | None:
    """The least-squares plane normal (toward the camera) of the points of ``near_C``
    within ``radius_m`` of p_C; None if fewer than a handful or collinear."""
    points = near_C[np.linalg.norm(near_C - p_C, axis=1) <= radius_m]
    if len(points) < _MIN_PLANE_POINTS:
        return None
    centred = points - points.mean(axis=0)
    _, singular, vt = np.linalg.svd(centred, full_matrices=False)
    if singular[1] < 1e-9:  # collinear points: no plane
        return None
    n_C = vt[-1]
    if np.dot(n_C, -p_C) < 0:
        n_C = -n_C
    return n_C / np.linalg.norm(n_C)


def select_candidates(prob_64: np.ndarray, *, crop: Crop, depth: np.ndarray, K: np.ndarray,
                      X_WC: RigidTransform | np.ndarray, cup_radius_m: float, k: int = 5,
                      nms_radius_m: float = 0.03,
                      workspace: tuple[np.ndarray, np.ndarray] | None = None,
                      gaussian: bool = True, min_score: float = 0.0,
                      seal_check: SealCheck | None = None,
                      keep_C: Callable[[np.ndarray], np.ndarray] | None = None,
                      max_tilt_deg: float | None = None,
                      ) -> list[SuctionCandidate]:
    """Up to k suction candidates in the world frame, best first.

    Pixels are visited in order of (eq. 3 smoothed) probability, which is also
    the candidate's score. A pixel is skipped if there is no valid depth in a
    small window around it (the window's median depth is used otherwise), if
    its point is outside ``workspace`` = (min_W, max_W), or if it lies within
    ``nms_radius_m`` of a better candidate. The normal comes from a plane fit
    over the points within ``cup_radius_m``; it falls back to the direction
    toward the camera when there are too few points. With ``seal_check``, a
    pixel whose cup footprint fails it (see :mod:`perception.seal_check`) is
    skipped too, and so are the pixels near it that score lower. ``keep_C`` maps
    the (N, 3) camera-frame points to a boolean mask of those that may be offered.
    With ``max_tilt_deg``, a pixel whose normal leans further than that from the world's
    z (a wall, the side of a box) is skipped.
    """
    prob = np.asarray(prob_64, dtype=np.float32).squeeze()
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim == 3:
        depth = depth[:, :, 0]
    K = np.asarray(K, dtype=float)
    X_WC = as_matrix(X_WC)
    size = prob.shape[0]
    scores = gaussian_smooth(prob) if gaussian else np.nan_to_num(prob)
    order = np.argsort(-scores.ravel(), kind="stable")
    order = order[scores.ravel()[order] >= min_score]
    if order.size == 0:
        return []
    rows, cols = np.unravel_index(order, scores.shape)
    u, v = crop.grid_to_image(rows, cols, size=size)
    half = max(1, int(round(crop.pixel_scale(size=size) / 2)))
    z = window_median_depth(depth, u, v, half)
    has_depth = np.isfinite(z)
    order, u, v, z = order[has_depth], u[has_depth], v[has_depth], z[has_depth]
    p_C = _ray_points(u, v, z, K)
    p_W = p_C @ X_WC[:3, :3].T + X_WC[:3, 3]
    if workspace is not None:
        lo = np.asarray(workspace[0], dtype=float).reshape(3)
        hi = np.asarray(workspace[1], dtype=float).reshape(3)
        inside = np.all((p_W >= lo) & (p_W <= hi), axis=1)
        order, u, v, p_C, p_W = order[inside], u[inside], v[inside], p_C[inside], p_W[inside]
    if keep_C is not None:
        keep = np.asarray(keep_C(p_C), dtype=bool)
        order, u, v, p_C, p_W = order[keep], u[keep], v[keep], p_C[keep], p_W[keep]
    flat_scores = scores.ravel()
    min_up = None if max_tilt_deg is None else float(np.cos(np.radians(max_tilt_deg)))
    chosen: list[SuctionCandidate] = []
    # Pixels still open: not within nms_radius_m of a chosen candidate, nor just beside a
    # footprint that failed the seal check (they would fail alike).
    still_open = np.ones(len(order), dtype=bool)
    checks = 0
    for i in range(len(order)):
        if len(chosen) >= k or checks >= _MAX_SEAL_CHECKS:
            break
        if not still_open[i]:
            continue
        near = points_near(depth, K=K, u=int(u[i]), v=int(v[i]), p_C=p_C[i],
                           radius_m=cup_radius_m)
        n_C = plane_normal(near, p_C=p_C[i], radius_m=cup_radius_m)
        if n_C is None:
            n_C = -p_C[i] / np.linalg.norm(p_C[i])
        if min_up is not None or seal_check is not None:
            # A footprint too steep or that cannot seal is rejected alike: it counts toward
            # the frame's budget, and the lower pixels just beside it are skipped.
            checks += 1
            steep = min_up is not None and (X_WC[:3, :3] @ n_C)[2] < min_up
            if steep or (seal_check is not None and not footprint_seals(
                    depth, K=K, p_C=p_C[i], n_C=n_C, radius_m=cup_radius_m,
                    check=seal_check, near_C=near)):
                still_open &= (np.linalg.norm(p_W - p_W[i], axis=1)
                               >= _REJECT_RADIUS * cup_radius_m)
                continue
        chosen.append(SuctionCandidate(p_W=p_W[i], n_W=X_WC[:3, :3] @ n_C,
                                       score=float(flat_scores[order[i]]),
                                       pixel=(int(u[i]), int(v[i]))))
        still_open &= np.linalg.norm(p_W - p_W[i], axis=1) >= nms_radius_m
    return chosen


def overlay_probability(rgb: np.ndarray, prob_64: np.ndarray, *, crop: Crop,
                        alpha: float = 0.5,
                        candidates: list[SuctionCandidate] | None = None) -> np.ndarray:
    """An RGBA uint8 copy of the colour image with the map (jet) blended into the crop.

    Candidates with a pixel are drawn as white rings, the best one larger.
    """
    return overlay_maps(rgb, [(prob_64, crop)], alpha=alpha, candidates=candidates)


def overlay_maps(rgb: np.ndarray, maps: list[tuple[np.ndarray, Crop]], *, alpha: float = 0.5,
                 candidates: list[SuctionCandidate] | None = None) -> np.ndarray:
    """:func:`overlay_probability` for several maps, each over its own crop (the tiles of a
    large workspace): where crops overlap, the larger probability is shown."""
    rgb = np.asarray(rgb)
    h, w = rgb.shape[:2]
    out = np.empty((h, w, 4), dtype=np.uint8)
    out[:, :, :3] = rgb[:, :, :3]
    out[:, :, 3] = 255
    heat = np.zeros((h, w), np.float32)
    covered = np.zeros((h, w), bool)
    for prob_64, crop in maps:
        prob = np.clip(np.nan_to_num(np.asarray(prob_64, dtype=np.float32).squeeze()), 0, 1)
        tile = cv2.resize(prob, (crop.width, crop.height), interpolation=cv2.INTER_LINEAR)
        region = heat[crop.v0:crop.v1, crop.u0:crop.u1]
        np.maximum(region, tile, out=region)
        covered[crop.v0:crop.v1, crop.u0:crop.u1] = True
    colour = cv2.applyColorMap((heat * 255).astype(np.uint8), cv2.COLORMAP_JET)[:, :, ::-1]
    blended = ((1 - alpha) * out[:, :, :3] + alpha * colour).astype(np.uint8)
    out[:, :, :3][covered] = blended[covered]
    rgb_view = np.ascontiguousarray(out[:, :, :3])
    for i, candidate in enumerate(candidates or []):
        if candidate.pixel is not None:
            cv2.circle(rgb_view, tuple(int(p) for p in candidate.pixel), 8 if i == 0 else 5,
                       (255, 255, 255), 2)
    out[:, :, :3] = rgb_view
    return out
