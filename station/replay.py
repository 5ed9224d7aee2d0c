"""Self-contained Meshcat HTML replays of a run."""

import os
from pathlib import Path

from pydrake.geometry import (
    Meshcat,
    MeshcatParams,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Role,
)
from pydrake.systems.framework import DiagramBuilder, OutputPort
from pydrake.visualization import VisualizationConfig

from station.scenario import ReplayConfig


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
