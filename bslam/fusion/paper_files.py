"""The paper authors' per-frame evaluation files: reader, reproduction with bslam's paper KF, table.

The authors of Kalisz et al. (2019) published one ``.txt`` file per fusion run (repository
GSORF/Visual-GPS-SLAM, folder ``02_Utilities/FusionLinearKalmanFilter/``). This module reads them as
they are and runs :func:`bslam.fusion.paper_kf.run_paper_kf` with the paper's conventions on the
same inputs, so its estimate can be compared with the authors' stored one.

File format
-----------
Space-separated numbers.

* Line 1: 15 summary numbers of the authors' script. Numbers 7, 8, 9 (0-based) are their KF "RMSE"
  x, y, z and number 10 the norm of those three. They are **not** RMSEs over the run: the value
  labelled x is ``||e_0|| / sqrt(N)``, y ``||e_1|| / sqrt(N)``, z ``||e_2|| / sqrt(N)``, with ``e_j``
  the 3-D error of the estimate in the *j*-th row and ``N`` the number of rows
  (:func:`first_rows_norm_rmse`).
* Then one row per frame: column 0 frame index (the first row is not frame 0; frames are
  consecutive), 1-3 ground truth x y z [m], 4-5 GPS x y [m], 6-8 DSO x y z (in world axes; "manually
  scaled" or raw scale), 9-11 the authors' KF estimate x y z [m], then error columns (not read).
  Time = frame / 25 s.

The file name encodes the case and its parameters::

    Blender_<GPS|DSO|GPS+DSO>_<scene and case words>_<x0>_<y0>_<z0>_<gps period>_[<sigma gps x>, <y>]_
    [<sigma dso x>, <y>, <z>]_<sigma x0>_<sigma v0>_<sv>[_<more numbers>].txt

* ``GPS``: GPS x, y only. ``DSO``: DSO position only. ``GPS+DSO``: GPS x, y and DSO, used as velocity
  exactly when the words contain ``"GPS Velocity"`` (the scene "Linear Constant Velocity" is not the
  velocity mode), otherwise as position.

The authors' conventions (checked against all 87 published files: the reproduction agrees to their
6 decimals): the loop starts at the second row (no update on the first; the estimate there is x0),
from x0 y0 z0 of the name with zero velocity; DSO positions are used as they are (already world-placed);
the DSO velocity is the difference of consecutive DSO rows times 25 /s; GPS is applied at rows
``k % period == 0`` counting rows from 0 (for their files, frame - 8; *not* the frame index); process
noise as eq. 2-5 print it; covariance update ``(I - K H) P (I - K H)^T`` without ``+ K R K^T``.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bslam.errors import FileFormatError, InputError

__all__ = [
    "PAPER_FPS",
    "PAPER_TOLERANCE_M",
    "SUMMARY_KF",
    "PaperFileName",
    "PaperFile",
    "PaperReproduction",
    "parse_paper_file_name",
    "read_paper_file",
    "paper_file_paths",
    "first_rows_norm_rmse",
    "paper_file_inputs",
    "paper_file_case",
    "reproduce_paper_file",
    "reproduce_paper_files",
    "TABLE_COLUMNS",
    "table_csv",
    "table_markdown",
]

#: Frame rate of the authors' files [1/s] (time = frame / 25).
PAPER_FPS = 25.0
#: Largest accepted difference to the stored estimate [m] (the files carry 6 decimals).
PAPER_TOLERANCE_M = 1e-5
#: Slice of the summary line holding the authors' KF "RMSE" x, y, z.
SUMMARY_KF = slice(7, 10)
_N_SUMMARY = 15
_MIN_COLUMNS = 12

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_NAME_RE = re.compile(
    rf"^Blender_(?P<kind>GPS\+DSO|GPS|DSO)_(?P<words>.+?)_(?P<x0>{_NUM})_(?P<y0>{_NUM})_(?P<z0>{_NUM})"
    rf"_(?P<period>\d+)_\[(?P<sgps>[^\]]*)\]_\[(?P<sdso>[^\]]*)\]_(?P<sx0>{_NUM})_(?P<sv0>{_NUM})_(?P<sv>{_NUM})"
    rf"(?P<rest>(?:_{_NUM})*)\.txt$"
)
_NAME_PATTERN = ("Blender_<GPS|DSO|GPS+DSO>_<words>_<x0>_<y0>_<z0>_<gps period>_[<sx>, <sy>]_[<sx>, <sy>, <sz>]_"
                 "<sigma x0>_<sigma v0>_<sv>[_<numbers>].txt")


@dataclass(frozen=True)
class PaperFileName:
    """What an authors' file name says (see the module doc).

    Attributes
    ----------
    kind : "GPS", "DSO" or "GPS+DSO"
    words : scene and case words, e.g. ``"Venice Loop 1m GPS Velocity raw"``
    x0_m : (3,) start position [m] (velocity starts at zero)
    gps_period_frames : GPS applied at rows ``k % period == 0``
    sigma_gps_m : (2,) GPS sigma x, y [m]
    sigma_dso : (3,) DSO sigma x, y, z (position [m] or velocity [m/s])
    sigma_x0_m, sigma_v0_mps, sv : initial sigmas and the process noise
    extra : numbers after ``sv`` (not used by the filter)
    """

    kind: str
    words: str
    x0_m: tuple
    gps_period_frames: int
    sigma_gps_m: tuple
    sigma_dso: tuple
    sigma_x0_m: float
    sigma_v0_mps: float
    sv: float
    extra: tuple = ()

    @property
    def uses_gps(self) -> bool:
        return self.kind != "DSO"

    @property
    def vo_mode(self) -> str:
        """bslam's VO mode: "none" (GPS), "position" (DSO, GPS+DSO) or "velocity" ("GPS Velocity" in words)."""
        if self.kind == "GPS":
            return "none"
        if self.kind == "GPS+DSO" and "GPS Velocity" in self.words:
            return "velocity"
        return "position"

    @property
    def label(self) -> str:
        """A short unique description: kind, words, GPS period and x0."""
        x0 = ", ".join(f"{v:g}" for v in self.x0_m)
        return f"{self.kind}: {self.words} (GPS period {self.gps_period_frames}, x0 {x0})"

    def params(self, update: str = "paper") -> dict:
        """``paper_kf`` parameters of this file (paper conventions, the given covariance update)."""
        return {"conventions": "paper", "x0_m": tuple(self.x0_m), "sigma_gps_m": float(self.sigma_gps_m[0]),
                "sigma_vo": float(self.sigma_dso[0]), "sigma_x0_m": float(self.sigma_x0_m),
                "sigma_v0_mps": float(self.sigma_v0_mps), "sv": float(self.sv), "process_noise": "paper",
                "update": update}


def _numbers(text: str, field: str, n: int, path) -> tuple:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise FileFormatError(f"file name field {field}: expected {n} comma-separated numbers in [...], got "
                              f"[{text}]", path) from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise FileFormatError(f"file name field {field}: expected {n} finite numbers, got [{text}]", path)
    return vals


def parse_paper_file_name(path) -> PaperFileName:
    """Parse an authors' file name (only the last path component is used).

    Raises :class:`~bslam.errors.FileFormatError` naming the file and the field that does not fit.
    Sigmas that differ between axes are refused (bslam's paper KF has one GPS and one DSO sigma).
    """
    name = Path(path).name
    m = _NAME_RE.match(name)
    if m is None:
        if not name.startswith(("Blender_GPS_", "Blender_DSO_", "Blender_GPS+DSO_")):
            field = "prefix (Blender_GPS_, Blender_DSO_ or Blender_GPS+DSO_)"
        elif not name.endswith(".txt"):
            field = "extension (.txt)"
        else:
            field = "parameters"
        raise FileFormatError(f"file name does not fit the authors' pattern ({field}); expected {_NAME_PATTERN}",
                              path)
    sg = _numbers(m["sgps"], "sigma gps [x, y]", 2, path)
    sd = _numbers(m["sdso"], "sigma dso [x, y, z]", 3, path)
    if len(set(sg)) != 1 or len(set(sd)) != 1:
        raise FileFormatError(f"file name: per-axis sigmas that differ ({list(sg)}, {list(sd)}) are not supported "
                              "(bslam's paper KF uses one GPS sigma and one DSO sigma)", path)
    period = int(m["period"])
    if period < 1:
        raise FileFormatError(f"file name field gps period: must be >= 1, got {period}", path)
    pos = {k: float(m[k]) for k in ("sx0", "sv0", "sv")}
    for k, label in (("sx0", "sigma x0"), ("sv0", "sigma v0"), ("sv", "sv")):
        if not pos[k] > 0:
            raise FileFormatError(f"file name field {label}: must be > 0, got {m[k]}", path)
    extra = tuple(float(v) for v in m["rest"].split("_") if v)
    return PaperFileName(kind=m["kind"], words=m["words"], x0_m=(float(m["x0"]), float(m["y0"]), float(m["z0"])),
                         gps_period_frames=period, sigma_gps_m=sg, sigma_dso=sd, sigma_x0_m=pos["sx0"],
                         sigma_v0_mps=pos["sv0"], sv=pos["sv"], extra=extra)


@dataclass(frozen=True, eq=False)
class PaperFile:
    """One authors' file, read (arrays (N, ...) per row; see the module doc for the columns)."""

    path: Path
    name: PaperFileName
    summary: np.ndarray  #: (15,) line 1
    frame: np.ndarray  #: (N,) int frame index
    gt_xyz: np.ndarray  #: (N,3) ground truth [m]
    gps_xy: np.ndarray  #: (N,2) GPS [m]
    dso_xyz: np.ndarray  #: (N,3) DSO (world axes)
    kf_xyz: np.ndarray  #: (N,3) the authors' stored estimate [m]
    sha256: str = ""

    def __len__(self) -> int:
        return len(self.frame)

    def t_s(self, fps: float = PAPER_FPS) -> np.ndarray:
        """Frame times ``frame / fps`` [s]."""
        return self.frame / float(fps)

    @property
    def stored_rmse(self) -> np.ndarray:
        """The authors' stored KF "RMSE" x, y, z (summary numbers 7-9; not RMSEs, see the module doc)."""
        return np.array(self.summary[SUMMARY_KF])


def read_paper_file(path) -> PaperFile:
    """Read an authors' per-frame evaluation file.

    Raises :class:`~bslam.errors.FileFormatError` naming the file and the line (or name field) that
    does not fit: a name outside the pattern, a summary line without 15 numbers, a row with fewer
    than 12 columns or a different column count than the first row, a value that is not a finite
    number, frames that are not consecutive integers, or no rows.
    """
    path = Path(path)
    name = parse_paper_file_name(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise FileFormatError(f"cannot read: {e.strerror or e}", path) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise FileFormatError("not a text file (UTF-8)", path) from None
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise FileFormatError("empty; line 1 must hold the 15 summary numbers", path, 1)

    def row(i: int, line: str) -> np.ndarray:
        parts = line.split()
        try:
            vals = np.array([float(v) for v in parts])
        except ValueError:
            bad = next(j for j, v in enumerate(parts) if not _is_float(v))
            raise FileFormatError(f"column {bad}: not a number: {parts[bad]!r}", path, i + 1) from None
        if not np.all(np.isfinite(vals)):
            bad = int(np.argmin(np.isfinite(vals)))
            raise FileFormatError(f"column {bad}: not finite: {parts[bad]!r}", path, i + 1)
        return vals

    summary = row(0, lines[0])
    if len(summary) != _N_SUMMARY:
        raise FileFormatError(f"summary line: expected {_N_SUMMARY} numbers, got {len(summary)}", path, 1)
    rows = []
    ncol = None
    for i in range(1, len(lines)):
        if not lines[i].strip():
            continue
        v = row(i, lines[i])
        if ncol is None:
            ncol = len(v)
            if ncol < _MIN_COLUMNS:
                raise FileFormatError(f"expected at least {_MIN_COLUMNS} columns (frame, gt xyz, gps xy, dso xyz, "
                                      f"kf xyz, ...), got {ncol}", path, i + 1)
        elif len(v) != ncol:
            raise FileFormatError(f"expected {ncol} columns like the first row, got {len(v)}", path, i + 1)
        if rows and v[0] != rows[-1][1][0] + 1:
            raise FileFormatError(f"column 0 (frame): expected frame {rows[-1][1][0] + 1:g} after "
                                  f"{rows[-1][1][0]:g}, got {v[0]:g}", path, i + 1)
        if v[0] != round(v[0]) or v[0] < 0:
            raise FileFormatError(f"column 0 (frame): not a non-negative integer: {v[0]!r}", path, i + 1)
        rows.append((i + 1, v))
    if not rows:
        raise FileFormatError("no frame rows after the summary line", path, 2)
    d = np.stack([v[:_MIN_COLUMNS] for _, v in rows])
    return PaperFile(path=path, name=name, summary=summary, frame=d[:, 0].astype(np.int64), gt_xyz=d[:, 1:4],
                     gps_xy=d[:, 4:6], dso_xyz=d[:, 6:9], kf_xyz=d[:, 9:12], sha256=hashlib.sha256(raw).hexdigest())


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def paper_file_paths(file_or_dir) -> list[Path]:
    """The file itself, or the ``*.txt`` files of a folder (sorted by name)."""
    p = Path(file_or_dir)
    if p.is_dir():
        out = sorted(q for q in p.glob("*.txt") if q.is_file())
        if not out:
            raise InputError(f"{p}: no .txt files in this folder")
        return out
    if not p.is_file():
        raise InputError(f"{p}: no such file or folder")
    return [p]


def first_rows_norm_rmse(errors_xyz) -> np.ndarray:
    """The authors' stored "RMSE" of an error array ``(N,3)``: ``[||e_0||, ||e_1||, ||e_2||] / sqrt(N)``."""
    e = np.asarray(errors_xyz, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] != 3 or len(e) < 3:
        raise InputError(f"first_rows_norm_rmse: expected (N>=3, 3) errors, got shape {e.shape}")
    return np.linalg.norm(e[:3], axis=1) / math.sqrt(len(e))


def _poses(xyz: np.ndarray) -> np.ndarray:
    from bslam.geometry import make_pose

    return make_pose(np.broadcast_to(np.eye(3), (len(xyz), 3, 3)), xyz)


def paper_file_inputs(pf: PaperFile, fps: float = PAPER_FPS):
    """:class:`~bslam.fusion.FusionInputs` of a file: frames at ``frame / fps``, ground truth with identity
    orientation, GPS x, y at every row (z 0, not used), DSO positions as VO poses (identity orientation)."""
    from bslam.fusion.base import FusionInputs
    from bslam.gnss.fixes import GnssFixes
    from bslam.trajectory import Trajectory

    t = pf.t_s(fps)
    n = len(t)
    gnss = None
    if pf.name.uses_gps:
        gnss = GnssFixes(t_s=t, enu=np.c_[pf.gps_xy, np.zeros(n)],
                         cov=np.broadcast_to(pf.name.sigma_gps_m[0] ** 2 * np.eye(3), (n, 3, 3)))
    vo = _poses(pf.dso_xyz) if pf.name.vo_mode != "none" else None
    return FusionInputs(t_s=t, gnss=gnss, T_vo_cam=vo, gt=Trajectory(t, _poses(pf.gt_xyz), name="ground_truth"),
                        T_world_cam0=np.eye(4), fps=fps, meta={"paper_file": str(pf.path)})


def paper_file_case(pf: PaperFile, update: str = "paper"):
    """The :class:`~bslam.fusion.FusionCase` of a file: paper conventions, GPS x, y at rows ``k % period == 0``."""
    from bslam.fusion.base import FusionCase

    n = pf.name
    return FusionCase(f"paper-{n.kind}-{n.vo_mode}-{update}", method="paper_kf", gps="xy" if n.uses_gps else "none",
                      gps_period_frames=n.gps_period_frames, gps_phase_frames=0, vo=n.vo_mode,
                      params=n.params(update), description=n.words)


@dataclass(eq=False)
class PaperReproduction:
    """bslam's run on one file with the published update and with the Joseph update.

    Attributes
    ----------
    file : the :class:`PaperFile`
    paper, joseph : :class:`~bslam.fusion.FusionResult` with ``update="paper"`` / ``"joseph"``
    max_diff_m : ``max |bslam (paper update) - stored estimate|`` over rows and axes [m]
    rmse_paper_m, rmse_joseph_m : (3,) RMSE per axis over **all** frames vs ground truth [m]
    stored_rmse : (3,) the authors' stored x, y, z values (summary 7-9)
    stored_is_first_rows : whether those equal :func:`first_rows_norm_rmse` of the stored estimate
    """

    file: PaperFile
    paper: object
    joseph: object
    max_diff_m: float
    rmse_paper_m: np.ndarray
    rmse_joseph_m: np.ndarray
    stored_rmse: np.ndarray
    stored_is_first_rows: bool

    @property
    def ok(self) -> bool:
        return bool(self.max_diff_m <= PAPER_TOLERANCE_M)

    def row(self) -> dict:
        """One table row (keys of :data:`TABLE_COLUMNS`)."""
        n = self.file.name
        rp, rj, st = self.rmse_paper_m, self.rmse_joseph_m, self.stored_rmse
        return {
            "file": self.file.path.name, "label": n.label, "kind": n.kind, "vo": n.vo_mode,
            "gps_period": n.gps_period_frames, "x0": " ".join(f"{v:g}" for v in n.x0_m), "frames": len(self.file),
            "max_diff_m": self.max_diff_m, "ok": self.ok,
            "rmse_x_m": rp[0], "rmse_y_m": rp[1], "rmse_z_m": rp[2], "rmse_xy_m": float(np.hypot(rp[0], rp[1])),
            "stored_x": st[0], "stored_y": st[1], "stored_z": st[2], "stored_is_first_rows": self.stored_is_first_rows,
            "joseph_rmse_x_m": rj[0], "joseph_rmse_y_m": rj[1], "joseph_rmse_z_m": rj[2],
            "joseph_rmse_xy_m": float(np.hypot(rj[0], rj[1])),
        }


def reproduce_paper_file(pf: PaperFile, fps: float = PAPER_FPS) -> PaperReproduction:
    """Run bslam's paper KF on ``pf`` (published update and Joseph update) and compare (see :class:`PaperReproduction`)."""
    from bslam.fusion.base import run_case

    inputs = paper_file_inputs(pf, fps)
    res = {u: run_case(paper_file_case(pf, u), inputs) for u in ("paper", "joseph")}
    diff = float(np.max(np.abs(res["paper"].positions_world - pf.kf_xyz)))
    stored = pf.stored_rmse
    # the stored values carry 6 decimals; a wrong formula misses by far more
    formula = len(pf) >= 3 and bool(np.allclose(first_rows_norm_rmse(pf.kf_xyz - pf.gt_xyz), stored, rtol=0,
                                                atol=PAPER_TOLERANCE_M))
    return PaperReproduction(file=pf, paper=res["paper"], joseph=res["joseph"], max_diff_m=diff,
                             rmse_paper_m=res["paper"].rmse(inputs), rmse_joseph_m=res["joseph"].rmse(inputs),
                             stored_rmse=stored, stored_is_first_rows=formula)


#: Table columns ``(key, header)`` in order.
TABLE_COLUMNS = [
    ("label", "case"), ("kind", "kind"), ("vo", "dso_as"), ("gps_period", "gps_period"), ("x0", "x0"),
    ("frames", "frames"), ("max_diff_m", "max_diff_m"), ("ok", "ok"),
    ("rmse_x_m", "rmse_x_m"), ("rmse_y_m", "rmse_y_m"), ("rmse_z_m", "rmse_z_m"), ("rmse_xy_m", "rmse_xy_m"),
    ("stored_x", "stored_x"), ("stored_y", "stored_y"), ("stored_z", "stored_z"),
    ("stored_is_first_rows", "stored_is_first_rows"),
    ("joseph_rmse_x_m", "joseph_rmse_x_m"), ("joseph_rmse_y_m", "joseph_rmse_y_m"),
    ("joseph_rmse_z_m", "joseph_rmse_z_m"), ("joseph_rmse_xy_m", "joseph_rmse_xy_m"), ("file", "file"),
]


def _cell(v, digits: int) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) < 10 ** (-digits) and v != 0 else f"{v:.{digits}f}"
    return str(v)


def _csv_cell(v) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return f"{v:.9g}"
    s = str(v)
    return '"' + s.replace('"', '""') + '"' if any(c in s for c in ',"\n') else s


def table_csv(rows: list[dict]) -> str:
    """The table as CSV (header = the keys of :data:`TABLE_COLUMNS`; floats with 9 significant digits)."""
    keys = [k for k, _ in TABLE_COLUMNS]
    lines = [",".join(keys)] + [",".join(_csv_cell(r[k]) for k in keys) for r in rows]
    return "\n".join(lines) + "\n"


def table_markdown(rows: list[dict], digits: int = 3) -> str:
    """The table as a GitHub markdown table (metres; ``max_diff_m`` in scientific notation)."""
    heads = [h for _, h in TABLE_COLUMNS]
    out = ["| " + " | ".join(heads) + " |", "|" + "|".join("---" for _ in heads) + "|"]
    for r in rows:
        cells = []
        for k, _ in TABLE_COLUMNS:
            v = r[k]
            cells.append(f"{v:.1e}" if k == "max_diff_m" else _cell(v, digits).replace("|", "\\|"))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def _slug(name: str) -> str:
    stem = name[:-4] if name.endswith(".txt") else name
    s = re.sub(r"[^A-Za-z0-9.+-]+", "_", stem).strip("_")
    return s or "file"


def _write_one(rep: PaperReproduction, folder: Path, plot: bool) -> None:
    from bslam.fsutil import atomic_write_json
    from bslam.geometry import make_pose
    from bslam.trajectory import Trajectory, write_tum

    pf = rep.file
    for u, res in (("paper", rep.paper), ("joseph", rep.joseph)):
        n = len(res)
        est = Trajectory(res.t_s, make_pose(np.broadcast_to(np.eye(3), (n, 3, 3)), res.positions_world),
                         name=f"bslam_paper_kf_{u}")
        write_tum(folder / f"estimate_{u}.tum", est)
    if plot:
        from bslam.eval.plots import plot_fusion_case

        n = pf.name
        gps = None
        if n.uses_gps:
            sel = (np.arange(len(pf)) % n.gps_period_frames == 0) & (np.arange(len(pf)) > 0)
            gps = np.c_[pf.gps_xy[sel], np.zeros(int(sel.sum()))]
        plot_fusion_case(folder / "plot.png", gt_xyz=pf.gt_xyz, fused_xyz=rep.paper.positions_world,
                         errors_xyz=rep.paper.positions_world - pf.gt_xyz, frames=pf.frame, gnss_xyz=gps,
                         vo_xyz=pf.dso_xyz if n.vo_mode == "position" else None, vo_label="DSO",
                         fused_label="bslam paper KF (published update)", title=n.label)
    summary = dict(rep.row())
    summary.update({"source": str(pf.path), "source_sha256": pf.sha256, "case": rep.paper.meta.get("case"),
                    "tolerance_m": PAPER_TOLERANCE_M, "plot": bool(plot)})
    atomic_write_json(folder / "summary.json", summary)


def reproduce_paper_files(file_or_dir, out_dir, *, fps: float = PAPER_FPS, plots: bool = True,
                          echo=None) -> list[dict]:
    """Reproduce every authors' file under ``file_or_dir`` into ``out_dir``; returns the table rows.

    Per file ``out_dir/<name>/``: ``estimate_paper.tum`` (bslam, published update), ``estimate_joseph.tum``
    (bslam, Joseph update), ``summary.json`` (the table row plus the source's SHA-256 and the case) and
    ``plot.png`` (the paper's figure: top view with GPS fixes used and DSO, error per axis over frames).
    Over all files ``out_dir/paper_table.csv`` and ``out_dir/paper_table.md``. A file whose
    ``summary.json`` names the same source content (and has its plot when asked) is not run again.
    ``echo`` (e.g. ``print``) gets one line per file.
    """
    import json

    from bslam.fsutil import atomic_write_text

    out_dir = Path(out_dir)
    paths = paper_file_paths(file_or_dir)
    names = [_slug(p.name) for p in paths]
    dup = sorted({s for s in names if names.count(s) > 1})
    if dup:
        raise InputError(f"{file_or_dir}: file names that map to the same output folder: {dup}")
    from bslam.fsutil import check_output_dir

    check_output_dir(out_dir, "output folder")
    # every file is read and reproduced before the first output is written: a stray or broken file among
    # them stops the command with nothing written (not after the good ones)
    plan = []
    for path, slug in zip(paths, names):
        folder = out_dir / slug
        raw_sha = hashlib.sha256(path.read_bytes()).hexdigest()
        prev = folder / "summary.json"
        done = None
        if prev.is_file():
            try:
                done = json.loads(prev.read_text())
            except (OSError, ValueError):
                done = None
        outputs = [folder / "estimate_paper.tum", folder / "estimate_joseph.tum"] + ([folder / "plot.png"] if plots else [])
        if (done and done.get("source_sha256") == raw_sha and (done.get("plot") or not plots)
                and all(p.is_file() for p in outputs)):
            plan.append((path, folder, {k: done[k] for k, _ in TABLE_COLUMNS}, None))
        else:
            rep = reproduce_paper_file(read_paper_file(path), fps)
            plan.append((path, folder, rep.row(), rep))
    rows = []
    for path, folder, row, rep in plan:
        if rep is not None:
            _write_one(rep, folder, plots)
        rows.append(row)
        if echo is not None:
            echo(f"{'ok  ' if row['ok'] else 'DIFF'} max |bslam - stored| {row['max_diff_m']:.1e} m  "
                 f"RMSE x/y/z {row['rmse_x_m']:.3f}/{row['rmse_y_m']:.3f}/{row['rmse_z_m']:.3f} m  "
                 f"(stored {row['stored_x']:.3f}/{row['stored_y']:.3f}/{row['stored_z']:.3f})  {path.name} "
                 f"{'(done before)' if rep is None else ''}")
    atomic_write_text(out_dir / "paper_table.csv", table_csv(rows))
    atomic_write_text(out_dir / "paper_table.md", table_markdown(rows))
    return rows
