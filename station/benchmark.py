"""Benchmark of bin clearing over many episodes, for one or several candidate sources.

    python -m station.benchmark scenarios/cylinders.yaml --episodes 20 --seed 0 \
        --workers 2 [--source unet oracle heuristic] [--out DIR] [--keep-episodes]

Episode i runs the scenario with random seed ``seed + i`` (so results do not
depend on the number of workers), without a replay, in a local process pool or
on a Ray cluster (``--ray ADDRESS``, with the ``ray`` extra). Each local worker
runs ``--max-tasks-per-child`` episodes and is then replaced, so that the native
memory a station build leaves behind does not pile up.
Writes ``DIR/benchmark.json``, ``DIR/benchmark.md`` and ``DIR/benchmark.png``
(attempt success with its Wilson interval per source, and failure reasons stacked).
With ``--keep-episodes``, each episode's whole summary (every attempt: its
target, score, outcome and where a seal was lost) is also kept, as
``DIR/episodes/<source>/seed_<N>.json``, for a failure to be looked up later.
Ctrl-C or SIGTERM ends the workers and writes the episodes already finished
(exit status 130 or 143).
"""

import argparse
import json
import math
import multiprocessing
import os
import signal
import statistics
import sys
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

from station.errors import ScenarioError, UserError, cli_entry
from station.replay import write_atomically
from station.scenario import load_scenario, scenario_warnings, validate_scenario
from station.sources import DETECTOR_SOURCES

MAX_EPISODES = 10_000  # a week of episodes on one machine; split bigger studies
BENCHMARK_FILES = ("benchmark.json", "benchmark.md", "benchmark.png")
EPISODES_DIR = "episodes"


def run_episode(scenario_path: str, seed: int, source: str | None) -> dict:
    """One episode; returns its summary (no files kept) with the worker's memory after it."""
    from station.run import run  # Imported here: a worker process builds its own Drake.

    overrides = {"random_seed": seed}
    scenario = load_scenario(scenario_path, overrides=overrides)
    if source is not None:
        scenario.detector.source = source
    with tempfile.TemporaryDirectory() as tmp:
        summary = run(scenario, scenario_path=scenario_path, out=Path(tmp), replay=False,
                      progress=False)
    summary["worker"] = {"pid": os.getpid(), **_memory_mb()}
    return summary


def _memory_mb() -> dict:
    """This process's resident memory now and at its peak (MB), from /proc where there."""
    try:
        status = Path("/proc/self/status").read_text().splitlines()
    except OSError:
        return {}
    fields = dict(line.split(":", 1) for line in status if ":" in line)
    return {name: round(int(fields[key].split()[0]) / 1024, 1)
            for name, key in (("rss_mb", "VmRSS"), ("peak_rss_mb", "VmHWM")) if key in fields}


def _run_task(task: tuple) -> tuple[int, dict]:
    index, scenario_path, seed, source, runner = task
    return index, runner(scenario_path, seed, source)


def _worker_init(environment: dict[str, str] | None = None) -> None:
    """Workers take the caller's environment as it is now (the fork server's is as it was
    when it started), leave Ctrl-C to the parent (no traceback per worker) and die on
    SIGTERM."""
    if environment is not None:
        os.environ.clear()
        os.environ.update(environment)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def usable_cpus() -> int:
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # Not on Linux.
        return os.cpu_count() or 1


def capped_workers(workers: int, episodes: int) -> int:
    """At most one worker per episode and per CPU."""
    return max(1, min(workers, episodes, usable_cpus()))


def map_episodes(scenario_path: str, seeds: list[int], *, source: str | None, workers: int,
                 ray: str | None = None, max_tasks_per_child: int | None = 1,
                 stop_requested: Callable[[], bool] = lambda: False,
                 sources: list[str | None] | None = None) -> Iterator[tuple[int, dict]]:
    """Runs the episodes and yields ``(index, summary)`` as they finish.

    The tasks are every seed for each of ``sources`` (default ``[source]``), source by
    source; ``index`` numbers them in that order, so the result does not depend on where
    or in which order they ran. Locally in a process pool of ``workers``, each replaced
    after ``max_tasks_per_child`` episodes (None: never), or on a Ray cluster at ``ray``
    (an address such as ``auto`` or ``ray://host:10001``; needs the ``ray`` extra).
    Stops, ending the workers, once ``stop_requested()`` turns true.
    """
    # The runner travels with each task (by name), so a replaced run_episode reaches the
    # workers, which do not inherit the parent's memory.
    tasks = [(i, scenario_path, seed, src, run_episode) for i, (src, seed) in enumerate(
        (src, seed) for src in (sources or [source]) for seed in seeds)]
    if ray is not None:
        yield from _map_on_ray(tasks, ray, stop_requested)
        return
    # Workers come from a fresh fork server, not from this process: forking a process
    # whose threads (torch's, Drake's) hold locks can deadlock the child.
    context = multiprocessing.get_context("forkserver")
    pool = context.Pool(processes=workers, initializer=_worker_init,
                        initargs=(dict(os.environ),),
                        maxtasksperchild=max_tasks_per_child)
    try:
        results = pool.imap_unordered(_run_task, tasks)
        for _ in tasks:
            while True:
                if stop_requested():
                    return
                try:
                    yield results.next(timeout=0.2)
                    break
                except multiprocessing.TimeoutError:
                    continue
        pool.close()
    finally:
        pool.terminate()
        pool.join()


def _map_on_ray(tasks: list, address: str, stop_requested: Callable[[], bool]):
    try:
        import ray as ray_module
    except ImportError:
        raise ScenarioError("--ray needs Ray: pip install -e '.[ray]'") from None
    ray_module.init(address=address, ignore_reinit_error=True)
    remote = ray_module.remote(_run_task)
    pending = [remote.remote(task) for task in tasks]
    try:
        while pending:
            if stop_requested():
                return
            done, pending = ray_module.wait(pending, num_returns=1, timeout=0.2)
            for ref in done:
                yield ray_module.get(ref)
    finally:
        for ref in pending:
            ray_module.cancel(ref, force=True)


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
    sealable = [o for s in summaries for o in s["objects"] if o.get("sealable_at_start")]
    sealable_delivered = sum(o["location"] == "drop_bin" for o in sealable)
    offered = [s for s in summaries if all("offered_at_end" in o for o in s["objects"])]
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
        "sealable_objects": len(sealable),
        # Objects left in the tote that the oracle would still offer (episodes that
        # record it; None for runs from before it was recorded).
        "left_offered": (sum(o.get("offered_at_end", False) for s in offered
                             for o in s["objects"] if o["location"] == "tote")
                         if offered else None),
        # The same objects by family (and kind, for procedural ones): what the detector
        # leaves when an episode stops with sealable objects in the tote.
        "left_offered_by_kind": (dict(sorted(Counter(
            _family_and_kind(o) for s in offered for o in s["objects"]
            if o["location"] == "tote" and o.get("offered_at_end")).items()))
            if offered else None),
        "sealable_clearance_rate": (sealable_delivered / len(sealable) if sealable
                                    else None),
        "outcomes": dict(Counter(a["outcome"] for a in attempts)),
        "outcomes_by_family": _outcomes_by_family(summaries),
        "seal_lost_in": dict(Counter(a["seal_lost_in"] for a in attempts
                                     if "seal_lost_in" in a)),
        "stopped": dict(Counter(s["stopped"] for s in summaries)),
        # The U-net's inference precision per episode (auto picks bfloat16 on a CPU with
        # AVX-512 BF16 or AMX): its maps, and so the figures, differ between the two.
        "detector_precision": dict(Counter(s["detector_precision"] for s in summaries
                                           if s.get("detector_precision"))),
        "planner_fallbacks": sum(s.get("planner_fallbacks", 0) for s in summaries),
        "left_drop_bin": sum(len(s.get("left_drop_bin", ())) for s in summaries),
        "deliveries_kept_rate": (1 - sum(len(s.get("left_drop_bin", ())) for s in summaries)
                                 / successes if successes else None),
        "cycle_phases_s": cycle_phases([a for a in real if a["outcome"] == "success"]),
        "wall_per_pick_s": wall_per_pick([a for a in real if a["outcome"] == "success"]),
        # Successful picks whose lift flowed into the carry without stopping.
        "lift_into_carry_rate": (sum(bool(a.get("lift_into_carry")) for a in real
                                     if a["outcome"] == "success") / successes
                                 if successes else None),
    }


# The phases of a pick cycle, in order (simulated time; the approach is the return from
# the drop bin, or from wherever the arm was, to the next pre-grasp).
CYCLE_PHASES = ("approach", "descend", "seal", "lift", "carry", "release", "return")


def cycle_phases(attempts: list[dict]) -> dict[str, float]:
    """Mean simulated time per phase over the attempts that record their phases (s)."""
    timed = [a["phases_s"] for a in attempts if "phases_s" in a]
    if not timed:
        return {}
    return {phase: round(statistics.fmean(p.get(phase, 0.0) for p in timed), 4)
            for phase in CYCLE_PHASES if any(phase in p for p in timed)}


def wall_per_pick(attempts: list[dict]) -> dict:
    """Wall time of detection and planning per pick (median, s), and the share of picks
    captured and planned during the previous carry (hidden behind it)."""
    picks = [a for a in attempts if "plan_wall_s" in a]
    if not picks:
        return {}
    return {"detect_median": round(statistics.median(a.get("detect_wall_s", 0.0)
                                                     for a in picks), 5),
            "plan_median": round(statistics.median(a["plan_wall_s"] for a in picks), 5),
            "captured_during_carry": round(
                sum(bool(a.get("captured_during_carry")) for a in picks) / len(picks), 4)}


def _family_and_kind(summary_object: dict) -> str:
    """An object's family, with its kind where the family has kinds ("procedural/puck")."""
    family = summary_object.get("family", "cylinder")
    return f"{family}/{summary_object['kind']}" if summary_object.get("kind") else family


def _outcomes_by_family(summaries: list[dict]) -> dict[str, dict[str, int]]:
    """Attempt outcomes per object family (by the attempt's target object)."""
    table: dict[str, Counter] = {}
    for summary in summaries:
        family_of = {o.get("name"): o.get("family", "cylinder") for o in summary["objects"]}
        for attempt in summary["attempts"]:
            family = family_of.get(attempt.get("object"), "none")
            table.setdefault(family, Counter())[attempt["outcome"]] += 1
    return {family: dict(counts) for family, counts in sorted(table.items())}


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
        ("objects with a sealable face at the start", fmt(result.get("sealable_objects"))),
        ("clearance of those (delivered / sealable)",
         fmt(result.get("sealable_clearance_rate"))),
        ("objects left that the oracle would still offer", fmt(result.get("left_offered"))),
        ("those, by family", ", ".join(f"{k}: {v}" for k, v in
                                       (result.get("left_offered_by_kind") or {}).items())
         or "-"),
        ("attempts per object", fmt(result["attempts_per_object"], 2)),
        ("picks per hour (simulated time)", fmt(result["picks_per_hour_sim"], 0)),
        ("mean cycle time of a successful pick (s)", fmt(result["mean_cycle_time_s"], 2)),
        ("median planning time per plan (s)", fmt(result["median_planning_time_s"], 4)),
        ("median planning time per pick, all its plans (s, wall)",
         fmt(result.get("wall_per_pick_s", {}).get("plan_median"), 4)),
        ("picks captured and planned during the previous carry",
         fmt(result.get("wall_per_pick_s", {}).get("captured_during_carry"))),
        ("successful picks whose lift flowed into the carry",
         fmt(result.get("lift_into_carry_rate"))),
        ("cycle phases of a successful pick, mean (s, simulated)",
         ", ".join(f"{k} {v:.3f}" for k, v in result.get("cycle_phases_s", {}).items())
         or "-"),
        ("planner fallbacks (moves not by the configured planner)",
         fmt(result.get("planner_fallbacks"))),
        ("delivered objects that later left the drop bin",
         fmt(result.get("left_drop_bin"))),
        ("deliveries kept in the drop bin", fmt(result.get("deliveries_kept_rate"))),
        ("median detection time (s)", fmt(result["median_detection_time_s"], 4)),
        ("simulation real-time factor (median)", fmt(result["realtime_factor"], 2)),
        ("detector inference precision (episodes)",
         ", ".join(f"{k}: {v}" for k, v in sorted(result.get("detector_precision", {}).items()))
         or "-"),
        ("outcomes", ", ".join(f"{k}: {v}" for k, v in sorted(result["outcomes"].items()))),
        *[(f"outcomes, {family}", ", ".join(f"{k}: {v}" for k, v in sorted(counts.items())))
          for family, counts in result.get("outcomes_by_family", {}).items()],
        ("seal lost during", ", ".join(f"{k}: {v}" for k, v in
                                       sorted(result["seal_lost_in"].items())) or "-"),
        ("episode ended by", ", ".join(f"{k}: {v}" for k, v in sorted(result["stopped"].items()))),
    ]
    lines = [f"## {title}", "", "| measure | value |", "|---|---|"]
    lines += [f"| {name} | {value} |" for name, value in rows]
    return "\n".join(lines) + "\n"


def plot_benchmark(results: dict[str, dict], path: Path, *, title: str) -> int:
    """``benchmark.png``: attempt success with its 95% Wilson interval per source, and each
    source's failure reasons (attempt outcomes other than success) stacked; returns the
    file's size in bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    rates = [results[n]["attempt_success_rate"] or 0.0 for n in names]
    intervals = [results[n]["attempt_success_wilson95"] for n in names]
    errors = [[rate - low for rate, (low, _) in zip(rates, intervals, strict=True)],
              [high - rate for rate, (_, high) in zip(rates, intervals, strict=True)]]
    left.bar(names, rates, yerr=errors, capsize=6, color="tab:blue")
    left.set_ylim(0, 1.05)
    left.set_ylabel("attempt success rate (95% Wilson)")
    for x, rate in enumerate(rates):
        left.annotate(f"{rate:.3f}", (x, rate), ha="center", va="bottom",
                      xytext=(14, 2), textcoords="offset points", fontsize=8)
    reasons = sorted({o for n in names for o in results[n]["outcomes"] if o != "success"})
    bottom = [0] * len(names)
    for reason in reasons:
        counts = [results[n]["outcomes"].get(reason, 0) for n in names]
        right.bar(names, counts, bottom=bottom, label=reason)
        bottom = [b + c for b, c in zip(bottom, counts, strict=True)]
    if not reasons:
        right.bar(names, [0] * len(names))
        right.text(0.5, 0.5, "no failed attempt", ha="center", transform=right.transAxes)
    right.set_ylabel("failed attempts")
    right.set_title("failure reasons", fontsize=10)
    if reasons:
        right.legend(fontsize=8)
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path.stat().st_size


def _prepare_out(out: Path) -> None:
    """Checks the output directory before any episode runs; clears an earlier benchmark's
    files so that none is left stale beside the new ones."""
    if out.exists() and not out.is_dir():
        raise UserError("exists and is not a directory (expected a directory for the "
                        "outputs)", path=str(out), key="--out")
    try:
        out.mkdir(parents=True, exist_ok=True)
        for name in BENCHMARK_FILES:
            (out / name).unlink(missing_ok=True)
        for old in (out / EPISODES_DIR).glob("*/seed_*.json"):
            old.unlink()
        (out / ".write_test").write_bytes(b"")
        (out / ".write_test").unlink()
    except OSError as error:
        raise UserError(f"cannot write the outputs there ({error.strerror or error})",
                        path=str(out), key="--out") from None


def write_episode(out: Path, source: str, summary: dict) -> Path:
    """Keeps one episode's whole summary as ``out/episodes/<source>/seed_<N>.json``."""
    path = out / EPISODES_DIR / source / f"seed_{summary['seed']}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, (json.dumps(summary, indent=1) + "\n").encode())
    return path


def _episode_row(summary: dict) -> dict:
    return {"seed": summary["seed"], "picked": summary["picked"],
            "objects": len(summary["objects"]), "stopped": summary["stopped"],
            "sealable_objects": sum(bool(o.get("sealable_at_start"))
                                    for o in summary["objects"]),
            "sealable_picked": sum(bool(o.get("sealable_at_start"))
                                   and o["location"] == "drop_bin"
                                   for o in summary["objects"]),
            "left_offered": sum(bool(o.get("offered_at_end")) and o["location"] == "tote"
                                for o in summary["objects"]),
            "outcomes": dict(Counter(a["outcome"] for a in summary["attempts"])),
            "planner_fallbacks": summary.get("planner_fallbacks", 0),
            "left_drop_bin": len(summary.get("left_drop_bin", ())),
            "wall_time_s": summary["wall_time_s"], "worker": summary.get("worker", {})}


def _worker_memory(summaries: list[dict]) -> dict:
    """Resident memory of the workers after their episodes (MB): not deterministic."""
    rss = [s["worker"]["rss_mb"] for s in summaries if "rss_mb" in s.get("worker", {})]
    if not rss:
        return {}
    return {"median_rss_mb": statistics.median(rss), "max_rss_mb": max(rss),
            "processes": len({s["worker"]["pid"] for s in summaries})}


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m station.benchmark",
                                     description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("scenario", help="scenario YAML file, e.g. scenarios/cylinders.yaml")
    parser.add_argument("--episodes", type=int, default=20,
                        help=f"episodes per source, 1..{MAX_EPISODES}")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    parser.add_argument("--workers", type=int, default=2,
                        help="local worker processes (capped at the episodes and the CPUs)")
    parser.add_argument("--max-tasks-per-child", type=int, default=1, metavar="N",
                        help="episodes a local worker runs before a fresh one replaces it "
                        "(0: never replace)")
    parser.add_argument("--source", choices=DETECTOR_SOURCES, nargs="+", default=None,
                        help="candidate sources to compare, e.g. --source unet oracle "
                        "heuristic (None: the scenario's detector.source)")
    parser.add_argument("--out", default=None,
                        help="output directory (None: runs/benchmark_<scenario name>)")
    parser.add_argument("--ray", default=None, metavar="ADDRESS",
                        help="run the episodes on a Ray cluster (auto, ray://host:10001, or "
                        "local to start one here) instead of the local pool")
    parser.add_argument("--keep-episodes", action="store_true",
                        help="also keep each episode's summary, every attempt included, in "
                        "OUT/episodes/<source>/seed_<N>.json")
    return parser.parse_args(argv)


@cli_entry
def main(argv: list[str] | None = None) -> int:
    from station.run import StopOnSignal

    args = _parse_args(argv)
    scenario = load_scenario(args.scenario)
    sources = list(dict.fromkeys(args.source or [scenario.detector.source]))
    for source in sources:  # Each override is checked like the file's own value.
        scenario.detector.source = source
        validate_scenario(scenario, path=args.scenario)
    for warning in scenario_warnings(scenario, path=args.scenario):
        print(f"warning: {warning}", file=sys.stderr, flush=True)
    if args.episodes < 1 or args.workers < 1 or args.max_tasks_per_child < 0:
        raise ScenarioError("expected --episodes and --workers of at least 1 and "
                            "--max-tasks-per-child of at least 0", path=args.scenario)
    if args.episodes > MAX_EPISODES:
        raise ScenarioError(f"expected --episodes of at most {MAX_EPISODES} (a week of "
                            f"episodes on one machine; split bigger studies), got "
                            f"{args.episodes}", path=args.scenario)
    out = Path(args.out or f"runs/benchmark_{Path(args.scenario).stem}")
    _prepare_out(out)
    seeds = [args.seed + i for i in range(args.episodes)]
    tasks = len(seeds) * len(sources)
    workers = capped_workers(args.workers, tasks)
    if workers < args.workers and args.ray is None:
        print(f"capping --workers {args.workers} to {workers} ({tasks} episodes, "
              f"{usable_cpus()} CPUs)", file=sys.stderr)
    done: dict[int, dict] = {}
    with StopOnSignal() as stop:
        for index, summary in map_episodes(
                args.scenario, seeds, source=None, sources=sources, workers=workers,
                ray=args.ray, max_tasks_per_child=args.max_tasks_per_child or None,
                stop_requested=stop):
            done[index] = summary
            if args.keep_episodes:
                write_episode(out, sources[index // len(seeds)], summary)
            print(f"\repisodes {len(done)}/{tasks}  last: seed {summary['seed']} picked "
                  f"{summary['picked']}/{len(summary['objects'])}", end="", file=sys.stderr,
                  flush=True)
    print(file=sys.stderr)
    interrupted = stop.signum is not None
    by_source = {source: [done[k * len(seeds) + i] for i in range(len(seeds))
                          if k * len(seeds) + i in done]
                 for k, source in enumerate(sources)}
    text = write_report(out, args.scenario, by_source, seeds=seeds, interrupted=interrupted)
    print(text)
    if interrupted:
        name = signal.Signals(stop.signum).name
        print(f"interrupted by {name}: wrote {len(done)} finished episodes to {out}/",
              file=sys.stderr)
        return 128 + stop.signum
    return 0


def write_report(out: Path, scenario_path: str, by_source: dict[str, list[dict]], *,
                 seeds: list[int], interrupted: bool) -> str:
    """Writes ``benchmark.json``, ``.md`` and ``.png`` for the episode summaries of each
    source (``seeds``: the seeds asked for); returns the Markdown."""
    sources = list(by_source)
    reports, texts = {}, []
    for source, summaries in by_source.items():
        if not summaries:
            continue
        result = aggregate(summaries)
        finished = [s["seed"] for s in summaries]
        reports[source] = {"scenario": scenario_path, "source": source, "seeds": finished,
                           "episodes_requested": len(seeds), "interrupted": interrupted,
                           **result, "worker_memory": _worker_memory(summaries),
                           "per_episode": [_episode_row(s) for s in summaries]}
        texts.append(markdown(result, title=f"{scenario_path}, source {source}, seeds "
                              f"{_seed_span(finished)}"
                              + (" (interrupted)" if interrupted else "")))
    if len(sources) == 1:
        report = reports.get(sources[0], {"scenario": scenario_path, "source": sources[0],
                                          "seeds": [], "interrupted": interrupted})
    else:
        report = {"scenario": scenario_path, "sources": sources, "seeds": seeds,
                  "interrupted": interrupted, "by_source": reports}
    text = "\n".join(texts)
    write_atomically(out / "benchmark.json", (json.dumps(report, indent=2) + "\n").encode())
    write_atomically(out / "benchmark.md", text.encode())
    if reports:
        plot_benchmark(reports, out / "benchmark.png",
                       title=f"{scenario_path}, seeds {_seed_span(seeds)}")
    return text


def _seed_span(seeds: list[int]) -> str:
    return f"{seeds[0]}..{seeds[-1]}" if seeds else "none"


if __name__ == "__main__":
    sys.exit(main())
