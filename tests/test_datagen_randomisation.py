"""Tests for the dataset's domain randomisation: camera poses, appearance, depth artefacts."""

import math

import numpy as np
import pytest
from pydrake.geometry import RenderLabel
from pydrake.systems.analysis import Simulator

from station.build import build_station, home_desired_state
from station.datagen import dataset as dataset_module
from station.datagen.appearance import procedural_texture, randomise_appearance
from station.datagen.depth_artifacts import DepthArtifacts, degrade_depth, view_angle_deg
from station.scenario import load_scenario
from tests.conftest import CYLINDERS

K = np.array([[400.0, 0.0, 80.0], [0.0, 400.0, 60.0], [0.0, 0.0, 1.0]])


def test_wide_camera_poses_span_the_heights_and_tilts_and_see_the_tote():
    base = load_scenario(CYLINDERS)
    variation = dataset_module.Variation()
    tote = base.bin.pose.GetDeterministicValue().translation()
    heights, tilts = [], []
    for seed in range(60):
        X_WC, fov_y = dataset_module._wide_camera_pose(np.random.default_rng(seed), base,
                                                       variation)
        R = X_WC.rotation().matrix()
        assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
        heights.append(X_WC.translation()[2] - base.bin.floor_thickness)
        tilts.append(math.degrees(math.acos(-R[2, 2])))
        assert 40.0 <= fov_y <= 58.0
        # The tote's centre is ahead of the camera, near its optical axis.
        p_C = X_WC.inverse() @ (tote + [0, 0, base.bin.floor_thickness])
        assert p_C[2] > 0.3 and math.degrees(math.atan2(np.hypot(*p_C[:2]), p_C[2])) < 12
    assert 0.4 - 1e-9 <= min(heights) and max(heights) <= 0.9 + 1e-9
    assert max(heights) - min(heights) > 0.35 and max(tilts) > 30 and min(tilts) < 8
    assert max(tilts) <= 40.0 + 1e-6


def test_varied_scenarios_are_valid_and_deterministic_per_seed():
    base = load_scenario(CYLINDERS)
    a, lights_a = dataset_module.vary_scenario(base, np.random.default_rng([3, 4]))
    b, lights_b = dataset_module.vary_scenario(base, np.random.default_rng([3, 4]))
    assert a.random_seed == b.random_seed
    assert np.allclose(a.camera.config.X_PB.GetDeterministicValue().GetAsMatrix4(),
                       b.camera.config.X_PB.GetDeterministicValue().GetAsMatrix4())
    assert len(lights_a) == len(lights_b) >= 2  # key lights and the fill light
    assert lights_a[-1].frame == "camera"


def test_procedural_textures_differ_and_carry_a_pattern():
    base = np.array([0.8, 0.2, 0.1])
    textures = [procedural_texture(np.random.default_rng(s), base) for s in range(10)]
    assert all(t.shape == (128, 128, 3) and t.dtype == np.uint8 for t in textures)
    assert len({t.tobytes() for t in textures}) == 10
    assert sum(t.reshape(-1, 3).std(axis=0).max() > 10 for t in textures) >= 8  # patterns


@pytest.fixture(scope="module")
def settled_station():
    scenario = load_scenario(CYLINDERS)
    scenario.camera.config.width, scenario.camera.config.height = 160, 120
    station = build_station(scenario)
    simulator = Simulator(station)
    context = simulator.get_mutable_context()
    station.GetInputPort("robot.desired_state").FixValue(context, home_desired_state(scenario))
    station.GetInputPort("suction.vacuum_command").FixValue(context, [0.0])
    simulator.AdvanceTo(0.3)
    return scenario, station, context


def test_appearance_restyles_the_render_and_adds_unlabelled_distractors(settled_station,
                                                                        tmp_path):
    scenario, station, context = settled_station
    context = context.Clone()
    rgb_port = station.GetOutputPort("camera.rgb_image")
    label_port = station.GetOutputPort("camera.label_image")
    before = rgb_port.Eval(context).data[:, :, :3].copy()
    labels_before = label_port.Eval(context).data.copy()
    count = randomise_appearance(station, context, rng=np.random.default_rng(2),
                                 texture_dir=tmp_path, tag="t", tote=scenario.bin)
    after = rgb_port.Eval(context).data[:, :, :3]
    labels_after = label_port.Eval(context).data
    assert np.abs(after.astype(int) - before).mean() > 5  # colours and textures changed
    objects = [int(b.index()) for b in station.handles.object_bodies]
    # Objects keep their labels where they are still seen; distractors add no object pixels.
    for body in objects:
        assert (labels_after == body).sum() <= (labels_before == body).sum()
    assert set(np.unique(labels_after)) <= set(np.unique(labels_before)) | {
        int(RenderLabel.kDontCare)}
    # Distractors are in this context's geometry only; the station's model is untouched.
    scene_graph = station.GetSubsystemByName("scene_graph")
    model_count = scene_graph.model_inspector().num_geometries()
    query = station.GetOutputPort("query_object").Eval(context)
    assert query.inspector().num_geometries() == model_count + count
    assert len(list(tmp_path.glob("t_*.png"))) >= 1


def _plane_with_a_block(dark_block: bool) -> tuple[np.ndarray, np.ndarray]:
    depth = np.full((120, 160), 0.8, np.float32)
    depth[40:80, 60:100] = 0.7  # a block 10 cm nearer
    rgb = np.full((120, 160, 3), 160, np.uint8)
    if dark_block:
        rgb[40:80, 60:100] = 10
    return depth, rgb


def _only(**strengths) -> DepthArtifacts:
    """Artefacts that always apply, with every kind off but the ones given."""
    off = {"clean_fraction": 0.0, "dark_dropout": (0.0, 0.0), "blobs": (0, 0),
           "shadow_px_per_cm": (0.0, 0.0), "highlight_dropout": (0.0, 0.0)}
    return DepthArtifacts(**{**off, **strengths})


def test_view_angle_of_a_plane_facing_the_camera_is_small():
    depth, _ = _plane_with_a_block(False)
    angle = view_angle_deg(depth, K)
    assert np.nanmax(angle[5:35, 5:155]) < 15  # the rays themselves lean up to 13°


def test_dark_parts_lose_depth_and_bright_ones_keep_it():
    depth, rgb = _plane_with_a_block(True)
    artifacts = _only(dark_dropout=(1.0, 1.0))
    out = degrade_depth(depth, truth=depth, rgb=rgb, K=K, rng=np.random.default_rng(0),
                        artifacts=artifacts)
    assert (out[45:75, 65:95] == 0).all()
    assert (out[5:30, 5:150] > 0).mean() > 0.99


def test_shadows_fall_beside_the_near_edge_on_one_side():
    depth, rgb = _plane_with_a_block(False)
    artifacts = _only(shadow_px_per_cm=(1.0, 1.0))
    out = degrade_depth(depth, truth=depth, rgb=rgb, K=K, rng=np.random.default_rng(0),
                        artifacts=artifacts)
    left = out[45:75, 50:59]  # beside the block's left edge (the far side of the jump)
    right = out[45:75, 101:110]
    assert (left == 0).mean() > 0.5 and (right > 0).all()
    assert (out[45:75, 62:98] > 0).all()  # the block's top keeps its depth


def test_degradation_is_deterministic_and_sometimes_clean():
    depth, rgb = _plane_with_a_block(True)
    a = degrade_depth(depth, truth=depth, rgb=rgb, K=K, rng=np.random.default_rng(5))
    b = degrade_depth(depth, truth=depth, rgb=rgb, K=K, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    clean = DepthArtifacts(clean_fraction=1.0)
    c = degrade_depth(depth, truth=depth, rgb=rgb, K=K, rng=np.random.default_rng(5),
                      artifacts=clean)
    np.testing.assert_array_equal(c, depth)


def test_holes_away_from_an_edit_do_not_depend_on_it():
    # A second block in one corner (an edit far from the rest, as a drop bin seen in a
    # tilted view) adds edges and shadows there; the blobs, patches and quantum drawn
    # after the shadows must stay where they were everywhere else.
    depth, rgb = _plane_with_a_block(False)
    edited = depth.copy()
    edited[5:25, 5:25] = 0.6
    artifacts = _only(shadow_px_per_cm=(1.0, 2.0), blobs=(3, 6), quantum_m=(0.0, 0.001))
    for seed in range(5):
        a = degrade_depth(depth, truth=depth, rgb=rgb, K=K, rng=np.random.default_rng(seed),
                          artifacts=artifacts)
        b = degrade_depth(edited, truth=edited, rgb=rgb, K=K, rng=np.random.default_rng(seed),
                          artifacts=artifacts)
        np.testing.assert_array_equal(a[40:, 40:], b[40:, 40:])
