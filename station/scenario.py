"""The scenario schema: typed dataclasses loaded from YAML, with validation.

The schema follows Drake's ``examples/hardware_sim``: Drake's own config
structs (``SimulatorConfig``, ``MultibodyPlantConfig``, ``CameraConfig``,
``VisualizationConfig``) sit beside the project's sections, and
``pydrake.common.yaml.yaml_load_typed`` fills them in. Every error a user can
cause raises :class:`~station.errors.ScenarioError` with a one-line message
naming the file, the key path and what was expected.
"""


import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
import yaml
from pydrake.common.schema import Transform
from pydrake.common.yaml import yaml_load_typed
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.analysis import SimulatorConfig
from pydrake.visualization import VisualizationConfig

from planning.pick_and_place import PlannerConfig, TaskConfig
from station.bins import BinConfig, bins_overlap_m, check_bin_config, schema_transform
from station.camera import CameraSection, check_camera_section, tote_floor_in_view
from station.checks import ConfigProblem, at_least_one, non_negative, one_of, positive
from station.errors import ScenarioError
from station.objects import (
    ClutterConfig,
    check_clutter_config,
    packed_volume,
    resolve_mesh_file,
    tote_volume,
)
from station.replay import ReplayConfig
from station.sources import DetectorConfig, check_detector_config, detector_weights_path
from station.suction import SuctionConfig, check_lip_tilt_stability, check_suction_config

# Upper bounds no user needs to pass: past them a run would take hours or gigabytes.
MAX_SIMULATION_DURATION_S = 3600.0
MAX_REPLAY_FPS = 240.0
MAX_TASK_ATTEMPTS = 1000
MAX_CANDIDATES_TRIED = 100
# Planner KTO bounds: SNOPT iterations, B-spline control points, wall time per solve (s).
MAX_KTO_ITERATIONS = 10_000
MIN_KTO_CONTROL_POINTS, MAX_KTO_CONTROL_POINTS = 5, 100
MAX_KTO_TIME_BUDGET_S = 10.0
# Longest wait for a released object to come to rest before its drop is judged (s).
MAX_REST_TIMEOUT_S = 30.0
# Most drop spots over the drop bin (each an IK solve when the station is built).
MAX_DROP_SPOTS = 16

# Horizontal reach of the WidowX 250 (published working range 650 mm), less
# the suction tool hanging down for a vertical approach.
WIDOWX_REACH_M = 0.55


@dataclass
class RobotConfig:
    """The arm: model file, where its base sits, its home pose and PD gains."""

    # An SDF/URDF file; a bare name is looked up in station/models/.
    model: str = "wx250s_suction.sdf"
    base_pose: Transform = field(default_factory=lambda: schema_transform([0.0, 0.0, 0.0]))
    # waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate (rad).
    home_positions: list[float] = field(
        default_factory=lambda: [0.0, -1.85, 1.55, 0.0, 0.8, 0.0])
    # PD gains of the joint actuators (N·m/rad, N·m·s/rad), one per joint.
    kp: list[float] = field(default_factory=lambda: [200.0, 400.0, 300.0, 50.0, 50.0, 20.0])
    kd: list[float] = field(default_factory=lambda: [10.0, 20.0, 15.0, 2.0, 2.0, 1.0])


def _default_plant_config() -> MultibodyPlantConfig:
    return MultibodyPlantConfig(
        time_step=0.004, contact_model="hydroelastic_with_fallback",
        discrete_contact_approximation="sap",
        penetration_allowance=0.001, stiction_tolerance=1e-3)


@dataclass
class Scenario:
    """Everything that defines one run of the station."""

    random_seed: int = 0
    # Longest simulated time after the clutter has settled (s); the run ends
    # sooner when the supervisor is done.
    simulation_duration: float = 90.0
    simulator_config: SimulatorConfig = field(default_factory=SimulatorConfig)
    plant_config: MultibodyPlantConfig = field(default_factory=_default_plant_config)
    visualization: VisualizationConfig = field(default_factory=lambda: VisualizationConfig(
        publish_contacts=False, publish_inertia=False, publish_proximity=False))
    robot: RobotConfig = field(default_factory=RobotConfig)
    bin: BinConfig = field(default_factory=BinConfig)
    drop_bin: BinConfig = field(default_factory=lambda: BinConfig(
        pose=schema_transform([0.0, 0.34, 0.0]), inner_size=[0.24, 0.22], wall_height=0.10,
        color=[0.55, 0.55, 0.55, 1.0], compliant_modulus=5e6))
    clutter: ClutterConfig = field(default_factory=ClutterConfig)
    camera: CameraSection = field(default_factory=CameraSection)
    suction: SuctionConfig = field(default_factory=SuctionConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)


# ---------------------------------------------------------------------------
# Loading.


def load_scenario(path: str | Path, *, overrides: dict | None = None) -> Scenario:
    """Loads and validates a scenario file.

    Args:
        path: the YAML file.
        overrides: optional top-level values that replace the file's
            (``random_seed``, ``simulation_duration``), e.g. from the CLI.
    Raises:
        ScenarioError: on a missing file, bad YAML, an unknown key, a wrong
            type or an impossible value.
    """
    path = Path(path)
    name = str(path)
    if path.is_dir():
        raise ScenarioError("is a directory (expected a YAML scenario file)", path=name)
    if not path.is_file():
        raise ScenarioError("file not found (expected a YAML scenario file)", path=name)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"cannot read the file ({type(e).__name__}: "
                            f"{str(e).splitlines()[0] if str(e) else ''})", path=name) from None
    try:
        raw = yaml.load(text, Loader=_TaggedLoader)
    except _DuplicateKey as e:
        raise ScenarioError(f"duplicate key at line {e.line} (each key may appear once in "
                            "a mapping)", path=name, key=e.key) from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ScenarioError(f"YAML syntax error{where}: {problem}", path=name) from None
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ScenarioError("expected a mapping of scenario sections at the top level",
                            path=name)
    _check_keys_and_types(raw, Scenario, key="", path=name)
    try:
        scenario = yaml_load_typed(schema=Scenario, data=text if raw else "{}")
    except Exception as e:  # Drake's loader reports type errors as RuntimeError/ValueError.
        message = (str(e).splitlines() or [type(e).__name__])[0]
        raise ScenarioError(f"cannot load the scenario: {message}", path=name) from None
    for key, value in (overrides or {}).items():
        if value is not None:
            setattr(scenario, key, value)
    for family in scenario.clutter.families:  # Mesh files relative to the scenario file.
        if family.file:
            family.file = str(resolve_mesh_file(family.file, name).absolute())
    validate_scenario(scenario, path=name)
    if scenario.detector.weights:  # Resolved once, relative to the scenario file if there.
        scenario.detector.weights = str(detector_weights_path(scenario.detector, name))

    return scenario


class _DuplicateKey(yaml.YAMLError):
    """A key given twice in one mapping (YAML's "last one wins" would hide a typo)."""

    def __init__(self, key: str, line: int):
        super().__init__(f"duplicate key {key!r} at line {line}")
        self.key = key
        self.line = line


class _TaggedLoader(yaml.SafeLoader):
    """A YAML loader that accepts Drake's type tags (``!Rpy``, ``!FovDegrees``) and refuses
    duplicate keys."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: set = set()
        for key_node, _ in node.value:
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else None
            if key is not None and key in seen and key != "<<":
                raise _DuplicateKey(str(key), key_node.start_mark.line + 1)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _construct_tagged(loader: yaml.SafeLoader, tag_suffix: str, node: yaml.Node):
    if isinstance(node, yaml.MappingNode):
        value = loader.construct_mapping(node, deep=True)
    elif isinstance(node, yaml.SequenceNode):
        value = loader.construct_sequence(node, deep=True)
    else:
        value = loader.construct_scalar(node)
    return _Tagged(tag_suffix, value)


@dataclass
class _Tagged:
    tag: str
    value: typing.Any


_TaggedLoader.add_multi_constructor("!", _construct_tagged)


def _schema_fields(schema: type) -> dict[str, typing.Any] | None:
    """Field names and types of a dataclass or a Drake bound struct, else None."""
    if dataclasses.is_dataclass(schema):
        hints = typing.get_type_hints(schema)
        return {f.name: hints[f.name] for f in dataclasses.fields(schema)}
    fields = getattr(schema, "__fields__", None)
    if fields is not None:
        return {f.name: f.type for f in fields}
    return None


_YAML12_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")
_SCALAR_NAMES = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}


def _check_keys_and_types(raw: typing.Any, schema: typing.Any, *, key: str, path: str) -> None:
    """Walks the raw YAML beside the schema; names the first unknown key or wrong type."""
    if isinstance(raw, _Tagged):
        schema = _pick_tagged_alternative(schema, raw.tag)
        raw = raw.value
    origin = typing.get_origin(schema)
    if origin is typing.Union or origin is types.UnionType:  # Optional[X] and X | None
        options = [a for a in typing.get_args(schema) if a is not type(None)]
        if raw is None and len(options) < len(typing.get_args(schema)):
            return
        schema = options[0]
        origin = typing.get_origin(schema)
    if origin is list:
        if not isinstance(raw, list):
            raise ScenarioError(f"expected a list, got {_describe(raw)}", path=path, key=key)
        (item_type,) = typing.get_args(schema) or (typing.Any,)
        for i, item in enumerate(raw):
            _check_keys_and_types(item, item_type, key=f"{key}[{i}]", path=path)
        return
    fields = _schema_fields(schema) if isinstance(schema, type) else None
    if fields is not None:
        if not isinstance(raw, dict):
            raise ScenarioError(f"expected a mapping, got {_describe(raw)}", path=path, key=key)
        for name, value in raw.items():
            sub_key = f"{key}.{name}" if key else str(name)
            if name not in fields:
                known = ", ".join(fields)
                raise ScenarioError(f"unknown key (expected one of: {known})",
                                    path=path, key=sub_key)
            _check_keys_and_types(value, fields[name], key=sub_key, path=path)
        return
    if schema in _SCALAR_NAMES:
        ok = isinstance(raw, schema) and not (schema is not bool and isinstance(raw, bool))
        if schema is float and isinstance(raw, int) and not isinstance(raw, bool):
            ok = True
        if schema is float and isinstance(raw, str) and _YAML12_FLOAT.fullmatch(raw):
            ok = True  # 1e6 or 1.0e6: a number to YAML 1.2 and to Drake, a string to PyYAML.
        if not ok:
            raise ScenarioError(f"expected {_SCALAR_NAMES[schema]}, got {_describe(raw)}",
                                path=path, key=key)


def _pick_tagged_alternative(schema: typing.Any, tag: str) -> typing.Any:
    for option in typing.get_args(schema) or (schema,):
        if getattr(option, "__name__", None) == tag:
            return option
    return typing.Any  # A tag this walker does not know: Drake's loader judges it.


def _describe(raw: typing.Any) -> str:
    if isinstance(raw, dict):
        return "a mapping"
    if isinstance(raw, list):
        return "a list"
    if raw is None:
        return "nothing"
    return f"{type(raw).__name__} {raw!r}"


# ---------------------------------------------------------------------------
# Validation of values: each section checks itself beside its system; this walks them
# and adds the checks that span sections.


def validate_scenario(scenario: Scenario, *, path: str = "<scenario>") -> None:
    """Raises ScenarioError naming the first impossible value."""
    sections = (
        ("", lambda _: _check_top_level(scenario)),
        ("robot", check_robot_config),
        ("bin", check_bin_config),
        ("drop_bin", check_bin_config),
        ("clutter", lambda c: check_clutter_config(c, tote=scenario.bin, scenario_path=path)),
        ("camera", lambda c: check_camera_section(c, tote=scenario.bin)),
        ("suction", lambda c: _check_suction(c, time_step=scenario.plant_config.time_step)),
        ("detector", lambda c: check_detector_config(c, scenario_path=path)),
        ("planner", lambda c: _check_planner(c, suction=scenario.suction)),
        ("task", _check_task),
        ("replay", _check_replay),
    )
    for name, check in sections:
        try:
            check(getattr(scenario, name) if name else None)
            if name in ("bin", "drop_bin"):
                _check_within_reach(getattr(scenario, name), scenario.robot.base_pose)
            if name == "drop_bin":
                _check_bins_apart(scenario.bin, scenario.drop_bin)
        except ConfigProblem as problem:
            key = f"{name}.{problem.key}" if name else problem.key
            raise ScenarioError(problem.message, path=path, key=key) from None


# Below this share of the tote's floor in the camera's image, a run is warned.
MIN_FLOOR_IN_VIEW = 0.9


def scenario_warnings(scenario: Scenario, *, path: str = "<scenario>") -> list[str]:
    """Valid but likely unintended settings, one line each (``path: key: what``): a
    camera that sees only part of the tote's floor never picks what lies outside it, and
    a drop bin smaller than the clutter's loose bulk overflows (deliveries pile over its
    rim and slide off: ``missed_drop_bin``)."""
    warnings = []
    seen = tote_floor_in_view(scenario.camera, tote=scenario.bin)
    if seen < MIN_FLOOR_IN_VIEW:
        warnings.append(f"{path}: camera.config.X_PB: the camera sees {seen:.0%} of the "
                        f"tote's floor (expected all of it); objects outside its image are "
                        f"never picked")
    bulk, holds = packed_volume(scenario.clutter), tote_volume(scenario.drop_bin)
    if bulk > holds:
        warnings.append(f"{path}: drop_bin.inner_size: the clutter packs to about "
                        f"{bulk * 1e3:.1f} L and the drop bin holds {holds * 1e3:.1f} L up to "
                        f"its rim; late deliveries will pile over it and miss (enlarge "
                        f"drop_bin.inner_size or wall_height)")
    return warnings


def _check_top_level(scenario: Scenario) -> None:
    non_negative("random_seed", scenario.random_seed)
    non_negative("simulation_duration", scenario.simulation_duration)
    _at_most("simulation_duration", scenario.simulation_duration, MAX_SIMULATION_DURATION_S,
            why="an hour of simulated time; run longer tasks as several runs")
    positive("plant_config.time_step", scenario.plant_config.time_step)


def _check_suction(suction: SuctionConfig, *, time_step: float) -> None:
    check_suction_config(suction)
    if suction.lip_tilt_frequency_hz is not None:
        check_lip_tilt_stability(suction, time_step)


def check_robot_config(robot: RobotConfig) -> None:
    """Raises ConfigProblem naming the first impossible RobotConfig value."""
    for key in ("home_positions", "kp", "kd"):
        values = getattr(robot, key)
        if len(values) != 6:
            raise ConfigProblem(key, f"expected 6 values (one per joint), got {len(values)}")
    for key in ("kp", "kd"):
        for i, value in enumerate(getattr(robot, key)):
            non_negative(f"{key}[{i}]", value)
    _deterministic_pose(robot.base_pose, "base_pose")


def _check_within_reach(config: BinConfig, base_pose: Transform) -> None:
    far = _farthest_floor_corner(config, config.pose.GetDeterministicValue(),
                                 base_pose.GetDeterministicValue())
    if far > WIDOWX_REACH_M:
        raise ConfigProblem("pose", f"expected the bin within the arm's reach of "
                            f"{WIDOWX_REACH_M} m from robot.base_pose, but a corner is "
                            f"{far:.3f} m away")


def _check_planner(planner: PlannerConfig, *, suction: SuctionConfig) -> None:
    if planner.approach not in ("vertical", "normal", "auto"):
        raise ConfigProblem("approach", f"expected vertical, normal or auto, got "
                            f"{planner.approach!r}")
    if not 0 <= planner.vertical_cone_deg <= planner.max_tilt_deg < 90:
        raise ConfigProblem("max_tilt_deg",
                            "expected 0 <= vertical_cone_deg <= max_tilt_deg < 90")
    if not 0 <= planner.fallback_lean_deg < suction.max_seal_angle_deg:
        raise ConfigProblem("fallback_lean_deg",
                            f"expected 0 <= lean < suction.max_seal_angle_deg "
                            f"({suction.max_seal_angle_deg}), got {planner.fallback_lean_deg}")
    if not 0 <= planner.press_on_within_deg <= 90:
        raise ConfigProblem("press_on_within_deg",
                            f"expected 0..90 degrees, got {planner.press_on_within_deg}")
    if planner.lift_direction not in ("up", "axis"):
        raise ConfigProblem("lift_direction",
                            f"expected up or axis, got {planner.lift_direction!r}")
    for key in ("pregrasp_standoff_m", "lift_height_m", "carry_clearance_m", "drop_height_m",
                "update_period_s", "velocity_limit", "acceleration_limit"):
        positive(key, getattr(planner, key))
    for key in ("descend_overshoot_m", "seated_gap_m", "askew_ease_off_m", "askew_seated_gap_m",
                "suppress_radius_m", "seal_wait_s", "no_seal_wait_s", "release_wait_s"):
        non_negative(key, getattr(planner, key))
    at_least_one("max_candidates_tried", planner.max_candidates_tried)
    if planner.max_no_seals_per_object < 0:
        raise ConfigProblem("max_no_seals_per_object",
                            f"expected >= 0 (0: never), got {planner.max_no_seals_per_object}")
    at_least_one("drop_spots", planner.drop_spots)
    _at_most("drop_spots", planner.drop_spots, MAX_DROP_SPOTS,
             why="each is an IK solve when the station is built")
    if not (math.isfinite(planner.drop_spread) and 0 <= planner.drop_spread < 1):
        raise ConfigProblem("drop_spread", f"expected a fraction of the drop bin's half "
                            f"sizes in 0..1 (1 is on the walls), got {planner.drop_spread}")
    for key in ("line_retime", "descend_retime"):
        one_of(key, getattr(planner, key), ("toppra", "trapezoid", "fastest"))
    non_negative("view_margin_m", planner.view_margin_m)
    positive("rest_speed_m_s", planner.rest_speed_m_s)
    non_negative("rest_hold_s", planner.rest_hold_s)
    if not planner.release_wait_s <= planner.rest_timeout_s <= MAX_REST_TIMEOUT_S:
        raise ConfigProblem("rest_timeout_s", f"expected release_wait_s "
                            f"({planner.release_wait_s}) <= rest_timeout_s <= "
                            f"{MAX_REST_TIMEOUT_S:g} (a dropped object is at rest long "
                            f"before), got {planner.rest_timeout_s}")
    one_of("move_planner", planner.move_planner, ("toppra", "kto"))
    positive("kto_time_budget_s", planner.kto_time_budget_s)
    _at_most("kto_time_budget_s", planner.kto_time_budget_s, MAX_KTO_TIME_BUDGET_S,
             why="a plan that slow would stall the arm")
    at_least_one("kto_max_iterations", planner.kto_max_iterations)
    _at_most("kto_max_iterations", planner.kto_max_iterations, MAX_KTO_ITERATIONS,
             why="SNOPT converges in far fewer or not at all")
    if not MIN_KTO_CONTROL_POINTS <= planner.kto_control_points <= MAX_KTO_CONTROL_POINTS:
        raise ConfigProblem("kto_control_points",
                            f"expected {MIN_KTO_CONTROL_POINTS} to {MAX_KTO_CONTROL_POINTS} "
                            f"(a cubic B-spline needs 5 to pass a via point; more only "
                            f"slows the solve), got {planner.kto_control_points}")
    if not 0 <= planner.let_go_s <= planner.release_wait_s:
        raise ConfigProblem("let_go_s", f"expected 0 <= let_go_s <= release_wait_s "
                            f"({planner.release_wait_s}), got {planner.let_go_s}")
    _at_most("max_candidates_tried", planner.max_candidates_tried, MAX_CANDIDATES_TRIED,
            why="more candidates than a capture yields")


def _check_task(task: TaskConfig) -> None:
    for key in ("max_attempts", "max_consecutive_failures"):
        at_least_one(key, getattr(task, key))
        _at_most(key, getattr(task, key), MAX_TASK_ATTEMPTS,
                why="far more attempts than a tote holds objects")
    if not task.max_time_s > 0:
        raise ConfigProblem("max_time_s", f"expected a positive time, got {task.max_time_s}")


def _check_replay(replay: ReplayConfig) -> None:
    positive("frames_per_second", replay.frames_per_second)
    _at_most("frames_per_second", replay.frames_per_second, MAX_REPLAY_FPS,
            why="past what a browser shows, and the replay grows with it")
    check_output_name("path", replay.path)


def check_output_name(key: str, name: str) -> None:
    """An output file name must stay inside the run's output directory: relative, with no
    ``..``, so that a shared scenario cannot overwrite files elsewhere."""
    if not name or not name.strip():
        raise ConfigProblem(key, "expected a file name such as replay.html")
    pure = PurePosixPath(name.replace("\\", "/"))
    if pure.is_absolute() or Path(name).is_absolute() or ".." in pure.parts or (
            len(name) > 1 and name[1] == ":"):
        raise ConfigProblem(key, f"expected a relative file name inside --out (no absolute "
                            f"path, no '..'), got {name!r}")
    if pure.name in ("", ".") or name.endswith(("/", "\\")):
        raise ConfigProblem(key, f"expected a file name, got the directory {name!r}")


def _at_most(key: str, value: float, bound: float, *, why: str) -> None:
    """An upper bound, explained: no run needs more, and past it a run hangs or eats memory."""
    if value > bound:
        raise ConfigProblem(key, f"expected at most {bound:g} ({why}), got {value}")


def _deterministic_pose(transform: Transform, key: str) -> RigidTransform:
    if transform.base_frame not in (None, "", "world"):
        raise ConfigProblem(f"{key}.base_frame",
                            f"expected the world frame, got {transform.base_frame!r}")
    try:
        return transform.GetDeterministicValue()
    except Exception as e:
        raise ConfigProblem(key, f"expected a deterministic pose: "
                            f"{str(e).splitlines()[0]}") from None


def _check_bins_apart(tote: BinConfig, drop_bin: BinConfig) -> None:
    overlap = bins_overlap_m(tote, drop_bin)
    if overlap > 0:
        raise ConfigProblem("pose", f"expected the drop bin clear of the tote (bin), but "
                            f"their walls pass {overlap * 1000:.1f} mm into each other")


def _farthest_floor_corner(config: BinConfig, X_WB: RigidTransform,
                           X_WR: RigidTransform) -> float:
    """Horizontal distance from the robot base to the bin's farthest inner floor corner."""
    hx, hy = (s / 2 for s in config.inner_size)
    corners = [(sx * hx, sy * hy, config.floor_thickness)
               for sx in (-1, 1) for sy in (-1, 1)]
    distances = []
    for corner in corners:
        p_RQ = X_WR.inverse() @ (X_WB @ np.array(corner))
        distances.append(float(np.hypot(p_RQ[0], p_RQ[1])))
    return max(distances)
