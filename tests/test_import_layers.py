"""Import layers (issue 34): no import circle through the package facade, the experiment, the study or the CLI,
counting imports inside functions (a lazy import is still a circle); a stage's module never imports the
runner's glue (its code fingerprint would then be every stage's)."""

import ast
from pathlib import Path

import bslam

PKG = Path(bslam.__file__).resolve().parent

#: packages that must be in no circle (the others get theirs removed by their own issues)
NO_CIRCLES = ("bslam", "bslam._version", "bslam.experiment", "bslam.study", "bslam.cli")


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        parts = list(p.relative_to(PKG.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """``{module: bslam modules it imports anywhere}``: ``from bslam.x import y`` is ``bslam.x.y`` when that is a
    module, else ``bslam.x`` (``from bslam import __version__`` imports the package facade)."""
    def owner(name):
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    g = {m: set() for m in mods}
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rpartition(".")[0]
        for n in ast.walk(ast.parse(p.read_bytes())):
            names = []
            if isinstance(n, ast.Import):
                names = [a.name for a in n.names]
            elif isinstance(n, ast.ImportFrom):
                base = n.module or ""
                if n.level:
                    parts = pkg.split(".")
                    parts = parts[: len(parts) - (n.level - 1)]
                    base = ".".join(parts + ([n.module] if n.module else []))
                names = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in n.names]
            for name in names:
                t = owner(name) if name.startswith("bslam") else None
                if t is not None and t != m:
                    g[m].add(t)
    return g


def _circles(g: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components with more than one module (iterative Tarjan)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in g:
        if root in index:
            continue
        work = [(root, iter(sorted(g[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(g[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = set()
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.add(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(comp)
    return out


def _under(m: str, prefixes) -> bool:
    return any(m == p or m.startswith(p + ".") for p in prefixes if p != "bslam") or m == "bslam"


def test_the_checker_finds_a_lazy_circle():
    g = {"bslam": {"bslam.study"}, "bslam.study": {"bslam.x"}, "bslam.x": {"bslam"}, "bslam.y": set()}
    assert _circles(g) == [{"bslam", "bslam.study", "bslam.x"}]


def test_no_import_circle_through_the_facade_the_experiment_the_study_or_the_cli():
    bad = [sorted(c) for c in _circles(_graph(_modules())) if any(_under(m, NO_CIRCLES) for m in c)]
    assert bad == []


def test_stage_modules_do_not_import_the_runners_glue():
    from bslam.experiment.stage_table import GLUE

    glue = {g.removesuffix(".py").replace("/", ".") for g in GLUE}
    g = _graph(_modules())
    steps = [m for m in g if m.startswith("bslam.experiment.steps.")]
    assert len(steps) >= 9
    assert {m: sorted(g[m] & glue) for m in steps if g[m] & glue} == {}
