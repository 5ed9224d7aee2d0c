"""Runs one scenario of the station and writes its replay, summary and camera images.

    python -m station.run scenarios/cylinders.yaml [--out DIR] [--seed N]
        [--duration S] [--source unet|oracle|heuristic] [--no-replay]
        [--meshcat [--realtime]]

Ctrl-C or SIGTERM stops the run cleanly: the outputs so far are written, with
``stopped: interrupted`` in ``summary.json``, and the exit status is 130 or 143.
A task phase whose physics diverges (Drake meets a non-finite pose) also writes what it
has, with ``stopped: diverged`` and ``diverged_at_s``, and exits with status 3.
"""

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder

from station.build import StationDiagram, build_station
from station.controller import add_pick_and_place
from station.errors import ScenarioError, UserError, cli_entry
from station.events import SuctionEventLog
from station.replay import ReplayRecorder, write_atomically
from station.report import find_captures, find_detector, write_attempt_images
from station.scenario import Scenario, load_scenario, scenario_warnings, validate_scenario
from station.sources import DETECTOR_SOURCES, offered_objects, sealable_objects
from station.suction import heavy_objects_warning
from station.summary import object_report

# The files a run writes directly in its output directory (besides the replay and attempts/).
OUTPUT_FILES = ("summary.json", "camera_rgb.png", "camera_depth.png",
                "camera_depth_preview.png")


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    scenario = load_scenario(args.scenario, overrides={
        "random_seed": args.seed, "simulation_duration": args.duration})
    if args.source is not None:  # The override is checked like the file's own value.
        scenario.detector.source = args.source
        validate_scenario(scenario, path=args.scenario)
    for warning in scenario_warnings(scenario, path=args.scenario):
        print(f"warning: {warning}", file=sys.stderr, flush=True)
    out = Path(args.out) if args.out else Path("runs") / Path(args.scenario).stem
    with StopOnSignal() as stop:
        summary = run(scenario, scenario_path=args.scenario, out=out,
                      replay=scenario.replay.enabled and not args.no_replay,
                      live=args.meshcat, realtime=args.realtime, stop_requested=stop)
    print(f"wrote {out}/ (sim {summary['sim_time_s']:.2f} s in {summary['wall_time_s']:.1f} s, "
          f"realtime factor {summary['realtime_factor']:.2f})")
    if stop.signum is not None:
        name = signal.Signals(stop.signum).name
        print(f"interrupted by {name}: wrote the run so far to {out}/", file=sys.stderr)
        return 128 + stop.signum
    if summary["stopped"] == "diverged":
        return 3
    return 0


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m station.run", description=__doc__.split(
        "\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("scenario", help="scenario YAML file, e.g. scenarios/cylinders.yaml")
    parser.add_argument("--out", help="output directory (None: runs/<scenario name>)")
    parser.add_argument("--seed", type=int, help="override the scenario's random_seed "
                        "(None: the file's)")
    parser.add_argument("--duration", type=float,
                        help="override simulation_duration, s after the clutter settled "
                        "(None: the file's)")
    parser.add_argument("--source", choices=DETECTOR_SOURCES,
                        help="override the scenario's detector.source (None: the file's)")
    parser.add_argument("--no-replay", action="store_true", help="skip the HTML replay")
    parser.add_argument("--meshcat", action="store_true",
                        help="serve a live Meshcat view that moves with the run and print "
                        "its URL (otherwise no URL is shown and nothing is sent live)")
    parser.add_argument("--realtime", action="store_true",
                        help="pace the simulation to wall-clock time (for watching live)")
    return parser.parse_args(argv)


class StopOnSignal:
    """Turns SIGINT and SIGTERM into a request the run loop sees between steps, so that a
    run stops cleanly and keeps its outputs. Call it to ask whether a stop was requested."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict = {}

    def __enter__(self) -> "StopOnSignal":
        if threading.current_thread() is threading.main_thread():
            for signum in self.SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    def _handle(self, signum: int, frame) -> None:
        self.signum = signum

    def __call__(self) -> bool:
        return self.signum is not None


def prepare_out(out: Path, *, replay_name: str | None, scenario_path: str | None = None
                ) -> None:
    """Checks the output directory before anything is built (creating it).

    Raises UserError if ``out`` is a file, cannot be written, or the replay would land
    outside it (through a link).
    """
    where = str(out)
    if out.exists() and not out.is_dir():
        raise UserError("exists and is not a directory (expected a directory for the "
                        "outputs)", path=where, key="--out")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        raise UserError(f"cannot write the outputs there ({error.strerror or error})",
                        path=where, key="--out") from None
    if replay_name is not None and not (out / replay_name).resolve().is_relative_to(
            out.resolve()):
        raise ScenarioError(f"expected the replay inside --out, but {replay_name!r} leads "
                            f"outside {where}", path=scenario_path, key="replay.path")


def clear_old_outputs(out: Path) -> None:
    """Removes the outputs an earlier run left in ``out`` (so an old replay never sits
    beside a new ``--no-replay`` run); called once the station has built."""
    stale = set(OUTPUT_FILES) | {"replay.html"}
    try:  # What the earlier run's summary says it wrote, if it stays inside out.
        files = json.loads((out / "summary.json").read_text()).get("files", {})
        stale |= {name for name in files.values() if isinstance(name, str)}
    except (OSError, ValueError, AttributeError):
        pass
    root = out.resolve()
    for name in stale:
        path = out / name
        if path.resolve().is_relative_to(root) and path.is_file():
            path.unlink()
    attempts = out / "attempts"
    if attempts.is_dir():
        for old in attempts.glob("attempt_*.png"):
            old.unlink()


def run(scenario: Scenario, *, scenario_path: str, out: Path, replay: bool = True,
        progress: bool = True, live: bool = False, realtime: bool = False,
        stop_requested: Callable[[], bool] = lambda: False) -> dict:
    """Simulates the scenario: clutter settles, then the task phase; writes the outputs.

    ``live`` serves a Meshcat view that moves with the simulation; ``realtime`` paces it
    to wall time. When ``stop_requested()`` turns true the run stops at the next step and
    writes what it has, with ``stopped: interrupted``; a task phase that diverges does
    the same with ``stopped: diverged``.
    """
    prepare_out(out, replay_name=scenario.replay.path if replay else None,
                scenario_path=str(scenario_path))
    builder = DiagramBuilder()
    try:  # A scenario the station cannot be built from leaves the last run's outputs.
        station: StationDiagram = builder.AddSystem(build_station(scenario))
        supervisor = add_pick_and_place(builder, station, scenario)
    except ScenarioError as error:
        if error.path is not None:
            raise
        raise ScenarioError(error.message, path=str(scenario_path), key=error.key) from None
    clear_old_outputs(out)
    heavy = heavy_objects_warning(scenario.suction, [o.mass for o in station.handles.objects])
    if heavy and progress:
        print(f"warning: {scenario_path}: {heavy}", file=sys.stderr, flush=True)
    event_log = builder.AddSystem(SuctionEventLog(period_s=scenario.suction.update_period_s))
    builder.Connect(station.GetOutputPort("suction.state"), event_log.suction_state_input_port())
    recorder = None
    if replay or live:
        recorder = ReplayRecorder(builder, station.GetOutputPort("query_object"),
                                  replay=scenario.replay, visualization=scenario.visualization,
                                  live=live)
        if live:
            print(f"live view: {recorder.meshcat.web_url()}", file=sys.stderr, flush=True)
    diagram = builder.Build()
    detector = find_detector(diagram)
    precision = detector.precision if detector is not None else None
    if precision and progress:
        print(f"U-net inference precision: {precision}", file=sys.stderr, flush=True)
    simulator = Simulator(diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    if realtime:
        simulator.set_target_realtime_rate(1.0)
    if recorder:
        recorder.start()
    simulator.Initialize()
    station_context = station.GetMyContextFromRoot(simulator.get_context())
    _check_frame(station, station_context, scenario_path=scenario_path)
    simulator.ResetStatistics()  # --realtime paces from here, after the first render.

    settle = scenario.clutter.settle_time
    end = settle + scenario.simulation_duration
    wall_start = time.perf_counter()
    _advance_with_progress(simulator, settle, label="settling", wall_start=wall_start,
                           show=progress, interrupted=stop_requested)
    # Copies: the ports' values are views into caches that later frames overwrite.
    rgb, depth = _check_frame(station, station_context, scenario_path=scenario_path)
    sealable = sealable_objects(station, station_context, scenario)
    supervisor_context = supervisor.GetMyContextFromRoot(simulator.get_context())
    diverged_at = None
    if not stop_requested():
        try:
            _advance_with_progress(
                simulator, end, label="task", wall_start=wall_start,
                stop=lambda: supervisor.status(supervisor_context)[0] == "done",
                describe=lambda: _describe_progress(supervisor, supervisor_context),
                show=progress, interrupted=stop_requested)
        except SimulationDiverged as error:
            diverged_at = error.time_s
            print(f"warning: {error}; writing the run so far", file=sys.stderr, flush=True)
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
    if recorder and replay:
        files["replay"] = scenario.replay.path
        recorder.mark_targets(attempts)
        replay_bytes = recorder.save(out / scenario.replay.path)

    plant = station.plant()
    plant_context = plant.GetMyContextFromRoot(simulator.get_context())
    sim_time = simulator.get_context().get_time()
    objects = object_report(station.handles, plant_context, tote=scenario.bin,
                            drop_bin=scenario.drop_bin)
    # A diverged plant has no poses to judge by.
    offered = set() if diverged_at is not None else offered_objects(station, station_context,
                                                                    scenario)
    for report, body in zip(objects, station.handles.object_bodies, strict=True):
        report["sealable_at_start"] = int(body.index()) in sealable
        # Left in the tote with a face the oracle would still offer: a pick missed.
        report["offered_at_end"] = int(body.index()) in offered
    mode, reason = supervisor.status(supervisor_context)
    if stop_requested():
        reason = "interrupted"
    elif diverged_at is not None:
        reason = "diverged"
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
        "detector_precision": precision,
        "stopped": reason or "simulation_duration",
        **({"diverged_at_s": round(diverged_at, 6)} if diverged_at is not None else {}),
        "picked": sum(o["location"] == "drop_bin" for o in objects),
        "remaining": sum(o["location"] == "tote" for o in objects),
        "attempts": attempts,
        "planning_time_s": _stats(supervisor.planning_times_s(supervisor_context)),
        "detection_time_s": _stats(supervisor.detection_times_s(supervisor_context)),
        "planner_fallbacks": supervisor.planner_fallbacks(supervisor_context),
        "left_drop_bin": left_drop_bin(attempts, objects),
        "events": event_log.events(event_log.GetMyContextFromRoot(simulator.get_context())),
        "objects": objects,
    }
    write_atomically(out / files["summary"], (json.dumps(summary, indent=2) + "\n").encode())
    return summary


def left_drop_bin(attempts: list[dict], objects: list[dict]) -> list[str]:
    """The objects of successful deliveries (judged at rest in the drop bin) that are not
    in the drop bin at the end of the run: knocked or bounced out later, failed
    deliveries after all."""
    delivered = {a.get("object") for a in attempts if a["outcome"] == "success"}
    return [o["name"] for o in objects if o["name"] in delivered
            and o["location"] != "drop_bin"]


def _check_frame(station: StationDiagram, context, *, scenario_path: str
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The camera's colour and depth now, copied; an all-black colour image or a depth image
    without one valid pixel is a scenario error, not a quiet ``no_candidate``."""
    rgb = np.array(station.GetOutputPort("camera.rgb_image").Eval(context).data, copy=True)
    depth = np.array(station.GetOutputPort("camera.depth_image").Eval(context).data, copy=True)
    if not rgb[:, :, :3].any():
        raise ScenarioError("the camera rendered an all-black colour image (expected lights "
                            "and a scene in view: check renderer_class, its lights and the "
                            "image size)", path=scenario_path, key="camera.config")
    if not (np.isfinite(depth) & (depth > 0)).any():
        raise ScenarioError("the camera rendered a depth image with no valid pixel (expected "
                            "the tote within z_near..z_far)", path=scenario_path,
                            key="camera.config")
    return rgb, depth


# What Drake's errors say when the state went non-finite: SceneGraph refusing a pose, or
# the SAP solver meeting NaN in its own terms.
_DIVERGENCE_SIGNS = ("encountered a non-finite value", "is NaN")


class SimulationDiverged(RuntimeError):
    """The plant's state went non-finite: Drake refused a NaN or infinite pose."""

    def __init__(self, time_s: float, cause: str):
        super().__init__(f"the simulation diverged at sim t = {time_s:.3f} s ({cause})")
        self.time_s = time_s


def _advance_with_progress(simulator: Simulator, until: float, *, label: str,
                           wall_start: float, step: float = 0.1,
                           stop=lambda: False, describe=lambda: "", show: bool = True,
                           interrupted: Callable[[], bool] = lambda: False) -> None:
    """Advances the simulator in small steps, printing one updating progress line.

    Stops early, half a second after ``stop()`` turns true, or at once when
    ``interrupted()`` does. Raises :class:`SimulationDiverged` when the physics does.
    """
    context = simulator.get_context()
    stop_at = None
    while context.get_time() < until - 1e-9 and not interrupted():
        if stop_at is None and stop():
            stop_at = context.get_time() + 0.5
        if stop_at is not None and context.get_time() >= stop_at - 1e-9:
            break
        try:
            simulator.AdvanceTo(min(until, context.get_time() + step))
        except RuntimeError as error:
            if not any(sign in str(error) for sign in _DIVERGENCE_SIGNS):
                raise
            if show:
                print(file=sys.stderr)
            raise SimulationDiverged(context.get_time(), str(error).split(". ")[0]) from None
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
    """Mode, attempts and successful attempts (not ``picked``: summary.json's ``picked``
    counts the objects in the drop bin, which can differ when one rides along)."""
    attempts = supervisor.attempts(context)
    successful = sum(a["outcome"] == "success" for a in attempts)
    mode, _ = supervisor.status(context)
    return f"{mode:<9} attempts {len(attempts):3d}  successful {successful:3d}"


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
