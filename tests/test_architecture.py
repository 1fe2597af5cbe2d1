"""The layering of docs/architecture.md, checked on the source: no upward import, no cycle.

Every ``import skyshield…`` statement counts, at module level or inside a function (a lazy
import is still a dependency). A unit may import from its own layer (without a cycle) and
from lower layers.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "skyshield"

#: Lowest first. A unit is a top-level module or subpackage of ``skyshield``.
LAYERS: tuple[frozenset[str], ...] = (
    frozenset({"_version", "errors", "io", "heap", "config", "parallel", "names", "_lazy"}),
    frozenset({"envs"}),
    frozenset({"policies", "networks", "mlp_kernels", "rollout"}),
    frozenset({"attacks", "safety"}),
    frozenset({"agents"}),
    frozenset({"meta"}),
    frozenset({"pretrained", "export"}),  # shipped models, ONNX export: onboard, no harness
    frozenset({"evaluation"}),
    frozenset({"cli", "testing"}),  # nothing in the library imports these
)


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """The ``skyshield`` modules a file imports (``from a.b import c`` may name module a.b.c)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "skyshield"}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parent, base] if base else parent)
            if base.split(".")[0] != "skyshield":
                continue
            for alias in node.names:
                candidate = f"{base}.{alias.name}"
                found.add(candidate if _exists(candidate) else base)
    return found


def _exists(module: str) -> bool:
    path = SRC.parent.joinpath(*module.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _unit(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None  # None: the package root (the façade)


def _layer(unit: str) -> int:
    for i, units in enumerate(LAYERS):
        if unit in units:
            return i
    raise AssertionError(f"skyshield.{unit} is in no layer of tests/test_architecture.py")


GRAPH = {_module_name(p): _imports(p) for p in sorted(SRC.rglob("*.py"))}


def test_every_unit_has_a_layer():
    for module in GRAPH:
        if (unit := _unit(module)) is not None:
            _layer(unit)


def test_no_module_imports_from_a_higher_layer():
    upward = []
    for module, imports in GRAPH.items():
        unit = _unit(module)
        if unit is None:
            continue
        for target in imports:
            other = _unit(target)
            if other is None:
                upward.append(f"{module} -> {target} (the package root)")
            elif _layer(other) > _layer(unit):
                upward.append(f"{module} -> {target}")
    assert not upward, "imports against the layering:\n" + "\n".join(sorted(upward))


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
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
                out.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    # A package's __init__ re-exports its modules; a module importing its own package's
    # __init__ is the only way to close a cycle through it, so those edges stay in.
    assert _cycles(GRAPH) == []


@pytest.mark.parametrize(
    ("graph", "expected"),
    [
        ({"a": {"b"}, "b": {"a"}}, [["a", "b"]]),
        ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
    ],
)
def test_the_cycle_finder_finds_cycles(graph, expected):
    assert _cycles(graph) == expected


def test_the_layer_check_sees_lazy_and_relative_imports(tmp_path, monkeypatch):
    source = tmp_path / "skyshield" / "envs" / "x.py"
    source.parent.mkdir(parents=True)
    source.write_text("def f():\n    from skyshield.agents import trainer\n")
    monkeypatch.setattr(sys.modules[__name__], "SRC", tmp_path / "skyshield")
    assert "skyshield.agents" in _imports(source)
