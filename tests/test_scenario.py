"""Scenario loading: the shipped files load, and each kind of bad input names file and key."""

import pytest

from station.bins import bins_overlap_m
from station.errors import ScenarioError
from station.scenario import Scenario, load_scenario, scenario_warnings, validate_scenario
from tests.conftest import CYLINDERS, REPO


def test_shipped_scenarios_load():
    for path in sorted((REPO / "scenarios").glob("*.yaml")):
        scenario = load_scenario(path)
        assert isinstance(scenario, Scenario)


def test_cylinders_scenario_values():
    s = load_scenario(CYLINDERS)
    assert s.clutter.count == 10
    assert s.clutter.radius_range == [0.020, 0.035]
    assert s.clutter.length_range == [0.040, 0.120]
    assert s.clutter.mass_range == [0.020, 0.150]
    assert s.camera.config.width == 640 and s.camera.config.height == 480
    assert s.camera.config.depth and s.camera.config.label
    assert 0.6 <= s.camera.config.X_PB.GetDeterministicValue().translation()[2] <= 0.7
    assert s.bin.inner_size == [0.22, 0.30]
    assert len(s.clutter.colors) >= 4


def test_partial_sections_keep_defaults(write_scenario):
    path = write_scenario("camera:\n  config:\n    width: 320\nclutter:\n  count: 3\n")
    s = load_scenario(path)
    assert s.camera.config.width == 320
    assert s.camera.config.height == 480  # The project's default, not Drake's.
    assert s.camera.config.depth
    assert s.clutter.count == 3
    assert s.clutter.radius_range == [0.020, 0.035]


def test_overrides_replace_values():
    s = load_scenario(CYLINDERS, overrides={"random_seed": 99, "simulation_duration": None})
    assert s.random_seed == 99
    assert s.simulation_duration == load_scenario(CYLINDERS).simulation_duration


def _error(path) -> str:
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message
    return message


def test_missing_file(tmp_path):
    message = _error(tmp_path / "nope.yaml")
    assert "not found" in message


def test_yaml_syntax_error(write_scenario):
    message = _error(write_scenario("clutter:\n  count: 3\n   bad: [1, 2\n"))
    assert "YAML syntax error" in message and "line" in message


def test_unknown_key_names_its_path(write_scenario):
    message = _error(write_scenario("clutter:\n  cuont: 3\n"))
    assert "clutter.cuont" in message and "unknown key" in message


def test_unknown_key_in_drake_struct(write_scenario):
    message = _error(write_scenario("camera:\n  config:\n    widht: 3\n"))
    assert "camera.config.widht" in message


def test_wrong_type(write_scenario):
    message = _error(write_scenario("clutter:\n  count: many\n"))
    assert "clutter.count" in message and "integer" in message
    message = _error(write_scenario("bin:\n  inner_size: 0.3\n"))
    assert "bin.inner_size" in message and "list" in message


@pytest.mark.parametrize("text, key, words", [
    ("clutter:\n  mass_range: [-0.1, 0.1]\n", "clutter.mass_range", ">="),
    ("clutter:\n  count: -1\n", "clutter.count", "0..200"),
    ("clutter:\n  count: 60\n", "clutter.count", "fits in the tote"),
    ("clutter:\n  radius_range: [0.04, 0.02]\n", "clutter.radius_range", "min <= max"),
    ("clutter:\n  length_range: [0.1]\n", "clutter.length_range", "[min, max]"),
    ("bin:\n  pose:\n    translation: [1.5, 0.0, 0.0]\n", "bin.pose", "reach"),
    ("drop_bin:\n  pose:\n    translation: [0.0, -0.9, 0.0]\n", "drop_bin.pose", "reach"),
    ("camera:\n  config:\n    clipping_far: 0.3\n", "camera.config.clipping_far", "sees the tote"),
    ("camera:\n  config:\n    z_near: 0.7\n    z_far: 2.0\n", "camera.config.clipping_near",
     "sees the tote"),
    ("camera:\n  config:\n    depth: false\n", "camera.config.depth", "depth image"),
    ("robot:\n  home_positions: [0, 0, 0]\n", "robot.home_positions", "6 values"),
    ("simulation_duration: -1\n", "simulation_duration", ">= 0"),
    ("replay:\n  frames_per_second: 0\n", "replay.frames_per_second", "positive"),
    ("camera:\n  depth_noise:\n    dropout_fraction: 2\n", "camera.depth_noise.dropout_fraction",
     "0..1"),
    ("camera:\n  config:\n    renderer_class: RenderEngineGl\n", "camera.config.renderer_class",
     "RenderEngineVtk"),
    ("planner:\n  lift_direction: sideways\n", "planner.lift_direction", "up or axis"),
    ("planner:\n  seated_gap_m: -0.001\n", "planner.seated_gap_m", ">= 0"),
    ("planner:\n  fallback_lean_deg: 25\n", "planner.fallback_lean_deg", "max_seal_angle"),
    ("planner:\n  press_on_within_deg: 120\n", "planner.press_on_within_deg", "0..90"),
    ("planner:\n  askew_ease_off_m: -0.003\n", "planner.askew_ease_off_m", ">= 0"),
    ("planner:\n  askew_seated_gap_m: -0.002\n", "planner.askew_seated_gap_m", ">= 0"),
    ("suction:\n  lip_tilt_frequency_hz: 60\n", "suction.lip_tilt_frequency_hz", "time step 0.004"),
    ("suction:\n  lip_tilt_damping_ratio: -0.5\n", "suction.lip_tilt_damping_ratio", ">= 0"),
    ("drop_bin:\n  compliant_modulus: 0\n", "drop_bin.compliant_modulus", "positive"),
    ("drop_bin:\n  pose:\n    translation: [0.25, 0.10, 0.0]\n", "drop_bin.pose",
     "clear of the tote"),
])
def test_impossible_values(write_scenario, text, key, words):
    message = _error(write_scenario(text))
    assert key in message and words in message


def test_bins_apart_by_their_turned_walls_or_by_height_load(write_scenario):
    """The overlap test follows each bin's own axes: a small drop bin turned 45 degrees by
    the tote's near corner, whose axis-aligned box would overlap the tote's, is clear of it;
    so is a drop bin over the tote's footprint but above its rim."""
    turned = ("drop_bin:\n  inner_size: [0.10, 0.10]\n  pose:\n"
              "    translation: [0.112, 0.228, 0.0]\n    rotation: !Rpy { deg: [0, 0, 45] }\n")
    scenario = load_scenario(write_scenario(turned))
    assert bins_overlap_m(scenario.bin, scenario.drop_bin) == 0.0
    closer = turned.replace("[0.112, 0.228, 0.0]", "[0.142, 0.198, 0.0]")  # 42 mm closer
    assert "drop_bin.pose" in _error(write_scenario(closer))
    lifted = "drop_bin:\n  pose:\n    translation: [0.25, 0.10, 0.25]\n"
    above = load_scenario(write_scenario(lifted))
    assert bins_overlap_m(above.bin, above.drop_bin) == 0.0  # The overlap case, 25 cm up.


def test_camera_looking_away(write_scenario):
    text = ("camera:\n  config:\n    X_PB:\n      translation: [0.3, 0, 0.65]\n"
            "      rotation: !Rpy { deg: [0, 0, 0] }\n")
    message = _error(write_scenario(text))
    assert "camera.config.X_PB" in message


def test_shipped_scenarios_see_the_whole_tote():
    for path in sorted((REPO / "scenarios").glob("*.yaml")):
        assert scenario_warnings(load_scenario(path), path=str(path)) == [], path


def test_a_camera_that_sees_part_of_the_tote_is_warned(write_scenario):
    # The overhead camera moved 12 cm along the tote: valid (it sees the tote's centre),
    # but a strip of the floor is out of the image.
    text = ("camera:\n  config:\n    X_PB:\n      translation: [0.42, 0, 0.45]\n"
            "      rotation: !Rpy { deg: [180, 0, 90] }\n")
    path = write_scenario(text)
    scenario = load_scenario(path)
    (warning,) = scenario_warnings(scenario, path=str(path))
    assert str(path) in warning and "camera.config.X_PB" in warning
    share = int(warning.split("sees ")[1].split("%")[0])
    assert 40 <= share < 90


def test_a_drop_bin_smaller_than_the_clutter_is_warned(write_scenario):
    # Twelve of mixed's cylinders (about 6.5 L loose) into the 5.3 L default drop bin.
    clutter = ("clutter:\n  count: 12\n  radius_range: [0.012, 0.045]\n"
               "  length_range: [0.030, 0.160]\n")
    path = write_scenario(clutter)
    (warning,) = scenario_warnings(load_scenario(path), path=str(path))
    assert warning.startswith(f"{path}: drop_bin.inner_size: ")
    assert "6.5 L" in warning and "5.3 L" in warning
    roomy = write_scenario(clutter + "drop_bin:\n  inner_size: [0.30, 0.28]\n", "roomy.yaml")
    assert scenario_warnings(load_scenario(roomy), path=str(roomy)) == []


def test_validate_defaults_pass():
    validate_scenario(Scenario())


@pytest.mark.parametrize("name", ["/tmp/elsewhere.html", "../../x.html", "runs/../../x.html",
                                  "..\\x.html", "C:/x.html", "sub/"])
def test_replay_path_must_stay_inside_out(write_scenario, name):
    message = _error(write_scenario(f"replay:\n  path: {name!r}\n"))
    assert "replay.path" in message and ("inside --out" in message or "file name" in message)


def test_replay_path_in_a_subfolder_is_fine(write_scenario):
    assert load_scenario(write_scenario("replay:\n  path: replays/run.html\n")).replay.path


@pytest.mark.parametrize("text, key", [
    ("camera:\n  config:\n    width: 100000\n", "camera.config.width"),
    ("camera:\n  config:\n    height: 100000\n", "camera.config.height"),
    ("camera:\n  depth_noise:\n    hole_radius_px: 100000\n", "camera.depth_noise.hole_radius_px"),
    ("simulation_duration: 1.0e9\n", "simulation_duration"),
    ("replay:\n  frames_per_second: 1.0e6\n", "replay.frames_per_second"),
    ("task:\n  max_attempts: 10000000\n", "task.max_attempts"),
    ("planner:\n  max_candidates_tried: 10000000\n", "planner.max_candidates_tried"),
    ("detector:\n  source: oracle\n  top_k: 10000000\n", "detector.top_k"),
])
def test_absurd_sizes_have_an_explained_upper_bound(write_scenario, text, key):
    message = _error(write_scenario(text))
    assert key in message and "at most" in message and "(" in message  # The bound's reason.


@pytest.mark.parametrize("text, key", [
    ("clutter:\n  count: 3\n  count: 4\n", "count"),
    ("clutter:\n  count: 3\nclutter:\n  count: 4\n", "clutter"),
    ("camera:\n  config:\n    X_PB:\n      rotation: !Rpy { deg: [0, 0, 0], deg: [1, 1, 1] }\n",
     "deg"),
])
def test_duplicate_keys_are_errors(write_scenario, text, key):
    message = _error(write_scenario(text))
    assert "duplicate key" in message and f": {key}:" in message and "line" in message


def test_a_directory_is_not_reported_as_missing(tmp_path):
    message = _error(tmp_path)
    assert "is a directory" in message and "not found" not in message


def test_the_default_source_is_the_unet_as_the_readme_says(write_scenario):
    assert Scenario().detector.source == "unet"
    assert load_scenario(write_scenario("")).detector.source == "unet"
    readme = (REPO / "README.md").read_text()
    assert "`source: unet` (default)" in readme


def test_min_score_defaults_per_source_and_a_set_one_wins(write_scenario):
    from station.sources import MIN_SCORE, min_score_of

    assert min_score_of(load_scenario(CYLINDERS).detector) == MIN_SCORE["unet"] == 0.3
    heuristic = load_scenario(write_scenario("detector:\n  source: heuristic\n"))
    assert min_score_of(heuristic.detector) == MIN_SCORE["heuristic"] == 0.05
    set_one = load_scenario(write_scenario("detector:\n  min_score: 0.7\n", name="set.yaml"))
    assert min_score_of(set_one.detector) == 0.7
    message = _error(write_scenario("detector:\n  min_score: 1.5\n", name="bad.yaml"))
    assert "min_score" in message and "0..1" in message


def test_a_fallback_min_score_out_of_0_to_1_is_refused(write_scenario):
    ok = load_scenario(write_scenario("detector:\n  fallback_min_score: 0.1\n"))
    assert ok.detector.fallback_min_score == 0.1
    message = _error(write_scenario("detector:\n  fallback_min_score: 1.5\n", name="bad.yaml"))
    assert "bad.yaml" in message and "fallback_min_score" in message and "0..1" in message


@pytest.mark.parametrize("key", ["min_score", "fallback_min_score"])
def test_an_optional_number_of_the_wrong_type_names_its_key(write_scenario, key):
    # X | None fields are checked as X is (they once fell through to Drake's loader,
    # whose message named no key); null still loads as None.
    message = _error(write_scenario(f"detector:\n  {key}: abc\n", name="bad.yaml"))
    assert f"detector.{key}" in message and "expected a number" in message
    assert getattr(load_scenario(write_scenario(f"detector:\n  {key}: null\n")).detector,
                   key) is None
