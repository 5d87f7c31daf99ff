"""Write a bslam sequence in the dataset layouts other VO/SLAM systems read.

Layouts (``OUT`` is the export folder):

* DSO / TUM monoVO (:func:`write_dso_dataset`, :func:`write_tum_mono`)::

      OUT/images/000000.png ...  8-bit grey, zero-padded names (DSO reads every entry, sorted)
      OUT/images.zip             instead of the folder with ``images='zip'`` (needs DSO built with libzip)
      OUT/times.txt              "id t_s [exposure_ms]"; DSO reads it from the parent of files=
      OUT/camera.txt             "Pinhole fx fy cx cy 0" / "W H" / "none" / "W H" (LF only; pixel (0,0) centre at 0)
      OUT/pcalib.txt             photometric model on: 256 increasing values of the inverse response
      OUT/vignette.png           photometric model on: vignetting map at input size
      OUT/ground_truth.tum       tum-mono only: ground truth (TUM, camera-to-world)

* EuRoC MAV (:func:`write_euroc`)::

      OUT/mav0/cam0/data/<t_ns>.png (the stamp itself, as EuRoC loaders build the name), OUT/mav0/cam0/data.csv
      ("#timestamp [ns],filename"), OUT/mav0/cam0/sensor.yaml (T_BS = T_imu_cam: EuRoC's body frame is the IMU;
      without an IMU the body is cam0 and cam0's T_BS the identity),
      OUT/mav0/state_groundtruth_estimate0/data.csv (EuRoC's 17 columns, w-first quaternion: the body's pose,
      velocity and the IMU's true biases at the frame times)

* KITTI odometry (:func:`write_kitti`)::

      OUT/sequences/<name>/image_0/000000.png, .../times.txt (seconds, "%.9e"), .../calib.txt (P0..P3, Tr),
      OUT/poses/<name>.txt  12 values per line: row-major top 3x4 of inv(T_0) T_k (first pose identity)

Every layout also gets ``ground_truth.tum`` at ``OUT/`` (camera 0's poses, bslam's convention) when the sequence
has ground truth. Stamps: ``t0_ns + round(t_s * 1e9)`` with ``t0_ns`` = :data:`DEFAULT_T0_NS` (2025-01-01 00:00 UTC)
unless given: a realistic epoch (a zero stamp is "latest" to ROS tf2, and small stamps have names of other widths).
Files are written atomically; images already exported (and not older than their source) are
skipped, so an interrupted export resumes.
"""

from __future__ import annotations

import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.datasets import open_sequence
from bslam.errors import FileFormatError, InputError, OutputError
from bslam.fsutil import atomic_output, atomic_write_bytes, atomic_write_text, check_output_dir, os_errors
from bslam.sequence import Sequence, read_png, write_frame_png, write_times
from bslam.trajectory import Trajectory, write_tum

__all__ = [
    "EXPORT_FORMATS",
    "DEFAULT_T0_NS",
    "DsoDataset",
    "dso_camera_txt",
    "read_pcalib",
    "format_pcalib",
    "check_vignette",
    "write_dso_dataset",
    "write_tum_mono",
    "write_euroc",
    "write_kitti",
    "write_tum_ground_truth",
    "euroc_stamps_ns",
    "euroc_groundtruth_csv",
    "euroc_sensor_yaml",
    "euroc_distortion",
    "kitti_pose_lines",
    "kitti_calib_txt",
    "export_sequence",
]

EXPORT_FORMATS = ("euroc", "tum-mono", "kitti", "rosbag2", "mcap")
#: Default epoch added to every exported stamp [ns]: 2025-01-01T00:00:00Z.
DEFAULT_T0_NS = 1_735_689_600_000_000_000

EUROC_GT_HEADER = (
    "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
    "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
    "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"
)
EUROC_CAM_HEADER = "#timestamp [ns],filename"


def _as_sequence(seq) -> Sequence:
    # any layout bslam.datasets reads; a lens these formats describe stays (frames as stored)
    return seq if isinstance(seq, Sequence) else open_sequence(seq, keep_lens=True)


# ----------------------------------------------------------------------------- images

def _png_header(path: Path) -> tuple[int, int, int, int] | None:
    """``(width, height, bit depth, colour type)`` from a PNG's IHDR, ``None`` if it is no readable PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(26)
    except OSError:
        return None
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return struct.unpack(">IIBB", head[16:26])


def _png_is_gray8(path: Path) -> bool:
    """True if the PNG's header says 8-bit greyscale (colour type 0, bit depth 8)."""
    h = _png_header(path)
    return h is not None and h[2] == 8 and h[3] == 0


def _gray8(img: np.ndarray) -> np.ndarray:
    """8-bit grey of a uint8/uint16 grey or RGB image (RGB via OpenCV's Rec.601 weights)."""
    import cv2

    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    if img.dtype == np.uint16:
        img = np.round(img.astype(np.float64) / 257.0).astype(np.uint8)  # 65535 -> 255
    return np.ascontiguousarray(img)


def _up_to_date(dst: Path, src: Path, size: tuple[int, int] | None = None) -> bool:
    """``dst`` exists, is not older than ``src`` and (``size`` given) is a PNG of that ``(width, height)``:
    an export of another crop (or none) in the same folder is rewritten, never reused."""
    try:
        d = dst.stat()
    except FileNotFoundError:
        return False
    if not (d.st_size > 0 and d.st_mtime_ns >= src.stat().st_mtime_ns):
        return False
    if size is not None:
        h = _png_header(dst)
        return h is not None and (h[0], h[1]) == tuple(size)
    return True


def _export_frame_bytes(seq: Sequence, k: int, crop: tuple[int, int, int, int] | None = None) -> bytes:
    """PNG bytes of frame ``k`` as 8-bit grey (the file itself when it already is and ``crop`` is ``None``).

    The frame is decoded first, as ``bslam vo`` reads it: a truncated or corrupt PNG, or one of another
    size than ``camera.json``, raises :class:`FileFormatError` naming the file instead of being copied.
    ``crop = (x0, y0, width, height)`` keeps only that pixel window.
    """
    src = seq.frame_path(k)
    img = seq.load_frame(k, gray=False)
    if crop is None and seq.frames_as_stored and _png_is_gray8(src):  # (a dataset reader may undistort the file)
        return src.read_bytes()
    import cv2

    if crop is not None:
        x0, y0, w, h = crop
        img = img[y0:y0 + h, x0:x0 + w]
    img = _gray8(img)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise FileFormatError("PNG encoding failed", src)
    return buf.tobytes()


def _write_image_folder(seq: Sequence, folder: Path, names: list[str],
                        crop: tuple[int, int, int, int] | None = None) -> Path:
    """Frames as ``folder/<name>.png`` (8-bit grey; only the ``crop`` window when given). Removes stale ``.png``
    files DSO would also read."""
    folder.mkdir(parents=True, exist_ok=True)
    wanted = {f"{n}.png" for n in names}
    for entry in folder.iterdir():
        if entry.name in wanted:
            continue
        if entry.is_file() and (entry.suffix.lower() == ".png" or entry.name.endswith(".tmp")):
            entry.unlink()  # a previous, longer export or an interrupted atomic write
        else:
            raise InputError(f"{folder}: unexpected entry {entry.name!r}; the image folder must hold only "
                             "the exported frames (readers take every entry)")
    size = (crop[2], crop[3]) if crop is not None else (seq.camera.width, seq.camera.height)
    for k, n in enumerate(names):
        dst = folder / f"{n}.png"
        if _up_to_date(dst, seq.frame_path(k), size):
            continue
        if not seq.frame_path(k).exists():
            raise FileFormatError("frame missing (incomplete render)", seq.frame_path(k))
        atomic_write_bytes(dst, _export_frame_bytes(seq, k, crop))
    return folder


def _write_image_zip(seq: Sequence, zip_path: Path, names: list[str],
                     crop: tuple[int, int, int, int] | None = None) -> Path:
    """All frames as ``<name>.png`` members of an uncompressed zip (PNG is compressed already)."""
    with atomic_output(zip_path) as tmp:  # fsync, plain file mode, rename; removed on failure
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as z:
            for k, n in enumerate(names):
                info = zipfile.ZipInfo(f"{n}.png", date_time=(1980, 1, 1, 0, 0, 0))  # fixed date: same bytes
                z.writestr(info, _export_frame_bytes(seq, k, crop))
    return zip_path


def _names(n: int) -> list[str]:
    width = max(6, len(str(n - 1)))
    return [f"{k:0{width}d}" for k in range(n)]


# ----------------------------------------------------------------------------- DSO files

def dso_camera_txt(camera: Camera) -> str:
    """DSO ``camera.txt`` for ``camera`` (absolute pixels; DSO's principal point is ``cx - 0.5``).

    DSO takes values as relative to the image size when both principal-point values are below 1,
    so a principal point that close to the corner cannot be written in this form: raises
    :class:`InputError`.
    """
    K = camera.K()
    if K[0, 2] < 1.0 and K[1, 2] < 1.0:
        raise InputError(f"camera principal point ({K[0, 2]}, {K[1, 2]}) (DSO convention) is below 1 px on "
                         "both axes: DSO would read it as relative values")
    text = camera.dso_camera_txt()
    if "\r" in text:  # CRLF crashes DSO's calibration reader
        raise InputError("camera.txt must have LF line endings")
    return text


def read_pcalib(path) -> np.ndarray:
    """Inverse camera response from a DSO ``pcalib.txt``: >= 256 finite, increasing values on line 1."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise FileFormatError(f"cannot read: {e.strerror}", path) from e
    first = text.splitlines()[0] if text.strip() else ""
    try:
        v = np.array([float(x) for x in first.split()])
    except ValueError:
        raise FileFormatError("line 1 must hold numbers only", path, 1) from None
    if len(v) < 256:
        raise FileFormatError(f"line 1 needs at least 256 values (inverse response G^-1(0..255)), got {len(v)}", path, 1)
    if not np.all(np.isfinite(v)) or np.any(np.diff(v) <= 0):
        raise FileFormatError("inverse response values must be finite and strictly increasing", path, 1)
    return v


def format_pcalib(values) -> str:
    """``pcalib.txt`` text: the values on one line, space separated, LF ending."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1 or len(v) < 256 or not np.all(np.isfinite(v)) or np.any(np.diff(v) <= 0):
        raise InputError("pcalib: need >= 256 finite, strictly increasing values")
    return " ".join(f"{x:.9g}" for x in v) + "\n"


def check_vignette(path, camera: Camera) -> Path:
    """Check that ``path`` is an 8/16-bit single-channel image at the camera's size (as DSO needs)."""
    path = Path(path)
    img = read_png(path, gray=False)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise FileFormatError(f"vignette must be a single-channel 8/16-bit image, got {img.dtype} {img.shape}", path)
    if img.shape != (camera.height, camera.width):
        raise FileFormatError(f"vignette is {img.shape[1]}x{img.shape[0]}, camera is {camera.width}x{camera.height}",
                              path)
    return path


@dataclass(frozen=True)
class DsoDataset:
    """Paths of a written DSO dataset. ``files_arg`` is what to pass as ``files=`` (no trailing slash)."""

    root: Path
    images: Path
    camera: Path
    times: Path
    pcalib: Path | None
    vignette: Path | None
    n_frames: int
    names: tuple[str, ...]
    has_exposure: bool
    crop: tuple[int, int, int, int] | None = None  # (x0, y0, width, height) of the frames written, None: whole

    @property
    def photometric(self) -> bool:
        return self.pcalib is not None and self.vignette is not None

    @property
    def files_arg(self) -> str:
        return str(self.images).rstrip("/")


def write_dso_dataset(seq, out_dir, images: str = "folder", photometric: bool | None = None,
                      crop: tuple[int, int, int, int] | None = None) -> DsoDataset:
    """Write the DSO dataset layout of a sequence (see the module docstring).

    Parameters
    ----------
    seq : :class:`~bslam.sequence.Sequence` or its folder
    out_dir : export folder (created)
    images : ``'folder'`` (``OUT/images/``) or ``'zip'`` (``OUT/images.zip``)
    photometric : write ``pcalib.txt`` + ``vignette.png``. ``None``: when the sequence has both;
        ``True``: the sequence must have both (else :class:`InputError`); ``False``: never.
    crop : ``(x0, y0, width, height)`` [px]: write only this pixel window of every frame (and of the
        vignette), with ``camera.txt`` of :meth:`Camera.cropped` (principal point moved by ``-x0, -y0``;
        the camera's poses are unchanged). ``None``: whole frames. A window outside the image raises
        :class:`InputError` before anything is written.
    """
    seq = _as_sequence(seq)
    out = Path(out_dir)
    if images not in ("folder", "zip"):
        raise InputError(f"images must be 'folder' or 'zip', got {images!r}")
    camera = seq.camera
    if crop is not None:
        crop = tuple(int(v) if isinstance(v, (int, np.integer)) else v for v in crop)
        if len(crop) != 4:
            raise InputError(f"crop must be (x0, y0, width, height), got {crop!r}")
        camera = seq.camera.cropped(*crop)
        if crop == (0, 0, seq.camera.width, seq.camera.height):
            crop = None
    out.mkdir(parents=True, exist_ok=True)
    names = _names(len(seq))
    have_photo = seq.pcalib_path is not None and seq.vignette_path is not None
    if photometric is True and not have_photo:
        missing = [n for n, p in (("pcalib.txt", seq.pcalib_path), ("vignette.png", seq.vignette_path)) if p is None]
        raise InputError(f"{seq.root}: photometric calibration requested but {' and '.join(missing)} missing")
    use_photo = have_photo if photometric is None else bool(photometric)
    if images == "folder":
        img_path = _write_image_folder(seq, out / "images", names, crop)
        if (out / "images.zip").exists():
            (out / "images.zip").unlink()
    else:
        img_path = _write_image_zip(seq, out / "images.zip", names, crop)
    cam_path = atomic_write_text(out / "camera.txt", dso_camera_txt(camera))
    times_path = write_times(out / "times.txt", seq.t_s, seq.exposure_ms, ids=names)
    pc = vg = None
    if use_photo:
        pc = atomic_write_text(out / "pcalib.txt", format_pcalib(read_pcalib(seq.pcalib_path)))
        if seq.frames_as_stored and crop is None:
            check_vignette(seq.vignette_path, seq.camera)
            vg = atomic_write_bytes(out / "vignette.png", seq.vignette_path.read_bytes())
        elif seq.frames_as_stored:  # the same window as the frames
            check_vignette(seq.vignette_path, seq.camera)
            x0, y0, w, h = crop
            vg = write_frame_png(out / "vignette.png", read_png(seq.vignette_path, gray=False)[y0:y0 + h, x0:x0 + w])
        else:  # frames undistorted by bslam.datasets: the vignette moved onto their grid like them (16-bit)
            v = read_png(seq.vignette_path, gray=False)
            if v.ndim != 2 or v.shape[::-1] != seq.stored_size or not v.max() > 0:
                raise FileFormatError(f"vignette must be a non-zero single-channel image of the stored size "
                                      f"{seq.stored_size}, got {v.shape[::-1]}", seq.vignette_path)
            r = np.clip(seq.rectify(v.astype(np.float64)) / float(v.max()), 0.0, 1.0)
            if crop is not None:
                r = r[crop[1]:crop[1] + crop[3], crop[0]:crop[0] + crop[2]]
            vg = write_frame_png(out / "vignette.png", np.round(r * 65535).astype(np.uint16))
    else:
        for stale in ("pcalib.txt", "vignette.png"):
            if (out / stale).exists():
                (out / stale).unlink()
    return DsoDataset(out, img_path, cam_path, times_path, pc, vg, len(seq), tuple(names), seq.exposure_ms is not None,
                      crop)


def write_tum_ground_truth(seq, path) -> Path | None:
    """The sequence's ground truth as a TUM file at ``path`` (``None`` when it has none)."""
    seq = _as_sequence(seq)
    if seq.ground_truth is None:
        return None
    return write_tum(path, seq.ground_truth)


def write_tum_mono(seq, out_dir, images: str = "folder", photometric: bool | None = None) -> dict[str, Path]:
    """TUM monoVO layout (the DSO dataset layout plus ``ground_truth.tum``)."""
    seq = _as_sequence(seq)
    ds = write_dso_dataset(seq, out_dir, images=images, photometric=photometric)
    out = {"images": ds.images, "times": ds.times, "camera": ds.camera}
    if ds.pcalib is not None:
        out["pcalib"] = ds.pcalib
        out["vignette"] = ds.vignette
    gt = write_tum_ground_truth(seq, Path(out_dir) / "ground_truth.tum")
    if gt is not None:
        out["ground_truth"] = gt
    return out


# ----------------------------------------------------------------------------- EuRoC

def euroc_stamps_ns(t_s, t0_ns: int = 0) -> list[int]:
    """Integer nanosecond stamps ``t0_ns + round(t_s * 1e9)``; must stay strictly increasing."""
    t = np.asarray(t_s, dtype=np.float64)
    ns = [int(t0_ns) + int(round(float(x) * 1e9)) for x in t]
    if any(b <= a for a, b in zip(ns, ns[1:])):
        raise InputError("timestamps closer than 1 ns cannot be written as EuRoC nanosecond stamps")
    if ns and ns[0] < 0:
        raise InputError(f"negative EuRoC stamp {ns[0]} ns: pass t0_ns >= {-ns[0]}")
    return ns


def _fmt_list(vals, fmt="{:.9g}") -> str:
    return "[" + ", ".join(fmt.format(float(v)) for v in vals) + "]"


def euroc_distortion(camera: Camera) -> tuple[str, list]:
    """EuRoC / Kalibr ``(distortion_model, distortion_coefficients)`` of the camera's lens:
    ``radial-tangential [k1, k2, p1, p2]`` (pinhole: zeros) or ``equidistant [k1, k2, k3, k4]``. Their
    radial-tangential model has no ``k3``: a radtan lens with ``k3 != 0`` raises :class:`InputError`."""
    if camera.model == "equidistant":
        return "equidistant", list(camera.distortion)
    if camera.model == "radtan":
        if camera.distortion[4] != 0.0:
            raise InputError(f"EuRoC/Kalibr radial-tangential has no k3 (got k3 = {camera.distortion[4]})")
        return "radial-tangential", list(camera.distortion[:4])
    return "radial-tangential", [0.0, 0.0, 0.0, 0.0]


def euroc_sensor_yaml(camera: Camera, rate_hz: float, T_BS=None) -> str:
    """EuRoC ``cam0/sensor.yaml``: ``T_BS`` (sensor -> body: the IMU, or cam0 without one; default the identity),
    pinhole intrinsics ``[fu, fv, cu, cv]`` with pixel (0,0) centre at 0 and the lens' distortion
    (:func:`euroc_distortion`). Numbers are YAML floats."""
    from bslam.dso.export_kalibr import yaml_float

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


def _rate_hz(t_s) -> float:
    t = np.asarray(t_s)
    return float(1.0 / np.median(np.diff(t))) if len(t) > 1 else 0.0


def write_euroc(seq, out_dir, t0_ns: int = DEFAULT_T0_NS, imu=None) -> dict[str, Path]:
    """EuRoC MAV layout (``mav0/cam0``, ``mav0/cam1`` for a stereo sequence, ``mav0/imu0`` with an IMU,
    ``mav0/state_groundtruth_estimate0``); stamps ``t0_ns + t_s*1e9`` (frames on their clock, IMU samples on
    the IMU's); image names are the stamps; Kalibr ``camchain.yaml`` (and ``imu.yaml``) at ``OUT/``
    (:mod:`bslam.dso.export_kalibr`).

    ``imu``: :class:`~bslam.imu.ImuData` or an IMU CSV; ``None``: the run folder's ``imu/imu.csv`` when present;
    ``False``: none. With an IMU the body frame is the IMU (EuRoC's convention): the cameras' ``T_BS`` are
    ``T_imu_cam`` and the ground truth is the IMU's pose and velocity; without one the body is cam0.
    """
    seq = _as_sequence(seq)
    out = Path(out_dir)
    ns = euroc_stamps_ns(seq.t_s, t0_ns)
    names = [str(x) for x in ns]  # <stamp>.png, as EuRoC loaders build it from data.csv's first column
    rows = [EUROC_CAM_HEADER] + [f"{x},{n}.png" for x, n in zip(ns, names)]
    T01 = seq.T_cam0_cam1
    imu = _load_imu(seq, imu)
    T_c0_imu = _imu_mounting(imu)
    T_body_cam0 = np.eye(4) if T_c0_imu is None else geo.invert(T_c0_imu)
    paths = {}
    cams = [(seq, np.eye(4))] + ([(_cam1(seq), np.asarray(T01, dtype=np.float64))] if T01 is not None else [])
    for i, (s, T_c0_ci) in enumerate(cams):
        cam = out / "mav0" / f"cam{i}"
        sfx = "" if i == 0 else str(i)
        _write_image_folder(s, cam / "data", names)
        paths["images" + sfx] = cam / "data"
        paths["cam_csv" + sfx] = atomic_write_text(cam / "data.csv", "\n".join(rows) + "\n")
        paths["sensor_yaml" + sfx] = atomic_write_text(cam / "sensor.yaml",
                                                       euroc_sensor_yaml(s.camera, _rate_hz(s.t_s), T_body_cam0 @ T_c0_ci))
    paths.update(_imu_and_kalibr(seq, out, imu if imu is not None else False, t0_ns, euroc=True))
    if seq.ground_truth is not None:
        gt = seq.ground_truth
        body = gt if T_c0_imu is None else Trajectory(gt.t_s, gt.T_world_cam @ T_c0_imu, name=f"{gt.name}_imu")
        paths["gt_csv"] = atomic_write_text(out / "mav0" / "state_groundtruth_estimate0" / "data.csv",
                                            euroc_groundtruth_csv(body, ns, imu))
        paths["ground_truth"] = write_tum_ground_truth(seq, out / "ground_truth.tum")
    return paths


# ----------------------------------------------------------------------------- KITTI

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


def _cam1(seq: Sequence) -> Sequence:
    """Camera 1 of a stereo sequence, opened as camera 0 is (:func:`_as_sequence`: a lens stays, frames as stored)."""
    from bslam.sequence import CAM1_DIR

    return _as_sequence(Path(seq.root) / CAM1_DIR)


def _load_imu(seq: Sequence, imu):
    """``imu`` as :class:`~bslam.imu.ImuData`: given, read from a CSV path, or (``None``) the run folder's
    ``imu/imu.csv`` next to the sequence when present; ``False``: ``None``."""
    if imu is None and (Path(seq.root).parent / "imu" / "imu.csv").is_file():
        imu = Path(seq.root).parent / "imu" / "imu.csv"  # the run folder's (run/sequence, run/imu)
    if imu is None or imu is False:
        return None
    if not hasattr(imu, "gyro_radps"):
        from bslam.imu import read_imu_csv

        imu = read_imu_csv(imu)
    return imu


def _imu_mounting(imu) -> np.ndarray | None:
    """``T_cam0_imu`` of the IMU data (``None`` without IMU); data that does not say where the IMU is raises."""
    if imu is None:
        return None
    T = imu.T_cam_imu
    if T is None:
        where = imu.meta.get("source", "the IMU data")
        raise InputError(f"{where}: says nothing of where the IMU is mounted (T_cam_imu; bslam writes it to the CSV's "
                         "sidecar imu.json): the export's calibration files would be wrong")
    return T


def _imu_and_kalibr(seq: Sequence, out: Path, imu, t0_ns: int, euroc: bool) -> dict[str, Path]:
    """Kalibr camchain (+ imu) yaml at ``out``; with ``euroc`` also ``mav0/imu0/``."""
    from bslam.dso import export_kalibr as kb

    T01 = seq.T_cam0_cam1
    cams = [seq.camera] + ([_cam1(seq).camera] if T01 is not None else [])
    imu = _load_imu(seq, imu)
    T_c0_imu = _imu_mounting(imu)
    shift = 0.0 if imu is None else imu.time_offset_s
    paths = {"camchain_yaml": atomic_write_text(out / "camchain.yaml",
                                                kb.kalibr_camchain_yaml(cams, T01, T_c0_imu, shift))}
    if imu is None:
        return paths
    paths["imu_yaml"] = atomic_write_text(out / "imu.yaml", kb.kalibr_imu_yaml(imu))
    if euroc:
        d = out / "mav0" / "imu0"
        paths["imu_csv"] = atomic_write_text(d / "data.csv", kb.euroc_imu_csv(imu, euroc_stamps_ns(imu.t_s, t0_ns)))
        paths["imu_sensor_yaml"] = atomic_write_text(d / "sensor.yaml", kb.euroc_imu_sensor_yaml(imu))
    return paths


def write_kitti(seq, out_dir, name: str = "00", imu=None) -> dict[str, Path]:
    """KITTI odometry layout: ``sequences/<name>/{image_0/, times.txt, calib.txt}`` and ``poses/<name>.txt``;
    a stereo sequence adds ``image_1/`` and ``P1 = K1 [R | t]`` of ``T_cam1_cam0`` (KITTI: ``t_x = -baseline``);
    Kalibr ``camchain.yaml`` (and ``imu.yaml`` with an IMU, see :func:`write_euroc`) at ``OUT/``."""
    seq = _as_sequence(seq)
    if not name or "/" in name or name.startswith("."):
        raise InputError(f"KITTI sequence name must be a plain folder name, got {name!r}")
    out = Path(out_dir)
    sdir = out / "sequences" / name
    names = _names(len(seq))
    _write_image_folder(seq, sdir / "image_0", names)
    T01 = seq.T_cam0_cam1
    cam1 = None
    if T01 is not None:
        s1 = _cam1(seq)
        _write_image_folder(s1, sdir / "image_1", names)
        cam1 = s1.camera
    paths = {
        "images": sdir / "image_0",
        "times": atomic_write_text(sdir / "times.txt", "".join(f"{t:.9e}\n" for t in seq.t_s)),
        "calib": atomic_write_text(sdir / "calib.txt", kitti_calib_txt(seq.camera, cam1, T01)),
    }
    if cam1 is not None:
        paths["images1"] = sdir / "image_1"
    paths.update(_imu_and_kalibr(seq, out, imu, 0, euroc=False))
    if seq.ground_truth is not None:
        paths["poses"] = atomic_write_text(out / "poses" / f"{name}.txt", kitti_pose_lines(seq.ground_truth.T_world_cam))
        paths["ground_truth"] = write_tum_ground_truth(seq, out / "ground_truth.tum")
    return paths


# ----------------------------------------------------------------------------- dispatch

def _write_rosbag2(seq, out_dir, **options) -> dict[str, Path]:
    from bslam.dso.export_ros import write_rosbag2

    paths = write_rosbag2(seq, Path(out_dir) / "rosbag2", **options)
    return {**paths, **_imu_and_kalibr(seq, Path(out_dir), options.get("imu"), 0, euroc=False)}


def _write_mcap(seq, out_dir, **options) -> dict[str, Path]:
    from bslam.dso.export_ros import write_mcap

    paths = write_mcap(seq, Path(out_dir) / "sequence.mcap", **options)
    return {**paths, **_imu_and_kalibr(seq, Path(out_dir), options.get("imu"), 0, euroc=False)}


def export_sequence(seq, fmt: str, out_dir, **options) -> dict[str, Path]:
    """Export a sequence as ``fmt`` (one of :data:`EXPORT_FORMATS`) into ``out_dir``.

    Options: tum-mono ``images='folder'|'zip'``, ``photometric``; euroc ``t0_ns``, ``imu``; kitti ``name``, ``imu``;
    rosbag2 / mcap ``imu``, ``gnss`` (objects or CSV paths; default the run folder's), ``t0_ns``, ``depth``
    ("z" | "range" | "both" | "none")
    (:mod:`bslam.dso.export_ros`: ``OUT/rosbag2/`` or ``OUT/sequence.mcap``, with Kalibr yaml at ``OUT/``).
    """
    seq = _as_sequence(seq)
    writers = {"euroc": (write_euroc, {"t0_ns", "imu"}), "tum-mono": (write_tum_mono, {"images", "photometric"}),
               "kitti": (write_kitti, {"name", "imu"}), "rosbag2": (_write_rosbag2, {"imu", "gnss", "t0_ns", "depth"}),
               "mcap": (_write_mcap, {"imu", "gnss", "t0_ns", "depth"})}
    if fmt not in writers:
        raise InputError(f"unknown export format {fmt!r}; one of {', '.join(EXPORT_FORMATS)}")
    fn, allowed = writers[fmt]
    unknown = set(options) - allowed
    if unknown:
        raise InputError(f"export format {fmt!r} takes options {sorted(allowed)}, got unknown {sorted(unknown)}")
    check_output_dir(out_dir, "export folder")  # before any work
    src, dst = Path(seq.root).resolve(), Path(out_dir).expanduser().resolve()
    if dst == src or src in dst.parents:
        raise InputError(f"export folder {out_dir} is the sequence folder {seq.root} or inside it: the export would "
                         "replace its files (times.txt, ground truth) or add entries its readers take; use another "
                         "--out")
    options = dict(options)
    _check_t0_ns(seq, fmt, options.get("t0_ns", 0))
    if "imu" in allowed:  # one clock: the IMU (and GNSS) must overlap the frames' times
        options.update(_sidecars_on_the_frames_clock(seq, fmt, options))
    check_frames(seq)  # the whole sequence before the first file is written: no half dataset
    import sqlite3

    try:
        with os_errors(out_dir):
            return fn(seq, out_dir, **options)
    except sqlite3.Error as e:  # a bag's storage (rosbag2): disk full, read-only, ... while writing
        raise OutputError(f"cannot write the ROS 2 bag in {out_dir}: {e} (nothing was moved into place)") from None


#: largest stamp a format can hold [ns]: EuRoC's and a bag's int64 nanoseconds, a ROS header's int32 seconds
_MAX_STAMP_NS = {"euroc": 2**63 - 1, "rosbag2": (2**31 - 1) * 10**9 + 999_999_999,
                 "mcap": (2**31 - 1) * 10**9 + 999_999_999}


def _check_t0_ns(seq: Sequence, fmt: str, t0_ns) -> None:
    """``t0_ns`` an integer that keeps every stamp of ``fmt`` in its range (before anything is written)."""
    if fmt not in _MAX_STAMP_NS:
        return
    if isinstance(t0_ns, bool) or not isinstance(t0_ns, (int, np.integer)):
        raise InputError(f"t0_ns must be an integer number of nanoseconds, got {t0_ns!r}")
    t = np.asarray(seq.t_s, dtype=np.float64)
    hi = int(t0_ns) + int(round(float(t.max()) * 1e9)) if len(t) else int(t0_ns)
    lim = _MAX_STAMP_NS[fmt]
    if hi > lim:
        what = "a ROS header's int32 seconds" if fmt != "euroc" else "EuRoC's int64 nanoseconds"
        raise InputError(f"t0_ns = {int(t0_ns)}: the last frame's stamp would be {hi} ns, beyond {what} (at most "
                         f"{lim} ns); pass --t0-ns <= {lim - (hi - int(t0_ns))}")


def _sidecars_on_the_frames_clock(seq: Sequence, fmt: str, options: dict) -> dict:
    """The IMU (and for rosbag2/mcap the GNSS) an export would write, loaded once (given, a CSV, or the run
    folder's), refused with the numbers when its times do not overlap the frames' (:class:`InputError`)."""
    if fmt in ("rosbag2", "mcap"):
        from bslam.dso.export_ros import _load

        imu, gnss = _load(options.get("imu"), options.get("gnss"), seq)
        found = {"imu": imu, "gnss": gnss}
    else:
        found = {"imu": _load_imu(seq, options.get("imu"))}
    t = np.asarray(seq.t_s, dtype=np.float64)
    a, b = float(t.min()), float(t.max())
    for what, data in found.items():
        if data is None or not len(data):
            continue
        ts = np.asarray(data.t_s, dtype=np.float64)
        lo, hi = float(ts.min()), float(ts.max())
        if hi < a or lo > b:
            given = options.get(what)
            src = f" ({given})" if isinstance(given, (str, Path)) else ""
            raise InputError(f"the {what.upper()}{src} covers t = {lo:.6g} .. {hi:.6g} s, the frames t = {a:.6g} .. "
                             f"{b:.6g} s: no overlap, so they do not share one clock (an export writes them on one "
                             f"timeline); shift the {what.upper()}'s times onto the frames' clock")
        if what == "imu" and (lo > a + 1e-6 or hi < b - 1e-6):  # some frames have no inertial data around them
            import warnings

            uncovered = int(np.sum((t < lo - 1e-6) | (t > hi + 1e-6)))
            warnings.warn(f"the IMU covers t = {lo:.6g} .. {hi:.6g} s, the frames t = {a:.6g} .. {b:.6g} s: {uncovered} "
                          f"of {len(t)} frames lie outside it (a VIO finds no IMU samples there)", stacklevel=3)
    return {k: (v if v is not None else False) for k, v in found.items()}


def check_frames(seq) -> None:
    """Decode every frame of a sequence (and of its second camera) as ``bslam vo`` would, before anything is
    written: a missing, truncated or corrupt PNG, or one of another size than ``camera.json``, raises
    :class:`FileFormatError` naming the file."""
    seq = _as_sequence(seq)
    seqs = [seq] + ([seq.camera_sequence(1)] if getattr(seq, "T_cam0_cam1", None) is not None else [])
    for s in seqs:
        for k in range(len(s)):
            if not s.frame_path(k).exists():
                raise FileFormatError("frame missing (incomplete render)", s.frame_path(k))
            s.load_frame(k, gray=False)
