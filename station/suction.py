"""A vacuum suction-cup gripper modelled as a force element (not a weld).

The gripper watches the geometry in front of its cup. When the cup sits on a
single surface that it can seal against (close enough, not tilted too far, no
edge under the rim, not curved more tightly than the lip can conform to), the
cup vacuum builds with first-order dynamics and pulls the sealed object toward
the cup with force ``vacuum * Δp * A``. The equal and opposite force acts on the
tool, so the pair is internal to the plant and momentum is conserved. Contact
between the cup and the object pushes back, so a held object simply rests
against the cup face; gravity, inertia and contact decide whether it stays. Once
it touches the face, the sealed lip also resists tipping, with a moment of up to
the pull times the lip radius (the lip peels beyond it).

Everything expensive (signed-distance ray casts against the scene) happens in a
periodic update; the force output only re-evaluates the stored contact point
against the current body poses.
"""

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    Convex,
    GeometryId,
    Mesh,
    QueryObject,
    SceneGraph,
    Shape,
)
from pydrake.math import RigidTransform
from pydrake.multibody.math import SpatialForce, SpatialVelocity
from pydrake.multibody.plant import ExternallyAppliedSpatialForce, MultibodyPlant
from pydrake.multibody.tree import BodyIndex, Frame, RigidBody
from pydrake.systems.framework import (
    Context,
    DiagramBuilder,
    InputPort,
    LeafSystem,
    OutputPort,
    State,
)

from planning.camera_view import bounding_radius
from station.checks import ConfigProblem, non_negative, positive

# Sphere-tracing ray cast: a ray has hit when |φ| is below this (m).
_HIT_TOLERANCE = 1e-5
# Sphere-tracing iteration cap; rays that have not converged by then count as misses
# (they only fail to converge when grazing a surface, which cannot seal anyway).
_MAX_TRACE_STEPS = 12
# Halvings of the bracket when a ray has stepped across a surface (a 5 mm step to 5 um).
_BISECTION_STEPS = 10
# Rays start this far (m) behind the cup face (inside the cup), in addition to the
# tilt allowance, so that a cup pressed slightly into an object still starts outside it.
_RAY_BACKOFF = 0.002
# How far back along the ray a convex mesh's normal is taken (m).
_NORMAL_PROBE_M = 0.0005
# Below this vacuum level the stored target is forgotten (no force).
_VACUUM_EPSILON = 1e-4


@dataclass
class SuctionConfig:
    """Physical parameters of the suction cup and its vacuum supply.

    All lengths are in metres, times in seconds, angles in degrees.

    Attributes:
        cup_diameter: Effective sealing diameter of the cup lip (m). Sets the area
            A = π (d/2)² the pressure difference acts on. Valid: > 0 (typically
            0.005-0.05).
        vacuum_kpa: Supply vacuum, i.e. pressure below ambient at full command
            (kPa). Valid: 0 < vacuum_kpa < 101.325 (cannot exceed a full
            vacuum). 60 kPa on a 20 mm cup gives about 18.8 N.
        seal_distance: Axial gap (m) between cup face and surface at which the
            cup can still seal and pull; the pull falls smoothly from full at
            contact to zero at this distance. Valid: > 0 (a few mm; it stands for
            the bellows/lip travel).
        max_seal_angle_deg: Largest angle (deg) between the cup axis and the
            surface normal (pointing back at the cup) that still seals.
            Valid: 0 <= angle < 90 (typically 10-30).
        rise_time_s: First-order time constant (s) of the cup vacuum building up
            after a seal with the pump commanded on. Valid: > 0.
        decay_time_s: First-order time constant (s) of the cup vacuum venting when
            the command drops or the seal is lost. Valid: > 0.
        update_period_s: Period (s) of the seal detection / vacuum update. Valid:
            > 0, and should be well below rise_time_s and decay_time_s (e.g.
            <= 1/5 of them) for the discrete dynamics to resolve them.
        rim_samples: Number of points sampled on the lip circle (plus the centre)
            for the seal test. Valid: integer >= 3 (8-12 recommended; more is
            slower but catches smaller edges).
        max_rim_gap: Leakage tolerance (m): the largest deviation of the surface
            under the lip from a plane (best-fit through the sampled lip and
            centre points) that the compliant lip can still close.
            Valid: > 0 (about 0.5-2 mm; 2 mm, the default, is a soft bellows lip
            that seals on the side of a 20 mm radius cylinder).
        min_radius_of_curvature_factor: A surface seals only if its radius of
            curvature under the cup (estimated from the normals at the lip; on a
            mesh, from the lip's hit points) is at least this multiple of the cup
            radius. Valid: >= 1 (a cup cannot wrap
            around something narrower than itself); 2 is a soft single-lip cup.
        max_pull_in_acceleration: If set, until a sealed object has first
            touched the cup face the pull on it is at most its mass times this
            (m/s²; e.g. 30): the bellows draw it in at a finite rate. The pull
            is an explicit force and contact only pushes back once the bodies
            touch, so a 10-17 g box sealed a fraction of a millimetre away
            gains a metre per second in one 4 ms plant step and ends
            millimetres inside the rigid cup, where it tips until the seal
            breaks. None (default): no limit. Experimental: with 30 and 300,
            closed-loop attempt success was level on household seeds 0-39 and
            lower on mixed (docs/motion_and_suction.md, "The pull on light
            objects"). Valid: None or > 0.
        max_pull_in_speed: If set, until a sealed object has first touched the
            cup face the pull on it never closes it on the cup faster than this
            (m/s; e.g. 0.3): each plant step the pull is at most the object's
            mass times (this speed - its closing speed) / the step. It binds on
            light objects, which the full pull would give a metre per second or
            more in one 4 ms step, and barely on heavy ones (a 200 g object
            reaches 0.7 m/s over a 3 mm pull-in). Default 0.3: with it and
            max_pull_acceleration 300, closed-loop attempt success rose on
            household and was level on mixed and cylinders (docs/motion_and_suction.md,
            "The pull on light objects"). Applies on a discrete plant only (a continuous one
            has no step to overshoot in) and needs body_spatial_velocities.
            None: no limit. Valid: None or > 0.
        max_pull_acceleration: If set, once the object has touched the face the
            pull on it is at most its mass times this (m/s²; e.g. 300, which
            binds below 63 g for the 20 mm cup at 60 kPa): at a 4 ms step the
            plant's contact solver (SAP) cannot hold a light body against many
            hundred times its weight, and 18.8 N on a 17 g box passes through
            the cup. Default 300. None: no limit. Valid: None or > 0, and >=
            max_pull_in_acceleration when both are set. The lip moment's cap
            (below) is the unlimited pull's: the limit stands in for what the
            contact solver cannot hold, not for less vacuum.
        lip_tilt_frequency_hz: If set, once a sealed object has touched the cup
            face the lip carries a moment: a rotational spring-damper between
            the cup and the object that turns the sealed surface's normal (as
            it was when the seal formed) back onto the cup axis. Its stiffness
            is the object's rotational inertia about the seal point times
            (2π f)², so every object tilts about as far under its own weight
            (a few degrees); its moment is capped at the pull times the lip
            radius, beyond which the lip peels and the object tips as before
            until the seal test breaks the seal. A real bellows lip does this;
            a rigid cup face touching a lying cylinder along one line does
            not, and off-centre holds tipped off in the lift. None: no moment.
            Valid: None or > 0; with ω = 2π f and the plant's time step h,
            (ωh)² + 4ζωh <= 2, half the stability bound of an explicit
            spring-damper (20 Hz and ζ = 0.7 at 4 ms give 1.66).
        lip_tilt_damping_ratio: Damping ratio ζ of that spring-damper (its
            damping is 2 ζ ω I). Valid: >= 0, within the bound above.
    """

    cup_diameter: float = 0.020
    vacuum_kpa: float = 60.0
    seal_distance: float = 0.004
    max_seal_angle_deg: float = 20.0
    rise_time_s: float = 0.03
    decay_time_s: float = 0.03
    update_period_s: float = 0.005
    rim_samples: int = 8
    max_rim_gap: float = 0.002
    min_radius_of_curvature_factor: float = 2.0
    max_pull_in_acceleration: float | None = None
    max_pull_in_speed: float | None = 0.3
    max_pull_acceleration: float | None = 300.0
    lip_tilt_frequency_hz: float | None = 20.0
    lip_tilt_damping_ratio: float = 0.7


@dataclass
class SuctionState:
    """What the gripper is doing right now (the suction_state output).

    Attributes:
        sealed: The lip currently seals on an object surface.
        body_index: Index of the sealed body, or None.
        body_name: Name of the sealed body, or None.
        seal_quality: 0..1 measure of how well the lip conforms (1 = flat
            surface, 0 = at the leakage tolerance or no seal).
        vacuum: Current cup vacuum level 0..1 (after rise/decay dynamics).
        holding_force_N: Magnitude of the force currently pulling the object.
        distance_m: Current axial gap between cup face and the contact point on
            the target (negative when pressed in); inf when there is no target.
    """

    sealed: bool = False
    body_index: int | None = None  # a plain int, so the state can be copied
    body_name: str | None = None
    seal_quality: float = 0.0
    vacuum: float = 0.0
    holding_force_N: float = 0.0
    distance_m: float = math.inf


@dataclass(frozen=True)
class _SealMemory:
    """Abstract state: the last seal-detection result and the pull target."""

    sealed: bool = False
    # Target of the pull; kept after the seal is lost while residual vacuum remains.
    body_index: int | None = None
    p_BoBq_B: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seal_quality: float = 0.0
    # The target has touched the cup face (gap <= 0) since it sealed: its pull-in is over.
    touched: bool = False
    # The sealed surface's normal (out of the object) in the body frame, as it was when the
    # seal formed on this body: the lip moment turns it back onto the cup axis.
    n_B: tuple[float, float, float] | None = None
    # Rotational inertia (kg m²) of the target about the seal point, least over the axes
    # across the cup axis: what the lip moment's stiffness scales with.
    tilt_inertia: float = 0.0

    def __deepcopy__(self, memo: dict) -> "_SealMemory":
        return self  # Immutable: Drake copies state often, no need to copy this.


@dataclass(frozen=True)
class _Hit:
    """A ray hit: axial parameter t, world point, outward normal, geometry's body."""

    t: float
    p_WH: np.ndarray
    n_W: np.ndarray
    body_index: int
    on_mesh: bool = False


@dataclass(frozen=True)
class _Pull:
    """The pull on the target now: the force applied (N, after any limit), the
    unlimited pull (N, what the vacuum gives; the lip moment's cap scales with it), the
    gap (m), the pull's point on the target and the cup axis (world)."""

    force: float
    physical: float
    gap: float
    p_WBq: np.ndarray
    z_W: np.ndarray


@dataclass
class _SealResult:
    """Outcome of one seal test (before vacuum dynamics)."""

    sealed: bool
    body_index: int | None = None
    p_WC: np.ndarray = field(default_factory=lambda: np.zeros(3))
    seal_quality: float = 0.0
    # Normal of the lip points' best-fit plane, out of the surface (toward the cup).
    n_W: np.ndarray = field(default_factory=lambda: np.zeros(3))


def _distance_factor(gap: float, seal_distance: float) -> float:
    """Smooth pull profile: 1 for gap <= 0, 0 for gap >= seal_distance.

    Uses 1 - smoothstep, whose zero slope at contact means the pull adds no
    stiffness once the object rests on the cup, and zero slope at the cutoff
    means no force discontinuity when an object enters range.
    """
    x = min(max(gap / seal_distance, 0.0), 1.0)
    return 1.0 - x * x * (3.0 - 2.0 * x)


def strict_seal_config(config: SuctionConfig, *, lip_margin_m: float,
                       tilt_margin_deg: float = 1.0, rim_gap_margin: float = 0.1,
                       curvature_margin: float = 0.01) -> SuctionConfig:
    """The same seal rules with safety margins, for labels and the oracle: a lip wider by
    ``lip_margin_m`` (so a point stays clear of an edge the pushing cup could slide over),
    less tilt, a tighter rim gap, and the curvature and rim-gap limits kept per the real
    cup radius.

    A smooth surface sags under a lip of radius a by about a^2 / 2R, so the wider lip's
    rim-gap limit grows by ((a + margin) / a)^2: otherwise the lip margin, meant for
    edges, would also reject every ball the real cup seals with less than that much
    room (a 1.5 mm margin moved the smallest labelled ball from 26 to 34 mm radius,
    where the gripper seals from 23.5 mm)."""
    radius = config.cup_diameter / 2
    widening = (radius + lip_margin_m) / radius
    return dataclasses.replace(
        config,
        cup_diameter=config.cup_diameter + 2 * lip_margin_m,
        max_seal_angle_deg=max(config.max_seal_angle_deg - tilt_margin_deg, 0.0),
        max_rim_gap=config.max_rim_gap * (1.0 - rim_gap_margin) * widening**2,
        min_radius_of_curvature_factor=max(1.0, config.min_radius_of_curvature_factor
                                           * (1.0 + curvature_margin) * radius
                                           / (radius + lip_margin_m)))


def points_curvature_radius(p_WH: np.ndarray, X_WT: RigidTransform) -> float:
    """The smaller principal radius of curvature (m) of the surface through the seal
    test's hit points (the centre first, then the lip's), from a quadric height field
    h = a x^2 + b xy + c y^2 + e x + f y + g fitted in the cup frame T; inf for a plane.

    A circle through the centre and two lip points at +-rho has radius 1/k + k rho^2 / 4
    where the quadric's curvature is k, so the estimate is exact for a cylinder or
    sphere sampled at the lip, and does not depend on how a mesh is tessellated.
    """
    p_TH = X_WT.inverse().multiply(np.asarray(p_WH, dtype=float).T).T
    x, y, h = p_TH.T
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=1)
    (qa, qb, qc, qe, qf, _), *_ = np.linalg.lstsq(design, h, rcond=None)
    # The Hessian of h in the tangent plane (the slope's first-order correction).
    slope = 1.0 + qe * qe + qf * qf
    curvature = float(np.max(np.abs(np.linalg.eigvalsh(
        np.array([[2 * qa, qb], [qb, 2 * qc]]))))) / slope**1.5
    if curvature < 1e-9:
        return float("inf")
    rho = float(np.mean(np.hypot(x[1:], y[1:])))
    return 1.0 / curvature + curvature * rho * rho / 4.0


class SealTester:
    """The gripper's seal rules for a cup at any pose, on the given bodies' geometry.

    The gripper runs it on its own cup; the oracle and the dataset labels run it
    on a virtual cup placed at a candidate point, so all three agree by
    construction. See :class:`SuctionGripper` for the rules.
    """

    def __init__(self, config: SuctionConfig, *, geometry_to_body: dict[GeometryId, int]):
        check_suction_config(config)
        self._config = config
        self._geometry_to_body = geometry_to_body
        self._radius = 0.5 * config.cup_diameter
        self._tan_max_angle = math.tan(math.radians(config.max_seal_angle_deg))
        self._cos_max_angle = math.cos(math.radians(config.max_seal_angle_deg))
        # Ray origins in the tip frame T: the centre and the lip circle.
        angles = 2.0 * math.pi * np.arange(config.rim_samples) / config.rim_samples
        rim = np.stack(
            [self._radius * np.cos(angles), self._radius * np.sin(angles), np.zeros_like(angles)],
            axis=1,
        )
        self._p_TS = np.vstack([np.zeros((1, 3)), rim])
        self.backoff = _RAY_BACKOFF + self._radius * self._tan_max_angle
        self._convex_ids: set[GeometryId] | None = None  # Filled from the first QueryObject.

    def seal_at(self, query: QueryObject, X_WT: RigidTransform) -> _SealResult:
        """Whether a cup with its face at X_WT (+z out of the cup) seals, and on what."""
        cfg = self._config
        centre_range = self.backoff + cfg.seal_distance
        R_WT = X_WT.rotation().matrix()
        z_W = R_WT[:, 2]
        p_WS = X_WT.translation() + (self._p_TS - self.backoff * np.array([0, 0, 1])) @ R_WT.T

        # Centre first: with nothing in range this is one query.
        # A mesh's hit normals are not used here (its points are), so the casts skip the
        # extra signed-distance query that makes a convex mesh's normal reliable.
        centre = self._cast(query, p_WS[0], z_W, centre_range, mesh_normal=False)
        if centre is None:
            return _SealResult(sealed=False)
        # Surface normal must point back at the cup within the allowed angle (a mesh's
        # facet normal is not its surface's: meshes are judged on the fitted plane below).
        if not centre.on_mesh and -float(centre.n_W @ z_W) < self._cos_max_angle:
            return _SealResult(sealed=False)

        rim_range = centre_range + self._radius * self._tan_max_angle + cfg.max_rim_gap
        hits = [centre]
        for p_WSi in p_WS[1:]:
            hit = self._cast(query, p_WSi, z_W, rim_range, mesh_normal=False)
            if hit is None or hit.body_index != centre.body_index:
                return _SealResult(sealed=False)
            hits.append(hit)

        points = np.array([hit.p_WH for hit in hits])
        offsets = points - points.mean(axis=0)
        plane_normal = np.linalg.svd(offsets)[2][2]
        min_radius = cfg.min_radius_of_curvature_factor * self._radius
        if centre.on_mesh:
            # A mesh is a sampled surface: its facet normals jump at every edge (18 degrees
            # on a 20-sided bottle), so tilt and curvature come from the hit points.
            if abs(float(plane_normal @ z_W)) < self._cos_max_angle:
                return _SealResult(sealed=False)
            if points_curvature_radius(points, X_WT) < min_radius:
                return _SealResult(sealed=False)
        else:
            # Curvature: radius of the arc through the centre and each rim hit, from the
            # turn of the normal over the chord. Rejects edges (normal jumps) and tight
            # cylinders/spheres the lip cannot wrap.
            for hit in hits[1:]:
                cos_turn = min(max(float(hit.n_W @ centre.n_W), -1.0), 1.0)
                half_turn = 0.5 * math.acos(cos_turn)
                chord = float(np.linalg.norm(hit.p_WH - centre.p_WH))
                if half_turn > 1e-9 and chord < 2.0 * min_radius * math.sin(half_turn):
                    return _SealResult(sealed=False)

        # Leakage: deviation of the lip contact points from their best-fit plane.
        rim_gap = float(np.max(np.abs(offsets @ plane_normal)))
        if rim_gap > cfg.max_rim_gap:
            return _SealResult(sealed=False)

        quality = min(max(1.0 - rim_gap / cfg.max_rim_gap, 0.0), 1.0)
        n_W = -plane_normal if float(plane_normal @ z_W) > 0.0 else plane_normal
        return _SealResult(sealed=True, body_index=centre.body_index, p_WC=centre.p_WH,
                           seal_quality=quality, n_W=n_W)

    def normal_at(self, query: QueryObject, p_W: np.ndarray,
                  toward_W: np.ndarray) -> np.ndarray | None:
        """The outward normal of the object surface at p_W, seen from ``toward_W`` (a ray
        cast back at p_W from 5 mm along it), or None when nothing is hit there."""
        hit = self._cast(query, p_W + 0.005 * toward_W, -toward_W, 0.01)
        return None if hit is None else hit.n_W

    def _is_convex_mesh(self, query: QueryObject, geometry_id: GeometryId) -> bool:
        if self._convex_ids is None:
            inspector = query.inspector()
            self._convex_ids = {g for g in self._geometry_to_body
                                if isinstance(inspector.GetShape(g), Convex | Mesh)}
        return geometry_id in self._convex_ids

    @staticmethod
    def _normal_off_surface(query: QueryObject, geometry_id: GeometryId, p_WQ: np.ndarray, *,
                            fallback: np.ndarray) -> np.ndarray:
        """The outward normal of a convex mesh seen from a point just outside it: Drake's
        gradient on the surface of a Convex itself is not reliable, one off it is."""
        for result in query.ComputeSignedDistanceToPoint(p_WQ, 2 * _NORMAL_PROBE_M):
            if result.id_G == geometry_id:
                return np.asarray(result.grad_W, dtype=float).reshape(3)
        return fallback

    def _cast(
        self, query: QueryObject, p_WS: np.ndarray, z_W: np.ndarray, max_range: float,
        *, mesh_normal: bool = True,
    ) -> _Hit | None:
        """Sphere-traces the ray p_WS + t z_W, t in [0, max_range], on candidate bodies.

        Returns the first hit, or None if the ray leaves the range, the nearest
        geometry is not a candidate body's, or it does not converge. On a convex mesh
        the hit's normal is taken just off the surface (one more query) unless
        ``mesh_normal`` is False, when it is Drake's gradient on the surface.
        """
        t = t_outside = 0.0
        outside = None
        for _ in range(_MAX_TRACE_STEPS):
            best = self._nearest(query, p_WS + t * z_W, max_range - t + _HIT_TOLERANCE)
            if best is None:
                return None
            hit = abs(best.distance) <= _HIT_TOLERANCE
            # A ray that has stepped inside has crossed the surface between the last
            # point outside and here: Drake's distance to an ellipsoid is inexact by up to
            # ~0.1 mm near its surface (and at some points on it reads -1 m), so the trace
            # can overshoot there and, stepping back and forth, never come within the
            # tolerance (the ray counted as a miss, speckling an ellipsoid's seals).
            if not hit and outside is not None and best.distance < -_HIT_TOLERANCE:
                t, best = self._bisect(query, p_WS, z_W, t_outside, t, outside=outside)
                hit = True
            if hit:
                p_WQ = p_WS + t * z_W
                n_W = np.asarray(best.grad_W, dtype=float).reshape(3)
                on_mesh = self._is_convex_mesh(query, best.id_G)
                if on_mesh and mesh_normal:
                    n_W = self._normal_off_surface(query, best.id_G, p_WQ - _NORMAL_PROBE_M * z_W,
                                                   fallback=n_W)
                return _Hit(
                    t=t,
                    p_WH=p_WQ,
                    n_W=n_W / max(np.linalg.norm(n_W), 1e-12),
                    body_index=self._geometry_to_body[best.id_G],
                    on_mesh=on_mesh,
                )
            if best.distance > 0.0:
                t_outside, outside = t, best
            t += best.distance
            if t > max_range:
                return None
        return None

    def _nearest(self, query: QueryObject, p_WQ: np.ndarray, within: float):
        """The nearest candidate body's SignedDistanceToPoint within ``within``, or None."""
        best = None
        for result in query.ComputeSignedDistanceToPoint(p_WQ, within):
            if result.id_G in self._geometry_to_body and (
                best is None or result.distance < best.distance
            ):
                best = result
        return best

    def _bisect(self, query: QueryObject, p_WS: np.ndarray, z_W: np.ndarray,
                t_outside: float, t_inside: float, *, outside):
        """(t, distance result) where the ray crosses the surface between a point outside
        (``outside`` its result) and one inside, to a few micrometres, taken on the outside
        (where the gradient is sound)."""
        for _ in range(_BISECTION_STEPS):
            t_mid = 0.5 * (t_outside + t_inside)
            mid = self._nearest(query, p_WS + t_mid * z_W, t_inside - t_outside + _HIT_TOLERANCE)
            if mid is not None and mid.distance > 0.0 and np.linalg.norm(mid.grad_W) > 0.5:
                t_outside, outside = t_mid, mid
            else:
                t_inside = t_mid
        return t_outside, outside


def full_vacuum_pull(config: SuctionConfig) -> float:
    """Δp · A (N): the cup's pull at full vacuum and contact."""
    return config.vacuum_kpa * 1e3 * math.pi * (config.cup_diameter / 2) ** 2


# An object heavier than the cup's pull divided by this is likely to drop: the carry's
# accelerations and a grasp off the centre of mass take the rest.
HOLDING_MARGIN = 2.0


def heavy_objects_warning(config: SuctionConfig, masses_kg: list[float], *,
                          gravity: float = 9.81) -> str | None:
    """A line when some objects weigh more than 1 / HOLDING_MARGIN of what the cup holds
    at full vacuum (Δp · A); None when every object is light enough."""
    pull = full_vacuum_pull(config)
    limit = pull / (gravity * HOLDING_MARGIN)
    heavy = [m for m in masses_kg if m > limit]
    if not heavy:
        return None
    return (f"suction: {len(heavy)} of {len(masses_kg)} objects weigh more than "
            f"{limit:.2f} kg (the heaviest {max(heavy):.2f} kg), half of what the "
            f"{config.cup_diameter * 1000:g} mm cup holds at {config.vacuum_kpa:g} kPa "
            f"({pull:.1f} N); they are likely to drop (raise suction.vacuum_kpa or "
            f"suction.cup_diameter, or lighten the clutter)")


class SuctionGripper(LeafSystem):
    """Suction cup force element for a MultibodyPlant.

    .. pydrake_system::

        name: SuctionGripper
        input_ports:
        - query_object
        - body_poses
        - body_spatial_velocities
        - vacuum_command
        output_ports:
        - spatial_forces
        - suction_state

    - query_object: SceneGraph's QueryObject (abstract).
    - body_poses: plant.get_body_poses_output_port() (abstract list of
      RigidTransform, indexed by BodyIndex).
    - body_spatial_velocities: plant.get_body_spatial_velocities_output_port()
      (abstract list of SpatialVelocity, indexed by BodyIndex): the lip
      moment's damping. Needed when lip_tilt_frequency_hz is set.
    - vacuum_command: 1-vector, pump command, clipped to 0..1 (unconnected = 0).
    - spatial_forces: abstract list of ExternallyAppliedSpatialForce, for
      plant.get_applied_spatial_force_input_port(). Empty when nothing is pulled.
    - suction_state: abstract SuctionState.

    Seal test (periodic, every update_period_s): rays parallel to the cup axis are
    cast (sphere tracing on the signed-distance field of the candidate bodies)
    from the cup centre and from rim_samples points on the lip circle. A seal
    needs every ray to hit the same body; the centre within seal_distance; the
    centre normal within max_seal_angle_deg of the (reversed) cup axis; the hit
    points within max_rim_gap of their best-fit plane; and the curvature radius
    estimated from the normals (chord / (2 sin(Δθ/2))) at least
    min_radius_of_curvature_factor × cup radius. On a mesh (Convex or Mesh
    geometry), whose facet normals jump at every edge, the tilt is that of the
    hit points' best-fit plane and the curvature that of a quadric through them
    (:func:`points_curvature_radius`), so the rule does not depend on how the
    surface is tessellated.

    Vacuum: v ← v* + (v - v*) exp(-h/τ) with v* = command if sealed else 0 and τ
    = rise_time_s when rising, decay_time_s when falling.

    Force: F = v · Δp · A · f(gap), pulling the target toward the cup along the
    cup axis, applied at the stored contact point Bq on the target; -F acts on
    the tool at the same world point, so the pair has zero net force and moment.
    f is 1 at contact and falls smoothly to 0 at seal_distance. No damping is
    added: the pull has zero stiffness at contact (where a held object sits) and
    the contact model already dissipates the approach; the only region with
    stiffness (pull-in over a few mm) is passed through once.

    Limits (max_pull_in_speed 0.3 m/s and max_pull_acceleration 300 m/s² by
    default; max_pull_in_acceleration off): until the target has touched the cup
    face since it sealed, the pull is at most its mass times
    max_pull_in_acceleration, and at most what closes it on the cup at
    max_pull_in_speed in one plant step (its mass times (that speed - its closing
    speed) / the step), which binds on light objects and barely on heavy ones;
    after, at most its mass times max_pull_acceleration. The force is explicit,
    and a discrete contact solver only meets it once the bodies touch: a full
    18.8 N on a 17 g box sealed 1 mm away is an impulse of 4.5 m/s in one 4 ms
    step, and it ended 6 mm inside the cup, from where the box tipped until the
    seal broke. Whatever limit binds, the lip moment's cap is the unlimited
    pull's.

    Lip moment (lip_tilt_frequency_hz; on by default): once the target has
    touched the face while sealed, a couple τ = k θ â - c ω⊥ acts on it (and -τ
    on the tool), where θ â turns the seal-time surface normal n back onto the
    cup axis and ω⊥ is the relative angular velocity across the axis. k = I ω²
    and c = 2 ζ ω I with I the target's rotational inertia about the seal point,
    least across the cup axis; |τ| is capped at the pull times the lip radius.
    """

    def __init__(
        self,
        plant: MultibodyPlant,
        *,
        tip_frame: Frame,
        config: SuctionConfig,
        object_bodies: Sequence[RigidBody] | None = None,
    ) -> None:
        """Builds the gripper.

        Args:
            plant: A finalized MultibodyPlant registered with a SceneGraph.
            tip_frame: The cup's suction_tip frame: origin at the cup face, +z
                pointing out of the cup.
            config: Suction parameters.
            object_bodies: Bodies that may be picked. Default: every free body
                (floating base body, or child of a quaternion/rpy floating joint
                to World) not in the tool's model instance.
        """
        super().__init__()
        if not plant.is_finalized():
            raise ValueError("SuctionGripper needs a finalized MultibodyPlant")
        if not plant.geometry_source_is_registered():
            raise ValueError("SuctionGripper needs a plant registered with a SceneGraph")
        check_suction_config(config)
        self._config = config
        self._tool_body = tip_frame.body()
        self._X_BT = tip_frame.GetFixedPoseInBodyFrame()
        self._radius = 0.5 * config.cup_diameter
        self._max_force = full_vacuum_pull(config)
        self._tan_max_angle = math.tan(math.radians(config.max_seal_angle_deg))
        self._cos_max_angle = math.cos(math.radians(config.max_seal_angle_deg))
        if config.lip_tilt_frequency_hz is not None and plant.time_step() > 0.0:
            check_lip_tilt_stability(config, plant.time_step())
        self._time_step = plant.time_step()  # 0 for a continuous plant: no speed limit

        if object_bodies is None:
            tool_instance = self._tool_body.model_instance()
            object_bodies = [
                body for body in _free_bodies(plant) if body.model_instance() != tool_instance
            ]
        self._body_names: dict[int, str] = {}
        self._masses: dict[int, float] = {}  # kg, what the pull's limits scale with
        # (p_BoBcm_B, I_Bcm_B): where the lip moment's inertia comes from.
        self._inertias: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._geometry_to_body: dict[GeometryId, int] = {}
        for body in object_bodies:
            if body.index() == self._tool_body.index():
                raise ValueError("object_bodies must not contain the tool body")
            self._body_names[int(body.index())] = body.name()
            self._masses[int(body.index())] = float(body.default_mass())
            self._inertias[int(body.index())] = (
                np.array(body.default_com()),
                np.array(body.default_rotational_inertia().CopyToFullMatrix3()))
            for geometry_id in plant.GetCollisionGeometriesForBody(body):
                self._geometry_to_body[geometry_id] = int(body.index())

        self._tester = SealTester(config, geometry_to_body=self._geometry_to_body)
        self._bounds: dict[int, float] | None = None  # Filled from the first QueryObject.
        self._backoff = self._tester.backoff

        self._query_port = self.DeclareAbstractInputPort(
            "query_object", AbstractValue.Make(QueryObject())
        )
        self._poses_port = self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()])
        )
        self._velocities_port = self.DeclareAbstractInputPort(
            "body_spatial_velocities", AbstractValue.Make([SpatialVelocity()])
        )
        self._command_port = self.DeclareVectorInputPort("vacuum_command", 1)

        self._vacuum_index = self.DeclareDiscreteState(1)
        self._memory_index = self.DeclareAbstractState(AbstractValue.Make(_SealMemory()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(
            config.update_period_s, 0.0, self._unrestricted_update
        )
        self.DeclareForcedUnrestrictedUpdateEvent(self._unrestricted_update)

        # Outputs depend on the stored state and the body poses only (never on the
        # geometry query), so evaluating the forces each plant step stays cheap.
        output_prerequisites = {
            self.all_state_ticket(),
            self.input_port_ticket(self._poses_port.get_index()),
            self.input_port_ticket(self._velocities_port.get_index()),
        }
        self._forces_port = self.DeclareAbstractOutputPort(
            "spatial_forces",
            lambda: AbstractValue.Make([ExternallyAppliedSpatialForce()]),
            self._calc_spatial_forces,
            prerequisites_of_calc=output_prerequisites,
        )
        self._state_port = self.DeclareAbstractOutputPort(
            "suction_state",
            lambda: AbstractValue.Make(SuctionState()),
            self._calc_suction_state,
            prerequisites_of_calc=output_prerequisites,
        )

    # ---- Port accessors -------------------------------------------------------

    def query_object_input_port(self) -> InputPort:
        """Returns the QueryObject input port."""
        return self._query_port

    def body_poses_input_port(self) -> InputPort:
        """Returns the body poses (list of RigidTransform) input port."""
        return self._poses_port

    def body_spatial_velocities_input_port(self) -> InputPort:
        """Returns the body spatial velocities (list of SpatialVelocity) input port."""
        return self._velocities_port

    def vacuum_command_input_port(self) -> InputPort:
        """Returns the 1-vector vacuum command input port (0..1)."""
        return self._command_port

    def spatial_forces_output_port(self) -> OutputPort:
        """Returns the output port of ExternallyAppliedSpatialForce list."""
        return self._forces_port

    def suction_state_output_port(self) -> OutputPort:
        """Returns the SuctionState output port."""
        return self._state_port

    # ---- Public helpers -------------------------------------------------------

    def config(self) -> SuctionConfig:
        """Returns the configuration this gripper was built with."""
        return self._config

    def seal_tester(self) -> SealTester:
        """The seal test this gripper runs (its rules, on its object bodies)."""
        return self._tester

    def max_holding_force(self) -> float:
        """Returns Δp · A (N): the pull at full vacuum and contact."""
        return self._max_force

    def object_body_indices(self) -> list[BodyIndex]:
        """Returns the indices of the bodies this gripper may pick."""
        return [BodyIndex(i) for i in sorted(self._body_names)]

    # ---- Periodic update (expensive) -----------------------------------------

    def _unrestricted_update(self, context: Context, state: State) -> None:
        """Runs the seal test and advances the vacuum dynamics by one period."""
        cfg = self._config
        command = self._read_command(context)
        vacuum = float(context.get_discrete_state(self._vacuum_index).GetAtIndex(0))
        memory: _SealMemory = context.get_abstract_state(self._memory_index).get_value()

        poses = self._poses_port.Eval(context)
        seal = self._detect_seal(context, poses)

        target = command if seal.sealed else 0.0
        tau = cfg.rise_time_s if target > vacuum else cfg.decay_time_s
        vacuum = target + (vacuum - target) * math.exp(-cfg.update_period_s / tau)
        vacuum = min(max(vacuum, 0.0), 1.0)

        if seal.sealed:
            X_WB = poses[seal.body_index]
            p_BoBq_B = X_WB.inverse().multiply(seal.p_WC)
            same_body = seal.body_index == memory.body_index
            gap, z_W = self._gap(poses, seal.p_WC)
            n_B = (memory.n_B if same_body and memory.n_B is not None
                   else tuple(float(x) for x in X_WB.rotation().inverse().multiply(seal.n_W)))
            memory = _SealMemory(
                sealed=True,
                body_index=seal.body_index,
                p_BoBq_B=tuple(float(x) for x in p_BoBq_B),
                seal_quality=seal.seal_quality,
                touched=(same_body and memory.touched) or gap <= 0.0,
                n_B=n_B,
                tilt_inertia=self._tilt_inertia(seal.body_index, X_WB, seal.p_WC, z_W),
            )
        elif vacuum > _VACUUM_EPSILON and memory.body_index is not None:
            # Seal lost: residual vacuum keeps pulling the last target while it vents.
            memory = _SealMemory(
                sealed=False, body_index=memory.body_index, p_BoBq_B=memory.p_BoBq_B,
                touched=memory.touched, n_B=memory.n_B,
            )
        else:
            memory = _SealMemory()
            vacuum = 0.0

        state.get_mutable_discrete_state(self._vacuum_index).SetAtIndex(0, vacuum)
        state.get_mutable_abstract_state(self._memory_index).set_value(memory)

    def _tilt_inertia(self, body_index: int, X_WB: RigidTransform, p_WQ: np.ndarray,
                      z_W: np.ndarray) -> float:
        """The body's least rotational inertia (kg m²) about an axis through Q across z_W."""
        p_BoBcm_B, I_Bcm_B = self._inertias[body_index]
        R_WB = X_WB.rotation().matrix()
        d_W = p_WQ - X_WB.multiply(p_BoBcm_B)
        I_Q_W = (R_WB @ I_Bcm_B @ R_WB.T
                 + self._masses[body_index] * (float(d_W @ d_W) * np.eye(3) - np.outer(d_W, d_W)))
        # Two unit axes across the cup axis.
        helper = np.array([1.0, 0.0, 0.0]) if abs(z_W[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(z_W, helper)
        u /= np.linalg.norm(u)
        across = np.stack([u, np.cross(z_W, u)], axis=1)
        return float(np.linalg.eigvalsh(across.T @ I_Q_W @ across)[0])

    def _read_command(self, context: Context) -> float:
        """Returns the clipped vacuum command (0 when the port is unconnected)."""
        if not self._command_port.HasValue(context):
            return 0.0
        value = float(self._command_port.Eval(context)[0])
        if not math.isfinite(value):
            return 0.0
        return min(max(value, 0.0), 1.0)

    def _bounding_radii(self, query: QueryObject) -> dict[int, float]:
        """Radius about each candidate body's origin that holds all its collision geometry."""
        if self._bounds is None:
            inspector = query.inspector()
            bounds: dict[int, float] = {}
            for geometry_id, body_index in self._geometry_to_body.items():
                offset = float(np.linalg.norm(inspector.GetPoseInFrame(geometry_id).translation()))
                radius = offset + _shape_radius(inspector.GetShape(geometry_id))
                bounds[body_index] = max(bounds.get(body_index, 0.0), radius)
            self._bounds = bounds
        return self._bounds

    def _any_body_near(self, query: QueryObject, poses: list[RigidTransform],
                       p_WT: np.ndarray, reach: float) -> bool:
        """Cheap pre-check on bounding spheres: can any candidate body be within reach?"""
        bounds = self._bounding_radii(query)
        if not bounds:  # An empty tote: nothing to seal on.
            return False
        centres = np.array([poses[index].translation() for index in bounds])
        radii = np.fromiter(bounds.values(), float, len(bounds))
        return bool(np.any(np.linalg.norm(centres - p_WT, axis=1) - radii <= reach))

    def _detect_seal(self, context: Context, poses: list[RigidTransform]) -> _SealResult:
        """Casts the centre and rim rays and applies the seal rules."""
        cfg = self._config
        query: QueryObject = self._query_port.Eval(context)
        X_WT = poses[int(self._tool_body.index())].multiply(self._X_BT)
        centre_range = self._backoff + cfg.seal_distance
        reach = centre_range + self._radius * (1.0 + self._tan_max_angle) + cfg.max_rim_gap
        if not self._any_body_near(query, poses, X_WT.translation(), reach):
            return _SealResult(sealed=False)
        return self._tester.seal_at(query, X_WT)

    # ---- Outputs (cheap) ------------------------------------------------------

    def _gap(self, poses: list[RigidTransform], p_WQ: np.ndarray) -> tuple[float, np.ndarray]:
        """(axial distance (m) of a world point in front of the cup face, < 0 when pressed
        in; the cup axis z_W)."""
        X_WT = poses[int(self._tool_body.index())].multiply(self._X_BT)
        z_W = X_WT.rotation().matrix()[:, 2]
        return float((p_WQ - X_WT.translation()) @ z_W), z_W

    def _pull(self, context: Context) -> _Pull | None:
        """The pull on the stored target (None without one)."""
        memory: _SealMemory = context.get_abstract_state(self._memory_index).get_value()
        if memory.body_index is None:
            return None
        cfg = self._config
        vacuum = float(context.get_discrete_state(self._vacuum_index).GetAtIndex(0))
        poses = self._poses_port.Eval(context)
        p_WBq = poses[memory.body_index].multiply(np.array(memory.p_BoBq_B))
        gap, z_W = self._gap(poses, p_WBq)
        physical = vacuum * self._max_force * _distance_factor(gap, cfg.seal_distance)
        magnitude = physical
        mass = self._masses[memory.body_index]
        limit = cfg.max_pull_acceleration if memory.touched else cfg.max_pull_in_acceleration
        if limit is not None:
            magnitude = min(magnitude, mass * limit)
        if (cfg.max_pull_in_speed is not None and self._time_step > 0.0
                and not memory.touched and magnitude > 0.0):
            closing = self._closing_speed(context, memory.body_index, p_WBq, z_W)
            magnitude = min(magnitude, max(mass * (cfg.max_pull_in_speed - closing)
                                           / self._time_step, 0.0))
        return _Pull(magnitude, physical, gap, p_WBq, z_W)

    def _closing_speed(self, context: Context, body_index: int, p_WQ: np.ndarray,
                       z_W: np.ndarray) -> float:
        """How fast (m/s) the body's point at p_WQ approaches the cup along its axis,
        relative to the cup (> 0 while it is drawn in)."""
        if not self._velocities_port.HasValue(context):
            raise RuntimeError(
                "SuctionGripper: max_pull_in_speed is set, so body_spatial_velocities must be "
                "connected (plant.get_body_spatial_velocities_output_port())")
        velocities = self._velocities_port.Eval(context)
        poses = self._poses_port.Eval(context)

        def point_velocity(index: int) -> np.ndarray:
            V = velocities[index]
            r = p_WQ - poses[index].translation()
            return V.translational() + np.cross(V.rotational(), r)

        tool = int(self._tool_body.index())
        return -float((point_velocity(body_index) - point_velocity(tool)) @ z_W)

    def _lip_moment(self, context: Context, memory: _SealMemory, poses: list[RigidTransform],
                    magnitude: float, z_W: np.ndarray) -> np.ndarray:
        """The couple τ_W (N m) the sealed lip puts on the target (zero when it carries none)."""
        frequency = self._config.lip_tilt_frequency_hz
        if frequency is None or not (memory.sealed and memory.touched) or memory.n_B is None:
            return np.zeros(3)
        if not self._velocities_port.HasValue(context):
            raise RuntimeError(
                "SuctionGripper: lip_tilt_frequency_hz is set, so body_spatial_velocities must be "
                "connected (plant.get_body_spatial_velocities_output_port())")
        omega = 2.0 * math.pi * frequency
        stiffness = memory.tilt_inertia * omega**2
        damping = 2.0 * self._config.lip_tilt_damping_ratio * omega * memory.tilt_inertia
        n_W = poses[memory.body_index].rotation().multiply(np.array(memory.n_B))
        axis_W = np.cross(n_W, -z_W)  # θ â: turns n_W onto -z_W
        sin_tilt = float(np.linalg.norm(axis_W))
        tau_W = np.zeros(3)
        if sin_tilt > 1e-12:
            tau_W = stiffness * math.atan2(sin_tilt, -float(n_W @ z_W)) / sin_tilt * axis_W
        velocities = self._velocities_port.Eval(context)
        w_W = (velocities[memory.body_index].rotational()
               - velocities[int(self._tool_body.index())].rotational())
        tau_W -= damping * (w_W - float(w_W @ z_W) * z_W)
        cap = magnitude * self._radius
        size = float(np.linalg.norm(tau_W))
        return tau_W * (cap / size) if size > cap else tau_W

    def _calc_spatial_forces(self, context: Context, output: AbstractValue) -> None:
        """Equal and opposite pulls (and lip couples) on the target and the tool."""
        pull = self._pull(context)
        forces: list[ExternallyAppliedSpatialForce] = []
        if pull is not None and (pull.force > 0.0 or pull.physical > 0.0):
            p_WBq, z_W = pull.p_WBq, pull.z_W
            memory: _SealMemory = context.get_abstract_state(self._memory_index).get_value()
            poses = self._poses_port.Eval(context)
            X_WTool = poses[int(self._tool_body.index())]
            f_W = pull.force * z_W  # Force on the tool; the object gets -f_W (toward cup).
            tau_W = self._lip_moment(context, memory, poses, pull.physical, z_W)

            on_object = ExternallyAppliedSpatialForce()
            on_object.body_index = BodyIndex(memory.body_index)
            on_object.p_BoBq_B = np.array(memory.p_BoBq_B)
            on_object.F_Bq_W = SpatialForce(tau=tau_W, f=-f_W)

            on_tool = ExternallyAppliedSpatialForce()
            on_tool.body_index = self._tool_body.index()
            on_tool.p_BoBq_B = X_WTool.inverse().multiply(p_WBq)
            on_tool.F_Bq_W = SpatialForce(tau=-tau_W, f=f_W)
            forces = [on_object, on_tool]
        output.set_value(forces)

    def _calc_suction_state(self, context: Context, output: AbstractValue) -> None:
        """Reports seal, vacuum, force and gap."""
        memory: _SealMemory = context.get_abstract_state(self._memory_index).get_value()
        vacuum = float(context.get_discrete_state(self._vacuum_index).GetAtIndex(0))
        pull = self._pull(context)
        sealed_index = memory.body_index if memory.sealed else None
        output.set_value(
            SuctionState(
                sealed=memory.sealed,
                body_index=sealed_index,
                body_name=None if sealed_index is None else self._body_names[sealed_index],
                seal_quality=memory.seal_quality if memory.sealed else 0.0,
                vacuum=vacuum,
                holding_force_N=0.0 if pull is None else pull.force,
                distance_m=math.inf if pull is None else pull.gap,
            )
        )


def connect_suction_inputs(builder: DiagramBuilder, suction: "SuctionGripper",
                           plant: MultibodyPlant, scene_graph: SceneGraph) -> None:
    """Connects the gripper's geometry, pose and velocity inputs to its plant and SceneGraph."""
    builder.Connect(scene_graph.get_query_output_port(), suction.query_object_input_port())
    builder.Connect(plant.get_body_poses_output_port(), suction.body_poses_input_port())
    builder.Connect(plant.get_body_spatial_velocities_output_port(),
                    suction.body_spatial_velocities_input_port())


def _shape_radius(shape: Shape) -> float:
    """Radius of a sphere about the shape's origin that holds it (inf when unknown)."""
    return bounding_radius(shape, unknown_radius_m=math.inf)


def _free_bodies(plant: MultibodyPlant) -> list[RigidBody]:
    """Bodies with six free dofs to World: floating base bodies and explicit floating joints."""
    bodies = {int(index): plant.get_body(index) for index in plant.GetFloatingBaseBodies()}
    for joint_index in plant.GetJointIndices():
        joint = plant.get_joint(joint_index)
        if joint.parent_body().index() == plant.world_body().index() and joint.type_name() in (
            "quaternion_floating",
            "rpy_floating",
        ):
            bodies[int(joint.child_body().index())] = joint.child_body()
    return [bodies[index] for index in sorted(bodies)]


def check_suction_config(config: SuctionConfig) -> None:
    """Raises ConfigProblem naming the first SuctionConfig field outside its valid range."""
    for name in ("cup_diameter", "seal_distance", "rise_time_s", "decay_time_s",
                 "update_period_s", "max_rim_gap"):
        positive(name, getattr(config, name))
    if not 0.0 < config.vacuum_kpa < 101.325:
        raise ConfigProblem("vacuum_kpa",
                            f"expected 0 < vacuum_kpa < 101.325 (kPa), got {config.vacuum_kpa}")
    if not 0.0 <= config.max_seal_angle_deg < 90.0:
        raise ConfigProblem("max_seal_angle_deg",
                            f"expected 0 <= angle < 90, got {config.max_seal_angle_deg}")
    if int(config.rim_samples) != config.rim_samples or config.rim_samples < 3:
        raise ConfigProblem("rim_samples", f"expected an integer >= 3, got {config.rim_samples}")
    if config.min_radius_of_curvature_factor < 1.0:
        raise ConfigProblem("min_radius_of_curvature_factor",
                            f"expected >= 1, got {config.min_radius_of_curvature_factor}")
    for name in ("max_pull_in_acceleration", "max_pull_in_speed", "max_pull_acceleration"):
        if getattr(config, name) is not None:
            positive(name, getattr(config, name))
    if config.lip_tilt_frequency_hz is not None:
        positive("lip_tilt_frequency_hz", config.lip_tilt_frequency_hz)
    non_negative("lip_tilt_damping_ratio", config.lip_tilt_damping_ratio)
    pull_in, hold = config.max_pull_in_acceleration, config.max_pull_acceleration
    if pull_in is not None and hold is not None and not hold >= pull_in:
        raise ConfigProblem("max_pull_acceleration",
                            f"expected >= max_pull_in_acceleration ({pull_in}), got {hold}")


def check_lip_tilt_stability(config: SuctionConfig, time_step: float) -> None:
    """Raises ConfigProblem when the explicit lip moment would be near unstable at time_step."""
    omega_h = 2.0 * math.pi * config.lip_tilt_frequency_hz * time_step
    margin = omega_h**2 + 4.0 * config.lip_tilt_damping_ratio * omega_h
    if margin > 2.0:
        raise ConfigProblem(
            "lip_tilt_frequency_hz",
            f"expected (ωh)² + 4ζωh <= 2 at the plant time step {time_step} s, got {margin:.2f} "
            f"(f = {config.lip_tilt_frequency_hz} Hz, ζ = {config.lip_tilt_damping_ratio}); "
            "lower the frequency or the damping ratio")
