"""The import graph of both packages: no cycles anywhere, and the layering rules of the code.

The graph is read from the source (``ast``), not by importing, so a cycle that happens to work
because of the order in which some ``__init__`` imports its modules is still a cycle. Every
``import`` statement counts, at module level or inside a function (a function-level import is
a cycle waiting for its first call), except those under ``if TYPE_CHECKING:``.

An edge ``X -> a.b.c`` is added for ``import a.b.c`` and ``from a.b.c import name``; ``from a.b
import c`` with ``c`` a module adds ``X -> a.b.c``. Importing ``a.b.c`` also runs the
``__init__`` of ``a`` and ``a.b`` unless they are already running, which they always are when
they enclose ``X`` itself: so an edge to every enclosing package of the target is added, except
the packages that enclose ``X``.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("drift_envs", "drift_policy", "drift_experiments")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            found[_module_name(path)] = path
    return found


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_nodes(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement outside ``if TYPE_CHECKING:`` blocks."""
    stack: list[ast.AST] = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _package_of(module: str, path: Path) -> str:
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def imported_modules(module: str, path: Path, known: dict[str, Path]) -> set[str]:
    """Fully qualified names of what ``module`` imports (any package, not only ours)."""
    tree = ast.parse(path.read_text(), str(path))
    targets: set[str] = set()
    for node in _import_nodes(tree):
        if isinstance(node, ast.Import):
            targets.update(alias.name for alias in node.names)
            continue
        base = node.module or ""
        if node.level:
            anchor = _package_of(module, path).split(".")
            anchor = anchor[: len(anchor) - (node.level - 1)]
            base = ".".join([*anchor, base] if base else anchor)
        for alias in node.names:
            candidate = f"{base}.{alias.name}"
            targets.add(candidate if candidate in known else base)
    return targets


def import_graph() -> dict[str, set[str]]:
    """Edges between our own modules, including the enclosing packages' ``__init__``."""
    known = _modules()
    graph: dict[str, set[str]] = {}
    for module, path in known.items():
        mine = module.split(".")
        own_packages = {".".join(mine[:i]) for i in range(1, len(mine) + 1)}
        if path.name != "__init__.py":
            own_packages.discard(module)
        edges: set[str] = set()
        for target in imported_modules(module, path, known):
            parts = target.split(".")
            for i in range(1, len(parts) + 1):
                prefix = ".".join(parts[:i])
                if prefix in known and prefix not in own_packages and prefix != module:
                    edges.add(prefix)
        graph[module] = edges
    return graph


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm, iterative; components of more than one module (our cycles)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    components.append(sorted(component))
    return components


def test_the_graph_sees_a_cycle_and_a_function_level_import(tmp_path: Path) -> None:
    """The reader itself: a two-module cycle made by a function-level import is found."""
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert strongly_connected(graph) == [["a", "b", "c"]]
    source = tmp_path / "m.py"
    source.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    import drift_envs.hidden\n"
        "def f():\n    from drift_envs import errors\n"
    )
    known = {"drift_envs.errors": source, "drift_envs": source}
    assert imported_modules("drift_envs.m", source, known) == {"typing", "drift_envs.errors"}


def test_no_import_cycles() -> None:
    cycles = strongly_connected(import_graph())
    assert cycles == [], f"import cycles: {cycles}"


# (importing module prefix, forbidden import prefix, why)
FORBIDDEN = [
    ("drift_policy", "drift_envs", "drift_policy works with any environment"),
    ("drift_policy", "drift_experiments", "the library knows nothing of the application"),
    ("drift_envs", "drift_experiments", "the library knows nothing of the application"),
    ("drift_envs", "drift_policy", "the environments do not need the policy side"),
    ("drift_envs", "torch", "the environments do not need torch"),
    ("drift_envs", "robosuite", "robosuite's tasks live in integrations/robosuite_drift"),
    ("drift_envs", "robosuite_drift", "robosuite's tasks live in integrations/robosuite_drift"),
    ("drift_policy", "robosuite", "drift_policy works with any environment"),
    ("drift_policy", "robosuite_drift", "drift_policy works with any environment"),
    ("drift_experiments", "robosuite", "the application reaches robosuite by robosuite_drift"),
    ("drift_envs.tasks", "drift_envs.experts", "tasks do not know their experts"),
    ("drift_envs.ik.backend", "mink", "the backend-neutral IK module is backend-neutral"),
    ("drift_envs.ik.backend", "placo", "the backend-neutral IK module is backend-neutral"),
    ("drift_envs.ik.backend", "drift_envs.ik.mink", "the backend-neutral IK module is neutral"),
    ("drift_policy.adapted", "drift_policy.modulation", "adapted/ is the adapters' shared leaf"),
    ("drift_policy.adapted", "drift_policy.lora", "adapted/ is the adapters' shared leaf"),
    ("drift_policy.adapted", "drift_policy.optim", "adapted/ is the adapters' shared leaf"),
    ("drift_policy.modulation", "drift_policy.lora", "the two adapters do not know each other"),
    ("drift_policy.lora", "drift_policy.modulation", "the two adapters do not know each other"),
    ("drift_policy.optim", "drift_policy.modulation", "the optimizer code knows no adapter"),
    ("drift_policy.optim", "drift_policy.lora", "the optimizer code knows no adapter"),
]

# (module, forbidden import prefix, why): also through our modules that it imports.
FORBIDDEN_TRANSITIVELY = [
    ("drift_envs.ik.placo_backend", "mink", "the placo backend loads without mink"),
    ("drift_experiments.settings", "torch", "a command line parses without torch"),
    ("drift_experiments.settings", "mujoco", "a command line parses without MuJoCo"),
    ("drift_experiments.settings", "robosuite_drift", "a command line parses without robosuite"),
]


def _starts(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


@pytest.mark.parametrize(("importer", "forbidden", "why"), FORBIDDEN)
def test_layering_rule(importer: str, forbidden: str, why: str) -> None:
    known = _modules()
    offenders = sorted(
        f"{module} imports {target}"
        for module, path in known.items()
        if _starts(module, importer)
        for target in imported_modules(module, path, known)
        if _starts(target, forbidden)
    )
    assert offenders == [], f"{why}: {offenders}"


@pytest.mark.parametrize(("start", "forbidden", "why"), FORBIDDEN_TRANSITIVELY)
def test_transitive_layering_rule(start: str, forbidden: str, why: str) -> None:
    known = _modules()
    graph = import_graph()
    seen, todo = {start}, [start]
    while todo:
        for target in graph[todo.pop()]:
            if target not in seen:
                seen.add(target)
                todo.append(target)
    offenders = sorted(
        f"{module} imports {target}"
        for module in seen
        for target in imported_modules(module, known[module], known)
        if _starts(target, forbidden)
    )
    assert offenders == [], f"{why}: {offenders}"
