"""Joint trajectories within velocity and acceleration limits, and collision checks of them.

- :func:`plan_joint_move`: straight joint-space segments (through optional via
  points), each with the synchronized trapezoidal profile that is time-optimal
  for that segment under per-joint velocity and acceleration limits. It stops
  at each via point: the path has a corner there, which only a stop can turn
  within finite acceleration.
- :func:`plan_straight_line`: a Cartesian straight line of the suction tip
  (descend, lift) by IK at samples along the line; a C2 spline through them in
  a path parameter s, a trapezoidal profile s(t) sized from the path's
  derivatives, resampled as a cubic Hermite trajectory and, if need be,
  slowed down until it provably keeps the limits.
- :func:`plan_smooth_move`: a rest-to-rest move through via points without
  stopping at them: a C2 spline path through the points, retimed time-optimally
  along the path by Drake's ``Toppra`` within the joint limits; the faster of
  that and the stop-at-every-via move of :func:`plan_joint_move`.
- :func:`plan_optimised_move`: a rest-to-rest move (through via points) by
  Drake's ``KinematicTrajectoryOptimization``: a cubic B-spline minimising
  duration and path length under the joint limits, then retimed by Toppra.
- :func:`plan_straight_path`: the geometric path q(s) of such a line, untimed.
- :func:`blend_into_line`: a path that follows another up to one of its knots,
  then turns smoothly (C1) onto the straight joint line from that path's end to
  a goal, and goes along it: a lift flowing into the carry, retimed as one move
  by :func:`retime_toppra_marking` (which also says when a given point of the
  path is passed); :func:`plan_path_into_line` does all of it, with the collision
  check of the turn and the line.
- :func:`retime_toppra`: Toppra retiming of any joint path q(s), resampled as
  a cubic Hermite trajectory whose limits are then checked exactly.
- :func:`first_collision`: the first sampled time at which the robot (with
  the object it holds, :class:`Attached`) is in collision.

All trajectories are ``PiecewisePolynomial`` of degree at most three starting
at t = 0, at rest at both ends; their ``derivative()`` is exact, and the
limits are checked on the polynomial coefficients, not on samples.
"""

import contextlib
import logging
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.optimization import Toppra
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import (
    Frame,
    ModelInstanceIndex,
    RevoluteJoint,
    RigidBody,
    SpatialInertia,
    UnitInertia,
)
from pydrake.systems.framework import Context
from pydrake.trajectories import PiecewisePolynomial, Trajectory

from planning.ik import (
    SELF_MIN_DISTANCE_M,
    RobotDistances,
    SuctionIk,
    collision_geometries,
)

# A move shorter than this (rad, every joint) is a hold of this duration (s).
_STILL_RAD = 1e-9
_HOLD_S = 1e-3
# A straight line whose tip leaves the line by more than this between samples (a branch
# change between IK samples) is rejected (m).
_LINE_TOLERANCE_M = 2e-3
# Trapezoids with a shorter cruise are triangles (no near-duplicate break times) (s).
_MIN_CRUISE_S = 1e-6
# Points per unit of the path parameter when sizing the straight-line profile.
_PATH_GRID = 200
# Toppra grid points along a path (its cost grows linearly: ~0.5 ms a point here).
_TOPPRA_GRID = 40
# With both_sides, the extra Toppra grid point this fraction of a piece before its knot.
_KNOT_SIDE = 1e-3


def _default_velocity() -> np.ndarray:
    return np.full(6, math.pi)


def _default_acceleration() -> np.ndarray:
    return np.full(6, 8.0)


@dataclass
class JointLimits:
    """Per-joint speed and acceleration limits of planned motions.

    Attributes:
        velocity: rad/s per joint. Default pi: the wx250s model's joint velocity
            limit (about the no-load speed of its slowest servo, the XM540).
        acceleration: rad/s² per joint. Default 8: full speed in 0.4 s, a brisk
            but gentle arm. At the WidowX's ~0.45 m reach it gives a tip
            acceleration of ~3.6 m/s² (0.37 g), so a 150 g object on the 20 mm
            cup (about 19 N of pull) feels ~0.5 N of inertial load, well inside
            the seal's margin, and the PD-controlled servos track it closely.
    """

    velocity: np.ndarray = field(default_factory=_default_velocity)
    acceleration: np.ndarray = field(default_factory=_default_acceleration)

    def __post_init__(self) -> None:
        self.velocity = np.asarray(self.velocity, dtype=float).ravel()
        self.acceleration = np.asarray(self.acceleration, dtype=float).ravel()
        if self.velocity.shape != self.acceleration.shape:
            raise ValueError(f"JointLimits: velocity has {self.velocity.size} joints, "
                             f"acceleration {self.acceleration.size}")
        if np.any(~(self.velocity > 0)) or np.any(~(self.acceleration > 0)):
            raise ValueError("JointLimits: velocity and acceleration limits must be > 0")


def plan_joint_move(q_start: np.ndarray, q_goal: np.ndarray, *, limits: JointLimits,
                    via: Sequence[np.ndarray] | None = None) -> PiecewisePolynomial:
    """A rest-to-rest joint move through optional via points, as fast as the limits allow.

    Each straight segment gets the synchronized trapezoid (or triangle) that the
    most limiting joint dictates, so a single-joint move takes exactly the
    analytic minimum time. The arm stops at every via point.
    """
    points = [np.asarray(q, dtype=float).ravel() for q in (q_start, *(via or ()), q_goal)]
    _check_size(points, limits)
    breaks, values, rates = [0.0], [points[0]], [np.zeros_like(points[0])]
    for q_a, q_b in zip(points[:-1], points[1:], strict=True):
        offset = breaks[-1]
        for t, s, s_dot in _trapezoid(q_b - q_a, limits)[1:]:
            breaks.append(offset + t)
            values.append(q_a + s * (q_b - q_a))
            rates.append(s_dot * (q_b - q_a))
    # Exact already; the check only guards against rounding.
    return _enforce_limits(_hermite(breaks, values, rates), limits)


def _check_size(points: list[np.ndarray], limits: JointLimits) -> None:
    for q in points:
        if q.shape != limits.velocity.shape:
            raise ValueError(f"joint vector of size {q.size}, limits for "
                             f"{limits.velocity.size} joints")


def _trapezoid(delta: np.ndarray, limits: JointLimits) -> list[tuple[float, float, float]]:
    """(time, s, s_dot) at the profile's corners for q = q_a + s * delta, s from 0 to 1.

    The scalar profile's limits are the tightest per-joint ones scaled by |delta|.
    """
    moving = np.abs(delta) > _STILL_RAD
    if not np.any(moving):
        return [(0.0, 0.0, 0.0), (_HOLD_S, 1.0, 0.0)]
    return _scalar_trapezoid(float(np.min(limits.velocity[moving] / np.abs(delta[moving]))),
                             float(np.min(limits.acceleration[moving] / np.abs(delta[moving]))))


def _hermite(breaks: list[float], values: list[np.ndarray],
             rates: list[np.ndarray]) -> PiecewisePolynomial:
    """A cubic Hermite trajectory; exact for the quadratic pieces of trapezoidal profiles.

    Its limits are then enforced by :func:`_enforce_limits` from the same data.
    """
    return PiecewisePolynomial.CubicHermite(np.asarray(breaks), np.column_stack(values),
                                            np.column_stack(rates))


def _hermite_peaks(trajectory: PiecewisePolynomial) -> tuple[np.ndarray, np.ndarray]:
    """Exact per-row peaks of |q_dot| and |q_ddot| of a cubic Hermite trajectory, from
    its knots alone (vectorized; the same numbers as :func:`max_rates`)."""
    t = np.asarray(trajectory.get_segment_times())
    p = trajectory.vector_values(t)
    v = trajectory.derivative(1).vector_values(t)
    h = np.diff(t)
    dp = np.diff(p, axis=1)
    c1 = v[:, :-1]
    c2 = (3 * dp / h - 2 * v[:, :-1] - v[:, 1:]) / h
    c3 = (-2 * dp / h + v[:, :-1] + v[:, 1:]) / (h * h)
    peak_a = np.maximum(np.abs(2 * c2), np.abs(2 * c2 + 6 * c3 * h)).max(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where(c3 != 0.0, -c2 / (3 * c3), -1.0)
    inner = (tau > 0) & (tau < h)
    v_inner = np.where(inner, np.abs(c1 + 2 * c2 * tau + 3 * c3 * tau * tau), 0.0)
    peak_v = np.maximum(np.abs(v).max(axis=1), v_inner.max(axis=1))
    return peak_v, peak_a


@dataclass(frozen=True)
class SmoothMove:
    """A move of :func:`plan_smooth_move` and how it was timed.

    ``method``: "direct" (no via points: the synchronized trapezoid), "toppra"
    (one smooth path), "stops" (stopping at the via points was faster),
    "kto" (:func:`plan_optimised_move`) or "fallback" (the optimisation failed,
    was too slow or collided; the stopping move).
    """

    trajectory: PiecewisePolynomial
    method: str


def plan_smooth_move(q_start: np.ndarray, q_goal: np.ndarray, *, limits: JointLimits,
                     via: Sequence[np.ndarray] | None = None) -> SmoothMove:
    """A rest-to-rest move through via points that does not stop at them.

    Without via points the synchronized trapezoid of :func:`plan_joint_move` is
    already time-optimal (the straight joint line, timed by its slowest joint).
    With them, a C2 spline through all the points (knots at chord lengths) is
    retimed by Toppra; the faster of that and the stopping move is returned.
    """
    stopping = plan_joint_move(q_start, q_goal, limits=limits, via=via)
    if not via:
        return SmoothMove(stopping, "direct")
    points = [np.asarray(q, dtype=float).ravel() for q in (q_start, *via, q_goal)]
    chords = [float(np.max(np.abs(b - a))) for a, b in zip(points[:-1], points[1:],
                                                            strict=True)]
    if min(chords) <= _STILL_RAD:
        return SmoothMove(stopping, "stops")
    knots = np.concatenate([[0.0], np.cumsum(chords)]) / sum(chords)
    smooth = retime_toppra(_spline(knots, points), limits)
    if smooth is None:
        return SmoothMove(stopping, "fallback")
    if smooth.end_time() >= stopping.end_time():
        return SmoothMove(stopping, "stops")
    return SmoothMove(smooth, "toppra")


def plan_optimised_move(q_start: np.ndarray, q_goal: np.ndarray, *, limits: JointLimits,
                        lower: np.ndarray, upper: np.ndarray,
                        via: Sequence[np.ndarray] | None = None, control_points: int = 10,
                        max_iterations: int = 100, time_budget_s: float = math.inf
                        ) -> SmoothMove | None:
    """A rest-to-rest move by Drake's ``KinematicTrajectoryOptimization``, or None.

    A cubic B-spline of ``control_points`` (through the via points, at their
    chord-length fractions of the path) minimising duration plus path length
    under the position bounds lower/upper and the joint velocity and
    acceleration limits (on the B-spline's control points, so everywhere), from
    an initial guess along the straight segments. The optimum is then retimed by
    Toppra along its own path, the faster of the two kept, and its exact peak
    rates checked (:func:`_enforce_limits`). None when SNOPT finds no solution
    within ``max_iterations`` or the solve takes longer than ``time_budget_s``
    of wall time (the caller falls back to :func:`plan_smooth_move`).
    Collisions are not in the problem: the caller checks the result.
    """
    from pydrake.math import BsplineBasis
    from pydrake.planning import KinematicTrajectoryOptimization
    from pydrake.solvers import SnoptSolver, Solve, SolverOptions
    from pydrake.trajectories import BsplineTrajectory

    start = time.perf_counter()
    points = [np.asarray(q, dtype=float).ravel() for q in (q_start, *(via or ()), q_goal)]
    _check_size(points, limits)
    n, order = points[0].size, 4
    count = max(int(control_points), order + 1)
    chords = np.array([float(np.max(np.abs(b - a))) for a, b in zip(points[:-1], points[1:],
                                                                     strict=True)])
    if chords.sum() <= _STILL_RAD:
        return SmoothMove(plan_joint_move(q_start, q_goal, limits=limits), "direct")
    fractions = np.concatenate([[0.0], np.cumsum(chords)]) / chords.sum()
    reference = plan_joint_move(q_start, q_goal, limits=limits, via=via).end_time()
    kto = KinematicTrajectoryOptimization(n, count, order, reference)
    kto.AddDurationCost(1.0)
    kto.AddPathLengthCost(1.0)
    kto.AddPositionBounds(np.asarray(lower, dtype=float), np.asarray(upper, dtype=float))
    kto.AddVelocityBounds(-limits.velocity, limits.velocity)
    kto.AddAccelerationBounds(-limits.acceleration, limits.acceleration)
    kto.AddDurationConstraint(1e-2, max(10.0, 4 * reference))
    rest = np.zeros(n)
    for q, s in zip(points, fractions, strict=True):
        kto.AddPathPositionConstraint(q, q, float(s))
    kto.AddPathVelocityConstraint(rest, rest, 0.0)
    kto.AddPathVelocityConstraint(rest, rest, 1.0)
    # The initial guess: control points along the segments, doubled at the ends (at rest).
    along = np.linspace(0.0, 1.0, count - 2)
    guess = [points[0]] + [_along_polyline(points, fractions, s) for s in along] + [points[-1]]
    knots = [k * reference for k in kto.basis().knots()]
    kto.SetInitialGuess(BsplineTrajectory(BsplineBasis(order, knots),
                                          [q.reshape(-1, 1) for q in guess]))
    options = SolverOptions()
    options.SetOption(SnoptSolver.id(), "Major iterations limit", int(max_iterations))
    if math.isfinite(time_budget_s):
        options.SetOption(SnoptSolver.id(), "Time limit", float(time_budget_s))
    result = Solve(kto.prog(), solver_options=options)
    if not result.is_success() or time.perf_counter() - start > time_budget_s:
        return None
    spline = kto.ReconstructTrajectory(result)
    breaks = np.unique(np.asarray(spline.basis().knots()))
    values = [spline.value(t).ravel() for t in breaks]
    rates = [spline.EvalDerivative(t, 1).ravel() for t in breaks]
    values[0], values[-1] = points[0], points[-1]
    rates[0], rates[-1] = rest, rest
    # Exact for a cubic B-spline: each knot span is the cubic with these end values and rates.
    optimised = _enforce_limits(_hermite(list(breaks - breaks[0]), values, rates), limits)
    retimed = retime_toppra(optimised, limits)
    if retimed is not None and retimed.end_time() < optimised.end_time():
        return SmoothMove(retimed, "kto")
    return SmoothMove(optimised, "kto")


def plan_path_into_line(plant: MultibodyPlant, plant_context: Context,
                        path: PiecewisePolynomial, s_blend: float, q_goal: np.ndarray, *,
                        robot: ModelInstanceIndex, limits: JointLimits,
                        attached: Sequence["Attached"] = (),
                        distances: RobotDistances | None = None,
                        joins: Sequence[float] = (0.8, 0.4), grid: int = 50,
                        sample_rad: float = 0.03, q_from: np.ndarray | None = None
                        ) -> tuple[PiecewisePolynomial, float] | None:
    """``path`` (a straight lift q(s)) up to its knot s_blend, then turning onto the
    straight joint line from its end (or ``q_from``) to q_goal
    (:func:`blend_into_line`, joining that line at each fraction of ``joins`` in
    turn), as one move: (the trajectory, when it passes s_blend), or None.

    The part past s_blend is checked for collisions (with the ``attached`` held
    object; one sample per ``sample_rad`` of joint motion, at least 10) before it is
    timed; the first join that is clear is timed by Toppra as one rest-to-rest move
    (:func:`retime_toppra_marking`, both sides of each knot on its grid, or the plain
    grid if that fails), whose exact peak rates keep the limits.
    """
    q_goal = np.asarray(q_goal, dtype=float).ravel()
    q_end = (path.value(path.end_time()) if q_from is None else np.asarray(q_from, float)).ravel()
    if not path.start_time() < s_blend < path.end_time() or float(
            np.max(np.abs(q_goal - q_end))) <= _STILL_RAD:
        return None
    motion = float(np.max(np.abs(q_goal - path.value(s_blend).ravel())))
    samples = max(10, math.ceil(motion / sample_rad) + 1)
    for join in joins:
        blended = blend_into_line(path, s_blend, q_goal, join=join, q_from=q_end)
        if first_collision(plant, plant_context, blended, robot=robot, samples=samples,
                           attached=attached, distances=distances,
                           window=(s_blend, blended.end_time())) is not None:
            continue
        timed = (retime_toppra_marking(blended, limits, grid=grid, marks=[s_blend],
                                       both_sides=True)
                 or retime_toppra_marking(blended, limits, grid=grid, marks=[s_blend]))
        if timed is not None:
            trajectory, (at,) = timed
            return trajectory, at
    return None


def _along_polyline(points: list[np.ndarray], fractions: np.ndarray, s: float) -> np.ndarray:
    """The point a fraction s of the way along the polyline (vertices at ``fractions``)."""
    k = int(np.clip(np.searchsorted(fractions, s, side="right") - 1, 0, len(points) - 2))
    span = fractions[k + 1] - fractions[k]
    u = 0.0 if span <= 0 else (s - fractions[k]) / span
    return (1 - u) * points[k] + u * points[k + 1]


def retime_toppra(path: PiecewisePolynomial, limits: JointLimits, *,
                  grid: int = _TOPPRA_GRID) -> PiecewisePolynomial | None:
    """q(t) = path(s(t)), rest to rest, with s(t) from Drake's Toppra under the limits.

    Toppra keeps the limits at its grid points; the composition is resampled as
    a cubic Hermite trajectory at the grid's times, whose exact peak rates are
    then checked and time stretched if they exceed the limits. None if Toppra
    finds no parameterization.
    """
    timed = retime_toppra_marking(path, limits, grid=grid)
    return None if timed is None else timed[0]


def retime_toppra_marking(path: PiecewisePolynomial, limits: JointLimits, *,
                          grid: int = _TOPPRA_GRID, marks: Sequence[float] = (),
                          both_sides: bool = False
                          ) -> tuple[PiecewisePolynomial, list[float]] | None:
    """:func:`retime_toppra`, and the times at which the trajectory passes the path
    parameters ``marks`` (s(t) interpolated between Toppra's grid times, scaled as the
    trajectory was to keep the limits); None if Toppra finds no parameterization.

    ``both_sides``: a grid point just before each of the path's knots as well, so that
    Toppra also keeps the acceleration limit with the path's curvature on the near
    side of a knot where it jumps (a C1 path: a turn joining a straight line)."""
    s0, s1 = path.start_time(), path.end_time()
    knots = np.asarray(path.get_segment_times())
    gridpoints = np.union1d(np.linspace(s0, s1, grid + 1), knots)
    if both_sides:
        before = knots[1:] - _KNOT_SIDE * (knots[1:] - knots[:-1])
        gridpoints = np.union1d(gridpoints, before)
    toppra = Toppra(path, _toppra_plant(path.rows()), gridpoints)
    toppra.AddJointVelocityLimit(-limits.velocity, limits.velocity)
    toppra.AddJointAccelerationLimit(-limits.acceleration, limits.acceleration)
    with _quiet_toppra_failure():
        s_of_t = toppra.SolvePathParameterization()
    if s_of_t is None:
        return None
    times = np.asarray(s_of_t.get_segment_times())
    values, rates, along = [], [], []
    for t in times:
        s = min(max(float(s_of_t.value(t)[0, 0]), s0), s1)
        along.append(s)
        values.append(path.value(s).ravel())
        rates.append(path.EvalDerivative(s, 1).ravel() * float(s_of_t.EvalDerivative(t, 1)[0, 0]))
    rates[0], rates[-1] = np.zeros_like(rates[0]), np.zeros_like(rates[-1])
    values[0], values[-1] = path.value(s0).ravel(), path.value(s1).ravel()
    duration = float(times[-1] - times[0])
    trajectory = _enforce_limits(_hermite(list(times - times[0]), values, rates), limits)
    scale = trajectory.end_time() / duration if duration > 0 else 1.0
    at = [float(np.interp(m, along, times - times[0])) * scale for m in marks]
    return trajectory, at


def blend_into_line(path: PiecewisePolynomial, s_blend: float, q_goal: np.ndarray, *,
                    join: float, q_from: np.ndarray | None = None) -> PiecewisePolynomial:
    """A C1 path: ``path`` itself up to ``s_blend`` (one of its knots), then a cubic
    Hermite turn onto the straight joint line from ``q_from`` (default: ``path``'s
    end) to ``q_goal``, which it joins a fraction ``join`` of the way along, then that
    line to q_goal.

    Up to s_blend it is ``path`` exactly (same parameter, its cubic pieces rewritten
    as Hermite pieces from their knots, which is exact). The turn and the line are
    parameterised at the joint-space speed ||path'(s_blend)||, so that the path's
    tangent is continuous and Toppra need not stop anywhere along it.
    """
    knots = np.asarray(path.get_segment_times())
    if not np.any(np.isclose(knots, s_blend, rtol=0.0, atol=1e-12)):
        raise ValueError(f"blend_into_line: s_blend {s_blend} is not a knot of the path")
    if not 0.0 < join < 1.0:
        raise ValueError(f"blend_into_line: join must be in (0, 1), got {join}")
    q_end = (path.value(path.end_time()) if q_from is None else np.asarray(q_from, float)).ravel()
    q_goal = np.asarray(q_goal, dtype=float).ravel()
    delta = q_goal - q_end
    tangent = path.EvalDerivative(s_blend, 1).ravel()
    speed = float(np.linalg.norm(tangent))
    if speed <= _STILL_RAD or float(np.linalg.norm(delta)) <= _STILL_RAD:
        raise ValueError("blend_into_line: the path or the line does not move")
    kept = knots[knots <= s_blend + 1e-12]
    breaks = list(kept)
    values = [path.value(s).ravel() for s in kept]
    rates = [path.EvalDerivative(s, 1).ravel() for s in kept]
    q_join = q_end + join * delta
    line_rate = delta / np.linalg.norm(delta) * speed
    breaks.append(breaks[-1] + float(np.linalg.norm(q_join - values[-1])) / speed)
    values.append(q_join)
    rates.append(line_rate)
    breaks.append(breaks[-1] + (1.0 - join) * float(np.linalg.norm(delta)) / speed)
    values.append(q_goal)
    rates.append(line_rate)
    return _hermite(breaks, values, rates)


_TOPPRA_PLANTS: dict[int, MultibodyPlant] = {}


class _ToppraFailureFilter(logging.Filter):
    """Drops Drake's log line for a Toppra solve that finds no parameterisation."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Toppra failed")


@contextlib.contextmanager
def _quiet_toppra_failure() -> Iterator[None]:
    """Within it, Drake does not log a Toppra solve that fails: every caller here expects
    that (it returns None, and the planner times the move another way), so an
    ``ERROR:drake:`` line on the user's terminal would report a handled case as a fault.
    Drake's other messages pass."""
    logger = logging.getLogger("drake")
    quiet = _ToppraFailureFilter()
    logger.addFilter(quiet)
    try:
        yield
    finally:
        logger.removeFilter(quiet)


def _toppra_plant(joints: int) -> MultibodyPlant:
    """A chain of revolute joints for Toppra, which needs a plant without floating
    bodies; joint velocity and acceleration limits use only its number of positions."""
    if joints not in _TOPPRA_PLANTS:
        plant = MultibodyPlant(0.0)
        parent = plant.world_body()
        inertia = SpatialInertia(1.0, np.zeros(3), UnitInertia(1.0, 1.0, 1.0))
        for i in range(joints):
            body = plant.AddRigidBody(f"link{i}", inertia)
            plant.AddJoint(RevoluteJoint(f"joint{i}", parent.body_frame(), body.body_frame(),
                                         [0.0, 0.0, 1.0]))
            parent = body
        plant.Finalize()
        _TOPPRA_PLANTS[joints] = plant
    return _TOPPRA_PLANTS[joints]


def plan_straight_line(ik: SuctionIk, plant_context: Context, *, p_start_W: np.ndarray,
                       p_end_W: np.ndarray, z_W: np.ndarray, q_start: np.ndarray,
                       limits: JointLimits, samples: int = 10,
                       ignore_bodies: Sequence[RigidBody] = (),
                       z_end_W: np.ndarray | None = None,
                       retime: str = "toppra") -> PiecewisePolynomial | None:
    """The tip along the straight line p_start_W -> p_end_W, cup along z_W, rest to rest.

    IK at ``samples`` evenly spaced points (both ends included; the first is
    q_start), each solved near the one before (:meth:`SuctionIk.solve_near`: the
    least joint motion from it, the full solve if that fails its check) and kept
    clear of everything but ignore_bodies. With ``z_end_W`` the cup turns evenly (slerp) from z_W at
    the start to z_end_W at the end. Returns None if any sample has no solution,
    or if the tip strays from the line between samples. The trajectory starts at
    q_start as given (it should put the tip at p_start_W).

    ``retime``: "toppra" (:func:`retime_toppra`; the trapezoid if Toppra
    fails), "trapezoid" (a trapezoidal s(t) sized from the path's derivatives),
    or "fastest" (both, the shorter one kept). Toppra was the faster on every
    descend and lift line measured (``python -m station.bench_planning``).
    """
    if retime not in ("trapezoid", "toppra", "fastest"):
        raise ValueError(f"retime: expected trapezoid, toppra or fastest, got {retime!r}")
    path = plan_straight_path(ik, plant_context, p_start_W=p_start_W, p_end_W=p_end_W,
                              z_W=z_W, q_start=q_start, limits=limits, samples=samples,
                              ignore_bodies=ignore_bodies, z_end_W=z_end_W)
    return None if path is None else retime_path(path, limits, method=retime)


def plan_straight_path(ik: SuctionIk, plant_context: Context, *, p_start_W: np.ndarray,
                       p_end_W: np.ndarray, z_W: np.ndarray, q_start: np.ndarray,
                       limits: JointLimits, samples: int = 10,
                       ignore_bodies: Sequence[RigidBody] = (),
                       z_end_W: np.ndarray | None = None) -> PiecewisePolynomial | None:
    """The path q(s), s from 0 to 1, of :func:`plan_straight_line`, not yet timed: a C2
    spline through the IK samples (its knots), or None."""
    p_start = np.asarray(p_start_W, dtype=float).ravel()
    p_end = np.asarray(p_end_W, dtype=float).ravel()
    q_start = np.asarray(q_start, dtype=float).ravel()
    _check_size([q_start], limits)
    count = max(int(samples), 2)
    s_knots = np.linspace(0.0, 1.0, count)
    # The samples run from where q_start really puts the tip (within the IK tolerances
    # of p_start_W and z_W) so that its small error fades out evenly along the line
    # instead of being taken back in the first segment (a kink that slows the timing).
    p_from, z_from = _tip_at(ik, plant_context, q_start)
    z_to = z_W if z_end_W is None else z_end_W
    qs = [q_start]
    for s in s_knots[1:]:
        solution = ik.solve_near(plant_context, p_WS=(1 - s) * p_from + s * p_end,
                                 z_W=slerp_axis(z_from, z_to, s), q_seed=qs[-1],
                                 ignore_bodies=ignore_bodies)
        if not solution.success:
            return None
        qs.append(solution.q)
    path = _spline(s_knots, qs)
    if _line_deviation(ik, plant_context, path, p_start=p_start, p_end=p_end) > _LINE_TOLERANCE_M:
        return None
    return path


def retime_path(path: PiecewisePolynomial, limits: JointLimits, *,
                method: str = "fastest") -> PiecewisePolynomial:
    """A rest-to-rest timing of q(s) by the trapezoid, Toppra, or the faster of the two."""
    timed = None if method == "toppra" else _time_parameterize(path, limits)
    if method != "trapezoid":
        toppra = retime_toppra(path, limits)
        if toppra is not None and (timed is None or toppra.end_time() < timed.end_time()):
            timed = toppra
    return timed if timed is not None else _time_parameterize(path, limits)


def slerp_axis(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """The unit vector a fraction s of the way from a to b along the great circle."""
    a = np.asarray(a, dtype=float) / np.linalg.norm(a)
    b = np.asarray(b, dtype=float) / np.linalg.norm(b)
    angle = math.acos(min(max(float(a @ b), -1.0), 1.0))
    if angle < 1e-9:
        return a
    return (math.sin((1 - s) * angle) * a + math.sin(s * angle) * b) / math.sin(angle)


def _tip_at(ik: SuctionIk, plant_context: Context, q: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """(p_WT, z_W of the tip) at robot positions q; the context is left as it was."""
    plant, robot = ik.plant, ik.robot
    q_saved = plant.GetPositions(plant_context, robot).copy()
    try:
        plant.SetPositions(plant_context, robot, q)
        X_WT = ik.tip_frame.CalcPoseInWorld(plant_context)
    finally:
        plant.SetPositions(plant_context, robot, q_saved)
    return X_WT.translation().copy(), X_WT.rotation().matrix()[:, 2].copy()


def _line_deviation(ik: SuctionIk, plant_context: Context, path: PiecewisePolynomial, *,
                    p_start: np.ndarray, p_end: np.ndarray) -> float:
    """Largest distance of the tip from the line midway between the samples (m).

    Large only when consecutive IK samples ended on different branches.
    """
    plant, robot, tip = ik.plant, ik.robot, ik.tip_frame
    q_saved = plant.GetPositions(plant_context, robot).copy()
    knots = np.asarray(path.get_segment_times())
    direction = p_end - p_start
    length_sq = float(direction @ direction)
    worst = 0.0
    try:
        for s in 0.5 * (knots[:-1] + knots[1:]):
            plant.SetPositions(plant_context, robot, path.value(s).ravel())
            offset = tip.CalcPoseInWorld(plant_context).translation() - p_start
            along = (offset @ direction) / length_sq if length_sq > 0 else 0.0
            worst = max(worst, float(np.linalg.norm(offset - along * direction)))
    finally:
        plant.SetPositions(plant_context, robot, q_saved)
    return worst


def _spline(s_knots: np.ndarray, qs: list[np.ndarray]) -> PiecewisePolynomial:
    """q(s), a C2 cubic spline through the samples (a line for two of them)."""
    values = np.column_stack(qs)
    if len(qs) == 2:
        return PiecewisePolynomial.FirstOrderHold(s_knots, values)
    slope_start = (qs[1] - qs[0]) / (s_knots[1] - s_knots[0])
    slope_end = (qs[-1] - qs[-2]) / (s_knots[-1] - s_knots[-2])
    return PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
        s_knots, values, slope_start.reshape(-1, 1), slope_end.reshape(-1, 1))


def _time_parameterize(path: PiecewisePolynomial, limits: JointLimits) -> PiecewisePolynomial:
    """q(t) = path(s(t)) with a trapezoidal s(t) sized so that the limits hold.

    With |s_dot| <= 1/V and B s_dot² + C |s_ddot| <= 1 (V, B, C the worst |q'|/v,
    |q''|/a and |q'|/a along the path), q_dot = q' s_dot and q_ddot = q'' s_dot² +
    q' s_ddot keep their limits; the split between s_dot and s_ddot is the one
    with the shortest duration. The composition is resampled as a cubic Hermite
    trajectory, whose limits are then checked exactly (and time stretched if the
    resampling overshot them).
    """
    grid = np.union1d(np.linspace(0.0, 1.0, _PATH_GRID + 1), path.get_segment_times())
    d1 = np.abs(path.derivative(1).vector_values(grid))
    d2 = np.abs(path.derivative(2).vector_values(grid))
    v_path = float(np.max(d1 / limits.velocity[:, None]))
    b = float(np.max(d2 / limits.acceleration[:, None]))
    c = float(np.max(d1 / limits.acceleration[:, None]))
    if v_path <= _STILL_RAD:
        q = path.value(0.0).ravel()
        return _hermite([0.0, _HOLD_S], [q, q], [np.zeros_like(q)] * 2)
    corners = _scalar_trapezoid(*_best_scalar_limits(v_path, b, c))
    times = [0.0]
    for (t_a, _, _), (t_b, _, _) in zip(corners[:-1], corners[1:], strict=True):
        pieces = max(2, math.ceil((t_b - t_a) / corners[-1][0] * 4 * path.get_number_of_segments()))
        times.extend(np.linspace(t_a, t_b, pieces + 1)[1:])
    values, rates = [], []
    for t in times:
        s, s_dot = _scalar_state(corners, t)
        values.append(path.value(s).ravel())
        rates.append(path.EvalDerivative(s, 1).ravel() * s_dot)
    return _enforce_limits(_hermite(times, values, rates), limits)


def _best_scalar_limits(v_path: float, b: float, c: float) -> tuple[float, float]:
    """The (s_dot_max, s_ddot_max) with B s_dot² + C s_ddot <= 1, s_dot <= 1/V, fastest."""
    top = 1.0 / v_path if b <= 0 else min(1.0 / v_path, math.sqrt(1.0 / b))
    best = None
    for s_dot in top * np.linspace(0.02, 1.0, 50)[::-1]:
        s_ddot = (1.0 - b * s_dot * s_dot) / c
        if s_ddot <= 0:
            continue
        duration = _scalar_trapezoid(s_dot, s_ddot)[-1][0]
        if best is None or duration < best[0]:
            best = (duration, float(s_dot), float(s_ddot))
    return best[1], best[2]


def _scalar_trapezoid(v: float, a: float) -> list[tuple[float, float, float]]:
    """(time, s, s_dot) at the corners of the fastest rest-to-rest s: 0 -> 1 within v, a.

    A cruise shorter than _MIN_CRUISE_S is dropped (a triangle, whose peak speed then
    exceeds v by a relative ~_MIN_CRUISE_S * v / 2, which _enforce_limits takes back).
    """
    t_a = v / a
    s_a = 0.5 * v * t_a
    t_c = (1.0 - 2 * s_a) / v
    if t_c < _MIN_CRUISE_S:
        t_a = math.sqrt(1.0 / a)
        return [(0.0, 0.0, 0.0), (t_a, 0.5, a * t_a), (2 * t_a, 1.0, 0.0)]
    return [(0.0, 0.0, 0.0), (t_a, s_a, v), (t_a + t_c, 1.0 - s_a, v), (2 * t_a + t_c, 1.0, 0.0)]


def _scalar_state(corners: list[tuple[float, float, float]], t: float) -> tuple[float, float]:
    """s and s_dot of a trapezoidal profile at time t (constant acceleration between corners)."""
    last = len(corners) - 2
    for index, ((t_a, s_a, v_a), (t_b, _, v_b)) in enumerate(
            zip(corners[:-1], corners[1:], strict=True)):
        if t <= t_b or index == last:
            tau = min(max(t - t_a, 0.0), t_b - t_a)
            accel = (v_b - v_a) / (t_b - t_a)
            return min(s_a + v_a * tau + 0.5 * accel * tau * tau, 1.0), v_a + accel * tau
    return 1.0, 0.0


def _enforce_limits(trajectory: PiecewisePolynomial, limits: JointLimits) -> PiecewisePolynomial:
    """Stretches time (in place) just enough that the exact peak rates keep the limits."""
    peak_v, peak_a = _hermite_peaks(trajectory)
    ratio = max(float(np.max(peak_v / limits.velocity)),
                math.sqrt(float(np.max(peak_a / limits.acceleration))))
    if ratio > 1.0 + 1e-9:
        trajectory.ScaleTime(ratio * (1.0 + 1e-9))
    return trajectory


def max_rates(trajectory: PiecewisePolynomial) -> tuple[np.ndarray, np.ndarray]:
    """Exact per-row peaks of |q_dot| and |q_ddot| of a trajectory of degree <= 3.

    From the segments' coefficients: q_ddot is linear in each segment (peaks at its
    ends), q_dot quadratic (peaks at its ends or where q_ddot vanishes).
    """
    rows = trajectory.rows()
    peak_v, peak_a = np.zeros(rows), np.zeros(rows)
    for segment in range(trajectory.get_number_of_segments()):
        if trajectory.getSegmentPolynomialDegree(segment) > 3:
            raise ValueError("max_rates: needs polynomials of degree <= 3")
        h = trajectory.duration(segment)
        for row in range(rows):
            c = np.zeros(4)
            coefficients = trajectory.getPolynomial(segment, row, 0).GetCoefficients()
            c[:len(coefficients)] = coefficients
            taus = [0.0, h]
            if c[3] != 0.0 and 0.0 < -c[2] / (3 * c[3]) < h:
                taus.append(-c[2] / (3 * c[3]))
            peak_v[row] = max(peak_v[row], *(abs(c[1] + 2 * c[2] * t + 3 * c[3] * t * t)
                                             for t in taus))
            peak_a[row] = max(peak_a[row], abs(2 * c[2]), abs(2 * c[2] + 6 * c[3] * h))
    return peak_v, peak_a


# How much deeper a start contact may get while a move leaves it (m): the planning
# model's signed distances move by a fraction of a millimetre between samples.
LEAVE_TOLERANCE_M = 0.001


@dataclass(frozen=True)
class Attached:
    """A body that moves with the robot (a held object): at X_FB in the robot's frame F."""

    body: RigidBody
    frame: Frame
    X_FB: RigidTransform


def first_collision(plant: MultibodyPlant, plant_context: Context, trajectory: Trajectory, *,
                    robot: ModelInstanceIndex, samples: int,
                    ignore_bodies: Sequence[RigidBody] = (), min_distance: float = 0.0,
                    attached: Sequence[Attached] = (),
                    distances: RobotDistances | None = None,
                    window: tuple[float, float] | None = None,
                    allow_start_contacts: bool = False,
                    leave_start_contacts: bool = False) -> float | None:
    """The first of ``samples`` evenly spaced times at which the robot is in collision
    (over the whole trajectory, or over the ``window`` (start, end) of its times).

    In collision: closer than min_distance to the environment or an object (other
    than ignore_bodies), or penetrating itself (non-adjacent links). Pairs that do
    not involve the robot are not considered. An ``attached`` body (the object on
    the cup) is carried along, placed at each sample from the robot's pose, and
    checked as part of the robot against everything but the robot. The context's
    robot positions (and attached bodies' poses) are restored afterwards. Returns
    None when every sample is clear. ``distances``: a :class:`RobotDistances` to
    reuse (its list of pairs is made once). ``allow_start_contacts``: an attached
    body's contacts at the first sample (a neighbour leaning on the held object as it
    leaves the clutter) are not counted, there or later; every other pair still is.
    ``leave_start_contacts``: the robot's own contacts with the world at the first
    sample (the cup resting on the drop bin's pile after a release, or on the clutter
    after a failed seal) are not counted while they get no deeper than they started
    (within LEAVE_TOLERANCE_M) and until they first clear: a move may leave a contact
    it starts in, not push into it. Self-contacts always count.
    """
    distances = distances or RobotDistances(plant, robot)
    ignore = collision_geometries(plant, ignore_bodies)
    held = collision_geometries(plant, (a.body for a in attached))
    q_saved = plant.GetPositions(plant_context, robot).copy()
    X_saved = [plant.GetFreeBodyPose(plant_context, a.body) for a in attached]
    max_distance = max(min_distance, SELF_MIN_DISTANCE_M)
    allowed: set[frozenset] = set()
    leaving: dict[frozenset, float] = {}  # start contacts being left: their start distance
    try:
        span = window or (trajectory.start_time(), trajectory.end_time())
        for k, t in enumerate(np.linspace(span[0], span[1], max(samples, 2))):
            touching: set[frozenset] = set()
            plant.SetPositions(plant_context, robot, trajectory.value(t).ravel())
            for item in attached:
                plant.SetFreeBodyPose(plant_context, item.body,
                                      item.frame.CalcPoseInWorld(plant_context) @ item.X_FB)
            query = plant.get_geometry_query_input_port().Eval(plant_context)
            for pair, is_self in distances.pairs(query, max_distance=max_distance,
                                                 ignore_geometries=ignore,
                                                 attached_geometries=held):
                if pair.distance >= (SELF_MIN_DISTANCE_M if is_self else min_distance):
                    continue
                ends = frozenset((pair.id_A, pair.id_B))
                if allow_start_contacts and ends & held and (k == 0 or ends in allowed):
                    allowed.add(ends)
                    continue
                if leave_start_contacts and not is_self and not ends & held:
                    if k == 0:
                        leaving[ends] = pair.distance
                    if ends in leaving and pair.distance >= leaving[ends] - LEAVE_TOLERANCE_M:
                        touching.add(ends)
                        continue
                return float(t)
            leaving = {ends: d for ends, d in leaving.items() if ends in touching}
    finally:
        plant.SetPositions(plant_context, robot, q_saved)
        for item, X_WB in zip(attached, X_saved, strict=True):
            plant.SetFreeBodyPose(plant_context, item.body, X_WB)
    return None
