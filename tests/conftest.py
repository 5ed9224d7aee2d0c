"""Shared fixtures: the repo's scenarios and small variants written to tmp files."""

from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
CYLINDERS = REPO / "scenarios" / "cylinders.yaml"


@pytest.fixture
def write_scenario(tmp_path):
    """Writes YAML text (or a dict) to a scenario file and returns its path."""

    def write(content, name: str = "scenario.yaml") -> Path:
        path = tmp_path / name
        text = content if isinstance(content, str) else yaml.safe_dump(content)
        path.write_text(text)
        return path

    return write


@pytest.fixture(scope="session")
def short_scenario(tmp_path_factory) -> Path:
    """The cylinders scenario cut down to three cylinders and a few seconds of task."""
    text = CYLINDERS.read_text()
    for old, new in (("  count: 10\n", "  count: 3\n"), ("  max_time_s: 90.0", "  max_time_s: 7.0"),
                     ("simulation_duration: 90.0", "simulation_duration: 8.0")):
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path_factory.mktemp("short") / "short.yaml"
    path.write_text(text)
    return path
