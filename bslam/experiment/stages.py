"""Stage bookkeeping: hashes of stage inputs, manifests, and the "redo or reuse" decision.

Each stage writes ``stages/<name>.json`` *after* all its outputs::

    {"stage": "fusion", "hash": "<sha256 of its inputs>", "inputs": {...}, "outputs": [...],
     "started": "...", "finished": "...", "wall_s": 1.23, "bslam": "0.1.0"}

A stage is reused when that manifest exists, its hash equals the hash of the current inputs, and
every listed output exists. Otherwise it runs again; a stage whose previous *started* hash
(``stages/<name>.started``) or manifest hash differs from the current one first moves its outputs of those
other inputs to ``superseded/<name>/<old hash>/`` (never deleted: a long render of older code or settings stays
the user's), so an interrupted stage with unchanged inputs resumes (e.g. the renderer keeps the frames it
finished) and one with changed inputs starts clean. The hash itself is computed from the stage table
(:mod:`bslam.experiment.stage_table`).

A :class:`StageStore` shares stage outputs between run folders (a study's variants): an entry
``STORE/<stage>/<hash>/`` holds one stage's outputs under their run-folder paths and its ``manifest.json``
(written last, so an entry without it is unfinished). Folders a stage writes into (the top-level folder of
an output such as ``sequence/times.txt``) live in the entry and the run folder links to them, so an
interrupted stage resumes inside the store; files are copied into the entry when the stage finishes, and
out of it into a run folder whose stage has the same hash.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
from pathlib import Path

from bslam._version import __version__
from bslam.fsutil import atomic_write_json

__all__ = ["STAGES", "StageBook", "StageStore", "SUPERSEDED_DIR"]

#: Stage order. Each stage's inputs include the hashes of the stages it reads.
STAGES = ("trajectory", "render", "vo", "gnss", "imu", "export", "fusion", "evaluation", "logging")


#: where a run folder keeps the outputs of a stage's earlier inputs (``superseded/<stage>/<hash>/``)
SUPERSEDED_DIR = "superseded"


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


class StageBook:
    """Manifests of one run folder (``RUN/stages``)."""

    def __init__(self, run_dir):
        self.run_dir = Path(run_dir)
        self.dir = self.run_dir / "stages"

    def manifest(self, stage: str) -> dict | None:
        p = self.dir / f"{stage}.json"
        if not p.is_file():
            return None
        try:
            return json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            return None

    def is_done(self, stage: str, h: str) -> bool:
        m = self.manifest(stage)
        if not m or m.get("hash") != h:
            return False
        return all((self.run_dir / o).exists() for o in m.get("outputs", []))

    def begin(self, stage: str, h: str, outputs_to_clear: list[str], fresh: bool = False) -> Path | None:
        """Mark a stage as started. When the last start or the manifest had other inputs, or ``fresh`` (a forced
        stage: it must not resume from outputs of the same inputs either), the outputs are moved to
        ``superseded/<stage>/<hash>/`` (returned; None when nothing moved), never deleted; a link to a
        stage-store folder is only unlinked (the store keeps the entry of the other hash)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        started = self.dir / f"{stage}.started"
        prev = started.read_text().strip() if started.is_file() else None
        man = self.manifest(stage)
        stale = (prev is not None and prev != h) or (man is not None and man.get("hash") != h)
        moved = None
        if stale or fresh:
            old = (man.get("hash") if man is not None and man.get("hash") != h else None) or prev or "unknown"
            if not stale:
                old = h
            moved = self.set_aside(stage, str(old), outputs_to_clear)
        (self.dir / f"{stage}.json").unlink(missing_ok=True)
        started.write_text(h + "\n")
        self._t0 = _now()
        return moved

    def set_aside(self, stage: str, old: str, outputs: list[str], copies_of: Path | None = None) -> Path | None:
        """Move a stage's ``outputs`` (run-folder paths) to ``superseded/<stage>/<old[:16]>/`` (returned; None when
        none was there). A link into a stage store is only unlinked. ``copies_of``: a stage-store entry these
        outputs are copies of (it is kept until their stage ran again): they are removed instead of moved."""
        moved = None
        for rel in outputs:
            p = self.run_dir / rel
            if p.is_symlink():  # a folder in a stage store: the entry of the other hash stays
                p.unlink()
            elif p.exists():
                if copies_of is not None and (copies_of / rel).exists():
                    _remove(p)
                    continue
                if moved is None:
                    moved = _fresh_dir(self.run_dir / SUPERSEDED_DIR / stage / old[:16])
                dst = moved / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(p, dst)
        return moved

    def finish(self, stage: str, h: str, inputs: dict, outputs: list[str], wall_s: float, extra=None) -> None:
        atomic_write_json(self.dir / f"{stage}.json", {
            "stage": stage, "hash": h, "inputs": inputs, "outputs": outputs, "started": getattr(self, "_t0", None),
            "finished": _now(), "wall_s": round(float(wall_s), 3), "bslam": __version__, **(extra or {})})


def _fresh_dir(base: Path) -> Path:
    """``base``, or ``base-2``, ``base-3`` ... : the first that does not exist yet (created)."""
    p, i = base, 1
    while p.exists():
        i += 1
        p = base.with_name(f"{base.name}-{i}")
    p.mkdir(parents=True)
    return p


def _remove(p: Path) -> None:
    if p.is_symlink() or p.is_file():
        p.unlink()
    elif p.is_dir():
        shutil.rmtree(p)


def _copy_atomic(src: Path, dst: Path) -> None:
    """Copy a file or a folder to ``dst`` through a temporary sibling and one rename (never half there)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.parent / f".{dst.name}.{os.getpid()}.tmp"
    _remove(tmp)
    if src.is_dir():
        shutil.copytree(src, tmp, symlinks=False)
    else:
        shutil.copy2(src, tmp)
    if dst.is_dir() and not dst.is_symlink():
        shutil.rmtree(dst)
    os.replace(tmp, dst)


def _link_dirs(outputs: list[str]) -> list[str]:
    """The folders a stage writes into: top-level components of outputs below a folder."""
    out = []
    for o in outputs:
        parts = Path(o).parts
        if len(parts) > 1 and parts[0] not in out:
            out.append(parts[0])
    return out


class StageStore:
    """A content-addressed store of stage outputs shared by run folders (``STORE/<stage>/<hash>/``).

    :meth:`prepare` (before a stage runs) links the folders the stage writes into to the entry,
    :meth:`publish` (after it finished) copies its files into the entry and writes the entry's manifest;
    :meth:`fetch` materialises a finished entry in a run folder (links and copies, plus the run's
    ``stages/<stage>.json``), so the run folder then reads as if the stage had run there.
    """

    def __init__(self, root):
        self.root = Path(root)

    def entry(self, stage: str, h: str) -> Path:
        return self.root / stage / h

    def manifest(self, stage: str, h: str) -> dict | None:
        p = self.entry(stage, h) / "manifest.json"
        try:
            return json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            return None

    def has(self, stage: str, h: str) -> bool:
        """Whether the entry is finished (manifest written) and holds every path it lists."""
        m = self.manifest(stage, h)
        if not m or m.get("hash") != h:
            return False
        e = self.entry(stage, h)
        return all((e / rel).exists() for rel in m.get("paths", {}))

    def prepare(self, stage: str, h: str, run_dir, outputs: list[str]) -> None:
        """Point the run folder's stage folders at the entry (created); a real folder there moves in when the
        entry's is still empty (an interrupted stage of the same inputs keeps its work)."""
        run_dir = Path(run_dir)
        e = self.entry(stage, h)
        for d in _link_dirs(outputs):
            target = e / d
            link = run_dir / d
            if link.is_symlink():
                if link.resolve() == target.resolve():
                    target.mkdir(parents=True, exist_ok=True)  # the entry may have been removed (--force)
                    continue
                link.unlink()
            elif link.is_dir():
                if not target.exists() or not any(target.iterdir()):
                    target.parent.mkdir(parents=True, exist_ok=True)
                    if target.exists():
                        target.rmdir()
                    shutil.move(str(link), str(target))
                else:
                    shutil.rmtree(link)
            elif link.exists():
                link.unlink()
            target.mkdir(parents=True, exist_ok=True)
            link.parent.mkdir(parents=True, exist_ok=True)
            os.symlink(os.path.relpath(target, link.parent), link, target_is_directory=True)

    def publish(self, stage: str, h: str, run_dir, outputs: list[str], clear: list[str], manifest: dict) -> None:
        """Copy a finished stage's files into the entry and write its manifest (last)."""
        run_dir = Path(run_dir)
        e = self.entry(stage, h)
        links = _link_dirs(outputs)
        paths = {d: "link" for d in links}
        for rel in dict.fromkeys(list(outputs) + list(clear)):
            if Path(rel).parts[0] in links:
                continue
            src = run_dir / rel
            if src.exists():
                _copy_atomic(src, e / rel)
                paths[rel] = "copy"
        atomic_write_json(e / "manifest.json", {**manifest, "paths": paths})

    def fetch(self, stage: str, h: str, run_dir) -> dict | None:
        """Materialise a finished entry in ``run_dir``; returns its manifest, or ``None`` when there is none."""
        if not self.has(stage, h):
            return None
        run_dir = Path(run_dir)
        m = self.manifest(stage, h)
        e = self.entry(stage, h)
        for rel, kind in m["paths"].items():
            dst = run_dir / rel
            if kind == "link":
                if dst.is_symlink() and dst.resolve() == (e / rel).resolve():
                    continue
                _remove(dst)
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.symlink(os.path.relpath(e / rel, dst.parent), dst, target_is_directory=True)
            else:
                _copy_atomic(e / rel, dst)
        book = StageBook(run_dir)
        book.dir.mkdir(parents=True, exist_ok=True)
        man = {k: v for k, v in m.items() if k != "paths"}
        atomic_write_json(book.dir / f"{stage}.json", {**man, "from_store": str(e)})
        (book.dir / f"{stage}.started").write_text(h + "\n")
        return m
