"""ROS 2 exports of a sequence: a rosbag2 folder (``rosbags``) or one MCAP file (``mcap``), CDR messages.

bslam writes these formats and does not read them back as a sequence (no ``open``: they are not layouts
:func:`bslam.datasets.open_sequence` detects).

Topics (frame ids in brackets; stamps = ``t0_ns + t_s * 1e9``, header stamp = bag time; ``t0_ns`` defaults to
:data:`bslam.datasets.common.DEFAULT_T0_NS`, a realistic epoch: tf2 reads a zero stamp as "latest")::

    /cam0/image_raw      sensor_msgs/msg/Image        [cam0]   mono8 (or rgb8) frames, one per frame time
    /cam0/camera_info    sensor_msgs/msg/CameraInfo   [cam0]   K, D, R = I, P = [K | 0] per frame
    /cam0/depth          sensor_msgs/msg/Image        [cam0]   when the sequence has depth and ``depth`` is "z" or
                                                               "both": 32FC1 z-depth [m] (REP 118: along the optical
                                                               axis; +Inf where the ray hits nothing)
    /cam0/range          sensor_msgs/msg/Image        [cam0]   ``depth`` "range" or "both": 32FC1 range [m], the
                                                               distance from the camera centre along the pixel's ray
                                                               (the convention of the run folder's depth/*.npy)
    /cam1/image_raw, /cam1/camera_info (, /cam1/depth) [cam1]  stereo sequences (rig.json): P = [K | K t] with
                                                               t = translation of T_cam1_cam0 when the rig is
                                                               not rotated (ROS stereo convention, Tx = -fx B)
    /imu0                sensor_msgs/msg/Imu          [imu0]   stamps on the IMU's clock; angular velocity, linear acceleration (specific
                                                               force); covariances diag(sigma^2 rate) of the
                                                               white noise; orientation_covariance[0] = -1
    /gnss/fix            sensor_msgs/msg/NavSatFix    [gnss]   WGS84 lat/lon/ellipsoidal height, the fix's ENU
                                                               covariance (row-major, COVARIANCE_TYPE_KNOWN)
    /ground_truth/pose   geometry_msgs/msg/PoseStamped [world] T_world_cam0 per frame
    /tf                  tf2_msgs/msg/TFMessage                world -> cam0 per frame (ground truth)
    /tf_static           tf2_msgs/msg/TFMessage                cam0 -> cam1 (rig), cam0 -> imu0 (the IMU's
                                                               mounting T_cam_imu), cam0 -> gnss (identity: the
                                                               simulated fixes measure the camera's position)

The IMU's time offset (Kalibr's ``timeshift_cam_imu``) has no place in a ROS message: it is in the Kalibr
``camchain.yaml`` written next to the bag (:mod:`bslam.datasets.kalibr`; ``OUT/rosbag2/`` or ``OUT/sequence.mcap``
with the yaml at ``OUT/``).

Distortion models in CameraInfo: ``plumb_bob`` (k1 k2 p1 p2 k3) for pinhole and radtan, ``equidistant``
(k1..k4) for the fisheye. World = bslam's (ENU at the GNSS origin, Z up); camera frames CV axes (ROS
optical frames: x right, y down, z forward).

IMU and GNSS come from the given files/objects or, by default, from the run folder around the sequence
(``SEQ/../imu/imu.csv``, ``SEQ/../gnss/fixes.csv``) when present.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from functools import partial
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.datasets.bslam_layout import Sequence, as_sequence
from bslam.datasets.common import DEFAULT_T0_NS, DatasetFormat
from bslam.datasets.kalibr import imu_mounting, write_kalibr_files
from bslam.errors import InputError
from bslam.fsutil import atomic_output

__all__ = ["ROS_FORMATS", "TOPICS", "ros_messages", "write_rosbag2", "write_mcap", "run_sidecars", "load_sidecars",
           "typestore", "export_rosbag2", "export_mcap", "ROSBAG2", "MCAP"]

ROS_FORMATS = ("rosbag2", "mcap")
TOPICS = {
    "image": "/{cam}/image_raw", "camera_info": "/{cam}/camera_info", "depth": "/{cam}/depth",
    "range": "/{cam}/range", "imu": "/imu0",
    "gnss": "/gnss/fix",
    "pose": "/ground_truth/pose", "tf": "/tf", "tf_static": "/tf_static",
}
DEPTH_MODES = ("z", "range", "both", "none")
_DEPTH_TOPICS = {"z": (("depth", True),), "range": (("range", False),), "both": (("depth", True), ("range", False)),
                 "none": ()}
_TYPES = {"image": "sensor_msgs/msg/Image", "camera_info": "sensor_msgs/msg/CameraInfo", "imu": "sensor_msgs/msg/Imu",
          "gnss": "sensor_msgs/msg/NavSatFix", "pose": "geometry_msgs/msg/PoseStamped",
          "tf": "tf2_msgs/msg/TFMessage", "tf_static": "tf2_msgs/msg/TFMessage"}


def typestore():
    """The ROS 2 (Humble) message type store of ``rosbags`` used for every message."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def run_sidecars(seq: Sequence) -> dict[str, Path]:
    """IMU and GNSS files of the run folder around a sequence (``run/sequence``): ``{"imu", "gnss"}`` present."""
    run = Path(seq.root).parent
    out = {}
    for k, rel in (("imu", Path("imu") / "imu.csv"), ("gnss", Path("gnss") / "fixes.csv")):
        if (run / rel).is_file():
            out[k] = run / rel
    return out


def load_sidecars(imu, gnss, seq: Sequence):
    """``(imu, gnss)`` an export writes: given objects, CSV paths read, ``None``: the run folder's
    (:func:`run_sidecars`); ``False``, missing or empty: ``None``."""
    from bslam.gnss.io import read_gnss_csv
    from bslam.imu.io import read_imu_csv

    side = run_sidecars(seq)
    imu = side.get("imu") if imu is None else imu
    gnss = side.get("gnss") if gnss is None else gnss
    if isinstance(imu, (str, os.PathLike)):
        imu = read_imu_csv(imu)
    if isinstance(gnss, (str, os.PathLike)):
        gnss = read_gnss_csv(gnss)
    imu = None if imu is None or imu is False or len(imu) == 0 else imu
    gnss = None if gnss is None or gnss is False or len(gnss) == 0 else gnss
    return imu, gnss


def _stamp(ts, t_ns: int):
    Time = ts.types["builtin_interfaces/msg/Time"]
    return Time(sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))


def _header(ts, t_ns: int, frame: str):
    return ts.types["std_msgs/msg/Header"](stamp=_stamp(ts, t_ns), frame_id=frame)


def _ns(t_s, t0_ns: int) -> np.ndarray:
    ns = int(t0_ns) + np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)
    if len(ns) and ns.min() < 0:
        raise InputError(f"negative ROS stamp {int(ns.min())} ns: pass t0_ns >= {-int(ns.min())}")
    return ns


def _camera_info(ts, camera, t_ns: int, frame: str, P_t=(0.0, 0.0, 0.0)):
    K = camera.K()
    if camera.model == "equidistant":
        model, D = "equidistant", np.asarray(camera.distortion, dtype=np.float64)
    else:
        d = np.zeros(5)
        d[: len(camera.distortion)] = camera.distortion
        model, D = "plumb_bob", d
    P = np.hstack([K, (K @ np.asarray(P_t, dtype=np.float64))[:, None]])
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return ts.types["sensor_msgs/msg/CameraInfo"](
        header=_header(ts, t_ns, frame), height=camera.height, width=camera.width, distortion_model=model,
        d=D, k=K.ravel().astype(np.float64), r=np.eye(3).ravel(), p=P.ravel(), binning_x=0, binning_y=0, roi=roi)


def _image(ts, img: np.ndarray, t_ns: int, frame: str):
    img = np.ascontiguousarray(img)
    if img.dtype != np.uint8:
        img = np.round(img.astype(np.float64) / 257.0).astype(np.uint8)
    enc, ch = ("mono8", 1) if img.ndim == 2 else ("rgb8", 3)
    return ts.types["sensor_msgs/msg/Image"](header=_header(ts, t_ns, frame), height=img.shape[0], width=img.shape[1],
                                             encoding=enc, is_bigendian=0, step=img.shape[1] * ch,
                                             data=img.reshape(-1))


def _frame_image(ts, s: Sequence, k: int, t_ns: int, frame: str):
    return _image(ts, s.load_frame(k, gray=False), t_ns, frame)


def _depth_image(ts, s: Sequence, k: int, t_ns: int, frame: str, z: bool = True):
    z = s.load_depth(k, z=z).astype(np.float32)
    z = np.where(z > 0, z, np.float32(np.inf)).astype("<f4")  # REP 118: +Inf = no return
    return ts.types["sensor_msgs/msg/Image"](header=_header(ts, t_ns, frame), height=z.shape[0], width=z.shape[1],
                                             encoding="32FC1", is_bigendian=0, step=z.shape[1] * 4,
                                             data=np.ascontiguousarray(z).view(np.uint8).reshape(-1))


def _transform(ts, T, t_ns: int, parent: str, child: str):
    tr = ts.types
    t, q = geo.translation_quat_xyzw_from_poses(np.asarray(T, dtype=np.float64))
    t, q = t.reshape(3), q.reshape(4)
    return tr["geometry_msgs/msg/TransformStamped"](
        header=_header(ts, t_ns, parent), child_frame_id=child,
        transform=tr["geometry_msgs/msg/Transform"](
            translation=tr["geometry_msgs/msg/Vector3"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
            rotation=tr["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))))


def _vec3(ts, v):
    return ts.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def ros_messages(seq, imu=None, gnss=None, t0_ns: int | None = None, depth: str = "z"):
    """All messages of the export, sorted by time: an iterator of ``(topic, msgtype, t_ns, message)``
    (frames are read one at a time, as they are consumed).

    Parameters
    ----------
    seq : an open :class:`~bslam.datasets.bslam_layout.Sequence` (any layout, ``keep_lens=True``) or a bslam
        sequence folder
    imu : :class:`~bslam.imu.ImuData` or an IMU CSV; gnss : :class:`~bslam.gnss.GnssFixes` or a GNSS CSV.
        ``None``: the run folder's files when present (:func:`run_sidecars`); ``False``: left out
    t0_ns : nanoseconds added to every stamp (default :data:`bslam.datasets.common.DEFAULT_T0_NS`)
    depth : "z" (``/camN/depth``, REP 118), "range" (``/camN/range``), "both" or "none"
    """
    if depth not in DEPTH_MODES:
        raise InputError(f"depth must be one of {', '.join(DEPTH_MODES)}, got {depth!r}")
    if t0_ns is None:
        t0_ns = DEFAULT_T0_NS
    seq = as_sequence(seq)  # (a folder: bslam's layout; frames as stored, the lens in CameraInfo)
    ts = typestore()
    imu, fixes = load_sidecars(imu, gnss, seq)
    out = []
    ns = _ns(seq.t_s, t0_ns)
    T01 = seq.T_cam0_cam1
    cams = [("cam0", seq, np.zeros(3))]
    if T01 is not None:
        T10 = geo.invert(T01)
        rotated = not np.allclose(T10[:3, :3], np.eye(3), atol=1e-9)
        cams.append(("cam1", seq.camera_sequence(1), np.zeros(3) if rotated else T10[:3, 3]))
    for name, s, Pt in cams:
        for k in range(len(s)):
            out.append((TOPICS["image"].format(cam=name), _TYPES["image"], int(ns[k]),
                        partial(_frame_image, ts, s, k, int(ns[k]), name)))  # read when written
            out.append((TOPICS["camera_info"].format(cam=name), _TYPES["camera_info"], int(ns[k]),
                        _camera_info(ts, s.camera, int(ns[k]), name, Pt)))
            if s.has_output("depth", k):
                for kind, is_z in _DEPTH_TOPICS[depth]:
                    out.append((TOPICS[kind].format(cam=name), _TYPES["image"], int(ns[k]),
                                partial(_depth_image, ts, s, k, int(ns[k]), name, is_z)))
    statics = []
    if imu is not None:
        statics.append(_transform(ts, imu_mounting(imu), int(ns[0]), "cam0", "imu0"))
    if fixes is not None:
        statics.append(_transform(ts, np.eye(4), int(ns[0]), "cam0", "gnss"))
    if T01 is not None:
        statics.append(_transform(ts, T01, int(ns[0]), "cam0", "cam1"))
    if statics:  # stamped with the earliest message (the IMU's margin starts before the first frame)
        t_static = int(min(ns[0], _ns(imu.t_s[:1], t0_ns)[0])) if imu is not None else int(ns[0])
        for tr in statics:
            tr.header.stamp = _stamp(ts, t_static)
        out.append((TOPICS["tf_static"], _TYPES["tf_static"], t_static,
                    ts.types[_TYPES["tf_static"]](transforms=statics)))
    gt = seq.ground_truth
    if gt is not None:
        t, q = geo.translation_quat_xyzw_from_poses(gt.T_world_cam)
        Pose, Point, Quat = (ts.types[f"geometry_msgs/msg/{n}"] for n in ("Pose", "Point", "Quaternion"))
        for k in range(len(gt)):
            pose = Pose(position=Point(x=float(t[k, 0]), y=float(t[k, 1]), z=float(t[k, 2])),
                        orientation=Quat(x=float(q[k, 0]), y=float(q[k, 1]), z=float(q[k, 2]), w=float(q[k, 3])))
            out.append((TOPICS["pose"], _TYPES["pose"], int(ns[k]),
                        ts.types[_TYPES["pose"]](header=_header(ts, int(ns[k]), "world"), pose=pose)))
            out.append((TOPICS["tf"], _TYPES["tf"], int(ns[k]), ts.types[_TYPES["tf"]](
                transforms=[_transform(ts, gt.T_world_cam[k], int(ns[k]), "world", "cam0")])))
    if imu is not None:
        ins = _ns(imu.t_s, t0_ns)
        cfg = imu.meta.get("config", {})
        rate = imu.rate_hz
        cov_g = np.diag(np.broadcast_to(np.asarray(cfg.get("gyro_noise_density", 0.0), float), (3,)) ** 2 * rate)
        cov_a = np.diag(np.broadcast_to(np.asarray(cfg.get("accel_noise_density", 0.0), float), (3,)) ** 2 * rate)
        oc = np.zeros(9)
        oc[0] = -1.0  # no orientation estimate
        Quat = ts.types["geometry_msgs/msg/Quaternion"]
        for k in range(len(imu)):
            out.append((TOPICS["imu"], _TYPES["imu"], int(ins[k]), ts.types[_TYPES["imu"]](
                header=_header(ts, int(ins[k]), "imu0"), orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=oc, angular_velocity=_vec3(ts, imu.gyro_radps[k]),
                angular_velocity_covariance=cov_g.ravel(), linear_acceleration=_vec3(ts, imu.accel_mps2[k]),
                linear_acceleration_covariance=cov_a.ravel())))
    if fixes is not None:
        from bslam.gnss.geodesy import enu_to_geodetic

        lat, lon, h = enu_to_geodetic(fixes.enu, fixes.origin)
        gns = _ns(fixes.t_s, t0_ns)
        St = ts.types["sensor_msgs/msg/NavSatStatus"]
        Fix = ts.types[_TYPES["gnss"]]
        for k in range(len(fixes)):
            out.append((TOPICS["gnss"], _TYPES["gnss"], int(gns[k]), Fix(
                header=_header(ts, int(gns[k]), "gnss"), status=St(status=St.STATUS_FIX, service=St.SERVICE_GPS),
                latitude=float(lat[k]), longitude=float(lon[k]), altitude=float(h[k]),
                position_covariance=np.asarray(fixes.cov[k], dtype=np.float64).ravel(),
                position_covariance_type=Fix.COVARIANCE_TYPE_KNOWN)))
    out.sort(key=lambda m: m[2])  # stable: per time, the order above
    return ((topic, mtype, t, m() if callable(m) else m) for topic, mtype, t, m in out)


def _fresh_target(path: Path) -> Path:
    """A temporary sibling to write into (renamed onto ``path`` when complete)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))


def _replace(tmp: Path, path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()
    os.replace(tmp, path)


def write_rosbag2(seq, out, imu=None, gnss=None, t0_ns: int | None = None, depth: str = "z") -> dict[str, Path]:
    """A ROS 2 bag folder ``out`` (sqlite3 storage, ``metadata.yaml`` version 8, the oldest the ``rosbags``
    writer offers; messages of the Humble type store) with the topics of the module docstring.

    Written into a temporary folder and renamed into place (an interrupted export leaves no half bag).
    """
    from rosbags.rosbag2 import Writer

    out = Path(out)
    ts = typestore()
    msgs = ros_messages(seq, imu, gnss, t0_ns, depth)
    tmp = _fresh_target(out)
    try:
        bag = tmp / "bag"
        conns = {}
        with Writer(bag, version=8) as w:
            for topic, mtype, t_ns, msg in msgs:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, mtype, typestore=ts)
                w.write(conns[topic], t_ns, ts.serialize_cdr(msg, mtype))
        _replace(bag, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"rosbag2": out, "topics": sorted(conns)}


def write_mcap(seq, out, imu=None, gnss=None, t0_ns: int | None = None, depth: str = "z") -> dict[str, Path]:
    """One MCAP file ``out`` (ROS 2 profile: ``ros2msg`` schemas, ``cdr`` messages), written with ``mcap``."""
    from mcap.writer import Writer

    out = Path(out)
    ts = typestore()
    msgs = ros_messages(seq, imu, gnss, t0_ns, depth)
    chans, schemas = {}, {}
    # atomic, with the mode a plain open() gives (fsutil.atomic_output fsyncs and renames)
    with atomic_output(out) as tmp, open(tmp, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="bslam")
        for seq_no, (topic, mtype, t_ns, msg) in enumerate(msgs):
            if mtype not in schemas:
                text, _ = ts.generate_msgdef(mtype, ros_version=2)
                schemas[mtype] = w.register_schema(name=mtype, encoding="ros2msg", data=text.encode())
            if topic not in chans:
                chans[topic] = w.register_channel(topic=topic, message_encoding="cdr", schema_id=schemas[mtype])
            w.add_message(chans[topic], log_time=t_ns, data=ts.serialize_cdr(msg, mtype), publish_time=t_ns,
                          sequence=seq_no)
        w.finish()
    return {"mcap": out, "topics": sorted(chans)}


# ----------------------------------------------------------------------------- as export formats

def export_rosbag2(seq, out_dir, **options) -> dict[str, Path]:
    """``OUT/rosbag2/`` (:func:`write_rosbag2`) with the Kalibr yaml at ``OUT/``."""
    paths = write_rosbag2(seq, Path(out_dir) / "rosbag2", **options)
    return {**paths, **write_kalibr_files(seq, Path(out_dir), options.get("imu"))}


def export_mcap(seq, out_dir, **options) -> dict[str, Path]:
    """``OUT/sequence.mcap`` (:func:`write_mcap`) with the Kalibr yaml at ``OUT/``."""
    paths = write_mcap(seq, Path(out_dir) / "sequence.mcap", **options)
    return {**paths, **write_kalibr_files(seq, Path(out_dir), options.get("imu"))}


def _sidecars(seq: Sequence, options: dict) -> dict:
    imu, gnss = load_sidecars(options.get("imu"), options.get("gnss"), seq)
    return {"imu": imu, "gnss": gnss}


#: a ROS header's stamp: int32 seconds and nanoseconds
_ROS_STAMP_LIMIT = ((2**31 - 1) * 10**9 + 999_999_999, "a ROS header's int32 seconds")
ROSBAG2 = DatasetFormat("rosbag2", "ROS 2 bag", write=export_rosbag2, options=frozenset({"imu", "gnss", "t0_ns", "depth"}),
                        sidecars=_sidecars, stamp_limit=_ROS_STAMP_LIMIT)
MCAP = DatasetFormat("mcap", "MCAP", write=export_mcap, options=frozenset({"imu", "gnss", "t0_ns", "depth"}),
                     sidecars=_sidecars, stamp_limit=_ROS_STAMP_LIMIT)
