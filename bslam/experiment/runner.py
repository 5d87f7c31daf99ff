"""Run an experiment: trajectory -> render -> VO -> GNSS -> fusion -> evaluation -> logging.

Every stage reads and writes plain files in the run folder (layout: the README, "The run folder") and is
keyed by a hash of its inputs (:mod:`bslam.experiment.stages`): a stage whose inputs did not change
is reused, so re-running fusion variants after a long render takes seconds, and an interrupted run
resumes where it stopped.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bslam.errors import BslamError, ConfigError, InputError
from bslam.experiment.cases import resolve_cases, sweep_cases
from bslam.experiment.config import (
    ExperimentConfig,
    experiment_from_dict,
    experiment_to_dict,
    load_experiment,
    to_toml,
)
from bslam.experiment.stage_table import STAGE_TABLE, _render_enabled, plan_keys, response_file, stage_key
from bslam.experiment.stages import STAGES, StageBook, StageStore
from bslam.fsutil import atomic_output, atomic_write_json, atomic_write_text

__all__ = ["RunResult", "run", "run_paths", "package_versions", "plan_stages", "render_frames"]


# ----------------------------------------------------------------------------- run folder layout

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


@dataclass
class RunResult:
    """What :func:`run` returns.

    Attributes
    ----------
    run_dir : the run folder
    stages : {stage: "ran" | "reused" | "skipped"}
    metrics : the content of ``metrics.json``
    summary : the summary table (text)
    plots : PNG paths; rrd : the Rerun recording (or None)
    wall_s : wall time of this call [s]
    """

    run_dir: Path
    stages: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    summary: str = ""
    plots: list = field(default_factory=list)
    rrd: Path | None = None
    wall_s: float = 0.0


def package_versions() -> dict:
    """Versions of Python, bslam and the packages a run depends on."""
    from importlib import metadata

    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in ("bslam", "numpy", "scipy", "mitsuba", "drjit", "rerun-sdk", "matplotlib", "filterpy",
                 "opencv-python-headless", "numba", "trimesh", "tqdm"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _as_config(experiment) -> ExperimentConfig:
    if isinstance(experiment, ExperimentConfig):
        return experiment
    if isinstance(experiment, dict):
        return experiment_from_dict(experiment)
    if isinstance(experiment, (str, os.PathLike)):
        return load_experiment(experiment)
    raise ConfigError(f"run: expected an ExperimentConfig, a dict or a TOML path, got {type(experiment).__name__}")


def _derived_seed(seed: int, stream: str) -> int:
    """A 32-bit seed derived from the master seed and the stream's name (:mod:`bslam.seeding`)."""
    from bslam.seeding import stream_seed

    return stream_seed(seed, stream)


_STREAM_GNSS, _STREAM_MC, _STREAM_VO, _STREAM_IMU = "gnss", "montecarlo", "vo", "imu0"


# ----------------------------------------------------------------------------- the runner

class _Run:
    def __init__(self, cfg: ExperimentConfig, run_dir: Path, verbose: bool, progress: bool, force: tuple,
                 store: StageStore | None = None):
        self.cfg = cfg
        self.store = store  # a stage store shared with other run folders (a study), or None
        self.dir = run_dir
        self.p = run_paths(run_dir)
        self.book = StageBook(run_dir)
        self.verbose = verbose
        self.progress = progress
        self.force = set(force)
        self.hashes: dict[str, str] = {}
        self.status: dict[str, str] = {}
        self.cache: dict = {}

    # ---- logging
    def log(self, msg: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {msg}"
        if self.verbose:
            print(line, flush=True)
        with open(self.p["log"], "a", encoding="utf-8") as f:
            f.write(line + "\n")

    # ---- stage driver
    def run_stage(self, name: str) -> None:
        """Run (or reuse) one stage as its :data:`~bslam.experiment.stage_table.STAGE_TABLE` entry declares: its key
        from the table's inputs alone, its outputs, the method that does the work."""
        spec = STAGE_TABLE[name]
        skip = spec.skip(self.cfg)
        if skip is not None:
            status, msg = skip
            self.hashes[name] = "none"
            if status is not None:
                self.status[name] = status
            if msg:
                self.log(msg)
            return
        h, inputs = stage_key(spec, self.cfg, self.hashes)
        self.stage(name, h, inputs, spec.outputs(self.cfg), getattr(self, spec.run(self.cfg)), spec.clear(self.cfg))

    def stage(self, name: str, h: str, inputs: dict, outputs: list[str], fn, clear: list[str] | None = None) -> None:
        self.hashes[name] = h
        if name not in self.force and self.book.is_done(name, h):
            self.status[name] = "reused"
            self.log(f"{name}: inputs unchanged ({h[:12]}), reusing outputs")
            return
        if self.store is not None and name not in self.force and self.store.fetch(name, h, self.dir):
            self.status[name] = "reused"
            self.log(f"{name}: inputs unchanged ({h[:12]}), reusing the stage store's outputs")
            return
        self.log(f"{name}: running ({h[:12]})")
        clear = clear if clear is not None else outputs
        moved = self.book.begin(name, h, clear)
        if moved is not None:
            self.log(f"{name}: the outputs of other inputs were moved to {moved.relative_to(self.dir)}")
        if self.store is not None:
            self.store.prepare(name, h, self.dir, outputs)
        t0 = time.perf_counter()
        extra = fn() or {}
        wall = time.perf_counter() - t0
        self.book.finish(name, h, inputs, outputs, wall, extra)
        if self.store is not None:
            self.store.publish(name, h, self.dir, outputs, clear, self.book.manifest(name))
        self.status[name] = "ran"
        self.log(f"{name}: done in {wall:.1f} s")

    # ---- helpers
    def scene(self):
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

    # ================================================================ stages
    def _do_trajectory(self):
        from bslam.trajectory import loop, read_trajectory, straight, write_tum

        tc = self.cfg.trajectory
        if tc.source == "default":  # params change the world's trajectory spec (e.g. speed_mps)
            try:
                traj = self.scene().default_trajectory(fps=tc.fps, **tc.params)
            except InputError as e:
                raise ConfigError(f"{self.cfg.source_file or 'experiment'}: trajectory.params: {e}") from None
        elif tc.source == "file":
            path = self.cfg.resolve_input(tc.file)
            traj = read_trajectory(path)  # TUM or Blender camera JSON, told apart by content
        elif tc.source == "straight":
            params = {"n_frames": tc.frames or None, "fps": tc.fps, **tc.params}
            traj = _call(straight, params, "trajectory.params")
        else:
            traj = _call(loop, {"fps": tc.fps, **tc.params}, "trajectory.params")
        if tc.start_frame:
            if tc.start_frame >= len(traj):
                raise ConfigError(f"trajectory.start_frame = {tc.start_frame} but the trajectory has {len(traj)} poses")
            traj = traj[tc.start_frame:]
        if tc.frames:
            if tc.frames > len(traj):
                raise ConfigError(f"trajectory.frames = {tc.frames} but the trajectory has only {len(traj)} poses "
                                  f"(from {tc.source})")
            traj = traj[: tc.frames]
        write_tum(self.p["ground_truth"], traj)
        return {"n_frames": len(traj), "duration_s": traj.duration_s, "length_m": traj.path_length_m()}

    def gt(self):
        if "gt" not in self.cache:
            from bslam.trajectory import read_tum

            self.cache["gt"] = read_tum(self.p["ground_truth"], name="ground_truth")
        return self.cache["gt"]

    def _do_dataset_trajectory(self):
        from bslam.trajectory import write_tum

        seq, where = self.sequence(), f"{self.cfg.source_file or 'experiment'}: vo.sequence"
        gt = seq.ground_truth  # all of it: [trajectory] is not used (the VO reads every frame of the dataset)
        if gt is None or len(gt) != len(seq):
            have = "no ground truth" if gt is None else f"ground truth for {len(gt)} of its {len(seq)} frames"
            raise ConfigError(f"{where}: {seq.root} has {have}; GNSS simulation, fusion and evaluation need it "
                              "for every frame")
        write_tum(self.p["ground_truth"], gt)
        return {"n_frames": len(gt), "duration_s": gt.duration_s, "length_m": gt.path_length_m(),
                "source": str(seq.root)}

    @property
    def render_enabled(self) -> bool:
        return _render_enabled(self.cfg)

    def _do_render(self, frame_range=None, renderer=None):
        try:
            from bslam.render import render_sequence
        except ImportError:
            raise BslamError("the renderer's render_sequence is not available yet in bslam.render; "
                             "cannot render frames (use vo.backend = 'synthetic' or 'file' meanwhile)") from None
        kwargs = self._render_kwargs()
        if frame_range is not None:
            kwargs["frame_range"] = tuple(frame_range)
        if renderer is not None:
            kwargs["renderer"] = renderer
        seq = _call(render_sequence, kwargs, "render", self.scene(), self.gt(),
                    self.camera(), self.p["sequence"], progress=self.progress)
        return {"n_frames": len(seq)} if seq is not None else {}

    def _render_kwargs(self) -> dict:
        """The keyword arguments of ``render_sequence`` for this experiment's render stage."""
        rc = self.cfg.render
        kwargs = dict(spp=rc.spp, seed=rc.seed if rc.seed >= 0 else self.cfg.seed, sampler=rc.sampler,
                      max_depth=rc.max_depth, gray=not rc.rgb)
        if rc.denoise:
            kwargs["denoise"] = True
        if rc.lighting != "path":
            kwargs["lighting"] = rc.lighting
            if rc.bake:
                kwargs["bake"] = dict(rc.bake)
        if self.cfg.effects.photometric:
            kwargs["photometric"] = dict(self.cfg.effects.photometric)
            rf = response_file(self.cfg)
            if rf is not None:  # relative to the config file's folder (a worker's CWD is elsewhere)
                kwargs["photometric"]["response_file"] = str(rf)
        if self.cfg.effects.timing:
            from bslam.effects.timing import SensorTiming

            try:
                kwargs["timing"] = SensorTiming.from_dict(dict(self.cfg.effects.timing))
            except (TypeError, ValueError) as e:
                raise ConfigError(f"{self.cfg.source_file or 'experiment'}: effects.timing: {e}") from None
        opts = {k: v for k, v in rc.options.items() if k != "force"}
        if rc.outputs:
            kwargs["outputs"] = list(rc.outputs)
        if self.cfg.camera.rig() is not None:
            kwargs["T_cam0_cam1"] = self.cfg.camera.rig()
        kwargs["near_clip"], kwargs["far_clip"] = self._clip()
        return {**kwargs, **opts}

    def renderer(self):
        """A :class:`~bslam.render.renderer.Renderer` built as ``render_sequence`` builds it for this render."""
        import inspect

        from bslam.render.renderer import Renderer

        names = set(inspect.signature(Renderer).parameters) - {"scene", "camera"}
        kw = self._render_kwargs()
        return _call(Renderer, {k: v for k, v in kw.items() if k in names}, "render", self.scene(), self.camera())

    def camera(self):
        """The [camera] intrinsics, or with ``from_scene`` every intrinsic of the scene XML's sensor."""
        if self.cfg.camera.from_scene:
            from bslam.render.camera import camera_for_scene

            if getattr(self.scene(), "xml_camera", None) is None:
                raise ConfigError(f"{self.cfg.source_file or 'experiment'}: camera.from_scene = true but the scene "
                                  f"{self.cfg.scene.name!r} has no sensor")
            return self.cfg.camera.with_lens(camera_for_scene(self.scene()))
        return self.cfg.camera.camera()

    def _clip(self) -> tuple[float, float]:
        """Near and far clip distances of the scene XML's sensor (the renderer's defaults without one)."""
        from bslam.render.camera import clip_for_scene

        return clip_for_scene(self.scene())

    def sequence(self):
        from bslam.datasets import open_sequence

        if "seq" not in self.cache:
            if self.cfg.vo.sequence:  # a dataset in any layout bslam.datasets reads
                self.cache["seq"] = open_sequence(self.cfg.resolve_input(self.cfg.vo.sequence))
            else:  # the rendered frames; through a lens they come undistorted for the VO, as `bslam vo` reads them
                self.cache["seq"] = open_sequence(self.p["sequence"], layout="bslam")
        return self.cache["seq"]

    def _do_vo(self):
        from bslam.dso.io import load_vo_result, save_vo_result

        vc = self.cfg.vo
        out = self.p["vo"]
        if vc.backend == "file":
            # a bslam VO result (with sidecars) or a bare TUM file, matched to the ground-truth frames
            res = load_vo_result(self.cfg.resolve_input(vc.file), frame_t_s=self.gt().t_s)
            save_vo_result(res, out)
        elif vc.backend == "synthetic":
            from bslam.fusion.synthetic import synthetic_vo_result

            rng = np.random.default_rng(_derived_seed(self.cfg.seed, _STREAM_VO))
            settings = dict(vc.settings)
            res, _truth = _call(synthetic_vo_result, {**settings, "rng": rng}, "vo.settings", self.gt())
            save_vo_result(res, out)
        else:
            from bslam.dso.run import run_vo

            settings = dict(vc.settings)
            res = run_vo(self.sequence(), backend=vc.backend, settings=settings, out=out, resume=True)
        return {"backend": res.backend, "tracked_fraction": res.tracked_fraction,
                "timings": {k: v for k, v in res.timings.items() if isinstance(v, (int, float))}}

    def vo_redraw(self):
        """A function ``rng -> T_vo_cam (N,4,4)`` drawing the synthetic VO afresh (its settings, another
        generator) for the Monte Carlo runs, or None where the VO is one fixed track (rendered, or a file)."""
        vc = self.cfg.vo
        if vc.backend != "synthetic":
            return None
        from bslam.fusion.synthetic import synthetic_vo

        settings, gt = dict(vc.settings), self.gt()
        return lambda rng: _call(synthetic_vo, {**settings, "rng": rng}, "vo.settings", gt)[0]

    def vo(self):
        if "vo" not in self.cache:
            from bslam.dso.io import load_vo_result

            self.cache["vo"] = load_vo_result(self.p["vo"])
        return self.cache["vo"]

    def gnss_config(self):
        from bslam.gnss.simulate import GnssConfig

        try:
            return GnssConfig.from_dict(dict(self.cfg.gnss.model))
        except (ConfigError, TypeError) as e:
            raise ConfigError(f"{self.cfg.source_file or 'experiment'}: [gnss]: {e}") from None

    @property
    def gnss_seed(self) -> int:
        g = self.cfg.gnss.seed
        return g if g >= 0 else _derived_seed(self.cfg.seed, _STREAM_GNSS)

    def _do_gnss(self):
        from bslam.gnss.io import read_gnss_csv, read_nmea, write_gnss_csv, write_gpx, write_nmea

        gc = self.cfg.gnss
        if gc.file:
            src = self.cfg.resolve_input(gc.file)
            fixes = read_gnss_csv(src) if src.suffix.lower() == ".csv" else read_nmea(src)
        else:
            from bslam.gnss.simulate import simulate_gnss

            fixes = simulate_gnss(self.gt(), self.gnss_config(), rng=np.random.default_rng(self.gnss_seed))
        write_gnss_csv(self.p["gnss_csv"], fixes)
        write_nmea(self.p["gnss_nmea"], fixes)
        write_gpx(self.p["gnss_gpx"], fixes)
        return {"n_fixes": len(fixes)}

    @property
    def imu_seed(self) -> int:
        s = self.cfg.imu.seed
        return s if s >= 0 else _derived_seed(self.cfg.seed, _STREAM_IMU)

    def _imu_trajectory(self):
        """The ground truth, with the generator's analytic motion attached when it was generated."""
        from bslam.trajectory import Trajectory, loop, straight

        gt = self.gt()
        tc = self.cfg.trajectory
        if tc.source not in ("straight", "loop"):
            return gt
        if tc.source == "straight":
            made = _call(straight, {"n_frames": tc.frames or None, "fps": tc.fps, **tc.params}, "trajectory.params")
        else:
            made = _call(loop, {"fps": tc.fps, **tc.params}, "trajectory.params")
        return Trajectory(gt.t_s, gt.T_world_cam, name=gt.name, meta={"motion": made.meta.get("motion")})

    def _imu_config(self):
        from bslam.imu import ImuConfig

        try:
            return ImuConfig.from_dict(dict(self.cfg.imu.model))
        except (ConfigError, TypeError) as e:
            raise ConfigError(f"{self.cfg.source_file or 'experiment'}: [imu]: {e}") from None

    def check_sizes(self) -> None:
        """Sizes that need the trajectory (known after its stage, before the render): the IMU's sample count."""
        if not self.cfg.imu.enabled:
            return
        from bslam.limits import check_limit

        cfg = self._imu_config()
        gt = self.gt()
        span = float(gt.t_s[-1] - gt.t_s[0]) + 2.0 * float(cfg.margin_s)
        check_limit("imu_samples", span * float(cfg.rate_hz) + 1,
                    f"{self.cfg.source_file or 'experiment'}: [imu] rate_hz = {cfg.rate_hz:g} over the trajectory's "
                    f"{span:.6g} s (margins included) would be", ConfigError)

    def _do_imu(self):
        from bslam.imu import simulate_imu, write_imu_csv

        ic = self.cfg.imu
        cfg = self._imu_config()
        imu = simulate_imu(self._imu_trajectory(), cfg, rng=np.random.default_rng(self.imu_seed), method=ic.kinematics)
        write_imu_csv(self.p["imu_csv"], imu)
        return {"n_samples": len(imu), "rate_hz": cfg.rate_hz, "kinematics": imu.meta["kinematics"]}

    def imu(self):
        if self.cfg.imu.enabled and "imu" not in self.cache:
            from bslam.imu import read_imu_csv

            self.cache["imu"] = read_imu_csv(self.p["imu_csv"])
        return self.cache.get("imu")

    def _do_export(self):
        from bslam.datasets.registry import export_sequence

        ec = self.cfg.export
        extra = {}
        for f in ec.formats:
            opts = {}
            if f in ("rosbag2", "mcap"):
                opts = {"t0_ns": ec.t0_ns, "imu": self.imu() if self.cfg.imu.enabled else False,
                        "gnss": self.fixes(), "depth": ec.depth}
            elif f in ("euroc", "kitti"):
                opts = {"imu": self.imu() if self.cfg.imu.enabled else False}
                if f == "euroc":
                    opts["t0_ns"] = ec.t0_ns
            out = self.p["export"] if f in ("rosbag2", "mcap") else self.p["export"] / f
            paths = export_sequence(self.p["sequence"], f, out, **opts)
            extra[f] = sorted(paths.get("topics", [])) if "topics" in paths else _export_output(f)
            self.log(f"export: {f} -> {self.dir / _export_output(f)}")
        return {"exports": extra}

    def fixes(self):
        if "fixes" not in self.cache:
            from bslam.gnss.io import read_gnss_csv

            self.cache["fixes"] = read_gnss_csv(self.p["gnss_csv"])
        return self.cache["fixes"]

    def _fusion_inputs(self, fixes=None):
        from bslam.fusion import FusionInputs

        gt = self.gt()
        vo = self.vo()
        if len(vo.t_s) != len(gt) or not np.allclose(vo.t_s, gt.t_s, atol=1e-6):
            raise BslamError(f"VO result has {len(vo.t_s)} frames at other times than the {len(gt)} ground-truth "
                             f"frames ({self.p['vo']})")
        return FusionInputs(t_s=gt.t_s, gnss=self.fixes() if fixes is None else fixes, T_vo_cam=vo.T_vo_cam,
                            vo_valid=vo.has_pose, vo_segment=vo.segment, vo_placement=self.cfg.fusion.vo_placement,
                            gt=gt, meta={"run_dir": str(self.dir)})

    def _do_fusion(self):
        from bslam.experiment.fusion_io import save_fusion_result
        from bslam.fusion import nees, run_case
        from bslam.fusion.montecarlo import monte_carlo_case, redrawn_sources

        fc = self.cfg.fusion
        cases = resolve_cases(fc)
        sweeps = sweep_cases(fc, cases)
        gt = self.gt()
        inputs = self._fusion_inputs()
        out_dir = self.p["fusion"]
        summary = {"cases": {}, "sweep": [], "monte_carlo": {"runs": 0}}
        from bslam.fusion.inputs import check_fusion_inputs

        for w in check_fusion_inputs(inputs, list(cases) + list(sweeps), vo_min_coverage=fc.vo_min_coverage,
                                     gnss_source=str(self.p["gnss_csv"]), vo_source=str(self.p["vo"])):
            self.log(f"fusion: WARNING: {w}")
            summary.setdefault("warnings", []).append(w)
        if inputs.has_vo and inputs.n_vo_restarts:
            how = ("causally (chained; re-anchored or re-opened by the filters)" if inputs.vo_placement == "causal"
                   else "at their ground-truth origin poses (oracle)")
            self.log(f"fusion: the VO restarted {inputs.n_vo_restarts} time(s); later segments placed {how}")
        for case in cases:
            res = run_case(case, inputs)
            save_fusion_result(out_dir / case.name, res, gt, self.vo(), inputs=inputs)
            summary["cases"][case.name] = {"case": case.to_dict(), "metrics": res.metrics(gt),
                                           "oracle": list(res.meta.get("oracle", []))}
            self.log(f"fusion: {case.name}: RMSE x/y/z = "
                     + " / ".join(f"{v:.3f}" for v in res.rmse(gt)) + " m")
        sweep_single = [run_case(sc, inputs).rmse(gt) for sc in sweeps]
        # Monte Carlo: independent GNSS noise draws (simulated GNSS only) and, with a synthetic VO, independent VO
        # draws; the same draws for every case. A rendered VO is one track: results of cases using it are
        # conditional on it (no consistency verdict, see evaluate)
        M = fc.monte_carlo_runs if not self.cfg.gnss.file else 0
        mc_sweep = []
        if M > 0:
            gcfg = self.gnss_config()
            mc_seed = _derived_seed(self.cfg.seed, _STREAM_MC)
            vo_redraw = self.vo_redraw()
            summary["monte_carlo"] = {"runs": M, "seed": mc_seed, "redrawn": list(redrawn_sources(vo_redraw))}
            arrays = {}
            todo = list(cases) + list(sweeps)
            it = todo
            if self.progress:
                from tqdm import tqdm

                it = tqdm(todo, desc=f"fusion Monte Carlo ({M} runs per case)", unit="case", leave=False)
            for c in it:
                err, pcov = monte_carlo_case(inputs, c, gcfg, n_runs=M, seed=mc_seed, vo_redraw=vo_redraw)
                if c in cases:
                    arrays[f"{c.name}__errors"] = err
                    arrays[f"{c.name}__nees"] = nees(err, pcov)  # x y z, each run with its own covariance
                    arrays[f"{c.name}__nees_xy"] = nees(err[..., :2], pcov[..., :2, :2])
                    rm = np.sqrt(np.mean(err * err, axis=(0, 1)))
                    summary["monte_carlo"][c.name] = {"rmse_m": dict(zip("xyz", map(float, rm))),
                                                      "rmse_xy_m": float(np.hypot(rm[0], rm[1]))}
                else:
                    mc_sweep.append(err)
            with atomic_output(out_dir / "monte_carlo.npz") as tmp, open(tmp, "wb") as f:  # a file object: no ".npz" added
                np.savez_compressed(f, **arrays)
        for j, sc in enumerate(sweeps):
            row = {"case": sc.name, "base": sc.name.rsplit("@", 1)[0], "period_frames": sc.gps_period_frames,
                   "period_s": sc.gps_period_frames / inputs.fps,
                   "rmse_m": dict(zip("xyz", map(float, sweep_single[j])))}
            if M > 0:
                e = mc_sweep[j]
                rm = np.sqrt(np.mean(e * e, axis=(0, 1)))
                row["mc_rmse_m"] = dict(zip("xyz", map(float, rm)))
            summary["sweep"].append(row)
        if sweeps:
            lines = ["case,period_frames,period_s,rmse_x_m,rmse_y_m,rmse_z_m"
                     + (",mc_rmse_x_m,mc_rmse_y_m,mc_rmse_z_m" if M > 0 else "")]
            for row in summary["sweep"]:
                vals = [row["base"], row["period_frames"], f"{row['period_s']:.6g}"] + [f"{row['rmse_m'][a]:.6f}"
                                                                                        for a in "xyz"]
                if M > 0:
                    vals += [f"{row['mc_rmse_m'][a]:.6f}" for a in "xyz"]
                lines.append(",".join(map(str, vals)))
            atomic_write_text(out_dir / "gps_period_sweep.csv", "\n".join(lines) + "\n")
        atomic_write_json(out_dir / "summary.json", _jsonable(summary))
        return {"cases": [c.name for c in cases], "sweep": len(sweeps), "monte_carlo_runs": M}

    def _do_evaluation(self):
        from bslam.experiment.evaluate import evaluate_run

        metrics, table, plots = evaluate_run(self)
        atomic_write_json(self.p["metrics"], _jsonable(metrics))
        atomic_write_text(self.p["summary"], table + "\n")
        return {"plots": [str(Path(p).relative_to(self.dir)) for p in plots]}

    def _do_logging(self):
        from bslam.experiment.evaluate import write_run_recording

        write_run_recording(self)
        return {"size_bytes": self.p["rrd"].stat().st_size}


def _export_output(fmt: str) -> str:
    """The run-folder path (relative) an export format writes."""
    return {"rosbag2": "export/rosbag2", "mcap": "export/sequence.mcap"}.get(fmt, f"export/{fmt}")


def _call(fn, kwargs: dict, where: str, *args, **fixed):
    """Call ``fn(*args, **fixed, **kwargs)``; a TypeError about keywords becomes a ConfigError naming ``where``."""
    import inspect

    sig = inspect.signature(fn)
    accepts_var = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in sig.parameters.values())
    if not accepts_var:
        unknown = sorted(set(kwargs) - set(sig.parameters))
        if unknown:
            raise ConfigError(f"{where}: unknown setting(s) {unknown} for {fn.__module__}.{fn.__name__}; "
                              f"accepted: {sorted(k for k in sig.parameters if k not in fixed)}")
        fixed = {k: v for k, v in fixed.items() if k in sig.parameters}
    return fn(*args, **fixed, **kwargs)


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not np.isfinite(o):
        return None
    if isinstance(o, Path):
        return str(o)
    return o


def plan_stages(experiment) -> dict:
    """``{stage: hash}`` of an experiment's stages, computed from the stage table alone
    (:mod:`bslam.experiment.stage_table`; nothing runs or is written); ``"none"`` for a stage that is skipped
    (no render for the synthetic VO, no IMU)."""
    return plan_keys(_as_config(experiment))


def render_frames(experiment, store, frame_range, *, progress: bool = False, warm: dict | None = None) -> dict:
    """Render frames ``[start, stop)`` of an experiment's render stage into its stage-store entry.

    The entry's ``sequence/`` resumes frame by frame (:func:`bslam.render.render_sequence`, ``frame_range``):
    chunks of one render can run at once as separate tasks, and the run whose render stage later finds the
    entry renders what is missing and finishes it. Needs the trajectory stage's entry in the store.

    ``warm``: a dict the caller keeps between calls (a study worker's): the loaded scene and the renderer of
    the last render are kept in it, so the next chunk of the same render neither reloads the scene nor
    rebuilds the renderer (the frames are the same: one serial render uses one renderer for all frames too).
    Another render replaces them.
    """
    from bslam.trajectory import read_tum

    cfg = _as_config(experiment)
    store = store if isinstance(store, StageStore) else StageStore(store)
    hashes = plan_stages(cfg)
    gt_path = store.entry("trajectory", hashes["trajectory"]) / "ground_truth.tum"
    if not store.has("trajectory", hashes["trajectory"]):
        raise BslamError(f"render_frames: the trajectory stage is not in the store yet ({gt_path})")
    seq_dir = store.entry("render", hashes["render"]) / "sequence"
    seq_dir.mkdir(parents=True, exist_ok=True)
    r = _Run(cfg, cfg.run_dir, False, progress, (), store=store)
    r.cache["gt"] = read_tum(gt_path, name="ground_truth")
    r.p["sequence"] = seq_dir
    from bslam.datasets.bslam_layout import frame_name
    from bslam.render.sequence import STATE_DIR

    def n_done():
        return sum((seq_dir / STATE_DIR / f"{frame_name(k)}.json").is_file() for k in range(*frame_range))

    before = n_done()
    t0 = time.perf_counter()
    renderer, reused = None, False
    if before == frame_range[1] - frame_range[0]:  # all there (a resumed study): nothing to load
        return {"render": hashes["render"], "frames": list(frame_range), "wall_s": time.perf_counter() - t0,
                "rendered": 0, "warm": False}
    if warm is not None:
        if warm.get("render") == hashes["render"]:
            r.cache["scene"], renderer, reused = warm["scene"], warm["renderer"], True
        else:
            warm.clear()
            renderer = r.renderer()
            warm.update(render=hashes["render"], scene=r.scene(), renderer=renderer)
    r._do_render(frame_range=frame_range, renderer=renderer)
    return {"render": hashes["render"], "frames": list(frame_range), "wall_s": time.perf_counter() - t0,
            "rendered": n_done() - before, "warm": reused}


def run(experiment, *, run_dir=None, verbose: bool = True, progress: bool = True, force=(),
        take_over: bool = False, store=None, upto: str | None = None) -> RunResult:
    """Run an experiment (an :class:`ExperimentConfig`, a TOML path or a dict) into its run folder.

    Parameters
    ----------
    run_dir : override the config's ``output``
    verbose : print one line per stage (the same lines go to ``run.log``)
    progress : show progress bars (render, VO, Monte Carlo)
    force : stage names to redo even when their inputs did not change
    take_over : run into a folder claimed by another experiment, or a non-empty non-run folder
        (:mod:`bslam.experiment.runfolder`; ``bslam run --force``)
    store : a stage-store folder (or :class:`~bslam.experiment.stages.StageStore`) shared with other run
        folders: stages found there are not run again, stages run here are added to it (a study's variants)
    upto : stop after this stage (its outputs are written; ``metrics``/``summary`` stay empty before evaluation)

    Returns
    -------
    :class:`RunResult` (stages run/reused, metrics, summary table, plot and recording paths).

    The whole experiment is checked when it is loaded, before the folder is touched; then the folder is
    checked, locked and claimed (:func:`~bslam.experiment.runfolder.claim_run_folder`): another
    experiment's folder, a foreign non-empty folder or one another run is using raises
    :class:`~bslam.errors.RunFolderError`; an ``OSError`` while running becomes
    :class:`~bslam.errors.OutputError` naming the file.
    """
    from bslam.experiment.runfolder import claim_run_folder
    from bslam.fsutil import os_errors

    t0 = time.perf_counter()
    cfg = _as_config(experiment)
    bad = sorted(set(force) - set(STAGES))
    if bad:
        raise ConfigError(f"force: unknown stage(s) {bad}; stages: {', '.join(STAGES)}")
    if upto is not None and upto not in STAGES:
        raise ConfigError(f"upto: unknown stage {upto!r}; stages: {', '.join(STAGES)}")
    if store is not None and not isinstance(store, StageStore):
        store = StageStore(store)
    rd = Path(run_dir) if run_dir is not None else cfg.run_dir
    with claim_run_folder(rd, cfg.name, take_over=take_over) as lock, os_errors(rd, "cannot read or write"):
        return _run_claimed(cfg, rd, verbose, progress, force, t0, lock.previous_owner, store, upto)


def _run_claimed(cfg, rd: Path, verbose: bool, progress: bool, force, t0: float, previous_owner, store=None,
                 upto=None) -> RunResult:
    r = _Run(cfg, rd, verbose, progress, tuple(force), store=store)
    p = r.p
    d = experiment_to_dict(cfg)
    atomic_write_text(p["config"], to_toml(d, header=f"resolved experiment config (from {cfg.source_file or 'Python'})"))
    atomic_write_json(p["config_json"], d)
    atomic_write_json(p["versions"], package_versions())
    r.log(f"experiment {cfg.name!r} -> {rd}")
    if previous_owner is not None:
        r.log(f"run folder taken over from {previous_owner} (--force)")
    for name in STAGES:  # each stage as the stage table declares it, in order
        r.run_stage(name)
        if name == "trajectory":
            r.check_sizes()  # before the render: a size that needs the trajectory's duration
        if name == upto:
            break
    if upto is not None and STAGES.index(upto) < STAGES.index("evaluation"):
        return RunResult(rd, dict(r.status), wall_s=time.perf_counter() - t0)
    metrics = json.loads(p["metrics"].read_text())
    summary = p["summary"].read_text().rstrip("\n")
    man = r.book.manifest("evaluation") or {}
    plots = [rd / q for q in man.get("plots", [])]
    res = RunResult(rd, dict(r.status), metrics, summary, plots, p["rrd"] if p["rrd"].exists() and
                    r.status.get("logging") != "skipped" else None, time.perf_counter() - t0)
    r.log(f"finished in {res.wall_s:.1f} s; stages: " + ", ".join(f"{k}={v}" for k, v in res.stages.items()))
    return res
