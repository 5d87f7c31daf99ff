"""On-disk layout of a rendered image sequence (written by ``bslam.render``, read by VO and exporters).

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
Every file is written atomically (:mod:`bslam.fsutil`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bslam.camera import Camera
from bslam.errors import FileFormatError
from bslam.fsutil import atomic_write_bytes, atomic_write_json, atomic_write_text
from bslam.trajectory import Trajectory, read_tum, write_tum

__all__ = [
    "FRAMES_DIR",
    "frame_name",
    "Sequence",
    "write_times",
    "read_times",
    "write_frame_png",
    "read_png",
    "write_sequence_header",
]

FRAMES_DIR = "frames"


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


def write_frame_png(path, img: np.ndarray) -> Path:
    """Encode an 8-bit (H,W) or (H,W,3) RGB image as PNG (deterministic bytes) and write atomically."""
    import cv2

    img = np.asarray(img)
    if img.dtype not in (np.uint8, np.uint16):
        raise FileFormatError(f"frame must be uint8 or uint16, got {img.dtype}", path)
    if img.ndim == 3:
        img = img[..., ::-1]  # RGB -> OpenCV's BGR
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise FileFormatError("PNG encoding failed", path)
    return atomic_write_bytes(path, buf.tobytes())


def read_png(path, gray: bool | None = None) -> np.ndarray:
    """Read a PNG as uint8/uint16; ``gray=True`` converts RGB to grayscale, ``False`` keeps channels (RGB order).

    Alpha is dropped (grey + alpha reads as grey)."""
    import cv2

    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileFormatError("cannot read image (missing or corrupt)", path)
    if img.ndim == 3 and img.shape[2] <= 2:  # grey (+ alpha)
        img = img[..., 0]
    elif img.ndim == 3:
        img = img[..., :3][..., ::-1]
        if gray:
            img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img)


def write_sequence_header(seq_dir, camera: Camera, ground_truth: Trajectory, meta: dict,
                          exposure_ms=None) -> Path:
    """Write everything except the frames: times, intrinsics, ground truth and metadata."""
    seq_dir = Path(seq_dir)
    (seq_dir / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
    write_times(seq_dir / "times.txt", ground_truth.t_s, exposure_ms)
    atomic_write_json(seq_dir / "camera.json", camera.to_dict())
    atomic_write_text(seq_dir / "camera.txt", camera.dso_camera_txt())
    write_tum(seq_dir / "ground_truth.tum", ground_truth)
    atomic_write_json(seq_dir / "meta.json", meta)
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

    @property
    def pcalib_path(self) -> Path | None:
        p = self.root / "pcalib.txt"
        return p if p.exists() else None

    @property
    def vignette_path(self) -> Path | None:
        p = self.root / "vignette.png"
        return p if p.exists() else None
