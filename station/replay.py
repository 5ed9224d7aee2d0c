"""Self-contained Meshcat HTML replays of a run."""

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    Meshcat,
    MeshcatParams,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Rgba,
    Role,
    Sphere,
)
from pydrake.math import RigidTransform
from pydrake.systems.framework import DiagramBuilder, OutputPort
from pydrake.visualization import VisualizationConfig


@dataclass
class ReplayConfig:
    """The self-contained Meshcat HTML replay of a run."""

    enabled: bool = True
    path: str = "replay.html"  # relative to the run's output directory
    frames_per_second: float = 30.0


class ReplayRecorder:
    """Adds a Meshcat visualizer (bound to localhost) that records the run for a replay.

    Usage: construct before ``builder.Build()``, call :meth:`start` once the
    simulator exists, and :meth:`save` after simulating.
    """

    def __init__(self, builder: DiagramBuilder, query_object_port: OutputPort, *,
                 replay: ReplayConfig, visualization: VisualizationConfig, live: bool = False):
        self.live = live  # Also send each frame to a connected browser.
        drake_log = logging.getLogger("drake")
        level = drake_log.level
        if not live:  # Recording needs a server, but nobody should be sent to it.
            drake_log.setLevel(logging.WARNING)
        try:
            self.meshcat = Meshcat(MeshcatParams(host="localhost"))
        finally:
            drake_log.setLevel(level)
        params = MeshcatVisualizerParams(
            publish_period=1.0 / replay.frames_per_second,
            role=Role.kIllustration,
            default_color=visualization.default_illustration_color,
            delete_on_initialization_event=visualization.delete_on_initialization_event)
        self.visualizer = MeshcatVisualizer.AddToBuilder(
            builder, query_object_port, self.meshcat, params)
        frame_station(self.meshcat, query_object_port)

    def start(self) -> None:
        """Starts recording; frames are kept in memory, and sent to a browser if live."""
        self.visualizer.StartRecording(set_transforms_while_recording=self.live)

    def mark_targets(self, attempts: list[dict], *, radius: float = 0.008) -> None:
        """Shows each attempt's chosen suction point as a sphere while the attempt lasts
        (green if it succeeded, red if not)."""
        animation = self.visualizer.get_mutable_recording()
        for i, attempt in enumerate(attempts):
            if "target_p_W" not in attempt:
                continue
            path = f"/targets/attempt_{i:02d}"
            colour = Rgba(0.1, 0.9, 0.2, 1.0) if attempt["outcome"] == "success" else Rgba(
                0.95, 0.1, 0.1, 1.0)
            self.meshcat.SetObject(path, Sphere(radius), colour)
            self.meshcat.SetTransform(path, RigidTransform(attempt["target_p_W"]))
            animation.SetProperty(animation.frame(0.0), path, "visible", False)
            animation.SetProperty(animation.frame(attempt["start_s"]), path, "visible", True)
            animation.SetProperty(animation.frame(attempt["end_s"]), path, "visible", False)

    def save(self, path: Path) -> int:
        """Writes the recording as one offline HTML file; returns its size in bytes."""
        self.visualizer.StopRecording()
        self.visualizer.PublishRecording()
        html = self.meshcat.StaticHtml()
        return write_atomically(Path(path), html.encode())


def station_view(query_object_port: OutputPort) -> tuple[np.ndarray, np.ndarray] | None:
    """A camera position p_WC and target p_WT that frame the tote, the arm and the drop bin.

    From the station's plant (the port's system must be a station Diagram with
    ``handles``): the box around the bins' and the arm's bodies at their default
    poses, seen from the front right and above, far enough back for the box to fill
    Meshcat's 75-degree view. None if the port is not a station's.
    """
    handles = getattr(query_object_port.get_system(), "handles", None)
    if handles is None:
        return None
    plant = handles.plant
    context = plant.CreateDefaultContext()
    instances = [i for i in (handles.robot, handles.tote, handles.drop_bin) if i is not None]
    p_WB = np.array([plant.EvalBodyPoseInWorld(context, plant.get_body(b)).translation()
                     for i in instances for b in plant.GetBodyIndices(i)])
    low = p_WB.min(axis=0) - [_VIEW_MARGIN_M, _VIEW_MARGIN_M, 0.0]
    high = p_WB.max(axis=0) + [_VIEW_MARGIN_M, _VIEW_MARGIN_M, _VIEW_MARGIN_M]
    p_WT = (low + high) / 2
    radius = np.linalg.norm(high - low) / 2
    direction = np.array(_VIEW_DIRECTION) / np.linalg.norm(_VIEW_DIRECTION)
    distance = 1.2 * radius / np.sin(np.radians(_VIEW_FOV_DEG / 2))
    return p_WT + direction * distance, p_WT


# Margin around the bodies' origins (m), the bins' walls and the arm's links lie beyond
# them; view direction from the target (x forward, -y right, up); Meshcat's default field
# of view (deg).
_VIEW_MARGIN_M = 0.12
_VIEW_DIRECTION = (1.0, -0.8, 0.9)
_VIEW_FOV_DEG = 75.0


def frame_station(meshcat: Meshcat, query_object_port: OutputPort) -> None:
    """Points Meshcat's default camera at the station (kept in the replay's HTML)."""
    view = station_view(query_object_port)
    if view is not None:
        meshcat.SetCameraPose(camera_in_world=view[0], target_in_world=view[1])


def write_atomically(path: Path, data: bytes) -> int:
    """Writes a file through a temporary name so that it is never half-written."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return len(data)
