"""Runs one scenario of the station and writes its replay, summary and camera images.

    python -m station.run scenarios/cylinders.yaml [--out DIR] [--seed N]
        [--duration S] [--source unet|oracle|heuristic] [--no-replay]
"""

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder

from station.build import StationDiagram, build_station
from station.controller import add_pick_and_place
from station.errors import cli_entry
from station.events import SuctionEventLog
from station.replay import ReplayRecorder, write_atomically
from station.report import find_captures, write_attempt_images
from station.scenario import Scenario, load_scenario, validate_scenario
from station.sources import DETECTOR_SOURCES
from station.summary import object_report


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    scenario = load_scenario(args.scenario, overrides={
        "random_seed": args.seed, "simulation_duration": args.duration})
    if args.source is not None:  # The override is checked like the file's own value.
        scenario.detector.source = args.source
        validate_scenario(scenario, path=args.scenario)
    out = Path(args.out) if args.out else Path("runs") / Path(args.scenario).stem
    summary = run(scenario, scenario_path=args.scenario, out=out,
                  replay=scenario.replay.enabled and not args.no_replay)
    print(f"wrote {out}/ (sim {summary['sim_time_s']:.2f} s in {summary['wall_time_s']:.1f} s, "
          f"realtime factor {summary['realtime_factor']:.2f})")
    return 0


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m station.run", description=__doc__.split(
        "\n")[0])
    parser.add_argument("scenario", help="scenario YAML file, e.g. scenarios/cylinders.yaml")
    parser.add_argument("--out", help="output directory (default: runs/<scenario name>)")
    parser.add_argument("--seed", type=int, help="override the scenario's random_seed")
    parser.add_argument("--duration", type=float,
                        help="override simulation_duration (s after the clutter settled)")
    parser.add_argument("--source", choices=DETECTOR_SOURCES,
                        help="override the scenario's detector.source")
    parser.add_argument("--no-replay", action="store_true", help="skip the HTML replay")
    return parser.parse_args(argv)


def run(scenario: Scenario, *, scenario_path: str, out: Path, replay: bool = True,
        progress: bool = True) -> dict:
    """Simulates the scenario: clutter settles, then the task phase; writes the outputs."""
    builder = DiagramBuilder()
    station: StationDiagram = builder.AddSystem(build_station(scenario))
    supervisor = add_pick_and_place(builder, station, scenario)
    event_log = builder.AddSystem(SuctionEventLog(period_s=scenario.suction.update_period_s))
    builder.Connect(station.GetOutputPort("suction.state"), event_log.suction_state_input_port())
    recorder = None
    if replay:
        recorder = ReplayRecorder(builder, station.GetOutputPort("query_object"),
                                  replay=scenario.replay, visualization=scenario.visualization)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    if recorder:
        recorder.start()
    simulator.Initialize()

    settle = scenario.clutter.settle_time
    end = settle + scenario.simulation_duration
    wall_start = time.perf_counter()
    _advance_with_progress(simulator, settle, label="settling", wall_start=wall_start,
                           show=progress)
    station_context = station.GetMyContextFromRoot(simulator.get_context())
    rgb = station.GetOutputPort("camera.rgb_image").Eval(station_context).data
    depth = station.GetOutputPort("camera.depth_image").Eval(station_context).data
    supervisor_context = supervisor.GetMyContextFromRoot(simulator.get_context())
    _advance_with_progress(simulator, end, label="task", wall_start=wall_start,
                           stop=lambda: supervisor.status(supervisor_context)[0] == "done",
                           describe=lambda: _describe_progress(supervisor, supervisor_context),
                           show=progress)
    wall = time.perf_counter() - wall_start

    out.mkdir(parents=True, exist_ok=True)
    files = {"camera_rgb": "camera_rgb.png", "camera_depth": "camera_depth.png",
             "camera_depth_preview": "camera_depth_preview.png", "summary": "summary.json"}
    _write_png(out / files["camera_rgb"], cv2.cvtColor(rgb[:, :, :3], cv2.COLOR_RGB2BGR))
    depth_m = depth[:, :, 0]
    _write_png(out / files["camera_depth"], np.round(depth_m * 1000).astype(np.uint16))
    _write_png(out / files["camera_depth_preview"], depth_preview(depth_m))
    attempts = supervisor.attempts(supervisor_context)
    captures = find_captures(diagram, simulator.get_context())
    attempt_images = write_attempt_images(captures, attempts, out / "attempts")
    if attempt_images:
        files["attempt_images"] = [f"attempts/{name}" for name in attempt_images]
    replay_bytes = None
    if recorder:
        files["replay"] = scenario.replay.path
        recorder.mark_targets(attempts)
        replay_bytes = recorder.save(out / scenario.replay.path)

    plant = station.plant()
    plant_context = plant.GetMyContextFromRoot(simulator.get_context())
    sim_time = simulator.get_context().get_time()
    objects = object_report(station.handles, plant_context, tote=scenario.bin,
                            drop_bin=scenario.drop_bin)
    mode, reason = supervisor.status(supervisor_context)
    summary = {
        "scenario": str(scenario_path),
        "seed": scenario.random_seed,
        "settle_time_s": settle,
        "sim_time_s": round(sim_time, 6),
        "wall_time_s": round(wall, 3),
        "realtime_factor": round(sim_time / wall, 3) if wall > 0 else None,
        "replay_bytes": replay_bytes,
        "files": files,
        "detector_source": scenario.detector.source,
        "stopped": reason or "simulation_duration",
        "picked": sum(o["location"] == "drop_bin" for o in objects),
        "remaining": sum(o["location"] == "tote" for o in objects),
        "attempts": attempts,
        "planning_time_s": _stats(supervisor.planning_times_s(supervisor_context)),
        "detection_time_s": _stats(supervisor.detection_times_s(supervisor_context)),
        "events": event_log.events(event_log.GetMyContextFromRoot(simulator.get_context())),
        "objects": objects,
    }
    write_atomically(out / files["summary"], (json.dumps(summary, indent=2) + "\n").encode())
    return summary


def _advance_with_progress(simulator: Simulator, until: float, *, label: str,
                           wall_start: float, step: float = 0.1,
                           stop=lambda: False, describe=lambda: "", show: bool = True) -> None:
    """Advances the simulator in small steps, printing one updating progress line.

    Stops early, half a second after ``stop()`` turns true.
    """
    context = simulator.get_context()
    stop_at = None
    while context.get_time() < until - 1e-9:
        if stop_at is None and stop():
            stop_at = context.get_time() + 0.5
        if stop_at is not None and context.get_time() >= stop_at - 1e-9:
            break
        simulator.AdvanceTo(min(until, context.get_time() + step))
        if not show:
            continue
        wall = time.perf_counter() - wall_start
        rate = context.get_time() / wall if wall > 0 else 0.0
        print(f"\r{label:<10} sim {context.get_time():6.2f} / {until:6.2f} s  "
              f"realtime factor {rate:5.2f}  {describe():<40}", end="", file=sys.stderr,
              flush=True)
    if show:
        print(file=sys.stderr)


def _describe_progress(supervisor, context) -> str:
    attempts = supervisor.attempts(context)
    picked = sum(a["outcome"] == "success" for a in attempts)
    mode, _ = supervisor.status(context)
    return f"{mode:<9} attempts {len(attempts):3d}  picked {picked:3d}"


def _stats(values: list[float]) -> dict:
    """Median, mean and max of a list of durations (s), rounded."""
    if not values:
        return {"count": 0}
    array = np.asarray(values)
    return {"count": len(values), "median": round(float(np.median(array)), 5),
            "mean": round(float(array.mean()), 5), "max": round(float(array.max()), 5)}


def depth_preview(depth_m: np.ndarray) -> np.ndarray:
    """A colour-mapped view of a depth image; holes (0) are black."""
    valid = depth_m > 0
    if not valid.any():
        return np.zeros(depth_m.shape + (3,), np.uint8)
    lo, hi = np.percentile(depth_m[valid], [1, 99])
    scaled = np.clip((depth_m - lo) / max(hi - lo, 1e-6), 0, 1)
    image = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
    image[~valid] = 0
    return image


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    write_atomically(path, encoded.tobytes())


if __name__ == "__main__":
    sys.exit(main())
