"""The package's shape, checked: no import circle (an import inside a function counts), rooms that import only
downwards in the order the README's architecture section gives, heavy libraries only where they belong, and no
module over 700 lines without a reason in its docstring."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "bslam"
MAX_LINES = 700
#: the phrase a long module's docstring uses to say why it is long
LONG_REASON = "Longer than 700 lines because"


def _modules(pkg: Path = PKG) -> dict[str, Path]:
    mods = {}
    for p in sorted(pkg.rglob("*.py")):
        parts = list(p.relative_to(pkg.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = p
    return mods


def _imports(mod: str, path: Path) -> list[tuple[str, int]]:
    """Every ``bslam``/third-party module ``mod`` imports, anywhere in the file (inside functions too), with the
    line; ``from package import name`` yields ``package.name`` (resolved to a module by the caller)."""
    pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    out = []
    for n in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(n, ast.Import):
            out += [(a.name, n.lineno) for a in n.names]
        elif isinstance(n, ast.ImportFrom):
            if n.level:
                base = pkg.split(".")
                base = base[: len(base) - (n.level - 1)]
                full = ".".join(base + ([n.module] if n.module else []))
            else:
                full = n.module or ""
            out += [(f"{full}.{a.name}", n.lineno) for a in n.names]
    return out


def _resolve(name: str, mods) -> str | None:
    while name:
        if name in mods:
            return name
        name = name.rsplit(".", 1)[0] if "." in name else ""
    return None


def import_graph(pkg: Path = PKG) -> dict[str, dict[str, int]]:
    """``{module: {imported bslam module: line}}`` over the whole package."""
    mods = _modules(pkg)
    graph = {m: {} for m in mods}
    for m, p in mods.items():
        for name, line in _imports(m, p):
            if name.split(".")[0] != "bslam":
                continue
            t = _resolve(name, mods)
            if t is not None and t != m:
                graph[m].setdefault(t, line)
    return graph


def strongly_connected(graph: dict[str, set | dict]) -> list[list[str]]:
    """The strongly connected components with more than one node (Tarjan's algorithm, iterative)."""
    index, low, on, stack, comps = {}, {}, set(), [], []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(graph[root]))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(graph[w])))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        comps.append(sorted(comp))
    return comps


def room(mod: str) -> str:
    """The top-level room of a module: ``bslam.fusion.paper_kf`` -> ``fusion``; the package itself -> ``bslam``."""
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else "bslam"


def room_graph(graph) -> dict[str, dict[str, tuple[str, str, int]]]:
    """``{room: {room it imports: (an importing module, the imported module, line)}}``."""
    out: dict[str, dict] = {}
    for m, deps in graph.items():
        out.setdefault(room(m), {})
        for t, line in deps.items():
            if room(t) != room(m):
                out[room(m)].setdefault(room(t), (m, t, line))
    return out


def readme_layers() -> list[list[str]]:
    """The layers the README's architecture section lists, bottom first: lines ``N. `room`, `room` — ...``
    between ``<!-- layers -->`` and ``<!-- /layers -->``."""
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- layers -->(.*?)<!-- /layers -->", text, re.S)
    assert m, "README.md has no <!-- layers --> ... <!-- /layers --> block"
    layers = []
    for line in m.group(1).splitlines():
        lm = re.match(r"\s*\d+\.\s+(.*?)\s+—", line)
        if lm:
            layers.append(re.findall(r"`([A-Za-z_]+)/?`", lm.group(1)))
    return layers


def test_the_import_graph_sees_imports_inside_functions(tmp_path):
    pkg = tmp_path / "bslam"
    (pkg / "a").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a" / "__init__.py").write_text("")
    (pkg / "a" / "x.py").write_text("from bslam.b import y\n")
    (pkg / "b.py").write_text("def f():\n    from bslam.a import x\n")
    g = import_graph(pkg)
    assert g["bslam.a.x"] == {"bslam.b": 1} and g["bslam.b"] == {"bslam.a.x": 2}
    assert strongly_connected(g) == [["bslam.a.x", "bslam.b"]]


def test_no_import_circle_in_the_package():
    comps = strongly_connected(import_graph())
    g = import_graph()
    detail = [" -> ".join(c) + "  (" + "; ".join(f"{a} imports {b} at line {g[a][b]}" for a in c for b in c
                                                  if b in g[a]) + ")" for c in comps]
    assert not comps, "import circles:\n" + "\n".join(detail)


def test_rooms_import_only_downwards_in_the_readme_order():
    layers = readme_layers()
    level = {r: i for i, rooms in enumerate(layers) for r in rooms}
    rooms = room_graph(import_graph())
    missing = sorted(set(rooms) - set(level))
    assert not missing, f"rooms the README's layer list leaves out: {missing}"
    assert not sorted(set(level) - set(rooms)), f"README names rooms that do not exist: {sorted(set(level) - set(rooms))}"
    bad = [f"{a} (layer {level[a] + 1}) imports {b} (layer {level[b] + 1}): {m} -> {t} line {line}"
           for a, deps in rooms.items() for b, (m, t, line) in deps.items() if level[b] > level[a]]
    assert not bad, "upward imports:\n" + "\n".join(sorted(bad))
    same = {a: {b for b in deps if level[b] == level[a]} for a, deps in rooms.items()}
    assert not strongly_connected(same), f"rooms of one layer import each other: {strongly_connected(same)}"


@pytest.mark.parametrize("lib, allowed", [
    ("rerun", {"viz"}),
    ("mitsuba", {"backend", "scenes", "render", "effects"}),
    ("drjit", {"backend", "scenes", "render", "effects"}),
    ("ray", {"study"}),
])
def test_heavy_libraries_are_imported_only_where_they_belong(lib, allowed):
    bad = [f"{m} line {line}" for m, p in _modules().items() for name, line in _imports(m, p)
           if name.split(".")[0] == lib and room(m) not in allowed]
    assert not bad, f"{lib} imported outside {sorted(allowed)}: {bad}"


def test_no_module_over_700_lines_without_a_reason():
    bad = []
    for p in _modules().values():
        n = len(p.read_text().splitlines())
        if n > MAX_LINES:
            doc = ast.get_docstring(ast.parse(p.read_text())) or ""
            if LONG_REASON not in doc:
                bad.append(f"{p.relative_to(ROOT)} ({n} lines)")
    assert not bad, f"over {MAX_LINES} lines without '{LONG_REASON} ...' in the docstring: {bad}"


def test_directions_inside_rooms():
    """The smoother uses the filters, never the reverse; the fusion interface imports no filter; a stage's module
    never imports the runner's glue (its code fingerprint, and so its key, would then be every stage's); dataset
    writers never import the VO."""
    from bslam.experiment.stage_table import GLUE

    g = import_graph()
    assert "bslam.fusion.smoother" not in g["bslam.fusion.aware_ekf"]
    assert {t for t in g["bslam.fusion.base"] if t.startswith("bslam.fusion")} <= {"bslam.fusion.inputs"}
    glue = {p.removesuffix(".py").replace("/", ".") for p in GLUE}
    steps = [m for m in g if m.startswith("bslam.experiment.steps.")]
    assert len(steps) >= 9
    assert {m: sorted(set(g[m]) & glue) for m in steps if set(g[m]) & glue} == {}
    assert not [m for m in g if m.startswith("bslam.datasets") and any(t.startswith("bslam.dso") for t in g[m])]
