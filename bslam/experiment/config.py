"""Experiment configuration: TOML files with the same structure as these dataclasses.

An experiment file has one table per stage; every key is optional (defaults below)::

    name = "demo"                 # run name
    output = "runs/demo"          # run folder; relative paths: to the current directory
    seed = 0                      # master seed (render, GNSS and Monte Carlo seeds derive from it)

    [scene]        name = "city_loop"   # shipped world name, or a Mitsuba XML path (relative to this file)
    [trajectory]   source = "default"   # "default" (the scene's), "file", "straight", "loop"
    [camera]       width = 424  height = 320  fov_x_deg = 70.0  model = "pinhole"  stereo_baseline_m = 0.0
    [render]       spp = 16  sampler = "ldsampler"  outputs = ["depth", "normals", "flow"]  options = {...}
    [effects]      photometric = {...}  timing = {...}
    [gnss]         sigma_h_m = 1.0 ...  (any :class:`bslam.gnss.simulate.GnssConfig` key), or file = "log.nmea"
    [imu]          enabled = true  rate_hz = 200 ...  (any :class:`bslam.imu.ImuConfig` key; off by default)
    [export]       formats = ["rosbag2", "mcap", "euroc", "kitti", "tum-mono"]  (the sequence + IMU + GNSS; none by default)
    [vo]           backend = "builtin"  # "builtin", "upstream", or "file" with file = "vo.tum"
                   sequence = "dataset/"  # optional: VO on this folder (TUM-mono, EuRoC, KITTI, a render), no render
    [fusion]       cases = ["gps", "vo-velocity", ...]  sweep_periods = [...]  monte_carlo_runs = 20
    [evaluation]   vo_align = "sim3"  rpe_delta_m = 1.0
    [logging]      rerun = true  plots = true

Input paths inside the file (scene XML, trajectory file, GNSS log, VO result) are relative to the
TOML file's folder; ``output`` is relative to the current directory. Unknown keys and bad values
raise :class:`~bslam.errors.ConfigError` naming the key and the file. Reading and writing TOML text:
:mod:`bslam.experiment.toml_io`.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from bslam.errors import ConfigError
from bslam.experiment.toml_io import read_toml, to_toml
from bslam.limits import limit

__all__ = [
    "SceneConfig",
    "TrajectoryConfig",
    "CameraConfig",
    "RenderConfig",
    "EffectsConfig",
    "GnssSection",
    "ImuSection",
    "ExportConfig",
    "VOConfig",
    "FusionConfig",
    "EvaluationConfig",
    "LoggingConfig",
    "ExperimentConfig",
    "load_experiment",
    "experiment_from_dict",
    "experiment_to_dict",
    "to_toml",
    "read_toml",
]


# ----------------------------------------------------------------------------- sections

@dataclass
class SceneConfig:
    """``[scene]``: the world to render."""

    name: str = "city_loop"  #: shipped world name (``bslam scenes list``) or a Mitsuba XML path
    up_axis: str = ""  #: "z" (our worlds), "y" (mitsuba-blender exports); "" = the scene's default
    params: dict = field(default_factory=dict)  #: XML ``$`` parameters passed through
    sun: dict = field(default_factory=dict)  #: sun placement passed to the scene loader (e.g. contre-jour)

    def validate(self, err):
        if not self.name:
            err("name", "must name a shipped world or an XML file")
        if self.up_axis not in ("", "y", "z"):
            err("up_axis", f"must be 'y', 'z' or '' (scene default), got {self.up_axis!r}")


@dataclass
class TrajectoryConfig:
    """``[trajectory]``: the camera path (ground truth)."""

    source: str = "default"  #: "default" (the scene's), "file" (TUM / Blender camera JSON), "straight", "loop"
    file: str = ""  #: trajectory file when source = "file"
    frames: int = 250  #: number of frames (0 = all of the trajectory)
    start_frame: int = 0  #: skip this many frames of the trajectory
    fps: float = 25.0  #: frame rate [1/s] for generated / default trajectories
    params: dict = field(default_factory=dict)  #: generator keyword arguments (straight/loop); default: spec changes (speed_mps)

    def validate(self, err):
        if self.source not in ("default", "file", "straight", "loop"):
            err("source", f"must be 'default', 'file', 'straight' or 'loop', got {self.source!r}")
        if self.source == "file" and not self.file:
            err("file", "is required when source = 'file'")
        if self.frames < 0:
            err("frames", f"must be >= 0, got {self.frames}")
        if self.frames > limit("frames") or self.start_frame > limit("frames"):
            key = "frames" if self.frames > limit("frames") else "start_frame"
            err(key, f"{getattr(self, key):,} is more than the limit of {limit('frames'):,} frames of a trajectory "
                     f"(bslam.limits; set BSLAM_MAX_FRAMES to lift it if you mean it)")
        if self.start_frame < 0:
            err("start_frame", f"must be >= 0, got {self.start_frame}")
        if not (self.fps > 0 and math.isfinite(self.fps)):
            err("fps", f"must be positive, got {self.fps}")


@dataclass
class CameraConfig:
    """``[camera]``: pinhole intrinsics (from a horizontal field of view, or explicit ``fx``...)."""

    width: int = 424
    height: int = 320
    fov_x_deg: float = 70.0  #: horizontal field of view [deg] (used when fx = 0)
    fx: float = 0.0  #: focal length [px]; 0 = from fov_x_deg
    fy: float = 0.0  #: 0 = fx
    cx: float = -1.0  #: principal point [px, continuous coordinates]; < 0 = image centre
    cy: float = -1.0
    #: true: the scene XML sensor's own intrinsics (fov along its fov_axis, principal point, film size and crop);
    #: the keys above are then ignored
    from_scene: bool = False
    #: lens: "pinhole", "radtan" (OpenCV k1 k2 p1 p2 k3) or "equidistant" (fisheye k1 k2 k3 k4), rendered per ray;
    #: fov_x_deg then sets f as for a pinhole (f = W / 2 / tan(fov / 2)): give fx for a wide fisheye
    model: str = "pinhole"
    distortion: list[float] = field(default_factory=list)  #: the model's coefficients (OpenCV order)
    #: stereo: a second camera (same intrinsics and time model) this far to the right of camera 0 [m]; 0 = mono
    stereo_baseline_m: float = 0.0
    #: stereo with a general extrinsic: T_cam0_cam1, 16 numbers row-major (cam1 -> cam0, CV axes, metres)
    T_cam0_cam1: list[float] = field(default_factory=list)

    def validate(self, err):
        for k in ("width", "height"):
            if not 8 <= getattr(self, k) <= 16384:
                err(k, f"must be between 8 and 16384 pixels, got {getattr(self, k)}")
        if not 1.0 <= self.fov_x_deg <= 179.0:
            err("fov_x_deg", f"must be in [1, 179] degrees, got {self.fov_x_deg}")
        if self.fx < 0 or self.fy < 0:
            err("fx", "focal lengths must be >= 0 (0 = from the field of view)")
        from bslam.camera import LENS_MODELS

        if self.model not in LENS_MODELS:
            err("model", f"must be one of {sorted(LENS_MODELS)}, got {self.model!r}")
        n = len(LENS_MODELS[self.model])
        if len(self.distortion) not in ((n, 4) if self.model == "radtan" else (n,)):
            err("distortion", f"model {self.model!r} takes {n} coefficients ({' '.join(LENS_MODELS[self.model]) or 'none'}), "
                              f"got {len(self.distortion)}")
        if self.stereo_baseline_m < 0:
            err("stereo_baseline_m", f"must be >= 0, got {self.stereo_baseline_m}")
        if self.T_cam0_cam1 and (len(self.T_cam0_cam1) != 16 or self.stereo_baseline_m > 0):
            err("T_cam0_cam1", "must be 16 numbers (a row-major 4x4), and not given together with stereo_baseline_m")
        if len(self.T_cam0_cam1) == 16:
            import numpy as np

            from bslam.errors import PoseError
            from bslam.geometry import validate_poses

            try:
                validate_poses(np.reshape(self.T_cam0_cam1, (4, 4)), "T_cam0_cam1")
            except PoseError as e:
                err("T_cam0_cam1", str(e))

    def with_lens(self, camera):
        """``camera`` (pinhole intrinsics) with this section's lens model and coefficients."""
        import dataclasses as _dc

        return _dc.replace(camera, model=self.model, distortion=tuple(self.distortion))

    def rig(self):
        """``T_cam0_cam1`` (4,4) of the stereo rig, or ``None`` (mono)."""
        import numpy as np

        if self.T_cam0_cam1:
            return np.reshape(np.array(self.T_cam0_cam1, dtype=np.float64), (4, 4))
        if self.stereo_baseline_m > 0:
            T = np.eye(4)
            T[0, 3] = self.stereo_baseline_m  # camera 1 to the right (+x of camera 0)
            return T
        return None

    def camera(self):
        from bslam.camera import Camera

        cx = None if self.cx < 0 else self.cx
        cy = None if self.cy < 0 else self.cy
        if self.fx > 0:
            fy = self.fy if self.fy > 0 else self.fx
            return self.with_lens(Camera(self.width, self.height, self.fx, fy,
                                         self.width / 2.0 if cx is None else cx, self.height / 2.0 if cy is None else cy))
        return self.with_lens(Camera.from_fov(self.width, self.height, self.fov_x_deg, cx=cx, cy=cy))


def _check_settings_table(err, key: str, table: dict, cls, used: bool, needs: str) -> None:
    """A table of ``cls``'s keys (a settings dataclass): unknown keys, values ``cls`` refuses, and a table given
    where nothing reads it (``used`` false: it needs ``needs``) are reported through ``err(key, message)``."""
    known = set(cls.__dataclass_fields__)
    bad = sorted(set(table) - known)
    if bad:
        err(key, f"unknown key(s) {bad}; known: {sorted(known)}")
    else:
        try:
            cls(**table)
        except (ConfigError, TypeError) as e:
            err(key, str(e))
    if not used:
        err(key, f"is only used with {needs}")


@dataclass
class RenderConfig:
    """``[render]``: Mitsuba rendering settings."""

    spp: int = 16  #: samples per pixel
    sampler: str = "ldsampler"  #: Mitsuba sampler (low-discrepancy gives clean frames for direct VO)
    max_depth: int = 3  #: path length: 2 = direct sun and sky light (fastest VO-grade frames), 3 = plus one bounce
    seed: int = -1  #: render seed; -1 = the experiment seed
    rgb: bool = False  #: write RGB frames instead of grayscale
    denoise: bool = False  #: feature-guided denoising of each frame (bslam.render.denoise): fewer spp, clean frames
    #: bslam.render.denoise.DenoiseSettings keys (denoise = true), e.g. upstream DSO's fast frames (issue 29):
    #: ``{lowpass_sigma_px = 0.0, noise_spp = 64}``
    denoise_settings: dict = field(default_factory=dict)
    #: dense ground truth per frame, any of "depth" (range [m]), "normals", "flow" (formats: bslam.datasets.bslam_layout)
    outputs: list[str] = field(default_factory=list)
    options: dict = field(default_factory=dict)  #: further keyword arguments of ``render_sequence``
    #: "path" (every frame path-traced) or "baked" (smooth sky + bounce light baked once per scene and cached,
    #: sun per frame: bslam.render.bake; static worlds of triangle meshes)
    lighting: str = "path"
    bake: dict = field(default_factory=dict)  #: bslam.render.bake.BakeSettings keys (lighting = "baked")

    def validate(self, err):
        if not 1 <= self.spp <= 65536:
            err("spp", f"must be in [1, 65536], got {self.spp}")
        from bslam.render.integrator import LIGHTING

        if self.lighting not in LIGHTING:
            err("lighting", f"must be one of {list(LIGHTING)}, got {self.lighting!r}")
        if self.bake:
            from bslam.render.bake import BakeSettings

            _check_settings_table(err, "bake", self.bake, BakeSettings, self.lighting == "baked",
                                  'lighting = "baked"')
        if self.denoise_settings:
            from bslam.render.denoise import DenoiseSettings

            _check_settings_table(err, "denoise_settings", self.denoise_settings, DenoiseSettings, self.denoise,
                                  "denoise = true")
        from bslam.render.integrator import MAX_DEPTH_LIMIT

        if not 1 <= self.max_depth <= MAX_DEPTH_LIMIT:
            err("max_depth", f"must be in [1, {MAX_DEPTH_LIMIT}] (bslam_path unrolls its path), got {self.max_depth}")
        bad = [o for o in self.outputs if o not in ("depth", "normals", "flow")]
        if bad:
            err("outputs", f"unknown {bad}; choose from ['depth', 'normals', 'flow']")


@dataclass
class EffectsConfig:
    """``[effects]``: photometric sensor model and sensor timing (passed to their settings classes)."""

    photometric: dict = field(default_factory=dict)  #: :class:`bslam.effects.photometric.PhotometricSettings` keys
    timing: dict = field(default_factory=dict)  #: :class:`bslam.effects.timing.SensorTiming` keys

    def validate(self, err):
        pass


@dataclass
class GnssSection:
    """``[gnss]``: simulated receiver (any :class:`bslam.gnss.simulate.GnssConfig` key), or a log file."""

    file: str = ""  #: use this receiver log (CSV written by bslam, or NMEA 0183) instead of simulating
    seed: int = -1  #: GNSS noise seed; -1 = derived from the experiment seed
    model: dict = field(default_factory=dict)  #: GnssConfig keys (also accepted directly in [gnss])

    def validate(self, err):
        pass


@dataclass
class ImuSection:
    """``[imu]``: simulated IMU along the ground truth (any :class:`bslam.imu.ImuConfig` key), off by default."""

    enabled: bool = False  #: simulate the IMU (``imu/imu.csv`` in the run folder)
    seed: int = -1  #: IMU noise seed; -1 = derived from the experiment seed
    kinematics: str = "auto"  #: "auto" (analytic for generated trajectories, else a spline), "analytic", "spline"
    model: dict = field(default_factory=dict)  #: ImuConfig keys (also accepted directly in [imu])

    def validate(self, err):
        if self.kinematics not in ("auto", "analytic", "spline"):
            err("kinematics", f"must be 'auto', 'analytic' or 'spline', got {self.kinematics!r}")


@dataclass
class ExportConfig:
    """``[export]``: write the run's sequence (with its IMU and GNSS) for other systems (:mod:`bslam.datasets`).

    ``run/export/rosbag2/`` (ROS 2 bag), ``run/export/sequence.mcap``, ``run/export/<layout>/`` for the
    folder layouts (euroc, kitti, tum-mono).
    """

    formats: list[str] = field(default_factory=list)  #: export formats, in order; [] = no export stage
    #: nanoseconds added to every stamp (rosbag2, mcap, euroc); default 2025-01-01T00:00:00Z
    #: (= bslam.datasets.common.DEFAULT_T0_NS: a zero stamp is "latest" to ROS tf2)
    t0_ns: int = 1_735_689_600_000_000_000
    #: rosbag2/mcap depth topics: "z" (/camN/depth, REP 118 z-depth), "range" (/camN/range, distance along the
    #: pixel's ray, as the run folder's depth/*.npy), "both", "none"
    depth: str = "z"

    def validate(self, err):
        from bslam.datasets.registry import EXPORT_FORMATS

        for f in self.formats:
            if f not in EXPORT_FORMATS:
                err("formats", f"unknown format {f!r}; one of {', '.join(EXPORT_FORMATS)}")
        if len(set(self.formats)) != len(self.formats):
            err("formats", f"a format is listed twice: {self.formats}")
        if self.t0_ns < 0:
            err("t0_ns", f"must be >= 0, got {self.t0_ns}")
        if self.depth not in ("z", "range", "both", "none"):
            err("depth", f"must be 'z', 'range', 'both' or 'none', got {self.depth!r}")


@dataclass
class VOConfig:
    """``[vo]``: the visual odometry."""

    backend: str = "builtin"  #: "builtin", "upstream", another registered backend, or "file"
    file: str = ""  #: an existing VO result (TUM, with bslam sidecars when present) for backend = "file"
    settings: dict = field(default_factory=dict)  #: backend settings (see the backend's docs)
    #: an existing sequence folder in any layout bslam.datasets reads (a render, TUM-mono, EuRoC, KITTI): the VO
    #: runs on it instead of on a render, and its ground truth (needed for every frame) is the trajectory
    #: ([trajectory], [scene], [camera], [render] and [effects] are then not used)
    sequence: str = ""

    def validate(self, err):
        if not self.backend:
            err("backend", "must be a backend name or 'file'")
        if self.backend == "file" and not self.file:
            err("file", "is required when backend = 'file'")
        if self.sequence and self.backend in ("file", "synthetic"):
            err("sequence", f"needs a VO backend that reads frames (builtin, upstream, ...), not {self.backend!r}")


@dataclass
class FusionConfig:
    """``[fusion]``: which fusion cases run, the GPS period sweep and Monte Carlo runs."""

    cases: list[str] = field(default_factory=lambda: ["gps", "vo-position", "vo-aligned", "vo-velocity"])  #: presets
    custom: list[dict] = field(default_factory=list)  #: extra cases as FusionCase tables ([[fusion.custom]])
    params: dict = field(default_factory=dict)  #: parameters applied to every case (e.g. sigma_gps_m)
    initialized: bool = False  #: start every preset case from the ground-truth state (paper: x0 = 0)
    sweep_periods: list[int] = field(default_factory=lambda: [1, 2, 5, 10, 25, 50])  #: [] = no sweep
    sweep_case: str = "vo-velocity"  #: the case whose GPS period is swept (the paper's case 5)
    #: further cases swept over the same periods and drawn beside it (e.g. GNSS only, the aware EKF)
    sweep_compare: list[str] = field(default_factory=list)
    monte_carlo_runs: int = 20  #: independent GNSS noise draws per case (0 = single run only)
    #: VO segments after a restart: "causal" (chained, re-anchored/re-opened by the filters) or "oracle"
    #: (each at its ground-truth origin pose; results labelled oracle)
    vo_placement: str = "causal"
    vo_min_coverage: float = 0.5  #: warn when the VO has a pose on less than this share of the frames

    def validate(self, err):
        if not self.cases and not self.custom:
            err("cases", "needs at least one case (or a [[fusion.custom]] case)")
        if self.vo_placement not in ("causal", "oracle"):
            err("vo_placement", f"must be 'causal' or 'oracle', got {self.vo_placement!r}")
        if not 0 <= self.vo_min_coverage <= 1:
            err("vo_min_coverage", f"must be in [0, 1], got {self.vo_min_coverage!r}")
        if any(int(p) < 1 for p in self.sweep_periods):
            err("sweep_periods", f"periods must be >= 1 frame, got {self.sweep_periods}")
        if self.monte_carlo_runs < 0:
            err("monte_carlo_runs", f"must be >= 0, got {self.monte_carlo_runs}")


@dataclass
class EvaluationConfig:
    """``[evaluation]``: metrics settings."""

    vo_align: str = "sim3"  #: alignment for the VO's ATE: none, se3, sim3, posyaw, posyaw-scale
    fused_align: str = "none"  #: alignment for the fused tracks' ATE (they are in the world already)
    rpe_delta_m: float = 1.0  #: RPE pair distance [m]
    rpe_delta_frames: int = 1  #: RPE pair separation [frames]

    def validate(self, err):
        from bslam.eval import ALIGN_MODES

        for k in ("vo_align", "fused_align"):
            if getattr(self, k) not in ALIGN_MODES:
                err(k, f"must be one of {', '.join(ALIGN_MODES)}, got {getattr(self, k)!r}")
        if not self.rpe_delta_m > 0:
            err("rpe_delta_m", f"must be > 0, got {self.rpe_delta_m}")
        if self.rpe_delta_frames < 1:
            err("rpe_delta_frames", f"must be >= 1, got {self.rpe_delta_frames}")


@dataclass
class LoggingConfig:
    """``[logging]``: plots and the Rerun recording."""

    plots: bool = True
    rerun: bool = True
    image_every: int = 1  #: log every n-th frame image in the recording
    image_max_width: int = 640  #: downscale logged images to at most this width [px]
    ellipsoid_every: int = 5  #: log an uncertainty ellipsoid every n frames
    k_sigma: float = 2.0  #: ellipsoid size [standard deviations]

    def validate(self, err):
        if self.image_every < 1:
            err("image_every", f"must be >= 1, got {self.image_every}")
        if self.ellipsoid_every < 1:
            err("ellipsoid_every", f"must be >= 1, got {self.ellipsoid_every}")


@dataclass
class ExperimentConfig:
    """A whole experiment (see the module docstring for the TOML layout)."""

    name: str = "experiment"
    output: str = ""  #: run folder; "" = runs/<name>
    seed: int = 0
    description: str = ""
    scene: SceneConfig = field(default_factory=SceneConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    effects: EffectsConfig = field(default_factory=EffectsConfig)
    gnss: GnssSection = field(default_factory=GnssSection)
    imu: ImuSection = field(default_factory=ImuSection)
    export: ExportConfig = field(default_factory=ExportConfig)
    vo: VOConfig = field(default_factory=VOConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    #: folder that relative input paths are resolved against (the TOML file's folder); not a TOML key
    base_dir: str = field(default="", metadata={"internal": True})
    source_file: str = field(default="", metadata={"internal": True})

    def validate(self, err):
        if not self.name or any(c in self.name for c in "/\\"):
            err("name", f"must be a non-empty name without slashes, got {self.name!r}")
        from bslam.limits import limit

        n = self.camera.width * self.camera.height * self.render.spp
        if self.render.spp >= 1 and n > limit("samples_per_frame"):
            err("render.spp", f"{self.render.spp} samples per pixel at {self.camera.width}x{self.camera.height} are "
                              f"{n:,} samples per frame, more than the limit of {limit('samples_per_frame'):,} "
                              "(bslam.limits; set BSLAM_MAX_SAMPLES_PER_FRAME to lift it if you mean it)")

    # --- paths
    def resolve_input(self, p: str) -> Path:
        """An input path from the file, relative to the TOML file's folder."""
        q = Path(p).expanduser()
        if q.is_absolute() or not self.base_dir:
            return q
        return Path(self.base_dir) / q

    @property
    def run_dir(self) -> Path:
        return Path(self.output).expanduser() if self.output else Path("runs") / self.name

    def replace(self, **changes) -> ExperimentConfig:
        return dataclasses.replace(self, **changes)


# ----------------------------------------------------------------------------- loading

_KNOWN_GNSS_KEYS = {f.name for f in dataclasses.fields(GnssSection)}
_KNOWN_IMU_KEYS = {f.name for f in dataclasses.fields(ImuSection)}


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _check_value(value, tp, key: str, fail):
    """Check/convert ``value`` against annotation ``tp``; returns the converted value."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _check_value(value, args[0], key, fail)
    if tp is bool:
        if not isinstance(value, bool):
            fail(key, f"must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            fail(key, f"must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail(key, f"must be a number, got {value!r}")
        v = float(value)
        if not math.isfinite(v):
            fail(key, f"must be finite, got {value!r}")
        return v
    if tp is str:
        if not isinstance(value, str):
            fail(key, f"must be a string, got {value!r}")
        return value
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            fail(key, f"must be a table, got {value!r}")
        return dict(value)
    if tp is list or origin is list:
        if not isinstance(value, list):
            fail(key, f"must be a list, got {value!r}")
        (item,) = typing.get_args(tp) or (object,)
        if item is object:
            return list(value)
        return [_check_value(v, item, f"{key}[{i}]", fail) for i, v in enumerate(value)]
    return value


def _build(cls, data, prefix: str, file: str):
    def fail(key, msg):
        raise ConfigError(f"{file}: {prefix}{key}: {msg}")

    if not isinstance(data, dict):
        raise ConfigError(f"{file}: {prefix.rstrip('.') or 'top level'}: must be a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    data = dict(data)
    if cls is GnssSection:  # GnssConfig keys may sit directly in [gnss]
        model = dict(data.pop("model", {}) or {})
        for k in list(data):
            if k not in _KNOWN_GNSS_KEYS:
                model[k] = data.pop(k)
        data["model"] = model
    if cls is ImuSection:  # ImuConfig keys may sit directly in [imu]
        model = dict(data.pop("model", {}) or {})
        for k in list(data):
            if k not in _KNOWN_IMU_KEYS:
                model[k] = data.pop(k)
        data["model"] = model
    kwargs = {}
    for k, v in data.items():
        if k not in fields:
            close = difflib.get_close_matches(k, list(fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"{file}: unknown key '{prefix}{k}'{hint}; known keys: {', '.join(sorted(fields))}")
        tp = hints[k]
        if dataclasses.is_dataclass(tp):
            kwargs[k] = _build(tp, v, f"{prefix}{k}.", file)
        else:
            kwargs[k] = _check_value(v, tp, k, fail)
    obj = cls(**kwargs)
    obj.validate(fail)
    return obj


def experiment_from_dict(data: dict, file: str = "<dict>", base_dir: str = "") -> ExperimentConfig:
    """Build and validate an :class:`ExperimentConfig` from a (TOML-shaped) dict.

    Also checks the parts whose owners define their own settings classes (GNSS model, fusion
    cases and presets, photometric settings), so a bad key fails here, before any stage runs.
    """
    cfg = _build(ExperimentConfig, data, "", file)
    cfg.base_dir = str(base_dir)
    cfg.source_file = file
    _check_delegated(cfg, file)
    from bslam.experiment.validate import check_experiment

    check_experiment(cfg, file)  # worlds, VO backend and settings, timing, input files: before any stage
    return cfg


def _check_delegated(cfg: ExperimentConfig, file: str) -> None:
    try:
        from bslam.gnss.simulate import GnssConfig
    except ImportError:
        GnssConfig = None
    if GnssConfig is not None and not cfg.gnss.file:
        try:
            GnssConfig.from_dict(_gnss_model(cfg))
        except ConfigError as e:
            raise ConfigError(f"{file}: [gnss]: {e}") from None
        except TypeError as e:
            raise ConfigError(f"{file}: [gnss]: {e}") from None
    from bslam.imu import ImuConfig

    try:
        ImuConfig.from_dict(dict(cfg.imu.model))
    except (ConfigError, TypeError) as e:
        raise ConfigError(f"{file}: [imu]: {e}") from None
    try:
        from bslam.effects.photometric import PhotometricSettings
    except ImportError:
        PhotometricSettings = None
    if PhotometricSettings is not None and cfg.effects.photometric:
        try:
            ph = dict(cfg.effects.photometric)
            if ph.get("response_file"):  # relative to this file's folder, not the CWD (as the render stage reads it)
                ph["response_file"] = str(cfg.resolve_input(str(ph["response_file"])))
            _make_settings(PhotometricSettings, ph)
        except (ConfigError, TypeError, ValueError) as e:
            raise ConfigError(f"{file}: effects.photometric: {e}") from None
    try:
        from bslam.experiment.cases import resolve_cases
    except ImportError:  # pragma: no cover
        return
    try:
        cases = resolve_cases(cfg.fusion)
    except ConfigError as e:
        raise ConfigError(f"{file}: [fusion]: {e}") from None
    from bslam.fusion import get_method

    for c in cases:  # constructing a method checks its parameters
        try:
            get_method(c.method)(c)
        except ConfigError as e:
            raise ConfigError(f"{file}: [fusion] case {c.name!r}: {e}") from None


def _make_settings(cls, d: dict):
    """Instantiate a settings dataclass from a dict (``from_dict`` when it has one), strictly."""
    if hasattr(cls, "from_dict"):
        return cls.from_dict(dict(d))
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown}; known: {sorted(names)}")
    return cls(**d)


def _gnss_model(cfg: ExperimentConfig) -> dict:
    return dict(cfg.gnss.model)


def load_experiment(path) -> ExperimentConfig:
    """Read an experiment TOML file (errors name the file and the key)."""
    path = Path(path)
    return experiment_from_dict(read_toml(path), file=str(path), base_dir=str(path.parent))


def experiment_to_dict(cfg: ExperimentConfig) -> dict:
    """The config as a plain dict (the TOML structure), without internal fields."""
    def conv(obj):
        if dataclasses.is_dataclass(obj):
            return {f.name: conv(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                    if not f.metadata.get("internal")}
        if isinstance(obj, dict):
            return {k: conv(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return [conv(v) for v in obj]
        return obj

    return conv(cfg)
