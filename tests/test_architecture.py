"""The import graph of src/tipseg: layers only point down (the shared DESIGN.md layout), and no circles.

Every ``import`` and ``from ... import`` of every module is read with :mod:`ast`, at module level and
inside functions alike (an import inside a function still closes a circle; it only hides it until the
function runs). Relative imports are resolved. Importing ``a.b.c`` from outside package ``a.b`` also runs
``a/b/__init__.py`` first, so it counts as an edge to ``a.b`` as well: a package's ``__init__`` that
imports its submodules, and a submodule that imports ``from a.b import X`` (its own package), make a
circle; submodules import their siblings' modules directly.

A failure names each offending edge as ``a -> b (file:line)``: that import is what to move or remove.
"""

from __future__ import annotations

import ast
import functools
from collections import defaultdict, deque
from dataclasses import dataclass
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "tipseg"

#: The layers, bottom up. A module may import modules of its own layer (no circle) and of layers below.
#: The layer of ``tipseg.x`` and of everything under ``tipseg/x/`` is ``x``; the root package is ground floor.
LAYERS: tuple[frozenset[str], ...] = (
    # the ground floor ("" is the root package tipseg)
    frozenset({"", "errors", "progress", "provenance", "atomic", "lockfile", "parts", "overlap", "matching"}),
    frozenset({"geometry"}),
    frozenset({"config"}),
    frozenset({"instruments"}),
    frozenset({"models"}),
    frozenset({"losses"}),
    frozenset({"render"}),
    frozenset({"data"}),
    frozenset({"synth"}),
    frozenset({"correction"}),
    frozenset({"engine"}),
    frozenset({"inference"}),
    frozenset({"bench"}),
    frozenset({"demo", "cli"}),  # the top
)

#: Edges that are known to offend and are being fixed under issue 19, one ``"a -> b"`` each. The test
#: fails on any other offending edge, and on an entry here that no longer offends (delete it then).
KNOWN_UNTIL_ISSUE_19_LANDS: frozenset[str] = frozenset()  # emptied when issue 19 landed: no edge is excused


@dataclass(frozen=True)
class Import:
    """One import statement's edge ``source -> target`` between two modules of the package."""

    source: str
    target: str
    file: Path
    line: int
    via: str | None = None  # the submodule imported, when the edge is the package __init__ that it runs

    @property
    def edge(self) -> str:
        return f"{self.source} -> {self.target}"

    def where(self, base: Path) -> str:
        """``a -> b (file:line)`` with the file relative to ``base``, and the submodule imported when the
        edge is the package __init__ that it runs."""
        rel = self.file.relative_to(base) if self.file.is_relative_to(base) else self.file
        how = f", importing {self.via} runs {self.target.replace('.', '/')}/__init__.py" if self.via else ""
        return f"{self.edge} ({rel}:{self.line}{how})"


def module_files(package_dir: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under ``package_dir`` (``__init__`` is the package)."""
    modules = {}
    for path in sorted(package_dir.rglob("*.py")):
        parts = list(path.relative_to(package_dir.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        modules[".".join(parts)] = path
    return modules


def _base_of_relative(module: str, path: Path, node: ast.ImportFrom) -> str:
    """The absolute module a ``from .x import y`` (level dots) names."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    parts = package.split(".")
    base = parts[: len(parts) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _owning_module(name: str, modules: dict[str, Path]) -> str | None:
    """``name`` if it is a module, else its longest prefix that is one (``a.b.attr`` -> ``a.b``)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def _imported_names(module: str, path: Path, node: ast.Import | ast.ImportFrom,
                    modules: dict[str, Path]) -> list[str]:
    """The modules one import statement loads (a ``from p import x`` loads ``p.x`` when that is a module)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = _base_of_relative(module, path, node) if node.level else (node.module or "")
    return [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> list[Import]:
    """Every edge from ``module`` to another module of ``modules``, at any depth of its syntax tree."""
    edges: dict[Import, None] = {}  # in order, once per statement (``from p import a, b`` is one)
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if not isinstance(node, (ast.Import, ast.ImportFrom)):
            continue
        for name in _imported_names(module, path, node, modules):
            target = _owning_module(name, modules)
            if target is None:
                continue  # a third-party module
            if target != module:
                edges[Import(module, target, path, node.lineno)] = None
            package = target.rpartition(".")[0]
            while package:  # the packages whose __init__ runs first, unless the importer is inside them
                if package != module and not module.startswith(package + "."):
                    edges[Import(module, package, path, node.lineno, via=target)] = None
                package = package.rpartition(".")[0]
    return list(edges)


def import_graph(package_dir: Path) -> list[Import]:
    """All edges between the modules under ``package_dir``."""
    modules = module_files(package_dir)
    return [edge for name, path in modules.items() for edge in imports_of(name, path, modules)]


def layer_name(module: str) -> str:
    """``tipseg.data.format`` -> ``data``; the root package -> ``""``."""
    return module.split(".")[1] if "." in module else ""


def layer_index(module: str, layers: tuple[frozenset[str], ...]) -> int | None:
    name = layer_name(module)
    return next((i for i, layer in enumerate(layers) if name in layer), None)


def circles(edges: list[Import]) -> list[set[str]]:
    """The strongly connected components with more than one module (each holds at least one circle)."""
    succ: dict[str, set[str]] = defaultdict(set)
    pred: dict[str, set[str]] = defaultdict(set)
    for e in edges:
        succ[e.source].add(e.target)
        pred[e.target].add(e.source)

    def reach(start: str, nxt: dict[str, set[str]]) -> set[str]:
        seen, todo = {start}, [start]
        while todo:
            for m in nxt[todo.pop()] - seen:
                seen.add(m)
                todo.append(m)
        return seen

    found: list[set[str]] = []
    for module in sorted(succ):
        if any(module in c for c in found):
            continue
        component = reach(module, succ) & reach(module, pred)
        if len(component) > 1:
            found.append(component)
    return found


def a_circle(component: set[str], edges: list[Import]) -> list[Import]:
    """One shortest circle through the component's first module, as the imports that make it."""
    first: dict[tuple[str, str], Import] = {}
    for e in edges:
        if e.source in component and e.target in component:
            first.setdefault((e.source, e.target), e)
    start = min(component)
    came: dict[str, Import] = {}
    todo = deque([start])
    while todo:
        m = todo.popleft()
        for (a, b), e in first.items():
            if a != m:
                continue
            if b == start:
                path = [e]
                while path[0].source != start:
                    path.insert(0, came[path[0].source])
                return path
            if b not in came:
                came[b] = e
                todo.append(b)
    raise AssertionError(f"no circle through {start} in {sorted(component)}")


def offending(edges: list[Import], layers: tuple[frozenset[str], ...]) -> dict[str, list[tuple[Import, str]]]:
    """``"a -> b"`` -> its imports, each with why it offends: it points up a layer, or it lies on a circle."""
    bad: dict[str, list[tuple[Import, str]]] = defaultdict(list)
    for e in edges:
        src, dst = layer_index(e.source, layers), layer_index(e.target, layers)
        if src is not None and dst is not None and dst > src:
            why = f"points up: layer {layer_name(e.target)!r} is above {layer_name(e.source)!r}"
            bad[e.edge].append((e, why))
    for component in circles(edges):
        loop = " -> ".join([e.source for e in a_circle(component, edges)] + [min(component)])
        for e in edges:
            if e.source in component and e.target in component:
                bad[e.edge].append((e, f"on the circle {loop}"))
    return bad


@functools.cache
def _tipseg_graph() -> tuple[Import, ...]:
    return tuple(import_graph(SRC / PACKAGE))


def _report(bad: dict[str, list[tuple[Import, str]]], base: Path) -> str:
    return "\n".join(f"  {e.where(base)}: {why}" for edge in sorted(bad) for e, why in bad[edge])


# ---------------------------------------------------------------------------------------------------
# The tree
# ---------------------------------------------------------------------------------------------------
def test_every_module_has_a_layer():
    modules = module_files(SRC / PACKAGE)
    homeless = sorted(m for m in modules if layer_index(m, LAYERS) is None)
    if homeless:
        pytest.fail(f"modules in no layer: {homeless}; add their name to LAYERS in {Path(__file__).name} "
                    "where DESIGN.md's layout puts them (imports only point down)", pytrace=False)


def test_no_upward_import_and_no_import_circle():
    edges = list(_tipseg_graph())
    bad = {k: v for k, v in offending(edges, LAYERS).items() if k not in KNOWN_UNTIL_ISSUE_19_LANDS}
    if bad:
        pytest.fail("imports that point up a layer or close a circle (move the code to the layer that owns "
                    "it, or import the sibling module directly instead of its package; an import inside a "
                    "function does not hide a circle):\n" + _report(bad, SRC.parent), pytrace=False)


def test_known_offending_edges_still_exist():
    """The allow-list cannot go stale: an edge fixed must leave it."""
    bad = offending(list(_tipseg_graph()), LAYERS)
    gone = sorted(KNOWN_UNTIL_ISSUE_19_LANDS - set(bad))
    if gone:
        pytest.fail(f"no longer upward or on a circle, remove from KNOWN_UNTIL_ISSUE_19_LANDS in "
                    f"{Path(__file__).name}: {gone}", pytrace=False)


# ---------------------------------------------------------------------------------------------------
# The checker itself: it finds what it must find
# ---------------------------------------------------------------------------------------------------
def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "pkg"
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


_TOY_LAYERS = (frozenset({"", "low"}), frozenset({"mid"}), frozenset({"top"}))


def test_checker_finds_a_circle_hidden_in_a_function_and_a_relative_import(tmp_path):
    root = _package(tmp_path, {
        "__init__.py": "",
        "mid/__init__.py": "",
        "mid/a.py": "def f():\n    from pkg.mid.b import g\n    return g\n",
        "mid/b.py": "from . import a\n",
        "low.py": "import os\n",
    })
    bad = offending(import_graph(root), _TOY_LAYERS)
    assert set(bad) == {"pkg.mid.a -> pkg.mid.b", "pkg.mid.b -> pkg.mid.a"}
    (line,) = [e.line for e, _ in bad["pkg.mid.a -> pkg.mid.b"]]
    assert line == 2
    assert all("circle" in why for v in bad.values() for _, why in v)


def test_checker_finds_a_circle_through_a_package_init(tmp_path):
    root = _package(tmp_path, {
        "__init__.py": "",
        "mid/__init__.py": "from pkg.mid.cad import load\n",
        "mid/cad.py": "from pkg.mid import other\nfrom pkg.mid.shapes import box\n",  # `other` is no module
        "mid/shapes.py": "box = 1\n",
    })
    bad = offending(import_graph(root), _TOY_LAYERS)
    assert set(bad) == {"pkg.mid -> pkg.mid.cad", "pkg.mid.cad -> pkg.mid"}


def test_checker_allows_siblings_imported_directly(tmp_path):
    root = _package(tmp_path, {
        "__init__.py": "",
        "mid/__init__.py": "from pkg.mid.cad import load\nfrom pkg.mid.shapes import box\n",
        "mid/cad.py": "from pkg.mid.shapes import box\nfrom pkg import low\n",
        "mid/shapes.py": "box = 1\n",
        "low.py": "",
        "top.py": "import pkg.mid.cad\n",
    })
    assert offending(import_graph(root), _TOY_LAYERS) == {}


def test_checker_finds_an_upward_edge_hidden_in_a_function(tmp_path):
    root = _package(tmp_path, {"__init__.py": "", "low.py": "def f():\n    import pkg.top\n", "top.py": ""})
    bad = offending(import_graph(root), _TOY_LAYERS)
    assert set(bad) == {"pkg.low -> pkg.top"}
    ((edge, why),) = bad["pkg.low -> pkg.top"]
    assert edge.line == 2 and "points up" in why


def test_checker_finds_a_circle_through_an_init_run_from_outside(tmp_path):
    files = {
        "__init__.py": "",
        "mid/__init__.py": "from pkg.mid.x import y\n",
        "mid/x.py": "y = 1\n",
        "mid/z.py": "import pkg.side\n",
        "side.py": "from pkg.mid.x import y\n",  # runs mid/__init__.py first
    }
    layers = (frozenset({""}), frozenset({"mid", "side"}))
    assert offending(import_graph(_package(tmp_path / "a", files)), layers) == {}
    files["mid/__init__.py"] += "from pkg.mid import z\n"
    bad = offending(import_graph(_package(tmp_path / "b", files)), layers)
    assert set(bad) == {"pkg.side -> pkg.mid", "pkg.mid -> pkg.mid.z", "pkg.mid.z -> pkg.side"}
    assert "importing pkg.mid.x runs pkg/mid/__init__.py" in bad["pkg.side -> pkg.mid"][0][0].where(tmp_path)


@pytest.mark.parametrize("edge", sorted(KNOWN_UNTIL_ISSUE_19_LANDS))
def test_known_edges_are_written_as_a_to_b(edge):
    a, arrow, b = edge.partition(" -> ")
    assert arrow and a.startswith(PACKAGE) and b.startswith(PACKAGE), edge
