"""KITTI odometry layout: its reader and its writer.

Layout (``SEQ`` read is ``sequences/<name>/``, or the dataset root holding exactly one sequence)::

    OUT/sequences/<name>/image_0/000000.png ...   left grey camera (rectified)
    OUT/sequences/<name>/image_1/ ...             right camera (written for a stereo sequence)
    OUT/sequences/<name>/times.txt                seconds, one per line ("%.9e")
    OUT/sequences/<name>/calib.txt                P0..P3 (3x4 projections, pixel (0,0) centre at 0), Tr
    OUT/poses/<name>.txt                          12 values per line: row-major top 3x4 of inv(T_0) T_k
    OUT/camchain.yaml, imu.yaml                   Kalibr calibration (:mod:`bslam.datasets.kalibr`)
    OUT/ground_truth.tum                          camera 0's poses (bslam's convention)

Frames: KITTI poses are camera 0 in the first camera's frame (CV axes: x right, y down, z forward). The writer
puts ``inv(T_0) T_k`` (the first pose the identity); the reader levels them into bslam's Z-up world, once, here:
``T_world_cam = KITTI_T_WORLD_CAM0 @ T_cam0_cam`` (the first camera at the origin looking along +X, its up along
+Z; level as far as KITTI's camera is mounted level). So an exported sequence reads back with the same relative
motion, in the world of :data:`KITTI_T_WORLD_CAM0`, not the original one (``ground_truth.tum`` keeps that).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.datasets.bslam_layout import DatasetSequence, as_sequence, camera1_sequence, write_tum_ground_truth
from bslam.datasets.common import DatasetFormat, parse_floats
from bslam.datasets.images import export_names, image_list, stored_size, write_image_folder
from bslam.datasets.kalibr import load_imu, write_kalibr_files
from bslam.datasets.lens import camera_from_cv
from bslam.errors import FileFormatError, InputError
from bslam.fsutil import atomic_write_text
from bslam.trajectory import Trajectory

__all__ = ["KITTI_T_WORLD_CAM0", "open_kitti", "kitti_pose_lines", "kitti_calib_txt", "write_kitti", "FORMAT"]

#: KITTI's first camera (CV axes: x right, y down, z forward; the car's forward camera) in bslam's Z-up world:
#: its forward axis becomes world +X, its left (-x) world +Y, its up (-y) world +Z, its centre the origin. KITTI
#: poses (camera 0 in the first camera's frame) are read as ``KITTI_T_WORLD_CAM0 @ T_cam0_cam``.
KITTI_T_WORLD_CAM0 = np.array([[0.0, 0.0, 1.0, 0.0],
                               [-1.0, 0.0, 0.0, 0.0],
                               [0.0, -1.0, 0.0, 0.0],
                               [0.0, 0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- reading

def _read_kitti_poses(path: Path) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    Ts = []
    for ln, raw in enumerate(path.read_text().splitlines(), start=1):
        if not raw.strip():
            continue
        v = parse_floats(raw, path, ln, "pose")
        if len(v) != 12:
            raise FileFormatError(f"expected 12 values (3x4 pose, row-major), got {len(v)}", path, ln)
        T = np.eye(4)
        T[:3, :4] = np.array(v).reshape(3, 4)
        R = T[:3, :3]
        if not geo.is_rotation(R, 1e-3):
            raise FileFormatError("rotation part is not a rotation matrix", path, ln)
        T[:3, :3] = Rotation.from_matrix(R).as_matrix()  # KITTI prints ~7 digits: re-orthonormalise
        Ts.append(T)
    if not Ts:
        raise FileFormatError("no poses listed", path)
    return np.array(Ts)


def _kitti_dir(path: Path) -> Path | None:
    """The ``sequences/<name>`` folder of a KITTI layout at ``path`` (that folder, or a root with one sequence)."""
    def ok(d: Path) -> bool:
        return (d / "image_0").is_dir() and (d / "times.txt").is_file() and (d / "calib.txt").is_file()

    if ok(path):
        return path
    seqs = path / "sequences"
    if seqs.is_dir():
        cands = sorted(d for d in seqs.iterdir() if d.is_dir() and ok(d))
        if len(cands) > 1:
            raise InputError(f"{path}: KITTI root with {len(cands)} sequences ({', '.join(d.name for d in cands)}); "
                             f"give one of them, e.g. {cands[0]}")
        if cands:
            return cands[0]
    return None


def open_kitti(root, keep_lens: bool = False) -> DatasetSequence:
    """Read a KITTI odometry sequence (module docstring); its frames are rectified already (``keep_lens`` changes
    nothing)."""
    root = Path(root)
    sdir = _kitti_dir(root)
    times_p = sdir / "times.txt"
    t = []
    for ln, raw in enumerate(times_p.read_text().splitlines(), start=1):
        if raw.strip():
            v = parse_floats(raw, times_p, ln, "time")
            if len(v) != 1:
                raise FileFormatError(f"expected one time [s] per line, got {len(v)} values", times_p, ln)
            t.append(v[0])
    t = np.array(t)
    if len(t) == 0 or np.any(np.diff(t) <= 0):
        raise FileFormatError("times must be listed and strictly increasing", times_p)
    files = image_list(sdir / "image_0")
    if len(files) != len(t):
        raise FileFormatError(f"{len(files)} images but {len(t)} times in times.txt", sdir / "image_0")
    calib = sdir / "calib.txt"
    P0 = None
    for ln, raw in enumerate(calib.read_text().splitlines(), start=1):
        if raw.startswith("P0:"):
            v = parse_floats(raw[3:], calib, ln, "P0")
            if len(v) != 12:
                raise FileFormatError(f"P0 needs 12 values (3x4 projection), got {len(v)}", calib, ln)
            P0 = np.array(v).reshape(3, 4)
    if P0 is None:
        raise FileFormatError("no 'P0:' line (the left grey camera's projection)", calib)
    W, H = stored_size(files[0])
    try:
        cam = camera_from_cv(W, H, P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2])
    except InputError as e:
        raise FileFormatError(str(e), calib) from None
    gt = None
    poses_p = sdir.parent.parent / "poses" / f"{sdir.name}.txt"
    if poses_p.is_file():
        T = _read_kitti_poses(poses_p)
        if len(T) != len(t):
            raise FileFormatError(f"{len(T)} poses but {len(t)} frames in {times_p}", poses_p)
        # level into bslam's Z-up world once, here: the first camera's up (-y) becomes +Z, forward (z) +X
        gt = Trajectory(t, KITTI_T_WORLD_CAM0 @ T, name="ground_truth",
                        meta={"source": str(poses_p), "world": "KITTI_T_WORLD_CAM0 @ first camera's frame"})
    meta = {"dataset": {"layout": "kitti", "P0": P0.tolist(), "ground_truth": str(poses_p) if gt else None}}
    return DatasetSequence(sdir, [f.stem for f in files], t, cam, None, gt, meta, layout="kitti", image_files=files)


# ----------------------------------------------------------------------------- writing

def kitti_pose_lines(T_world_cam) -> str:
    """KITTI odometry pose text: per pose the 12 values of the top 3x4 of ``inv(T_0) T_k``, row-major.

    The first pose becomes the identity (poses relative to the first camera, CV axes as KITTI's
    left camera: x right, y down, z forward).
    """
    T = geo.validate_poses(T_world_cam, "T_world_cam")
    rel = geo.invert(T[0]) @ T
    lines = []
    for M in rel:
        vals = M[:3, :4].ravel()
        vals = np.where(np.abs(vals) < 1e-15, 0.0, vals)  # no "-0.0" noise
        lines.append(" ".join(f"{x:.9e}" for x in vals))
    return "\n".join(lines) + "\n"


def kitti_calib_txt(camera: Camera, camera1: Camera | None = None, T_cam0_cam1=None) -> str:
    """KITTI ``calib.txt``: ``P0..P3`` and ``Tr`` = identity. Mono: all four the one camera (no baseline); stereo
    (``camera1`` with the rig's ``T_cam0_cam1``): ``P1 = P3 = K1 [R | t]`` of ``T_cam1_cam0``, ``P0 = P2 = [K0 | 0]``.

    KITTI's projection matrices describe rectified pinhole images: a camera with a lens model raises
    :class:`InputError`."""
    if not camera.is_pinhole:
        raise InputError(f"KITTI calib.txt describes rectified pinhole images; this camera has a {camera.model} lens")
    K = camera.K()
    P0 = np.hstack([K, np.zeros((3, 1))]).ravel()
    P1 = P0
    if camera1 is not None:
        if T_cam0_cam1 is None:
            raise InputError("kitti_calib_txt: camera1 needs T_cam0_cam1")
        P1 = (camera1.K() @ geo.invert(np.asarray(T_cam0_cam1, dtype=np.float64))[:3, :4]).ravel()

    def line(P):
        return " ".join(f"{x:.12e}" for x in np.where(np.abs(P) < 1e-15, 0.0, P))

    tr = " ".join(f"{x:.12e}" for x in np.eye(4)[:3].ravel())
    return "".join(f"P{i}: {line(P0 if i % 2 == 0 else P1)}\n" for i in range(4)) + f"Tr: {tr}\n"


def write_kitti(seq, out_dir, name: str = "00", imu=None) -> dict[str, Path]:
    """KITTI odometry layout: ``sequences/<name>/{image_0/, times.txt, calib.txt}`` and ``poses/<name>.txt``;
    a stereo sequence adds ``image_1/`` and ``P1 = K1 [R | t]`` of ``T_cam1_cam0`` (KITTI: ``t_x = -baseline``);
    Kalibr ``camchain.yaml`` (and ``imu.yaml`` with an IMU, :mod:`bslam.datasets.kalibr`) at ``OUT/``."""
    seq = as_sequence(seq)
    if not name or "/" in name or name.startswith("."):
        raise InputError(f"KITTI sequence name must be a plain folder name, got {name!r}")
    out = Path(out_dir)
    sdir = out / "sequences" / name
    names = export_names(len(seq))
    write_image_folder(seq, sdir / "image_0", names)
    T01 = seq.T_cam0_cam1
    cam1 = None
    if T01 is not None:
        s1 = camera1_sequence(seq)
        write_image_folder(s1, sdir / "image_1", names)
        cam1 = s1.camera
    paths = {
        "images": sdir / "image_0",
        "times": atomic_write_text(sdir / "times.txt", "".join(f"{t:.9e}\n" for t in seq.t_s)),
        "calib": atomic_write_text(sdir / "calib.txt", kitti_calib_txt(seq.camera, cam1, T01)),
    }
    if cam1 is not None:
        paths["images1"] = sdir / "image_1"
    paths.update(write_kalibr_files(seq, out, imu))
    if seq.ground_truth is not None:
        paths["poses"] = atomic_write_text(out / "poses" / f"{name}.txt", kitti_pose_lines(seq.ground_truth.T_world_cam))
        paths["ground_truth"] = write_tum_ground_truth(seq, out / "ground_truth.tum")
    return paths


FORMAT = DatasetFormat("kitti", "KITTI odometry",
                       wants="image_0/ + times.txt + calib.txt (or sequences/<name>/ holding them)",
                       match=lambda p: _kitti_dir(p) is not None, open=open_kitti, write=write_kitti,
                       options=frozenset({"name", "imu"}),
                       sidecars=lambda seq, options: {"imu": load_imu(seq, options.get("imu"))})
