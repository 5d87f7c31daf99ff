"""The fusion package's registry: one declared list of the built-in methods' modules (its import circles and module
sizes are checked with the whole package's in ``test_architecture.py``)."""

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
