"""The scene file format of a dataset: one compressed ``.npz`` per scene, written atomically.

Station-side generators (``station.datagen``) write these files; perception's
training and evaluation read them (see :mod:`perception.encoding` for the index
and the arrays a detector trains on).
"""

import os
import tempfile
import zipfile
from pathlib import Path

import cv2
import numpy as np

from perception.errors import PerceptionError

FORMAT_VERSION = 1
SCENARIO_SNAPSHOT = "scenario.yaml"  # the copy of the scenario a dataset is made from
SCENE_KEYS = ("rgb", "depth", "depth_ground_truth", "label", "mask", "K", "X_WC",
              "workspace_min_W", "workspace_max_W", "seed", "object_poses", "object_specs")


def object_family(record: dict) -> str:
    """An object's family from its saved spec (a scene's ``objects_json`` entry): its
    "family", else its spec class's name (CylinderSpec -> cylinder)."""
    if record.get("family"):
        return str(record["family"])
    name = str(record.get("class", "CylinderSpec"))
    return name.removesuffix("Spec").lower() or "cylinder"


def scene_id(index: int) -> str:
    return f"scene_{index:05d}"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> int:
    """Writes a compressed .npz atomically (temporary file + os.replace); returns its bytes."""
    path = Path(path)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.stem}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.chmod(temporary, 0o666 & ~_umask())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path.stat().st_size


def write_text(path: Path, text: str) -> None:
    """Writes a text file atomically."""
    path = Path(path)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "w") as f:
            f.write(text)
        os.chmod(temporary, 0o666 & ~_umask())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def read_scene(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of one scene file."""
    path = Path(path)
    try:
        with np.load(path) as npz:
            return {key: npz[key] for key in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile) as error:
        raise PerceptionError(f"cannot read the scene ({error})", path=str(path)) from None


def scene_complete(path: Path) -> bool:
    """Whether a scene file is there with all its arrays (reads the zip directory only)."""
    if not path.is_file():
        return False
    try:
        with np.load(path) as npz:
            return all(key in npz.files for key in SCENE_KEYS)
    except (OSError, ValueError, zipfile.BadZipFile):
        return False


def example_image(scene: dict[str, np.ndarray]) -> np.ndarray:
    """RGB, the graspable mask over the RGB, and the noisy depth (holes black), side by side.

    In the middle panel everything but the graspable region is dimmed and the
    region is outlined in yellow. Returns an RGB uint8 image (H, 3 W, 3).
    """
    rgb = scene["rgb"]
    positive = scene["mask"] > 0
    overlay = (0.3 * rgb).astype(np.uint8)
    overlay[positive] = rgb[positive]
    contours, _ = cv2.findContours(positive.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(overlay, contours, -1, (255, 230, 0), 1)
    depth = scene["depth"]
    valid = depth > 0
    preview = np.zeros_like(rgb)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        scaled = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
        preview = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
        preview = cv2.cvtColor(preview, cv2.COLOR_BGR2RGB)
        preview[~valid] = 0
    return np.hstack([rgb, overlay, preview])
