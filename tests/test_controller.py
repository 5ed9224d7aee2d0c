"""The closed loop with oracle candidates: the supervisor clears the tote in simulation."""

import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from perception.candidates import SuctionCandidate
from station import controller
from station.run import run
from station.scenario import load_scenario
from tests.conftest import CYLINDERS


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    scenario = load_scenario(CYLINDERS)
    scenario.detector.source = "oracle"
    return run(scenario, scenario_path=str(CYLINDERS), out=tmp_path_factory.mktemp("episode"),
               replay=False, progress=False)


def test_oracle_clears_at_least_nine_of_ten(episode):
    assert episode["picked"] >= 9, episode["attempts"]
    assert episode["stopped"] in ("tote_empty", "nothing_pickable")


def test_attempts_are_logged_with_outcomes(episode):
    attempts = episode["attempts"]
    location = {o["name"]: o["location"] for o in episode["objects"]}
    delivered = [a["object"] for a in attempts if a["outcome"] == "success"]
    assert len(delivered) >= 8 and all(location[name] == "drop_bin" for name in delivered)
    for a in attempts:
        assert a["end_s"] >= a["start_s"]
        assert a["outcome"] in {"success", "no_candidate", "unreachable", "no_seal", "dropped",
                                "missed_drop_bin"}
        if a["outcome"] == "success":
            assert a["object"] and len(a["target_p_W"]) == 3
    # Seals and releases are in the event log, one pair per successful pick at least.
    seals = [e for e in episode["events"] if e["event"] == "seal"]
    assert len(seals) >= episode["picked"]


def test_cycle_time_is_within_the_target(episode):
    cycles = [a["end_s"] - a["start_s"] for a in episode["attempts"] if a["outcome"] == "success"]
    assert sum(cycles) / len(cycles) < 6.0  # 600 picks per hour.


@pytest.mark.parametrize("source", ["unet", "heuristic", "oracle"])
def test_each_source_runs_the_loop(short_scenario, tmp_path, source):
    scenario = load_scenario(short_scenario)
    scenario.detector.source = source
    summary = run(scenario, scenario_path=str(short_scenario), out=tmp_path, replay=False,
                  progress=False)
    assert summary["detector_source"] == source
    real = [a for a in summary["attempts"] if a["outcome"] != "no_candidate"]
    assert real, summary["attempts"]
    assert all("target_p_W" in a for a in real)
    assert summary["detection_time_s"]["count"] >= 1
    if source == "unet":
        images = summary["files"].get("attempt_images", [])
        assert images and all((tmp_path / name).is_file() for name in images)


class FirstCaptureUnreachable(LeafSystem):
    """Passes candidates through, except the first capture's: one point inside the floor."""

    def __init__(self):
        super().__init__()
        self.DeclareAbstractInputPort("candidates", AbstractValue.Make([]))
        self.DeclareAbstractOutputPort("candidates", lambda: AbstractValue.Make([]), self._calc)
        self.captures = 0

    def _calc(self, context, output):
        self.captures += 1
        if self.captures == 1:
            output.set_value([SuctionCandidate(p_W=[0.25, 0.1, 0.002], n_W=[0, 0, 1], score=1)])
        else:
            output.set_value(list(self.get_input_port().Eval(context)))


def test_a_failed_attempt_does_not_stop_the_episode(short_scenario, tmp_path, monkeypatch):
    real_source = controller.add_candidate_source

    def failing_first(builder, station, scenario):
        wrapper = builder.AddSystem(FirstCaptureUnreachable())
        builder.Connect(real_source(builder, station, scenario), wrapper.get_input_port())
        return wrapper.get_output_port()

    monkeypatch.setattr(controller, "add_candidate_source", failing_first)
    scenario = load_scenario(short_scenario)
    scenario.detector.source = "oracle"
    summary = run(scenario, scenario_path=str(short_scenario), out=tmp_path, replay=False,
                  progress=False)
    outcomes = [a["outcome"] for a in summary["attempts"]]
    assert outcomes[0] == "unreachable", outcomes
    assert "success" in outcomes[1:], outcomes
