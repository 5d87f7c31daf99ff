"""The fusion package's shape: no import circle (lazy imports included), one declared list of the built-in
methods' modules, no module over 700 lines without a reason in its docstring."""

from __future__ import annotations

import ast
from pathlib import Path

import bslam.fusion
from bslam.fusion import method_names
from bslam.fusion.base import BUILTIN_METHOD_MODULES

_PKG = Path(bslam.fusion.__file__).parent


def _modules() -> dict[str, ast.Module]:
    out = {}
    for p in sorted(_PKG.glob("*.py")):
        name = "bslam.fusion" if p.stem == "__init__" else f"bslam.fusion.{p.stem}"
        out[name] = ast.parse(p.read_text())
    return out


def _imports(name: str, tree: ast.Module, known) -> set[str]:
    """Every ``bslam.fusion`` module ``name`` imports, at any depth (imports inside functions count).

    ``from P import m`` counts as an import of the module ``P.m`` where there is one, else of ``P``.
    """
    out = set()
    for n in ast.walk(tree):
        targets = []
        if isinstance(n, ast.Import):
            targets = [a.name for a in n.names]
        elif isinstance(n, ast.ImportFrom) and n.module:
            targets = [f"{n.module}.{a.name}" if f"{n.module}.{a.name}" in known else n.module for a in n.names]
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def _cycle(graph) -> list[str] | None:
    """One import circle of ``graph`` (module -> imported modules), or None."""
    state, stack = {}, []

    def visit(v):
        state[v] = 1
        stack.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                return stack[stack.index(w):] + [w]
            if w not in state and (c := visit(w)):
                return c
        state[v] = 2
        stack.pop()
        return None

    for v in sorted(graph):
        if v not in state and (c := visit(v)):
            return c
    return None


def test_no_import_circle_in_the_fusion_package():
    mods = _modules()
    graph = {m: _imports(m, t, mods) for m, t in mods.items()}
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))
    assert "bslam.fusion.smoother" not in graph["bslam.fusion.aware_ekf"]  # the smoother uses the filter, not back
    assert graph["bslam.fusion.base"] <= {"bslam.fusion.inputs"}  # the interface imports no filter


def _registers_at_import(tree: ast.Module) -> bool:
    for n in tree.body:
        calls = [c for c in ast.walk(n) if isinstance(c, ast.Call)] if not isinstance(
            n, (ast.FunctionDef, ast.ClassDef)) else []
        if any(isinstance(c.func, ast.Name) and c.func.id == "register_method" for c in calls):
            return True
    return False


def test_every_module_that_registers_a_method_is_declared():
    declared = {m for m, t in _modules().items() if _registers_at_import(t)}
    assert declared == set(BUILTIN_METHOD_MODULES)
    assert method_names() == ["aware_ekf", "aware_ekf_rts", "ca_ekf", "ca_ukf", "ctrv_ekf", "ctrv_ukf", "nonlinear",
                              "paper_kf", "paper_kf_numpy", "paper_kf_rts", "particle", "posegraph",
                              "posegraph_window"]


def test_no_fusion_module_over_700_lines_without_a_reason():
    for p in sorted(_PKG.glob("*.py")):
        n = len(p.read_text().splitlines())
        doc = ast.get_docstring(ast.parse(p.read_text())) or ""
        assert n <= 700 or "longer than 700 lines" in doc, f"{p.name}: {n} lines"
