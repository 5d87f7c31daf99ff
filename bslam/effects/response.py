"""The camera response curve and the exact 8-bit quantisation of :mod:`bslam.effects.photometric`'s image model.

``f`` maps the linear signal in [0, 1] to the normalised image value in [0, 1]: ``linear``, ``gamma``
(``x^(1/gamma)``), ``srgb`` (IEC 61966-2-1) or ``table`` (an inverse-response table such as DSO's ``pcalib.txt``,
interpolated linearly). ``settings`` arguments are :class:`~bslam.effects.photometric.PhotometricSettings` (only
their ``response``, ``gamma`` and ``response_table`` are read).

Quantisation ``I = round(255 f(x))`` is computed exactly without evaluating ``f`` per pixel: ``I`` is the number
of thresholds ``f^{-1}((k - 1/2)/255)``, ``k = 1..255``, that are ``<= x`` (``f`` increasing;
:func:`quantisation_thresholds`, :class:`Quantiser`).
"""

from __future__ import annotations

import numpy as np

from bslam.errors import InputError

__all__ = ["srgb_encode", "srgb_decode", "response_forward", "response_inverse", "inverse_response",
           "quantisation_thresholds", "Quantiser", "quantise"]


def srgb_encode(x):
    """IEC 61966-2-1 sRGB encoding of linear values in [0, 1] (float64)."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)


def srgb_decode(y):
    """Inverse of :func:`srgb_encode`: sRGB-encoded values in [0, 1] to linear (float64)."""
    y = np.asarray(y, dtype=np.float64)
    return np.where(y <= 0.04045, y / 12.92, np.power((np.maximum(y, 0.04045) + 0.055) / 1.055, 2.4))


def _table_nodes(settings):
    g = np.asarray(settings.response_table, dtype=np.float64)
    gn = (g - g[0]) / (g[-1] - g[0])  # normalised irradiance at code values k/(N-1)
    return np.linspace(0.0, 1.0, g.size), gn


def response_forward(x, settings) -> np.ndarray:
    """``f(x)``: linear signal in [0, 1] -> normalised image value in [0, 1] (input clipped to [0, 1])."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    r = settings.response
    if r == "linear":
        return x
    if r == "gamma":
        return np.power(x, 1.0 / settings.gamma)  # f(x) = x^(1/gamma)
    if r == "srgb":
        return srgb_encode(x)
    k, gn = _table_nodes(settings)
    return np.interp(x, gn, k)


def response_inverse(y, settings) -> np.ndarray:
    """``f^{-1}(y)``: normalised image value in [0, 1] -> linear signal in [0, 1]."""
    y = np.clip(np.asarray(y, dtype=np.float64), 0.0, 1.0)
    r = settings.response
    if r == "linear":
        return y
    if r == "gamma":
        return np.power(y, settings.gamma)
    if r == "srgb":
        return srgb_decode(y)
    k, gn = _table_nodes(settings)
    return np.interp(y, k, gn)


def inverse_response(settings) -> np.ndarray:
    """DSO's inverse response ``G^{-1}(k) = 255 f^{-1}(k/255)``, ``k = 0..255``, float64 (256,).

    This is exactly what :meth:`SensorPipeline.write_calibration` writes to ``pcalib.txt``; the
    linear signal of an image value ``I`` is ``G^{-1}(I) / 255`` (up to quantisation).
    """
    return 255.0 * response_inverse(np.arange(256) / 255.0, settings)


def quantisation_thresholds(settings) -> np.ndarray:
    """Linear-signal thresholds ``f^{-1}((k - 1/2)/255)``, ``k = 1..255`` (255,), float64, increasing."""
    return response_inverse((np.arange(1, 256) - 0.5) / 255.0, settings)


def _round_up_f32(th: np.ndarray) -> np.ndarray:
    """float32 thresholds rounded up, so ``x >= th32`` for float32 ``x`` equals ``x >= th`` in float64."""
    th32 = th.astype(np.float32)
    return np.where(th32.astype(np.float64) < th, np.nextafter(th32, np.float32(np.inf)), th32)


class Quantiser:
    """Fast exact ``I = #{k : th_k <= x}`` for float32 ``x`` (the 8-bit quantisation of :func:`quantise`).

    ``[0, 1)`` is cut into ``2^16`` bins; per bin we store the count of thresholds at or below its
    left edge and the next threshold inside the bin (``+inf`` if none), so a pixel costs two table
    look-ups and one comparison. Bins holding two or more thresholds (the steep toe of a gamma
    curve) are rare; their pixels fall back to a binary search.
    """

    BINS = 1 << 16

    def __init__(self, thresholds):
        th = np.asarray(thresholds, dtype=np.float64)
        if th.shape != (255,) or np.any(np.diff(th) <= 0) or th[0] <= 0 or th[-1] >= 1:
            raise InputError("thresholds must be 255 strictly increasing values in (0, 1)")
        self.th32 = _round_up_f32(th)
        edges = (np.arange(self.BINS + 1) / self.BINS).astype(np.float32)  # exact in float32
        lo = np.searchsorted(self.th32, edges[:-1], side="right")  # thresholds <= left edge
        hi = np.searchsorted(self.th32, edges[1:], side="left")  # thresholds < right edge
        cnt = hi - lo
        self.lo = lo.astype(np.uint8)
        nxt = np.full(self.BINS, np.inf, dtype=np.float32)
        one = cnt >= 1
        nxt[one] = self.th32[lo[one]]
        self.next = nxt
        self.multi = cnt >= 2
        self.has_multi = bool(self.multi.any())
        # pixels that can be in a multi-threshold bin lie below this value (typically the toe)
        self._multi_below = np.float32((np.flatnonzero(self.multi).max() + 1) / self.BINS) if self.has_multi else None
        self._below_one = np.nextafter(np.float32(1.0), np.float32(0.0))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float32)
        xc = np.clip(x, np.float32(0.0), self._below_one)
        b = (xc * np.float32(self.BINS)).astype(np.int32)  # bin index; the multiply is exact
        out = np.take(self.lo, b)  # (np.take is several times faster than fancy indexing here)
        out += xc >= np.take(self.next, b)  # at most one threshold inside the bin
        if self.has_multi:
            cand = np.flatnonzero(xc < self._multi_below)
            if cand.size:
                cand = cand[self.multi[b.ravel()[cand]]]
                out.ravel()[cand] = np.searchsorted(self.th32, xc.ravel()[cand], side="right").astype(np.uint8)
        return out


def quantise(x: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """``I = round(255 f(clip(x, 0, 1)))`` as uint8, via the thresholds of :func:`quantisation_thresholds`.

    ``I`` is the number of thresholds ``<= x``. float32 input is compared against float32
    thresholds rounded up (exactly ``x >= th`` in float64); float64 input in float64.
    """
    th = np.asarray(thresholds, dtype=np.float64)
    xv = np.asarray(x)
    if xv.dtype == np.float32:
        return Quantiser(th)(xv)
    return np.searchsorted(th, xv.astype(np.float64), side="right").astype(np.uint8)
