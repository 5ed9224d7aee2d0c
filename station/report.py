"""Per-attempt camera images: the probability map overlaid and the chosen point marked."""

from pathlib import Path

import cv2
from pydrake.systems.framework import Context, Diagram

from perception.detector import DetectorResult, SuctionPointDetector
from perception.postprocess import overlay_maps
from station.replay import write_atomically


def write_attempt_images(captures: list[DetectorResult], attempts: list[dict],
                         out_dir: Path) -> list[str]:
    """One PNG per attempt whose capture is known; returns the file names written.

    ``captures`` are the detector's logged frames; an attempt's frame is the last
    one taken at or before its start.
    """
    names = []
    for i, attempt in enumerate(attempts):
        frames = [c for c in captures if c.time_s <= attempt["start_s"] + 1e-6]
        if not frames:
            continue
        frame = frames[-1]
        image = overlay_maps(frame.rgb, frame.tile_maps(),
                             candidates=frame.candidates)[:, :, :3].copy()
        if "pixel" in attempt:
            u, v = attempt["pixel"]
            colour = (40, 220, 60) if attempt["outcome"] == "success" else (230, 30, 30)
            cv2.drawMarker(image, (int(u), int(v)), colour, cv2.MARKER_CROSS, 22, 3)
        label = f"attempt {i}: {attempt['outcome']} (t = {attempt['start_s']:.2f} s)"
        cv2.putText(image, label, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        name = f"attempt_{i:02d}_{attempt['outcome']}.png"
        ok, encoded = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        if ok:
            write_atomically(out_dir / name, encoded.tobytes())
            names.append(name)
    return names


def find_detector(diagram: Diagram) -> SuctionPointDetector | None:
    """The diagram's U-net detector, or None when the source is another."""
    for system in diagram.GetSystems():
        if isinstance(system, SuctionPointDetector):
            return system
    return None


def find_captures(diagram: Diagram, root_context: Context) -> list[DetectorResult]:
    """The logged frames of the diagram's U-net detector, or [] when it has none."""
    detector = find_detector(diagram)
    if detector is None:
        return []
    return detector.captures(detector.GetMyContextFromRoot(root_context))
