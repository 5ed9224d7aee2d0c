"""Reliability of the CLIs (issue 15): clean interruption, bounded workers, recycled
workers, the settled frame, and a weights error without torch's advice."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from perception.errors import PerceptionError
from perception.unet import load_weights
from station import benchmark
from station import run as run_module
from tests.conftest import CYLINDERS, REPO

TINY = ("clutter:\n  count: 1\n  settle_time: 0.2\ndetector:\n  source: oracle\n"
        "camera:\n  config:\n    width: 64\n    height: 48\n")


def _read_until(process: subprocess.Popen, marker: bytes, *, timeout: float) -> bytes:
    """Reads the process's stderr until ``marker`` shows (or it ends, or time is up)."""
    seen = b""
    deadline = time.monotonic() + timeout
    os.set_blocking(process.stderr.fileno(), False)
    while marker not in seen and time.monotonic() < deadline and process.poll() is None:
        chunk = process.stderr.read()
        if chunk:
            seen += chunk
        else:
            time.sleep(0.05)
    os.set_blocking(process.stderr.fileno(), True)
    return seen


def _last_line(stderr: bytes) -> str:
    lines = [line for line in stderr.decode().replace("\r", "\n").splitlines() if line.strip()]
    return lines[-1] if lines else ""


def _children(pid: int) -> set[int]:
    try:
        return {int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()}
    except OSError:
        return set()


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_sigint_stops_a_run_cleanly_and_keeps_it(write_scenario, tmp_path):
    scenario = write_scenario(TINY + "simulation_duration: 60.0\n")
    out = tmp_path / "out"
    process = subprocess.Popen(
        [sys.executable, "-m", "station.run", str(scenario), "--out", str(out)], cwd=REPO,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        seen = _read_until(process, b"task ", timeout=120)
        assert b"task " in seen, seen.decode()
        process.send_signal(signal.SIGINT)
        _, rest = process.communicate(timeout=120)
    finally:
        process.kill()
    stderr = seen + rest
    assert process.returncode == 130, stderr.decode()
    assert "Traceback" not in stderr.decode()
    assert _last_line(stderr).startswith("interrupted by SIGINT")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stopped"] == "interrupted"
    assert summary["sim_time_s"] < 60.0
    assert isinstance(summary["attempts"], list)
    for name in ("replay.html", "camera_rgb.png", "camera_depth.png"):
        assert (out / name).stat().st_size > 0, name


def test_sigterm_ends_the_benchmark_workers_and_writes_finished_episodes(write_scenario,
                                                                         tmp_path):
    scenario = write_scenario(TINY + "simulation_duration: 0.2\n")
    out = tmp_path / "bench"
    process = subprocess.Popen(
        [sys.executable, "-m", "station.benchmark", str(scenario), "--episodes", "40",
         "--workers", "2", "--out", str(out)], cwd=REPO, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE)
    try:
        seen = _read_until(process, b"episodes 1/", timeout=120)
        assert b"episodes 1/" in seen, seen.decode()
        workers = _children(process.pid)
        assert workers
        process.send_signal(signal.SIGTERM)
        _, rest = process.communicate(timeout=60)
    finally:
        process.kill()
    stderr = seen + rest
    assert process.returncode == 143, stderr.decode()
    assert "Traceback" not in stderr.decode()
    assert _last_line(stderr).startswith("interrupted by SIGTERM")
    time.sleep(0.5)
    assert not [pid for pid in workers if _alive(pid)]
    report = json.loads((out / "benchmark.json").read_text())
    assert report["interrupted"] is True and report["episodes_requested"] == 40
    assert 1 <= report["episodes"] < 40
    assert len(report["per_episode"]) == report["episodes"]
    assert report["seeds"] == sorted(report["seeds"])


def _fake_episode(scenario_path: str, seed: int, source: str | None) -> dict:
    """Stands in for an episode: notes when it ran in which process, and sleeps."""
    start = time.monotonic()
    time.sleep(0.4)
    log = Path(os.environ["FAKE_EPISODE_LOG"]) / f"{seed}.json"
    log.write_text(json.dumps({"pid": os.getpid(), "start": start, "end": time.monotonic()}))
    return {"seed": seed, "attempts": [{"outcome": "success", "start_s": 2.0, "end_s": 3.0}],
            "objects": [{}], "picked": 1, "sim_time_s": 4.0, "settle_time_s": 2.0,
            "planning_time_s": {"count": 0}, "detection_time_s": {"count": 0},
            "realtime_factor": 1.0, "stopped": "tote_empty", "wall_time_s": 0.4,
            "worker": {"pid": os.getpid()}}


@pytest.fixture
def fake_episodes(monkeypatch, tmp_path):
    """Episodes that take 0.4 s and log their process; returns the log folder."""
    log = tmp_path / "log"
    log.mkdir()
    monkeypatch.setenv("FAKE_EPISODE_LOG", str(log))
    monkeypatch.setattr(benchmark, "run_episode", _fake_episode)
    return log


def test_benchmark_workers_are_capped(fake_episodes, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(benchmark, "usable_cpus", lambda: 2)
    assert benchmark.main([str(CYLINDERS), "--episodes", "6", "--workers", "1000",
                           "--source", "oracle", "--out", str(tmp_path / "out")]) == 0
    assert "capping --workers 1000 to 2" in capsys.readouterr().err
    runs = [json.loads(p.read_text()) for p in fake_episodes.glob("*.json")]
    assert len(runs) == 6
    # Processes that ran at the same time, counted at each episode's start.
    busiest = max(sum(o["start"] <= r["start"] < o["end"] for o in runs) for r in runs)
    assert 1 <= busiest <= 2


@pytest.mark.parametrize("per_child, processes", [("1", 3), ("0", 1)])
def test_benchmark_workers_are_recycled(fake_episodes, tmp_path, per_child, processes):
    out = tmp_path / "out"
    assert benchmark.main([str(CYLINDERS), "--episodes", "3", "--workers", "1", "--source",
                           "oracle", "--max-tasks-per-child", per_child, "--out",
                           str(out)]) == 0
    report = json.loads((out / "benchmark.json").read_text())
    assert len({e["worker"]["pid"] for e in report["per_episode"]}) == processes


def test_camera_images_are_the_settled_frame_not_the_last_capture(short_scenario, tmp_path,
                                                                  monkeypatch):
    captures, real = [], run_module.find_captures

    def spy(diagram, context):
        captures.extend(real(diagram, context))
        return captures

    monkeypatch.setattr(run_module, "find_captures", spy)
    assert run_module.main([str(short_scenario), "--out", str(tmp_path), "--duration", "5",
                            "--no-replay", "--seed", "3"]) == 0
    assert len(captures) >= 2
    first, last = (c.rgb[:, :, :3].astype(float) for c in (captures[0], captures[-1]))
    written = cv2.cvtColor(cv2.imread(str(tmp_path / "camera_rgb.png")), cv2.COLOR_BGR2RGB)
    written = written.astype(float)

    def changed(a: np.ndarray, b: np.ndarray) -> int:
        return int((np.abs(a - b).max(axis=2) > 40).sum())

    assert changed(first, last) > 500  # An object left between the captures.
    assert changed(written, first) < 0.2 * changed(written, last)


class _NotATensor:
    """A class torch's weights-only unpickler refuses (it never runs anything)."""


def test_weights_error_does_not_pass_on_torchs_advice(tmp_path):
    path = tmp_path / "bad.pt"
    torch.save({"state_dict": _NotATensor()}, path)
    with pytest.raises(PerceptionError) as info:
        load_weights(path)
    message = str(info.value)
    assert "cannot read weights" in message and str(path) in message and "\n" not in message
    assert "weights_only" not in message and "trusted" not in message.lower()


def test_perf_sizes_are_bounded(capsys):
    from station import perf

    assert perf.main([str(CYLINDERS), "--counts", "100000"]) == 2
    assert perf.main([str(CYLINDERS), "--seeds", "0"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and all("--counts in 1..100" in line for line in lines)
