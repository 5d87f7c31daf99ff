"""Render a trajectory into a sequence folder (the layout of :mod:`bslam.sequence`): resumable, deterministic.

``render_sequence(scene, trajectory, camera, out_dir, ...)`` writes, besides the layout's files
(frames, ``times.txt`` with exposure times, ``camera.json``/``camera.txt``, ``ground_truth.tum``,
``meta.json``, ``pcalib.txt``/``vignette.png`` when the photometric model is not ideal):

* ``sensor_timing.json`` - timing settings, the definition of a frame's timestamp (the image centre line at
  mid-exposure: the instant its ground-truth pose refers to), the row-time formula and per-frame exposures;
* ``rolling_shutter.csv`` - per frame the first-read, middle and last-read rows' mid-exposure times and
  ``T_world_cam`` (see :mod:`bslam.effects.timing`);
* ``.bslam_render/NNNNNN.json`` - per-frame record (settings hash, PNG SHA-256, exposure, gain, image
  statistics, photometric state after the frame) that makes a run resumable.

Resume: a frame counts as done when its PNG exists, its record exists, the record's settings hash is this
run's and the PNG's SHA-256 matches the record. Rerunning the same call renders only what is missing and
continues the auto-exposure state from the last done frame; temporary files an interrupted atomic write
left behind (``*.tmp`` in ``frames/`` and ``.bslam_render/``, e.g. after ``kill -9``) are removed. A folder
rendered with other settings raises :class:`RenderError` naming the differing settings (``overwrite=True`` replaces it).
Those decisions are pure functions of :mod:`bslam.render.resume`; :func:`render_sequence` runs its named steps
(:func:`_check_args`, :func:`_render_settings`, :func:`~bslam.render.resume.prepare_folder`, then a
:class:`_SequenceJob`: header, frames on a writer thread, final metadata).

Determinism: frame ``k`` is rendered with seed ``SeedSequence([seed, k]).generate_state(1)[0]`` and the
photometric pipeline draws its noise from ``(seed, k)`` streams, so the same call gives the same PNG bytes,
in one go or resumed. The settings hash covers everything that changes pixels (scene identity and XML bytes,
camera, spp, sampler, integrator, seed, gray, timing, photometric settings, the trajectory) but not the
number of frames: a longer run extends a shorter one.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam._version import __version__
from bslam.camera import Camera
from bslam.effects.timing import (
    TIMING_DEFINITION,
    SensorTiming,
    rolling_shutter_records,
    write_rolling_shutter_csv,
    write_sensor_timing_json,
)
from bslam.errors import ConfigError, InputError, RenderError
from bslam.fsutil import atomic_write_bytes, atomic_write_json, check_output_dir
from bslam.render.camera import camera_for_scene, clip_for_scene
from bslam.render.memory import check_render_memory
from bslam.render.resume import (
    STATE_DIR,
    chunk_range,
    done_record,
    plan_frames,
    prepare_folder,
    remove_stale_tmp,
    settings_hash,
    state_to_load,
)
from bslam.sequence import (
    FRAMES_DIR,
    Sequence,
    encode_frame_png,
    frame_name,
    write_frame_png,
    write_sequence_header,
    write_times,
)
from bslam.trajectory import Trajectory

__all__ = ["render_sequence", "render_scene", "camera_for_scene", "frame_seed", "settings_hash", "STATE_DIR",
           "sun_pixel"]

_log = logging.getLogger("bslam.render")


def frame_seed(seed: int, k: int) -> int:
    """Render seed of frame ``k``: ``SeedSequence([seed, k]).generate_state(1)[0]`` (uint32)."""
    if int(seed) < 0 or int(k) < 0:
        raise InputError(f"frame_seed: seed and frame index must be >= 0, got {seed}, {k}")
    return int(np.random.SeedSequence([int(seed), int(k)]).generate_state(1)[0])


#: the modules whose code makes a frame's pixels (their source, and every bslam module they import, enters the
#: settings hash and the render stage's key: :func:`bslam.digest.code_fingerprint`)
RENDER_CODE = ("bslam.render.sequence", "bslam.render.renderer", "bslam.render.integrator", "bslam.render.bake",
               "bslam.render.denoise", "bslam.scenes.mipmap", "bslam.render.camera", "bslam.render.groundtruth",
               "bslam.effects", "bslam.effects.photometric", "bslam.effects.timing", "bslam.scenes.loader",
               "bslam.sequence")
#: installed packages whose versions enter the settings hash (with the Mitsuba variant, in the renderer's settings)
RENDER_BACKENDS = ("numpy", "mitsuba", "drjit", "numba", "pillow", "opencv-python-headless")


def _code_info() -> dict:
    from bslam.digest import code_fingerprint, package_versions_of

    return {"code": code_fingerprint(RENDER_CODE), "backends": package_versions_of(RENDER_BACKENDS)}


def _trajectory_digest(traj: Trajectory) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(traj.t_s, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(traj.T_world_cam, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def _scene_info(scene_obj, renderer) -> dict:
    """The scene's part of the settings: name, frame, and the contents it is made of: the SHA-256 of the XML, of
    every file it references and of its sidecar ``<stem>.json`` (a :class:`~bslam.scenes.SceneHandle`), or of
    every parameter of a raw ``mi.Scene`` (:func:`bslam.render.bake.scene_content_digest`)."""
    from bslam.digest import files_digest

    info = {"name": renderer.scene_name or str(getattr(scene_obj, "name", "") or ""),
            "T_scene_world": renderer.T_scene_world.tolist()}
    xml = getattr(scene_obj, "xml_path", None)
    if xml:
        p = Path(xml)
        info["xml_path"] = str(p)
    if callable(getattr(scene_obj, "files", None)):
        files = list(scene_obj.files())
        if xml and Path(xml).with_suffix(".json").is_file():
            files.append(Path(xml).with_suffix(".json"))
        info["files_sha256"] = files_digest(files, root=Path(xml).parent if xml else None)
    else:
        from bslam.render.bake import scene_content_digest

        info["content_sha256"] = scene_content_digest(getattr(scene_obj, "scene", scene_obj))
    up = getattr(scene_obj, "up_axis", None)
    if up is not None:
        info["up_axis"] = up
    tf = getattr(scene_obj, "texture_filter", None)
    if tf is not None:
        info["texture_filter"] = tf
    params = getattr(scene_obj, "params", None)
    if isinstance(params, dict):
        info["params"] = {k: (v if isinstance(v, (int, float, str, bool)) else _param_value(v, k))
                          for k, v in params.items()}
    return info


def _param_value(v, k):
    """A scene parameter that is not a plain number or string, losslessly (a list of numbers, an array)."""
    from bslam.digest import canonical

    try:
        return json.loads(canonical(v))
    except TypeError:
        raise InputError(f"render_sequence: scene parameter {k!r} = {v!r} ({type(v).__name__}) cannot enter the "
                         "settings hash; pass numbers or strings") from None


def sun_pixel(camera: Camera, T_world_cam, sun_direction_world) -> tuple[float, float] | None:
    """Continuous pixel coordinates of the sun (unit direction *towards* it, world), or ``None`` behind."""
    if sun_direction_world is None:
        return None
    d = np.asarray(sun_direction_world, dtype=np.float64)
    d_cam = np.asarray(T_world_cam)[:3, :3].T @ d  # d_cam = R_wc^T d_world
    if d_cam[2] <= 1e-6:
        return None
    uv = camera.project(d_cam)
    return float(uv[0]), float(uv[1])


def _load_scene(scene):
    if isinstance(scene, (str, Path)):
        try:
            from bslam.scenes import load_scene
        except ImportError as e:  # pragma: no cover - scenes is part of the package
            raise RenderError(f"cannot load scene {scene!r}: bslam.scenes unavailable ({e})") from e
        return load_scene(scene)
    return scene


def render_sequence(scene, trajectory: Trajectory, camera: Camera, out_dir, *, spp: int = 16, seed: int = 0,
                    gray: bool = True, sampler: str = "ldsampler", max_depth: int = 3, integrator=None,
                    timing: SensorTiming | None = None, photometric=None, progress: bool = True,
                    frames: int | None = None, overwrite: bool = False, renderer=None, denoise=False,
                    near_clip: float = 0.01, far_clip: float = 1.0e4, outputs=(), T_cam0_cam1=None,
                    frame_range: tuple[int, int] | None = None, lighting: str = "path",
                    bake=None, sun_radius_deg: float | None = None) -> Sequence | None:
    """Render ``trajectory`` with ``camera`` into the sequence folder ``out_dir`` and return it opened.

    Parameters
    ----------
    scene : scene handle (``bslam.scenes.load_scene``), ``mi.Scene``, or a world name / XML path (loaded with
        ``bslam.scenes.load_scene``)
    trajectory : ground truth; frame ``k`` is at ``trajectory.t_s[k]`` (the image centre line at mid-exposure)
        and rows/time samples between frames use its interpolation (extrapolated at the ends)
    camera : intrinsics (``fx == fy``)
    out_dir : sequence folder (created)
    spp, seed, sampler, max_depth, integrator, denoise, near_clip, far_clip, lighting, bake, sun_radius_deg : renderer
        settings
        (:class:`bslam.render.Renderer`; ``lighting='baked'`` bakes the scene's smooth lighting once, cached)
    gray : 8-bit gray frames (default) or RGB
    timing : :class:`SensorTiming` (rolling shutter, motion blur); default: global instantaneous shutter. The
        exposure *time* of each frame comes from the photometric pipeline (``PhotometricSettings.exposure_ms``
        or the auto exposure); a timing whose ``exposure_ms`` differs from ``photometric.exposure_ms`` raises.
    photometric : ``PhotometricSettings`` (default: ideal images) or a dict for ``PhotometricSettings.from_dict``
    progress : show a tqdm progress bar
    frames : render only the first ``frames`` frames (default all)
    overwrite : replace a folder rendered with other settings (otherwise that raises :class:`RenderError`)
    renderer : reuse an existing :class:`Renderer` for this scene and camera (its settings win over spp etc.)
    outputs : dense ground truth to write per frame, any of ``"depth"``, ``"normals"``, ``"flow"``
        (:mod:`bslam.render.groundtruth`; formats in :mod:`bslam.sequence`)
    T_cam0_cam1 : (4,4) stereo extrinsic (cam1 -> cam0, CV axes, metres): also render a second camera with the
        same intrinsics and time model into ``cam1/`` (layout in :mod:`bslam.sequence`)
    frame_range : ``(start, stop)``: render only the missing frames ``start <= k < stop`` and return ``None``
        without finishing the folder (a chunk of a long render run as its own task, e.g. by a study; several
        chunks may run at once on one folder). A later call without it renders what is still missing and
        finishes the folder; the frames are the same bytes as those of one serial call. With the closed-loop
        auto exposure (``exposure_mode = 'agc'``) a chunk needs frame ``start - 1`` done first.

    Returns
    -------
    :class:`bslam.sequence.Sequence` (``None`` with ``frame_range``)

    Before the scene is loaded, the output folder is checked (:func:`bslam.fsutil.check_output_dir`:
    :class:`~bslam.errors.OutputError`) and the memory the render needs is estimated
    (:mod:`bslam.render.memory`): beyond the machine's memory it raises :class:`RenderError` with the estimate.
    """
    args = _check_args(trajectory, camera, frames=frames, seed=seed, photometric=photometric, timing=timing,
                       outputs=outputs, T_cam0_cam1=T_cam0_cam1, frame_range=frame_range)
    timing, photometric = args.timing, args.photometric
    # before any work: a writable output folder, and a size that fits in memory
    check_output_dir(out_dir, "sequence folder")
    check_render_memory(camera.width, camera.height, spp if renderer is None else renderer.spp,
                        sampler if renderer is None else renderer.sampler,
                        timed=timing.line_delay_us > 0 or timing.motion_blur or not camera.is_pinhole,
                        denoise=bool(denoise) if renderer is None else getattr(renderer, "denoise", None) is not None)
    scene_obj = _load_scene(scene)
    if renderer is None:
        from bslam.render.renderer import Renderer

        renderer = Renderer(scene_obj, camera, spp=spp, sampler=sampler, max_depth=max_depth, seed=seed,
                            integrator=integrator, denoise=denoise, near_clip=near_clip, far_clip=far_clip,
                            lighting=lighting, bake=bake, sun_radius_deg=sun_radius_deg)
    elif renderer.camera != camera:
        raise InputError("render_sequence: the given renderer was built for another camera")
    out = Path(out_dir)
    settings = _render_settings(scene_obj, renderer, trajectory, args, seed, gray)
    shash = settings_hash(settings)
    prepare_folder(out, settings, shash, overwrite)
    job = _SequenceJob(out, scene_obj, renderer, camera, trajectory, args, seed, gray, shash)
    job.write_header(settings)
    remove_stale_tmp(out, args.chunk)
    # which frames are done, which to render
    records: list[dict | None] = [done_record(out, k, shash) for k in range(args.n)]
    agc = photometric.exposure_mode == "agc"
    todo = plan_frames([r is not None for r in records], args.chunk, agc, where=str(out))
    t_render = job.render(todo, records, agc, progress)
    if args.chunk is not None:
        return None
    job.finish(records, len(todo), t_render)
    return Sequence.open(out)


@dataclass(frozen=True)
class _Args:
    """:func:`render_sequence`'s arguments, checked (:func:`_check_args`)."""

    n: int  #: frames to render (the first ``n`` poses)
    n_total: int  #: poses of the trajectory
    photometric: object  #: PhotometricSettings
    timing: SensorTiming
    outputs: tuple  #: dense ground-truth outputs, sorted
    T_cam0_cam1: np.ndarray | None  #: (4,4) stereo extrinsic or None
    chunk: range | None  #: the frames of ``frame_range``, or None


def _check_args(trajectory, camera, *, frames=None, seed=0, photometric=None, timing=None, outputs=(),
                T_cam0_cam1=None, frame_range=None) -> _Args:
    """Check :func:`render_sequence`'s arguments before any work (no file is read or written); a wrong one raises
    :class:`InputError` or :class:`ConfigError` naming it. ``photometric``: ``PhotometricSettings``, a dict for
    ``PhotometricSettings.from_dict`` or ``None`` (ideal); ``timing`` ``None``: a global shutter with the
    photometric exposure."""
    from bslam.effects.photometric import PhotometricSettings
    from bslam.render.groundtruth import OUTPUTS

    if not isinstance(trajectory, Trajectory):
        raise InputError(f"render_sequence: trajectory must be a Trajectory, got {type(trajectory).__name__}")
    if not isinstance(camera, Camera):
        raise InputError(f"render_sequence: camera must be a Camera, got {type(camera).__name__}")
    n_total = len(trajectory)
    if frames is None:
        n = n_total
    else:
        if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
            raise InputError(f"render_sequence: frames must be a positive integer, got {frames!r}")
        if frames > n_total:
            raise InputError(f"render_sequence: frames={frames} but the trajectory has {n_total} poses")
        n = int(frames)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"render_sequence: seed must be an integer >= 0, got {seed!r}")
    if photometric is None:
        photometric = PhotometricSettings()
    elif isinstance(photometric, dict):
        photometric = PhotometricSettings.from_dict(photometric)
    elif not isinstance(photometric, PhotometricSettings):
        raise InputError(f"render_sequence: photometric must be PhotometricSettings or a dict, got "
                         f"{type(photometric).__name__}")
    if timing is None:
        timing = SensorTiming(exposure_ms=photometric.exposure_ms)
    elif not isinstance(timing, SensorTiming):
        raise InputError(f"render_sequence: timing must be a SensorTiming, got {type(timing).__name__}")
    elif abs(timing.exposure_ms - photometric.exposure_ms) > 1e-12:
        raise ConfigError(f"render_sequence: timing.exposure_ms = {timing.exposure_ms} but photometric.exposure_ms "
                          f"= {photometric.exposure_ms}; the exposure time comes from the photometric pipeline - "
                          "set PhotometricSettings.exposure_ms (or leave the timing's at the same value)")
    outputs = tuple(sorted(set(outputs or ())))
    if set(outputs) - set(OUTPUTS):
        raise ConfigError(f"render_sequence: unknown outputs {sorted(set(outputs) - set(OUTPUTS))}; choose from "
                          f"{list(OUTPUTS)}")
    if T_cam0_cam1 is not None:
        T_cam0_cam1 = geo.validate_poses(T_cam0_cam1, "T_cam0_cam1")[0]
    return _Args(n=n, n_total=n_total, photometric=photometric, timing=timing, outputs=outputs,
                 T_cam0_cam1=T_cam0_cam1, chunk=chunk_range(frame_range, n))


def _render_settings(scene_obj, renderer, trajectory, args: _Args, seed, gray) -> dict:
    """Everything that changes a frame's pixels (its hash is the folder's settings hash; module docstring)."""
    settings = {
        "scene": _scene_info(scene_obj, renderer),
        "renderer": renderer.settings(),
        "seed": int(seed),
        "gray": bool(gray),
        "timing": args.timing.to_dict(),
        "photometric": args.photometric.to_dict(),
        "trajectory": {"name": trajectory.name, "poses": args.n_total, "sha256": _trajectory_digest(trajectory)},
        **_code_info(),
    }
    if args.outputs:  # only when used: older folders keep their settings hash
        settings["outputs"] = list(args.outputs)
    if args.T_cam0_cam1 is not None:
        settings["rig"] = {"T_cam0_cam1": args.T_cam0_cam1.tolist()}
    return settings


#: frames handed to the writer thread and not yet written, at most
WRITE_AHEAD = 2


class _SequenceJob:
    """One :func:`render_sequence` call on its folder, after the checks, in steps: :meth:`write_header`, the frames
    (:meth:`render`, one :meth:`render_frame` each) and the final metadata (:meth:`finish`)."""

    def __init__(self, out: Path, scene_obj, renderer, camera: Camera, trajectory, args: _Args, seed, gray, shash):
        from bslam.effects.photometric import SensorPipeline

        self.out, self.renderer, self.camera, self.trajectory, self.args = out, renderer, camera, trajectory, args
        self.seed, self.gray, self.shash = seed, gray, shash
        self.timing, self.n = args.timing, args.n
        self.gt = trajectory[:args.n]
        self.sun_dir = getattr(scene_obj, "sun_direction_world", None)
        self.pipe = SensorPipeline(args.photometric, camera, np.random.default_rng(
            np.random.SeedSequence([int(seed), 0x9E3779B9])))
        self.meta: dict = {}
        self.extra: _Extras | None = None

    def write_header(self, settings: dict) -> None:
        """The header: ``meta.json`` (status incomplete), times (nominal exposures), intrinsics, ground truth, timing
        records, calibration, and the second camera's and the outputs' parts (:class:`_Extras`)."""
        out, camera, photometric, n, gt = self.out, self.camera, self.args.photometric, self.n, self.gt
        self.meta = {
            "bslam_version": __version__,
            "settings": settings,
            "settings_hash": self.shash,
            "status": "incomplete",
            "frames": n,
            "frame_seed": "SeedSequence([seed, k]).generate_state(1)[0]",
            "frame_time": TIMING_DEFINITION,
            "photometric": self.pipe.metadata(),
            "files": {"sensor_timing": "sensor_timing.json", "rolling_shutter": "rolling_shutter.csv",
                      "state": f"{STATE_DIR}/NNNNNN.json"},
        }
        nominal = np.full(n, photometric.exposure_ms)
        write_sequence_header(out, camera, gt, self.meta, exposure_ms=nominal)
        rec = rolling_shutter_records(self.trajectory, self.timing, camera.height, frame_times_s=gt.t_s)
        write_rolling_shutter_csv(out / "rolling_shutter.csv", rec)
        self.pipe.write_calibration(out)
        (out / STATE_DIR).mkdir(parents=True, exist_ok=True)
        self.extra = _Extras(out, self.renderer, self.trajectory, self.timing, self.args.outputs, self.args.T_cam0_cam1,
                             gt, self.meta, photometric, self.seed, self.gray, sun_dir=self.sun_dir, nominal_ms=nominal)

    def render_frame(self, k: int) -> tuple[Path, bytes, dict]:
        """Render, process and encode frame ``k`` (the pipeline in its state after frame ``k - 1``), and its cam1
        frame and outputs; returns ``(PNG path, PNG bytes, record)``."""
        t0 = time.perf_counter()
        exposure_ms, gain = self.pipe.next_exposure(k)
        T_k = self.gt.T_world_cam[k]
        rad = self.renderer.render_timed(self.trajectory, float(self.gt.t_s[k]), self.timing,
                                         seed=frame_seed(self.seed, k), exposure_ms=exposure_ms)
        img, stats = self.pipe.process(rad, exposure_ms, gain, sun_pixel=sun_pixel(self.camera, T_k, self.sun_dir),
                                       gray=self.gray, frame=k)
        png_path = self.out / FRAMES_DIR / f"{frame_name(k)}.png"
        png = encode_frame_png(img, png_path)
        r = {"frame": k, "settings_hash": self.shash, "png_sha256": hashlib.sha256(png).hexdigest(),
             "exposure_ms": float(exposure_ms), "gain": float(gain), "seed": frame_seed(self.seed, k),
             "stats": stats, "photometric_state": self.pipe.state_dict(),
             "files": self.extra.frame(k, exposure_ms, gain),
             "render_s": time.perf_counter() - t0}
        return png_path, png, r

    def render(self, todo: list[int], records: list, agc: bool, progress: bool) -> float:
        """Render the frames ``todo`` in order, filling ``records``; returns the seconds spent rendering.

        PNG encoding and the two atomic writes (each with its fsync) of frame k run on one writer thread while
        frame k + 1 renders; at most :data:`WRITE_AHEAD` frames wait there, in order, and a write's error is raised
        here. Interrupted or failed, the frames already handed over finish writing."""
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=self.n, initial=self.n - len(todo), unit="frame", desc=f"render {self.out.name}",
                       dynamic_ncols=True)
        pipe_after = -1  # the pipeline's state is the one after this frame
        t_render = 0.0
        writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bslam-frame-writer")
        pending: deque = deque()

        def wait_one():
            pending.popleft().result()
            if bar is not None:
                bar.update(1)
        try:
            for k in todo:
                if state_to_load(k, pipe_after, agc, records[k - 1] is not None if k > 0 else False):
                    self.pipe.load_state_dict(records[k - 1]["photometric_state"])
                pipe_after = k - 1
                png_path, png, r = self.render_frame(k)
                while len(pending) >= WRITE_AHEAD:
                    wait_one()
                # the record after its PNG: a frame whose record is missing (interrupted here) renders again
                pending.append(writer.submit(_write_frame, png_path, png,
                                             self.out / STATE_DIR / f"{frame_name(k)}.json", r))
                records[k] = r
                pipe_after = k
                t_render += r["render_s"]
            while pending:
                wait_one()
        finally:
            writer.shutdown(wait=True)
            if bar is not None:
                bar.close()
        return t_render

    def finish(self, records: list[dict], rendered: int, t_render: float) -> None:
        """Every frame done: the actual exposures into ``times.txt`` and ``sensor_timing.json``, the final
        ``meta.json`` (status complete)."""
        out, meta = self.out, self.meta
        exposure = np.array([r["exposure_ms"] for r in records])
        # DSO's image model I = G(t V B) has no separate gain: times.txt carries t * g (the photometric
        # exposure); sensor_timing.json keeps the exposure *time*, which sets the motion-blur window.
        dso_exposure = np.array([r["exposure_ms"] * r["gain"] for r in records])
        write_times(out / "times.txt", self.gt.t_s, dso_exposure)
        write_sensor_timing_json(out / "sensor_timing.json", self.timing, self.camera.height, exposure_ms=exposure)
        self.extra.finish(dso_exposure)
        meta["status"] = "complete"
        meta["rendered_this_run"] = rendered
        meta["render_seconds_this_run"] = t_render
        meta["gain"] = [r["gain"] for r in records]
        meta["mean_brightness"] = [r["stats"]["mean_brightness"] for r in records]
        atomic_write_json(out / "meta.json", meta)


def _write_frame(png_path: Path, png: bytes, record_path: Path, record: dict) -> None:
    """One frame's files, each atomically: its PNG, then its resume record."""
    atomic_write_bytes(png_path, png)
    atomic_write_json(record_path, record)


class _Extras:
    """The second camera and the dense outputs of :func:`render_sequence` (one frame at a time)."""

    def __init__(self, out, renderer, trajectory, timing, outputs, T_cam0_cam1, gt, meta, photometric, seed, gray,
                 sun_dir, nominal_ms):
        from bslam.effects.photometric import SensorPipeline
        from bslam.sequence import CAM1_DIR, RIG_FILE, write_rig

        self.out, self.renderer, self.trajectory, self.timing = Path(out), renderer, trajectory, timing
        self.outputs, self.T01, self.gt, self.seed, self.gray, self.sun_dir = outputs, T_cam0_cam1, gt, seed, gray, sun_dir
        cam = renderer.camera
        self.cam1_dir = self.out / CAM1_DIR
        if outputs:
            meta["files"]["outputs"] = {k: f"{k}/NNNNNN.npy" for k in outputs}
            if "flow" in outputs:
                meta["files"]["outputs"]["flow_valid"] = "flow_valid/NNNNNN.png"
            meta["outputs"] = "dense ground truth at pixel centres: see bslam.sequence (depth = range [m])"
        if T_cam0_cam1 is None:
            self.pipe1 = None
            return
        # camera 1: same photometric settings, its own noise streams; exposure and gain follow camera 0
        self.pipe1 = SensorPipeline(photometric, cam, np.random.default_rng(
            np.random.SeedSequence([int(seed), 0x9E3779B9, 1])))
        write_rig(self.out / RIG_FILE, T_cam0_cam1)
        meta["files"]["rig"] = RIG_FILE
        meta["files"]["cam1"] = f"{CAM1_DIR}/"
        gt1 = Trajectory(gt.t_s, gt.T_world_cam @ T_cam0_cam1, name="ground_truth_cam1")
        meta1 = {"bslam_version": meta["bslam_version"], "camera": "cam1 of the rig in ../rig.json",
                 "settings_hash": meta["settings_hash"], "photometric": self.pipe1.metadata()}
        write_sequence_header(self.cam1_dir, cam, gt1, meta1, exposure_ms=nominal_ms)
        self.pipe1.write_calibration(self.cam1_dir)

    def frame(self, k: int, exposure_ms: float, gain: float) -> dict:
        """Render camera 1 and the outputs of frame ``k``; returns ``{relative path: sha256}`` of the files."""
        from bslam.render.groundtruth import forward_flow, frame_geometry, write_outputs

        written = {}
        t_k = float(self.gt.t_s[k])
        name = frame_name(k)
        if self.T01 is not None:
            s1 = int(np.random.SeedSequence([int(self.seed), int(k), 1]).generate_state(1)[0])
            rad = self.renderer.render_timed(self.trajectory, t_k, self.timing, seed=s1, exposure_ms=exposure_ms,
                                             T_cam0_cam=self.T01)
            img, _ = self.pipe1.process(rad, exposure_ms, gain, gray=self.gray, frame=k,
                                        sun_pixel=sun_pixel(self.renderer.camera, self.gt.T_world_cam[k] @ self.T01,
                                                            self.sun_dir))
            p = write_frame_png(self.cam1_dir / FRAMES_DIR / f"{name}.png", img)
            written[str(p.relative_to(self.out))] = p
        if self.outputs:
            rigs = [(self.out, None)] + ([(self.cam1_dir, self.T01)] if self.T01 is not None else [])
            has_next = k + 1 < len(self.trajectory)
            for root, T in rigs:
                geom = frame_geometry(self.renderer, self.trajectory, t_k, self.timing, T_cam0_cam=T)
                flow = None
                if "flow" in self.outputs and has_next:
                    flow = forward_flow(self.renderer, geom, self.trajectory, float(self.trajectory.t_s[k + 1]),
                                        self.timing, T_cam0_cam=T)
                for p in write_outputs(root, name, self.outputs, geom, flow).values():
                    written[str(p.relative_to(self.out))] = p
        return {rel: hashlib.sha256(p.read_bytes()).hexdigest() for rel, p in written.items()}

    def finish(self, dso_exposure) -> None:
        if self.T01 is not None:
            write_times(self.cam1_dir / "times.txt", self.gt.t_s, dso_exposure)


#: the smallest and largest sun disc radius bslam_path draws [deg] (a Blender Angle of 0 is a point sun)
SUN_RADIUS_RANGE_DEG = (0.005, 9.9)


def sun_radius_for_angle(angle_deg: float) -> float:
    """The disc radius [deg] for a sun of apparent diameter ``angle_deg`` (Blender's sun Angle), within
    :data:`SUN_RADIUS_RANGE_DEG` (a log line says when it is clipped)."""
    a = float(angle_deg)
    if not (math.isfinite(a) and 0.0 <= a <= 180.0):
        raise ConfigError(f"sun angle must be in [0, 180] deg, got {angle_deg!r}")
    lo, hi = SUN_RADIUS_RANGE_DEG
    r = min(max(a / 2.0, lo), hi)
    if r != a / 2.0:
        _log.warning("sun angle %.4g deg: bslam draws the sun's disc with radius %.4g deg (its range is %s)", a, r,
                     SUN_RADIUS_RANGE_DEG)
    return r


def view_notes(view) -> list:
    """What bslam does not reproduce of a Blender export's colour management (``meta['blender_view']``): bslam's
    8-bit frames use the sRGB response of Blender's Standard view transform, no look, exposure 0, gamma 1."""
    if not view:
        return []
    out = []
    vt = view.get("view_transform")
    if vt != "Standard":
        out.append(f"Blender's view transform is {vt!r}: bslam's frames use an sRGB response, as Blender's 'Standard' "
                   "does, and do not reproduce it (tones differ; set Standard in Blender to compare)")
    if view.get("look", "None") not in ("None", "", None):
        out.append(f"Blender's look {view['look']!r} is not reproduced")
    if abs(float(view.get("exposure", 0.0))) > 1e-9:
        out.append(f"Blender's exposure {view['exposure']:+g} EV is not applied (bslam's exposure: "
                   "PhotometricSettings.exposure_ms / --exposure-ms; x 2^EV)")
    if abs(float(view.get("gamma", 1.0)) - 1.0) > 1e-9:
        out.append(f"Blender's display gamma {view['gamma']:g} is not applied")
    return out


def render_scene(source, out_dir, *, trajectory=None, frames: int | None = None, fps: float = 25.0,
                 width: int | None = None, height: int | None = None, fov_x_deg: float | None = None,
                 cx: float | None = None, cy: float | None = None, up_axis: str | None = None,
                 params: dict | None = None, sun=None, sun_ahead_elevation_deg: float | None = None,
                 lens: dict | None = None, addon_fixes: bool = True, sun_angle_deg: float | None = None,
                 **render_kwargs) -> Sequence:
    """Load a world or XML (``bslam.scenes.load_scene``), pick the camera and trajectory, render the sequence.

    Parameters
    ----------
    source : shipped world name or Mitsuba XML path
    out_dir : sequence folder
    trajectory : a :class:`Trajectory`, a trajectory file (TUM or Blender camera JSON export, told apart by
        content: :func:`bslam.trajectory.read_trajectory`), or ``None``: the scene's default trajectory at ``fps``
        (shipped worlds), else the XML's own camera held still for ``frames`` frames (default 1), as Mitsuba
        renders the file
    frames : render only the first ``frames`` frames
    width, height, fov_x_deg, cx, cy : intrinsics (see :func:`camera_for_scene`: by default every intrinsic of
        the XML's sensor, else those of a Blender camera export given as ``trajectory``); the XML sensor's
        near and far clip distances are used too
    up_axis, params, sun, addon_fixes : passed to ``load_scene`` (``addon_fixes=False``: an XML the mitsuba-blender
        add-on wrote is rendered as written, its conversion errors included)
    sun_ahead_elevation_deg : put the sun straight ahead of the first frame at this elevation (contre-jour)
    lens : ``{"model": "radtan" | "equidistant", "distortion": [...], "focal_px": f (optional, replaces fx = fy)}``:
        render through that lens model (:class:`bslam.camera.Camera`)
    sun_angle_deg : the sun's apparent diameter [deg] (``sun_radius_deg`` = half of it); default: a Blender camera
        export's sun lamp Angle (``scripts/blender_export_camera.py`` version 2), else
        :data:`bslam.render.integrator.SUN_RADIUS_DEG` as radius. A Blender export whose colour management is not
        Blender's Standard view (bslam's sRGB response) is named in a log line: its frames will differ in tone.
    render_kwargs : passed to :func:`render_sequence` (spp, seed, gray, timing, photometric, overwrite, outputs,
        T_cam0_cam1, ...)
    """
    from bslam.scenes import load_scene
    from bslam.scenes.sun import sun_ahead
    from bslam.trajectory import read_trajectory

    if sun_ahead_elevation_deg is not None and sun is not None:
        raise ConfigError("render_scene: give sun or sun_ahead_elevation_deg, not both")
    check_output_dir(out_dir, "sequence folder")  # before loading the scene
    handle = load_scene(source, up_axis=up_axis, params=params, sun=sun, addon_fixes=addon_fixes)
    if trajectory is None:
        traj = handle.default_trajectory(fps) if handle.has_default_trajectory else handle.still_trajectory(
            frames or 1, fps)
    elif isinstance(trajectory, Trajectory):
        traj = trajectory
    else:
        traj = read_trajectory(trajectory)
    if sun_ahead_elevation_deg is not None:
        handle = load_scene(source, up_axis=up_axis, params=params, addon_fixes=addon_fixes,
                            sun=sun_ahead(traj, 0, elevation_deg=float(sun_ahead_elevation_deg)))
    cam = camera_for_scene(handle, width, height, fov_x_deg, cx, cy, fallback=traj.meta.get("camera"))
    if lens:
        import dataclasses

        f = lens.get("focal_px")
        cam = dataclasses.replace(cam, model=str(lens.get("model", "pinhole")),
                                  distortion=tuple(lens.get("distortion") or ()),
                                  **({} if f is None else {"fx": float(f), "fy": float(f)}))
    angle = sun_angle_deg
    bsun = traj.meta.get("blender_sun")
    if angle is None and bsun is not None and handle.sun_direction_world is not None:
        angle = float(bsun["angle_deg"])
    if angle is not None:
        render_kwargs.setdefault("sun_radius_deg", sun_radius_for_angle(angle))
    for line in view_notes(traj.meta.get("blender_view")):
        _log.warning("%s: %s", traj.meta.get("source", traj.name), line)
    near, far = clip_for_scene(handle)
    render_kwargs.setdefault("near_clip", near)
    render_kwargs.setdefault("far_clip", far)
    return render_sequence(handle, traj, cam, out_dir, frames=frames, **render_kwargs)
