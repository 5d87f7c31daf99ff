"""Save and load a :class:`~bslam.dso.interface.VOResult` as plain files.

``save_vo_result(result, "run/vo.tum")`` writes::

    run/vo.tum          TUM poses (t tx ty tz qx qy qz qw, camera-to-VO) of the frames that have one
    run/vo_frames.csv   one row per input frame: frame,t_s,status,is_keyframe,segment
    run/vo_meta.json    backend, timings, meta, status legend, and the SHA-256 of the two files above
    run/vo_points.npz   optional: keyframe point clouds (arrays ``kf_<frame>``, (M,3), VO frame)

Each file is written atomically; ``vo_meta.json`` is written last and records the checksums of the
others, so a reader can tell a complete result from one cut off between two files (or mixed from
two runs). A TUM file without sidecars (a user's own VO output) loads as all-TRACKED frames, or,
given the sequence's frame times, as a result over all frames (poses matched by nearest time).
The backend ``file`` does that for ``run_vo`` / ``bslam vo SEQ --backend file --set path=THEIRS.tum``.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.dso.interface import FrameStatus, VOResult, register_backend, result_from_poses
from bslam.errors import FileFormatError
from bslam.fsutil import atomic_write_bytes, atomic_write_json, atomic_write_text
from bslam.trajectory import Trajectory, format_tum, read_tum

__all__ = ["sidecar_paths", "save_vo_result", "load_vo_result", "run_file_backend", "FORMAT_VERSION"]

FORMAT_VERSION = 1
_FRAMES_HEADER = "frame,t_s,status,is_keyframe,segment"


def sidecar_paths(tum_path) -> dict[str, Path]:
    """Paths of the files belonging to a VO result whose poses live at ``tum_path``.

    ``vo.tum`` -> ``{'tum': vo.tum, 'frames': vo_frames.csv, 'meta': vo_meta.json, 'points': vo_points.npz}``.
    """
    p = Path(tum_path)
    stem = p.stem if p.suffix else p.name
    return {
        "tum": p,
        "frames": p.with_name(f"{stem}_frames.csv"),
        "meta": p.with_name(f"{stem}_meta.json"),
        "points": p.with_name(f"{stem}_points.npz"),
    }


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _frames_csv(result: VOResult) -> str:
    lines = [_FRAMES_HEADER]
    for k in range(len(result.t_s)):
        lines.append(f"{k},{result.t_s[k]:.9f},{FrameStatus(int(result.status[k])).name},"
                     f"{int(result.is_keyframe[k])},{int(result.segment[k])}")
    return "\n".join(lines) + "\n"


def save_vo_result(result: VOResult, tum_path, precision: int = 9) -> dict[str, Path]:
    """Write ``result`` (see the module docstring); returns the paths written.

    Frames with a pose (TRACKED or INTERPOLATED) go to the TUM file; the per-frame CSV says which
    is which. A result without any pose writes a TUM file with only the header comment.
    """
    paths = sidecar_paths(tum_path)
    hp = result.has_pose
    header = "# timestamp tx ty tz qx qy qz qw (camera-to-VO, CV camera axes, VO scale)\n"
    if hp.any():
        tum_text = header + format_tum(Trajectory(result.t_s[hp], result.T_vo_cam[hp]), precision)
    else:
        tum_text = header
    csv_text = _frames_csv(result)
    files = {"tum": paths["tum"].name, "frames": paths["frames"].name}
    sums = {"tum": _sha256(tum_text.encode()), "frames": _sha256(csv_text.encode())}
    written = {}
    if result.points_vo:
        buf = io.BytesIO()
        arrays = {f"kf_{int(k)}": np.asarray(v, dtype=np.float64).reshape(-1, 3) for k, v in result.points_vo.items()}
        np.savez_compressed(buf, **arrays)
        data = buf.getvalue()
        atomic_write_bytes(paths["points"], data)
        files["points"] = paths["points"].name
        sums["points"] = _sha256(data)
        written["points"] = paths["points"]
    atomic_write_text(paths["tum"], tum_text)
    atomic_write_text(paths["frames"], csv_text)
    rmeta = dict(result.meta)
    dbt = result.doubtful & np.isfinite(result.T_vo_cam).all(axis=(1, 2))
    if dbt.any():  # their poses are not in the TUM file (not trusted), but kept here for inspection
        rmeta["doubtful"] = {**rmeta.get("doubtful", {}), "poses_tum": [
            [float(v) for v in row] for row in np.column_stack(
                [result.t_s[dbt], *geo.translation_quat_xyzw_from_poses(result.T_vo_cam[dbt])])]}
    meta = {
        "format": "bslam-vo-result",
        "version": FORMAT_VERSION,
        "backend": result.backend,
        "n_frames": int(len(result.t_s)),
        "counts": result.counts(),
        "status_legend": {s.name: int(s) for s in FrameStatus},
        "timings": result.timings,
        "meta": rmeta,
        "files": files,
        "sha256": sums,
    }
    atomic_write_json(paths["meta"], meta)
    written.update({"tum": paths["tum"], "frames": paths["frames"], "meta": paths["meta"]})
    return written


def _read_frames_csv(path: Path):
    try:
        text = path.read_text()
    except OSError as e:
        raise FileFormatError(f"cannot read: {e.strerror}", path) from e
    lines = text.splitlines()
    if not lines or lines[0].strip() != _FRAMES_HEADER:
        raise FileFormatError(f"first line must be the header {_FRAMES_HEADER!r}", path, 1)
    t, st, kf, seg = [], [], [], []
    for ln, raw in enumerate(lines[1:], start=2):
        if not raw.strip():
            continue
        parts = raw.strip().split(",")
        if len(parts) != 5:
            raise FileFormatError(f"expected 5 comma-separated fields, got {len(parts)}", path, ln)
        try:
            k = int(parts[0])
            if k != len(t):
                raise FileFormatError(f"frame index {k}, expected {len(t)}", path, ln)
            t.append(float(parts[1]))
            if parts[2] not in FrameStatus.__members__:
                raise FileFormatError(f"unknown status {parts[2]!r} (one of {', '.join(FrameStatus.__members__)})",
                                      path, ln)
            st.append(int(FrameStatus[parts[2]]))
            if parts[3] not in ("0", "1"):
                raise FileFormatError(f"is_keyframe must be 0 or 1, got {parts[3]!r}", path, ln)
            kf.append(parts[3] == "1")
            seg.append(int(parts[4]))
        except ValueError:
            raise FileFormatError(f"not a number in {raw.strip()!r}", path, ln) from None
    if not t:
        raise FileFormatError("no frames listed", path)
    return np.array(t), np.array(st, dtype=np.int8), np.array(kf, dtype=bool), np.array(seg, dtype=np.int64)


def load_vo_result(tum_path, verify: bool = True, frame_t_s=None, frames_path=None) -> VOResult:
    """Read a result written by :func:`save_vo_result`, or a bare TUM file.

    ``frames_path``: a ``*_frames.csv`` of :func:`save_vo_result` given explicitly (frame times, status,
    keyframes, segments; e.g. renamed, or without its meta file): it is read instead of the sidecars
    (no checksums to verify) and must list exactly the poses of ``tum_path``.

    ``verify`` checks the SHA-256 recorded in the meta file, so a result whose files come from
    different runs (or were cut off) raises :class:`FileFormatError` instead of loading silently.
    A bare TUM file (no sidecars) gives one TRACKED entry per pose; with ``frame_t_s`` (the
    sequence's frame times) it gives one entry per frame instead, each pose at the nearest frame
    time, frames without a pose NOT_INITIALISED / LOST (:func:`~bslam.dso.interface.result_from_poses`).
    For a full result, ``frame_t_s`` must equal its frame times.
    """
    paths = sidecar_paths(tum_path)
    if not paths["tum"].exists():
        raise FileFormatError("VO result file does not exist", paths["tum"])
    if frames_path is not None:
        paths["frames"] = Path(frames_path)
        meta = {"backend": "file", "meta": {"source": str(paths["tum"]), "frames": str(frames_path)}}
        return _result_from_frames(paths, meta, frame_t_s, {})
    if not paths["meta"].exists():
        if paths["frames"].exists():
            raise FileFormatError(f"{paths['meta'].name} is missing: the result was cut off while being written; "
                                  "rerun the VO", paths["tum"])
        tr = read_tum(paths["tum"])
        meta = {"source": str(paths["tum"])}
        if frame_t_s is not None:
            meta["note"] = "bare TUM file matched to the sequence's frames by nearest time"
            return result_from_poses(frame_t_s, tr.t_s, tr.T_world_cam, backend="file", source=str(paths["tum"]),
                                     meta=meta)
        n = len(tr)
        meta["note"] = "bare TUM file: every pose taken as TRACKED"
        return VOResult(tr.t_s, tr.T_world_cam, np.zeros(n, np.int8), np.zeros(n, bool), backend="file", meta=meta)
    try:
        meta = json.loads(paths["meta"].read_text())
    except json.JSONDecodeError as e:
        raise FileFormatError(f"invalid JSON: {e.msg}", paths["meta"], e.lineno) from None
    if meta.get("format") != "bslam-vo-result":
        raise FileFormatError("not a bslam VO result (field 'format' != 'bslam-vo-result')", paths["meta"])
    if int(meta.get("version", 0)) > FORMAT_VERSION:
        raise FileFormatError(f"written by a newer bslam (format version {meta.get('version')})", paths["meta"])
    if verify:
        for key in ("tum", "frames", "points"):
            want = meta.get("sha256", {}).get(key)
            if want is None:
                continue
            p = paths[key]
            if not p.exists():
                raise FileFormatError(f"listed in {paths['meta'].name} but missing", p)
            if _sha256(p.read_bytes()) != want:
                raise FileFormatError(f"checksum differs from {paths['meta'].name}: the files come from "
                                      "different runs or were edited; rerun the VO (or load with verify=False)", p)
    points = {}
    if "points" in meta.get("files", {}):
        with np.load(paths["points"]) as z:
            for name in z.files:
                if not name.startswith("kf_"):
                    raise FileFormatError(f"unexpected array {name!r}", paths["points"])
                points[int(name[3:])] = np.array(z[name])
    return _result_from_frames(paths, meta, frame_t_s, points)


def _result_from_frames(paths, meta, frame_t_s, points) -> VOResult:
    t, status, kf, seg = _read_frames_csv(paths["frames"])
    if frame_t_s is not None:
        ft = np.asarray(frame_t_s, dtype=np.float64)
        if ft.shape != t.shape or np.max(np.abs(ft - t)) > 1e-6:
            raise FileFormatError(f"result covers {len(t)} frames whose times differ from the {len(ft)} given "
                                  "frame times (a result of another sequence?)", paths["frames"])
    hp = (status == FrameStatus.TRACKED) | (status == FrameStatus.INTERPOLATED)
    T = np.full((len(t), 4, 4), np.nan)
    if hp.any():
        tr = read_tum(paths["tum"])
        if len(tr) != int(hp.sum()):
            raise FileFormatError(f"{len(tr)} poses, but {paths['frames'].name} lists {int(hp.sum())} frames "
                                  "with a pose", paths["tum"])
        if np.max(np.abs(tr.t_s - t[hp])) > 1e-6:
            raise FileFormatError(f"pose timestamps differ from the frame times in {paths['frames'].name}",
                                  paths["tum"])
        T[hp] = tr.T_world_cam
    rows = (meta.get("meta", {}).get("doubtful") or {}).get("poses_tum") or []
    if rows:  # DOUBTFUL frames' own poses, matched by time
        rows = np.asarray(rows, dtype=np.float64)
        dk = np.flatnonzero(status == FrameStatus.DOUBTFUL)
        if rows.shape != (len(dk), 8) or np.max(np.abs(rows[:, 0] - t[dk])) > 1e-6:
            raise FileFormatError(f"meta.doubtful.poses_tum does not match the DOUBTFUL frames of "
                                  f"{paths['frames'].name}", paths["meta"])
        T[dk] = geo.poses_from_translation_quat_xyzw(rows[:, 1:4], rows[:, 4:8])
    return VOResult(t, T, status, kf, points, seg, dict(meta.get("timings", {})), str(meta.get("backend", "")),
                    dict(meta.get("meta", {})))


def run_file_backend(sequence, path) -> VOResult:
    """Backend ``file``: a VO result computed elsewhere (bslam result or bare TUM) mapped onto ``sequence``."""
    res = load_vo_result(path, frame_t_s=sequence.t_s)
    res.meta.setdefault("source", str(path))
    return res


register_backend("file", run_file_backend)
