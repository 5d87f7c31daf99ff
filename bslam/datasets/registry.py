"""The dataset formats, in one list: what ``bslam vo`` detects and reads and what ``bslam export`` writes.

:data:`FORMATS` holds every format's :class:`~bslam.datasets.common.DatasetFormat` (defined in its module, next
to its reader and writer), in detection order: a folder is in the first readable layout whose ``match`` holds
(bslam's own before TUM-mono: a render also has a ``camera.txt``). :data:`LAYOUTS` are the formats bslam reads,
:data:`EXPORT_FORMATS` the names of those it writes.

* :func:`detect_layout`, :func:`open_sequence`, :func:`describe_sequence`: read a folder in any layout.
* :func:`export_sequence`: write a sequence in any export format, after checking everything it needs (options,
  the output folder, the stamps' range, the IMU's and GNSS' clock, every frame) before the first file.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from bslam.datasets import bslam_layout, euroc, kitti, ros, tum_mono
from bslam.datasets.bslam_layout import DatasetSequence, Sequence
from bslam.datasets.common import DatasetFormat
from bslam.errors import FileFormatError, InputError, OutputError
from bslam.fsutil import check_output_dir, os_errors

__all__ = ["FORMATS", "LAYOUTS", "EXPORT_FORMATS", "get_format", "detect_layout", "open_sequence",
           "describe_sequence", "export_sequence", "check_frames"]

FORMATS: tuple[DatasetFormat, ...] = (bslam_layout.FORMAT, tum_mono.FORMAT, euroc.FORMAT, kitti.FORMAT, ros.ROSBAG2,
                                      ros.MCAP)
#: the formats bslam reads, in detection order
LAYOUTS: tuple[DatasetFormat, ...] = tuple(f for f in FORMATS if f.reads)
#: names of the formats bslam writes (``bslam export --format``, ``[export] formats``)
EXPORT_FORMATS: tuple[str, ...] = tuple(f.name for f in FORMATS if f.writes)


def get_format(name: str) -> DatasetFormat:
    """The format called ``name`` (:class:`InputError` listing the names otherwise)."""
    for f in FORMATS:
        if f.name == name:
            return f
    raise InputError(f"unknown dataset format {name!r}; one of {', '.join(f.name for f in FORMATS)}")


# ----------------------------------------------------------------------------- reading

def detect_layout(path) -> str:
    """Name of the layout of the folder ``path`` (first match in :data:`LAYOUTS`); a clear error otherwise."""
    p = Path(path)
    if not p.is_dir():
        raise FileFormatError("sequence folder does not exist", p)
    for lay in LAYOUTS:
        if lay.match(p):
            return lay.name
    found = sorted(e.name + ("/" if e.is_dir() else "") for e in p.iterdir())
    listed = ", ".join(found[:12]) + (", ..." if len(found) > 12 else "") if found else "nothing"
    wants = "; ".join(f"{lay.name}: {lay.wants}" for lay in LAYOUTS)
    raise FileFormatError(f"not a sequence in any layout bslam reads. Looked for {wants}. Found: {listed}", p)


def open_sequence(path, layout: str | None = None, keep_lens: bool = False) -> Sequence:
    """Open a sequence folder in any layout of :data:`LAYOUTS` (``layout=None``: detected).

    The frames come undistorted onto a pinhole camera (:mod:`bslam.datasets.lens`). ``keep_lens=True`` (for
    exports, whose formats carry a lens): frames as stored, ``camera`` with its lens model, wherever
    :class:`~bslam.camera.Camera` has that model (a FOV lens is still undistorted). An open
    :class:`~bslam.datasets.bslam_layout.Sequence` is returned unchanged.
    """
    if isinstance(path, Sequence):
        return path
    p = Path(path)
    names = [lay.name for lay in LAYOUTS]
    if layout is None:
        layout = detect_layout(p)
    elif layout not in names:
        raise InputError(f"unknown sequence layout {layout!r}; one of {', '.join(names)}")
    elif not p.is_dir():
        raise FileFormatError("sequence folder does not exist", p)
    lay = LAYOUTS[names.index(layout)]
    if not lay.match(p):
        raise FileFormatError(f"not a {layout} sequence: looked for {lay.wants}", p)
    return lay.open(p, keep_lens)


def describe_sequence(seq) -> str:
    """One line about a sequence (layout, frames, camera, lens, ground truth)."""
    seq = open_sequence(seq)
    d = seq.meta.get("dataset", {}) if isinstance(seq.meta, dict) else {}
    lens = "pinhole" if not isinstance(seq, DatasetSequence) or seq.lens is None else d["lens"]["model"]
    gt = "no ground truth" if seq.ground_truth is None else f"ground truth for {len(seq.ground_truth)} frames"
    c = seq.camera
    return (f"{d.get('layout', 'bslam')}: {len(seq)} frames, {c.width}x{c.height} fx={c.fx:.6g} fy={c.fy:.6g}, "
            f"lens {lens}, {gt}")


# ----------------------------------------------------------------------------- writing

def _for_export(seq) -> Sequence:
    # any layout bslam reads; a lens these formats describe stays (frames as stored)
    return seq if isinstance(seq, Sequence) else open_sequence(seq, keep_lens=True)


def export_sequence(seq, fmt: str, out_dir, **options) -> dict[str, Path]:
    """Export a sequence (open, or a folder in any layout bslam reads) as ``fmt`` (one of :data:`EXPORT_FORMATS`)
    into ``out_dir``.

    Options: tum-mono ``images='folder'|'zip'``, ``photometric``; euroc ``t0_ns``, ``imu``; kitti ``name``, ``imu``;
    rosbag2 / mcap ``imu``, ``gnss`` (objects or CSV paths; default the run folder's), ``t0_ns``, ``depth``
    ("z" | "range" | "both" | "none") (:mod:`bslam.datasets.ros`: ``OUT/rosbag2/`` or ``OUT/sequence.mcap``,
    with Kalibr yaml at ``OUT/``). Each format's module documents its layout.
    """
    seq = _for_export(seq)
    writers = {f.name: f for f in FORMATS if f.writes}
    if fmt not in writers:
        raise InputError(f"unknown export format {fmt!r}; one of {', '.join(EXPORT_FORMATS)}")
    form = writers[fmt]
    unknown = set(options) - form.options
    if unknown:
        raise InputError(f"export format {fmt!r} takes options {sorted(form.options)}, got unknown {sorted(unknown)}")
    check_output_dir(out_dir, "export folder")  # before any work
    src, dst = Path(seq.root).resolve(), Path(out_dir).expanduser().resolve()
    if dst == src or src in dst.parents:
        raise InputError(f"export folder {out_dir} is the sequence folder {seq.root} or inside it: the export would "
                         "replace its files (times.txt, ground truth) or add entries its readers take; use another "
                         "--out")
    options = dict(options)
    _check_t0_ns(seq, form, options.get("t0_ns", 0))
    if form.sidecars is not None:  # one clock: the IMU (and GNSS) must overlap the frames' times
        options.update(_sidecars_on_the_frames_clock(seq, form, options))
    check_frames(seq)  # the whole sequence before the first file is written: no half dataset
    import sqlite3

    try:
        with os_errors(out_dir):
            return form.write(seq, out_dir, **options)
    except sqlite3.Error as e:  # a bag's storage (rosbag2): disk full, read-only, ... while writing
        raise OutputError(f"cannot write the ROS 2 bag in {out_dir}: {e} (nothing was moved into place)") from None


def _check_t0_ns(seq: Sequence, form: DatasetFormat, t0_ns) -> None:
    """``t0_ns`` an integer that keeps every stamp of the format in its range (before anything is written)."""
    if form.stamp_limit is None:
        return
    if isinstance(t0_ns, bool) or not isinstance(t0_ns, (int, np.integer)):
        raise InputError(f"t0_ns must be an integer number of nanoseconds, got {t0_ns!r}")
    t = np.asarray(seq.t_s, dtype=np.float64)
    hi = int(t0_ns) + int(round(float(t.max()) * 1e9)) if len(t) else int(t0_ns)
    lim, what = form.stamp_limit
    if hi > lim:
        raise InputError(f"t0_ns = {int(t0_ns)}: the last frame's stamp would be {hi} ns, beyond {what} (at most "
                         f"{lim} ns); pass --t0-ns <= {lim - (hi - int(t0_ns))}")


def _sidecars_on_the_frames_clock(seq: Sequence, form: DatasetFormat, options: dict) -> dict:
    """The IMU (and for rosbag2/mcap the GNSS) an export would write, loaded once (given, a CSV, or the run
    folder's), refused with the numbers when its times do not overlap the frames' (:class:`InputError`)."""
    found = form.sidecars(seq, options)
    t = np.asarray(seq.t_s, dtype=np.float64)
    a, b = float(t.min()), float(t.max())
    for what, data in found.items():
        if data is None or not len(data):
            continue
        ts = np.asarray(data.t_s, dtype=np.float64)
        lo, hi = float(ts.min()), float(ts.max())
        if hi < a or lo > b:
            given = options.get(what)
            src = f" ({given})" if isinstance(given, (str, Path)) else ""
            raise InputError(f"the {what.upper()}{src} covers t = {lo:.6g} .. {hi:.6g} s, the frames t = {a:.6g} .. "
                             f"{b:.6g} s: no overlap, so they do not share one clock (an export writes them on one "
                             f"timeline); shift the {what.upper()}'s times onto the frames' clock")
        if what == "imu" and (lo > a + 1e-6 or hi < b - 1e-6):  # some frames have no inertial data around them
            uncovered = int(np.sum((t < lo - 1e-6) | (t > hi + 1e-6)))
            warnings.warn(f"the IMU covers t = {lo:.6g} .. {hi:.6g} s, the frames t = {a:.6g} .. {b:.6g} s: {uncovered} "
                          f"of {len(t)} frames lie outside it (a VIO finds no IMU samples there)", stacklevel=3)
    return {k: (v if v is not None else False) for k, v in found.items()}


def check_frames(seq) -> None:
    """Decode every frame of a sequence (and of its second camera) as ``bslam vo`` would, before anything is
    written: a missing, truncated or corrupt PNG, or one of another size than ``camera.json``, raises
    :class:`FileFormatError` naming the file."""
    seq = _for_export(seq)
    seqs = [seq] + ([seq.camera_sequence(1)] if getattr(seq, "T_cam0_cam1", None) is not None else [])
    for s in seqs:
        for k in range(len(s)):
            if not s.frame_path(k).exists():
                raise FileFormatError("frame missing (incomplete render)", s.frame_path(k))
            s.load_frame(k, gray=False)
