"""perception.capture_files: intrinsics, poses and depth in the forms cameras write them."""

import json

import cv2
import numpy as np
import pytest
import yaml

from perception.capture_files import read_depth, read_intrinsics, read_pose
from perception.errors import PerceptionError
from perception.predict import main

K = np.array([[615.2, 0.0, 320.5], [0.0, 614.8, 241.3], [0.0, 0.0, 1.0]])
X_WC = np.array([[1.0, 0.0, 0.0, 0.1], [0.0, -1.0, 0.0, 0.2], [0.0, 0.0, -1.0, 0.7],
                 [0.0, 0.0, 0.0, 1.0]])
FX, FY, CX, CY = K[0, 0], K[1, 1], K[0, 2], K[1, 2]


@pytest.mark.parametrize("name, text", [
    ("K.txt", "\n".join(" ".join(str(v) for v in row) for row in K)),
    ("K_line.txt", " ".join(str(v) for v in K.ravel())),
    ("K_commas.txt", ", ".join(str(v) for v in K.ravel())),
    ("K_four.txt", f"{FX} {FY} {CX} {CY}"),
    ("K.json", json.dumps(K.tolist())),
    ("K_flat.json", json.dumps(K.ravel().tolist())),
    ("K_key.json", json.dumps({"K": K.tolist()})),
    ("K_open3d.json", json.dumps({"width": 640, "height": 480,
                                  "intrinsic_matrix": K.T.ravel().tolist()})),
    ("K_realsense.json", json.dumps({"fx": FX, "fy": FY, "ppx": CX, "ppy": CY,
                                     "width": 640})),
    ("K_named.json", json.dumps({"intrinsics": {"fx": FX, "fy": FY, "cx": CX, "cy": CY}})),
    # Per stream, as a RealSense dump: the colour camera's (the depth is registered to it).
    ("K_streams.json", json.dumps({
        "depth": {"fx": 385.0, "fy": 385.0, "ppx": 320.0, "ppy": 240.0},
        "color": {"fx": FX, "fy": FY, "ppx": CX, "ppy": CY, "model": "Brown Conrady"}})),
    ("K_ros.yaml", yaml.safe_dump({"image_width": 640, "camera_matrix": {
        "rows": 3, "cols": 3, "data": K.ravel().tolist()}})),
    ("K_ros2.yaml", yaml.safe_dump({"k": K.ravel().tolist()})),
    ("K_opencv.yml", "%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n"
     f"   dt: d\n   data: [ {', '.join(str(v) for v in K.ravel())} ]\n"
     "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
     "   data: [ 0., 0., 0., 0., 0. ]\n"),
    ("K_commented.txt", "# fx, 0, cx / 0, fy, cy / 0, 0, 1\n"
     + "\n".join(" ".join(str(v) for v in row) for row in K)),
])
def test_every_form_of_the_intrinsics_reads_as_the_same_matrix(tmp_path, name, text):
    (tmp_path / name).write_text(text)
    assert np.allclose(read_intrinsics(str(tmp_path / name)), K)


@pytest.mark.parametrize("name, text", [
    ("X.txt", "\n".join(" ".join(str(v) for v in row) for row in X_WC)),
    ("X_line.txt", " ".join(str(v) for v in X_WC.ravel())),
    ("X.json", json.dumps({"X_WC": X_WC.tolist()})),
    ("X.yaml", yaml.safe_dump({"pose": X_WC.ravel().tolist()})),
])
def test_every_form_of_the_pose_reads_as_the_same_matrix(tmp_path, name, text):
    (tmp_path / name).write_text(text)
    assert np.allclose(read_pose(str(tmp_path / name)), X_WC)


@pytest.mark.parametrize("text, expected", [
    ("1 2 3\n4 5 6", "3x3"),
    ('{"focal": 600}', "fx, fy, cx, cy"),
    ('{"K": [[1, 2], [3]]}', "numbers"),
    ("[1, 2, 3, NaN, 5, 6, 7, 8, 9]", "finite"),
    ("not numbers", "cannot read"),
    ("", "empty"),
])
def test_bad_intrinsics_name_the_file_and_what_was_expected(tmp_path, text, expected):
    path = tmp_path / ("K.json" if text.startswith(("{", "[")) else "K.txt")
    if not text:
        path = tmp_path / "K.yaml"  # YAML reads an empty file as a document of nothing.
    path.write_text(text)
    with pytest.raises(PerceptionError, match=expected) as error:
        read_intrinsics(str(path))
    assert str(path) in str(error.value) and "--intrinsics" in str(error.value)


def test_depth_reads_from_a_png_a_float_tiff_and_a_npy_alike(tmp_path):
    depth_mm = np.arange(12, dtype=np.uint16).reshape(3, 4) * 100
    cv2.imwrite(str(tmp_path / "d.png"), depth_mm)
    cv2.imwrite(str(tmp_path / "d.tiff"), depth_mm.astype(np.float32))
    np.save(tmp_path / "d.npy", depth_mm.astype(np.float32))
    for name in ("d.png", "d.tiff", "d.npy"):
        depth = read_depth(str(tmp_path / name))
        assert depth.dtype == np.float32 and np.array_equal(depth, depth_mm)
    np.save(tmp_path / "rgb.npy", np.zeros((3, 4, 3)))
    with pytest.raises(PerceptionError, match="one-channel"):
        read_depth(str(tmp_path / "rgb.npy"))


def test_predict_takes_a_realsense_json_and_a_npy_depth(tmp_path):
    """The CLI on a synthetic capture whose K is a RealSense-style JSON and depth a .npy:
    the same candidates as with the 3x3 text and the 16-bit PNG."""
    from tests.test_predict import _capture, _write_capture

    rgb, depth, K_true, _ = _capture()
    _write_capture(tmp_path, rgb, depth, K_true)
    np.save(tmp_path / "d.npy", np.round(depth * 1000).astype(np.uint16))
    (tmp_path / "K.json").write_text(json.dumps({
        "fx": K_true[0, 0], "fy": K_true[1, 1], "ppx": K_true[0, 2], "ppy": K_true[1, 2]}))
    results = []
    for depth_file, k_file in (("d.png", "K.txt"), ("d.npy", "K.json")):
        out = tmp_path / depth_file
        assert main(["--color", str(tmp_path / "c.png"), "--depth", str(tmp_path / depth_file),
                     "--depth-scale", "0.001", "--intrinsics", str(tmp_path / k_file),
                     "--out", str(out) + "_out"]) == 0
        results.append(json.loads((tmp_path / (depth_file + "_out") / "candidates.json")
                                  .read_text())["candidates"])
    assert results[0] and results[0] == results[1]


def test_a_calibration_written_by_opencv_reads_as_its_matrix(tmp_path):
    path = tmp_path / "calibration.yml"
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("camera_matrix", K)
    storage.write("distortion_coefficients", np.zeros((1, 5)))
    storage.release()
    assert np.allclose(read_intrinsics(str(path)), K)
