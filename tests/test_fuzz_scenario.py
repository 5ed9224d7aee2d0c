"""A seeded fuzz of the scenario loader: 200 mutations of cylinders.yaml (wrong types,
out-of-range numbers, NaN and inf, unknown and duplicate keys, deleted sections).

Each must load, or fail as the CLI reports a user error: status 2 and one line. None may
raise anything else, take more than a few seconds, or take memory past 1 GB.
"""

import random
import re
import time
from pathlib import Path

import pytest

from perception.errors import USER_ERROR_EXIT_STATUS, cli_entry
from station.scenario import load_scenario
from tests.conftest import CYLINDERS

MUTATIONS = 200
SEED = 15
VALUE_LINE = re.compile(r"^(\s*)([A-Za-z_]\w*):\s*([^#\s][^#]*?)\s*(#.*)?$")
BAD_VALUES = ["many", "[1, 2]", "{a: 1}", "true", "null", "''", "[]", "{}", "-", "!Rpy {}",
              "0x10", "'3'", "[.nan, 1]"]
BAD_NUMBERS = ["-1", "0", "-0.000001", "1.0e+9", "1000000000000", "1e400", "-2.5", "3",
               "99999999999999999999999"]
NON_FINITE = [".nan", ".inf", "-.inf", ".NaN"]


def _set_value(lines: list[str], rng: random.Random, choices: list[str]) -> None:
    rows = [i for i, line in enumerate(lines) if VALUE_LINE.match(line)]
    i = rng.choice(rows)
    indent, key, value, _ = VALUE_LINE.match(lines[i]).groups()
    if value.startswith("[") and rng.random() < 0.5:  # One item of a list, or one less.
        items = value.strip("[]").split(",")
        if rng.random() < 0.3:
            del items[rng.randrange(len(items))]
        else:
            items[rng.randrange(len(items))] = rng.choice(choices)
        lines[i] = f"{indent}{key}: [{', '.join(items)}]"
    else:
        lines[i] = f"{indent}{key}: {rng.choice(choices)}"


def _unknown_key(lines: list[str], rng: random.Random) -> None:
    i = rng.randrange(len(lines))
    match = VALUE_LINE.match(lines[i])
    indent = match.group(1) if match else ""
    lines.insert(i + 1, f"{indent}{rng.choice(['bogus', 'cuont', 'widht', 'x'])}: 1")


def _duplicate_key(lines: list[str], rng: random.Random) -> None:
    rows = [i for i, line in enumerate(lines) if VALUE_LINE.match(line)]
    i = rng.choice(rows)
    lines.insert(i + 1, lines[i])


def _delete_section(lines: list[str], rng: random.Random) -> None:
    tops = [i for i, line in enumerate(lines) if re.match(r"^[A-Za-z_]\w*:", line)]
    start = rng.choice(tops)
    end = next((i for i in tops if i > start), len(lines))
    del lines[start:end]


def mutate(text: str, rng: random.Random) -> str:
    """One to three random mutations of a scenario's text."""
    lines = text.splitlines()
    for _ in range(rng.randint(1, 3)):
        kind = rng.choice(["type", "number", "non_finite", "unknown", "duplicate", "delete"])
        if kind == "type":
            _set_value(lines, rng, BAD_VALUES)
        elif kind == "number":
            _set_value(lines, rng, BAD_NUMBERS)
        elif kind == "non_finite":
            _set_value(lines, rng, NON_FINITE)
        elif kind == "unknown":
            _unknown_key(lines, rng)
        elif kind == "duplicate":
            _duplicate_key(lines, rng)
        elif len(lines) > 5:
            _delete_section(lines, rng)
    return "\n".join(lines) + "\n"


@cli_entry
def _load(path: str) -> int:
    """What every CLI does first: load the scenario; 0, or 2 with one line on stderr."""
    load_scenario(path)
    return 0


def _rss_mb() -> float:
    status = Path("/proc/self/status")
    if not status.exists():
        return 0.0
    line = next(x for x in status.read_text().splitlines() if x.startswith("VmRSS:"))
    return int(line.split()[1]) / 1024


def test_mutated_scenarios_load_or_fail_with_one_line(tmp_path, capsys):
    rng = random.Random(SEED)
    text = CYLINDERS.read_text()
    rss_before = _rss_mb()
    outcomes = {0: 0, USER_ERROR_EXIT_STATUS: 0}
    for n in range(MUTATIONS):
        mutated = mutate(text, rng)
        path = tmp_path / f"mutant_{n:03d}.yaml"
        path.write_text(mutated)
        start = time.perf_counter()
        try:
            status = _load(str(path))
        except BaseException as error:  # noqa: BLE001 - any other exception is the bug
            pytest.fail(f"mutant {n} raised {type(error).__name__}: {error}\n{mutated}")
        elapsed = time.perf_counter() - start
        err = capsys.readouterr().err
        assert status in outcomes, f"mutant {n}: status {status}\n{mutated}"
        assert elapsed < 3.0, f"mutant {n} took {elapsed:.1f} s\n{mutated}"
        if status == USER_ERROR_EXIT_STATUS:
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("error: "), f"mutant {n}: {err}"
            assert str(path) in lines[0], f"mutant {n}: {err}"
        else:
            assert not err.strip(), f"mutant {n}: {err}"
        outcomes[status] += 1
    assert _rss_mb() - rss_before < 1024
    # The fuzz exercises both sides: some mutants are harmless, most are refused.
    assert outcomes[0] > 0 and outcomes[USER_ERROR_EXIT_STATUS] > MUTATIONS // 2
