"""Network inputs from an RGB-D frame: RGB, RGB-D and RGB-Points (Shao & Hu, eq. 1), and
RGB-Points with the surface curvature.

The network sees a 128x128 crop: the pixel bounding box of the projected
workspace box (the tote's inner volume), clipped to the image and resized.
Its 64x64 output maps back to full-image pixels through the `Crop`.

Channels, all float32 in 0..1:

- ``rgb``: R, G, B / 255.
- ``rgbd``: R, G, B, D with D the camera-frame depth z past z_min, the depth of
  the nearest workspace box corner, clipped to 0..1; 0 where there is no depth.
- ``rgbpoints``: R, G, B, X, Y, Z with p_C = z K^-1 [u v 1]^T (eq. 1), then
  p_W = X_WC p_C; points outside the workspace box and pixels without depth
  are 0 (as in the paper).
- ``rgbpoints_curvature`` (ours, not the paper's): ``rgbpoints`` and a seventh
  channel, the surface's principal curvature k of larger magnitude on the 128x128
  points (:mod:`perception.curvature`), as 0.5 + k CURVATURE_SCALE_M clipped to
  0..1 (a ball of 10 mm radius or less is 1, a plane 0.5, a trough under 0.5);
  0 where there is no point.

How depth and points are scaled (``points``; a weights file records which it
was trained with, see :func:`points_encoding`):

- ``"metric"`` (the default): one fixed scale for every box, so an object's
  shape and size read the same in a small tote and a large one, and a real
  camera's workspace is no different from the simulated tote's. D = (z -
  z_min) / SPAN_M; X = 0.5 + (x - x_c) / SPAN_M, Y = 0.5 + (y - y_c) / SPAN_M
  about the box centre (x_c, y_c), and Z = (z - z_floor) / SPAN_M, the height
  above the box floor; all clipped to 0..1.
- ``"box"`` (the first shipped weights): D = (z - z_min) / (z_max - z_min) over
  the box corners' depths, and each point coordinate normalised to 0..1 inside
  the box on its own axis, which stretches shapes with the box.

Nearest resizing (masks, labels, depth validity) uses cv2.INTER_NEAREST_EXACT:
plain INTER_NEAREST samples floor(j * scale), up to a source pixel off the
pixel centres that INTER_LINEAR (and `Crop.grid_to_image`) use, so masks
would not line up with the colour channels; EXACT samples floor((j + 0.5) * scale).

Depth-derived channels are resized with validity weighting (a linear resize
of value * valid divided by a linear resize of valid) so holes do not bleed
into their neighbours, then zeroed where the nearest-resized validity is 0.

This module also reads the dataset (``index.json`` + one ``.npz`` per scene).
"""

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pydrake.math import RigidTransform

from perception.curvature import principal_curvature
from perception.errors import PerceptionError

MODES: dict[str, int] = {"rgb": 3, "rgbd": 4, "rgbpoints": 6, "rgbpoints_curvature": 7}
POINT_ENCODINGS = ("metric", "box")
SPAN_M = 0.5  # the metric encoding's scale: 1.0 in a channel is this many metres
CURVATURE_SCALE_M = 0.005  # the curvature channel: k of 1 / (10 mm) reads 0.5 + 0.5
INPUT_SIZE = 128
OUTPUT_SIZE = 64
SPLITS = ("train", "val", "test")
SCENE_KEYS = ("rgb", "depth", "label", "mask", "K", "X_WC", "workspace_min_W",
              "workspace_max_W")


@dataclass(frozen=True)
class Crop:
    """The full-image pixel box [u0, u1) x [v0, v1) that the network sees.

    u is the column and v the row, as in Drake's intrinsics (pixel centres at
    integer coordinates).
    """

    u0: int
    v0: int
    u1: int
    v1: int
    image_width: int
    image_height: int

    @property
    def width(self) -> int:
        return self.u1 - self.u0

    @property
    def height(self) -> int:
        return self.v1 - self.v0

    def cut(self, image: np.ndarray) -> np.ndarray:
        """The crop's region of a full image (a view)."""
        return image[self.v0:self.v1, self.u0:self.u1]

    def resize(self, image: np.ndarray, size: int, *, nearest: bool = False) -> np.ndarray:
        """Cuts a full image to the crop and resizes it to size x size."""
        interpolation = cv2.INTER_NEAREST_EXACT if nearest else cv2.INTER_LINEAR
        region = np.ascontiguousarray(self.cut(image))
        return cv2.resize(region, (size, size), interpolation=interpolation)

    def grid_to_image(self, rows: np.ndarray | int, cols: np.ndarray | int, *,
                      size: int = OUTPUT_SIZE) -> tuple[np.ndarray, np.ndarray]:
        """Maps size x size grid pixels (row, col) to full-image pixels (u, v), rounded.

        Uses cv2.resize's pixel-centre convention: grid pixel j covers the crop
        interval [j, j + 1) * width / size, so its centre is at
        u0 + (j + 0.5) * width / size - 0.5.
        """
        rows = np.asarray(rows, dtype=float)
        cols = np.asarray(cols, dtype=float)
        u = self.u0 + (cols + 0.5) * self.width / size - 0.5
        v = self.v0 + (rows + 0.5) * self.height / size - 0.5
        u = np.clip(np.rint(u), self.u0, self.u1 - 1).astype(int)
        v = np.clip(np.rint(v), self.v0, self.v1 - 1).astype(int)
        return u, v

    def image_to_grid(self, u: np.ndarray | float, v: np.ndarray | float, *,
                      size: int = OUTPUT_SIZE) -> tuple[np.ndarray, np.ndarray]:
        """Maps full-image pixels (u, v) to (fractional) grid pixels (row, col)."""
        col = (np.asarray(u, dtype=float) - self.u0 + 0.5) * size / self.width - 0.5
        row = (np.asarray(v, dtype=float) - self.v0 + 0.5) * size / self.height - 0.5
        return row, col

    def pixel_scale(self, *, size: int = OUTPUT_SIZE) -> float:
        """Full-image pixels per grid pixel (the larger of the two axes)."""
        return max(self.width, self.height) / size


def as_matrix(X: RigidTransform | np.ndarray) -> np.ndarray:
    """A 4x4 homogeneous matrix from a RigidTransform or an array."""
    if isinstance(X, RigidTransform):
        return X.GetAsMatrix4()
    X = np.asarray(X, dtype=float)
    if X.shape != (4, 4):
        raise ValueError(f"expected a 4x4 pose matrix, got shape {X.shape}")
    return X


def workspace_corners(workspace_min_W: np.ndarray, workspace_max_W: np.ndarray) -> np.ndarray:
    """The 8 corners of the workspace box, shape (8, 3), world frame."""
    lo = np.asarray(workspace_min_W, dtype=float).reshape(3)
    hi = np.asarray(workspace_max_W, dtype=float).reshape(3)
    if not np.all(hi > lo):
        raise ValueError(f"expected workspace_min_W < workspace_max_W, got {lo} and {hi}")
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])])


def _corners_in_camera(X_WC: np.ndarray, workspace_min_W: np.ndarray,
                       workspace_max_W: np.ndarray) -> np.ndarray:
    X_CW = np.linalg.inv(X_WC)
    p_W = workspace_corners(workspace_min_W, workspace_max_W)
    return p_W @ X_CW[:3, :3].T + X_CW[:3, 3]


def compute_crop(*, K: np.ndarray, X_WC: RigidTransform | np.ndarray,
                 workspace_min_W: np.ndarray, workspace_max_W: np.ndarray,
                 image_width: int, image_height: int) -> Crop:
    """The pixel bounding box of the projected workspace corners, clipped to the image.

    If a corner is behind the camera the whole image is used.
    """
    p_C = _corners_in_camera(as_matrix(X_WC), workspace_min_W, workspace_max_W)
    if np.any(p_C[:, 2] <= 1e-6):
        return Crop(0, 0, image_width, image_height, image_width, image_height)
    K = np.asarray(K, dtype=float)
    uvw = p_C @ K.T
    u = uvw[:, 0] / uvw[:, 2]
    v = uvw[:, 1] / uvw[:, 2]
    u0 = int(np.clip(np.floor(u.min()), 0, image_width))
    u1 = int(np.clip(np.ceil(u.max()) + 1, 0, image_width))
    v0 = int(np.clip(np.floor(v.min()), 0, image_height))
    v1 = int(np.clip(np.ceil(v.max()) + 1, 0, image_height))
    if u1 - u0 < 2 or v1 - v0 < 2:
        raise ValueError("the workspace box does not project into the image "
                         f"(crop u {u0}..{u1}, v {v0}..{v1})")
    return Crop(u0, v0, u1, v1, image_width, image_height)


def depth_range(*, X_WC: RigidTransform | np.ndarray, workspace_min_W: np.ndarray,
                workspace_max_W: np.ndarray) -> tuple[float, float]:
    """(z_min, z_max): camera-frame depths of the nearest and farthest workspace corners."""
    z = _corners_in_camera(as_matrix(X_WC), workspace_min_W, workspace_max_W)[:, 2]
    z_min = max(float(z.min()), 1e-3)
    z_max = max(float(z.max()), z_min + 1e-3)
    return z_min, z_max


def valid_depth(depth: np.ndarray) -> np.ndarray:
    """True where a depth image has a return (finite and > 0)."""
    depth = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > 0)


def window_median_depth(depth: np.ndarray, u: np.ndarray, v: np.ndarray,
                        half: int) -> np.ndarray:
    """Median valid depth in a (2 half + 1)^2 window around each pixel (u, v); NaN if
    none."""
    h, w = depth.shape
    offsets = np.arange(-half, half + 1)
    uu = np.clip(u[:, None, None] + offsets[None, None, :], 0, w - 1)
    vv = np.clip(v[:, None, None] + offsets[None, :, None], 0, h - 1)
    z = depth[vv, uu].reshape(len(u), -1).astype(np.float64)
    z[~valid_depth(z)] = np.nan
    out = np.full(len(u), np.nan)
    has = ~np.all(np.isnan(z), axis=1)
    if np.any(has):
        out[has] = np.nanmedian(z[has], axis=1)
    return out


def points_near(depth: np.ndarray, *, K: np.ndarray, u: int, v: int, p_C: np.ndarray,
                radius_m: float, max_points: int = 900) -> np.ndarray:
    """(N, 3) camera-frame points with depth in the pixel window around (u, v) that a
    ball of ``radius_m`` about p_C covers, on a stride that keeps about ``max_points``
    (not yet cut to the ball)."""
    h, w = depth.shape
    K = np.asarray(K, dtype=float)
    r_px = int(np.ceil(radius_m * max(K[0, 0], K[1, 1]) / max(float(p_C[2]), 1e-6))) + 1
    u0, u1 = max(u - r_px, 0), min(u + r_px + 1, w)
    v0, v1 = max(v - r_px, 0), min(v + r_px + 1, h)
    if u0 >= u1 or v0 >= v1:
        return np.zeros((0, 3))
    stride = max(1, int(np.ceil(np.sqrt((u1 - u0) * (v1 - v0) / max_points))))
    uu, vv = np.meshgrid(np.arange(u0, u1, stride), np.arange(v0, v1, stride))
    z = depth[vv, uu].astype(np.float64)
    ok = valid_depth(z)
    uv1 = np.stack([uu[ok], vv[ok], np.ones(int(ok.sum()))]).astype(float)
    return (np.linalg.solve(K, uv1) * z[ok][None, :]).T


def backproject(depth: np.ndarray, *, K: np.ndarray, u0: int = 0,
                v0: int = 0) -> np.ndarray:
    """Eq. 1: p_C = z K^-1 [u v 1]^T for every pixel, shape (H, W, 3).

    ``depth`` may be a region whose top-left pixel is (u0, v0) in the full image.
    Invalid depths give NaN points.
    """
    depth = np.asarray(depth, dtype=np.float64)
    z = np.where(valid_depth(depth), depth, np.nan)
    h, w = z.shape
    K = np.asarray(K, dtype=float)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    u = np.arange(u0, u0 + w, dtype=float)[None, :]
    v = np.arange(v0, v0 + h, dtype=float)[:, None]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    return np.stack([x * z, y * z, np.broadcast_to(z, (h, w))], axis=-1)


def _to_uint8_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] not in (3, 4):
        raise ValueError(f"expected an (H, W, 3) or (H, W, 4) colour image, got {rgb.shape}")
    return np.ascontiguousarray(rgb[:, :, :3])


def _resize_valid(values: np.ndarray, valid: np.ndarray, size: int) -> np.ndarray:
    """Validity-weighted linear resize; 0 where the nearest-resized validity is 0."""
    weight = valid.astype(np.float32)
    data = np.where(valid[..., None] if values.ndim == 3 else valid, values, 0).astype(
        np.float32)
    num = cv2.resize(data, (size, size), interpolation=cv2.INTER_LINEAR)
    den = cv2.resize(weight, (size, size), interpolation=cv2.INTER_LINEAR)
    keep = cv2.resize(valid.astype(np.uint8), (size, size),
                      interpolation=cv2.INTER_NEAREST_EXACT).astype(bool)
    if num.ndim == 3:
        den = den[..., None]
        keep = keep[..., None]
    out = np.where(keep & (den > 1e-6), num / np.maximum(den, 1e-6), 0.0)
    return out.astype(np.float32)


def curvature_channel(p_W: np.ndarray, valid: np.ndarray, inside: np.ndarray,
                      size: int) -> np.ndarray:
    """The ``rgbpoints_curvature`` channel (size, size): the principal curvature of larger
    magnitude of the points resized to the network's grid, scaled about 0.5; 0 where
    there is no point in the workspace box.

    The curvature is of every point with depth (``valid``), not only of those in the box
    (``inside``): a floor's noise puts half its points just under the box, and the half
    left would read as a field of small bumps."""
    p_grid = _resize_valid(np.nan_to_num(p_W), valid, size)
    has_depth, has_point = (cv2.resize(m.astype(np.uint8), (size, size),
                                       interpolation=cv2.INTER_NEAREST_EXACT).astype(bool)
                            for m in (valid, inside))
    k = np.where(has_point, principal_curvature(p_grid, has_depth), np.nan)
    with np.errstate(invalid="ignore"):
        scaled = np.clip(0.5 + k * CURVATURE_SCALE_M, 0.0, 1.0)
    return np.where(np.isfinite(k), scaled, 0.0).astype(np.float32)


def encode(rgb: np.ndarray, depth: np.ndarray, *, mode: str, K: np.ndarray,
           X_WC: RigidTransform | np.ndarray, workspace_min_W: np.ndarray,
           workspace_max_W: np.ndarray, crop: Crop | None = None,
           size: int = INPUT_SIZE, points: str = "metric") -> tuple[np.ndarray, Crop]:
    """Encodes one frame as a float32 (C, size, size) network input and its Crop.

    ``rgb`` is uint8 (H, W, 3|4); ``depth`` is metres (H, W) or (H, W, 1) with
    0, NaN or inf for no depth. ``points``: "metric" or "box" (module docstring).
    """
    if mode not in MODES:
        raise ValueError(f"unknown input mode {mode!r}; expected one of {sorted(MODES)}")
    if points not in POINT_ENCODINGS:
        raise ValueError(f"unknown point encoding {points!r}; expected one of "
                         f"{list(POINT_ENCODINGS)}")
    rgb = _to_uint8_rgb(rgb)
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim == 3:
        depth = depth[:, :, 0]
    h, w = rgb.shape[:2]
    if depth.shape != (h, w):
        raise ValueError(f"colour {rgb.shape[:2]} and depth {depth.shape} sizes differ")
    X_WC = as_matrix(X_WC)
    if crop is None:
        crop = compute_crop(K=K, X_WC=X_WC, workspace_min_W=workspace_min_W,
                            workspace_max_W=workspace_max_W, image_width=w, image_height=h)
    channels = [crop.resize(rgb, size).astype(np.float32).transpose(2, 0, 1) / 255.0]
    if mode != "rgb":
        z = np.ascontiguousarray(crop.cut(depth))
        valid = valid_depth(z)
    if mode == "rgbd":
        z_min, z_max = depth_range(X_WC=X_WC, workspace_min_W=workspace_min_W,
                                   workspace_max_W=workspace_max_W)
        span = SPAN_M if points == "metric" else z_max - z_min
        d = np.clip((np.where(valid, z, 0.0) - z_min) / span, 0.0, 1.0)
        channels.append(_resize_valid(d, valid, size)[None])
    elif mode in ("rgbpoints", "rgbpoints_curvature"):
        p_C = backproject(z, K=K, u0=crop.u0, v0=crop.v0)
        p_W = p_C @ X_WC[:3, :3].T + X_WC[:3, 3]
        lo = np.asarray(workspace_min_W, dtype=float).reshape(3)
        hi = np.asarray(workspace_max_W, dtype=float).reshape(3)
        with np.errstate(invalid="ignore"):
            inside = valid & np.all((p_W >= lo) & (p_W <= hi), axis=-1)
        if points == "metric":
            origin = np.array([(lo[0] + hi[0]) / 2 - SPAN_M / 2, (lo[1] + hi[1]) / 2 - SPAN_M / 2,
                               lo[2]])
            scaled = np.clip((p_W - origin) / SPAN_M, 0.0, 1.0)
        else:
            scaled = (p_W - lo) / (hi - lo)
        normalised = np.where(inside[..., None], scaled, 0.0)
        channels.append(_resize_valid(normalised, inside, size).transpose(2, 0, 1))
        if mode == "rgbpoints_curvature":
            channels.append(curvature_channel(p_W, valid, inside, size)[None])
    x = np.concatenate(channels, axis=0).astype(np.float32)
    return np.ascontiguousarray(x), crop


def encode_mask(mask: np.ndarray, crop: Crop, *, size: int = OUTPUT_SIZE) -> np.ndarray:
    """Crops and resizes a mask or label image (nearest) to size x size, keeping its dtype."""
    mask = np.asarray(mask)
    if mask.dtype == np.bool_:
        mask = mask.astype(np.uint8)
    if mask.dtype not in (np.uint8, np.int16, np.uint16, np.int32, np.float32):
        mask = mask.astype(np.int32)
    return crop.resize(mask, size, nearest=True)


# --- the dataset ---------------------------------------------------------------------------

def read_index(data_dir: str | Path) -> list[dict]:
    """The scene entries of a dataset's index.json (version 1)."""
    path = Path(data_dir) / "index.json"
    if not path.is_file():
        raise PerceptionError("expected a dataset directory with an index.json", path=str(path))
    try:
        index = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise PerceptionError(f"not valid JSON ({error})", path=str(path)) from None
    if not isinstance(index, dict) or index.get("version") != 1:
        raise PerceptionError("expected version 1", path=str(path), key="version")
    scenes = index.get("scenes")
    if not isinstance(scenes, list):
        raise PerceptionError("expected a list of scenes", path=str(path), key="scenes")
    for i, entry in enumerate(scenes):
        if not isinstance(entry, dict) or "file" not in entry or entry.get("split") not in SPLITS:
            raise PerceptionError(f"expected a 'file' and a 'split' in {SPLITS}",
                                  path=str(path), key=f"scenes[{i}]")
    return scenes


def split_entries(data_dir: str | Path, split: str) -> list[dict]:
    """The index entries of one split."""
    return [e for e in read_index(data_dir) if e["split"] == split]


def load_scene(data_dir: str | Path, entry: dict) -> dict[str, np.ndarray]:
    """One scene's arrays, checked for the keys the encoder needs."""
    path = Path(data_dir) / entry["file"]
    try:
        with np.load(path) as npz:
            scene = {key: npz[key] for key in npz.files}
    except (OSError, ValueError) as error:
        raise PerceptionError(f"cannot read the scene ({error})", path=str(path)) from None
    for key in SCENE_KEYS:
        if key not in scene:
            raise PerceptionError("missing array", path=str(path), key=key)
    return scene


def points_encoding(meta: dict) -> str:
    """The point encoding a weights file's meta records ("box" for files from before
    there was a choice)."""
    return str(meta.get("points", "box"))


def encode_scene(scene: dict[str, np.ndarray], mode: str, *,
                 points: str = "metric") -> tuple[np.ndarray, np.ndarray, Crop]:
    """(input (C, 128, 128), target mask (64, 64) uint8, crop) for one scene.

    The target is graspable where the camera saw depth: a cell whose graspable surface
    the sensor returned no depth for over most of its pixels (a dark or shiny face, a
    shadow) is 0, since a candidate there has no 3-D point to offer. Trained on such
    cells as positives, a network learns to fire on dark regions without depth, such
    as a dark spot on the tote floor."""
    x, crop = encode(scene["rgb"], scene["depth"], mode=mode, K=scene["K"], X_WC=scene["X_WC"],
                     workspace_min_W=scene["workspace_min_W"],
                     workspace_max_W=scene["workspace_max_W"], points=points)
    graspable = encode_mask(scene["mask"].astype(np.uint8), crop) > 0
    target = (graspable & (sensed_fraction(scene["depth"], crop) >= 0.5)).astype(np.uint8)
    return x, target, crop


def sensed_fraction(depth: np.ndarray, crop: Crop, *, size: int = OUTPUT_SIZE) -> np.ndarray:
    """The fraction of each size x size cell's pixels with valid depth (an area average)."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim == 3:
        depth = depth[:, :, 0]
    valid = np.ascontiguousarray(crop.cut(valid_depth(depth).astype(np.float32)))
    return cv2.resize(valid, (size, size), interpolation=cv2.INTER_AREA)
