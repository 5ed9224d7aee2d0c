"""CameraView: points and spheres against a pinhole camera's frustum."""

import numpy as np
import pytest
from pydrake.geometry import Box, Convex, Cylinder, Mesh, Sphere
from pydrake.math import RigidTransform, RollPitchYaw

from planning.camera_view import (
    CameraView,
    bounding_half_extents,
    bounding_radius,
    box_corners,
)

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
# Looking straight down from 1 m above the origin (C: x right, y down, z forward).
X_WC = RigidTransform(RollPitchYaw(np.pi, 0.0, 0.0), [0.0, 0.0, 1.0])
VIEW = CameraView(K=K, X_WC=X_WC, width=640, height=480, z_near=0.1, z_far=3.0)


def _world_point(u: float, v: float, depth: float) -> np.ndarray:
    """The world point that projects to pixel (u, v) at the given depth."""
    p_C = depth * np.linalg.solve(K, [u, v, 1.0])
    return X_WC @ p_C


def test_points_project_in_or_out_of_the_image():
    inside = [_world_point(5, 5, 1.0), _world_point(635, 475, 0.5), _world_point(320, 240, 2.9)]
    outside = [_world_point(-5, 240, 1.0), _world_point(320, 485, 1.0),
               _world_point(320, 240, 3.1), _world_point(320, 240, 0.05),
               X_WC @ np.array([0.0, 0.0, -0.5])]  # Behind the camera.
    assert VIEW.points_in_view(np.array(inside)).all()
    assert not VIEW.points_in_view(np.array(outside)).any()


def test_a_sphere_counts_as_in_view_until_wholly_outside_an_edge():
    # Centre 10 px left of the image at 1 m depth: 10 px is 2 cm there.
    centre = _world_point(-10, 240, 1.0)
    assert not VIEW.points_in_view(centre[None])[0]
    assert VIEW.spheres_in_view(centre[None], 0.03)[0]  # Reaches into the image.
    assert not VIEW.spheres_in_view(centre[None], 0.015)[0]  # Stays outside.
    assert VIEW.any_in_view(np.array([centre, [5.0, 0.0, 0.0]]), [0.03, 0.01])
    assert not VIEW.any_in_view(np.array([centre, [5.0, 0.0, 0.0]]), [0.015, 0.01])


def test_an_image_corner_is_seen_like_drake_projects_it():
    # The far corner pixel's ray, 1 mm inside and outside.
    assert VIEW.points_in_view(_world_point(639.5, 479.5, 1.0)[None])[0]
    assert not VIEW.points_in_view(_world_point(640.5, 479.5, 1.0)[None])[0]


def test_a_box_across_the_image_is_in_view_though_no_corner_is():
    # A 3 m beam through the view at 1 m depth: every corner is outside the image.
    centre = _world_point(320, 240, 1.0)
    across = box_corners(RigidTransform(centre), [1.5, 0.01, 0.01])
    assert not VIEW.points_in_view(across).any()
    assert VIEW.boxes_in_view(across[None])[0]
    # A box 3.5 cm left of the image at 1 m depth is out, unless grown enough.
    left = box_corners(RigidTransform(_world_point(0, 240, 1.0)),
                       [0.01, 0.01, 0.01])
    left = left + (X_WC.rotation() @ np.array([-0.045, 0.0, 0.0]))
    assert not VIEW.boxes_in_view(left[None])[0]
    assert VIEW.boxes_in_view(left[None], margin=0.05)[0]


def test_bounding_half_extents_hold_the_shape():
    np.testing.assert_allclose(bounding_half_extents(Box(0.02, 0.04, 0.06)), [0.01, 0.02, 0.03])
    np.testing.assert_allclose(bounding_half_extents(Cylinder(0.03, 0.08)), [0.03, 0.03, 0.04])
    np.testing.assert_allclose(bounding_half_extents(Sphere(0.02)), [0.02, 0.02, 0.02])


@pytest.mark.parametrize(("shape", "radius"), [
    (Sphere(0.02), 0.02), (Box(0.02, 0.04, 0.04), 0.03), (Cylinder(0.03, 0.08), 0.05)])
def test_bounding_radius_holds_the_shape(shape, radius):
    assert bounding_radius(shape) == pytest.approx(radius)


@pytest.mark.parametrize("shape_type", [Mesh, Convex])
def test_a_mesh_is_bounded_by_its_hull_not_by_a_link_sized_cube(tmp_path, shape_type):
    # A 2 x 4 x 6 cm box mesh off its origin by 1 cm in x, at a scale of 0.5.
    path = tmp_path / "block.obj"
    corners = [(x, y, z) for x in (0.0, 0.04) for y in (-0.04, 0.04) for z in (-0.06, 0.06)]
    faces = ["1 2 4 3", "5 7 8 6", "1 5 6 2", "3 4 8 7", "1 3 7 5", "2 6 8 4"]
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in corners)
                    + "".join(f"f {f}\n" for f in faces))
    shape = shape_type(str(path), 0.5)
    np.testing.assert_allclose(bounding_half_extents(shape), [0.02, 0.02, 0.03], atol=1e-9)
    assert bounding_radius(shape) == pytest.approx(float(np.linalg.norm([0.02, 0.02, 0.03])))
