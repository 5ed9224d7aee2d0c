"""The paired comparison of two benchmarks: pairing, pooled figures, bootstrap, errors."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from station import benchmark, compare
from tests.conftest import CYLINDERS
from tests.test_benchmark import _fake_episode


def _run(path, rows, *, source="unet", scenario="scenarios/household.yaml"):
    """A benchmark.json of the given (seed, successes, failures, objects, delivered)."""
    per_episode = [{"seed": seed, "picked": delivered, "objects": objects,
                    "outcomes": {"success": ok, "no_seal": bad, "no_candidate": 3}}
                   for seed, ok, bad, objects, delivered in rows]
    path.mkdir(parents=True, exist_ok=True)
    (path / "benchmark.json").write_text(json.dumps(
        {"scenario": scenario, "source": source, "per_episode": per_episode}))
    return str(path)


def test_pooled_figures_and_the_lead_of_the_paired_seeds(tmp_path):
    base = _run(tmp_path / "a", [(0, 8, 2, 10, 8), (1, 9, 1, 10, 9), (2, 5, 5, 10, 5)],
                source="heuristic")
    cand = _run(tmp_path / "b", [(1, 10, 0, 10, 10), (2, 6, 2, 10, 6), (7, 1, 0, 1, 1)])
    result = compare.compare(compare.load_side([base], role="baseline"),
                             compare.load_side([cand], role="candidate"), resamples=2000)
    assert result["seeds"] == [1, 2]  # Seed 0 and seed 7 were run by one side only.
    assert result["unpaired_seeds"] == {"baseline": [0], "candidate": [7]}
    # Empty captures are not attempts: 14 of 20 against 16 of 18.
    assert result["baseline"]["attempt_success_rate"] == pytest.approx(14 / 20)
    assert result["candidate"]["attempt_success_rate"] == pytest.approx(16 / 18)
    assert result["lead"] == pytest.approx(16 / 18 - 14 / 20)
    assert result["clearance_lead"] == pytest.approx(16 / 20 - 14 / 20)
    low, high = result["lead_ci95"]
    assert low <= result["lead"] <= high
    # Whole seeds are resampled: each resample's lead is one of the three seed mixes.
    mixes = {round(16 / 18 - 14 / 20, 9), round(1 - 9 / 10, 9), round(6 / 8 - 5 / 10, 9)}
    assert {round(x, 9) for x in result["lead_samples"]} <= mixes
    assert result["seeds_candidate_better"] == 2 and result["seeds_baseline_better"] == 0


def test_identical_sides_lead_by_nothing_and_the_bootstrap_is_seeded(tmp_path):
    rows = [(s, 5 + s % 3, 2, 8, 5 + s % 3) for s in range(10)]
    a, b = _run(tmp_path / "a", rows), _run(tmp_path / "b", rows)
    result = compare.compare(compare.load_side([a], role="baseline"),
                             compare.load_side([b], role="candidate"), margin=0.0)
    assert result["lead"] == 0 and result["lead_ci95"] == [0.0, 0.0]
    assert result["seeds_level"] == 10 and result["margin_verdict"] == "met at 95%"
    uneven = [(s, 9 if s % 2 else 2, 1 if s % 2 else 8, 10, 5) for s in range(10)]
    c = _run(tmp_path / "c", uneven)
    first, again = (compare.compare(compare.load_side([a], role="baseline"),
                                    compare.load_side([c], role="candidate"), seed=3)
                    for _ in range(2))
    assert first["lead_ci95"] == again["lead_ci95"]
    assert first["lead_ci95"][1] - first["lead_ci95"][0] > 0.1  # Seeds that differ: wide.


def test_margin_verdicts(tmp_path):
    base = _run(tmp_path / "a", [(s, 8, 2, 10, 8) for s in range(20)])
    clear = _run(tmp_path / "b", [(s, 10, 0, 10, 10) for s in range(20)])
    noisy = _run(tmp_path / "c", [(s, 10 if s % 2 else 7, 0 if s % 2 else 3, 10, 8)
                                  for s in range(20)])

    def verdict(candidate, margin):
        return compare.compare(compare.load_side([base], role="baseline"),
                               compare.load_side([candidate], role="candidate"),
                               margin=margin)["margin_verdict"]

    assert verdict(clear, 0.05) == "met at 95%"  # 20 points on every seed.
    assert verdict(noisy, 0.04) == "met by the point estimate only"  # +5.0, seeds vary.
    assert verdict(noisy, 0.06) == "not met"


def test_pooled_runs_and_a_seed_twice(tmp_path):
    first = _run(tmp_path / "a0", [(0, 8, 2, 10, 8), (1, 7, 3, 10, 7)])
    second = _run(tmp_path / "a1", [(2, 6, 4, 10, 6)])
    side = compare.load_side([first, second], role="baseline")
    assert sorted(side.episodes) == [0, 1, 2]
    with pytest.raises(compare.CompareError, match="seed 0 is in two"):
        compare.load_side([first, first], role="baseline")


def test_the_cli_on_real_benchmark_outputs_of_several_sources(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(benchmark, "run_episode", _fake_episode)
    run = tmp_path / "run"
    assert benchmark.main([str(CYLINDERS), "--episodes", "3", "--workers", "1",
                           "--source", "unet", "heuristic", "--out", str(run)]) == 0
    out = tmp_path / "cmp"
    capsys.readouterr()
    assert compare.main(["--baseline", f"{run}:heuristic", "--candidate", f"{run}:unet",
                         "--margin", "0.05", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    # _fake_episode: the heuristic succeeds 1 of 3, the U-net 1 of 2, on every seed.
    assert "unet against heuristic, 3 paired seeds" in text
    assert "0.333 (3 of 9)" in text and "0.500 (3 of 6)" in text and "+16.7" in text
    record = json.loads((out / "compare.json").read_text())
    assert record["lead"] == pytest.approx(1 / 6) and "lead_samples" not in record
    assert record["margin_verdict"] == "met at 95%"
    assert (out / "compare.md").read_text() == text.rstrip("\n") + "\n"
    image = cv2.imread(str(out / "compare.png"))
    assert image is not None and (image < 200).any(axis=2).mean() > 0.02


def test_a_reader_that_closes_stdout_early_loses_no_file_and_sees_no_traceback(tmp_path):
    # `python -m station.compare ... --out DIR | head -1`: the files come before the print.
    a = _run(tmp_path / "a", [(0, 8, 2, 10, 8), (1, 9, 1, 10, 9)])
    b = _run(tmp_path / "b", [(0, 9, 1, 10, 9), (1, 9, 1, 10, 9)])
    out = tmp_path / "cmp"
    child = subprocess.Popen([sys.executable, "-m", "station.compare", "--baseline", a,
                              "--candidate", b, "--resamples", "100", "--out", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    child.stdout.close()  # No reader: the child's first print fails with EPIPE.
    err = child.stderr.read().decode()
    assert child.wait(timeout=120) == 141, err
    assert "Traceback" not in err
    assert json.loads((out / "compare.json").read_text())["seeds"] == [0, 1]
    assert (out / "compare.md").read_text().startswith("## ")


@pytest.mark.parametrize("args, says", [
    (["--baseline", "{missing}", "--candidate", "{b}"], "no such file"),
    (["--baseline", "{both}", "--candidate", "{b}"], "PATH:SOURCE"),
    (["--baseline", "{both}:oracle", "--candidate", "{b}"], "expected a source in"),
    (["--baseline", "{b}:heuristic", "--candidate", "{b}"], "but this run is of 'unet'"),
    (["--baseline", "{other}", "--candidate", "{b}"], "seeds that both sides ran"),
    (["--baseline", "{bad}", "--candidate", "{b}"], "expected a benchmark JSON"),
    (["--baseline", "{nonint}", "--candidate", "{b}"], "per_episode"),
    (["--baseline", "{b}", "--candidate", "{b}", "--margin", "5"], "--margin"),
    (["--baseline", "{b}", "--candidate", "{b}", "--resamples", "3"], "--resamples"),
    (["--baseline", "{b}", "--candidate", "{b}", "--out", "{afile}"], "--out"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, says):
    b = _run(tmp_path / "b", [(0, 1, 1, 2, 1)])
    other = _run(tmp_path / "other", [(5, 1, 1, 2, 1)])
    both = tmp_path / "both"
    both.mkdir()
    (both / "benchmark.json").write_text(json.dumps(
        {"by_source": {"unet": {}, "heuristic": {}}}))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    nonint = tmp_path / "nonint"
    nonint.mkdir()
    (nonint / "benchmark.json").write_text(json.dumps({"source": "unet", "per_episode": [
        {"seed": 0, "picked": "many", "objects": 2, "outcomes": {"success": 1}}]}))
    afile = tmp_path / "afile"
    afile.write_text("keep")
    paths = {"missing": str(tmp_path / "none"), "b": b, "both": str(both), "other": other,
             "bad": str(bad), "afile": str(afile), "nonint": str(nonint)}
    assert compare.main([a.format(**paths) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and says in err
    assert afile.read_text() == "keep"


def test_rates_of_no_attempt_are_zero():
    assert compare._rates(np.zeros((2, 3)), np.zeros((2, 3))).tolist() == [0.0, 0.0]
