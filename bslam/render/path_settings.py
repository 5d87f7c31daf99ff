"""The properties of the ``bslam_path`` integrator (:mod:`bslam.render.integrator`): its plugin dict, the checked
settings its plugin reads, its AOV channels and limits (split from that module, which holds the estimators)."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["PLUGIN", "AOV_NAMES", "N_AOV_CHANNELS", "SECOND_MOMENT_NAME", "MAX_DEPTH_LIMIT", "SUN_RADIUS_DEG",
           "LIGHTING", "integrator_dict", "PathSettings"]

PLUGIN = "bslam_path"
#: AOV channel names (after RGB) when ``aovs`` is on, in this order
AOV_NAMES = ["albedo.R", "albedo.G", "albedo.B", "nn.X", "nn.Y", "nn.Z", "depth.T", "delta.R", "delta.G", "delta.B"]
N_AOV_CHANNELS = len(AOV_NAMES)
#: the extra AOV channel with ``second_moment = true`` (after :data:`AOV_NAMES`): the square of each sample's Rec. 709
#: luminance, so the film's pixel mean is the luminance's second moment over the pixel's samples (box filter)
SECOND_MOMENT_NAME = "lum2.Y"
#: the vertex loop is unrolled at trace time, so its length is bounded
MAX_DEPTH_LIMIT = 8
#: apparent radius of a directional emitter's disc seen by camera rays (the real sun: 0.27 deg; the
#: shipped worlds' earlier sky map had a 1 deg disc)
SUN_RADIUS_DEG = 1.0

#: ``lighting`` property values: ``path`` (every frame path-traced) or ``baked`` (see :mod:`bslam.render.integrator`)
LIGHTING = ("path", "baked")


def integrator_dict(max_depth: int = 3, aovs: bool = False, hide_emitters: bool = False,
                    lighting: str = "path", sun_radius_deg: float | None = None, second_moment: bool = False) -> dict:
    """Plugin dict of ``bslam_path`` for ``mi.load_dict``. ``sun_radius_deg``: None = the delta sun, its disc of
    :data:`SUN_RADIUS_DEG` seen by rays only; a number: the sun is a disc of that radius everywhere (``sun_disc``:
    its shadow rays sample the disc, soft shadows and highlights, as Blender's sun Angle). ``second_moment`` (with
    ``aovs``): one more AOV channel, :data:`SECOND_MOMENT_NAME`."""
    d = {"type": PLUGIN, "max_depth": int(max_depth), "aovs": bool(aovs), "hide_emitters": bool(hide_emitters)}
    if second_moment:  # off: the dict (and settings hashes) as before the option existed
        if not aovs:
            raise ValueError(f"{PLUGIN}: second_moment needs aovs")
        d["second_moment"] = True
    if lighting != "path":  # the path default keeps the dict (and settings hashes) as before the option existed
        d["lighting"] = str(lighting)
    if sun_radius_deg is not None:  # (likewise)
        d["sun_radius_deg"] = float(sun_radius_deg)
        d["sun_disc"] = True
    return d


@dataclass(frozen=True)
class PathSettings:
    """The properties of a ``bslam_path`` plugin (:func:`integrator_dict`; defaults as there), checked.

    ``max_depth`` in ``[1, MAX_DEPTH_LIMIT]`` path segments, ``texture_footprint_px`` in ``[0, 16]`` pixels,
    ``sun_radius_deg`` in ``(0, 10)`` degrees, ``lighting`` one of :data:`LIGHTING`; a value out of range raises
    ``ValueError`` naming the property. ``sun_disc``: the sun's shadow rays sample its disc; ``bake_white``: a
    white Lambertian replaces the camera vertex's BSDF (the bake's estimator, :mod:`bslam.render.bake`);
    ``second_moment`` (with ``aovs``): one more AOV channel after :data:`AOV_NAMES`, each sample's squared Rec. 709
    luminance (:data:`SECOND_MOMENT_NAME`; the pixel's sample variance for :mod:`bslam.render.denoise`'s ``noise_spp``).
    """

    max_depth: int = 3
    aovs: bool = False
    hide_emitters: bool = False
    texture_footprint_px: float = 1.0
    sun_radius_deg: float = SUN_RADIUS_DEG
    lighting: str = "path"
    sun_disc: bool = False
    bake_white: bool = False
    second_moment: bool = False

    def __post_init__(self):
        if self.second_moment and not self.aovs:
            raise ValueError(f"{PLUGIN}: second_moment needs aovs")
        if not 1 <= self.max_depth <= MAX_DEPTH_LIMIT:
            raise ValueError(f"{PLUGIN}: max_depth must be in [1, {MAX_DEPTH_LIMIT}], got {self.max_depth}")
        if not 0.0 <= self.texture_footprint_px <= 16.0:
            raise ValueError(f"{PLUGIN}: texture_footprint_px must be in [0, 16], got {self.texture_footprint_px}")
        if not 0.0 < self.sun_radius_deg < 10.0:
            raise ValueError(f"{PLUGIN}: sun_radius_deg must be in (0, 10), got {self.sun_radius_deg}")
        if self.lighting not in LIGHTING:
            raise ValueError(f"{PLUGIN}: lighting must be one of {LIGHTING}, got {self.lighting!r}")

    @classmethod
    def from_props(cls, props) -> PathSettings:
        """From the plugin's ``mi.Properties`` (or any mapping with ``get(name, default)``, e.g. a dict)."""
        return cls(max_depth=int(props.get("max_depth", 3)), aovs=bool(props.get("aovs", False)),
                   hide_emitters=bool(props.get("hide_emitters", False)),
                   texture_footprint_px=float(props.get("texture_footprint_px", 1.0)),
                   sun_radius_deg=float(props.get("sun_radius_deg", SUN_RADIUS_DEG)),
                   lighting=str(props.get("lighting", "path")), sun_disc=bool(props.get("sun_disc", False)),
                   bake_white=bool(props.get("bake_white", False)),
                   second_moment=bool(props.get("second_moment", False)))

    @property
    def cos_disc(self) -> float:
        """Cosine of the sun disc's apparent radius."""
        return math.cos(math.radians(self.sun_radius_deg))

    @property
    def inv_disc_omega(self) -> float:
        """``1 / Omega`` [1/sr], ``Omega = 2 pi (1 - cos r)`` the sun disc's solid angle."""
        return 1.0 / (2.0 * math.pi * (1.0 - self.cos_disc))

    def describe(self) -> str:
        """The plugin's ``to_string``."""
        return f"BslamPath[max_depth={self.max_depth}, aovs={self.aovs}, lighting={self.lighting}]"
