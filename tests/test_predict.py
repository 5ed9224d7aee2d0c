"""perception.predict on a synthetic capture and on bad files: no station involved."""

import json

import cv2
import numpy as np
import pytest

from perception.bench_detector import render_discs, synthetic_camera
from perception.encoding import backproject
from perception.errors import PerceptionError
from perception.predict import (
    depth_scale_warning,
    encoding_frame,
    fit_support_plane,
    frame_from_plane,
    levelling_frame,
    main,
    predict,
    workspace_from_points,
)


def _capture():
    """A tilted camera over a floor with two discs standing on it: (rgb, depth, K, X_WC)."""
    K, X_WC = synthetic_camera(tilt_rad=0.3)
    discs = [(0.04, -0.03, 0.06, 0.035), (-0.05, 0.04, 0.04, 0.03)]
    depth, label = render_discs(discs, K=K, X_WC=X_WC, width=640, height=480)
    rgb = np.full((480, 640, 3), 120, np.uint8)
    rgb[label >= 0] = (220, 60, 60)
    return rgb, depth.astype(np.float32), K, X_WC


def _write_capture(tmp_path, rgb, depth, K) -> list[str]:
    """The capture as a user's files (colour PNG, millimetre depth PNG, K as text); the
    CLI arguments that name them."""
    cv2.imwrite(str(tmp_path / "c.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "d.png"), np.round(depth * 1000).astype(np.uint16))
    np.savetxt(tmp_path / "K.txt", K)
    return ["--color", str(tmp_path / "c.png"), "--depth", str(tmp_path / "d.png"),
            "--intrinsics", str(tmp_path / "K.txt")]


def test_the_support_plane_and_its_frame_are_found_without_a_pose():
    rgb, depth, K, X_WC = _capture()
    points_C = backproject(depth, K=K)[depth > 0]
    n_C, d = fit_support_plane(points_C[::7])
    # The floor is z = 0 in the true world: its normal in the camera is X_CW's z column.
    true_n_C = np.linalg.inv(X_WC)[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert n_C @ true_n_C > 0.999
    X = frame_from_plane(n_C, d)
    floor_W = points_C[::7] @ X[:3, :3].T + X[:3, 3]
    assert np.median(np.abs(floor_W[:, 2])) < 0.002  # The floor is the world's z = 0.
    lo, hi = workspace_from_points(floor_W, floor_z=0.0)
    assert lo[2] < 0 < 0.04 < hi[2]


def test_predict_gives_world_candidates_and_writes_its_files(tmp_path):
    rgb, depth, K, X_WC = _capture()
    prediction = predict(rgb, depth, K, X_WC=X_WC, top_k=3)
    assert prediction.prob.shape == (64, 64) and 1 <= len(prediction.candidates) <= 3
    assert np.allclose(prediction.X_WL, np.eye(4), atol=1e-3)  # A level floor: L is W.
    for c in prediction.candidates:
        assert np.all(c.p_W >= prediction.workspace_L[0] - 1e-3)
        assert np.all(c.p_W <= prediction.workspace_L[1] + 1e-3)
        # On a disc (3-4 cm tall), never on the floor.
        assert c.p_W[2] > 0.02
    # The CLI on the same capture, written as a user's files.
    files = _write_capture(tmp_path, rgb, depth, K)
    assert main([*files, "--depth-scale", "0.001", "--out", str(tmp_path / "out")]) == 0
    result = json.loads((tmp_path / "out" / "candidates.json").read_text())
    assert result["candidates"] and "p_C" in result["candidates"][0]
    assert (tmp_path / "out" / "overlay.png").is_file()


@pytest.mark.parametrize("problem", ["missing", "sizes", "zeros", "singular", "tolerance",
                                     "cup", "lip_gap"])
def test_bad_files_give_one_line_and_status_2(tmp_path, capsys, problem):
    rgb, depth, K, _ = _capture()
    cv2.imwrite(str(tmp_path / "c.png"), rgb)
    d = np.round(depth * 1000).astype(np.uint16)
    if problem == "sizes":
        d = d[:240, :320]
    if problem == "zeros":
        d[:] = 0
    cv2.imwrite(str(tmp_path / "d.png"), d)
    np.savetxt(tmp_path / "K.txt", np.zeros((3, 3)) if problem == "singular" else K)
    color = "nothing.png" if problem == "missing" else "c.png"
    extra = {"tolerance": ["--seal-tolerance", "-0.001"],
             "cup": ["--cup-diameter", "0"],
             "lip_gap": ["--max-lip-gap", "-0.001"]}.get(problem, [])
    code = main(["--color", str(tmp_path / color), "--depth", str(tmp_path / "d.png"),
                 "--depth-scale", "0.001", "--intrinsics", str(tmp_path / "K.txt"),
                 "--out", str(tmp_path / "out"), *extra])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1, lines
    assert not (tmp_path / "out").exists()


def test_predict_rejects_an_image_without_depth():
    rgb, depth, K, X_WC = _capture()
    with pytest.raises(PerceptionError, match="no valid pixel"):
        predict(rgb, np.zeros_like(depth), K, X_WC=X_WC)


def test_the_auto_workspace_spans_the_support_plane_not_everything_above_it():
    rng = np.random.default_rng(0)
    floor = np.column_stack([rng.uniform(-0.15, 0.15, 4000), rng.uniform(-0.2, 0.2, 4000),
                             rng.normal(0.0, 0.001, 4000)])
    objects = np.column_stack([rng.uniform(-0.1, 0.1, 500), rng.uniform(-0.1, 0.1, 500),
                               rng.uniform(0.01, 0.08, 500)])
    shelf = np.column_stack([rng.uniform(0.3, 0.6, 2000), rng.uniform(-0.4, 0.4, 2000),
                             rng.uniform(0.05, 0.25, 2000)])  # beside the tote, higher
    points = np.vstack([floor, objects, shelf])
    lo, hi = workspace_from_points(points, floor_z=0.0, floor_points_W=floor)
    assert hi[0] < 0.16 and lo[0] > -0.16 and hi[1] < 0.21  # the floor's extent
    assert 0.07 < hi[2] < 0.12 and lo[2] < 0.0
    wide_lo, wide_hi = workspace_from_points(points, floor_z=0.0)  # no inliers given
    assert wide_hi[0] > 0.5


def _tote_beside_a_coplanar_patch(scale: float):
    """A tote floor (z = 0, |x| < 0.25, |y| < 0.18) with two discs on it, clutter 10-50 cm
    lower around it, and a patch at z = 0 (0.06 x 0.16 m at x = 0.33-0.39) apart from the
    tote: (depth, K, X_WC) at ``scale`` x 640 x 480."""
    K, X_WC = synthetic_camera(tilt_rad=0.3, width=round(640 * scale),
                               height=round(480 * scale), focal=500.0 * scale)
    width, height = round(640 * scale), round(480 * scale)
    depth, label = render_discs([(0.04, -0.03, 0.06, 0.035), (-0.05, 0.04, 0.04, 0.03)],
                                K=K, X_WC=X_WC, width=width, height=height)
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    d_W = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T @ X_WC[:3, :3].T
    o_W = X_WC[:3, 3]
    hit = o_W + (-o_W[2] / d_W[..., 2])[..., None] * d_W  # where each ray meets z = 0
    x, y = hit[..., 0], hit[..., 1]
    on_tote = (np.abs(x) < 0.25) & (np.abs(y) < 0.18)
    on_patch = (x > 0.33) & (x < 0.39) & (np.abs(y) < 0.08)
    ground = (label < 0) & ~on_tote & ~on_patch
    z_ground = np.random.default_rng(0).uniform(-0.5, -0.1, depth.shape)  # clutter, no plane
    depth[ground] = ((z_ground - o_W[2]) / d_W[..., 2])[ground]  # z_C = t for these rays
    return depth.astype(np.float32), K, X_WC


@pytest.mark.parametrize("scale", [0.5, 1.0, 2.0])
def test_the_auto_workspace_is_the_connected_floor_at_any_resolution(scale):
    """A patch elsewhere in the view that lies in the tote floor's plane is not floor: the
    box stays on the tote, and is the same box at half and at double the resolution."""
    depth, K, X_WC = _tote_beside_a_coplanar_patch(scale)
    valid = depth > 0
    image_points_C = backproject(depth, K=K)
    points_C = image_points_C[valid][::max(1, int(valid.sum()) // 20000)]
    lo, hi = encoding_frame(points_C, X_WC=X_WC, image_points_C=image_points_C,
                            K=K).workspace_L
    assert -0.26 < lo[0] < -0.23 and 0.23 < hi[0] < 0.26  # the tote's x, not the patch's
    assert -0.19 < lo[1] < -0.16 and 0.16 < hi[1] < 0.19
    assert 0.06 < hi[2] < 0.1
    # From the points alone, the patch's inliers (a twentieth of them) widen the box.
    assert encoding_frame(points_C, X_WC=X_WC).workspace_L[1][0] > 0.33


def _rotation_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    X = np.eye(4)
    X[1:3, 1:3] = [[c, -s], [s, c]]
    return X


def test_the_levelling_frame_turns_z_onto_the_normal_and_keeps_the_heading():
    n_W = _rotation_x(0.1)[:3, :3] @ [0.0, 0.0, 1.0]
    X_WL = levelling_frame(n_W)
    R = X_WL[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, 2], n_W)
    assert np.allclose(R[:, 0], [1.0, 0.0, 0.0])  # Tilted about x: x stays put.
    assert np.allclose(levelling_frame([0.0, 0.0, 1.0]), np.eye(4))


def test_a_support_plane_askew_in_the_given_world_is_levelled_before_encoding():
    """A pose 6 degrees off (or a tote standing askew): the network sees the floor level,
    the same box as with the true pose, and the candidates come back in the world the pose
    was given in."""
    rgb, depth, K, X_WC = _capture()
    points_C = backproject(depth, K=K)[depth > 0][::7]
    X_AW = _rotation_x(np.radians(6.0))  # A, the askew world the user's pose is in.
    askew = encoding_frame(points_C, X_WC=X_AW @ X_WC)
    n_C, d = askew.plane_C
    floor_C = points_C[np.abs(points_C @ n_C + d) < 0.002]
    X_LC = askew.X_LC
    floor_L = floor_C @ X_LC[:3, :3].T + X_LC[:3, 3]
    assert np.ptp(floor_L[:, 2]) < 0.006  # Level in L (in A it slopes by centimetres).
    floor_A = floor_C @ (X_AW @ X_WC)[:3, :3].T
    assert np.ptp(floor_A[:, 2]) > 0.02
    true = encoding_frame(points_C, X_WC=X_WC)
    for a, t in zip(askew.workspace_L, true.workspace_L, strict=True):
        assert np.allclose(a, t, atol=2e-3)
    assert any("levels the support plane" in note for note in askew.notes)
    # predict() reports the candidates in A.
    t_pred = predict(rgb, depth, K, X_WC=X_WC, top_k=3)
    a_pred = predict(rgb, depth, K, X_WC=X_AW @ X_WC, top_k=3)
    assert [c.pixel for c in a_pred.candidates] == [c.pixel for c in t_pred.candidates]
    for a, t in zip(a_pred.candidates, t_pred.candidates, strict=True):
        assert np.allclose(a.p_W, X_AW[:3, :3] @ t.p_W, atol=2e-3)
    # Beyond 15 degrees the plane is not taken for the floor, and the world is kept.
    steep = encoding_frame(points_C, X_WC=_rotation_x(np.radians(20.0)) @ X_WC)
    assert np.allclose(steep.X_WL, np.eye(4))


def test_a_depth_scale_that_puts_the_scene_metres_away_is_warned(tmp_path, capsys):
    rgb, depth, K, _ = _capture()
    depth_tenth_mm = np.round(depth * 10000).astype(np.uint16)  # ARC-style units
    assert depth_scale_warning(depth_tenth_mm, 0.0001) is None
    assert "median depth" in depth_scale_warning(depth_tenth_mm, 0.001)  # ~6 m: too far
    assert depth_scale_warning(np.zeros((4, 4)), 0.001) is None
    files = _write_capture(tmp_path, rgb, depth, K)
    assert main([*files, "--depth-scale", "0.01", "--out", str(tmp_path / "out")]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and "--depth-scale" in warnings[0] and "d.png" in warnings[0]
    # With a bad K as well, the error is the one line: no warning before it.
    (tmp_path / "K.txt").write_text("")
    assert main([*files, "--depth-scale", "0.01", "--out", str(tmp_path / "out2")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "K.txt" in lines[0] and "empty" in lines[0]


def test_a_grey_colour_image_is_warned_once(tmp_path, capsys):
    rgb, depth, K, _ = _capture()
    files = _write_capture(tmp_path, rgb, depth, K)
    assert main([*files, "--depth-scale", "0.001", "--out", str(tmp_path / "colour")]) == 0
    assert "warning" not in capsys.readouterr().err
    grey = cv2.cvtColor(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    cv2.imwrite(str(tmp_path / "c.png"), grey[:, :, 0])  # a one-channel PNG
    assert main([*files, "--depth-scale", "0.001", "--out", str(tmp_path / "grey")]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and "c.png" in warnings[0] and "grey" in warnings[0]
    assert (tmp_path / "grey" / "candidates.json").is_file()


def test_what_the_empty_capture_shows_is_never_offered(tmp_path, capsys):
    rgb, depth, K, X_WC = _capture()
    # "Empty": the floor with the first disc, as if it were part of the container (a rim,
    # a fixture); the second disc is the only object.
    empty, _ = render_discs([(0.04, -0.03, 0.06, 0.035)], K=K, X_WC=X_WC, width=640,
                            height=480)
    on_first = [c for c in predict(rgb, depth, K, X_WC=X_WC, top_k=5).candidates
                if np.hypot(c.p_W[0] - 0.04, c.p_W[1] + 0.03) < 0.035]
    assert on_first  # without the empty capture, the first disc is offered
    prediction = predict(rgb, depth, K, X_WC=X_WC, top_k=5, empty_depth_m=empty)
    assert prediction.candidates and not prediction.warnings
    for c in prediction.candidates:
        assert np.hypot(c.p_W[0] + 0.05, c.p_W[1] - 0.04) < 0.03  # on the second disc
    assert prediction.background.mean() > 0.9
    # The CLI: the same, and a wrongly sized empty capture is one line naming its file.
    files = _write_capture(tmp_path, rgb, depth, K)
    cv2.imwrite(str(tmp_path / "e.png"), np.round(empty * 1000).astype(np.uint16))
    assert main([*files, "--depth-scale", "0.001", "--empty-depth", str(tmp_path / "e.png"),
                 "--out", str(tmp_path / "out")]) == 0
    result = json.loads((tmp_path / "out" / "candidates.json").read_text())
    assert result["candidates"] and any("empty capture" in n for n in result["notes"])
    cv2.imwrite(str(tmp_path / "small.png"), np.ones((240, 320), np.uint16))
    assert main([*files, "--depth-scale", "0.001", "--empty-depth",
                 str(tmp_path / "small.png"), "--out", str(tmp_path / "out2")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "small.png" in lines[0] and "--empty-depth" in lines[0]
    assert not (tmp_path / "out2").exists()
    # An empty capture without depth, or a bad tolerance: one line each, even beside a
    # depth scale that would be warned.
    cv2.imwrite(str(tmp_path / "zeros.png"), np.zeros((480, 640), np.uint16))
    for extra in (["--empty-depth", str(tmp_path / "zeros.png")],
                  ["--empty-depth", str(tmp_path / "e.png"), "--empty-tolerance", "0"]):
        assert main([*files, "--depth-scale", "0.01", *extra,
                     "--out", str(tmp_path / "out3")]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and "--empty" in lines[0], lines
    assert not (tmp_path / "out3").exists()


def test_an_empty_capture_from_elsewhere_is_warned(tmp_path, capsys):
    rgb, depth, K, X_WC = _capture()
    files = _write_capture(tmp_path, rgb, depth, K)
    cv2.imwrite(str(tmp_path / "e.png"), np.round((depth + 0.05) * 1000).astype(np.uint16))
    assert main([*files, "--depth-scale", "0.001", "--empty-depth", str(tmp_path / "e.png"),
                 "--out", str(tmp_path / "out")]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and "e.png" in warnings[0] and "match" in warnings[0]
