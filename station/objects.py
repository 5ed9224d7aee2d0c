"""Bins and the clutter of objects, generated as SDF from the scenario.

The clutter is a mix of object families (:data:`FAMILIES`): solid primitives
with analytic mass properties (cylinder, box, sphere, ellipsoid, capsule),
procedural convex meshes made with trimesh from the scenario's seed, and a
user's own mesh file (inertia from trimesh, collision as its convex hull).
Initial poses are sampled in layers above the tote so that no two overlap at
release.
"""

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import Parser

from station.bins import BinConfig
from station.checks import ConfigProblem, non_negative, one_of, positive, rgba, value_range

# Compliant hydroelastic cylinders against rigid bins: stable stacks at 4 ms steps with SAP
# (point contact between cylinders jitters and creeps; see the foundation's closing note).
HYDRO_MODULUS = 5e6  # Pa
HC_DISSIPATION = 5.0  # s/m
MESH_HINT = 1.0  # mesh resolution as a multiple of the radius: coarse is fast


FAMILIES = ("cylinder", "box", "sphere", "ellipsoid", "capsule", "procedural", "mesh")
# A count no tote needs: each object costs contact and seal-test time in every step.
MAX_OBJECT_COUNT = 200


@dataclass
class FamilyConfig:
    """One family of the clutter mix and its share of ``clutter.count``.

    Sizes in metres: ``radius_range`` and ``length_range`` for a cylinder or a
    capsule (the length of the straight part), ``radius_range`` for a sphere,
    each semi-axis of an ellipsoid and each side of a box (drawn from
    ``size_range``), and the overall height of a procedural solid
    (``size_range``). A ``mesh`` is the user's OBJ or STL ``file`` (relative to
    the scenario file, then to the working directory), times ``scale``.
    """

    family: str = "cylinder"  # one of FAMILIES
    share: float = 1.0  # relative share of clutter.count
    radius_range: list[float] = field(default_factory=lambda: [0.020, 0.035])  # m
    length_range: list[float] = field(default_factory=lambda: [0.040, 0.120])  # m
    size_range: list[float] = field(default_factory=lambda: [0.030, 0.080])  # m
    mass_range: list[float] = field(default_factory=lambda: [0.020, 0.150])  # kg
    # kg/m³; when given, each object's mass is its volume times a density drawn here
    # (mass_range is then not used).
    density_range: list[float] = field(default_factory=list)
    colors: list[list[float]] = field(default_factory=list)  # RGBA; empty: clutter.colors
    friction: float = 0.0  # Coulomb coefficient; 0 means clutter.friction
    # Procedural kinds to draw from (the default leaves out the flat "puck").
    kinds: list[str] = field(default_factory=lambda: ["bottle", "jar", "bevelled_box",
                                                      "convex_hull"])
    file: str = ""  # mesh family: an OBJ or STL file
    scale: float = 1.0  # mesh family: the file's units to metres


@dataclass
class ClutterConfig:
    """Objects of random size, mass and colour dropped into the tote.

    Without ``families``, the clutter is solid cylinders drawn from the ranges
    below (the paper's setting). With ``families``, ``count`` is split among
    them by their shares, and the ranges below are not used.
    """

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
    friction: float = 0.6  # Coulomb friction coefficient of the objects
    families: list[FamilyConfig] = field(default_factory=list)


def check_clutter_config(config: ClutterConfig, *, tote: BinConfig,
                         scenario_path: str = "") -> None:
    """Raises ConfigProblem naming the first impossible ClutterConfig value."""
    if not 0 <= config.count <= MAX_OBJECT_COUNT:
        raise ConfigProblem("count", f"expected a count in 0..{MAX_OBJECT_COUNT} (more objects "
                            f"than any tote holds), got {config.count}")
    for i, family in enumerate(config.families):
        try:
            _check_family(family, tote=tote, scenario_path=scenario_path)
        except ConfigProblem as problem:
            raise ConfigProblem(f"families[{i}].{problem.key}", problem.message) from None
    if config.families and not sum(f.share for f in config.families) > 0:
        raise ConfigProblem("families", "expected at least one family with a share > 0")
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
    packed, holds = packed_volume(config), tote_volume(tote)
    if packed > holds:
        raise ConfigProblem("count", f"expected clutter that fits in the tote: {config.count} "
                            f"objects pack to about {packed * 1e3:.1f} L, the tote holds "
                            f"{holds * 1e3:.1f} L up to its rim (lower the count or enlarge "
                            "bin.inner_size / bin.wall_height)")


# Loose random packing of rigid objects fills about this fraction of the volume they take.
PACKING_FRACTION = 0.5


def tote_volume(tote: BinConfig) -> float:
    """The tote's inner volume up to its rim (m³)."""
    return float(tote.inner_size[0] * tote.inner_size[1] * tote.wall_height)


def packed_volume(config: ClutterConfig) -> float:
    """The expected bulk volume of the clutter once poured (m³): the mean solid volume of
    each family's objects, over the packing fraction."""
    if not config.families:
        families, counts = [FamilyConfig(radius_range=config.radius_range,
                                         length_range=config.length_range)], [config.count]
    else:
        families, counts = config.families, family_counts(config)
    solid = sum(n * _mean_volume(f) for f, n in zip(families, counts, strict=True))
    return solid / PACKING_FRACTION


def _mean_volume(family: FamilyConfig) -> float:
    """The expected solid volume of one object of the family (m³), from its ranges."""
    def mean_power(values: list[float], k: int) -> float:  # E[x^k], x uniform in the range
        lo, hi = values
        return lo**k if hi - lo < 1e-12 else (hi**(k + 1) - lo**(k + 1)) / ((k + 1) * (hi - lo))

    r2, r3 = mean_power(family.radius_range, 2), mean_power(family.radius_range, 3)
    length = mean_power(family.length_range, 1)
    side = mean_power(family.size_range, 1)
    kind = family.family
    if kind == "cylinder":
        return math.pi * r2 * length
    if kind == "capsule":
        return math.pi * r2 * length + 4 / 3 * math.pi * r3
    if kind in ("sphere", "ellipsoid"):
        return 4 / 3 * math.pi * (r3 if kind == "sphere" else mean_power(family.radius_range, 1)**3)
    if kind == "box":
        return side**3
    if kind == "procedural":  # Solids about half as wide as tall: about a quarter of the cube.
        return 0.25 * mean_power(family.size_range, 3)
    from station.shapes import load_user_mesh  # A mesh family: its file is checked already.
    return float(load_user_mesh(family.file, scale=family.scale).volume)


def _check_family(family: FamilyConfig, *, tote: BinConfig, scenario_path: str) -> None:
    one_of("family", family.family, FAMILIES)
    non_negative("share", family.share)
    value_range("radius_range", family.radius_range, low=1e-3)
    value_range("length_range", family.length_range, low=0.0)
    value_range("size_range", family.size_range, low=2e-3)
    value_range("mass_range", family.mass_range, low=1e-4)
    if family.density_range:
        value_range("density_range", family.density_range, low=1.0)
    for i, color in enumerate(family.colors):
        rgba(f"colors[{i}]", color)
    non_negative("friction", family.friction)
    widest = {"cylinder": 2 * family.radius_range[1], "sphere": 2 * family.radius_range[1],
              "capsule": 2 * family.radius_range[1], "ellipsoid": 2 * family.radius_range[1],
              "box": family.size_range[1], "procedural": family.size_range[1]}
    if widest.get(family.family, 0.0) > min(tote.inner_size):
        raise ConfigProblem("size_range" if family.family in ("box", "procedural")
                            else "radius_range",
                            f"expected objects narrower than the tote {tote.inner_size}")
    if family.family == "procedural":
        from station.shapes import PROCEDURAL_KINDS
        if not family.kinds:
            raise ConfigProblem("kinds", f"expected some of: {', '.join(PROCEDURAL_KINDS)}")
        for i, kind in enumerate(family.kinds):
            one_of(f"kinds[{i}]", kind, PROCEDURAL_KINDS)
    if family.family == "mesh":
        from station.shapes import bounding_radius, load_user_mesh
        if not family.file:
            raise ConfigProblem("file", "expected an OBJ or STL file for the mesh family")
        mesh = load_user_mesh(resolve_mesh_file(family.file, scenario_path),
                              scale=family.scale)
        if 2 * bounding_radius(mesh) > min(tote.inner_size):
            raise ConfigProblem("scale", f"expected a mesh narrower than the tote "
                                f"{tote.inner_size}, got one {2 * bounding_radius(mesh):.3f} m "
                                "across")


def resolve_mesh_file(file: str, scenario_path: str = "") -> Path:
    """A mesh family's file: as given if it exists, else beside the scenario file."""
    path = Path(file)
    if not path.is_absolute() and scenario_path and not path.is_file():
        beside = Path(scenario_path).parent / path
        if beside.is_file():
            return beside
    return path


@dataclass
class CylinderSpec:
    """One generated cylinder: its size, mass and colour."""

    name: str
    radius: float
    length: float
    mass: float
    rgba: tuple[float, float, float, float]
    friction: float | None = None  # None: the clutter's friction
    family: ClassVar[str] = "cylinder"

    def inertia_diagonal(self) -> tuple[float, float, float]:
        """Principal moments about the centre of mass (kg·m²), z along the axis."""
        m, r, h = self.mass, self.radius, self.length
        transverse = m * (3 * r**2 + h**2) / 12
        return transverse, transverse, m * r**2 / 2

    def bounding_radius(self) -> float:
        return float(np.hypot(self.radius, self.length / 2))

    def geometry_xml(self) -> str:
        return (f"<cylinder><radius>{self.radius}</radius>"
                f"<length>{self.length}</length></cylinder>")

    def size(self) -> dict[str, float]:
        return {"radius_m": self.radius, "length_m": self.length}

    def mesh_hint(self) -> float:
        return self.radius * MESH_HINT


@dataclass
class BoxSpec:
    """A solid box, sides along the body axes."""

    name: str
    sides: tuple[float, float, float]
    mass: float
    rgba: tuple[float, float, float, float]
    friction: float | None = None
    family: ClassVar[str] = "box"

    def inertia_diagonal(self) -> tuple[float, float, float]:
        x, y, z = self.sides
        m = self.mass
        return m * (y**2 + z**2) / 12, m * (x**2 + z**2) / 12, m * (x**2 + y**2) / 12

    def bounding_radius(self) -> float:
        return float(np.linalg.norm(self.sides) / 2)

    def geometry_xml(self) -> str:
        x, y, z = self.sides
        return f"<box><size>{x} {y} {z}</size></box>"

    def size(self) -> dict[str, float]:
        return {"sides_m": list(self.sides)}

    def mesh_hint(self) -> float:
        return min(self.sides) * MESH_HINT


@dataclass
class EllipsoidSpec:
    """A solid ellipsoid of semi-axes (a, b, c) along the body axes; a sphere when equal."""

    name: str
    semi_axes: tuple[float, float, float]
    mass: float
    rgba: tuple[float, float, float, float]
    friction: float | None = None
    family: str = "ellipsoid"

    def inertia_diagonal(self) -> tuple[float, float, float]:
        a, b, c = self.semi_axes
        m = self.mass
        return m * (b**2 + c**2) / 5, m * (a**2 + c**2) / 5, m * (a**2 + b**2) / 5

    def bounding_radius(self) -> float:
        return float(max(self.semi_axes))

    def geometry_xml(self) -> str:
        a, b, c = self.semi_axes
        if self.family == "sphere":
            return f"<sphere><radius>{a}</radius></sphere>"
        return f"<drake:ellipsoid><a>{a}</a><b>{b}</b><c>{c}</c></drake:ellipsoid>"

    def size(self) -> dict[str, float]:
        if self.family == "sphere":
            return {"radius_m": self.semi_axes[0]}
        return {"semi_axes_m": list(self.semi_axes)}

    def mesh_hint(self) -> float:
        return min(self.semi_axes) * MESH_HINT


@dataclass
class CapsuleSpec:
    """A solid capsule: a cylinder of the given length with hemispherical caps, axis z."""

    name: str
    radius: float
    length: float
    mass: float
    rgba: tuple[float, float, float, float]
    friction: float | None = None
    family: ClassVar[str] = "capsule"

    def inertia_diagonal(self) -> tuple[float, float, float]:
        r, h = self.radius, self.length
        # Mass split by volume between the cylinder and the two caps (one sphere).
        v_cyl, v_sph = math.pi * r**2 * h, 4 / 3 * math.pi * r**3
        m_cyl = self.mass * v_cyl / (v_cyl + v_sph)
        m_sph = self.mass - m_cyl
        axial = m_cyl * r**2 / 2 + 2 * m_sph * r**2 / 5
        # Caps: a hemisphere's centroid is 3r/8 from its flat face.
        transverse = (m_cyl * (3 * r**2 + h**2) / 12
                      + m_sph * (2 * r**2 / 5 + h**2 / 4 + 3 * h * r / 8))
        return transverse, transverse, axial

    def bounding_radius(self) -> float:
        return self.radius + self.length / 2

    def geometry_xml(self) -> str:
        return (f"<capsule><radius>{self.radius}</radius>"
                f"<length>{self.length}</length></capsule>")

    def size(self) -> dict[str, float]:
        return {"radius_m": self.radius, "length_m": self.length}

    def mesh_hint(self) -> float:
        return self.radius * MESH_HINT


@dataclass
class MeshSpec:
    """A convex or user mesh, its centre of mass at the body origin (collision: its hull)."""

    name: str
    family: str  # "procedural" or "mesh"
    kind: str  # the procedural kind, or the mesh file's name
    path: str  # the OBJ file Drake loads (visual and collision)
    inertia: tuple[tuple[float, float, float], ...]  # about the centre of mass (kg·m²)
    radius: float  # bounding radius about the origin (m)
    extents: tuple[float, float, float]  # axis-aligned size (m)
    mass: float
    rgba: tuple[float, float, float, float]
    friction: float | None = None
    volume: float = 0.0  # m³

    def inertia_diagonal(self) -> tuple[float, float, float]:
        return tuple(float(self.inertia[i][i]) for i in range(3))

    def bounding_radius(self) -> float:
        return self.radius

    def geometry_xml(self) -> str:
        return f"<mesh><uri>{Path(self.path).resolve().as_uri()}</uri></mesh>"

    def collision_xml(self) -> str:
        return (f"<mesh><uri>{Path(self.path).resolve().as_uri()}</uri>"
                "<drake:declare_convex/></mesh>")

    def size(self) -> dict[str, float]:
        return {"kind": self.kind, "extents_m": [round(e, 6) for e in self.extents]}

    def mesh_hint(self) -> float:
        return min(self.extents) * MESH_HINT


ObjectSpec = CylinderSpec | BoxSpec | EllipsoidSpec | CapsuleSpec | MeshSpec


def _rgba(color: list[float]) -> tuple[float, float, float, float]:
    return (color[0], color[1], color[2], color[3] if len(color) > 3 else 1.0)


def _box_xml(name: str, size: tuple[float, float, float], xyz: tuple[float, float, float],
             rgba: str, friction: float, *,
             collision: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None,
             compliant_modulus: float | None = None) -> str:
    """A box visual, and a collision box (by default the same, else (size, xyz)): rigid
    hydroelastic, or compliant with the given modulus (Pa)."""
    (sx, sy, sz), (x, y, z) = size, xyz
    (cx, cy, cz), (px, py, pz) = collision or (size, xyz)
    hydroelastic = "<drake:rigid_hydroelastic/>" if compliant_modulus is None else (
        f"<drake:compliant_hydroelastic/>"
        f"<drake:hydroelastic_modulus>{compliant_modulus}</drake:hydroelastic_modulus>"
        f"<drake:mesh_resolution_hint>{min(cx, cy, cz)}</drake:mesh_resolution_hint>")
    return f"""
      <visual name="{name}_visual"><pose>{x} {y} {z} 0 0 0</pose>
        <geometry><box><size>{sx} {sy} {sz}</size></box></geometry>
        <material><diffuse>{rgba}</diffuse></material></visual>
      <collision name="{name}"><pose>{px} {py} {pz} 0 0 0</pose>
        <geometry><box><size>{cx} {cy} {cz}</size></box></geometry>
        <drake:proximity_properties>
          {hydroelastic}
          <drake:mu_dynamic>{friction}</drake:mu_dynamic>
          <drake:mu_static>{friction}</drake:mu_static>
        </drake:proximity_properties></collision>"""


# Collision boxes of the bins are thicker than they look, on their outer side, so
# that fast-moving objects cannot tunnel through a thin floor or wall in one step.
_FLOOR_PADDING = 0.04
_WALL_PADDING = 0.01


def add_welded_bin(plant, name: str, config: BinConfig):
    """Adds the bin of :func:`bin_sdf` to a plant, welded to the world at its pose; returns
    its model instance."""
    (instance,) = Parser(plant).AddModelsFromString(bin_sdf(name, config), "sdf")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(f"{name}_body", instance),
                     config.pose.GetDeterministicValue())
    return instance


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
                        collision=(tuple(padded), tuple(padded_centre)),
                        compliant_modulus=config.compliant_modulus)

    parts = [
        _box_xml("floor", (ox, oy, f), (0, 0, f / 2), rgba, friction,
                 collision=((ox, oy, f + _FLOOR_PADDING), (0, 0, (f - _FLOOR_PADDING) / 2)),
                 compliant_modulus=config.compliant_modulus),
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


def object_sdf(spec: ObjectSpec, *, friction: float) -> str:
    """A free rigid object: compliant hydroelastic collision, inertia about its origin."""
    inertia = getattr(spec, "inertia", None)
    if inertia is None:
        ixx, iyy, izz = spec.inertia_diagonal()
        ixy = ixz = iyz = 0.0
    else:
        (ixx, ixy, ixz), (_, iyy, iyz), (_, _, izz) = inertia
    mu = spec.friction if spec.friction else friction
    rgba = " ".join(f"{c:.3f}" for c in spec.rgba)
    visual = spec.geometry_xml()
    collision = spec.collision_xml() if hasattr(spec, "collision_xml") else visual
    return f"""<?xml version="1.0"?>
<sdf version="1.9" xmlns:drake="http://drake.mit.edu">
  <model name="{spec.name}">
    <link name="{spec.name}">
      <inertial><mass>{spec.mass}</mass>
        <inertia><ixx>{ixx}</ixx><iyy>{iyy}</iyy><izz>{izz}</izz>
          <ixy>{ixy}</ixy><ixz>{ixz}</ixz><iyz>{iyz}</iyz></inertia></inertial>
      <visual name="visual"><geometry>{visual}</geometry>
        <material><diffuse>{rgba}</diffuse></material></visual>
      <collision name="collision"><geometry>{collision}</geometry>
        <drake:proximity_properties>
          <drake:compliant_hydroelastic/>
          <drake:hydroelastic_modulus>{HYDRO_MODULUS}</drake:hydroelastic_modulus>
          <drake:mesh_resolution_hint>{spec.mesh_hint()}</drake:mesh_resolution_hint>
          <drake:hunt_crossley_dissipation>{HC_DISSIPATION}</drake:hunt_crossley_dissipation>
          <drake:mu_dynamic>{mu}</drake:mu_dynamic>
          <drake:mu_static>{mu}</drake:mu_static>
        </drake:proximity_properties></collision>
    </link>
  </model>
</sdf>"""


def cylinder_sdf(spec: CylinderSpec, *, friction: float) -> str:
    """A free solid cylinder with analytic inertia, its axis along the body z."""
    return object_sdf(spec, friction=friction)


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


def sample_objects(config: ClutterConfig, rng: np.random.Generator) -> list[ObjectSpec]:
    """Draws the clutter: ``config.count`` cylinders without families (exactly as before
    families existed, so a seed gives the same cylinders), else the family mix."""
    if not config.families:
        return sample_cylinders(config, rng)
    counts = family_counts(config)
    order = rng.permutation(np.repeat(np.arange(len(counts)), counts))
    specs = []
    for i, family_index in enumerate(order):
        family = config.families[int(family_index)]
        specs.append(_sample_one(family, name=f"{family.family}_{i:02d}",
                                 colors=family.colors or config.colors, rng=rng))
    return specs


def family_counts(config: ClutterConfig) -> list[int]:
    """How many objects of each family: the shares of ``count``, largest remainders first."""
    shares = np.array([f.share for f in config.families], dtype=float)
    exact = config.count * shares / shares.sum()
    counts = np.floor(exact).astype(int)
    for index in np.argsort(-(exact - counts), kind="stable")[:config.count - counts.sum()]:
        counts[index] += 1
    return [int(c) for c in counts]


def _sample_one(family: FamilyConfig, *, name: str, colors: list[list[float]],
                rng: np.random.Generator) -> ObjectSpec:
    color = _rgba(colors[int(rng.integers(len(colors)))])
    friction = family.friction or None
    kind = family.family
    if kind == "cylinder":
        spec = CylinderSpec(name, float(rng.uniform(*family.radius_range)),
                            float(rng.uniform(*family.length_range)), 1.0, color, friction)
    elif kind == "capsule":
        spec = CapsuleSpec(name, float(rng.uniform(*family.radius_range)),
                           float(rng.uniform(*family.length_range)), 1.0, color, friction)
    elif kind == "box":
        sides = tuple(float(v) for v in rng.uniform(*family.size_range, size=3))
        spec = BoxSpec(name, sides, 1.0, color, friction)
    elif kind == "sphere":
        r = float(rng.uniform(*family.radius_range))
        spec = EllipsoidSpec(name, (r, r, r), 1.0, color, friction, family="sphere")
    elif kind == "ellipsoid":
        axes = tuple(float(v) for v in rng.uniform(*family.radius_range, size=3))
        spec = EllipsoidSpec(name, axes, 1.0, color, friction)
    else:
        spec = _sample_mesh(family, name=name, color=color, friction=friction, rng=rng)
    volume = _volume(spec)
    if family.density_range:
        spec.mass = float(rng.uniform(*family.density_range) * volume)
    else:
        spec.mass = float(rng.uniform(*family.mass_range))
    if isinstance(spec, MeshSpec):
        spec.inertia = tuple(tuple(float(v) * spec.mass for v in row) for row in spec.inertia)
    return spec


def _sample_mesh(family: FamilyConfig, *, name: str, color, friction,
                 rng: np.random.Generator) -> MeshSpec:
    """A procedural solid drawn from the family's kinds, or the user's mesh. The inertia
    is left per unit mass; the caller scales it by the drawn mass."""
    from station import shapes

    if family.family == "procedural":
        kind = family.kinds[int(rng.integers(len(family.kinds)))]
        mesh = shapes.procedural_mesh(kind, size_m=float(rng.uniform(*family.size_range)),
                                      rng=rng)
    else:
        kind = Path(family.file).name
        mesh = shapes.load_user_mesh(family.file, scale=family.scale)
    _, inertia = shapes.mass_properties(mesh, mass_kg=1.0)
    path = shapes.mesh_file(mesh, name=Path(kind).stem)
    extents = tuple(float(e) for e in mesh.extents)
    return MeshSpec(name=name, family=family.family, kind=kind, path=str(path),
                    inertia=tuple(tuple(float(v) for v in row) for row in inertia),
                    radius=shapes.bounding_radius(mesh), extents=extents, mass=1.0,
                    rgba=color, friction=friction, volume=float(mesh.volume))


def _volume(spec: ObjectSpec) -> float:
    if isinstance(spec, CylinderSpec):
        return math.pi * spec.radius**2 * spec.length
    if isinstance(spec, CapsuleSpec):
        return math.pi * spec.radius**2 * (spec.length + 4 / 3 * spec.radius)
    if isinstance(spec, BoxSpec):
        return float(np.prod(spec.sides))
    if isinstance(spec, EllipsoidSpec):
        return 4 / 3 * math.pi * float(np.prod(spec.semi_axes))
    return spec.volume


_SPEC_CLASSES = {cls.__name__: cls for cls in
                 (CylinderSpec, BoxSpec, EllipsoidSpec, CapsuleSpec, MeshSpec)}


def spec_to_dict(spec: ObjectSpec) -> dict:
    """A JSON-ready record of a spec (its class and fields), for scene files."""
    record = dataclasses.asdict(spec)
    record["class"] = type(spec).__name__
    return record


def spec_from_dict(record: dict) -> ObjectSpec:
    """The spec a :func:`spec_to_dict` record describes."""
    fields = dict(record)
    cls = _SPEC_CLASSES[fields.pop("class")]
    for key in ("rgba", "sides", "semi_axes", "extents"):
        if key in fields:
            fields[key] = tuple(fields[key])
    if "inertia" in fields:
        fields["inertia"] = tuple(tuple(row) for row in fields["inertia"])
    return cls(**fields)


def sample_drop_poses(specs: list[ObjectSpec], *, tote: BinConfig, drop_height: float,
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
