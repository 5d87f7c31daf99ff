"""Content digests for cache keys: lossless canonical values, file bytes, source code, backend versions.

Every key bslam computes (a stage's, a render folder's settings hash, ``run_vo``'s resume check, a bake's)
is built from these, so two inputs that differ anywhere get different keys:

* :func:`canonical` writes a value as JSON without losing anything: floats exactly (``repr``, which
  round-trips), ints and bools apart, numpy arrays as dtype + shape + SHA-256 of their bytes (never their
  abbreviated ``str``), paths tagged as paths. An object it does not know raises ``TypeError`` (no
  ``default=str``: a ``repr`` may hide a difference, or change with the interpreter).
* :func:`file_digest` / :func:`files_digest`: SHA-256 of file bytes (cached per process by path, inode, size,
  modification and change time, so planning many variants reads each file once).
* :func:`code_fingerprint`: SHA-256 of the source files of some modules *and every bslam module they import*
  (found by reading their ``import`` statements, function-level ones included), so a change to a stage's code
  changes its key while ``bslam.__version__`` stays "0.1.0".
* :func:`package_versions_of`: installed versions (``importlib.metadata``, nothing imported).

Layer: beside :mod:`bslam.fsutil` (imports nothing of bslam but errors).
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np

__all__ = ["canonical", "digest", "file_digest", "files_digest", "code_fingerprint", "module_sources",
           "package_versions_of", "mitsuba_variant"]

_PKG_ROOT = Path(__file__).resolve().parent  # .../bslam


# ----------------------------------------------------------------------------- values

def _plain(o, where: str):
    """``o`` as plain JSON values, losslessly (see the module docstring)."""
    if o is None or isinstance(o, (bool, str)):
        return o
    if isinstance(o, int) and not isinstance(o, np.integer):
        return o
    if isinstance(o, float) and not isinstance(o, np.floating):
        if math.isfinite(o):
            return o  # json writes repr(o): the shortest string that reads back as the same double
        return {"__float__": repr(o)}  # nan, inf, -inf (JSON has none)
    if isinstance(o, (np.ndarray, np.generic)):
        a = np.asarray(o)
        if a.dtype == object:
            return {"__ndarray_object__": [_plain(v, f"{where}[{i}]") for i, v in enumerate(a.ravel().tolist())],
                    "shape": list(a.shape)}
        return {"__ndarray__": a.dtype.str, "shape": list(a.shape),
                "sha256": hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()}
    if isinstance(o, dict):
        out = {}
        for k, v in o.items():
            if not isinstance(k, str):
                raise TypeError(f"canonical: {where}: a dict key must be a string, got {type(k).__name__} {k!r}")
            out[k] = _plain(v, f"{where}.{k}")
        return out
    if isinstance(o, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(o)]
    if isinstance(o, Path):
        return {"__path__": str(o)}
    if isinstance(o, (bytes, bytearray)):
        return {"__bytes__": hashlib.sha256(bytes(o)).hexdigest()}
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return {"__dataclass__": f"{type(o).__module__}.{type(o).__qualname__}",
                **_plain({f.name: getattr(o, f.name) for f in dataclasses.fields(o)}, where)}
    raise TypeError(f"canonical: {where or 'value'}: cannot hash a {type(o).__module__}.{type(o).__qualname__} "
                    "losslessly (convert it to plain values, an array or a dataclass first)")


def canonical(obj) -> str:
    """Lossless canonical JSON of ``obj`` (sorted keys, no spaces); unknown objects raise ``TypeError``."""
    return json.dumps(_plain(obj, ""), sort_keys=True, separators=(",", ":"), allow_nan=False)


def digest(obj) -> str:
    """SHA-256 (hex) of :func:`canonical` ``(obj)``."""
    return hashlib.sha256(canonical(obj).encode()).hexdigest()


# ----------------------------------------------------------------------------- files

_FILE_CACHE: dict = {}


def file_digest(path) -> str:
    """SHA-256 (hex) of a file's bytes (cached per process by resolved path, inode, size, modification and change
    time)."""
    p = Path(path)
    st = p.stat()
    # the change time cannot be set back (os.utime sets the modification time only): a rewrite is always seen
    key = (str(p.resolve()), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    d = _FILE_CACHE.get(key)
    if d is None:
        h = hashlib.sha256()
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        d = _FILE_CACHE[key] = h.hexdigest()
    return d


def files_digest(paths, root=None) -> dict[str, str]:
    """``{name: SHA-256}`` of files; names relative to ``root`` (``../`` for files beside or above it, such as a
    world's shared textures), so keys do not change when a project folder moves or is checked out elsewhere;
    the resolved path only where no relative path exists (another drive)."""
    out = {}
    base = Path(root).resolve() if root is not None else None
    for p in paths:
        rp = Path(p).resolve()
        name = str(rp)
        if base is not None:
            try:
                name = Path(os.path.relpath(rp, base)).as_posix()
            except ValueError:
                pass
        out[name] = file_digest(rp)
    return out


# ----------------------------------------------------------------------------- code

_AST_CACHE: dict = {}


def _module_file(name: str) -> Path | None:
    """The source file of a bslam module name (``bslam.x.y`` -> ``bslam/x/y.py`` or ``bslam/x/y/__init__.py``)."""
    parts = name.split(".")
    if parts[0] != "bslam":
        return None
    base = _PKG_ROOT.joinpath(*parts[1:])
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    return None


def _imports(path: Path, modname: str) -> list[str]:
    """bslam module names imported anywhere in a source file (top level and inside functions)."""
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    hit = _AST_CACHE.get(key)
    if hit is not None:
        return hit
    tree = ast.parse(path.read_bytes(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    pkg = modname if is_pkg else modname.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            subs = [f"{mod}.{a.name}" for a in node.names if _module_file(f"{mod}.{a.name}") is not None]
            out += subs  # `from bslam.x import y` with y a module: y's file
            if len(subs) < len(node.names):  # names defined by (or re-exported from) bslam.x itself
                out.append(mod)
    out = [m for m in out if m.startswith("bslam.")]
    _AST_CACHE[key] = out
    return out


def module_sources(modules) -> list[Path]:
    """Source files of ``modules`` (bslam module names) and of every bslam module they import, transitively.

    A module's package ``__init__`` files are not added for being parents (only when imported by name), and
    ``bslam/__init__.py`` itself is never followed: it is a facade whose functions import the runner and the
    study (so every stage's code would be the whole package); what it imports at its top level (errors, camera,
    trajectory) the modules that use it import by name.
    """
    seen: dict[str, Path] = {}
    todo = list(modules)
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        f = _module_file(m)
        if f is None:
            if m.startswith("bslam.") and _module_file(m.rpartition(".")[0]) is not None:
                continue  # `from bslam.x import name`: a name, not a module
            if m.startswith("bslam"):
                raise ValueError(f"code_fingerprint: no source file for module {m!r}")
            continue
        seen[m] = f
        todo += [n for n in _imports(f, m) if n not in seen]
    return sorted(set(seen.values()))


def code_fingerprint(modules) -> str:
    """SHA-256 (hex) over the relative paths and bytes of :func:`module_sources` ``(modules)``."""
    h = hashlib.sha256()
    for f in module_sources(modules):
        h.update(f.relative_to(_PKG_ROOT.parent).as_posix().encode() + b"\0")
        h.update(bytes.fromhex(file_digest(f)))
    return h.hexdigest()


# ----------------------------------------------------------------------------- backends

def package_versions_of(names) -> dict[str, str | None]:
    """``{distribution: installed version or None}`` (read from the metadata; nothing is imported)."""
    from importlib import metadata

    out = {}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            out[n] = None
    return out


_VARIANT_CACHE: dict = {}


def mitsuba_variant() -> str:
    """The Mitsuba variant a render in this process uses: the one chosen already (:mod:`bslam.backend`), else
    the one it would choose (:func:`bslam.backend.detect`, which imports nothing heavy; cached per
    ``BSLAM_VARIANT`` value)."""
    import os

    from bslam import backend

    if backend._CHOSEN is not None:
        return backend._CHOSEN.variant
    force = os.environ.get("BSLAM_VARIANT") or ""
    if force not in _VARIANT_CACHE:
        _VARIANT_CACHE[force] = backend.detect().variant
    return _VARIANT_CACHE[force]
