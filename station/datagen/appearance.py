"""Domain randomisation of what the camera sees: textures, tote and table finish, distractors.

The dataset generator builds a station from its scenario and then, in the
simulation context alone (the scenario and the station's model are not
touched), gives

- each object a colour and, for a share of them, a procedural texture (stripes,
  checks, a printed label band, dots, print-like noise), written as a small PNG
  under ``texture_dir`` with a name unique to the scene (the render engine
  caches textures by file name);
- the tote and the table a random colour and, for some scenes, a texture;
- a few distractor shapes on the table outside the tote, visible to the camera
  but not objects (label "don't care", so never a positive and never an object
  pixel).

Geometry without texture coordinates (user meshes, procedural meshes) keeps the
texture's mean colour, which the renderer falls back to.
"""

import colorsys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pydrake.geometry import (
    Box,
    Cylinder,
    GeometryInstance,
    PerceptionProperties,
    RenderLabel,
    Rgba,
    Role,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix

from station.bins import BinConfig

_TEXTURE_PX = 128
_PATTERNS = ("stripes", "checks", "label", "dots", "print")


@dataclass(frozen=True)
class AppearanceVariation:
    """How far a scene's look departs from the scenario's plain colours."""

    object_texture_fraction: float = 0.5  # objects that get a procedural texture
    tote_texture_fraction: float = 0.35
    tote_random_color_fraction: float = 0.6  # else the scenario's colour, jittered
    table_texture_fraction: float = 0.5
    distractors: tuple[int, int] = (0, 6)  # inclusive range of the count
    distractor_size_m: tuple[float, float] = (0.02, 0.10)
    distractor_ring_m: tuple[float, float] = (0.015, 0.22)  # gap outside the tote's wall


def random_color(rng: np.random.Generator) -> np.ndarray:
    """An RGB colour in 0..1: mostly saturated hues, some greys, whites and near-blacks."""
    draw = rng.random()
    if draw < 0.12:
        return np.full(3, rng.uniform(0.55, 0.97))
    if draw < 0.2:
        return np.full(3, rng.uniform(0.05, 0.25))  # dark parts: the depth camera's bane
    hue, sat, val = rng.random(), rng.uniform(0.3, 1.0), rng.uniform(0.35, 1.0)
    return np.array(colorsys.hsv_to_rgb(hue, sat, val))


def procedural_texture(rng: np.random.Generator, base: np.ndarray,
                       size: int = _TEXTURE_PX) -> np.ndarray:
    """A size x size uint8 RGB texture over a base colour: one of stripes, checks, a
    printed label band, dots or print-like noise."""
    image = np.ones((size, size, 3)) * base
    accent = random_color(rng)
    pattern = _PATTERNS[int(rng.integers(len(_PATTERNS)))]
    if pattern == "stripes":
        period = int(rng.integers(6, 40))
        width = max(1, int(period * rng.uniform(0.2, 0.6)))
        stripe = (np.arange(size) % period) < width
        image[stripe if rng.random() < 0.5 else slice(None),
              slice(None) if rng.random() < 0.5 else stripe] = accent
        if rng.random() < 0.5:
            image = np.transpose(image, (1, 0, 2))
    elif pattern == "checks":
        cell = int(rng.integers(8, 40))
        grid = ((np.arange(size)[:, None] // cell + np.arange(size)[None, :] // cell) % 2) == 1
        image[grid] = accent
    elif pattern == "label":
        top = int(rng.integers(0, size // 2))
        bottom = int(min(size, top + rng.integers(size // 6, size // 2)))
        image[top:bottom] = accent
        for _ in range(int(rng.integers(2, 7))):  # lines of "text"
            row = int(rng.integers(top, max(top + 1, bottom - 2)))
            left = int(rng.integers(0, size // 2))
            ink = random_color(rng) * rng.uniform(0.1, 0.6)
            image[row:row + 2, left:left + int(rng.integers(8, size // 2))] = ink
    elif pattern == "dots":
        for _ in range(int(rng.integers(6, 30))):
            centre = (int(rng.integers(size)), int(rng.integers(size)))
            cv2.circle(image, centre, int(rng.integers(2, 10)), tuple(float(c) for c in accent),
                       -1)
    else:  # print: smooth blotches of two colours
        noise = cv2.resize(rng.random((8, 8)), (size, size), interpolation=cv2.INTER_CUBIC)
        blend = np.clip(noise, 0, 1)[..., None]
        image = image * (1 - blend) + accent * blend
    image *= rng.uniform(0.85, 1.0)
    return (np.clip(image, 0, 1) * 255).astype(np.uint8)


class _TextureWriter:
    """Writes one scene's textures as PNGs with names unique to the scene."""

    def __init__(self, directory: Path, tag: str):
        self._directory = Path(directory)
        self._directory.mkdir(parents=True, exist_ok=True)
        self._tag = tag
        self._count = 0

    def write(self, image: np.ndarray) -> str:
        path = self._directory / f"{self._tag}_{self._count:03d}.png"
        self._count += 1
        cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        return str(path)


def _rgba(color: np.ndarray) -> Rgba:
    return Rgba(*(float(c) for c in color[:3]), 1.0)


def _perception(label: RenderLabel, color: np.ndarray, texture: str | None) -> PerceptionProperties:
    props = PerceptionProperties()
    props.AddProperty("label", "id", label)
    props.AddProperty("phong", "diffuse", _rgba(color))
    if texture is not None:
        props.AddProperty("phong", "diffuse_map", texture)
    return props


def _restyle(scene_graph, scene_graph_context, *, inspector, source_id, geometry_id,
             color: np.ndarray, texture: str | None) -> None:
    """Replaces one geometry's perception properties, keeping its render label."""
    old = inspector.GetPerceptionProperties(geometry_id)
    label = old.GetProperty("label", "id") if old.HasProperty("label", "id") else \
        RenderLabel.kDontCare
    scene_graph.RemoveRole(scene_graph_context, source_id, geometry_id, Role.kPerception)
    scene_graph.AssignRole(scene_graph_context, source_id, geometry_id,
                           _perception(label, color, texture))


def scene_graph_context_inspector(scene_graph, scene_graph_context):
    """The inspector of the geometry in this context (it may differ from the model's)."""
    return scene_graph.get_query_output_port().Eval(scene_graph_context).inspector()


def _perception_geometries(plant, inspector, body) -> list:
    return list(inspector.GetGeometries(plant.GetBodyFrameIdOrThrow(body.index()),
                                        Role.kPerception))


def randomise_appearance(station, context, *, rng: np.random.Generator, texture_dir: Path,
                         tag: str, tote: BinConfig,
                         variation: AppearanceVariation = AppearanceVariation()) -> int:
    """Restyles the objects, tote and table and adds distractors, in this context only.

    Returns the number of distractors added.
    """
    plant = station.plant()
    handles = station.handles
    scene_graph = station.GetSubsystemByName("scene_graph")
    sg_context = scene_graph.GetMyMutableContextFromRoot(context)
    inspector = scene_graph_context_inspector(scene_graph, sg_context)
    source_id = plant.get_source_id()
    textures = _TextureWriter(texture_dir, tag)

    def look(texture_fraction: float, base: np.ndarray) -> tuple[np.ndarray, str | None]:
        if rng.random() >= texture_fraction:
            return base, None
        image = procedural_texture(rng, base)
        return image.reshape(-1, 3).mean(axis=0) / 255.0, textures.write(image)

    for body in handles.object_bodies:
        color, texture = look(variation.object_texture_fraction, random_color(rng))
        for geometry in _perception_geometries(plant, inspector, body):
            _restyle(scene_graph, sg_context, inspector=inspector, source_id=source_id,
                     geometry_id=geometry, color=color, texture=texture)

    if rng.random() < variation.tote_random_color_fraction:
        tote_base = random_color(rng)
    else:
        tote_base = np.clip(np.asarray(tote.color[:3]) + rng.uniform(-0.08, 0.08, 3), 0, 1)
    tote_color, tote_texture = look(variation.tote_texture_fraction, tote_base)
    table_base = np.clip(np.array([0.55, 0.45, 0.35]) + rng.uniform(-0.3, 0.3, 3), 0, 1)
    table_color, table_texture = look(variation.table_texture_fraction, table_base)
    for instance, color, texture in ((handles.tote, tote_color, tote_texture),
                                     (plant.GetModelInstanceByName("table"), table_color,
                                      table_texture)):
        if instance is None:
            continue
        for index in plant.GetBodyIndices(instance):
            for geometry in _perception_geometries(plant, inspector, plant.get_body(index)):
                _restyle(scene_graph, sg_context, inspector=inspector,
                         source_id=source_id, geometry_id=geometry, color=color,
                         texture=texture)

    count = int(rng.integers(variation.distractors[0], variation.distractors[1] + 1))
    for i in range(count):
        shape, X_WD = _distractor(rng, tote, variation)
        color, texture = look(0.5, random_color(rng))
        instance = GeometryInstance(X_WD, shape, f"distractor_{i}")
        instance.set_perception_properties(_perception(RenderLabel.kDontCare, color, texture))
        scene_graph.RegisterGeometry(sg_context, source_id, scene_graph.world_frame_id(),
                                     instance)
    return count


def _distractor(rng: np.random.Generator, tote: BinConfig,
                variation: AppearanceVariation):
    """A box, cylinder or sphere standing on the table outside the tote's footprint."""
    lo, hi = variation.distractor_size_m
    a, b, c = rng.uniform(lo, hi, 3)
    kind = int(rng.integers(3))
    if kind == 0:
        shape, height = Box(a, b, c), c
    elif kind == 1:
        shape, height = Cylinder(a / 2, c), c
    else:
        shape, height = Sphere(a / 2), a
    half = np.array(tote.inner_size) / 2 + tote.wall_thickness
    radius = max(a, b) / 2
    gap = rng.uniform(*variation.distractor_ring_m) + radius
    side = int(rng.integers(4))  # which side of the tote: +x, -x, +y, -y
    axis, sign = side // 2, 1.0 if side % 2 == 0 else -1.0
    p_T = np.zeros(3)
    p_T[axis] = sign * (half[axis] + gap)
    p_T[1 - axis] = rng.uniform(-half[1 - axis] - 0.1, half[1 - axis] + 0.1)
    p_T[2] = height / 2
    X_WT = tote.pose.GetDeterministicValue()
    yaw = RotationMatrix.MakeZRotation(rng.uniform(0, 2 * np.pi))
    return shape, RigidTransform(X_WT.rotation() @ yaw, X_WT @ p_T)
