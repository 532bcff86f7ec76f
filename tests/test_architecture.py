"""The layers of docs/architecture.md hold: each room imports only the rooms below it, no module imports
itself back through others (no import circle), the benchmark harness is not installed, and README's
"Layout" names every module of the tree (and nothing that is not there)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"

#: Room → the rooms it may import (besides itself). ``plotting`` is shared by every room of sdca_models.
ALLOWED = {
    "sdca_geom": set(),
    "sdca_models.plotting": set(),
    "sdca_models.network": {"sdca_geom"},
    "sdca_models.data": {"sdca_geom"},
    "sdca_models.evaluation": {"sdca_geom", "sdca_models.network", "sdca_models.data"},
    "sdca_models.training": {
        "sdca_geom",
        "sdca_models.network",
        "sdca_models.data",
        "sdca_models.evaluation",
    },
    "sdca_models.app": {
        "sdca_geom",
        "sdca_models.network",
        "sdca_models.data",
        "sdca_models.evaluation",
        "sdca_models.training",
    },
}
#: Modules of sdca_models outside any room: the package itself (its version) and ``python -m sdca_models``.
TOP = {"sdca_models", "sdca_models.__main__"}


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(SRC.rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """Every sdca module ``name`` imports, at the top or inside a function, resolved to a known module."""
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # ``from pkg import name``: the submodule pkg.name where there is one, else pkg itself.
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in MODULES else mod for a in node.names]
        for t in targets:
            if t.split(".")[0] not in ("sdca_geom", "sdca_models"):
                continue
            while t and t not in MODULES:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _room(module: str) -> str | None:
    for room in sorted(ALLOWED, key=len, reverse=True):
        if module == room or module.startswith(room + "."):
            return room
    return None


def test_every_module_is_in_a_room():
    assert [m for m in MODULES if _room(m) is None and m not in TOP] == []


@pytest.mark.parametrize("module", sorted(MODULES))
def test_rooms_import_only_rooms_below(module):
    room = _room(module)
    if room is None:
        return
    bad = sorted(
        imp
        for imp in GRAPH[module]
        if _room(imp) not in ALLOWED[room] | {room, "sdca_models.plotting"} and imp not in ("sdca_models",)
    )
    assert bad == [], f"{module} ({room}) imports {bad}; allowed: {sorted(ALLOWED[room])}"


def test_no_import_circle():
    # Edges from a package's __init__ to its own submodules are re-exports: a submodule that imports its
    # package's __init__ back would be a circle, so both directions count.
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(GRAPH[m]):
            if state.get(n) == 1:
                cycles.append([*stack[stack.index(n) :], n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)
    assert cycles == [], "import circles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_benchmark_harness_is_not_installed():
    assert [m for m in MODULES if "bench" in m.rpartition(".")[2] and not m.endswith("commands.bench")] == []


def _layout_block() -> str:
    readme = (ROOT / "README.md").read_text()
    return re.search(r"## Layout.*?```\n(.*?)```", readme, re.S).group(1)


def test_readme_layout_matches_the_tree():
    """Each Layout line that starts with ``src/.../`` names a folder; the ``*.py`` names on it (and on the
    indented lines that continue it) are that folder's modules. Together they must be exactly the tree:
    every folder with modules, every module but ``__init__.py``."""
    named: set[Path] = set()
    folder: Path | None = None
    for line in _layout_block().splitlines():
        head = re.match(r"(src/\S+/)", line)
        if head:
            folder = ROOT / head.group(1)
            named.add(folder)
            line = line[head.end() :]
        elif not line.startswith(" "):
            folder = None
        if folder is not None:
            named |= {folder / tok for tok in re.findall(r"[\w.]+\.py\b", line)}
    modules = list(SRC.rglob("*.py"))
    on_disk = ({p for p in modules if p.name != "__init__.py"} | {p.parent for p in modules}) - {SRC}
    assert sorted(str(p.relative_to(ROOT)) for p in named - on_disk) == [], "named in README, not in the tree"
    assert sorted(str(p.relative_to(ROOT)) for p in on_disk - named) == [], "in the tree, not named in README"
