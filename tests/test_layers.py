"""The package layers (issue 12): ``dem_jax_cli`` (the command line) -> ``fitting`` ->
``dem_jax`` (the engine). Read from the source with ``ast``: every import statement, also those
inside functions, so a lazy import cannot hide a dependency."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def imported(package: str) -> dict[str, set[str]]:
    """{module file: top-level names of the packages its import statements name}."""
    out = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        names = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
        out[str(path.relative_to(ROOT))] = names
    return out


@pytest.mark.parametrize(
    "package, banned",
    [
        ("dem_jax", {"argparse", "fitting", "dem_jax_cli"}),
        ("fitting", {"argparse", "dem_jax_cli"}),
    ],
)
def test_libraries_import_no_command_line(package, banned):
    found = imported(package)
    assert len(found) > 5  # the walk saw the package's modules
    bad = {f: sorted(names & banned) for f, names in found.items() if names & banned}
    assert not bad, f"library modules importing {sorted(banned)}: {bad}"


def test_the_walk_sees_lazy_imports():
    # the check above would pass vacuously if nested imports were missed: the CLI imports
    # argparse at the top and the libraries inside its functions
    cli = imported("dem_jax_cli")
    assert "argparse" in cli["dem_jax_cli/main.py"]
    assert {"dem_jax", "fitting"} <= cli["dem_jax_cli/fit.py"]
