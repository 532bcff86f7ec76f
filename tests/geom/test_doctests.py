"""The docstring examples of sdca_geom run in CI: pyproject collects src/sdca_geom with --doctest-modules."""

import doctest
import importlib
import pkgutil
import sys

import sdca_geom

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_pytest_collects_the_geometry_doctests():
    opts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert "--doctest-modules" in opts["addopts"].split()
    assert "src/sdca_geom" in opts["testpaths"]


def test_examples_exist_where_promised():
    # Each module with examples keeps them (a docstring edit that drops the >>> lines shows here).
    finder = doctest.DocTestFinder()
    counts = {}
    for info in pkgutil.iter_modules(sdca_geom.__path__):
        module = importlib.import_module(f"sdca_geom.{info.name}")
        tests = [t for t in finder.find(module) if t.examples and t.name.startswith(module.__name__)]
        counts[info.name] = sum(len(t.examples) for t in tests)
    for name in ("camera", "homography", "heatmaps", "_checks"):
        assert counts[name] > 0, name
    assert sum(counts.values()) >= 39
