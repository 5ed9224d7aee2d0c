"""The shipped U-net's recipe as one resumable command: its datasets, held-out sets, training.

    python -m station.datagen.recipe [--data data] [--part train|held-out|all]
        [--train perception/weights/rgbpoints.pt [--seed 0 [1 2 ...]]]
        [--mode rgbpoints|rgbpoints_curvature|rgbd|rgb] [--workers 2] [--dry-run]

Runs, in order, the ``station.datagen.dataset`` commands of the model card
(``perception/weights/README.md``, "Data"): the eight training sets
(``--part train``), then the held-out sets the card's per-family figures come
from (``--part held-out``: the six one-family household sets, the widget set
and ``dr_mesh_parts``). Each set is resumable (scene i depends only on the seed
and i), so an interrupted recipe is rerun as it was. With ``--train OUT``, the
card's training command follows on the training sets (``--seed`` its seed,
``--mode`` its input: the station's default ``rgbpoints``, the paper's RGB-Points,
or ``rgbpoints_curvature`` for the curvature weights). With several seeds, each is
trained to ``DATA/members/MODE/seedN.pt`` and OUT is their ensemble
(``perception.ensemble``): both shipped files are seeds 0, 1 and 2.
``--dry-run`` prints the commands only.

Generating with the current code gives the card's labels directly; its relabel
steps are for sets made before the label fixes and are not part of the recipe.
"""

import argparse
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from perception.encoding import MODES
from perception.shipped import DEFAULT_MODE  # the station's default detector input
from station.errors import UserError, cli_entry

PARTS = ("train", "held-out", "all")


@dataclass(frozen=True)
class DatasetStep:
    """One ``station.datagen.dataset`` command of the recipe."""

    name: str  # the set's folder under --data
    scenario: str
    scenes: int
    seed: int
    families: tuple[str, ...] = ()
    workers: int | None = None  # None: the recipe's --workers

    def argv(self, data: Path, workers: int) -> list[str]:
        args = ["--scenario", self.scenario, "--out", str(data / self.name),
                "--scenes", str(self.scenes), "--seed", str(self.seed),
                "--workers", str(self.workers or workers)]
        return args + (["--families", *self.families] if self.families else [])


TRAINING_SETS = (
    DatasetStep("dr_household", "scenarios/household.yaml", 300, 11),
    DatasetStep("dr_mixed", "scenarios/mixed.yaml", 120, 11),
    DatasetStep("dr_cylinders", "scenarios/cylinders.yaml", 80, 11),
    DatasetStep("v2_household", "scenarios/household.yaml", 240, 21),
    DatasetStep("v2_mixed", "scenarios/mixed.yaml", 200, 21),
    DatasetStep("v3_household", "scenarios/household.yaml", 129, 31),
    DatasetStep("v5_round", "scenarios/household.yaml", 300, 41,
                families=("ellipsoid=4", "capsule=4", "sphere=2", "cylinder=2", "box=2",
                          "procedural=2")),
    DatasetStep("v6_parts", "scenarios/parts.yaml", 150, 61),
)

HELD_OUT_SETS = (
    *(DatasetStep(f"family_{f}", "scenarios/household.yaml", 50, 51, families=(f,))
      for f in ("box", "capsule", "cylinder", "ellipsoid", "procedural", "sphere")),
    DatasetStep("family_mesh", "scenarios/mesh_parts.yaml", 50, 51, families=("mesh",)),
    DatasetStep("dr_mesh_parts", "scenarios/mesh_parts.yaml", 30, 12, workers=1),
)

# The model card's training command, less --data, --mode, --out and --seed.
TRAIN_ARGS = ("--epochs", "30", "--lr-decay", "0.9", "--batch-size", "16", "--width", "0.5")


def steps_of(part: str) -> tuple[DatasetStep, ...]:
    """The dataset steps of a part of the recipe, in order."""
    if part not in PARTS:
        raise UserError(f"expected --part in {list(PARTS)}, got {part!r}", key="--part")
    return ((TRAINING_SETS if part in ("train", "all") else ())
            + (HELD_OUT_SETS if part in ("held-out", "all") else ()))


def train_argv(data: Path, out: str, *, seed: int, workers: int,
               mode: str = DEFAULT_MODE) -> list[str]:
    """The training command's arguments on the recipe's training sets."""
    return ["--data", *(str(data / s.name) for s in TRAINING_SETS), "--mode", mode,
            *TRAIN_ARGS, "--out", out, "--seed", str(seed), "--workers", str(workers)]


def member_path(data: Path, seed: int, mode: str = DEFAULT_MODE) -> Path:
    """Where an ensemble's member of this seed and input mode is trained."""
    return data / "members" / mode / f"seed{seed}.pt"


def commands(data: Path, *, part: str, workers: int, train: str | None,
             seeds: tuple[int, ...] = (0,), mode: str = DEFAULT_MODE
             ) -> list[tuple[str, list[str]]]:
    """(module, argv) of every command the recipe runs, in order."""
    runs = [("station.datagen.dataset", step.argv(data, workers)) for step in steps_of(part)]
    if train is None:
        return runs
    if len(seeds) == 1:
        return runs + [("perception.train", train_argv(data, train, seed=seeds[0],
                                                       workers=workers, mode=mode))]
    members = [str(member_path(data, seed, mode)) for seed in seeds]
    # --resume: a rerun keeps the members already trained (and continues a cut one).
    runs += [("perception.train", [*train_argv(data, member, seed=seed, workers=workers,
                                               mode=mode), "--resume"])
             for seed, member in zip(seeds, members, strict=True)]
    return runs + [("perception.ensemble", [*members, "--out", train])]


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m station.datagen.recipe",
                                     description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--data", default="data", help="folder the sets are made in")
    parser.add_argument("--part", default="all", choices=PARTS,
                        help="the training sets, the held-out sets, or both")
    parser.add_argument("--train", default=None, metavar="OUT.pt",
                        help="then train on the training sets and write these weights")
    parser.add_argument("--seed", type=int, nargs="+", default=[0],
                        help="the training seed; several: an ensemble of one network each")
    parser.add_argument("--mode", default=DEFAULT_MODE, choices=sorted(MODES),
                        help="the network's input (the paper's: rgb, rgbd, rgbpoints)")
    parser.add_argument("--workers", type=int, default=2, help="processes per command")
    parser.add_argument("--dry-run", action="store_true", help="print the commands only")
    return parser.parse_args(argv)


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    if args.workers < 1:
        raise UserError(f"expected --workers of at least 1, got {args.workers}",
                        key="--workers")
    if args.train is not None and args.part == "held-out":
        raise UserError("expected --part train or all with --train (it trains on the "
                        "training sets)", key="--train")
    if len(set(args.seed)) != len(args.seed):
        raise UserError(f"expected distinct seeds, got {args.seed}", key="--seed")
    runs = commands(Path(args.data), part=args.part, workers=args.workers, train=args.train,
                    seeds=tuple(args.seed), mode=args.mode)
    missing = sorted({s.scenario for s in steps_of(args.part) if not Path(s.scenario).is_file()})
    if missing and not args.dry_run:
        raise UserError(f"expected to run from the repository root (the recipe's scenarios are "
                        f"relative to it), but {missing[0]} is not here", path=missing[0])
    for k, (module, run_argv) in enumerate(runs, start=1):
        line = f"python -m {module} {shlex.join(run_argv)}"
        print(f"[{k}/{len(runs)}] {line}", file=sys.stderr if not args.dry_run else sys.stdout,
              flush=True)
        if args.dry_run:
            continue
        start = time.monotonic()
        status = _entry(module)(run_argv)
        if status:
            print(f"error: step {k} of {len(runs)} failed (exit status {status}); rerun the "
                  f"recipe to resume", file=sys.stderr)
            return int(status)
        print(f"[{k}/{len(runs)}] done in {time.monotonic() - start:.0f} s", file=sys.stderr)
    return 0


def _entry(module: str):
    """The ``main`` of one of the recipe's modules."""
    if module == "perception.train":
        from perception.train import main as train_main
        return train_main
    if module == "perception.ensemble":
        from perception.ensemble import main as ensemble_main
        return ensemble_main
    from station.datagen.dataset import main as dataset_main
    return dataset_main


if __name__ == "__main__":
    sys.exit(main())
