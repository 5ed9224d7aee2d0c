"""Wires a candidate source and the pick-and-place supervisor around the station."""

from pydrake.systems.framework import DiagramBuilder

from planning.pick_and_place import PickAndPlaceSupervisor
from station.build import TIP_FRAME, StationDiagram
from station.errors import ScenarioError
from station.oracle import OracleCandidates
from station.scenario import Scenario
from station.summary import bin_region


def add_pick_and_place(builder: DiagramBuilder, station: StationDiagram,
                       scenario: Scenario) -> PickAndPlaceSupervisor:
    """Adds the scenario's candidate source and the supervisor, and connects them.

    The supervisor drives ``robot.desired_state`` and ``suction.vacuum_command``;
    it starts when the clutter has settled.
    """
    handles = station.handles
    plant = handles.plant
    source = _add_candidate_source(builder, station, scenario)
    planning_context = plant.GetMyMutableContextFromRoot(station.CreateDefaultContext())
    supervisor = builder.AddSystem(PickAndPlaceSupervisor(
        plant, planning_context=planning_context, robot=handles.robot,
        tip_frame=plant.GetFrameByName(TIP_FRAME, handles.robot),
        object_bodies=handles.cylinder_bodies, tote=bin_region(scenario.bin),
        drop_bin=bin_region(scenario.drop_bin), home_q=scenario.robot.home_positions,
        start_time_s=scenario.clutter.settle_time, config=scenario.planner, task=scenario.task))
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


def _add_candidate_source(builder: DiagramBuilder, station: StationDiagram,
                          scenario: Scenario):
    """The output port of the candidates the scenario's detector section chooses."""
    source = scenario.detector.source
    if source == "oracle":
        oracle = builder.AddSystem(OracleCandidates(
            station.plant(), bodies=station.handles.cylinder_bodies,
            specs=station.handles.cylinders, suction=scenario.suction,
            region=bin_region(scenario.bin),
            max_tilt_deg=(None if scenario.planner.approach == "vertical"
                          else scenario.planner.max_tilt_deg)))
        oracle.set_name("oracle_candidates")
        builder.Connect(station.GetOutputPort("query_object"), oracle.query_object_input_port())
        builder.Connect(station.GetOutputPort("plant.body_poses"),
                        oracle.body_poses_input_port())
        return oracle.candidates_output_port()
    raise ScenarioError(f"unknown source {source!r} (expected one of: oracle)",
                        key="detector.source")
