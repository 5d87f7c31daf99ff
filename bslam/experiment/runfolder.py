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

A study folder (:func:`claim_study_folder`, ``bslam study``) follows the same rules with its own marker
``.bslam_study.json`` (``{"study": NAME, ...}``) and lock ``.bslam_study.lock``; a folder a bslam without
markers made for a study of the same name (``study.json`` naming it + ``store/``) is let in as well. Each
kind is one :class:`FolderKind`; the checks, the lock and the claim are the same code for both.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from bslam.errors import RunFolderError
from bslam.fsutil import atomic_write_json, check_output_dir, os_errors, plain_file_mode

__all__ = ["MARKER_NAME", "LOCK_NAME", "STUDY_MARKER_NAME", "STUDY_LOCK_NAME", "FolderKind", "RUN_FOLDER",
           "STUDY_FOLDER", "RunLock", "folder_owner", "claim_folder", "claim_run_folder", "claim_study_folder"]

MARKER_NAME = ".bslam_run.json"
LOCK_NAME = ".bslam_run.lock"
STUDY_MARKER_NAME = ".bslam_study.json"
STUDY_LOCK_NAME = ".bslam_study.lock"


def _read_json(p: Path):
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _legacy_run(d: Path) -> str | None:
    cfg = _read_json(d / "config.json")
    if isinstance(cfg, dict) and isinstance(cfg.get("name"), str) and (d / "stages").is_dir():
        return cfg["name"]
    return None


def _legacy_study(d: Path) -> str | None:
    st = _read_json(d / "study.json")
    if isinstance(st, dict) and isinstance(st.get("name"), str) and (d / "store").is_dir():
        return st["name"]
    return None


@dataclass(frozen=True)
class FolderKind:
    """What a claimed folder is: its marker and lock file names, the marker's owner key, how a folder made by
    a bslam without markers is recognised, and the words of the refusals."""

    what: str  #: "run" or "study" (the kind :func:`folder_owner` reports; "legacy-<what>" without a marker)
    owner_key: str  #: the marker's key naming the owner ("experiment", "study")
    owner_word: str  #: how a message names the owner ("experiment", "study")
    marker: str
    lock: str
    legacy: Callable[[Path], str | None]
    elsewhere: str  #: how to pick another folder
    take_over_hint: str  #: how to take a folder over ("" = no such option)
    command: str


RUN_FOLDER = FolderKind("run", "experiment", "experiment", MARKER_NAME, LOCK_NAME, _legacy_run,
                        "use another --out (or 'output' in the TOML)", "--force to take it over", "bslam run")
STUDY_FOLDER = FolderKind("study", "study", "study", STUDY_MARKER_NAME, STUDY_LOCK_NAME, _legacy_study,
                          "use another 'output' in the study file", "", "bslam study")


def folder_owner(run_dir, kind: FolderKind = RUN_FOLDER) -> tuple[str | None, str]:
    """``(owner name or None, state)`` of a folder; state is one of ``'missing'``, ``'empty'``,
    ``kind.what`` (``'run'``, ``'study'``: marker), ``'legacy-run'`` (config.json + stages/ without a marker),
    ``'legacy-study'`` (study.json + store/ without a marker), ``'foreign'``."""
    d = Path(run_dir)
    if not d.is_dir():
        return None, "missing"
    entries = [e for e in os.listdir(d) if e != kind.lock]
    if not entries:
        return None, "empty"
    marker = _read_json(d / kind.marker)
    if isinstance(marker, dict) and isinstance(marker.get(kind.owner_key), str):
        return marker[kind.owner_key], kind.what
    legacy = kind.legacy(d)
    if legacy is not None:
        return legacy, f"legacy-{kind.what}"
    return None, "foreign"


def _refusal(d: Path, name: str, owner: str | None, state: str, kind: FolderKind = RUN_FOLDER) -> str | None:
    ours = (kind.what, f"legacy-{kind.what}")
    if state in ("missing", "empty") or (state in ours and owner == name):
        return None
    how = f"; {kind.elsewhere}" + (f", or {kind.take_over_hint}" if kind.take_over_hint else
                                   ", or remove the folder yourself")
    if state in ours:
        return (f"{kind.what} folder {d} belongs to {kind.owner_word} {owner!r}, not {name!r}: running {name!r} "
                f"into it would replace its results{how}")
    shown = sorted(os.listdir(d))
    listed = ", ".join(shown[:5]) + (f", ... ({len(shown)} entries)" if len(shown) > 5 else "")
    anyway = f", or {kind.take_over_hint.replace('take it over', 'write into it anyway')}" if kind.take_over_hint else ""
    return (f"{d} is not empty and not a bslam {kind.what} folder (holds {listed}); {kind.command} writes only "
            f"into an empty or new folder or one of its own: use an empty or new folder{anyway}")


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


def _lock(d: Path, kind: FolderKind = RUN_FOLDER) -> int:
    import fcntl

    path = d / kind.lock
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
        raise RunFolderError(f"{kind.what} folder {d} is in use by another {kind.command} (PID {pid}, lock file "
                             f"{path}); wait for it to finish, or stop it, before running into this folder") from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()} {_dt.datetime.now(_dt.UTC).isoformat(timespec='seconds')}\n".encode())
    return fd


def claim_folder(run_dir, owner: str, kind: FolderKind = RUN_FOLDER, take_over: bool = False) -> RunLock:
    """Check, lock and claim folder ``run_dir`` of ``kind`` for ``owner`` (see the module doc).

    Checks the location first (:func:`bslam.fsutil.check_output_dir`); creates the folder; returns the
    held :class:`RunLock` (``previous_owner`` is the owner a take-over replaced). Raises
    :class:`~bslam.errors.RunFolderError` for a refused folder or one in use by another process.
    """
    d = Path(run_dir)
    check_output_dir(d, f"{kind.what} folder")
    owner_now, state = folder_owner(d, kind)
    msg = _refusal(d, owner, owner_now, state, kind)
    if msg is not None and not take_over:
        raise RunFolderError(msg)
    with os_errors(d):
        d.mkdir(parents=True, exist_ok=True)
    fd = _lock(d, kind)
    lock = RunLock(d, fd)
    try:
        owner_now, state = folder_owner(d, kind)  # again, under the lock: another one may have claimed it meanwhile
        msg = _refusal(d, owner, owner_now, state, kind)
        if msg is not None and not take_over:
            raise RunFolderError(msg)
        old = _read_json(d / kind.marker)
        if not (state == kind.what and owner_now == owner and isinstance(old, dict)):
            marker = {kind.owner_key: owner, "claimed_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                      "note": f"bslam {kind.what} folder: '{kind.command}' refuses to run another "
                              f"{kind.owner_word} into it" + (" unless given --force" if kind.take_over_hint else "")}
            if msg is not None:
                marker["taken_over_from"] = owner_now if owner_now is not None else f"({state} folder)"
                lock.previous_owner = marker["taken_over_from"]
            atomic_write_json(d / kind.marker, marker)
    except BaseException:
        lock.release()
        raise
    return lock


def claim_run_folder(run_dir, experiment: str, take_over: bool = False) -> RunLock:
    """Check, lock and claim ``run_dir`` for the experiment named ``experiment`` (see the module doc).

    Checks the location first (:func:`bslam.fsutil.check_output_dir`); creates the folder; returns the
    held :class:`RunLock` (``previous_owner`` is the experiment a take-over replaced). Raises
    :class:`~bslam.errors.RunFolderError` for a refused folder or one in use by another run.
    """
    return claim_folder(run_dir, experiment, RUN_FOLDER, take_over)


def claim_study_folder(out_dir, study: str) -> RunLock:
    """Check, lock and claim a study folder for the study named ``study``: the run-folder rules
    (:func:`claim_folder`) with the study's marker and lock. No take-over: a folder of another study or of the
    user's own files is refused, whatever it holds."""
    return claim_folder(out_dir, study, STUDY_FOLDER)
