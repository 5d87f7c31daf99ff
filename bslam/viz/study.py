"""One Rerun recording overlaying a study's variants (``study.rrd``; open with ``bslam view``).

Entity tree (world = our Z-up frame, metres)::

    world                                  view coordinates RIGHT_HAND_Z_UP (static)
    world/ground_truth/<trajectory>        ground truth of each distinct trajectory (static line strip)
    world/variants/<run>/vo                the run's VO, each segment Sim(3)-aligned (static line strips)
    world/variants/<run>/fused/<case>      the run's fused track per case (static line strip)
    errors/<run>/<case>                    horizontal position error [m] per frame (timeline ``frame``)
    errors/<run>/vo                        VO position error [m] per frame

One entity per variant run (``v003_s1``: variant 3, seed 1), so the viewer's entity tree toggles variants.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bslam.errors import InputError
from bslam.fsutil import atomic_output
from bslam.viz.recording import _UI, CASE_PALETTE, _rgb, _safe, default_eye

__all__ = ["StudyTrack", "write_study_recording"]


@dataclass(frozen=True, eq=False)
class StudyTrack:
    """One variant run to overlay.

    Attributes
    ----------
    name : run id (entity name)
    label : axis values as text (shown as the line label)
    ground_truth : key of its ground truth in ``ground_truths``
    vo_positions : (N,3) VO positions in the world [m] (NaN where none; segments aligned), or None
    vo_errors : (N,) VO position error [m], or None
    fused : {case: ((N,3) positions [m], (N,) horizontal error [m])}
    """

    name: str
    label: str
    ground_truth: str
    vo_positions: np.ndarray | None = None
    vo_errors: np.ndarray | None = None
    fused: dict = field(default_factory=dict)


def _strips(p: np.ndarray) -> list[np.ndarray]:
    """Runs of finite rows of (N,3) as separate line strips (a VO restart breaks the line)."""
    ok = np.all(np.isfinite(p), axis=1)
    out, start = [], None
    for i, v in enumerate(np.append(ok, False)):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if i - start >= 2:
                out.append(p[start:i])
            start = None
    return out


def write_study_recording(path, ground_truths: dict, tracks: list[StudyTrack], *, application_id: str = "bslam",
                          recording_name: str | None = None) -> Path:
    """Write ``tracks`` over their ground truths (``{key: (N,3) positions [m]}``) as one ``.rrd`` (atomically)."""
    import rerun as rr

    if not tracks:
        raise InputError("study recording: no variant runs to log")
    names = [_safe(t.name) for t in tracks]
    if len(set(names)) != len(names):
        raise InputError(f"study recording: duplicate run names {names}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    allp = np.concatenate([np.asarray(g, dtype=np.float64) for g in ground_truths.values()])
    eye, target = default_eye(allp)
    import rerun.blueprint as rrb

    bp = rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin="world", name="variants",
                          eye_controls=rrb.EyeControls3D(position=eye, look_target=target,
                                                                     eye_up=[0.0, 0.0, 1.0])),
        rrb.TimeSeriesView(origin="errors", name="position errors [m]")), collapse_panels=True)
    rec = rr.RecordingStream(application_id)
    rr.set_log_time_enabled(False, recording=rec)
    with atomic_output(path) as tmp:
        try:
            rec.save(str(tmp), default_blueprint=bp)
            if recording_name:
                rec.send_recording_name(recording_name)
            rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            for key, g in ground_truths.items():
                rec.log(f"world/ground_truth/{_safe(key)}",
                        rr.LineStrips3D([np.asarray(g, dtype=np.float64)], colors=[[40, 40, 40]], radii=[_UI(2.5)],
                                        labels=["ground truth"]), static=True)
            for i, (t, name) in enumerate(zip(tracks, names)):
                c = _rgb(CASE_PALETTE[i % len(CASE_PALETTE)])
                base = f"world/variants/{name}"
                if t.vo_positions is not None:
                    s = _strips(np.asarray(t.vo_positions, dtype=np.float64))
                    if s:
                        rec.log(f"{base}/vo", rr.LineStrips3D(s, colors=[c], radii=[_UI(1.5)],
                                                              labels=[f"{name} VO ({t.label})"] * len(s)), static=True)
                series = {}
                if t.vo_errors is not None:
                    series["vo"] = np.asarray(t.vo_errors, dtype=np.float64)
                for case, (pos, err) in t.fused.items():
                    cn = _safe(case)
                    rec.log(f"{base}/fused/{cn}", rr.LineStrips3D([np.asarray(pos, dtype=np.float64)], colors=[c],
                                                                   radii=[_UI(2.0)], labels=[f"{name} {case}"]),
                            static=True)
                    series[cn] = np.asarray(err, dtype=np.float64)
                for sname, e in series.items():
                    ent = f"errors/{name}/{sname}"
                    ok = np.isfinite(e)
                    rec.log(ent, rr.SeriesLines(colors=[c], names=[f"{name} {sname} ({t.label})"], widths=[1.5]),
                            static=True)
                    if ok.any():
                        rec.send_columns(ent, indexes=[rr.TimeColumn("frame", sequence=np.flatnonzero(ok))],
                                         columns=rr.Scalars.columns(scalars=e[ok]))
            rec.flush()
        finally:
            rec.disconnect()
    return path
