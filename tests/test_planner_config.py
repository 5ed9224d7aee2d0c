"""The scenario's planner keys of the move planner and of judging a drop at rest:
loaded, checked, one-line errors."""

import pytest

from station.errors import ScenarioError
from station.scenario import load_scenario


def test_the_move_planner_loads_and_defaults_to_toppra(write_scenario):
    assert load_scenario(write_scenario("{}\n")).planner.move_planner == "toppra"
    planner = load_scenario(write_scenario(
        "planner:\n  move_planner: kto\n  kto_time_budget_s: 0.2\n  kto_max_iterations: 50\n"
        "  kto_control_points: 8\n")).planner
    assert (planner.move_planner, planner.kto_time_budget_s, planner.kto_max_iterations,
            planner.kto_control_points) == ("kto", 0.2, 50, 8)


@pytest.mark.parametrize(("text", "key", "words"), [
    ("planner:\n  move_planner: gcs\n", "planner.move_planner", "toppra, kto"),
    ("planner:\n  kto_time_budget_s: 0\n", "planner.kto_time_budget_s", "positive"),
    ("planner:\n  kto_time_budget_s: 60\n", "planner.kto_time_budget_s", "at most 10"),
    ("planner:\n  kto_max_iterations: 0\n", "planner.kto_max_iterations", "at least 1"),
    ("planner:\n  kto_max_iterations: 1000000\n", "planner.kto_max_iterations", "at most"),
    ("planner:\n  kto_control_points: 4\n", "planner.kto_control_points", "5 to 100"),
    ("planner:\n  kto_control_points: 1000\n", "planner.kto_control_points", "5 to 100"),
    ("planner:\n  rest_speed_m_s: 0\n", "planner.rest_speed_m_s", "positive"),
    ("planner:\n  rest_hold_s: -1\n", "planner.rest_hold_s", ">= 0"),
    ("planner:\n  rest_timeout_s: 0.1\n", "planner.rest_timeout_s", "release_wait_s"),
    ("planner:\n  rest_timeout_s: 100\n", "planner.rest_timeout_s", "<= 30"),
    ("planner:\n  drop_spots: 0\n", "planner.drop_spots", "at least 1"),
    ("planner:\n  drop_spots: 500\n", "planner.drop_spots", "at most 16"),
    ("planner:\n  drop_spread: 1.0\n", "planner.drop_spread", "0..1"),
    ("planner:\n  drop_spread: -0.2\n", "planner.drop_spread", "0..1"),
])
def test_bad_move_planner_keys_are_one_line_errors(write_scenario, text, key, words):
    path = write_scenario(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    assert key in message and words in message, message
