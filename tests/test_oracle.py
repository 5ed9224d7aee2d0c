"""OracleCandidates alone: exposed, sealable upward faces of hand-placed cylinders."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from station.bins import bin_region
from station.build import build_station
from station.objects import CylinderSpec
from station.oracle import OracleCandidates, face_candidates, side_seals
from station.scenario import load_scenario
from station.suction import SuctionConfig
from tests.conftest import CYLINDERS

FLOOR_Z = 0.01  # The tote's inner floor.


@pytest.fixture(scope="module")
def scene():
    scenario = load_scenario(CYLINDERS)
    scenario.clutter.count = 4
    station = build_station(scenario)
    oracle = OracleCandidates(station.plant(), bodies=station.handles.cylinder_bodies,
                              suction=scenario.suction,
                              region=bin_region(scenario.bin))
    return station, oracle


def _candidates(scene, poses: list[RigidTransform]):
    """Places the four cylinders at the given poses and evaluates the oracle."""
    station, oracle = scene
    context = station.CreateDefaultContext()
    plant = station.plant()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    for body, X_WO in zip(station.handles.cylinder_bodies, poses, strict=True):
        plant.SetFreeBodyPose(plant_context, body, X_WO)
    oracle_context = oracle.CreateDefaultContext()
    oracle.query_object_input_port().FixValue(
        oracle_context, station.GetOutputPort("query_object").Eval(context))
    oracle.body_poses_input_port().FixValue(
        oracle_context, station.GetOutputPort("plant.body_poses").Eval(context))
    return oracle.candidates_output_port().Eval(oracle_context)


def _standing(spec: CylinderSpec, x: float, y: float, z_bottom: float = FLOOR_Z):
    return RigidTransform([x, y, z_bottom + spec.length / 2])


def _lying(spec: CylinderSpec, x: float, y: float, yaw: float = 0.0):
    return RigidTransform(RollPitchYaw(np.pi / 2, 0, yaw), [x, y, FLOOR_Z + spec.radius])


def _far(i: int):
    return RigidTransform([2.0 + i, 2.0, 0.5])  # Out of the way, off the table.


def test_standing_cylinder_gives_its_top_face(scene):
    station, _ = scene
    spec = station.handles.cylinders[0]
    candidates = _candidates(scene, [_standing(spec, 0.30, 0.0), _far(1), _far(2), _far(3)])
    assert len(candidates) == 1
    np.testing.assert_allclose(candidates[0].p_W, [0.30, 0.0, FLOOR_Z + spec.length], atol=1e-9)
    np.testing.assert_allclose(candidates[0].n_W, [0, 0, 1], atol=1e-9)


def test_covered_cylinder_gives_nothing(scene):
    station, _ = scene
    low, high = station.handles.cylinders[0], station.handles.cylinders[1]
    top_of_low = FLOOR_Z + low.length
    poses = [_standing(low, 0.30, 0.0),
             RigidTransform(RollPitchYaw(np.pi / 2, 0, 0), [0.30, 0.0, top_of_low + high.radius]),
             _far(2), _far(3)]
    candidates = _candidates(scene, poses)
    # Only the covering cylinder's side (if it seals) can be offered, never the covered top.
    assert all(c.p_W[2] > top_of_low + high.radius for c in candidates)


def test_a_top_under_an_overhang_is_sealable_but_not_offered(scene):
    station, oracle = scene
    low, high = station.handles.cylinders[0], station.handles.cylinders[1]
    top_of_low = FLOOR_Z + low.length
    context = station.CreateDefaultContext()
    plant = station.plant()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    # A lying cylinder held 3 cm over the standing one's top: the cup could seal there,
    # but its approach is blocked.
    poses = [_standing(low, 0.30, 0.0),
             RigidTransform(RollPitchYaw(np.pi / 2, 0, 0),
                            [0.30, 0.0, top_of_low + 0.03 + high.radius]),
             _standing(station.handles.cylinders[2], 0.22, 0.09), _far(3)]
    for body, X_WO in zip(station.handles.cylinder_bodies, poses, strict=True):
        plant.SetFreeBodyPose(plant_context, body, X_WO)
    query = station.GetOutputPort("query_object").Eval(context)
    body_poses = station.GetOutputPort("plant.body_poses").Eval(context)
    index = [int(b.index()) for b in station.handles.cylinder_bodies]
    offered = oracle.offered_bodies(query, body_poses)
    assert index[0] in oracle.sealable_bodies(query, body_poses)
    assert index[0] not in offered
    assert index[2] in offered  # Standing alone in the tote.
    assert index[3] not in offered  # Outside the tote.
    by_body = oracle.candidates_by_body(query, body_poses)
    assert set(by_body) == offered
    for candidate in by_body[index[2]]:  # On the standing one's top face.
        assert np.hypot(*(candidate.p_W[:2] - [0.22, 0.09])) < station.handles.cylinders[2].radius


def test_tilted_cylinder_gives_nothing_for_a_vertical_approach(scene):
    station, _ = scene
    tilted = RigidTransform(RollPitchYaw(np.radians(45), 0, 0), [0.30, 0.0, 0.06])
    assert _candidates(scene, [tilted, _far(1), _far(2), _far(3)]) == []


def test_best_first_by_height(scene):
    station, _ = scene
    specs = station.handles.cylinders
    poses = [_standing(specs[0], 0.25, -0.08), _standing(specs[1], 0.35, 0.08), _far(2), _far(3)]
    candidates = _candidates(scene, poses)
    heights = [c.p_W[2] for c in candidates]
    assert len(candidates) == 2 and heights == sorted(heights, reverse=True)


def test_side_seal_follows_the_suction_model():
    config = SuctionConfig()
    assert not side_seals(cylinder_radius=0.008, config=config)
    assert side_seals(cylinder_radius=0.03, config=config)
    assert not side_seals(cylinder_radius=0.03, config=SuctionConfig(max_rim_gap=0.0005))


def test_lying_cylinder_offers_the_top_of_its_side():
    spec = CylinderSpec(name="c", radius=0.03, length=0.1, mass=0.1, rgba=(1, 1, 1, 1))
    faces = face_candidates(spec, _lying(spec, 0.3, 0.0), config=SuctionConfig())
    assert [face for _, _, face in faces] == ["side"]
    np.testing.assert_allclose(faces[0][0], [0.3, 0.0, FLOOR_Z + 2 * spec.radius], atol=1e-9)
