"""DSO photometric calibration files: ``pcalib.txt`` (inverse response) and ``vignette.png``.

Formats, as upstream DSO reads them:

* ``pcalib.txt``: line 1 holds at least 256 strictly increasing numbers, the inverse camera
  response ``G^{-1}(k)`` mapping 8-bit image value ``k`` to (relative) irradiance. We write 256
  values on DSO's 0..255 scale, ``G^{-1}(k) = 255 f^{-1}(k/255)`` (``f`` the normalised response of
  :mod:`bslam.effects.photometric`), one line, LF ending.
* ``vignette.png``: a gray 8- or 16-bit image at the input image size holding the relative
  attenuation ``V(x)``; we write 16-bit, ``round(65535 V)``, with ``V = 1`` at the principal point.
* exposure times [ms] are the third column of ``times.txt`` (:func:`bslam.datasets.bslam_layout.write_times`).

With these, the photometrically corrected irradiance of pixel ``x`` of a frame with exposure ``t``
is ``B(x) = G^{-1}(I(x)) / (V(x) t)`` (DSO's model; gain folds into ``t`` as ``t g``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from bslam.errors import FileFormatError, InputError
from bslam.fsutil import atomic_write_bytes, atomic_write_text

__all__ = [
    "write_pcalib",
    "read_pcalib",
    "write_vignette",
    "read_vignette",
    "read_photometric_calibration",
    "irradiance_from_image",
]


def _check_increasing(g: np.ndarray, where, path=None) -> None:
    if g.ndim != 1 or g.size < 256:
        raise FileFormatError(f"{where}: need at least 256 values, got {g.size}", path, 1 if path else None)
    if not np.all(np.isfinite(g)):
        bad = int(np.flatnonzero(~np.isfinite(g))[0])
        raise FileFormatError(f"{where}: value {bad} is not finite", path, 1 if path else None)
    d = np.diff(g)
    if np.any(d <= 0):
        bad = int(np.flatnonzero(d <= 0)[0]) + 1
        raise FileFormatError(f"{where}: values must be strictly increasing; value {bad} ({g[bad]:.9g}) "
                              f"<= value {bad - 1} ({g[bad - 1]:.9g})", path, 1 if path else None)


def write_pcalib(path, inverse_response) -> Path:
    """Write ``pcalib.txt``: the (N >= 256,) strictly increasing inverse response on one line."""
    g = np.asarray(inverse_response, dtype=np.float64)
    _check_increasing(g, "inverse response", None)
    return atomic_write_text(path, " ".join(f"{v:.9g}" for v in g) + "\n")


def read_pcalib(path) -> np.ndarray:
    """Read ``pcalib.txt`` -> float64 ``(N,)`` inverse response (N >= 256; 256 for files bslam writes).

    Only line 1 is read (as DSO does). Raises :class:`FileFormatError` naming the file for a missing
    file, non-numbers, fewer than 256 values or values that do not increase.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise FileFormatError(f"cannot read: {e.strerror}", path) from e
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise FileFormatError("empty file (expected >= 256 numbers on line 1)", path, 1)
    try:
        g = np.array([float(x) for x in lines[0].split()], dtype=np.float64)
    except ValueError as e:
        raise FileFormatError(f"not a number: {e}", path, 1) from None
    _check_increasing(g, "pcalib", path)
    return g


def write_vignette(path, vignette) -> Path:
    """Write ``vignette.png`` as 16-bit gray: ``round(65535 V)``; ``V`` is (H, W) in (0, 1]."""
    import cv2

    v = np.asarray(vignette, dtype=np.float64)
    if v.ndim != 2:
        raise InputError(f"vignette must be (H, W), got shape {v.shape}")
    if not np.all(np.isfinite(v)) or v.min() <= 0 or v.max() > 1 + 1e-9:
        raise InputError(f"vignette values must be in (0, 1], got [{np.nanmin(v):.6g}, {np.nanmax(v):.6g}]")
    img = np.round(np.clip(v, 0.0, 1.0) * 65535.0).astype(np.uint16)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise FileFormatError("PNG encoding failed", path)
    return atomic_write_bytes(path, buf.tobytes())


def read_vignette(path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read ``vignette.png`` (8- or 16-bit gray) -> float64 ``(H, W)`` in [0, 1] (value / 255 or / 65535).

    ``shape=(H, W)``, if given, must match (DSO needs the vignette at the input image size).
    """
    import cv2

    path = Path(path)
    if not path.exists():
        raise FileFormatError("file does not exist", path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileFormatError("cannot read image (corrupt or not an image)", path)
    if img.ndim == 3:
        raise FileFormatError(f"vignette must be a gray image, got {img.shape[2]} channels", path)
    if img.dtype == np.uint8:
        v = img.astype(np.float64) / 255.0
    elif img.dtype == np.uint16:
        v = img.astype(np.float64) / 65535.0
    else:
        raise FileFormatError(f"vignette must be 8- or 16-bit, got {img.dtype}", path)
    if shape is not None and tuple(v.shape) != tuple(shape):
        raise FileFormatError(f"vignette is {v.shape[1]}x{v.shape[0]}, images are {shape[1]}x{shape[0]}", path)
    if v.max() <= 0:
        raise FileFormatError("vignette is all zero", path)
    return v


def read_photometric_calibration(seq_dir) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(inverse_response (N,), vignette (H, W), exposure_ms (F,) or None)`` of a sequence folder.

    Reads ``pcalib.txt``, ``vignette.png`` (checked against ``camera.json``'s size) and the third
    column of ``times.txt``.
    """
    import json

    from bslam.datasets.bslam_layout import read_times

    root = Path(seq_dir)
    g = read_pcalib(root / "pcalib.txt")
    shape = None
    cam_path = root / "camera.json"
    if cam_path.exists():
        try:
            cam = json.loads(cam_path.read_text())
            shape = (int(cam["height"]), int(cam["width"]))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise FileFormatError(f"cannot read image size: {e}", cam_path) from None
    v = read_vignette(root / "vignette.png", shape)
    _, _, exposure = read_times(root / "times.txt")
    return g, v, exposure


def irradiance_from_image(image_u8, inverse_response, vignette=None, exposure_ms: float | None = None) -> np.ndarray:
    """Undo the photometric model: ``B(x) = G^{-1}(I(x)) / (V(x) t)`` as float32 (H, W[, 3]).

    ``inverse_response`` is the (N >= 256,) table of ``pcalib.txt`` (a table longer than 256 is
    indexed at ``k (N-1)/255``); ``vignette`` (H, W) in (0, 1] or None; ``exposure_ms`` the frame's
    exposure (times gain) or None (then ``t = 1``). Vignette values below 1e-3 are clamped.
    """
    img = np.asarray(image_u8)
    if img.dtype != np.uint8:
        raise InputError(f"image must be uint8, got {img.dtype}")
    g = np.asarray(inverse_response, dtype=np.float64)
    if g.size != 256:
        g = np.interp(np.arange(256) * (g.size - 1) / 255.0, np.arange(g.size), g)
    out = g.astype(np.float32)[img]
    if vignette is not None:
        v = np.asarray(vignette, dtype=np.float32)
        if v.shape != img.shape[:2]:
            raise InputError(f"vignette shape {v.shape} does not match image {img.shape[:2]}")
        v = np.maximum(v, np.float32(1e-3))
        out = out / (v[..., None] if out.ndim == 3 else v)
    if exposure_ms is not None:
        if not (math.isfinite(exposure_ms) and exposure_ms > 0):
            raise InputError(f"exposure_ms must be finite and > 0, got {exposure_ms}")
        out = out / np.float32(exposure_ms)
    return out
