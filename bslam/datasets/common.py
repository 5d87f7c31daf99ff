"""What the dataset format modules share: the registry entry type, number parsing, ground truth at frame times.

:class:`DatasetFormat` is one row of :data:`bslam.datasets.registry.FORMATS`: a format module (``tum_mono``,
``euroc``, ...) defines its entry next to its reader and writer; the registry lists them in detection order.

Ground truth sampled at other times than the frames (a TUM file at another rate, EuRoC's 200 Hz states) is
interpolated (linear position, slerp) at the frame times that lie between two samples at most
:data:`MAX_GT_GAP_S` apart (:func:`gt_at_frames`); ``Sequence.ground_truth`` then holds only those frames.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bslam.errors import FileFormatError
from bslam.trajectory import Trajectory

__all__ = ["DatasetFormat", "DEFAULT_T0_NS", "MAX_GT_GAP_S", "parse_floats", "parse_size", "gt_at_frames"]

#: Default epoch added to every exported stamp [ns]: 2025-01-01T00:00:00Z (a zero stamp is "latest" to ROS tf2,
#: and small stamps give image names of other widths).
DEFAULT_T0_NS = 1_735_689_600_000_000_000
MAX_GT_GAP_S = 0.1


@dataclass(frozen=True)
class DatasetFormat:
    """One dataset format: how to recognise and read a folder of it, how to write a sequence in it.

    Attributes
    ----------
    name : the format's name (``--layout``, ``--format``, ``[export] formats``)
    title : its name in prose (help texts)
    wants : what a folder of this layout holds (named in detection errors); ``None``: bslam does not read it
    match : ``Path -> bool``: the folder is in this layout (``None``: not read)
    open : ``(Path, keep_lens: bool) -> Sequence``: read the folder (called after ``match``). ``keep_lens``:
        frames as stored with the lens model on ``camera`` wherever :class:`~bslam.camera.Camera` has it (for
        exports); else undistorted onto a pinhole camera
    write : ``(Sequence, out_dir, **options) -> dict[str, Path]``: export (``None``: bslam does not write it)
    options : the keyword options ``write`` takes
    sidecars : ``(Sequence, options) -> dict``: the IMU (and GNSS) data the export would write, loaded once
        before anything is written (``name -> data or None``), to check their clock against the frames'
    stamp_limit : ``(largest stamp [ns], what holds it)`` for formats with integer nanosecond stamps
    """

    name: str
    title: str
    wants: str | None = None
    match: Callable[[Path], bool] | None = None
    open: Callable | None = None
    write: Callable | None = None
    options: frozenset = frozenset()
    sidecars: Callable | None = None
    stamp_limit: tuple[int, str] | None = None

    @property
    def reads(self) -> bool:
        return self.open is not None

    @property
    def writes(self) -> bool:
        return self.write is not None


def parse_floats(text: str, path, line: int, what: str) -> list[float]:
    """The finite numbers of a text line; :class:`FileFormatError` naming ``path``, ``line`` and ``what`` else."""
    try:
        vals = [float(x) for x in text.split()]
    except ValueError:
        raise FileFormatError(f"{what}: not a number in {text.strip()!r}", path, line) from None
    if not all(math.isfinite(v) for v in vals):
        raise FileFormatError(f"{what}: values must be finite", path, line)
    return vals


def parse_size(text: str, path, line: int) -> tuple[int, int]:
    """An image size line ``W H`` (positive integers)."""
    parts = text.split()
    if len(parts) != 2 or not all(p.isdigit() and int(p) > 0 for p in parts):
        raise FileFormatError(f"expected the image size 'W H' (positive integers), got {text.strip()!r}", path, line)
    return int(parts[0]), int(parts[1])


def gt_at_frames(gt: Trajectory, t_s: np.ndarray, source) -> Trajectory | None:
    """Ground truth at the frame times ``t_s`` [s] (exact when it is sampled there; see the module docstring);
    ``None`` when no frame time is covered."""
    t = np.asarray(t_s, dtype=np.float64)
    if len(gt) == len(t) and np.max(np.abs(gt.t_s - t)) <= 1e-6:
        return Trajectory(t, gt.T_world_cam, name="ground_truth", meta={"source": str(source)})
    g = gt.t_s
    k = np.searchsorted(g, t)
    ok = np.zeros(len(t), bool)
    for i, (ti, ki) in enumerate(zip(t, k)):
        if (ki < len(g) and abs(g[ki] - ti) <= 1e-6) or (ki > 0 and abs(g[ki - 1] - ti) <= 1e-6):
            ok[i] = True  # a sample at the frame time
        elif 0 < ki < len(g):
            ok[i] = g[ki] - g[ki - 1] <= MAX_GT_GAP_S  # between two samples close enough to interpolate
    if not ok.any():
        return None
    tq = t[ok]
    T = gt.at(np.clip(tq, g[0], g[-1]))
    return Trajectory(tq, T, name="ground_truth",
                      meta={"source": str(source), "interpolated_from_n": len(gt), "frames_covered": int(ok.sum())})
