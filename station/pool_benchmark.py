"""Pools the episodes kept by several benchmark runs into one report.

    python -m station.pool_benchmark runs/household_0 runs/household_20 --out runs/household_0_39

Each RUN is the output directory of ``python -m station.benchmark ... --keep-episodes``
(``RUN/episodes/<source>/seed_<N>.json``). Seeds 0-19 and 20-39 run apart (on two
machines, or on two days) are read as one 40-episode benchmark per source, with the
same ``benchmark.json``, ``benchmark.md`` and ``benchmark.png`` as one run of 40
would write (the sources in name order). Refuses a seed kept twice for one source,
episodes of different scenarios, and an ``--out`` that is one of the runs.
"""

import argparse
import json
import sys
from pathlib import Path

from station.benchmark import EPISODES_DIR, write_report
from station.errors import UserError, cli_entry


def kept_episodes(runs: list[Path]) -> dict[str, list[dict]]:
    """Every kept episode summary of ``runs``, per source, in seed order."""
    by_source: dict[str, dict[int, tuple[Path, dict]]] = {}
    for run in runs:
        files = sorted((run / EPISODES_DIR).glob("*/seed_*.json"))
        if not files:
            raise UserError("holds no kept episodes (expected the --out directory of a "
                            "station.benchmark run with --keep-episodes)",
                            path=str(run / EPISODES_DIR))
        for path in files:
            try:
                summary = json.loads(path.read_text())
                seed = int(summary["seed"])
            except (OSError, ValueError, KeyError, TypeError) as error:
                raise UserError(f"expected an episode summary with a seed ({error})",
                                path=str(path)) from None
            seen = by_source.setdefault(path.parent.name, {})
            if seed in seen:
                raise UserError(f"seed {seed} is kept twice for source "
                                f"{path.parent.name!r} (also in {seen[seed][0]})",
                                path=str(path))
            seen[seed] = (path, summary)
    return {source: [seen[seed][1] for seed in sorted(seen)]
            for source, seen in by_source.items()}


def _one_scenario(by_source: dict[str, list[dict]]) -> str:
    """The scenario every episode ran (as its summary names it)."""
    scenarios = {s.get("scenario") for summaries in by_source.values() for s in summaries}
    if len(scenarios) != 1:
        raise UserError(f"expected episodes of one scenario, got {sorted(map(str, scenarios))}",
                        key="RUN")
    return str(scenarios.pop())


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m station.pool_benchmark",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path,
                        help="station.benchmark --out directories run with --keep-episodes")
    parser.add_argument("--out", type=Path, default=Path("runs/benchmark_pooled"),
                        help="output directory (default: runs/benchmark_pooled)")
    args = parser.parse_args(argv)
    if any(args.out.resolve() == run.resolve() for run in args.runs):
        raise UserError("expected an output directory apart from the runs it pools",
                        path=str(args.out), key="--out")
    by_source = kept_episodes(args.runs)
    scenario = _one_scenario(by_source)
    seeds = sorted({s["seed"] for summaries in by_source.values() for s in summaries})
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        text = write_report(args.out, scenario, by_source, seeds=seeds, interrupted=False)
    except KeyError as error:  # Raised while aggregating, before any file is written.
        raise UserError(f"expected episode summaries as station.benchmark keeps them "
                        f"(one lacks {error})", key="RUN") from None
    except OSError as error:
        raise UserError(f"cannot write the report ({error.strerror or error})",
                        path=str(args.out), key="--out") from None
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
