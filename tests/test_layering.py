"""The house's plan, read from the source: who imports whom across the five product packages.

Every import counts, at the top of a module or inside a function, and importing `a.b.c` counts as
importing the packages `a` and `a.b` too (Python runs their `__init__` first). On that graph:
no circle anywhere; the floors of docs/ and DESIGN.md (crawler → trials → hal → firmware_protocol,
sim beside them importing nothing of ours); each servo family imports the shared servo layer and
never another family or its own emulator at load; and no product module grows past 800 lines.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("firmware_protocol", "hal", "sim", "trials", "crawler")
FAMILIES = ("hal.dynamixel", "hal.feetech", "hal.odrive")
MAX_LINES = 800


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The product module a dotted name lives in (`hal.robot.Spine` → `hal.robot`), or None."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str, *, top_level_only: bool = False) -> set[str]:
    path = MODULES[module]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()
    for node in nodes:
        names: list[str] = []
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*parts, *([node.module] if node.module else [])])
            names = [f"{base}.{a.name}" for a in node.names] + [base]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for name in names:
            target = _resolve(name)
            if target is None or target == module:
                continue
            found.add(target)
            parts = target.split(".")
            for i in range(1, len(parts)):  # the parents' __init__ run first
                parent = ".".join(parts[:i])
                if parent in MODULES and not module.startswith(parent + "."):
                    found.add(parent)
    return found


GRAPH = {m: _imports(m) for m in MODULES}


def test_the_graph_covers_every_package() -> None:
    assert {m.split(".")[0] for m in GRAPH} == set(PACKAGES)
    assert sum(len(v) for v in GRAPH.values()) > 100  # the reader sees the imports that are there


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles of `graph`: its strongly connected components of more than one module
    (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_circle_anywhere_in_the_product() -> None:
    assert circles(GRAPH) == []


def test_a_circle_planted_in_a_copy_of_the_graph_is_found() -> None:
    """The check sees a circle when there is one: hal.errors made to import hal.robot (which
    imports hal.errors) closes one."""
    graph = {k: set(v) for k, v in GRAPH.items()}
    graph["hal.errors"].add("hal.robot")
    assert any({"hal.errors", "hal.robot"} <= set(c) for c in circles(graph))


@pytest.mark.parametrize(
    ("package", "may_not_import"),
    [
        ("firmware_protocol", ("hal", "sim", "trials", "crawler")),
        ("hal", ("sim", "trials", "crawler")),
        ("sim", ("firmware_protocol", "hal", "trials", "crawler")),
        ("trials", ("sim", "crawler")),
    ],
)
def test_the_floors_are_kept(package: str, may_not_import: tuple[str, ...]) -> None:
    wrong = sorted(
        f"{m} -> {t}"
        for m, targets in GRAPH.items()
        if m.split(".")[0] == package
        for t in targets
        if t.split(".")[0] in may_not_import
    )
    assert wrong == []


@pytest.mark.parametrize("family", FAMILIES)
def test_a_family_imports_no_other_family_and_not_its_emulator_at_load(family: str) -> None:
    others = [f for f in FAMILIES if f != family]
    mine = [m for m in GRAPH if m == family or m.startswith(family + ".")]
    assert f"{family}.emulator" in mine
    for m in mine:
        assert not [t for t in GRAPH[m] if any(t == o or t.startswith(o + ".") for o in others)], m
    for m in (family, f"{family}.bus"):  # the declaration and the host side load without it
        assert f"{family}.emulator" not in _imports(m), m


def test_no_product_module_over_800_lines() -> None:
    sizes = {m: len(p.read_text(encoding="utf-8").splitlines()) for m, p in MODULES.items()}
    assert {m: n for m, n in sizes.items() if n > MAX_LINES} == {}
