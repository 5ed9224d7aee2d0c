"""Wires a candidate source and the pick-and-place supervisor around the station."""

from pydrake.systems.framework import DiagramBuilder

from planning.camera_view import CameraView
from planning.pick_and_place import PickAndPlaceSupervisor, UnreachableDropSpot
from station.bins import bin_region
from station.build import TIP_FRAME, StationDiagram
from station.errors import ScenarioError
from station.scenario import Scenario
from station.sources import add_candidate_source


def add_pick_and_place(builder: DiagramBuilder, station: StationDiagram,
                       scenario: Scenario) -> PickAndPlaceSupervisor:
    """Adds the scenario's candidate source and the supervisor, and connects them.

    The supervisor drives ``robot.desired_state`` and ``suction.vacuum_command``;
    it starts when the clutter has settled.
    """
    handles = station.handles
    plant = handles.plant
    source = add_candidate_source(builder, station, scenario)
    planning_root = station.CreateDefaultContext()
    planning_context = plant.GetMyMutableContextFromRoot(planning_root)
    camera = CameraView.from_render_camera(scenario.camera.config.MakeCameras()[0],
                                           station.GetOutputPort("camera.X_WC").Eval(planning_root))
    try:
        supervisor = PickAndPlaceSupervisor(
            plant, planning_context=planning_context, robot=handles.robot,
            tip_frame=plant.GetFrameByName(TIP_FRAME, handles.robot),
            object_bodies=handles.cylinder_bodies, tote=bin_region(scenario.bin),
            drop_bin=bin_region(scenario.drop_bin), home_q=scenario.robot.home_positions,
            start_time_s=scenario.clutter.settle_time, config=scenario.planner,
            task=scenario.task, camera=camera)
    except UnreachableDropSpot as error:
        raise ScenarioError(str(error), key="planner.drop_spread") from None
    builder.AddSystem(supervisor)
    supervisor.set_name("supervisor")
    builder.Connect(station.GetOutputPort("robot.state"), supervisor.robot_state_input_port())
    builder.Connect(source, supervisor.candidates_input_port())
    builder.Connect(station.GetOutputPort("suction.state"), supervisor.suction_state_input_port())
    builder.Connect(station.GetOutputPort("plant.body_poses"),
                    supervisor.body_poses_input_port())
    builder.Connect(supervisor.desired_state_output_port(),
                    station.GetInputPort("robot.desired_state"))
    builder.Connect(supervisor.vacuum_command_output_port(),
                    station.GetInputPort("suction.vacuum_command"))
    return supervisor
