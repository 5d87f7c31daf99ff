"""Load a benchmark or script of the repository as a module (they are files, not a package)."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_script(relpath: str, name: str | None = None):
    """The module of ``ROOT / relpath`` (e.g. ``benchmarks/vo.py``), executed once per call."""
    path = ROOT / relpath
    spec = importlib.util.spec_from_file_location(name or "script_" + path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
