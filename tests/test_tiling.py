"""perception.tiling: a large workspace seen in tiles at the training scale."""

import numpy as np
import pytest

from perception.bench_detector import render_discs, synthetic_camera
from perception.candidates import SuctionCandidate
from perception.predict import predict
from perception.tiling import _split, input_scale_mm, merge_candidates, plan_tiles


def _floor_camera():
    """A camera 0.7 m over a floor (f = 500 px, 640x480: 0.9 x 0.67 m of floor in view)."""
    K, X_WC = synthetic_camera()
    depth, _ = render_discs([], K=K, X_WC=X_WC, width=640, height=480)
    return K, X_WC, depth


def test_split_covers_the_box_with_overlapping_tiles():
    box = (np.array([0.0, 0.0, 0.0]), np.array([0.9, 0.4, 0.2]))
    [whole] = _split(box, 1, 1, 0.1)
    assert np.allclose(whole[0], box[0]) and np.allclose(whole[1], box[1])
    tiles = _split(box, 3, 2, 0.1)
    assert len(tiles) == 6
    xs = sorted({(round(t[0][0], 6), round(t[1][0], 6)) for t in tiles})
    assert xs[0][0] == 0.0 and xs[-1][1] == pytest.approx(0.9)
    for (_, a1), (b0, _) in zip(xs[:-1], xs[1:], strict=True):
        assert a1 - b0 == pytest.approx(0.1)  # neighbours overlap by 10 cm
    assert all(t[0][2] == 0.0 and t[1][2] == 0.2 for t in tiles)  # full height


def test_a_large_box_gets_tiles_at_the_scale_asked_and_a_small_one_stays_whole():
    K, X_WC, depth = _floor_camera()
    large = (np.array([-0.42, -0.31, 0.0]), np.array([0.42, 0.31, 0.1]))
    [whole] = plan_tiles(large, depth=depth, K=K, X_BC=X_WC, image_width=640,
                         image_height=480, max_mm_per_pixel=None)
    assert input_scale_mm(whole.crop, depth=depth, K=K) > 6  # about 7 mm per input pixel
    tiles = plan_tiles(large, depth=depth, K=K, X_BC=X_WC, image_width=640,
                       image_height=480, max_mm_per_pixel=4.7)
    assert len(tiles) >= 2
    assert max(input_scale_mm(t.crop, depth=depth, K=K) for t in tiles) <= 4.7
    small = (np.array([-0.12, -0.12, 0.0]), np.array([0.12, 0.12, 0.1]))
    assert len(plan_tiles(small, depth=depth, K=K, X_BC=X_WC, image_width=640,
                          image_height=480, max_mm_per_pixel=4.7)) == 1


def test_merging_keeps_the_best_and_drops_the_same_point_seen_twice():
    def at(x, score):
        return SuctionCandidate(p_W=np.array([x, 0.0, 0.0]), n_W=np.array([0, 0, 1.0]),
                                score=score)
    merged = merge_candidates([[at(0.0, 0.9), at(0.2, 0.5)], [at(0.01, 0.95), at(0.4, 0.7)]],
                              k=3, nms_radius_m=0.03)
    assert [c.score for c in merged] == [0.95, 0.7, 0.5]


def test_predict_on_a_wide_table_sees_it_in_tiles():
    K, X_WC = synthetic_camera()
    discs = [(-0.3, -0.2, 0.05, 0.035), (0.0, 0.0, 0.04, 0.03), (0.3, 0.2, 0.06, 0.035)]
    depth, label = render_discs(discs, K=K, X_WC=X_WC, width=640, height=480)
    rgb = np.full((480, 640, 3), 120, np.uint8)
    rgb[label >= 0] = (220, 60, 60)
    workspace = (np.array([-0.42, -0.31, -0.01]), np.array([0.42, 0.31, 0.1]))
    tiled = predict(rgb, depth, K, X_WC=X_WC, workspace_W=workspace, top_k=5)
    whole = predict(rgb, depth, K, X_WC=X_WC, workspace_W=workspace, top_k=5,
                    max_mm_per_pixel=None)
    assert len(tiled.maps) >= 2 and len(whole.maps) == 1
    assert any("tiles" in note for note in tiled.notes)
    assert tiled.candidates
    for i, a in enumerate(tiled.candidates):
        assert np.all(a.p_W >= workspace[0] - 1e-6) and np.all(a.p_W <= workspace[1] + 1e-6)
        for b in tiled.candidates[i + 1:]:
            assert np.linalg.norm(a.p_W - b.p_W) >= 0.03


def test_every_shipped_scenarios_tote_is_one_crop():
    from pathlib import Path

    from perception.tiling import MAX_MM_PER_PIXEL
    from station.bins import workspace_box
    from station.scenario import load_scenario

    scenarios = sorted((Path(__file__).parents[1] / "scenarios").glob("*.yaml"))
    assert scenarios
    for path in scenarios:
        scenario = load_scenario(path)
        color, _ = scenario.camera.config.MakeCameras()
        info = color.core().intrinsics()
        K = info.intrinsic_matrix()
        X_WC = scenario.camera.config.X_PB.GetDeterministicValue().GetAsMatrix4()
        # The empty tote's floor (z = 0): objects only bring the median depth nearer.
        floor, _ = render_discs([], K=K, X_WC=X_WC, width=info.width(), height=info.height())
        tiles = plan_tiles(workspace_box(scenario.bin), depth=floor, K=K, X_BC=X_WC,
                           image_width=info.width(), image_height=info.height(),
                           max_mm_per_pixel=MAX_MM_PER_PIXEL)
        assert len(tiles) == 1, path.name


def test_the_cli_measures_a_dataset_and_refuses_bad_arguments_in_one_line(tmp_path, capsys):
    from perception.bench_detector import make_red_threshold_model, write_synthetic_dataset
    from perception.tiling import main
    from perception.unet import save_weights

    data = write_synthetic_dataset(tmp_path / "data", n_scenes=2, seed=1)
    weights = tmp_path / "red.pt"
    save_weights(make_red_threshold_model(6), weights, mode="rgbpoints")
    assert main(["--data", str(data), "--weights", str(weights), "--widen", "1", "2"]) == 0
    out = capsys.readouterr().out
    assert "2 scenes: mm per input pixel" in out
    assert "widened x1:" in out and "widened x2:" in out
    for bad in (["--scenes", "0"], ["--widen", "-1"], ["--splits", "nosuch"]):
        assert main(["--data", str(data), *bad]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:"), lines
