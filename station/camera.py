"""The RGB-D camera: Drake's RgbdSensor plus an SR300-like depth noise model."""

import copy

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

from station.scenario import CameraSection, DepthNoiseConfig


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
