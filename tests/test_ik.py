"""SuctionIk on the station's plant: tote points, unreachable targets, standoff, clearance."""

import math
import time

import numpy as np
import pytest
from pydrake.math import RigidTransform

from planning.ik import (
    IkOptions,
    RobotDistances,
    SuctionIk,
    collision_geometries,
    fixed_robot_geometries,
    robot_distance_pairs,
)
from station.build import TIP_FRAME, build_station
from station.scenario import load_scenario
from tests.conftest import CYLINDERS

DOWN = np.array([0.0, 0.0, -1.0])
TOTE_CENTRE = np.array([0.30, 0.0, 0.01])  # inner floor centre
TOTE_HALF = np.array([0.11, 0.15])
# The gripper body is 2 cm wide of the cup axis on its narrowest side: closer to a wall
# than ~2 cm plus the 4 mm clearance there is no vertical approach at all.
WALL_MARGIN = 0.025


class Scene:
    """The station's plant with a planning context; cylinders parked far from the tote."""

    def __init__(self):
        self.station = build_station(load_scenario(CYLINDERS))
        self.plant = self.station.plant()
        self.robot = self.station.handles.robot
        self.cylinders = self.station.handles.cylinder_bodies
        self.context = self.station.CreateDefaultContext()
        self.plant_context = self.plant.GetMyMutableContextFromRoot(self.context)
        self.tip = self.plant.GetFrameByName(TIP_FRAME, self.robot)
        self.park_cylinders()
        self.home_q = self.plant.GetPositions(self.plant_context, self.robot).copy()
        self.ik = SuctionIk(self.plant, robot=self.robot, tip_frame=self.tip,
                            nominal_q=self.home_q)
        body_indices = self.plant.GetBodyIndices(self.robot)
        self.robot_geometries = {
            g for b in body_indices
            for g in self.plant.GetCollisionGeometriesForBody(self.plant.get_body(b))}

    def park_cylinders(self) -> None:
        for i, body in enumerate(self.cylinders):
            self.plant.SetFreeBodyPose(self.plant_context, body,
                                       RigidTransform([2.0 + 0.3 * i, 2.0, 0.5]))

    def tip_pose(self, q: np.ndarray) -> RigidTransform:
        self.plant.SetPositions(self.plant_context, self.robot, q)
        return self.tip.CalcPoseInWorld(self.plant_context)

    def min_robot_distance(self, q: np.ndarray, *, ignore=()) -> float:
        """Smallest signed distance of a robot geometry to a non-robot, non-ignored one."""
        self.plant.SetPositions(self.plant_context, self.robot, q)
        query = self.plant.get_geometry_query_input_port().Eval(self.plant_context)
        ignored = {g for b in ignore for g in self.plant.GetCollisionGeometriesForBody(b)}
        distances = [p.distance for p in query.ComputeSignedDistancePairwiseClosestPoints(0.05)
                     if (p.id_A in self.robot_geometries) != (p.id_B in self.robot_geometries)
                     and not {p.id_A, p.id_B} & ignored]
        return min(distances, default=math.inf)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene()


@pytest.fixture(autouse=True)
def _home(scene):
    scene.park_cylinders()
    scene.plant.SetPositions(scene.plant_context, scene.robot, scene.home_q)


def tote_points(count: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    half = TOTE_HALF - WALL_MARGIN
    return np.column_stack([
        rng.uniform(TOTE_CENTRE[0] - half[0], TOTE_CENTRE[0] + half[0], count),
        rng.uniform(TOTE_CENTRE[1] - half[1], TOTE_CENTRE[1] + half[1], count),
        rng.uniform(TOTE_CENTRE[2] + 0.01, TOTE_CENTRE[2] + 0.08, count)])


def test_vertical_tote_points_are_solved_accurately_and_clear(scene):
    lower = scene.plant.GetPositionLowerLimits()[:6]
    upper = scene.plant.GetPositionUpperLimits()[:6]
    min_distance = scene.ik.options.min_distance_m
    solved, times = 0, []
    for p_WS in tote_points(100):
        solution = scene.ik.solve(scene.plant_context, p_WS=p_WS, z_W=DOWN)
        times.append(solution.solve_time_s)
        if not solution.success:
            assert solution.q is None and solution.reason in ("unreachable", "infeasible")
            continue
        solved += 1
        assert solution.reason == "solved"
        X_WT = scene.tip_pose(solution.q)
        assert np.linalg.norm(X_WT.translation() - p_WS) < 1e-3
        axis = X_WT.rotation().matrix()[:, 2]
        assert math.degrees(math.acos(min(1.0, axis @ DOWN))) < 2.0
        assert np.all(solution.q >= lower - 1e-6) and np.all(solution.q <= upper + 1e-6)
        assert scene.min_robot_distance(solution.q) >= min_distance - 2e-4
    print(f"\nIK over 100 tote points: {solved} solved, median {1e3 * np.median(times):.1f} ms, "
          f"95th percentile {1e3 * np.percentile(times, 95):.1f} ms")
    assert solved >= 99


@pytest.mark.parametrize("p_WS", [[1.2, 0.0, 0.1], [0.0, 0.0, 1.0], [-0.9, 0.3, 0.2]])
def test_point_out_of_reach_is_unreachable(scene, p_WS):
    solution = scene.ik.solve(scene.plant_context, p_WS=np.array(p_WS), z_W=DOWN)
    assert not solution.success and solution.q is None
    assert solution.reason == "unreachable"


def test_point_below_the_table_is_not_solved(scene):
    solution = scene.ik.solve(scene.plant_context, p_WS=np.array([0.30, 0.0, -0.05]), z_W=DOWN)
    assert not solution.success and solution.q is None
    assert solution.reason in ("unreachable", "infeasible")


def test_without_collision_checks_the_same_point_is_reachable(scene):
    solution = scene.ik.solve(scene.plant_context, p_WS=np.array([0.30, 0.0, -0.05]), z_W=DOWN,
                              check_collisions=False)
    assert solution.success


@pytest.mark.parametrize("tilt_deg", [0.0, 30.0])
def test_standoff_is_back_along_the_approach_axis(scene, tilt_deg):
    tilt = math.radians(tilt_deg)
    z_W = np.array([math.sin(tilt), 0.0, -math.cos(tilt)])
    p_WS = np.array([0.32, 0.03, 0.05])
    solution = scene.ik.solve(scene.plant_context, p_WS=p_WS, z_W=z_W, standoff_m=0.06)
    assert solution.success, solution
    X_WT = scene.tip_pose(solution.q)
    assert np.linalg.norm(X_WT.translation() - (p_WS - 0.06 * z_W)) < 1e-3
    assert X_WT.rotation().matrix()[:, 2] @ z_W > math.cos(math.radians(2.0))


def test_solve_leaves_the_context_as_it_was(scene):
    before = scene.plant.GetPositions(scene.plant_context).copy()
    scene.ik.solve(scene.plant_context, p_WS=np.array([0.30, 0.05, 0.05]), z_W=DOWN)
    scene.ik.solve(scene.plant_context, p_WS=np.array([0.30, 0.0, -0.05]), z_W=DOWN)
    np.testing.assert_array_equal(scene.plant.GetPositions(scene.plant_context), before)


def test_objects_stay_put_and_only_the_target_may_be_touched(scene):
    target, neighbour = scene.cylinders[0], scene.cylinders[1]
    X_WO = RigidTransform([0.30, 0.0, 0.09])  # standing on the tote floor, axis up
    scene.plant.SetFreeBodyPose(scene.plant_context, target, X_WO)
    top = X_WO.translation() + np.array([0.0, 0.0, 0.04])
    # Lying beside it, 1 cm lower than the top face: the gripper has room above it.
    scene.plant.SetFreeBodyPose(scene.plant_context, neighbour,
                                RigidTransform([0.30, 0.09, 0.05]))
    before = scene.plant.GetPositions(scene.plant_context).copy()

    touching = scene.ik.solve(scene.plant_context, p_WS=top, z_W=DOWN)
    assert not touching.success and touching.reason == "infeasible"
    grasp = scene.ik.solve(scene.plant_context, p_WS=top, z_W=DOWN, ignore_bodies=[target])
    assert grasp.success, grasp
    np.testing.assert_array_equal(scene.plant.GetPositions(scene.plant_context), before)
    assert scene.min_robot_distance(grasp.q, ignore=[target]) >= 0.004 - 2e-4


def test_seed_is_used_and_solutions_are_fast(scene):
    p_WS = np.array([0.28, -0.04, 0.06])
    first = scene.ik.solve(scene.plant_context, p_WS=p_WS, z_W=DOWN)
    assert first.success
    start = time.perf_counter()
    again = scene.ik.solve(scene.plant_context, p_WS=p_WS + [0.0, 0.0, 0.005], z_W=DOWN,
                           q_seed=first.q)
    assert again.success
    assert np.max(np.abs(again.q - first.q)) < 0.1
    assert time.perf_counter() - start < 1.0


def test_options_tighten_the_tolerances(scene):
    tight = SuctionIk(scene.plant, robot=scene.robot, tip_frame=scene.tip,
                      nominal_q=scene.home_q,
                      options=IkOptions(position_tolerance_m=1e-4, axis_tolerance_deg=0.2))
    solution = tight.solve(scene.plant_context, p_WS=np.array([0.30, 0.05, 0.05]), z_W=DOWN)
    assert solution.success
    assert solution.tip_error_m <= 1e-4 + 1e-6 and solution.axis_error_deg <= 0.2 + 1e-3


def test_solve_near_moves_little_from_its_seed_and_passes_the_same_check(scene):
    p_WS = np.array([0.30, 0.02, 0.08])
    seed = scene.ik.solve(scene.plant_context, p_WS=p_WS, z_W=DOWN)
    assert seed.success
    near = scene.ik.solve_near(scene.plant_context, p_WS=p_WS + [0.0, 0.0, -0.007], z_W=DOWN,
                               q_seed=seed.q)
    assert near.success
    assert near.tip_error_m <= 1e-6 and near.axis_error_deg <= 1e-3
    assert np.max(np.abs(near.q - seed.q)) < 0.05
    full = scene.ik.solve(scene.plant_context, p_WS=p_WS + [0.0, 0.0, -0.007], z_W=DOWN,
                          q_seed=seed.q)
    # The least motion from the seed: no more than the full solve's (which pulls to nominal).
    assert np.linalg.norm(near.q - seed.q) <= np.linalg.norm(full.q - seed.q) + 1e-6
    assert scene.min_robot_distance(near.q) >= 0.004 - 2e-4


def test_solve_near_falls_back_to_the_full_solve(scene):
    # A seed far from the target (home) and a target near a wall: still solved and clear,
    # and an unreachable target still unreachable.
    p_WS = np.array([0.30, 0.15 - WALL_MARGIN, 0.03])
    near = scene.ik.solve_near(scene.plant_context, p_WS=p_WS, z_W=DOWN, q_seed=scene.home_q)
    assert near.success
    assert scene.min_robot_distance(near.q) >= 0.004 - 2e-4
    far = scene.ik.solve_near(scene.plant_context, p_WS=np.array([1.5, 0.0, 0.1]), z_W=DOWN,
                              q_seed=scene.home_q)
    assert not far.success and far.reason == "unreachable"


def test_robot_distances_give_the_pairs_of_the_all_pairs_query(scene):
    # Cylinders heaped in the tote (touching each other and the floor), the arm anywhere;
    # the last one resting against the robot's base.
    for i, body in enumerate(scene.cylinders):
        scene.plant.SetFreeBodyPose(scene.plant_context, body, RigidTransform(
            [0.26 + 0.03 * (i % 3), -0.08 + 0.04 * (i // 3), 0.04 + 0.01 * (i % 2)]))
    scene.plant.SetFreeBodyPose(scene.plant_context, scene.cylinders[-1],
                                RigidTransform([0.0, 0.085, 0.04]))
    fixed = fixed_robot_geometries(scene.plant, scene.robot)
    ignore = collision_geometries(scene.plant, [scene.cylinders[0]])
    rng = np.random.default_rng(1)
    lower = scene.plant.GetPositionLowerLimits()[:6]
    upper = scene.plant.GetPositionUpperLimits()[:6]
    distances = RobotDistances(scene.plant, scene.robot)
    compared = 0
    for _ in range(60):
        q = np.clip(scene.home_q + rng.normal(0.0, 0.7, 6), lower, upper)
        scene.plant.SetPositions(scene.plant_context, scene.robot, q)
        query = scene.plant.get_geometry_query_input_port().Eval(scene.plant_context)
        for max_distance in (0.0, 0.019, 0.05):
            def key(pairs):
                return sorted((tuple(sorted((p.id_A.get_value(), p.id_B.get_value()))),
                               round(p.distance, 9), is_self) for p, is_self in pairs)
            expected = key(robot_distance_pairs(query, robot_geometries=scene.robot_geometries,
                                                max_distance=max_distance,
                                                ignore_geometries=ignore,
                                                fixed_geometries=fixed))
            assert key(distances.pairs(query, max_distance=max_distance,
                                       ignore_geometries=ignore)) == expected
            compared += len(expected)
    assert compared > 50  # Some postures came close to something.
    # An attached object counts against the rest but not against the robot.
    held = collision_geometries(scene.plant, [scene.cylinders[1]])
    pairs = distances.pairs(query, max_distance=0.05, attached_geometries=held)
    assert any({p.id_A, p.id_B} & held for p, _ in pairs)
    assert not any({p.id_A, p.id_B} & held and {p.id_A, p.id_B} & scene.robot_geometries
                   for p, _ in pairs)


def test_an_object_resting_against_the_robots_base_does_not_block_planning(scene):
    # A cylinder that bounced out of the drop bin and came to rest against the base, as
    # on cylinders seed 1: no motion can move the base away from it.
    scene.plant.SetFreeBodyPose(scene.plant_context, scene.cylinders[0],
                                RigidTransform([0.0, 0.085, 0.04]))
    query = scene.plant.get_geometry_query_input_port().Eval(scene.plant_context)
    base = fixed_robot_geometries(scene.plant, scene.robot)
    assert base
    held_out = collision_geometries(scene.plant, [scene.cylinders[0]])
    touching = [p for p, _ in robot_distance_pairs(
        query, robot_geometries=scene.robot_geometries, max_distance=0.004)
        if {p.id_A, p.id_B} & base and {p.id_A, p.id_B} & held_out]
    assert touching  # It does touch the base (within the IK's clearance).
    pairs = RobotDistances(scene.plant, scene.robot).pairs(query, max_distance=0.004)
    assert not any({p.id_A, p.id_B} & base and {p.id_A, p.id_B} & held_out for p, _ in pairs)
    assert scene.ik.solve(scene.plant_context, p_WS=np.array([0.30, 0.0, 0.08]),
                          z_W=DOWN).success
