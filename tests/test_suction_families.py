"""The gripper's seal rules on every object family (SealTester on a virtual cup)."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder

from station import shapes, suction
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


def _tester_on(spec, X_WO: RigidTransform | None = None, *, make_tester=None):
    """(tester, query) for one object welded at X_WO (default: the identity); the tester
    is ``make_tester(geometry_to_body)`` if given, else the gripper's own."""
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
    if make_tester is None:
        return SealTester(CONFIG, geometry_to_body=geometry_to_body), query
    return make_tester(geometry_to_body), query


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


def test_a_lying_jar_seals_wherever_the_cup_sits_on_its_facets():
    # A procedural jar is a 20-sided solid of revolution: its facet normals jump 18
    # degrees at every edge. Lying with a radius well over the cup's minimum (20 mm), its
    # top seals wherever the cup sits across those edges, as a smooth jar would; judged
    # by facet normals, the cup failed whenever its lip reached two facets over.
    mesh = shapes.procedural_mesh("jar", size_m=0.1, rng=np.random.default_rng(0))
    vertices = np.asarray(mesh.vertices)
    radius = float(np.max(np.hypot(vertices[:, 0], vertices[:, 1])))
    assert radius > 0.03
    spec = _mesh_spec(mesh, "jar")
    lying = RigidTransform(RotationMatrix.MakeXRotation(np.pi / 2))  # axis along world -y
    tester, query = _tester_on(spec, lying)
    middle_y = -0.5 * float(mesh.bounds[0][2] + mesh.bounds[1][2])
    facet = 2 * radius * np.sin(np.pi / 20)
    sealed = []
    for x in np.arange(-facet, facet, 0.0005):  # across the top, over two facet edges
        p_W = np.array([x, middle_y, 0.0])
        sealed.append(tester.seal_at(query, _cup_above([x, middle_y, _top_at(query, p_W)])).sealed)
    assert all(sealed), f"{sealed.count(False)} of {len(sealed)} positions failed"


def test_a_mesh_still_fails_on_its_edges_and_tight_curves():
    box = shapes.procedural_mesh("bevelled_box", size_m=0.08, rng=np.random.default_rng(1))
    spec = _mesh_spec(box, "bevelled")
    tester, query = _tester_on(spec)
    top = float(box.bounds[1][2])
    corner = box.bounds[1][:2]
    assert tester.seal_at(query, _cup_above([0.0, 0.0, top])).sealed
    assert not tester.seal_at(query, _cup_above([corner[0] - 0.004, 0.0, top])).sealed
    assert not tester.seal_at(query, _cup_above([*(corner - 0.004), top])).sealed
    # A narrow bottle lying (a 12-18 mm body for a 10 mm cup): too tight, from the points.
    bottle = shapes.procedural_mesh("bottle", size_m=0.04, rng=np.random.default_rng(0))
    lying = RigidTransform(RotationMatrix.MakeXRotation(np.pi / 2))
    tester, query = _tester_on(_mesh_spec(bottle, "narrow"), lying)
    for x in np.arange(-0.003, 0.003, 0.001):
        p_W = np.array([x, -0.01, 0.0])
        assert not tester.seal_at(query, _cup_above([x, -0.01, _top_at(query, p_W)])).sealed


@pytest.mark.parametrize("radius", [0.015, 0.02, 0.05])
def test_points_curvature_radius_is_exact_on_spheres_and_cylinders(radius):
    rho = 0.01
    angles = 2 * np.pi * np.arange(8) / 8
    lip = np.stack([rho * np.cos(angles), rho * np.sin(angles)], axis=1)
    # A sphere and a cylinder (axis along x) of that radius, their top at the origin.
    sphere = -(radius - np.sqrt(radius**2 - np.sum(lip**2, axis=1)))
    cylinder = -(radius - np.sqrt(radius**2 - lip[:, 1] ** 2))
    cup = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0.0, 0.0, 0.001])  # +z down
    for height in (sphere, cylinder):
        points = np.vstack([[0.0, 0.0, 0.0], np.column_stack([lip, height])])
        assert suction.points_curvature_radius(points, cup) == pytest.approx(radius, rel=0.03)
    flat = np.vstack([[0.0, 0.0, 0.0], np.column_stack([lip, np.zeros(8)])])
    assert suction.points_curvature_radius(flat, cup) == float("inf")


def test_an_ellipsoid_seals_everywhere_on_its_gently_curved_top():
    """Drake's distance to an ellipsoid is inexact by ~0.1 mm near its surface: the seal
    test's rays must still hit it (they used to step back and forth across the surface
    and miss, leaving holes in an ellipsoid's seals and labels)."""
    axes = np.array([0.038, 0.0365, 0.0217])
    tester, query = _tester_on(EllipsoidSpec("egg", tuple(axes), 0.05, RGBA))
    sealed = []
    for x in np.linspace(-0.012, 0.012, 7):
        for y in np.linspace(-0.012, 0.012, 7):
            z = axes[2] * np.sqrt(1.0 - (x / axes[0])**2 - (y / axes[1])**2)
            n = np.array([x, y, z]) / axes**2
            sealed.append(tester.seal_at(query, _cup_above([x, y, z], axis_W=-n)).sealed)
    # Radii of curvature 50-67 mm there, tilts under 20 degrees: every cup seals.
    assert all(sealed), f"{sealed.count(False)} of {len(sealed)} cups did not seal"


def _strict_seals(spec, p_W) -> bool:
    strict = suction.strict_seal_config(CONFIG, lip_margin_m=0.0015)
    tester, query = _tester_on(
        spec, make_tester=lambda g: SealTester(strict, geometry_to_body=g))
    return tester.seal_at(query, _cup_above(p_W)).sealed


@pytest.mark.parametrize(("radius", "gripper", "strict"), [
    (0.022, False, False),  # the gripper's rim gap fails: so must the margins'
    (0.025, True, False),  # sealed, but within the 10% rim-gap margin
    (0.028, True, True),  # sealed with room: the wider lip must not reject it
    (0.032, True, True),
])
def test_the_strict_rules_keep_balls_the_cup_seals_with_room(radius, gripper, strict):
    """The margins' wider lip is for edges: on a smooth ball its rim-gap limit follows the
    real cup, so only the 10% rim-gap margin separates the two rules (it once rejected
    every ball under 34 mm radius, where the gripper seals from 23.5 mm)."""
    ball = EllipsoidSpec("ball", (radius,) * 3, 0.1, RGBA, family="sphere")
    assert _seals(ball, [0.0, 0.0, radius]) is gripper
    assert _strict_seals(ball, [0.0, 0.0, radius]) is strict


def test_the_strict_rules_still_keep_clear_of_an_edge():
    """A cup 10.8 mm from a box's edge seals (its lip is 10 mm), but the margins' lip
    (11.5 mm) overhangs the edge: no label there."""
    box = BoxSpec("box", (0.06, 0.05, 0.04), 0.1, RGBA)
    p_W = [0.03 - 0.0108, 0.0, 0.02]
    assert _seals(box, p_W)
    assert not _strict_seals(box, p_W)


def test_a_puck_seals_on_its_flat_top_and_not_on_a_corner():
    puck = shapes.procedural_mesh("puck", size_m=0.06, rng=np.random.default_rng(2))
    tester, query = _tester_on(_mesh_spec(puck, "puck"))
    top = float(puck.bounds[1][2])
    assert tester.seal_at(query, _cup_above([0.0, 0.0, top])).sealed
    # Centred on a corner: half the lip hangs over the edge.
    assert not tester.seal_at(query, _cup_above([float(puck.bounds[1][0]), 0.0, top])).sealed


def test_the_labels_keep_a_curvature_margin_on_lying_cylinders():
    """The labels ask 10% over the cup's curvature limit, as the station's seal check does:
    a 21 mm cylinder lying down seals, but no label marks it (a network cannot tell it from
    the 19 mm one that does not); 23 mm is labelled."""
    from station.datagen.labels import LabelParams
    from station.datagen.physics_labels import label_tester

    lying = RigidTransform(RotationMatrix.MakeYRotation(np.pi / 2))
    for radius, labelled in ((0.021, False), (0.023, True)):
        spec = CylinderSpec("can", radius, 0.1, 0.1, RGBA)
        cup = _cup_above([0.0, 0.0, radius])
        gripper, query = _tester_on(spec, lying)
        assert gripper.seal_at(query, cup).sealed
        labels, query = _tester_on(spec, lying, make_tester=lambda g: label_tester(
            CONFIG, LabelParams.from_suction(CONFIG), g))
        assert labels.seal_at(query, cup).sealed is labelled


@pytest.mark.parametrize("radius", [0.021, 0.0228, 0.0240, 0.026, 0.032])
def test_the_detectors_predicted_lip_gap_agrees_with_the_rim_test_on_balls(radius):
    # perception's seal check predicts the rim test's gap from the two curvatures it fits
    # to the depth; on a ball (both curvatures 1/radius) the rim test seals exactly
    # where that gap is within max_rim_gap (about 23.4 mm for the 20 mm cup).
    from perception.seal_check import lip_gap

    gap = lip_gap(-1 / radius, -1 / radius, radius_m=CONFIG.cup_diameter / 2,
                  lip_samples=CONFIG.rim_samples)
    ball = EllipsoidSpec("ball", (radius,) * 3, 0.1, RGBA, family="sphere")
    assert _seals(ball, [0.0, 0.0, radius]) is (gap <= CONFIG.max_rim_gap)
