"""Readers of a real capture's files: the intrinsics, the camera pose and the depth image,
in the forms RGB-D cameras and datasets write them.

Intrinsics K (``read_intrinsics``):

- text: the 3x3 matrix, its 9 values on one line, or ``fx fy cx cy``;
- JSON or YAML: the matrix itself (3x3 or 9 values), or a mapping holding it under
  ``K``, ``k``, ``camera_matrix``, ``intrinsic_matrix`` or ``intrinsics`` (a ROS or
  OpenCV ``{rows, cols, data}`` block included, and OpenCV's own ``%YAML:1.0``
  calibration files), or ``fx``, ``fy`` and ``cx``, ``cy`` (``ppx``, ``ppy`` as the
  RealSense SDK names them).

Nine values are read row by row (``fx 0 cx 0 fy cy 0 0 1``) unless they are the
transpose (``fx 0 0 0 fy 0 cx cy 1``, Open3D's column-major ``intrinsic_matrix``):
the row that is ``0 0 1`` tells which.

Pose X_WC (``read_pose``): text or JSON/YAML, the 4x4 matrix or its 16 values row by
row, bare or under ``X_WC``, ``pose`` or ``T``.

Depth (``read_depth``): a one-channel image OpenCV reads (16-bit PNG, float TIFF) or
a 2-D ``.npy`` array, in the caller's units (``--depth-scale`` makes metres).

Every problem raises :class:`PerceptionError` naming the file and the option.
"""

import json
from pathlib import Path

import cv2
import numpy as np
import yaml

from perception.errors import PerceptionError

_MATRIX_KEYS = ("K", "k", "camera_matrix", "intrinsic_matrix", "intrinsics")
# A file of several streams' intrinsics (RealSense: "color" and "depth"): the colour
# camera's, which the depth is registered to.
_STREAM_KEYS = ("color", "colour", "rgb", "color_intrinsics", "rgb_intrinsics")
_POSE_KEYS = ("X_WC", "pose", "T")


def read_intrinsics(path: str, *, key: str = "--intrinsics") -> np.ndarray:
    """The 3x3 intrinsic matrix K in a text, JSON or YAML file (forms in the module doc)."""
    data = _load(path, key)
    if isinstance(data, dict):
        data = _intrinsics_from_mapping(data, path=path, key=key)
    values = _as_array(data, path=path, key=key)
    if values.shape == (4,):  # fx fy cx cy
        fx, fy, cx, cy = values.ravel()
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if values.size != 9 or values.ndim not in (1, 2) or (values.ndim == 2
                                                         and values.shape != (3, 3)):
        raise PerceptionError(f"expected a 3x3 matrix, 9 values or fx fy cx cy, got shape "
                              f"{values.shape}", path=path, key=key)
    K = values.reshape(3, 3)
    if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-6) and np.allclose(
            K[:, 2], [0.0, 0.0, 1.0], atol=1e-6):
        K = K.T  # Column-major (Open3D): the principal point is in the last row.
    return K


def read_pose(path: str, *, key: str = "--pose") -> np.ndarray:
    """The 4x4 camera pose X_WC in a text, JSON or YAML file (forms in the module doc)."""
    data = _load(path, key)
    if isinstance(data, dict):
        found = next((data[name] for name in _POSE_KEYS if name in data), None)
        if found is None:
            raise PerceptionError(f"expected a 4x4 matrix or one of the keys "
                                  f"{', '.join(_POSE_KEYS)}", path=path, key=key)
        data = found
    values = _as_array(data, path=path, key=key)
    if values.size != 16 or values.ndim not in (1, 2) or (values.ndim == 2
                                                          and values.shape != (4, 4)):
        raise PerceptionError(f"expected a 4x4 matrix (16 values), got shape {values.shape}",
                              path=path, key=key)
    return values.reshape(4, 4)


def read_depth(path: str, *, key: str = "--depth") -> np.ndarray:
    """A depth image as float32 (H, W) in the file's own units."""
    file = Path(path)
    if not file.is_file():
        raise PerceptionError("file not found", path=path, key=key)
    if file.suffix.lower() == ".npy":
        try:
            depth = np.load(file, allow_pickle=False)
        except (ValueError, OSError) as error:
            raise PerceptionError(f"cannot read a .npy array ({str(error).splitlines()[0]})",
                                  path=path, key=key) from None
    else:
        depth = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
        if depth is None:
            raise PerceptionError("not an image OpenCV can read", path=path, key=key)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.number):
        raise PerceptionError(f"expected a one-channel depth image, got shape {depth.shape} "
                              f"of {depth.dtype}", path=path, key=key)
    return depth.astype(np.float32)


def _load(path: str, key: str):
    """The file's contents: parsed JSON or YAML, or the numbers of a text file."""
    file = Path(path)
    if not file.is_file():
        raise PerceptionError("file not found", path=path, key=key)
    try:
        text = file.read_text()
        if not text.strip():
            data = None
        elif file.suffix.lower() == ".json":
            data = json.loads(text)
        elif file.suffix.lower() in (".yaml", ".yml"):
            data = _load_yaml(text)
        else:
            data = np.loadtxt(file, dtype=float, delimiter=_delimiter(text))
    except (ValueError, OSError, yaml.YAMLError) as error:
        raise PerceptionError(f"cannot read a matrix ({str(error).splitlines()[0]})",
                              path=path, key=key) from None
    if data is None:  # An empty file, or a YAML document of nothing.
        raise PerceptionError("the file is empty (expected a matrix)", path=path, key=key)
    return data


def _delimiter(text: str) -> str | None:
    """',' for comma-separated numbers, else None (any whitespace); comments do not count."""
    lines = [line.split("#")[0] for line in text.splitlines()]
    return "," if any("," in line for line in lines) else None


class _CalibrationLoader(yaml.SafeLoader):
    """YAML as calibration tools write it: OpenCV's ``!!opencv-matrix`` blocks read as
    mappings (their ``data`` is the matrix)."""


_CalibrationLoader.add_constructor(
    "tag:yaml.org,2002:opencv-matrix",
    lambda loader, node: loader.construct_mapping(node, deep=True))


def _load_yaml(text: str):
    # OpenCV's FileStorage writes a "%YAML:1.0" directive that YAML itself does not accept.
    if text.startswith("%YAML:"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
    return yaml.load(text, Loader=_CalibrationLoader)  # noqa: S506 (a SafeLoader)


def _intrinsics_from_mapping(data: dict, *, path: str, key: str):
    for name in _MATRIX_KEYS:
        if name in data:
            found = data[name]
            if isinstance(found, dict):
                if "data" in found:  # ROS / OpenCV: {rows: 3, cols: 3, data: [...]}
                    return found["data"]
                return _intrinsics_from_mapping(found, path=path, key=key)
            return found
    cx, cy = data.get("cx", data.get("ppx")), data.get("cy", data.get("ppy"))
    if all(value is not None for value in (data.get("fx"), data.get("fy"), cx, cy)):
        return [data["fx"], data["fy"], cx, cy]
    for name in _STREAM_KEYS:
        if isinstance(data.get(name), dict):
            return _intrinsics_from_mapping(data[name], path=path, key=key)
    raise PerceptionError(f"expected a 3x3 matrix, one of the keys {', '.join(_MATRIX_KEYS)}, "
                          f"fx, fy, cx, cy, or those under {', '.join(_STREAM_KEYS)}",
                          path=path, key=key)


def _as_array(data, *, path: str, key: str) -> np.ndarray:
    try:
        values = np.asarray(data, dtype=float)
    except (ValueError, TypeError):
        raise PerceptionError("expected numbers", path=path, key=key) from None
    if not np.all(np.isfinite(values)):
        raise PerceptionError("expected finite numbers", path=path, key=key)
    return values
