"""Tests for perception.curvature: the principal curvature of an organised point image,
and the rgbpoints_curvature channel built from it."""

import cv2
import numpy as np
import pytest

from perception.bench_detector import (
    WORKSPACE_MAX_W,
    WORKSPACE_MIN_W,
    render_discs,
    synthetic_camera,
)
from perception.curvature import principal_curvature
from perception.encoding import CURVATURE_SCALE_M, INPUT_SIZE, encode

SPACING_M = 0.0039  # the station tote's grid spacing at 128 x 128 (perception.tiling)


def _grid(n: int = 96) -> tuple[np.ndarray, np.ndarray]:
    x = (np.arange(n) - n / 2) * SPACING_M
    return np.meshgrid(x, x)


def _surface(z: np.ndarray, x: np.ndarray, y: np.ndarray, noise_m: float = 0.0,
             seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Point image of the height field z(x, y) (NaN: no point), with depth noise."""
    valid = np.isfinite(z)
    z = np.where(valid, z, 0.0) + np.random.default_rng(seed).normal(0, noise_m, z.shape)
    return np.stack([x, y, z], axis=-1), valid


def _centre(k: np.ndarray, half: int = 3) -> float:
    c = k.shape[0] // 2
    return float(np.median(k[c - half:c + half + 1, c - half:c + half + 1]))


def _cylinder(radius: float, noise_m: float = 0.0, seed: int = 0):
    x, y = _grid()
    z = np.sqrt(np.maximum(radius ** 2 - x ** 2, 0.0))
    z[np.abs(x) > 0.9 * radius] = np.nan  # the visible top only
    return _surface(z, x, y, noise_m, seed)


def test_a_plane_has_no_curvature_and_a_ball_and_a_cylinder_their_radius():
    x, y = _grid()
    tilted = _surface(0.3 * x + 0.1 * y + 0.05, x, y)
    assert np.abs(principal_curvature(*tilted)).max() < 0.5  # 1/m: flatter than 2 m radius
    ball = _surface(np.sqrt(np.maximum(0.03 ** 2 - x ** 2 - y ** 2, 0)), x, y)
    # Within 15% at this coarse grid: the smoothing takes in some of the silhouette.
    assert _centre(principal_curvature(*ball)) == pytest.approx(1 / 0.03, rel=0.15)
    cylinder = _cylinder(0.025)
    assert _centre(principal_curvature(*cylinder)) == pytest.approx(1 / 0.025, rel=0.15)


def test_a_crease_is_negative_and_holes_have_none():
    x, y = _grid()
    trough = _surface(0.05 - np.sqrt(np.maximum(0.03 ** 2 - x ** 2, 0)), x, y)
    assert _centre(principal_curvature(*trough)) == pytest.approx(-1 / 0.03, rel=0.15)
    z = 0.3 * x + 0.05
    z[40:56, 40:56] = np.nan
    k = principal_curvature(*_surface(z, x, y))
    assert np.all(np.isnan(k[40:56, 40:56])) and np.all(np.isfinite(k[:30]))


def test_the_cylinders_read_in_order_of_radius_through_depth_noise():
    """The cup's limit is a 20 mm cylinder: under 1 mm of independent depth noise a
    16 mm, a 20 mm and a 26 mm cylinder still read in order, every seed."""
    for seed in range(5):
        k = [_centre(principal_curvature(*_cylinder(r, noise_m=0.001, seed=seed)))
             for r in (0.016, 0.020, 0.026)]
        assert k[0] > k[1] > k[2] > 0, k


def test_the_channel_is_one_half_on_flat_tops_and_zero_without_points():
    K, X_WC = synthetic_camera()
    depth, label = render_discs([(0.0, 0.0, 0.05, 0.04)], K=K, X_WC=X_WC, width=640,
                                height=480)
    depth[200:230, 300:330] = 0.0  # a hole on the disc
    rgb = np.full((480, 640, 3), 90, dtype=np.uint8)
    x, crop = encode(rgb, depth, mode="rgbpoints_curvature", K=K, X_WC=X_WC,
                     workspace_min_W=WORKSPACE_MIN_W, workspace_max_W=WORKSPACE_MAX_W)
    assert x.shape == (7, INPUT_SIZE, INPUT_SIZE)
    channel, points = x[6], x[3:6]
    has_point = np.any(points > 0, axis=0)
    assert np.all(channel[~has_point] == 0)
    top = crop.resize((label == 0).astype(np.uint8), INPUT_SIZE, nearest=True)
    # Away from the rim (which the smoothing rounds) and the hole, the top is a plane.
    hole = np.zeros(depth.shape, np.uint8)
    hole[190:240, 290:340] = 1
    near_hole = crop.resize(hole, INPUT_SIZE, nearest=True) > 0
    inner = (cv2.erode(top, np.ones((17, 17), np.uint8)) > 0) & ~near_hole
    assert inner.sum() > 50
    np.testing.assert_allclose(channel[inner], 0.5, atol=0.2 * CURVATURE_SCALE_M)
    # Its rim reads convex, the step down to the floor.
    rim = (top > 0) & ~(cv2.erode(top, np.ones((3, 3), np.uint8)) > 0)
    assert np.median(channel[rim & has_point]) > 0.6
