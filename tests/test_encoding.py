"""Tests for perception.encoding: crops, the three input modes (eq. 1), masks, dataset reading."""

import json

import cv2
import numpy as np
import pytest

from perception.bench_detector import (
    WORKSPACE_MAX_W,
    WORKSPACE_MIN_W,
    make_synthetic_scene,
    render_discs,
    synthetic_camera,
    write_synthetic_dataset,
)
from perception.encoding import (
    INPUT_SIZE,
    MODES,
    OUTPUT_SIZE,
    SPAN_M,
    Crop,
    PerceptionError,
    backproject,
    compute_crop,
    depth_range,
    encode,
    encode_mask,
    encode_scene,
    load_scene,
    points_encoding,
    read_index,
    workspace_corners,
)
from perception.errors import UserError


def _scene(tilt_rad: float = 0.0, discs=((0.03, -0.02, 0.05, 0.035),)) -> dict:
    """A deterministic scene: known discs, no holes, uniform colours."""
    K, X_WC = synthetic_camera(tilt_rad=tilt_rad)
    depth, label = render_discs(list(discs), K=K, X_WC=X_WC, width=640, height=480)
    rgb = np.full((480, 640, 3), 90, dtype=np.uint8)
    rgb[label >= 0] = (230, 40, 50)
    return {"rgb": rgb, "depth": depth, "label": label, "K": K, "X_WC": X_WC,
            "discs": np.array(discs)}


def _encode(scene: dict, mode: str, **kwargs):
    return encode(scene["rgb"], scene["depth"], mode=mode, K=scene["K"], X_WC=scene["X_WC"],
                  workspace_min_W=WORKSPACE_MIN_W, workspace_max_W=WORKSPACE_MAX_W, **kwargs)


def _decode_points(x: np.ndarray, points: str = "metric", lo=WORKSPACE_MIN_W,
                   hi=WORKSPACE_MAX_W) -> np.ndarray:
    """Channels 3..5 back to world coordinates, (H, W, 3)."""
    scaled = x[3:6].transpose(1, 2, 0)
    if points == "box":
        return lo + scaled * (hi - lo)
    origin = np.array([(lo[0] + hi[0]) / 2 - SPAN_M / 2, (lo[1] + hi[1]) / 2 - SPAN_M / 2, lo[2]])
    return origin + scaled * SPAN_M


def test_crop_is_the_box_around_the_projected_workspace():
    K, X_WC = synthetic_camera(tilt_rad=0.1)
    crop = compute_crop(K=K, X_WC=X_WC, workspace_min_W=WORKSPACE_MIN_W,
                        workspace_max_W=WORKSPACE_MAX_W, image_width=640, image_height=480)
    p_C = (np.linalg.inv(X_WC) @ np.c_[workspace_corners(WORKSPACE_MIN_W, WORKSPACE_MAX_W),
                                        np.ones(8)].T)[:3].T
    uv = (p_C @ K.T)[:, :2] / p_C[:, 2:]
    assert crop.u0 == int(np.floor(uv[:, 0].min())) and crop.v0 == int(np.floor(uv[:, 1].min()))
    assert crop.u1 == int(np.ceil(uv[:, 0].max())) + 1
    assert crop.v1 == int(np.ceil(uv[:, 1].max())) + 1
    assert 0 <= crop.u0 < crop.u1 <= 640 and 0 <= crop.v0 < crop.v1 <= 480


def test_crop_is_clipped_and_falls_back_to_the_image():
    K, X_WC = synthetic_camera()
    big = compute_crop(K=K, X_WC=X_WC, workspace_min_W=[-5, -5, 0], workspace_max_W=[5, 5, 0.1],
                       image_width=640, image_height=480)
    assert (big.u0, big.v0, big.u1, big.v1) == (0, 0, 640, 480)
    behind = compute_crop(K=K, X_WC=X_WC, workspace_min_W=[-0.1, -0.1, 0],
                          workspace_max_W=[0.1, 0.1, 1.0], image_width=640, image_height=480)
    assert (behind.width, behind.height) == (640, 480)
    with pytest.raises(ValueError, match="does not project"):
        compute_crop(K=K, X_WC=X_WC, workspace_min_W=[5, 5, 0], workspace_max_W=[6, 6, 0.1],
                     image_width=640, image_height=480)


def test_grid_pixels_map_to_their_centres_in_the_image():
    crop = Crop(100, 50, 356, 306, 640, 480)  # 256 px: 4 image px per grid px
    u, v = crop.grid_to_image(np.array([0, 63, 10]), np.array([0, 63, 20]))
    np.testing.assert_array_equal(u, [102, 354, 182])  # 100 + 4 j + 1.5, rounded
    np.testing.assert_array_equal(v, [52, 304, 92])
    row, col = crop.image_to_grid(u, v)
    np.testing.assert_allclose(row, [0, 63, 10], atol=0.15)
    np.testing.assert_allclose(col, [0, 63, 20], atol=0.15)
    assert crop.pixel_scale() == 4.0


@pytest.mark.parametrize("mode", sorted(MODES))
def test_shapes_dtype_and_rgb_channels(mode):
    scene = _scene()
    x, crop = _encode(scene, mode)
    assert x.shape == (MODES[mode], INPUT_SIZE, INPUT_SIZE) and x.dtype == np.float32
    assert 0.0 <= x.min() and x.max() <= 1.0
    expected = crop.resize(scene["rgb"], INPUT_SIZE).transpose(2, 0, 1) / 255.0
    np.testing.assert_allclose(x[:3], expected, atol=1e-6)


@pytest.mark.parametrize("points", ["metric", "box"])
@pytest.mark.parametrize("tilt", [0.0, 0.25])
def test_points_are_world_coordinates_normalised_in_the_workspace(tilt, points):
    scene = _scene(tilt_rad=tilt)
    x, crop = _encode(scene, "rgbpoints", points=points)
    p_W = _decode_points(x, points)
    label = encode_mask(scene["label"], crop, size=INPUT_SIZE)
    disc = scene["discs"][0]
    # Linear resizing mixes disc and floor at the rim: check one pixel inside it.
    on_disc = cv2.erode((label == 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert on_disc.sum() > 100
    # Disc top: z is its height and (x, y) lies inside it.
    np.testing.assert_allclose(p_W[on_disc][:, 2], disc[2], atol=2e-3)
    r = np.hypot(p_W[on_disc][:, 0] - disc[0], p_W[on_disc][:, 1] - disc[1])
    assert r.max() < disc[3] + 3e-3
    # The floor is at z = 0 (the bottom of the box): normalised z is 0.
    floor = cv2.erode((label == -1).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert np.abs(x[5][floor]).max() < 1e-3


@pytest.mark.parametrize("mode", ["rgbd", "rgbpoints"])
def test_metric_encoding_does_not_depend_on_the_box_size(mode):
    """The same surface reads the same in a small box and a large one with the same
    floor and centre (the box encoding stretches it with the box)."""
    scene = _scene()
    grow = np.array([0.06, 0.08, 0.05])
    big_lo, big_hi = WORKSPACE_MIN_W - grow * [1, 1, 0], WORKSPACE_MAX_W + grow
    crop = compute_crop(K=scene["K"], X_WC=scene["X_WC"], workspace_min_W=WORKSPACE_MIN_W,
                        workspace_max_W=WORKSPACE_MAX_W, image_width=640, image_height=480)
    disc = encode_mask(scene["label"], crop, size=INPUT_SIZE) == 0
    floor = encode_mask(scene["label"], crop, size=INPUT_SIZE) == -1
    disc, floor = (cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
                   for m in (disc, floor))
    channels = slice(3, None)
    for points, same in (("metric", True), ("box", False)):
        small, _ = _encode(scene, mode, points=points, crop=crop)
        big, _ = encode(scene["rgb"], scene["depth"], mode=mode, K=scene["K"],
                        X_WC=scene["X_WC"], workspace_min_W=big_lo, workspace_max_W=big_hi,
                        crop=crop, points=points)
        if mode == "rgbd":  # the nearest corner moves with the box: compare the disc's step
            steps = [x[3][floor].mean() - x[3][disc].mean() for x in (small, big)]
            assert np.isclose(*steps, rtol=1e-3) == same
        else:
            assert np.allclose(small[channels][:, disc], big[channels][:, disc],
                               atol=1e-5) == same


def test_point_encoding_is_read_from_the_weights_meta():
    assert points_encoding({}) == "box"  # weights from before the choice
    assert points_encoding({"points": "metric"}) == "metric"
    with pytest.raises(ValueError, match="point encoding"):
        _encode(_scene(), "rgbpoints", points="cube")


def test_holes_nan_inf_and_outside_points_are_zero():
    scene = _scene()
    depth = scene["depth"].copy()
    depth[200:230, 300:330] = 0.0
    depth[240:260, 250:270] = np.nan
    depth[300:320, 350:380] = np.inf
    scene["depth"] = depth
    x, crop = _encode(scene, "rgbpoints")
    full = np.zeros((480, 640), np.uint8)
    full[200:230, 300:330] = full[240:260, 250:270] = full[300:320, 350:380] = 1
    holes = encode_mask(full, crop, size=INPUT_SIZE) > 0
    assert np.all(x[3:6][:, holes] == 0.0)
    assert np.all(np.isfinite(x))
    assert np.all(x[:3][:, holes] > 0)  # colour is unaffected
    # Raise the box's floor above the tote floor: floor points are outside and become 0.
    lifted = WORKSPACE_MIN_W + [0, 0, 0.01]
    y, _ = encode(scene["rgb"], depth, mode="rgbpoints", K=scene["K"], X_WC=scene["X_WC"],
                  workspace_min_W=lifted, workspace_max_W=WORKSPACE_MAX_W, crop=crop)
    floor = encode_mask(scene["label"], crop, size=INPUT_SIZE) == -1
    assert np.all(y[3:6][:, floor & ~holes] == 0.0)
    disc = encode_mask(scene["label"], crop, size=INPUT_SIZE) == 0
    assert np.all(y[5][disc & ~holes] > 0.05)  # (0.05 - 0.01) / SPAN_M


@pytest.mark.parametrize("points", ["metric", "box"])
def test_depth_channel_is_normalised_over_the_workspace_depth_range(points):
    scene = _scene()
    scene["depth"][230:250, 310:330] = 0.0
    x, crop = _encode(scene, "rgbd", points=points)
    z_min, z_max = depth_range(X_WC=scene["X_WC"], workspace_min_W=WORKSPACE_MIN_W,
                               workspace_max_W=WORKSPACE_MAX_W)
    assert z_min == pytest.approx(0.7 - 0.12) and z_max == pytest.approx(0.7)
    label = encode_mask(scene["label"], crop, size=INPUT_SIZE)
    disc_z = 0.7 - scene["discs"][0][2]
    inner = cv2.erode((label == 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    d = x[3][inner]
    d = d[d > 0]
    span = SPAN_M if points == "metric" else z_max - z_min
    np.testing.assert_allclose(d, (disc_z - z_min) / span, atol=2e-3)
    full = np.zeros((480, 640), np.uint8)
    full[230:250, 310:330] = 1
    assert np.all(x[3][encode_mask(full, crop, size=INPUT_SIZE) > 0] == 0.0)


def test_backproject_is_eq_1():
    K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    depth = np.full((3, 4), 2.0)
    depth[0, 0] = np.nan
    p = backproject(depth, K=K, u0=10, v0=20)
    u, v = 12, 21
    np.testing.assert_allclose(p[1, 2], 2.0 * np.linalg.solve(K, [u, v, 1.0]))
    assert np.all(np.isnan(p[0, 0]))


def test_mask_target_is_64x64_nearest():
    scene = make_synthetic_scene(np.random.default_rng(3))
    x, target, crop = encode_scene(scene, "rgb")
    assert target.shape == (OUTPUT_SIZE, OUTPUT_SIZE) and target.dtype == np.uint8
    assert set(np.unique(target)) == {0, 1}
    labels = encode_mask(scene["label"], crop)
    assert labels.dtype == np.int32 and set(np.unique(labels)) <= set(range(-1, 10))
    assert np.all(labels[target == 1] >= 0)  # graspable pixels lie on bodies


def test_the_target_is_graspable_only_where_the_camera_saw_depth():
    """A graspable face the sensor returned no depth for (dark, shiny) is no target: a
    candidate there would have no 3-D point."""
    scene = make_synthetic_scene(np.random.default_rng(3))
    _, before, crop = encode_scene(scene, "rgbpoints")
    rows, cols = np.nonzero(before)
    u, v = crop.grid_to_image(rows[0], cols[0])
    blind = dict(scene, depth=scene["depth"].copy())
    blind["depth"][v - 12:v + 13, u - 12:u + 13] = 0.0  # about 3x3 output cells
    _, after, _ = encode_scene(blind, "rgbpoints")
    assert after[rows[0], cols[0]] == 0
    assert after.sum() < before.sum() and np.all(after <= before)
    # Scattered single-pixel dropout (most of each cell still seen) keeps the target.
    sparse = dict(scene, depth=scene["depth"].copy())
    sparse["depth"][::3, ::3] = 0.0
    np.testing.assert_array_equal(encode_scene(sparse, "rgbpoints")[1], before)


def test_bad_inputs_raise():
    scene = _scene()
    with pytest.raises(ValueError, match="unknown input mode"):
        _encode(scene, "rgbx")
    with pytest.raises(ValueError, match="sizes differ"):
        encode(scene["rgb"], scene["depth"][:-1], mode="rgbd", K=scene["K"],
               X_WC=scene["X_WC"], workspace_min_W=WORKSPACE_MIN_W,
               workspace_max_W=WORKSPACE_MAX_W)


def test_dataset_reading_and_its_errors(tmp_path):
    with pytest.raises(PerceptionError, match="index.json") as error:
        read_index(tmp_path)
    assert isinstance(error.value, UserError) and "\n" not in str(error.value)
    data = write_synthetic_dataset(tmp_path / "ds", n_scenes=2, width=160, height=120)
    entries = read_index(data)
    assert [e["split"] for e in entries] == ["train", "train"]
    assert load_scene(data, entries[0])["rgb"].shape == (120, 160, 3)
    np.savez(data / "broken.npz", rgb=np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(PerceptionError, match="broken.npz: depth: missing"):
        load_scene(data, {"file": "broken.npz", "split": "test"})
    (data / "index.json").write_text(json.dumps({"version": 2, "scenes": []}))
    with pytest.raises(PerceptionError, match="version"):
        read_index(data)
