"""Suction inverse kinematics: the cup on a point, its axis along an approach direction.

:class:`SuctionIk` solves Drake's ``InverseKinematics`` on the full plant with
the free objects held at their poses in the given context: equal lower and
upper bounds on their positions. (``InverseKinematics`` in Drake 1.51 also turns
bodies locked in the context into such bounds; bounds need no change to the
caller's lock flags and cost the same.)

Collision avoidance is lazy and limited to pairs that involve the robot: a
first solve has only the kinematic constraints; its answer is checked with one
signed-distance query, and only when some robot pair is too close are distance
constraints added, for the robot pairs near that answer, and the problem solved
again warm-started (a small active set, a few rounds at most). Pairs between
objects, bins and table (objects resting on each other are always in contact)
are never constrained, and the target object is exempt.

Every answer is verified independently (forward kinematics, joint limits,
signed distance) before it is reported as solved.

:meth:`SuctionIk.solve_near` is the fast path for a target next to a known
posture (the samples of a straight line): a few Gauss-Newton steps from that
posture (the least joint motion that meets the target), verified the same way,
and the full solve only when that answer does not pass.
"""

import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from pydrake.geometry import (
    Convex,
    GeometryId,
    Mesh,
    QueryObject,
    Role,
    SignedDistancePair,
)
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, JacobianWrtVariable, ModelInstanceIndex, RigidBody
from pydrake.solvers import SnoptSolver, Solve, SolverOptions
from pydrake.systems.framework import Context

from planning.camera_view import bounding_half_extents, bounding_radius

# Self-collision (robot against robot, non-adjacent links) only needs to be non-penetrating:
# the folded home posture already has links within a few millimetres of each other.
SELF_MIN_DISTANCE_M = 0.0
# Robot pairs closer than their bound plus this margin join the active set of distance
# constraints when a solution is too close to something.
_ACTIVE_MARGIN_M = 0.015
# Collision rounds (solve, check, add pairs) per seed.
_MAX_COLLISION_ROUNDS = 3
# SNOPT's major iteration cap: a kinematic solve converges in 10-30; a distance-constrained
# one that has not converged by then rarely does (it runs to the default 1000 otherwise).
_MAJOR_ITERATIONS = 100
# Answers from different seeds closer than this (rad, every joint) count as the same.
_SAME_SOLUTION_RAD = 1e-2
# Cup rolls tried (rad) when a solution is too close to something: every 15 degrees,
# nearest first, then every 2.5 degrees around the best of those.
_ROLL_COARSE = tuple(sorted((math.radians(15 * k) for k in range(-11, 13) if k), key=abs))
_ROLL_FINE = tuple(sorted((math.radians(2.5 * k) for k in range(-3, 4) if k), key=abs))
# Share of the position and axis tolerances the solver is asked to meet: SNOPT meets its
# constraints to ~1e-6 in their own units (the cosine of the axis angle), which is a few
# thousandths of a degree, and the verification allows no more than the tolerance.
_SOLVER_SHARE = 0.9
# Slack when verifying a solution: the solver meets its constraints to about 1e-6.
_LIMIT_SLACK = 1e-6
_DISTANCE_SLACK_M = 1e-4
_ANGLE_SLACK_DEG = 1e-3
# Gauss-Newton steps of solve_near, and the residual (m, and the sine of the axis angle)
# at which it stops: far inside the tolerances, reached in 2-4 steps from a nearby seed.
_NEWTON_STEPS = 8
_NEWTON_RESIDUAL = 1e-9


@dataclass
class IkOptions:
    """Tolerances and weights of :class:`SuctionIk`.

    Attributes:
        position_tolerance_m: largest distance of the tip from its target (m).
        axis_tolerance_deg: largest angle between the tip z axis and z_W (deg).
        min_distance_m: smallest signed distance of the robot to bins, table
            and non-target objects (m).
        nominal_weight: weight of the cost |q - nominal_q|² that picks one of
            the postures (the cup is symmetric about its axis, so one joint is
            free) and keeps the arm near a familiar posture.
        follow_normal: whether callers approach along the surface normal (z_W =
            -n_W) rather than vertically; documentation only, IK takes z_W.
    """

    position_tolerance_m: float = 5e-4
    axis_tolerance_deg: float = 1.0
    min_distance_m: float = 0.004
    nominal_weight: float = 1.0
    follow_normal: bool = False


@dataclass
class IkSolution:
    """The outcome of one :meth:`SuctionIk.solve`.

    Attributes:
        success: the answer passed the independent check.
        q: the robot's joint positions (6,) when successful, else None.
        reason: "solved"; "unreachable" (no posture puts the cup there within
            the joint limits); or "infeasible" (reachable, but not without
            coming too close to something).
        tip_error_m: distance of the tip from its target in the best answer (m).
        axis_error_deg: angle of the tip z axis from z_W in the best answer (deg).
        solve_time_s: wall time of the whole solve, all seeds and rounds (s).
    """

    success: bool
    q: np.ndarray | None
    reason: str
    tip_error_m: float
    axis_error_deg: float
    solve_time_s: float


@dataclass
class _Check:
    """The independent verification of one answer.

    margin is the smallest (distance - bound) over the robot pairs near it (m).
    """

    q: np.ndarray
    tip_error_m: float
    axis_error_deg: float
    kinematic_ok: bool
    clearance_ok: bool = True
    margin: float = math.inf
    close_pairs: list[SignedDistancePair] = field(default_factory=list)


def robot_positions_indices(plant: MultibodyPlant, robot: ModelInstanceIndex) -> np.ndarray:
    """Indices of the robot's generalized positions in the plant's q."""
    joints = [plant.get_joint(j) for j in plant.GetJointIndices(robot)]
    return _sorted_ranges((j.position_start(), j.num_positions()) for j in joints)


def robot_velocity_indices(plant: MultibodyPlant, robot: ModelInstanceIndex) -> np.ndarray:
    """Indices of the robot's generalized velocities in the plant's v."""
    joints = [plant.get_joint(j) for j in plant.GetJointIndices(robot)]
    return _sorted_ranges((j.velocity_start(), j.num_velocities()) for j in joints)


def _sorted_ranges(starts_and_counts: Iterable[tuple[int, int]]) -> np.ndarray:
    indices = [i for start, count in starts_and_counts for i in range(start, start + count)]
    return np.array(sorted(indices), dtype=int)


def collision_geometries(plant: MultibodyPlant, bodies: Iterable[RigidBody]) -> set[GeometryId]:
    """The collision geometries of some bodies."""
    return {gid for body in bodies for gid in plant.GetCollisionGeometriesForBody(body)}


def robot_geometries(plant: MultibodyPlant, robot: ModelInstanceIndex) -> set[GeometryId]:
    """The collision geometries of every body of the robot model instance."""
    return collision_geometries(plant, (plant.get_body(b) for b in plant.GetBodyIndices(robot)))


def fixed_robot_geometries(plant: MultibodyPlant, robot: ModelInstanceIndex
                           ) -> set[GeometryId]:
    """The collision geometries of the robot's bodies welded to the world (its base)."""
    welded = {int(b.index()) for b in plant.GetBodiesWeldedTo(plant.world_body())}
    return collision_geometries(plant, (plant.get_body(b) for b in plant.GetBodyIndices(robot)
                                        if int(b) in welded))


def robot_distance_pairs(query: QueryObject, *, robot_geometries: set[GeometryId],
                         max_distance: float, ignore_geometries: set[GeometryId] = frozenset(),
                         fixed_geometries: set[GeometryId] = frozenset()
                         ) -> list[tuple[SignedDistancePair, bool]]:
    """Signed-distance pairs within max_distance that involve the robot, with an is-self flag.

    Pairs without a robot geometry (objects on objects, objects on bins), pairs
    with an ignored geometry (the target object) and pairs of a ``fixed_geometries``
    one (the robot's base) with anything but the robot are dropped; SceneGraph's own
    filters already drop adjacent links and anchored-anchored pairs.
    """
    result = []
    for pair in query.ComputeSignedDistancePairwiseClosestPoints(max_distance):
        a_robot, b_robot = pair.id_A in robot_geometries, pair.id_B in robot_geometries
        if not (a_robot or b_robot):
            continue
        if pair.id_A in ignore_geometries or pair.id_B in ignore_geometries:
            continue
        if ((pair.id_A in fixed_geometries and not b_robot)
                or (pair.id_B in fixed_geometries and not a_robot)):
            continue
        result.append((pair, a_robot and b_robot))
    return result


class RobotDistances:
    """The signed-distance pairs of :func:`robot_distance_pairs`, computed pair by pair.

    SceneGraph's all-pairs query also works out every contact among the resting
    objects, which the planner never needs. This asks only for the pairs that
    involve the robot (or a body it holds) and whose bounding spheres come within
    the distance of interest, so it returns the same pairs for a fraction of the
    cost. The unfiltered pairs of proximity geometries are listed once per
    geometry version of the SceneGraph.

    ``attached_geometries`` (a held object's) count as robot geometries against
    the rest, and their pairs with the robot itself are dropped (the cup holds
    the object); ``ignore_geometries`` drop every pair they are in. The robot's
    own fixed links (its base, welded to the world) count against the moving links
    and a held object, not against the rest: an object that came to rest against
    the base is no obstacle any motion could avoid.
    """

    def __init__(self, plant: MultibodyPlant, robot: ModelInstanceIndex):
        self._robot = robot_geometries(plant, robot)
        self._fixed = fixed_robot_geometries(plant, robot)
        self._version = None
        self._ids: list[GeometryId] = []
        self._a = self._b = np.zeros(0, dtype=int)
        self._radius = np.zeros(0)
        self._half = np.zeros((0, 3))
        self._selections: dict = {}

    def pairs(self, query: QueryObject, *, max_distance: float,
              ignore_geometries: set[GeometryId] = frozenset(),
              attached_geometries: set[GeometryId] = frozenset()
              ) -> list[tuple[SignedDistancePair, bool]]:
        """Pairs within max_distance (m) that involve the robot or an attached
        geometry, with an is-self flag (robot against robot)."""
        self._index(query.inspector())
        ids = self._ids
        a, b, is_self = self._selection(frozenset(ignore_geometries),
                                        frozenset(attached_geometries))
        poses = [query.GetPoseInWorld(g) for g in ids]
        p_W = np.array([X.translation() for X in poses])
        R_W = np.array([X.rotation().matrix() for X in poses])
        # Lower bounds on each pair's distance: sphere to sphere, and each one's sphere
        # to the other's box; the largest of them decides.
        d_W = p_W[b] - p_W[a]
        gap = np.maximum.reduce([
            np.sqrt(np.einsum("ki,ki->k", d_W, d_W)) - self._radius[a] - self._radius[b],
            _to_box(np.einsum("kji,kj->ki", R_W[b], -d_W), self._half[b]) - self._radius[a],
            _to_box(np.einsum("kji,kj->ki", R_W[a], d_W), self._half[a]) - self._radius[b]])
        result = []
        try:
            for k in np.flatnonzero(gap <= max_distance):
                pair = query.ComputeSignedDistancePairClosestPoints(ids[a[k]], ids[b[k]])
                if pair.distance <= max_distance:
                    result.append((pair, bool(is_self[k])))
        except RuntimeError:  # A shape pair without a pairwise query: ask for all pairs.
            attached_ids = set(attached_geometries) - self._robot
            moving_ids = self._robot | attached_ids
            result = []
            for pair in query.ComputeSignedDistancePairwiseClosestPoints(max_distance):
                ends = {pair.id_A, pair.id_B}
                if (not ends & moving_ids or ends & set(ignore_geometries)
                        or (ends & attached_ids and len(ends & moving_ids) == 2)
                        or (ends & self._fixed and not ends - self._fixed <= moving_ids)):
                    continue
                result.append((pair, ends <= self._robot))
        return result

    def _selection(self, ignore: frozenset, attached: frozenset
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(first, second, is-self) of the listed pairs that count, per ignored and
        attached set (kept for the few sets a planner uses)."""
        key = (ignore, attached)
        if key not in self._selections:
            if len(self._selections) > 64:
                self._selections.clear()
            ids = self._ids
            robot = np.array([g in self._robot for g in ids], dtype=bool)
            held = np.array([g in attached and g not in self._robot for g in ids], dtype=bool)
            ignored = np.array([g in ignore for g in ids], dtype=bool)
            fixed = np.array([g in self._fixed for g in ids], dtype=bool)
            a, b = self._a, self._b
            moving = robot | held
            keep = ((moving[a] | moving[b]) & ~ignored[a] & ~ignored[b]
                    & ~(held[a] & moving[b]) & ~(held[b] & moving[a])
                    & ~(fixed[a] & ~moving[b]) & ~(fixed[b] & ~moving[a]))
            self._selections[key] = (a[keep], b[keep], (robot[a] & robot[b])[keep])
        return self._selections[key]

    def _index(self, inspector) -> None:
        version = inspector.geometry_version()
        if self._version is not None and version.IsSameAs(self._version, Role.kProximity):
            return
        ids = sorted(inspector.GetAllGeometryIds(Role.kProximity), key=lambda g: g.get_value())
        self._radius = np.array([_bounding_radius(inspector, g) for g in ids])
        self._half = np.array([_bounding_half(inspector.GetShape(g)) for g in ids])
        a, b = [], []
        for i in range(len(ids)):
            for j in range(i + 1, len(ids)):
                if not inspector.CollisionFiltered(ids[i], ids[j]):
                    a.append(i)
                    b.append(j)
        self._ids, self._a, self._b = ids, np.array(a, dtype=int), np.array(b, dtype=int)
        self._selections = {}
        self._version = version


def _to_box(p_B: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Distances of points (rows, in a box's frame) to the box of those half extents."""
    outside = np.maximum(np.abs(p_B) - half, 0.0)
    return np.sqrt(np.einsum("ki,ki->k", outside, outside))


def _bounding_half(shape) -> np.ndarray:
    """Half extents of a box centred on the shape's frame that holds it (m);
    infinite for shapes without a bound here."""
    return bounding_half_extents(shape, unknown_radius_m=math.inf)


def _bounding_radius(inspector, geometry: GeometryId) -> float:
    """The radius of a sphere about the geometry's frame origin that holds it (m): a
    mesh's from its bounding box; infinite for shapes without a bound (a half space)."""
    shape = inspector.GetShape(geometry)
    obb = inspector.GetObbInGeometryFrame(geometry) if isinstance(shape, Mesh | Convex) else None
    if obb is not None:
        return float(np.linalg.norm(obb.pose().translation())
                     + np.linalg.norm(obb.half_width()))
    return bounding_radius(shape, unknown_radius_m=math.inf)


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float).reshape(3)
    norm = float(np.linalg.norm(v))
    if not math.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"approach direction must be a non-zero vector, got {v}")
    return v / norm


class SuctionIk:
    """Inverse kinematics for a suction tip: position, approach axis, clearance.

    The plant context passed to :meth:`solve` carries the current poses of the
    free objects (they stay where they are) and must belong to a Diagram
    context in which the plant is connected to its SceneGraph. ``solve`` writes
    trial postures into it while solving and restores its positions afterwards.
    """

    def __init__(self, plant: MultibodyPlant, *, robot: ModelInstanceIndex, tip_frame: Frame,
                 nominal_q: np.ndarray, options: IkOptions | None = None):
        self._plant = plant
        self._robot = robot
        self._tip = tip_frame
        self._options = options or IkOptions()
        self._robot_q = robot_positions_indices(plant, robot)
        self._robot_v = robot_velocity_indices(plant, robot)
        self._nominal = np.asarray(nominal_q, dtype=float).reshape(len(self._robot_q))
        self._robot_geometries = robot_geometries(plant, robot)
        self._distances = RobotDistances(plant, robot)
        self._lower = plant.GetPositionLowerLimits()[self._robot_q]
        self._upper = plant.GetPositionUpperLimits()[self._robot_q]
        self._others = np.setdiff1d(np.arange(plant.num_positions()), self._robot_q)
        self._p_WR, self._reach = _reach_bound(plant, tip_frame)
        self._roll = _roll_joint(plant, tip_frame, self._robot_q)
        self._solver_options = SolverOptions()
        self._solver_options.SetOption(SnoptSolver.id(), "Major iterations limit",
                                       _MAJOR_ITERATIONS)

    @property
    def options(self) -> IkOptions:
        return self._options

    @property
    def plant(self) -> MultibodyPlant:
        return self._plant

    @property
    def robot(self) -> ModelInstanceIndex:
        return self._robot

    @property
    def tip_frame(self) -> Frame:
        return self._tip

    @property
    def lower(self) -> np.ndarray:
        """The robot's joint position lower limits."""
        return self._lower.copy()

    @property
    def upper(self) -> np.ndarray:
        """The robot's joint position upper limits."""
        return self._upper.copy()

    @property
    def base_position_W(self) -> np.ndarray:
        """The arm's first moving joint's origin in the world (m): where it reaches from."""
        return self._p_WR.copy()

    @property
    def distances(self) -> RobotDistances:
        """The robot's distance query (shared with trajectory checks)."""
        return self._distances

    @property
    def nominal_q(self) -> np.ndarray:
        return self._nominal.copy()

    def solve(self, plant_context: Context, *, p_WS: np.ndarray, z_W: np.ndarray,
              standoff_m: float = 0.0, q_seed: np.ndarray | None = None,
              ignore_bodies: Sequence[RigidBody] = (), check_collisions: bool = True
              ) -> IkSolution:
        """Puts the tip at p_WS - standoff_m * z_W with its z axis along z_W.

        Args:
            plant_context: the planning context (object poses; robot q as default seed).
            p_WS: the suction point in the world (m).
            z_W: the direction the cup points (toward the object), e.g. (0, 0, -1).
            standoff_m: how far back along -z_W the tip stops (a pre-grasp), m.
            q_seed: the robot posture to start from; else the robot's q in the context.
                The nominal posture is tried next if the first seed fails.
            ignore_bodies: bodies the robot may touch (the target object).
            check_collisions: whether to keep the clearance (and check it).
        """
        start = time.perf_counter()
        z = _unit(z_W)
        p_WT = np.asarray(p_WS, dtype=float).reshape(3) - float(standoff_m) * z
        plant = self._plant
        q_saved = plant.GetPositions(plant_context).copy()
        beyond = float(np.linalg.norm(p_WT - self._p_WR)) - self._reach
        if beyond > self._options.position_tolerance_m:
            return IkSolution(False, None, "unreachable", beyond, math.nan,
                              time.perf_counter() - start)
        first = q_saved[self._robot_q] if q_seed is None else np.asarray(q_seed, dtype=float)
        seeds = [first]
        if not np.allclose(first, self._nominal):
            seeds.append(self._nominal)
        problem = _Problem(context=plant_context, q_saved=q_saved, p_WT=p_WT, z=z,
                           ignore=collision_geometries(plant, ignore_bodies),
                           check_collisions=check_collisions)
        try:
            check = self._search(problem, seeds)
        finally:
            plant.SetPositions(plant_context, q_saved)
        elapsed = time.perf_counter() - start
        if check.kinematic_ok and check.clearance_ok:
            return IkSolution(True, check.q, "solved", check.tip_error_m, check.axis_error_deg,
                              elapsed)
        return IkSolution(False, None, "infeasible" if problem.reachable else "unreachable",
                          check.tip_error_m, check.axis_error_deg, elapsed)

    def solve_near(self, plant_context: Context, *, p_WS: np.ndarray, z_W: np.ndarray,
                   q_seed: np.ndarray, ignore_bodies: Sequence[RigidBody] = (),
                   check_collisions: bool = True) -> IkSolution:
        """:meth:`solve` for a target near the tip pose at q_seed, fast.

        Gauss-Newton steps from q_seed (each the least joint motion that removes the
        linearized tip position and axis errors) give an answer, which is verified
        as :meth:`solve`'s are; if it does not pass, :meth:`solve` itself runs. The
        answer moves the joints as little as possible from q_seed rather than toward
        the nominal posture: along a line of close targets, a continuous path.
        """
        start = time.perf_counter()
        z = _unit(z_W)
        p_WT = np.asarray(p_WS, dtype=float).reshape(3)
        plant = self._plant
        q_saved = plant.GetPositions(plant_context).copy()
        problem = _Problem(context=plant_context, q_saved=q_saved, p_WT=p_WT, z=z,
                           ignore=collision_geometries(plant, ignore_bodies),
                           check_collisions=check_collisions)
        try:
            q = self._newton(plant_context, p_WT=p_WT, z=z,
                             q=np.asarray(q_seed, dtype=float).reshape(len(self._robot_q)))
            check = None if q is None else self._check(problem, q)
        finally:
            plant.SetPositions(plant_context, q_saved)
        if check is not None and check.kinematic_ok and check.clearance_ok:
            return IkSolution(True, check.q, "solved", check.tip_error_m, check.axis_error_deg,
                              time.perf_counter() - start)
        solution = self.solve(plant_context, p_WS=p_WT, z_W=z, q_seed=q_seed,
                              ignore_bodies=ignore_bodies, check_collisions=check_collisions)
        return replace(solution, solve_time_s=time.perf_counter() - start)

    def _newton(self, context: Context, *, p_WT: np.ndarray, z: np.ndarray,
                q: np.ndarray) -> np.ndarray | None:
        """Gauss-Newton on the tip position and axis from q (within the joint limits);
        None if it does not converge."""
        plant, world = self._plant, self._plant.world_frame()
        q = np.clip(q, self._lower, self._upper)
        for _ in range(_NEWTON_STEPS):
            plant.SetPositions(context, self._robot, q)
            X_WT = self._tip.CalcPoseInWorld(context)
            z_T = X_WT.rotation().matrix()[:, 2]
            x_T = X_WT.rotation().matrix()[:, 0]
            y_T = X_WT.rotation().matrix()[:, 1]
            error_p = p_WT - X_WT.translation()
            error_w = np.cross(z_T, z)  # turning z_T about it moves z_T toward z
            if max(float(np.abs(error_p).max()), float(np.abs(error_w).max()),
                   0.0 if z_T @ z > 0 else 1.0) < _NEWTON_RESIDUAL:
                return q
            J = plant.CalcJacobianSpatialVelocity(context, JacobianWrtVariable.kV, self._tip,
                                                  np.zeros(3), world, world)[:, self._robot_v]
            # The turn about the cup's own axis does not matter (the cup is symmetric).
            A = np.vstack([x_T @ J[:3], y_T @ J[:3], J[3:]])
            r = np.concatenate([[x_T @ error_w, y_T @ error_w], error_p])
            step = np.linalg.lstsq(A, r, rcond=None)[0]
            q = np.clip(q + step, self._lower, self._upper)
        return None

    def _search(self, problem: "_Problem", seeds: list[np.ndarray]) -> _Check:
        """Seeds in turn: a kinematic solve, a roll scan, then collision rounds.

        Returns the first answer that passes, else the best failure (kinematically
        valid answers before invalid ones).
        """
        best: _Check | None = None
        tried: list[np.ndarray] = []
        for seed in seeds:
            check = self._check(problem, self._solve_once(problem, seed=seed))
            if check.kinematic_ok:
                problem.reachable = True
                if any(np.max(np.abs(check.q - q)) < _SAME_SOLUTION_RAD for q in tried):
                    continue  # the same answer as from an earlier seed: nothing new to try
                tried.append(check.q)
                if not check.clearance_ok:
                    check = self._roll_scan(problem, check)
                if not check.clearance_ok:
                    check = self._collision_rounds(problem, check)
                if check.clearance_ok:
                    return check
            if best is None or _rank(check) > _rank(best):
                best = check
        return best

    def _roll_scan(self, problem: "_Problem", check: _Check) -> _Check:
        """Turns the joint that rolls the cup about its own axis, which keeps the tip pose.

        A coarse scan (nearest rolls first), then a fine one around the roll with the
        most clearance. Returns the first passing roll, else the one with the most
        clearance (a warm start for the collision rounds).
        """
        if self._roll is None:
            return check
        best = check
        for offsets in (_ROLL_COARSE, _ROLL_FINE):
            base = best.q
            for offset in offsets:
                candidate = self._rolled(problem, base, offset)
                if candidate is None:
                    continue
                if candidate.clearance_ok:
                    return candidate
                if candidate.margin > best.margin:
                    best = candidate
        return best

    def _rolled(self, problem: "_Problem", q: np.ndarray, offset: float) -> _Check | None:
        """The check of q with the roll joint turned by offset (wrapped into its limits)."""
        lower, upper = self._lower[self._roll], self._upper[self._roll]
        roll = q[self._roll] + offset
        roll -= 2 * math.pi * round((roll - 0.5 * (lower + upper)) / (2 * math.pi))
        if not lower <= roll <= upper:
            return None
        rolled = q.copy()
        rolled[self._roll] = roll
        candidate = self._check(problem, rolled)
        return candidate if candidate.kinematic_ok else None

    def _collision_rounds(self, problem: "_Problem", check: _Check) -> _Check:
        """Re-solves with distance constraints on the robot pairs near the last answer."""
        for _ in range(_MAX_COLLISION_ROUNDS):
            grown = False
            for pair in check.close_pairs:
                key = (pair.id_A, pair.id_B)
                if key not in problem.active:
                    problem.active[key] = self._bound(pair)
                    grown = True
            if not grown:
                break
            candidate = self._check(problem, self._solve_once(problem, seed=check.q))
            if not candidate.kinematic_ok:
                break
            check = candidate
            if check.clearance_ok:
                break
        return check

    def _bound(self, pair: SignedDistancePair) -> float:
        both = pair.id_A in self._robot_geometries and pair.id_B in self._robot_geometries
        return SELF_MIN_DISTANCE_M if both else self._options.min_distance_m

    def _solve_once(self, problem: "_Problem", *, seed: np.ndarray) -> np.ndarray:
        """One InverseKinematics solve; returns the robot q it ended at (checked later)."""
        plant, options = self._plant, self._options
        ik = InverseKinematics(plant, problem.context, with_joint_limits=True)
        q, prog = ik.q(), ik.get_mutable_prog()
        # A box of half-width tol/sqrt(3) keeps the Euclidean error within tol. The solver
        # gets a little less than the tolerances, which it meets only to its own accuracy.
        half = _SOLVER_SHARE * options.position_tolerance_m / math.sqrt(3.0)
        ik.AddPositionConstraint(self._tip, np.zeros(3), plant.world_frame(),
                                 problem.p_WT - half, problem.p_WT + half)
        ik.AddAngleBetweenVectorsConstraint(plant.world_frame(), problem.z, self._tip,
                                            np.array([0.0, 0.0, 1.0]), 0.0,
                                            math.radians(_SOLVER_SHARE
                                                         * options.axis_tolerance_deg))
        fixed = problem.q_saved[self._others]
        prog.AddBoundingBoxConstraint(fixed, fixed, q[self._others])
        prog.AddQuadraticErrorCost(options.nominal_weight * np.eye(len(self._robot_q)),
                                   self._nominal, q[self._robot_q])
        for pair, bound in problem.active.items():
            ik.AddDistanceConstraint(pair, bound, np.inf)
        guess = problem.q_saved.copy()
        guess[self._robot_q] = np.clip(seed, self._lower, self._upper)
        result = Solve(prog, guess, self._solver_options)
        return np.asarray(result.GetSolution(q))[self._robot_q]

    def _check(self, problem: "_Problem", q: np.ndarray) -> _Check:
        """Verifies an answer by forward kinematics, joint limits and signed distance."""
        plant, options, context = self._plant, self._options, problem.context
        plant.SetPositions(context, self._robot, q)
        X_WT = plant.CalcRelativeTransform(context, plant.world_frame(), self._tip)
        tip_error = float(np.linalg.norm(X_WT.translation() - problem.p_WT))
        cos_axis = float(np.clip(X_WT.rotation().matrix()[:, 2] @ problem.z, -1.0, 1.0))
        axis_error = math.degrees(math.acos(cos_axis))
        kinematic_ok = bool(
            np.all(np.isfinite(q))
            and tip_error <= options.position_tolerance_m + 1e-6
            and axis_error <= options.axis_tolerance_deg + _ANGLE_SLACK_DEG
            and np.all(q >= self._lower - _LIMIT_SLACK) and np.all(q <= self._upper + _LIMIT_SLACK))
        check = _Check(q=q, tip_error_m=tip_error, axis_error_deg=axis_error,
                       kinematic_ok=kinematic_ok)
        if problem.check_collisions and kinematic_ok:
            query = plant.get_geometry_query_input_port().Eval(context)
            for pair, is_self in self._distances.pairs(
                    query, ignore_geometries=problem.ignore,
                    max_distance=options.min_distance_m + _ACTIVE_MARGIN_M):
                bound = SELF_MIN_DISTANCE_M if is_self else options.min_distance_m
                check.close_pairs.append(pair)
                check.margin = min(check.margin, pair.distance - bound)
            check.clearance_ok = check.margin >= -_DISTANCE_SLACK_M
        return check


@dataclass
class _Problem:
    """One solve's target and bookkeeping, shared by its seeds and rounds."""

    context: Context
    q_saved: np.ndarray
    p_WT: np.ndarray
    z: np.ndarray
    ignore: set[GeometryId]
    check_collisions: bool
    reachable: bool = False
    active: dict[tuple[GeometryId, GeometryId], float] = field(default_factory=dict)


def _rank(check: _Check) -> tuple[bool, float, float]:
    """Orders failures: kinematically valid first, then by clearance, then by tip error."""
    return (check.kinematic_ok, check.margin if check.kinematic_ok else -math.inf,
            -check.tip_error_m)


def _roll_joint(plant: MultibodyPlant, tip_frame: Frame, robot_q: np.ndarray) -> int | None:
    """Index in the robot's q of a revolute joint whose axis is the tip's z axis, if any.

    Turning it spins the (axisymmetric) cup about its axis without moving the tip
    point or its z axis, so it yields other solutions of the same suction target.
    """
    context = plant.CreateDefaultContext()
    z = np.array([0.0, 0.0, 1.0])
    for joint_index in plant.GetJointIndices(tip_frame.model_instance()):
        joint = plant.get_joint(joint_index)
        if joint.type_name() != "revolute" or joint.position_start() not in robot_q:
            continue
        X_MT = plant.CalcRelativeTransform(context, joint.frame_on_child(), tip_frame)
        axis_M = joint.revolute_axis()
        axis_T = X_MT.rotation().inverse().multiply(axis_M)
        p_MT = X_MT.translation()
        off_axis = p_MT - (p_MT @ axis_M) * axis_M
        if np.linalg.norm(np.cross(axis_T, z)) < 1e-9 and np.linalg.norm(off_axis) < 1e-9:
            return int(np.flatnonzero(robot_q == joint.position_start())[0])
    return None


def _reach_bound(plant: MultibodyPlant, tip_frame: Frame) -> tuple[np.ndarray, float]:
    """The first moving joint's origin and an upper bound on the tip's distance from it.

    Consecutive revolute joint origins (and the tip) are fixed in the body between
    them, so the sum of those distances bounds the reach at every posture. Returns
    an infinite bound when the chain has other joint types.
    """
    context = plant.CreateDefaultContext()
    points = [plant.CalcPointsPositions(context, tip_frame, np.zeros(3),
                                        plant.world_frame()).ravel()]
    child_joint = {plant.get_joint(j).child_body().index(): plant.get_joint(j)
                   for j in plant.GetJointIndices()}
    body = tip_frame.body()
    while body.index() in child_joint:
        joint = child_joint[body.index()]
        if joint.num_positions() == 1 and joint.type_name() == "revolute":
            points.append(plant.CalcPointsPositions(context, joint.frame_on_child(), np.zeros(3),
                                                    plant.world_frame()).ravel())
        elif joint.num_positions() > 0:
            return points[-1], math.inf
        body = joint.parent_body()
    reach = sum(float(np.linalg.norm(b - a)) for a, b in zip(points[:-1], points[1:], strict=True))
    return points[-1], reach
