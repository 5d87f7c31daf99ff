"""VO interface: VOResult helpers, placing a result in the world, save/load, the registry and run_vo / ``bslam vo``."""

import json

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.cli import main as cli_main
from bslam.datasets.bslam_layout import Sequence, write_sequence_header
from bslam.datasets.images import write_frame_png
from bslam.dso import (
    FrameStatus,
    VOResult,
    complete_by_interpolation,
    load_vo_result,
    origin_frame,
    place_in_world,
    result_from_poses,
    run_vo,
    save_vo_result,
    sidecar_paths,
    world_from_vo,
)
from bslam.dso import interface as itf
from bslam.errors import ConfigError, FileFormatError, InputError, VOError
from bslam.trajectory import Trajectory, loop, write_tum

S = FrameStatus


def tiny_sequence(root, n=12):
    """A curved path (rotation and translation change) with n 16x12 grey frames."""
    gt = loop([[0, 0], [6, 0], [6, 4], [0, 4]], speed_mps=2.0, corner_radius_m=1.5, fps=10.0, height_m=1.5)
    gt = gt[12 : 12 + n]  # through a corner: rotation and translation both change
    gt = Trajectory(gt.t_s - gt.t_s[0], gt.T_world_cam, name="gt")
    write_sequence_header(root, Camera(16, 12, 12.0, 12.0, 8.0, 6.0), gt, {"test": "vo_interface"})
    rng = np.random.default_rng(0)
    for k in range(n):
        write_frame_png(root / "frames" / f"{k:06d}.png", rng.integers(0, 256, (12, 16), dtype=np.uint8))
    return Sequence.open(root)


def oracle_result(seq, scale=0.5, first=2, drop=(6, 7), restart_at=None):
    """VO-like output from the ground truth: VO frame = camera of frame ``first``, positions scaled."""
    T = seq.ground_truth.T_world_cam
    rel = geo.invert(T[first]) @ T
    rel[:, :3, 3] *= scale
    n = len(seq)
    status = np.full(n, S.TRACKED, np.int8)
    status[:first] = S.NOT_INITIALISED
    status[list(drop)] = S.LOST
    rel[status != S.TRACKED] = np.nan
    seg = np.where(status == S.TRACKED, 0, -1)
    if restart_at is not None:
        seg[restart_at:][seg[restart_at:] >= 0] = 1
    kf = np.zeros(n, bool)
    kf[first::3] = True
    kf &= status == S.TRACKED
    pts = {first: np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 3.0]])}
    return VOResult(seq.t_s, rel, status, kf, pts, seg, {"total_s": 0.01}, "oracle",
                    {"origin_frame": first, "scale": scale})


@pytest.fixture
def seq(tmp_path):
    return tiny_sequence(tmp_path / "seq")


def test_voresult_validates_shapes_and_poses(seq):
    n = len(seq)
    with pytest.raises(InputError, match="shapes disagree"):
        VOResult(seq.t_s, np.tile(np.eye(4), (n - 1, 1, 1)), np.zeros(n), np.zeros(n, bool))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[3, 0, 0] = 2.0  # not a rotation, and frame 3 claims a pose
    with pytest.raises(InputError):
        VOResult(seq.t_s, T, np.zeros(n), np.zeros(n, bool))
    r = oracle_result(seq)
    c = r.counts()
    assert (c["TRACKED"], c["NOT_INITIALISED"], c["LOST"], c["INTERPOLATED"]) == (8, 2, 2, 0)
    assert c["segments"] == 1 and "8 tracked" in r.summary()


def test_place_in_world_recovers_ground_truth(seq):
    r = oracle_result(seq, scale=0.5, first=2)
    assert origin_frame(r) == 2
    sim = world_from_vo(r, seq.ground_truth)
    np.testing.assert_allclose(sim.matrix(), seq.ground_truth.T_world_cam[2], atol=1e-12)  # origin camera = VO frame
    w = place_in_world(r, seq.ground_truth, scale=2.0)  # the true scale (1 / 0.5)
    m = r.has_pose
    np.testing.assert_allclose(w.T_world_cam, seq.ground_truth.T_world_cam[m], atol=1e-9)
    # with the wrong scale only positions are off, along the rays from the origin camera
    w1 = place_in_world(r, seq.ground_truth, scale=1.0)
    p0 = seq.ground_truth.positions[2]
    np.testing.assert_allclose(w1.positions - p0, 0.5 * (seq.ground_truth.positions[m] - p0), atol=1e-9)
    np.testing.assert_allclose(w1.rotations, seq.ground_truth.rotations[m], atol=1e-12)
    with pytest.raises(InputError, match="scale"):
        place_in_world(r, seq.ground_truth, scale=0.0)


def test_place_in_world_when_vo_origin_is_not_the_origin_camera(seq):
    """A VO whose frame is some other frame (here: frame 2's camera moved and turned) still maps back."""
    r = oracle_result(seq, scale=0.5, first=2)
    rng = np.random.default_rng(4)
    T_shift = geo.make_pose(geo.rotation_from_rotvec(rng.normal(0, 0.4, 3)), rng.normal(0, 2, 3))
    hp = r.has_pose
    T = r.T_vo_cam.copy()
    T[hp] = T_shift @ T[hp]  # VO frame = another frame, origin frame 2 now at T_shift
    r2 = VOResult(r.t_s, T, r.status, r.is_keyframe, backend="shifted", meta={"origin_frame": 2})
    w = place_in_world(r2, seq.ground_truth, scale=2.0)
    np.testing.assert_allclose(w.T_world_cam, seq.ground_truth.T_world_cam[hp], atol=1e-9)
    sim = world_from_vo(r2, seq.ground_truth, scale=2.0)
    np.testing.assert_allclose(sim.apply_points(T[hp, :3, 3]), seq.ground_truth.positions[hp], atol=1e-9)


def test_origin_frame_without_meta_and_no_pose(seq):
    r = oracle_result(seq, first=3)
    r.meta.pop("origin_frame")
    assert origin_frame(r) == 3
    n = len(seq)
    empty = VOResult(seq.t_s, np.full((n, 4, 4), np.nan), np.full(n, S.NOT_INITIALISED), np.zeros(n, bool))
    with pytest.raises(VOError, match="no poses"):
        origin_frame(empty)
    with pytest.raises(VOError, match="no poses"):
        empty.trajectory()


def test_complete_by_interpolation_fills_only_inner_gaps_of_a_segment(seq):
    r = oracle_result(seq, drop=(6, 7, 11), restart_at=9)
    # segment 0: frames 2-5, 8; segment 1: frames 9, 10
    f = complete_by_interpolation(r)
    assert list(f.status[[6, 7]]) == [S.INTERPOLATED, S.INTERPOLATED]
    assert f.status[11] == S.LOST and f.status[0] == S.NOT_INITIALISED  # ends stay as they are
    assert list(f.segment[[6, 7]]) == [0, 0] and not f.is_keyframe[[6, 7]].any()
    assert f.meta["interpolated_frames"] == 2
    # interpolation between frames 5 and 8 equals the explicit formula
    want = geo.interpolate_poses(seq.t_s[[5, 8]], r.T_vo_cam[[5, 8]], seq.t_s[[6, 7]])
    np.testing.assert_allclose(f.T_vo_cam[[6, 7]], want, atol=1e-12)
    # inputs untouched, tracked poses unchanged
    assert np.isnan(r.T_vo_cam[6]).all() and r.status[6] == S.LOST
    np.testing.assert_array_equal(f.T_vo_cam[r.tracked], r.T_vo_cam[r.tracked])
    # the gap 8 -> 9 crosses a restart: nothing to fill there, and trajectory(segment=1) is frames 9, 10
    assert len(f.trajectory(segment=1)) == 2
    assert len(f.trajectory(include_interpolated=False)) == int(r.tracked.sum())


def test_result_from_poses_maps_times_to_frames(seq):
    t = seq.t_s
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, 0, 3] = [0.0, 1.0, 2.0]
    r = result_from_poses(t, t[[3, 5, 6]] + np.array([1e-7, -2e-7, 0.0]), T, keyframes=True, backend="x")
    assert list(np.flatnonzero(r.tracked)) == [3, 5, 6]
    assert list(r.status[:3]) == [S.NOT_INITIALISED] * 3 and r.status[4] == S.LOST and r.status[7] == S.LOST
    assert list(np.flatnonzero(r.is_keyframe)) == [3, 5, 6]
    np.testing.assert_array_equal(r.T_vo_cam[5, 0, 3], 1.0)
    with pytest.raises(VOError, match="matches no frame"):
        result_from_poses(t, [t[2] + 0.04], T[:1])  # 0.04 s off a 0.1 s grid
    with pytest.raises(VOError, match="several poses map to frame 2"):
        result_from_poses(t, [t[2], t[2] + 1e-6], T[:2])
    r0 = result_from_poses(t, [], np.zeros((0, 4, 4)))
    assert (r0.status == S.NOT_INITIALISED).all()


def test_save_load_round_trip(seq, tmp_path):
    r = complete_by_interpolation(oracle_result(seq, restart_at=9))
    paths = save_vo_result(r, tmp_path / "run" / "vo.tum")
    assert set(paths) == {"tum", "frames", "meta", "points"}
    assert paths["frames"].name == "vo_frames.csv" and paths["meta"].name == "vo_meta.json"
    tum_rows = [ln for ln in paths["tum"].read_text().splitlines() if not ln.startswith("#")]
    assert len(tum_rows) == int(r.has_pose.sum())  # only the poses that exist
    csv = paths["frames"].read_text().splitlines()
    assert csv[0] == "frame,t_s,status,is_keyframe,segment"
    assert csv[1].split(",")[2] == "NOT_INITIALISED" and csv[7].split(",")[2] == "INTERPOLATED"
    back = load_vo_result(paths["tum"])
    np.testing.assert_array_equal(back.status, r.status)
    np.testing.assert_array_equal(back.is_keyframe, r.is_keyframe)
    np.testing.assert_array_equal(back.segment, r.segment)
    np.testing.assert_allclose(back.t_s, r.t_s, atol=1e-9)
    hp = r.has_pose
    np.testing.assert_allclose(back.T_vo_cam[hp], r.T_vo_cam[hp], atol=1e-8)
    assert np.isnan(back.T_vo_cam[~hp]).all()
    np.testing.assert_array_equal(back.points_vo[2], r.points_vo[2])
    assert back.backend == "oracle" and back.meta["origin_frame"] == 2 and back.timings["total_s"] == 0.01


def test_load_detects_mixed_or_cut_files(seq, tmp_path):
    r = oracle_result(seq)
    paths = save_vo_result(r, tmp_path / "vo.tum")
    txt = paths["tum"].read_text().replace("\n", "\n# edited\n", 1)
    paths["tum"].write_text(txt)
    with pytest.raises(FileFormatError, match="checksum"):
        load_vo_result(paths["tum"])
    assert load_vo_result(paths["tum"], verify=False).counts()["TRACKED"] == 8
    paths["meta"].unlink()
    with pytest.raises(FileFormatError, match="cut off"):
        load_vo_result(paths["tum"])
    paths["frames"].unlink()
    bare = load_vo_result(paths["tum"])  # a bare TUM file: every pose TRACKED
    assert len(bare) == 8 and bare.tracked.all() and bare.backend == "file"
    paths2 = save_vo_result(r, tmp_path / "b" / "vo.tum")
    lines = paths2["frames"].read_text().splitlines()
    lines[3] = lines[3].replace("TRACKED", "FLYING")
    paths2["frames"].write_text("\n".join(lines) + "\n")
    with pytest.raises(FileFormatError, match=r"vo_frames.csv:4: unknown status 'FLYING'"):
        load_vo_result(paths2["tum"], verify=False)


def test_save_result_without_poses(seq, tmp_path):
    n = len(seq)
    r = VOResult(seq.t_s, np.full((n, 4, 4), np.nan), np.full(n, S.NOT_INITIALISED), np.zeros(n, bool), backend="z")
    save_vo_result(r, tmp_path / "vo.tum")
    back = load_vo_result(tmp_path / "vo.tum")
    assert (back.status == S.NOT_INITIALISED).all() and not back.has_pose.any()


@pytest.fixture
def oracle_backend(monkeypatch):
    calls = []

    def runner(sequence, scale=0.5, first=2, work_dir=None):
        calls.append({"scale": scale, "first": first, "work_dir": work_dir})
        return oracle_result(sequence, scale=scale, first=first)

    monkeypatch.setitem(itf._BACKENDS, "test_oracle", runner)
    return calls


def test_registry_and_run_vo(seq, tmp_path, oracle_backend):
    assert "test_oracle" in itf.backend_names() and "upstream" in itf.backend_names()
    with pytest.raises(InputError, match="unknown VO backend 'nope'"):
        run_vo(seq, backend="nope")
    with pytest.raises(ConfigError, match=r"unknown setting\(s\) \['speed'\]; accepted: first, scale, work_dir"):
        run_vo(seq, backend="test_oracle", settings={"speed": 2})
    out = tmp_path / "res" / "vo.tum"
    r = run_vo(seq.root, backend="test_oracle", settings={"scale": 0.25}, out=out)
    assert r.meta["run"]["backend"] == "test_oracle" and "run_vo_s" in r.timings
    assert oracle_backend[-1]["work_dir"] == tmp_path / "res" / "vo_work"
    assert sidecar_paths(out)["meta"].exists()
    # same backend + settings + frames: loaded, not run again
    r2 = run_vo(seq.root, backend="test_oracle", settings={"scale": 0.25}, out=out)
    assert len(oracle_backend) == 1 and r2.meta["resumed_from"] == str(out)
    np.testing.assert_allclose(r2.T_vo_cam[r.has_pose], r.T_vo_cam[r.has_pose], atol=1e-8)
    # other settings, or re-rendered frames: run again
    run_vo(seq.root, backend="test_oracle", settings={"scale": 0.3}, out=out)
    assert len(oracle_backend) == 2
    import os

    st = seq.frame_path(0).stat()
    os.utime(seq.frame_path(0), ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # touched, same bytes: resumed
    run_vo(seq.root, backend="test_oracle", settings={"scale": 0.3}, out=out)
    assert len(oracle_backend) == 2
    from PIL import Image

    img = np.array(Image.open(seq.frame_path(0)))
    img[0, 0] = 255 - img[0, 0]  # re-rendered: other bytes
    Image.fromarray(img).save(seq.frame_path(0))
    run_vo(seq.root, backend="test_oracle", settings={"scale": 0.3}, out=out)
    assert len(oracle_backend) == 3
    run_vo(seq.root, backend="test_oracle", settings={"scale": 0.3}, out=out, resume=False)
    assert len(oracle_backend) == 4


def test_run_vo_rejects_bad_backend_output(seq, monkeypatch):
    monkeypatch.setitem(itf._BACKENDS, "bad_len", lambda s: oracle_result(s).trajectory())
    with pytest.raises(VOError, match="returned Trajectory, not a VOResult"):
        run_vo(seq, backend="bad_len")

    def short(s):
        r = oracle_result(s)
        return VOResult(r.t_s[:-1], r.T_vo_cam[:-1], r.status[:-1], r.is_keyframe[:-1])

    monkeypatch.setitem(itf._BACKENDS, "short", short)
    with pytest.raises(VOError, match="11 frames for a sequence of 12"):
        run_vo(seq, backend="short")


def test_cli_vo(seq, tmp_path, oracle_backend, capsys):
    out = tmp_path / "vo.tum"
    assert cli_main(["vo", str(seq.root), "--backend", "test_oracle", "--out", str(out), "--set", "scale=0.125",
                     "--set", "first=3"]) == 0
    printed = capsys.readouterr().out
    assert "oracle: 12 frames, 7 tracked" in printed and f"wrote {out}" in printed
    assert oracle_backend[-1]["scale"] == 0.125 and oracle_backend[-1]["first"] == 3
    meta = json.loads(sidecar_paths(out)["meta"].read_text())
    assert meta["meta"]["run"]["settings"] == {"first": 3, "scale": 0.125}
    assert cli_main(["vo", "--list-backends"]) == 0
    assert "test_oracle" in capsys.readouterr().out.split()
    assert cli_main(["vo", str(seq.root), "--backend", "test_oracle", "--out", str(out), "--set", "oops"]) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err
    assert cli_main(["vo", str(seq.root), "--backend", "test_oracle", "--out", str(out), "--preset", "2"]) == 2
    assert "unknown setting(s) ['preset']" in capsys.readouterr().err


def test_vo_to_world_matches_manual_formula():
    rng = np.random.default_rng(11)
    T_vo = geo.make_pose(geo.rotation_from_rotvec(rng.normal(0, 0.3, (4, 3))), rng.normal(0, 1, (4, 3)))
    T_w0 = geo.make_pose(geo.rotation_from_rotvec(rng.normal(0, 0.3, 3)), rng.normal(0, 5, 3))
    W = itf.vo_to_world(T_vo, T_w0, scale=3.0)
    np.testing.assert_allclose(W[:, :3, 3], (T_w0[:3, :3] @ (3.0 * T_vo[:, :3, 3]).T).T + T_w0[:3, 3], atol=1e-12)
    np.testing.assert_allclose(W[:, :3, :3], T_w0[:3, :3] @ T_vo[:, :3, :3], atol=1e-12)


def test_bare_tum_written_by_user_loads(seq, tmp_path):
    write_tum(tmp_path / "mine.tum", seq.ground_truth)
    r = load_vo_result(tmp_path / "mine.tum")
    assert len(r) == len(seq) and r.tracked.all()


def test_file_backend_maps_a_users_tum_onto_the_frames(seq, tmp_path, capsys):
    sub = seq.ground_truth[[3, 4, 5, 9]]  # poses for some frames only, e.g. another system's keyframes
    write_tum(tmp_path / "theirs.tum", sub)
    r = load_vo_result(tmp_path / "theirs.tum", frame_t_s=seq.t_s)
    assert len(r) == len(seq) and list(np.flatnonzero(r.tracked)) == [3, 4, 5, 9]
    assert list(r.status[:3]) == [S.NOT_INITIALISED] * 3 and r.status[6] == S.LOST
    out = tmp_path / "vo.tum"
    assert cli_main(["vo", str(seq.root), "--backend", "file", "--set", f"path={tmp_path / 'theirs.tum'}",
                     "--out", str(out)]) == 0
    assert "file: 12 frames, 4 tracked" in capsys.readouterr().out
    back = load_vo_result(out, frame_t_s=seq.t_s)
    np.testing.assert_allclose(back.T_vo_cam[[3, 4, 5, 9]], sub.T_world_cam, atol=1e-8)
    with pytest.raises(FileFormatError, match="another sequence"):
        load_vo_result(out, frame_t_s=seq.t_s[:-1])


def test_cli_vo_prints_its_accuracy_against_the_folders_ground_truth(seq, tmp_path, capsys):
    """A VO track that is the ground truth under a known Sim(3) (scale 0.05, a rotation, a shift) except one
    frame 2 m off: ``bslam vo`` prints the figures of the benchmark's definition (``vo_accuracy``): every frame
    counted, the largest error that frame's (under 2 m: the Sim(3) fit takes part of it), the path length of the
    folder's ground truth."""
    from bslam.dso.accuracy import vo_accuracy
    from bslam.geometry import make_pose, rotation_from_rotvec
    from bslam.trajectory import Trajectory

    gt = seq.ground_truth
    S_vo = make_pose(rotation_from_rotvec([0.1, -0.2, 0.3]), [1.0, 2.0, -0.5])
    T = np.einsum("ij,njk->nik", S_vo, gt.T_world_cam)
    T[:, :3, 3] = (S_vo[:3, :3] @ (0.05 * gt.T_world_cam[:, :3, 3]).T).T + S_vo[:3, 3]
    T[6, :3, 3] += 0.05 * S_vo[:3, :3] @ np.array([2.0, 0.0, 0.0])
    write_tum(tmp_path / "theirs.tum", Trajectory(gt.t_s, T))
    assert cli_main(["vo", str(seq.root), "--backend", "file", "--set", f"path={tmp_path / 'theirs.tum'}",
                     "--out", str(tmp_path / "vo.tum")]) == 0
    line = [x for x in capsys.readouterr().out.splitlines() if x.startswith("accuracy against")]
    assert len(line) == 1
    m = vo_accuracy(load_vo_result(tmp_path / "vo.tum", frame_t_s=seq.t_s), gt.T_world_cam)
    length = float(np.sum(np.linalg.norm(np.diff(gt.T_world_cam[:, :3, 3], axis=0), axis=1)))
    assert m["posed"] == len(seq) and abs(m["length_m"] - length) < 1e-9
    assert 0.3 < m["max_err_m"] < 2.0 and m["ate_m"] < m["max_err_m"]
    assert f"ATE RMSE {m['ate_m']:.4f} m" in line[0] and f"of its {length:.1f} m path" in line[0]


def test_vo_accuracy_on_a_mask_counts_the_masks_frames(seq):
    """``vo_accuracy(..., mask)`` (the benchmark's ``builtin@upKF`` row: the built-in VO on upstream DSO's keyframes)
    gives the mask's frame count and tracked share, and its ATE over those frames alone."""
    from bslam.dso.accuracy import vo_accuracy
    from bslam.dso.interface import FrameStatus, VOResult

    gt = seq.ground_truth.T_world_cam
    n = len(gt)
    T = gt.copy()
    T[1:4, :3, 3] = np.nan  # frames 1-3 have no pose
    T[7, :3, 3] += 0.5  # a frame 0.5 m off, outside the mask
    st = np.where(np.isfinite(T[:, 0, 3]), int(FrameStatus.TRACKED), int(FrameStatus.LOST)).astype(np.int8)
    res = VOResult(seq.t_s, T, st, np.zeros(n, bool), {}, np.zeros(n, np.int64), {}, "test", {})
    mask = np.zeros(n, bool)
    mask[[0, 2, 4, 5, 6, 8]] = True
    m = vo_accuracy(res, gt, mask)
    assert m["frames"] == 6 and abs(m["tracked"] - 100.0 * 5 / 6) < 1e-9 and m["posed"] == 5
    assert m["ate_m"] < 1e-9  # frame 7's error is not in it
    whole = vo_accuracy(res, gt)
    assert whole["frames"] == n and whole["ate_m"] > 0.05
