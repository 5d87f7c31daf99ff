"""bslam's own sequence folder (written by ``bslam.render``, read by VO and exporters) and the Sequence types.

A sequence folder ``SEQ/`` holds::

    SEQ/frames/000000.png ...   8-bit PNG frames (grayscale by default, or RGB), zero-padded names
    SEQ/times.txt               one line per frame: "id t_s [exposure_ms]"  (DSO's times.txt form;
                                the exposure is the photometric one, exposure time x gain, in ms)
    SEQ/camera.json             intrinsics {width, height, fx, fy, cx, cy} (continuous pixel coords)
    SEQ/camera.txt              the same intrinsics in upstream DSO's pinhole form
    SEQ/ground_truth.tum        ground-truth T_world_cam per frame (TUM, CV camera axes)
    SEQ/meta.json               scene, renderer and effect settings, seeds, bslam version
    SEQ/pcalib.txt              optional: inverse camera response, 256 values (DSO form)
    SEQ/vignette.png            optional: vignetting map at image size (16-bit PNG, DSO form)

``times.txt`` is the master list: frame ``k`` of the sequence is line ``k``, its image is
``frames/{id}.png``. A frame listed there whose PNG is missing is an incomplete render.
Every file is written atomically (:mod:`bslam.fsutil`); frames are PNG (:mod:`bslam.datasets.images`).

Lens: ``camera.json`` has ``model`` (``"radtan"`` or ``"equidistant"``) and ``distortion`` (OpenCV order:
``k1 k2 p1 p2 k3`` / ``k1 k2 k3 k4``) when the lens is not a pinhole (:class:`bslam.camera.Camera`); the
frames are rendered through that lens (per ray). ``camera.txt`` then holds DSO's ``RadTan`` /
``EquiDistant`` line with ``crop``; it is left out when DSO cannot describe the lens (radtan with k3 != 0).

Dense ground truth (optional, ``render_sequence(outputs=...)``, ``[render] outputs``), one file per frame,
named like the frames, all at the pixel centres (one ray through the centre of each pixel, at the row's
mid-exposure pose: the instant rolling shutter gives that row)::

    SEQ/depth/000000.npy        float32 (H, W): *range* [m], the distance from the camera centre to the first
                                surface along the pixel's ray (not z-depth: z = range * d_z with the unit ray
                                d = Camera.pixel_rays()); 0 where the ray hits nothing (sky)
    SEQ/normals/000000.npy      float32 (H, W, 3): unit shading normal of that surface in the camera frame
                                (CV axes: x right, y down, z forward), turned to face the camera; 0 on the sky
    SEQ/flow/000000.npy         float32 (H, W, 2): forward optical flow (du, dv) [px] from frame k to frame k+1:
                                the surface point seen at pixel centre (u, v) of frame k projects to
                                (u + du, v + dv) in frame k+1 (lens and rolling shutter included; static world);
                                NaN where there is no surface or the point is behind camera k+1. Written for
                                every frame whose next pose the trajectory has (not for its last pose).
    SEQ/flow_valid/000000.png   8-bit (H, W): 255 where that point is inside frame k+1 and visible there (not
                                occluded: a ray cast from camera k+1 reaches it), else 0

Read them with :meth:`Sequence.load_depth`, :meth:`Sequence.load_normals`, :meth:`Sequence.load_flow`.

Stereo (optional, ``render_sequence(T_cam0_cam1=...)``, ``[camera] stereo_baseline_m`` or ``T_cam0_cam1``)::

    SEQ/rig.json                {"cameras": ["cam0", "cam1"], "T_cam0_cam1": 4x4 nested list (row-major; maps
                                cam1 coordinates into cam0's, CV axes, metres), "baseline_m": |t_cam0_cam1|}
    SEQ/cam1/                   the second camera as a complete mono sequence folder of this layout:
                                cam1/frames/*.png, cam1/times.txt (identical to SEQ/times.txt), cam1/camera.json,
                                cam1/camera.txt, cam1/ground_truth.tum (T_world_cam1 = T_world_cam0 T_cam0_cam1),
                                cam1/pcalib.txt, cam1/vignette.png as SEQ's, and cam1/depth, normals, flow,
                                flow_valid when those outputs are on (same formats)

The top-level folder is camera 0 (``cam0``; its files stay where a mono sequence has them). Both cameras
share the time model: the same frame instants, rolling-shutter row times, exposure window, exposure time and
gain (hardware-synchronised stereo; the AGC meters camera 0); camera 1 draws its own sensor noise.
``Sequence.open(SEQ)`` opens camera 0 with the rig (``seq.T_cam0_cam1``, ``seq.camera_sequence(1)``);
``Sequence.open(SEQ / "cam1")`` opens camera 1 alone.

Reading: :meth:`Sequence.open` reads the folder as stored. Opened as a dataset (:func:`open_bslam`, what
``bslam vo`` and :func:`bslam.datasets.open_sequence` do), frames rendered through a lens are undistorted onto
the pinhole camera ``crop`` at their size (:func:`bslam.datasets.lens.rectified_camera`; what the
``camera.txt`` bslam writes for the lens says) and a lens with all coefficients zero is a pinhole camera.
:class:`DatasetSequence` is the :class:`Sequence` every dataset reader returns when its frames are undistorted
on load or stored elsewhere than ``frames/`` (another layout, a zip).
"""

from __future__ import annotations

import dataclasses
import json
import zipfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from bslam.camera import Camera
from bslam.datasets.common import DatasetFormat
from bslam.datasets.images import decode_image, read_png
from bslam.datasets.lens import FovLens, lens_is_pinhole, rectified_camera, undistort_maps
from bslam.errors import FileFormatError, InputError
from bslam.fsutil import atomic_write_bytes, atomic_write_json, atomic_write_text
from bslam.trajectory import Trajectory, read_tum, write_tum

__all__ = [
    "FRAMES_DIR",
    "OUTPUT_DIRS",
    "CAM1_DIR",
    "RIG_FILE",
    "write_rig",
    "read_rig",
    "write_array",
    "frame_name",
    "Sequence",
    "write_times",
    "read_times",
    "write_sequence_header",
    "DatasetSequence",
    "match_bslam",
    "open_bslam",
    "as_sequence",
    "camera1_sequence",
    "write_tum_ground_truth",
    "FORMAT",
]

FRAMES_DIR = "frames"
#: optional dense outputs -> their folder and file suffix
OUTPUT_DIRS = {"depth": ("depth", ".npy"), "normals": ("normals", ".npy"), "flow": ("flow", ".npy"),
               "flow_valid": ("flow_valid", ".png")}
CAM1_DIR = "cam1"
RIG_FILE = "rig.json"


def write_array(path, arr: np.ndarray) -> Path:
    """Write one array as ``.npy`` (atomically)."""
    import io

    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return atomic_write_bytes(path, buf.getvalue())


def _read_npy(path, shape: tuple, what: str) -> np.ndarray:
    path = Path(path)
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise FileFormatError(f"cannot read {what}: {e}", path) from None
    if a.dtype != np.float32 or a.shape != shape:
        raise FileFormatError(f"{what} must be float32 {shape}, got {a.dtype} {a.shape}", path)
    return a


def write_rig(path, T_cam0_cam1) -> Path:
    """Write ``rig.json`` (see the module docstring)."""
    T = np.asarray(T_cam0_cam1, dtype=np.float64)
    return atomic_write_json(path, {"cameras": ["cam0", CAM1_DIR], "T_cam0_cam1": T.tolist(),
                                    "baseline_m": float(np.linalg.norm(T[:3, 3])),
                                    "definition": "p_cam0 = T_cam0_cam1 @ p_cam1 (CV camera axes, metres)"})


def read_rig(path) -> np.ndarray:
    """``T_cam0_cam1`` (4,4) from ``rig.json``."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
        T = np.array(d["T_cam0_cam1"], dtype=np.float64)
    except OSError as e:
        raise FileFormatError(f"cannot read: {e.strerror}", path) from e
    except json.JSONDecodeError as e:
        raise FileFormatError(f"invalid JSON: {e.msg}", path, e.lineno) from None
    except (KeyError, TypeError, ValueError):
        raise FileFormatError("expected a 4x4 'T_cam0_cam1'", path) from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise FileFormatError(f"T_cam0_cam1 must be a finite 4x4 matrix, got shape {T.shape}", path)
    return T


def frame_name(i: int) -> str:
    """File stem of frame ``i``: six digits, zero padded (sorts lexicographically, as DSO reads)."""
    return f"{i:06d}"


def write_times(path, t_s, exposure_ms=None, ids=None) -> Path:
    """Write ``times.txt``: ``id t_s [exposure_ms]`` per line, LF endings."""
    t_s = np.asarray(t_s, dtype=np.float64)
    ids = [frame_name(i) for i in range(len(t_s))] if ids is None else list(ids)
    lines = []
    for k, t in enumerate(t_s):
        if exposure_ms is None:
            lines.append(f"{ids[k]} {t:.9f}")
        else:
            lines.append(f"{ids[k]} {t:.9f} {float(exposure_ms[k]):.6f}")
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_times(path) -> tuple[list[str], np.ndarray, np.ndarray | None]:
    """Read ``times.txt`` -> ``(ids, t_s (N,), exposure_ms (N,) or None)``."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise FileFormatError(f"cannot read: {e.strerror}", path) from e
    ids, ts, ex = [], [], []
    ncols = None
    for ln, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) not in (2, 3):
            raise FileFormatError(f"expected 'id t_s [exposure_ms]', got {len(parts)} fields", path, ln)
        if ncols is None:
            ncols = len(parts)
        elif len(parts) != ncols:
            raise FileFormatError(f"inconsistent column count ({len(parts)} vs {ncols})", path, ln)
        try:
            ts.append(float(parts[1]))
            if len(parts) == 3:
                ex.append(float(parts[2]))
        except ValueError:
            raise FileFormatError(f"not a number in {line!r}", path, ln) from None
        ids.append(parts[0])
    if not ids:
        raise FileFormatError("no frames listed", path)
    t = np.array(ts)
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise FileFormatError("timestamps must be finite and strictly increasing", path)
    return ids, t, (np.array(ex) if ncols == 3 else None)


def write_sequence_header(seq_dir, camera: Camera, ground_truth: Trajectory, meta: dict,
                          exposure_ms=None) -> Path:
    """Write everything except the frames: metadata, times, intrinsics and ground truth.

    ``meta.json`` comes first: it says whose folder this is before any other file is there, so a writer of the
    same sequence that starts meanwhile (another chunk of a study's render, in another process) finds a bslam
    sequence with its settings, not a folder of unknown files."""
    seq_dir = Path(seq_dir)
    seq_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(seq_dir / "meta.json", meta)
    (seq_dir / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
    write_times(seq_dir / "times.txt", ground_truth.t_s, exposure_ms)
    atomic_write_json(seq_dir / "camera.json", camera.to_dict())
    try:
        atomic_write_text(seq_dir / "camera.txt", camera.dso_camera_txt())
    except InputError:  # a lens DSO's camera.txt cannot describe (radtan with k3): no camera.txt
        (seq_dir / "camera.txt").unlink(missing_ok=True)
    write_tum(seq_dir / "ground_truth.tum", ground_truth)
    return seq_dir


@dataclass
class Sequence:
    """A sequence folder opened for reading (see the module docstring for the layout)."""

    root: Path
    ids: list[str]
    t_s: np.ndarray
    camera: Camera
    exposure_ms: np.ndarray | None = None
    ground_truth: Trajectory | None = None
    meta: dict = field(default_factory=dict)

    @classmethod
    def open(cls, seq_dir, require_frames: bool = True) -> Sequence:
        root = Path(seq_dir)
        if not root.is_dir():
            raise FileFormatError("sequence folder does not exist", root)
        ids, t, ex = read_times(root / "times.txt")
        cam_path = root / "camera.json"
        try:
            cam = Camera.from_dict(json.loads(cam_path.read_text()), str(cam_path))
        except OSError as e:
            raise FileFormatError(f"cannot read: {e.strerror}", cam_path) from e
        except json.JSONDecodeError as e:
            raise FileFormatError(f"invalid JSON: {e.msg}", cam_path, e.lineno) from None
        gt = read_tum(root / "ground_truth.tum", name="ground_truth") if (root / "ground_truth.tum").exists() else None
        if gt is not None and len(gt) != len(ids):
            raise FileFormatError(f"{len(gt)} ground-truth poses but {len(ids)} frames in times.txt",
                                  root / "ground_truth.tum")
        meta = {}
        if (root / "meta.json").exists():
            try:
                meta = json.loads((root / "meta.json").read_text())
            except json.JSONDecodeError as e:
                raise FileFormatError(f"invalid JSON: {e.msg}", root / "meta.json", e.lineno) from None
        seq = cls(root, ids, t, cam, ex, gt, meta)
        if require_frames:
            missing = [p for p in seq.frame_paths() if not p.exists()]
            if missing:
                raise FileFormatError(f"{len(missing)} of {len(ids)} frames missing (first: {missing[0].name}); "
                                      "the render is incomplete - rerun it to resume", root)
        return seq

    def __len__(self) -> int:
        return len(self.ids)

    def frame_path(self, k: int) -> Path:
        return self.root / FRAMES_DIR / f"{self.ids[k]}.png"

    def frame_paths(self) -> list[Path]:
        return [self.frame_path(k) for k in range(len(self))]

    def load_frame(self, k: int, gray: bool = True) -> np.ndarray:
        """Frame ``k`` as uint8 ``(H,W)`` (gray) or ``(H,W,3)`` RGB."""
        img = read_png(self.frame_path(k), gray=gray)
        if img.shape[:2] != (self.camera.height, self.camera.width):
            raise FileFormatError(f"image is {img.shape[1]}x{img.shape[0]}, camera.json says "
                                  f"{self.camera.width}x{self.camera.height}", self.frame_path(k))
        return img

    # ---- optional dense ground truth and the stereo rig (module docstring)
    def output_path(self, kind: str, k: int) -> Path:
        """Path of frame ``k``'s ``kind`` output (a key of :data:`OUTPUT_DIRS`)."""
        folder, ext = OUTPUT_DIRS[kind]
        return self.root / folder / f"{self.ids[k]}{ext}"

    def has_output(self, kind: str, k: int = 0) -> bool:
        return self.output_path(kind, k).exists()

    def load_depth(self, k: int, z: bool = False) -> np.ndarray:
        """Frame ``k``'s range image float32 (H, W) [m] (0: no surface); ``z=True``: z-depth instead."""
        cam = self.camera
        d = _read_npy(self.output_path("depth", k), (cam.height, cam.width), "depth")
        return (d * cam.pixel_rays()[..., 2]).astype(np.float32) if z else d

    def load_normals(self, k: int) -> np.ndarray:
        """Frame ``k``'s camera-frame unit normals float32 (H, W, 3) (0: no surface)."""
        return _read_npy(self.output_path("normals", k), (self.camera.height, self.camera.width, 3), "normals")

    def load_flow(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Forward flow of frame ``k`` to ``k+1``: ``(flow float32 (H, W, 2) [px], valid bool (H, W))``."""
        cam = self.camera
        flow = _read_npy(self.output_path("flow", k), (cam.height, cam.width, 2), "flow")
        valid = read_png(self.output_path("flow_valid", k)) > 127
        if valid.shape != (cam.height, cam.width):
            raise FileFormatError(f"flow_valid is {valid.shape}, expected {(cam.height, cam.width)}",
                                  self.output_path("flow_valid", k))
        return flow, valid

    @property
    def T_cam0_cam1(self) -> np.ndarray | None:
        """The stereo extrinsic (``rig.json``), or ``None`` for a mono sequence."""
        p = self.root / RIG_FILE
        return read_rig(p) if p.exists() else None

    def camera_sequence(self, i: int) -> Sequence:
        """Camera ``i`` of the rig as a :class:`Sequence` (0: this one, 1: ``cam1/``)."""
        if i == 0:
            return self
        if i != 1 or self.T_cam0_cam1 is None:
            raise FileFormatError(f"no camera {i} in this sequence (rig.json lists cam0, cam1)", self.root)
        return Sequence.open(self.root / CAM1_DIR)

    # ---- stored images vs the frames load_frame returns (a dataset reader may undistort: bslam.datasets)
    @property
    def frames_as_stored(self) -> bool:
        """True when :meth:`load_frame` returns each image file's pixels unchanged (so a file may be copied)."""
        return True

    @property
    def stored_size(self) -> tuple[int, int]:
        """``(W, H)`` of the stored image files (= the camera's size unless a reader undistorts them)."""
        return self.camera.width, self.camera.height

    def rectify(self, image) -> np.ndarray:
        """An image on the stored files' pixel grid (e.g. the vignette) on :meth:`load_frame`'s grid (a copy here)."""
        return np.array(image)

    @property
    def pcalib_path(self) -> Path | None:
        p = self.root / "pcalib.txt"
        return p if p.exists() else None

    @property
    def vignette_path(self) -> Path | None:
        p = self.root / "vignette.png"
        return p if p.exists() else None


# ----------------------------------------------------------------------------- the Sequence of a dataset reader

@dataclass
class DatasetSequence(Sequence):
    """A sequence read from a dataset layout (see the module docstring).

    ``image_files[k]`` is frame ``k``'s stored image (a member name when ``archive`` is a zip);
    ``lens`` the stored images' camera (:class:`Camera` with a lens model, or :class:`FovLens`) when
    ``load_frame`` undistorts them onto the pinhole ``camera``.
    """

    layout: str = ""
    image_files: list = field(default_factory=list)
    archive: Path | None = None
    lens: Camera | FovLens | None = None
    pcalib_file: Path | None = None
    vignette_file: Path | None = None

    @cached_property
    def _maps(self):
        return undistort_maps(self.lens, self.camera) if self.lens is not None else None

    @property
    def frames_as_stored(self) -> bool:
        return self.lens is None and self.archive is None

    def keeping_lens(self) -> DatasetSequence:
        """This sequence with its frames as stored and the lens on ``camera``, where :class:`Camera` has the lens
        model (for exports, whose formats carry a lens); unchanged otherwise (no lens, or a FOV lens)."""
        return dataclasses.replace(self, camera=self.lens, lens=None) if isinstance(self.lens, Camera) else self

    @property
    def stored_size(self) -> tuple[int, int]:
        c = self.lens if self.lens is not None else self.camera
        return c.width, c.height

    def frame_path(self, k: int) -> Path:
        """The file holding frame ``k`` (the zip for an archive)."""
        return self.archive if self.archive is not None else Path(self.image_files[k])

    def _read_stored(self, k: int, gray) -> np.ndarray:
        if self.archive is None:
            return read_png(self.image_files[k], gray=gray)
        name = self.image_files[k]
        try:
            with zipfile.ZipFile(self.archive) as z:
                data = z.read(name)
        except (OSError, KeyError, zipfile.BadZipFile) as e:
            raise FileFormatError(f"cannot read member {name!r}: {e}", self.archive) from None
        return decode_image(data, gray=gray, source=f"{self.archive}:{name}")

    def rectify(self, image) -> np.ndarray:
        """An image on the stored frames' pixel grid moved onto :attr:`camera`'s grid (bilinear)."""
        import cv2

        img = np.asarray(image)
        if self._maps is None:
            return np.array(img)
        border = cv2.BORDER_REPLICATE if img.dtype.kind == "f" else cv2.BORDER_CONSTANT
        return cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=border, borderValue=0)

    def load_frame(self, k: int, gray: bool = True) -> np.ndarray:
        img = self._read_stored(k, gray)
        W, H = self.stored_size
        if img.shape[:2] != (H, W):
            raise FileFormatError(f"image is {img.shape[1]}x{img.shape[0]}, the calibration says {W}x{H}",
                                  self.frame_path(k) if self.archive is None else f"{self.archive}:{self.image_files[k]}")
        return self.rectify(img) if self.lens is not None else img

    @property
    def pcalib_path(self) -> Path | None:
        return self.pcalib_file

    @property
    def vignette_path(self) -> Path | None:
        return self.vignette_file


# ----------------------------------------------------------------------------- opened as a dataset

#: what a bslam sequence folder holds (named in detection errors)
WANTS = f"times.txt + camera.json + {FRAMES_DIR}/"


def match_bslam(p: Path) -> bool:
    """``p`` holds a bslam sequence: ``times.txt``, ``camera.json`` and ``frames/``."""
    return (p / "times.txt").is_file() and (p / "camera.json").is_file() and (p / FRAMES_DIR).is_dir()


def open_bslam(root, keep_lens: bool = False) -> Sequence:
    """A bslam sequence folder opened as a dataset (module docstring): frames through a lens undistorted (``crop``)
    onto a pinhole camera, or with ``keep_lens`` as stored (the lens on ``camera``; for exports)."""
    root = Path(root)
    seq = Sequence.open(root)
    if lens_is_pinhole(seq.camera):  # (a lens model with all coefficients zero is a pinhole)
        return seq if seq.camera.is_pinhole else dataclasses.replace(seq, camera=seq.camera.pinhole())
    lens = seq.camera  # rendered through a lens: undistorted like the camera.txt bslam writes for it says (crop)
    # (with keep_lens too: a lens that cannot be undistorted inside the image is refused either way)
    out = rectified_camera(lens, "crop", lens.width, lens.height, root / "camera.json")
    if keep_lens:
        return seq
    meta = {**seq.meta, "dataset": {"layout": "bslam", "lens": lens.to_dict()}}
    return DatasetSequence(root, seq.ids, seq.t_s, out, seq.exposure_ms, seq.ground_truth, meta, layout="bslam",
                           image_files=seq.frame_paths(), lens=lens, pcalib_file=seq.pcalib_path,
                           vignette_file=seq.vignette_path)


def as_sequence(seq) -> Sequence:
    """``seq`` itself when it is an open :class:`Sequence` (any layout), else the bslam sequence folder ``seq`` opened
    as exports read it (:func:`open_bslam` with ``keep_lens``). Other layouts: open them first with
    :func:`bslam.datasets.open_sequence` (``keep_lens=True``)."""
    if isinstance(seq, Sequence):
        return seq
    p = Path(seq)
    if not p.is_dir():
        raise FileFormatError("sequence folder does not exist", p)
    if not match_bslam(p):
        raise FileFormatError(f"not a bslam sequence folder (looked for {WANTS}); open a folder of another layout "
                              "with bslam.datasets.open_sequence(path, keep_lens=True) and pass the sequence", p)
    return open_bslam(p, keep_lens=True)


def camera1_sequence(seq: Sequence) -> Sequence:
    """Camera 1 of a stereo sequence, opened as camera 0 is for an export (:func:`as_sequence`: a lens stays)."""
    return as_sequence(Path(seq.root) / CAM1_DIR)


def write_tum_ground_truth(seq, path) -> Path | None:
    """The sequence's ground truth as a TUM file at ``path`` (``None`` when it has none)."""
    seq = as_sequence(seq)
    if seq.ground_truth is None:
        return None
    return write_tum(path, seq.ground_truth)


FORMAT = DatasetFormat("bslam", "bslam render", wants=WANTS, match=match_bslam, open=open_bslam)
