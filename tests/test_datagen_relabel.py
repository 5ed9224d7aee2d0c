"""Relabelling a dataset's mesh objects with the current seal rules, from its saved scenes."""

import json

import numpy as np
import pytest

import station.datagen.relabel as relabel_module
from perception.encoding import PerceptionError
from perception.scene_files import object_family, read_scene, write_npz
from station.datagen.dataset import generate_dataset
from station.datagen.relabel import RECORD, main, relabel_dataset
from tests.conftest import REPO

HOUSEHOLD = REPO / "scenarios" / "household.yaml"


@pytest.fixture(scope="module")
def household_scene(tmp_path_factory):
    """One scene of four household objects (two of them procedural meshes), 160x120."""
    text = HOUSEHOLD.read_text().replace("count: 14", "count: 4").replace(
        "width: 640", "width: 160").replace("height: 480", "height: 120").replace(
        "settle_time: 2.5", "settle_time: 1.0")
    scenario = tmp_path_factory.mktemp("scenario") / "tiny_household.yaml"
    scenario.write_text(text)
    out = tmp_path_factory.mktemp("data") / "household"
    generate_dataset(scenario_path=scenario, out=out, scenes=1, seed=5)
    return out


def _copy(dataset, tmp_path):
    copy = tmp_path / "copy"
    copy.mkdir()
    for path in dataset.iterdir():
        (copy / path.name).write_bytes(path.read_bytes())
    return copy


def test_relabelling_with_unchanged_rules_reproduces_the_generator(household_scene, tmp_path):
    data = _copy(household_scene, tmp_path)
    made = read_scene(data / "scene_00000.npz")
    for every_object in (False, True):
        (data / RECORD).unlink(missing_ok=True)
        totals = relabel_dataset(data, every_object=every_object)
        assert totals["scenes"] == 1 and totals["pixels"] > 0
        assert totals["after"] == totals["before"] > 0
        np.testing.assert_array_equal(read_scene(data / "scene_00000.npz")["mask"], made["mask"])


def test_stale_labels_are_replaced_and_a_done_scene_is_skipped(household_scene, tmp_path,
                                                                monkeypatch):
    data = _copy(household_scene, tmp_path)
    scene = read_scene(data / "scene_00000.npz")
    write_npz(data / "scene_00000.npz", {**scene, "mask": np.zeros_like(scene["mask"])})
    totals = relabel_dataset(data)
    assert totals["before"] == 0 and totals["after"] > 0
    relabelled = read_scene(data / "scene_00000.npz")["mask"]
    meshes = np.isin(scene["label"], [i for i, r in zip(
        scene["object_specs"][:, 3].astype(int), json.loads(str(scene["objects_json"])),
        strict=True) if r["class"] == "MeshSpec"])
    np.testing.assert_array_equal(relabelled[meshes], scene["mask"][meshes])
    assert not relabelled[~meshes].any()  # other objects keep their (here zeroed) labels
    assert relabel_dataset(data)["scenes"] == 0  # done with these rules
    monkeypatch.setattr(relabel_module, "RULES_VERSION", "newer-rules")
    assert relabel_dataset(data)["scenes"] == 1  # new rules: done again


def test_bad_datasets_fail_in_one_line_naming_the_file(household_scene, tmp_path, capsys):
    assert main(["--data", str(tmp_path / "missing")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "index.json" in lines[0]
    data = _copy(household_scene, tmp_path)
    scene = read_scene(data / "scene_00000.npz")
    records = json.loads(str(scene["objects_json"]))
    mesh = next(r for r in records if r["class"] == "MeshSpec")
    mesh["path"] = str(tmp_path / "gone.obj")
    write_npz(data / "scene_00000.npz", {**scene, "objects_json": np.array(json.dumps(records))})
    with pytest.raises(PerceptionError, match="gone.obj"):
        relabel_dataset(data)
    del scene["objects_json"]
    write_npz(data / "scene_00000.npz", scene)
    with pytest.raises(PerceptionError, match="scene_00000.npz: objects_json: .*missing"):
        relabel_dataset(data)
    (data / "scene_00000.npz").write_bytes(b"not a zip")
    assert main(["--data", str(data)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "scene_00000.npz" in lines[0] and "cannot read" in lines[0]
    (data / "scenario.yaml").write_text("bin: [not a mapping\n")
    assert main(["--data", str(data)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "scenario.yaml" in lines[0]


def test_families_relabels_only_the_objects_of_those_families(household_scene, tmp_path):
    data = _copy(household_scene, tmp_path)
    scene = read_scene(data / "scene_00000.npz")
    records = json.loads(str(scene["objects_json"]))
    bodies = scene["object_specs"][:, 3].astype(int)
    positive = [(object_family(r), b) for r, b in zip(records, bodies, strict=True)
                if scene["mask"][scene["label"] == b].any()]
    family = positive[0][0]
    chosen = np.isin(scene["label"], [b for r, b in zip(records, bodies, strict=True)
                                      if object_family(r) == family])
    write_npz(data / "scene_00000.npz", {**scene, "mask": np.zeros_like(scene["mask"])})
    assert main(["--data", str(data), "--families", family]) == 0
    relabelled = read_scene(data / "scene_00000.npz")["mask"]
    np.testing.assert_array_equal(relabelled[chosen], scene["mask"][chosen])
    assert not relabelled[~chosen].any()  # the other families keep their (zeroed) labels
    assert json.loads((data / RECORD).read_text())["rules"].endswith(f"+families:{family}")
    with pytest.raises(PerceptionError, match="elipsoid"):  # misspelt: refused, not a no-op
        relabel_dataset(data, families=["elipsoid"])
