"""The gripper's seal rules on every object family (SealTester on a virtual cup)."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder

from station import shapes
from station.objects import (
    BoxSpec,
    CapsuleSpec,
    CylinderSpec,
    EllipsoidSpec,
    MeshSpec,
    object_sdf,
)
from station.suction import SealTester, SuctionConfig

CONFIG = SuctionConfig()  # a 20 mm cup
RGBA = (0.5, 0.5, 0.5, 1.0)


def _mesh_spec(mesh, name: str) -> MeshSpec:
    _, inertia = shapes.mass_properties(mesh, mass_kg=0.1)
    path = str(shapes.mesh_file(mesh, name=name))
    return MeshSpec(name=name, family="mesh", kind=name, path=path,
                    inertia=tuple(map(tuple, inertia)), radius=shapes.bounding_radius(mesh),
                    extents=tuple(mesh.extents), mass=0.1, rgba=RGBA)


def _tester_on(spec, X_WO: RigidTransform | None = None):
    """(tester, query) for one object welded at X_WO (default: the identity)."""
    X_WO = X_WO or RigidTransform()
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.001)
    (instance,) = Parser(plant).AddModelsFromString(object_sdf(spec, friction=0.6), "sdf")
    body = plant.GetBodyByName(spec.name, instance)
    plant.WeldFrames(plant.world_frame(), body.body_frame(), X_WO)
    plant.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    geometry_to_body = {g: int(body.index()) for g in plant.GetCollisionGeometriesForBody(body)}
    return SealTester(CONFIG, geometry_to_body=geometry_to_body), query


def _cup_above(p_W, *, axis_W=(0.0, 0.0, -1.0), gap: float = 0.001) -> RigidTransform:
    """A cup whose face is ``gap`` short of p_W, pointing along axis_W."""
    z = np.asarray(axis_W, dtype=float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = RotationMatrix(np.column_stack([x, np.cross(z, x), z]))
    return RigidTransform(R, np.asarray(p_W, dtype=float) - gap * z)


def _seals(spec, p_W, **kwargs) -> bool:
    tester, query = _tester_on(spec)
    return tester.seal_at(query, _cup_above(p_W, **kwargs)).sealed


def test_a_flat_box_face_seals():
    box = BoxSpec("box", (0.06, 0.05, 0.04), 0.1, RGBA)
    assert _seals(box, [0.0, 0.0, 0.02])


def test_a_box_edge_or_corner_does_not_seal():
    box = BoxSpec("box", (0.06, 0.05, 0.04), 0.1, RGBA)
    assert not _seals(box, [0.03, 0.0, 0.02])  # centred on the top edge
    assert not _seals(box, [0.03, 0.025, 0.02])  # on the corner
    # Across the edge at 45 degrees: the lip straddles two faces.
    assert not _seals(box, [0.03, 0.0, 0.02], axis_W=(-1.0, 0.0, -1.0))


@pytest.mark.parametrize(("radius", "seals"), [(0.012, False), (0.018, False), (0.06, True)])
def test_a_sphere_seals_only_when_well_larger_than_the_cup(radius, seals):
    sphere = EllipsoidSpec("ball", (radius,) * 3, 0.1, RGBA, family="sphere")
    assert _seals(sphere, [0.0, 0.0, radius]) is seals


def test_an_ellipsoid_seals_on_its_flat_side_not_its_tip():
    ellipsoid = EllipsoidSpec("egg", (0.02, 0.05, 0.08), 0.1, RGBA)
    assert not _seals(ellipsoid, [0.0, 0.0, 0.08])  # the pointed end
    # Along the longest and middle axes the surface is flat enough.
    assert _seals(ellipsoid, [0.02, 0.0, 0.0], axis_W=(-1.0, 0.0, 0.0))


def test_a_cylinder_and_capsule_side_seal_by_radius():
    lying = RigidTransform(RotationMatrix.MakeXRotation(np.pi / 2))
    for radius, seals in ((0.012, False), (0.04, True)):
        for spec in (CylinderSpec("can", radius, 0.10, 0.1, RGBA),
                     CapsuleSpec("pill", radius, 0.10, 0.1, RGBA)):
            tester, query = _tester_on(spec, lying)
            assert tester.seal_at(query, _cup_above([0.0, 0.0, radius])).sealed is seals


@pytest.mark.parametrize(("size_m", "seals"), [(0.04, False), (0.24, True)])
def test_a_bottle_side_seals_or_not_by_its_radius(size_m, seals):
    # A bottle lying on its side: its body radius (0.3-0.45 of its height) against the
    # cup's: 12-18 mm is too tight for a 10 mm cup, 72-108 mm is nearly flat to it.
    mesh = shapes.procedural_mesh("bottle", size_m=size_m, rng=np.random.default_rng(0))
    spec = _mesh_spec(mesh, f"bottle_{size_m}")
    lying = RigidTransform(RotationMatrix.MakeXRotation(np.pi / 2))  # axis along world y
    tester, query = _tester_on(spec, lying)
    # The widest point of the body, seen from above: the body's radius in x at z = 0.
    vertices = np.asarray(mesh.vertices)
    body_radius = float(np.max(np.hypot(vertices[:, 0], vertices[:, 1])))
    # Where along the axis the body is widest (the lower part of the bottle).
    z_widest = float(vertices[np.argmax(np.hypot(vertices[:, 0], vertices[:, 1])), 2])
    p_W = lying @ np.array([0.0, body_radius, z_widest])  # the top line of the lying body
    hit = tester.seal_at(query, _cup_above([0.0, p_W[1], _top_at(query, p_W)]))
    assert hit.sealed is seals, f"body radius {body_radius:.3f} m"


def _top_at(query, p_W) -> float:
    """The height of the surface straight below p_W + 5 cm (by signed distance)."""
    start = np.array([p_W[0], p_W[1], p_W[2] + 0.05])
    (result,) = query.ComputeSignedDistanceToPoint(start, 1.0)
    return float(start[2] - result.distance)


def test_a_mesh_face_seals():
    mesh = shapes.example_mesh()  # the widget: a flat-topped puck
    spec = _mesh_spec(mesh, "widget")
    top = float(mesh.bounds[1][2])
    assert _seals(spec, [0.0, 0.0, top])
    assert not _seals(spec, [0.0, 0.0, top + 0.01])  # out of the seal distance
