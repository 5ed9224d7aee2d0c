"""Tests for perception.evaluate: the precision definitions and the reports."""

import json

import numpy as np
import pytest
import torch
from pydrake.math import RigidTransform, RollPitchYaw

from perception.bench_detector import make_red_threshold_model, write_synthetic_dataset
from perception.encoding import Crop
from perception.evaluate import (
    STATION_SEAL_CHECK,
    _specs_of_bodies,
    candidate_scores,
    evaluate,
    family_map,
    family_scores,
    main,
    pr_curve,
    predict,
    threshold_precision,
    top1_misses,
    top1_precision,
    top_fraction_precision,
)
from perception.scene_files import object_family
from perception.unet import SuctionUNet, save_weights


def test_threshold_precision_per_image_and_pooled():
    maps = np.array([[[1.0, 0.99, 0.5, 0.0]],     # selects 2 at 0.98, 1 graspable
                     [[1.0, 0.90, 0.90, 0.90]],   # selects 1 at 0.98, graspable
                     [[0.0, 0.0, 0.0, 0.0]]])     # selects nothing at 0.98
    masks = np.array([[[1, 0, 1, 1]], [[1, 0, 0, 0]], [[1, 1, 1, 1]]])
    p = threshold_precision(maps, masks, 0.98)
    assert p["per_image"] == pytest.approx((0.5 + 1.0) / 2)
    assert p["pooled"] == pytest.approx(2 / 3)
    assert p["images_with_selection"] == 2 and p["images"] == 3
    q = threshold_precision(maps, masks, 0.85)
    assert q["per_image"] == pytest.approx((0.5 + 0.25) / 2)
    assert q["pooled"] == pytest.approx(2 / 6)


def test_top1_and_top_percent():
    maps = np.zeros((2, 10, 10))
    masks = np.zeros((2, 10, 10), int)
    maps[0, 2, 3], masks[0, 2, 3] = 1.0, 1  # best pixel graspable
    maps[1, 5, 5], masks[1, 5, 6] = 1.0, 1  # best pixel next to graspable (no dilation)
    assert top1_precision(maps, masks) == 0.5
    maps = np.arange(200, dtype=float).reshape(2, 10, 10)
    masks = np.zeros((2, 10, 10), int)
    masks[0, 9, 9] = 1  # image 0's best 1% (1 pixel) is graspable; image 1's is not
    assert top_fraction_precision(maps, masks, 0.01) == 0.5
    masks[1, 9, 8:] = 1
    assert top_fraction_precision(maps, masks, 0.02) == pytest.approx((0.5 + 1.0) / 2)


def test_pr_curve_is_monotone_in_recall():
    rng = np.random.default_rng(0)
    masks = rng.random((3, 8, 8)) < 0.3
    maps = np.clip(masks * 0.6 + rng.random((3, 8, 8)) * 0.5, 0, 1)
    curve = pr_curve(maps, masks)
    recall = curve["recall"]
    assert recall[0] == 1.0 and all(a >= b for a, b in zip(recall, recall[1:], strict=False))
    assert curve["precision"][0] == pytest.approx(masks.mean())


def test_family_scores_within_and_landing():
    box, cyl = np.array("box", dtype=object), np.array("cylinder", dtype=object)
    families = []
    for _ in range(2):
        f = np.full((4, 4), "", dtype=object)
        f[0, :2], f[3, 2:] = box, cyl
        families.append(f)
    masks = np.zeros((2, 4, 4), int)
    masks[:, 0, 1] = 1  # the box's right pixel seals; the cylinder never does
    maps = np.zeros((2, 4, 4))
    maps[0, 0, 1], maps[0, 3, 3] = 0.5, 0.9  # image 0: best is on the cylinder (a bad offer)
    maps[1, 0, 0], maps[1, 3, 3] = 0.9, 0.1  # image 1: best is the box's wrong pixel
    scores = family_scores(maps, masks, families)
    assert scores["box"] == {"top1_within": 0.5, "images_within": 2, "top1_landing": 0.0,
                             "images_landing": 1}
    assert scores["cylinder"]["top1_within"] is None  # no graspable cylinder pixels
    assert scores["cylinder"]["top1_landing"] == 0.0 and scores["cylinder"]["images_landing"] == 1


def test_family_map_reads_the_objects_of_a_scene():
    label = np.full((64, 64), -1, np.int32)
    label[:32], label[32:, :32] = 7, 9
    scene = {"label": label, "object_specs": np.array([[np.nan, np.nan, 0.1, 7],
                                                       [0.02, 0.05, 0.1, 9]]),
             "objects_json": np.array(json.dumps([{"class": "BoxSpec"},
                                                  {"family": "cylinder"}]))}
    index_map, names = family_map(label, {body: object_family(spec) for body, spec
                                          in _specs_of_bodies(scene).items()})
    assert names == ["box", "cylinder"]
    assert (index_map[:32] == 0).all() and (index_map[32:, :32] == 1).all()
    assert (index_map[32:, 32:] == -1).all()


def test_reports_for_two_models(tmp_path):
    data = write_synthetic_dataset(tmp_path / "data", n_scenes=3, seed=2,
                                   splits=["train", "test", "test"])
    oracle = tmp_path / "red.pt"
    save_weights(make_red_threshold_model(6), oracle, mode="rgbpoints")
    inverted = tmp_path / "grey.pt"  # marks the floor instead: a known bad model
    save_weights(make_red_threshold_model(3, gain=-20.0), inverted, mode="rgb")
    out = tmp_path / "report"
    assert main(["--data", str(data), "--weights", str(oracle), str(inverted),
                 "--out", str(out)]) == 0
    report = json.loads((out / "metrics.json").read_text())
    red, grey = report["models"]
    assert red["mode"] == "rgbpoints" and grey["mode"] == "rgb" and red["images"] == 2
    for key in ("raw", "gaussian"):
        for t in ("0.98", "0.85"):
            tp = red[key]["threshold_precision"][t]
            assert 0.0 <= tp["per_image"] <= 1.0 and 0.0 <= tp["pooled"] <= 1.0
    # The red-threshold model marks disc tops: its best pixel is graspable.
    assert red["gaussian"]["top1"] == 1.0
    assert red["gaussian"]["top1pct"] > 0.75  # whole disc tops; the mask leaves out rims
    assert red["gaussian"]["threshold_precision"]["0.98"]["per_image"] > 0.5
    assert grey["gaussian"]["top1"] == 0.0 and grey["gaussian"]["top1pct"] < 0.05
    assert grey["raw"]["threshold_precision"]["0.98"]["per_image"] < 0.05
    # Where top-1 misses: never for the red model; always on the floor for the grey one.
    assert red["top1_misses"]["misses"] == 0
    assert grey["top1_misses"]["kinds"]["off_objects"] == grey["top1_misses"]["misses"] == 2
    md = (out / "metrics.md").read_text()
    assert "Table 2" in md and "Table 3" in md and "0.9574" in md
    assert "RGB-Points (red.pt)" in md and "RGB (grey.pt)" in md
    # The first candidates are checked as the station checks them: its curvature limit
    # and lip gap at its margin (or the one asked for, below).
    assert report["seal_check"]["min_radius_m"] == pytest.approx(0.02)
    assert report["seal_check"]["max_lip_gap_m"] == pytest.approx(0.002 / 1.1)
    assert report["seal_check"]["bound_sigmas"] == 2.0
    assert ("curvature radius at least 20.0 mm, lip gap at most 1.82 mm, the curvature "
            "fitted over 2 cup radii, and the fitted curvatures 2 standard errors tighter "
            "within 20.0 mm and 2.00 mm") in md
    png = (out / "pr_curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    # --splits all scores every scene (a dataset no model trained on).
    assert main(["--data", str(data), "--weights", str(oracle), "--out", str(out),
                 "--splits", "all", "--seal-curvature-margin", "1.15",
                 "--seal-lip-gap-margin", "1.2"]) == 0
    report = json.loads((out / "metrics.json").read_text())
    assert report["models"][0]["images"] == 3 and report["split"] == "train+val+test"
    assert report["seal_check"]["min_radius_m"] == pytest.approx(0.023)
    assert report["seal_check"]["max_lip_gap_m"] == pytest.approx(0.002 / 1.2)
    assert main(["--data", str(data), "--weights", str(oracle), "--out", str(out),
                 "--seal-lip-gap-margin", "0"]) == 0
    md = (out / "metrics.md").read_text()
    assert "curvature radius at least 20.0 mm, no lip-gap test" in md
    # The lip gap's bound goes with its test: only the curvature's is named.
    assert "2 standard errors tighter within 20.0 mm." in md
    assert main(["--data", str(data), "--weights", str(oracle), "--out", str(out),
                 "--seal-curvature-patch", "1.5", "--seal-bound-sigmas", "0"]) == 0
    report = json.loads((out / "metrics.json").read_text())
    assert report["seal_check"]["curvature_patch"] == 1.5
    assert report["seal_check"]["bound_sigmas"] == 0.0
    assert "standard errors" not in (out / "metrics.md").read_text()


def test_errors_are_one_line(tmp_path, capsys):
    data = write_synthetic_dataset(tmp_path / "data", n_scenes=1, width=160, height=120,
                                   splits=["train"])
    weights = tmp_path / "w.pt"
    save_weights(SuctionUNet(3, width=0.25), weights, mode="rgb")
    assert main(["--data", str(data), "--weights", str(weights), "--out", str(tmp_path)]) == 2
    assert "split in ['test']" in capsys.readouterr().err
    assert main(["--data", str(data), "--weights", str(tmp_path / "none.pt"),
                 "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "none.pt" in err and "\n" not in err
    assert main(["--data", str(data), "--weights", str(weights), "--out", str(tmp_path),
                 "--seal-curvature-margin", "-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--seal-curvature-margin" in err and "\n" not in err
    assert main(["--data", str(data), "--weights", str(weights), "--out", str(tmp_path),
                 "--seal-lip-gap-margin", "-1"]) == 2
    assert "--seal-lip-gap-margin" in capsys.readouterr().err
    for key, bad in (("--seal-bound-sigmas", "-1"), ("--seal-curvature-patch", "0.5")):
        assert main(["--data", str(data), "--weights", str(weights), "--out", str(tmp_path),
                     key, bad]) == 2
        err = capsys.readouterr().err.strip()
        assert key in err and "\n" not in err
    with pytest.raises(ValueError):
        evaluate(data=str(data), weights=[str(tmp_path / "none.pt")], out=str(tmp_path))


def test_the_first_candidate_is_scored_with_and_without_the_seal_check():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    # A box top (left half, 4 cm up) whose edge the map likes best; its interior is
    # labelled graspable, its edge not.
    depth = np.full((480, 640), 0.7, np.float32)
    depth[:, :320] = 0.66
    mask = np.zeros((480, 640), np.uint8)
    mask[:, :300] = 1
    label = np.where(depth < 0.7, 3, -1).astype(np.int32)
    prob = np.zeros((64, 64), np.float32)
    prob[31:34, 30:33] = 1.0  # the edge
    prob[31:34, 19:22] = 0.6  # the interior
    view = {"crop": Crop(192, 112, 448, 368, 640, 480), "depth": depth, "K": K,
            "X_WC": RigidTransform(RollPitchYaw(np.pi, 0, 0), [0, 0, 0.7]).GetAsMatrix4(),
            "mask": mask, "workspace": (np.array([-1.0, -1, -0.1]), np.array([1.0, 1, 1])),
            "family_of_body": {3: "box"}, "label": label}
    unchecked = candidate_scores(prob[None], [view], None)
    checked = candidate_scores(prob[None], [view], STATION_SEAL_CHECK)
    assert unchecked["top1"] == 0.0 and checked["top1"] == 1.0
    assert checked["families"] == {"box": {"top1_landing": 1.0, "images": 1}}
    assert checked["empty"] == 0.0


def test_each_dataset_is_also_scored_on_its_own(tmp_path):
    first = write_synthetic_dataset(tmp_path / "first", n_scenes=2, seed=3,
                                    splits=["test", "test"])
    second = write_synthetic_dataset(tmp_path / "second", n_scenes=3, seed=4,
                                     splits=["test", "test", "test"])
    grey = tmp_path / "grey.pt"
    save_weights(make_red_threshold_model(6, gain=-20.0), grey, mode="rgbpoints")
    pooled = evaluate(data=[str(first), str(second)], weights=[str(grey)],
                      out=str(tmp_path / "both"))
    per_dataset = pooled["models"][0]["datasets"]
    assert [v["images"] for v in per_dataset.values()] == [2, 3]
    for data in (first, second):
        alone = evaluate(data=str(data), weights=[str(grey)], out=str(tmp_path / "alone"))
        mine = per_dataset[str(data)]
        assert mine["top1"] == alone["models"][0]["gaussian"]["top1"]
        assert mine["candidate_top1"] == alone["models"][0]["candidates"]["seal_check"]["top1"]
    assert "Per dataset" in (tmp_path / "both" / "metrics.md").read_text()
    assert "Per dataset" not in (tmp_path / "alone" / "metrics.md").read_text()


def test_test_time_augmentation_makes_the_map_turn_with_the_image():
    """The mean over the 8 flips and quarter turns is exactly equivariant: a turned or
    flipped input gives the turned or flipped map, which one pass of an untrained network
    does not."""
    torch.manual_seed(0)
    model = SuctionUNet(in_channels=6, width=0.25).eval()
    x = np.random.default_rng(0).normal(size=(2, 6, 128, 128)).astype(np.float32)
    mean = predict(model, x, dihedral=True)
    turned = predict(model, np.ascontiguousarray(np.rot90(x, 1, (-2, -1))), dihedral=True)
    flipped = predict(model, np.ascontiguousarray(x[..., ::-1]), dihedral=True)
    assert np.allclose(turned, np.rot90(mean, 1, (-2, -1)), atol=1e-5)
    assert np.allclose(flipped, mean[..., ::-1], atol=1e-5)
    one_pass = predict(model, x)
    one_pass_turned = predict(model, np.ascontiguousarray(np.rot90(x, 1, (-2, -1))))
    assert not np.allclose(one_pass_turned, np.rot90(one_pass, 1, (-2, -1)), atol=1e-5)


def test_top1_misses_say_where_the_best_cell_lands():
    mask = np.zeros((64, 64), np.uint8)
    cells = np.full((64, 64), -1, np.int32)
    cells[10:20, 10:20] = 7  # an object with a graspable patch at its middle
    mask[14:16, 14:16] = 1
    cells[40:50, 40:50] = 8  # an object with none
    view = {"object_cells": cells, "dataset": "d", "scene": "s", "family_of_body": {7: "box"},
            "spec_of_body": {7: {"name": "box_00", "sides": [0.05, 0.04, 0.03], "mass": 0.1,
                                 "rgba": [1, 0, 0, 1], "class": "BoxSpec"},
                             8: {"name": "capsule_01", "radius": 0.019, "length": 0.04,
                                 "class": "CapsuleSpec"}}}

    def peak(row, col):
        prob = np.zeros((64, 64), np.float32)
        prob[row, col] = 1.0
        return prob

    maps = np.stack([peak(15, 15), peak(15, 17), peak(45, 45), peak(30, 30)])
    result = top1_misses(maps, np.stack([mask] * 4), [view] * 4)
    assert result["misses"] == 3 and result["within_2_cells"] == 1
    assert result["kinds"] == {"beside_a_graspable_patch": 1, "object_without_one": 1,
                               "off_objects": 1}
    beside = result["records"][0]
    assert beside["cells_to_patch"] == 2.0 and beside["family"] == "box"
    # Each record names the object the map preferred and the graspable cell it ranked lower.
    thin = result["records"][1]
    assert thin["object"] == {"name": "capsule_01", "radius": 0.019, "length": 0.04}
    assert thin["score"] == 1.0
    assert thin["best_graspable"]["object"] == {"name": "box_00", "sides": [0.05, 0.04, 0.03]}
    assert thin["best_graspable"]["score"] == 0.0
    assert 14 <= thin["best_graspable"]["cell"][0] < 16
    assert result["records"][2]["object"] is None  # off every object


def test_object_recall_counts_every_graspable_object_at_the_floor():
    from perception.evaluate import STATION_FLOOR, object_recall
    from station.sources import MIN_SCORE

    assert STATION_FLOOR == MIN_SCORE["unet"]  # the floor is the station's own
    mask = np.zeros((64, 64), np.uint8)
    cells = np.full((64, 64), -1, np.int32)
    cells[5:15, 5:15], mask[8:10, 8:10] = 3, 1  # a box, graspable in the middle
    cells[30:40, 30:40], mask[33:35, 33:35] = 4, 1  # a puck, graspable in the middle
    cells[50:60, 50:60] = 5  # a capsule with no graspable cell: not counted
    view = {"object_cells": cells, "family_of_body": {3: "box", 4: "procedural", 5: "capsule"},
            "spec_of_body": {4: {"name": "procedural_01", "kind": "puck"}}}
    prob = np.zeros((64, 64), np.float32)
    prob[9, 9] = 0.9  # the box's patch is offered
    prob[31, 31] = 0.95  # the puck scores high only beside its patch...
    prob[33, 34] = 0.29  # ...and under the floor on it
    prob[55, 55] = 1.0  # the capsule does not count, however it scores
    result = object_recall(prob[None], mask[None], [view])
    assert result["objects"] == 2 and result["recall"] == 0.5
    assert result["families"] == {"box": {"objects": 1, "recall": 1.0},
                                  "procedural": {"objects": 1, "recall": 0.0}}
    assert result["kinds"] == {"procedural/puck": {"objects": 1, "recall": 0.0}}
    prob[33, 34] = 0.3  # at the floor is offered
    assert object_recall(prob[None], mask[None], [view])["recall"] == 1.0
    assert object_recall(prob[None], mask[None], [view], floor=0.85)["recall"] == 0.5
    assert object_recall(prob[None], mask[None], [view], floor=0.95)["recall"] == 0.0


def test_weights_of_the_same_file_name_are_told_apart_in_the_reports():
    from perception.evaluate import _model_name

    weights = ["data/members/seed0.pt", "runs/m9/seed0.pt", "perception/weights/rgbpoints.pt"]
    assert [_model_name(w, weights) for w in weights] == ["members/seed0.pt", "m9/seed0.pt",
                                                          "rgbpoints.pt"]
