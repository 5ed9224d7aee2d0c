"""Ground-truth suction candidates: the exposed, sealable upward faces of the objects.

The oracle tests planning without perception and is the benchmark's upper
bound. It works on any object shape: it samples each object's upper surface,
runs the gripper's own seal test on the best samples and keeps the points whose
approach corridor is free of other geometry. ``face_candidates`` and
``side_seals`` are the analytic rules for cylinders (used by the cylinder labels).
"""

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import QueryObject
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import RigidBody
from pydrake.systems.framework import Context, LeafSystem

from perception.candidates import SuctionCandidate, sort_candidates
from planning.regions import BinRegion
from station.objects import CylinderSpec
from station.suction import SealTester, SuctionConfig, _shape_radius, strict_seal_config

_UP = np.array([0.0, 0.0, 1.0])
# The approach corridor must be this much wider than the cup (m).
_CORRIDOR_MARGIN = 0.002
# Heights above the point at which the corridor is checked (m).
_CORRIDOR_HEIGHTS = np.arange(0.006, 0.20, 0.01)


def side_seals(*, cylinder_radius: float, config: SuctionConfig) -> bool:
    """Whether the cup can seal on the side of a cylinder of this radius.

    Mirrors the gripper's rules: radius of curvature at least the configured
    multiple of the cup radius, and the lip points within ``max_rim_gap`` of
    their best-fit plane.
    """
    cup = config.cup_diameter / 2
    if cylinder_radius < config.min_radius_of_curvature_factor * cup:
        return False
    angles = 2 * math.pi * np.arange(config.rim_samples) / config.rim_samples
    x, y = cup * np.cos(angles), cup * np.sin(angles)
    # The cylinder's axis along y: the surface drops away across x.
    z = cylinder_radius - np.sqrt(np.maximum(cylinder_radius**2 - x**2, 0.0))
    points = np.column_stack([np.append(x, 0.0), np.append(y, 0.0), np.append(-z, 0.0)])
    offsets = points - points.mean(axis=0)
    normal = np.linalg.svd(offsets)[2][2]
    return float(np.max(np.abs(offsets @ normal))) <= config.max_rim_gap


def face_candidates(spec: CylinderSpec, X_WO: RigidTransform, *,
                    config: SuctionConfig, tilt_margin_deg: float = 5.0,
                    max_tilt_deg: float | None = None
                    ) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """Sealable upward faces of one cylinder: (p_W, n_W, face).

    By default only faces a vertical approach can seal on (tilted less than the
    seal angle, with a margin); ``max_tilt_deg`` admits steeper faces for a
    planner that approaches along the surface normal.
    """
    if max_tilt_deg is None:
        max_tilt_deg = config.max_seal_angle_deg - tilt_margin_deg
    max_tilt = math.radians(max_tilt_deg)
    cup = config.cup_diameter / 2
    axis = X_WO.rotation().matrix()[:, 2]
    centre = X_WO.translation()
    result = []
    for sign, face in ((1.0, "top_end"), (-1.0, "bottom_end")):
        n_W = sign * axis
        if float(n_W @ _UP) >= math.cos(max_tilt) and spec.radius >= cup + 0.002:
            result.append((centre + n_W * spec.length / 2, n_W, face))
    across = _UP - float(_UP @ axis) * axis
    if np.linalg.norm(across) > 1e-6 and side_seals(cylinder_radius=spec.radius, config=config):
        n_W = across / np.linalg.norm(across)
        if float(n_W @ _UP) >= math.cos(max_tilt) and spec.length >= 2 * cup + 0.004:
            result.append((centre + n_W * spec.radius, n_W, "side"))
    return result


def corridor_clear(query: QueryObject, p_W: np.ndarray, *, clearance: float,
                   own_geometries: set, direction_W: np.ndarray = _UP) -> bool:
    """Whether a corridor of the given radius from p_W along direction_W is free of
    other geometry (vertical by default: the cup's way in)."""
    for height in _CORRIDOR_HEIGHTS:
        for result in query.ComputeSignedDistanceToPoint(p_W + height * direction_W, clearance):
            if result.id_G not in own_geometries:
                return False
    return True


@dataclass(frozen=True)
class OracleParams:
    """How the oracle samples each object's surface."""

    spacing_m: float = 0.007  # grid spacing of the surface samples, seen from above
    max_seal_tests: int = 16  # seal tests per object, best-scored samples first
    lip_margin_m: float = 0.002  # the seal test's lip is this much wider than the cup
    centrality_weight: float = 0.3  # metres of height one metre off the object's centre costs
    per_object: int = 2  # candidates kept per object
    separation_m: float = 0.03  # between two candidates of one object (another face)
    tilt_margin_deg: float = 5.0  # a vertical approach keeps this far inside the seal angle


class OracleCandidates(LeafSystem):
    """Suction candidates from ground truth for objects of any shape, best first.

    .. pydrake_system::

        name: OracleCandidates
        input_ports:
        - query_object
        - body_poses
        output_ports:
        - candidates

    For each object, points on its upward-facing surface are sampled (a grid
    above it projected onto its geometry by signed distance), scored by height
    and closeness to the object's centre, and the best ones are tried with the
    gripper's own seal test (:class:`station.suction.SealTester`) on a virtual
    cup, then for a clear approach corridor. Only points inside ``region`` (the
    tote), when given, are offered. With ``max_tilt_deg`` the cup approaches
    along the surface normal up to that tilt, else vertically. Computed only
    when the output is evaluated (the supervisor asks at capture).
    """

    def __init__(self, plant: MultibodyPlant, *, bodies: Sequence[RigidBody],
                 suction: SuctionConfig,
                 region: BinRegion | None = None, max_tilt_deg: float | None = None,
                 tool_clearance_m: float = 0.010, params: OracleParams = OracleParams()):
        super().__init__()
        self._region = region
        self._max_tilt_deg = max_tilt_deg
        self._params = params
        self._items = [(int(body.index()), set(plant.GetCollisionGeometriesForBody(body)))
                       for body in bodies]
        geometry_to_body = {g: index for index, geometries in self._items for g in geometries}
        # The seal rules with margins, so that a candidate keeps clear of edges and limits.
        self._tester = SealTester(strict_seal_config(suction, lip_margin_m=params.lip_margin_m),
                                  geometry_to_body=geometry_to_body)
        self._suction = suction
        self._clearance = max(suction.cup_diameter / 2, tool_clearance_m) + _CORRIDOR_MARGIN
        self._radii: dict[int, float] | None = None
        self._query = self.DeclareAbstractInputPort("query_object",
                                                    AbstractValue.Make(QueryObject()))
        self._poses = self.DeclareAbstractInputPort("body_poses",
                                                    AbstractValue.Make([RigidTransform()]))
        self._candidates = self.DeclareAbstractOutputPort(
            "candidates", lambda: AbstractValue.Make([]), self._calc_candidates)

    def query_object_input_port(self):
        return self._query

    def body_poses_input_port(self):
        return self._poses

    def candidates_output_port(self):
        return self._candidates

    def _calc_candidates(self, context: Context, output: AbstractValue) -> None:
        query: QueryObject = self._query.Eval(context)
        poses = self._poses.Eval(context)
        candidates = []
        for body_index, geometries in self._items:
            candidates.extend(self._object_candidates(query, poses[body_index], body_index,
                                                      geometries))
        output.set_value(sort_candidates(candidates))

    def sealable_bodies(self, query: QueryObject, poses: list[RigidTransform]) -> set[int]:
        """The objects with at least one face the cup can seal on from an allowed approach,
        blocked or not (what the labels call graspable, before the corridor test)."""
        found = set()
        for body_index, geometries in self._items:
            X_WO = poses[body_index]
            radius = self._bounding_radius(query, body_index, geometries)
            for p_W, n_W in self._surface_samples(query, X_WO.translation(), radius,
                                                  geometries):
                if float(n_W @ _UP) < math.cos(math.radians(self._allowed_tilt_deg())):
                    continue
                approach_W = _UP if self._max_tilt_deg is None else n_W
                X_WT = RigidTransform(rotation_with_z(-approach_W), p_W + 0.001 * approach_W)
                seal = self._tester.seal_at(query, X_WT)
                if seal.sealed and seal.body_index == body_index:
                    found.add(body_index)
                    break
        return found

    def offered_bodies(self, query: QueryObject, poses: list[RigidTransform]) -> set[int]:
        """The objects the oracle offers a candidate on now: a sealable face inside the
        region, exposed, with a clear approach corridor (what a perfect detector could
        still pick; a face under another object is sealable but not offered)."""
        return set(self.candidates_by_body(query, poses))

    def candidates_by_body(self, query: QueryObject, poses: list[RigidTransform]
                           ) -> dict[int, list[SuctionCandidate]]:
        """The candidates offered now on each object (body index), best first; objects
        with none are left out."""
        offered = {}
        for body_index, geometries in self._items:
            found = self._object_candidates(query, poses[body_index], body_index, geometries)
            if found:
                offered[body_index] = found
        return offered

    def _allowed_tilt_deg(self) -> float:
        if self._max_tilt_deg is None:
            return self._suction.max_seal_angle_deg - self._params.tilt_margin_deg
        return self._max_tilt_deg

    def _bounding_radius(self, query: QueryObject, body_index: int, geometries: set) -> float:
        if self._radii is None:
            self._radii = {}
        if body_index not in self._radii:
            inspector = query.inspector()
            self._radii[body_index] = max(
                float(np.linalg.norm(inspector.GetPoseInFrame(g).translation()))
                + _shape_radius(inspector.GetShape(g)) for g in geometries)
        return self._radii[body_index]

    def _object_candidates(self, query: QueryObject, X_WO: RigidTransform, body_index: int,
                           geometries: set) -> list[SuctionCandidate]:
        params = self._params
        p_WO = X_WO.translation()
        if self._region is not None and not self._region.contains(p_WO, margin=0.02):
            return []
        radius = self._bounding_radius(query, body_index, geometries)
        samples = self._surface_samples(query, p_WO, radius, geometries)
        cos_max = math.cos(math.radians(self._allowed_tilt_deg()))
        scored = []
        for p_W, n_W in samples:
            if float(n_W @ _UP) < cos_max:
                continue
            if self._region is not None and not self._region.contains(p_W):
                continue
            centrality = float(np.hypot(*(p_W[:2] - p_WO[:2])))
            scored.append((float(p_W[2]) - params.centrality_weight * centrality, p_W, n_W))
        scored.sort(key=lambda item: -item[0])
        found: list[SuctionCandidate] = []
        for score, p_W, n_W in scored[:params.max_seal_tests]:
            if any(np.linalg.norm(p_W - c.p_W) < params.separation_m for c in found):
                continue
            approach_W = _UP if self._max_tilt_deg is None else n_W
            X_WT = RigidTransform(rotation_with_z(-approach_W), p_W + 0.001 * approach_W)
            seal = self._tester.seal_at(query, X_WT)
            if not seal.sealed or seal.body_index != body_index:
                continue
            if not corridor_clear(query, p_W, clearance=self._clearance,
                                  own_geometries=geometries, direction_W=approach_W):
                continue
            found.append(SuctionCandidate(p_W=p_W, n_W=n_W,
                                          score=score + 0.01 * seal.seal_quality))
            if len(found) >= params.per_object:
                break
        return found

    def _surface_samples(self, query: QueryObject, p_WO: np.ndarray, radius: float,
                         geometries: set) -> list[tuple[np.ndarray, np.ndarray]]:
        """Points on the object's upper surface and their outward normals, where vertical
        rays on a grid over the object first meet it (sphere tracing on its own signed
        distance: a ray over a flat face converges in two queries)."""
        spacing = self._params.spacing_m
        half = np.arange(spacing, radius + 1e-9, spacing)
        offsets = np.concatenate([-half[::-1], [0.0], half])  # through the object's origin
        top = p_WO[2] + radius + 0.01
        samples = []
        for dx in offsets:
            for dy in offsets:
                if dx * dx + dy * dy > radius * radius:
                    continue
                hit = _trace_down(query, np.array([p_WO[0] + dx, p_WO[1] + dy, top]),
                                  depth=2 * radius + 0.01, geometries=geometries)
                if hit is not None:
                    samples.append(hit)
        return samples


def _trace_down(query: QueryObject, p_WS: np.ndarray, *, depth: float, geometries: set,
                steps: int = 8, tolerance: float = 1e-4
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """(point, outward normal) where the ray from p_WS straight down meets the geometries,
    or None when it misses within depth."""
    travelled = 0.0
    for _ in range(steps):
        p_WQ = p_WS - np.array([0.0, 0.0, travelled])
        nearest = None
        for result in query.ComputeSignedDistanceToPoint(p_WQ, depth - travelled + tolerance):
            if result.id_G in geometries and (nearest is None
                                              or result.distance < nearest.distance):
                nearest = result
        if nearest is None:
            return None
        if nearest.distance <= tolerance:
            # The normal seen from just above the hit: Drake's gradient on the surface of
            # a convex mesh itself is not reliable.
            n_W = np.asarray(nearest.grad_W, dtype=float).reshape(3)
            for result in query.ComputeSignedDistanceToPoint(p_WQ + [0.0, 0.0, 5e-4], 1e-3):
                if result.id_G == nearest.id_G:
                    n_W = np.asarray(result.grad_W, dtype=float).reshape(3)
            norm = float(np.linalg.norm(n_W))
            if not np.isfinite(norm) or norm < 1e-9:
                return None
            return p_WQ, n_W / norm
        travelled += nearest.distance
        if travelled > depth:
            return None
    return None


def rotation_with_z(z_W: np.ndarray) -> RotationMatrix:
    """A rotation whose z axis is z_W (any x about it)."""
    z = z_W / np.linalg.norm(z_W)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return RotationMatrix(np.column_stack([x, np.cross(z, x), z]))
