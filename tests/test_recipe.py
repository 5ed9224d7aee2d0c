"""The recipe is the model card's commands, runs them in order and stops at a failure."""

import re
import shlex
from pathlib import Path

import pytest

from station.datagen import recipe
from tests.conftest import REPO

CARD = REPO / "perception" / "weights" / "README.md"


def _card_commands(module: str) -> list[list[str]]:
    """The model card's ``python -m MODULE ...`` lines (continuations joined), as argv."""
    text = CARD.read_text().replace("\\\n", " ")
    lines = re.findall(rf"^\s*python -m {re.escape(module)} (.*)$", text, flags=re.M)
    return [shlex.split(line) for line in lines]


def test_the_recipe_makes_the_sets_the_model_card_lists():
    runs = recipe.commands(Path("data"), part="all", workers=2, train=None)
    made = {tuple(argv) for _, argv in runs}
    listed = [argv for argv in _card_commands("station.datagen.dataset") if "$f" not in argv]
    assert len(listed) >= 10
    for argv in listed:
        assert tuple(argv) in made, shlex.join(argv)
    # The card's loop over the six household families, one set each.
    text = CARD.read_text()
    loop = re.search(r"for f in ([a-z ]+); do", text).group(1).split()
    names = [step.name for step in recipe.HELD_OUT_SETS]
    assert [f"family_{f}" for f in loop] == [n for n in names if n != "family_mesh"
                                             and n.startswith("family_")]
    assert len(made) == len(runs) == len(recipe.TRAINING_SETS) + len(recipe.HELD_OUT_SETS)


def test_the_recipe_trains_as_the_model_card_does():
    (card,) = [argv for argv in _card_commands("perception.train")
               if "data/members/rgbpoints_curvature/seed0.pt" in argv]
    runs = recipe.commands(Path("data"), part="train", workers=2,
                           train="perception/weights/rgbpoints_curvature.pt", seeds=(0, 1, 2),
                           mode="rgbpoints_curvature")
    ours = next(argv for module, argv in runs if module == "perception.train")

    def options(argv):
        data_end = next(i for i, a in enumerate(argv[1:], 1) if a.startswith("--"))
        flags = [a for a in argv[data_end:] if a == "--resume"]
        rest = [a for a in argv[data_end:] if a != "--resume"]
        pairs = dict(zip(rest[::2], rest[1::2], strict=True))
        return argv[1:data_end], pairs, flags

    assert options(ours) == options(card)
    (ensemble,) = _card_commands("perception.ensemble")
    assert runs[-1] == ("perception.ensemble", ensemble)


def test_runs_each_step_in_order_and_stops_at_a_failure(monkeypatch, tmp_path, capsys):
    monkeypatch.chdir(REPO)
    calls = []

    def fake_dataset(argv):
        calls.append(("dataset", argv[argv.index("--out") + 1]))
        return 1 if argv[argv.index("--out") + 1].endswith("v2_mixed") else 0

    def fake_train(argv):
        calls.append(("train", argv[argv.index("--out") + 1]))
        return 0

    monkeypatch.setattr(recipe, "_entry", lambda module: fake_train
                        if module == "perception.train" else fake_dataset)
    assert recipe.main(["--data", str(tmp_path), "--part", "train", "--train", "w.pt"]) == 1
    assert [name for _, name in calls] == [str(tmp_path / s.name)
                                           for s in recipe.TRAINING_SETS[:5]]
    assert "step 5 of 9 failed" in capsys.readouterr().err
    calls.clear()
    monkeypatch.setattr(recipe, "_entry", lambda module: fake_train
                        if module == "perception.train" else (lambda argv: 0))
    assert recipe.main(["--data", str(tmp_path), "--part", "train", "--train", "w.pt"]) == 0
    assert calls == [("train", "w.pt")]


def test_dry_run_prints_and_runs_nothing(monkeypatch, capsys):
    monkeypatch.setattr(recipe, "_entry", lambda module: pytest.fail("ran a step"))
    assert recipe.main(["--dry-run", "--part", "held-out"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == len(recipe.HELD_OUT_SETS)
    assert out[0].startswith("[1/8] python -m station.datagen.dataset --scenario")


def test_run_outside_the_repository_is_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(recipe, "_entry", lambda module: pytest.fail("ran a step"))
    assert recipe.main(["--part", "train"]) == 2
    err = capsys.readouterr().err
    assert "repository root" in err and err.count("\n") == 1


@pytest.mark.parametrize("args, says", [
    (["--workers", "0"], "--workers"),
    (["--part", "held-out", "--train", "w.pt"], "--train"),
    (["--train", "w.pt", "--seed", "1", "1"], "--seed"),
])
def test_bad_arguments_are_one_line(args, says, capsys):
    assert recipe.main([*args, "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and says in err and err.count("\n") == 1


def test_several_seeds_train_members_then_write_their_ensemble(monkeypatch, tmp_path):
    monkeypatch.chdir(REPO)
    calls = []
    monkeypatch.setattr(recipe, "_entry", lambda module: lambda argv: calls.append(
        (module, argv)) or 0)
    assert recipe.main(["--data", str(tmp_path), "--part", "train", "--train", "e.pt",
                        "--seed", "0", "2"]) == 0
    trained = [argv for module, argv in calls if module == "perception.train"]
    members = [str(tmp_path / "members" / "rgbpoints" / f"seed{s}.pt") for s in (0, 2)]
    assert [a[a.index("--out") + 1] for a in trained] == members
    assert all(a[a.index("--mode") + 1] == "rgbpoints" for a in trained)
    assert [a[a.index("--seed") + 1] for a in trained] == ["0", "2"]
    assert all("--resume" in a for a in trained)  # a rerun keeps the members made
    assert calls[-1] == ("perception.ensemble", [*members, "--out", "e.pt"])
    assert [m for m, _ in calls].count("station.datagen.dataset") == len(recipe.TRAINING_SETS)


def test_one_seed_trains_the_weights_themselves():
    runs = recipe.commands(Path("data"), part="train", workers=2, train="w.pt", seeds=(3,))
    module, argv = runs[-1]
    assert module == "perception.train" and argv[argv.index("--out") + 1] == "w.pt"
    assert "--resume" not in argv


def test_the_mode_picks_the_input_and_the_members_folder(monkeypatch, tmp_path):
    """``--mode rgbpoints_curvature`` trains the curvature members, in their own folder, so
    a rerun in the other mode never resumes the wrong network."""
    monkeypatch.chdir(REPO)
    calls = []
    monkeypatch.setattr(recipe, "_entry", lambda module: lambda argv: calls.append(
        (module, argv)) or 0)
    assert recipe.main(["--data", str(tmp_path), "--part", "train", "--train", "e.pt",
                        "--seed", "0", "1", "--mode", "rgbpoints_curvature"]) == 0
    trained = [argv for module, argv in calls if module == "perception.train"]
    assert [a[a.index("--mode") + 1] for a in trained] == ["rgbpoints_curvature"] * 2
    assert [a[a.index("--out") + 1] for a in trained] == [
        str(tmp_path / "members" / "rgbpoints_curvature" / f"seed{s}.pt") for s in (0, 1)]
