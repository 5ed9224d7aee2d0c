"""Tests for perception.postprocess: eq. 3, normalisation, candidate selection."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from perception.encoding import Crop
from perception.postprocess import (
    GAUSSIAN_3X3,
    best_pixel,
    fit_normal,
    gaussian_smooth,
    minmax_normalise,
    overlay_probability,
    select_candidates,
    suction_map,
)
from perception.seal_check import SealCheck

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
CROP = Crop(192, 112, 448, 368, 640, 480)  # 256 x 256: 4 image px per grid px


def _plane_depth(*, n_C: np.ndarray, d: float) -> np.ndarray:
    """Depth of the plane n_C . p = d seen by K (640x480)."""
    u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T
    return (d / (rays @ n_C)).astype(np.float32)


def _blob(row: int, col: int, value: float = 1.0, size: int = 64) -> np.ndarray:
    prob = np.zeros((size, size), np.float32)
    prob[row - 1:row + 2, col - 1:col + 2] = value
    return prob


def test_gaussian_is_eq_3():
    np.testing.assert_allclose(GAUSSIAN_3X3 * 16, [[1, 2, 1], [2, 4, 2], [1, 2, 1]])
    impulse = np.zeros((7, 7), np.float32)
    impulse[3, 3] = 1
    np.testing.assert_allclose(gaussian_smooth(impulse)[2:5, 2:5], GAUSSIAN_3X3, atol=1e-7)
    flat = np.full((5, 5), 0.3, np.float32)
    np.testing.assert_allclose(gaussian_smooth(flat), flat, atol=1e-7)


def test_minmax_normalisation():
    x = np.array([[2.0, 4.0], [3.0, 6.0]])
    np.testing.assert_allclose(minmax_normalise(x), [[0, 0.5], [0.25, 1]])
    assert np.all(minmax_normalise(np.full((3, 3), 0.7)) == 0)
    assert suction_map(x[None], gaussian=False).shape == (2, 2)


def test_gaussian_moves_the_best_pixel_from_a_spike_to_a_region():
    prob = _blob(40, 40, 0.9)
    prob[10, 10] = 1.0  # an isolated spike: highest raw, low after smoothing
    assert best_pixel(prob, gaussian=False) == (10, 10)
    assert best_pixel(prob, gaussian=True) == (40, 40)


def test_candidates_on_a_flat_floor_are_in_the_world_frame():
    X_WC = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0.1, 0.2, 0.7])
    depth = np.full((480, 640), 0.7, np.float32)  # the floor z = 0 of the world
    prob = _blob(32, 32) + _blob(10, 50, 0.6)
    candidates = select_candidates(prob, crop=CROP, depth=depth, K=K, X_WC=X_WC,
                                   cup_radius_m=0.01, k=2, nms_radius_m=0.03)
    assert len(candidates) == 2
    best = candidates[0]
    u, v = CROP.grid_to_image(32, 32)
    assert best.pixel == (int(u), int(v))
    p_C = 0.7 * np.linalg.solve(K, [u, v, 1.0])
    np.testing.assert_allclose(best.p_W, X_WC.multiply(p_C), atol=1e-6)
    assert best.p_W[2] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(best.n_W, [0, 0, 1], atol=1e-6)
    assert best.score == pytest.approx(float(gaussian_smooth(prob)[32, 32]))
    assert candidates[1].score < best.score


def test_normal_of_a_tilted_plane_faces_the_camera():
    n_C = np.array([0.0, np.sin(0.4), -np.cos(0.4)])  # plane tilted 0.4 rad toward +y
    depth = _plane_depth(n_C=n_C, d=-0.6)
    p_C = np.linalg.solve(K, [320, 240, 1]) * depth[240, 320]
    n = fit_normal(depth, u=320, v=240, p_C=p_C, K=K, radius_m=0.02)
    assert np.dot(n, n_C) == pytest.approx(1.0, abs=1e-6)  # n_C faces the camera (-z)
    X_WC = RigidTransform(RollPitchYaw(0.3, -0.2, 0.5), [0.0, 0.0, 1.0])
    [c] = select_candidates(_blob(32, 32), crop=CROP, depth=depth, K=K, X_WC=X_WC,
                            cup_radius_m=0.02, k=1)
    np.testing.assert_allclose(c.n_W, X_WC.rotation().multiply(n_C), atol=1e-5)


def test_nms_k_and_order():
    depth = np.full((480, 640), 0.7, np.float32)
    rng = np.random.default_rng(0)
    prob = gaussian_smooth(rng.random((64, 64)).astype(np.float32))
    X_WC = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0, 0, 0.7])
    candidates = select_candidates(prob, crop=CROP, depth=depth, K=K, X_WC=X_WC,
                                   cup_radius_m=0.01, k=6, nms_radius_m=0.05)
    assert len(candidates) == 6
    scores = [c.score for c in candidates]
    assert scores == sorted(scores, reverse=True)
    for i, a in enumerate(candidates):
        for b in candidates[i + 1:]:
            assert np.linalg.norm(a.p_W - b.p_W) >= 0.05
    none = select_candidates(prob, crop=CROP, depth=depth, K=K, X_WC=X_WC, cup_radius_m=0.01,
                             k=3, nms_radius_m=10.0)
    assert len(none) == 1


def test_missing_depth_is_skipped_or_filled_from_the_window():
    X_WC = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0, 0, 0.7])
    prob = _blob(32, 32) + _blob(50, 12, 0.5)
    u, v = (int(a) for a in CROP.grid_to_image(32, 32))
    depth = np.full((480, 640), 0.7, np.float32)
    depth[v, u] = np.nan  # a single hole: the window's median fills it
    [c] = select_candidates(prob, crop=CROP, depth=depth, K=K, X_WC=X_WC, cup_radius_m=0.01,
                            k=1)
    assert c.pixel == (u, v) and c.p_W[2] == pytest.approx(0.0, abs=1e-6)
    depth[v - 40:v + 40, u - 40:u + 40] = 0.0  # a large hole: the blob is skipped
    depth[0:5, 0:5] = np.inf
    candidates = select_candidates(prob, crop=CROP, depth=depth, K=K, X_WC=X_WC,
                                   cup_radius_m=0.01, k=1)
    assert len(candidates) == 1
    assert np.linalg.norm(np.subtract(candidates[0].pixel, (u, v))) > 40
    assert select_candidates(prob, crop=CROP, depth=np.zeros_like(depth), K=K, X_WC=X_WC,
                             cup_radius_m=0.01) == []


def test_workspace_filters_points():
    X_WC = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0, 0, 0.7])
    depth = np.full((480, 640), 0.7, np.float32)
    prob = _blob(32, 32)
    ws = (np.array([-0.1, -0.1, 0.01]), np.array([0.1, 0.1, 0.2]))  # above the floor
    assert select_candidates(prob, crop=CROP, depth=depth, K=K, X_WC=X_WC, cup_radius_m=0.01,
                             workspace=ws) == []


def test_the_seal_check_skips_a_footprint_over_an_edge():
    # A 4 cm step: the left half of the image is 4 cm nearer. The best pixel sits on the
    # step's upper edge, where half the cup would hang over it.
    X_WC = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0, 0, 0.7])
    depth = np.full((480, 640), 0.7, np.float32)
    depth[:, :320] = 0.66
    prob = _blob(32, 31, 1.0) + _blob(32, 20, 0.6)  # the edge, then well inside the top
    settings = dict(crop=CROP, depth=depth, K=K, X_WC=X_WC, cup_radius_m=0.01, k=1)
    unchecked = select_candidates(prob, **settings)
    checked = select_candidates(prob, **settings, seal_check=SealCheck())
    assert abs(unchecked[0].pixel[0] - 319) <= 4  # on the edge
    assert checked[0].pixel[0] < 300  # on the top, away from the edge
    assert checked[0].p_W[2] == pytest.approx(0.04, abs=1e-3)


def test_keep_c_filters_points_in_the_camera_frame():
    X_WC = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0, 0, 0.7])
    depth = np.full((480, 640), 0.7, np.float32)
    prob = _blob(32, 32)
    settings = dict(crop=CROP, depth=depth, K=K, X_WC=X_WC, cup_radius_m=0.01)
    assert select_candidates(prob, **settings, keep_C=lambda p: p[:, 2] < 0.69) == []
    assert select_candidates(prob, **settings, keep_C=lambda p: p[:, 2] > 0.69)


def test_overlay_is_rgba_and_only_inside_the_crop():
    rgb = np.full((480, 640, 3), 100, np.uint8)
    out = overlay_probability(rgb, _blob(32, 32), crop=CROP)
    assert out.shape == (480, 640, 4) and out.dtype == np.uint8
    assert np.all(out[:, :, 3] == 255)
    assert np.all(out[:CROP.v0, :, :3] == 100) and np.all(out[:, CROP.u1:, :3] == 100)
    assert np.any(out[CROP.v0:CROP.v1, CROP.u0:CROP.u1, :3] != 100)


def test_a_surface_steeper_than_max_tilt_is_not_offered():
    # The camera looks straight down (world z up); a plane tilted 60 degrees from level.
    X_WC = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0, 0, 0.7])
    steep = np.radians(60)
    depth = _plane_depth(n_C=np.array([0.0, np.sin(steep), -np.cos(steep)]), d=-0.6)
    prob = _blob(32, 32)
    [c] = select_candidates(prob, crop=CROP, depth=depth, K=K, X_WC=X_WC, cup_radius_m=0.01,
                            k=1)
    assert np.degrees(np.arccos(c.n_W[2])) == pytest.approx(60, abs=0.5)
    # Only the blob scores over 0.5.
    assert select_candidates(prob, crop=CROP, depth=depth, K=K, X_WC=X_WC, cup_radius_m=0.01,
                             k=1, min_score=0.5, max_tilt_deg=50) == []
    assert len(select_candidates(prob, crop=CROP, depth=depth, K=K, X_WC=X_WC,
                                 cup_radius_m=0.01, k=1, min_score=0.5, max_tilt_deg=65)) == 1


def test_steep_footprints_count_toward_the_frames_budget(monkeypatch):
    # A view that is all steep surface: every pixel is rejected, and the search stops at
    # the footprint budget instead of fitting a normal at every one of the 4096 cells.
    import perception.postprocess as postprocess

    X_WC = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0, 0, 0.7])
    steep = np.radians(60)
    n_C = np.array([0.0, np.sin(steep), -np.cos(steep)])
    depth = _plane_depth(n_C=n_C, d=float(n_C @ [0, 0, 0.7]))
    depth[(depth < 0.3) | (depth > 1.5)] = 0
    prob = np.random.default_rng(0).random((64, 64)).astype(np.float32)
    fits = []
    original = postprocess.plane_normal
    monkeypatch.setattr(postprocess, "plane_normal",
                        lambda *a, **kw: fits.append(1) or original(*a, **kw))
    assert select_candidates(prob, crop=CROP, depth=depth, K=K, X_WC=X_WC, cup_radius_m=0.01,
                             k=5, max_tilt_deg=50) == []
    assert 0 < len(fits) <= postprocess._MAX_SEAL_CHECKS
