"""The CLI end to end, with a short task phase."""

import json
import subprocess
import sys

import pytest

from station.run import main
from tests.conftest import CYLINDERS, REPO

SUMMARY_KEYS = {"scenario", "seed", "sim_time_s", "wall_time_s", "realtime_factor", "objects",
                "files", "settle_time_s"}


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert main([str(CYLINDERS), "--out", str(out), "--duration", "0.2"]) == 0
    return out


def test_run_writes_replay_summary_and_images(short_run):
    replay = short_run / "replay.html"
    assert replay.is_file()
    assert replay.stat().st_size < 30e6
    html = replay.read_text()
    assert "meshcat" in html.lower() and "<html" in html.lower()
    summary = json.loads((short_run / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["sim_time_s"] == pytest.approx(2.2)
    assert len(summary["objects"]) == 10
    for name in ("camera_rgb.png", "camera_depth.png", "camera_depth_preview.png"):
        assert (short_run / name).stat().st_size > 1000


def test_same_seed_same_summary(short_run, tmp_path):
    assert main([str(CYLINDERS), "--out", str(tmp_path), "--duration", "0.2",
                 "--no-replay"]) == 0
    first = json.loads((short_run / "summary.json").read_text())
    second = json.loads((tmp_path / "summary.json").read_text())
    assert not (tmp_path / "replay.html").exists()
    assert first["objects"] == second["objects"]


def test_bad_scenario_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("clutter:\n  count: -3\n")
    result = subprocess.run([sys.executable, "-m", "station.run", str(bad), "--out",
                             str(tmp_path / "out")], cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "clutter.count" in lines[0] and "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()


def test_missing_scenario_exits_2(tmp_path):
    assert main([str(tmp_path / "missing.yaml")]) == 2


def test_source_override_is_validated_like_the_files_value(write_scenario, tmp_path, capsys):
    oracle = write_scenario("detector:\n  source: oracle\n  weights: missing.pt\n")
    assert main([str(oracle), "--source", "unet", "--out", str(tmp_path / "out")]) == 2
    assert "detector.weights" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
