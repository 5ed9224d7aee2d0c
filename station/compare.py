"""A paired comparison of two benchmarks on the same seeds, with bootstrap intervals.

    python -m station.compare --baseline runs/h_heuristic_0 runs/h_heuristic_20 \
        --candidate runs/h_unet_0 runs/h_unet_20 [--margin 0.05] [--out DIR]

Each side is one or several ``station.benchmark`` outputs (a ``benchmark.json``
or its folder; ``PATH:SOURCE`` picks one source of a run of several), pooled.
Only the seeds both sides ran are compared, so the two sides saw the same
settled scenes (same scenario) or the same clutter draws (a scenario variant).

Attempts within an episode are not independent (one hard object fails again
and again), so the intervals resample whole seeds: a paired cluster bootstrap
of the difference in pooled attempt success (candidate minus baseline) and in
clearance. With ``--margin M`` the report says whether the candidate leads by
at least M: the lead's lower 95% bound, its point estimate, or neither. Writes
``DIR/compare.md``, ``compare.json`` and ``compare.png`` (each seed's attempt
success on both sides, and the bootstrap distribution of the lead).
"""

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from station.errors import UserError, cli_entry
from station.replay import write_atomically

DEFAULT_RESAMPLES = 10_000
MAX_RESAMPLES = 1_000_000


class CompareError(UserError):
    """Bad input to the comparison: names the file and what was expected."""


@dataclass(frozen=True)
class EpisodeCounts:
    """One episode's figures: attempts (empty captures excluded), successes, objects and
    objects delivered."""

    attempts: int
    successes: int
    objects: int
    delivered: int


@dataclass
class Side:
    """The episodes of one side, by seed, and where they came from."""

    role: str  # "baseline" or "candidate"
    episodes: dict[int, EpisodeCounts]
    scenarios: list[str]
    sources: list[str]
    folders: list[str]  # each run's folder name
    label: str = ""  # a short name for reports (see label_sides)


def episode_counts(row: dict, *, path: str) -> EpisodeCounts:
    """The counts of one ``per_episode`` row of a benchmark.json."""
    try:
        outcomes = row["outcomes"]
        attempts = sum(n for outcome, n in outcomes.items() if outcome != "no_candidate")
        return EpisodeCounts(attempts=int(attempts), successes=int(outcomes.get("success", 0)),
                             objects=int(row["objects"]), delivered=int(row["picked"]))
    except (KeyError, TypeError, AttributeError, ValueError) as error:
        raise CompareError(f"expected per_episode rows with outcomes, objects and picked "
                           f"(a station.benchmark output), got a row without {error}",
                           path=path, key="per_episode") from None


def _benchmark_file(spec: str) -> tuple[Path, str | None]:
    """(benchmark.json path, source or None) of ``PATH[:SOURCE]``."""
    path, source = spec, None
    if not Path(spec).exists() and ":" in spec:
        path, source = spec.rsplit(":", 1)
    file = Path(path)
    if file.is_dir():
        file = file / "benchmark.json"
    if not file.is_file():
        raise CompareError("expected a station.benchmark output (benchmark.json or its "
                           "folder, optionally PATH:SOURCE), but there is no such file",
                           path=str(file))
    return file, source


def load_side(specs: list[str], *, role: str) -> Side:
    """Pools the episodes of every ``PATH[:SOURCE]``; a seed may appear only once."""
    side = Side(role=role, episodes={}, scenarios=[], sources=[], folders=[], label=role)
    for spec in specs:
        file, source = _benchmark_file(spec)
        try:
            report = json.loads(file.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise CompareError(f"expected a benchmark JSON file: {error}",
                               path=str(file)) from None
        if not isinstance(report, dict):
            raise CompareError("expected a JSON object (a benchmark.json)", path=str(file))
        if "by_source" in report:
            runs = report["by_source"]
            if source is None:
                raise CompareError(f"expected PATH:SOURCE for a run of several sources, one "
                                   f"of {sorted(runs)}", path=str(file))
            if source not in runs:
                raise CompareError(f"expected a source in {sorted(runs)}, got {source!r}",
                                   path=str(file))
            report = runs[source]
        elif source is not None and report.get("source") != source:
            raise CompareError(f"expected source {source!r}, but this run is of "
                               f"{report.get('source')!r}", path=str(file))
        rows = report.get("per_episode")
        if not isinstance(rows, list) or not rows:
            raise CompareError("expected per_episode rows (a station.benchmark output with "
                               "at least one finished episode)", path=str(file),
                               key="per_episode")
        for row in rows:
            seed = row.get("seed") if isinstance(row, dict) else None
            if not isinstance(seed, int):
                raise CompareError("expected every per_episode row to have an integer seed",
                                   path=str(file), key="per_episode")
            if seed in side.episodes:
                raise CompareError(f"expected each seed once on the {role} side, but seed "
                                   f"{seed} is in two of its runs", path=str(file))
            side.episodes[seed] = episode_counts(row, path=str(file))
        side.scenarios.append(str(report.get("scenario")))
        side.sources.append(str(report.get("source")))
        side.folders.append(file.parent.name)
    return side


def label_sides(baseline: Side, candidate: Side) -> None:
    """Names each side by its sources where those differ, else by its runs' folders."""
    def names(values: list[str]) -> str:
        return " + ".join(dict.fromkeys(values))

    by_source = names(baseline.sources) != names(candidate.sources)
    for side in (baseline, candidate):
        side.label = names(side.sources if by_source else side.folders)


def _rates(attempts: np.ndarray, successes: np.ndarray) -> np.ndarray:
    """Pooled success along the last axis; 0 where there is no attempt."""
    total = attempts.sum(axis=-1)
    return np.divide(successes.sum(axis=-1), total, out=np.zeros(total.shape, dtype=float),
                     where=total > 0)


def compare(baseline: Side, candidate: Side, *, resamples: int = DEFAULT_RESAMPLES,
            seed: int = 0, margin: float | None = None) -> dict:
    """The paired figures of the seeds both sides ran (see the module docstring)."""
    seeds = sorted(set(baseline.episodes) & set(candidate.episodes))
    if not seeds:
        raise CompareError(f"expected seeds that both sides ran, but the baseline ran "
                           f"{_span(baseline.episodes)} and the candidate "
                           f"{_span(candidate.episodes)}")

    def columns(side: Side) -> dict[str, np.ndarray]:
        rows = [side.episodes[s] for s in seeds]
        return {name: np.array([getattr(r, name) for r in rows], dtype=float)
                for name in ("attempts", "successes", "objects", "delivered")}

    a, b = columns(baseline), columns(candidate)
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(seeds), size=(resamples, len(seeds)))
    lead = (_rates(b["attempts"][picks], b["successes"][picks])
            - _rates(a["attempts"][picks], a["successes"][picks]))
    clear = (_rates(b["objects"][picks], b["delivered"][picks])
             - _rates(a["objects"][picks], a["delivered"][picks]))

    def summary(side: Side, c: dict[str, np.ndarray]) -> dict:
        return {"label": side.label, "scenarios": sorted(set(side.scenarios)),
                "sources": sorted(set(side.sources)),
                "attempts": int(c["attempts"].sum()), "successes": int(c["successes"].sum()),
                "attempt_success_rate": float(_rates(c["attempts"], c["successes"])),
                "objects": int(c["objects"].sum()), "delivered": int(c["delivered"].sum()),
                "clearance_rate": float(_rates(c["objects"], c["delivered"]))}

    per_seed_a = np.divide(a["successes"], a["attempts"], out=np.full(len(seeds), np.nan),
                           where=a["attempts"] > 0)
    per_seed_b = np.divide(b["successes"], b["attempts"], out=np.full(len(seeds), np.nan),
                           where=b["attempts"] > 0)
    both = ~np.isnan(per_seed_a) & ~np.isnan(per_seed_b)
    result = {
        "seeds": seeds,
        "unpaired_seeds": {"baseline": sorted(set(baseline.episodes) - set(seeds)),
                           "candidate": sorted(set(candidate.episodes) - set(seeds))},
        "baseline": summary(baseline, a), "candidate": summary(candidate, b),
        "resamples": resamples, "bootstrap_seed": seed,
        "per_seed": [{"seed": s, "baseline": _round(x), "candidate": _round(y)}
                     for s, x, y in zip(seeds, per_seed_a, per_seed_b, strict=True)],
        "seeds_candidate_better": int(np.sum(per_seed_b[both] > per_seed_a[both])),
        "seeds_baseline_better": int(np.sum(per_seed_b[both] < per_seed_a[both])),
        "seeds_level": int(np.sum(per_seed_b[both] == per_seed_a[both])),
    }
    result["lead"] = (result["candidate"]["attempt_success_rate"]
                      - result["baseline"]["attempt_success_rate"])
    result["lead_ci95"] = [float(q) for q in np.quantile(lead, [0.025, 0.975])]
    result["clearance_lead"] = (result["candidate"]["clearance_rate"]
                                - result["baseline"]["clearance_rate"])
    result["clearance_lead_ci95"] = [float(q) for q in np.quantile(clear, [0.025, 0.975])]
    result["lead_samples"] = lead  # For the plot; dropped from the JSON.
    if margin is not None:
        result["margin"] = margin
        result["margin_verdict"] = (
            "met at 95%" if result["lead_ci95"][0] >= margin else
            "met by the point estimate only" if result["lead"] >= margin else "not met")
    return result


def _round(value: float) -> float | None:
    return None if np.isnan(value) else round(float(value), 4)


def _span(episodes: dict) -> str:
    seeds = sorted(episodes)
    return f"seeds {seeds[0]}..{seeds[-1]} ({len(seeds)})" if seeds else "no seeds"


def markdown(result: dict) -> str:
    """The comparison as a Markdown table and a few lines."""
    a, b = result["baseline"], result["candidate"]

    def points(x: float) -> str:
        return f"{100 * x:+.1f}"

    lines = [f"## {b['label']} against {a['label']}, {len(result['seeds'])} paired seeds "
             f"({result['seeds'][0]}..{result['seeds'][-1]})", "",
             "| measure | baseline | candidate | lead, points (95% paired bootstrap) |",
             "|---|---|---|---|",
             f"| runs | {', '.join(a['scenarios'])} ({', '.join(a['sources'])}) | "
             f"{', '.join(b['scenarios'])} ({', '.join(b['sources'])}) | |",
             f"| attempt success | {a['attempt_success_rate']:.3f} ({a['successes']} of "
             f"{a['attempts']}) | {b['attempt_success_rate']:.3f} ({b['successes']} of "
             f"{b['attempts']}) | {points(result['lead'])} ({points(result['lead_ci95'][0])} "
             f"to {points(result['lead_ci95'][1])}) |",
             f"| clearance | {a['clearance_rate']:.3f} ({a['delivered']} of {a['objects']}) | "
             f"{b['clearance_rate']:.3f} ({b['delivered']} of {b['objects']}) | "
             f"{points(result['clearance_lead'])} ({points(result['clearance_lead_ci95'][0])} "
             f"to {points(result['clearance_lead_ci95'][1])}) |",
             f"| seeds with the higher attempt success | {result['seeds_baseline_better']} | "
             f"{result['seeds_candidate_better']} | {result['seeds_level']} level |", ""]
    if "margin" in result:
        lines.append(f"A lead of at least {100 * result['margin']:.1f} points: "
                     f"**{result['margin_verdict']}**.")
    unpaired = result["unpaired_seeds"]
    if unpaired["baseline"] or unpaired["candidate"]:
        lines.append(f"Left out, run by one side only: baseline seeds {unpaired['baseline']}, "
                     f"candidate seeds {unpaired['candidate']}.")
    lines.append(f"Bootstrap: {result['resamples']} resamples of whole seeds "
                 f"(seed {result['bootstrap_seed']}).")
    return "\n".join(lines) + "\n"


def plot_comparison(result: dict, path: Path) -> int:
    """``compare.png``: each seed's attempt success on both sides, and the bootstrap
    distribution of the lead with its 95% interval; returns the file's size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    rows = [r for r in result["per_seed"] if None not in (r["baseline"], r["candidate"])]
    leads = [100 * (r["candidate"] - r["baseline"]) for r in rows]
    x = np.arange(len(rows))
    left.bar(x, leads, color=["tab:green" if v > 0 else "tab:red" for v in leads])
    left.axhline(0, color="black", linewidth=0.8)
    step = max(1, len(rows) // 20)
    left.set_xticks(x[::step], [str(r["seed"]) for r in rows][::step], fontsize=7)
    left.set_xlabel("seed")
    left.set_ylabel("lead in the episode's attempt success, points")
    left.set_title(f"candidate higher on {result['seeds_candidate_better']} seeds, "
                   f"baseline on {result['seeds_baseline_better']}, level on "
                   f"{result['seeds_level']}", fontsize=9)
    samples = 100 * np.asarray(result["lead_samples"])
    right.hist(samples, bins=60, color="tab:gray")
    for value, style in ((100 * result["lead"], "-"), (100 * result["lead_ci95"][0], "--"),
                         (100 * result["lead_ci95"][1], "--")):
        right.axvline(value, color="tab:blue", linestyle=style)
    if "margin" in result:
        right.axvline(100 * result["margin"], color="tab:red", label="margin")
        right.legend(fontsize=8)
    right.set_xlabel("lead in attempt success, points (candidate - baseline)")
    right.set_ylabel("bootstrap resamples")
    figure.suptitle(f"candidate {result['candidate']['label']} against baseline "
                    f"{result['baseline']['label']}, {len(result['seeds'])} paired seeds",
                    fontsize=9)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path.stat().st_size


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m station.compare",
                                     description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--baseline", nargs="+", required=True, metavar="RUN",
                        help="benchmark outputs (benchmark.json or its folder, PATH:SOURCE "
                        "for one source of several), pooled")
    parser.add_argument("--candidate", nargs="+", required=True, metavar="RUN",
                        help="the same, for the side whose lead is measured")
    parser.add_argument("--margin", type=float, default=None,
                        help="a lead in attempt success to test, as a fraction (0.05: 5 "
                        "points)")
    parser.add_argument("--resamples", type=int, default=DEFAULT_RESAMPLES,
                        help=f"bootstrap resamples, 100..{MAX_RESAMPLES}")
    parser.add_argument("--seed", type=int, default=0, help="the bootstrap's random seed")
    parser.add_argument("--out", default=None,
                        help="folder for compare.md, compare.json and compare.png (None: "
                        "print only)")
    return parser.parse_args(argv)


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    if not 100 <= args.resamples <= MAX_RESAMPLES:
        raise CompareError(f"expected 100 <= --resamples <= {MAX_RESAMPLES}, got "
                           f"{args.resamples}", key="--resamples")
    if args.margin is not None and not -1 < args.margin < 1:
        raise CompareError(f"expected --margin as a fraction in (-1, 1), e.g. 0.05 for 5 "
                           f"points, got {args.margin}", key="--margin")
    out = None if args.out is None else Path(args.out)
    if out is not None and out.exists() and not out.is_dir():
        raise CompareError("expected a folder for the comparison's files, but it is a file",
                           path=str(out), key="--out")
    baseline = load_side(args.baseline, role="baseline")
    candidate = load_side(args.candidate, role="candidate")
    label_sides(baseline, candidate)
    result = compare(baseline, candidate, resamples=args.resamples, seed=args.seed,
                     margin=args.margin)
    text = markdown(result)
    if out is not None:  # The files first: a reader that closes stdout early loses none.
        plot_comparison(result, out / "compare.png")
        record = {k: v for k, v in result.items() if k != "lead_samples"}
        write_atomically(out / "compare.json", (json.dumps(record, indent=2) + "\n").encode())
        write_atomically(out / "compare.md", text.encode())
    print(text, flush=True)
    if out is not None:
        print(f"wrote {out}/compare.md, compare.json and compare.png", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
