"""What a pinhole camera sees: points and spheres against its view frustum.

The supervisor captures the next frame while it carries an object away, as
soon as the arm and the held object are out of the camera's view; this module
says when that is. It needs only the intrinsics K, the pose X_WC (camera frame
C: x right, y down, z forward, as Drake's ``RgbdSensor``) and the image size,
so it works for a real camera too.

Spheres and boxes are tested against the frustum's planes: one counts as out
of view only if it lies wholly outside one of them (for a box: all eight
corners). That is conservative (a shape near a frustum corner may count as in
view when it is not), which is the safe side: a capture is taken late rather
than spoiled.
"""

import math
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import (
    Box,
    Capsule,
    ColorRenderCamera,
    Convex,
    Cylinder,
    Ellipsoid,
    Mesh,
    Shape,
    Sphere,
)
from pydrake.math import RigidTransform


@dataclass(frozen=True)
class CameraView:
    """A pinhole camera's view: K (3x3), X_WC, image width and height (px), clip depths (m)."""

    K: np.ndarray
    X_WC: RigidTransform
    width: int
    height: int
    z_near: float = 0.0
    z_far: float = math.inf

    @classmethod
    def from_render_camera(cls, camera: ColorRenderCamera, X_WC: RigidTransform) -> "CameraView":
        """The view of a Drake render camera (e.g. ``CameraConfig.MakeCameras()[0]``)."""
        core = camera.core()
        intrinsics = core.intrinsics()
        return cls(K=intrinsics.intrinsic_matrix(), X_WC=X_WC, width=intrinsics.width(),
                   height=intrinsics.height(), z_near=core.clipping().near(),
                   z_far=core.clipping().far())

    def _planes_C(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit inward normals (rows) and offsets of the frustum's planes in frame C:
        a point p_C is inside when normals @ p_C >= offsets for every plane."""
        K = np.asarray(self.K, dtype=float)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        sides = np.array([[fx, 0.0, cx], [-fx, 0.0, self.width - cx],
                          [0.0, fy, cy], [0.0, -fy, self.height - cy]])
        sides /= np.linalg.norm(sides, axis=1, keepdims=True)
        normals = [*sides, [0.0, 0.0, 1.0]]
        offsets = [0.0, 0.0, 0.0, 0.0, self.z_near]
        if math.isfinite(self.z_far):
            normals.append([0.0, 0.0, -1.0])
            offsets.append(-self.z_far)
        return np.asarray(normals), np.asarray(offsets)

    def spheres_in_view(self, centres_W: np.ndarray, radii: np.ndarray | float) -> np.ndarray:
        """Per sphere, whether some of it may be in view (False: wholly out of view)."""
        centres = np.atleast_2d(np.asarray(centres_W, dtype=float))
        radii = np.broadcast_to(np.asarray(radii, dtype=float), (len(centres),))
        p_C = (self.X_WC.inverse().multiply(centres.T)).T
        normals, offsets = self._planes_C()
        signed = p_C @ normals.T - offsets  # (spheres, planes), > 0 inside
        return np.all(signed > -radii[:, None], axis=1)

    def boxes_in_view(self, corners_W: np.ndarray, *, margin: float = 0.0) -> np.ndarray:
        """Per box (its 8 corners in world, shape (boxes, 8, 3)), whether some of it may
        be in view; ``margin`` grows each box by that much (m) in every direction."""
        corners = np.asarray(corners_W, dtype=float).reshape(-1, 8, 3)
        X_CW = self.X_WC.inverse()
        p_C = (X_CW.multiply(corners.reshape(-1, 3).T)).T.reshape(corners.shape)
        normals, offsets = self._planes_C()
        signed = p_C @ normals.T - offsets  # (boxes, corners, planes), > 0 inside
        outside_a_plane = np.any(np.all(signed <= -margin, axis=1), axis=1)
        return ~outside_a_plane

    def points_in_view(self, p_W: np.ndarray) -> np.ndarray:
        """Per point, whether it projects into the image between the clip depths."""
        return self.spheres_in_view(p_W, 0.0)

    def any_in_view(self, centres_W: np.ndarray, radii: np.ndarray | float) -> bool:
        """Whether any of the spheres may be in view."""
        return bool(len(np.atleast_2d(centres_W)) and np.any(
            self.spheres_in_view(centres_W, radii)))


def box_corners(X_WG: RigidTransform, half_extents: np.ndarray) -> np.ndarray:
    """The 8 corners (rows) in world of a box of the given half extents in frame G."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    return (X_WG.multiply((signs * np.asarray(half_extents, dtype=float)).T)).T


def bounding_half_extents(shape: Shape, *, unknown_radius_m: float = 0.1) -> np.ndarray:
    """Half extents of a box about the shape's origin, along its axes, that holds it.

    Meshes and convex meshes are bounded by their convex hull's vertices. Shapes
    without a bound here get a cube of ``unknown_radius_m`` (0.1 m, the size of a
    WidowX link); a caller that needs better should pass its own boxes.
    """
    if (vertices := hull_vertices(shape)) is not None:
        return np.max(np.abs(vertices), axis=0)
    if isinstance(shape, Box):
        return 0.5 * np.asarray(shape.size(), dtype=float)
    if isinstance(shape, Cylinder):
        return np.array([shape.radius(), shape.radius(), shape.length() / 2])
    if isinstance(shape, Capsule):
        return np.array([shape.radius(), shape.radius(), shape.length() / 2 + shape.radius()])
    if isinstance(shape, Ellipsoid):
        return np.array([shape.a(), shape.b(), shape.c()])
    return np.full(3, bounding_radius(shape, unknown_radius_m=unknown_radius_m))


def bounding_radius(shape: Shape, *, unknown_radius_m: float = 0.1) -> float:
    """The radius of a sphere about the shape's origin that holds the shape.

    Meshes and convex meshes are bounded by their convex hull's vertices. Shapes
    without a bound here get ``unknown_radius_m`` (0.1 m, the size of a WidowX link);
    a caller that needs better should pass its own spheres.
    """
    if (vertices := hull_vertices(shape)) is not None:
        return float(np.max(np.linalg.norm(vertices, axis=1)))
    if isinstance(shape, Sphere):
        return shape.radius()
    if isinstance(shape, Box):
        return 0.5 * float(np.linalg.norm(shape.size()))
    if isinstance(shape, Cylinder):
        return math.hypot(shape.radius(), shape.length() / 2)
    if isinstance(shape, Capsule):
        return shape.radius() + shape.length() / 2
    if isinstance(shape, Ellipsoid):
        return max(shape.a(), shape.b(), shape.c())
    return unknown_radius_m


def hull_vertices(shape: Shape) -> np.ndarray | None:
    """The vertices (rows, in the shape's frame, scaled) of a mesh's or convex mesh's
    convex hull; None for other shapes, or where the hull cannot be computed."""
    if not isinstance(shape, Mesh | Convex):
        return None
    try:
        hull = shape.GetConvexHull()
    except RuntimeError:  # A file Drake cannot read or a degenerate mesh.
        return None
    vertices = np.array([hull.vertex(i) for i in range(hull.num_vertices())], dtype=float)
    return vertices if len(vertices) else None


def body_boxes(plant, inspector, body) -> list[tuple[RigidTransform, np.ndarray]]:
    """Bounding boxes (pose in the body frame, half extents) of a body's visual and
    collision geometries, in geometry id order; ``inspector`` is the scene graph's."""
    ids = (set(plant.GetVisualGeometriesForBody(body))
           | set(plant.GetCollisionGeometriesForBody(body)))
    return [(inspector.GetPoseInFrame(g), bounding_half_extents(inspector.GetShape(g)))
            for g in sorted(ids, key=lambda g: g.get_value())]
