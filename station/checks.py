"""Value checks shared by the config sections: each raises ConfigProblem naming its key.

A config section validates itself beside its system with these (for example
:func:`station.suction.check_suction_config`), naming keys relative to the
section; :func:`station.scenario.validate_scenario` walks the sections and adds
the file and the section to the message.
"""

import math
from collections.abc import Sequence


class ConfigProblem(ValueError):
    """One impossible value: the key (relative to its section) and what was expected."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


def positive(key: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ConfigProblem(key, f"expected a positive number, got {value}")


def non_negative(key: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0):
        raise ConfigProblem(key, f"expected a number >= 0, got {value}")


def at_least_one(key: str, value: int) -> None:
    if value < 1:
        raise ConfigProblem(key, f"expected at least 1, got {value}")


def fraction(key: str, value: float) -> None:
    if not (math.isfinite(value) and 0 <= value <= 1):
        raise ConfigProblem(key, f"expected a fraction in 0..1, got {value}")


def value_range(key: str, values: Sequence[float], *, low: float = 0.0) -> None:
    """[min, max] with low <= min <= max, all finite."""
    if len(values) != 2:
        raise ConfigProblem(key, f"expected [min, max], got {list(values)}")
    if not all(math.isfinite(v) for v in values) or values[0] < low:
        raise ConfigProblem(key, f"expected finite values >= {low}, got {list(values)}")
    if values[0] > values[1]:
        raise ConfigProblem(key, f"expected min <= max, got {list(values)}")


def rgba(key: str, color: Sequence[float]) -> None:
    if len(color) not in (3, 4) or not all(0.0 <= c <= 1.0 for c in color):
        raise ConfigProblem(key, f"expected 3 or 4 colour components in 0..1, got {list(color)}")


def one_of(key: str, value: str, choices: Sequence[str]) -> None:
    if value not in choices:
        raise ConfigProblem(key, f"expected one of: {', '.join(choices)}, got {value!r}")
