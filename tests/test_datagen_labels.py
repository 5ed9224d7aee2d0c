"""Graspable labels on hand-placed cylinders, and their agreement with the suction physics."""

import math

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import DiagramBuilder

import station.datagen.dataset as dataset_module
from perception.shipped import shipped_weights_path
from station.camera import add_rgbd_camera
from station.datagen.dataset import generate_dataset
from station.datagen.label_check import check_dataset, check_first_candidates
from station.datagen.label_check import main as label_check_main
from station.datagen.labels import (
    LabelParams,
    SceneCylinder,
    back_project,
    cast_down,
    graspable_mask,
    tote_boxes,
)
from station.objects import CylinderSpec, bin_sdf, cylinder_sdf
from station.oracle import side_seals
from station.scenario import load_scenario
from station.sources import DetectorConfig
from station.suction import SuctionConfig
from tests.conftest import CYLINDERS

FLOOR_Z = 0.01  # the tote's inner floor
CUP = 0.010  # the scenario's cup radius
MARGIN = LabelParams().clearance_margin_m
GRID = LabelParams().grid_resolution_m


@pytest.fixture(scope="module")
def scenario():
    scenario = load_scenario(CYLINDERS)
    scenario.camera.config.width, scenario.camera.config.height = 320, 240
    return scenario


def _render(scenario, cylinders: list[tuple[float, float, RigidTransform]]) -> dict:
    """Renders cylinders (radius, length, X_WO) in the tote; returns the label inputs."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
    parser = Parser(plant)
    (tote,) = parser.AddModelsFromString(bin_sdf("tote", scenario.bin), "sdf")
    X_WT = scenario.bin.pose.GetDeterministicValue()
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("tote_body", tote), X_WT)
    bodies = []
    for i, (radius, length, _) in enumerate(cylinders):
        spec = CylinderSpec(name=f"c{i}", radius=radius, length=length, mass=0.1,
                            rgba=(0.8, 0.3, 0.2, 1.0))
        (instance,) = parser.AddModelsFromString(cylinder_sdf(spec, friction=0.5), "sdf")
        bodies.append(plant.GetBodyByName(spec.name, instance))
    plant.Finalize()
    sensor, _ = add_rgbd_camera(builder, scene_graph, camera=scenario.camera, seed=0)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    for body, (_, _, X_WO) in zip(bodies, cylinders, strict=True):
        plant.SetFreeBodyPose(plant_context, body, X_WO)
    sensor_context = sensor.GetMyContextFromRoot(context)
    depth = sensor.depth_image_32F_output_port().Eval(sensor_context).data[:, :, 0]
    label = sensor.label_image_output_port().Eval(sensor_context).data[:, :, 0].astype(int)
    color, _ = scenario.camera.config.MakeCameras()
    tote_config = scenario.bin
    return {
        "depth": np.where(np.isfinite(depth), depth, 0.0),
        "label": label,
        "K": color.core().intrinsics().intrinsic_matrix(),
        "X_WC": sensor.body_pose_in_world_output_port().Eval(sensor_context).GetAsMatrix4(),
        "cylinders": [SceneCylinder(body_index=int(b.index()), radius=r, length=h,
                                    X_WO=X.GetAsMatrix4())
                      for b, (r, h, X) in zip(bodies, cylinders, strict=True)],
        "boxes": tote_boxes(X_WT=X_WT.GetAsMatrix4(), inner_size=tote_config.inner_size,
                            wall_height=tote_config.wall_height,
                            wall_thickness=tote_config.wall_thickness,
                            floor_thickness=tote_config.floor_thickness),
    }


def _mask(scene: dict, params: LabelParams) -> np.ndarray:
    return graspable_mask(depth=scene["depth"], label=scene["label"], K=scene["K"],
                          X_WC=scene["X_WC"], cylinders=scene["cylinders"],
                          boxes=scene["boxes"], params=params)


def _points(scene: dict, pixels: np.ndarray) -> np.ndarray:
    return back_project(scene["depth"], K=scene["K"], X_WC=scene["X_WC"],
                        pixels=(pixels[:, 0], pixels[:, 1]))


def _standing(radius: float, length: float, x: float, y: float) -> RigidTransform:
    return RigidTransform([x, y, FLOOR_Z + length / 2])


def test_standing_top_face_is_positive_except_near_its_rim(scenario):
    radius, length = 0.03, 0.06
    scene = _render(scenario, [(radius, length, _standing(radius, length, 0.30, 0.0))])
    mask = _mask(scene, LabelParams.from_suction(scenario.suction))
    body = scene["cylinders"][0].body_index
    on_body = np.argwhere(scene["label"] == body)
    p_W = _points(scene, on_body)
    rho = np.hypot(p_W[:, 0] - 0.30, p_W[:, 1])
    top = np.abs(p_W[:, 2] - (FLOOR_Z + length)) < 1e-3
    positive = mask[on_body[:, 0], on_body[:, 1]] > 0
    assert positive.sum() > 50
    # Only the top face, and only where the cup's disc fits inside its rim.
    assert np.all(top[positive])
    assert np.all(rho[positive] <= radius - CUP + GRID)
    inner = top & (rho < radius - CUP - MARGIN - 0.002)
    assert positive[inner].mean() > 0.95
    assert not positive[top & (rho > radius - CUP + GRID)].any()


def test_lying_cylinder_side_seals_only_if_wide_enough(scenario):
    thin, thick = 0.015, 0.03
    assert not side_seals(cylinder_radius=thin, config=scenario.suction)
    assert side_seals(cylinder_radius=thick, config=scenario.suction)
    lying = RollPitchYaw(math.pi / 2, 0.0, 0.0)
    scene = _render(scenario, [
        (thin, 0.10, RigidTransform(lying, [0.25, 0.0, FLOOR_Z + thin])),
        (thick, 0.10, RigidTransform(lying, [0.35, 0.0, FLOOR_Z + thick]))])
    mask = _mask(scene, LabelParams.from_suction(scenario.suction))
    thin_body, thick_body = (c.body_index for c in scene["cylinders"])
    assert not mask[scene["label"] == thin_body].any()
    on_thick = np.argwhere((scene["label"] == thick_body) & (mask > 0))
    assert len(on_thick) > 30
    # Positives lie on the upper side, where the normal is within the seal angle.
    p_W = _points(scene, on_thick)
    normal = p_W[:, [0, 2]] - [0.35, FLOOR_Z + thick]
    tilt = np.degrees(np.arctan2(np.abs(normal[:, 0]), normal[:, 1]))
    assert tilt.max() <= scenario.suction.max_seal_angle_deg
    # ... and away from the ends by the cup radius.
    assert np.abs(p_W[:, 1]).max() <= 0.05 - CUP + GRID


def test_cylinder_tilted_45_degrees_is_negative(scenario):
    scene = _render(scenario, [(0.03, 0.08, RigidTransform(RollPitchYaw(math.pi / 4, 0, 0),
                                                           [0.30, 0.0, FLOOR_Z + 0.06]))])
    mask = _mask(scene, LabelParams.from_suction(scenario.suction))
    assert (scene["label"] == scene["cylinders"][0].body_index).sum() > 500
    assert not mask.any()


def test_an_approach_along_the_face_normal_makes_the_tilted_top_positive(scenario):
    X_WO = RigidTransform(RollPitchYaw(math.pi / 8, 0, 0), [0.30, 0.0, FLOOR_Z + 0.06])
    scene = _render(scenario, [(0.03, 0.06, X_WO)])
    axis = X_WO.rotation().matrix()[:, 2]
    vertical = _mask(scene, LabelParams.from_suction(scenario.suction))
    along_axis = _mask(scene, LabelParams.from_suction(scenario.suction,
                                                       approach_W=tuple(axis)))
    assert along_axis.sum() > vertical.sum() + 50  # 22.5 degrees is too steep from above


def test_covered_part_of_a_face_is_negative(scenario):
    radius, length = 0.03, 0.05
    cover_radius, cover_y = 0.015, 0.02
    standing = (radius, length, _standing(radius, length, 0.30, 0.0))
    cover = (cover_radius, 0.14, RigidTransform(RollPitchYaw(0, math.pi / 2, 0),
                                                [0.30, cover_y, FLOOR_Z + length + 0.02]))
    params = LabelParams.from_suction(scenario.suction)
    alone = _render(scenario, [standing])
    covered = _render(scenario, [standing, cover])
    body = covered["cylinders"][0].body_index
    mask_alone, mask_covered = _mask(alone, params), _mask(covered, params)
    assert mask_covered[covered["label"] == body].sum() < 0.7 * mask_alone.sum()
    positives = np.argwhere((covered["label"] == body) & (mask_covered > 0))
    assert len(positives) > 10
    p_W = _points(covered, positives)
    # Nothing of the cover within the cup radius plus the margin, seen from above.
    assert np.all(np.abs(p_W[:, 1] - cover_y) >= cover_radius + CUP + MARGIN - GRID)


def test_tote_wall_blocks_the_approach(scenario):
    radius, length = 0.03, 0.06
    wall_y = scenario.bin.inner_size[1] / 2
    scene = _render(scenario, [(radius, length,
                                _standing(radius, length, 0.30, wall_y - radius - 0.001))])
    mask = _mask(scene, LabelParams.from_suction(scenario.suction))
    positives = np.argwhere(mask > 0)
    assert len(positives) > 10
    p_W = _points(scene, positives)
    assert np.all(wall_y - p_W[:, 1] >= CUP + MARGIN - GRID)


def test_labels_follow_the_cup_size(scenario):
    radius, length = 0.03, 0.06
    scene = _render(scenario, [(radius, length, _standing(radius, length, 0.30, 0.0))])
    small = _mask(scene, LabelParams.from_suction(scenario.suction))
    large_cup = SuctionConfig(cup_diameter=0.05)
    params = LabelParams.from_suction(large_cup)
    assert params.cup_radius_m == 0.025
    assert params.max_seal_angle_deg == large_cup.max_seal_angle_deg
    large = _mask(scene, params)
    assert 0 < large.sum() < 0.2 * small.sum()


def test_cast_down_meets_the_cylinder_surface():
    rng = np.random.default_rng(3)
    for _ in range(20):
        X_WO = RigidTransform(RollPitchYaw(*rng.uniform(-np.pi, np.pi, 3)), rng.normal(0, 0.01, 3))
        R, p = X_WO.rotation().matrix(), X_WO.translation()
        xy = p[:2] + rng.uniform(-0.05, 0.05, (200, 2))
        hit, z, n_W = cast_down(xy, R_AO=R, p_AO=p, radius=0.025, half_length=0.04)
        assert hit.any() and not hit.all()
        p_O = (np.column_stack([xy, z])[hit] - p) @ R
        rho = np.hypot(p_O[:, 0], p_O[:, 1])
        on_side = np.abs(rho - 0.025) < 1e-9
        on_cap = np.abs(np.abs(p_O[:, 2]) - 0.04) < 1e-9
        assert np.all((on_side & (np.abs(p_O[:, 2]) <= 0.04 + 1e-9)) |
                      (on_cap & (rho <= 0.025 + 1e-9)))
        # The first hit from above: normals face up, points just above are outside.
        assert np.all(n_W[hit][:, 2] >= -1e-9)
        above_O = (np.column_stack([xy, z + 1e-6])[hit] - p) @ R
        outside = (np.hypot(above_O[:, 0], above_O[:, 1]) > 0.025) | (
            np.abs(above_O[:, 2]) > 0.04)
        assert outside.all()


# Physics agreement on a small generated sample (about 30 s on 2 cores). The larger
# sample for the closing note comes from `python -m station.datagen.label_check`.
def test_labels_agree_with_suction_physics(tmp_path, write_scenario, monkeypatch):
    text = CYLINDERS.read_text().replace("count: 10", "count: 5").replace(
        "width: 640", "width: 320").replace("height: 480", "height: 240")
    path = write_scenario(text)
    # The scenario's own camera: a drawn one up to 0.9 m away sees these 320x240 pixels
    # 3.5 mm wide, coarser than the labels' one-pixel trim at their edges.
    monkeypatch.setattr(dataset_module, "DEFAULT_VARIATION",
                        dataset_module.Variation(wide_camera_fraction=0.0))
    generate_dataset(scenario_path=path, out=tmp_path / "data", scenes=3, seed=4)
    summary, results = check_dataset(tmp_path / "data", samples=20, seed=0, per_scene=8)
    assert summary["positives"] == 10 and summary["negatives"] == 10
    assert summary["positive_success_rate"] >= 0.95, results
    # Labels keep margins (tilt, lip, rim gap, curvature) that the gripper does not: a
    # negative the cup still lifts (at a steep or curved spot) is a pick left untried, not
    # a failed one. Most negatives must still fail.
    assert summary["negative_failure_rate"] >= 0.70, results


def test_label_check_cli_rejects_a_missing_dataset_with_one_line(tmp_path, capsys):
    assert label_check_main(["--data", str(tmp_path / "nothing"), "--samples", "4"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "index.json" in lines[0]


def test_the_first_candidates_of_the_shipped_model_are_picked_up(tmp_path, write_scenario,
                                                                  monkeypatch):
    """--weights: one trial per scene at the detector's first candidate, with the gripper's
    own rule; the shipped U-net's first candidates on cylinders are picked up."""
    text = CYLINDERS.read_text().replace("count: 10", "count: 5")
    monkeypatch.setattr(dataset_module, "DEFAULT_VARIATION",
                        dataset_module.Variation(wide_camera_fraction=0.0))
    generate_dataset(scenario_path=write_scenario(text), out=tmp_path / "data", scenes=2, seed=4)
    summary, results = check_first_candidates(tmp_path / "data", weights=shipped_weights_path(
        DetectorConfig().mode), scenes=2)
    assert summary["scenes"] == 2 and summary["offered"] == 2 and len(results) == 2
    assert summary["seal_curvature_margin"] == DetectorConfig().seal_curvature_margin
    assert summary["seal_lip_gap_margin"] == DetectorConfig().seal_lip_gap_margin
    # Both picked up here (bf16); at least one wherever float32 moves a candidate a pixel.
    assert summary["first_candidate_success"] >= 0.5, results
    assert summary["families"]["cylinder"]["success_rate"] >= 0.5
    assert label_check_main(["--data", str(tmp_path / "data"), "--weights", "x.pt",
                             "--scenes", "0"]) == 2
    assert label_check_main(["--data", str(tmp_path / "data"), "--weights", "x.pt",
                             "--seal-curvature-margin", "-1"]) == 2
    assert label_check_main(["--data", str(tmp_path / "data"), "--weights", "x.pt",
                             "--seal-lip-gap-margin", "-1"]) == 2
