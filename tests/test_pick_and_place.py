"""PickAndPlaceSupervisor alone: its transitions with fixed inputs and forced updates."""

from dataclasses import dataclass

import numpy as np
import pytest
from pydrake.math import RigidTransform

from perception.candidates import SuctionCandidate
from planning.pick_and_place import PickAndPlaceSupervisor, TaskConfig
from station.bins import bin_region
from station.build import TIP_FRAME, build_station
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


def _make(rig, *, task: TaskConfig | None = None):
    scenario, station = rig
    plant = station.plant()
    handles = station.handles
    supervisor = PickAndPlaceSupervisor(
        plant, planning_context=plant.GetMyMutableContextFromRoot(station.CreateDefaultContext()),
        robot=handles.robot, tip_frame=plant.GetFrameByName(TIP_FRAME, handles.robot),
        object_bodies=handles.cylinder_bodies, tote=bin_region(scenario.bin),
        drop_bin=bin_region(scenario.drop_bin), home_q=scenario.robot.home_positions,
        start_time_s=START, config=scenario.planner, task=task or scenario.task)
    context = supervisor.CreateDefaultContext()
    supervisor.robot_state_input_port().FixValue(context, np.zeros(12))
    supervisor.suction_state_input_port().FixValue(context, FakeSuction())
    supervisor.candidates_input_port().FixValue(context, [])
    return supervisor, context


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


def _step_until(supervisor, context, modes: set[str], *, limit_s: float = 10.0) -> float:
    """Runs the supervisor's update every period until it reaches one of the modes."""
    t = context.get_time()
    end = t + limit_s
    while t < end:
        t = round(t + 0.01, 6)
        context.SetTime(t)
        supervisor.ExecuteForcedEvents(context)
        if supervisor.status(context)[0] in modes:
            return t
    raise AssertionError(f"never reached {modes}; stuck in {supervisor.status(context)}")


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


def test_full_pick_succeeds_when_the_object_reaches_the_drop_bin(rig):
    scenario, station = rig
    supervisor, context = _sealed_on_the_standing_cylinder(rig)
    for mode in ("seal_wait", "lift", "carry", "release"):
        _step_until(supervisor, context, {mode})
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


def test_object_lost_on_the_way_is_dropped(rig):
    supervisor, context = _sealed_on_the_standing_cylinder(rig)
    _step_until(supervisor, context, {"lift"})
    supervisor.suction_state_input_port().FixValue(context, FakeSuction())  # Seal lost.
    _step_until(supervisor, context, {"capture", "approach"})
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


def test_a_tilted_grip_is_turned_upright_before_the_carry(rig):
    _, station = rig
    spec = station.handles.cylinders[0]
    tilt = np.radians(30.0)
    n_W = np.array([-np.sin(tilt), 0.0, np.cos(tilt)])  # Past the vertical cone: tilted.
    top = SuctionCandidate(p_W=[0.30, 0.0, FLOOR_Z + spec.length], n_W=n_W, score=1.0)
    supervisor, context = _sealed_on_the_standing_cylinder(rig, top=top)
    _step_until(supervisor, context, {"carry"})
    carry = supervisor._plan(context).trajectory
    plant = station.plant()
    plant_context = plant.CreateDefaultContext()
    tip_frame = plant.GetFrameByName(TIP_FRAME)

    def tip_at(t: float) -> tuple[float, np.ndarray]:
        """The cup's tilt off vertical (deg) and the tip position at time t."""
        plant.SetPositions(plant_context, station.handles.robot, carry.value(t).ravel())
        X_WT = tip_frame.CalcPoseInWorld(plant_context)
        z_W = X_WT.rotation().matrix()[:, 2]
        return float(np.degrees(np.arccos(np.clip(-z_W[2], -1.0, 1.0)))), X_WT.translation()

    times = np.linspace(carry.start_time(), carry.end_time(), 80)
    tilt_start, p_start = tip_at(times[0])
    assert tilt_start > 20.0  # It starts tilted, as the grip was,
    upright = next(t for t in times if tip_at(t)[0] < 2.0)
    # is turned upright where it is, over the tote, before it swings to the drop bin,
    np.testing.assert_allclose(tip_at(upright)[1][:2], p_start[:2], atol=0.02)
    assert max(tip_at(t)[0] for t in times if t >= upright) < 10.0  # and stays upright.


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


def test_a_tilted_face_out_of_reach_along_its_normal_is_approached_leaning(rig):
    _, station = rig
    supervisor, context = _make(rig)
    spec = station.handles.cylinders[0]
    # A face near the tote's +y wall, tilted 40 degrees away from the robot: the
    # pre-grasp along its normal is out of reach.
    p_top = [0.24, 0.12, FLOOR_Z + spec.length]
    poses = _poses(rig, [[0.24, 0.12, FLOOR_Z + spec.length / 2], [2.0, 2.0, 0.5]])
    n_W = np.array([np.sin(np.radians(40.0)), 0.0, np.cos(np.radians(40.0))])
    supervisor.body_poses_input_port().FixValue(context, poses)
    supervisor.candidates_input_port().FixValue(
        context, [SuctionCandidate(p_W=p_top, n_W=n_W, score=1.0)])
    context.SetTime(START)
    t = _step_until(supervisor, context, {"descend"})
    context.SetTime(t)
    q = supervisor.desired_state_output_port().Eval(context)[:6]
    plant = station.plant()
    plant_context = plant.CreateDefaultContext()
    plant.SetPositions(plant_context, station.handles.robot, q)
    z_W = plant.GetFrameByName(TIP_FRAME).CalcPoseInWorld(plant_context).rotation().matrix()[:, 2]
    off_normal = np.degrees(np.arccos(-z_W @ n_W))
    lean = supervisor._config.fallback_lean_deg
    assert off_normal == pytest.approx(lean, abs=1.5)  # Leaning, within the seal angle.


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
