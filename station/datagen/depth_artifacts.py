"""Missing depth as real RGB-D cameras lose it, for dataset domain randomisation.

The station's camera noise (:func:`station.camera.apply_depth_noise`) gives
SR300-like noise, speckle holes and edge dropout. Real captures lose more, and
where the scene makes them (the development captures in ``shared/real`` show
all of these):

- **dark parts**: black and near-black surfaces return too little light;
- **shiny highlights**: saturated pixels of specular surfaces;
- **grazing surfaces**: surfaces seen nearly edge-on (a tilted camera's view of
  the tote's far wall, the sides of objects);
- **shadows**: the band beside a near object's edge that the projector or the
  second imager cannot see (on one side of the edge, wider for larger jumps);
- **blobs**: larger irregular holes;
- **quantisation** of the depth to the camera's depth unit.

Each scene draws its own strengths (and some scenes stay clean), from one
``numpy.random.Generator``: a scene is a function of its seed. The number of draws
does not depend on the image's content, so a scene edit that changes some pixels (an
object or bin outside the tote) leaves the holes drawn elsewhere as they were.
"""

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class DepthArtifacts:
    """The ranges each scene's artefact strengths are drawn from."""

    clean_fraction: float = 0.15  # scenes with no artefacts beyond the camera's noise
    dark_luminance: tuple[float, float] = (0.08, 0.22)  # below this (0..1) depth may go
    dark_dropout: tuple[float, float] = (0.3, 0.95)
    highlight_luminance: float = 0.96
    highlight_dropout: tuple[float, float] = (0.0, 0.9)
    grazing_deg: tuple[float, float] = (68.0, 82.0)  # beyond this view angle depth goes
    shadow_px_per_cm: tuple[float, float] = (0.0, 2.5)  # shadow width per cm of depth jump
    blobs: tuple[int, int] = (0, 6)
    blob_radius_px: tuple[float, float] = (3.0, 18.0)
    quantum_m: tuple[float, ...] = (0.0, 0.0001, 0.001)


def _luminance(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb[..., :3], dtype=np.float32) / 255.0
    return rgb @ np.array([0.299, 0.587, 0.114], dtype=np.float32)


def view_angle_deg(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Angle (degrees) between each pixel's surface normal (from depth) and its view ray;
    NaN where depth or a neighbour is missing."""
    z = np.where(depth > 0, depth, np.nan).astype(np.float64)
    h, w = z.shape
    u = np.arange(w)[None, :]
    v = np.arange(h)[:, None]
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    p = np.stack([x, y, z], axis=-1)
    du = np.zeros_like(p)
    dv = np.zeros_like(p)
    du[:, 1:-1] = p[:, 2:] - p[:, :-2]
    dv[1:-1] = p[2:] - p[:-2]
    n = np.cross(du, dv)
    ray = p / np.linalg.norm(p, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.abs(np.sum(n * ray, axis=-1)) / np.linalg.norm(n, axis=-1)
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def _shadows(depth: np.ndarray, px_per_cm: float, rng: np.random.Generator) -> np.ndarray:
    """Pixels to the left of a near object's edge (the far side of a jump), in a band
    whose width grows with the jump, as a stereo or structured-light camera's shadow."""
    holes = np.zeros(depth.shape, dtype=bool)
    if px_per_cm <= 0:
        rng.uniform(0.6, 1.2, depth.shape)  # the same draws as with shadows (see below)
        return holes
    jump = np.zeros_like(depth)
    jump[:, :-1] = depth[:, :-1] - depth[:, 1:]  # > 0: the right neighbour is nearer
    both = np.zeros(depth.shape, dtype=bool)
    both[:, :-1] = (depth[:, :-1] > 0) & (depth[:, 1:] > 0)
    rows, cols = np.nonzero(both & (jump > 0.01))
    widths = np.minimum((jump[rows, cols] * 100 * px_per_cm).astype(int), 25)
    # One factor per pixel of the image, not per edge pixel: the draws that follow (blobs,
    # quantum) must not depend on how many edges the scene has, or a change far from the
    # tote (a larger drop bin in a tilted view) would reshuffle every hole after it.
    factors = rng.uniform(0.6, 1.2, depth.shape)
    widths = (widths * factors[rows, cols]).astype(int)
    for r, c, width in zip(rows, cols, widths, strict=True):
        if width > 0:
            holes[r, max(c - width + 1, 0):c + 1] = True
    return holes


def _patches(shape: tuple[int, int], fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A mask of smooth random patches covering about ``fraction`` of the image (real
    dropout comes in patches, not salt and pepper)."""
    coarse = rng.random((max(shape[0] // 24, 2), max(shape[1] // 24, 2))).astype(np.float32)
    field = cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return field < np.quantile(field, np.clip(fraction, 0.0, 1.0))


def degrade_depth(depth: np.ndarray, *, truth: np.ndarray, rgb: np.ndarray, K: np.ndarray,
                  rng: np.random.Generator,
                  artifacts: DepthArtifacts = DepthArtifacts()) -> np.ndarray:
    """A copy of a (noisy) metric depth image with the artefacts of one drawn sensor;
    0 = no depth. ``truth`` (the noiseless depth) gives the surfaces' view angles and
    edges; ``rgb`` (the registered colour image) tells dark and shiny parts."""
    truth = np.where(np.isfinite(truth) & (truth > 0), truth, 0.0).astype(np.float32)
    depth = np.asarray(depth, dtype=np.float32).copy()
    if rng.random() < artifacts.clean_fraction:
        return depth
    valid = depth > 0
    luminance = _luminance(rgb)
    holes = np.zeros(depth.shape, dtype=bool)
    dark = luminance < rng.uniform(*artifacts.dark_luminance)
    holes |= dark & _patches(depth.shape, rng.uniform(*artifacts.dark_dropout), rng)
    shiny = luminance > artifacts.highlight_luminance
    holes |= shiny & _patches(depth.shape, rng.uniform(*artifacts.highlight_dropout), rng)
    with np.errstate(invalid="ignore"):
        holes |= view_angle_deg(truth, K) > rng.uniform(*artifacts.grazing_deg)
    holes |= _shadows(truth, rng.uniform(*artifacts.shadow_px_per_cm), rng)
    for _ in range(int(rng.integers(artifacts.blobs[0], artifacts.blobs[1] + 1))):
        centre = (int(rng.integers(depth.shape[1])), int(rng.integers(depth.shape[0])))
        axes = tuple(int(rng.uniform(*artifacts.blob_radius_px)) for _ in range(2))
        blob = np.zeros(depth.shape, np.uint8)
        cv2.ellipse(blob, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        holes |= blob.astype(bool)
    quantum = float(artifacts.quantum_m[int(rng.integers(len(artifacts.quantum_m)))])
    if quantum > 0:
        depth = (np.round(depth / quantum) * quantum).astype(np.float32)
    depth[holes | ~valid] = 0.0
    return depth
