"""EuRoC MAV layout: its reader and its writer (cameras, IMU, ground truth).

Layout (``SEQ`` read, ``OUT`` written; ``SEQ`` may also be ``mav0/`` itself)::

    mav0/cam0/data/<t_ns>.png     frames; written with the stamp as the name (as EuRoC loaders build it)
    mav0/cam0/data.csv            "#timestamp [ns],filename"
    mav0/cam0/sensor.yaml         T_BS (sensor -> body), resolution, pinhole intrinsics [fu, fv, cu, cv] (pixel
                                  (0,0) centre at 0), distortion_model radial-tangential | equidistant
    mav0/cam1/...                 written for a stereo sequence (rig.json)
    mav0/imu0/data.csv            written with an IMU: "#timestamp [ns],w_RS_S_x [rad s^-1],...,a_RS_S_z [m s^-2]"
                                  (the IMU clock's stamps)
    mav0/imu0/sensor.yaml         written with an IMU: T_BS = identity, the rate and the four noise figures
    mav0/state_groundtruth_estimate0/data.csv
                                  EuRoC's 17 columns: stamp, p_RS_R, q_RS (w first), v_RS_R, gyro and accel biases
    OUT/camchain.yaml, imu.yaml   Kalibr calibration (:mod:`bslam.datasets.kalibr`)
    OUT/ground_truth.tum          camera 0's poses (bslam's convention)

Body frame: EuRoC's is the IMU. Written with an IMU, the cameras' ``T_BS`` are ``T_imu_cam`` and the ground truth
is the IMU's pose, velocity and true biases at the frame times; without one the body is cam0 (``T_BS`` the
identity). Stamps: ``t0_ns + round(t_s * 1e9)`` (:func:`euroc_stamps_ns`), ``t0_ns`` =
:data:`bslam.datasets.common.DEFAULT_T0_NS` unless given; read back as ``t_ns / 1e9`` s (correctly rounded:
stamps of ``t_s * 1e9`` give ``t_s`` back).

Reading (:func:`open_euroc`): ``sensor.yaml`` is read by a small parser of the keys bslam needs (no YAML
library); ``radial-tangential`` or ``equidistant`` frames are undistorted onto the pinhole camera ``crop`` at
their size (:mod:`bslam.datasets.lens`). The ground truth is the body's pose in its ground-truth frame
(``p_RS_R``, ``q_RS`` w-first), kept as given (bslam takes its z as up and does not check it):
``T_world_cam = T_world_body @ T_BS`` with ``T_BS`` of ``cam0/sensor.yaml``, sampled at the frame times
(:func:`bslam.datasets.common.gt_at_frames`).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.datasets.bslam_layout import DatasetSequence, as_sequence, camera1_sequence, write_tum_ground_truth
from bslam.datasets.common import DEFAULT_T0_NS, DatasetFormat, gt_at_frames
from bslam.datasets.images import write_image_folder
from bslam.datasets.kalibr import (
    NOISE_FIGURES,
    imu_mounting,
    imu_noise_figure,
    lens_yaml_fields,
    load_imu,
    write_kalibr_files,
    yaml_float,
    yaml_list,
)
from bslam.datasets.lens import camera_from_cv, lens_is_pinhole, rectified_camera
from bslam.errors import FileFormatError, InputError
from bslam.fsutil import atomic_write_text
from bslam.trajectory import Trajectory

__all__ = [
    "EUROC_GT_HEADER",
    "EUROC_CAM_HEADER",
    "EUROC_IMU_HEADER",
    "parse_euroc_sensor_yaml",
    "open_euroc",
    "euroc_stamps_ns",
    "euroc_distortion",
    "euroc_sensor_yaml",
    "euroc_groundtruth_csv",
    "euroc_imu_csv",
    "euroc_imu_sensor_yaml",
    "write_euroc",
    "FORMAT",
]

EUROC_GT_HEADER = (
    "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
    "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
    "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"
)
EUROC_CAM_HEADER = "#timestamp [ns],filename"
EUROC_IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")


# ----------------------------------------------------------------------------- reading

def _yaml_value(text: str):
    text = text.strip()
    if text.startswith("["):
        inner = text.strip("[]").replace("\n", " ")
        return [float(x) for x in inner.split(",") if x.strip()]
    try:
        return float(text)
    except ValueError:
        return text.strip("'\"")


def parse_euroc_sensor_yaml(path) -> dict:
    """The keys of an EuRoC camera ``sensor.yaml`` that bslam needs (a small reader, no YAML library).

    Returns ``{'resolution': [W, H], 'intrinsics': [fu, fv, cu, cv], 'camera_model',
    'distortion_model', 'distortion_coefficients', 'T_BS' (4,4)}``.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise FileFormatError(f"cannot read: {e.strerror}", path) from e
    text = re.sub(r"#[^\n]*", "", text)
    out: dict = {}
    parent = None
    # a key, then a value that may continue over lines until its closing bracket
    for m in re.finditer(r"^(?P<ind>[ \t]*)(?P<key>[A-Za-z_]\w*):[ \t]*(?P<val>\[[^\]]*\]|[^\n]*)", text, re.M):
        key, val, nested = m["key"], m["val"], bool(m["ind"])
        if not nested:
            parent = key
        try:
            v = _yaml_value(val) if val.strip() else None
        except ValueError:
            raise FileFormatError(f"key {key!r}: cannot read the list {val.strip()!r}", path) from None
        if nested and parent == "T_BS" and key == "data":
            out["T_BS_data"] = v
        elif not nested:
            out[key] = v
    for k in ("resolution", "intrinsics"):
        if not isinstance(out.get(k), list):
            raise FileFormatError(f"key {k!r} missing or not a list", path)
    if len(out["resolution"]) != 2 or len(out["intrinsics"]) != 4:
        raise FileFormatError("expected resolution: [W, H] and intrinsics: [fu, fv, cu, cv]", path)
    T = np.eye(4)
    if out.get("T_BS_data") is not None:
        d = out["T_BS_data"]
        if not isinstance(d, list) or len(d) != 16:
            raise FileFormatError("T_BS: data must hold 16 values (4x4, row-major)", path)
        T = np.array(d, dtype=np.float64).reshape(4, 4)
        try:
            T = geo.validate_poses(T, "T_BS", tol=1e-4)[0]
        except InputError as e:
            raise FileFormatError(str(e), path) from None
    out["T_BS"] = T
    return out


def _euroc_lens(path: Path) -> Camera:
    y = parse_euroc_sensor_yaml(path)
    model = str(y.get("camera_model", "pinhole"))
    if model != "pinhole":
        raise FileFormatError(f"camera_model {model!r} is not supported (pinhole)", path)
    W, H = (int(v) for v in y["resolution"])
    dm = str(y.get("distortion_model", "radial-tangential") or "radial-tangential")
    coeffs = y.get("distortion_coefficients") or []
    names = {"radial-tangential": "radtan", "radtan": "radtan", "equidistant": "equidistant", "none": "pinhole"}
    if dm not in names:
        raise FileFormatError(f"distortion_model {dm!r} is not supported ({', '.join(names)})", path)
    m = names[dm]
    try:
        c = camera_from_cv(W, H, *y["intrinsics"])
        return c if m == "pinhole" else Camera(W, H, c.fx, c.fy, c.cx, c.cy, m, tuple(coeffs))
    except InputError as e:
        raise FileFormatError(str(e), path) from None


def _euroc_gt(mav0: Path, t_s, T_BS: np.ndarray) -> tuple[Trajectory | None, Path | None]:
    p = mav0 / "state_groundtruth_estimate0" / "data.csv"
    if not p.is_file():
        return None, None
    rows, ts = [], []
    for ln, raw in enumerate(p.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split(",")
        if len(parts) < 8:
            raise FileFormatError(f"expected 'timestamp_ns, px, py, pz, qw, qx, qy, qz, ...', got {len(parts)} "
                                  "fields", p, ln)
        try:
            ts.append(int(parts[0]))
            rows.append([float(x) for x in parts[1:8]])
        except ValueError:
            raise FileFormatError(f"not a number in {line[:60]!r}", p, ln) from None
    if not rows:
        raise FileFormatError("no poses listed", p)
    a = np.array(rows)
    ns = np.array(ts, dtype=np.int64)
    if np.any(np.diff(ns) <= 0):
        raise FileFormatError("timestamps must be strictly increasing", p)
    try:
        T_wb = geo.poses_from_translation_quat_xyzw(a[:, :3], a[:, [4, 5, 6, 3]])  # EuRoC is w-first
    except InputError as e:
        raise FileFormatError(str(e), p) from None
    traj = Trajectory(ns / 1e9, T_wb @ T_BS, name="ground_truth")
    return gt_at_frames(traj, t_s, p), p


def _euroc_root(path: Path) -> Path | None:
    """The ``mav0`` folder of an EuRoC layout at ``path`` (the dataset folder or mav0 itself)."""
    for m in (path / "mav0", path):
        if (m / "cam0" / "data.csv").is_file():
            return m
    return None


def open_euroc(root, keep_lens: bool = False) -> DatasetSequence:
    """Read an EuRoC MAV folder (module docstring); ``keep_lens``: frames as stored, the lens on ``camera``."""
    root = Path(root)
    mav0 = _euroc_root(root)
    cam0 = mav0 / "cam0"
    csv = cam0 / "data.csv"
    ns, names = [], []
    for ln, raw in enumerate(csv.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) != 2:
            raise FileFormatError(f"expected 'timestamp_ns,filename', got {line!r}", csv, ln)
        try:
            ns.append(int(parts[0]))
        except ValueError:
            raise FileFormatError(f"timestamp must be an integer [ns], got {parts[0]!r}", csv, ln) from None
        names.append(parts[1])
    if not ns:
        raise FileFormatError("no frames listed", csv)
    if any(b <= a for a, b in zip(ns, ns[1:])):
        raise FileFormatError("timestamps must be strictly increasing", csv)
    files = [cam0 / "data" / n for n in names]
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise FileFormatError(f"{len(missing)} of {len(files)} images listed in data.csv are missing "
                              f"(first: {missing[0].name})", cam0 / "data")
    lens = _euroc_lens(cam0 / "sensor.yaml")
    T_BS = parse_euroc_sensor_yaml(cam0 / "sensor.yaml")["T_BS"]
    t = np.array(ns, dtype=np.int64) / 1e9  # correctly rounded: stamps of t_s * 1e9 give t_s back
    gt, gt_path = _euroc_gt(mav0, t, T_BS)
    ids = [Path(n).stem for n in names]
    meta = {"dataset": {"layout": "euroc", "lens": lens.to_dict(), "T_BS": T_BS.tolist(),
                        "ground_truth": str(gt_path) if gt_path else None}}
    if lens_is_pinhole(lens):
        cam, lens = lens.pinhole(), None
    else:
        cam = rectified_camera(lens, "crop", lens.width, lens.height, cam0 / "sensor.yaml")
    seq = DatasetSequence(mav0.parent, ids, t, cam, None, gt, meta, layout="euroc", image_files=files, lens=lens)
    return seq.keeping_lens() if keep_lens else seq


# ----------------------------------------------------------------------------- writing

def euroc_stamps_ns(t_s, t0_ns: int = 0) -> list[int]:
    """Integer nanosecond stamps ``t0_ns + round(t_s * 1e9)``; must stay strictly increasing."""
    t = np.asarray(t_s, dtype=np.float64)
    ns = [int(t0_ns) + int(round(float(x) * 1e9)) for x in t]
    if any(b <= a for a, b in zip(ns, ns[1:])):
        raise InputError("timestamps closer than 1 ns cannot be written as EuRoC nanosecond stamps")
    if ns and ns[0] < 0:
        raise InputError(f"negative EuRoC stamp {ns[0]} ns: pass t0_ns >= {-ns[0]}")
    return ns


def euroc_distortion(camera: Camera) -> tuple[str, list]:
    """EuRoC ``(distortion_model, distortion_coefficients)`` of the camera's lens: Kalibr's
    (:func:`bslam.datasets.kalibr.lens_yaml_fields`) with radial-tangential spelled ``radial-tangential``."""
    model, coeffs = lens_yaml_fields(camera)
    return ("radial-tangential" if model == "radtan" else model), coeffs


def euroc_sensor_yaml(camera: Camera, rate_hz: float, T_BS=None) -> str:
    """EuRoC ``cam0/sensor.yaml``: ``T_BS`` (sensor -> body: the IMU, or cam0 without one; default the identity),
    pinhole intrinsics ``[fu, fv, cu, cv]`` with pixel (0,0) centre at 0 and the lens' distortion
    (:func:`euroc_distortion`). Numbers are YAML floats."""
    K = camera.K()
    T = (np.eye(4) if T_BS is None else np.asarray(T_BS, dtype=np.float64)).ravel()
    dist_model, dist = euroc_distortion(camera)
    lens = "ideal pinhole, no distortion" if camera.is_pinhole else f"{camera.model} lens, rendered per ray"
    return (
        "# General sensor definitions.\n"
        "sensor_type: camera\n"
        f"comment: bslam rendered camera ({lens})\n"
        "\n"
        "# Sensor extrinsics wrt. the body-frame (the IMU; without an IMU, cam0).\n"
        "T_BS:\n"
        "  cols: 4\n"
        "  rows: 4\n"
        f"  data: [{', '.join(yaml_float(v) for v in T)}]\n"
        "\n"
        "# Camera specific definitions.\n"
        f"rate_hz: {yaml_float(rate_hz)}\n"
        f"resolution: [{camera.width}, {camera.height}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: [{', '.join(yaml_float(v) for v in [camera.fx, camera.fy, K[0, 2], K[1, 2]])}] #fu, fv, cu, cv\n"
        f"distortion_model: {dist_model}\n"
        f"distortion_coefficients: [{', '.join(yaml_float(v) for v in dist)}]\n"
    )


def euroc_groundtruth_csv(traj: Trajectory, stamps_ns: list[int], imu=None) -> str:
    """EuRoC ground-truth CSV: ``ns, p xyz [m], q wxyz, v xyz [m/s], gyro bias [rad/s], accel bias [m/s^2]``.

    ``traj`` is the body's trajectory (the IMU's with an IMU). The biases are the simulated IMU's true ones at
    the pose times (on the IMU's clock, ``t + imu.time_offset_s``; linear interpolation of its samples) when
    ``imu`` (:class:`~bslam.imu.ImuData` with biases) is given, else 0.
    """
    if len(stamps_ns) != len(traj):
        raise InputError(f"{len(stamps_ns)} stamps for {len(traj)} poses")
    p = traj.positions
    q = traj.quat_xyzw()
    v = traj.velocities()
    bias = np.zeros((len(traj), 6))
    if imu is not None and imu.gyro_bias_radps is not None and imu.accel_bias_mps2 is not None:
        b = np.hstack([imu.gyro_bias_radps, imu.accel_bias_mps2])
        t_imu = traj.t_s + imu.time_offset_s
        bias = np.column_stack([np.interp(t_imu, imu.t_s, b[:, j]) for j in range(6)])
    lines = [EUROC_GT_HEADER]
    for i, ns in enumerate(stamps_ns):
        vals = [*p[i], q[i, 3], q[i, 0], q[i, 1], q[i, 2], *v[i]]
        tail = ",0,0,0,0,0,0" if not bias[i].any() else "," + ",".join(f"{x:.12g}" for x in bias[i])
        lines.append(f"{ns}," + ",".join(f"{x:.9f}" for x in vals) + tail)
    return "\n".join(lines) + "\n"


def euroc_imu_csv(imu, stamps_ns) -> str:
    """EuRoC ``imu0/data.csv`` rows (stamps [ns], gyro [rad/s], accel [m/s^2])."""
    if len(stamps_ns) != len(imu):
        raise InputError(f"{len(stamps_ns)} stamps for {len(imu)} IMU samples")
    rows = [EUROC_IMU_HEADER]
    for k, ns in enumerate(stamps_ns):
        rows.append(f"{int(ns)}," + ",".join(yaml_float(v) for v in (*imu.gyro_radps[k], *imu.accel_mps2[k])))
    return "\n".join(rows) + "\n"


def euroc_imu_sensor_yaml(imu) -> str:
    """EuRoC ``imu0/sensor.yaml``: T_BS = identity (EuRoC's body frame is the IMU), rate and noise figures."""
    I4 = np.eye(4).ravel()
    lines = ["# General sensor definitions.", "sensor_type: imu",
             "comment: bslam simulated IMU (the body frame; the cameras' sensor.yaml T_BS place them on it)", "",
             "# Sensor extrinsics wrt. the body-frame.", "T_BS:", "  cols: 4", "  rows: 4",
             f"  data: {yaml_list(I4)}", "", f"rate_hz: {yaml_float(imu.rate_hz)}", "",
             "# inertial sensor noise model parameters (static)"]
    lines += [f"{k}: {yaml_float(imu_noise_figure(imu, ours))}" for k, ours in NOISE_FIGURES]
    return "\n".join(lines) + "\n"


def _rate_hz(t_s) -> float:
    t = np.asarray(t_s)
    return float(1.0 / np.median(np.diff(t))) if len(t) > 1 else 0.0


def write_euroc(seq, out_dir, t0_ns: int = DEFAULT_T0_NS, imu=None) -> dict[str, Path]:
    """EuRoC MAV layout (``mav0/cam0``, ``mav0/cam1`` for a stereo sequence, ``mav0/imu0`` with an IMU,
    ``mav0/state_groundtruth_estimate0``); stamps ``t0_ns + t_s*1e9`` (frames on their clock, IMU samples on
    the IMU's); image names are the stamps; Kalibr ``camchain.yaml`` (and ``imu.yaml``) at ``OUT/``
    (:mod:`bslam.datasets.kalibr`).

    ``imu``: :class:`~bslam.imu.ImuData` or an IMU CSV; ``None``: the run folder's ``imu/imu.csv`` when present;
    ``False``: none. With an IMU the body frame is the IMU (EuRoC's convention): the cameras' ``T_BS`` are
    ``T_imu_cam`` and the ground truth is the IMU's pose and velocity; without one the body is cam0.
    """
    seq = as_sequence(seq)
    out = Path(out_dir)
    ns = euroc_stamps_ns(seq.t_s, t0_ns)
    names = [str(x) for x in ns]  # <stamp>.png, as EuRoC loaders build it from data.csv's first column
    rows = [EUROC_CAM_HEADER] + [f"{x},{n}.png" for x, n in zip(ns, names)]
    T01 = seq.T_cam0_cam1
    imu = load_imu(seq, imu)
    T_c0_imu = imu_mounting(imu)
    T_body_cam0 = np.eye(4) if T_c0_imu is None else geo.invert(T_c0_imu)
    paths = {}
    cams = [(seq, np.eye(4))] + ([(camera1_sequence(seq), np.asarray(T01, dtype=np.float64))] if T01 is not None else [])
    for i, (s, T_c0_ci) in enumerate(cams):
        cam = out / "mav0" / f"cam{i}"
        sfx = "" if i == 0 else str(i)
        write_image_folder(s, cam / "data", names)
        paths["images" + sfx] = cam / "data"
        paths["cam_csv" + sfx] = atomic_write_text(cam / "data.csv", "\n".join(rows) + "\n")
        paths["sensor_yaml" + sfx] = atomic_write_text(cam / "sensor.yaml",
                                                       euroc_sensor_yaml(s.camera, _rate_hz(s.t_s), T_body_cam0 @ T_c0_ci))
    paths.update(write_kalibr_files(seq, out, imu if imu is not None else False))
    if imu is not None:
        d = out / "mav0" / "imu0"
        paths["imu_csv"] = atomic_write_text(d / "data.csv", euroc_imu_csv(imu, euroc_stamps_ns(imu.t_s, t0_ns)))
        paths["imu_sensor_yaml"] = atomic_write_text(d / "sensor.yaml", euroc_imu_sensor_yaml(imu))
    if seq.ground_truth is not None:
        gt = seq.ground_truth
        body = gt if T_c0_imu is None else Trajectory(gt.t_s, gt.T_world_cam @ T_c0_imu, name=f"{gt.name}_imu")
        paths["gt_csv"] = atomic_write_text(out / "mav0" / "state_groundtruth_estimate0" / "data.csv",
                                            euroc_groundtruth_csv(body, ns, imu))
        paths["ground_truth"] = write_tum_ground_truth(seq, out / "ground_truth.tum")
    return paths


FORMAT = DatasetFormat("euroc", "EuRoC MAV", wants="mav0/cam0/data.csv (+ data/, sensor.yaml)",
                       match=lambda p: _euroc_root(p) is not None, open=open_euroc, write=write_euroc,
                       options=frozenset({"t0_ns", "imu"}), sidecars=lambda seq, options: {"imu": load_imu(seq, options.get("imu"))},
                       stamp_limit=(2**63 - 1, "EuRoC's int64 nanoseconds"))
