"""The candidate sources' wiring: each camera source gets the scenario's settings."""

import pytest
from pydrake.systems.framework import DiagramBuilder

from station.build import build_station
from station.scenario import load_scenario
from station.sources import add_candidate_source
from tests.conftest import CYLINDERS


@pytest.mark.parametrize("source", ["unet", "heuristic"])
@pytest.mark.parametrize("approach, max_tilt", [("auto", 35.0), ("normal", 50.0),
                                                ("normal", 0.0), ("vertical", None)])
def test_a_camera_source_offers_no_face_the_planner_would_refuse(source, approach, max_tilt):
    # The planner refuses a face leaning past planner.max_tilt_deg ('too_steep', a failed
    # attempt) unless it approaches every face vertically.
    scenario = load_scenario(CYLINDERS)
    scenario.detector.source = source
    scenario.planner.approach = approach
    scenario.planner.max_tilt_deg = 50.0 if max_tilt is None else max_tilt
    builder = DiagramBuilder()
    station = builder.AddSystem(build_station(scenario))
    port = add_candidate_source(builder, station, scenario)
    assert port.get_system().max_tilt_deg == max_tilt
