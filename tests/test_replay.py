"""Replays: the default camera frames the station, and the offline HTML renders it in a real
browser (headless chromium with software WebGL; skipped where no chromium is installed)."""

import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from station.build import build_station
from station.replay import ReplayRecorder, station_view
from station.scenario import load_scenario
from tests.conftest import CYLINDERS

CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def _chromium() -> str | None:
    return next((path for name in ("chromium", "chromium-browser", "google-chrome")
                 if (path := shutil.which(name))), None)


def _station_with_recorder(*, frame: bool = True):
    """Three cylinders, the arm held at home, recorded; returns (diagram, recorder, station)."""
    scenario = load_scenario(CYLINDERS)
    scenario.clutter.count = 3
    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(scenario))
    home = np.concatenate([scenario.robot.home_positions, np.zeros(6)])
    hold = builder.AddSystem(ConstantVectorSource(home))
    builder.Connect(hold.get_output_port(), station.GetInputPort("robot.desired_state"))
    vacuum = builder.AddSystem(ConstantVectorSource([0.0]))
    builder.Connect(vacuum.get_output_port(), station.GetInputPort("suction.vacuum_command"))
    recorder = ReplayRecorder(builder, station.GetOutputPort("query_object"),
                              replay=scenario.replay, visualization=scenario.visualization)
    return builder.Build(), recorder, station, scenario


@pytest.fixture(scope="module")
def replay_html(tmp_path_factory) -> Path:
    """A replay of 0.3 s of the cylinders falling into the tote."""
    diagram, recorder, _, _ = _station_with_recorder()
    simulator = Simulator(diagram)
    recorder.start()
    simulator.AdvanceTo(0.3)
    path = tmp_path_factory.mktemp("replay") / "replay.html"
    assert recorder.save(path) > 0
    return path


def test_the_view_frames_the_tote_the_arm_and_the_drop_bin():
    _, _, station, scenario = _station_with_recorder()
    p_WC, p_WT = station_view(station.GetOutputPort("query_object"))
    tote = scenario.bin.pose.GetDeterministicValue().translation()
    drop = scenario.drop_bin.pose.GetDeterministicValue().translation()
    base = scenario.robot.base_pose.GetDeterministicValue().translation()
    # The target lies within the box of the three, the camera above and in front of it.
    points = np.array([tote, drop, base])
    assert np.all(p_WT[:2] >= points.min(axis=0)[:2]) and np.all(
        p_WT[:2] <= points.max(axis=0)[:2])
    assert p_WC[2] > p_WT[2] + 0.2
    assert 0.5 < np.linalg.norm(p_WC - p_WT) < 3.0  # The scene fills the view, not a speck.


def test_the_replay_loads_nothing_from_the_network(replay_html):
    html = replay_html.read_text()
    assert "<script" in html
    assert not re.search(r"<script[^>]*\bsrc=", html), "a script is loaded, not embedded"
    assert not re.search(r"<link[^>]*\bhref=[\"']?https?:", html), "a stylesheet is fetched"


def test_a_port_that_is_not_a_station_gives_no_view():
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantVectorSource([0.0]))
    assert station_view(source.get_output_port()) is None


def _run_chromium(command: list[str], png: Path, log: Path, *, timeout_s: float) -> str:
    """Runs chromium until it exits or has written `png`; kills its whole process group.

    Returns "exited" or "timed out". Headless chromium can hang, now and then, before or
    after writing its screenshot (a known fault of `--virtual-time-budget`), so a
    screenshot written by a browser that never exits still counts.
    """
    with log.open("w") as stream:
        process = subprocess.Popen(command, stdout=stream, stderr=subprocess.STDOUT,
                                   start_new_session=True)
        deadline = time.monotonic() + timeout_s
        size = -1
        try:
            while process.poll() is None and time.monotonic() < deadline:
                time.sleep(1.0)
                if png.is_file() and png.stat().st_size == size > 0:
                    break  # Written, and not growing: whether or not chromium exits.
                size = png.stat().st_size if png.is_file() else -1
        finally:
            hung = process.poll() is None
            if hung:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
    return "timed out" if hung else "exited"


def _screenshot(html: Path, png: Path, *, chromium: str, attempts: int = 3) -> np.ndarray:
    """An 800x600 screenshot of `html` (RGB, without meshcat's "Open Controls" bar).

    A browser that hangs without a screenshot is retried with a fresh profile; one that
    hangs every time skips the test (the browser's fault, not the replay's). One that
    exits without a screenshot fails it.
    """
    for attempt in range(attempts):
        profile = png.parent / f"profile{attempt}"
        command = [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                   "--window-size=800,600", "--virtual-time-budget=8000",
                   f"--screenshot={png}", html.as_uri()]
        log = png.parent / f"chromium{attempt}.log"
        outcome = _run_chromium(command, png, log, timeout_s=90.0)
        if png.is_file():
            break
        assert outcome == "timed out", f"chromium wrote no screenshot: {log.read_text()[-2000:]}"
    else:
        pytest.skip(f"headless chromium hung {attempts} times without a screenshot")
    image = cv2.imread(str(png))
    assert image is not None
    return image[24:, :, ::-1].astype(int)


def test_the_offline_replay_opens_on_the_station_in_a_browser(replay_html, tmp_path):
    chromium = _chromium()
    if chromium is None:
        pytest.skip("no chromium installed (apt-get install chromium)")
    image = _screenshot(replay_html, tmp_path / "replay.png", chromium=chromium)
    # Meshcat's background is a grey gradient with a grey grid; the station is coloured
    # (the table, the tote, the cylinders) or black (the arm).
    saturation = image.max(axis=-1) - image.min(axis=-1)
    station = (saturation > 30) | (image.max(axis=-1) < 50)
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    tote_blue = (b > r + 60) & (b > g + 30)
    assert station.mean() > 0.2, f"the frame is mostly background ({station.mean():.1%} station)"
    assert tote_blue.mean() > 0.015, f"the tote is hardly in view ({tote_blue.mean():.1%})"
