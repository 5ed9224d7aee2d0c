"""The CLI end to end, with a short task phase."""

import json
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from station import run as run_module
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
    # Nothing picked yet: the oracle still offers exposed faces, and only on objects in
    # the tote with a sealable face (one whose approach is blocked is not offered).
    offered = [o for o in summary["objects"] if o["offered_at_end"]]
    assert 0 < len(offered) <= sum(o["sealable_at_start"] for o in summary["objects"])
    assert all(o["location"] == "tote" and o["sealable_at_start"] for o in offered)
    for name in ("camera_rgb.png", "camera_depth.png", "camera_depth_preview.png"):
        assert (short_run / name).stat().st_size > 1000


def test_same_seed_same_summary(short_run, tmp_path):
    # An earlier run's outputs in the same folder are cleared, not left stale beside the new.
    (tmp_path / "replay.html").write_text("<html>an old replay</html>")
    (tmp_path / "attempts").mkdir()
    (tmp_path / "attempts" / "attempt_07_success.png").write_bytes(b"old")
    assert main([str(CYLINDERS), "--out", str(tmp_path), "--duration", "0.2",
                 "--no-replay"]) == 0
    first = json.loads((short_run / "summary.json").read_text())
    second = json.loads((tmp_path / "summary.json").read_text())
    assert not (tmp_path / "replay.html").exists()
    assert not (tmp_path / "attempts" / "attempt_07_success.png").exists()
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


@pytest.fixture
def tiny_scenario(write_scenario):
    """One cylinder, a thumbnail camera, a short settle: a station that builds in seconds."""
    return write_scenario("clutter:\n  count: 1\n  settle_time: 0.2\ndetector:\n"
                          "  source: oracle\ncamera:\n  config:\n    width: 64\n"
                          "    height: 48\n", name="tiny.yaml")


@pytest.mark.parametrize("where", ["file", "below_a_file"])
def test_out_is_checked_before_simulating(tmp_path, capsys, where):
    taken = tmp_path / "taken"
    taken.write_text("not a directory")
    out = taken if where == "file" else taken / "sub"
    start = time.perf_counter()
    assert main([str(CYLINDERS), "--out", str(out), "--duration", "5"]) == 2
    assert time.perf_counter() - start < 5  # No station was built, nothing simulated.
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and str(taken) in err[0]


def test_a_drop_spot_out_of_reach_is_one_line_and_keeps_the_last_run(write_scenario,
                                                                      tmp_path, capsys):
    far = write_scenario("clutter:\n  count: 1\ndetector:\n  source: oracle\n"
                         "planner:\n  drop_spread: 0.99\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("{}")  # An earlier run's.
    assert main([str(far), "--out", str(out), "--no-replay"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(far) in err[0] and "planner.drop_spread" in err[0]
    assert (out / "summary.json").read_text() == "{}"


def test_an_all_black_frame_is_an_error(write_scenario, tmp_path, capsys):
    black = write_scenario(
        "clutter:\n  count: 1\ndetector:\n  source: oracle\ncamera:\n  config:\n"
        "    width: 64\n    height: 48\n    background: {rgba: [0, 0, 0, 1]}\n"
        "    renderer_class: !RenderEngineVtkParams\n      lights:\n"
        "      - {type: directional, intensity: 0.0}\n")
    assert main([str(black), "--out", str(tmp_path / "out"), "--no-replay"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "camera.config" in err[0] and "all-black" in err[0]


def test_no_meshcat_server_url_unless_asked(tiny_scenario, tmp_path, capsys, caplog):
    caplog.set_level("INFO", logger="drake")
    assert main([str(tiny_scenario), "--out", str(tmp_path), "--duration", "0"]) == 0
    assert (tmp_path / "replay.html").is_file()
    shown = caplog.text + capsys.readouterr().err
    assert "Meshcat listening" not in shown and "http://" not in shown


def test_meshcat_flag_serves_a_live_view_that_moves(tiny_scenario, tmp_path, capsys,
                                                   monkeypatch):
    recorders = []

    class SpyRecorder(run_module.ReplayRecorder):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            recorders.append(self)

    monkeypatch.setattr(run_module, "ReplayRecorder", SpyRecorder)
    assert main([str(tiny_scenario), "--out", str(tmp_path), "--duration", "0", "--no-replay",
                 "--meshcat", "--realtime"]) == 0
    assert "live view: http://" in capsys.readouterr().err
    (recorder,) = recorders
    # The live scene got the cylinder's pose, not just the recording.
    assert recorder.meshcat._GetPackedTransform("/drake/visualizer/cylinder_00/cylinder_00")
    assert not (tmp_path / "replay.html").exists()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["wall_time_s"] >= 0.9 * summary["sim_time_s"]  # Paced to wall time.


def test_progress_line_names_attempts_apart_from_picked():
    class Supervisor:
        def attempts(self, context):
            return [{"outcome": "success"}, {"outcome": "no_seal"}, {"outcome": "success"}]

        def status(self, context):
            return ("carry", None)

    line = run_module._describe_progress(Supervisor(), None)
    assert "picked" not in line  # summary.json's picked counts objects in the drop bin.
    assert "attempts   3" in line and "successful   2" in line


@pytest.mark.parametrize("module", ["station.run", "station.benchmark", "station.perf"])
def test_every_option_has_help_with_its_default(module, capsys):
    cli = __import__(module, fromlist=["main"])
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out.split("options:", 1)[1]
    entries = [" ".join(e.split()) for e in re.split(r"\n  (?=-)", text) if e.strip()]
    options = [e for e in entries if not e.startswith("-h, --help")]
    assert options
    for entry in options:
        assert "(default:" in entry, f"{module}: {entry}"


def test_replay_path_through_a_link_out_of_out_is_refused(write_scenario, tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out = tmp_path / "out"
    out.mkdir()
    (out / "escape").symlink_to(elsewhere, target_is_directory=True)
    scenario = write_scenario("replay:\n  path: escape/replay.html\n")
    assert main([str(scenario), "--out", str(out), "--duration", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "replay.path" in err[0] and "outside" in err[0]
    assert str(scenario) in err[0]
    assert not list(elsewhere.iterdir())


def test_an_empty_tote_runs_cleanly_and_says_so(tmp_path):
    text = CYLINDERS.read_text().replace("count: 10", "count: 0").replace(
        "simulation_duration: 90.0", "simulation_duration: 2.0")
    (tmp_path / "empty.yaml").write_text(text)
    assert main([str(tmp_path / "empty.yaml"), "--out", str(tmp_path / "out"), "--no-replay",
                 "--source", "oracle"]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["stopped"] == "tote_empty" and summary["objects"] == []
    assert summary["attempts"] == []


def test_a_delivery_that_leaves_the_drop_bin_later_is_listed():
    attempts = [{"outcome": "success", "object": "a"}, {"outcome": "success", "object": "b"},
                {"outcome": "dropped", "object": "c"}]
    objects = [{"name": "a", "location": "drop_bin"}, {"name": "b", "location": "elsewhere"},
               {"name": "c", "location": "elsewhere"}, {"name": "d", "location": "tote"}]
    assert run_module.left_drop_bin(attempts, objects) == ["b"]


def _plant_of(system):
    """The MultibodyPlant inside a diagram, however deep."""
    from pydrake.multibody.plant import MultibodyPlant
    if isinstance(system, MultibodyPlant):
        return system
    for child in getattr(system, "GetSystems", list)():
        if (plant := _plant_of(child)) is not None:
            return plant
    return None


@pytest.mark.parametrize("poison", ["velocity", "pose"])
def test_a_diverging_task_phase_writes_the_run_so_far_and_exits_3(
        tiny_scenario, tmp_path, monkeypatch, capsys, poison):
    from pydrake.math import RigidTransform
    from pydrake.multibody.math import SpatialVelocity

    class PoisonedSimulator(run_module.Simulator):
        """Gives the cylinder a NaN velocity or pose 0.1 s into the task, so the physics
        fails as a real blow-up does (the solver's or SceneGraph's own error)."""

        def AdvanceTo(self, t):
            if self.get_context().get_time() >= 0.3 and not getattr(self, "poisoned", False):
                self.poisoned = True
                plant = _plant_of(self.get_system())
                context = plant.GetMyMutableContextFromRoot(self.get_mutable_context())
                body = plant.GetBodyByName("cylinder_00")
                if poison == "velocity":
                    plant.SetFreeBodySpatialVelocity(
                        context, body, SpatialVelocity(np.full(3, np.nan), np.zeros(3)))
                else:
                    plant.SetFreeBodyPose(context, body, RigidTransform(np.full(3, np.nan)))
            return super().AdvanceTo(t)

    monkeypatch.setattr(run_module, "Simulator", PoisonedSimulator)
    out = tmp_path / "out"
    assert main([str(tiny_scenario), "--out", str(out), "--duration", "2", "--no-replay"]) == 3
    assert "the simulation diverged at sim t = 0." in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text(),  # Strict JSON: no NaN.
                         parse_constant=lambda name: pytest.fail(f"{name} in summary.json"))
    assert summary["stopped"] == "diverged"
    assert 0.3 <= summary["diverged_at_s"] < 0.5
    (cylinder,) = summary["objects"]
    assert cylinder["location"] == "elsewhere" and cylinder["p_WO"] is None
    assert cylinder["offered_at_end"] is False  # No poses to judge by.
    assert (out / "camera_rgb.png").is_file()
