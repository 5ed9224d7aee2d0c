"""Self-contained Meshcat HTML replays of a run."""

import os
from dataclasses import dataclass
from pathlib import Path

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
                 replay: ReplayConfig, visualization: VisualizationConfig):
        self.meshcat = Meshcat(MeshcatParams(host="localhost"))
        params = MeshcatVisualizerParams(
            publish_period=1.0 / replay.frames_per_second,
            role=Role.kIllustration,
            default_color=visualization.default_illustration_color,
            delete_on_initialization_event=visualization.delete_on_initialization_event)
        self.visualizer = MeshcatVisualizer.AddToBuilder(
            builder, query_object_port, self.meshcat, params)

    def start(self) -> None:
        """Starts recording; frames are kept in memory, not sent to a browser."""
        self.visualizer.StartRecording(set_transforms_while_recording=False)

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


def write_atomically(path: Path, data: bytes) -> int:
    """Writes a file through a temporary name so that it is never half-written."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return len(data)
