"""The README's Python blocks run as written (from the repository root), so they cannot rot."""

import contextlib
import io
import re

import pytest

from tests.conftest import REPO

README = REPO / "README.md"


def python_blocks(markdown: str) -> list[str]:
    """The bodies of the ```python fenced blocks, in order."""
    return re.findall(r"^```python\n(.*?)^```$", markdown, flags=re.S | re.M)


def test_blocks_are_found():
    text = "x\n```python\na = 1\n```\n\n```\nnot python\n```\n```python\nb = 2\n```\n"
    assert python_blocks(text) == ["a = 1\n", "b = 2\n"]


BLOCKS = python_blocks(README.read_text())


def test_the_readme_has_a_python_example():
    assert BLOCKS, "README.md has no ```python block"
    assert any("suction.state" in block and "build_station" in block for block in BLOCKS)


@pytest.mark.parametrize("block", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_block_runs(block, monkeypatch):
    monkeypatch.chdir(REPO)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):  # An exception in the block fails the test.
        exec(compile(block, str(README), "exec"), {"__name__": "__readme__"})
    if "suction.state" in block:  # The example reports what it read.
        assert "sealed" in out.getvalue()
