"""What a sequence folder's resume state says: may this render continue it, which frames are done, what to render.

:func:`bslam.render.sequence.render_sequence` keeps, beside the frames, one record per frame in
``.bslam_render/NNNNNN.json`` (:data:`STATE_DIR`: settings hash, the PNG's SHA-256, exposure, gain, the
photometric state after the frame, the digests of the frame's other files). The decisions made from them are
pure functions here, each testable without a renderer:

* :func:`folder_action` - a folder rendered with this run's settings hash is resumed, one rendered with other
  settings raises :class:`~bslam.errors.RenderError` naming the differing settings (or, with ``overwrite``, is
  replaced), a sequence without bslam's ``meta.json`` is never touched;
* :func:`plan_frames` - the frames still to render (all, or those of a chunk ``start <= k < stop``); a chunk of a
  closed-loop auto-exposure render needs the frame before it done;
* :func:`state_to_load` - before frame ``k``, whether the photometric pipeline must take the state recorded after
  frame ``k - 1`` (it continues from a resumed frame, not the one it just rendered).

The file-reading halves (:func:`prepare_folder`, :func:`done_record`, :func:`remove_stale_tmp`) read the folder and
call them.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

from bslam.errors import InputError, RenderError
from bslam.sequence import CAM1_DIR, FRAMES_DIR, OUTPUT_DIRS, RIG_FILE, frame_name

__all__ = ["STATE_DIR", "settings_hash", "diff_keys", "folder_action", "prepare_folder", "done_record",
           "plan_frames", "chunk_range", "state_to_load", "remove_stale_tmp"]

#: the folder of per-frame resume records inside a sequence folder
STATE_DIR = ".bslam_render"


def _canonical(obj) -> str:
    from bslam.digest import canonical

    return canonical(obj)


def settings_hash(settings: dict) -> str:
    """First 16 hex digits of the SHA-256 of the lossless canonical JSON of ``settings`` (:func:`bslam.digest.canonical`:
    arrays by their bytes, floats exactly; an object it cannot hash raises TypeError)."""
    return hashlib.sha256(_canonical(settings).encode()).hexdigest()[:16]


def read_json(p: Path):
    """The JSON value in file ``p``, or ``None`` where it is missing or unreadable."""
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def diff_keys(a, b, prefix="") -> list[str]:
    """Dotted paths of the leaves where the nested dicts ``a`` and ``b`` differ (a key in one only, or a value
    whose canonical JSON differs), sorted by key; ``["(value)"]`` for two differing non-dicts."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(prefix + k)
            else:
                out += diff_keys(a[k], b[k], prefix + k + ".")
        return out
    return [] if _canonical(a) == _canonical(b) else [prefix.rstrip(".") or "(value)"]


def folder_action(where: str, *, foreign: bool, meta_exists: bool, old_meta, settings: dict, shash: str,
                  overwrite: bool) -> str:
    """What a render with ``settings`` (hash ``shash``) does with its output folder.

    Parameters
    ----------
    where : the folder, for messages
    foreign : the folder holds a sequence (``times.txt`` or ``frames/``) but no ``meta.json`` (and no
        ``overwrite``)
    meta_exists : ``meta.json`` exists
    old_meta : its contents (``None`` where unreadable)
    overwrite : replace a folder rendered with other settings

    Returns
    -------
    ``"new"`` (no bslam render there yet), ``"resume"`` (same settings hash: continue it) or ``"replace"``
    (other settings and ``overwrite``: its frames and records are to be removed)

    Raises :class:`RenderError` for a foreign sequence and, without ``overwrite``, for a folder rendered with other
    settings (naming up to 8 differing settings).
    """
    if foreign:
        raise RenderError(f"{where}: holds a sequence without bslam's meta.json; use overwrite=True to replace it")
    if not meta_exists:
        return "new"
    old_hash = old_meta.get("settings_hash") if isinstance(old_meta, dict) else None
    if old_hash == shash:
        return "resume"
    if not overwrite:
        diff = diff_keys(old_meta.get("settings", {}), settings) if isinstance(old_meta, dict) else ["meta.json"]
        raise RenderError(f"{where}: rendered with other settings (differ: {', '.join(diff[:8]) or '?'}); "
                          "use another folder or overwrite=True (--overwrite) to replace it")
    return "replace"


def prepare_folder(out: Path, settings: dict, shash: str, overwrite: bool) -> str:
    """Read ``out`` and apply :func:`folder_action`; a replaced folder loses its frames, records, dense outputs and
    second camera here. Returns the action."""
    meta_path = out / "meta.json"
    # (meta.json is looked for last: another chunk of this render may have started the header meanwhile; its
    # meta.json comes first, bslam.sequence.write_sequence_header)
    foreign = bool(out.exists() and any(out.iterdir()) and not overwrite
                   and ((out / "times.txt").exists() or (out / FRAMES_DIR).exists()) and not meta_path.exists())
    meta_exists = False if foreign else meta_path.exists()
    old = read_json(meta_path) if meta_exists else None
    action = folder_action(str(out), foreign=foreign, meta_exists=meta_exists, old_meta=old, settings=settings,
                           shash=shash, overwrite=overwrite)
    if action == "replace":
        for p in list((out / FRAMES_DIR).glob("*.png")) + list((out / STATE_DIR).glob("*.json")):
            p.unlink()
        _clear_extras(out)
    return action


def _clear_extras(out: Path) -> None:
    """Remove what a previous render's outputs and second camera left (overwrite)."""
    for folder, _ in OUTPUT_DIRS.values():
        if (out / folder).is_dir():
            shutil.rmtree(out / folder)
    if (out / CAM1_DIR).is_dir():
        shutil.rmtree(out / CAM1_DIR)
    (out / RIG_FILE).unlink(missing_ok=True)


def done_record(out: Path, k: int, shash: str) -> dict | None:
    """Frame ``k``'s record if the frame is done: its PNG and record exist, the record's settings hash is ``shash``
    and the PNG's and every other file's SHA-256 match the record; else ``None``."""
    r = read_json(out / STATE_DIR / f"{frame_name(k)}.json")
    png = out / FRAMES_DIR / f"{frame_name(k)}.png"
    if not isinstance(r, dict) or r.get("settings_hash") != shash or not png.exists():
        return None
    if hashlib.sha256(png.read_bytes()).hexdigest() != r.get("png_sha256"):
        return None
    for rel, digest in (r.get("files") or {}).items():  # cam1 frame, dense outputs
        f = out / rel
        if not f.exists() or hashlib.sha256(f.read_bytes()).hexdigest() != digest:
            return None
    return r


def chunk_range(frame_range, n: int) -> range | None:
    """``range(start, stop)`` of ``frame_range = (start, stop)`` (``0 <= start < stop <= n``), ``None`` for none;
    anything else raises :class:`InputError` naming ``frame_range``."""
    if frame_range is None:
        return None
    try:
        a, b = (int(v) for v in frame_range)
    except (TypeError, ValueError):
        raise InputError(f"render_sequence: frame_range must be (start, stop), got {frame_range!r}") from None
    if not 0 <= a < b <= n:
        raise InputError(f"render_sequence: frame_range must satisfy 0 <= start < stop <= {n}, got {frame_range!r}")
    return range(a, b)


def plan_frames(done, chunk: range | None, agc: bool, where: str = "sequence") -> list[int]:
    """The frames to render, in order: those not ``done[k]`` among all ``len(done)`` frames, or among ``chunk``.

    With the closed-loop auto exposure (``agc``) frame ``k`` starts from the state after frame ``k - 1``, so a chunk
    whose first missing frame's predecessor is not done raises :class:`RenderError` (render the chunks in order).
    """
    todo = [k for k in (range(len(done)) if chunk is None else chunk) if not done[k]]
    if chunk is not None and agc and todo and todo[0] > 0 and not done[todo[0] - 1]:
        raise RenderError(f"{where}: frame {todo[0] - 1} is not rendered yet; with exposure_mode = 'agc' a chunk "
                          f"starting at frame {todo[0]} continues its auto exposure (render the chunks in order)")
    return todo


def state_to_load(k: int, pipe_after: int, agc: bool, prev_done: bool) -> bool:
    """Whether, before rendering frame ``k``, the photometric pipeline (now in its state after frame ``pipe_after``;
    -1: fresh) must load the state recorded after frame ``k - 1``: when it is not already there and that state
    matters (the auto exposure's, or any recorded one; otherwise exposures are pure functions of ``k``)."""
    return pipe_after != k - 1 and k > 0 and (agc or prev_done)


def remove_stale_tmp(out: Path, chunk: range | None) -> None:
    """Remove the ``*.tmp`` files an atomic write interrupted by ``kill -9`` left in ``frames/`` and the records'
    folder (never renamed, never read); a chunk removes only its own frames' (other chunks may be writing theirs)."""
    state_dir = out / STATE_DIR
    for stale in list(state_dir.glob("*.tmp")) + list((out / FRAMES_DIR).glob("*.tmp")):
        if chunk is None or any(stale.name.startswith(f".{frame_name(k)}.") for k in chunk):
            stale.unlink(missing_ok=True)
