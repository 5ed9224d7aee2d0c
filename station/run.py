"""Runs one scenario of the station and writes its replay, summary and camera images.

    python -m station.run scenarios/cylinders.yaml [--out DIR] [--seed N]
        [--duration S] [--no-replay]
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
from pydrake.systems.primitives import ConstantVectorSource

from station.build import StationDiagram, build_station, home_desired_state
from station.errors import ScenarioError
from station.events import SuctionEventLog
from station.replay import ReplayRecorder, write_atomically
from station.scenario import Scenario, load_scenario
from station.summary import object_report


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    try:
        scenario = load_scenario(args.scenario, overrides={
            "random_seed": args.seed, "simulation_duration": args.duration})
        out = Path(args.out) if args.out else Path("runs") / Path(args.scenario).stem
        summary = run(scenario, scenario_path=args.scenario, out=out,
                      replay=scenario.replay.enabled and not args.no_replay)
    except ScenarioError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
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
    parser.add_argument("--no-replay", action="store_true", help="skip the HTML replay")
    return parser.parse_args(argv)


def run(scenario: Scenario, *, scenario_path: str, out: Path, replay: bool = True) -> dict:
    """Simulates the scenario: clutter settles, then the task phase; writes the outputs."""
    builder = DiagramBuilder()
    station: StationDiagram = builder.AddSystem(build_station(scenario))
    home = builder.AddSystem(ConstantVectorSource(home_desired_state(scenario)))
    builder.Connect(home.get_output_port(), station.GetInputPort("robot.desired_state"))
    vacuum_off = builder.AddSystem(ConstantVectorSource([0.0]))
    builder.Connect(vacuum_off.get_output_port(), station.GetInputPort("suction.vacuum_command"))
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
    _advance_with_progress(simulator, settle, label="settling clutter", wall_start=wall_start)
    station_context = station.GetMyContextFromRoot(simulator.get_context())
    rgb = station.GetOutputPort("camera.rgb_image").Eval(station_context).data
    depth = station.GetOutputPort("camera.depth_image").Eval(station_context).data
    _advance_with_progress(simulator, end, label="task", wall_start=wall_start)
    wall = time.perf_counter() - wall_start

    out.mkdir(parents=True, exist_ok=True)
    files = {"camera_rgb": "camera_rgb.png", "camera_depth": "camera_depth.png",
             "camera_depth_preview": "camera_depth_preview.png", "summary": "summary.json"}
    _write_png(out / files["camera_rgb"], cv2.cvtColor(rgb[:, :, :3], cv2.COLOR_RGB2BGR))
    depth_m = depth[:, :, 0]
    _write_png(out / files["camera_depth"], np.round(depth_m * 1000).astype(np.uint16))
    _write_png(out / files["camera_depth_preview"], depth_preview(depth_m))
    replay_bytes = None
    if recorder:
        files["replay"] = scenario.replay.path
        replay_bytes = recorder.save(out / scenario.replay.path)

    plant = station.plant()
    plant_context = plant.GetMyContextFromRoot(simulator.get_context())
    sim_time = simulator.get_context().get_time()
    summary = {
        "scenario": str(scenario_path),
        "seed": scenario.random_seed,
        "settle_time_s": settle,
        "sim_time_s": round(sim_time, 6),
        "wall_time_s": round(wall, 3),
        "realtime_factor": round(sim_time / wall, 3) if wall > 0 else None,
        "replay_bytes": replay_bytes,
        "files": files,
        "events": event_log.events(event_log.GetMyContextFromRoot(simulator.get_context())),
        "objects": object_report(station.handles, plant_context, tote=scenario.bin,
                                 drop_bin=scenario.drop_bin),
    }
    write_atomically(out / files["summary"], (json.dumps(summary, indent=2) + "\n").encode())
    return summary


def _advance_with_progress(simulator: Simulator, until: float, *, label: str,
                           wall_start: float, step: float = 0.1) -> None:
    """Advances the simulator in small steps, printing one updating progress line."""
    context = simulator.get_context()
    while context.get_time() < until - 1e-9:
        simulator.AdvanceTo(min(until, context.get_time() + step))
        wall = time.perf_counter() - wall_start
        rate = context.get_time() / wall if wall > 0 else 0.0
        print(f"\r{label:<18} sim {context.get_time():6.2f} / {until:6.2f} s   "
              f"realtime factor {rate:5.2f}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)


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
