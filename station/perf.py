"""Speed figures of the station: settling real-time factor, render time, replay size.

    python -m station.perf scenarios/cylinders.yaml [--counts 10 20] [--seeds 3]

Prints a Markdown table; the figures are wall-clock on this machine.
"""

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from station.build import build_station, home_desired_state
from station.errors import UserError, cli_entry
from station.replay import ReplayRecorder
from station.scenario import Scenario, load_scenario
from station.suction import SuctionGripper

MAX_COUNT = 100  # cylinders whose settling is timed
MAX_SEEDS = 50


def settle_realtime_factor(scenario: Scenario) -> float:
    """Simulated over wall time of dropping and settling the clutter (no camera, no replay)."""
    station = build_station(scenario)
    simulator = Simulator(station)
    context = simulator.get_mutable_context()
    station.GetInputPort("robot.desired_state").FixValue(context, home_desired_state(scenario))
    simulator.Initialize()
    start = time.perf_counter()
    simulator.AdvanceTo(scenario.clutter.settle_time)
    return scenario.clutter.settle_time / (time.perf_counter() - start)


def suction_cost_share(scenario: Scenario) -> tuple[float, float]:
    """Share of simulation wall time spent in the SuctionGripper, and its mean update cost (s).

    Times the gripper's periodic update and its output calculations during the
    settle phase plus one second of task, with the vacuum on.
    """
    spent = {"total": 0.0, "updates": 0}

    def timed(method, *, counts_update: bool):
        def wrapper(self, *args):
            start = time.perf_counter()
            try:
                return method(self, *args)
            finally:
                spent["total"] += time.perf_counter() - start
                spent["updates"] += int(counts_update)
        return wrapper

    originals = {name: getattr(SuctionGripper, name) for name in
                 ("_unrestricted_update", "_calc_spatial_forces", "_calc_suction_state")}
    try:
        for name, method in originals.items():
            setattr(SuctionGripper, name, timed(method, counts_update=name ==
                                                "_unrestricted_update"))
        station = build_station(scenario)
    finally:
        for name, method in originals.items():
            setattr(SuctionGripper, name, method)
    simulator = Simulator(station)
    context = simulator.get_mutable_context()
    station.GetInputPort("robot.desired_state").FixValue(context, home_desired_state(scenario))
    station.GetInputPort("suction.vacuum_command").FixValue(context, [1.0])
    simulator.Initialize()
    start = time.perf_counter()
    simulator.AdvanceTo(scenario.clutter.settle_time + 1.0)
    wall = time.perf_counter() - start
    return spent["total"] / wall, spent["total"] / max(spent["updates"], 1)


CAMERA_SOURCE_IMAGES = ("camera.rgb_image", "camera.depth_image")  # what the U-net needs
ALL_IMAGES = (*CAMERA_SOURCE_IMAGES, "camera.label_image")  # and what the dataset needs


def render_times(scenario: Scenario, *, frames: int = 10,
                 images: tuple[str, ...] = ALL_IMAGES) -> tuple[float, float]:
    """Seconds for the first render of these images, and the median of later ones."""
    station = build_station(scenario)
    simulator = Simulator(station)
    context = simulator.get_mutable_context()
    station.GetInputPort("robot.desired_state").FixValue(context, home_desired_state(scenario))
    ports = [station.GetOutputPort(name) for name in images]
    times = []
    for i in range(frames + 1):
        simulator.AdvanceTo(0.01 * (i + 1))  # New poses, so nothing is cached.
        station_context = station.GetMyContextFromRoot(context)
        start = time.perf_counter()
        for port in ports:
            port.Eval(station_context)
        times.append(time.perf_counter() - start)
    return times[0], statistics.median(times[1:])


def replay_bytes_per_second(scenario: Scenario) -> float:
    """Growth of the HTML replay per simulated second (two recording lengths)."""
    sizes = []
    for duration in (1.0, 3.0):
        builder = DiagramBuilder()
        station = builder.AddSystem(build_station(scenario))
        home = builder.AddSystem(ConstantVectorSource(home_desired_state(scenario)))
        builder.Connect(home.get_output_port(), station.GetInputPort("robot.desired_state"))
        recorder = ReplayRecorder(builder, station.GetOutputPort("query_object"),
                                  replay=scenario.replay, visualization=scenario.visualization)
        simulator = Simulator(builder.Build())
        recorder.start()
        simulator.AdvanceTo(duration)
        with tempfile.TemporaryDirectory() as tmp:
            sizes.append(recorder.save(Path(tmp) / "replay.html"))
    return (sizes[1] - sizes[0]) / 2.0


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m station.perf",
                                     description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("scenario", help="scenario YAML file, e.g. scenarios/cylinders.yaml")
    parser.add_argument("--counts", type=int, nargs="+", default=[10, 20],
                        help=f"cylinder counts whose settling is timed, 1..{MAX_COUNT}")
    parser.add_argument("--compare", nargs="*", default=[], metavar="SCENARIO",
                        help="more scenarios whose settling RTF is timed at their own count, "
                        "beside the first scenario's, in the same run")
    parser.add_argument("--seeds", type=int, default=3,
                        help=f"seeds per count (the median is reported), 1..{MAX_SEEDS}")
    args = parser.parse_args(argv)
    if not 1 <= args.seeds <= MAX_SEEDS or not all(1 <= c <= MAX_COUNT for c in args.counts):
        raise UserError(f"expected --seeds in 1..{MAX_SEEDS} and --counts in 1..{MAX_COUNT} "
                        f"(a settling run takes minutes past that), got --seeds {args.seeds} "
                        f"--counts {' '.join(map(str, args.counts))}", path=args.scenario)
    try:
        _print_figures(args)
    except KeyboardInterrupt:  # Ctrl-C: the rows printed so far stay; no traceback.
        print("\ninterrupted by SIGINT", file=sys.stderr)
        return 130
    return 0


def _print_figures(args: argparse.Namespace) -> None:
    """Measures and prints the table, one row at a time."""
    base = load_scenario(args.scenario)
    print(f"| figure | value ({args.scenario}, seeds 0..{args.seeds - 1}) |\n|---|---|")
    for count in args.counts:
        rates = []
        for seed in range(args.seeds):
            scenario = load_scenario(args.scenario, overrides={"random_seed": seed})
            scenario.clutter.count = count
            rates.append(settle_realtime_factor(scenario))
        print(f"| settling RTF, {count} cylinders ({base.clutter.settle_time} s) | "
              f"median {statistics.median(rates):.2f} (min {min(rates):.2f}, "
              f"max {max(rates):.2f}) |", flush=True)
    for path in [args.scenario, *args.compare] if args.compare else []:
        rates = [settle_realtime_factor(load_scenario(path, overrides={"random_seed": seed}))
                 for seed in range(args.seeds)]
        scenario = load_scenario(path)
        families = ", ".join(f.family for f in scenario.clutter.families) or "cylinder"
        print(f"| settling RTF, {path} ({scenario.clutter.count} objects: {families}; "
              f"{scenario.clutter.settle_time} s) | median {statistics.median(rates):.2f} "
              f"(min {min(rates):.2f}, max {max(rates):.2f}) |", flush=True)
    share, per_update = suction_cost_share(base)
    print(f"| suction gripper share of simulation wall time (idle cup, vacuum on) | "
          f"{100 * share:.1f}% ({per_update * 1e6:.0f} us per update and outputs) |")
    width, height = base.camera.config.width, base.camera.config.height
    _, capture = render_times(base, images=CAMERA_SOURCE_IMAGES)
    print(f"| render RGB+depth {width}x{height} (a U-net or heuristic capture), median | "
          f"{capture * 1e3:.1f} ms |")
    first, later = render_times(base)
    print(f"| render RGB+depth+label {width}x{height}, first frame | {first * 1e3:.0f} ms |")
    print(f"| render RGB+depth+label {width}x{height}, later frames (median) | "
          f"{later * 1e3:.1f} ms |")
    rate = replay_bytes_per_second(base)
    print(f"| replay size per simulated second ({base.replay.frames_per_second:g} fps) | "
          f"{rate / 1e3:.0f} kB/s |")


if __name__ == "__main__":
    sys.exit(main())
