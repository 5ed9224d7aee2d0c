"""Surface curvature of an organised point cloud: the ``rgbpoints_curvature`` channel.

The suction cup seals on a surface whose largest convex curvature is under its
limit (a 20 mm cylinder at most for the station's cup). That is a second
derivative of the points, a few tenths of a millimetre of sag under the cup,
which a U-net has to dig out of noisy height channels. This module hands it the
curvature directly.

Per pixel of a (H, W, 3) point image p_W (metres, world frame with +z up):

1. the points are smoothed by a validity-weighted Gaussian of ``sigma_m`` metres
   (converted to pixels by the image's median point spacing);
2. the tangents p_u, p_v are central differences, and the normal n = p_u x p_v is
   turned to face up (+z);
3. the shape operator S = I^-1 II, with I the first fundamental form and II_ij =
   n_i . p_j, gives the two principal curvatures, positive where the surface is
   convex seen from above; the one of larger magnitude is kept, k (1/m): 1/r on a
   ball's top or a lying cylinder's, -1/r in a trough of radius r, 0 on a plane;
4. k is taken as the median over a square window of half-width ``median_half_m`` of
   the pixels with depth, which removes most of the noise the second derivative
   amplifies.

The smoothing reads small radii a little small, since it takes in some of the drop at
an object's silhouette: on the randomised depth of ``family_capsule`` and ``v7_round``,
lying cylinders of 20-24 mm read a median 21 mm, of 12-16 mm 13 mm (``python -m
perception.seal_agreement --cylinder-radii --curvature-channel``). The network learns
the scale; the station's seal check (:mod:`perception.seal_check`) fits each
candidate's curvature finely.
"""

import warnings

import cv2
import numpy as np

SIGMA_M = 0.004  # the smoothing's standard deviation (m)
MEDIAN_HALF_M = 0.009  # the median window's half size (m)
MIN_WEIGHT = 0.5  # a smoothed pixel needs this share of its Gaussian's weight on depth


def _weighted_blur(values: np.ndarray, weight: np.ndarray, sigma_px: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(validity-weighted Gaussian blur of values, blurred weight)."""
    size = int(2 * np.ceil(3 * sigma_px) + 1)
    num = cv2.GaussianBlur(values * weight[..., None], (size, size), sigma_px)
    den = cv2.GaussianBlur(weight, (size, size), sigma_px)
    return num / np.maximum(den, 1e-6)[..., None], den


def point_spacing(p: np.ndarray, valid: np.ndarray) -> float:
    """The median distance (m) between horizontally neighbouring points with depth."""
    both = valid[:, 1:] & valid[:, :-1]
    if not np.any(both):
        return 1e-3
    steps = np.linalg.norm(p[:, 1:] - p[:, :-1], axis=-1)[both]
    return float(max(np.median(steps), 1e-5))


def principal_curvature(p_W: np.ndarray, valid: np.ndarray, *, sigma_m: float = SIGMA_M,
                        median_half_m: float = MEDIAN_HALF_M) -> np.ndarray:
    """(H, W) float32: the principal curvature of larger magnitude k (1/m) of the surface
    through the points, positive where convex seen from above; NaN where there is no depth
    (or too little around a pixel to smooth)."""
    valid = np.asarray(valid, dtype=bool)
    p = np.where(valid[..., None], np.nan_to_num(np.asarray(p_W, dtype=np.float64)), 0.0)
    spacing = point_spacing(p, valid)
    smooth, weight = _weighted_blur(p.astype(np.float32), valid.astype(np.float32),
                                    max(sigma_m / spacing, 0.8))
    p_u = np.gradient(smooth, axis=1)
    p_v = np.gradient(smooth, axis=0)
    n = np.cross(p_u, p_v)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    n *= np.where(n[..., 2:3] < 0, -1.0, 1.0)
    n_u = np.gradient(n, axis=1)
    n_v = np.gradient(n, axis=0)
    e, f, g = (p_u * p_u).sum(-1), (p_u * p_v).sum(-1), (p_v * p_v).sum(-1)
    ll = (n_u * p_u).sum(-1)
    mm = 0.5 * ((n_u * p_v).sum(-1) + (n_v * p_u).sum(-1))
    nn = (n_v * p_v).sum(-1)
    det = np.maximum(e * g - f * f, 1e-18)
    a, b = (g * ll - f * mm) / det, (g * mm - f * nn) / det
    c, d = (e * mm - f * ll) / det, (e * nn - f * mm) / det
    mean = 0.5 * (a + d)
    spread = np.sqrt(np.maximum(mean * mean - (a * d - b * c), 0.0))
    k = mean + np.where(mean >= 0, spread, -spread)  # the principal curvature farther from 0
    keep = valid & (weight > MIN_WEIGHT) & np.isfinite(k)
    k = np.where(keep, k, np.nan).astype(np.float32)
    return _window_median(k, int(round(median_half_m / spacing)))


def _window_median(values: np.ndarray, half: int) -> np.ndarray:
    """NaN-ignoring median over a (2 half + 1)^2 window, NaN where the centre is NaN."""
    if half < 1:
        return values
    h, w = values.shape
    padded = np.pad(values, half, constant_values=np.nan)
    stride = max(1, half // 3)  # wide windows are sampled sparsely (an approximate median)
    offsets = range(-half, half + 1, stride)
    stack = np.stack([padded[half + dv:half + dv + h, half + du:half + du + w]
                      for dv in offsets for du in offsets])
    with warnings.catch_warnings():  # an all-NaN window is a NaN, as meant
        warnings.simplefilter("ignore", RuntimeWarning)
        out = np.nanmedian(stack, axis=0)
    return np.where(np.isnan(values), np.nan, out).astype(np.float32)
