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
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from pydrake.common.schema import Rotation, Transform
from pydrake.common.yaml import yaml_load_typed
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.analysis import SimulatorConfig
from pydrake.systems.sensors import CameraConfig
from pydrake.visualization import VisualizationConfig

from planning.pick_and_place import PlannerConfig, TaskConfig
from station.errors import ScenarioError
from station.suction import SuctionConfig, config_problem

# Horizontal reach of the WidowX 250 (published working range 650 mm), less
# the suction tool hanging down for a vertical approach.
WIDOWX_REACH_M = 0.55


def _transform(xyz: list[float], rpy_deg: list[float] | None = None) -> Transform:
    result = Transform(translation=np.array(xyz, dtype=float))
    if rpy_deg is not None:
        result.rotation = Rotation(value=Rotation.Rpy(deg=np.array(rpy_deg, dtype=float)))
    return result


@dataclass
class RobotConfig:
    """The arm: model file, where its base sits, its home pose and PD gains."""

    # An SDF/URDF file; a bare name is looked up in station/models/.
    model: str = "wx250s_suction.sdf"
    base_pose: Transform = field(default_factory=lambda: _transform([0.0, 0.0, 0.0]))
    # waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate (rad).
    home_positions: list[float] = field(
        default_factory=lambda: [0.0, -1.85, 1.55, 0.0, 0.8, 0.0])
    # PD gains of the joint actuators (N·m/rad, N·m·s/rad), one per joint.
    kp: list[float] = field(default_factory=lambda: [200.0, 400.0, 300.0, 50.0, 50.0, 20.0])
    kd: list[float] = field(default_factory=lambda: [10.0, 20.0, 15.0, 2.0, 2.0, 1.0])


@dataclass
class BinConfig:
    """An open box welded to the world.

    The bin frame B sits at the centre of its outer bottom face, z up; the inner
    floor is at z = floor_thickness.
    """

    pose: Transform = field(default_factory=lambda: _transform([0.30, 0.0, 0.0]))
    inner_size: list[float] = field(default_factory=lambda: [0.22, 0.30])  # x, y (m)
    wall_height: float = 0.10  # above the inner floor (m)
    wall_thickness: float = 0.008
    floor_thickness: float = 0.01
    color: list[float] = field(default_factory=lambda: [0.15, 0.35, 0.75, 1.0])  # RGBA


@dataclass
class ClutterConfig:
    """Solid cylinders of random size, mass and colour dropped into the tote."""

    count: int = 10
    radius_range: list[float] = field(default_factory=lambda: [0.020, 0.035])  # m
    length_range: list[float] = field(default_factory=lambda: [0.040, 0.120])  # m
    mass_range: list[float] = field(default_factory=lambda: [0.020, 0.150])  # kg
    colors: list[list[float]] = field(default_factory=lambda: [
        [0.90, 0.20, 0.20, 1.0], [0.20, 0.75, 0.30, 1.0], [0.95, 0.80, 0.20, 1.0],
        [0.95, 0.50, 0.10, 1.0], [0.60, 0.30, 0.80, 1.0], [0.20, 0.70, 0.85, 1.0],
        [0.95, 0.95, 0.95, 1.0], [0.85, 0.40, 0.60, 1.0]])
    # Release height of the lowest layer of objects above the tote floor (m); the
    # other layers stack above it without overlap.
    drop_height: float = 0.01
    # Simulated time for the dropped clutter to come to rest (s).
    settle_time: float = 2.0
    # Terminal falling speed while settling (m/s): a drag pours the objects in
    # gently and switches off at settle_time.
    drop_speed_limit: float = 1.0
    friction: float = 0.6  # Coulomb friction coefficient of the cylinders


@dataclass
class DepthNoiseConfig:
    """A RealSense SR300-like depth error model; 0 means no depth, as the camera reports.

    Gaussian noise of standard deviation ``stddev_m + stddev_quadratic * z**2``,
    dropout holes (discs of ``hole_radius_px``) covering about
    ``dropout_fraction`` of the image, holes at depth discontinuities larger
    than ``edge_threshold_m`` with probability ``edge_dropout``, and no depth
    outside ``[min_range_m, max_range_m]``.
    """

    enabled: bool = True
    stddev_m: float = 0.0005
    stddev_quadratic: float = 0.002  # 1/m
    dropout_fraction: float = 0.01
    hole_radius_px: int = 2
    edge_threshold_m: float = 0.01
    edge_dropout: float = 0.5
    min_range_m: float = 0.2
    max_range_m: float = 1.5


def _default_camera_config() -> CameraConfig:
    return CameraConfig(
        name="overhead", width=640, height=480, fps=10.0,
        focal=CameraConfig.FovDegrees(y=45.0),
        clipping_near=0.05, clipping_far=3.0, z_near=0.1, z_far=2.0,
        # Straight down over the tote; image right = world +y, image down = world +x.
        X_PB=_transform([0.30, 0.0, 0.65], [180.0, 0.0, 90.0]),
        rgb=True, depth=True, label=True, background=CameraConfig().background)


@dataclass
class CameraSection:
    """The RGB-D camera over the tote (depth registered to colour) and its noise."""

    config: CameraConfig = field(default_factory=_default_camera_config)
    depth_noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)


@dataclass
class ReplayConfig:
    """The self-contained Meshcat HTML replay of a run."""

    enabled: bool = True
    path: str = "replay.html"  # relative to the run's output directory
    frames_per_second: float = 30.0


DETECTOR_SOURCES = ("oracle", "unet", "heuristic")
DETECTOR_MODES = ("rgb", "rgbd", "rgbpoints")


@dataclass
class DetectorConfig:
    """Where the supervisor's suction candidates come from."""

    # "oracle": ground truth (the upward, sealable, exposed faces of the objects);
    # "unet": the paper's U-net on the camera's colour and depth; "heuristic": depth
    # only, flat upward-facing high surfaces (the normal-variance baseline).
    source: str = "oracle"
    mode: str = "rgbpoints"  # U-net input: rgb, rgbd or rgbpoints
    # U-net weights; empty means the shipped perception/weights/<mode>.pt.
    weights: str = ""
    top_k: int = 5
    nms_radius_m: float = 0.03
    min_score: float = 0.05  # on the Gaussian-smoothed, normalised map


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
        pose=_transform([0.0, 0.34, 0.0]), inner_size=[0.24, 0.22], wall_height=0.10,
        color=[0.55, 0.55, 0.55, 1.0]))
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
    if not path.is_file():
        raise ScenarioError("file not found (expected a YAML scenario file)", path=name)
    text = path.read_text()
    try:
        raw = yaml.load(text, Loader=_TaggedLoader)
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
        message = str(e).splitlines()[0]
        raise ScenarioError(f"cannot load the scenario: {message}", path=name) from None
    for key, value in (overrides or {}).items():
        if value is not None:
            setattr(scenario, key, value)
    validate_scenario(scenario, path=name)
    if scenario.detector.weights:  # Resolved once, relative to the scenario file if there.
        scenario.detector.weights = str(detector_weights_path(scenario.detector, name))
    return scenario


class _TaggedLoader(yaml.SafeLoader):
    """A YAML loader that accepts Drake's type tags (``!Rpy``, ``!FovDegrees``)."""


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


_SCALAR_NAMES = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}


def _check_keys_and_types(raw: typing.Any, schema: typing.Any, *, key: str, path: str) -> None:
    """Walks the raw YAML beside the schema; names the first unknown key or wrong type."""
    if isinstance(raw, _Tagged):
        schema = _pick_tagged_alternative(schema, raw.tag)
        raw = raw.value
    origin = typing.get_origin(schema)
    if origin is typing.Union:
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
# Validation of values.


def validate_scenario(scenario: Scenario, *, path: str = "<scenario>") -> None:
    """Raises ScenarioError naming the first impossible value."""

    def fail(key: str, message: str) -> typing.NoReturn:
        raise ScenarioError(message, path=path, key=key)

    def positive(key: str, value: float) -> None:
        if not (math.isfinite(value) and value > 0):
            fail(key, f"expected a positive number, got {value}")

    def non_negative(key: str, value: float) -> None:
        if not (math.isfinite(value) and value >= 0):
            fail(key, f"expected a number >= 0, got {value}")

    def value_range(key: str, values: list[float], *, low: float = 0.0) -> None:
        if len(values) != 2:
            fail(key, f"expected [min, max], got {values}")
        if values[0] < low or not all(math.isfinite(v) for v in values):
            fail(key, f"expected values >= {low}, got {values}")
        if values[0] > values[1]:
            fail(key, f"expected min <= max, got {values}")

    def rgba(key: str, color: list[float]) -> None:
        if len(color) not in (3, 4) or not all(0.0 <= c <= 1.0 for c in color):
            fail(key, f"expected 3 or 4 colour components in 0..1, got {color}")

    non_negative("random_seed", scenario.random_seed)
    non_negative("simulation_duration", scenario.simulation_duration)
    positive("plant_config.time_step", scenario.plant_config.time_step)

    robot = scenario.robot
    for key in ("home_positions", "kp", "kd"):
        values = getattr(robot, key)
        if len(values) != 6:
            fail(f"robot.{key}", f"expected 6 values (one per joint), got {len(values)}")
    for key in ("kp", "kd"):
        for i, value in enumerate(getattr(robot, key)):
            non_negative(f"robot.{key}[{i}]", value)

    X_WR = _pose(scenario.robot.base_pose, "robot.base_pose", fail)
    for section in ("bin", "drop_bin"):
        config: BinConfig = getattr(scenario, section)
        if len(config.inner_size) != 2:
            fail(f"{section}.inner_size", f"expected [x, y] in metres, got {config.inner_size}")
        for i, value in enumerate(config.inner_size):
            positive(f"{section}.inner_size[{i}]", value)
        for key in ("wall_height", "wall_thickness", "floor_thickness"):
            positive(f"{section}.{key}", getattr(config, key))
        rgba(f"{section}.color", config.color)
        X_WB = _pose(config.pose, f"{section}.pose", fail)
        far = _farthest_floor_corner(config, X_WB, X_WR)
        if far > WIDOWX_REACH_M:
            fail(f"{section}.pose", f"expected the bin within the arm's reach of "
                 f"{WIDOWX_REACH_M} m from robot.base_pose, but a corner is {far:.3f} m away")

    clutter = scenario.clutter
    if clutter.count < 0:
        fail("clutter.count", f"expected a count >= 0, got {clutter.count}")
    value_range("clutter.radius_range", clutter.radius_range, low=1e-3)
    value_range("clutter.length_range", clutter.length_range, low=1e-3)
    value_range("clutter.mass_range", clutter.mass_range, low=1e-4)
    if not clutter.colors:
        fail("clutter.colors", "expected at least one RGBA colour")
    for i, color in enumerate(clutter.colors):
        rgba(f"clutter.colors[{i}]", color)
    non_negative("clutter.drop_height", clutter.drop_height)
    non_negative("clutter.settle_time", clutter.settle_time)
    positive("clutter.drop_speed_limit", clutter.drop_speed_limit)
    positive("clutter.friction", clutter.friction)
    if 2 * clutter.radius_range[1] > min(scenario.bin.inner_size):
        fail("clutter.radius_range", "expected cylinders narrower than the tote "
             f"{scenario.bin.inner_size}, got a radius up to {clutter.radius_range[1]}")

    _validate_camera(scenario, fail)

    noise = scenario.camera.depth_noise
    for key in ("stddev_m", "stddev_quadratic", "dropout_fraction", "edge_dropout",
                "edge_threshold_m", "min_range_m", "max_range_m"):
        non_negative(f"camera.depth_noise.{key}", getattr(noise, key))
    for key in ("dropout_fraction", "edge_dropout"):
        if getattr(noise, key) > 1:
            fail(f"camera.depth_noise.{key}", f"expected a fraction in 0..1, got "
                 f"{getattr(noise, key)}")
    if noise.min_range_m >= noise.max_range_m:
        fail("camera.depth_noise.min_range_m", "expected min_range_m < max_range_m")

    problem = config_problem(scenario.suction)
    if problem is not None:
        fail(f"suction.{problem[0]}", problem[1])

    detector = scenario.detector
    if detector.source not in DETECTOR_SOURCES:
        fail("detector.source", f"expected one of: {', '.join(DETECTOR_SOURCES)}, got "
             f"{detector.source!r}")
    if detector.mode not in DETECTOR_MODES:
        fail("detector.mode", f"expected one of: {', '.join(DETECTOR_MODES)}, got "
             f"{detector.mode!r}")
    if detector.top_k < 1:
        fail("detector.top_k", f"expected at least 1, got {detector.top_k}")
    if detector.nms_radius_m < 0 or not 0 <= detector.min_score <= 1:
        fail("detector.min_score", "expected nms_radius_m >= 0 and min_score in 0..1")
    if detector.source == "unet" and not detector_weights_path(detector, path).is_file():
        fail("detector.weights", f"weights file not found: {detector_weights_path(detector, path)}"
             " (expected a file written by python -m perception.train)")
    _validate_planner(scenario, fail)

    positive("replay.frames_per_second", scenario.replay.frames_per_second)
    if not scenario.replay.path:
        fail("replay.path", "expected a file name such as replay.html")


SHIPPED_WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "perception" / "weights"


def detector_weights_path(detector: DetectorConfig, scenario_path: str = "") -> Path:
    """The U-net weights file: the configured one (relative to the scenario file, then to
    the working directory), or the shipped one for the mode."""
    if not detector.weights:
        return SHIPPED_WEIGHTS_DIR / f"{detector.mode}.pt"
    weights = Path(detector.weights)
    if not weights.is_absolute() and scenario_path and not weights.is_file():
        beside = Path(scenario_path).parent / weights
        if beside.is_file():
            return beside
    return weights


def _validate_planner(scenario: Scenario, fail) -> None:
    planner, task = scenario.planner, scenario.task
    if planner.approach not in ("vertical", "normal", "auto"):
        fail("planner.approach", f"expected vertical, normal or auto, got {planner.approach!r}")
    if not 0 <= planner.vertical_cone_deg <= planner.max_tilt_deg < 90:
        fail("planner.max_tilt_deg", "expected 0 <= vertical_cone_deg <= max_tilt_deg < 90")
    if not 0 <= planner.fallback_lean_deg < scenario.suction.max_seal_angle_deg:
        fail("planner.fallback_lean_deg",
             f"expected 0 <= lean < suction.max_seal_angle_deg "
             f"({scenario.suction.max_seal_angle_deg}), got {planner.fallback_lean_deg}")
    if planner.lift_direction not in ("up", "axis"):
        fail("planner.lift_direction", f"expected up or axis, got {planner.lift_direction!r}")
    for key in ("pregrasp_standoff_m", "lift_height_m", "carry_clearance_m", "drop_height_m",
                "update_period_s",
                "velocity_limit", "acceleration_limit"):
        value = getattr(planner, key)
        if not (math.isfinite(value) and value > 0):
            fail(f"planner.{key}", f"expected a positive number, got {value}")
    for key in ("descend_overshoot_m", "seated_gap_m", "suppress_radius_m", "seal_wait_s",
                "no_seal_wait_s", "release_wait_s"):
        value = getattr(planner, key)
        if not (math.isfinite(value) and value >= 0):
            fail(f"planner.{key}", f"expected a number >= 0, got {value}")
    if planner.max_candidates_tried < 1:
        fail("planner.max_candidates_tried", "expected at least 1")
    for key in ("max_attempts", "max_consecutive_failures"):
        if getattr(task, key) < 1:
            fail(f"task.{key}", f"expected at least 1, got {getattr(task, key)}")
    if not task.max_time_s > 0:
        fail("task.max_time_s", f"expected a positive time, got {task.max_time_s}")


def _pose(transform: Transform, key: str, fail) -> RigidTransform:
    if transform.base_frame not in (None, "", "world"):
        fail(f"{key}.base_frame", f"expected the world frame, got {transform.base_frame!r}")
    try:
        return transform.GetDeterministicValue()
    except Exception as e:
        fail(key, f"expected a deterministic pose: {str(e).splitlines()[0]}")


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


def _validate_camera(scenario: Scenario, fail) -> None:
    camera = scenario.camera.config
    key = "camera.config"
    if camera.width <= 0 or camera.height <= 0:
        fail(f"{key}.width", f"expected a positive image size, got {camera.width}x"
             f"{camera.height}")
    if not camera.depth:
        fail(f"{key}.depth", "expected true: the station needs a depth image")
    from station.camera import render_engine_params  # Here: station.camera imports us.
    try:
        render_engine_params(camera)
    except ValueError as e:
        fail(f"{key}.renderer_class", str(e))
    if not 0 < camera.clipping_near < camera.clipping_far:
        fail(f"{key}.clipping_near", "expected 0 < clipping_near < clipping_far, got "
             f"{camera.clipping_near}, {camera.clipping_far}")
    if not 0 < camera.z_near < camera.z_far:
        fail(f"{key}.z_near", f"expected 0 < z_near < z_far, got {camera.z_near}, "
             f"{camera.z_far}")
    if camera.X_PB.base_frame not in (None, "", "world"):
        fail(f"{key}.X_PB.base_frame", "expected the camera mounted in the world frame")
    X_WC = (camera.X_PB.GetDeterministicValue() @ camera.X_BC.GetDeterministicValue())
    tote = scenario.bin
    X_WT = tote.pose.GetDeterministicValue()
    # The inner floor centre and the rim corners, in the camera frame.
    points_T = [np.array([0.0, 0.0, tote.floor_thickness])] + [
        np.array([sx * tote.inner_size[0] / 2, sy * tote.inner_size[1] / 2,
                  tote.floor_thickness + tote.wall_height])
        for sx in (-1, 1) for sy in (-1, 1)]
    depths = [float((X_WC.inverse() @ (X_WT @ p))[2]) for p in points_T]
    deepest, nearest = depths[0], min(depths)
    near = max(camera.clipping_near, camera.z_near)
    far = min(camera.clipping_far, camera.z_far)
    if deepest <= 0:
        fail(f"{key}.X_PB", "expected the camera to look at the tote, but its floor is "
             "behind the camera")
    if nearest < near or deepest > far:
        fail(f"{key}.clipping_far" if deepest > far else f"{key}.clipping_near",
             f"expected a clipping and depth range that sees the tote "
             f"({nearest:.3f}..{deepest:.3f} m from the camera), got {near:.3f}..{far:.3f} m")
    p_C = X_WC.inverse() @ (X_WT @ points_T[0])
    color, _ = camera.MakeCameras()
    intrinsics = color.core().intrinsics()
    u = intrinsics.focal_x() * p_C[0] / p_C[2] + intrinsics.center_x()
    v = intrinsics.focal_y() * p_C[1] / p_C[2] + intrinsics.center_y()
    if not (0 <= u < camera.width and 0 <= v < camera.height):
        fail(f"{key}.X_PB", f"expected the tote in view, but its centre projects to "
             f"pixel ({u:.0f}, {v:.0f}) outside the {camera.width}x{camera.height} image")
