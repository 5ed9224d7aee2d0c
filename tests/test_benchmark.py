"""The benchmark: Wilson intervals, aggregation, and determinism whatever the workers."""

import json

import pytest

from station.benchmark import aggregate, main, wilson_interval
from tests.conftest import CYLINDERS

WALL_KEYS = {"wall_time_s", "realtime_factor", "median_planning_time_s",
             "median_detection_time_s"}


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
