"""TUM monoVO / DSO dataset layout: its reader and its writer (and DSO's ``camera.txt``, ``pcalib.txt``).

Layout (``SEQ`` read, ``OUT`` written)::

    images/000000.png ...   8-bit grey, zero-padded names (DSO reads every entry, sorted; readers take any
                            image suffix); or images.zip (``images='zip'``; needs DSO built with libzip)
    times.txt               "id t_s [exposure_ms]"; DSO reads it from the parent of files=
    camera.txt              "Pinhole fx fy cx cy 0" / "W H" / "none" / "W H" (LF only; pixel (0,0) centre at 0);
                            at a size DSO's pyramid cannot take, lines 3-4 name the window DSO takes
                            (:func:`dso_camera_txt`, :func:`dso_output_crop`)
    pcalib.txt              photometric model: >= 256 increasing values of the inverse response (optional)
    vignette.png            photometric model: vignetting map at input size (optional)
    ground_truth.tum        ground truth (TUM, camera-to-world; read also as TUM's groundtruth.txt)

Reading (:func:`open_tum_mono`). Pixel centres: DSO's absolute values put pixel (0,0)'s centre at (0,0)
(``cx = value + 0.5``, :func:`bslam.datasets.lens.camera_from_cv`); relative values (``cx < 1 and cy < 1``) are
fractions of the image size in bslam's own convention (``cx = value * W``). ``camera.txt`` line 1
``Pinhole fx fy cx cy 0``, ``RadTan fx fy cx cy k1 k2 p1 p2`` (OpenCV's radial-tangential), ``FOV fx fy cx cy
omega`` (five bare numbers are FOV too, as in DSO), ``EquiDistant``/``KannalaBrandt fx fy cx cy k1 k2 k3 k4``
(OpenCV's fisheye); line 3 ``none``/``crop``/``full`` or ``fx fy cx cy 0`` relative to the output size, line 4 the
output size. Frames of a distorted camera are undistorted onto that pinhole camera
(:mod:`bslam.datasets.lens`); the vignette is moved onto the undistorted grid with the frames' map. TUM ground
truth files are camera-to-world and read as given: their world is the file's own (bslam's exports write bslam's
Z-up world; a foreign file's world is whatever its source used, not levelled or checked here), sampled at the
frame times (:func:`bslam.datasets.common.gt_at_frames`).

Writing (:func:`write_tum_mono`, :func:`write_dso_dataset`: the same without ``ground_truth.tum``, what the
upstream DSO adapter runs on). Images already exported (and not older than their source) are skipped, so an
interrupted export resumes; every file is written atomically.
"""

from __future__ import annotations

import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bslam.camera import Camera
from bslam.datasets.bslam_layout import (
    DatasetSequence,
    as_sequence,
    read_times,
    write_times,
    write_tum_ground_truth,
)
from bslam.datasets.common import DatasetFormat, gt_at_frames, parse_floats, parse_size
from bslam.datasets.images import (
    IMAGE_SUFFIXES,
    export_names,
    image_list,
    read_png,
    write_frame_png,
    write_image_folder,
    write_image_zip,
)
from bslam.datasets.lens import FovLens, camera_from_cv, lens_is_pinhole, pinhole_part, rectified_camera
from bslam.errors import FileFormatError, InputError
from bslam.fsutil import atomic_write_bytes, atomic_write_text
from bslam.trajectory import Trajectory, read_tum

__all__ = [
    "parse_dso_camera_txt",
    "open_tum_mono",
    "dso_camera_txt",
    "dso_output_crop",
    "dso_pyramid_levels",
    "DSO_PYR_LEVELS",
    "DSO_MIN_LEVELS",
    "DSO_MAX_LEVELS",
    "read_pcalib",
    "format_pcalib",
    "check_vignette",
    "DsoDataset",
    "write_dso_dataset",
    "write_tum_mono",
    "FORMAT",
]


# ----------------------------------------------------------------------------- reading

_DSO_NAMES = {"pinhole": ("pinhole", 5), "radtan": ("radtan", 8), "fov": ("fov", 5), "equidistant": ("equidistant", 8),
              "kannalabrandt": ("equidistant", 8)}


def parse_dso_camera_txt(path) -> tuple[Camera | FovLens, Camera]:
    """Read DSO's ``camera.txt`` -> ``(lens of the stored images, pinhole camera of the output frames)``.

    Line 1: model and parameters (absolute pixels with pixel (0,0) centred at 0, or relative when
    ``cx < 1 and cy < 1``); line 2: ``W H`` of the stored images; line 3 (optional, default ``none``):
    ``none`` / ``crop`` / ``full`` / relative ``fx fy cx cy 0``; line 4 (optional): output ``W H``.
    """
    path = Path(path)
    try:
        raw = path.read_bytes().decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise FileFormatError(f"cannot read: {getattr(e, 'strerror', None) or e}", path) from e
    lines = [ln.strip() for ln in raw.splitlines()]
    while lines and not lines[-1]:
        lines.pop()
    if len(lines) < 2:
        raise FileFormatError("needs at least 2 lines: the camera model and the image size 'W H'", path)
    first = lines[0].split()
    if first and not re.fullmatch(r"[-+.\deE]+", first[0]):
        key = first[0].lower()
        if key not in _DSO_NAMES:
            raise FileFormatError(f"unknown camera model {first[0]!r} (Pinhole, RadTan, FOV, EquiDistant, "
                                  "KannalaBrandt)", path, 1)
        model, n = _DSO_NAMES[key]
        vals = parse_floats(" ".join(first[1:]), path, 1, first[0])
    else:
        model, n = "fov", 5  # DSO: five bare numbers are the FOV (ATAN) model
        vals = parse_floats(lines[0], path, 1, "camera")
    if len(vals) != n:
        raise FileFormatError(f"model {model!r} needs {n} values 'fx fy cx cy ...', got {len(vals)}", path, 1)
    W, H = parse_size(lines[1], path, 2)
    fx, fy, cx, cy = vals[:4]
    try:
        if cx < 1 and cy < 1:  # relative: fractions of the size, continuous pixel convention
            cam = Camera(W, H, fx * W, fy * H, cx * W, cy * H)
        else:
            cam = camera_from_cv(W, H, fx, fy, cx, cy)
        coeffs = vals[4:]
        if model == "pinhole" or model == "fov" and coeffs[0] == 0.0:
            lens = cam
        elif model == "fov":
            lens = FovLens(cam, coeffs[0])
        else:
            lens = Camera(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, model, tuple(coeffs))
    except InputError as e:
        raise FileFormatError(str(e), path, 1) from None
    mode = lines[2] if len(lines) > 2 and lines[2] else "none"
    Wo, Ho = parse_size(lines[3], path, 4) if len(lines) > 3 and lines[3] else (W, H)
    if mode in ("none", "crop", "full"):
        out = rectified_camera(lens, mode, Wo, Ho, path)
    else:
        o = parse_floats(mode, path, 3, "output calibration")
        if len(o) != 5:
            raise FileFormatError(f"line 3 must be none, crop, full or 'fx fy cx cy 0', got {mode!r}", path, 3)
        try:
            out = Camera(Wo, Ho, o[0] * Wo, o[1] * Ho, o[2] * Wo, o[3] * Ho)
        except InputError as e:
            raise FileFormatError(str(e), path, 3) from None
    return lens, out


def _tum_gt(root: Path, t_s) -> tuple[Trajectory | None, Path | None]:
    for name in ("ground_truth.tum", "groundtruth.txt"):
        p = root / name
        if p.is_file():
            return gt_at_frames(read_tum(p, name="ground_truth"), t_s, p), p
    return None, None


def open_tum_mono(root, keep_lens: bool = False) -> DatasetSequence:
    """Read a TUM-mono / DSO folder (module docstring); ``keep_lens``: frames as stored, the lens on ``camera``."""
    root = Path(root)
    ids, t, ex = read_times(root / "times.txt")
    lens, out = parse_dso_camera_txt(root / "camera.txt")
    archive = None
    if (root / "images").is_dir():
        files = image_list(root / "images")
        where = root / "images"
    else:
        archive = root / "images.zip"
        try:
            with zipfile.ZipFile(archive) as z:
                files = sorted(n for n in z.namelist() if Path(n).suffix.lower() in IMAGE_SUFFIXES)
        except (OSError, zipfile.BadZipFile) as e:
            raise FileFormatError(f"cannot read the zip: {e}", archive) from None
        where = archive
    if len(files) != len(ids):
        raise FileFormatError(f"{len(files)} images but {len(ids)} frames in times.txt (frame k is the k-th "
                              "image in name order, as DSO reads it)", where)
    pcal = root / "pcalib.txt" if (root / "pcalib.txt").is_file() else None
    vig = root / "vignette.png" if (root / "vignette.png").is_file() else None
    gt, gt_path = _tum_gt(root, t)
    needs_rect = not (lens_is_pinhole(lens) and pinhole_part(lens) == out)
    meta = {"dataset": {"layout": "tum-mono", "lens": lens.to_dict(), "camera_txt": (root / "camera.txt").read_text(),
                        "ground_truth": str(gt_path) if gt_path else None}}
    seq = DatasetSequence(root, ids, t, out, ex, gt, meta, layout="tum-mono", image_files=files, archive=archive,
                          lens=lens if needs_rect else None, pcalib_file=pcal, vignette_file=vig)
    return seq.keeping_lens() if keep_lens else seq


# ----------------------------------------------------------------------------- writing

#: DSO's ``PYR_LEVELS`` (its ``util/settings.h``)
DSO_PYR_LEVELS = 6
#: the fewest levels DSO runs with (its pixel selector reads levels 1 and 2), the most its tracker takes
DSO_MIN_LEVELS, DSO_MAX_LEVELS = 3, 5


def dso_pyramid_levels(width: int, height: int) -> int:
    """Levels of upstream DSO's image pyramid for a ``width x height`` output image.

    DSO halves the image while both sides are even and the current level has more than 5000 pixels,
    up to :data:`DSO_PYR_LEVELS` levels (level 0 is the image itself).
    """
    w, h, n = int(width), int(height), 1
    while w % 2 == 0 and h % 2 == 0 and w * h > 5000 and n < DSO_PYR_LEVELS:
        w //= 2
        h //= 2
        n += 1
    return n


def dso_output_crop(width: int, height: int) -> tuple[int, int, int, int]:
    """The centred pixel window ``(x0, y0, w, h)`` of a ``width x height`` image that upstream DSO takes.

    Among windows at most 31 px smaller per side, those whose pyramid (:func:`dso_pyramid_levels`) has
    :data:`DSO_MIN_LEVELS` to :data:`DSO_MAX_LEVELS` levels qualify; the one with the most levels, then
    the most pixels, then the most even trim is chosen (``x0 = (width - w) // 2``, same for ``y0``). An
    accepted size comes back whole: 640x480 -> (0, 0, 640, 480); KITTI's 1226x370 -> (5, 1, 1216, 368).
    Raises :class:`InputError` when no window qualifies (images of about 20000 pixels or fewer).
    """
    W, H = int(width), int(height)
    if W <= 0 or H <= 0:
        raise InputError(f"image size must be positive, got {width}x{height}")
    best = None
    for dh in range(min(32, H)):
        for dw in range(min(32, W)):
            w, h = W - dw, H - dh
            levels = dso_pyramid_levels(w, h)
            if not DSO_MIN_LEVELS <= levels <= DSO_MAX_LEVELS:
                continue
            key = (levels, w * h, -abs(dw - dh))
            if best is None or key > best[0]:
                best = (key, w, h)
    if best is None:
        raise InputError(f"images of {W}x{H} px are too small for upstream DSO: its image pyramid needs at least "
                         f"{DSO_MIN_LEVELS} levels (sides halved while even and above 5000 px per level; it "
                         f"crashes otherwise), i.e. about 20000 px or more")
    _, w, h = best
    return (W - w) // 2, (H - h) // 2, w, h


def dso_camera_txt(camera: Camera, whole: bool = True) -> str:
    """DSO ``camera.txt`` for ``camera`` (absolute pixels; DSO's principal point is ``cx - 0.5``).

    DSO takes values as relative to the image size when both principal-point values are below 1,
    so a principal point that close to the corner cannot be written in this form: raises
    :class:`InputError`.

    ``whole``: the images are stored at ``camera``'s size, whatever it is; when that size is one upstream DSO
    cannot take (its pyramid, :func:`dso_output_crop`: KITTI's 1226x370 crashes it), lines 3-4 ask DSO for the
    window :func:`dso_output_crop` chooses: a pinhole camera gets that window's own intrinsics (relative to the
    output size, so DSO's rectifier crops at whole-pixel offsets), a distorted one ``crop`` at the window's
    size. Images too small for DSO at any size keep their own size (DSO cannot run on them at all).
    """
    K = camera.K()
    if K[0, 2] < 1.0 and K[1, 2] < 1.0:
        raise InputError(f"camera principal point ({K[0, 2]}, {K[1, 2]}) (DSO convention) is below 1 px on "
                         "both axes: DSO would read it as relative values")
    text = camera.dso_camera_txt()
    if whole:
        try:
            x0, y0, w, h = dso_output_crop(camera.width, camera.height)
        except InputError:
            x0, y0, w, h = 0, 0, camera.width, camera.height
        if (w, h) != (camera.width, camera.height):
            lines = text.split("\n")
            if camera.model == "pinhole":
                c = camera.cropped(x0, y0, w, h)  # DSO: fx = a w, cx - 0.5 = c w - 0.5 (pixel centres at 0)
                lines[2] = f"{c.fx / w:.12g} {c.fy / h:.12g} {c.cx / w:.12g} {c.cy / h:.12g} 0"
            lines[3] = f"{w} {h}"
            text = "\n".join(lines)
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
    seq : an open :class:`~bslam.datasets.bslam_layout.Sequence` (any layout) or a bslam sequence folder
    out_dir : export folder (created)
    images : ``'folder'`` (``OUT/images/``) or ``'zip'`` (``OUT/images.zip``)
    photometric : write ``pcalib.txt`` + ``vignette.png``. ``None``: when the sequence has both;
        ``True``: the sequence must have both (else :class:`InputError`); ``False``: never.
    crop : ``(x0, y0, width, height)`` [px]: write only this pixel window of every frame (and of the
        vignette), with ``camera.txt`` of :meth:`Camera.cropped` (principal point moved by ``-x0, -y0``;
        the camera's poses are unchanged). ``None``: whole frames. A window outside the image raises
        :class:`InputError` before anything is written.
    """
    seq = as_sequence(seq)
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
    names = export_names(len(seq))
    have_photo = seq.pcalib_path is not None and seq.vignette_path is not None
    if photometric is True and not have_photo:
        missing = [n for n, p in (("pcalib.txt", seq.pcalib_path), ("vignette.png", seq.vignette_path)) if p is None]
        raise InputError(f"{seq.root}: photometric calibration requested but {' and '.join(missing)} missing")
    use_photo = have_photo if photometric is None else bool(photometric)
    if images == "folder":
        img_path = write_image_folder(seq, out / "images", names, crop)
        if (out / "images.zip").exists():
            (out / "images.zip").unlink()
    else:
        img_path = write_image_zip(seq, out / "images.zip", names, crop)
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


def write_tum_mono(seq, out_dir, images: str = "folder", photometric: bool | None = None) -> dict[str, Path]:
    """TUM monoVO layout (the DSO dataset layout plus ``ground_truth.tum``)."""
    seq = as_sequence(seq)
    ds = write_dso_dataset(seq, out_dir, images=images, photometric=photometric)
    out = {"images": ds.images, "times": ds.times, "camera": ds.camera}
    if ds.pcalib is not None:
        out["pcalib"] = ds.pcalib
        out["vignette"] = ds.vignette
    gt = write_tum_ground_truth(seq, Path(out_dir) / "ground_truth.tum")
    if gt is not None:
        out["ground_truth"] = gt
    return out


def _match(p: Path) -> bool:
    return (p / "times.txt").is_file() and (p / "camera.txt").is_file() and ((p / "images").is_dir()
                                                                         or (p / "images.zip").is_file())


FORMAT = DatasetFormat("tum-mono", "TUM monoVO / DSO", wants="times.txt + camera.txt + images/ (or images.zip)",
                       match=_match, open=open_tum_mono, write=write_tum_mono, options=frozenset({"images", "photometric"}))
