"""Bins and cylinder clutter, generated as SDF from the scenario.

Cylinders get the analytic mass properties of a solid cylinder; their initial
poses are sampled in layers above the tote so that no two overlap at release.
"""

from dataclasses import dataclass, field

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw

from station.bins import BinConfig
from station.checks import ConfigProblem, non_negative, positive, rgba, value_range

# Compliant hydroelastic cylinders against rigid bins: stable stacks at 4 ms steps with SAP
# (point contact between cylinders jitters and creeps; see the foundation's closing note).
HYDRO_MODULUS = 5e6  # Pa
HC_DISSIPATION = 5.0  # s/m
MESH_HINT = 1.0  # mesh resolution as a multiple of the radius: coarse is fast


@dataclass
class ClutterConfig:
    """Solid cylinders of random size, mass and colour dropped into the tote."""

    count: int = 10
    radius_range: list[float] = field(default_factory=lambda: [0.020, 0.035])  # m
    length_range: list[float] = field(default_factory=lambda: [0.040, 0.120])  # m
    mass_range: list[float] = field(default_factory=lambda: [0.020, 0.150])  # kg
    colors: list[list[float]] = field(default_factory=lambda: [
        [0.90, 0.20, 0.20, 1.0], [0.20, 0.75, 0.30, 1.0], [0.95, 0.80, 0.20, 1.0],
        [0.95, 0.50, 0.10, 1.0], [0.60, 0.30, 0.80, 1.0], [0.20, 0.70, 0.85, 1.0],
        [0.95, 0.95, 0.95, 1.0], [0.85, 0.40, 0.60, 1.0]])
    # Release height of the lowest layer of objects above the tote floor (m); the
    # other layers stack above it without overlap.
    drop_height: float = 0.01
    # Simulated time for the dropped clutter to come to rest (s).
    settle_time: float = 2.0
    # Terminal falling speed while settling (m/s): a drag pours the objects in
    # gently and switches off at settle_time.
    drop_speed_limit: float = 1.0
    friction: float = 0.6  # Coulomb friction coefficient of the cylinders


def check_clutter_config(config: ClutterConfig, *, tote: BinConfig) -> None:
    """Raises ConfigProblem naming the first impossible ClutterConfig value."""
    if config.count < 0:
        raise ConfigProblem("count", f"expected a count >= 0, got {config.count}")
    value_range("radius_range", config.radius_range, low=1e-3)
    value_range("length_range", config.length_range, low=1e-3)
    value_range("mass_range", config.mass_range, low=1e-4)
    if not config.colors:
        raise ConfigProblem("colors", "expected at least one RGBA colour")
    for i, color in enumerate(config.colors):
        rgba(f"colors[{i}]", color)
    non_negative("drop_height", config.drop_height)
    non_negative("settle_time", config.settle_time)
    positive("drop_speed_limit", config.drop_speed_limit)
    positive("friction", config.friction)
    if 2 * config.radius_range[1] > min(tote.inner_size):
        raise ConfigProblem("radius_range", f"expected cylinders narrower than the tote "
                            f"{tote.inner_size}, got a radius up to {config.radius_range[1]}")


@dataclass
class CylinderSpec:
    """One generated cylinder: its size, mass and colour."""

    name: str
    radius: float
    length: float
    mass: float
    rgba: tuple[float, float, float, float]

    def inertia_diagonal(self) -> tuple[float, float, float]:
        """Principal moments about the centre of mass (kg·m²), z along the axis."""
        m, r, h = self.mass, self.radius, self.length
        transverse = m * (3 * r**2 + h**2) / 12
        return transverse, transverse, m * r**2 / 2

    def bounding_radius(self) -> float:
        return float(np.hypot(self.radius, self.length / 2))


def _rgba(color: list[float]) -> tuple[float, float, float, float]:
    return (color[0], color[1], color[2], color[3] if len(color) > 3 else 1.0)


def _box_xml(name: str, size: tuple[float, float, float], xyz: tuple[float, float, float],
             rgba: str, friction: float, *,
             collision: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
             ) -> str:
    """A box visual, and a collision box (by default the same, else (size, xyz))."""
    (sx, sy, sz), (x, y, z) = size, xyz
    (cx, cy, cz), (px, py, pz) = collision or (size, xyz)
    return f"""
      <visual name="{name}_visual"><pose>{x} {y} {z} 0 0 0</pose>
        <geometry><box><size>{sx} {sy} {sz}</size></box></geometry>
        <material><diffuse>{rgba}</diffuse></material></visual>
      <collision name="{name}"><pose>{px} {py} {pz} 0 0 0</pose>
        <geometry><box><size>{cx} {cy} {cz}</size></box></geometry>
        <drake:proximity_properties>
          <drake:rigid_hydroelastic/>
          <drake:mu_dynamic>{friction}</drake:mu_dynamic>
          <drake:mu_static>{friction}</drake:mu_static>
        </drake:proximity_properties></collision>"""


# Collision boxes of the bins are thicker than they look, on their outer side, so
# that fast-moving objects cannot tunnel through a thin floor or wall in one step.
_FLOOR_PADDING = 0.04
_WALL_PADDING = 0.01


def bin_sdf(name: str, config: BinConfig, *, friction: float = 0.5) -> str:
    """An open box: a floor and four walls, frame at the centre of the outer bottom."""
    ix, iy = config.inner_size
    t, f, h = config.wall_thickness, config.floor_thickness, config.wall_height
    ox, oy = ix + 2 * t, iy + 2 * t
    pad = _WALL_PADDING
    wall_z = f + h / 2
    rgba = " ".join(str(c) for c in _rgba(config.color))

    def wall(label: str, axis: int, sign: int) -> str:
        inner = (ix, iy)[axis] / 2
        span = oy if axis == 0 else ix
        size = [t, span, h] if axis == 0 else [span, t, h]
        padded = [t + pad, span, h] if axis == 0 else [span, t + pad, h]
        centre, padded_centre = [0.0, 0.0, wall_z], [0.0, 0.0, wall_z]
        centre[axis] = sign * (inner + t / 2)
        padded_centre[axis] = sign * (inner + (t + pad) / 2)
        return _box_xml(label, tuple(size), tuple(centre), rgba, friction,
                        collision=(tuple(padded), tuple(padded_centre)))

    parts = [
        _box_xml("floor", (ox, oy, f), (0, 0, f / 2), rgba, friction,
                 collision=((ox, oy, f + _FLOOR_PADDING), (0, 0, (f - _FLOOR_PADDING) / 2))),
        wall("wall_px", 0, 1), wall("wall_nx", 0, -1),
        wall("wall_py", 1, 1), wall("wall_ny", 1, -1),
    ]
    return f"""<?xml version="1.0"?>
<sdf version="1.9" xmlns:drake="http://drake.mit.edu">
  <model name="{name}">
    <link name="{name}_body">{"".join(parts)}
    </link>
  </model>
</sdf>"""


def cylinder_sdf(spec: CylinderSpec, *, friction: float) -> str:
    """A free solid cylinder with analytic inertia, its axis along the body z."""
    ixx, iyy, izz = spec.inertia_diagonal()
    rgba = " ".join(f"{c:.3f}" for c in spec.rgba)
    geometry = (f"<geometry><cylinder><radius>{spec.radius}</radius>"
                f"<length>{spec.length}</length></cylinder></geometry>")
    return f"""<?xml version="1.0"?>
<sdf version="1.9" xmlns:drake="http://drake.mit.edu">
  <model name="{spec.name}">
    <link name="{spec.name}">
      <inertial><mass>{spec.mass}</mass>
        <inertia><ixx>{ixx}</ixx><iyy>{iyy}</iyy><izz>{izz}</izz>
          <ixy>0</ixy><ixz>0</ixz><iyz>0</iyz></inertia></inertial>
      <visual name="visual">{geometry}
        <material><diffuse>{rgba}</diffuse></material></visual>
      <collision name="collision">{geometry}
        <drake:proximity_properties>
          <drake:compliant_hydroelastic/>
          <drake:hydroelastic_modulus>{HYDRO_MODULUS}</drake:hydroelastic_modulus>
          <drake:mesh_resolution_hint>{spec.radius * MESH_HINT}</drake:mesh_resolution_hint>
          <drake:hunt_crossley_dissipation>{HC_DISSIPATION}</drake:hunt_crossley_dissipation>
          <drake:mu_dynamic>{friction}</drake:mu_dynamic>
          <drake:mu_static>{friction}</drake:mu_static>
        </drake:proximity_properties></collision>
    </link>
  </model>
</sdf>"""


def sample_cylinders(config: ClutterConfig, rng: np.random.Generator) -> list[CylinderSpec]:
    """Draws ``config.count`` cylinders uniformly from the scenario's ranges."""
    specs = []
    for i in range(config.count):
        specs.append(CylinderSpec(
            name=f"cylinder_{i:02d}",
            radius=float(rng.uniform(*config.radius_range)),
            length=float(rng.uniform(*config.length_range)),
            mass=float(rng.uniform(*config.mass_range)),
            rgba=_rgba(config.colors[int(rng.integers(len(config.colors)))])))
    return specs


def sample_drop_poses(specs: list[CylinderSpec], *, tote: BinConfig, drop_height: float,
                      rng: np.random.Generator, tries: int = 30) -> list[RigidTransform]:
    """Random release poses in and over the tote, in layers so that nothing overlaps.

    Each object gets a random orientation and a random x-y that keeps its
    bounding sphere inside the tote's walls. The first layer starts
    ``drop_height`` above the tote floor; when an object fits nowhere on the
    current layer it starts a new layer above. Short falls keep impacts gentle,
    so the compliant contact stays stable at the plant's time step.
    """
    X_WT = tote.pose.GetDeterministicValue()
    gap = 0.005
    poses: list[RigidTransform] = []
    layer: list[tuple[np.ndarray, float]] = []
    layer_base = tote.floor_thickness + drop_height
    layer_top = layer_base
    for spec in specs:
        r = spec.bounding_radius()
        half = np.maximum(np.array(tote.inner_size) / 2 - r - gap, 0.0)
        placed = None
        for _ in range(tries):
            xy = rng.uniform(-half, half)
            if all(np.linalg.norm(xy - other) > r + other_r + gap for other, other_r in layer):
                placed = xy
                break
        if placed is None:
            layer_base, layer = layer_top + gap, []
            placed = rng.uniform(-half, half)
        z = layer_base + r
        layer.append((placed, r))
        layer_top = max(layer_top, z + r)
        rpy = RollPitchYaw(*rng.uniform(-np.pi, np.pi, size=3))
        poses.append(X_WT @ RigidTransform(rpy, [placed[0], placed[1], z]))
    return poses
