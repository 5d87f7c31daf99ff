"""Files of one fusion case in a run folder: ``fusion/<case>.tum``, ``.csv`` and ``.npz``.

``<case>.csv`` has one row per frame::

    frame,t_s,x_m,y_m,z_m,cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz,err_x_m,err_y_m,err_z_m,
    <state names...>,P_<a>_<b> for every a <= b of the state

(world ENU positions and their covariance [m, m^2], the error against ground truth, then the
filter's full state and covariance, upper triangle). ``<case>.tum`` holds the fused positions with
the VO's orientation placed in the world where the VO has a pose (identity elsewhere): the
filters estimate position only; each VO segment is placed as the fusion placed it). ``<case>.npz`` keeps
the arrays for later stages.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.fsutil import atomic_write_bytes, atomic_write_text

__all__ = ["save_fusion_result", "load_fusion_arrays"]


def save_fusion_result(prefix, res, gt, vo=None, inputs=None) -> dict[str, Path]:
    """Write ``<prefix>.tum``, ``<prefix>.csv`` and ``<prefix>.npz`` for a :class:`~bslam.fusion.FusionResult`.

    The orientation in the TUM file is the VO's, placed per segment as ``inputs`` (the fusion's
    :class:`~bslam.fusion.FusionInputs`) placed it, or causally from ``vo`` and ``gt`` without ``inputs``.
    """
    from bslam.dso.interface import place_segments
    from bslam.trajectory import Trajectory, format_tum

    prefix = Path(prefix)
    n = len(res.t_s)
    pos = np.asarray(res.positions_world, dtype=np.float64)
    cov = np.asarray(res.position_covariance, dtype=np.float64)
    err = pos - gt.positions if len(gt) == n else np.full((n, 3), np.nan)
    R = np.repeat(np.eye(3)[None], n, 0)
    if inputs is not None and inputs.has_vo and inputs.n_frames == n and inputs.vo_valid.any():
        Rv = inputs.vo_rotations_world()
        ok = inputs.vo_valid
        R[ok] = Rv[ok]
    elif vo is not None and len(vo.t_s) == n and vo.has_pose.any():
        for sg in place_segments(vo, gt, origin_pose="identity"):
            R[sg.frames] = sg.world_from_vo.R @ vo.T_vo_cam[sg.frames, :3, :3]
    tum = format_tum(Trajectory(res.t_s, geo.make_pose(R, pos), name=res.case))
    hdr = (f"# fused positions of case {res.case} ({res.method}); orientation from VO placed in the world "
           "where available (filters estimate position only)\n# timestamp tx ty tz qx qy qz qw\n")
    out = {"tum": atomic_write_text(prefix.with_suffix(".tum"), hdr + tum)}
    names = [str(s) for s in res.state_names]
    iu = np.triu_indices(len(names))
    cols = (["frame", "t_s", "x_m", "y_m", "z_m", "cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz",
             "err_x_m", "err_y_m", "err_z_m"] + names + [f"P_{names[i]}_{names[j]}" for i, j in zip(*iu)])
    pu = np.triu_indices(3)
    data = np.column_stack([np.arange(n), res.t_s, pos, cov[:, pu[0], pu[1]], err, res.state,
                            res.covariance[:, iu[0], iu[1]]])
    buf = io.StringIO()
    buf.write(",".join(cols) + "\n")
    for row in data:
        buf.write(",".join([str(int(row[0]))] + [f"{v:.9g}" for v in row[1:]]) + "\n")
    out["csv"] = atomic_write_text(prefix.with_suffix(".csv"), buf.getvalue())
    b = io.BytesIO()
    np.savez_compressed(b, t_s=res.t_s, positions=pos, position_cov=cov, errors=err, state=res.state,
                        covariance=res.covariance, state_names=np.array(names),
                        velocities=res.velocities_world if res.velocities_world is not None else np.full((n, 3), np.nan),
                        **_update_arrays(res))
    out["npz"] = atomic_write_bytes(prefix.with_suffix(".npz"), b.getvalue())
    return out


def _update_arrays(res) -> dict:
    out = {}
    for sensor, log in (res.updates or {}).items():
        out[f"upd__{sensor}__frame"] = log.frame
        out[f"upd__{sensor}__nis"] = log.nis
        out[f"upd__{sensor}__accepted"] = log.accepted
        out[f"upd__{sensor}__dim"] = np.array(log.dim)
    return out


def load_fusion_arrays(prefix) -> dict:
    """The arrays saved by :func:`save_fusion_result` (``updates`` as {sensor: {frame, nis, accepted, dim}})."""
    with np.load(Path(prefix).with_suffix(".npz")) as z:
        d = {k: z[k] for k in z.files}
    ups = {}
    for k in [k for k in d if k.startswith("upd__")]:
        _, sensor, what = k.split("__")
        ups.setdefault(sensor, {})[what] = d.pop(k)
    d["updates"] = ups
    return d
