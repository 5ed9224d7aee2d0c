"""Suction points on a real RGB-D capture: the U-net on colour, depth and intrinsics alone.

    python -m perception.predict --color C.png --depth D.png --depth-scale S \
        --intrinsics K.txt [--pose X_WC.txt] [--workspace X0 Y0 Z0 X1 Y1 Z1] \
        [--empty-depth E.png] --out DIR

The intrinsics and pose may be text, JSON or YAML in the forms cameras and
datasets write them (:mod:`perception.capture_files`).

Writes ``DIR/overlay.png`` (the probability map over the colour image, the top
candidates ringed, the best crossed) and ``DIR/candidates.json`` (per
candidate: pixel, point in the camera and world frames, normal, score). From
Python, :func:`predict` does the same on arrays, for a user's own camera loop.

The world frame: ``--pose`` gives the camera's pose X_WC (z forward, x right,
y down, as Drake's camera frame). Without it, the support plane (the tote floor
or the table) is fitted by RANSAC and becomes the world: z along its normal,
toward the camera, origin under the image centre. The workspace box is what
the network looks at; without ``--workspace`` it is the box of the points from
just above the support plane to 30 cm over it, in the frame L of the support
plane: with a pose whose world z is up to 15 degrees off the fitted plane's
normal (a tote standing askew, or a pose a little off), L is the world turned,
about its origin, by the least rotation that levels the plane, so the network
sees heights above the floor as it did in training (every simulated floor is
level). Candidates are always reported in the world frame. ``--workspace``
(world frame) keeps L = W.

``--empty-depth``: the depth of the empty container from the same camera pose.
Candidates are then offered only where most of the cup's footprint stands off
it (:mod:`perception.background`), never on the tote's floor, walls or rim.
"""

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from perception.background import DEFAULT_TOLERANCE_M, MIN_MATCHING_SHARE, EmptyCapture
from perception.candidates import SuctionCandidate
from perception.capture_files import read_depth, read_intrinsics, read_pose
from perception.encoding import (
    Crop,
    backproject,
    points_encoding,
    valid_depth,
)
from perception.errors import PerceptionError, cli_entry
from perception.inference import prepare_for_inference
from perception.postprocess import overlay_maps
from perception.seal_check import SealCheck
from perception.shipped import DEFAULT_MODE, shipped_weights_path
from perception.tiling import (
    MAX_MM_PER_PIXEL,
    input_scale_mm,
    plan_tiles,
    tile_candidates,
    tile_maps,
)
from perception.unet import load_weights

# Points this far above the support plane (m) count as objects or walls, not the plane.
ABOVE_PLANE_M = (0.005, 0.30)
FLOOR_MARGIN_M = 0.002
PLANE_INLIER_M = 0.006  # a point this close to the support plane lies on it
# The floor in the image: inlier pixels closer than this (m, at the floor's depth) are one
# piece, and a piece of at least this share of the largest one's pixels is floor too.
FLOOR_GAP_M = 0.02
FLOOR_PIECE_SHARE = 0.2
# Candidates lower than this above the support plane are on the plane itself (the tote
# floor or the table), not on an object, and are not offered.
MIN_OBJECT_HEIGHT_M = 0.005
# A support plane at most this far (degrees) off the world's z is levelled (see the doc).
LEVEL_MAX_TILT_DEG = 15.0
# Median depths (m) of a camera over a bin or a table; outside, --depth-scale is doubted.
PLAUSIBLE_DEPTH_M = (0.15, 3.0)
# The steepest surface offered, off the support plane's normal: the station planner's
# max_tilt_deg (a cup coming in steeper than this, or from the side, is seldom reachable).
DEFAULT_MAX_TILT_DEG = 50.0
# A 20 mm bellows cup's: it follows a curve down to its own radius.
DEFAULT_SEAL_CHECK = SealCheck(min_radius_m=0.01)


@dataclass
class Prediction:
    """One capture's probability map, crop, candidates (best first, world frame) and
    frames: the camera's X_WC, and X_WL of the frame L the network saw the workspace box
    in (the identity unless the support plane was levelled, see the module doc). A large
    workspace is seen in tiles (:mod:`perception.tiling`): ``maps`` holds each tile's map
    and crop, and ``prob`` and ``crop`` are the first tile's."""

    prob: np.ndarray  # (64, 64) in 0..1
    crop: Crop
    candidates: list[SuctionCandidate]
    X_WC: np.ndarray  # (4, 4)
    workspace_L: tuple[np.ndarray, np.ndarray]
    X_WL: np.ndarray = field(default_factory=lambda: np.eye(4))
    notes: list[str] = field(default_factory=list)  # how the frame and box were found
    # (H, W) bool: pixels matching the empty capture (None without one).
    background: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)
    maps: list[tuple[np.ndarray, Crop]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.maps:
            self.maps = [(self.prob, self.crop)]

    def as_json(self) -> dict:
        """The candidates as plain data: pixel, p_C, p_W, n_W, score."""
        X_CW = np.linalg.inv(self.X_WC)
        rows = []
        for c in self.candidates:
            p_C = X_CW[:3, :3] @ c.p_W + X_CW[:3, 3]
            rows.append({"pixel_uv": list(c.pixel) if c.pixel else None,
                         "p_C": [round(float(x), 5) for x in p_C],
                         "p_W": [round(float(x), 5) for x in c.p_W],
                         "n_W": [round(float(x), 5) for x in c.n_W],
                         "score": round(float(c.score), 5)})
        return {"X_WC": np.round(self.X_WC, 6).tolist(),
                "X_WL": np.round(self.X_WL, 6).tolist(),
                "workspace_min_L": np.round(self.workspace_L[0], 5).tolist(),
                "workspace_max_L": np.round(self.workspace_L[1], 5).tolist(),
                "notes": self.notes, "candidates": rows}


def fit_support_plane(points_C: np.ndarray, *, seed: int = 0, iterations: int = 300,
                      threshold_m: float = 0.006) -> tuple[np.ndarray, float]:
    """RANSAC plane (n_C, d) with n_C . p + d = 0 over camera-frame points (N, 3), the
    normal toward the camera; refined by least squares on its inliers."""
    if len(points_C) < 3:
        raise PerceptionError("too few depth points to fit a support plane")
    rng = np.random.default_rng(seed)
    best, best_count = None, -1
    for _ in range(iterations):
        a, b, c = points_C[rng.choice(len(points_C), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        count = int(np.sum(np.abs((points_C - a) @ n) < threshold_m))
        if count > best_count:
            best, best_count = (n, a), count
    if best is None:
        raise PerceptionError("no support plane found in the depth image")
    n, a = best
    inliers = points_C[np.abs((points_C - a) @ n) < threshold_m]
    centre = inliers.mean(axis=0)
    n = np.linalg.svd(inliers - centre, full_matrices=False)[2][2]
    if n @ -centre < 0:  # Toward the camera (at the origin of C).
        n = -n
    return n, float(-n @ centre)


def frame_from_plane(n_C: np.ndarray, d: float) -> np.ndarray:
    """X_WC of a world whose z is the plane normal and whose origin is the plane point on
    the optical axis (or the nearest to the camera if the axis misses it)."""
    z_W_in_C = n_C / np.linalg.norm(n_C)
    axis = np.array([0.0, 0.0, 1.0])
    t = -d / (z_W_in_C @ axis) if abs(z_W_in_C @ axis) > 1e-6 else 0.0
    origin_C = axis * t if t > 0 else -d * z_W_in_C
    x = np.cross([0.0, 1.0, 0.0], z_W_in_C)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross([1.0, 0.0, 0.0], z_W_in_C)
    x /= np.linalg.norm(x)
    R_CW = np.column_stack([x, np.cross(z_W_in_C, x), z_W_in_C])
    X_CW = np.eye(4)
    X_CW[:3, :3], X_CW[:3, 3] = R_CW, origin_C
    return np.linalg.inv(X_CW)


def levelling_frame(n_W: np.ndarray) -> np.ndarray:
    """X_WL: the world turned about its origin by the least rotation that takes its z to
    the unit plane normal ``n_W`` (so the plane is level in L, and L keeps W's heading)."""
    n = np.asarray(n_W, dtype=float) / np.linalg.norm(n_W)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, n)
    sin, cos = float(np.linalg.norm(axis)), float(z @ n)
    X_WL = np.eye(4)
    if sin < 1e-12:
        return X_WL
    k = axis / sin
    k_hat = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    X_WL[:3, :3] = np.eye(3) + sin * k_hat + (1.0 - cos) * k_hat @ k_hat  # Rodrigues
    return X_WL


def workspace_from_points(points_W: np.ndarray, *, floor_z: float,
                          floor_points_W: np.ndarray | None = None) -> tuple[np.ndarray,
                                                                             np.ndarray]:
    """The box over the support plane (at z = floor_z) that holds the points standing on it.

    Its x, y extent is the plane's own (``floor_points_W``, the plane's inliers: a tote
    floor or a table top), not that of everything higher than the plane, which in a real
    cell takes in shelves, walls and the robot beside the tote; without the inliers, the
    points above the plane set it."""
    height = points_W[:, 2] - floor_z
    above = points_W[(height > ABOVE_PLANE_M[0]) & (height < ABOVE_PLANE_M[1])]
    if floor_points_W is not None and len(floor_points_W) >= 50:
        lo_xy = np.percentile(floor_points_W[:, :2], 2, axis=0)
        hi_xy = np.percentile(floor_points_W[:, :2], 98, axis=0)
        inside = np.all((above[:, :2] >= lo_xy) & (above[:, :2] <= hi_xy), axis=1)
        above = above[inside]
    else:
        lo_xy = hi_xy = None
    if len(above) < 50:
        raise PerceptionError("nothing stands above the support plane: give --workspace")
    lo = np.percentile(above, 1, axis=0)
    hi = np.percentile(above, 99, axis=0)
    if lo_xy is not None:
        lo[:2], hi[:2] = lo_xy, hi_xy
    # The floor of the box is the plane itself (a hair below, for depth noise), as the
    # simulated tote's workspace starts at its inner floor: the metric encoding's heights
    # then mean the same in both.
    lo[2] = floor_z - FLOOR_MARGIN_M
    hi[2] = max(hi[2], floor_z + 0.05) + 0.02
    return lo, hi


@dataclass
class EncodingFrame:
    """Where a capture is encoded: the camera's X_WC (the given pose, or the support
    plane's frame), X_WL of the frame L the network sees, the support plane (n_C, d) and
    the workspace box in L (the user's, in W = L, or the one over the plane)."""

    X_WC: np.ndarray
    X_WL: np.ndarray
    plane_C: tuple[np.ndarray, float]
    workspace_L: tuple[np.ndarray, np.ndarray]
    notes: list[str]

    @property
    def X_LC(self) -> np.ndarray:
        return np.linalg.inv(self.X_WL) @ self.X_WC


def floor_mask(image_points_C: np.ndarray, K: np.ndarray,
               plane_C: tuple[np.ndarray, float]) -> np.ndarray:
    """The support plane's floor in the image (bool, H x W), from the back-projected
    depth (:func:`~perception.encoding.backproject`, NaN where none): its inlier pixels,
    in the connected pieces (gaps under ``FLOOR_GAP_M`` closed) of at least
    ``FLOOR_PIECE_SHARE`` of the largest piece. A patch elsewhere in the view that happens
    to lie in the plane (a shelf, the next tote's floor) is not joined to the floor and is
    left out; without this, how many such pixels pass the inlier test, and so the
    workspace, changed with the image's resolution."""
    n_C, d = plane_C
    with np.errstate(invalid="ignore"):
        on = np.abs(image_points_C @ n_C + d) < PLANE_INLIER_M  # NaN (no depth): False
    if not on.any():
        return on
    depth_m = float(np.median(image_points_C[on][:, 2]))
    gap_px = max(1, round(FLOOR_GAP_M * float(K[0, 0]) / depth_m))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (gap_px | 1, gap_px | 1))
    joined = cv2.morphologyEx(on.astype(np.uint8), cv2.MORPH_CLOSE, disc)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(joined, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    pieces = 1 + np.flatnonzero(areas >= FLOOR_PIECE_SHARE * areas.max())
    return on & np.isin(labels, pieces)


def encoding_frame(points_C: np.ndarray, *, X_WC: np.ndarray | None = None,
                   workspace_W: tuple[np.ndarray, np.ndarray] | None = None,
                   image_points_C: np.ndarray | None = None, K: np.ndarray | None = None
                   ) -> EncodingFrame:
    """Fits the support plane to camera-frame points and picks the encoding frame L and,
    without ``workspace_W``, the box in it (see the module doc). With the back-projected
    depth image (H x W x 3) and K, the box's extent is the floor's connected pieces
    (:func:`floor_mask`); without them, every point near the plane."""
    n_C, d = fit_support_plane(points_C)
    X_WL, notes = np.eye(4), []
    if X_WC is None:
        X_WC = frame_from_plane(n_C, d)
        notes.append("world frame: the RANSAC support plane (z up from it)")
    else:
        X_WC = np.asarray(X_WC, dtype=float)
        n_W = X_WC[:3, :3] @ n_C
        tilt_deg = float(np.degrees(np.arccos(np.clip(n_W[2], -1.0, 1.0))))
        notes.append(f"support plane normal in the world {np.round(n_W, 3).tolist()} "
                     f"({tilt_deg:.1f} deg off z)")
        if workspace_W is None and tilt_deg <= LEVEL_MAX_TILT_DEG:
            X_WL = levelling_frame(n_W)
            if tilt_deg > 0.1:
                notes.append("encoded in the frame that levels the support plane")
    workspace_L = workspace_W  # The user's box: L is W.
    if workspace_W is None:
        X_LC = np.linalg.inv(X_WL) @ X_WC
        points_L = points_C @ X_LC[:3, :3].T + X_LC[:3, 3]
        floor_C = np.zeros((0, 3))
        if image_points_C is not None and K is not None:
            floor_C = image_points_C[floor_mask(image_points_C, K, (n_C, d))]
            floor_C = floor_C[::max(1, len(floor_C) // 20000)]
        if not len(floor_C):
            floor_C = points_C[np.abs(points_C @ n_C + d) < PLANE_INLIER_M]
        floor_L = floor_C @ X_LC[:3, :3].T + X_LC[:3, 3]
        floor_z = float(np.median(floor_L[:, 2]))
        workspace_L = workspace_from_points(points_L, floor_z=floor_z, floor_points_W=floor_L)
        notes.append("workspace: over the support plane's extent, up to the points on it")
    return EncodingFrame(X_WC=X_WC, X_WL=X_WL, plane_C=(n_C, d), workspace_L=workspace_L,
                         notes=notes)


def predict(rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, *,
            X_WC: np.ndarray | None = None,
            workspace_W: tuple[np.ndarray, np.ndarray] | None = None,
            weights: str | Path | None = None, mode: str = DEFAULT_MODE, top_k: int = 5,
            cup_radius_m: float = 0.01, nms_radius_m: float = 0.03,
            precision: str = "auto",
            seal_check: SealCheck | None = DEFAULT_SEAL_CHECK,
            empty_depth_m: np.ndarray | None = None,
            empty_tolerance_m: float = DEFAULT_TOLERANCE_M,
            max_tilt_deg: float | None = DEFAULT_MAX_TILT_DEG,
            max_mm_per_pixel: float | None = MAX_MM_PER_PIXEL) -> Prediction:
    """Runs the U-net on one capture (colour uint8 (H, W, 3), depth in metres with 0 for
    none, 3x3 K) and returns its candidates in the world frame (see the module doc).
    ``seal_check`` skips candidates whose cup footprint the depth shows cannot seal
    (None: offer the map's best pixels as they are). ``empty_depth_m``: the depth (m) of
    the empty container from the same camera; candidates are then offered only where most
    of the cup's footprint differs from it by more than ``empty_tolerance_m``
    (:mod:`perception.background`). ``max_tilt_deg``: candidates whose normal leans further
    from up (a wall, a box's side) are not offered (None: any); up is the z of the frame
    L, the levelled support plane's normal (or the world's z where L is W).
    ``max_mm_per_pixel``: a workspace whose crop would be coarser than this is seen in
    tiles (None: always one crop)."""
    rgb, depth, K = _check_inputs(rgb, depth_m, K)
    background, warnings = None, []
    if empty_depth_m is not None:
        background = _compare_with_empty(depth, empty_depth_m, K=K, cup_radius_m=cup_radius_m,
                                         tolerance_m=empty_tolerance_m)
        share = background.matching_share
        if share < MIN_MATCHING_SHARE:
            warnings.append(f"only {share:.0%} of the pixels match the empty capture within "
                            f"{empty_tolerance_m * 1000:g} mm: was it taken from this camera "
                            "pose, at this depth scale?")
    valid = valid_depth(depth)
    v, u = np.nonzero(valid)
    step = max(1, len(v) // 20000)
    image_points_C = backproject(depth, K=K)
    points_C = image_points_C[v[::step], u[::step]]
    frame = encoding_frame(points_C, X_WC=X_WC, workspace_W=workspace_W,
                           image_points_C=image_points_C, K=K)
    X_WC, X_WL, X_LC = frame.X_WC, frame.X_WL, frame.X_LC
    n_C, d = frame.plane_C
    notes = list(frame.notes)
    lo, hi = (np.asarray(w, dtype=float).reshape(3) for w in frame.workspace_L)
    if not np.all(hi > lo):
        raise PerceptionError(f"expected workspace min < max, got {lo.tolist()} "
                              f"{hi.tolist()}", key="--workspace")
    model, mode, meta = load_weights(weights or shipped_weights_path(mode), mode=None)
    fast = prepare_for_inference(model, precision)
    notes.append(f"precision: {fast.precision}")
    tiles = plan_tiles((lo, hi), depth=depth, K=K, X_BC=X_LC, image_width=rgb.shape[1],
                       image_height=rgb.shape[0], max_mm_per_pixel=max_mm_per_pixel)
    if not tiles:
        raise PerceptionError(f"the workspace box {lo.tolist()} {hi.tolist()} does not "
                              "project into the image", key="--workspace")
    if len(tiles) > 1:
        coarsest = max(input_scale_mm(t.crop, depth=depth, K=K) for t in tiles)
        notes.append(f"workspace seen in {len(tiles)} tiles (the coarsest {coarsest:.1f} mm "
                     "per input pixel)")
    maps = tile_maps(fast, tiles, rgb=rgb, depth=depth, K=K, X_BC=X_LC, mode=mode,
                     points=points_encoding(meta))

    def keep_C(p_C: np.ndarray) -> np.ndarray:
        keep = p_C @ n_C + d >= MIN_OBJECT_HEIGHT_M
        if background is not None:
            keep &= background.offerable_C(p_C)
        return keep

    if background is not None:
        notes.append(f"empty capture: {background.matching_share:.0%} of the pixels match it "
                     f"within {empty_tolerance_m * 1000:g} mm; candidates only where most of "
                     "the cup's footprint is not the empty container")
    candidates_L = tile_candidates(maps, tiles, depth=depth, K=K, X_BC=X_LC, k=top_k,
                                   nms_radius_m=nms_radius_m, cup_radius_m=cup_radius_m,
                                   seal_check=seal_check, keep_C=keep_C,
                                   max_tilt_deg=max_tilt_deg)
    R_WL, p_WL = X_WL[:3, :3], X_WL[:3, 3]
    candidates = [SuctionCandidate(p_W=R_WL @ c.p_W + p_WL, n_W=R_WL @ c.n_W, score=c.score,
                                   pixel=c.pixel) for c in candidates_L]
    return Prediction(prob=maps[0], crop=tiles[0].crop, candidates=candidates, X_WC=X_WC,
                      workspace_L=(lo, hi), X_WL=X_WL, notes=notes,
                      maps=[(m, t.crop) for m, t in zip(maps, tiles, strict=True)],
                      background=None if background is None else background.matches,
                      warnings=warnings)


def _compare_with_empty(depth: np.ndarray, empty_depth_m, *, K: np.ndarray,
                        cup_radius_m: float, tolerance_m: float):
    try:
        empty = EmptyCapture(empty_depth_m, tolerance_m=tolerance_m)
        return empty.compare(depth, K=K, cup_radius_m=cup_radius_m)
    except ValueError as error:
        key = "--empty-tolerance" if "tolerance" in str(error) else "--empty-depth"
        raise PerceptionError(str(error), key=key) from None


def overlay_image(rgb: np.ndarray, prediction: Prediction) -> np.ndarray:
    """RGB uint8: the map over the image, candidates ringed, the best one crossed; with an
    empty capture, what matches it darkened."""
    rgb = np.array(rgb[:, :, :3], dtype=np.uint8)
    if prediction.background is not None:
        rgb[prediction.background] = (rgb[prediction.background] * 0.55).astype(np.uint8)
    image = overlay_maps(rgb, prediction.maps,
                         candidates=prediction.candidates)[:, :, :3].copy()
    for i, candidate in enumerate(prediction.candidates):
        if candidate.pixel is None:
            continue
        u, v = (int(p) for p in candidate.pixel)
        cv2.putText(image, str(i + 1), (u + 9, v - 9), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (255, 255, 255), 2)
        if i == 0:
            cv2.drawMarker(image, (u, v), (255, 40, 40), cv2.MARKER_CROSS, 22, 3)
    return image


def depth_scale_warning(raw: np.ndarray, scale: float) -> str | None:
    """A line when ``raw * scale`` puts the scene implausibly near or far for a camera over
    a bin or a table (median depth outside ``PLAUSIBLE_DEPTH_M``): most often a wrong
    --depth-scale. None when plausible, or when no pixel has depth."""
    valid = valid_depth(raw)
    if not valid.any():
        return None
    median = float(np.median(raw[valid])) * scale
    low, high = PLAUSIBLE_DEPTH_M
    if low <= median <= high:
        return None
    return (f"the median depth is {median:.3g} m with a scale of {scale:g} (expected "
            f"{low:g}-{high:g} m; 0.001 reads millimetres, 0.0001 tenths of a millimetre)")


def _check_inputs(rgb, depth_m, K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rgb = np.asarray(rgb)
    depth = np.asarray(depth_m, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[2] not in (3, 4):
        raise PerceptionError(f"expected a colour image (H, W, 3), got shape {rgb.shape}",
                              key="--color")
    if depth.ndim != 2:
        raise PerceptionError(f"expected a one-channel depth image, got shape {depth.shape}",
                              key="--depth")
    if depth.shape != rgb.shape[:2]:
        raise PerceptionError(f"expected colour and depth of one size, got {rgb.shape[:2]} "
                              f"and {depth.shape}", key="--depth")
    if not valid_depth(depth).any():
        raise PerceptionError("the depth image has no valid pixel (all zero)", key="--depth")
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or abs(np.linalg.det(K)) < 1e-9:
        raise PerceptionError(f"expected an invertible 3x3 intrinsic matrix, got {K.tolist()}",
                              key="--intrinsics")
    return rgb[:, :, :3].astype(np.uint8), depth, K


def _read_image(path: str, key: str, *, flags: int) -> np.ndarray:
    if not Path(path).is_file():
        raise PerceptionError("file not found", path=path, key=key)
    image = cv2.imread(path, flags)
    if image is None:
        raise PerceptionError("not an image OpenCV can read", path=path, key=key)
    return image


def _is_grey(bgr: np.ndarray) -> bool:
    """Whether the three channels of a colour image are equal everywhere."""
    return bool(np.array_equal(bgr[..., 0], bgr[..., 1])
                and np.array_equal(bgr[..., 1], bgr[..., 2]))


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m perception.predict",
                                     description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--color", required=True, help="colour image (PNG/JPEG)")
    parser.add_argument("--depth", required=True, help="depth image (16-bit PNG, float TIFF "
                        "or .npy), registered to the colour image; 0 = no depth")
    parser.add_argument("--depth-scale", type=float, required=True,
                        help="metres per depth unit (0.001 for millimetres, 0.0001 for the "
                        "ARC captures)")
    parser.add_argument("--intrinsics", required=True, help="K as text, JSON or YAML: the 3x3 "
                        "matrix, 9 values, fx fy cx cy, or a camera_info-like mapping")
    parser.add_argument("--pose", help="4x4 X_WC as text, JSON or YAML; default: the support "
                        "plane's frame")
    parser.add_argument("--workspace", type=float, nargs=6,
                        metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                        help="workspace box in the world frame (m); default: the points "
                        "above the support plane")
    parser.add_argument("--empty-depth", help="depth image of the empty container from the "
                        "same camera pose (same format and --depth-scale): candidates only "
                        "where the scene differs from it")
    parser.add_argument("--empty-tolerance", type=float, default=DEFAULT_TOLERANCE_M,
                        help="depth difference (m) within which a pixel matches the empty "
                        "container")
    parser.add_argument("--max-tilt", type=float, default=DEFAULT_MAX_TILT_DEG,
                        help="steepest surface offered, in degrees off the support plane's "
                        "normal (90: any)")
    parser.add_argument("--no-tiling", action="store_true",
                        help="one crop of the workspace, however large (default: a workspace "
                        f"coarser than {MAX_MM_PER_PIXEL:g} mm per input pixel is seen in "
                        "tiles)")
    parser.add_argument("--weights", help="U-net weights; default: the shipped "
                        "RGB-Points ensemble")
    parser.add_argument("--top-k", type=int, default=5, help="candidates to report")
    parser.add_argument("--cup-diameter", type=float, default=0.02, help="suction cup (m)")
    parser.add_argument("--seal-tolerance", type=float, default=DEFAULT_SEAL_CHECK.tolerance_m,
                        help="largest distance (m) of the surface under the cup from its "
                        "tangent plane for a candidate to be offered (raise it for a noisy "
                        "depth camera)")
    parser.add_argument("--min-curvature-radius", type=float, default=None,
                        help="smallest radius (m) of a curved surface the cup can seal on "
                        "(default: the cup's radius, a soft bellows lip)")
    parser.add_argument("--max-lip-gap", type=float, default=0.0,
                        help="largest gap (m) the lip closes over a curved surface, as a "
                        "plane through 8 lip points and the centre meets it (a ball sags "
                        "under the lip both ways: 2 mm is a 23.4 mm ball for a 20 mm cup); "
                        "0: no such test")
    parser.add_argument("--no-seal-check", action="store_true",
                        help="offer the map's best pixels without checking their footprint")
    parser.add_argument("--precision", default="auto", choices=("auto", "float32", "bfloat16"),
                        help="inference precision")
    parser.add_argument("--out", required=True, help="output directory")
    args = parser.parse_args(argv)
    if not (np.isfinite(args.depth_scale) and args.depth_scale > 0):
        raise PerceptionError(f"expected a positive scale, got {args.depth_scale}",
                              key="--depth-scale")
    if not (np.isfinite(args.cup_diameter) and args.cup_diameter > 0):
        raise PerceptionError(f"expected a positive diameter (m), got {args.cup_diameter}",
                              key="--cup-diameter")
    if not (np.isfinite(args.seal_tolerance) and args.seal_tolerance > 0):
        raise PerceptionError(f"expected a positive distance (m), got {args.seal_tolerance}",
                              key="--seal-tolerance")
    if args.min_curvature_radius is not None and not args.min_curvature_radius > 0:
        raise PerceptionError(f"expected a positive radius (m), got "
                              f"{args.min_curvature_radius}", key="--min-curvature-radius")
    if not (np.isfinite(args.max_lip_gap) and args.max_lip_gap >= 0):
        raise PerceptionError(f"expected a distance >= 0 (m), got {args.max_lip_gap}",
                              key="--max-lip-gap")
    if not (np.isfinite(args.empty_tolerance) and args.empty_tolerance > 0):
        raise PerceptionError(f"expected a positive distance (m), got "
                              f"{args.empty_tolerance}", key="--empty-tolerance")
    if not 0 < args.max_tilt <= 90:
        raise PerceptionError(f"expected degrees in (0, 90], got {args.max_tilt}",
                              key="--max-tilt")
    if not 1 <= args.top_k <= 100:
        raise PerceptionError(f"expected 1..100, got {args.top_k}", key="--top-k")
    bgr = _read_image(args.color, "--color", flags=cv2.IMREAD_COLOR)
    raw = read_depth(args.depth)
    K = read_intrinsics(args.intrinsics)
    X_WC = read_pose(args.pose) if args.pose else None
    empty_raw = None
    if args.empty_depth:
        empty_raw = read_depth(args.empty_depth, key="--empty-depth")
        if empty_raw.shape != raw.shape:
            raise PerceptionError(f"expected the size of --depth, {raw.shape}, got "
                                  f"{empty_raw.shape}", path=args.empty_depth,
                                  key="--empty-depth")
        if not valid_depth(empty_raw).any():
            raise PerceptionError("the empty capture's depth has no valid pixel (all zero)",
                                  path=args.empty_depth, key="--empty-depth")
    # Warned once every file has been read, so a bad file is one line alone.
    if (warning := depth_scale_warning(raw, args.depth_scale)) is not None:
        print(f"warning: {args.depth}: --depth-scale: {warning}", file=sys.stderr, flush=True)
    if _is_grey(bgr):
        print(f"warning: {args.color}: --color: the image is grey (its three channels are "
              "equal): was the camera's colour stream saved as mono? The network saw grey "
              "in a tenth of its training images only", file=sys.stderr, flush=True)
    workspace = None
    if args.workspace:
        workspace = (np.array(args.workspace[:3]), np.array(args.workspace[3:]))
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    prediction = predict(rgb, raw * args.depth_scale, K, X_WC=X_WC,
                         workspace_W=workspace, weights=args.weights, top_k=args.top_k,
                         cup_radius_m=args.cup_diameter / 2, precision=args.precision,
                         seal_check=(None if args.no_seal_check
                                     else SealCheck(tolerance_m=args.seal_tolerance,
                                                    min_radius_m=args.min_curvature_radius
                                                    or args.cup_diameter / 2,
                                                    max_lip_gap_m=args.max_lip_gap)),
                         empty_depth_m=None if empty_raw is None
                         else empty_raw * args.depth_scale,
                         empty_tolerance_m=args.empty_tolerance,
                         max_tilt_deg=None if args.max_tilt >= 90 else args.max_tilt,
                         max_mm_per_pixel=None if args.no_tiling else MAX_MM_PER_PIXEL)
    for warning in prediction.warnings:
        print(f"warning: {args.empty_depth}: --empty-depth: {warning}", file=sys.stderr,
              flush=True)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise PerceptionError("expected a directory", path=str(out), key="--out")
    out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / "overlay.png"),
                cv2.cvtColor(overlay_image(rgb, prediction), cv2.COLOR_RGB2BGR))
    (out / "candidates.json").write_text(json.dumps(prediction.as_json(), indent=1) + "\n")
    print(f"wrote {out}/overlay.png and candidates.json ({len(prediction.candidates)} "
          f"candidates; {'; '.join(prediction.notes)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
