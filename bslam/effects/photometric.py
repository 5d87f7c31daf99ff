"""Photometric camera model: exposure control, vignetting, shot/read noise, response curve, 8 bits.

Image formation (DSO's model ``I = G(t V(x) B(x))`` plus gain, noise and quantisation)::

    L'(x) = glare(L)(x)                                    optional, linear radiance (glare.py)
    E(x)  = s * t * V(x) * L'(x)                           exposure, [full scale] at gain 1
    n(x)  = min(Poisson(N_fw * E(x)), N_fw)                photo-electrons (or Gaussian approx.)
    x(x)  = g * n(x) / N_fw + sigma_r / 255 * z(x)         linear signal, [full scale]; z ~ N(0, 1)
    I(x)  = clip(round(255 * f(clip(x, 0, 1)) + sigma_g * z'(x)), 0, 255)    8-bit image; z' ~ N(0, 1)

with

* ``L``: linear radiance from the renderer (Mitsuba's RGB units; gray images use the Rec. 709
  luminance ``0.2126 R + 0.7152 G + 0.0722 B`` of the linear radiance: a monochrome sensor);
* ``s = sensitivity_per_ms`` [1/(radiance ms)]: with the defaults (0.1, ``t = 10 ms``, ``g = 1``)
  radiance 1 is exactly full scale, so the ideal pipeline reproduces Mitsuba's usual sRGB 8-bit
  conversion;
* ``t`` exposure time [ms], ``g`` analog gain [1], ``V`` vignetting in (0, 1] (radial polynomial,
  :func:`vignette_map`);
* ``N_fw = full_well_e`` [e-]: electrons at full scale for ``g = 1``; the conversion gain is
  ``255 g / N_fw`` [linear DN / e-]. Without shot noise ``n = N_fw min(E, 1)`` exactly;
* ``sigma_r = read_noise_dn``: read noise in *linear* DN (full scale = 255), added after the gain;
* ``sigma_g = grain_grey``: image grain in 8-bit *output* levels, added after the response curve (the same
  in dark and bright parts, where linear read noise grows with the response's slope in the shadows). It is
  what makes denoised fast frames carry the residual level of a camera's (or of 16-spp) frames for
  upstream DSO's reset test (issue 29; see :data:`VO_GRADE_GRAIN_GREY`; white grain costs accuracy where noise
  belongs only on edges and in the shade: :mod:`bslam.render.denoise`'s ``noise_spp`` is the fast setting now);
* ``f`` the normalised response curve [0, 1] -> [0, 1] (``linear``, ``gamma`` ``x^(1/gamma)``,
  ``srgb``, or ``table``: an inverse-response table such as DSO's ``pcalib.txt``).

Noise statistics in linear DN (before clipping and quantisation): mean ``255 g E`` and variance
``(255 g)^2 E / N_fw + sigma_r^2``; rounding adds ``1/12`` DN^2 in the linear-response case.

Undoing it (DSO mode 0, or the built-in VO): ``pcalib.txt`` holds ``G^{-1}(k) = 255 f^{-1}(k/255)``
(:func:`inverse_response`), ``vignette.png`` holds ``V`` (:func:`vignette_map`), and the third
column of ``times.txt`` must hold ``t g`` (``stats['dso_exposure_ms']``: DSO has no separate gain).
Then ``G^{-1}(I) / (V t g) = 255 s L`` up to noise, rounding and clipping.

Quantisation ``round(255 f(x))`` is computed exactly without evaluating ``f`` per pixel: ``I`` is the
number of thresholds ``f^{-1}((k - 1/2)/255)``, ``k = 1..255``, that are ``<= x`` (``f`` increasing).

Randomness: :class:`SensorPipeline` draws one 63-bit seed from the generator it is given; frame
``k``'s noise and exposure jitter come from ``SeedSequence(seed, spawn_key=(k, stream))``, so any
frame can be recomputed alone and a resumed render gives identical bytes.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from bslam.camera import Camera
from bslam.effects.agc import agc_step, linearise_mean, split_exposure_gain
from bslam.effects.glare import GlareSettings, apply_glare
from bslam.effects.response import (
    Quantiser,
    inverse_response,
    quantisation_thresholds,
    quantise,
    response_forward,
    response_inverse,
    srgb_decode,
    srgb_encode,
)
from bslam.errors import ConfigError, InputError

__all__ = [
    "PhotometricSettings",
    "SensorPipeline",
    "VO_GRADE_GRAIN_GREY",
    "IMAGE_FORMATION",
    "response_forward",
    "srgb_encode",
    "srgb_decode",
    "response_inverse",
    "inverse_response",
    "quantisation_thresholds",
    "vignette_map",
    "sensor_signal",
    "quantise",
    "Quantiser",
    "luminance",
    "frame_rng",
]

IMAGE_FORMATION = (
    "I = clip(round(255 f(clip(g n / N_fw + sigma_r/255 z, 0, 1)) + sigma_g z'), 0, 255); "
    "n = min(Poisson(N_fw s t V(x) L(x)), N_fw); L linear radiance (after glare), s sensitivity "
    "[1/(radiance ms)], t exposure [ms], g gain, V vignette, N_fw full-well [e-], sigma_r read noise "
    "[linear DN of 255], sigma_g grain [8-bit levels], f response; pcalib G^-1(k) = 255 f^-1(k/255)"
)

EXPOSURE_MODES = ("fixed", "schedule", "jitter", "agc")
RESPONSES = ("linear", "gamma", "srgb", "table")
NOISE_MODELS = ("poisson", "gaussian")
METERINGS = ("image", "linear")
_STREAM_EXPOSURE = 0
_STREAM_NOISE = 1
_STREAM_GRAIN = 2

#: grain [8-bit grey levels] of the fast frames for upstream DSO (``--spp 4 --max-depth 2 --denoise --grain-grey 6``,
#: issue 29): with it, upstream DSO's first-map residuals on denoised 4-spp frames of city_loop's right turn match
#: those of 16-spp frames of the same poses (photometric RMSE at its 4th keyframe, reset above 9: the wrong first map
#: 9.52 / 9.55 in two runs vs 9.44 on 16 spp, so DSO resets as on 16 spp; the right map 7.43 / 7.42 vs 7.30). Without
#: grain the wrong map measured 7.20 and was kept; grain added to those 8-bit frames afterwards: 8.80 at 5 (kept), 9.52
#: at 6. It costs accuracy where the first map is right anyway (README, "Rendering"): the built-in VO does not want it,
#: and on issue 29's table it missed 2x of 16 spp on three sequences; the fast setting for upstream DSO is now the
#: denoiser's matched sampling noise instead (:data:`bslam.render.denoise.UPSTREAM_DSO_DENOISE`).
VO_GRADE_GRAIN_GREY = 6.0
_STATE_VERSION = 1


# ----------------------------------------------------------------------------------------- settings

def _tuple_of_floats(name, v) -> tuple:
    if isinstance(v, (str, bytes)) or not hasattr(v, "__iter__"):
        raise ConfigError(f"{name} must be a list of numbers, got {v!r}")
    try:
        t = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a list of numbers, got {v!r}") from None
    if not all(math.isfinite(x) for x in t):
        raise ConfigError(f"{name} must contain finite numbers, got {v!r}")
    return t


@dataclass(frozen=True)
class PhotometricSettings:
    """Every parameter of the photometric model; the defaults give ideal images.

    Defaults: fixed exposure 10 ms and gain 1, sRGB response, no vignetting, no noise, no glare,
    which is Mitsuba's own linear -> 8-bit sRGB conversion of radiance (1 = white).

    Attributes
    ----------
    exposure_mode : {'fixed', 'schedule', 'jitter', 'agc'}
        ``fixed``: ``exposure_ms``, ``gain``. ``schedule``: ``exposure_schedule_ms`` /
        ``gain_schedule`` cyclically, each value held ``schedule_hold_frames`` frames.
        ``jitter``: ``exposure_ms * max(1 + N(0, jitter_sigma), jitter_min_factor)`` (the paper's
        tool), clipped to the exposure limits. ``agc``: closed loop (:mod:`bslam.effects.agc`)
        starting from ``exposure_ms * gain``.
    exposure_ms, gain : float
        Exposure time [ms] and analog gain [1] (fixed / jitter / AGC start).
    exposure_min_ms, exposure_max_ms, gain_min, gain_max : float
        Limits (jitter and AGC). Keep ``exposure_max_ms`` below the frame period.
    agc_target : float
        AGC target mean brightness, 8-bit scale (0..255) of the output image.
    agc_metering : {'image', 'linear'}
        ``image``: meter the mean of the 8-bit image (the loop converges to that mean);
        ``linear``: meter the mean of the clipped linear signal ``x`` against ``f^{-1}(target/255)``.
    agc_center_weight : float
        Centre-weighted metering: pixel weight ``(1 - c) + c exp(-r^2 / (2 0.3^2))`` with ``r`` as
        for the vignette; 0 = uniform average (default), 1 = fully centre weighted.
    agc_loop_gain, agc_rate_limit, agc_deadband : float
        See :func:`bslam.effects.agc.agc_step`; the rate limit bounds the relative change of
        ``exposure * gain`` per frame.
    sensitivity_per_ms : float
        ``s``: full scale is reached at ``s t L = 1``.
    response : {'linear', 'gamma', 'srgb', 'table'}
        Camera response ``f``. ``gamma``: ``f(x) = x^(1/gamma)``. ``table``: ``response_table``
        (inverse response, >= 256 increasing values, e.g. a real camera's ``pcalib.txt``;
        ``from_dict`` also accepts ``response_file = "pcalib.txt"``).
    vignette_coeffs : tuple of float
        ``V(r) = 1 + a1 r^2 + a2 r^4 + ...`` with ``r`` the distance from the principal point
        divided by the half diagonal ``sqrt(W^2 + H^2)/2``; ``V`` must stay in (0, 1].
    shot_noise : bool
        Photon shot noise with ``full_well_e`` electrons at full scale (``noise_model``:
        ``poisson`` exact, ``gaussian`` its normal approximation, faster).
    read_noise_dn : float
        Read noise standard deviation [linear DN, full scale 255].
    grain_grey : float
        Image grain standard deviation [8-bit output levels], added after the response curve before
        rounding (its own random stream: the other noises draw the same numbers with or without it).
    glare : GlareSettings
        Bloom and ghost flares (:mod:`bslam.effects.glare`).
    """

    exposure_mode: str = "fixed"
    exposure_ms: float = 10.0
    gain: float = 1.0
    exposure_schedule_ms: tuple = ()
    gain_schedule: tuple = ()
    schedule_hold_frames: int = 1
    jitter_sigma: float = 0.0
    jitter_min_factor: float = 0.05
    exposure_min_ms: float = 0.01
    exposure_max_ms: float = 30.0
    gain_min: float = 1.0
    gain_max: float = 16.0
    agc_target: float = 110.0
    agc_metering: str = "image"
    agc_center_weight: float = 0.0
    agc_loop_gain: float = 0.6
    agc_rate_limit: float = 0.15
    agc_deadband: float = 0.0
    sensitivity_per_ms: float = 0.1
    response: str = "srgb"
    gamma: float = 2.2
    response_table: tuple = ()
    vignette_coeffs: tuple = ()
    shot_noise: bool = False
    noise_model: str = "poisson"
    full_well_e: float = 10000.0
    read_noise_dn: float = 0.0
    grain_grey: float = 0.0
    glare: GlareSettings = field(default_factory=GlareSettings)

    def __post_init__(self):
        for k in ("exposure_schedule_ms", "gain_schedule", "response_table", "vignette_coeffs"):
            object.__setattr__(self, k, _tuple_of_floats(k, getattr(self, k)))
        for k, allowed in (("exposure_mode", EXPOSURE_MODES), ("response", RESPONSES),
                           ("noise_model", NOISE_MODELS), ("agc_metering", METERINGS)):
            if getattr(self, k) not in allowed:
                raise ConfigError(f"{k} must be one of {list(allowed)}, got {getattr(self, k)!r}")
        for k in ("shot_noise",):
            if not isinstance(getattr(self, k), bool):
                raise ConfigError(f"{k} must be true or false, got {getattr(self, k)!r}")
        positive = ("exposure_ms", "gain", "exposure_min_ms", "exposure_max_ms", "gain_min", "gain_max",
                    "agc_target", "agc_rate_limit", "sensitivity_per_ms", "gamma", "full_well_e",
                    "agc_loop_gain", "jitter_min_factor")
        nonneg = ("jitter_sigma", "agc_deadband", "read_noise_dn", "agc_center_weight", "grain_grey")
        for k in positive + nonneg:
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
                raise ConfigError(f"{k} must be a finite number, got {v!r}")
            if (k in positive and v <= 0) or v < 0:
                raise ConfigError(f"{k} must be {'> 0' if k in positive else '>= 0'}, got {v!r}")
            object.__setattr__(self, k, float(v))
        h = self.schedule_hold_frames
        if isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 1:
            raise ConfigError(f"schedule_hold_frames must be an integer >= 1, got {h!r}")
        object.__setattr__(self, "schedule_hold_frames", int(h))
        if self.exposure_min_ms > self.exposure_max_ms:
            raise ConfigError(f"exposure_min_ms ({self.exposure_min_ms}) > exposure_max_ms ({self.exposure_max_ms})")
        if self.gain_min > self.gain_max:
            raise ConfigError(f"gain_min ({self.gain_min}) > gain_max ({self.gain_max})")
        if self.exposure_mode in ("jitter", "agc"):
            if not self.exposure_min_ms <= self.exposure_ms <= self.exposure_max_ms:
                raise ConfigError(f"exposure_ms ({self.exposure_ms}) outside [exposure_min_ms, exposure_max_ms] "
                                  f"= [{self.exposure_min_ms}, {self.exposure_max_ms}]")
            if not self.gain_min <= self.gain <= self.gain_max:
                raise ConfigError(f"gain ({self.gain}) outside [gain_min, gain_max] = [{self.gain_min}, {self.gain_max}]")
        if self.agc_target >= 255:
            raise ConfigError(f"agc_target must be in (0, 255), got {self.agc_target}")
        if self.agc_center_weight > 1:
            raise ConfigError(f"agc_center_weight must be in [0, 1], got {self.agc_center_weight}")
        if self.agc_loop_gain > 1:
            raise ConfigError(f"agc_loop_gain must be in (0, 1], got {self.agc_loop_gain}")
        if self.exposure_mode == "schedule" and not self.exposure_schedule_ms and not self.gain_schedule:
            raise ConfigError("exposure_mode 'schedule' needs exposure_schedule_ms and/or gain_schedule")
        if any(v <= 0 for v in self.exposure_schedule_ms + self.gain_schedule):
            raise ConfigError("exposure_schedule_ms and gain_schedule values must be > 0")
        if self.response == "table":
            if len(self.response_table) < 256:
                raise ConfigError(f"response 'table' needs response_table with >= 256 values, got "
                                  f"{len(self.response_table)}")
            if np.any(np.diff(self.response_table) <= 0):
                raise ConfigError("response_table must be strictly increasing")
        elif self.response_table:
            raise ConfigError(f"response_table given but response is {self.response!r} (set response = 'table')")
        if isinstance(self.glare, dict):
            object.__setattr__(self, "glare", GlareSettings.from_dict(self.glare))
        if not isinstance(self.glare, GlareSettings):
            raise ConfigError(f"glare must be a GlareSettings or a table, got {type(self.glare).__name__}")
        if self.vignette_coeffs:
            # V must stay in (0, 1] for r in [0, 1] (the farthest corner has r = 1 for a centred
            # principal point; vignette_map re-checks the actual image)
            r = np.linspace(0.0, 1.0, 1001)
            v = _vignette_poly(r, self.vignette_coeffs)
            if v.min() <= 0 or v.max() > 1 + 1e-12:
                raise ConfigError(f"vignette_coeffs {list(self.vignette_coeffs)} give V outside (0, 1] for "
                                  f"r in [0, 1] (range [{v.min():.4g}, {v.max():.4g}])")

    # -------------------------------------------------------------------------------- helpers
    def is_ideal(self) -> bool:
        """True if nothing differs from the ideal defaults (so no calibration files are needed)."""
        return self == PhotometricSettings()

    @property
    def has_noise(self) -> bool:
        return self.shot_noise or self.read_noise_dn > 0

    def to_dict(self) -> dict:
        """Plain JSON/TOML-able mapping; ``from_dict(to_dict())`` gives equal settings."""
        d = {}
        for k, v in asdict(self).items():
            if k == "glare":
                d[k] = self.glare.to_dict()
            else:
                d[k] = list(v) if isinstance(v, tuple) else v
        if d["grain_grey"] == 0:  # without grain: the same settings (and hashes) as before it existed
            del d["grain_grey"]
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "photometric settings") -> PhotometricSettings:
        """Build from a mapping (a TOML table, JSON, CLI options).

        Unknown keys raise :class:`ConfigError` naming the key and ``source``. Extra key
        ``response_file``: path of a ``pcalib.txt`` to use as the response table (relative paths
        resolve against the folder of ``source`` when it is a file).
        """
        if not isinstance(d, dict):
            raise ConfigError(f"{source}: photometric settings must be a table, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known - {"response_file"})
        if unknown:
            raise ConfigError(f"{source}: unknown photometric key(s) {unknown}; known: {sorted(known | {'response_file'})}")
        kw = dict(d)
        if "glare" in kw and isinstance(kw["glare"], dict):
            kw["glare"] = GlareSettings.from_dict(kw["glare"], source=f"{source} [glare]")
        if "response_file" in kw:
            from bslam.effects.calibration import read_pcalib
            from bslam.errors import FileFormatError

            p = Path(kw.pop("response_file"))
            if not p.is_absolute() and Path(source).is_file():
                p = Path(source).parent / p
            try:
                kw["response_table"] = tuple(read_pcalib(p))
            except FileFormatError as e:
                raise ConfigError(f"{source}: response_file: {e}") from None
            kw.setdefault("response", "table")
        try:
            return cls(**kw)
        except ConfigError as e:
            raise ConfigError(f"{source}: {e}") from None
        except TypeError as e:
            raise ConfigError(f"{source}: {e}") from None


# ----------------------------------------------------------------------------------------- vignette

def _vignette_poly(r, coeffs):
    r2 = np.asarray(r, dtype=np.float64) ** 2
    v = np.ones_like(r2)
    p = np.ones_like(r2)
    for a in coeffs:  # V = 1 + a1 r^2 + a2 r^4 + ...
        p = p * r2
        v = v + a * p
    return v


def vignette_map(camera: Camera, coeffs=()) -> np.ndarray:
    """Vignetting ``V(x)`` (H, W) float64 at the pixel centres of ``camera``.

    ``V = 1 + sum_i a_i r^(2i)``, ``r = |x - (cx, cy)| / (sqrt(W^2 + H^2) / 2)`` with pixel ``(i, j)``
    at ``(i + 0.5, j + 0.5)``. Raises :class:`ConfigError` if ``V`` leaves (0, 1] on the image.
    """
    coeffs = _tuple_of_floats("vignette_coeffs", coeffs)
    w, h = camera.width, camera.height
    u = np.arange(w) + 0.5 - camera.cx
    v = np.arange(h) + 0.5 - camera.cy
    r = np.sqrt(u[None, :] ** 2 + v[:, None] ** 2) / (0.5 * math.hypot(w, h))
    V = _vignette_poly(r, coeffs)
    if V.min() <= 0 or V.max() > 1 + 1e-12:
        raise ConfigError(f"vignette_coeffs {list(coeffs)} give V in [{V.min():.4g}, {V.max():.4g}] on this "
                          "image; it must stay in (0, 1]")
    return V


# ----------------------------------------------------------------------------------------- sensor

_REC709 = np.array([[0.2126, 0.7152, 0.0722]], dtype=np.float32)


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance ``0.2126 R + 0.7152 G + 0.0722 B`` of linear RGB (float32)."""
    import cv2

    a = np.ascontiguousarray(rgb, dtype=np.float32)
    if a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"luminance needs (H, W, 3), got {a.shape}")
    return cv2.transform(a, _REC709)  # Y = 0.2126 R + 0.7152 G + 0.0722 B


def frame_rng(seed: int, frame: int, stream: int) -> np.random.Generator:
    """Generator of frame ``frame`` and stream ``stream`` (0 exposure jitter, 1 sensor noise)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed), spawn_key=(int(frame), int(stream)))))


def sensor_signal(exposure: np.ndarray, gain: float, settings: PhotometricSettings,
                  rng: np.random.Generator | None = None) -> np.ndarray:
    """Linear signal ``x`` (float32, not clipped) from the normalised exposure ``E = s t V L``.

    ``n = min(Poisson(N_fw E), N_fw)`` (or ``N_fw E + sqrt(N_fw E) z`` for ``noise_model='gaussian'``,
    clipped to ``[0, N_fw]``), ``x = g n / N_fw + sigma_r / 255 z'``. Without shot noise
    ``n = N_fw min(E, 1)``. ``rng`` is required when noise is on.
    """
    E = np.asarray(exposure, dtype=np.float32)
    fw = settings.full_well_e
    if settings.shot_noise:
        if rng is None:
            raise InputError("sensor_signal: shot noise needs an rng")
        lam = np.minimum(E, np.float32(2.0)) * np.float32(fw)  # beyond 2x full well always clips
        if settings.noise_model == "poisson":
            n = rng.poisson(lam.astype(np.float64)).astype(np.float32)
        else:
            n = lam + np.sqrt(lam) * rng.standard_normal(lam.shape, dtype=np.float32)  # N(lam, lam)
        n = np.clip(n, np.float32(0.0), np.float32(fw))
        x = n * np.float32(gain / fw)  # x = g n / N_fw
    else:
        x = np.minimum(E, np.float32(1.0)) * np.float32(gain)
    if settings.read_noise_dn > 0:
        if rng is None:
            raise InputError("sensor_signal: read noise needs an rng")
        x = x + rng.standard_normal(x.shape, dtype=np.float32) * np.float32(settings.read_noise_dn / 255.0)
    return x


def _metering_weights(camera: Camera, c: float) -> np.ndarray:
    """(H, W) float32 metering weights summing to 1: ``(1 - c) + c exp(-r^2 / (2 0.3^2))``."""
    w, h = camera.width, camera.height
    u = np.arange(w) + 0.5 - camera.cx
    v = np.arange(h) + 0.5 - camera.cy
    r2 = (u[None, :] ** 2 + v[:, None] ** 2) / (0.25 * (w * w + h * h))
    wt = (1.0 - c) + c * np.exp(-r2 / (2 * 0.3**2))
    return (wt / wt.sum()).astype(np.float32)


def _weighted_mean(img: np.ndarray, w: np.ndarray) -> float:
    a = np.asarray(img, dtype=np.float32)
    if a.ndim == 3:
        a = a.mean(axis=2)
    return float(np.sum(a * w, dtype=np.float64))


class SensorPipeline:
    """Per-sequence photometric sensor: exposure control, then radiance -> 8-bit frame.

    Usage per frame ``k``::

        t_ms, g = pipe.next_exposure(k)
        img, stats = pipe.process(radiance_rgb, t_ms, g)

    ``process`` meters the frame and, in AGC mode, sets the exposure of frame ``k + 1``.
    :meth:`state_dict` / :meth:`load_state_dict` save and restore everything that evolves (JSON).
    """

    def __init__(self, settings: PhotometricSettings, camera: Camera, rng: np.random.Generator):
        if not isinstance(settings, PhotometricSettings):
            raise InputError(f"settings must be PhotometricSettings, got {type(settings).__name__}")
        if not isinstance(camera, Camera):
            raise InputError(f"camera must be bslam.camera.Camera, got {type(camera).__name__}")
        if not isinstance(rng, np.random.Generator):
            raise InputError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self.settings = settings
        self.camera = camera
        self.seed = int(rng.integers(0, 2**63 - 1))
        self._vignette = vignette_map(camera, settings.vignette_coeffs).astype(np.float32) \
            if settings.vignette_coeffs else None
        self._thresholds = quantisation_thresholds(settings)
        self._quantise = Quantiser(self._thresholds)
        self._inv255 = inverse_response(settings)
        self._target_lin = float(response_inverse(settings.agc_target / 255.0, settings))
        self._meter_w = _metering_weights(camera, settings.agc_center_weight) \
            if settings.agc_center_weight > 0 else None
        self._next_frame = 0
        self._agc_frame = 0
        self._agc_total = settings.exposure_ms * settings.gain
        self._last_stats: dict | None = None

    # ------------------------------------------------------------------------------ exposure
    def next_exposure(self, k: int) -> tuple[float, float]:
        """Exposure [ms] and gain for frame ``k``.

        fixed / schedule / jitter: a pure function of ``k`` (and the seed). AGC: the value set by
        :meth:`process` of frame ``k - 1`` (frame 0: ``exposure_ms``, ``gain``); asking for another
        frame than the next one raises :class:`InputError` (load the state saved after frame ``k-1``).
        """
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            raise InputError(f"frame index must be an integer >= 0, got {k!r}")
        k = int(k)
        s = self.settings
        self._next_frame = k
        if s.exposure_mode == "fixed":
            return s.exposure_ms, s.gain
        if s.exposure_mode == "schedule":
            i = k // s.schedule_hold_frames
            t = s.exposure_schedule_ms[i % len(s.exposure_schedule_ms)] if s.exposure_schedule_ms else s.exposure_ms
            g = s.gain_schedule[i % len(s.gain_schedule)] if s.gain_schedule else s.gain
            return float(t), float(g)
        if s.exposure_mode == "jitter":
            z = float(frame_rng(self.seed, k, _STREAM_EXPOSURE).standard_normal())
            factor = max(1.0 + s.jitter_sigma * z, s.jitter_min_factor)  # t_k = t (1 + N(0, s))
            t = min(max(s.exposure_ms * factor, s.exposure_min_ms), s.exposure_max_ms)
            return float(t), s.gain
        if k != self._agc_frame:
            raise InputError(f"AGC state is for frame {self._agc_frame}, asked for frame {k}; the AGC is closed "
                             "loop, so process frames in order or load_state_dict() the state saved after frame "
                             f"{k - 1}")
        return split_exposure_gain(self._agc_total, s.exposure_min_ms, s.exposure_max_ms, s.gain_min, s.gain_max)

    # ------------------------------------------------------------------------------ imaging
    def expose(self, radiance: np.ndarray, exposure_ms: float, gain: float, sun_pixel=None, gray: bool = True,
               frame: int | None = None) -> tuple[np.ndarray, dict]:
        """Linear signal ``x`` (float32, (H, W) or (H, W, 3), unclipped) and glare info; see :meth:`process`."""
        s = self.settings
        L = np.asarray(radiance)
        cam = self.camera
        if L.ndim != 3 or L.shape[2] not in (3, 4) or L.shape[:2] != (cam.height, cam.width):
            raise InputError(f"radiance must be (H, W, 3) = ({cam.height}, {cam.width}, 3), got {L.shape}")
        L = np.asarray(L[..., :3], dtype=np.float32)
        if not np.all(np.isfinite(L)):
            bad = int(np.count_nonzero(~np.isfinite(L)))
            raise InputError(f"radiance has {bad} non-finite values (NaN/inf) in frame {frame}")
        for name, v in (("exposure_ms", exposure_ms), ("gain", gain)):
            if isinstance(v, bool) or not (isinstance(v, (int, float, np.integer, np.floating))
                                           and math.isfinite(v) and v > 0):
                raise InputError(f"{name} must be finite and > 0, got {v!r}")
        if L.min() < 0:
            L = np.maximum(L, np.float32(0.0))  # reconstruction filters may give small negatives
        info = {"bright_pixels": 0, "bright_energy": 0.0, "source_uv": None}
        if s.glare.enabled:
            L, info = apply_glare(L, s.glare, sun_pixel)
        if gray:
            L = luminance(L)
        scale = np.float32(s.sensitivity_per_ms * exposure_ms)
        E = L * scale  # E = s t L
        if self._vignette is not None:
            E = E * (self._vignette if E.ndim == 2 else self._vignette[..., None])  # E = s t V L
        frame = self._next_frame if frame is None else int(frame)
        rng = frame_rng(self.seed, frame, _STREAM_NOISE) if s.has_noise else None
        return sensor_signal(E, float(gain), s, rng), info

    def process(self, radiance_rgb: np.ndarray, exposure_ms: float, gain: float, sun_pixel=None,
                gray: bool = True, frame: int | None = None) -> tuple[np.ndarray, dict]:
        """Linear radiance -> 8-bit frame, and per-frame statistics; updates the AGC.

        Parameters
        ----------
        radiance_rgb : (H, W, 3) float array
            Linear radiance (renderer units); negative values are clipped to 0, NaN/inf raise.
        exposure_ms, gain : float
            As returned by :meth:`next_exposure` (any positive values are accepted).
        sun_pixel : (u, v) or None
            Sun position in continuous pixel coordinates for the glare ghosts.
        gray : bool
            (H, W) gray output (luminance of the linear radiance) or (H, W, 3) RGB.
        frame : int or None
            Frame index for the noise stream; default: the ``k`` of the last :meth:`next_exposure`.

        Returns
        -------
        img : uint8 (H, W) or (H, W, 3)
        stats : dict
            ``frame``, ``exposure_ms``, ``gain``, ``dso_exposure_ms`` (``t g``: the value for the
            third column of ``times.txt``, since DSO's model ``G(t V B)`` has no separate gain),
            ``mean_brightness`` (8-bit mean),
            ``mean_linear`` (mean of the clipped linear signal), ``saturated_fraction`` (255),
            ``black_fraction`` (0), ``glare_bright_pixels``, and in AGC mode ``agc_next_exposure_ms``,
            ``agc_next_gain``.
        """
        frame = self._next_frame if frame is None else int(frame)
        x, info = self.expose(radiance_rgb, exposure_ms, gain, sun_pixel, gray, frame)
        if self.settings.grain_grey > 0:  # I = round(255 f(clip(x, 0, 1)) + sigma_g z')
            y = 255.0 * response_forward(x, self.settings)
            z = frame_rng(self.seed, frame, _STREAM_GRAIN).standard_normal(y.shape)
            img = np.clip(np.rint(y + self.settings.grain_grey * z), 0, 255).astype(np.uint8)
        else:
            img = self._quantise(x)  # I = round(255 f(clip(x, 0, 1)))
        n = img.size
        mean_u8 = float(img.mean(dtype=np.float64))
        mean_lin = float(np.clip(x, 0.0, 1.0).mean(dtype=np.float64))
        stats = {
            "frame": frame,
            "exposure_ms": float(exposure_ms),
            "gain": float(gain),
            "dso_exposure_ms": float(exposure_ms) * float(gain),
            "mean_brightness": mean_u8,
            "mean_linear": mean_lin,
            "saturated_fraction": float(np.count_nonzero(img == 255)) / n,
            "black_fraction": float(np.count_nonzero(img == 0)) / n,
            "glare_bright_pixels": int(info["bright_pixels"]),
        }
        s = self.settings
        if s.exposure_mode == "agc":
            if s.agc_metering == "image":
                m = mean_u8 if self._meter_w is None else _weighted_mean(img, self._meter_w)
                measured = linearise_mean(m, self._inv255)
            else:
                measured = mean_lin if self._meter_w is None else _weighted_mean(np.clip(x, 0.0, 1.0), self._meter_w)
            stats["agc_metered_linear"] = float(measured)
            total = agc_step(float(exposure_ms) * float(gain), measured, self._target_lin, s.agc_loop_gain,
                             s.agc_rate_limit, s.agc_deadband)
            t, g = split_exposure_gain(total, s.exposure_min_ms, s.exposure_max_ms, s.gain_min, s.gain_max)
            self._agc_total = t * g  # continue from what is applied: no wind-up at the limits
            self._agc_frame = frame + 1
            stats["agc_next_exposure_ms"], stats["agc_next_gain"] = t, g
        self._next_frame = frame + 1
        self._last_stats = stats
        return img, stats

    # ------------------------------------------------------------------------------ state / export
    def state_dict(self) -> dict:
        """JSON-serialisable state (seed, AGC, frame counter, last stats) for resuming."""
        return {
            "version": _STATE_VERSION,
            "seed": self.seed,
            "next_frame": self._next_frame,
            "agc_frame": self._agc_frame,
            "agc_total": self._agc_total,
            "last_stats": None if self._last_stats is None else dict(self._last_stats),
            "settings": self.settings.to_dict(),
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore :meth:`state_dict` output; the settings must be the same as this pipeline's."""
        try:
            if d["version"] != _STATE_VERSION:
                raise InputError(f"photometric state version {d['version']} != {_STATE_VERSION}")
            if d["settings"] != self.settings.to_dict():
                diff = sorted(k for k in d["settings"] if d["settings"][k] != self.settings.to_dict().get(k))
                raise InputError(f"photometric state was saved with other settings (differ: {diff})")
            self.seed = int(d["seed"])
            self._next_frame = int(d["next_frame"])
            self._agc_frame = int(d["agc_frame"])
            total = float(d["agc_total"])
            if not (math.isfinite(total) and total > 0):
                raise InputError(f"photometric state has invalid agc_total {total}")
            self._agc_total = total
            self._last_stats = None if d["last_stats"] is None else dict(d["last_stats"])
        except (KeyError, TypeError) as e:
            raise InputError(f"malformed photometric state: missing or bad field {e}") from None

    def inverse_response(self) -> np.ndarray:
        """(256,) ``G^{-1}(k) = 255 f^{-1}(k/255)`` (the ``pcalib.txt`` values)."""
        return self._inv255.copy()

    def vignette_map(self) -> np.ndarray:
        """(H, W) float64 vignetting ``V`` of this camera (ones without vignetting)."""
        return vignette_map(self.camera, self.settings.vignette_coeffs)

    def metadata(self) -> dict:
        """Everything needed to reproduce the frames (for ``meta.json``)."""
        return {
            "model": "bslam.effects.photometric",
            "image_formation": IMAGE_FORMATION,
            "settings": self.settings.to_dict(),
            "seed": self.seed,
            "rng": "frame k: PCG64(SeedSequence(seed, spawn_key=(k, stream))), stream 0 exposure jitter, 1 noise",
            "gray": "Rec.709 luminance of linear radiance",
            "units": {"radiance": "renderer (Mitsuba) linear units", "exposure": "ms", "gain": "1",
                      "read_noise": "linear DN (full scale 255)", "full_well": "electrons at full scale, gain 1",
                      "agc_target": "8-bit mean brightness"},
            "ideal": self.settings.is_ideal(),
        }

    def write_calibration(self, seq_dir, force: bool = False) -> list[Path]:
        """Write ``pcalib.txt`` and ``vignette.png`` into ``seq_dir`` (unless the settings are ideal).

        Returns the written paths (empty for ideal settings without ``force``). Exposure times go in
        ``times.txt``'s third column, written by the renderer.
        """
        from bslam.effects.calibration import write_pcalib, write_vignette

        if self.settings.is_ideal() and not force:
            return []
        seq_dir = Path(seq_dir)
        return [write_pcalib(seq_dir / "pcalib.txt", self._inv255),
                write_vignette(seq_dir / "vignette.png", self.vignette_map())]
