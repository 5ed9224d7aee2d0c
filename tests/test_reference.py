"""The scenario reference: taken from the dataclasses and checks, and docs/scenario.md in sync."""

import dataclasses
import typing
from pathlib import Path

from station.checks import ConfigProblem, non_negative, positive
from station.reference import _checks_in, collect_sections, main, reference_markdown
from station.scenario import Scenario
from station.sources import DETECTOR_SOURCES

DOCS = Path(__file__).resolve().parents[1] / "docs" / "scenario.md"
REGENERATE = "python -m station.reference --out docs/scenario.md"


def test_committed_docs_match_the_code():
    fresh = reference_markdown()
    assert DOCS.is_file(), f"docs/scenario.md is missing; regenerate it: {REGENERATE}"
    assert DOCS.read_text() == fresh, (
        f"docs/scenario.md is out of date with the scenario dataclasses; regenerate it: "
        f"{REGENERATE}")


def _rows() -> dict:
    return {k.key: k for s in collect_sections() for k in s.keys}


def test_every_project_key_is_listed():
    rows = _rows()

    def walk(obj, prefix):
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            key = f"{prefix}{f.name}"
            if dataclasses.is_dataclass(value):
                yield from walk(value, key + ".")
            elif hasattr(type(value), "__fields__") and not key.endswith("pose"):
                yield from (f"{key}.{g.name}" for g in type(value).__fields__)
            else:
                yield key

    keys = list(walk(Scenario(), ""))
    assert len(keys) > 60
    assert [k for k in keys if k not in rows] == []


def test_rows_carry_type_default_unit_and_range():
    rows = _rows()
    cup = rows["suction.cup_diameter"]
    assert (cup.type, cup.default, cup.unit) == ("float", "0.02", "m")
    assert any(v.startswith("> 0") for v in cup.valid)
    source = rows["detector.source"]
    assert source.valid == [f"one of: {', '.join(DETECTOR_SOURCES)}"]
    assert rows["detector.source"].default == f'"{Scenario().detector.source}"'
    assert rows["planner.approach"].valid == ["vertical, normal or auto"]
    assert rows["task.max_time_s"].unit == "s"
    assert rows["clutter.mass_range"].unit == "kg"
    assert ">= 0" in rows["camera.depth_noise.stddev_m"].valid
    assert "0..1" in rows["camera.depth_noise.dropout_fraction"].valid
    assert rows["drop_bin.pose"].default.startswith("translation [0, 0.34, 0]")
    assert rows["plant_config.time_step"].default == str(Scenario().plant_config.time_step)
    # One comment over kp and kd, "(N·m/rad, N·m·s/rad)": a unit each, in order.
    assert (rows["robot.kp"].unit, rows["robot.kd"].unit) == ("N·m/rad", "N·m·s/rad")
    assert rows["planner.vertical_cone_deg"].description == ""  # Not the approach's.


def _example_check(config: typing.Any) -> None:
    for key in ("a_m", "b_s"):
        positive(f"inner.{key}", getattr(config, key))
    non_negative("c", config.c)
    if config.d not in ("x", "y"):
        raise ConfigProblem("d", f"expected x or y, got {config.d!r}")


def test_ranges_come_from_the_check_calls():
    found = _checks_in(_example_check, env={}, depth=0, seen=set())
    assert found == [("inner.a_m", "> 0"), ("inner.b_s", "> 0"), ("c", ">= 0"),
                     ("d", "x or y")]


def test_cli_writes_the_file(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "ref.md")]) == 0
    text = (tmp_path / "ref.md").read_text()
    assert text.startswith("# Scenario reference")
    for section in ("`suction`", "`planner`", "`camera`", "`replay`"):
        assert f"## {section}" in text
