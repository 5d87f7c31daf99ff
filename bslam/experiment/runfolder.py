"""Claiming a run folder: a marker naming its experiment, and a lock file holding the running PID.

A run folder is *claimed* by the marker ``.bslam_run.json`` (``{"experiment": NAME, ...}``), written
when the first run of an experiment starts in it. :func:`claim_run_folder` lets a run into a folder

* that does not exist or is empty (it is claimed),
* whose marker names the same experiment (the run resumes there; stages are reused by their hashes),
* made by a bslam without markers (``config.json`` + ``stages/``) for an experiment of the same name;

and refuses, with :class:`~bslam.errors.RunFolderError` naming the folder and what is in it, a folder
claimed by another experiment or a non-empty folder that is not a run folder - unless
``take_over=True`` (``bslam run --force``): then the marker is rewritten for this experiment and its
stages run into the folder (files the new run writes replace the old ones; others are left).

While a run works in the folder it holds an exclusive ``flock`` on ``.bslam_run.lock``, which holds
its PID. A second run into the same folder stops at once with an error naming that PID; the lock
goes with the process (also after ``kill -9``), so a stale lock file never blocks a later run.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import dataclass
from pathlib import Path

from bslam.errors import RunFolderError
from bslam.fsutil import atomic_write_json, check_output_dir, os_errors, plain_file_mode

__all__ = ["MARKER_NAME", "LOCK_NAME", "RunLock", "folder_owner", "claim_run_folder"]

MARKER_NAME = ".bslam_run.json"
LOCK_NAME = ".bslam_run.lock"


def _read_json(p: Path):
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def folder_owner(run_dir) -> tuple[str | None, str]:
    """``(experiment name or None, kind)`` of a folder; kind is one of ``'missing'``, ``'empty'``,
    ``'run'`` (marker), ``'legacy-run'`` (config.json + stages/ without a marker), ``'foreign'``."""
    d = Path(run_dir)
    if not d.is_dir():
        return None, "missing"
    entries = [e for e in os.listdir(d) if e != LOCK_NAME]
    if not entries:
        return None, "empty"
    marker = _read_json(d / MARKER_NAME)
    if isinstance(marker, dict) and isinstance(marker.get("experiment"), str):
        return marker["experiment"], "run"
    cfg = _read_json(d / "config.json")
    if isinstance(cfg, dict) and isinstance(cfg.get("name"), str) and (d / "stages").is_dir():
        return cfg["name"], "legacy-run"
    return None, "foreign"


def _refusal(d: Path, name: str, owner: str | None, kind: str) -> str | None:
    if kind in ("missing", "empty") or (kind in ("run", "legacy-run") and owner == name):
        return None
    if kind in ("run", "legacy-run"):
        return (f"run folder {d} belongs to experiment {owner!r}, not {name!r}: running {name!r} into it would "
                f"replace its results; use another --out (or 'output' in the TOML), or --force to take it over")
    shown = sorted(os.listdir(d))
    listed = ", ".join(shown[:5]) + (f", ... ({len(shown)} entries)" if len(shown) > 5 else "")
    return (f"{d} is not empty and not a bslam run folder (holds {listed}); use an empty or new folder, "
            f"or --force to write the run into it anyway")


@dataclass
class RunLock:
    """The held lock of a claimed run folder (release with :meth:`release` or as a context manager)."""

    run_dir: Path
    fd: int | None
    previous_owner: str | None = None

    def release(self) -> None:
        if self.fd is None:
            return
        import fcntl

        try:
            os.ftruncate(self.fd, 0)  # no PID left behind; the file stays (deleting it races with lockers)
        except OSError:
            pass
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def _lock(d: Path) -> int:
    import fcntl

    path = d / LOCK_NAME
    with os_errors(path):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, plain_file_mode(path))
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        holder = ""
        try:
            holder = path.read_text(encoding="utf-8").strip()
        except OSError:
            pass
        pid = holder.split()[0] if holder else "unknown"
        raise RunFolderError(f"run folder {d} is in use by another bslam run (PID {pid}, lock file {path}); "
                             "wait for it to finish, or stop it, before running into this folder") from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()} {_dt.datetime.now(_dt.UTC).isoformat(timespec='seconds')}\n".encode())
    return fd


def claim_run_folder(run_dir, experiment: str, take_over: bool = False) -> RunLock:
    """Check, lock and claim ``run_dir`` for the experiment named ``experiment`` (see the module doc).

    Checks the location first (:func:`bslam.fsutil.check_output_dir`); creates the folder; returns the
    held :class:`RunLock` (``previous_owner`` is the experiment a take-over replaced). Raises
    :class:`~bslam.errors.RunFolderError` for a refused folder or one in use by another run.
    """
    d = Path(run_dir)
    check_output_dir(d, "run folder")
    owner, kind = folder_owner(d)
    msg = _refusal(d, experiment, owner, kind)
    if msg is not None and not take_over:
        raise RunFolderError(msg)
    with os_errors(d):
        d.mkdir(parents=True, exist_ok=True)
    fd = _lock(d)
    lock = RunLock(d, fd)
    try:
        owner, kind = folder_owner(d)  # again, under the lock: another run may have claimed it meanwhile
        msg = _refusal(d, experiment, owner, kind)
        if msg is not None and not take_over:
            raise RunFolderError(msg)
        old = _read_json(d / MARKER_NAME)
        if not (kind == "run" and owner == experiment and isinstance(old, dict)):
            marker = {"experiment": experiment, "claimed_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                      "note": "bslam run folder: 'bslam run' refuses to run another experiment into it "
                              "unless given --force"}
            if msg is not None:
                marker["taken_over_from"] = owner if owner is not None else f"({kind} folder)"
                lock.previous_owner = marker["taken_over_from"]
            atomic_write_json(d / MARKER_NAME, marker)
    except BaseException:
        lock.release()
        raise
    return lock
