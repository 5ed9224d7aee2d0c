"""Object shapes for the tote: procedural convex meshes, user meshes, their mass properties.

Every mesh here is a closed triangle mesh in metres with its centre of mass at
the origin. Procedural meshes are convex (their convex hull is themselves), so
Drake's ``<drake:declare_convex/>`` collision geometry is the same solid as the
visual. Convex hulls are computed with Drake (``pydrake.geometry.Convex`` from
points), so scipy is not needed.

:func:`mesh_file` writes a mesh as an OBJ (with per-face normals, for flat
shading) into a content-addressed cache folder, for an SDF ``<mesh><uri>``.

``python -m station.shapes --example OUT.obj`` writes the example part that the
``mesh`` family example scenario uses (``scenarios/meshes/widget.obj``).
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import re
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from station.checks import ConfigProblem

PROCEDURAL_KINDS = ("bottle", "jar", "bevelled_box", "convex_hull", "puck")

USER_MESH_EXTENSIONS = (".obj", ".stl")

MESH_CACHE_ENV = "BINPICK_MESH_CACHE"

_SECTIONS = 20  # facets around a solid of revolution


def _hull(points: np.ndarray) -> trimesh.Trimesh:
    """The convex hull of (N, 3) points as a triangle mesh with outward faces."""
    from pydrake.geometry import Convex

    points = np.asarray(points, dtype=float)
    hull = Convex(np.ascontiguousarray(points.T), "station.shapes hull").GetConvexHull()
    vertices = np.array([hull.vertex(i) for i in range(hull.num_vertices())])
    faces = []
    for e in range(hull.num_elements()):
        polygon = hull.element(e)
        idx = [polygon.vertex(k) for k in range(polygon.num_vertices())]
        faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    mesh = trimesh.Trimesh(vertices, np.array(faces, dtype=np.int64), process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _revolve(radii: np.ndarray, heights: np.ndarray, sections: int = _SECTIONS) -> np.ndarray:
    """Points of rings of the given radii at the given heights (about +z)."""
    angles = np.arange(sections) * (2 * math.pi / sections)
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    rings = [np.column_stack([r * ring, np.full(sections, z)])
             for r, z in zip(radii, heights, strict=True)]
    return np.concatenate(rings)


def _bottle(size: float, rng: np.random.Generator) -> np.ndarray:
    radius = rng.uniform(0.3, 0.45) * size
    body_top = rng.uniform(0.5, 0.7) * size
    neck = rng.uniform(0.35, 0.55) * radius
    foot = rng.uniform(0.03, 0.06) * size
    # A concave radius profile r(z) keeps the solid convex: a slightly chamfered
    # foot, a straight body, then a rounded (elliptic) shoulder up to a flat neck top.
    t = np.linspace(0.0, 1.0, 6)[1:]
    shoulder_z = body_top + t * (size - body_top)
    shoulder_r = neck + (radius - neck) * np.sqrt(np.clip(1.0 - t**2, 0.0, 1.0))
    radii = np.concatenate([[radius - foot, radius, radius], shoulder_r])
    heights = np.concatenate([[0.0, foot, body_top], shoulder_z])
    return _revolve(radii, heights)


def _jar(size: float, rng: np.random.Generator) -> np.ndarray:
    radius = rng.uniform(0.35, 0.6) * size
    height = rng.uniform(0.6, 1.0) * size
    bulge = rng.uniform(0.02, 0.06)
    rim = rng.uniform(0.02, 0.04) * size
    t = np.linspace(0.0, 1.0, 5)
    radii = radius * (1.0 + bulge * (1.0 - (2.0 * t - 1.0) ** 2))
    heights = rim + t * (height - 2 * rim)
    radii = np.concatenate([[radius - rim], radii, [radius - rim]])
    heights = np.concatenate([[0.0], heights, [height]])
    return _revolve(radii, heights)


def _bevelled_box(size: float, rng: np.random.Generator) -> np.ndarray:
    # Height (z) is size_m, the long axis; the other sides are 0.4-1.0 of it.
    half = 0.5 * np.array([rng.uniform(0.4, 1.0) * size, rng.uniform(0.4, 1.0) * size, size])
    chamfer = rng.uniform(0.05, 0.15) * 2.0 * half.min()
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    points = []
    for axis in range(3):
        inset = half - chamfer
        inset[axis] = half[axis]
        points.append(corners * inset)
    return np.concatenate(points)


def _convex_hull(size: float, rng: np.random.Generator) -> np.ndarray:
    semi_axes = np.sort(rng.uniform(0.25, 0.5, size=3)) * size  # longest along z
    count = int(rng.integers(12, 31))
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = rng.uniform(0.0, 1.0, size=(count, 1)) ** (1.0 / 3.0)  # uniform in the ball
    points = directions * radii * semi_axes
    # Stretch the hull so its height is size_m, like the other kinds.
    extent = np.ptp(points[:, 2])
    return points * (size / extent)


def _puck(size: float, rng: np.random.Generator) -> np.ndarray:
    # A flat part: a regular 5- to 12-sided prism, size_m across its corners and
    # 0.2-0.45 of that tall, with a bevel round its top and bottom (nuts, pucks, tins).
    sides = int(rng.integers(5, 13))
    radius = 0.5 * size
    height = rng.uniform(0.2, 0.45) * size
    bevel = rng.uniform(0.08, 0.2) * height
    angles = np.arange(sides) * (2 * math.pi / sides)
    polygon = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    rings = [(radius - bevel, 0.0), (radius, bevel), (radius, height - bevel),
             (radius - bevel, height)]
    return np.concatenate([np.column_stack([r * polygon, np.full(sides, z)]) for r, z in rings])


_MAKERS = {
    "bottle": _bottle,
    "jar": _jar,
    "bevelled_box": _bevelled_box,
    "convex_hull": _convex_hull,
    "puck": _puck,
}


def procedural_mesh(kind: str, *, size_m: float, rng: np.random.Generator) -> trimesh.Trimesh:
    """A convex, watertight mesh of one of PROCEDURAL_KINDS, about size_m tall along +z.

    Proportions are drawn from rng (the same rng state gives the same mesh); the
    centre of mass is at the origin. The jar is squat: height 0.6-1.0 size_m. The puck
    is flat: size_m across its corners, 0.2-0.45 size_m tall.
    Raises ValueError for an unknown kind or a size_m that is not positive.
    """
    if kind not in _MAKERS:
        raise ValueError(f"unknown procedural kind {kind!r}: expected one of "
                         f"{', '.join(PROCEDURAL_KINDS)}")
    if not (math.isfinite(size_m) and size_m > 0):
        raise ValueError(f"size_m: expected a positive number, got {size_m}")
    mesh = _hull(_MAKERS[kind](float(size_m), rng))
    mesh.apply_translation(-mesh.center_mass)
    return mesh


def load_user_mesh(path: str | Path, *, scale: float) -> trimesh.Trimesh:
    """A user's closed OBJ or STL mesh, scaled, with its centre of mass moved to the origin.

    Raises ConfigProblem with key "scale" for a scale that is not a positive
    number, and key "file" for a missing file, an unsupported extension, a file
    without triangles or a mesh that is not watertight.
    """
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise ConfigProblem("scale", f"expected a positive number, got {scale}")
    path = Path(path)
    if not path.is_file():
        raise ConfigProblem("file", f"file not found: {path}")
    if path.suffix.lower() not in USER_MESH_EXTENSIONS:
        raise ConfigProblem("file", f"unsupported mesh format {path.suffix or '(none)'!r} "
                                    f"in {path}: expected .obj or .stl")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception:  # noqa: BLE001 - any parse failure is "no triangles" to the user
        mesh = None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ConfigProblem("file", f"no triangles in {path}")
    # Drop normals and texture coordinates: an OBJ with per-face normals or UV seams
    # splits its vertices, which would make a closed surface look open.
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    mesh.remove_unreferenced_vertices()
    if not mesh.is_watertight:
        raise ConfigProblem("file", f"not watertight (expected a closed surface): {path}")
    mesh.apply_scale(float(scale))
    if mesh.volume < 0:
        mesh.invert()
    if not mesh.volume > 0:
        raise ConfigProblem("file", f"no volume enclosed by the mesh in {path}")
    mesh.apply_translation(-mesh.center_mass)
    return mesh


def mass_properties(mesh: trimesh.Trimesh, *, mass_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """(p_BoBcm (3,), I_Bcm (3, 3)): centre of mass and rotational inertia about it.

    In the mesh (body) frame, for a solid of uniform density mass_kg / volume.
    """
    if not (math.isfinite(mass_kg) and mass_kg > 0):
        raise ValueError(f"mass_kg: expected a positive number, got {mass_kg}")
    volume = float(mesh.volume)
    if not volume > 0:
        raise ValueError("mesh encloses no volume: expected a closed, outward-facing mesh")
    props = trimesh.triangles.mass_properties(mesh.triangles, density=mass_kg / volume)
    p_BoBcm = np.asarray(props.center_mass, dtype=float).copy()
    I_Bcm = np.asarray(props.inertia, dtype=float).copy()
    I_Bcm = 0.5 * (I_Bcm + I_Bcm.T)
    return p_BoBcm, I_Bcm


def bounding_radius(mesh: trimesh.Trimesh) -> float:
    """The largest distance from the origin to a vertex of the mesh."""
    return float(np.linalg.norm(np.asarray(mesh.vertices), axis=1).max())


def obj_text(mesh: trimesh.Trimesh) -> str:
    """Wavefront OBJ text of the mesh with one normal per face (flat shading)."""
    vertices = np.asarray(mesh.vertices, dtype=float) + 0.0  # no "-0"
    faces = np.asarray(mesh.faces, dtype=np.int64)
    normals = np.asarray(mesh.face_normals, dtype=float) + 0.0
    lines = ["# station.shapes"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in normals]
    lines += [f"f {a + 1}//{n + 1} {b + 1}//{n + 1} {c + 1}//{n + 1}"
              for n, (a, b, c) in enumerate(faces)]
    return "\n".join(lines) + "\n"


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def mesh_cache_dir() -> Path:
    """The mesh cache folder: $BINPICK_MESH_CACHE or <tempdir>/binpick_meshes."""
    folder = os.environ.get(MESH_CACHE_ENV) or os.path.join(tempfile.gettempdir(),
                                                            "binpick_meshes")
    return Path(folder).absolute()


def mesh_file(mesh: trimesh.Trimesh, *, name: str) -> Path:
    """The absolute path of an OBJ of the mesh in the cache, named by name and a content hash.

    Written atomically (temp file, then os.replace); an existing file with the
    same hash is reused.
    """
    vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    digest = hashlib.sha1(vertices.tobytes() + faces.tobytes()).hexdigest()[:12]
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "mesh"
    folder = mesh_cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{stem}_{digest}.obj"
    if not path.is_file():
        _write_atomic(path, obj_text(mesh))
    return path


def example_mesh() -> trimesh.Trimesh:
    """The example "widget": a convex hexagonal puck, 50 mm across the corners, bevelled."""
    radius, height, bevel = 0.025, 0.018, 0.003
    angles = np.arange(6) * (math.pi / 3)
    hexagon = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    rings = [(radius - bevel, 0.0), (radius, bevel), (radius, height - bevel),
             (radius - bevel, height)]
    points = np.concatenate([np.column_stack([r * hexagon, np.full(6, z)]) for r, z in rings])
    mesh = _hull(points)
    mesh.apply_translation(-mesh.center_mass)
    # Round away floating-point noise so the file is the same on every machine.
    mesh = trimesh.Trimesh(np.round(mesh.vertices, 9), mesh.faces, process=False)
    return mesh


def write_example_mesh(path: Path) -> None:
    """Writes the example widget OBJ (about 50 mm across, watertight) to path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_atomic(path, obj_text(example_mesh()))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m station.shapes", description=__doc__)
    parser.add_argument("--example", metavar="OUT.obj", type=Path, required=True,
                        help="write the example widget mesh to this OBJ file")
    args = parser.parse_args(argv)
    write_example_mesh(args.example)
    print(f"wrote {args.example}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
