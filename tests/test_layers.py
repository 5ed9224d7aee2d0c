"""The layers hold: imports point one way (see CONTRIBUTING in the README and DESIGN).

``perception`` imports neither ``station`` nor ``planning`` (it runs on images,
K and X_WC alone, so it runs on a real camera); ``planning`` imports only
``perception.candidates`` of perception and never ``station``; ``station``
assembles both. Every import is found by parsing, including the ones inside
functions.
"""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("station", "perception", "planning")

# For each package: the project modules it may import (a prefix matches a package).
ALLOWED = {
    "perception": ("perception",),
    "planning": ("planning", "perception.candidates"),
    "station": ("station", "perception", "planning"),
}


def imported_modules(source: str) -> list[tuple[int, str]]:
    """(line, module) of every import in a module's source, relative ones resolved to names
    of the form they were written in (``from . import x`` is skipped: it stays inside)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
            # "from perception import detector" imports perception.detector.
            found.extend((node.lineno, f"{node.module}.{alias.name}") for alias in node.names)
    return found


def forbidden_imports(package: str, source: str) -> list[tuple[int, str]]:
    """The imports of project modules that the package's layer does not allow."""
    allowed = ALLOWED[package]
    bad = []
    for line, module in imported_modules(source):
        if module.split(".")[0] not in PACKAGES:
            continue
        if not any(module == a or module.startswith(a + ".") for a in allowed):
            # "from perception import candidates" lists "perception" itself too: judge
            # the fully named form only.
            if any(a.startswith(module + ".") for a in allowed):
                continue
            bad.append((line, module))
    return bad


def _sources(package: str) -> list[Path]:
    return sorted((REPO / package).rglob("*.py"))


@pytest.mark.parametrize("package", PACKAGES)
def test_every_module_imports_only_what_its_layer_allows(package):
    problems = [f"{path.relative_to(REPO)}:{line} imports {module}"
                for path in _sources(package)
                for line, module in forbidden_imports(package, path.read_text())]
    assert not problems, "imports that cross a layer:\n" + "\n".join(problems)


@pytest.mark.parametrize(("package", "source"), [
    ("perception", "from station.errors import ScenarioError\n"),
    ("perception", "def f():\n    import planning.ik\n"),
    ("perception", "from station import scenario\n"),
    ("planning", "from perception.encoding import encode\n"),
    ("planning", "from perception import detector\n"),
    ("planning", "import station.build\n"),
])
def test_the_check_catches_a_forbidden_import_added_back(package, source):
    assert forbidden_imports(package, source)


@pytest.mark.parametrize(("package", "source"), [
    ("planning", "from perception.candidates import SuctionCandidate\n"),
    ("planning", "from perception import candidates\n"),
    ("station", "from perception.detector import SuctionPointDetector\nimport planning.ik\n"),
    ("perception", "import numpy\nfrom perception.unet import SuctionUNet\n"),
])
def test_the_check_allows_the_imports_of_the_layering(package, source):
    assert not forbidden_imports(package, source)


def test_the_scanned_tree_is_the_real_one():
    # A check over an empty or moved tree would pass on nothing.
    assert len(_sources("perception")) >= 8 and len(_sources("station")) >= 10
    assert len(_sources("planning")) >= 3
