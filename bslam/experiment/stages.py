"""Stage bookkeeping: hashes of stage inputs, manifests, and the "redo or reuse" decision.

Each stage writes ``stages/<name>.json`` *after* all its outputs::

    {"stage": "fusion", "hash": "<sha256 of its inputs>", "inputs": {...}, "outputs": [...],
     "started": "...", "finished": "...", "wall_s": 1.23, "bslam": "0.1.0"}

A stage is reused when that manifest exists, its hash equals the hash of the current inputs, and
every listed output exists. Otherwise it runs again; a stage whose previous *started* hash
(``stages/<name>.started``) differs from the current one first removes its stale outputs, so an
interrupted stage with unchanged inputs resumes (e.g. the renderer keeps the frames it finished).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import shutil
from pathlib import Path

from bslam import __version__
from bslam.fsutil import atomic_write_json

__all__ = ["STAGES", "stage_hash", "file_digest", "StageBook"]

#: Stage order. Each stage's inputs include the hashes of the stages it reads.
STAGES = ("trajectory", "render", "vo", "gnss", "imu", "export", "fusion", "evaluation", "logging")


def _canon(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def stage_hash(stage: str, inputs: dict) -> str:
    """SHA-256 of a stage's name, the bslam version and its (JSON-able) inputs."""
    return hashlib.sha256(_canon({"stage": stage, "bslam": __version__, "inputs": inputs}).encode()).hexdigest()


def file_digest(path) -> str:
    """SHA-256 of a file's bytes (for input files named in the config)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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

    def begin(self, stage: str, h: str, outputs_to_clear: list[str]) -> None:
        """Mark a stage as started; remove stale outputs when the last start had other inputs."""
        self.dir.mkdir(parents=True, exist_ok=True)
        started = self.dir / f"{stage}.started"
        prev = started.read_text().strip() if started.is_file() else None
        man = self.manifest(stage)
        stale = (prev is not None and prev != h) or (man is not None and man.get("hash") != h)
        if stale:
            for rel in outputs_to_clear:
                p = self.run_dir / rel
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        (self.dir / f"{stage}.json").unlink(missing_ok=True)
        started.write_text(h + "\n")
        self._t0 = _now()

    def finish(self, stage: str, h: str, inputs: dict, outputs: list[str], wall_s: float, extra=None) -> None:
        atomic_write_json(self.dir / f"{stage}.json", {
            "stage": stage, "hash": h, "inputs": inputs, "outputs": outputs, "started": getattr(self, "_t0", None),
            "finished": _now(), "wall_s": round(float(wall_s), 3), "bslam": __version__, **(extra or {})})
