"""Procedural and user meshes: closed, convex, centred, right mass properties, loadable by Drake."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import trimesh
from pydrake.geometry import QueryObject
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder

from station import shapes
from station.checks import ConfigProblem

HAVE_SCIPY = importlib.util.find_spec("scipy") is not None


def assert_convex(mesh: trimesh.Trimesh, tol: float = 1e-9) -> None:
    """Every vertex lies behind every face plane (trimesh's is_convex needs scipy)."""
    vertices = np.asarray(mesh.vertices)
    normals = np.asarray(mesh.face_normals)
    origins = vertices[mesh.faces[:, 0]]
    heights = np.einsum("fk,fvk->fv", normals, vertices[None, :, :] - origins[:, None, :])
    assert heights.max() <= tol * max(1.0, float(np.ptp(vertices))), heights.max()
    if HAVE_SCIPY:
        assert mesh.is_convex


@pytest.mark.parametrize("kind", shapes.PROCEDURAL_KINDS)
def test_procedural_mesh_is_closed_convex_centred_and_sized(kind):
    size = 0.08
    for seed in range(5):
        mesh = shapes.procedural_mesh(kind, size_m=size, rng=np.random.default_rng(seed))
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0
        assert_convex(mesh)
        assert len(mesh.faces) < 400
        np.testing.assert_allclose(mesh.center_mass, 0.0, atol=1e-9)
        height = float(np.ptp(mesh.vertices[:, 2]))
        if kind == "jar":
            assert 0.6 * size - 1e-9 <= height <= 1.0 * size + 1e-9
        elif kind == "puck":
            assert 0.2 * size - 1e-9 <= height <= 0.45 * size + 1e-9
            across = 2 * np.hypot(mesh.vertices[:, 0], mesh.vertices[:, 1]).max()
            assert across == pytest.approx(size, rel=1e-6)  # across the corners
        else:
            assert height == pytest.approx(size, rel=1e-6)
            # The long axis is z.
            assert np.ptp(mesh.vertices[:, 0]) <= height + 1e-9
            assert np.ptp(mesh.vertices[:, 1]) <= height + 1e-9
        assert 0 < shapes.bounding_radius(mesh) < size


@pytest.mark.parametrize("kind", shapes.PROCEDURAL_KINDS)
def test_procedural_mesh_is_deterministic_for_a_seed(kind):
    a = shapes.procedural_mesh(kind, size_m=0.05, rng=np.random.default_rng(7))
    b = shapes.procedural_mesh(kind, size_m=0.05, rng=np.random.default_rng(7))
    c = shapes.procedural_mesh(kind, size_m=0.05, rng=np.random.default_rng(8))
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


def test_procedural_mesh_rejects_bad_arguments():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="unknown procedural kind"):
        shapes.procedural_mesh("teapot", size_m=0.05, rng=rng)
    for size in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="size_m"):
            shapes.procedural_mesh("jar", size_m=size, rng=rng)


def test_mass_properties_match_an_analytic_box():
    a, b, c, mass = 0.04, 0.06, 0.1, 0.3
    box = trimesh.creation.box((a, b, c))
    box.apply_translation([0.01, -0.02, 0.03])
    p_BoBcm, I_Bcm = shapes.mass_properties(box, mass_kg=mass)
    np.testing.assert_allclose(p_BoBcm, [0.01, -0.02, 0.03], atol=1e-12)
    expected = mass / 12 * np.diag([b**2 + c**2, a**2 + c**2, a**2 + b**2])
    np.testing.assert_allclose(I_Bcm, expected, rtol=0.02, atol=1e-12)


def test_mass_properties_match_an_analytic_cylinder():
    r, h, mass = 0.03, 0.1, 0.2
    cylinder = trimesh.creation.cylinder(radius=r, height=h, sections=128)
    p_BoBcm, I_Bcm = shapes.mass_properties(cylinder, mass_kg=mass)
    np.testing.assert_allclose(p_BoBcm, 0.0, atol=1e-12)
    lateral = mass * (3 * r**2 + h**2) / 12
    expected = np.diag([lateral, lateral, mass * r**2 / 2])
    np.testing.assert_allclose(I_Bcm, expected, rtol=0.02, atol=1e-12)


def test_load_user_mesh_scales_and_recentres(tmp_path):
    box = trimesh.creation.box((1.0, 2.0, 3.0))
    box.apply_translation([5.0, 0.0, 0.0])
    path = tmp_path / "box.stl"
    box.export(path)
    mesh = shapes.load_user_mesh(path, scale=0.01)
    np.testing.assert_allclose(mesh.extents, [0.01, 0.02, 0.03], rtol=1e-9)
    np.testing.assert_allclose(mesh.center_mass, 0.0, atol=1e-12)
    assert mesh.volume > 0


def one_line_problem(excinfo, key: str) -> str:
    problem = excinfo.value
    assert isinstance(problem, ConfigProblem)
    assert problem.key == key
    assert "\n" not in str(problem)
    return problem.message


def test_load_user_mesh_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigProblem) as e:
        shapes.load_user_mesh(tmp_path / "missing.obj", scale=1.0)
    assert one_line_problem(e, "file").startswith("file not found: ")

    empty = tmp_path / "empty.obj"
    empty.write_text("")
    with pytest.raises(ConfigProblem) as e:
        shapes.load_user_mesh(empty, scale=1.0)
    assert one_line_problem(e, "file").startswith("no triangles in ")

    box = trimesh.creation.box((0.05, 0.05, 0.05))
    open_box = trimesh.Trimesh(box.vertices, box.faces[2:], process=False)
    holed = tmp_path / "holed.obj"
    open_box.export(holed)
    with pytest.raises(ConfigProblem) as e:
        shapes.load_user_mesh(holed, scale=1.0)
    assert one_line_problem(e, "file").startswith("not watertight (expected a closed surface)")

    ply = tmp_path / "part.ply"
    box.export(ply)
    with pytest.raises(ConfigProblem) as e:
        shapes.load_user_mesh(ply, scale=1.0)
    assert "unsupported" in one_line_problem(e, "file")

    good = tmp_path / "good.obj"
    box.export(good)
    for scale in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigProblem) as e:
            shapes.load_user_mesh(good, scale=scale)
        one_line_problem(e, "scale")


def test_mesh_file_is_cached_by_content(tmp_path, monkeypatch):
    monkeypatch.setenv(shapes.MESH_CACHE_ENV, str(tmp_path / "cache"))
    mesh = shapes.procedural_mesh("jar", size_m=0.05, rng=np.random.default_rng(1))
    path = shapes.mesh_file(mesh, name="jar 1")
    assert path.is_absolute() and path.is_file() and path.suffix == ".obj"
    assert path.parent == (tmp_path / "cache").absolute()
    mtime = path.stat().st_mtime_ns
    assert shapes.mesh_file(mesh, name="jar 1") == path
    assert path.stat().st_mtime_ns == mtime
    other = shapes.procedural_mesh("jar", size_m=0.05, rng=np.random.default_rng(2))
    assert shapes.mesh_file(other, name="jar 1") != path
    back = shapes.load_user_mesh(path, scale=1.0)
    assert back.is_watertight
    np.testing.assert_allclose(back.volume, mesh.volume, rtol=1e-6)
    assert not list(path.parent.glob("*.tmp"))


def test_example_mesh_is_small_closed_and_deterministic(tmp_path):
    a, b = tmp_path / "a.obj", tmp_path / "b.obj"
    shapes.write_example_mesh(a)
    assert shapes.main(["--example", str(b)]) == 0
    assert a.read_bytes() == b.read_bytes()
    assert a.stat().st_size < 50_000
    mesh = shapes.load_user_mesh(a, scale=1.0)
    assert len(mesh.faces) < 200
    assert_convex(mesh)
    assert 0.04 <= max(mesh.extents) <= 0.06
    committed = Path(__file__).resolve().parents[1] / "scenarios" / "meshes" / "widget.obj"
    assert committed.read_bytes() == a.read_bytes()


def mesh_body_sdf(path) -> str:
    return f"""<?xml version="1.0"?>
<sdf version="1.7" xmlns:drake="http://drake.mit.edu">
  <model name="part">
    <link name="body">
      <inertial><mass>0.1</mass>
        <inertia><ixx>1e-5</ixx><iyy>1e-5</iyy><izz>1e-5</izz>
          <ixy>0</ixy><ixz>0</ixz><iyz>0</iyz></inertia>
      </inertial>
      <visual name="visual">
        <geometry><mesh><uri>{path.as_uri()}</uri></mesh></geometry>
      </visual>
      <collision name="collision">
        <geometry><mesh><uri>{path.as_uri()}</uri><drake:declare_convex/></mesh></geometry>
        <drake:proximity_properties>
          <drake:compliant_hydroelastic/>
          <drake:hydroelastic_modulus>5e6</drake:hydroelastic_modulus>
        </drake:proximity_properties>
      </collision>
    </link>
  </model>
</sdf>
"""


@pytest.mark.parametrize("kind", ["bottle", "bevelled_box"])
def test_drake_loads_the_mesh_and_gives_signed_distance(tmp_path, monkeypatch, kind):
    monkeypatch.setenv(shapes.MESH_CACHE_ENV, str(tmp_path))
    mesh = shapes.procedural_mesh(kind, size_m=0.08, rng=np.random.default_rng(3))
    path = shapes.mesh_file(mesh, name=kind)
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.001)
    Parser(plant).AddModelsFromString(mesh_body_sdf(path), "sdf")
    plant.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyContextFromRoot(context)
    body = plant.GetBodyByName("body")
    X_WB = RigidTransform([0.1, -0.2, 0.3])
    plant.SetFreeBodyPose(plant_context, body, X_WB)
    query_object = plant.get_geometry_query_input_port().Eval(plant_context)
    assert isinstance(query_object, QueryObject)

    top = float(mesh.vertices[:, 2].max())
    p_WQ = X_WB.translation() + [0.0, 0.0, top + 0.01]
    results = query_object.ComputeSignedDistanceToPoint(p_WQ, threshold=0.1)
    assert len(results) == 1
    assert results[0].distance == pytest.approx(0.01, abs=1e-6)
    np.testing.assert_allclose(results[0].grad_W, [0, 0, 1], atol=1e-6)

    # A point inside is at a negative distance.
    inside = query_object.ComputeSignedDistanceToPoint(X_WB.translation(), threshold=0.1)
    assert inside[0].distance < 0
