"""The frame-by-frame built-in DSO: bootstrap, tracking, keyframes, window optimisation.

Usage::

    dso = DSO(camera, DSOSettings.preset("default"))
    for k in range(len(seq)):
        out = dso.track(seq.load_frame(k), seq.t_s[k], exposure_ms=None)
    result = dso.result()        # VOResult with final (window-optimised) poses

Each :meth:`DSO.track` call returns a :class:`FrameOutput` with the pose at tracking time.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from bslam.camera import Camera
from bslam.dso.interface import FrameStatus, VOResult, flag_doubtful_poses
from bslam.errors import InputError

from . import kernels as K
from .bootstrap import Bootstrap
from .frames import Frame, Intrinsics, build_pyramid, select_points
from .photometric import Photometric
from .se3 import exp_se3, inv, log_se3, normalize
from .settings import DSOSettings
from .tracker import brightness_relative, make_track_ref, motion_hypotheses, track
from .window import Window

__all__ = ["DSO", "FrameOutput"]


@dataclass
class FrameOutput:
    """Result of :meth:`DSO.track` for one frame.

    ``T_vo_cam`` is camera-to-VO (NaN when there is no pose); ``rmse`` the photometric RMSE of
    the tracking [grey levels]; ``a, b`` the frame's affine brightness; ``ms`` the processing time.
    """

    index: int
    t_s: float
    status: FrameStatus
    T_vo_cam: np.ndarray
    is_keyframe: bool
    segment: int
    rmse: float
    a: float
    b: float
    ms: float
    n_points: int = 0


_NAN_POSE = np.full((4, 4), np.nan)

#: threads of the parallel kernels on :class:`DSO`'s tracing thread (its depth-filter search runs beside the
#: tracking, which holds one core)
TRACE_THREADS = 1


def _add_new_candidates(win: Window, fr: Frame, exclude: np.ndarray, s: DSOSettings):
    """Select keyframe ``fr``'s candidate points (``s.candidates_per_kf``, away from the points at ``exclude``) and
    add them to the window ``win``."""
    uv = select_points(fr.pyr, s.candidates_per_kf, s.grad_threshold, s.coarse_threshold_factor, exclude=exclude)
    win.add_candidates(fr, uv, settings=s)


def _tracing_thread_init():
    from bslam.backend import numba_threads

    numba_threads(TRACE_THREADS)


class DSO:
    """Direct sparse odometry, frame by frame (see the package docstring for the method)."""

    def __init__(self, camera: Camera, settings: DSOSettings | None = None, photometric: Photometric | None = None,
                 overlap_tracing: bool | None = None):
        """``overlap_tracing``: run a tracked frame's depth-filter update (the epipolar search of the candidate
        points in it) on a second thread while the next frame is tracked (see :meth:`_trace`); the poses are the
        same bits either way. None: where the parallel kernels have two threads or more
        (:func:`bslam.backend.numba_threads`; not on numba's ``workqueue`` layer, not with ``OMP_NUM_THREADS=1``)."""
        if not camera.is_pinhole:
            raise InputError(f"the built-in VO models a pinhole camera; this one has a {camera.model} lens (export the "
                             "sequence to upstream DSO, whose camera.txt line rectifies it, or render a pinhole)")
        s = settings or DSOSettings.preset("default")
        s.validate()
        self.base_s = s
        self.s = s
        self.noise_factor = 1.0
        self.noise_rmse = None
        self.brightness_fixed = s.brightness == "fixed"
        self.prefilter = None
        self.noise_sigma0 = None
        self._first_exposure = None
        self.input_camera = camera
        if s.work_width and (s.work_width < camera.width or s.work_height < camera.height):
            # a reduced working resolution (never upsampled)
            sx, sy = s.work_width / camera.width, s.work_height / camera.height
            self.camera = Camera(s.work_width, s.work_height, camera.fx * sx, camera.fy * sy, camera.cx * sx,
                                 camera.cy * sy)
        else:
            self.camera = camera
        self.intr = Intrinsics.from_camera(self.camera)
        self.photo = photometric or Photometric()
        h = self.camera.height
        lv = 1
        while lv < s.pyramid_levels and (h >> lv) >= 20:
            lv += 1
        self.levels = lv
        self.records: list[dict] = []
        self.init_why = "no frame yet"  # why the VO has not initialised (yet), for the user
        self.points_vo: dict[int, np.ndarray] = {}
        self.segment = -1
        self._trace_job = None  # (pid, Future) of the pending step on the tracing thread, see _in_background
        self._tracer = None  # (pid, its thread: a one-worker executor), started on first use
        if overlap_tracing is None:
            from bslam.backend import numba_module, numba_threads

            n, layer = numba_threads(numba_module().get_num_threads())  # keeps the calling thread's count
            overlap_tracing = n >= 2 and layer != "workqueue"
        self.overlap_tracing = bool(overlap_tracing)
        self._reset_tracking()

    # ------------------------------------------------------------------ state
    def _reset_tracking(self):
        self._join_trace()
        self.window = None
        self.ref = None
        self.last = None  # last tracked Frame
        self.last2 = None
        self.last_rmse = None
        self.kf_first_rmse = None
        self.frames_since_kf = 0
        self.boot = Bootstrap(self.intr.K(), self.s)
        self.boot_buf: list[tuple] = []  # (record index, t_s, exposure, image)
        self.boot_old: list[tuple] = []  # the same, of bootstrap attempts given up (_restart_bootstrap)
        self.state = "bootstrap"

    def _set_noise_factor(self, f: float, force: bool = False):
        """Scale the photometric thresholds by ``f >= 1`` (see ``DSOSettings.noise_adaptive``)."""
        b = self.base_s
        f = max(1.0, float(f)) if b.noise_adaptive else 1.0
        if abs(f / self.noise_factor - 1.0) < 0.1 and not force:
            return
        self._join_trace()
        self.noise_factor = f
        pa, pb = (b.fixed_prior_a, b.fixed_prior_b) if self.brightness_fixed else (b.affine_prior_a, b.affine_prior_b)
        self.s = b.replace(huber=b.huber * f, outlier_energy=b.outlier_energy * f,
                           trace_energy_th=b.trace_energy_th * f * f, track_fail_rmse=b.track_fail_rmse * f,
                           affine_prior_a=pa, affine_prior_b=pb)
        if self.window is not None:
            self.window.s = self.s
        self.boot.s = self.s

    def _observe_rmse(self, rmse: float):
        if not np.isfinite(rmse):
            return
        self.noise_rmse = rmse if self.noise_rmse is None else 0.9 * self.noise_rmse + 0.1 * rmse
        self._set_noise_factor(self.noise_rmse / self.base_s.noise_reference_rmse)

    @staticmethod
    def image_noise_sigma(img) -> float:
        """Noise estimate [grey levels] of one image (Immerkaer 1996): ``sqrt(pi/2)/6 mean|I * M|``
        with the 3x3 Laplacian-difference mask ``M``; textured images read somewhat high."""
        import cv2

        M = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
        r = cv2.filter2D(np.asarray(img, np.float32), -1, M)[1:-1, 1:-1]
        return float(np.sqrt(np.pi / 2.0) / 6.0 * np.mean(np.abs(r)))

    def _prep(self, image) -> np.ndarray:
        img = np.asarray(image)
        if img.ndim == 3:
            import cv2

            img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
        if img.shape != (self.input_camera.height, self.input_camera.width):
            raise InputError(f"image is {img.shape[1]}x{img.shape[0]}, camera is "
                             f"{self.input_camera.width}x{self.input_camera.height}")
        import cv2

        f = self.photo.apply(img)
        if self.camera is not self.input_camera:
            f = cv2.resize(f, (self.camera.width, self.camera.height), interpolation=cv2.INTER_AREA)
        if self.prefilter is None:
            sig = self.base_s.prefilter_sigma
            if sig < 0:
                sn = self.image_noise_sigma(f)
                self.noise_sigma0 = sn
                sig = min(1.2, 0.5 * sn / self.base_s.noise_reference_rmse) if sn > self.base_s.noise_reference_rmse else 0.0
            self.prefilter = float(sig)
        self._unfiltered = f  # the bootstrap's corner tracker works on the unfiltered image
        if self.prefilter > 0:
            f = cv2.GaussianBlur(f, (0, 0), self.prefilter)
        return np.ascontiguousarray(f, dtype=np.float32)

    def _frame(self, idx, t_s, exposure, img):
        return Frame(idx, float(t_s), float(exposure), build_pyramid(img, self.levels))

    # ------------------------------------------------------------------ public API
    def track(self, image, t_s: float, exposure_ms: float | None = None) -> FrameOutput:
        """Process one frame (uint8 gray ``(H,W)`` at the camera's size) and return its output."""
        t0 = time.perf_counter()
        c0 = time.process_time()
        idx = len(self.records)
        if self.records and not t_s > self.records[-1]["t_s"]:
            raise InputError(f"frame {idx}: timestamps must increase ({t_s} after {self.records[-1]['t_s']})")
        exposure = 1.0 if exposure_ms is None else float(exposure_ms)
        if not exposure > 0:
            raise InputError(f"frame {idx}: exposure_ms must be positive, got {exposure_ms}")
        img = self._prep(image)
        if self.base_s.brightness == "auto":
            if self._first_exposure is None:
                self._first_exposure = exposure_ms
            fixed = exposure_ms is not None and (self.photo.inverse_response is not None
                                                 or exposure_ms == self._first_exposure)
            if fixed != self.brightness_fixed:
                self.brightness_fixed = fixed
                self._set_noise_factor(self.noise_factor, force=True)
        elif idx == 0:
            self._set_noise_factor(1.0, force=True)
        rec = {"t_s": float(t_s), "status": FrameStatus.NOT_INITIALISED, "ref": None, "T_rel": None,
               "T_cw": None, "is_kf": False, "segment": -1, "frame": None, "rmse": np.nan, "ms": 0.0, "a": 0.0,
               "b": 0.0}
        self.records.append(rec)
        if self.state == "bootstrap":
            self._bootstrap_step(idx, t_s, exposure, img)
        else:
            self._track_step(idx, t_s, exposure, img)
        rec["ms"] = 1e3 * (time.perf_counter() - t0)
        rec["cpu_ms"] = 1e3 * (time.process_time() - c0)
        return self._output(idx)

    def _output(self, idx) -> FrameOutput:
        r = self.records[idx]
        T = inv(r["T_cw"]) if r["T_cw"] is not None and r["status"] == FrameStatus.TRACKED else _NAN_POSE.copy()
        npts = len(self.window.points) if self.window is not None else 0
        return FrameOutput(idx, r["t_s"], FrameStatus(r["status"]), T, r["is_kf"], r["segment"], r["rmse"], r["a"],
                           r["b"], r["ms"], npts)

    # ------------------------------------------------------------------ bootstrap
    def _bootstrap_step(self, idx, t_s, exposure, img):
        if self.boot.first is None:
            if self.noise_rmse is None:  # thresholds from the noise left after the pre-filter
                self._set_noise_factor(self.image_noise_sigma(img) / self.base_s.noise_reference_rmse)
            self.boot.reset(self._unfiltered)
            self.boot_buf = [(idx, t_s, exposure, img)]
            return
        res = self.boot.add(self._unfiltered)
        self.boot_buf.append((idx, t_s, exposure, img))
        self.init_why = self.boot.why
        if res is None:
            if self.boot.n_frames > self.s.init_max_frames or self.boot.alive.sum() < self.s.init_min_inliers:
                self._restart_bootstrap()
            return
        if not self._initialise(res):
            # not good enough yet: keep waiting (more parallax) unless we ran out of frames
            if self.boot.n_frames > self.s.init_max_frames:
                self._restart_bootstrap()

    def _restart_bootstrap(self):
        """Give up the bootstrap attempt: it starts again from the newest frame. The attempt's other frames are kept
        (the newest ``init_max_frames`` of all attempts given up), so that once a map exists they are still tracked
        against its first keyframe (``backfill_bootstrap``): a standstill longer than one attempt keeps its poses."""
        if self.s.backfill_bootstrap:
            self.boot_old = (self.boot_old + self.boot_buf[:-1])[-self.s.init_max_frames:]
        self.boot.reset(self._unfiltered)
        self.boot_buf = self.boot_buf[-1:]

    def _initialise(self, res) -> bool:
        from scipy.spatial import cKDTree

        s = self.s
        i0, t0_, e0, img0 = self.boot_buf[0]
        ik, tk, ek, imgk = self.boot_buf[-1]
        f0 = self._frame(i0, t0_, e0, img0)
        fk = self._frame(ik, tk, ek, imgk)
        fk.T_cw = res.T_k0.copy()
        win = Window(self.intr, s, img0.shape)
        win.add_keyframe(f0, fix=True)
        uv = select_points(f0.pyr, max(s.candidates_per_kf, s.n_points), s.grad_threshold, s.coarse_threshold_factor)
        tree = cKDTree(res.uv0)
        _, nb = tree.query(uv, k=min(8, len(res.uv0)))
        nbr = res.rho0[nb]
        win.add_candidates(f0, uv, 0.5 * nbr.min(axis=1), 2.0 * nbr.max(axis=1))
        win.add_keyframe(fk)
        win.trace_candidates(fk)
        # the seeded intervals are loose; refine on the wide baseline
        n_act = win.activate()
        if n_act < 50:
            self.init_why = f"the two-view map gave {n_act} direct points (< 50)"
            return False
        win.optimize(2 * s.ba_iters)
        ba = win.last_ba
        if len(win.points) < 50 or not ba or ba["rmse"] > s.track_fail_rmse:
            self.init_why = (f"the two-view map did not hold in the window optimisation ({len(win.points)} points, "
                             f"photometric RMSE {ba.get('rmse', float('nan')):.1f} > {s.track_fail_rmse:g})")
            return False
        rho_med = float(np.median(win.points.rho))
        if not (rho_med > 0):
            self.init_why = "the two-view map has no positive depths"
            return False
        self.segment += 1
        self.window = win
        # records for the two keyframes
        for f in (f0, fk):
            r = self.records[f.index]
            r.update(status=FrameStatus.TRACKED, is_kf=True, frame=f, segment=self.segment, T_cw=f.T_cw.copy(),
                     a=f.a, b=f.b, rmse=ba["rmse"])
        # backfill the frames between with tracking against the first keyframe
        ref0 = self._ref_for(f0)
        xi = log_se3(fk.T_cw)
        k = len(self.boot_buf) - 1
        prev_T = np.eye(4)
        for j, entry in enumerate(self.boot_buf[1:-1], start=1):
            if not s.backfill_bootstrap:
                break
            T_rel = self._backfill(ref0, f0, e0, entry, exp_se3(xi * j / k), prev_T)
            prev_T = prev_T if T_rel is None else T_rel
        # then the frames of the attempts given up before, newest first, as long as they track (from the pose of
        # the frame after them)
        prev_T = np.eye(4)
        for entry in reversed(self.boot_old):
            prev_T = self._backfill(ref0, f0, e0, entry, prev_T, np.eye(4))
            if prev_T is None:
                break
        self.boot_old = []
        # continue normally from the second keyframe
        self._after_keyframe(fk)
        self.last2 = None
        if k >= 2 and self.records[self.boot_buf[-2][0]]["T_cw"] is not None:
            lf = Frame(self.boot_buf[-2][0], self.boot_buf[-2][1], self.boot_buf[-2][2], [])
            lf.T_cw = self.records[self.boot_buf[-2][0]]["T_cw"]
            self.last2 = lf
        else:
            lf = Frame(i0, t0_, e0, [])
            lf.T_cw = exp_se3(xi * (k - 1) / k)
            self.last2 = lf
        self.last = fk
        self.state = "tracking"
        self.boot_buf = []
        return True

    def _backfill(self, ref0, f0: Frame, e0, entry: tuple, T_init: np.ndarray, hypothesis: np.ndarray):
        """Track the buffered bootstrap frame ``entry`` (record index, t_s, exposure, image) against the first
        keyframe ``f0`` (its reference ``ref0``, its exposure as buffered ``e0``) from ``T_init`` (and ``hypothesis``); where it tracks, record its pose
        (TRACKED, backfilled) and return ``T_rel`` (frame from ``f0``), else None."""
        s = self.s
        ij, tj, ej, imj = entry
        fj = self._frame(ij, tj, ej, imj)
        a0 = float(np.log(ej / e0))
        tr = track(ref0, fj.pyr, T_init, a0, 0.0, s, alpha0=a0, hypotheses=[hypothesis], prior_alpha=s.affine_prior_a,
                   prior_beta=s.affine_prior_b)
        if not tr.ok:
            return None
        self.records[ij].update(status=FrameStatus.TRACKED, ref=f0, T_rel=tr.T_new_ref.copy(),
                                T_cw=tr.T_new_ref @ f0.T_cw, segment=self.segment, rmse=tr.rmse, backfilled=True)
        return tr.T_new_ref

    def _ref_for(self, f: Frame):
        u, v, r = self.window.track_points_in(f)
        ok = np.isfinite(u) & (r > 0)
        return make_track_ref(f, u[ok], v[ok], r[ok], self.intr, self.s.gradient_weight_c)

    # ------------------------------------------------------------------ tracking
    def _track_step(self, idx, t_s, exposure, img):
        s = self.s
        fr = self._frame(idx, t_s, exposure, img)
        ref = self.ref
        rf = ref.frame
        # constant-motion prior
        if self.last2 is not None:
            M = self.last.T_cw @ inv(self.last2.T_cw)
        else:
            M = np.eye(4)
        T_last_rel = self.last.T_cw @ inv(rf.T_cw)
        T_init = M @ T_last_rel
        A0, B0 = brightness_relative(rf.exposure, rf.a, rf.b, fr.exposure, self.last.a, self.last.b)
        alpha0 = np.log(fr.exposure / rf.exposure) - rf.a
        hyps = motion_hypotheses(T_init, T_last_rel)
        # brightness priors of the tracking, on (alpha - alpha0) and on B - B0 (B0: b_new = 0)
        tr = track(ref, fr.pyr, T_init, float(np.log(A0)), float(B0), s, alpha0=alpha0, hypotheses=hyps,
                   last_rmse=self.last_rmse, prior_alpha=s.affine_prior_a, prior_beta=s.affine_prior_b,
                   beta0=-float(np.exp(alpha0)) * rf.b)
        rec = self.records[idx]
        if not tr.ok:
            rec.update(status=FrameStatus.LOST, rmse=tr.rmse)
            self._reset_tracking()
            # restart: this frame starts a new bootstrap
            self.boot.reset(self._unfiltered)
            self.boot_buf = [(idx, t_s, exposure, img)]
            self.boot_old = []
            return
        fr.T_cw = normalize(tr.T_new_ref @ rf.T_cw)
        A = float(np.exp(tr.alpha))
        fr.a = tr.alpha - np.log(fr.exposure / rf.exposure) + rf.a
        fr.b = tr.beta + A * rf.b
        rec.update(status=FrameStatus.TRACKED, ref=rf, T_rel=tr.T_new_ref.copy(), T_cw=fr.T_cw.copy(),
                   segment=self.segment, rmse=tr.rmse, a=fr.a, b=fr.b)
        self.frames_since_kf += 1
        if self.kf_first_rmse is None:
            self.kf_first_rmse = tr.rmse
        # keyframe decision (paper sec. 3.3): flow, rotation-compensated flow, brightness change
        T = tr.T_new_ref
        f2, ft2, _ = K.flow_metrics(ref.u0, ref.v0, ref.rho, T[:3, :3].copy(), T[:3, 3].copy(), *self.intr.args())
        norm = s.kf_flow_scale * (self.intr.width + self.intr.height)
        score = (s.kf_flow_weight * np.sqrt(f2) + s.kf_flow_t_weight * np.sqrt(ft2)) / norm \
            + s.kf_brightness_weight * abs(tr.alpha - np.log(fr.exposure / rf.exposure)) / 0.5
        need_kf = (score > 1.0 or self.frames_since_kf >= s.kf_max_interval
                   or tr.rmse > s.kf_rmse_factor * self.kf_first_rmse)
        self.last2, self.last = self.last, fr
        self.last_rmse = tr.rmse
        # the depth filters learn from this frame; a keyframe needs them now, another frame's update may run
        # while the next frame is tracked
        self._trace(fr, background=not need_kf)
        if need_kf:
            self._make_keyframe(fr)
            rec.update(is_kf=True, frame=fr)

    def _trace(self, fr: Frame, background: bool):
        """Update the candidates' depth intervals by their epipolar search in the tracked frame ``fr``
        (:meth:`Window.trace_candidates`), after the previous frame's update; on the tracing thread where
        ``background`` (see :meth:`_in_background`)."""
        self._in_background(background, self.window.trace_candidates, fr, self.s)

    def _in_background(self, background: bool, fn, *args):
        """Run ``fn(*args)``, a step that changes only the window's candidates, after the previous one.

        With ``overlap_tracing`` and ``background`` it runs on the tracing thread and this returns at once: the
        next frame's tracking does not read the candidates (it uses the reference built at the last keyframe),
        and everything that does (the next such step, a keyframe, a reset, a settings change, the result) first
        waits for it (:meth:`_join_trace`). The steps run in frame order with the settings of the moment they
        were asked for (``args`` carry them), so the result is the same bits as in one thread."""
        self._join_trace()
        if not (background and self.overlap_tracing):
            fn(*args)
            return
        if self._tracer is None or self._tracer[0] != os.getpid():  # (a forked child has no copy of the thread)
            import weakref
            from concurrent.futures import ThreadPoolExecutor

            ex = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bslam-dso-trace",
                                    initializer=_tracing_thread_init)
            weakref.finalize(self, ex.shutdown, wait=False)
            self._tracer = (os.getpid(), ex)
        self._trace_job = (os.getpid(), self._tracer[1].submit(fn, *args))

    def _join_trace(self):
        """Wait for the pending step of :meth:`_in_background` (re-raises its error)."""
        job, self._trace_job = self._trace_job, None
        if job is None:
            return
        if job[0] != os.getpid():  # forked while it ran: the thread and its half-made update stayed in the parent
            raise RuntimeError("this DSO was forked while an update of its candidate points ran on its tracing "
                               "thread; go on with it in the process that made it, or make it with "
                               "overlap_tracing=False")
        job[1].result()

    def _make_keyframe(self, fr: Frame):
        s = self.s
        win = self.window
        # The keyframes that this one pushes out of the window (every one whose points it no longer sees,
        # then the distance score's) leave before it is optimised: that step no longer constrains them,
        # and left in it a leaving keyframe slid by up to 0.09 VO units (1.7 m on the demo route) just
        # before it was dropped, and that slide was its reported pose. Their pose is the one the window
        # last fitted with all their observations.
        leaving = win.choose_marginalization(fr)
        # A keyframe that outlives the keyframe made after it reports the pose of the last fit they were in
        # together (their snapshot; see final_T_cw), so the frames between them come from one window state.
        for i in leaving:
            self._freeze_report(win.frames[i])
        for i in reversed(leaving):
            f = win.frames[i]
            self.points_vo[f.index] = win.points_world(f.kf_id, self._kf_T_cw(f))  # beside its reported pose
            win.marginalize_frame(i)
            self.records[f.index]["T_cw"] = f.T_cw.copy()
            f.pyr = None  # free the images
        win.add_keyframe(fr)
        win.activate()
        win.optimize(s.ba_iters)
        # points that cannot be seen from the newest keyframe leave the window (into the prior)
        newest = len(win.frames) - 1
        gone = ~win.points.res_on[:, newest] & (win.points.host != fr.kf_id)
        win.marginalize_points(gone)
        self._after_keyframe(fr)

    def _freeze_report(self, leaving: Frame):
        """Fix the reported pose of ``leaving`` and of the keyframe made just before it, if that one stays in
        the window, at their current (last fitted) poses."""
        for f in self.window.frames:
            if f.kf_id in (leaving.kf_id, leaving.kf_id - 1) and "T_report" not in self.records[f.index]:
                self.records[f.index]["T_report"] = f.T_cw.copy()

    def _kf_T_cw(self, f: Frame) -> np.ndarray:
        """The pose reported for keyframe ``f`` (see :meth:`final_T_cw`)."""
        r = self.records[f.index]
        return r["T_report"] if "T_report" in r else f.T_cw

    def _after_keyframe(self, fr: Frame):
        win = self.window
        u, v, r = win.track_points_in(fr)
        ok = np.isfinite(u)
        # the new keyframe's candidates (away from its points) are first needed by the next frame's depth-filter
        # update: chosen on the tracing thread while that frame is tracked
        self._in_background(True, _add_new_candidates, win, fr, np.stack([u[ok], v[ok]], axis=1), self.s)
        self.ref = win.make_track_ref()
        self.frames_since_kf = 0
        self.kf_first_rmse = None
        self.records[fr.index]["T_cw"] = fr.T_cw.copy()

    # ------------------------------------------------------------------ output
    def keyframe_points(self) -> dict[int, np.ndarray]:
        """Active points per keyframe (frame index -> (M,3) VO frame), marginalised + current window, each placed
        from its keyframe's reported pose (:meth:`final_T_cw`: a keyframe that outlived the one after it reports
        an earlier fit than its current one), so that they project where the keyframe saw them."""
        out = dict(self.points_vo)
        if self.window is not None:
            for f in self.window.frames:
                out[f.index] = self.window.points_world(f.kf_id, self._kf_T_cw(f))
        return out

    def final_T_cw(self, idx) -> np.ndarray | None:
        """The reported world-to-camera pose of frame ``idx`` (None without a pose).

        A keyframe reports its pose of the last window fit that held both it and the keyframe made after it
        (for most keyframes, which leave first, their last fit); a frame tracked against keyframe ``k``
        reports ``T_rel`` times ``k``'s reported pose (``refine_output_poses``). Issue 27: a keyframe kept
        long in the window by the distance score (one that looks down the next street) drifts with the
        window's gauge and scale after the keyframes around it in time have left; its final pose then no
        longer fits theirs (demo route: a keyframe kept 130 frames ended 88 mm and 0.13 deg off while the
        frames around it were ~15 mm off; 0.1-0.26 m kinks at such keyframes on the demo's sampler seeds).
        """
        r = self.records[idx]
        if r["status"] != FrameStatus.TRACKED:
            return None
        if r["is_kf"] and r["frame"] is not None:
            return self._kf_T_cw(r["frame"])
        if self.s.refine_output_poses and r["ref"] is not None:
            return r["T_rel"] @ self._kf_T_cw(r["ref"])
        return r["T_cw"]

    def result(self, meta: dict | None = None) -> VOResult:
        self._join_trace()
        n = len(self.records)
        T = np.full((n, 4, 4), np.nan)
        st = np.array([int(r["status"]) for r in self.records], dtype=np.int8)
        seg = np.full(n, -1, dtype=np.int64)
        for i, r in enumerate(self.records):
            Tcw = self.final_T_cw(i)
            if Tcw is not None:
                T[i] = inv(normalize(Tcw))
                seg[i] = r["segment"]
        kf = np.array([bool(r["is_kf"]) for r in self.records])
        ms = np.array([r["ms"] for r in self.records])
        cpu = np.array([r.get("cpu_ms", np.nan) for r in self.records])
        trk = (st == FrameStatus.TRACKED) & ~kf
        timings = {
            "total_s": float(ms.sum() / 1e3),
            "per_frame_ms": float(ms.mean()) if n else 0.0,
            "tracked_frame_ms": float(ms[trk].mean()) if trk.any() else float("nan"),
            "keyframe_ms": float(ms[kf].mean()) if kf.any() else float("nan"),
            "frame_ms": ms.tolist(),
            # process CPU time (all threads of this process): the cost on an otherwise idle machine
            "cpu_total_s": float(np.nansum(cpu) / 1e3),
            "cpu_tracked_frame_ms": float(np.nanmean(cpu[trk])) if trk.any() else float("nan"),
            "cpu_keyframe_ms": float(np.nanmean(cpu[kf])) if kf.any() else float("nan"),
        }
        m = {"settings": self.base_s.to_dict(), "noise_factor": self.noise_factor, "prefilter_sigma": self.prefilter,
             "noise_sigma_first_frame": self.noise_sigma0, "n_keyframes": int(kf.sum()),
             "work_size": [self.camera.width, self.camera.height],
             "segments_note": "each segment has its own VO frame (its first keyframe's camera) and scale"}
        if not (st == FrameStatus.TRACKED).any():
            m["init_failure"] = self.init_why
            m.setdefault("notes", []).append(f"the VO never initialised in {n} frames: {self.init_why}")
        elif self.state == "bootstrap":
            m.setdefault("notes", []).append(f"tracking was lost and the VO had not initialised again by the last "
                                             f"frame: {self.init_why}")
        if meta:
            m.update(meta)
        res = VOResult(np.array([r["t_s"] for r in self.records]), T, st, kf, self.keyframe_points(), seg, timings,
                       "builtin", m)
        return flag_doubtful_poses(res, self.base_s.doubtful_factor)
