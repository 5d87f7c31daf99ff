"""A run folder as the stages see it: the config, the paths, the log, and readers of earlier stages' outputs.

:class:`RunContext` is what a stage's ``run_*(ctx)`` entry (:mod:`bslam.experiment.steps`) and the evaluation
(:mod:`bslam.experiment.evaluate`) read their inputs through: the ground truth, the VO result, the fixes, the IMU
samples, the frames, the scene and the camera, each loaded once per run. It is part of every stage's code (its
bytes, like the runner's: :data:`bslam.experiment.stage_table.GLUE`), its imports are not followed.
"""

from __future__ import annotations

import time
from pathlib import Path

from bslam.errors import BslamError, ConfigError
from bslam.experiment.config import ExperimentConfig

__all__ = ["RunContext", "run_paths"]


def run_paths(run_dir) -> dict[str, Path]:
    """Paths of the files in a run folder (see the README, "The run folder")."""
    r = Path(run_dir)
    return {
        "config": r / "config.toml",
        "config_json": r / "config.json",
        "versions": r / "versions.json",
        "log": r / "run.log",
        "ground_truth": r / "ground_truth.tum",
        "sequence": r / "sequence",
        "vo": r / "vo.tum",
        "gnss_csv": r / "gnss" / "fixes.csv",
        "gnss_nmea": r / "gnss" / "fixes.nmea",
        "gnss_gpx": r / "gnss" / "fixes.gpx",
        "imu_csv": r / "imu" / "imu.csv",
        "export": r / "export",
        "fusion": r / "fusion",
        "metrics": r / "metrics.json",
        "summary": r / "summary.txt",
        "plots": r / "plots",
        "rrd": r / "run.rrd",
        "stages": r / "stages",
    }


class RunContext:
    """One run folder of one experiment: ``cfg``, ``dir``, ``p`` (:func:`run_paths`), ``hashes`` (stage keys
    so far), :meth:`log`, and readers of the stages' outputs (cached)."""

    def __init__(self, cfg: ExperimentConfig, run_dir: Path, verbose: bool = False, progress: bool = False):
        self.cfg = cfg
        self.dir = Path(run_dir)
        self.p = run_paths(run_dir)
        self.verbose = verbose
        self.progress = progress
        self.hashes: dict[str, str] = {}
        self.cache: dict = {}

    @property
    def where(self) -> str:
        """The config's file name (for messages)."""
        return self.cfg.source_file or "experiment"

    def log(self, msg: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {msg}"
        if self.verbose:
            print(line, flush=True)
        with open(self.p["log"], "a", encoding="utf-8") as f:
            f.write(line + "\n")

    @property
    def render_enabled(self) -> bool:
        from bslam.experiment.stage_table import _render_enabled

        return _render_enabled(self.cfg)

    def scene(self):
        """The [scene], loaded once."""
        if "scene" not in self.cache:
            try:
                from bslam.scenes import load_scene
            except ImportError as e:
                raise BslamError(f"the scenes package is not available yet ({e}); cannot load a scene") from None
            sc = self.cfg.scene
            name = sc.name
            src = name
            if name.endswith(".xml"):
                src = str(self.cfg.resolve_input(name))
            self.cache["scene"] = load_scene(src, up_axis=sc.up_axis or None, params=sc.params or None,
                                             sun=sc.sun or None)
        return self.cache["scene"]

    def camera(self):
        """The [camera] intrinsics, or with ``from_scene`` every intrinsic of the scene XML's sensor."""
        if self.cfg.camera.from_scene:
            from bslam.render.camera import camera_for_scene

            if getattr(self.scene(), "xml_camera", None) is None:
                raise ConfigError(f"{self.where}: camera.from_scene = true but the scene "
                                  f"{self.cfg.scene.name!r} has no sensor")
            return self.cfg.camera.with_lens(camera_for_scene(self.scene()))
        return self.cfg.camera.camera()

    def clip(self) -> tuple[float, float]:
        """Near and far clip distances of the scene XML's sensor (the renderer's defaults without one)."""
        from bslam.render.camera import clip_for_scene

        return clip_for_scene(self.scene())

    def gt(self):
        """``ground_truth.tum`` (the trajectory stage's output)."""
        if "gt" not in self.cache:
            from bslam.trajectory import read_tum

            self.cache["gt"] = read_tum(self.p["ground_truth"], name="ground_truth")
        return self.cache["gt"]

    def sequence(self):
        """The frames the VO reads: ``vo.sequence`` (a dataset in any layout :mod:`bslam.datasets` reads) or the
        rendered ``sequence/`` (through a lens: undistorted for the VO, as ``bslam vo`` reads them)."""
        from bslam.datasets import open_sequence

        if "seq" not in self.cache:
            if self.cfg.vo.sequence:
                self.cache["seq"] = open_sequence(self.cfg.resolve_input(self.cfg.vo.sequence))
            else:
                self.cache["seq"] = open_sequence(self.p["sequence"], layout="bslam")
        return self.cache["seq"]

    def vo(self):
        """``vo.tum`` with its sidecars (the VO stage's output)."""
        if "vo" not in self.cache:
            from bslam.dso.io import load_vo_result

            self.cache["vo"] = load_vo_result(self.p["vo"])
        return self.cache["vo"]

    def fixes(self):
        """``gnss/fixes.csv`` (the GNSS stage's output)."""
        if "fixes" not in self.cache:
            from bslam.gnss.io import read_gnss_csv

            self.cache["fixes"] = read_gnss_csv(self.p["gnss_csv"])
        return self.cache["fixes"]

    def imu(self):
        """``imu/imu.csv`` (the IMU stage's output), or None without ``[imu]``."""
        if self.cfg.imu.enabled and "imu" not in self.cache:
            from bslam.imu import read_imu_csv

            self.cache["imu"] = read_imu_csv(self.p["imu_csv"])
        return self.cache.get("imu")
