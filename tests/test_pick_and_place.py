"""PickAndPlaceSupervisor alone: its transitions with fixed inputs and forced updates."""

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.trajectories import PiecewisePolynomial

from perception.candidates import SuctionCandidate
from planning.camera_view import CameraView, hull_vertices
from planning.pick_and_place import (
    _VENT_LEAD_S,
    PickAndPlaceSupervisor,
    PlannerConfig,
    TaskConfig,
)
from planning.regions import BinRegion
from planning.trajectory import first_collision, max_rates, plan_joint_move, retime_path
from station.bins import bin_region
from station.build import TIP_FRAME, build_station
from station.objects import FamilyConfig
from station.scenario import load_scenario
from tests.conftest import CYLINDERS

FLOOR_Z = 0.01
START = 1.0


@dataclass
class FakeSuction:
    sealed: bool = False
    body_index: int | None = None
    distance_m: float = 0.0  # gap between the cup face and the sealed surface


@pytest.fixture(scope="module")
def rig():
    scenario = load_scenario(CYLINDERS)
    scenario.clutter.count = 2
    station = build_station(scenario)
    return scenario, station


def _make_supervisor(rig, *, task: TaskConfig | None = None, camera: CameraView | None = None,
                     config: PlannerConfig | None = None) -> PickAndPlaceSupervisor:
    scenario, station = rig
    plant = station.plant()
    handles = station.handles
    return PickAndPlaceSupervisor(
        plant, planning_context=plant.GetMyMutableContextFromRoot(station.CreateDefaultContext()),
        robot=handles.robot, tip_frame=plant.GetFrameByName(TIP_FRAME, handles.robot),
        object_bodies=handles.cylinder_bodies, tote=bin_region(scenario.bin),
        drop_bin=bin_region(scenario.drop_bin), home_q=scenario.robot.home_positions,
        start_time_s=START, config=config or scenario.planner, task=task or scenario.task,
        camera=camera)


def _fix_inputs(supervisor, context) -> None:
    supervisor.robot_state_input_port().FixValue(context, np.zeros(12))
    supervisor.suction_state_input_port().FixValue(context, FakeSuction())
    supervisor.candidates_input_port().FixValue(context, [])


def _make(rig, *, task: TaskConfig | None = None, camera: CameraView | None = None):
    supervisor = _make_supervisor(rig, task=task, camera=camera)
    context = supervisor.CreateDefaultContext()
    _fix_inputs(supervisor, context)
    return supervisor, context


def _station_camera(rig) -> CameraView:
    """The view of the scenario's overhead camera."""
    scenario, station = rig
    color_camera, _ = scenario.camera.config.MakeCameras()
    X_WC = station.GetOutputPort("camera.X_WC").Eval(station.CreateDefaultContext())
    return CameraView.from_render_camera(color_camera, X_WC)


def _poses(rig, object_positions: list[list[float]]) -> list[RigidTransform]:
    """Body poses with each cylinder standing at the given centre."""
    _, station = rig
    plant = station.plant()
    context = plant.CreateDefaultContext()
    for body, p in zip(station.handles.cylinder_bodies, object_positions, strict=True):
        plant.SetFreeBodyPose(context, body, RigidTransform(p))
    return plant.get_body_poses_output_port().Eval(context)


def _standing_scene(rig):
    """Cylinder 0 standing in the tote centre, cylinder 1 far away; and its top candidate."""
    _, station = rig
    spec = station.handles.cylinders[0]
    centre = [0.30, 0.0, FLOOR_Z + spec.length / 2]
    poses = _poses(rig, [centre, [2.0, 2.0, 0.5]])
    top = SuctionCandidate(p_W=[0.30, 0.0, FLOOR_Z + spec.length], n_W=[0, 0, 1], score=1.0)
    return poses, top


def _step_until(supervisor, context, modes: set[str], *, limit_s: float = 10.0,
                track: bool = False) -> float:
    """Runs the supervisor's update every period until it reaches one of the modes;
    with ``track`` the measured robot state follows the desired one exactly."""
    t = context.get_time()
    end = t + limit_s
    while t < end:
        t = round(t + 0.01, 6)
        context.SetTime(t)
        if track:
            supervisor.robot_state_input_port().FixValue(
                context, supervisor.desired_state_output_port().Eval(context).copy())
        supervisor.ExecuteForcedEvents(context)
        if supervisor.status(context)[0] in modes:
            return t
    raise AssertionError(f"never reached {modes}; stuck in {supervisor.status(context)}")


def _step_until_judged(supervisor, context, count: int, *, limit_s: float = 10.0) -> float:
    """Runs the supervisor's update every period until ``count`` attempts are logged."""
    t = context.get_time()
    end = t + limit_s
    while len(supervisor.attempts(context)) < count:
        assert t < end, f"only {len(supervisor.attempts(context))} attempts judged"
        t = round(t + 0.01, 6)
        context.SetTime(t)
        supervisor.ExecuteForcedEvents(context)
    return t


def _tip(rig, q: np.ndarray) -> np.ndarray:
    _, station = rig
    plant = station.plant()
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, station.handles.robot, q)
    return plant.GetFrameByName(TIP_FRAME).CalcPoseInWorld(context).translation()


def test_waits_for_the_start_then_approaches_the_candidate(rig):
    supervisor, context = _make(rig)
    poses, top = _standing_scene(rig)
    supervisor.body_poses_input_port().FixValue(context, poses)
    supervisor.candidates_input_port().FixValue(context, [top])
    context.SetTime(0.5)
    supervisor.ExecuteForcedEvents(context)
    assert supervisor.status(context)[0] == "wait"
    _step_until(supervisor, context, {"approach"})
    # At the end of the approach the tip is at the pre-grasp, straight above the point.
    t_descend = _step_until(supervisor, context, {"descend"})
    context.SetTime(t_descend)
    desired = supervisor.desired_state_output_port().Eval(context)
    standoff = supervisor._config.pregrasp_standoff_m
    np.testing.assert_allclose(_tip(rig, desired[:6]), top.p_W + [0, 0, standoff], atol=2e-3)
    assert supervisor.vacuum_command_output_port().Eval(context)[0] == 1.0


def _sealed_on_the_standing_cylinder(rig, *, top: SuctionCandidate | None = None,
                                     gap_m: float = 0.0):
    """A supervisor that approached the standing cylinder, descended, and got a seal
    with the object ``gap_m`` from the cup face."""
    _, station = rig
    supervisor, context = _make(rig)
    poses, standing_top = _standing_scene(rig)
    top = top or standing_top
    supervisor.body_poses_input_port().FixValue(context, poses)
    supervisor.candidates_input_port().FixValue(context, [top])
    context.SetTime(START)
    _step_until(supervisor, context, {"descend"})
    body = int(station.handles.cylinder_bodies[0].index())
    supervisor.suction_state_input_port().FixValue(context, FakeSuction(True, body, gap_m))
    return supervisor, context


def _released_over_the_drop_bin(rig):
    """A supervisor that sealed on the standing cylinder, lifted, carried it and let go."""
    supervisor, context = _sealed_on_the_standing_cylinder(rig)
    for mode in ("seal_wait", "lift", "carry", "release"):
        _step_until(supervisor, context, {mode})
    return supervisor, context


def test_full_pick_succeeds_when_the_object_reaches_the_drop_bin(rig):
    scenario, station = rig
    supervisor, context = _released_over_the_drop_bin(rig)
    assert supervisor.vacuum_command_output_port().Eval(context)[0] == 0.0
    # The object is now in the drop bin.
    drop = bin_region(scenario.drop_bin).point_above_centre(-0.05)
    supervisor.body_poses_input_port().FixValue(context, _poses(rig, [drop, [2, 2, 0.5]]))
    supervisor.suction_state_input_port().FixValue(context, FakeSuction())
    _step_until(supervisor, context, {"done"})  # Tote empty after the delivery.
    (attempt,) = supervisor.attempts(context)
    assert attempt["outcome"] == "success"
    assert attempt["object"] == station.handles.cylinders[0].name
    assert attempt["end_s"] > attempt["start_s"]
    assert supervisor.status(context) == ("done", "tote_empty")


def test_successive_releases_go_to_different_spots_over_the_drop_bin(rig):
    scenario, station = rig
    supervisor, context = _make(rig)
    poses, tops = _two_standing(rig)
    supervisor.body_poses_input_port().FixValue(context, poses)
    supervisor.candidates_input_port().FixValue(context, tops)
    context.SetTime(START)
    drop_bin = bin_region(scenario.drop_bin)
    bodies = [int(b.index()) for b in station.handles.cylinder_bodies]
    spec1 = station.handles.cylinders[1]
    releases = []
    for k, body in enumerate(bodies):
        _step_until(supervisor, context, {"descend"}, track=True)
        supervisor.suction_state_input_port().FixValue(context, FakeSuction(True, body))
        _step_until(supervisor, context, {"release"}, track=True)
        releases.append(_tip(rig, supervisor.desired_state_output_port().Eval(context)[:6]))
        # Delivered: object 0 in the drop bin, object 1 still standing in the tote.
        supervisor.suction_state_input_port().FixValue(context, FakeSuction())
        supervisor.body_poses_input_port().FixValue(context, _poses(rig, [
            drop_bin.point_above_centre(-0.05), [0.30, 0.08, FLOOR_Z + spec1.length / 2]]))
        supervisor.candidates_input_port().FixValue(context, tops[k + 1:])
    for k, p_W in enumerate(releases):
        np.testing.assert_allclose(p_W, _tip(rig, supervisor.drop_q(k)), atol=2e-3)
        assert drop_bin.contains(p_W)
        assert p_W[2] == pytest.approx(drop_bin.point_above_centre(
            scenario.planner.drop_height_m)[2], abs=2e-3)
    # Apart by at least half the bin's smaller inner size, so the second object does
    # not land on the first.
    assert np.linalg.norm(releases[1][:2] - releases[0][:2]) > min(drop_bin.inner_size) / 2
    # One spot: every release over the centre.
    one = _make_supervisor(rig, config=dataclasses.replace(scenario.planner, drop_spots=1))
    for k in range(3):
        np.testing.assert_allclose(_tip(rig, one.drop_q(k)),
                                   drop_bin.point_above_centre(scenario.planner.drop_height_m),
                                   atol=2e-3)


def test_the_drop_spots_lie_inside_the_bin_each_far_from_the_one_before():
    region = BinRegion(X_WB=RigidTransform(RollPitchYaw(0, 0, 0.3), [0.1, 0.4, 0.0]),
                       inner_size=(0.24, 0.20), floor_z=0.01, rim_z=0.11)
    for count in (2, 3, 4, 5, 6):
        points = region.drop_points(count, 0.15, spread=0.5)
        assert len(points) == count
        assert len({tuple(np.round(p, 6)) for p in points}) == count
        for p_W in points:
            p_B = region.X_WB.inverse() @ p_W
            assert np.all(np.abs(p_B[:2]) <= 0.5 * np.array([0.12, 0.10]) + 1e-9)
            assert p_B[2] == pytest.approx(0.26)
    # Four spots: the second release is across the bin from the first (the farthest).
    points = region.drop_points(4, 0.15, spread=0.5)
    assert np.linalg.norm(points[1] - points[0]) == pytest.approx(
        max(np.linalg.norm(q - points[0]) for q in points))
    (centre,) = region.drop_points(1, 0.15, spread=0.5)
    np.testing.assert_allclose(centre, region.point_above_centre(0.15))


def test_object_lost_on_the_way_is_dropped(rig):
    supervisor, context = _sealed_on_the_standing_cylinder(rig)
    _step_until(supervisor, context, {"lift"})
    supervisor.suction_state_input_port().FixValue(context, FakeSuction())  # Seal lost.
    _step_until(supervisor, context, {"capture", "approach"})
    _step_until_judged(supervisor, context, 1)  # Once the fallen object is at rest.
    (attempt,) = supervisor.attempts(context)
    assert attempt["outcome"] == "dropped"
    assert attempt["seal_lost_in"] == "lift"


def test_a_seal_at_the_edge_of_range_descends_until_the_object_is_seated(rig):
    scenario, station = rig
    # Sealed 4 mm away, where the pull is nearly zero: the descent goes on.
    supervisor, context = _sealed_on_the_standing_cylinder(rig, gap_m=0.004)
    context.SetTime(context.get_time() + 0.02)
    supervisor.ExecuteForcedEvents(context)
    assert supervisor.status(context)[0] == "descend"
    # Once the object is pulled onto the cup face it waits for the vacuum, then lifts.
    body = int(station.handles.cylinder_bodies[0].index())
    supervisor.suction_state_input_port().FixValue(context, FakeSuction(True, body, 0.0005))
    _step_until(supervisor, context, {"seal_wait"}, limit_s=0.02)
    _step_until(supervisor, context, {"lift"})


def test_a_seal_that_never_seats_the_object_is_no_seal(rig):
    supervisor, context = _sealed_on_the_standing_cylinder(rig, gap_m=0.004)
    _step_until(supervisor, context, {"seal_wait"})  # At the end of the descent line.
    _step_until(supervisor, context, {"retreat"})
    assert supervisor.attempts(context)[0]["outcome"] == "no_seal"


def _tip_along(station, trajectory):
    """t -> (the cup's tilt off vertical (deg), the tip position) along a joint
    trajectory of the station's robot."""
    plant = station.plant()
    plant_context = plant.CreateDefaultContext()
    tip_frame = plant.GetFrameByName(TIP_FRAME)

    def tip_at(t: float) -> tuple[float, np.ndarray]:
        plant.SetPositions(plant_context, station.handles.robot, trajectory.value(t).ravel())
        X_WT = tip_frame.CalcPoseInWorld(plant_context)
        z_W = X_WT.rotation().matrix()[:, 2]
        return float(np.degrees(np.arccos(np.clip(-z_W[2], -1.0, 1.0)))), X_WT.translation()

    return tip_at


def test_a_tilted_grip_is_turned_upright_before_the_carry(rig):
    _, station = rig
    spec = station.handles.cylinders[0]
    tilt = np.radians(30.0)
    n_W = np.array([-np.sin(tilt), 0.0, np.cos(tilt)])  # Past the vertical cone: tilted.
    top = SuctionCandidate(p_W=[0.30, 0.0, FLOOR_Z + spec.length], n_W=n_W, score=1.0)
    supervisor, context = _sealed_on_the_standing_cylinder(rig, top=top)
    _step_until(supervisor, context, {"carry"})
    carry = supervisor._plan(context).trajectory
    tip_at = _tip_along(station, carry)

    times = np.linspace(carry.start_time(), carry.end_time(), 80)
    tilt_start, p_start = tip_at(times[0])
    assert tilt_start > 20.0  # It starts tilted, as the grip was,
    upright = next(t for t in times if tip_at(t)[0] < 2.0)
    # is turned upright where it is, over the tote, before it swings to the drop bin,
    np.testing.assert_allclose(tip_at(upright)[1][:2], p_start[:2], atol=0.02)
    assert max(tip_at(t)[0] for t in times if t >= upright) < 10.0  # and stays upright.


def _sealed_on_the_cup(rig, *, config: PlannerConfig | None = None,
                       top: SuctionCandidate | None = None, scene=None):
    """A tracked supervisor that descended onto the standing object 0 (``scene``, poses
    and its top candidate; the standing cylinder by default) until the cup touched its
    top face, and sealed there."""
    _, station = rig
    supervisor = _make_supervisor(rig, config=config)
    context = supervisor.CreateDefaultContext()
    _fix_inputs(supervisor, context)
    poses, standing_top = scene or _standing_scene(rig)
    top = top or standing_top
    supervisor.body_poses_input_port().FixValue(context, poses)
    supervisor.candidates_input_port().FixValue(context, [top])
    context.SetTime(START)
    t = _step_until(supervisor, context, {"descend"}, track=True)
    while _tip(rig, supervisor.desired_state_output_port().Eval(context)[:6])[2] > top.p_W[2]:
        t = round(t + 0.01, 6)
        context.SetTime(t)
        supervisor.robot_state_input_port().FixValue(
            context, supervisor.desired_state_output_port().Eval(context).copy())
        supervisor.ExecuteForcedEvents(context)
    body = int(station.handles.cylinder_bodies[0].index())
    supervisor.suction_state_input_port().FixValue(context, FakeSuction(True, body))
    return supervisor, context, body


def test_the_lift_flows_into_the_carry_once_the_object_is_clear_of_the_tote(rig):
    scenario, station = rig
    supervisor, context, body = _sealed_on_the_cup(rig)
    lift_start = _step_until(supervisor, context, {"lift"}, track=True)
    plan = supervisor._plan(context)
    trajectory, carry_at = plan.trajectory, plan.carry_at
    assert carry_at is not None and 0.0 < carry_at < trajectory.end_time()
    assert plan.attempt["lift_into_carry"] is True
    # One move from the grasp to the drop pose, within the limits, never stopping.
    q_grasp = trajectory.value(0.0).ravel()
    np.testing.assert_allclose(trajectory.value(trajectory.end_time()).ravel(),
                               supervisor.drop_q(), atol=1e-9)
    peak_v, peak_a = max_rates(trajectory)
    assert np.all(peak_v <= supervisor._limits.velocity * (1 + 1e-6))
    assert np.all(peak_a <= supervisor._limits.acceleration * (1 + 1e-6))
    for t in trajectory.get_segment_times()[1:-1]:
        for order in (0, 1):
            np.testing.assert_allclose(trajectory.EvalDerivative(t - 1e-7, order).ravel(),
                                       trajectory.EvalDerivative(t + 1e-7, order).ravel(),
                                       atol=1e-4)
    speeds = [np.abs(trajectory.EvalDerivative(t, 1)).max()
              for t in np.linspace(0.05, trajectory.end_time() - 0.05, 60)]
    assert min(speeds) > 0.05
    # Straight up while the held object (0.11 m, hanging from the cup) is in the tote,
    # and clear of its rim when the carry starts.
    spec = station.handles.cylinders[0]
    p_grasp = _tip(rig, q_grasp)
    for t in np.linspace(0.0, carry_at, 30):
        tip = _tip(rig, trajectory.value(t).ravel())
        assert np.linalg.norm(tip[:2] - p_grasp[:2]) < 2e-3
    rim_z = bin_region(scenario.bin).point_above_centre(0.0)[2]
    assert _tip(rig, trajectory.value(carry_at).ravel())[2] - spec.length >= rim_z + 0.019
    # Clear of everything with the object on the cup, and faster than lift then carry.
    attached = supervisor._attached(context, body)
    assert attached
    assert first_collision(station.plant(), supervisor._planning_context, trajectory,
                           robot=station.handles.robot, samples=150, attached=attached,
                           window=(carry_at, trajectory.end_time())) is None
    lift = supervisor._plan_lift(context, dataclasses.replace(
        plan, trajectory=PiecewisePolynomial(q_grasp.reshape(-1, 1))), plan.t0)
    separate = (retime_path(lift, supervisor._limits, method="toppra").end_time()
                + supervisor._plan_carry(context, lift.value(1.0).ravel(),
                                         held=body).trajectory.end_time())
    assert trajectory.end_time() < separate - 0.08
    # The carry starts on the same trajectory at carry_at: the phases split there.
    t_carry = _step_until(supervisor, context, {"carry"}, track=True)
    assert t_carry == pytest.approx(lift_start + carry_at, abs=0.011)
    assert supervisor._plan(context).trajectory is trajectory
    # The vacuum goes off _VENT_LEAD_S before the arm arrives over the drop bin; an
    # object that lets go then is not a seal lost in the carry.
    t = t_carry
    while supervisor.vacuum_command_output_port().Eval(context)[0] > 0.0:
        t = _step_until(supervisor, context, {"carry", "release"}, track=True)
    assert supervisor.status(context)[0] == "carry"
    assert t == pytest.approx(lift_start + trajectory.end_time() - _VENT_LEAD_S, abs=0.011)
    supervisor.suction_state_input_port().FixValue(context, FakeSuction())
    t_release = _step_until(supervisor, context, {"release"}, track=True)
    assert t_release == pytest.approx(lift_start + trajectory.end_time(), abs=0.011)
    assert "seal_lost_in" not in supervisor._plan(context).attempt
    assert not supervisor._plan(context).lost
    phases = supervisor._plan(context).attempt["phases_s"]
    assert phases["seal"] >= supervisor._config.seal_wait_s - 1e-6
    assert phases["lift"] == pytest.approx(t_carry - lift_start, abs=1e-6)
    assert phases["carry"] == pytest.approx(t_release - t_carry, abs=1e-6)


@pytest.fixture(scope="module")
def jar_rig():
    """The cylinders station with two procedural jars (convex meshes) for its objects."""
    scenario = load_scenario(CYLINDERS)
    scenario.clutter.count = 2
    scenario.clutter.families = [FamilyConfig(family="procedural", kinds=["jar"],
                                              size_range=[0.05, 0.05])]
    return scenario, build_station(scenario)


def test_the_lift_of_a_mesh_flows_into_the_carry_as_a_primitive_does(jar_rig):
    # A mesh is bounded by its hull. Boxed as a 20 cm cube (before), a jar's lift turned
    # into the carry only near its end, if at all, and a neighbour's top read 7 cm high.
    _, station = jar_rig
    plant = station.plant()
    inspector = station.GetSubsystemByName("scene_graph").model_inspector()
    body = station.handles.object_bodies[0]
    (geometry,) = plant.GetCollisionGeometriesForBody(body)
    z = hull_vertices(inspector.GetShape(geometry))[:, 2] + inspector.GetPoseInFrame(
        geometry).translation()[2]
    context = plant.CreateDefaultContext()
    plant.SetFreeBodyPose(context, body, RigidTransform([0.30, 0.0, FLOOR_Z - z.min()]))
    plant.SetFreeBodyPose(context, station.handles.object_bodies[1],
                          RigidTransform([2.0, 2.0, 0.5]))
    top = SuctionCandidate(p_W=[0.30, 0.0, FLOOR_Z + z.max() - z.min()], n_W=[0, 0, 1],
                           score=1.0)
    scene = (plant.get_body_poses_output_port().Eval(context), top)
    supervisor, context, _ = _sealed_on_the_cup(jar_rig, scene=scene)
    _step_until(supervisor, context, {"lift"}, track=True)
    plan = supervisor._plan(context)
    assert plan.carry_at is not None and plan.attempt["lift_into_carry"] is True
    # It turns into the carry once the jar's bottom is 2 cm over the rim (a knot or so
    # later), not once a 20 cm cube about it would be.
    _step_until(supervisor, context, {"carry"}, track=True)
    tip_z = _tip(jar_rig, supervisor.desired_state_output_port().Eval(context)[:6])[2]
    rim_z = FLOOR_Z + jar_rig[0].bin.wall_height
    assert tip_z - (z.max() - z.min()) < rim_z + 0.02 + 0.02


def test_a_tilted_grip_turns_upright_on_the_way_when_the_lift_flows_into_the_carry(rig):
    _, station = rig
    spec = station.handles.cylinders[0]
    tilt = np.radians(30.0)
    n_W = np.array([-np.sin(tilt), 0.0, np.cos(tilt)])  # Past the vertical cone: tilted.
    top = SuctionCandidate(p_W=[0.30, 0.0, FLOOR_Z + spec.length], n_W=n_W, score=1.0)
    supervisor, context, body = _sealed_on_the_cup(rig, top=top)
    _step_until(supervisor, context, {"lift"}, track=True)
    plan = supervisor._plan(context)
    trajectory, carry_at = plan.trajectory, plan.carry_at
    assert carry_at is not None
    tip_at = _tip_along(station, trajectory)

    tilt_start, p_start = tip_at(0.0)
    assert tilt_start > 25.0
    for t in np.linspace(0.0, carry_at, 20):  # Straight up at the grip's angle,
        tilt_now, p_now = tip_at(t)
        assert abs(tilt_now - tilt_start) < 1.0
        assert np.linalg.norm(p_now[:2] - p_start[:2]) < 2e-3
    # then upright before it has swung 8 cm toward the drop bin, and upright on.
    for t in np.linspace(carry_at, trajectory.end_time(), 80):
        tilt_now, p_now = tip_at(t)
        if np.linalg.norm(p_now[:2] - p_start[:2]) > 0.08:
            assert tilt_now < 10.0
    peak_v, peak_a = max_rates(trajectory)
    assert np.all(peak_v <= supervisor._limits.velocity * (1 + 1e-6))
    assert np.all(peak_a <= supervisor._limits.acceleration * (1 + 1e-6))
    attached = supervisor._attached(context, body)
    assert attached and first_collision(
        station.plant(), supervisor._planning_context, trajectory, robot=station.handles.robot,
        samples=150, attached=attached, window=(carry_at, trajectory.end_time())) is None
    lift = supervisor._plan_lift(context, dataclasses.replace(
        plan, trajectory=PiecewisePolynomial(trajectory.value(0.0))), plan.t0)
    separate = (retime_path(lift, supervisor._limits, method="toppra").end_time()
                + supervisor._plan_carry(context, lift.value(1.0).ravel(),
                                         held=body).trajectory.end_time())
    assert trajectory.end_time() < separate - 0.08


@pytest.mark.parametrize("switch", ["smooth_moves", "lift_into_carry"])
def test_with_either_switch_off_the_lift_stops_before_the_carry(rig, switch):
    scenario, _ = rig
    config = dataclasses.replace(scenario.planner, **{switch: False})
    supervisor, context, _ = _sealed_on_the_cup(rig, config=config)
    lift_start = _step_until(supervisor, context, {"lift"}, track=True)
    plan = supervisor._plan(context)
    assert plan.carry_at is None and "lift_into_carry" not in plan.attempt
    lift_end = lift_start + plan.trajectory.end_time()
    np.testing.assert_allclose(plan.trajectory.EvalDerivative(
        plan.trajectory.end_time(), 1).ravel(), 0.0, atol=1e-9)
    assert _step_until(supervisor, context, {"carry"}, track=True) >= lift_end - 1e-9


def test_no_seal_retreats_and_suppresses_the_point(rig):
    supervisor, context = _make(rig)
    poses, top = _standing_scene(rig)
    supervisor.body_poses_input_port().FixValue(context, poses)
    supervisor.candidates_input_port().FixValue(context, [top])
    context.SetTime(START)
    _step_until(supervisor, context, {"retreat"})
    assert supervisor.attempts(context)[0]["outcome"] == "no_seal"
    assert supervisor.vacuum_command_output_port().Eval(context)[0] == 0.0
    _step_until(supervisor, context, {"capture"})
    _step_until(supervisor, context, {"capture", "approach"}, limit_s=0.05)
    # The same point again is suppressed: nothing left to try.
    assert supervisor.attempts(context)[-1]["outcome"] == "no_candidate"


def _leaning_descent(rig, *, config: PlannerConfig | None = None):
    """A supervisor descending, leaning, onto a face tilted 40 degrees near the +y wall
    (out of reach along its normal); and the face's normal."""
    _, station = rig
    supervisor = _make_supervisor(rig, config=config)
    context = supervisor.CreateDefaultContext()
    _fix_inputs(supervisor, context)
    spec = station.handles.cylinders[0]
    p_top = [0.24, 0.12, FLOOR_Z + spec.length]
    poses = _poses(rig, [[0.24, 0.12, FLOOR_Z + spec.length / 2], [2.0, 2.0, 0.5]])
    n_W = np.array([np.sin(np.radians(40.0)), 0.0, np.cos(np.radians(40.0))])
    supervisor.body_poses_input_port().FixValue(context, poses)
    supervisor.candidates_input_port().FixValue(
        context, [SuctionCandidate(p_W=p_top, n_W=n_W, score=1.0)])
    context.SetTime(START)
    _step_until(supervisor, context, {"descend"})
    return supervisor, context, n_W


def test_a_tilted_face_out_of_reach_along_its_normal_is_approached_leaning(rig):
    _, station = rig
    supervisor, context, n_W = _leaning_descent(rig)
    q = supervisor.desired_state_output_port().Eval(context)[:6]
    plant = station.plant()
    plant_context = plant.CreateDefaultContext()
    plant.SetPositions(plant_context, station.handles.robot, q)
    z_W = plant.GetFrameByName(TIP_FRAME).CalcPoseInWorld(plant_context).rotation().matrix()[:, 2]
    off_normal = np.degrees(np.arccos(-z_W @ n_W))
    lean = supervisor._config.fallback_lean_deg
    assert off_normal == pytest.approx(lean, abs=1.5)  # Leaning, within the seal angle.


def test_a_leaning_attempt_records_how_far_the_cup_is_off_the_normal(rig):
    supervisor, context, _ = _leaning_descent(rig)
    attempt = supervisor._plan(context).attempt
    lean = supervisor._config.fallback_lean_deg
    assert attempt["cup_off_normal_deg"] == pytest.approx(lean, abs=1.5)
    assert attempt["cup_tilt_deg"] == pytest.approx(40.0 - lean, abs=1.5)


def test_a_seal_met_leaning_stops_the_descent_and_eases_back_along_it(rig):
    _, station = rig
    supervisor, context, _ = _leaning_descent(rig)
    config = supervisor._config
    descend = supervisor._plan(context).trajectory
    context.SetTime(context.get_time() + 0.6 * descend.end_time())  # Most of the way down.
    supervisor.ExecuteForcedEvents(context)
    body = int(station.handles.cylinder_bodies[0].index())
    # Sealed 2.5 mm off the face, the lip pressed on one side.
    supervisor.suction_state_input_port().FixValue(context, FakeSuction(True, body, 0.0025))
    _step_until(supervisor, context, {"seal_wait"}, limit_s=0.02)
    ease = supervisor._plan(context).trajectory
    tip_at = _tip_along(station, ease)
    _, p_start = tip_at(ease.start_time())
    _, p_end = tip_at(ease.end_time())
    z_W = supervisor._tip_pose(ease.value(ease.start_time()).ravel()).rotation().matrix()[:, 2]
    back = p_start - p_end
    assert float(back @ z_W) == pytest.approx(config.askew_ease_off_m, abs=3e-4)  # Back
    assert np.linalg.norm(back - (back @ z_W) * z_W) < 3e-4  # along the cup's axis,
    assert ease.end_time() < config.seal_wait_s + config.no_seal_wait_s  # in the wait.
    # The pull draws the face in until the lip holds it 1.5 mm off: it lifts.
    assert config.seated_gap_m < 0.0015 < config.askew_seated_gap_m
    supervisor.suction_state_input_port().FixValue(context, FakeSuction(True, body, 0.0015))
    _step_until(supervisor, context, {"lift"})


def _leaning_seal(rig, **planner):
    """A leaning descent (planner keys overridden) sealed 2.5 mm off the face."""
    _, station = rig
    config = dataclasses.replace(load_scenario(CYLINDERS).planner, **planner)
    supervisor, context, _ = _leaning_descent(rig, config=config)
    body = int(station.handles.cylinder_bodies[0].index())
    supervisor.suction_state_input_port().FixValue(context, FakeSuction(True, body, 0.0025))
    return supervisor, context


def test_with_no_ease_off_a_leaning_seal_holds_still(rig):
    supervisor, context = _leaning_seal(rig, askew_ease_off_m=0.0)
    _step_until(supervisor, context, {"seal_wait"}, limit_s=0.02)
    hold = supervisor._plan(context).trajectory
    np.testing.assert_array_equal(hold.value(0.0), hold.value(1.0))


def test_with_press_on_within_past_the_lean_a_leaning_seal_presses_on(rig):
    supervisor, context = _leaning_seal(rig, press_on_within_deg=30.0)
    context.SetTime(context.get_time() + 0.02)
    supervisor.ExecuteForcedEvents(context)
    assert supervisor.status(context)[0] == "descend"  # On down the line, as before.


def _lift_at_the_edge_of_reach(rig, p_grasp: np.ndarray):
    """(the tip at the end of the lift planned from a cup-down grasp at p_grasp, the
    grasp's joint positions); asserts that the full lift is out of reach there."""
    scenario, _ = rig
    supervisor, context = _make(rig)
    supervisor.body_poses_input_port().FixValue(context, _poses(rig, [[2, 2, 0.5],
                                                                      [2.2, 2, 0.5]]))
    ik, planning = supervisor._ik, supervisor._planning_context
    grasp = ik.solve(planning, p_WS=p_grasp, z_W=[0, 0, -1], q_seed=scenario.robot.home_positions)
    assert grasp.success
    assert not _reaches(rig, supervisor, [*p_grasp[:2], _full_lift_top(rig)], grasp.q)
    plan = dataclasses.replace(supervisor._plan(context),
                               trajectory=PiecewisePolynomial(grasp.q.reshape(-1, 1)), t0=0.0)
    lift = supervisor._plan_lift(context, plan, 0.0)
    assert lift is not None
    p_end = _tip(rig, lift.value(lift.end_time()).ravel())
    np.testing.assert_allclose(p_end[:2], p_grasp[:2], atol=2e-3)  # Straight up.
    return p_end, grasp.q, supervisor


def _full_lift_top(rig) -> float:
    scenario, _ = rig
    return bin_region(scenario.bin).point_above_centre(0.0)[2] + scenario.planner.carry_clearance_m


def _reaches(rig, supervisor, p_W, q_seed) -> bool:
    return supervisor._ik.solve(supervisor._planning_context, p_WS=p_W, z_W=[0, 0, -1],
                                q_seed=q_seed).success


def test_a_tall_object_grasped_at_the_edge_of_reach_lifts_as_high_as_the_arm_reaches(rig):
    scenario, _ = rig
    # The top of a standing object 15 cm tall at the far side of the tote.
    p_grasp = np.array([0.40, 0.0, 0.16])
    p_end, q_grasp, supervisor = _lift_at_the_edge_of_reach(rig, p_grasp)
    assert 0.02 < p_end[2] - p_grasp[2] < scenario.planner.lift_height_m
    # As high as the arm reaches with the cup down (to the search's centimetre): the
    # carry starts as far above the rim as it can.
    highest = p_grasp[2]
    for z in np.arange(p_grasp[2], _full_lift_top(rig), 0.002):
        if not _reaches(rig, supervisor, [*p_grasp[:2], z], q_grasp):
            break
        highest = z
    assert p_end[2] > highest - 0.012


def test_where_the_full_lift_is_out_of_reach_the_lift_is_longer_than_the_lift_height(rig):
    scenario, _ = rig
    # A box top 7 cm above the floor at the tote's far corner: the full lift (to
    # carry_clearance_m over the rim) is out of reach, one of lift_height_m + 4 cm is not.
    p_grasp = np.array([0.38, 0.11, 0.07])
    lift_height = scenario.planner.lift_height_m
    p_end, q_grasp, supervisor = _lift_at_the_edge_of_reach(rig, p_grasp)
    assert _reaches(rig, supervisor, p_grasp + [0, 0, lift_height + 0.04], q_grasp)
    assert p_end[2] - p_grasp[2] > lift_height + 0.03


def test_unreachable_candidate_is_reported(rig):
    supervisor, context = _make(rig)
    poses, _ = _standing_scene(rig)
    supervisor.body_poses_input_port().FixValue(context, poses)
    inside_floor = SuctionCandidate(p_W=[0.25, 0.1, FLOOR_Z - 0.008], n_W=[0, 0, 1], score=1)
    supervisor.candidates_input_port().FixValue(context, [inside_floor])
    context.SetTime(START)
    supervisor.ExecuteForcedEvents(context)  # wait -> capture
    supervisor.ExecuteForcedEvents(context)
    (attempt,) = supervisor.attempts(context)
    assert attempt["outcome"] == "unreachable"
    # Why each candidate was refused, per approach axis, is in the attempt's record: the
    # pre-grasp is reachable, but the line down to a point inside the floor is not.
    (refused,) = attempt["refused"]
    assert refused["p_W"] == [0.25, 0.1, round(FLOOR_Z - 0.008, 4)] and refused["score"] == 1
    assert refused["why"] == ["descend"]


def test_a_face_steeper_than_the_planner_takes_is_refused_as_too_steep(rig):
    supervisor = _make_supervisor(rig, config=PlannerConfig(approach="auto"))
    context = supervisor.CreateDefaultContext()
    _fix_inputs(supervisor, context)
    poses, _ = _standing_scene(rig)
    supervisor.body_poses_input_port().FixValue(context, poses)
    wall = SuctionCandidate(p_W=[0.25, 0.1, FLOOR_Z + 0.03], n_W=[0.94, 0.0, 0.342], score=1)
    supervisor.candidates_input_port().FixValue(context, [wall])  # 70 degrees off up
    context.SetTime(START)
    supervisor.ExecuteForcedEvents(context)
    supervisor.ExecuteForcedEvents(context)
    (attempt,) = supervisor.attempts(context)
    assert attempt["outcome"] == "unreachable"
    assert [r["why"] for r in attempt["refused"]] == [["too_steep"]]


def test_stops_when_nothing_is_pickable(rig):
    supervisor, context = _make(rig, task=TaskConfig(max_consecutive_failures=3))
    poses, _ = _standing_scene(rig)
    supervisor.body_poses_input_port().FixValue(context, poses)
    context.SetTime(START)
    t = _step_until(supervisor, context, {"done"})
    assert supervisor.status(context) == ("done", "nothing_pickable")
    outcomes = [a["outcome"] for a in supervisor.attempts(context)]
    assert outcomes == ["no_candidate"] * 3
    # It waited between captures instead of spinning.
    assert t - START >= 2 * supervisor._config.recapture_wait_s


def test_stops_at_max_attempts(rig):
    supervisor, context = _make(rig, task=TaskConfig(max_attempts=2,
                                                     max_consecutive_failures=10))
    poses, _ = _standing_scene(rig)
    supervisor.body_poses_input_port().FixValue(context, poses)
    context.SetTime(START)
    _step_until(supervisor, context, {"done"})
    assert supervisor.status(context) == ("done", "max_attempts")
    assert len(supervisor.attempts(context)) == 2


def _two_standing(rig):
    """Cylinders 0 and 1 standing in the tote; their top candidates, 0 the better."""
    _, station = rig
    spec0, spec1 = station.handles.cylinders
    poses = _poses(rig, [[0.30, 0.0, FLOOR_Z + spec0.length / 2],
                         [0.30, 0.08, FLOOR_Z + spec1.length / 2]])
    tops = [SuctionCandidate(p_W=[0.30, 0.0, FLOOR_Z + spec0.length], n_W=[0, 0, 1], score=1.0),
            SuctionCandidate(p_W=[0.30, 0.08, FLOOR_Z + spec1.length], n_W=[0, 0, 1],
                             score=0.9)]
    return poses, tops


def _carry_object_0(rig, camera: CameraView):
    """A supervisor with the camera, sealed on cylinder 0 and just starting the carry,
    with cylinder 0 gone from the camera's view and cylinder 1 still in the tote."""
    _, station = rig
    supervisor, context = _make(rig, camera=camera)
    poses, tops = _two_standing(rig)
    supervisor.body_poses_input_port().FixValue(context, poses)
    supervisor.candidates_input_port().FixValue(context, tops)
    context.SetTime(START)
    _step_until(supervisor, context, {"descend"}, track=True)
    body = int(station.handles.cylinder_bodies[0].index())
    supervisor.suction_state_input_port().FixValue(context, FakeSuction(True, body))
    _step_until(supervisor, context, {"carry"}, track=True)
    spec1 = station.handles.cylinders[1]
    supervisor.body_poses_input_port().FixValue(
        context, _poses(rig, [[2.0, 2.0, 0.5], [0.30, 0.08, FLOOR_Z + spec1.length / 2]]))
    supervisor.candidates_input_port().FixValue(context, tops[1:])
    return supervisor, context


def _moving_points_in_view(rig, view: CameraView, q: np.ndarray) -> bool:
    """Whether the tip or the origin of any link that moves is in the camera's view."""
    _, station = rig
    plant = station.plant()
    plant_context = plant.CreateDefaultContext()
    plant.SetPositions(plant_context, station.handles.robot, q)
    fixed = {int(b.index()) for b in plant.GetBodiesWeldedTo(plant.world_body())}
    points = [plant.GetFrameByName(TIP_FRAME).CalcPoseInWorld(plant_context).translation()]
    points += [plant.EvalBodyPoseInWorld(plant_context, plant.get_body(i)).translation()
               for i in plant.GetBodyIndices(station.handles.robot) if int(i) not in fixed]
    return bool(view.points_in_view(np.array(points)).any())


def test_the_next_pick_is_captured_in_the_carry_once_the_arm_is_out_of_view(rig):
    scenario, _ = rig
    view = _station_camera(rig)
    supervisor, context = _carry_object_0(rig, view)
    carry = supervisor._plan(context)
    assert _moving_points_in_view(rig, view, carry.trajectory.value(0.0).ravel())
    # Step through the carry: no capture while the arm is in view.
    t = context.get_time()
    captured_at = None
    while supervisor.status(context)[0] == "carry":
        q = supervisor.desired_state_output_port().Eval(context)[:6].copy()
        in_view = _moving_points_in_view(rig, view, q)
        t = _step_until(supervisor, context, {"carry", "release"}, track=True)
        if captured_at is None and supervisor._plan(context).prepared is not None:
            captured_at = t
            assert not in_view
    assert captured_at is not None
    carry_end = carry.t0 + carry.trajectory.end_time()
    assert captured_at < carry_end - 0.2  # Hidden behind the carry.
    # The release lets go, then goes straight on to the prepared pick of cylinder 1.
    drop = bin_region(scenario.drop_bin).point_above_centre(-0.05)
    released = context.get_time()
    supervisor.body_poses_input_port().FixValue(
        context, _poses(rig, [drop, [0.30, 0.08, FLOOR_Z + 0.05]]))
    supervisor.suction_state_input_port().FixValue(context, FakeSuction())
    left = _step_until(supervisor, context, {"approach"}, limit_s=0.5, track=True)
    assert left - released == pytest.approx(supervisor._config.let_go_s, abs=0.015)
    assert supervisor.attempts(context) == []  # Not judged yet,
    _step_until(supervisor, context, {"descend"}, track=True)
    (first,) = supervisor.attempts(context)  # but judged at the usual time.
    assert first["outcome"] == "success"
    assert first["end_s"] == pytest.approx(left)
    config = supervisor._config  # At rest (the fixed pose) from the first look.
    assert first["judged_s"] == pytest.approx(released + config.release_wait_s
                                              + config.rest_hold_s, abs=0.015)
    second = supervisor._plan(context).attempt
    assert second["start_s"] == pytest.approx(left)
    assert second["capture_s"] == pytest.approx(captured_at)
    assert second["target_p_W"][1] == pytest.approx(0.08)


def test_no_capture_in_the_carry_while_the_camera_sees_the_arm(rig):
    # A wide camera high over both bins: the arm never leaves its view.
    K = np.array([[250.0, 0.0, 320.0], [0.0, 250.0, 240.0], [0.0, 0.0, 1.0]])
    X_WC = RigidTransform(RollPitchYaw(np.pi, 0.0, 0.0), [0.15, 0.17, 2.0])
    wide = CameraView(K=K, X_WC=X_WC, width=640, height=480)
    supervisor, context = _carry_object_0(rig, wide)
    _step_until(supervisor, context, {"release"}, track=True)
    assert supervisor._plan(context).prepared is None
    assert len(supervisor.detection_times_s(context)) == 1  # Only the first capture.
    supervisor.suction_state_input_port().FixValue(context, FakeSuction())
    released = context.get_time()
    t = _step_until(supervisor, context, {"approach"}, track=True)
    # It waited the whole release, then captured at the drop pose as before.
    assert t - released >= supervisor._config.release_wait_s - 1e-6
    assert len(supervisor.detection_times_s(context)) == 2
    assert "capture_s" not in supervisor._plan(context).attempt


def test_records_live_in_the_context_and_a_rerun_gives_the_same(rig):
    builder = DiagramBuilder()
    supervisor = builder.AddSystem(_make_supervisor(rig))
    diagram = builder.Build()
    poses, top = _standing_scene(rig)
    counts = []
    for accessor in ("root", "own"):
        root = diagram.CreateDefaultContext()
        context = supervisor.GetMyMutableContextFromRoot(root)
        _fix_inputs(supervisor, context)
        supervisor.body_poses_input_port().FixValue(context, poses)
        supervisor.candidates_input_port().FixValue(context, [top])
        Simulator(diagram, root).AdvanceTo(START + 0.3)
        given = root if accessor == "root" else context
        planning = supervisor.planning_times_s(given)
        detection = supervisor.detection_times_s(given)
        assert all(isinstance(x, float) and x > 0 for x in planning + detection)
        counts.append((len(planning), len(detection), supervisor.planner_fallbacks(given)))
    assert counts[0] == counts[1]  # Not doubled by the second run.
    assert counts[0][0] >= 1 and counts[0][1] == 1


def test_an_object_lost_in_the_carry_does_not_hold_up_the_capture(rig):
    _, station = rig
    supervisor, context = _carry_object_0(rig, _station_camera(rig))
    # The seal is lost and cylinder 0 falls back into the tote, in the camera's view.
    spec0, spec1 = station.handles.cylinders
    supervisor.suction_state_input_port().FixValue(context, FakeSuction())
    supervisor.body_poses_input_port().FixValue(
        context, _poses(rig, [[0.26, -0.08, FLOOR_Z + spec0.length / 2],
                              [0.30, 0.08, FLOOR_Z + spec1.length / 2]]))
    _step_until(supervisor, context, {"release"}, track=True)
    plan = supervisor._plan(context)
    assert plan.lost
    assert plan.prepared is not None
    assert plan.prepared["body"] == int(station.handles.cylinder_bodies[1].index())


def _hanging_from_the_cup(rig, supervisor, context, *, tip_z: float):
    """The arm over the tote centre with its tip at tip_z, and cylinder 0 (0.11 m long)
    hanging from the cup, top face on the cup face; returns (q, held body index)."""
    _, station = rig
    plant, handles = station.plant(), station.handles
    q = supervisor._ik.solve(supervisor._planning_context, p_WS=np.array([0.30, 0.0, tip_z]),
                             z_W=np.array([0.0, 0.0, -1.0]), check_collisions=False).q
    X_WT = supervisor._tip_pose(q)
    plant_context = plant.CreateDefaultContext()
    spec = handles.cylinders[0]
    plant.SetFreeBodyPose(plant_context, handles.cylinder_bodies[0],
                          X_WT @ RigidTransform([0.0, 0.0, spec.length / 2 + 0.001]))
    plant.SetFreeBodyPose(plant_context, handles.cylinder_bodies[1], RigidTransform([2, 2, 0.5]))
    supervisor.body_poses_input_port().FixValue(
        context, plant.get_body_poses_output_port().Eval(plant_context))
    supervisor.robot_state_input_port().FixValue(context, np.concatenate([q, np.zeros(6)]))
    return q, int(handles.cylinder_bodies[0].index())


def test_the_carry_keeps_the_held_object_clear_of_the_walls(rig):
    _, station = rig
    supervisor, context = _make(rig)
    # A short lift: the tip 5 cm above the rim, the object hanging 6 cm below it.
    q, held = _hanging_from_the_cup(rig, supervisor, context, tip_z=0.16)
    supervisor._sync_planning_context(context, supervisor.body_poses_input_port().Eval(context))
    attached = supervisor._attached(context, held)
    assert len(attached) == 1
    plant, robot = station.plant(), station.handles.robot

    def collides(trajectory) -> bool:
        return first_collision(plant, supervisor._planning_context, trajectory, robot=robot,
                               samples=200, attached=attached) is not None

    direct = plan_joint_move(q, supervisor.drop_q(), limits=supervisor._limits)
    assert collides(direct)  # The object would clip the tote wall.
    assert not first_collision(plant, supervisor._planning_context, direct, robot=robot,
                               samples=200)  # The arm alone would not.
    carry = supervisor._plan_carry(context, q, held=held)
    assert carry.method != "fallback"
    assert not collides(carry.trajectory)
    np.testing.assert_allclose(carry.trajectory.value(carry.trajectory.end_time()).ravel(),
                               supervisor.drop_q(), atol=1e-9)
    # Nothing on the cup: the direct move.
    assert supervisor._plan_carry(context, q, held=None).method == "direct"


def test_the_kto_planner_plans_the_moves_or_falls_back_and_counts_it(rig):
    scenario, _ = rig
    # A generous budget: a loaded machine must not turn the KTO moves into fallbacks.
    planner = dataclasses.replace(scenario.planner, move_planner="kto", kto_time_budget_s=5.0)
    supervisor = _make_supervisor(rig, config=planner)
    context = supervisor.CreateDefaultContext()
    _fix_inputs(supervisor, context)
    q, held = _hanging_from_the_cup(rig, supervisor, context, tip_z=0.16)
    supervisor._sync_planning_context(context, supervisor.body_poses_input_port().Eval(context))
    carry = supervisor._plan_carry(context, q, held=held)
    assert carry.method == "kto"
    peak_v, peak_a = max_rates(carry.trajectory)
    assert np.all(peak_v <= supervisor._limits.velocity * (1 + 1e-6))
    assert np.all(peak_a <= supervisor._limits.acceleration * (1 + 1e-6))
    free = supervisor._move(supervisor.drop_q(), q, via=None, ignore=())
    assert free is not None and free.method == "kto"
    # A budget no solve meets: every move is the Toppra one, counted as a fallback.
    tight = dataclasses.replace(planner, kto_time_budget_s=1e-9)
    supervisor = _make_supervisor(rig, config=tight)
    assert supervisor._move(supervisor.drop_q(), q, via=None, ignore=()).method == "fallback"
    with pytest.raises(ValueError, match="move_planner"):
        _make_supervisor(rig, config=dataclasses.replace(planner, move_planner="gcs"))


def test_a_delivery_is_judged_at_rest_and_one_that_bounces_out_fails(rig):
    scenario, _ = rig
    supervisor, context = _released_over_the_drop_bin(rig)
    released = context.get_time()
    supervisor.suction_state_input_port().FixValue(context, FakeSuction())
    drop = bin_region(scenario.drop_bin).point_above_centre(-0.05)
    outside = drop + [0.0, 0.30, -0.05]  # Beside the drop bin, on the table.
    # Bouncing in the drop bin for 0.8 s (well past release_wait_s), then out of it at rest.
    t = released
    while t < released + 2.0 and not supervisor.attempts(context):
        t = round(t + 0.01, 6)
        bouncing = t < released + 0.8
        p = drop + [0.0, 0.0, 0.03 * abs(np.sin(20 * t))] if bouncing else outside
        supervisor.body_poses_input_port().FixValue(context, _poses(rig, [p, [2, 2, 0.5]]))
        context.SetTime(t)
        supervisor.ExecuteForcedEvents(context)
    (attempt,) = supervisor.attempts(context)
    assert attempt["outcome"] == "missed_drop_bin"
    assert attempt["judged_s"] >= released + 0.8 + supervisor._config.rest_hold_s - 1e-6
    assert supervisor.status(context)[0] == "done"


def test_an_attempt_records_the_time_of_each_phase(rig):
    scenario, _ = rig
    supervisor, context = _released_over_the_drop_bin(rig)
    drop = bin_region(scenario.drop_bin).point_above_centre(-0.05)
    supervisor.body_poses_input_port().FixValue(context, _poses(rig, [drop, [2, 2, 0.5]]))
    supervisor.suction_state_input_port().FixValue(context, FakeSuction())
    _step_until(supervisor, context, {"done"})
    (attempt,) = supervisor.attempts(context)
    phases = attempt["phases_s"]
    assert set(phases) == {"approach", "descend", "seal", "lift", "carry", "release"}
    assert all(v > 0 for v in phases.values())
    assert sum(phases.values()) == pytest.approx(attempt["end_s"] - attempt["start_s"],
                                                 abs=1e-3)
    assert phases["release"] == pytest.approx(supervisor._config.release_wait_s, abs=0.015)
    assert attempt["plan_wall_s"] > 0 and attempt["detect_wall_s"] >= 0  # A fixed input.
    assert attempt["captured_during_carry"] is False


def test_a_delivery_judged_late_is_logged_in_order_and_counted_so(rig):
    scenario, station = rig
    supervisor, context = _released_over_the_drop_bin(rig)
    released = context.get_time()
    spec1 = station.handles.cylinders[1]
    drop = bin_region(scenario.drop_bin).point_above_centre(-0.05)
    supervisor.suction_state_input_port().FixValue(context, FakeSuction())
    supervisor.candidates_input_port().FixValue(context, [])  # The next capture: nothing.
    # The delivered object bounces in the drop bin for 1 s; cylinder 1 stays in the tote.
    t = released
    while not any(a["outcome"] == "success" for a in supervisor.attempts(context)):
        assert t < released + 5.0
        t = round(t + 0.01, 6)
        bounce = 0.02 * abs(np.sin(30 * t)) if t < released + 1.0 else 0.0
        supervisor.body_poses_input_port().FixValue(context, _poses(
            rig, [drop + [0.0, 0.0, bounce], [0.30, 0.08, FLOOR_Z + spec1.length / 2]]))
        context.SetTime(t)
        supervisor.ExecuteForcedEvents(context)
    # The empty captures were logged first, then the delivery before them, judged at
    # rest: the log is in the order the attempts ended, and the run of failures goes on.
    first, *empty = supervisor.attempts(context)
    assert first["outcome"] == "success" and first["judged_s"] >= released + 1.0
    assert empty and all(a["outcome"] == "no_candidate" for a in empty)
    assert first["end_s"] <= empty[0]["end_s"] and empty[-1]["end_s"] < first["judged_s"]
    assert supervisor._plan(context).consecutive_failures == len(empty)


def _hanging_with_cylinder_1_at(rig, *, tip_z: float, X_W1):
    """:func:`_hanging_from_the_cup`, with cylinder 1 at X_W1 (a function of the held
    cylinder's pose); returns (supervisor, context, q, held, the held object attached)."""
    supervisor, context = _make(rig)
    q, held = _hanging_from_the_cup(rig, supervisor, context, tip_z=tip_z)
    poses = list(supervisor.body_poses_input_port().Eval(context))
    poses[int(rig[1].handles.cylinder_bodies[1].index())] = X_W1(poses[held])
    supervisor.body_poses_input_port().FixValue(context, poses)
    supervisor._sync_planning_context(context, poses)
    return supervisor, context, q, held, supervisor._attached(context, held)


def test_a_carry_blocked_low_and_higher_goes_over_the_top(rig):
    _, station = rig
    plant, robot = station.plant(), station.handles.robot
    # Cylinder 1 sticking up out of the tote on the way to the drop bin (+y), lying
    # across the path as high as the object on the cup would pass even 8 cm higher.
    supervisor, context, q, held, attached = _hanging_with_cylinder_1_at(
        rig, tip_z=0.16,
        X_W1=lambda _: RigidTransform(RollPitchYaw(0.0, np.pi / 2, 0.0), [0.30, 0.09, 0.15]))

    def collides(trajectory) -> bool:
        return first_collision(plant, supervisor._planning_context, trajectory, robot=robot,
                               samples=300, attached=attached) is not None

    assert collides(plan_joint_move(q, supervisor.drop_q(), limits=supervisor._limits))
    carry = supervisor._plan_carry(context, q, held=held)
    assert carry.method == "over"
    assert not collides(carry.trajectory)
    np.testing.assert_allclose(carry.trajectory.value(carry.trajectory.end_time()).ravel(),
                               supervisor.drop_q(), atol=1e-9)


def test_a_neighbour_touching_the_held_object_at_the_start_does_not_block_the_carry(rig):
    _, station = rig
    plant, robot, handles = station.plant(), station.handles.robot, station.handles
    spec0, spec1 = handles.cylinders[0], handles.cylinders[1]
    # Cylinder 1 leaning on the held one (overlapping it by 2 mm), on the side away from
    # the drop bin.
    supervisor, context, q, held, attached = _hanging_with_cylinder_1_at(
        rig, tip_z=0.26, X_W1=lambda X_W0: RigidTransform(
            X_W0.translation() + [0.0, -(spec0.radius + spec1.radius - 0.002), 0.0]))
    direct = plan_joint_move(q, supervisor.drop_q(), limits=supervisor._limits)
    assert first_collision(plant, supervisor._planning_context, direct, robot=robot,
                           samples=100, attached=attached) == 0.0
    assert first_collision(plant, supervisor._planning_context, direct, robot=robot,
                           samples=100, attached=attached, allow_start_contacts=True) is None
    assert supervisor._plan_carry(context, q, held=held).method in ("direct", "toppra")


def test_the_next_carry_goes_to_the_spot_over_the_lowest_pile(rig):
    scenario, station = rig
    supervisor, context = _make(rig)
    spec0 = station.handles.cylinders[0]
    plan = supervisor._plan(context)
    supervisor.body_poses_input_port().FixValue(context, _poses(rig, [[2, 2, 0.5], [2, 2, 1.0]]))
    assert supervisor._next_drop_spot(context, plan, held=None) == 0  # Empty: in turn.
    assert supervisor._next_drop_spot(
        context, dataclasses.replace(plan, carries=5), held=None) == 5 % 4
    # Cylinder 0 standing in the drop bin under spot 0: the next spot in turn instead.
    floor = bin_region(scenario.drop_bin).floor_z
    under_0 = supervisor._drop_points[0]
    supervisor.body_poses_input_port().FixValue(context, _poses(rig, [
        [under_0[0], under_0[1], floor + spec0.length / 2], [2, 2, 1.0]]))
    assert supervisor._next_drop_spot(context, plan, held=None) == 1
    # Unless it is the object on its way there.
    held = int(station.handles.cylinder_bodies[0].index())
    assert supervisor._next_drop_spot(context, plan, held=held) == 0


def test_the_arm_leaves_a_pile_that_grew_into_the_cup_upward(rig):
    # After a release the last delivery stands under drop spot 0 with its top 15 mm
    # inside the cup: every move from there starts in contact. The next pick rises
    # out of it first, where it used to be refused as unreachable.
    _, station = rig
    supervisor, context = _make(rig)
    plant, robot = station.plant(), station.handles.robot
    q_drop = supervisor.drop_q(0)
    tip = _tip(rig, q_drop)
    spec0 = station.handles.cylinders[0]
    poses, top = _standing_scene(rig)
    tote_centre = poses[int(station.handles.cylinder_bodies[0].index())].translation()
    supervisor.body_poses_input_port().FixValue(context, _poses(rig, [
        [tip[0], tip[1], tip[2] + 0.015 - spec0.length / 2], list(tote_centre)]))
    supervisor._sync_planning_context(context, supervisor.body_poses_input_port().Eval(context))
    up = supervisor._raised_out_of_contact(q_drop)
    assert up is not None
    raised = _tip(rig, up)  # Up, and (at the edge of the reach) back toward the base.
    assert raised[2] >= tip[2] + 0.025
    base = supervisor._ik.base_position_W
    assert np.linalg.norm(raised[:2] - base[:2]) <= np.linalg.norm(tip[:2] - base[:2]) + 1e-3
    top = SuctionCandidate(p_W=tote_centre + [0, 0, spec0.length / 2], n_W=[0, 0, 1],
                           score=1.0)
    picked = supervisor._plan_pick(top, q_drop)
    assert picked is not None
    approach = picked[0].trajectory
    heights = [_tip(rig, approach.value(t).ravel())[2]
               for t in np.linspace(0, approach.end_time() * 0.1, 5)]
    assert heights[-1] > heights[0]  # It rises first.
    assert first_collision(plant, supervisor._planning_context, approach, robot=robot,
                           samples=100, leave_start_contacts=True) is None
    # Clear of the pile, no raise is asked for.
    supervisor.body_poses_input_port().FixValue(context, _poses(rig, [
        [2.0, 2.0, 0.5], list(tote_centre)]))
    supervisor._sync_planning_context(context, supervisor.body_poses_input_port().Eval(context))
    assert supervisor._raised_out_of_contact(q_drop) is None


def _no_seal_at(supervisor, context, candidate) -> str:
    """Offers one candidate until the supervisor has logged another attempt; its outcome."""
    before = len(supervisor.attempts(context))
    supervisor.candidates_input_port().FixValue(context, [candidate])
    t = context.get_time()
    while len(supervisor.attempts(context)) == before and t < START + 60.0:
        t = round(t + 0.01, 6)
        context.SetTime(t)
        supervisor.ExecuteForcedEvents(context)
    return supervisor.attempts(context)[-1]["outcome"]


@pytest.mark.parametrize("limit, third", [(2, "no_candidate"), (0, "no_seal")])
def test_an_object_that_failed_to_seal_twice_is_passed_over_until_it_moves(rig, limit, third):
    scenario, station = rig
    config = dataclasses.replace(scenario.planner, max_no_seals_per_object=limit,
                                 suppress_radius_m=0.005)
    supervisor = _make_supervisor(rig, config=config)
    context = supervisor.CreateDefaultContext()
    _fix_inputs(supervisor, context)
    poses, top = _standing_scene(rig)
    supervisor.body_poses_input_port().FixValue(context, poses)
    context.SetTime(START)
    spec = station.handles.cylinders[0]
    # Never sealing, each time at a new point on the top face (past the suppress radius).
    points = [top.p_W + [dx, 0.0, 0.0] for dx in (-0.5 * spec.radius, 0.0, 0.5 * spec.radius)]
    outcomes = [_no_seal_at(supervisor, context, SuctionCandidate(p_W=p, n_W=[0, 0, 1],
                                                                   score=1.0))
                for p in points]
    assert outcomes == ["no_seal", "no_seal", third]
    if limit:  # Moved 2 cm: tried again.
        moved = _poses(rig, [[0.30, 0.02, FLOOR_Z + spec.length / 2], [2.0, 2.0, 0.5]])
        supervisor.body_poses_input_port().FixValue(context, moved)
        again = SuctionCandidate(p_W=top.p_W + [0.0, 0.02, 0.0], n_W=[0, 0, 1], score=1.0)
        assert _no_seal_at(supervisor, context, again) == "no_seal"
