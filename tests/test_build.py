"""The station diagram: ports, settled clutter, the camera's view, the PD arm at home."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from station.build import ROBOT_JOINTS, build_station, home_desired_state
from station.scenario import load_scenario
from station.summary import in_bin, object_report
from tests.conftest import CYLINDERS

EXPORTED = ["robot.desired_state", "robot.state", "plant.state", "plant.body_poses",
            "query_object", "contact_results", "camera.rgb_image", "camera.depth_image",
            "camera.depth_image_ground_truth", "camera.label_image", "camera.X_WC"]


def _held_at_home():
    """(scenario, station, simulator) of the cylinders scenario, the arm held at home."""
    scenario = load_scenario(CYLINDERS)
    station = build_station(scenario)
    simulator = Simulator(station)
    station.GetInputPort("robot.desired_state").FixValue(simulator.get_mutable_context(),
                                                         home_desired_state(scenario))
    return scenario, station, simulator


@pytest.fixture(scope="module")
def settled():
    """The cylinders scenario simulated through its settle time, arm held at home."""
    scenario, station, simulator = _held_at_home()
    simulator.AdvanceTo(scenario.clutter.settle_time)
    return scenario, station, simulator


def test_exported_ports():
    station = build_station(load_scenario(CYLINDERS))
    names = {station.get_input_port(i).get_name() for i in range(station.num_input_ports())}
    names |= {station.get_output_port(i).get_name() for i in range(station.num_output_ports())}
    assert set(EXPORTED) <= names


def test_clutter_is_deterministic_per_seed():
    scenario = load_scenario(CYLINDERS)
    a, b = build_station(scenario), build_station(scenario)
    assert a.handles.cylinders == b.handles.cylinders
    scenario.random_seed += 1
    assert build_station(scenario).handles.cylinders != a.handles.cylinders


def test_clutter_settles_inside_the_tote_at_rest(settled):
    scenario, station, simulator = settled
    plant_context = station.plant().GetMyContextFromRoot(simulator.get_context())
    report = object_report(station.handles, plant_context, tote=scenario.bin,
                           drop_bin=scenario.drop_bin)
    assert len(report) == scenario.clutter.count
    for item in report:
        assert item["location"] == "tote", item
        assert item["speed_m_per_s"] < 0.05, item


def test_camera_sees_the_objects(settled):
    scenario, station, simulator = settled
    context = station.GetMyContextFromRoot(simulator.get_context())
    labels = station.GetOutputPort("camera.label_image").Eval(context).data[:, :, 0]
    visible = {int(b.index()) for b in station.handles.cylinder_bodies} & set(np.unique(labels))
    assert len(visible) >= scenario.clutter.count // 2
    depth = station.GetOutputPort("camera.depth_image").Eval(context).data[:, :, 0]
    truth = station.GetOutputPort("camera.depth_image_ground_truth").Eval(context).data[:, :, 0]
    assert depth.shape == (480, 640)
    on_objects = np.isin(labels, list(visible)) & (depth > 0)
    # Objects lie 0.5-0.65 m from the camera; the noisy depth stays within a few mm.
    assert 0.45 < np.median(depth[on_objects]) < 0.65
    assert np.median(np.abs(depth[on_objects] - truth[on_objects])) < 0.003
    rgb = station.GetOutputPort("camera.rgb_image").Eval(context).data
    assert rgb.shape == (480, 640, 4) and rgb[:, :, :3].std() > 10


def test_pd_arm_holds_home(settled):
    scenario, station, simulator = settled
    context = station.GetMyContextFromRoot(simulator.get_context())
    state = station.GetOutputPort("robot.state").Eval(context)
    q, v = state[:len(ROBOT_JOINTS)], state[len(ROBOT_JOINTS):]
    np.testing.assert_allclose(q, scenario.robot.home_positions, atol=0.02)
    assert np.abs(v).max() < 0.01


def test_in_bin_geometry():
    scenario = load_scenario(CYLINDERS)
    centre = scenario.bin.pose.GetDeterministicValue().translation() + [0, 0, 0.05]
    assert in_bin(centre, scenario.bin)
    assert not in_bin(centre + [0.2, 0, 0], scenario.bin)
    assert in_bin(centre + [0, 0, 0.15], scenario.bin)  # A pile above the rim.
    assert not in_bin(centre + [0, 0, 0.3], scenario.bin)


def test_an_object_flung_off_the_table_comes_to_rest_on_the_room_floor():
    """Without a floor it would fall for ever, spin up and end the run in NaN."""
    from pydrake.math import RigidTransform

    scenario, station, simulator = _held_at_home()
    plant = station.plant()
    plant_context = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    body = station.handles.object_bodies[0]
    plant.SetFreeBodyPose(plant_context, body, RigidTransform([0.3, 1.2, 0.2]))  # Past y 0.6.
    simulator.AdvanceTo(1.5)
    report = object_report(station.handles, plant_context, tote=scenario.bin,
                           drop_bin=scenario.drop_bin)[0]
    radius = station.handles.objects[0].radius
    assert report["location"] == "elsewhere"
    assert -0.75 < report["p_WO"][2] < -0.75 + 1.05 * max(radius, report["length_m"] / 2)
    assert report["speed_m_per_s"] < 0.05
