"""One Rerun recording (``.rrd``) per run, with a default blueprint.

This is the only module tree in bslam that imports :mod:`rerun`. It receives finished results as
plain arrays / :class:`~bslam.trajectory.Trajectory` objects and writes them to a file.

Entity tree (world = our Z-up frame, metres)::

    world                       view coordinates RIGHT_HAND_Z_UP (static)
    world/ground_truth          full path (static line strip)
    world/gnss/fixes            all GNSS fixes (static points)
    world/gnss/current          the fix at the current frame
    world/vo/path               VO placed in the world (static line strip)
    world/vo/points             VO point cloud in the world (static)
    world/fused/<case>/path     fused track (static line strip)
    world/fused/<case>/position current fused position
    world/fused/<case>/uncertainty   k-sigma position covariance ellipsoid at the current frame
    world/camera                ground-truth camera pose per frame (Transform3D)
    world/camera/image          pinhole + current frame (JPEG) -> frustum in 3D, image view
    world/camera/image/vo_points   the VO's tracked points in the current frame [px] (on the image)
    errors/<case>/{x,y,z}       signed per-axis position error [m] per frame
    nees/<case>                 NEES of the position per frame (or what the caller gives: the Monte Carlo average
                                NEES / dof), with its pass/fail in the legend
    nees/bounds_<d>dof/{lower,upper}  its 95% chi-square bounds (constant lines), when given
    top/...                     top view in metres (x East right, y North up): ground truth, GNSS, VO, fused
                                tracks and current positions; readable offline (no map tiles)
    map/gnss, map/ground_truth  GNSS fixes and ground truth as lat/lon (map view: needs internet map tiles)
    summary                     the run's summary table (text)
    imu/gyro/{x,y,z}            IMU angular rate [rad/s] per sample (the IMU body's axes, T_cam_imu), when the run has an IMU
    imu/accel/{x,y,z}           IMU specific force [m/s^2] per sample

Timelines: ``frame`` (sequence) and ``time`` (duration, seconds from the first frame).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bslam.errors import InputError
from bslam.eval.plots import COLORS
from bslam.fsutil import atomic_output

__all__ = ["FusedTrack", "write_recording", "build_blueprint", "default_eye", "ENTITY_PATHS", "CASE_PALETTE"]

#: Colours of fused tracks, one per case (RGB), cycling.
CASE_PALETTE = [(213, 50, 50), (204, 121, 167), (0, 158, 115), (148, 103, 189), (240, 228, 66), (140, 86, 75),
                (188, 189, 34), (23, 190, 207)]

ENTITY_PATHS = {
    "ground_truth": "world/ground_truth",
    "gnss": "world/gnss/fixes",
    "vo": "world/vo/path",
    "vo_points": "world/vo/points",
    "camera": "world/camera",
    "image": "world/camera/image",
    "errors": "errors",
    "nees": "nees",
    "map_gnss": "map/gnss",
    "map_gt": "map/ground_truth",
    "vo_image_points": "world/camera/image/vo_points",
    "top": "top",
    "summary": "summary",
}


@dataclass(frozen=True, eq=False)
class FusedTrack:
    """A fused estimate to log.

    Attributes
    ----------
    name : case name (used in entity paths; letters, digits, ``_``, ``-``)
    t_s : (N,) times [s]
    positions : (N,3) world positions [m]
    cov_pos : (N,3,3) position covariance [m^2] or None
    errors_xyz : (N,3) signed error vs ground truth [m] or None
    nees : (N,) NEES per frame or None
    nees_label : legend text of the NEES series (default ``"<name> NEES"``), e.g. with its pass/fail
    """

    name: str
    t_s: np.ndarray
    positions: np.ndarray
    cov_pos: np.ndarray | None = None
    errors_xyz: np.ndarray | None = None
    nees: np.ndarray | None = None
    nees_label: str | None = None


def _rr():
    import rerun as rr

    return rr


def _safe(name: str) -> str:
    out = "".join(c if (c.isalnum() or c in "_-") else "_" for c in str(name))
    if not out:
        raise InputError(f"recording: empty entity name from {name!r}")
    return out


def default_eye(positions) -> tuple[list, list]:
    """A 3/4 bird's-eye view of a track: ``(eye position, look target)`` [m], world Z up."""
    p = np.asarray(positions, dtype=np.float64)
    lo, hi = p.min(axis=0), p.max(axis=0)
    c = 0.5 * (lo + hi)
    ext = max(float(np.max(hi[:2] - lo[:2])), 5.0)
    eye = c + np.array([-0.5 * ext, -0.9 * ext, 0.7 * ext])
    return eye.tolist(), c.tolist()


def build_blueprint(case_names: list[str], has_image: bool = True, has_map: bool = True,
                    has_nees: bool = True, eye=None, has_imu: bool = False, nees_range=None,
                    has_summary: bool = False, nees_name: str = "NEES (position)", top_bounds=None,
                    errors_range=None):
    """The default layout: 3D view (| summary tab) | (camera image with the VO's points, error and NEES time
    series, top view (| GNSS map tab)).

    ``eye``: optional ``(position, look_target)`` of the 3D view's camera (see :func:`default_eye`).
    ``nees_range``, ``errors_range``: ``(lo, hi)`` of the NEES and error plots' y axes (clipped so the
    steady state stays visible).
    ``top_bounds``: ``((x0, x1), (y0, y1))`` of the top view [m, y North up]. The map view needs internet
    map tiles; the top view, first, needs none.
    """
    import rerun.blueprint as rrb

    eye_kw = {}
    if eye is not None:
        eye_kw["eye_controls"] = rrb.EyeControls3D(position=eye[0], look_target=eye[1], eye_up=[0.0, 0.0, 1.0])

    right = []
    if has_image:
        right.append(rrb.Spatial2DView(origin=ENTITY_PATHS["image"], name="camera image + VO points"))
    if errors_range is None:
        right.append(rrb.TimeSeriesView(origin="errors", name="position error per axis [m]"))
    else:
        lo, hi = map(float, errors_range)
        right.append(rrb.TimeSeriesView(origin="errors", name=f"position error per axis [m] (clipped at {lo:g}..{hi:g})",
                                        axis_y=rrb.ScalarAxis(range=(lo, hi), zoom_lock=False)))
    if has_nees:
        ax = {} if nees_range is None else {"axis_y": rrb.ScalarAxis(range=tuple(map(float, nees_range)),
                                                                     zoom_lock=False)}
        right.append(rrb.TimeSeriesView(origin="nees", name=nees_name, **ax))
    if has_imu:
        right.append(rrb.Tabs(rrb.TimeSeriesView(origin="imu/gyro", name="IMU gyro [rad/s]"),
                              rrb.TimeSeriesView(origin="imu/accel", name="IMU accel [m/s^2]")))
    tb = {}
    if top_bounds is not None:
        (x0, x1), (y0, y1) = top_bounds
        tb = {"visual_bounds": rrb.VisualBounds2D(x_range=(float(x0), float(x1)), y_range=(float(-y1), float(-y0)))}
    top = rrb.Spatial2DView(origin=ENTITY_PATHS["top"], name="top view [m] (x East, y North)", **tb)
    right.append(rrb.Tabs(top, rrb.MapView(origin="map", name="GNSS map (internet tiles)")) if has_map else top)
    left = rrb.Spatial3DView(origin="world", name="3D world", **eye_kw)
    if has_summary:
        left = rrb.Tabs(left, rrb.TextDocumentView(origin=ENTITY_PATHS["summary"], name="summary"))
    return rrb.Blueprint(
        rrb.Horizontal(
            left,
            rrb.Vertical(*right),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _frame_index(t_ref, t):
    """Nearest frame index in ``t_ref`` for each time in ``t``."""
    k = np.clip(np.searchsorted(t_ref, t), 1, len(t_ref) - 1) if len(t_ref) > 1 else np.zeros(len(t), int)
    if len(t_ref) > 1:
        k = np.where(np.abs(t_ref[k - 1] - t) <= np.abs(t_ref[k] - t), k - 1, k)
    return np.asarray(k, dtype=np.int64)


def _ellipsoids(cov, k_sigma, cap_m):
    """Half sizes (N,3) and quaternions xyzw (N,4) of k-sigma ellipsoids of covariances (N,3,3)."""
    from bslam import geometry as geo

    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    w, V = np.linalg.eigh(cov)
    w = np.clip(w, 0.0, None)
    det = np.linalg.det(V)
    V[det < 0, :, 2] *= -1.0  # proper rotation
    half = np.minimum(k_sigma * np.sqrt(w), cap_m)
    return half, geo.quat_xyzw_from_rotation(V)


def _jpeg(path: Path, size_wh: tuple[int, int], quality: int) -> bytes:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"recording: cannot read image {path}")
    if (img.shape[1], img.shape[0]) != tuple(size_wh):
        img = cv2.resize(img, tuple(size_wh), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise InputError(f"recording: cannot encode {path} as JPEG")
    return buf.tobytes()


def write_recording(
    path,
    *,
    ground_truth,
    camera=None,
    frame_paths: list | None = None,
    image_every: int = 1,
    image_max_width: int = 640,
    jpeg_quality: int = 85,
    gnss_t_s=None,
    gnss_enu=None,
    gnss_latlon=None,
    gt_latlon=None,
    vo=None,
    vo_points_world=None,
    tracks: list[FusedTrack] = (),
    k_sigma: float = 2.0,
    ellipsoid_every: int = 5,
    application_id: str = "bslam",
    recording_id: str | None = None,
    recording_name: str | None = None,
    imu=None,
    vo_image_points=None,
    nees_bounds: dict | None = None,
    nees_range=None,
    nees_name: str = "NEES (position)",
    summary_text: str | None = None,
    errors_range=None,
) -> Path:
    """Write one run as a Rerun ``.rrd`` file with the default blueprint (atomically).

    Parameters
    ----------
    path : output ``.rrd``
    ground_truth : :class:`~bslam.trajectory.Trajectory` of the rendered frames (frame k = pose k)
    camera : :class:`~bslam.camera.Camera` (frustum + image view), optional
    frame_paths : image files of the frames (index = frame), optional; logged every ``image_every``
        frames as JPEG, downscaled to at most ``image_max_width`` pixels wide
    gnss_t_s, gnss_enu : (K,) times [s] and (K,3) world positions [m] of GNSS fixes
    gnss_latlon, gt_latlon : (K,2) / (N,2) geodetic lat, lon [deg] for the map view
    vo : VO trajectory placed in the world (:class:`~bslam.trajectory.Trajectory`), optional
    vo_points_world : (M,3) VO point cloud in the world [m], optional
    tracks : fused estimates (:class:`FusedTrack`)
    k_sigma : ellipsoid size in standard deviations; ``ellipsoid_every``: log one every n frames. Half
        axes are capped at a quarter of the track's extent (at least 2 m): an unobserved axis (z with
        x-y GNSS) has an ever-growing variance that would otherwise swamp the 3D view
    The 3D view starts from a 3/4 bird's-eye view of the ground truth (:func:`default_eye`).
    recording_id : stable id (e.g. the run's config hash) so reloading replaces the old recording
    imu : :class:`~bslam.imu.ImuData` (or anything with ``t_s``, ``gyro_radps``, ``accel_mps2``), optional:
        logged as the scalar series ``imu/gyro/{x,y,z}`` and ``imu/accel/{x,y,z}`` (the IMU body's axes)
    vo_image_points : per frame (index = frame) an ``(M,2)`` array of the VO's tracked points in that frame's
        image [px, the camera's full resolution] or None; drawn on the camera image
    nees_bounds : ``{label: (lower, upper)}`` bounds drawn with the NEES series, each a constant or ``(N,)`` per
        frame (e.g. the Monte Carlo 95% bounds); ``nees_range``: the NEES plot's y range; ``nees_name``: its title;
        ``errors_range``: the error plot's y range [m]
    summary_text : the run's summary table, shown in a tab beside the 3D view
    The top view (``top/``, metres) shows the tracks without map tiles.
    """
    rr = _rr()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    gt = ground_truth
    t0 = float(gt.t_s[0])
    case_names = [_safe(tr.name) for tr in tracks]
    if len(set(case_names)) != len(case_names):
        raise InputError(f"recording: duplicate fused track names {case_names}")
    has_image = camera is not None
    has_map = gnss_latlon is not None or gt_latlon is not None
    has_nees = any(tr.nees is not None for tr in tracks)
    lo, hi = gt.positions[:, :2].min(axis=0), gt.positions[:, :2].max(axis=0)
    pad = max(5.0, 0.1 * float(np.max(hi - lo)))
    bp = build_blueprint(case_names, has_image=has_image, has_map=has_map, has_nees=has_nees,
                         eye=default_eye(gt.positions), has_imu=imu is not None, nees_range=nees_range,
                         has_summary=summary_text is not None, nees_name=nees_name,
                         top_bounds=((lo[0] - pad, hi[0] + pad), (lo[1] - pad, hi[1] + pad)),
                         errors_range=errors_range)
    img_scale = 1.0
    ext = float(np.max(np.ptp(gt.positions[:, :2], axis=0))) if len(gt) > 1 else 0.0
    cap_m = max(2.0, 0.25 * ext)  # unobserved axes grow without bound; keep the 3D view readable
    if camera is not None and camera.width > image_max_width:
        img_scale = image_max_width / camera.width
        camera = camera.scaled(img_scale)  # the logged images are downscaled to this

    rec = rr.RecordingStream(application_id, recording_id=recording_id or None)
    rr.set_log_time_enabled(False, recording=rec)
    with atomic_output(path) as tmp:  # fsync, plain file mode, rename; removed on failure
        try:
            rec.save(str(tmp), default_blueprint=bp)
            if recording_name:
                rec.send_recording_name(recording_name)
            _log_static(rr, rec, gt, camera, gnss_enu, gnss_latlon, gt_latlon, vo, vo_points_world, tracks)
            _log_temporal(rr, rec, gt, t0, camera, frame_paths, image_every, jpeg_quality,
                          gnss_t_s, gnss_enu, tracks, k_sigma, ellipsoid_every, cap_m)
            _log_top(rr, rec, gt, t0, gnss_enu, vo, tracks)
            if nees_bounds:
                _log_bounds(rr, rec, gt, t0, nees_bounds)
            if camera is not None and vo_image_points is not None:
                _log_vo_image_points(rr, rec, gt, t0, vo_image_points, img_scale, image_every)
            if summary_text is not None:
                rec.log(ENTITY_PATHS["summary"], rr.TextDocument(summary_text), static=True)
            if imu is not None:
                _log_imu(rr, rec, imu, gt, t0)
            rec.flush()
        finally:
            rec.disconnect()
    return path


def _UI(points: float) -> float:
    """A radius in UI points (Rerun: negative radii are screen-space), so tracks stay visible at any zoom."""
    return -float(points)


def _rgb(c):
    return [int(v) for v in c]


def _log_static(rr, rec, gt, camera, gnss_enu, gnss_latlon, gt_latlon, vo, vo_pts, tracks):
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(ENTITY_PATHS["ground_truth"],
            rr.LineStrips3D([gt.positions], colors=[_rgb(COLORS["ground_truth"])], radii=[_UI(2.5)],
                            labels=["ground truth"]), static=True)
    if gnss_enu is not None and len(gnss_enu):
        g = np.asarray(gnss_enu, dtype=np.float64)
        rec.log(ENTITY_PATHS["gnss"], rr.Points3D(g, colors=[_rgb(COLORS["gnss"])], radii=[_UI(3.0)]), static=True)
    if vo is not None:
        rec.log(ENTITY_PATHS["vo"], rr.LineStrips3D([vo.positions], colors=[_rgb(COLORS["vo"])], radii=[_UI(2.0)],
                                                    labels=["VO"]), static=True)
    if vo_pts is not None and len(vo_pts):
        p = np.asarray(vo_pts, dtype=np.float64)
        rec.log(ENTITY_PATHS["vo_points"], rr.Points3D(p, colors=[[120, 120, 160]], radii=[_UI(1.5)]), static=True)
    for i, tr in enumerate(tracks):
        c = _rgb(CASE_PALETTE[i % len(CASE_PALETTE)])
        name = _safe(tr.name)
        rec.log(f"world/fused/{name}/path",
                rr.LineStrips3D([np.asarray(tr.positions, dtype=np.float64)], colors=[c], radii=[_UI(2.0)],
                                labels=[name]), static=True)
        if tr.errors_xyz is not None:
            for k, a in enumerate("xyz"):
                rec.log(f"errors/{name}/{a}",
                        rr.SeriesLines(colors=[_rgb(COLORS[a]) if len(tracks) == 1 else _shade(c, k)],
                                       names=[f"{name} {a}"], widths=[1.5]), static=True)
        if tr.nees is not None:
            rec.log(f"nees/{name}", rr.SeriesLines(colors=[c], names=[tr.nees_label or f"{name} NEES"], widths=[1.5]),
                    static=True)
    if camera is not None:
        rec.log(ENTITY_PATHS["image"],
                rr.Pinhole(focal_length=[float(camera.fx), float(camera.fy)], width=int(camera.width),
                           height=int(camera.height), principal_point=[float(camera.cx), float(camera.cy)],
                           camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=1.0), static=True)
    if gnss_latlon is not None and len(gnss_latlon):
        rec.log(ENTITY_PATHS["map_gnss"], rr.GeoPoints(lat_lon=np.asarray(gnss_latlon, dtype=np.float64),
                                                       colors=[_rgb(COLORS["gnss"])], radii=[4.0]), static=True)
    if gt_latlon is not None and len(gt_latlon):
        rec.log(ENTITY_PATHS["map_gt"], rr.GeoLineStrings(lat_lon=[np.asarray(gt_latlon, dtype=np.float64)],
                                                          colors=[_rgb(COLORS["ground_truth"])],
                                                          radii=[2.0]), static=True)


def _timeline(rr, frames, t_rel_s):
    """The index columns of a series on both timelines: ``frame`` (sequence) and ``time`` [s since the first frame]."""
    return [rr.TimeColumn("frame", sequence=frames), rr.TimeColumn("time", duration=t_rel_s)]


def _top_xy(p):
    """World x, y [m] as 2D view coordinates (2D views point y down: North up needs -y)."""
    p = np.asarray(p, dtype=np.float64)
    return np.c_[p[:, 0], -p[:, 1]]


def _log_top(rr, rec, gt, t0, gnss_enu, vo, tracks) -> None:
    """The top view: every track in metres, and the current positions per frame."""
    top = ENTITY_PATHS["top"]
    rec.log(f"{top}/ground_truth", rr.LineStrips2D([_top_xy(gt.positions)], colors=[_rgb(COLORS["ground_truth"])],
                                                   radii=[_UI(2.0)], labels=["ground truth"]), static=True)
    if gnss_enu is not None and len(gnss_enu):
        rec.log(f"{top}/gnss", rr.Points2D(_top_xy(gnss_enu), colors=[_rgb(COLORS["gnss"])], radii=[_UI(2.0)]),
                static=True)
    if vo is not None:
        rec.log(f"{top}/vo", rr.LineStrips2D([_top_xy(vo.positions)], colors=[_rgb(COLORS["vo"])], radii=[_UI(1.5)]),
                static=True)
    idx = _timeline(rr, np.arange(len(gt)), gt.t_s - t0)
    rec.log(f"{top}/camera", rr.Points2D.from_fields(colors=[_rgb(COLORS["ground_truth"])], radii=[_UI(5.0)]),
            static=True)
    rec.send_columns(f"{top}/camera", indexes=idx, columns=rr.Points2D.columns(positions=_top_xy(gt.positions)))
    for i, tr in enumerate(tracks):
        c = _rgb(CASE_PALETTE[i % len(CASE_PALETTE)])
        name = _safe(tr.name)
        rec.log(f"{top}/fused/{name}", rr.LineStrips2D([_top_xy(tr.positions)], colors=[c], radii=[_UI(1.5)],
                                                         labels=[name]), static=True)


def _log_bounds(rr, rec, gt, t0, bounds: dict) -> None:
    """Bound lines over all frames beside the NEES series (``nees/<label>/{lower,upper}``): each bound a constant
    or an ``(N,)`` array (per frame, e.g. from each frame's count of finite Monte Carlo runs)."""
    n = len(gt)
    idx = _timeline(rr, np.arange(n), gt.t_s - t0)
    for label, (lo, hi) in bounds.items():
        name = _safe(label)
        for part, v in (("lower", lo), ("upper", hi)):
            rec.log(f"nees/{name}/{part}", rr.SeriesLines(colors=[[90, 90, 90]], names=[f"{label} {part}"],
                                                          widths=[1.0]), static=True)
            vals = np.broadcast_to(np.asarray(v, dtype=np.float64), (n,))  # constant, or one value per frame
            rec.send_columns(f"nees/{name}/{part}", indexes=idx, columns=rr.Scalars.columns(scalars=vals))


def _log_vo_image_points(rr, rec, gt, t0, pts, scale: float, every: int) -> None:
    """The VO's tracked points on the logged image frames (pixel coordinates scaled like the images)."""
    path = ENTITY_PATHS["vo_image_points"]
    rec.log(path, rr.Points2D.from_fields(colors=[[0, 220, 90]], radii=[_UI(1.5)]), static=True)
    for k in range(0, min(len(gt), len(pts)), max(1, int(every))):
        p = pts[k]
        rec.set_time("frame", sequence=int(k))
        rec.set_time("time", duration=float(gt.t_s[k] - t0))
        rec.log(path, rr.Points2D(np.zeros((0, 2)) if p is None else np.asarray(p, dtype=np.float64) * scale))


def _shade(c, k):
    f = (1.0, 0.7, 0.45)[k]
    return [int(round(v * f)) for v in c]


def _log_imu(rr, rec, imu, gt, t0) -> None:
    """IMU samples as scalar series on both timelines (frame = the nearest frame)."""
    t = np.asarray(imu.t_s, dtype=np.float64)
    idx = _timeline(rr, _frame_index(gt.t_s, t), t - t0)
    for name, values in (("gyro", imu.gyro_radps), ("accel", imu.accel_mps2)):
        v = np.asarray(values, dtype=np.float64)
        for k, a in enumerate("xyz"):
            rec.log(f"imu/{name}/{a}", rr.SeriesLines(names=f"{name} {a}"), static=True)
            rec.send_columns(f"imu/{name}/{a}", indexes=idx, columns=rr.Scalars.columns(scalars=v[:, k]))


def _log_temporal(rr, rec, gt, t0, camera, frame_paths, image_every, jpeg_quality,
                  gnss_t_s, gnss_enu, tracks, k_sigma, ellipsoid_every, cap_m):
    n = len(gt)
    frames = np.arange(n)
    idx = _timeline(rr, frames, gt.t_s - t0)
    # camera pose per frame (parent-from-child = world-from-camera)
    rec.send_columns(ENTITY_PATHS["camera"], indexes=idx,
                     columns=rr.Transform3D.columns(translation=gt.positions, mat3x3=gt.rotations))
    if gnss_t_s is not None and gnss_enu is not None and len(gnss_enu):
        gt_t = np.asarray(gnss_t_s, dtype=np.float64)
        fi = _frame_index(gt.t_s, gt_t)
        rec.log("world/gnss/current", rr.Points3D.from_fields(colors=[_rgb(COLORS["gnss"])], radii=[_UI(6.0)]),
                static=True)
        rec.send_columns("world/gnss/current",
                         indexes=_timeline(rr, fi, gt_t - t0),
                         columns=rr.Points3D.columns(positions=np.asarray(gnss_enu, dtype=np.float64)))
    for i, tr in enumerate(tracks):
        name = _safe(tr.name)
        t = np.asarray(tr.t_s, dtype=np.float64)
        fi = _frame_index(gt.t_s, t)
        tix = _timeline(rr, fi, t - t0)
        c = _rgb(CASE_PALETTE[i % len(CASE_PALETTE)])
        rec.log(f"world/fused/{name}/position", rr.Points3D.from_fields(colors=[c], radii=[_UI(6.0)]), static=True)
        rec.send_columns(f"world/fused/{name}/position", indexes=tix,
                         columns=rr.Points3D.columns(positions=np.asarray(tr.positions, dtype=np.float64)))
        if tr.errors_xyz is not None:
            e = np.asarray(tr.errors_xyz, dtype=np.float64)
            for k, a in enumerate("xyz"):
                ok = np.isfinite(e[:, k])
                rec.send_columns(f"errors/{name}/{a}",
                                 indexes=_timeline(rr, fi[ok], t[ok] - t0),
                                 columns=rr.Scalars.columns(scalars=e[ok, k]))
        if tr.nees is not None:
            v = np.asarray(tr.nees, dtype=np.float64)
            ok = np.isfinite(v)
            rec.send_columns(f"nees/{name}", indexes=_timeline(rr, fi[ok], t[ok] - t0),
                             columns=rr.Scalars.columns(scalars=v[ok]))
        if tr.cov_pos is not None:
            sel = np.arange(0, len(t), max(1, int(ellipsoid_every)))
            cov = np.asarray(tr.cov_pos, dtype=np.float64)[sel]
            ok = np.all(np.isfinite(cov), axis=(1, 2))
            sel = sel[ok]
            half, q = _ellipsoids(cov[ok], k_sigma, cap_m=cap_m)
            rec.log(f"world/fused/{name}/uncertainty",
                    rr.Ellipsoids3D.from_fields(colors=[c], fill_mode=rr.components.FillMode.MajorWireframe,
                                                line_radii=[_UI(1.0)]), static=True)
            rec.send_columns(f"world/fused/{name}/uncertainty",
                             indexes=_timeline(rr, fi[sel], t[sel] - t0),
                             columns=rr.Ellipsoids3D.columns(
                                 centers=np.asarray(tr.positions, dtype=np.float64)[sel],
                                 half_sizes=half, quaternions=q))
    if camera is not None and frame_paths:
        every = max(1, int(image_every))
        for k in range(0, min(n, len(frame_paths)), every):
            rec.set_time("frame", sequence=int(k))
            rec.set_time("time", duration=float(gt.t_s[k] - t0))
            rec.log(ENTITY_PATHS["image"],
                    rr.EncodedImage(contents=_jpeg(Path(frame_paths[k]), (camera.width, camera.height), jpeg_quality),
                                    media_type="image/jpeg"))
