"""Camera effects: photometric sensor model, auto exposure, glare, calibration files, sensor timing.

Importing this package is light (numpy only; no Mitsuba): the submodules are loaded on first use.

* :mod:`bslam.effects.photometric` - ``PhotometricSettings``, ``SensorPipeline`` (radiance -> 8 bits); its response
  curve and quantisation in :mod:`bslam.effects.response`, its command-line options in :mod:`bslam.effects.options`
* :mod:`bslam.effects.agc` - the auto-exposure controller
* :mod:`bslam.effects.glare` - bloom and ghost flares
* :mod:`bslam.effects.calibration` - DSO ``pcalib.txt`` / ``vignette.png`` readers and writers
* :mod:`bslam.effects.timing`, :mod:`bslam.effects.timesampled` - rolling shutter / motion blur
"""

from __future__ import annotations

import importlib

_LAZY = {
    "PhotometricSettings": "bslam.effects.photometric",
    "SensorPipeline": "bslam.effects.photometric",
    "inverse_response": "bslam.effects.photometric",
    "vignette_map": "bslam.effects.photometric",
    "GlareSettings": "bslam.effects.glare",
    "apply_glare": "bslam.effects.glare",
    "sun_pixel_from_direction": "bslam.effects.glare",
    "add_photometric_arguments": "bslam.effects.options",
    "photometric_settings_from_args": "bslam.effects.options",
    "read_pcalib": "bslam.effects.calibration",
    "write_pcalib": "bslam.effects.calibration",
    "read_vignette": "bslam.effects.calibration",
    "write_vignette": "bslam.effects.calibration",
    "read_photometric_calibration": "bslam.effects.calibration",
    "irradiance_from_image": "bslam.effects.calibration",
}

__all__ = sorted(_LAZY)


def __getattr__(name):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'bslam.effects' has no attribute {name!r}")
    return getattr(importlib.import_module(mod), name)


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
