"""The package's imports go one way: no module of torchsph imports, directly or through others,
a module that imports it back (function-level imports included: a lazy import only hides a loop).
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "torchsph"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, modules: set[str]) -> set[str]:
    """The torchsph modules that ``path`` imports anywhere in its code (``from . import x`` counts
    x when x is a module, else the package)."""
    name = module_name(path)
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([node.module] if node.module else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.add(sub if sub in modules else base)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return {m for m in found if m in modules and m != name}


def import_graph() -> dict[str, set[str]]:
    paths = [p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts]
    modules = {module_name(p) for p in paths}
    return {module_name(p): imports_of(p, modules) for p in paths}


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import loops: for each group of modules that reach one another (a strongly connected
    component with more than one module), one cycle through some of them, the first module
    repeated at the end. Empty when the imports go one way."""
    cycles, done = [], set()
    for start in sorted(graph):
        if start in done:
            continue
        # depth-first search for a path back to start
        stack, seen = [(start, [start])], {start}
        while stack:
            m, path = stack.pop()
            if start in graph[m]:
                cycles.append(path + [start])
                done.update(path)
                break
            for d in sorted(graph[m], reverse=True):
                if d not in seen:
                    seen.add(d)
                    stack.append((d, path + [d]))
    return cycles


def test_cycle_finder_finds_a_loop_and_accepts_a_tree():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"b", "c"}, "b": {"c"}, "c": set()}) == []


def test_import_graph_reads_relative_and_lazy_imports():
    graph = import_graph()
    assert "torchsph.solver" in graph["torchsph.runner"]  # from .solver import Solver
    assert "torchsph.errors" in graph["torchsph.config"]
    assert "torchsph.scenes" in graph["torchsph.configure"]


def test_package_has_no_import_cycles():
    cycles = find_cycles(import_graph())
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


@pytest.mark.parametrize("module", ["torchsph.errors", "torchsph.config", "torchsph.checkpoint", "torchsph.__main__"])
def test_module_imports_alone(module):
    """Each module imports in a fresh interpreter by itself (a cycle would surface as a partially
    initialised module); errors needs nothing but the standard library."""
    code = f"import sys, {module}; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=PACKAGE.parent)
    assert out.returncode == 0, out.stderr.strip().splitlines()[-1:]
    if module == "torchsph.errors":
        assert out.stdout.strip() == "False"
