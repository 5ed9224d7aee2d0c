"""Assembles the station Diagram from a scenario.

The station holds the MultibodyPlant and SceneGraph (the WidowX with its
suction tool, the tote, the drop bin, the cylinders and a table), the RGB-D
camera with its depth noise, and exports ports with dotted names:

- ``robot.desired_state`` (input): the joint positions and velocities the PD
  actuators track.
- ``suction.vacuum_command`` (input, 0..1) and ``suction.state`` (output): the
  suction gripper, a force element on the plant's applied-spatial-force input.
- ``robot.state``, ``plant.body_poses``, ``plant.state``, ``query_object``,
  ``contact_results`` (outputs).
- ``camera.rgb_image``, ``camera.depth_image`` (noisy, metres, 0 = no depth),
  ``camera.depth_image_ground_truth``, ``camera.label_image``, ``camera.X_WC``.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    ExternallyAppliedSpatialForceMultiplexer,
    MultibodyPlant,
)
from pydrake.multibody.tree import ModelInstanceIndex, PdControllerGains, RigidBody
from pydrake.systems.framework import Diagram, DiagramBuilder

from station.camera import add_rgbd_camera
from station.errors import ScenarioError
from station.models import MODELS_DIR
from station.objects import (
    ObjectSpec,
    add_welded_bin,
    object_sdf,
    sample_drop_poses,
    sample_objects,
)
from station.scenario import Scenario
from station.settling import SettlingDrag
from station.suction import SuctionGripper, connect_suction_inputs

ROBOT_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
TIP_FRAME = "suction_tip"

# The table, and the room's floor 0.75 m below it: collision only (the camera and the
# training images never see it). An object flung off the table comes to rest there,
# instead of falling for ever and spinning up until the discrete solver diverges.
_TABLE_SDF = """<?xml version="1.0"?>
<sdf version="1.9" xmlns:drake="http://drake.mit.edu">
<model name="table"><static>true</static><link name="table">
  <visual name="visual"><pose>0.15 0.1 -0.025 0 0 0</pose>
    <geometry><box><size>1.2 1.0 0.05</size></box></geometry>
    <material><diffuse>0.55 0.45 0.35 1</diffuse></material></visual>
  <collision name="collision"><pose>0.15 0.1 -0.05 0 0 0</pose>
    <geometry><box><size>1.2 1.0 0.1</size></box></geometry>
    <drake:proximity_properties><drake:rigid_hydroelastic/>
      <drake:mu_dynamic>0.5</drake:mu_dynamic><drake:mu_static>0.5</drake:mu_static>
    </drake:proximity_properties></collision>
  <collision name="room_floor"><pose>0 0 -1.25 0 0 0</pose>
    <geometry><box><size>20 20 1</size></box></geometry>
    <drake:proximity_properties><drake:rigid_hydroelastic/>
      <drake:mu_dynamic>0.5</drake:mu_dynamic><drake:mu_static>0.5</drake:mu_static>
    </drake:proximity_properties></collision>
</link></model></sdf>"""


@dataclass
class StationHandles:
    """What a user of the station needs besides its ports."""

    plant: MultibodyPlant
    robot: ModelInstanceIndex
    objects: list[ObjectSpec] = field(default_factory=list)
    object_bodies: list[RigidBody] = field(default_factory=list)
    tote: ModelInstanceIndex | None = None
    drop_bin: ModelInstanceIndex | None = None

    @property
    def cylinders(self) -> list[ObjectSpec]:
        """The clutter's specs (named for the station's first family)."""
        return self.objects

    @property
    def cylinder_bodies(self) -> list[RigidBody]:
        """The clutter's bodies, in the order of :attr:`objects`."""
        return self.object_bodies


class StationDiagram(Diagram):
    """The station Diagram, with handles to its plant and models."""

    def __init__(self, builder: DiagramBuilder, handles: StationHandles):
        super().__init__()
        builder.BuildInto(self)
        self.set_name("station")
        self.handles = handles

    def plant(self) -> MultibodyPlant:
        return self.handles.plant


def resolve_model_path(model: str) -> Path:
    """A bare file name is looked up in station/models/, anything else as a path."""
    path = Path(model)
    if not path.is_absolute() and len(path.parts) == 1:
        path = MODELS_DIR / path
    return path


def build_station(scenario: Scenario) -> StationDiagram:
    """Builds the station for a validated scenario (see module docstring for its ports).

    The clutter's sizes and release poses come from ``scenario.random_seed``:
    the plant's default context has the cylinders at their release poses and
    the arm at home, ready to be dropped and settled by simulation.
    """
    rng = np.random.default_rng(scenario.random_seed)
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.plant_config, builder)
    parser = Parser(plant)

    robot = _add_robot(plant, parser, scenario)
    parser.AddModelsFromString(_TABLE_SDF, "sdf")
    tote = add_welded_bin(plant, "tote", scenario.bin)
    drop = add_welded_bin(plant, "drop_bin", scenario.drop_bin)

    specs = sample_objects(scenario.clutter, rng)
    bodies = []
    for spec in specs:
        (instance,) = parser.AddModelsFromString(
            object_sdf(spec, friction=scenario.clutter.friction), "sdf")
        bodies.append(plant.GetBodyByName(spec.name, instance))
    poses = sample_drop_poses(specs, tote=scenario.bin, drop_height=scenario.clutter.drop_height,
                              rng=rng)
    plant.Finalize()
    for body, X_WO in zip(bodies, poses, strict=True):
        plant.SetDefaultFloatingBaseBodyPose(body, X_WO)

    suction = builder.AddSystem(SuctionGripper(
        plant, tip_frame=plant.GetFrameByName(TIP_FRAME, robot), config=scenario.suction,
        object_bodies=bodies))
    suction.set_name("suction")
    connect_suction_inputs(builder, suction, plant, scene_graph)
    drag = builder.AddSystem(SettlingDrag(
        plant, bodies=bodies, terminal_speed=scenario.clutter.drop_speed_limit,
        until_s=scenario.clutter.settle_time))
    drag.set_name("settling_drag")
    builder.Connect(plant.get_body_spatial_velocities_output_port(),
                    drag.body_spatial_velocities_input_port())
    forces = builder.AddSystem(ExternallyAppliedSpatialForceMultiplexer(2))
    builder.Connect(suction.spatial_forces_output_port(), forces.get_input_port(0))
    builder.Connect(drag.spatial_forces_output_port(), forces.get_input_port(1))
    builder.Connect(forces.get_output_port(), plant.get_applied_spatial_force_input_port())

    sensor, noise = add_rgbd_camera(builder, scene_graph, camera=scenario.camera,
                                    seed=int(rng.integers(2**31)))

    builder.ExportInput(plant.get_desired_state_input_port(robot), "robot.desired_state")
    builder.ExportInput(suction.vacuum_command_input_port(), "suction.vacuum_command")
    builder.ExportOutput(suction.suction_state_output_port(), "suction.state")
    builder.ExportOutput(plant.get_state_output_port(robot), "robot.state")
    builder.ExportOutput(plant.get_state_output_port(), "plant.state")
    builder.ExportOutput(plant.get_body_poses_output_port(), "plant.body_poses")
    builder.ExportOutput(plant.get_contact_results_output_port(), "contact_results")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")
    builder.ExportOutput(sensor.color_image_output_port(), "camera.rgb_image")
    builder.ExportOutput(noise.depth_image_output_port(), "camera.depth_image")
    builder.ExportOutput(sensor.depth_image_32F_output_port(), "camera.depth_image_ground_truth")
    builder.ExportOutput(sensor.label_image_output_port(), "camera.label_image")
    builder.ExportOutput(sensor.body_pose_in_world_output_port(), "camera.X_WC")

    handles = StationHandles(plant=plant, robot=robot, objects=specs, object_bodies=bodies,
                             tote=tote, drop_bin=drop)
    return StationDiagram(builder, handles)


def _add_robot(plant: MultibodyPlant, parser: Parser, scenario: Scenario) -> ModelInstanceIndex:
    config = scenario.robot
    path = resolve_model_path(config.model)
    if not path.is_file():
        raise ScenarioError(f"model file not found: {path}", key="robot.model")
    (robot,) = parser.AddModels(str(path))
    base = plant.GetBodyByName("base_link", robot)
    plant.WeldFrames(plant.world_frame(), base.body_frame(),
                     config.base_pose.GetDeterministicValue())
    for name, kp, kd in zip(ROBOT_JOINTS, config.kp, config.kd, strict=True):
        joint = plant.GetJointByName(name, robot)
        actuator = plant.GetJointActuatorByName(name, robot) if plant.HasJointActuatorNamed(
            name, robot) else _actuator_of(plant, joint)
        actuator.set_controller_gains(PdControllerGains(p=kp, d=kd))
    for name, q in zip(ROBOT_JOINTS, config.home_positions, strict=True):
        plant.GetJointByName(name, robot).set_default_angle(q)
    return robot


def _actuator_of(plant: MultibodyPlant, joint):
    for index in plant.GetJointActuatorIndices(joint.model_instance()):
        actuator = plant.get_joint_actuator(index)
        if actuator.joint().index() == joint.index():
            return actuator
    raise ScenarioError(f"joint {joint.name()} has no actuator", key="robot.model")


def home_desired_state(scenario: Scenario) -> np.ndarray:
    """The desired state [q_home, 0] that holds the arm at home."""
    return np.concatenate([scenario.robot.home_positions, np.zeros(6)])
