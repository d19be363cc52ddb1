"""The race-car and lane-change examples have no import circles (issue 17, item 4): every
module imports alone in a fresh interpreter, and the graph of imports between the modules
of one example (module level and inside functions) has no cycle."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import l4acados.examples

EXAMPLES = Path(l4acados.examples.__file__).parent
PACKAGES = ("race_car", "lane_change")


def _modules(package: str) -> list[str]:
    return sorted(p.stem for p in (EXAMPLES / package).glob("*.py") if p.stem != "__init__")


def _imports(package: str, module: str) -> set[str]:
    """Sibling modules that ``module`` imports anywhere (module level or in functions)."""
    prefix = f"l4acados.examples.{package}"
    tree = ast.parse((EXAMPLES / package / f"{module}.py").read_text())
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from . import x / from .x import y
                base = node.module or ""
                names = [base] if base else [a.name for a in node.names]
            elif node.module == prefix:
                names = [a.name for a in node.names]
            elif node.module and node.module.startswith(prefix + "."):
                names = [node.module[len(prefix) + 1:]]
            else:
                continue
        elif isinstance(node, ast.Import):
            names = [a.name[len(prefix) + 1:] for a in node.names
                     if a.name.startswith(prefix + ".")]
        else:
            continue
        found.update(n.split(".")[0] for n in names)
    return found & set(_modules(package))


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of ``graph`` as a path ``[a, b, ..., a]``, or ``None``."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)) is not None:
            return found
    return None


def test_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_circle(package):
    graph = {m: _imports(package, m) for m in _modules(package)}
    assert "experiment" in graph["simulate"] and "experiment" in graph["tasks"]
    assert _cycle(graph) is None, f"import circle in {package}: {_cycle(graph)}"


@pytest.mark.parametrize("module", [f"{p}.{m}" for p in PACKAGES for m in _modules(p)])
def test_module_imports_alone(module):
    name = f"l4acados.examples.{module}"
    out = subprocess.run([sys.executable, "-c", f"import {name}"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
