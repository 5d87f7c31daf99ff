"""Built-in direct sparse odometry (backend ``builtin``).

Written from the paper (Engel, Koltun, Cremers, "Direct Sparse Odometry", TPAMI 2017) and our own
understanding; no upstream code. Components:

* :mod:`.frames` - image pyramid (2x2 averaging), gradients, region-adaptive gradient-based
  point selection (32x32 blocks, cells adapted to the wanted count, coarser-level fallback);
* :mod:`.tracker` - coarse-to-fine frame-to-keyframe alignment (8-pixel pattern, Huber,
  affine brightness ``(a, b)``, exposure times), constant-motion prior, alternative hypotheses,
  failure detection;
* :mod:`.window` - candidate points with depth filters (epipolar search), activation over a
  distance grid, windowed photometric bundle adjustment (LM, Schur complement over inverse
  depths), marginalisation of points and keyframes into a Gaussian prior, outlier removal;
* :mod:`.bootstrap` - feature-based two-view initialisation with a cheirality check (documented
  replacement of the paper's direct initialiser; see its docstring);
* :mod:`.photometric` - inverse response / vignette correction;
* :mod:`.kernels` - numba kernels (compiled on first use and cached on disk);
* :mod:`.system` - :class:`DSO`, the frame-by-frame API (a tracked frame's depth-filter update runs on a
  second thread while the next frame is tracked, with the bits of one thread: ``overlap_tracing``);
* :mod:`.synthetic` - a small ray caster of textured planes used by the tests.

``run_builtin(sequence, preset="default", **overrides)`` is the VO-interface runner.

Where we differ from the paper (on purpose, measured):

* Initialisation is a feature-based two-view bootstrap (MAGSAC++ essential matrix, cheirality),
  not the paper's direct coarse-to-fine initialiser, which can lock onto an inverted depth map
  under slow forward motion. Frames before it are NOT_INITIALISED; once initialised, the buffered
  bootstrap frames are tracked against the first keyframe and get poses (``backfill_bootstrap``).
* By default marginalisation has no first-estimate Jacobians; the prior is re-centred at the current
  estimate. Without them the points' Schur prior injects scale information that is not there, so
  by default points leaving the window are dropped (``marginalize_points=False``; keyframes are
  still marginalised into the prior). ``first_estimate_jacobians=True`` linearises every residual's
  geometry and the prior at the keyframes' first estimates (the paper's FEJ), so that the prior keeps
  the gauge unobservable; with ``marginalize_points=True`` it is a consistent marginalisation prior,
  but it is not the default: measured (issue 27) it does not beat dropping the points (demo route,
  4 sampler seeds: 17.7-23.0 mm against 7.3-23.3 mm). Measured with ``benchmarks/vo.py`` on the four shipped worlds
  (250 frames, 320x240): with the points' prior scale drift 6-73 % and ATE 0.2-1.6 m, with the
  points dropped 0.05-2 % and 1-3 cm. (Before, the well-observed points were marginalised and the
  weak ones' frame terms stayed in the prior as if their depths were known: ATE 0.4-1.4 cm from an
  over-confident prior that happened to hold the scale.)
* Noisy input (few render samples per pixel) gets a small Gaussian pre-filter and proportionally
  larger photometric thresholds (``prefilter_sigma``, ``noise_adaptive``); brightness is fixed
  when exposure times are given and constant or the response is known (``brightness="auto"``),
  since a free affine gain on noisy images drifts (regression dilution).
* A keyframe leaves the window once fewer of its points than ``kf_min_points_fraction`` (20 %) of
  those ever activated in it are in view of the new keyframe (the paper: 5 % of its points, immature
  ones included); without a marginalisation prior that keeps the window tied to them, old keyframes
  seen across a turn through a few points tilted the window (issue 27).
* Reported poses: a keyframe reports its pose of the last window fit that held both it and the
  keyframe made after it (for most, their last fit); a frame tracked against it, its relative pose
  times that. A keyframe the distance score keeps long drifts with the window after its neighbours
  in time have left; its final pose no longer fits theirs (issue 27).
* Each residual pattern pixel is projected with the host point's depth (no separate per-pixel
  depths); coarse tracking levels use at most one point per 2x2 pixels.
"""

from __future__ import annotations

import time

import numpy as np

from bslam.dso.interface import VOResult, register_backend
from bslam.errors import ConfigError

from . import kernels
from .photometric import Photometric
from .settings import PRESETS, DSOSettings
from .system import DSO, FrameOutput

__all__ = ["DSO", "DSOSettings", "FrameOutput", "PRESETS", "Photometric", "prefetched", "run_builtin", "run_frames"]


def _settings(preset, overrides) -> DSOSettings:
    if isinstance(preset, DSOSettings):
        return preset.replace(**overrides) if overrides else preset
    return DSOSettings.preset(str(preset), **overrides)


def prefetched(load, n: int, ahead: int = 2):
    """``load(0), ..., load(n - 1)`` in order, each read on a second thread up to ``ahead`` frames before it is
    used (PNG decoding releases the GIL: it runs beside the VO). A frame that fails to load raises its error when
    its turn comes, as a plain loop would; a consumer that stops early leaves no reads behind."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    if ahead < 1:
        raise ValueError(f"ahead must be >= 1, got {ahead}")
    ex = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bslam-frame-reader")
    try:
        jobs = deque(ex.submit(load, k) for k in range(min(ahead, n)))
        nxt = len(jobs)
        while jobs:
            img = jobs.popleft().result()
            if nxt < n:
                jobs.append(ex.submit(load, nxt))
                nxt += 1
            yield img
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def run_frames(camera, frames, t_s, exposure_ms=None, settings: DSOSettings | None = None,
               photometric: Photometric | None = None, progress=None) -> VOResult:
    """Run the built-in DSO on an iterable of uint8 gray frames; returns a :class:`VOResult`.

    The parallel kernels use :func:`bslam.dso.builtin.kernels.use_threads` threads (``OMP_NUM_THREADS`` where set);
    the result is the same bit for bit for any number."""
    kernels.use_threads()
    dso = DSO(camera, settings, photometric)
    t0 = time.perf_counter()
    for k, img in enumerate(frames):
        dso.track(img, float(t_s[k]), None if exposure_ms is None else float(exposure_ms[k]))
        if progress is not None:
            progress(k)
    res = dso.result()
    res.timings["wall_s"] = time.perf_counter() - t0
    return res


def run_builtin(sequence, preset="default", use_photometric: bool = True, max_frames: int | None = None,
                progress=None, **overrides) -> VOResult:
    """VO-interface runner: the built-in DSO over a :class:`bslam.datasets.bslam_layout.Sequence`.

    Parameters
    ----------
    sequence : opened sequence (frames, times, camera; optional exposure, pcalib, vignette)
    preset : ``"default"``, ``"fast"`` or a :class:`DSOSettings`
    use_photometric : apply ``pcalib.txt`` / ``vignette.png`` and exposure times when present
    max_frames : process only the first frames (testing)
    **overrides : any :class:`DSOSettings` field
    """
    try:
        s = _settings(preset, overrides)
    except TypeError as e:
        raise ConfigError(str(e)) from None
    photo = None
    ex = None
    if use_photometric:
        sw, sh = sequence.stored_size  # the vignette is on the stored images' grid: moved like the frames
        photo = Photometric.from_files(sequence.pcalib_path, sequence.vignette_path, (sh, sw))
        if photo.vignette is not None and not sequence.frames_as_stored:
            photo = Photometric(photo.inverse_response, sequence.rectify(photo.vignette))
        ex = sequence.exposure_ms
    n = len(sequence) if max_frames is None else min(len(sequence), int(max_frames))
    frames = prefetched(sequence.load_frame, n)
    res = run_frames(sequence.camera, frames, sequence.t_s[:n], None if ex is None else ex[:n], s, photo, progress)
    res.meta["sequence"] = str(sequence.root)
    res.meta["photometric"] = {"pcalib": photo is not None and photo.inverse_response is not None,
                               "vignette": photo is not None and photo.vignette is not None,
                               "exposure": ex is not None}
    if n < len(sequence):  # pad to the sequence length: frames not processed have no pose
        m = len(sequence) - n
        res = VOResult(sequence.t_s, np.concatenate([res.T_vo_cam, np.full((m, 4, 4), np.nan)]),
                       np.concatenate([res.status, np.full(m, 1, np.int8)]),
                       np.concatenate([res.is_keyframe, np.zeros(m, bool)]), res.points_vo,
                       np.concatenate([res.segment, np.full(m, -1)]), res.timings, res.backend, res.meta)
    return res


register_backend("builtin", run_builtin)
