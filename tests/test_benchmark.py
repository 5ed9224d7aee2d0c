"""The benchmark: Wilson intervals, aggregation, and determinism whatever the workers."""

import json

import cv2
import pytest

from station import benchmark, pool_benchmark
from station.benchmark import aggregate, main, wilson_interval
from tests.conftest import CYLINDERS

WALL_KEYS = {"wall_time_s", "realtime_factor", "median_planning_time_s",
             "median_detection_time_s", "worker", "worker_memory", "wall_per_pick_s"}


def test_wilson_interval_matches_the_formula():
    low, high = wilson_interval(9, 10)
    assert low == pytest.approx(0.5958, abs=1e-3) and high == pytest.approx(0.9821, abs=1e-3)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def _summary(outcomes, picked, objects=3, sim=12.0):
    attempts = [{"outcome": o, "start_s": 2.0 + i, "end_s": 2.9 + i}
                for i, o in enumerate(outcomes)]
    return {"attempts": attempts, "objects": [{}] * objects, "picked": picked,
            "sim_time_s": sim, "settle_time_s": 2.0, "planning_time_s": {"count": 0},
            "detection_time_s": {"count": 0}, "realtime_factor": 1.0, "stopped": "tote_empty"}


def test_aggregate_counts_attempts_and_clearance():
    dropped = _summary(["success", "dropped"], 1)
    dropped["attempts"][1]["seal_lost_in"] = "carry"
    result = aggregate([_summary(["success", "no_seal", "success", "no_candidate"], 2),
                        _summary(["success"], 1), dropped])
    assert result["attempts"] == 6  # Empty captures are not attempts.
    assert result["attempt_success_rate"] == 4 / 6
    assert result["clearance_rate"] == 4 / 9
    assert result["outcomes"] == {"success": 4, "no_seal": 1, "no_candidate": 1, "dropped": 1}
    assert result["seal_lost_in"] == {"carry": 1}
    assert result["picks_per_hour_sim"] == pytest.approx(3600 * 4 / 30.0)


def test_aggregate_counts_the_objects_left_that_the_oracle_would_still_offer():
    left = _summary(["success"], 1)
    left["objects"] = [{"location": "drop_bin", "offered_at_end": False, "family": "box"},
                       {"location": "tote", "offered_at_end": True, "family": "procedural",
                        "kind": "puck"},
                       {"location": "drop_bin", "offered_at_end": True, "family": "sphere"},
                       {"location": "tote", "offered_at_end": True, "family": "cylinder"},
                       {"location": "tote", "offered_at_end": False, "family": "box"}]
    old = _summary(["success"], 1)  # From before it was recorded: not counted.
    old["objects"] = [{"location": "tote"}]
    assert aggregate([left, old])["left_offered"] == 2
    assert aggregate([left, old])["left_offered_by_kind"] == {"cylinder": 1,
                                                              "procedural/puck": 1}
    assert aggregate([old])["left_offered"] is None
    assert aggregate([old])["left_offered_by_kind"] is None
    report = benchmark.markdown(aggregate([left, old]), title="t")
    assert "| objects left that the oracle would still offer | 2 |" in report
    assert "| those, by family | cylinder: 1, procedural/puck: 1 |" in report


def test_aggregate_breaks_the_cycle_into_phases_and_counts_fallbacks_and_lost_deliveries():
    first = _summary(["success", "success", "no_seal"], 2)
    first["attempts"][0].update(phases_s={"approach": 1.0, "descend": 0.4, "carry": 1.2},
                                plan_wall_s=0.05, detect_wall_s=0.02,
                                captured_during_carry=False)
    first["attempts"][1].update(phases_s={"approach": 0.8, "descend": 0.2, "carry": 1.0,
                                          "release": 0.1},
                                plan_wall_s=0.03, detect_wall_s=0.04,
                                captured_during_carry=True, lift_into_carry=True)
    first["attempts"][2].update(phases_s={"approach": 9.0, "return": 9.0}, plan_wall_s=9.0)
    first.update(planner_fallbacks=2, left_drop_bin=["cylinder_01"])
    second = _summary(["success", "success"], 2)
    second["planner_fallbacks"] = 1
    result = aggregate([first, second])
    # Successful attempts only, phases in cycle order, a missing phase counting 0.
    assert list(result["cycle_phases_s"]) == ["approach", "descend", "carry", "release"]
    assert result["cycle_phases_s"]["approach"] == pytest.approx(0.9)
    assert result["cycle_phases_s"]["release"] == pytest.approx(0.05)
    assert result["wall_per_pick_s"] == {"detect_median": 0.03, "plan_median": 0.04,
                                         "captured_during_carry": 0.5}
    assert result["planner_fallbacks"] == 3
    assert result["lift_into_carry_rate"] == pytest.approx(1 / 4)
    assert result["left_drop_bin"] == 1
    assert result["deliveries_kept_rate"] == pytest.approx(3 / 4)
    text = benchmark.markdown(result, title="t")
    assert "approach 0.900, descend 0.300, carry 1.100, release 0.050" in text
    assert "| planner fallbacks (moves not by the configured planner) | 3 |" in text
    assert "| deliveries kept in the drop bin | 0.750 |" in text
    assert "| successful picks whose lift flowed into the carry | 0.250 |" in text


def _strip(report: dict) -> dict:
    report = {k: v for k, v in report.items() if k not in WALL_KEYS}
    report["per_episode"] = [{k: v for k, v in e.items() if k not in WALL_KEYS}
                             for e in report["per_episode"]]
    return report


def test_same_json_whatever_the_number_of_workers(short_scenario, tmp_path):
    common = [str(short_scenario), "--episodes", "2", "--seed", "3", "--source", "oracle"]
    assert main(common + ["--workers", "1", "--out", str(tmp_path / "a")]) == 0
    assert main(common + ["--workers", "2", "--out", str(tmp_path / "b")]) == 0
    a = json.loads((tmp_path / "a" / "benchmark.json").read_text())
    b = json.loads((tmp_path / "b" / "benchmark.json").read_text())
    assert a["seeds"] == [3, 4] and a["episodes"] == 2
    assert _strip(a) == _strip(b)
    assert (tmp_path / "a" / "benchmark.md").read_text().startswith("## ")


def test_ray_runs_the_same_episodes_as_the_process_pool(short_scenario, tmp_path):
    ray_module = pytest.importorskip("ray", reason="the ray extra is not installed")
    common = [str(short_scenario), "--episodes", "1", "--seed", "3", "--source", "oracle"]
    assert main(common + ["--workers", "1", "--out", str(tmp_path / "pool")]) == 0
    try:
        assert main(common + ["--ray", "local", "--out", str(tmp_path / "ray")]) == 0
    finally:
        ray_module.shutdown()
    pool = json.loads((tmp_path / "pool" / "benchmark.json").read_text())
    ray = json.loads((tmp_path / "ray" / "benchmark.json").read_text())
    assert _strip(pool) == _strip(ray)


def test_bad_arguments_exit_2(tmp_path):
    assert main([str(tmp_path / "missing.yaml")]) == 2
    assert main([str(CYLINDERS), "--episodes", "0"]) == 2
    weightless = tmp_path / "weightless.yaml"
    weightless.write_text(CYLINDERS.read_text().replace("  source: unet", "  source: oracle\n"
                                                        "  weights: missing.pt"))
    assert main([str(weightless), "--source", "unet"]) == 2  # Checked before any episode.


def _fake_episode(scenario_path: str, seed: int, source: str | None) -> dict:
    """An episode whose outcomes depend on the source: the oracle never fails."""
    outcomes = ["success"] if source == "oracle" else ["no_seal", "success"]
    if source == "heuristic":
        outcomes = ["dropped", "unreachable", "success"]
    summary = _summary(outcomes, 1)
    summary.update(scenario=scenario_path, seed=seed, wall_time_s=0.1, detector_source=source,
                   detector_precision="bfloat16" if source == "unet" and seed else
                   "float32" if source == "unet" else None)
    return summary


def test_several_sources_in_one_call_and_a_plot(monkeypatch, tmp_path):
    monkeypatch.setattr(benchmark, "run_episode", _fake_episode)
    out = tmp_path / "out"
    assert main([str(CYLINDERS), "--episodes", "2", "--workers", "1", "--out", str(out),
                 "--source", "unet", "oracle", "heuristic"]) == 0
    report = json.loads((out / "benchmark.json").read_text())
    assert report["sources"] == ["unet", "oracle", "heuristic"]
    by_source = report["by_source"]
    assert by_source["oracle"]["attempt_success_rate"] == 1.0
    assert by_source["unet"]["outcomes"] == {"no_seal": 2, "success": 2}
    assert by_source["heuristic"]["attempts"] == 6 and by_source["heuristic"]["seeds"] == [0, 1]
    # Which inference precision each U-net episode ran (the heuristic has no network).
    assert by_source["unet"]["detector_precision"] == {"float32": 1, "bfloat16": 1}
    assert by_source["heuristic"]["detector_precision"] == {}
    assert "| detector inference precision (episodes) | bfloat16: 1, float32: 1 |" \
        in (out / "benchmark.md").read_text()
    assert (out / "benchmark.md").read_text().count("## ") == 3
    image = cv2.imread(str(out / "benchmark.png"))
    assert image is not None and image.shape[1] > 600
    assert (image < 200).any(axis=2).mean() > 0.02  # Bars, not an empty canvas.


def test_plot_draws_intervals_and_stacks(tmp_path):
    results = {"a": aggregate([_summary(["success", "no_seal"], 1)]),
               "b": aggregate([_summary(["success"] * 9 + ["dropped"], 3)])}
    assert benchmark.plot_benchmark(results, tmp_path / "p.png", title="t") > 5000
    assert cv2.imread(str(tmp_path / "p.png")) is not None


def test_sizes_and_out_are_checked_before_any_episode(monkeypatch, tmp_path, capsys):
    def no_episode(*args):
        raise AssertionError("an episode ran")

    monkeypatch.setattr(benchmark, "run_episode", no_episode)
    assert main([str(CYLINDERS), "--episodes", "100000000", "--source", "oracle"]) == 2
    assert "at most" in capsys.readouterr().err
    taken = tmp_path / "taken"
    taken.write_text("a file")
    assert main([str(CYLINDERS), "--episodes", "2", "--source", "oracle", "--out",
                 str(taken)]) == 2
    assert "--out" in capsys.readouterr().err
    stale = tmp_path / "old"
    stale.mkdir()
    (stale / "benchmark.png").write_bytes(b"an old plot")
    monkeypatch.setattr(benchmark, "run_episode", _fake_episode)
    assert main([str(CYLINDERS), "--episodes", "1", "--source", "oracle", "--workers", "1",
                 "--out", str(stale)]) == 0
    assert (stale / "benchmark.png").read_bytes() != b"an old plot"


def test_keep_episodes_writes_each_episode_and_clears_an_earlier_run(monkeypatch, tmp_path):
    monkeypatch.setattr(benchmark, "run_episode", _fake_episode)
    out = tmp_path / "out"
    old = out / "episodes" / "heuristic" / "seed_7.json"
    old.parent.mkdir(parents=True)
    old.write_text("{}")
    assert main([str(CYLINDERS), "--episodes", "2", "--seed", "3", "--workers", "1",
                 "--source", "unet", "oracle", "--out", str(out), "--keep-episodes"]) == 0
    kept = sorted(p.relative_to(out / "episodes").as_posix()
                  for p in (out / "episodes").glob("*/*.json"))
    assert kept == ["oracle/seed_3.json", "oracle/seed_4.json", "unet/seed_3.json",
                    "unet/seed_4.json"]
    episode = json.loads((out / "episodes" / "unet" / "seed_4.json").read_text())
    assert episode["seed"] == 4 and episode["detector_source"] == "unet"
    assert [a["outcome"] for a in episode["attempts"]] == ["no_seal", "success"]
    assert main([str(CYLINDERS), "--episodes", "1", "--workers", "1", "--source", "oracle",
                 "--out", str(out)]) == 0
    assert not list((out / "episodes").glob("*/*.json"))  # Not kept: none left stale.


def test_pooled_runs_report_as_one_run_of_all_their_seeds(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(benchmark, "run_episode", _fake_episode)
    whole, first, second = tmp_path / "whole", tmp_path / "first", tmp_path / "second"
    common = [str(CYLINDERS), "--workers", "1", "--source", "unet", "heuristic",
              "--keep-episodes"]
    assert main([*common, "--episodes", "4", "--seed", "0", "--out", str(whole)]) == 0
    assert main([*common, "--episodes", "2", "--seed", "0", "--out", str(first)]) == 0
    assert main([*common, "--episodes", "2", "--seed", "2", "--out", str(second)]) == 0
    pooled = tmp_path / "pooled"
    assert pool_benchmark.main([str(second), str(first), "--out", str(pooled)]) == 0
    expected = json.loads((whole / "benchmark.json").read_text())
    pooled_report = json.loads((pooled / "benchmark.json").read_text())
    assert pooled_report == {**expected, "sources": ["heuristic", "unet"]}  # Sorted by name.
    assert expected["by_source"]["heuristic"]["seeds"] == [0, 1, 2, 3]
    assert (pooled / "benchmark.png").stat().st_size > 5000
    capsys.readouterr()
    # A seed kept twice, a run without kept episodes and an --out that is a run: refused.
    assert pool_benchmark.main([str(first), str(first), "--out", str(pooled)]) == 2
    assert "kept twice" in capsys.readouterr().err
    assert pool_benchmark.main([str(tmp_path / "none"), "--out", str(pooled)]) == 2
    assert "--keep-episodes" in capsys.readouterr().err
    before = (first / "benchmark.json").read_bytes()
    assert pool_benchmark.main([str(first), str(second), "--out", str(first)]) == 2
    assert (first / "benchmark.json").read_bytes() == before


def test_pooling_refuses_episodes_of_two_scenarios(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(benchmark, "run_episode", _fake_episode)
    runs = [tmp_path / "a", tmp_path / "b"]
    for seed, run in enumerate(runs):
        assert main([str(CYLINDERS), "--episodes", "1", "--seed", str(seed), "--workers", "1",
                     "--source", "oracle", "--keep-episodes", "--out", str(run)]) == 0
    episode = runs[1] / "episodes" / "oracle" / "seed_1.json"
    episode.write_text(episode.read_text().replace('"scenario": ', '"scenario": "other", "x": '))
    assert pool_benchmark.main([*map(str, runs), "--out", str(tmp_path / "p")]) == 2
    assert "one scenario" in capsys.readouterr().err


def test_pooling_a_summary_without_its_attempts_or_into_a_file_is_one_line(
        monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(benchmark, "run_episode", _fake_episode)
    run = tmp_path / "run"
    assert main([str(CYLINDERS), "--episodes", "1", "--workers", "1", "--source", "oracle",
                 "--keep-episodes", "--out", str(run)]) == 0
    taken = tmp_path / "taken"
    taken.write_text("a file")
    assert pool_benchmark.main([str(run), "--out", str(taken)]) == 2
    assert "--out" in capsys.readouterr().err and taken.read_text() == "a file"
    episode = run / "episodes" / "oracle" / "seed_0.json"
    summary = json.loads(episode.read_text())
    del summary["attempts"]
    episode.write_text(json.dumps(summary))
    out = tmp_path / "pooled"
    assert pool_benchmark.main([str(run), "--out", str(out)]) == 2
    assert "lacks 'attempts'" in capsys.readouterr().err
    assert not (out / "benchmark.json").exists()  # Nothing half-written.
