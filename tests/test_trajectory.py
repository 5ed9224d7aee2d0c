"""Joint moves, straight tip lines and collision checks of trajectories."""

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.trajectories import PiecewisePolynomial

from planning.ik import SuctionIk
from planning.trajectory import (
    Attached,
    JointLimits,
    blend_into_line,
    first_collision,
    max_rates,
    plan_joint_move,
    plan_smooth_move,
    plan_straight_line,
    plan_straight_path,
    retime_path,
    retime_toppra,
    retime_toppra_marking,
)
from station.build import TIP_FRAME, build_station
from station.scenario import load_scenario
from tests.conftest import CYLINDERS

DOWN = np.array([0.0, 0.0, -1.0])
LIMITS = JointLimits()


def assert_keeps_limits(trajectory, limits: JointLimits, *, samples: int = 4001) -> None:
    times = np.linspace(trajectory.start_time(), trajectory.end_time(), samples)
    qdot = trajectory.derivative(1).vector_values(times)
    qddot = trajectory.derivative(2).vector_values(times)
    assert np.all(np.abs(qdot) <= limits.velocity[:, None] * (1 + 1e-3))
    assert np.all(np.abs(qddot) <= limits.acceleration[:, None] * (1 + 1e-2))


def assert_rest_to_rest(trajectory, q_start: np.ndarray, q_end: np.ndarray | None) -> None:
    assert trajectory.start_time() == 0.0
    np.testing.assert_allclose(trajectory.value(0.0).ravel(), q_start, atol=1e-9)
    if q_end is not None:
        np.testing.assert_allclose(trajectory.value(trajectory.end_time()).ravel(), q_end,
                                   atol=1e-9)
    for t in (trajectory.start_time(), trajectory.end_time()):
        np.testing.assert_allclose(trajectory.EvalDerivative(t, 1).ravel(), 0.0, atol=1e-9)


def minimum_time(distance: float, v: float, a: float) -> float:
    """The fastest rest-to-rest move of one joint: a trapezoid, or a triangle when short."""
    if distance >= v * v / a:
        return distance / v + v / a
    return 2.0 * math.sqrt(distance / a)


@pytest.mark.parametrize("distance", [0.3, 1.0, 2.5])
def test_single_joint_move_takes_the_minimum_time(distance):
    q_start = np.array([0.0, -1.0, 1.0, 0.0, 0.5, 0.0])
    q_goal = q_start.copy()
    q_goal[2] -= distance
    trajectory = plan_joint_move(q_start, q_goal, limits=LIMITS)
    assert_rest_to_rest(trajectory, q_start, q_goal)
    assert_keeps_limits(trajectory, LIMITS)
    fastest = minimum_time(distance, math.pi, 8.0)
    assert fastest * (1 - 1e-6) <= trajectory.end_time() <= fastest * 1.1


def test_multi_joint_move_through_a_via_point_keeps_per_joint_limits():
    limits = JointLimits(velocity=[3.0, 2.0, 2.5, 4.0, 4.0, 5.0],
                         acceleration=[6.0, 5.0, 8.0, 10.0, 10.0, 12.0])
    q_start = np.array([0.0, -1.85, 1.55, 0.0, 0.8, 0.0])
    via = np.array([0.3, -1.2, 1.0, 0.2, 0.9, 0.5])
    q_goal = np.array([1.2, 0.3, 0.2, -0.4, 1.2, -1.0])
    trajectory = plan_joint_move(q_start, q_goal, limits=limits, via=[via])
    assert_rest_to_rest(trajectory, q_start, q_goal)
    assert_keeps_limits(trajectory, limits)
    times = np.linspace(0.0, trajectory.end_time(), 4001)
    closest = np.min(np.linalg.norm(trajectory.vector_values(times) - via[:, None], axis=0))
    assert closest < 1e-3
    # No slower than the two segments each at their own minimum time.
    direct = (plan_joint_move(q_start, via, limits=limits).end_time()
              + plan_joint_move(via, q_goal, limits=limits).end_time())
    assert trajectory.end_time() == pytest.approx(direct, rel=1e-9)


def test_a_smooth_move_passes_a_via_point_without_stopping_and_keeps_the_limits():
    limits = JointLimits(velocity=[3.0, 2.0, 2.5, 4.0, 4.0, 5.0],
                         acceleration=[6.0, 5.0, 8.0, 10.0, 10.0, 12.0])
    q_start = np.array([1.57, -1.2, 1.0, 0.0, 0.8, 0.0])
    via = np.array([0.3, -1.5, 1.2, 0.0, 1.0, 0.0])
    q_goal = np.array([0.0, -0.5, 0.6, 0.0, 1.2, 0.0])
    move = plan_smooth_move(q_start, q_goal, limits=limits, via=[via])
    assert move.method == "toppra"
    trajectory = move.trajectory
    assert_rest_to_rest(trajectory, q_start, q_goal)
    assert_keeps_limits(trajectory, limits)
    peak_v, peak_a = max_rates(trajectory)  # Exact, as the supervisor checks them.
    assert np.all(peak_v <= limits.velocity * (1 + 1e-6))
    assert np.all(peak_a <= limits.acceleration * (1 + 1e-6))
    times = np.linspace(0.0, trajectory.end_time(), 4001)
    distance = np.linalg.norm(trajectory.vector_values(times) - via[:, None], axis=0)
    at_via = int(np.argmin(distance))
    assert distance[at_via] < 1e-3
    assert np.linalg.norm(trajectory.EvalDerivative(times[at_via], 1)) > 0.5  # Moving.
    stopping = plan_joint_move(q_start, q_goal, limits=limits, via=[via])
    assert trajectory.end_time() < 0.95 * stopping.end_time()


def test_the_vectorized_limit_check_agrees_with_the_exact_peaks():
    from planning.trajectory import _hermite_peaks
    rng = np.random.default_rng(3)
    times = np.cumsum(rng.uniform(0.05, 0.3, 12)) - 0.05
    trajectory = PiecewisePolynomial.CubicHermite(times, rng.normal(size=(6, 12)),
                                                  rng.normal(size=(6, 12)))
    for fast, exact in zip(_hermite_peaks(trajectory), max_rates(trajectory), strict=True):
        np.testing.assert_allclose(fast, exact, rtol=1e-9)


def test_a_move_without_via_points_stays_the_time_optimal_trapezoid():
    q_start, q_goal = np.zeros(6), np.array([0.5, -0.2, 1.0, 0.0, 0.3, 2.0])
    move = plan_smooth_move(q_start, q_goal, limits=LIMITS)
    assert move.method == "direct"
    assert move.trajectory.end_time() == pytest.approx(minimum_time(2.0, math.pi, 8.0))


def test_exact_peak_rates_match_dense_samples():
    trajectory = plan_joint_move(np.zeros(6), np.array([0.5, -0.2, 1.0, 0.0, 0.3, 2.0]),
                                 limits=LIMITS)
    peak_v, peak_a = max_rates(trajectory)
    times = np.linspace(0.0, trajectory.end_time(), 20001)
    sampled_v = np.max(np.abs(trajectory.derivative(1).vector_values(times)), axis=1)
    np.testing.assert_allclose(peak_v, sampled_v, rtol=1e-3, atol=1e-9)
    assert np.all(peak_a <= LIMITS.acceleration * (1 + 1e-9))


def test_a_move_to_where_it_is_is_a_short_hold():
    q = np.array([0.1, -1.0, 1.0, 0.0, 0.5, 0.0])
    trajectory = plan_joint_move(q, q, limits=LIMITS)
    assert_rest_to_rest(trajectory, q, q)
    assert trajectory.end_time() < 0.01


def test_joint_limits_are_validated():
    with pytest.raises(ValueError):
        JointLimits(velocity=[1.0] * 6, acceleration=[1.0] * 5)
    with pytest.raises(ValueError):
        JointLimits(velocity=[1.0, 0.0, 1.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError):
        plan_joint_move(np.zeros(5), np.ones(5), limits=LIMITS)


class Scene:
    """The station's plant, a planning context and an IK, cylinders parked out of the way."""

    def __init__(self):
        station = build_station(load_scenario(CYLINDERS))
        self.plant = station.plant()
        self.robot = station.handles.robot
        self.cylinders = station.handles.cylinder_bodies
        self.specs = station.handles.cylinders
        self.context = station.CreateDefaultContext()
        self.plant_context = self.plant.GetMyMutableContextFromRoot(self.context)
        self.tip = self.plant.GetFrameByName(TIP_FRAME, self.robot)
        for i, body in enumerate(self.cylinders):
            self.plant.SetFreeBodyPose(self.plant_context, body,
                                       RigidTransform([2.0 + 0.3 * i, 2.0, 0.5]))
        self.home_q = self.plant.GetPositions(self.plant_context, self.robot).copy()
        self.ik = SuctionIk(self.plant, robot=self.robot, tip_frame=self.tip,
                            nominal_q=self.home_q)

    def solve(self, p_WS, **kwargs) -> np.ndarray:
        solution = self.ik.solve(self.plant_context, p_WS=np.asarray(p_WS), z_W=DOWN, **kwargs)
        assert solution.success, solution
        return solution.q

    def tip_position(self, q: np.ndarray) -> np.ndarray:
        self.plant.SetPositions(self.plant_context, self.robot, q)
        return self.tip.CalcPoseInWorld(self.plant_context).translation()


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene()


def test_straight_descent_keeps_the_tip_on_the_line(scene):
    p_start, p_end = np.array([0.31, 0.04, 0.11]), np.array([0.31, 0.04, 0.04])
    q_start = scene.solve(p_start)
    line = plan_straight_line(scene.ik, scene.plant_context, p_start_W=p_start,
                              p_end_W=p_end, z_W=DOWN, q_start=q_start, limits=LIMITS)
    assert line is not None
    assert_rest_to_rest(line, q_start, None)
    assert_keeps_limits(line, LIMITS)
    direction = (p_end - p_start) / np.linalg.norm(p_end - p_start)
    deviations = []
    for t in np.linspace(0.0, line.end_time(), 400):
        offset = scene.tip_position(line.value(t).ravel()) - p_start
        deviations.append(np.linalg.norm(offset - (offset @ direction) * direction))
        assert -1e-3 <= offset @ direction <= np.linalg.norm(p_end - p_start) + 1e-3
    assert max(deviations) < 2e-3
    np.testing.assert_allclose(scene.tip_position(line.value(line.end_time()).ravel()), p_end,
                               atol=1e-3)


def test_toppra_times_a_line_faster_within_the_same_limits(scene):
    p_start, p_end = np.array([0.30, 0.0, 0.06]), np.array([0.30, 0.0, 0.24])
    q_start = scene.solve(p_start)
    lines = {method: plan_straight_line(scene.ik, scene.plant_context, p_start_W=p_start,
                                        p_end_W=p_end, z_W=DOWN, q_start=q_start,
                                        limits=LIMITS, retime=method)
             for method in ("trapezoid", "toppra", "fastest")}
    for line in lines.values():
        assert_rest_to_rest(line, q_start, None)
        assert_keeps_limits(line, LIMITS)
        np.testing.assert_allclose(scene.tip_position(line.value(line.end_time()).ravel()),
                                   p_end, atol=1e-3)
    assert lines["toppra"].end_time() < lines["trapezoid"].end_time()
    assert lines["fastest"].end_time() == pytest.approx(
        min(lines["toppra"].end_time(), lines["trapezoid"].end_time()))
    with pytest.raises(ValueError):
        plan_straight_line(scene.ik, scene.plant_context, p_start_W=p_start, p_end_W=p_end,
                           z_W=DOWN, q_start=q_start, limits=LIMITS, retime="fast")


def test_toppra_keeps_per_joint_limits_on_a_curved_path():
    limits = JointLimits(velocity=[1.0, 2.0, 3.0, 1.0, 2.0, 3.0],
                         acceleration=[2.0, 4.0, 6.0, 8.0, 2.0, 4.0])
    s = np.linspace(0.0, 1.0, 5)
    values = np.array([np.sin(2 * s + k) for k in range(6)])
    path = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
        s, values, np.zeros((6, 1)), np.zeros((6, 1)))
    trajectory = retime_toppra(path, limits)
    assert_rest_to_rest(trajectory, values[:, 0], values[:, -1])
    peak_v, peak_a = max_rates(trajectory)
    assert np.all(peak_v <= limits.velocity * (1 + 1e-6))
    assert np.all(peak_a <= limits.acceleration * (1 + 1e-6))


def test_a_rising_line_can_turn_the_cup_upright(scene):
    tilted = np.array([0.5, 0.0, -math.sqrt(0.75)])  # 30 degrees off vertical
    p_start, p_end = np.array([0.28, 0.0, 0.08]), np.array([0.28, 0.0, 0.20])
    q_start = scene.ik.solve(scene.plant_context, p_WS=p_start, z_W=tilted).q
    line = plan_straight_line(scene.ik, scene.plant_context, p_start_W=p_start,
                              p_end_W=p_end, z_W=tilted, z_end_W=DOWN, q_start=q_start,
                              limits=LIMITS)
    assert line is not None

    def axis_at(t: float) -> np.ndarray:
        scene.plant.SetPositions(scene.plant_context, scene.robot, line.value(t).ravel())
        return scene.tip.CalcPoseInWorld(scene.plant_context).rotation().matrix()[:, 2]

    np.testing.assert_allclose(axis_at(0.0), tilted, atol=0.02)
    np.testing.assert_allclose(axis_at(line.end_time()), DOWN, atol=0.02)
    # Halfway up the line, the cup is about halfway round.
    halfway = next(t for t in np.linspace(0, line.end_time(), 200)
                   if scene.tip_position(line.value(t).ravel())[2] >= 0.14)
    tilt = math.degrees(math.acos(-axis_at(halfway)[2]))
    assert 10.0 < tilt < 20.0


def test_straight_line_into_the_table_fails(scene):
    p_start = np.array([0.30, 0.0, 0.06])
    line = plan_straight_line(scene.ik, scene.plant_context, p_start_W=p_start,
                              p_end_W=np.array([0.30, 0.0, -0.04]), z_W=DOWN,
                              q_start=scene.solve(p_start), limits=LIMITS, samples=5)
    assert line is None


def test_first_collision_finds_the_tote_wall(scene):
    inside = scene.solve([0.30, 0.0, 0.06])
    outside = scene.solve([0.30, 0.26, 0.06])  # beyond the tote's +y wall, as low
    through_wall = plan_joint_move(inside, outside, limits=LIMITS)
    t = first_collision(scene.plant, scene.plant_context, through_wall, robot=scene.robot,
                        samples=60)
    assert t is not None and 0.0 < t < through_wall.end_time()
    over_wall = plan_joint_move(inside, outside, limits=LIMITS,
                                via=[scene.solve([0.30, 0.0, 0.22]),
                                     scene.solve([0.30, 0.26, 0.22])])
    assert first_collision(scene.plant, scene.plant_context, over_wall, robot=scene.robot,
                           samples=60) is None


def test_first_collision_ignores_the_target_and_restores_the_context(scene):
    target, top = scene.cylinders[0], 0.09
    scene.plant.SetFreeBodyPose(scene.plant_context, target,
                                RigidTransform([0.30, 0.0, top - scene.specs[0].length / 2]))
    try:
        above = scene.solve([0.30, 0.0, top + 0.06])
        # Pressed 5 mm into the top face, as a descend with overshoot ends.
        on_top = scene.solve([0.30, 0.0, top - 0.005], ignore_bodies=[target])
        before = scene.plant.GetPositions(scene.plant_context).copy()
        press = plan_joint_move(above, on_top, limits=LIMITS)
        assert first_collision(scene.plant, scene.plant_context, press, robot=scene.robot,
                               samples=30, ignore_bodies=[target]) is None
        assert first_collision(scene.plant, scene.plant_context, press, robot=scene.robot,
                               samples=30) is not None
        np.testing.assert_array_equal(scene.plant.GetPositions(scene.plant_context), before)
    finally:
        scene.plant.SetFreeBodyPose(scene.plant_context, target, RigidTransform([2.0, 2.0, 0.5]))


def test_a_move_may_leave_a_contact_it_starts_in_but_not_push_into_it(scene):
    # A cylinder standing under the cup, its top 15 mm above the tip: the arm
    # parked over a pile that grew into the cup after a release.
    target, top = scene.cylinders[0], 0.09
    scene.plant.SetFreeBodyPose(scene.plant_context, target,
                                RigidTransform([0.30, 0.0, top - scene.specs[0].length / 2]))
    try:
        pressed = scene.solve([0.30, 0.0, top - 0.015], ignore_bodies=[target])
        up = plan_joint_move(pressed, scene.solve([0.30, 0.0, top + 0.08]), limits=LIMITS)
        deeper = plan_joint_move(pressed, scene.solve([0.30, 0.0, top - 0.03],
                                                      ignore_bodies=[target]), limits=LIMITS)
        away_and_back = plan_joint_move(pressed, scene.solve([0.30, 0.0, top - 0.012],
                                                             ignore_bodies=[target]),
                                        limits=LIMITS, via=[scene.solve([0.30, 0.0, top + 0.06])])

        def hit(move, leave):
            return first_collision(scene.plant, scene.plant_context, move, robot=scene.robot,
                                   samples=40, leave_start_contacts=leave)

        assert hit(up, leave=False) == 0.0  # In contact at the first sample.
        assert hit(up, leave=True) is None
        assert hit(deeper, leave=True) is not None  # Pushing further in is a collision.
        t = hit(away_and_back, leave=True)  # Once clear, touching again is a collision.
        assert t is not None and t > away_and_back.end_time() / 2
    finally:
        scene.plant.SetFreeBodyPose(scene.plant_context, target, RigidTransform([2.0, 2.0, 0.5]))


def test_first_collision_carries_an_attached_object_along(scene):
    inside = scene.solve([0.30, 0.0, 0.17])
    outside = scene.solve([0.30, 0.26, 0.17])  # over the tote's +y wall, as high
    over_wall = plan_joint_move(inside, outside, limits=LIMITS)
    assert first_collision(scene.plant, scene.plant_context, over_wall, robot=scene.robot,
                           samples=60, distances=scene.ik.distances) is None
    # The longest cylinder hanging from the cup, its top face on the cup face.
    body, length = scene.cylinders[0], scene.specs[0].length
    parked = scene.plant.GetFreeBodyPose(scene.plant_context, body)
    held = Attached(body=body, frame=scene.tip, X_FB=RigidTransform([0.0, 0.0, length / 2]))
    t = first_collision(scene.plant, scene.plant_context, over_wall, robot=scene.robot,
                        samples=60, attached=[held], distances=scene.ik.distances)
    assert t is not None and 0.0 < t < over_wall.end_time()
    # Where the move is high enough for the object too, it is clear.
    high = plan_joint_move(scene.solve([0.30, 0.0, 0.24]), scene.solve([0.30, 0.26, 0.24]),
                           limits=LIMITS)
    assert first_collision(scene.plant, scene.plant_context, high, robot=scene.robot,
                           samples=60, attached=[held]) is None
    assert scene.plant.GetFreeBodyPose(scene.plant_context, body).IsExactlyEqualTo(parked)


def assert_continuous(trajectory, *, eps: float = 1e-7, atol: float = 1e-4) -> None:
    """Position and velocity agree on both sides of every break (C1)."""
    for t in trajectory.get_segment_times()[1:-1]:
        for order in (0, 1):
            np.testing.assert_allclose(trajectory.EvalDerivative(t - eps, order).ravel(),
                                       trajectory.EvalDerivative(t + eps, order).ravel(),
                                       atol=atol)


def test_a_lift_blended_into_the_carry_is_straight_then_smooth_within_the_limits(scene):
    p_start = np.array([0.30, 0.0, 0.05])
    p_end = p_start + [0.0, 0.0, 0.2]
    q_start = scene.solve(p_start)
    q_drop = scene.solve([0.0, 0.34, 0.25])
    lift = plan_straight_path(scene.ik, scene.plant_context, p_start_W=p_start,
                              p_end_W=p_end, z_W=DOWN, q_start=q_start, limits=LIMITS)
    knots = np.asarray(lift.get_segment_times())
    s_clear = float(knots[-3])
    path = blend_into_line(lift, s_clear, q_drop, join=0.8)
    # The path is the lift up to s_clear, and C1 all along.
    for s in np.linspace(0.0, s_clear, 25):
        np.testing.assert_allclose(path.value(s).ravel(), lift.value(s).ravel(), atol=1e-9)
    assert_continuous(path)
    np.testing.assert_allclose(path.value(path.end_time()).ravel(), q_drop, atol=1e-9)
    trajectory, (t_clear,) = retime_toppra_marking(path, LIMITS, grid=50, marks=[s_clear],
                                                   both_sides=True)
    assert_rest_to_rest(trajectory, q_start, q_drop)
    assert_continuous(trajectory)
    peak_v, peak_a = max_rates(trajectory)  # Exact, as the supervisor checks them.
    assert np.all(peak_v <= LIMITS.velocity * (1 + 1e-6))
    assert np.all(peak_a <= LIMITS.acceleration * (1 + 1e-6))
    assert_keeps_limits(trajectory, LIMITS)
    # Straight up until the marked time, where the tip is at the path's s_clear.
    tip_clear = scene.tip_position(lift.value(s_clear).ravel())
    np.testing.assert_allclose(scene.tip_position(trajectory.value(t_clear).ravel()),
                               tip_clear, atol=3e-3)
    for t in np.linspace(0.0, t_clear, 40):
        tip = scene.tip_position(trajectory.value(t).ravel())
        assert np.linalg.norm(tip[:2] - p_start[:2]) < 2e-3
        assert p_start[2] - 1e-3 <= tip[2] <= tip_clear[2] + 1e-3
    # It does not stop between the lift and the carry, and it is faster than both.
    speeds = [np.abs(trajectory.EvalDerivative(t, 1)).max()
              for t in np.linspace(0.05, trajectory.end_time() - 0.05, 60)]
    assert min(speeds) > 0.05
    separate = (retime_path(lift, LIMITS, method="toppra").end_time()
                + plan_joint_move(lift.value(1.0).ravel(), q_drop, limits=LIMITS).end_time())
    assert trajectory.end_time() < separate - 0.05


def test_blend_into_line_needs_a_knot_and_a_fraction(scene):
    path = PiecewisePolynomial.FirstOrderHold([0.0, 0.5, 1.0], np.array(
        [[0.0, 0.1, 0.2]] * 6))
    with pytest.raises(ValueError, match="knot"):
        blend_into_line(path, 0.3, np.ones(6), join=0.5)
    with pytest.raises(ValueError, match="join"):
        blend_into_line(path, 0.5, np.ones(6), join=1.0)


def _station_path_toppra_cannot_time() -> tuple[PiecewisePolynomial, dict]:
    """A blended lift-into-carry path the station planned (tilted_camera, seed 0) on
    which Toppra finds no parameterisation with grid points on both sides of each knot."""
    case = json.loads((Path(__file__).parent / "fixtures" / "toppra_failure.json").read_text())
    path = PiecewisePolynomial.CubicHermite(np.array(case["knots"]), np.array(case["values"]),
                                            np.array(case["derivatives"]))
    return path, {"grid": case["grid"], "marks": case["marks"]}


def test_a_toppra_solve_that_fails_returns_none_without_logging_an_error(caplog):
    path, settings = _station_path_toppra_cannot_time()
    with caplog.at_level(logging.DEBUG, logger="drake"):
        assert retime_toppra_marking(path, LIMITS, both_sides=True, **settings) is None
        assert retime_toppra_marking(path, LIMITS, **settings) is None  # without them too
    assert not [r for r in caplog.records if r.name == "drake"]
    # Only for the solve: Drake's logger passes its messages again after it.
    with caplog.at_level(logging.DEBUG, logger="drake"):
        logging.getLogger("drake").error("Toppra failed (a message from elsewhere)")
    assert [r.getMessage() for r in caplog.records if r.name == "drake"] == [
        "Toppra failed (a message from elsewhere)"]
