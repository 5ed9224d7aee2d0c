"""Benchmark of bin clearing over many episodes.

    python -m station.benchmark scenarios/cylinders.yaml --episodes 20 --seed 0 \
        --workers 2 [--source oracle] [--out DIR]

Episode i runs the scenario with random seed ``seed + i`` (so results do not
depend on the number of workers), without a replay, in a local process pool or
on a Ray cluster (``--ray ADDRESS``, with the ``ray`` extra).
Writes ``DIR/benchmark.json`` and ``DIR/benchmark.md``.
"""

import argparse
import json
import math
import statistics
import sys
import tempfile
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from station.errors import ScenarioError, cli_entry
from station.replay import write_atomically
from station.scenario import load_scenario, validate_scenario
from station.sources import DETECTOR_SOURCES


def run_episode(scenario_path: str, seed: int, source: str | None) -> dict:
    """One episode; returns its summary (no files kept)."""
    from station.run import run  # Imported here: a worker process builds its own Drake.

    overrides = {"random_seed": seed}
    scenario = load_scenario(scenario_path, overrides=overrides)
    if source is not None:
        scenario.detector.source = source
    with tempfile.TemporaryDirectory() as tmp:
        return run(scenario, scenario_path=scenario_path, out=Path(tmp), replay=False,
                   progress=False)


def map_episodes(scenario_path: str, seeds: list[int], *, source: str | None, workers: int,
                 ray: str | None = None):
    """Runs the episodes and yields their summaries in seed order.

    Locally in a process pool of ``workers``, or on a Ray cluster at ``ray``
    (an address such as ``auto`` or ``ray://host:10001``; needs the ``ray``
    extra). The order, and so the result, does not depend on where they ran.
    """
    if ray is not None:
        try:
            import ray as ray_module
        except ImportError:
            raise ScenarioError("--ray needs Ray: pip install -e '.[ray]'") from None
        ray_module.init(address=ray, ignore_reinit_error=True)
        remote = ray_module.remote(run_episode)
        refs = [remote.remote(scenario_path, seed, source) for seed in seeds]
        for ref in refs:
            yield ray_module.get(ref)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(run_episode, scenario_path, seed, source) for seed in seeds]
        for future in futures:
            yield future.result()


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """The 95% Wilson score interval of a success rate."""
    if trials == 0:
        return (0.0, 1.0)
    p = successes / trials
    denominator = 1 + z**2 / trials
    centre = (p + z**2 / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z**2 / (4 * trials**2)) / denominator
    return (max(0.0, centre - half), min(1.0, centre + half))


def aggregate(summaries: list[dict]) -> dict:
    """Success rate, clearance, throughput and timing over episodes."""
    attempts = [a for s in summaries for a in s["attempts"]]
    real = [a for a in attempts if a["outcome"] != "no_candidate"]
    successes = sum(a["outcome"] == "success" for a in real)
    objects = sum(len(s["objects"]) for s in summaries)
    delivered = sum(s["picked"] for s in summaries)
    task_time = sum(max(s["sim_time_s"] - s["settle_time_s"], 0.0) for s in summaries)
    cycle = [a["end_s"] - a["start_s"] for a in real if a["outcome"] == "success"]
    planning = [s["planning_time_s"]["median"] for s in summaries
                if s["planning_time_s"].get("count")]
    detection = [s["detection_time_s"]["median"] for s in summaries
                 if s["detection_time_s"].get("count")]
    low, high = wilson_interval(successes, len(real))
    return {
        "episodes": len(summaries),
        "attempts": len(real),
        "successes": successes,
        "attempt_success_rate": successes / len(real) if real else None,
        "attempt_success_wilson95": [round(low, 4), round(high, 4)],
        "objects": objects,
        "delivered": delivered,
        "clearance_rate": delivered / objects if objects else None,
        "attempts_per_object": len(real) / objects if objects else None,
        "picks_per_hour_sim": 3600 * delivered / task_time if task_time > 0 else None,
        "mean_cycle_time_s": statistics.fmean(cycle) if cycle else None,
        "median_planning_time_s": statistics.median(planning) if planning else None,
        "median_detection_time_s": statistics.median(detection) if detection else None,
        "realtime_factor": statistics.median(s["realtime_factor"] for s in summaries),
        "outcomes": dict(Counter(a["outcome"] for a in attempts)),
        "seal_lost_in": dict(Counter(a["seal_lost_in"] for a in attempts
                                     if "seal_lost_in" in a)),
        "stopped": dict(Counter(s["stopped"] for s in summaries)),
    }


def markdown(result: dict, *, title: str) -> str:
    """The benchmark as a Markdown table."""

    def fmt(value, digits: int = 3) -> str:
        if value is None:
            return "-"
        return f"{value:.{digits}f}" if isinstance(value, float) else str(value)

    low, high = result["attempt_success_wilson95"]
    rows = [
        ("episodes", fmt(result["episodes"])),
        ("attempts (excluding empty captures)", fmt(result["attempts"])),
        ("attempt success rate (95% Wilson)",
         f"{fmt(result['attempt_success_rate'])} ({low:.3f}-{high:.3f})"),
        ("clearance rate (delivered / objects)", fmt(result["clearance_rate"])),
        ("attempts per object", fmt(result["attempts_per_object"], 2)),
        ("picks per hour (simulated time)", fmt(result["picks_per_hour_sim"], 0)),
        ("mean cycle time of a successful pick (s)", fmt(result["mean_cycle_time_s"], 2)),
        ("median planning time per plan (s)", fmt(result["median_planning_time_s"], 4)),
        ("median detection time (s)", fmt(result["median_detection_time_s"], 4)),
        ("simulation real-time factor (median)", fmt(result["realtime_factor"], 2)),
        ("outcomes", ", ".join(f"{k}: {v}" for k, v in sorted(result["outcomes"].items()))),
        ("seal lost during", ", ".join(f"{k}: {v}" for k, v in
                                       sorted(result["seal_lost_in"].items())) or "-"),
        ("episode ended by", ", ".join(f"{k}: {v}" for k, v in sorted(result["stopped"].items()))),
    ]
    lines = [f"## {title}", "", "| measure | value |", "|---|---|"]
    lines += [f"| {name} | {value} |" for name, value in rows]
    return "\n".join(lines) + "\n"


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m station.benchmark",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("scenario")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--source", choices=DETECTOR_SOURCES, default=None,
                        help="override the scenario's detector.source")
    parser.add_argument("--out", default=None, help="default: runs/benchmark_<scenario>")
    parser.add_argument("--ray", default=None, metavar="ADDRESS",
                        help="run the episodes on a Ray cluster (e.g. auto) instead of locally")
    args = parser.parse_args(argv)
    scenario = load_scenario(args.scenario)
    if args.source is not None:  # The override is checked like the file's own value.
        scenario.detector.source = args.source
        validate_scenario(scenario, path=args.scenario)
    if args.episodes < 1 or args.workers < 1:
        raise ScenarioError("expected --episodes and --workers of at least 1",
                            path=args.scenario)
    out = Path(args.out or f"runs/benchmark_{Path(args.scenario).stem}")
    seeds = [args.seed + i for i in range(args.episodes)]
    summaries = []
    for done, summary in enumerate(map_episodes(args.scenario, seeds, source=args.source,
                                                workers=args.workers, ray=args.ray),
                                   start=1):
        summaries.append(summary)
        print(f"\repisodes {done}/{len(seeds)}  last: seed {summary['seed']} picked "
              f"{summary['picked']}/{len(summary['objects'])}", end="", file=sys.stderr,
              flush=True)
    print(file=sys.stderr)
    result = aggregate(summaries)
    source = args.source or load_scenario(args.scenario).detector.source
    report = {"scenario": args.scenario, "source": source, "seeds": seeds, **result,
              "per_episode": [{"seed": s["seed"], "picked": s["picked"],
                               "objects": len(s["objects"]), "stopped": s["stopped"],
                               "outcomes": dict(Counter(a["outcome"] for a in s["attempts"])),
                               "wall_time_s": s["wall_time_s"]} for s in summaries]}
    text = markdown(result, title=f"{args.scenario}, source {source}, seeds "
                    f"{seeds[0]}..{seeds[-1]}")
    write_atomically(out / "benchmark.json", (json.dumps(report, indent=2) + "\n").encode())
    write_atomically(out / "benchmark.md", text.encode())
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
