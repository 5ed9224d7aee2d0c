"""Ground-truth suction candidates: the exposed, sealable upward faces of the cylinders.

The oracle tests planning without perception and is the benchmark's upper
bound. It applies the suction model's own rules (tilt, flatness under the cup,
curvature) to each cylinder's end faces and the top line of its side, and keeps
only points whose vertical approach corridor is free of other geometry.
"""

import math
from collections.abc import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import QueryObject
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import RigidBody
from pydrake.systems.framework import Context, LeafSystem

from perception.candidates import SuctionCandidate, sort_candidates
from planning.regions import BinRegion
from station.objects import CylinderSpec
from station.suction import SuctionConfig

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


class OracleCandidates(LeafSystem):
    """Suction candidates from ground truth, best (highest) first.

    .. pydrake_system::

        name: OracleCandidates
        input_ports:
        - query_object
        - body_poses
        output_ports:
        - candidates

    Only points inside ``region`` (the tote), when given, are offered; with
    ``max_tilt_deg`` faces up to that tilt are offered, their corridor checked
    along the normal (for a planner that follows it), else only faces a vertical
    approach seals on. Computed
    only when the output is evaluated (the supervisor asks at capture).
    """

    def __init__(self, plant: MultibodyPlant, *, bodies: Sequence[RigidBody],
                 specs: Sequence[CylinderSpec], suction: SuctionConfig,
                 region: BinRegion | None = None, max_tilt_deg: float | None = None,
                 tool_clearance_m: float = 0.010):
        super().__init__()
        self._region = region
        self._max_tilt_deg = max_tilt_deg
        self._items = [(body.index(), spec, set(plant.GetCollisionGeometriesForBody(body)))
                       for body, spec in zip(bodies, specs, strict=True)]
        self._suction = suction
        self._clearance = max(suction.cup_diameter / 2, tool_clearance_m) + _CORRIDOR_MARGIN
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
        for body_index, spec, geometries in self._items:
            for p_W, n_W, face in face_candidates(spec, poses[int(body_index)],
                                                  config=self._suction,
                                                  max_tilt_deg=self._max_tilt_deg):
                if self._region is not None and not self._region.contains(p_W):
                    continue
                approach_W = _UP if self._max_tilt_deg is None else n_W
                if not corridor_clear(query, p_W, clearance=self._clearance,
                                      own_geometries=geometries, direction_W=approach_W):
                    continue
                # Higher first; flat end faces are the surer seal.
                score = float(p_W[2]) + (0.01 if face != "side" else 0.0)
                candidates.append(SuctionCandidate(p_W=p_W, n_W=n_W, score=score))
        output.set_value(sort_candidates(candidates))
