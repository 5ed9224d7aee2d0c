"""The tote and the drop bin: their config, checks, regions and the perception workspace."""

from dataclasses import dataclass, field

import numpy as np
from pydrake.common.schema import Rotation, Transform

from planning.regions import BinRegion
from station.checks import ConfigProblem, positive, rgba


def schema_transform(xyz: list[float], rpy_deg: list[float] | None = None) -> Transform:
    """A Drake schema Transform from a translation (m) and roll-pitch-yaw (degrees)."""
    result = Transform(translation=np.array(xyz, dtype=float))
    if rpy_deg is not None:
        result.rotation = Rotation(value=Rotation.Rpy(deg=np.array(rpy_deg, dtype=float)))
    return result


@dataclass
class BinConfig:
    """An open box welded to the world.

    The bin frame B sits at the centre of its outer bottom face, z up; the inner
    floor is at z = floor_thickness.
    """

    pose: Transform = field(default_factory=lambda: schema_transform([0.30, 0.0, 0.0]))
    inner_size: list[float] = field(default_factory=lambda: [0.22, 0.30])  # x, y (m)
    wall_height: float = 0.10  # above the inner floor (m)
    wall_thickness: float = 0.008
    floor_thickness: float = 0.01
    color: list[float] = field(default_factory=lambda: [0.15, 0.35, 0.75, 1.0])  # RGBA
    # Hydroelastic modulus (Pa) of a compliant bin (a padded drop bin), or None: rigid. A
    # compliant object that hits a rigid floor at 1-2.5 m/s gains energy in about a third of
    # drops with SAP at 4 ms (python -m station.rebound); against a compliant one it does not.
    compliant_modulus: float | None = None


def check_bin_config(config: BinConfig) -> None:
    """Raises ConfigProblem naming the first impossible BinConfig value."""
    if len(config.inner_size) != 2:
        raise ConfigProblem("inner_size", f"expected [x, y] in metres, got {config.inner_size}")
    for i, value in enumerate(config.inner_size):
        positive(f"inner_size[{i}]", value)
    for key in ("wall_height", "wall_thickness", "floor_thickness"):
        positive(key, getattr(config, key))
    rgba("color", config.color)
    if config.compliant_modulus is not None:
        positive("compliant_modulus", config.compliant_modulus)
    if config.pose.base_frame not in (None, "", "world"):
        raise ConfigProblem("pose.base_frame",
                            f"expected the world frame, got {config.pose.base_frame!r}")
    try:
        config.pose.GetDeterministicValue()
    except Exception as e:
        raise ConfigProblem("pose", f"expected a deterministic pose: "
                            f"{str(e).splitlines()[0]}") from None


def bin_region(config: BinConfig) -> BinRegion:
    """The planning-side region of a bin of the scenario."""
    return BinRegion(X_WB=config.pose.GetDeterministicValue(),
                     inner_size=(config.inner_size[0], config.inner_size[1]),
                     floor_z=config.floor_thickness,
                     rim_z=config.floor_thickness + config.wall_height)


def workspace_box(tote: BinConfig) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) world corners of what the camera-based detectors look at: the tote's
    inner volume from its floor to the pile height above its rim (the bin region's)."""
    return bin_region(tote).bounding_box_W()


def _outer_box_corners_W(config: BinConfig) -> np.ndarray:
    """The 8 corners (8, 3) of the bin's outer box (walls and floor) in the world."""
    hx = config.inner_size[0] / 2 + config.wall_thickness
    hy = config.inner_size[1] / 2 + config.wall_thickness
    top = config.floor_thickness + config.wall_height
    X_WB = config.pose.GetDeterministicValue()
    corners_B = np.array([(sx * hx, sy * hy, z) for sx in (-1, 1) for sy in (-1, 1)
                          for z in (0.0, top)])
    return (X_WB.rotation().matrix() @ corners_B.T).T + X_WB.translation()


def bins_overlap_m(a: BinConfig, b: BinConfig) -> float:
    """How far (m) two bins' outer boxes pass into each other: the least overlap of
    their corners' projections over the boxes' face normals (a separating-axis test;
    0 where some axis separates them). Exact for bins turned about z only; for tilted
    ones it can report a small overlap where an edge-to-edge axis would separate them."""
    corners = [_outer_box_corners_W(c) for c in (a, b)]
    axes = [c.pose.GetDeterministicValue().rotation().matrix().T for c in (a, b)]
    overlap = np.inf
    for axis in np.vstack(axes):  # Each box's three face normals in the world.
        (lo_a, hi_a), (lo_b, hi_b) = ((p.min(), p.max()) for p in (c @ axis for c in corners))
        overlap = min(overlap, min(hi_a, hi_b) - max(lo_a, lo_b))
    return max(0.0, float(overlap))
