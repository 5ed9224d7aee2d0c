"""The dataset generator: format, determinism per seed, resuming, splits and bad input."""

import json
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

import station.datagen.dataset as dataset_module
from perception.encoding import PerceptionError, load_scene, read_index
from perception.scene_files import SCENE_KEYS, read_scene, write_npz
from station.datagen.dataset import generate_dataset, main, scene_split
from tests.conftest import CYLINDERS, REPO

SEED = 11
WIDTH, HEIGHT = 160, 120


@pytest.fixture(scope="module")
def tiny_scenario(tmp_path_factory):
    """The repo's scenario with four cylinders, a 160x120 camera and a short settle."""
    text = CYLINDERS.read_text().replace("count: 10", "count: 4").replace(
        "width: 640", f"width: {WIDTH}").replace("height: 480", f"height: {HEIGHT}").replace(
        "settle_time: 2.0", "settle_time: 1.0")
    path = tmp_path_factory.mktemp("scenario") / "tiny.yaml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def dataset(tiny_scenario, tmp_path_factory):
    """Three scenes made by pools of two workers, a fresh pool for each two scenes."""
    out = tmp_path_factory.mktemp("data") / "tiny"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(dataset_module, "_SCENES_PER_WORKER", 1)
        summary = generate_dataset(scenario_path=tiny_scenario, out=out, scenes=3, seed=SEED,
                                   workers=2)
    return out, summary


def _arrays(out, name: str) -> dict[str, np.ndarray]:
    return read_scene(out / name)


def test_writes_an_index_and_one_npz_per_scene_with_the_format(dataset, tiny_scenario):
    out, summary = dataset
    assert summary["made"] == 3 and summary["present"] == 3
    assert summary["bytes_per_scene"] > 0 and 0 <= summary["positive_fraction"] < 1
    index = json.loads((out / "index.json").read_text())
    assert index["version"] == 1 and index["seed"] == SEED
    assert index["scenario"] == str(tiny_scenario)
    assert [e["id"] for e in index["scenes"]] == ["scene_00000", "scene_00001", "scene_00002"]
    assert len(read_index(out)) == 3  # the reader the detector trains with
    shapes = {"rgb": ((HEIGHT, WIDTH, 3), np.uint8), "depth": ((HEIGHT, WIDTH), np.float32),
              "depth_ground_truth": ((HEIGHT, WIDTH), np.float32),
              "label": ((HEIGHT, WIDTH), np.int32), "mask": ((HEIGHT, WIDTH), np.uint8),
              "K": ((3, 3), np.float64), "X_WC": ((4, 4), np.float64),
              "workspace_min_W": ((3,), np.float64), "workspace_max_W": ((3,), np.float64),
              "object_poses": ((4, 4, 4), np.float64), "object_specs": ((4, 4), np.float64)}
    for entry in index["scenes"]:
        scene = load_scene(out, entry)
        assert set(SCENE_KEYS) <= set(scene)
        for key, (shape, dtype) in shapes.items():
            assert scene[key].shape == shape and scene[key].dtype == dtype, key
        assert np.issubdtype(scene["seed"].dtype, np.integer)
        # Labels are the cylinders' body indices or -1; graspable pixels lie on them.
        bodies = set(scene["object_specs"][:, 3].astype(int))
        assert set(np.unique(scene["label"])) <= bodies | {-1}
        assert np.all(scene["label"][scene["mask"] > 0] >= 0)
        assert set(np.unique(scene["mask"])) <= {0, 1}
        # Noisy depth in metres with holes (0) and a proper camera pose looking down.
        assert (scene["depth"] == 0).any() and 0.3 < np.median(scene["depth"]) < 1.0
        assert np.allclose(scene["X_WC"][:3, :3] @ scene["X_WC"][:3, :3].T, np.eye(3))
        assert scene["X_WC"][2, 2] < -np.cos(np.radians(41))  # down, tilted at most 40°
        facts = json.loads(str(scene["render_json"]))
        assert 0.3 < facts["camera_height_m"] < 1.0 and facts["camera_tilt_deg"] <= 41
        assert np.all(scene["workspace_min_W"] < scene["workspace_max_W"])
    masks = [read_scene(out / e["file"])["mask"].sum() for e in index["scenes"]]
    assert sum(masks) > 0


def test_same_seed_gives_the_same_arrays_with_any_number_of_workers(dataset, tiny_scenario,
                                                                   tmp_path):
    out, _ = dataset
    again = tmp_path / "again"
    generate_dataset(scenario_path=tiny_scenario, out=again, scenes=2, seed=SEED, workers=1)
    for name in ("scene_00000.npz", "scene_00001.npz"):
        first, second = _arrays(out, name), _arrays(again, name)
        assert first.keys() == second.keys()
        for key in first:
            np.testing.assert_array_equal(first[key], second[key], err_msg=key)
    # Another seed gives another scene.
    other = tmp_path / "other"
    generate_dataset(scenario_path=tiny_scenario, out=other, scenes=1, seed=SEED + 1)
    assert not np.array_equal(_arrays(out, "scene_00000.npz")["rgb"],
                              _arrays(other, "scene_00000.npz")["rgb"])


def test_resumes_by_making_only_the_missing_scenes(dataset, tiny_scenario, tmp_path):
    out, _ = dataset
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    original = _arrays(copy, "scene_00001.npz")
    (copy / "scene_00001.npz").unlink()
    (copy / ".scene_00002-leftover.tmp").write_bytes(b"half")  # an interrupted write
    kept = {name: (copy / name).stat().st_mtime_ns
            for name in ("scene_00000.npz", "scene_00002.npz")}
    # An edit of the scenario file since does not mix in: scenes come from the snapshot.
    text = tiny_scenario.read_text()
    assert (copy / "scenario.yaml").read_text() == text
    notes = []
    try:
        tiny_scenario.write_text(text.replace("count: 4", "count: 6"))
        summary = generate_dataset(scenario_path=tiny_scenario, out=copy, scenes=3, seed=SEED,
                                   note=notes.append)
    finally:
        tiny_scenario.write_text(text)
    assert summary["made"] == 1 and summary["present"] == 3
    assert len(notes) == 1 and "scenario.yaml" in notes[0]
    for name, mtime in kept.items():
        assert (copy / name).stat().st_mtime_ns == mtime
    for key, value in _arrays(copy, "scene_00001.npz").items():
        np.testing.assert_array_equal(value, original[key], err_msg=key)
    assert len(read_index(copy)) == 3
    assert not list(copy.glob("*.tmp"))
    # A different seed does not mix into an existing dataset.
    with pytest.raises(PerceptionError, match="seed"):
        generate_dataset(scenario_path=tiny_scenario, out=copy, scenes=3, seed=SEED + 1)


def test_splits_are_by_scene_and_seeded():
    splits = [scene_split(SEED, i) for i in range(2000)]
    assert splits == [scene_split(SEED, i) for i in range(2000)]
    counts = Counter(splits)
    assert set(counts) == {"train", "val", "test"}
    assert 0.75 < counts["train"] / 2000 < 0.85
    assert 0.07 < counts["val"] / 2000 < 0.13 and 0.07 < counts["test"] / 2000 < 0.13
    assert splits != [scene_split(SEED + 1, i) for i in range(2000)]


def test_index_lists_each_scene_once_with_its_split(dataset):
    out, _ = dataset
    entries = read_index(out)
    assert len({e["id"] for e in entries}) == len(entries)
    for i, entry in enumerate(entries):
        assert entry["split"] == scene_split(SEED, i)


def test_write_npz_leaves_nothing_half_written(tmp_path):
    path = tmp_path / "scene.npz"

    class Unsaveable:
        def __array__(self, *args, **kwargs):
            raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        write_npz(path, {"a": np.zeros(3), "b": Unsaveable()})
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, words", [
    (["--scenario", "no/such.yaml", "--scenes", "2"], "no/such.yaml"),
    (["--scenario", str(CYLINDERS), "--scenes", "-1"], "--scenes"),
    (["--scenario", str(CYLINDERS), "--scenes", "1", "--workers", "0"], "--workers"),
])
def test_bad_arguments_exit_2_with_one_line(args, words, tmp_path, capsys):
    assert main([*args, "--out", str(tmp_path / "out")]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0]
    assert not (tmp_path / "out" / "index.json").exists()


def test_cli_runs_as_a_module(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "station.datagen.dataset", "--scenario", "missing.yaml", "--out",
         str(tmp_path / "out"), "--scenes", "1"], cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1


def test_a_failing_simulation_is_replaced_by_a_fresh_draw(monkeypatch, tiny_scenario):
    base = dataset_module.load_scenario(tiny_scenario)
    seeds = []

    def settle(scenario, *, lights, labels, **_):
        seeds.append(scenario.random_seed)
        if len(seeds) == 1:
            raise RuntimeError("Cannot instantiate plane from normal")
        return {"seed": scenario.random_seed}

    monkeypatch.setattr(dataset_module, "_settle_and_capture", settle)
    assert dataset_module.make_scene(base, seed=SEED, index=5) == {"seed": seeds[1]}
    assert len(seeds) == 2 and seeds[0] != seeds[1]

    def always_fail(scenario, *, lights, labels, **_):
        raise RuntimeError("no")

    monkeypatch.setattr(dataset_module, "_settle_and_capture", always_fail)
    with pytest.raises(RuntimeError, match="scene_00005"):
        dataset_module.make_scene(base, seed=SEED, index=5)


def test_the_snapshot_keeps_relative_mesh_files_found(tmp_path):
    """A scenario's relative mesh file travels with the dataset, so a resumed run (which
    loads the dataset's snapshot) finds it even when the scenario's folder is gone."""
    folder = tmp_path / "user"
    (folder / "meshes").mkdir(parents=True)
    shutil.copy(REPO / "scenarios" / "meshes" / "widget.obj", folder / "meshes" / "widget.obj")
    scenario_path = folder / "parts.yaml"
    scenario_path.write_text((REPO / "scenarios" / "mesh_parts.yaml").read_text())
    out = tmp_path / "data"
    out.mkdir()
    base = dataset_module.load_scenario(scenario_path)
    dataset_module._copy_mesh_files(base, scenario_path=scenario_path, out=out)
    (out / "scenario.yaml").write_text(scenario_path.read_text())
    shutil.rmtree(folder)
    snapshot = dataset_module.load_scenario(out / "scenario.yaml")
    assert Path(snapshot.clutter.families[0].file) == (out / "meshes" / "widget.obj").resolve()


def test_select_families_keeps_the_named_families_with_new_shares():
    household = dataset_module.load_scenario(REPO / "scenarios" / "household.yaml")
    chosen = dataset_module.select_families(household, ["ellipsoid=3", "box"])
    assert [(f.family, f.share) for f in chosen.clutter.families] == [("box", 3.0),
                                                                      ("ellipsoid", 3.0)]
    assert len(household.clutter.families) == 6  # the scenario itself is left as it was
    for bad, words in (["cone"], "'cone'"), (["box=0"], "share > 0"), (["box=x"], "box=x"):
        with pytest.raises(PerceptionError, match=words) as error:
            dataset_module.select_families(household, bad)
        assert error.value.key == "--families"


def test_a_dataset_of_chosen_families_snapshots_them_and_resumes_only_with_them(
        tiny_scenario, tmp_path):
    two_families = tmp_path / "two.yaml"
    two_families.write_text(tiny_scenario.read_text().replace(
        "settle_time: 1.0", "settle_time: 1.0\n  families:\n  - family: box\n"
        "    size_range: [0.03, 0.05]\n  - family: cylinder"))
    out = tmp_path / "one_family"
    generate_dataset(scenario_path=two_families, out=out, scenes=1, seed=SEED,
                     families=["cylinder=2"])
    snapshot = dataset_module.load_scenario(out / "scenario.yaml")
    assert [(f.family, f.share) for f in snapshot.clutter.families] == [("cylinder", 2.0)]
    assert snapshot.clutter.count == 4 and snapshot.camera.config.width == WIDTH
    assert json.loads((out / "index.json").read_text())["families"] == ["cylinder=2"]
    assert load_scene(out, read_index(out)[0])["rgb"].shape == (HEIGHT, WIDTH, 3)
    with pytest.raises(PerceptionError, match="same --families"):
        generate_dataset(scenario_path=two_families, out=out, scenes=2, seed=SEED)
    cylinders = dataset_module.load_scenario(tiny_scenario)  # no families: its own cylinders
    assert dataset_module.select_families(cylinders, ["cylinder"]).clutter.count == 4
    with pytest.raises(PerceptionError, match="'box'"):
        dataset_module.select_families(cylinders, ["box"])


def test_the_families_snapshot_keeps_a_mesh_file_relative(tmp_path):
    folder = tmp_path / "user"
    (folder / "meshes").mkdir(parents=True)
    shutil.copy(REPO / "scenarios" / "meshes" / "widget.obj", folder / "meshes" / "widget.obj")
    scenario_path = folder / "parts.yaml"
    scenario_path.write_text((REPO / "scenarios" / "mesh_parts.yaml").read_text())
    text = dataset_module._selected_snapshot_text(scenario_path, ["mesh"])
    body = text.split("\n", 1)[1]  # below the header comment naming the source
    assert "file: meshes/widget.obj" in body and str(tmp_path) not in body
