"""The RGB-D camera: Drake's RgbdSensor plus an SR300-like depth noise model."""

import copy
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    MakeRenderEngineVtk,
    RenderEngineVtkParams,
    SceneGraph,
)
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, DiagramBuilder, LeafSystem
from pydrake.systems.sensors import CameraConfig, ImageDepth32F, RgbdSensor

from station.bins import BinConfig, schema_transform
from station.checks import ConfigProblem, fraction, non_negative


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


# Upper bounds of the camera section: past them a render eats gigabytes or blanks the image.
MAX_IMAGE_SIDE_PX = 4096
MAX_HOLE_RADIUS_PX = 64


def _default_camera_config() -> CameraConfig:
    return CameraConfig(
        name="overhead", width=640, height=480, fps=10.0,
        focal=CameraConfig.FovDegrees(y=45.0),
        clipping_near=0.05, clipping_far=3.0, z_near=0.1, z_far=2.0,
        # Straight down over the tote; image right = world +y, image down = world +x.
        X_PB=schema_transform([0.30, 0.0, 0.65], [180.0, 0.0, 90.0]),
        rgb=True, depth=True, label=True, background=CameraConfig().background)


@dataclass
class CameraSection:
    """The RGB-D camera over the tote (depth registered to colour) and its noise."""

    config: CameraConfig = field(default_factory=_default_camera_config)
    depth_noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)


class DepthNoise(LeafSystem):
    """Corrupts a metric depth image like a RealSense SR300; 0 means no depth.

    .. pydrake_system::

        name: DepthNoise
        input_ports:
        - depth_image
        output_ports:
        - depth_image

    The noise is a deterministic function of the seed and the context time,
    so the same scenario and seed give the same images.
    """

    def __init__(self, config: DepthNoiseConfig, *, width: int, height: int, seed: int):
        super().__init__()
        self._config = config
        self._seed = int(seed)
        blank = AbstractValue.Make(ImageDepth32F(width, height))
        self._input = self.DeclareAbstractInputPort("depth_image", blank)
        self._output = self.DeclareAbstractOutputPort(
            "depth_image", lambda: AbstractValue.Make(ImageDepth32F(width, height)),
            self._calc_noisy_depth)

    def depth_image_input_port(self):
        return self._input

    def depth_image_output_port(self):
        return self._output

    def _calc_noisy_depth(self, context: Context, output: AbstractValue) -> None:
        depth = self._input.Eval(context).data[:, :, 0]
        frame = int(round(context.get_time() * 1e6))
        rng = np.random.default_rng([self._seed, frame])
        noisy = apply_depth_noise(depth, self._config, rng)
        image = output.get_mutable_value()
        image.mutable_data[:, :, 0] = noisy


def apply_depth_noise(depth: np.ndarray, config: DepthNoiseConfig,
                      rng: np.random.Generator) -> np.ndarray:
    """Returns a noisy copy of a metric depth image (float32, metres, 0 = no depth)."""
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    clean = np.where(valid, depth, 0.0).astype(np.float32)
    if not config.enabled:
        return clean
    sigma = config.stddev_m + config.stddev_quadratic * clean**2
    noisy = clean + (rng.standard_normal(clean.shape) * sigma).astype(np.float32)
    holes = ~valid | (clean < config.min_range_m) | (clean > config.max_range_m)
    # Edges: large jumps between neighbours lose their return, as on a structured-light camera.
    if config.edge_dropout > 0:
        jump = np.zeros_like(clean)
        jump[:, 1:] = np.abs(np.diff(clean, axis=1))
        jump[1:, :] = np.maximum(jump[1:, :], np.abs(np.diff(clean, axis=0)))
        edges = jump > config.edge_threshold_m
        holes |= edges & (rng.random(clean.shape) < config.edge_dropout)
    # Random speckle holes: discs whose expected coverage is dropout_fraction.
    if config.dropout_fraction > 0:
        radius = max(int(config.hole_radius_px), 0)
        area = np.pi * (radius + 0.5) ** 2
        seeds = rng.random(clean.shape) < config.dropout_fraction / area
        if radius > 0:
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2)
            seeds = cv2.dilate(seeds.astype(np.uint8), kernel).astype(bool)
        holes |= seeds
    noisy[holes] = 0.0
    return np.maximum(noisy, 0.0).astype(np.float32)


def render_engine_params(config: CameraConfig) -> RenderEngineVtkParams:
    """The VTK render engine settings that ``config.renderer_class`` asks for: its
    ``!RenderEngineVtkParams`` (lights, background, shadows, ...), or the defaults for
    "" and "RenderEngineVtk". VTK is the engine that renders headless (EGL); others
    raise ValueError."""
    renderer_class = config.renderer_class
    if isinstance(renderer_class, RenderEngineVtkParams):
        return copy.copy(renderer_class)
    if renderer_class in ("", "RenderEngineVtk"):
        return RenderEngineVtkParams()
    name = renderer_class if isinstance(renderer_class, str) else type(renderer_class).__name__
    raise ValueError(f"expected RenderEngineVtk or !RenderEngineVtkParams (the engine that "
                     f"renders headless), got {name}")


def add_rgbd_camera(builder: DiagramBuilder, scene_graph: SceneGraph, *,
                    camera: CameraSection, seed: int) -> tuple[RgbdSensor, DepthNoise]:
    """Adds the RgbdSensor (depth registered to colour) and its depth noise.

    Returns the sensor and the noise system; the caller exports their ports.
    """
    config = camera.config
    renderer = config.renderer_name
    if not scene_graph.HasRenderer(renderer):
        scene_graph.AddRenderer(renderer, MakeRenderEngineVtk(render_engine_params(config)))
    color_camera, depth_camera = config.MakeCameras()
    X_WB: RigidTransform = config.X_PB.GetDeterministicValue()
    sensor = builder.AddSystem(RgbdSensor(
        parent_id=scene_graph.world_frame_id(), X_PB=X_WB,
        color_camera=color_camera, depth_camera=depth_camera))
    sensor.set_name(f"rgbd_sensor_{config.name}")
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    noise = builder.AddSystem(DepthNoise(
        camera.depth_noise, width=config.width, height=config.height, seed=seed))
    noise.set_name(f"depth_noise_{config.name}")
    builder.Connect(sensor.depth_image_32F_output_port(), noise.depth_image_input_port())
    return sensor, noise


def check_camera_section(section: CameraSection, *, tote: BinConfig) -> None:
    """Raises ConfigProblem naming the first impossible camera value, including a camera
    that does not see the tote."""
    _check_depth_noise(section.depth_noise)
    camera = section.config
    if camera.width <= 0 or camera.height <= 0:
        raise ConfigProblem("config.width", f"expected a positive image size, got "
                            f"{camera.width}x{camera.height}")
    for key in ("width", "height"):
        if getattr(camera, key) > MAX_IMAGE_SIDE_PX:
            raise ConfigProblem(f"config.{key}", f"expected at most {MAX_IMAGE_SIDE_PX} "
                                f"pixels (beyond any RGB-D camera's sensor; a larger render "
                                f"needs gigabytes and fails), got {getattr(camera, key)}")
    if not camera.depth:
        raise ConfigProblem("config.depth", "expected true: the station needs a depth image")
    try:
        render_engine_params(camera)
    except ValueError as e:
        raise ConfigProblem("config.renderer_class", str(e)) from None
    for key in ("clipping_near", "clipping_far", "z_near", "z_far", "fps"):
        if not math.isfinite(getattr(camera, key)):
            raise ConfigProblem(f"config.{key}", f"expected a finite number, got "
                                f"{getattr(camera, key)}")
    if not 0 < camera.clipping_near < camera.clipping_far:
        raise ConfigProblem("config.clipping_near", f"expected 0 < clipping_near < "
                            f"clipping_far, got {camera.clipping_near}, {camera.clipping_far}")
    if not 0 < camera.z_near < camera.z_far:
        raise ConfigProblem("config.z_near", f"expected 0 < z_near < z_far, got "
                            f"{camera.z_near}, {camera.z_far}")
    if camera.X_PB.base_frame not in (None, "", "world"):
        raise ConfigProblem("config.X_PB.base_frame",
                            "expected the camera mounted in the world frame")
    # The inner floor centre and the rim corners, in the camera frame.
    hx, hy = tote.inner_size[0] / 2, tote.inner_size[1] / 2
    rim = tote.floor_thickness + tote.wall_height
    p_C = _tote_points_in_camera(camera, tote, np.array(
        [[0.0, 0.0, tote.floor_thickness]]
        + [[sx * hx, sy * hy, rim] for sx in (-1, 1) for sy in (-1, 1)]).T)
    deepest, nearest = float(p_C[2, 0]), float(p_C[2].min())
    near = max(camera.clipping_near, camera.z_near)
    far = min(camera.clipping_far, camera.z_far)
    if deepest <= 0:
        raise ConfigProblem("config.X_PB", "expected the camera to look at the tote, but its "
                            "floor is behind the camera")
    if nearest < near or deepest > far:
        raise ConfigProblem(
            "config.clipping_far" if deepest > far else "config.clipping_near",
            f"expected a clipping and depth range that sees the tote ({nearest:.3f}.."
            f"{deepest:.3f} m from the camera), got {near:.3f}..{far:.3f} m")
    try:
        camera.MakeCameras()
    except Exception as e:  # Drake checks the intrinsics (focal, center) and raises.
        raise ConfigProblem("config.focal", f"expected valid camera intrinsics: "
                            f"{(str(e).splitlines() or [type(e).__name__])[0]}") from None
    u, v, inside = _project(camera, p_C[:, :1])
    if not inside[0]:
        raise ConfigProblem("config.X_PB", f"expected the tote in view, but its centre "
                            f"projects to pixel ({u[0]:.0f}, {v[0]:.0f}) outside the "
                            f"{camera.width}x{camera.height} image")


def tote_floor_in_view(section: CameraSection, *, tote: BinConfig, samples: int = 11) -> float:
    """The share of the tote's inner floor, as a grid of ``samples`` x ``samples`` points,
    that lies in front of the camera and projects inside its image (the walls' shadow on
    a tilted view is not counted: this is the share the camera could ever see)."""
    s = np.linspace(-0.5, 0.5, samples)
    x, y = np.meshgrid(s * tote.inner_size[0], s * tote.inner_size[1])
    p_T = np.stack([x.ravel(), y.ravel(), np.full(x.size, tote.floor_thickness)])
    _, _, inside = _project(section.config, _tote_points_in_camera(section.config, tote, p_T))
    return float(inside.mean())


def _tote_points_in_camera(camera: CameraConfig, tote: BinConfig,
                           p_T: np.ndarray) -> np.ndarray:
    """Points (3, N) of the tote's frame T in the colour camera's frame C."""
    X_WC = camera.X_PB.GetDeterministicValue() @ camera.X_BC.GetDeterministicValue()
    X_CT = (X_WC.inverse() @ tote.pose.GetDeterministicValue()).GetAsMatrix4()
    return X_CT[:3, :3] @ p_T + X_CT[:3, 3:]


def _project(camera: CameraConfig, p_C: np.ndarray):
    """(u, v, inside) of points (3, N) in the camera frame: their pixels, and whether each
    lies in front of the camera and inside its image."""
    intrinsics = camera.MakeCameras()[0].core().intrinsics()
    ahead = p_C[2] > 1e-6
    z = np.where(ahead, p_C[2], 1.0)
    u = intrinsics.focal_x() * p_C[0] / z + intrinsics.center_x()
    v = intrinsics.focal_y() * p_C[1] / z + intrinsics.center_y()
    inside = ahead & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    return u, v, inside


def _check_depth_noise(noise: DepthNoiseConfig) -> None:
    for key in ("stddev_m", "stddev_quadratic", "dropout_fraction", "edge_dropout",
                "edge_threshold_m", "min_range_m", "max_range_m"):
        non_negative(f"depth_noise.{key}", getattr(noise, key))
    for key in ("dropout_fraction", "edge_dropout"):
        fraction(f"depth_noise.{key}", getattr(noise, key))
    if not 0 <= noise.hole_radius_px <= MAX_HOLE_RADIUS_PX:
        raise ConfigProblem("depth_noise.hole_radius_px", f"expected >= 0 and at most "
                            f"{MAX_HOLE_RADIUS_PX} pixels (a wider hole blanks the image), got "
                            f"{noise.hole_radius_px}")
    if noise.min_range_m >= noise.max_range_m:
        raise ConfigProblem("depth_noise.min_range_m", "expected min_range_m < max_range_m")
