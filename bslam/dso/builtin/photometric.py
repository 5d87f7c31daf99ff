"""Photometric calibration for the built-in DSO: inverse response, vignetting, exposure.

The paper's model (sec. 2.1): an observed 8-bit value ``I(x) = G(t V(x) B(x))``. With the inverse
response ``G^{-1}`` and the vignette ``V`` known, the corrected image is
``I'(x) = G^{-1}(I(x)) / V(x)`` (= ``t B(x)``, irradiance times exposure); the exposure time ``t``
enters the brightness model ``A = t_t e^{a_t} / (t_h e^{a_h})``.

The files are read here directly (the formats are tiny, and :mod:`bslam.effects` sits on the
same layer as :mod:`bslam.dso`): ``pcalib.txt`` = at least 256 increasing numbers on line 1
(``G^{-1}`` of each 8-bit value); ``vignette.png`` = an 8/16-bit gray image, value / (2^bits - 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bslam.errors import FileFormatError, InputError

__all__ = ["Photometric", "read_inverse_response", "read_vignette_image"]


def read_inverse_response(path) -> np.ndarray:
    """``pcalib.txt`` -> ``(256,)`` float64 lookup table, rescaled so ``G^{-1}(255) = 255``."""
    path = Path(path)
    try:
        line = path.read_text().splitlines()[0]
    except (OSError, IndexError) as e:
        raise FileFormatError(f"cannot read inverse response: {e}", path) from e
    try:
        g = np.array([float(x) for x in line.split()], dtype=np.float64)
    except ValueError as e:
        raise FileFormatError(f"not a number: {e}", path, 1) from None
    if g.size < 256:
        raise FileFormatError(f"expected >= 256 values on line 1, got {g.size}", path, 1)
    if g.size > 256:  # resample a finer table to the 256 8-bit values
        g = np.interp(np.linspace(0, g.size - 1, 256), np.arange(g.size), g)
    if not np.all(np.isfinite(g)) or np.any(np.diff(g) <= 0):
        raise FileFormatError("inverse response must be finite and strictly increasing", path, 1)
    g = g - g[0]
    return g * (255.0 / g[-1])


def read_vignette_image(path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """``vignette.png`` -> float64 ``(H, W)`` normalised to max 1."""
    import cv2

    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileFormatError("cannot read vignette image", path)
    if img.ndim != 2:
        raise FileFormatError(f"vignette must be a gray image, got shape {img.shape}", path)
    v = img.astype(np.float64)
    if v.max() <= 0:
        raise FileFormatError("vignette is all zero", path)
    v /= v.max()
    if shape is not None and v.shape != tuple(shape):
        raise FileFormatError(f"vignette is {v.shape[1]}x{v.shape[0]}, images are {shape[1]}x{shape[0]}", path)
    return v


@dataclass(frozen=True)
class Photometric:
    """Photometric correction applied to each input image (identity when both are None).

    Attributes
    ----------
    inverse_response : (256,) ``G^{-1}`` on a 0..255 scale, or None (linear)
    vignette : (H, W) ``V(x)`` in (0, 1], or None
    """

    inverse_response: np.ndarray | None = None
    vignette: np.ndarray | None = None

    @classmethod
    def from_files(cls, pcalib_path=None, vignette_path=None, shape=None) -> Photometric:
        g = read_inverse_response(pcalib_path) if pcalib_path is not None else None
        v = read_vignette_image(vignette_path, shape) if vignette_path is not None else None
        return cls(g, v)

    @property
    def is_identity(self) -> bool:
        return self.inverse_response is None and self.vignette is None

    def apply(self, image_u8: np.ndarray) -> np.ndarray:
        """Corrected float32 image ``I' = G^{-1}(I) / V`` (paper eq. 1 inverted), ``(H, W)``."""
        img = np.asarray(image_u8)
        if img.ndim != 2:
            raise InputError(f"DSO expects a gray (H, W) image, got shape {img.shape}")
        if self.inverse_response is not None:
            if img.dtype != np.uint8:
                raise InputError(f"inverse response needs uint8 images, got {img.dtype}")
            out = self.inverse_response[img]
        else:
            out = img.astype(np.float64)
        if self.vignette is not None:
            if self.vignette.shape != img.shape:
                raise InputError(f"vignette {self.vignette.shape} does not match image {img.shape}")
            out = out / np.maximum(self.vignette, 1e-3)
        return out.astype(np.float32)
