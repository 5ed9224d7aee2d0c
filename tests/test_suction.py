"""Tests for station.suction: seal rules, force model and lift/hold/release in simulation."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from pydrake.common.yaml import yaml_load_typed
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Box,
    Cylinder,
    ProximityProperties,
    SceneGraph,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.math import SpatialVelocity
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    CoulombFriction,
    MultibodyPlant,
    MultibodyPlantConfig,
)
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    PdControllerGains,
    PrismaticJoint,
    QuaternionFloatingJoint,
    RigidBody,
    SpatialInertia,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Context, Diagram, DiagramBuilder
from pydrake.systems.primitives import TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from station.suction import (
    SuctionConfig,
    SuctionGripper,
    SuctionState,
    connect_suction_inputs,
    heavy_objects_warning,
)

_CUP_RADIUS = 0.010
_CUP_LENGTH = 0.020
_G = 9.81
# Pose of the cup face (tip frame) when pointing straight down at p_WT.
_R_DOWN = RotationMatrix.MakeXRotation(math.pi)


def _proximity(*, compliant: bool, resolution_hint: float = 0.005) -> ProximityProperties:
    """Contact properties: friction 1.0, hydroelastic compliant or rigid."""
    props = ProximityProperties()
    AddContactMaterial(
        dissipation=None,
        point_stiffness=None,
        friction=CoulombFriction(1.0, 1.0),
        properties=props,
    )
    if compliant:
        AddCompliantHydroelasticProperties(resolution_hint, 5e6, props)
    else:
        AddRigidHydroelasticProperties(resolution_hint, props)
    return props


def _add_tool(plant: MultibodyPlant, *, rigid_cup: bool = False
              ) -> tuple[RigidBody, FixedOffsetFrame]:
    """Adds a 0.5 kg tool with a 20 mm cup below its origin and a suction_tip frame
    (``rigid_cup``: rigid hydroelastic, as the station's WidowX cup is)."""
    instance = plant.AddModelInstance("tool")
    body = plant.AddRigidBody(
        "tool_body", instance, SpatialInertia.SolidBoxWithMass(0.5, 0.04, 0.04, 0.03)
    )
    plant.RegisterCollisionGeometry(
        body,
        RigidTransform([0.0, 0.0, -0.5 * _CUP_LENGTH]),
        Cylinder(_CUP_RADIUS, _CUP_LENGTH),
        "cup",
        _proximity(compliant=not rigid_cup, resolution_hint=0.004),
    )
    # Cup face at z = -L in the body frame; tip z points out of the cup (body -z).
    tip = plant.AddFrame(
        FixedOffsetFrame(
            "suction_tip",
            body.body_frame(),
            RigidTransform(RotationMatrix.MakeXRotation(math.pi), [0.0, 0.0, -_CUP_LENGTH]),
        )
    )
    return body, tip


def _add_object(
    plant: MultibodyPlant, name: str, shape: Box | Cylinder, mass: float, *, lying: bool = False
) -> RigidBody:
    """Adds a free body with one compliant collision shape (a cylinder may lie along x)."""
    instance = plant.AddModelInstance(name)
    if isinstance(shape, Box):
        inertia = SpatialInertia.SolidBoxWithMass(
            mass, shape.width(), shape.depth(), shape.height()
        )
        X_BG = RigidTransform()
    else:
        axis = [1.0, 0.0, 0.0] if lying else [0.0, 0.0, 1.0]
        inertia = SpatialInertia.SolidCylinderWithMass(mass, shape.radius(), shape.length(), axis)
        X_BG = (
            RigidTransform(RotationMatrix.MakeYRotation(math.pi / 2)) if lying else RigidTransform()
        )
    body = plant.AddRigidBody(name, instance, inertia)
    # Coarse hydroelastic mesh (10 mm) keeps the simulation fast; the seal test uses exact shapes.
    props = _proximity(compliant=True, resolution_hint=0.01)
    plant.RegisterCollisionGeometry(body, X_BG, shape, name, props)
    return body


def _X_WTool(tip: FixedOffsetFrame, X_WT: RigidTransform) -> RigidTransform:
    """Tool body pose that puts the tip frame at X_WT."""
    return X_WT.multiply(tip.GetFixedPoseInBodyFrame().inverse())


# ---------------------------------------------------------------------------------------------
# Unit rig: every body free, poses set directly, seal updates forced.


@dataclass
class _UnitRig:
    diagram: Diagram
    plant: MultibodyPlant
    suction: SuctionGripper
    tool: RigidBody
    tip: FixedOffsetFrame
    bodies: dict[str, RigidBody]


def _build_unit_rig(config: SuctionConfig) -> _UnitRig:
    """Free tool and objects (box, lying cylinders of radius 8, 15, 20 and 40 mm)."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.001), builder)
    tool, tip = _add_tool(plant)
    bodies = {
        "box": _add_object(plant, "box", Box(0.06, 0.06, 0.04), 0.2),
        "thin": _add_object(plant, "thin", Cylinder(0.008, 0.08), 0.05, lying=True),
        "drum": _add_object(plant, "drum", Cylinder(0.04, 0.06), 0.5, lying=True),
        "mid": _add_object(plant, "mid", Cylinder(0.025, 0.06), 0.2, lying=True),
        "r15": _add_object(plant, "r15", Cylinder(0.015, 0.06), 0.1, lying=True),
    }
    plant.Finalize()
    suction = builder.AddSystem(SuctionGripper(plant, tip_frame=tip, config=config))
    connect_suction_inputs(builder, suction, plant, scene_graph)
    builder.ExportInput(suction.vacuum_command_input_port(), "vacuum_command")
    return _UnitRig(builder.Build(), plant, suction, tool, tip, bodies)


@pytest.fixture(scope="module")
def unit_rig() -> _UnitRig:
    return _build_unit_rig(SuctionConfig())


def _unit_context(
    rig: _UnitRig, *, target: str, X_WT: RigidTransform, command: float = 1.0
) -> Context:
    """Parks all objects 1 m apart, puts `target` at the origin, the tip at X_WT."""
    context = rig.diagram.CreateDefaultContext()
    plant_context = rig.plant.GetMyContextFromRoot(context)
    for i, (name, body) in enumerate(rig.bodies.items()):
        p = [0.0, 0.0, 0.0] if name == target else [1.0 + i, 0.0, 0.0]
        rig.plant.SetFreeBodyPose(plant_context, body, RigidTransform(p))
    rig.plant.SetFreeBodyPose(plant_context, rig.tool, _X_WTool(rig.tip, X_WT))
    rig.diagram.get_input_port(0).FixValue(context, [command])
    return context


def _update(rig: _UnitRig, context: Context, n: int = 60) -> None:
    """Forces n periodic seal/vacuum updates (60 × 5 ms: vacuum at 1 - e^-10)."""
    suction_context = rig.suction.GetMyContextFromRoot(context)
    for _ in range(n):
        rig.suction.ExecuteForcedEvents(suction_context, publish=False)


def _state(rig: _UnitRig, context: Context) -> SuctionState:
    return rig.suction.suction_state_output_port().Eval(rig.suction.GetMyContextFromRoot(context))


def _forces(rig: _UnitRig, context: Context) -> list:
    return rig.suction.spatial_forces_output_port().Eval(rig.suction.GetMyContextFromRoot(context))


def _down_at(p_WT, *, tilt_deg: float = 0.0) -> RigidTransform:
    """Tip pointing down at p_WT, optionally tilted about world x."""
    return RigidTransform(RotationMatrix.MakeXRotation(math.radians(tilt_deg)) @ _R_DOWN, p_WT)


_BOX_TOP = 0.02  # Box centre at the origin, 40 mm tall.


def test_yaml_loads_config() -> None:
    config = yaml_load_typed(schema=SuctionConfig, data="vacuum_kpa: 50.0\nrim_samples: 12\n")
    assert config.vacuum_kpa == 50.0
    assert config.rim_samples == 12
    assert config.cup_diameter == 0.020


def test_rejects_invalid_config(unit_rig: _UnitRig) -> None:
    with pytest.raises(ValueError):
        SuctionGripper(unit_rig.plant, tip_frame=unit_rig.tip, config=SuctionConfig(vacuum_kpa=0))
    for bad, key in ((SuctionConfig(max_pull_in_acceleration=0.0), "max_pull_in_acceleration"),
                     (SuctionConfig(max_pull_in_acceleration=30.0, max_pull_acceleration=10.0),
                      "max_pull_acceleration")):
        with pytest.raises(ValueError, match=key):
            SuctionGripper(unit_rig.plant, tip_frame=unit_rig.tip, config=bad)


def test_default_object_bodies_exclude_tool(unit_rig: _UnitRig) -> None:
    names = {unit_rig.plant.get_body(i).name() for i in unit_rig.suction.object_body_indices()}
    assert names == set(unit_rig.bodies)


def test_default_object_bodies_include_explicit_floating_joints() -> None:
    plant = MultibodyPlant(0.001)
    scene_graph = SceneGraph()
    plant.RegisterAsSourceForSceneGraph(scene_graph)
    _, tip = _add_tool(plant)
    floating = _add_object(plant, "floating", Box(0.05, 0.05, 0.05), 0.1)
    jointed = _add_object(plant, "jointed", Box(0.05, 0.05, 0.05), 0.1)
    welded = _add_object(plant, "welded", Box(0.05, 0.05, 0.05), 0.1)
    plant.AddJoint(QuaternionFloatingJoint("free", plant.world_frame(), jointed.body_frame()))
    plant.WeldFrames(plant.world_frame(), welded.body_frame())
    plant.Finalize()
    suction = SuctionGripper(plant, tip_frame=tip, config=SuctionConfig())
    assert suction.object_body_indices() == [floating.index(), jointed.index()]


def test_no_force_when_off(unit_rig: _UnitRig) -> None:
    context = _unit_context(
        unit_rig, target="box", X_WT=_down_at([0, 0, _BOX_TOP + 2e-4]), command=0.0
    )
    _update(unit_rig, context)
    state = _state(unit_rig, context)
    assert state.sealed  # The geometry seals, but the pump is off.
    assert state.vacuum == 0.0
    assert state.holding_force_N == 0.0
    assert _forces(unit_rig, context) == []


def test_force_is_pressure_times_area_toward_cup(unit_rig: _UnitRig) -> None:
    context = _unit_context(unit_rig, target="box", X_WT=_down_at([0.005, -0.004, _BOX_TOP + 2e-4]))
    _update(unit_rig, context)
    state = _state(unit_rig, context)
    expected = 60e3 * math.pi * _CUP_RADIUS**2
    assert unit_rig.suction.max_holding_force() == pytest.approx(expected)
    assert state.sealed and state.body_name == "box"
    assert state.seal_quality == pytest.approx(1.0, abs=1e-6)
    assert state.distance_m == pytest.approx(2e-4, abs=1e-5)
    assert state.holding_force_N == pytest.approx(expected, rel=0.05)
    on_box = next(
        f for f in _forces(unit_rig, context) if f.body_index == unit_rig.bodies["box"].index()
    )
    # Pulled straight up (toward the cup), at the point under the cup centre on the top face.
    np.testing.assert_allclose(
        on_box.F_Bq_W.translational(), [0, 0, state.holding_force_N], atol=1e-9
    )
    np.testing.assert_allclose(on_box.p_BoBq_B, [0.005, -0.004, _BOX_TOP], atol=2e-5)


def test_force_falls_with_distance_and_is_zero_beyond_cutoff(unit_rig: _UnitRig) -> None:
    rig = unit_rig
    full = rig.suction.max_holding_force()
    context = _unit_context(rig, target="box", X_WT=_down_at([0, 0, _BOX_TOP + 0.002]))
    _update(rig, context)
    assert _state(rig, context).holding_force_N == pytest.approx(0.5 * full, rel=0.01)

    context = _unit_context(rig, target="box", X_WT=_down_at([0, 0, _BOX_TOP + 0.0045]))
    _update(rig, context)
    state = _state(rig, context)
    assert not state.sealed
    assert state.holding_force_N == 0.0
    assert _forces(rig, context) == []


_LIMITED = SuctionConfig(max_pull_in_acceleration=30.0, max_pull_in_speed=None,
                         max_pull_acceleration=300.0)
_UNLIMITED = SuctionConfig(max_pull_in_speed=None, max_pull_acceleration=None)


def test_the_pull_is_limited_by_mass_until_the_target_touches_and_after() -> None:
    """The 0.2 kg box with the limits set: sealed 2 mm away, pulled at 30 m/s² (6 N, not
    half of 18.8 N); once it has touched the face, at most 300 m/s² (60 N: the full
    18.8 N binds first), also when drawn 2 mm away again."""
    rig = _build_unit_rig(_LIMITED)
    mass, full = 0.2, rig.suction.max_holding_force()
    context = _unit_context(rig, target="box", X_WT=_down_at([0, 0, _BOX_TOP + 0.002]))
    _update(rig, context)
    assert _state(rig, context).holding_force_N == pytest.approx(mass * 30.0)
    plant_context = rig.plant.GetMyContextFromRoot(context)
    for face_z, expected in ((_BOX_TOP - 1e-4, full), (_BOX_TOP + 0.002, 0.5 * full)):
        rig.plant.SetFreeBodyPose(plant_context, rig.tool, _X_WTool(rig.tip, _down_at(
            [0, 0, face_z])))
        _update(rig, context, n=1)
        assert _state(rig, context).holding_force_N == pytest.approx(expected, rel=0.01)
    light = _build_unit_rig(SuctionConfig(max_pull_in_acceleration=10.0,
                                          max_pull_acceleration=50.0))
    context = _unit_context(light, target="box", X_WT=_down_at([0, 0, _BOX_TOP - 1e-4]))
    _update(light, context)
    assert _state(light, context).holding_force_N == pytest.approx(mass * 50.0)


def test_the_pull_in_is_limited_to_a_closing_speed_until_the_target_touches() -> None:
    """The 0.2 kg box sealed 2 mm away with max_pull_in_speed 0.3 m/s at a 4 ms step: at
    rest, the pull is what closes it at 0.3 m/s in one step (15 N, under the full 18.8 N);
    closing at 0.2 m/s already, a third of that; at 0.3 m/s or faster, none; touching
    the face, the full pull."""
    rig = _build_unit_rig(SuctionConfig(max_pull_in_speed=0.3))
    mass, step = 0.2, rig.plant.time_step()
    context = _unit_context(rig, target="box", X_WT=_down_at([0, 0, _BOX_TOP + 0.002]))
    _update(rig, context)
    full = rig.suction.max_holding_force() * _state(rig, context).vacuum
    plant_context = rig.plant.GetMyContextFromRoot(context)
    box = rig.bodies["box"]
    for closing, expected in ((0.0, mass * 0.3 / step), (0.2, mass * 0.1 / step),
                              (0.3, 0.0), (0.5, 0.0)):
        rig.plant.SetFreeBodySpatialVelocity(plant_context, box,
                                             SpatialVelocity([0, 0, 0], [0, 0, closing]))
        force = _state(rig, context).holding_force_N
        assert force == pytest.approx(min(expected, 0.5 * full), abs=1e-9)
    rig.plant.SetFreeBodySpatialVelocity(plant_context, box, SpatialVelocity())
    rig.plant.SetFreeBodyPose(plant_context, rig.tool,
                              _X_WTool(rig.tip, _down_at([0, 0, _BOX_TOP - 1e-4])))
    _update(rig, context, n=1)
    assert _state(rig, context).holding_force_N == pytest.approx(
        rig.suction.max_holding_force(), rel=0.01)


def test_the_lip_moment_cap_is_the_unlimited_pulls() -> None:
    """With the holding limit binding (0.2 kg x 20 m/s² = 4 N of 18.8), a tilted box gets
    the lip moment the full pull caps (18.8 N x 10 mm), not the 4 N pull's."""
    rig = _build_unit_rig(SuctionConfig(max_pull_acceleration=20.0))
    context = _unit_context(rig, target="box", X_WT=_down_at([0, 0, _BOX_TOP - 1e-4]))
    _update(rig, context)
    assert _state(rig, context).holding_force_N == pytest.approx(0.2 * 20.0)
    plant_context = rig.plant.GetMyContextFromRoot(context)
    rig.plant.SetFreeBodyPose(plant_context, rig.bodies["box"], RigidTransform(
        RotationMatrix.MakeXRotation(math.radians(10.0)), [0, 0, 0]))
    tau_box, _ = _lip_couple(rig, context)
    vacuum = _state(rig, context).vacuum
    # The tilted box's seal point stands a little off the face (f(gap) just under 1).
    np.testing.assert_allclose(
        tau_box, [-rig.suction.max_holding_force() * vacuum * _CUP_RADIUS, 0, 0], rtol=0.02)
    assert np.linalg.norm(tau_box) > 4 * _state(rig, context).holding_force_N * _CUP_RADIUS


def _lip_couple(rig: _UnitRig, context: Context) -> tuple[np.ndarray, np.ndarray]:
    """(τ on the box, τ on the tool), world frame (N m)."""
    forces = _forces(rig, context)
    on_box = next(f for f in forces if f.body_index == rig.bodies["box"].index())
    on_tool = next(f for f in forces if f.body_index == rig.tool.index())
    return on_box.F_Bq_W.rotational(), on_tool.F_Bq_W.rotational()


def test_the_sealed_lip_turns_a_tilted_object_back_with_a_capped_moment(
        unit_rig: _UnitRig) -> None:
    """The 0.2 kg box sealed and touching, then tilted about x without a new seal update:
    the couple is -k θ x̂ with k = I (2π 20 Hz)², I the box's inertia about the seal point
    across the cup axis; past the cap it is the pull times the lip radius; a twist about
    the cup axis gets none; spinning across the axis is damped; the tool gets -τ."""
    rig = unit_rig
    context = _unit_context(rig, target="box", X_WT=_down_at([0, 0, _BOX_TOP - 1e-4]))
    _update(rig, context)
    plant_context = rig.plant.GetMyContextFromRoot(context)
    box = rig.bodies["box"]
    omega = 2.0 * math.pi * 20.0
    inertia = 0.2 * (0.06**2 + 0.04**2) / 12.0 + 0.2 * _BOX_TOP**2  # about the top centre
    tau_box, tau_tool = _lip_couple(rig, context)
    np.testing.assert_allclose(tau_box, 0.0, atol=1e-9)  # flat on the face: no moment

    def tilt(rotation: RotationMatrix) -> None:
        rig.plant.SetFreeBodyPose(plant_context, box, RigidTransform(rotation, [0, 0, 0]))

    tilt(RotationMatrix.MakeXRotation(math.radians(3.0)))
    tau_box, tau_tool = _lip_couple(rig, context)
    np.testing.assert_allclose(tau_box, [-inertia * omega**2 * math.radians(3.0), 0, 0],
                               rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(tau_tool, -tau_box, atol=1e-12)

    tilt(RotationMatrix.MakeXRotation(math.radians(10.0)))
    tau_box, _ = _lip_couple(rig, context)
    cap = _state(rig, context).holding_force_N * _CUP_RADIUS
    assert inertia * omega**2 * math.radians(10.0) > cap
    np.testing.assert_allclose(tau_box, [-cap, 0, 0], rtol=1e-6, atol=1e-9)

    tilt(RotationMatrix.MakeZRotation(math.radians(10.0)))
    np.testing.assert_allclose(_lip_couple(rig, context)[0], 0.0, atol=1e-9)

    tilt(RotationMatrix())
    rig.plant.SetFreeBodySpatialVelocity(plant_context, box,
                                         SpatialVelocity([0.5, 0, 2.0], [0, 0, 0]))
    tau_box, _ = _lip_couple(rig, context)
    np.testing.assert_allclose(tau_box, [-2 * 0.7 * omega * inertia * 0.5, 0, 0],
                               rtol=1e-6, atol=1e-9)


def test_the_lip_moment_needs_the_velocities_and_a_stable_frequency(
        unit_rig: _UnitRig) -> None:
    plant = MultibodyPlant(0.004)
    scene_graph = SceneGraph()
    plant.RegisterAsSourceForSceneGraph(scene_graph)
    _, tip = _add_tool(plant)
    _add_object(plant, "box", Box(0.05, 0.05, 0.05), 0.1)
    plant.Finalize()
    with pytest.raises(ValueError, match="lip_tilt_frequency_hz.*0.004"):
        SuctionGripper(plant, tip_frame=tip, config=SuctionConfig(lip_tilt_frequency_hz=40.0))
    SuctionGripper(plant, tip_frame=tip, config=SuctionConfig(lip_tilt_frequency_hz=40.0,
                                                              lip_tilt_damping_ratio=0.1))
    for bad in (SuctionConfig(lip_tilt_frequency_hz=0.0),
                SuctionConfig(lip_tilt_damping_ratio=-1.0)):
        with pytest.raises(ValueError, match="lip_tilt"):
            SuctionGripper(plant, tip_frame=tip, config=bad)

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.001), builder)
    tool, tip = _add_tool(plant)
    box = _add_object(plant, "box", Box(0.06, 0.06, 0.04), 0.2)
    plant.Finalize()
    suction = builder.AddSystem(SuctionGripper(plant, tip_frame=tip, config=SuctionConfig()))
    builder.Connect(scene_graph.get_query_output_port(), suction.query_object_input_port())
    builder.Connect(plant.get_body_poses_output_port(), suction.body_poses_input_port())
    builder.ExportInput(suction.vacuum_command_input_port(), "vacuum_command")
    rig = _UnitRig(builder.Build(), plant, suction, tool, tip, {"box": box})
    context = _unit_context(rig, target="box", X_WT=_down_at([0, 0, _BOX_TOP - 1e-4]))
    _update(rig, context)
    with pytest.raises(RuntimeError, match="body_spatial_velocities"):
        _forces(rig, context)


def test_vacuum_rises_and_decays_first_order(unit_rig: _UnitRig) -> None:
    config = unit_rig.suction.config()
    step = 1.0 - math.exp(-config.update_period_s / config.rise_time_s)
    context = _unit_context(unit_rig, target="box", X_WT=_down_at([0, 0, _BOX_TOP]))
    _update(unit_rig, context, n=1)
    assert _state(unit_rig, context).vacuum == pytest.approx(step)
    _update(unit_rig, context, n=59)
    unit_rig.diagram.get_input_port(0).FixValue(context, [2.0])  # Clipped to 1.
    _update(unit_rig, context, n=1)
    assert _state(unit_rig, context).vacuum == pytest.approx(1.0, abs=1e-4)
    unit_rig.diagram.get_input_port(0).FixValue(context, [0.0])
    _update(unit_rig, context, n=1)
    decay = math.exp(-config.update_period_s / config.decay_time_s)
    assert _state(unit_rig, context).vacuum == pytest.approx(decay, abs=1e-4)


@pytest.mark.parametrize("tilt_deg, sealed", [(15.0, True), (25.0, False)])
def test_tilt_limit(unit_rig: _UnitRig, tilt_deg: float, sealed: bool) -> None:
    context = _unit_context(
        unit_rig, target="box", X_WT=_down_at([0, 0, _BOX_TOP + 0.001], tilt_deg=tilt_deg)
    )
    _update(unit_rig, context)
    assert _state(unit_rig, context).sealed == sealed


@pytest.mark.parametrize(
    "p_xy, sealed",
    [
        ((0.0175, 0.0), True),  # Lip 2.5 mm inside the edge.
        ((0.030, 0.0), False),  # Centred on an edge.
        ((0.025, 0.0), False),  # Lip 5 mm over the edge.
        ((0.030, 0.030), False),  # Centred on a corner.
    ],
)
def test_no_seal_over_edges(unit_rig: _UnitRig, p_xy: tuple[float, float], sealed: bool) -> None:
    context = _unit_context(unit_rig, target="box", X_WT=_down_at([*p_xy, _BOX_TOP + 5e-4]))
    _update(unit_rig, context)
    assert _state(unit_rig, context).sealed == sealed
    assert (len(_forces(unit_rig, context)) > 0) == sealed


@pytest.mark.parametrize(
    "target, radius, sealed",
    [("thin", 0.008, False), ("r15", 0.015, False), ("mid", 0.025, True), ("drum", 0.04, True)],
)
def test_curvature_limit_on_lying_cylinders(
    unit_rig: _UnitRig, target: str, radius: float, sealed: bool
) -> None:
    context = _unit_context(unit_rig, target=target, X_WT=_down_at([0, 0, radius + 5e-4]))
    _update(unit_rig, context)
    assert _state(unit_rig, context).sealed == sealed


@pytest.mark.parametrize("target, radius, sealed", [("r15", 0.015, False), ("drum", 0.04, True)])
def test_curvature_rule_alone(target: str, radius: float, sealed: bool) -> None:
    """With the leakage rule disabled, R >= 2 x cup radius (20 mm) is still required."""
    rig = _build_unit_rig(SuctionConfig(max_rim_gap=1.0))
    context = _unit_context(rig, target=target, X_WT=_down_at([0, 0, radius + 5e-4]))
    _update(rig, context, n=2)
    assert _state(rig, context).sealed == sealed


def test_forces_and_moments_cancel(unit_rig: _UnitRig) -> None:
    X_WT = _down_at([0.004, 0.006, _BOX_TOP + 0.0015], tilt_deg=12.0)
    context = _unit_context(unit_rig, target="box", X_WT=X_WT)
    _update(unit_rig, context)
    forces = _forces(unit_rig, context)
    assert len(forces) == 2
    poses = unit_rig.plant.get_body_poses_output_port().Eval(
        unit_rig.plant.GetMyContextFromRoot(context)
    )
    net_f = np.zeros(3)
    net_m_Wo = np.zeros(3)
    for force in forces:
        p_WBq = poses[int(force.body_index)].multiply(force.p_BoBq_B)
        f = force.F_Bq_W.translational()
        net_f += f
        net_m_Wo += force.F_Bq_W.rotational() + np.cross(p_WBq, f)
    assert np.linalg.norm(forces[0].F_Bq_W.translational()) > 5.0
    np.testing.assert_allclose(net_f, 0.0, atol=1e-9)
    np.testing.assert_allclose(net_m_Wo, 0.0, atol=1e-9)
    # The pull is along the (tilted) cup axis, toward the cup.
    on_box = next(f for f in forces if f.body_index == unit_rig.bodies["box"].index())
    z_W = X_WT.rotation().col(2)
    f_box = on_box.F_Bq_W.translational()
    np.testing.assert_allclose(f_box / np.linalg.norm(f_box), -z_W, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# Simulation rig: tool on a PD-driven vertical prismatic joint above an object on the ground.

_FACE_START = 0.02  # Initial cup face height above the object's top face.
_APPROACH_GAP = 5e-4  # Cup face stops this far above the top face.


@dataclass
class _SimLog:
    t: np.ndarray
    gap: np.ndarray  # Cup face to object top face along world z (m).
    lateral: np.ndarray  # Horizontal offset of the object from the cup axis (m).
    object_z: np.ndarray
    sealed: np.ndarray
    vacuum: np.ndarray
    force: np.ndarray
    tilt_deg: np.ndarray  # Angle of the object's z axis from world z.


def _simulate(
    *, shape: Box | Cylinder, mass: float, height: float, off_time: float, end_time: float,
    time_step: float = 0.001, config: SuctionConfig | None = None,
    approach_gap: float = _APPROACH_GAP, rigid_cup: bool = False, lying: bool = False,
    offset_x: float = 0.0,
) -> _SimLog:
    """Approach (0-0.3 s), dwell, lift 10 cm (0.6-1.6 s), hold; vacuum off at off_time.
    The object's centre starts offset_x along world x from the cup axis."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(
            time_step=time_step,
            contact_model="hydroelastic_with_fallback",
            discrete_contact_approximation="sap",
        ),
        builder,
    )
    plant.RegisterCollisionGeometry(
        plant.world_body(),
        RigidTransform([0, 0, -0.05]),
        Box(0.5, 0.5, 0.1),
        "ground",
        _proximity(compliant=False),
    )
    tool, tip = _add_tool(plant, rigid_cup=rigid_cup)
    joint = plant.AddJoint(
        PrismaticJoint("tool_z", plant.world_frame(), tool.body_frame(), [0.0, 0.0, 1.0])
    )
    actuator = plant.AddJointActuator("tool_z", joint)
    actuator.set_controller_gains(PdControllerGains(p=2e4, d=300.0))
    plant.gravity_field().set_enabled(tool.model_instance(), False)
    obj = _add_object(plant, "object", shape, mass, lying=lying)
    plant.Finalize()

    # Desired tool body height: tip face is _CUP_LENGTH below the body origin.
    def z_tool(face_above_top: float) -> float:
        return height + face_above_top + _CUP_LENGTH

    times = [0.0, 0.3, 0.6, 1.6, end_time]
    heights = [_FACE_START, approach_gap, approach_gap, approach_gap + 0.1, approach_gap + 0.1]
    trajectory = PiecewisePolynomial.FirstOrderHold(times, [[z_tool(h) for h in heights]])
    source = builder.AddSystem(TrajectorySource(trajectory, output_derivative_order=1))
    builder.Connect(
        source.get_output_port(), plant.get_desired_state_input_port(tool.model_instance())
    )

    suction = builder.AddSystem(
        SuctionGripper(plant, tip_frame=tip, config=config or SuctionConfig()))
    connect_suction_inputs(builder, suction, plant, scene_graph)
    builder.Connect(
        suction.spatial_forces_output_port(), plant.get_applied_spatial_force_input_port()
    )
    builder.ExportInput(suction.vacuum_command_input_port(), "vacuum_command")
    diagram = builder.Build()

    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyContextFromRoot(context)
    suction_context = suction.GetMyContextFromRoot(context)
    joint.set_translation(plant_context, z_tool(_FACE_START))
    plant.SetFreeBodyPose(plant_context, obj, RigidTransform([offset_x, 0, 0.5 * height]))
    diagram.get_input_port(0).FixValue(context, [1.0])

    simulator = Simulator(diagram, context)
    rows = []
    dt = 0.005
    for k in range(1, int(round(end_time / dt)) + 1):
        t = k * dt
        if abs(t - off_time) < 0.5 * dt:
            diagram.get_input_port(0).FixValue(context, [0.0])
        simulator.AdvanceTo(t)
        X_WO = plant.EvalBodyPoseInWorld(plant_context, obj)
        X_WT = tip.CalcPoseInWorld(plant_context)
        state: SuctionState = suction.suction_state_output_port().Eval(suction_context)
        p_WO = X_WO.translation()
        rows.append(
            (
                t,
                X_WT.translation()[2] - (p_WO[2] + 0.5 * height),
                np.linalg.norm(p_WO[:2] - X_WT.translation()[:2] - [offset_x, 0.0]),
                p_WO[2],
                state.sealed,
                state.vacuum,
                state.holding_force_N,
                math.degrees(math.acos(min(1.0, X_WO.rotation().matrix()[2, 2]))),
            )
        )
    columns = list(zip(*rows, strict=True))
    return _SimLog(*(np.array(c) for c in columns))


@pytest.fixture(scope="module")
def lift_log() -> _SimLog:
    """100 g standing cylinder (r 20 mm, h 50 mm): lift, hold 5 s, vacuum off at 6.6 s."""
    return _simulate(shape=Cylinder(0.02, 0.05), mass=0.1, height=0.05, off_time=6.6, end_time=7.0)


def test_lifts_and_holds_light_cylinder(lift_log: _SimLog) -> None:
    log = lift_log
    lifted = log.t >= 1.6
    held = lifted & (log.t < 6.6)
    # The tool rose 10 cm, and the object with it.
    assert np.all(log.object_z[held] > 0.025 + 0.095)
    assert np.all(log.sealed[held])
    assert np.all(np.abs(log.gap[held]) < 0.003)
    assert np.all(log.lateral[held] < 0.003)
    # Held at contact: full vacuum and full pull (contact with the cup pushes back).
    assert np.all(log.vacuum[held] > 0.99)
    t_seal = log.t[np.argmax(log.sealed)]
    t_hold = log.t[np.argmax(log.force > 0.1 * _G * 2)]
    print(
        f"\nseal at t={t_seal:.3f} s (gap then {log.gap[np.argmax(log.sealed)] * 1e3:.2f} mm), "
        f"force > 2x weight at t={t_hold:.3f} s, holding force {np.median(log.force[held]):.2f} N"
    )
    assert t_seal < 0.3 and t_hold < 0.45


def test_releases_after_vacuum_off(lift_log: _SimLog) -> None:
    log = lift_log
    after = log.t > 6.6
    separated = after & (log.gap > 0.01)
    assert np.any(separated)
    t_release = log.t[np.argmax(separated)] - 6.6
    print(f"\nseparated by 1 cm {t_release:.3f} s after vacuum off")
    assert t_release < 0.3
    assert log.force[-1] < 1e-3


@pytest.mark.parametrize("mass", [0.017, 0.005])
@pytest.mark.parametrize("limit", ["acceleration", "speed", None])
def test_a_light_box_sealed_short_of_the_face_is_drawn_in_and_held_at_the_face(
        limit: str | None, mass: float) -> None:
    """A 17 g (5 g) box sealed 3 mm below a rigid cup, at the station's 4 ms plant step.
    Unlimited, the full pull is an explicit impulse of metres per second a step, and
    the box ends millimetres inside the cup. Limited to a closing speed of 0.3 m/s (the
    default) or its mass times 30 m/s² until it has touched the face, and to 300 m/s²
    after, it comes to the face and rests there."""
    limited = limit is not None
    config = {"acceleration": _LIMITED, None: _UNLIMITED, "speed": SuctionConfig()}[limit]
    log = _simulate(shape=Box(0.068, 0.048, 0.034), mass=mass, height=0.034, off_time=-1.0,
                    end_time=2.0, time_step=0.004, config=config, approach_gap=0.003,
                    rigid_cup=True)
    drawn = log.t >= 0.45
    deepest = -np.min(log.gap[drawn])  # how far the box's face went inside the cup (m)
    print(f"\nlimit {limit}, {mass * 1e3:.0f} g: deepest {deepest * 1e3:.2f} mm inside "
          f"the cup face")
    if not limited:
        assert deepest > 0.002
        return
    assert deepest < 0.001
    assert np.all(log.sealed[drawn])
    assert np.all(log.object_z[log.t >= 1.6] > 0.017 + 0.095)  # lifted with the cup
    # Seated at the face, the pull is the cap: its mass x 300 m/s^2, far over its weight.
    assert np.median(log.force[log.t >= 1.6]) == pytest.approx(mass * 300.0, rel=0.01)


@pytest.mark.parametrize("lip_moment, mass, offset, held", [
    (True, 0.3, 0.045, True), (False, 0.3, 0.045, False), (True, 0.6, 0.055, False)])
def test_an_off_centre_lying_cylinder_is_held_by_the_lip_moment_up_to_its_cap(
        lip_moment: bool, mass: float, offset: float, held: bool) -> None:
    """A lying cylinder (r 25 mm, 14 cm) sealed on its side 45 mm from its centre, under the
    rigid cup at 4 ms. Its weight's moment (0.13 N m) is within the lip's cap (18.8 N x
    10 mm = 0.19 N m): with the lip moment it is lifted level, without it the line
    contact lets it tip past the seal limit and it drops. At 0.6 kg and 55 mm (0.32 N m)
    the lip peels and it drops either way."""
    config = SuctionConfig(lip_tilt_frequency_hz=20.0 if lip_moment else None)
    log = _simulate(shape=Cylinder(0.025, 0.14), mass=mass, height=0.05, off_time=-1.0,
                    end_time=2.0, time_step=0.004, config=config, rigid_cup=True, lying=True,
                    offset_x=offset)
    lifted = log.t >= 1.6
    print(f"\nlip moment {lip_moment}, {mass * 1e3:.0f} g at {offset * 1e3:.0f} mm: tilted at most "
          f"{np.max(log.tilt_deg):.1f} deg, sealed at the end {log.sealed[-1]}, height at the end "
          f"{log.object_z[-1] * 1e3:.0f} mm")
    if held:
        assert np.all(log.sealed[lifted])
        assert np.all(log.object_z[lifted] > 0.025 + 0.095)
        assert np.max(log.tilt_deg) < 5.0
    else:
        assert np.max(log.tilt_deg) > 10.0
        assert not log.sealed[-1]
        assert log.object_z[-1] < 0.03  # back on the ground


def test_does_not_lift_heavy_object() -> None:
    """A 2.5 kg box weighs 24.5 N, more than the 18.8 N the cup can pull."""
    log = _simulate(shape=Box(0.08, 0.08, 0.08), mass=2.5, height=0.08, off_time=-1.0, end_time=1.8)
    assert np.any(log.sealed)  # It did seal on the top face before the lift.
    assert np.max(np.abs(log.object_z - 0.04)) < 0.002
    assert log.gap[-1] > 0.09
    assert log.force[-1] == 0.0


def test_objects_heavier_than_half_the_cups_pull_are_warned():
    config = SuctionConfig()  # 20 mm at 60 kPa: 18.8 N, so 0.96 kg with the margin of 2
    assert heavy_objects_warning(config, [0.02, 0.15, 0.9]) is None
    warning = heavy_objects_warning(config, [0.15, 1.2, 2.0])
    assert warning.startswith("suction: 2 of 3 objects") and "2.00 kg" in warning
    assert "18.8 N" in warning
    # A stronger vacuum holds them.
    stronger = SuctionConfig(cup_diameter=0.04, vacuum_kpa=80.0)
    assert heavy_objects_warning(stronger, [0.15, 1.2, 2.0]) is None
