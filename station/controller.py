"""Wires a candidate source and the pick-and-place supervisor around the station."""

from pydrake.systems.framework import DiagramBuilder

from perception.dataset import workspace_box
from perception.detector import SuctionPointDetector
from perception.heuristic import HeuristicDetector
from planning.pick_and_place import PickAndPlaceSupervisor
from station.build import TIP_FRAME, StationDiagram
from station.errors import ScenarioError
from station.oracle import OracleCandidates
from station.scenario import Scenario, detector_weights_path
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
    if source == "unet":
        return _add_unet(builder, station, scenario).candidates_output_port()
    if source == "heuristic":
        return _add_heuristic(builder, station, scenario).candidates_output_port()
    raise ScenarioError(f"unknown source {source!r} (expected one of: oracle, unet, heuristic)",
                        key="detector.source")


def _camera_settings(scenario: Scenario) -> dict:
    """What every camera-based source shares: intrinsics, the workspace box, the cup,
    and the detector section's selection settings."""
    color_camera, _ = scenario.camera.config.MakeCameras()
    workspace_min, workspace_max = workspace_box(scenario.bin)
    config = scenario.detector
    return {"K": color_camera.core().intrinsics().intrinsic_matrix(),
            "workspace_min_W": workspace_min, "workspace_max_W": workspace_max,
            "cup_radius_m": scenario.suction.cup_diameter / 2, "top_k": config.top_k,
            "nms_radius_m": config.nms_radius_m, "min_score": config.min_score}


def _add_heuristic(builder: DiagramBuilder, station: StationDiagram,
                   scenario: Scenario) -> HeuristicDetector:
    """The depth-only baseline on the station's camera."""
    detector = builder.AddSystem(HeuristicDetector(
        **_camera_settings(scenario), max_angle_deg=scenario.suction.max_seal_angle_deg))
    detector.set_name("heuristic_detector")
    builder.Connect(station.GetOutputPort("camera.depth_image"), detector.depth_image_input_port())
    builder.Connect(station.GetOutputPort("camera.X_WC"), detector.X_WC_input_port())
    return detector


def _add_unet(builder: DiagramBuilder, station: StationDiagram,
              scenario: Scenario) -> SuctionPointDetector:
    """The U-net detector on the station's camera, over the same workspace box as its data."""
    detector = builder.AddSystem(SuctionPointDetector(
        **_camera_settings(scenario), weights_path=detector_weights_path(scenario.detector),
        mode=scenario.detector.mode, keep_captures=True))
    detector.set_name("suction_point_detector")
    builder.Connect(station.GetOutputPort("camera.rgb_image"), detector.color_image_input_port())
    builder.Connect(station.GetOutputPort("camera.depth_image"), detector.depth_image_input_port())
    builder.Connect(station.GetOutputPort("camera.X_WC"), detector.X_WC_input_port())
    return detector
