"""No import cycles between the modules of our packages.

Data flows one way (environment -> expert -> data -> agent -> protocol -> tracking -> report), so
no module may, directly or through others, import itself. The walk reads the source (AST), so it
sees module-level and function-level imports alike, and ``importlib.import_module("name")`` with a
literal name, which is an import by another spelling.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("benchmark", "baselines", "skill", "studies", "reports")

Graph = dict[str, set[str]]


def module_files(root: Path, packages: Iterable[str]) -> dict[str, Path]:
    """Dotted module name -> source file, for every .py file of ``packages`` under ``root``."""
    modules = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _imported_names(tree: ast.AST, module: str, is_package: bool) -> Iterator[tuple[str, ...]]:
    """Every import in ``module``'s source, anywhere in the file, as the dotted names it may
    mean, most specific first: ``from a import b`` is ("a.b", "a") (module b of package a, or a
    name defined in a)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from ((alias.name,) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _absolute_base(node, module, is_package)
            yield from ((f"{base}.{alias.name}", base) for alias in node.names)
        elif _is_import_module_call(node):
            yield (node.args[0].value,)  # type: ignore[attr-defined]


def _absolute_base(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    # A package's own name is the anchor of `from . import x`; a plain module's is its parent.
    anchor = module.split(".") if is_package else module.split(".")[:-1]
    anchor = anchor[: len(anchor) - (node.level - 1)]
    return ".".join([*anchor, *([node.module] if node.module else [])])


def _is_import_module_call(node: ast.AST) -> bool:
    if not isinstance(node, ast.Call) or not node.args:
        return False
    function = node.func
    name = function.attr if isinstance(function, ast.Attribute) else getattr(function, "id", "")
    first = node.args[0]
    return name == "import_module" and isinstance(first, ast.Constant) and isinstance(
        first.value, str)


def import_graph(root: Path, packages: Iterable[str]) -> Graph:
    """Module -> the modules of ``packages`` it imports (names outside them are dropped).

    Importing ``a.b`` runs ``a/__init__.py`` first, but that edge is left out, as tools such as
    import-linter do: otherwise every package whose ``__init__`` re-exports a submodule would be
    a cycle with it."""
    files = module_files(root, packages)
    graph: Graph = {}
    for module, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        imports = _imported_names(tree, module, path.name == "__init__.py")
        targets = (next((name for name in names if name in files), None) for names in imports)
        graph[module] = {target for target in targets if target and target != module}
    return graph


def strongly_connected(graph: Graph) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one module, each sorted."""
    index: dict[str, int] = {}
    lowest: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(module: str) -> None:
        index[module] = lowest[module] = len(index)
        stack.append(module)
        on_stack.add(module)
        for target in sorted(graph.get(module, ())):
            if target not in index:
                visit(target)
                lowest[module] = min(lowest[module], lowest[target])
            elif target in on_stack:
                lowest[module] = min(lowest[module], index[target])
        if lowest[module] == index[module]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == module:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for module in sorted(graph):
        if module not in index:
            visit(module)
    return sorted(components)


def shortest_cycle(graph: Graph, members: set[str], start: str) -> list[str]:
    """A shortest cycle through ``start`` inside ``members``, as a path that ends where it
    starts (breadth-first)."""
    previous: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following = []
        for module in frontier:
            for target in sorted(graph[module] & members):
                if target == start:
                    path = [module]
                    while path[-1] != start:
                        path.append(previous[path[-1]])
                    return [*reversed(path), start]
                if target not in previous:
                    previous[target] = module
                    following.append(target)
        frontier = following
    raise AssertionError(f"{start} is on no cycle inside {sorted(members)}")


def describe_cycles(graph: Graph) -> list[str]:
    """The shortest cycle through each module that is on one, each cycle once, written from its
    alphabetically first module."""
    cycles = set()
    for component in strongly_connected(graph):
        for start in component:
            cycle = shortest_cycle(graph, set(component), start)[:-1]
            first = cycle.index(min(cycle))
            rotated = cycle[first:] + cycle[:first]
            cycles.add(" -> ".join([*rotated, rotated[0]]))
    return sorted(cycles)


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_walker_sees_function_level_relative_and_import_module_cycles(tmp_path: Path):
    _write(tmp_path, {
        "pkg/__init__.py": "from pkg import low\nVALUE = 1\n",
        "pkg/low.py": "import os\n",
        "pkg/a.py": "def late():\n    from .b import thing\n",
        "pkg/b.py": "import pkg.c\nthing = 1\n",
        "pkg/c.py": "import importlib\nimportlib.import_module('pkg.a')\n",
        "pkg/sub/__init__.py": "from . import leaf\nNAME = 2\n",
        "pkg/sub/leaf.py": "from .. import low\nfrom ..sub import NAME\nfrom pkg import VALUE\n",
    })
    graph = import_graph(tmp_path, ["pkg"])
    assert graph["pkg"] == {"pkg.low"}
    assert graph["pkg.sub"] == {"pkg.sub.leaf"}
    assert graph["pkg.sub.leaf"] == {"pkg", "pkg.low", "pkg.sub"}
    assert describe_cycles(graph) == [
        "pkg.a -> pkg.b -> pkg.c -> pkg.a",
        "pkg.sub -> pkg.sub.leaf -> pkg.sub",
    ]


def test_the_real_graph_holds_the_packages_known_imports():
    graph = import_graph(ROOT, PACKAGES)
    assert set(PACKAGES) <= set(graph)
    assert "benchmark.agents" in graph["baselines.cpv"]
    assert "benchmark.runner" in graph["benchmark.cli"]


def test_no_import_cycles_between_our_modules():
    cycles = describe_cycles(import_graph(ROOT, PACKAGES))
    if cycles:
        pytest.fail("import cycles:\n" + "\n".join(cycles), pytrace=False)
