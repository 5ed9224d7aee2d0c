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
