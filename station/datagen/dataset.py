"""Synthetic RGB-D dataset with graspable-region labels from the station itself.

    python -m station.datagen.dataset --scenario scenarios/cylinders.yaml --out DIR
        --scenes N [--seed S] [--workers W] [--families NAME[=SHARE] ...]

``--families`` keeps only the named clutter families of the scenario (every entry
of that family), each with a new share where one is given: a set of one family's
scenes to score a detector on, or more of the families a model is weak on.

Each scene is the scenario's clutter, sampled afresh and dropped and settled by
physics, seen by the station's camera with its pose jittered, the light and
the object colours varied, and the station's SR300-like depth noise (holes are
0, as in the paper). Labels come from the gripper's own seal test on every
tested pixel (:mod:`station.datagen.physics_labels`, ``--labels physics``, any
object family), or from the cylinder-only geometric rule the shipped model was
trained on (:mod:`station.datagen.labels`, ``--labels analytic``).

Output (the format a detector trains on):

- ``DIR/scenario.yaml``: the scenario the scenes were made from (with
  ``--families``, the selected scenario written out in full).
- ``DIR/index.json``: ``{"version": 1, "scenario": ..., "seed": S, "scenes":
  [{"id": "scene_00000", "file": "scene_00000.npz", "split": "train"}, ...]}``;
  the split (80/10/10) is a seeded draw per scene.
- ``DIR/scene_NNNNN.npz`` (``np.savez_compressed``): ``rgb`` uint8 (H, W, 3);
  ``depth`` float32 (H, W) metres, 0 = no depth (noisy); ``depth_ground_truth``
  float32 (H, W); ``label`` int32 (H, W) body index of the cylinder per pixel,
  -1 elsewhere; ``mask`` uint8 (H, W) 1 = graspable; ``K`` float64 (3, 3);
  ``X_WC`` float64 (4, 4) (Drake's camera frame: z forward, x right, y down);
  ``workspace_min_W``, ``workspace_max_W`` float64 (3,): a box from the tote's
  inner floor to 15 cm above its rim; ``seed`` int (the scene's
  ``random_seed``); ``object_poses`` float64 (N, 4, 4) X_WO and
  ``object_specs`` float64 (N, 4) (radius, length, mass, body index; NaN radius
  and length for other families); ``objects_json`` (a JSON string): each object's
  spec (family, sizes, mass, mesh file), as ``station.objects.spec_to_dict``.

Scene i depends only on (S, i): runs are deterministic per seed, whatever the
number of workers, and resumable: files already there are kept, missing ones
made, and the index lists the scenes present. Files are written through a
temporary file and ``os.replace``, so an interruption leaves no half-written
scene.

Dataset generation is a station-level application (it builds stations); the
scene file format and its readers are perception's (:mod:`perception.scene_files`).
"""

import argparse
import colorsys
import copy
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from pydrake.common.schema import Transform
from pydrake.common.yaml import yaml_dump_typed
from pydrake.geometry import LightParameter, MakeRenderEngineVtk, Rgba
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import CameraConfig

from perception.errors import PerceptionError, cli_entry
from perception.scene_files import (
    FORMAT_VERSION,
    SCENARIO_SNAPSHOT,
    scene_complete,
    scene_id,
    write_npz,
    write_text,
)
from station.bins import workspace_box
from station.build import StationDiagram, build_station, home_desired_state
from station.camera import render_engine_params
from station.datagen.appearance import randomise_appearance
from station.datagen.depth_artifacts import degrade_depth
from station.datagen.labels import LabelParams, SceneCylinder, graspable_mask, tote_boxes
from station.datagen.physics_labels import label_tester, physics_mask
from station.errors import ScenarioError
from station.objects import spec_to_dict
from station.scenario import Scenario, load_scenario, validate_scenario

SPLITS = (("train", 0.8), ("val", 0.1), ("test", 0.1))
_SCENES_PER_WORKER = 40
_ATTEMPTS = 3  # draws per scene before giving up on a failing simulation


@dataclass(frozen=True)
class Variation:
    """How much each scene departs from the scenario's camera, light and colours.

    A share of the scenes (``wide_camera_fraction``) sees the tote from a camera drawn
    afresh: its height above the tote floor, its tilt from straight down, its heading
    and roll, and its field of view, aimed near the tote's centre. The others see it
    from the scenario's camera, jittered a little.
    """

    camera_xy_m: float = 0.015  # standard deviation of the camera's x, y offset
    camera_z_m: float = 0.04  # half range of its height offset
    camera_tilt_deg: float = 3.0  # standard deviation of roll and pitch
    camera_yaw_deg: float = 5.0  # half range of yaw about the optical axis
    wide_camera_fraction: float = 0.6
    camera_height_m: tuple[float, float] = (0.4, 0.9)  # above the tote's inner floor
    camera_tilt_range_deg: tuple[float, float] = (0.0, 40.0)  # from straight down
    camera_fov_y_deg: tuple[float, float] = (40.0, 58.0)
    camera_aim_m: float = 0.03  # standard deviation of the aim point about the tote centre
    lights: tuple[int, int] = (1, 3)  # key lights from above
    light_tilt_deg: float = 50.0  # largest angle of a key light from straight down
    light_intensity: tuple[float, float] = (0.45, 1.3)  # of all key lights together
    fill_intensity: tuple[float, float] = (0.0, 0.45)
    light_warmth: float = 0.25  # colour temperature: red-blue tint, either way
    tote_color_jitter: float = 0.08


def scene_split(seed: int, index: int) -> str:
    """The split of scene ``index``: a draw seeded by (seed, index) alone."""
    u = np.random.default_rng([seed, index, 1]).random()
    total = 0.0
    for name, fraction in SPLITS:
        total += fraction
        if u < total:
            return name
    return SPLITS[-1][0]


def label_params(scenario: Scenario) -> LabelParams:
    """Label parameters from the scenario's suction section (labels follow the gripper)."""
    return LabelParams.from_suction(scenario.suction)


def select_families(scenario: Scenario, choices: list[str]) -> Scenario:
    """A copy of the scenario whose clutter keeps only the chosen families.

    Each choice is ``NAME`` (every entry of that family, shares kept) or
    ``NAME=SHARE`` (every entry of that family, each with that share).

    Raises:
        PerceptionError: a malformed choice, or a family the scenario does not have.
    """
    if not scenario.clutter.families:  # The clutter's own cylinders: one family, kept.
        for choice in choices:
            if choice.partition("=")[0] != "cylinder":
                raise PerceptionError(f"expected a family of the scenario's clutter "
                                      f"(cylinder), got {choice!r}", key="--families")
        return copy.deepcopy(scenario)
    present = [family.family for family in scenario.clutter.families]
    shares: dict[str, float | None] = {}
    for choice in choices:
        name, _, share_text = choice.partition("=")
        if name not in present:
            raise PerceptionError(f"expected a family of the scenario's clutter "
                                  f"({', '.join(dict.fromkeys(present))}), got {name!r}",
                                  key="--families")
        share = None
        if share_text:
            try:
                share = float(share_text)
            except ValueError:
                share = math.nan
            if not math.isfinite(share) or share <= 0:
                raise PerceptionError(f"expected NAME=SHARE with a share > 0, got {choice!r}",
                                      key="--families")
        shares[name] = share
    selected = copy.deepcopy(scenario)
    selected.clutter.families = [family for family in selected.clutter.families
                                 if family.family in shares]
    for family in selected.clutter.families:
        if shares[family.family] is not None:
            family.share = shares[family.family]
    return selected


def _selected_snapshot_text(scenario_path: Path, families: list[str]) -> str:
    """The scenario file with only the chosen families, written out in full; a mesh file
    beside the scenario keeps its relative name (the dataset holds a copy there)."""
    selected = select_families(load_scenario(scenario_path), families)
    validate_scenario(selected, path=str(scenario_path))
    folder = scenario_path.resolve().parent
    for family in selected.clutter.families:
        if family.file and Path(family.file).resolve().is_relative_to(folder):
            family.file = str(Path(family.file).resolve().relative_to(folder))
    return (f"# {scenario_path} with --families {' '.join(families)}\n"
            + yaml_dump_typed(selected))


# ---------------------------------------------------------------------------
# One scene.


def vary_scenario(base: Scenario, rng: np.random.Generator, *,
                  variation: Variation = Variation()) -> tuple[Scenario, list[LightParameter]]:
    """A copy of the scenario with a new clutter seed, colours and camera pose, and lights."""
    scenario = copy.deepcopy(base)
    scenario.random_seed = int(rng.integers(2**31 - 1))
    scenario.clutter.colors = [_random_color(rng) for _ in range(max(scenario.clutter.count, 1))]
    for family in scenario.clutter.families:  # Every family draws from the random colours.
        family.colors = []
    scenario.bin.color = [float(np.clip(c + rng.uniform(-1, 1) * variation.tote_color_jitter,
                                        0.0, 1.0)) for c in base.bin.color[:3]] + [1.0]
    wide = rng.random() < variation.wide_camera_fraction
    for _ in range(20):
        if wide:
            candidate, fov_y = _wide_camera_pose(rng, base, variation)
            scenario.camera.config.focal = CameraConfig.FovDegrees(y=fov_y)
        else:
            candidate = _jittered_camera_pose(rng, base, variation)
        scenario.camera.config.X_PB = Transform(candidate)
        try:
            validate_scenario(scenario)
            break
        except ScenarioError:
            continue
    else:
        scenario.camera.config.X_PB = copy.deepcopy(base.camera.config.X_PB)
        scenario.camera.config.focal = copy.deepcopy(base.camera.config.focal)
    return scenario, _random_lights(rng, variation)


def _jittered_camera_pose(rng: np.random.Generator, base: Scenario,
                          variation: Variation) -> RigidTransform:
    """The scenario's camera pose, moved and turned a little."""
    X_WB = base.camera.config.X_PB.GetDeterministicValue()
    offset = np.array([*rng.normal(0.0, variation.camera_xy_m, 2),
                       rng.uniform(-variation.camera_z_m, variation.camera_z_m)])
    tilt = np.radians([*rng.normal(0.0, variation.camera_tilt_deg, 2),
                       rng.uniform(-variation.camera_yaw_deg, variation.camera_yaw_deg)])
    return RigidTransform(X_WB.translation() + offset) @ RigidTransform(
        X_WB.rotation() @ RollPitchYaw(tilt).ToRotationMatrix(), np.zeros(3))


def _wide_camera_pose(rng: np.random.Generator, base: Scenario,
                      variation: Variation) -> tuple[RigidTransform, float]:
    """A camera (Drake's frame: z forward, x right, y down) at a drawn height and tilt,
    aimed near the tote's centre, with a drawn roll; and its vertical field of view."""
    tote = base.bin
    X_WT = tote.pose.GetDeterministicValue()
    floor_z = tote.floor_thickness
    aim_T = np.array([*rng.normal(0.0, variation.camera_aim_m, 2),
                      floor_z + rng.uniform(0.0, 0.5) * tote.wall_height])
    p_W_aim = X_WT @ aim_T
    height = rng.uniform(*variation.camera_height_m)
    tilt = math.radians(rng.uniform(*variation.camera_tilt_range_deg))
    heading = rng.uniform(0.0, 2 * math.pi)
    drop = height - (aim_T[2] - floor_z)  # camera height above the aim point
    distance = drop / math.cos(tilt)
    toward_camera_W = np.array([math.sin(tilt) * math.cos(heading),
                                math.sin(tilt) * math.sin(heading), math.cos(tilt)])
    p_WC = p_W_aim + distance * toward_camera_W
    z_C = -toward_camera_W
    reference = np.array([1.0, 0.0, 0.0]) if abs(z_C[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x_C = np.cross(reference, z_C)
    x_C /= np.linalg.norm(x_C)
    roll = rng.uniform(0.0, 2 * math.pi)
    x_C = math.cos(roll) * x_C + math.sin(roll) * np.cross(z_C, x_C)
    y_C = np.cross(z_C, x_C)
    R_WC = RotationMatrix(np.column_stack([x_C, y_C, z_C]))
    return RigidTransform(R_WC, p_WC), float(rng.uniform(*variation.camera_fov_y_deg))


def _random_color(rng: np.random.Generator) -> list[float]:
    if rng.random() < 0.15:  # greys and whites
        value = float(rng.uniform(0.35, 0.95))
        return [value, value, value, 1.0]
    r, g, b = colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.35, 1.0), rng.uniform(0.45, 1.0))
    return [float(r), float(g), float(b), 1.0]


def _random_lights(rng: np.random.Generator, variation: Variation) -> list[LightParameter]:
    """One to a few key lights from above (tilted, each tinted warm or cool) sharing a drawn
    intensity, and a dim fill light at the camera."""
    count = int(rng.integers(variation.lights[0], variation.lights[1] + 1))
    total = float(rng.uniform(*variation.light_intensity))
    shares = rng.dirichlet(np.ones(count))
    lights = []
    for share in shares:
        tilt = math.radians(variation.light_tilt_deg) * math.sqrt(rng.random())
        heading = rng.uniform(0, 2 * math.pi)
        direction = [math.sin(tilt) * math.cos(heading), math.sin(tilt) * math.sin(heading),
                     -math.cos(tilt)]
        warmth = rng.uniform(-variation.light_warmth, variation.light_warmth)
        tint = Rgba(min(1.0, 1.0 + warmth), 1.0 - abs(warmth) * 0.2, min(1.0, 1.0 - warmth),
                    1.0)
        lights.append(LightParameter(type="directional", frame="world", direction=direction,
                                     intensity=total * float(share) * count ** 0.5,
                                     color=tint))
    lights.append(LightParameter(type="directional", frame="camera", direction=[0.0, 0.0, 1.0],
                                 intensity=float(rng.uniform(*variation.fill_intensity))))
    return lights


LABEL_METHODS = ("physics", "analytic")


def make_scene(base: Scenario, *, seed: int, index: int, variation: Variation = Variation(),
               labels: str = "physics") -> dict[str, np.ndarray]:
    """Generates scene ``index`` of the dataset with this seed: all arrays of its file.

    A clutter whose simulation fails (Drake's contact geometry rarely rejects a
    degenerate configuration) is replaced by a fresh draw, seeded by the attempt.
    """
    for attempt in range(_ATTEMPTS):
        rng = np.random.default_rng([seed, index] if attempt == 0 else [seed, index, attempt])
        scenario, lights = vary_scenario(base, rng, variation=variation)
        try:
            return _settle_and_capture(scenario, lights=lights, labels=labels, rng=rng,
                                       tag=f"{seed}_{index}_{attempt}")
        except RuntimeError as error:
            failure = error
            print(f"note: {scene_id(index)}: the simulation failed, drawing again "
                  f"({str(error).splitlines()[0][:120]})", file=sys.stderr, flush=True)
    raise RuntimeError(f"{scene_id(index)}: the simulation failed {_ATTEMPTS} times; last: "
                       f"{failure}")


def _settle_and_capture(scenario: Scenario, *, lights: list[LightParameter],
                        labels: str = "physics", rng: np.random.Generator,
                        tag: str) -> dict[str, np.ndarray]:
    station = build_station(scenario)
    simulator = Simulator(station)
    context = simulator.get_mutable_context()
    station.GetInputPort("robot.desired_state").FixValue(context, home_desired_state(scenario))
    station.GetInputPort("suction.vacuum_command").FixValue(context, [0.0])
    _set_lights(station, context, camera=scenario.camera.config, lights=lights)
    simulator.Initialize()
    simulator.AdvanceTo(scenario.clutter.settle_time)
    with tempfile.TemporaryDirectory(prefix="textures_") as texture_dir:
        distractors = randomise_appearance(station, context, rng=rng,
                                           texture_dir=Path(texture_dir), tag=tag,
                                           tote=scenario.bin)
        arrays = _capture(station, context, scenario=scenario, labels=labels)
    arrays["depth"] = degrade_depth(arrays["depth"], truth=arrays["depth_ground_truth"],
                                    rgb=arrays["rgb"], K=arrays["K"], rng=rng)
    arrays["render_json"] = np.array(json.dumps(_render_facts(scenario, arrays, distractors,
                                                              lights)))
    return arrays


def _render_facts(scenario: Scenario, arrays: dict, distractors: int,
                  lights: list[LightParameter]) -> dict:
    """How the scene was seen: camera height above the tote floor, tilt from straight
    down, field of view, lights and distractors (for per-condition evaluation)."""
    X_WC = arrays["X_WC"]
    floor_z = (scenario.bin.pose.GetDeterministicValue() @ np.array(
        [0.0, 0.0, scenario.bin.floor_thickness]))[2]
    tilt = math.degrees(math.acos(float(np.clip(-X_WC[2, 2], -1.0, 1.0))))
    K = arrays["K"]
    fov_y = math.degrees(2 * math.atan(arrays["rgb"].shape[0] / 2 / K[1, 1]))
    return {"camera_height_m": round(float(X_WC[2, 3] - floor_z), 4),
            "camera_tilt_deg": round(tilt, 2), "fov_y_deg": round(fov_y, 2),
            "lights": len(lights) - 1, "distractors": distractors}


def _set_lights(station: StationDiagram, context, *, camera: CameraConfig,
                lights: list[LightParameter]) -> None:
    """Replaces the camera's render engine, in this context, by the scenario's with
    these lights."""
    scene_graph = station.GetSubsystemByName("scene_graph")
    scene_graph_context = scene_graph.GetMyMutableContextFromRoot(context)
    params = render_engine_params(camera)
    params.lights = lights
    scene_graph.RemoveRenderer(scene_graph_context, camera.renderer_name)
    scene_graph.AddRenderer(scene_graph_context, camera.renderer_name,
                            MakeRenderEngineVtk(params))


def _capture(station: StationDiagram, context, *, scenario: Scenario,
             labels: str = "physics") -> dict[str, np.ndarray]:
    """Images, labels and ground truth of the station's current state.

    ``labels``: "physics" runs the gripper's seal test per pixel (every family);
    "analytic" is the cylinder-only geometric rule the shipped model was trained on.
    """
    rgb = station.GetOutputPort("camera.rgb_image").Eval(context).data[:, :, :3].copy()
    depth = station.GetOutputPort("camera.depth_image").Eval(context).data[:, :, 0].copy()
    truth = station.GetOutputPort("camera.depth_image_ground_truth").Eval(context).data[:, :, 0]
    truth = np.where(np.isfinite(truth) & (truth > 0), truth, 0.0).astype(np.float32)
    render_label = station.GetOutputPort("camera.label_image").Eval(context).data[:, :, 0]
    X_WC = station.GetOutputPort("camera.X_WC").Eval(context).GetAsMatrix4()
    color_camera, _ = scenario.camera.config.MakeCameras()
    K = color_camera.core().intrinsics().intrinsic_matrix()

    plant = station.plant()
    plant_context = plant.GetMyContextFromRoot(context)
    handles = station.handles
    indices = [int(body.index()) for body in handles.object_bodies]
    poses = np.array([body.EvalPoseInWorld(plant_context).GetAsMatrix4()
                      for body in handles.object_bodies]).reshape(-1, 4, 4)
    specs = np.array([[getattr(s, "radius", np.nan), getattr(s, "length", np.nan), s.mass, i]
                      for s, i in zip(handles.objects, indices, strict=True)],
                     dtype=float).reshape(-1, 4)
    label = np.where(np.isin(render_label, indices), render_label, -1).astype(np.int32)
    tote = scenario.bin
    if labels == "analytic":
        mask = _analytic_mask(handles, indices, poses, truth=truth, label=label, K=K,
                              X_WC=X_WC, scenario=scenario)
    else:
        geometries_of = {i: set(plant.GetCollisionGeometriesForBody(body))
                         for i, body in zip(indices, handles.object_bodies, strict=True)}
        tester = label_tester(scenario.suction, label_params(scenario),
                              {g: i for i, ids in geometries_of.items() for g in ids})
        query = station.GetOutputPort("query_object").Eval(context)
        mask = physics_mask(query=query, depth=truth, label=label, K=K, X_WC=X_WC,
                            tester=tester, geometries_of=geometries_of,
                            params=label_params(scenario), max_tilt_deg=label_tilt(scenario))
    workspace_min, workspace_max = workspace_box(tote)
    return {"rgb": rgb.astype(np.uint8), "depth": depth.astype(np.float32),
            "depth_ground_truth": truth, "label": label, "mask": mask.astype(np.uint8),
            "K": np.asarray(K, dtype=np.float64), "X_WC": np.asarray(X_WC, dtype=np.float64),
            "workspace_min_W": workspace_min.astype(np.float64),
            "workspace_max_W": workspace_max.astype(np.float64),
            "seed": np.array(scenario.random_seed, dtype=np.int64),
            "object_poses": poses.astype(np.float64), "object_specs": specs,
            "objects_json": np.array(json.dumps([spec_to_dict(s) for s in handles.objects]))}


def label_tilt(scenario: Scenario) -> float | None:
    """How far from vertical a labelled approach may lean: the planner's, unless it only
    approaches vertically."""
    planner = scenario.planner
    return None if planner.approach == "vertical" else planner.max_tilt_deg


def _analytic_mask(handles, indices, poses, *, truth, label, K, X_WC,
                   scenario: Scenario) -> np.ndarray:
    """The cylinder-only geometric labels (:mod:`station.datagen.labels`)."""
    if any(spec.family != "cylinder" for spec in handles.objects):
        raise ScenarioError("analytic labels know cylinders only; use --labels physics",
                            key="clutter.families")
    cylinders = [SceneCylinder(body_index=i, radius=s.radius, length=s.length, X_WO=X)
                 for i, s, X in zip(indices, handles.objects, poses, strict=True)]
    tote = scenario.bin
    boxes = tote_boxes(X_WT=tote.pose.GetDeterministicValue().GetAsMatrix4(),
                       inner_size=tote.inner_size, wall_height=tote.wall_height,
                       wall_thickness=tote.wall_thickness, floor_thickness=tote.floor_thickness)
    return graspable_mask(depth=truth, label=label, K=K, X_WC=X_WC, cylinders=cylinders,
                          boxes=boxes, params=label_params(scenario))


# ---------------------------------------------------------------------------
# The dataset.


@dataclass
class SceneStats:
    """What one generated scene cost and contains."""

    index: int
    bytes: int
    seconds: float
    positive_fraction: float  # of all pixels
    positive_object_fraction: float  # of object pixels


def generate_dataset(*, scenario_path: str | Path, out: str | Path, scenes: int, seed: int,
                     workers: int = 1, progress: Callable[[int, int, float], None] | None = None,
                     note: Callable[[str], None] | None = None, labels: str = "physics",
                     families: list[str] | None = None) -> dict:
    """Generates (or completes) a dataset; returns a summary of what this run made.

    The scenario is copied to ``out/scenario.yaml`` when the dataset begins, and
    every scene, resumed ones included, is made from that copy: later edits to
    the scenario file do not mix into the dataset (``note`` is told of them).
    ``families`` (``NAME`` or ``NAME=SHARE``) keeps only those clutter families
    (:func:`select_families`); the copy is then the selected scenario.

    Raises:
        PerceptionError / ScenarioError: bad arguments, a bad scenario, or an
            existing dataset in ``out`` made with another seed or scenario.
    """
    if scenes < 0:
        raise PerceptionError(f"expected a number of scenes >= 0, got {scenes}", key="--scenes")
    if workers < 1:
        raise PerceptionError(f"expected at least 1 worker, got {workers}", key="--workers")
    if labels not in LABEL_METHODS:
        raise PerceptionError(f"expected one of {', '.join(LABEL_METHODS)}, got {labels!r}",
                              key="--labels")
    base = load_scenario(scenario_path)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise PerceptionError("expected a directory for the dataset", path=str(out))
    out.mkdir(parents=True, exist_ok=True)
    families = list(families or [])
    _check_existing_index(out, scenario=str(scenario_path), seed=seed, families=families)
    snapshot = out / SCENARIO_SNAPSHOT
    text = (_selected_snapshot_text(Path(scenario_path), families) if families
            else Path(scenario_path).read_text())
    if snapshot.is_file():
        base = load_scenario(snapshot)
        if snapshot.read_text() != text and note:
            note(f"{scenario_path} changed since this dataset began; resuming with {snapshot}")
    else:
        _copy_mesh_files(base, scenario_path=Path(scenario_path), out=out)
        write_text(snapshot, text)
    for leftover in out.glob(".*.tmp"):
        leftover.unlink(missing_ok=True)

    done = {i for i in range(scenes) if scene_complete(out / f"{scene_id(i)}.npz")}
    todo = [i for i in range(scenes) if i not in done]
    _write_index(out, scenario=str(scenario_path), seed=seed, indices=done, families=families)
    stats: list[SceneStats] = []
    start = time.perf_counter()

    def finished(result: SceneStats) -> None:
        stats.append(result)
        done.add(result.index)
        _write_index(out, scenario=str(scenario_path), seed=seed, indices=done,
                     families=families)
        if progress:
            progress(len(stats), len(todo), time.perf_counter() - start)

    if len(todo) <= 1 or (workers == 1 and len(todo) <= _SCENES_PER_WORKER):
        for index in todo:
            finished(_make_and_write(base, out=out, seed=seed, index=index, labels=labels))
    else:
        # Each scene leaks ~15 MB of native memory (render engine and plant, not
        # reclaimed by Python), so a fresh pool serves each chunk of scenes. (Python
        # 3.11's max_tasks_per_child does not replace retired workers when all tasks
        # are queued up front, and hangs.)
        chunk = workers * _SCENES_PER_WORKER
        for first in range(0, len(todo), chunk):
            _run_pool(todo[first:first + chunk], workers=workers, snapshot=snapshot, out=out,
                      seed=seed, finished=finished, labels=labels)
    wall = time.perf_counter() - start
    return _summary(stats, wall=wall, workers=workers, total=len(done), requested=scenes)


def _copy_mesh_files(scenario: Scenario, *, scenario_path: Path, out: Path) -> None:
    """Copies the mesh files found beside the scenario into the dataset, at the same
    relative paths, so that its snapshot (``out/scenario.yaml``) finds them when a run
    resumes, wherever the dataset has moved. (The loader resolves a family's file to an
    absolute path: its place under the scenario's folder gives the name the YAML used.)"""
    folder = scenario_path.resolve().parent
    for family in scenario.clutter.families:
        if not family.file:
            continue
        source = Path(family.file).resolve()
        if not source.is_relative_to(folder):
            continue  # given by an absolute or working-directory path: found as given
        target = out / source.relative_to(folder)
        if not target.is_file():
            target.parent.mkdir(parents=True, exist_ok=True)
            partial = target.with_name(f".{target.name}.tmp")
            shutil.copyfile(source, partial)
            os.replace(partial, target)


def _run_pool(indices: list[int], *, workers: int, snapshot: Path, out: Path, seed: int,
              finished: Callable[[SceneStats], None], labels: str) -> None:
    """Makes these scenes in a pool of spawned processes, reporting each as it is done."""
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                             initializer=_init_worker, initargs=(str(snapshot),)) as pool:
        pending: set[Future] = {pool.submit(_work, str(out), seed, i, labels)
                                for i in indices}
        try:
            while pending:
                complete, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in complete:
                    finished(future.result())
        except BaseException:
            for future in pending:
                future.cancel()
            raise


DEFAULT_VARIATION = Variation()


def _make_and_write(base: Scenario, *, out: Path, seed: int, index: int,
                    labels: str = "physics") -> SceneStats:
    start = time.perf_counter()
    arrays = make_scene(base, seed=seed, index=index, labels=labels,
                        variation=DEFAULT_VARIATION)
    size = write_npz(out / f"{scene_id(index)}.npz", arrays)
    mask, label = arrays["mask"], arrays["label"]
    objects = int((label >= 0).sum())
    return SceneStats(index=index, bytes=size, seconds=time.perf_counter() - start,
                      positive_fraction=float(mask.mean()),
                      positive_object_fraction=float(mask.sum() / objects) if objects else 0.0)


_WORKER_SCENARIO: Scenario | None = None


def _init_worker(scenario_path: str) -> None:
    global _WORKER_SCENARIO
    _WORKER_SCENARIO = load_scenario(scenario_path)


def _work(out: str, seed: int, index: int, labels: str) -> SceneStats:
    assert _WORKER_SCENARIO is not None
    return _make_and_write(_WORKER_SCENARIO, out=Path(out), seed=seed, index=index,
                           labels=labels)


def _check_existing_index(out: Path, *, scenario: str, seed: int, families: list[str]) -> None:
    path = out / "index.json"
    if not path.is_file():
        return
    try:
        index = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise PerceptionError(f"not valid JSON ({error})", path=str(path)) from None
    if not isinstance(index, dict) or index.get("version") != FORMAT_VERSION:
        raise PerceptionError(f"expected version {FORMAT_VERSION}", path=str(path), key="version")
    if index.get("seed") != seed:
        raise PerceptionError(f"expected the same seed to resume, got {index.get('seed')} "
                              f"there and --seed {seed} (use another --out)",
                              path=str(path), key="seed")
    if Path(str(index.get("scenario"))).resolve() != Path(scenario).resolve():
        raise PerceptionError(f"expected the same scenario to resume, got "
                              f"{index.get('scenario')!r} there and --scenario {scenario!r}",
                              path=str(path), key="scenario")
    if list(index.get("families", [])) != families:
        raise PerceptionError(f"expected the same --families to resume, got "
                              f"{index.get('families', [])} there and {families}",
                              path=str(path), key="families")


def _write_index(out: Path, *, scenario: str, seed: int, indices: set[int],
                 families: list[str]) -> None:
    entries = [{"id": scene_id(i), "file": f"{scene_id(i)}.npz", "split": scene_split(seed, i)}
               for i in sorted(indices)]
    index = {"version": FORMAT_VERSION, "scenario": scenario, "seed": seed, "scenes": entries}
    if families:
        index["families"] = families
    write_text(out / "index.json", json.dumps(index, indent=1) + "\n")


def _summary(stats: list[SceneStats], *, wall: float, workers: int, total: int,
             requested: int) -> dict:
    made = len(stats)
    summary = {"requested": requested, "present": total, "made": made, "workers": workers,
               "wall_s": round(wall, 2)}
    if made:
        summary.update({
            "scenes_per_s": round(made / wall, 4) if wall > 0 else None,
            "cpu_s_per_scene": round(float(np.mean([s.seconds for s in stats])), 3),
            "bytes_per_scene": int(np.mean([s.bytes for s in stats])),
            "positive_fraction": round(float(np.mean([s.positive_fraction for s in stats])), 5),
            "positive_object_fraction": round(
                float(np.mean([s.positive_object_fraction for s in stats])), 5),
        })
    return summary


class _ProgressBar:
    """One updating line on a terminal; a line per scene otherwise (logs)."""

    def __init__(self, stream=sys.stderr, width: int = 30):
        self._stream = stream
        self._width = width
        self._tty = stream.isatty()

    def __call__(self, done: int, total: int, elapsed: float) -> None:
        rate = done / elapsed if elapsed > 0 else 0.0
        eta = (total - done) / rate if rate > 0 else float("inf")
        filled = int(self._width * done / max(total, 1))
        bar = "#" * filled + "-" * (self._width - filled)
        eta_text = time.strftime("%H:%M:%S", time.gmtime(eta)) if math.isfinite(eta) else "?"
        line = f"[{bar}] {done}/{total} scenes  {rate:.2f} scenes/s  ETA {eta_text}"
        if self._tty:
            self._stream.write("\r" + line + ("\n" if done == total else ""))
        else:
            self._stream.write(line + "\n")
        self._stream.flush()


def _interrupt(signum: int, frame) -> None:
    """SIGTERM stops like Ctrl-C: finished scenes stay, the next run resumes."""
    raise KeyboardInterrupt


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m station.datagen.dataset",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", required=True, help="scenario YAML file")
    parser.add_argument("--out", required=True, help="dataset directory")
    parser.add_argument("--scenes", type=int, required=True, help="number of scenes")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    parser.add_argument("--labels", choices=LABEL_METHODS, default="physics",
                        help="physics: the gripper's seal test per pixel, any object family "
                        "(default); analytic: the cylinder-only rule of the shipped model")
    parser.add_argument("--families", nargs="+", metavar="NAME[=SHARE]",
                        help="keep only these clutter families of the scenario, each with a "
                        "new share where given (e.g. ellipsoid=3 capsule=3 box)")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        summary = generate_dataset(scenario_path=args.scenario, out=args.out, scenes=args.scenes,
                                   labels=args.labels, families=args.families,
                                   seed=args.seed, workers=args.workers, progress=_ProgressBar(),
                                   note=lambda text: print(f"note: {text}", file=sys.stderr))
    except KeyboardInterrupt:
        print(f"interrupted: rerun the same command to resume into {args.out}",
              file=sys.stderr)
        return 130
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
