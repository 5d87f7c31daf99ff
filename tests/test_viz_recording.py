"""The run recording: read back with RrdReader; entities, timelines, row counts and blueprint views."""

import numpy as np
import pytest

rr = pytest.importorskip("rerun")

from bslam.camera import Camera  # noqa: E402
from bslam.datasets.images import write_frame_png  # noqa: E402
from bslam.errors import InputError  # noqa: E402
from bslam.trajectory import loop  # noqa: E402
from bslam.viz import FusedTrack, recording_contents, write_recording  # noqa: E402
from bslam.viz.recording import _ellipsoids  # noqa: E402


@pytest.fixture(autouse=True)
def _strict():
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)


def test_recording_entities_timelines_and_blueprint(tmp_path):
    gt = loop([[0, 0], [20, 0], [20, 10], [0, 10]], n_frames=30, fps=25.0)
    n = len(gt)
    cam = Camera.from_fov(80, 60, 70.0)
    frames = [write_frame_png(tmp_path / "f" / f"{k:06d}.png", np.full((60, 80), 3 * k, np.uint8)) for k in range(n)]
    cov = np.repeat(np.diag([1.0, 2.0, 0.5])[None], n, 0)
    tracks = [FusedTrack("gps", gt.t_s, gt.positions + 0.2, cov, np.full((n, 3), 0.2), np.full(n, 2.0)),
              FusedTrack("vo-velocity", gt.t_s, gt.positions, None, np.zeros((n, 3)), None)]
    p = write_recording(tmp_path / "run.rrd", ground_truth=gt, camera=cam, frame_paths=frames, image_every=2,
                        gnss_t_s=gt.t_s[::5], gnss_enu=gt.positions[::5],
                        gnss_latlon=np.c_[52 + np.arange(6) * 1e-4, np.full(6, 16.0)],
                        vo=gt, vo_points_world=np.zeros((10, 3)), tracks=tracks, recording_id="run-1",
                        ellipsoid_every=5)
    c = recording_contents(p)
    assert c["recording_id"] == "run-1"
    ents = c["entities"]
    for e in ("world/ground_truth", "world/gnss/fixes", "world/vo/path", "world/vo/points", "map/gnss",
              "world/fused/gps/path", "world/fused/vo-velocity/path"):
        assert e in ents, e
    for e in ("world/camera", "world/camera/image", "errors/gps/x", "errors/vo-velocity/z", "nees/gps",
              "world/fused/gps/uncertainty", "world/gnss/current"):
        assert ents[e] == ["frame", "time"], e
    assert "nees/vo-velocity" not in ents and "world/fused/vo-velocity/uncertainty" not in ents
    assert c["rows"]["errors/gps/x"] == n + 1  # static series style + one scalar per frame
    assert c["rows"]["world/camera/image"] >= (n + 1) // 2  # pinhole (static) + every second frame
    assert c["rows"]["world/fused/gps/uncertainty"] >= 6
    kinds = sorted(v["kind"] for v in c["views"])
    assert kinds == ["2D", "2D", "3D", "Map", "TimeSeries", "TimeSeries"]
    origins = {(v["kind"], v["origin"]) for v in c["views"]}
    assert {("3D", "world"), ("2D", "world/camera/image"), ("2D", "top"), ("Map", "map")} <= origins
    assert "top/ground_truth" in ents and "top/fused/gps" in ents and ents["top/camera"] == ["frame", "time"]
    assert "summary" not in ents and "world/camera/image/vo_points" not in ents
    assert not list(tmp_path.glob(".run.rrd.*"))  # no temp file left


def test_recording_vo_points_on_image_bounds_and_summary(tmp_path):
    """The VO's points are logged on the image frames (scaled with the image), the NEES bounds as constant
    lines, the summary as a text view beside the 3D view."""
    gt = loop([[0, 0], [20, 0], [20, 10], [0, 10]], n_frames=12, fps=25.0)
    n = len(gt)
    cam = Camera.from_fov(800, 600, 70.0)
    frames = [write_frame_png(tmp_path / "f" / f"{k:06d}.png", np.full((600, 800), 9, np.uint8)) for k in range(n)]
    pts = [np.array([[400.0, 300.0], [10.0, 20.0]]) if k % 3 else None for k in range(n)]
    tr = FusedTrack("gps", gt.t_s, gt.positions, None, np.zeros((n, 3)), np.ones(n), nees_label="gps NEES/3 pass")
    p = write_recording(tmp_path / "run.rrd", ground_truth=gt, camera=cam, frame_paths=frames, image_max_width=400,
                        tracks=[tr], vo_image_points=pts, nees_bounds={"bounds_3dof": (0.8, 1.2)},
                        nees_range=(0, 5), errors_range=(-3, 3), summary_text="table")
    c = recording_contents(p)
    ents = c["entities"]
    assert ents["world/camera/image/vo_points"] == ["frame", "time"]
    assert c["rows"]["world/camera/image/vo_points"] == n + 1  # style + one (possibly empty) batch per frame
    assert c["rows"]["nees/bounds_3dof/lower"] == n + 1 and "nees/bounds_3dof/upper" in ents
    assert "summary" in ents
    kinds = sorted(v["kind"] for v in c["views"])
    assert kinds == ["2D", "2D", "3D", "TextDocument", "TimeSeries", "TimeSeries"]
    from rerun.chunk import RrdReader

    got = []
    for ch in RrdReader(str(p)).stream():
        if ch.entity_path.lstrip("/") == "world/camera/image/vo_points":
            rb = ch.to_record_batch()
            col = [nm for nm in rb.schema.names if nm.endswith("positions")]
            if col:
                got += [v for v in rb.column(col[0]).to_pylist() if v]
    assert [400.0 * 0.5, 300.0 * 0.5] in [list(x) for v in got for x in v]  # halved with the 400 px wide images


def test_ellipsoid_axes_from_covariance():
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    cov = R @ np.diag([4.0, 1.0, 9.0]) @ R.T
    half, q = _ellipsoids(cov[None], k_sigma=2.0, cap_m=100.0)
    from bslam import geometry as geo

    Rq = geo.rotation_from_quat_xyzw(q[0])
    # reconstruct: cov = Rq diag((half/k)^2) Rq^T
    np.testing.assert_allclose(Rq @ np.diag((half[0] / 2.0) ** 2) @ Rq.T, cov, atol=1e-9)
    np.testing.assert_allclose(sorted(half[0]), [2.0, 4.0, 6.0])


def test_duplicate_track_names_rejected(tmp_path):
    gt = loop([[0, 0], [20, 0], [20, 10], [0, 10]], n_frames=10, fps=25.0)
    t = FusedTrack("a", gt.t_s, gt.positions)
    with pytest.raises(InputError, match="duplicate"):
        write_recording(tmp_path / "r.rrd", ground_truth=gt, tracks=[t, t])
