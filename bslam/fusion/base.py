"""The common interface of every fusion filter: inputs, results, cases and the method registry.

Every filter in :mod:`bslam.fusion` (the paper's linear KF, and the scale-aware EKF, UKF, particle
filter, smoothers, pose graph, ...) consumes one :class:`FusionInputs` and returns one
:class:`FusionResult`, configured by a :class:`FusionCase`. A filter registers itself with
:func:`register_method` and is run with :func:`run_case`::

    inputs = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T_vo, gt=gt)
    result = run_case(FusionCase("gps+vo-velocity", vo="velocity", gps_period_frames=50), inputs)
    result.metrics(gt)        # RMSE per axis over all frames, NEES, NIS, ...

Conventions
-----------
* World = local ENU frame (x East, y North, z Up) [m], the same as bslam's Z-up world and the
  frame of :class:`bslam.gnss.GnssFixes`. Times in seconds.
* Frames ``k = 0..N-1`` at ``t_s[k]``; filters output one estimate per frame (after that
  frame's updates).
* VO poses ``T_vo_cam`` are camera-to-VO (CV camera axes) in the VO's own scale, in tracking
  segments (``vo_segment``: a VO restart begins a new segment in a new frame and scale). Each segment's
  frame is its origin camera's frame, placed in the world once by
  :func:`bslam.dso.interface.place_segments` (see :mod:`bslam.fusion.inputs`): the first segment with
  ``T_world_cam0`` when given, else the ground-truth pose of its origin frame (the first VO pose, as
  in the paper); later segments causally at the previous segment's last placed pose
  (``vo_placement="causal"``, re-anchored or re-opened by the filters) or at the ground truth of their
  own origin frames (``vo_placement="oracle"``). ``p_world = R_j (s * p_vo) + t_j`` for a scale ``s``
  (1 = raw, "unscaled").
* GNSS fixes are assigned to frames by time (:meth:`FusionInputs.gnss_frame_index`): a fix
  belongs to the first frame whose time is ``>= t_fix - 1e-6 s``; with several fixes for one
  frame the latest is used; fixes before the first frame or after the last are dropped (counted in
  :attr:`FusionInputs.gnss_dropped`). A case's ``gps_period_frames = N`` then keeps only frames with
  ``k % N == gps_phase_frames`` (the paper's "GPS every N-th frame").
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from bslam import geometry as geo
from bslam.errors import ConfigError, FusionError, InputError
from bslam.eval.metrics import chi2_mean_bounds  # the one bounds function (re-exported)
from bslam.fusion import inputs as _inp
from bslam.gnss.fixes import GnssFixes
from bslam.trajectory import Trajectory, validate_times

__all__ = [
    "FusionInputs",
    "FusionResult",
    "UpdateLog",
    "UpdateRecorder",
    "FusionCase",
    "check_method_params",
    "Fuser",
    "register_method",
    "get_method",
    "method_names",
    "run_case",
    "oracle_uses",
    "rmse_per_axis",
    "nees",
    "chi2_mean_bounds",
    "kf_update",
    "GPS_MODES",
    "VO_MODES",
]

#: GPS measurement selections understood by the built-in filters ("xy" as in the paper).
GPS_MODES = ("xy", "xyz", "none")
#: VO measurement selections of the paper's cases (other filters may accept more).
VO_MODES = ("none", "position", "aligned", "velocity")

_FIX_TIME_TOL_S = _inp.FIX_TIME_TOL_S


# ----------------------------------------------------------------------------- inputs

@dataclass(frozen=True, eq=False)
class FusionInputs:
    """Everything a fusion filter may use, for ``N`` frames.

    Attributes
    ----------
    t_s : (N,) frame times [s], strictly increasing
    gnss : :class:`~bslam.gnss.GnssFixes` or None; own time stamps (see module doc for frame matching)
    T_vo_cam : (N,4,4) VO poses (VO frame, VO scale) or None; NaN rows where the VO has no pose
    vo_valid : (N,) bool, frames with a VO pose; default: frames whose pose is finite
    T_world_cam0 : (4,4) pose that places the (first segment's) VO frame in the world; default the
        ground-truth pose of the first VO pose's frame (for lever arms and the like: the first pose of ``gt``)
    vo_segment : (N,) int tracking segment per frame (``VOResult.segment``); default one segment
    vo_placement : ``"causal"`` (default) or ``"oracle"``: how segments after the first are placed
        (see the module doc); ``"oracle"`` uses ground truth beyond the first pose
    T_world_vo : ``{segment: (4,4)}`` placements given by the caller (win over the above)
    vo_oracle : ground truth the VO result used to choose its frames (:func:`bslam.dso.first_map.oracle_uses`)
    gt : ground-truth :class:`~bslam.trajectory.Trajectory` (evaluation, "initialized" starts,
        alignment cases); interpolated to ``t_s`` when its times differ
    fps : frame rate [1/s]; default ``(N-1) / (t_s[-1] - t_s[0])``
    meta : free-form (source files, settings)
    """

    t_s: np.ndarray
    gnss: GnssFixes | None = None
    T_vo_cam: np.ndarray | None = None
    vo_valid: np.ndarray | None = None
    T_world_cam0: np.ndarray | None = None
    gt: Trajectory | None = None
    fps: float | None = None
    meta: dict = field(default_factory=dict)
    vo_segment: np.ndarray | None = None
    vo_placement: str = "causal"
    T_world_vo: Mapping | None = None
    vo_oracle: tuple = ()

    def __post_init__(self):
        t = validate_times(self.t_s, "FusionInputs.t_s")
        n = len(t)
        if n < 1:
            raise InputError("FusionInputs.t_s: needs at least one frame")
        t.setflags(write=False)
        object.__setattr__(self, "t_s", t)
        if self.gnss is not None and not isinstance(self.gnss, GnssFixes):
            raise InputError(f"FusionInputs.gnss must be GnssFixes or None, got {type(self.gnss).__name__}")
        if self.gt is not None and not isinstance(self.gt, Trajectory):
            raise InputError(f"FusionInputs.gt must be a Trajectory or None, got {type(self.gt).__name__}")
        if self.T_vo_cam is not None:
            T = np.array(self.T_vo_cam, dtype=np.float64)
            if T.shape != (n, 4, 4):
                raise InputError(f"FusionInputs.T_vo_cam must have shape ({n},4,4), got {T.shape}")
            fin = np.all(np.isfinite(T.reshape(n, 16)), axis=1)
            if self.vo_valid is None:
                valid = fin
            else:
                valid = np.asarray(self.vo_valid, dtype=bool).copy()
                if valid.shape != (n,):
                    raise InputError(f"FusionInputs.vo_valid must have shape ({n},), got {valid.shape}")
                if np.any(valid & ~fin):
                    i = int(np.argmax(valid & ~fin))
                    raise InputError(f"FusionInputs.T_vo_cam: frame {i} is marked valid but is not finite")
            if valid.any():
                geo.validate_poses(T[valid], "FusionInputs.T_vo_cam")
            T.setflags(write=False)
            valid.setflags(write=False)
            object.__setattr__(self, "T_vo_cam", T)
            object.__setattr__(self, "vo_valid", valid)
            if self.vo_segment is not None and np.shape(self.vo_segment) != (n,):
                raise InputError(f"FusionInputs.vo_segment must have shape ({n},), got {np.shape(self.vo_segment)}")
            seg = _inp.segment_index(valid, self.vo_segment)
            seg.setflags(write=False)
            object.__setattr__(self, "vo_segment", seg)
        elif self.vo_valid is not None or self.vo_segment is not None:
            raise InputError("FusionInputs.vo_valid / vo_segment given without T_vo_cam")
        if self.vo_placement not in ("causal", "oracle"):
            raise InputError(f"FusionInputs.vo_placement must be 'causal' or 'oracle', got {self.vo_placement!r}")
        T0 = self.T_world_cam0
        object.__setattr__(self, "_t0_given", T0 is not None)
        if T0 is None and self.gt is not None:
            T0 = self.gt_poses[0]
        if T0 is not None:
            T0 = geo.validate_poses(T0, "FusionInputs.T_world_cam0")[0]
            T0.setflags(write=False)
        object.__setattr__(self, "T_world_cam0", T0)
        if self.T_world_vo is not None:
            object.__setattr__(self, "T_world_vo", {int(k): np.array(v, dtype=np.float64)
                                                    for k, v in dict(self.T_world_vo).items()})
        object.__setattr__(self, "_segments", None)
        fps = self.fps
        if fps is None:
            fps = (n - 1) / (t[-1] - t[0]) if n > 1 else float("nan")
        fps = float(fps)
        if n > 1 and not (fps > 0 and math.isfinite(fps)):
            raise InputError(f"FusionInputs.fps must be positive and finite, got {fps!r}")
        object.__setattr__(self, "fps", fps)
        object.__setattr__(self, "meta", dict(self.meta))

    @property
    def n_frames(self) -> int:
        return len(self.t_s)

    @property
    def has_vo(self) -> bool:
        return self.T_vo_cam is not None

    @property
    def gt_poses(self) -> np.ndarray:
        """Ground-truth poses at the frame times ``(N,4,4)`` (interpolated where the times differ)."""
        if self.gt is None:
            raise FusionError("FusionInputs: no ground truth (gt) given")
        gt_t = self.gt.t_s
        if len(gt_t) == len(self.t_s) and np.allclose(gt_t, self.t_s, rtol=0, atol=1e-9):
            return np.array(self.gt.T_world_cam)
        if self.t_s[0] < gt_t[0] - 1e-9 or self.t_s[-1] > gt_t[-1] + 1e-9:
            raise FusionError(
                f"FusionInputs: ground truth covers {gt_t[0]:.6f}..{gt_t[-1]:.6f} s, frames "
                f"{self.t_s[0]:.6f}..{self.t_s[-1]:.6f} s"
            )
        return self.gt.at(self.t_s, extrapolate=True)

    @property
    def gt_positions(self) -> np.ndarray:
        """Ground-truth camera positions at the frame times ``(N,3)`` [m]."""
        return self.gt_poses[:, :3, 3]

    @property
    def gt_velocities(self) -> np.ndarray:
        """Ground-truth velocities at the frame times ``(N,3)`` [m/s] (central differences)."""
        p = self.gt_positions
        return np.gradient(p, self.t_s, axis=0) if len(p) > 1 else np.zeros_like(p)

    def gnss_frame_index(self) -> np.ndarray:
        """``(N,)`` int: index into ``gnss`` of the fix available at each frame, -1 where none.

        A fix belongs to the first frame with ``t_s[k] >= t_fix - 1e-6``; fixes before the first
        frame or after the last frame are dropped (:attr:`gnss_dropped`); if several fixes fall on
        one frame the latest is used.
        """
        if self.gnss is None or len(self.gnss) == 0:
            return np.full(self.n_frames, -1, dtype=np.int64)
        return _inp.gnss_frame_index(self.t_s, self.gnss.t_s)[0]

    @property
    def gnss_dropped(self) -> dict:
        """Counts of fixes ``before`` the first frame, ``after`` the last, ``superseded`` and ``used``."""
        if self.gnss is None or len(self.gnss) == 0:
            return {"before": 0, "after": 0, "superseded": 0, "used": 0}
        return _inp.gnss_frame_index(self.t_s, self.gnss.t_s)[1]

    def gps_update_index(self, period_frames: int = 1, phase_frames: int = 0) -> np.ndarray:
        """Like :meth:`gnss_frame_index`, keeping only frames ``k % period_frames == phase_frames``."""
        period_frames = int(period_frames)
        if period_frames < 1:
            raise ConfigError(f"gps_period_frames must be >= 1, got {period_frames}")
        idx = self.gnss_frame_index()
        keep = (np.arange(self.n_frames) % period_frames) == (int(phase_frames) % period_frames)
        return np.where(keep, idx, -1)

    def vo_positions(self) -> np.ndarray:
        """VO positions in the VO frame ``(N,3)`` [VO units], NaN where invalid."""
        if self.T_vo_cam is None:
            raise FusionError("FusionInputs: no VO poses (T_vo_cam) given")
        p = np.array(self.T_vo_cam[:, :3, 3])
        p[~self.vo_valid] = np.nan
        return p

    @property
    def vo_segments(self) -> list:
        """The VO's tracking segments placed in the world (:class:`bslam.dso.interface.VOSegment` list)."""
        if self._segments is None:
            from bslam.dso.interface import FrameStatus, VOResult, place_segments

            if self.T_vo_cam is None:
                raise FusionError("FusionInputs: no VO poses (T_vo_cam) given")
            if not self._t0_given and self.gt is None and not self.T_world_vo:
                raise FusionError("FusionInputs: T_world_cam0 (or gt) is needed to place VO in the world")
            status = np.where(self.vo_valid, FrameStatus.TRACKED, FrameStatus.LOST)
            res = VOResult(self.t_s, self.T_vo_cam, status, np.zeros(self.n_frames, dtype=bool),
                           segment=self.vo_segment, backend="fusion-input")
            segs = place_segments(res, self.gt, placement=self.vo_placement, origin_pose="identity",
                                  T_world_origin0=self.T_world_cam0 if self._t0_given else None,
                                  given=self.T_world_vo)
            object.__setattr__(self, "_segments", segs)
        return self._segments

    @property
    def vo_segment_starts(self) -> np.ndarray:
        """``(N,)`` bool: first frame of every VO segment after the first (a restart)."""
        return _inp.segment_starts(self.vo_segment)

    @property
    def n_vo_restarts(self) -> int:
        return int(np.sum(self.vo_segment_starts)) if self.has_vo else 0

    def vo_positions_world(self, scale: float = 1.0) -> np.ndarray:
        """VO positions placed in the world per segment: ``R_j (scale p_vo) + t_j`` ``(N,3)``; NaN where invalid."""
        return _inp.vo_positions_world(self.vo_positions(), self.vo_segments, scale)

    def vo_positions_rotated(self) -> np.ndarray:
        """VO positions in world axes per segment, ``R_j p_vo`` ``(N,3)`` [VO units]; NaN where invalid."""
        return _inp.vo_positions_rotated(self.vo_positions(), self.vo_segments)

    def vo_velocity_world(self, first: str = "zero") -> np.ndarray:
        """VO velocity ``R_j (p_vo[k] - p_vo[k-1]) fps`` ``(N,3)`` [VO units/s] within segments, NaN elsewhere."""
        return _inp.vo_velocity_world(self.vo_positions(), self.vo_segments, self.fps, first)

    def vo_rotations_world(self) -> np.ndarray:
        """``(N,3,3)`` world orientation of the VO camera, ``R_j R_vo_cam[k]``; NaN where the VO has no pose."""
        _, _, R, _ = _inp.segment_frame_arrays(self.vo_segments, self.n_frames)
        out = np.full((self.n_frames, 3, 3), np.nan)
        ok = self.vo_valid
        out[ok] = R[ok] @ self.T_vo_cam[ok, :3, :3]
        return out

    def replace(self, **changes) -> FusionInputs:
        """A copy with some fields changed (validated again; a derived ``T_world_cam0`` is derived again)."""
        if "T_world_cam0" not in changes and not self._t0_given:
            changes["T_world_cam0"] = None
        return dataclasses.replace(self, **changes)


# ----------------------------------------------------------------------------- update logs

@dataclass(eq=False)
class UpdateLog:
    """Every update of one sensor (measurement model) during a run, ``K`` updates of dimension ``m``.

    Attributes
    ----------
    sensor : name, e.g. ``"gps"``, ``"vo_velocity"``
    frame : (K,) frame index of each update
    t_s : (K,) time of each update [s]
    innovation : (K,m) ``nu = z - H x_prior``
    S : (K,m,m) innovation covariance ``H P_prior H^T + R``
    nis : (K,) normalised innovation squared ``nu^T S^-1 nu``
    accepted : (K,) bool, False where a gate rejected the measurement (it was then not applied)
    """

    sensor: str
    frame: np.ndarray
    t_s: np.ndarray
    innovation: np.ndarray
    S: np.ndarray
    nis: np.ndarray
    accepted: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.innovation.shape[1]) if self.innovation.ndim == 2 else 0

    def __len__(self) -> int:
        return len(self.frame)

    def mean_nis(self, accepted_only: bool = True) -> float:
        m = self.accepted if accepted_only else np.ones(len(self), dtype=bool)
        return float(np.mean(self.nis[m])) if m.any() else float("nan")


class UpdateRecorder:
    """Collects updates during a run; :meth:`finish` returns ``{sensor: UpdateLog}``."""

    def __init__(self):
        self._rows: dict[str, list] = {}

    def add(self, sensor: str, frame: int, t_s: float, innovation, S, accepted: bool = True,
            nis: float | None = None) -> float:
        """Record one update; returns its NIS (computed from ``innovation`` and ``S`` unless given)."""
        nu = np.asarray(innovation, dtype=np.float64).reshape(-1)
        S = np.asarray(S, dtype=np.float64).reshape(len(nu), len(nu))
        if nis is None:
            nis = float(nu @ np.linalg.solve(S, nu))
        self._rows.setdefault(sensor, []).append((int(frame), float(t_s), nu, S, float(nis), bool(accepted)))
        return nis

    def finish(self) -> dict[str, UpdateLog]:
        out = {}
        for sensor, rows in self._rows.items():
            fr, t, nu, S, nis, acc = zip(*rows)
            out[sensor] = UpdateLog(sensor, np.array(fr, dtype=np.int64), np.array(t), np.stack(nu), np.stack(S),
                                    np.array(nis), np.array(acc, dtype=bool))
        return out


# ----------------------------------------------------------------------------- metrics

def rmse_per_axis(errors) -> np.ndarray:
    """Root mean square per column over **all rows**: ``sqrt(mean_k e[k, j]^2)`` for ``errors (N,d)``."""
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim != 2 or e.shape[0] == 0:
        raise InputError(f"rmse_per_axis: expected a non-empty (N,d) array, got {e.shape}")
    return np.sqrt(np.mean(e * e, axis=0))


def nees(errors, cov) -> np.ndarray:
    """Normalised estimation error squared ``e_k^T P_k^-1 e_k`` for ``errors (...,d)``, ``cov (...,d,d)``."""
    e = np.asarray(errors, dtype=np.float64)
    P = np.asarray(cov, dtype=np.float64)
    # inverting P on its own batch shape (often shared across runs) and broadcasting is much cheaper
    # than solving per error vector
    return np.einsum("...i,...ij,...j->...", e, np.linalg.inv(P), e)


def kf_update(x, P, y, H, Rm, active):
    """Batched Kalman update in Joseph form where ``active``; the rest of the batch is returned unchanged.

    Parameters
    ----------
    x : (B, n) states; P : (B, n, n) covariances
    y : (B, m) innovations ``z - h(x)``; H : (B, m, n) measurement Jacobians; Rm : (B, m, m) noise covariances
    active : (B,) bool, which runs take the update

    Returns
    -------
    x, P : updated (new arrays); nis : (B,) normalised innovation squared ``y^T S^-1 y`` (NaN where inactive)
    """
    S = H @ P @ np.swapaxes(H, -1, -2) + Rm  # S = H P H^T + R
    PHt = P @ np.swapaxes(H, -1, -2)
    K = np.swapaxes(np.linalg.solve(S, np.swapaxes(PHt, -1, -2)), -1, -2)  # K = P H^T S^-1
    nis = np.einsum("bi,bi->b", y, np.linalg.solve(S, y[..., None])[..., 0])
    n = x.shape[-1]
    IKH = np.eye(n) - K @ H
    Pn = IKH @ P @ np.swapaxes(IKH, -1, -2) + K @ Rm @ np.swapaxes(K, -1, -2)  # (I-KH) P (I-KH)^T + K R K^T
    Pn = 0.5 * (Pn + np.swapaxes(Pn, -1, -2))
    xn = x + np.einsum("bij,bj->bi", K, y)  # x + K y
    a = active[:, None]
    return np.where(a, xn, x), np.where(a[..., None], Pn, P), np.where(active, nis, np.nan)



# ----------------------------------------------------------------------------- results

@dataclass(eq=False)
class FusionResult:
    """One filter run: a state estimate per frame plus everything needed to judge it.

    Attributes
    ----------
    t_s : (N,) frame times [s]
    state : (N,n) posterior state after each frame's updates
    covariance : (N,n,n) posterior covariance
    state_names : n names (e.g. ``("x", "vx", "y", "vy", "z", "vz")``)
    positions_world : (N,3) estimated camera positions in the world [m]
    position_covariance : (N,3,3) their covariance [m^2]
    velocities_world : (N,3) estimated velocities [m/s] or None
    velocity_covariance : (N,3,3) or None
    updates : ``{sensor: UpdateLog}`` innovations, their covariances and NIS per update
    method : registered method name; ``case`` the case name
    extras : filter-specific per-frame arrays or scalars, e.g. ``scale`` (N,), ``scale_var`` (N,),
        ``yaw_rad``, ``alignment`` (a dict); each documented by its filter
    meta : settings used (JSON-able)
    """

    t_s: np.ndarray
    state: np.ndarray
    covariance: np.ndarray
    state_names: tuple
    positions_world: np.ndarray
    position_covariance: np.ndarray
    velocities_world: np.ndarray | None = None
    velocity_covariance: np.ndarray | None = None
    updates: dict = field(default_factory=dict)
    method: str = ""
    case: str = ""
    extras: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        n = len(self.t_s)
        if self.positions_world.shape != (n, 3) or self.position_covariance.shape != (n, 3, 3):
            raise FusionError(
                f"FusionResult: positions {self.positions_world.shape} / covariance "
                f"{self.position_covariance.shape} do not match {n} frames"
            )
        if self.state.shape[0] != n or self.covariance.shape != (n, self.state.shape[1], self.state.shape[1]):
            raise FusionError(f"FusionResult: state {self.state.shape} / covariance {self.covariance.shape} mismatch")
        self.state_names = tuple(self.state_names)

    def __len__(self) -> int:
        return len(self.t_s)

    @staticmethod
    def _truth_positions(gt) -> np.ndarray:
        if isinstance(gt, FusionInputs):
            return gt.gt_positions
        if isinstance(gt, Trajectory):
            return gt.positions
        return np.asarray(gt, dtype=np.float64)

    def position_errors(self, gt) -> np.ndarray:
        """Estimate minus truth ``(N,3)`` [m]; ``gt`` is a Trajectory (same frames), FusionInputs or (N,3)."""
        p = self._truth_positions(gt)
        if p.shape != self.positions_world.shape:
            raise InputError(f"position_errors: truth has shape {p.shape}, estimate {self.positions_world.shape}")
        return self.positions_world - p

    def rmse(self, gt) -> np.ndarray:
        """RMSE per axis (x, y, z) over all frames [m]."""
        return rmse_per_axis(self.position_errors(gt))

    def nees_position(self, gt) -> np.ndarray:
        """Per-frame position NEES ``(N,)`` (3 degrees of freedom)."""
        return nees(self.position_errors(gt), self.position_covariance)

    def nees_state(self, truth_state) -> np.ndarray:
        """Per-frame full-state NEES ``(N,)`` against ``truth_state (N,n)`` in this result's state order."""
        x = np.asarray(truth_state, dtype=np.float64)
        if x.shape != self.state.shape:
            raise InputError(f"nees_state: truth has shape {x.shape}, state {self.state.shape}")
        return nees(self.state - x, self.covariance)

    def metrics(self, gt, axes: str = "xyz") -> dict:
        """JSON-able summary: RMSE per axis / horizontal / 3-D, error at the end, max, NEES, NIS per sensor.

        ``axes`` selects the position axes used for the NEES (e.g. ``"xy"`` when z is unobserved).
        """
        e = self.position_errors(gt)
        r = rmse_per_axis(e)
        sel = ["xyz".index(a) for a in axes]
        ne = nees(e[:, sel], self.position_covariance[:, sel][:, :, sel])
        out = {
            "method": self.method,
            "case": self.case,
            "n_frames": len(self),
            "rmse_m": {"x": r[0], "y": r[1], "z": r[2]},
            "rmse_xy_m": float(np.sqrt(r[0] ** 2 + r[1] ** 2)),
            "rmse_3d_m": float(np.sqrt(np.sum(r**2))),
            "final_error_m": {"x": e[-1, 0], "y": e[-1, 1], "z": e[-1, 2]},
            "max_error_xy_m": float(np.max(np.hypot(e[:, 0], e[:, 1]))),
            "nees_position": {"axes": axes, "mean": float(np.mean(ne)), "dof": len(sel)},
            "nis": {k: {"mean": v.mean_nis(), "dof": v.dim, "n_updates": len(v),
                        "n_rejected": int(np.sum(~v.accepted))} for k, v in self.updates.items()},
        }
        for k, v in self.extras.items():
            if isinstance(v, (int, float, np.floating, np.integer)):
                out.setdefault("extras", {})[k] = float(v)
        return _jsonable(out)


def _jsonable(o):
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return o


# ----------------------------------------------------------------------------- cases and registry

@dataclass(frozen=True)
class FusionCase:
    """A named fusion configuration: which method, which measurements, method settings.

    Attributes
    ----------
    name : case name (reported in results)
    method : registered method name (default ``"paper_kf"``)
    gps : GPS measurement: ``"xy"`` (the paper), ``"xyz"`` or ``"none"``
    gps_period_frames : use a GPS fix only at frames ``k % N == gps_phase_frames`` (1 = every frame)
    gps_phase_frames : see above
    vo : VO measurement: ``"none"``, ``"position"`` (raw), ``"aligned"`` (Umeyama-aligned position),
        ``"velocity"``; other filters may define more (they must reject values they do not support)
    initialized : start from the ground-truth state instead of zero
    params : method-specific settings (sigmas, process noise, update form, ...); each method
        documents its keys and raises :class:`~bslam.errors.ConfigError` for unknown ones
    description : one line for tables
    """

    name: str
    method: str = "paper_kf"
    gps: str = "xy"
    gps_period_frames: int = 1
    gps_phase_frames: int = 0
    vo: str = "none"
    initialized: bool = False
    params: Mapping = field(default_factory=dict)
    description: str = ""

    def __post_init__(self):
        if self.gps not in GPS_MODES:
            raise ConfigError(f"FusionCase {self.name!r}: gps must be one of {GPS_MODES}, got {self.gps!r}")
        if int(self.gps_period_frames) < 1:
            raise ConfigError(f"FusionCase {self.name!r}: gps_period_frames must be >= 1, got {self.gps_period_frames}")
        object.__setattr__(self, "gps_period_frames", int(self.gps_period_frames))
        object.__setattr__(self, "gps_phase_frames", int(self.gps_phase_frames))
        object.__setattr__(self, "params", dict(self.params))

    def replace(self, **changes) -> FusionCase:
        """A copy with fields changed; ``params=`` entries are merged into the existing params."""
        if "params" in changes:
            changes["params"] = {**self.params, **changes["params"]}
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return _jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping) -> FusionCase:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"FusionCase: unknown key(s) {unknown}; known: {sorted(names)}")
        return cls(**dict(d))


def check_method_params(method: str, params: Mapping, known, *, gps: str | None = None, gps_allowed=(),
                        vo: str | None = None, vo_allowed=()) -> dict:
    """A method's check of its case: ``params`` keys within ``known``, ``gps`` in ``gps_allowed`` and ``vo``
    in ``vo_allowed`` (each checked only when given); returns a copy of ``params``.

    Raises :class:`~bslam.errors.ConfigError` naming the method, the offending value and the allowed ones.
    """
    unknown = sorted(set(params) - set(known))
    if unknown:
        raise ConfigError(f"{method}: unknown parameter(s) {unknown}; known: {sorted(known)}")
    if gps is not None and gps not in gps_allowed:
        raise ConfigError(f"{method}: gps must be one of {tuple(gps_allowed)}, got {gps!r}")
    if vo is not None and vo not in vo_allowed:
        raise ConfigError(f"{method}: vo must be one of {tuple(vo_allowed)}, got {vo!r}")
    return dict(params)


@runtime_checkable
class Fuser(Protocol):
    """What a registered method's factory returns: an object with ``run(inputs) -> FusionResult``."""

    def run(self, inputs: FusionInputs) -> FusionResult: ...


_METHODS: dict[str, Callable[[FusionCase], Fuser]] = {}
#: the modules of bslam's own methods, each registering its methods on import (loaded on the first look-up;
#: named here so that this module imports none of them: they import it)
BUILTIN_METHOD_MODULES = (
    "bslam.fusion.paper_kf",
    "bslam.fusion.batch_kf",
    "bslam.fusion.aware_ekf",
    "bslam.fusion.smoother",
    "bslam.fusion.nonlinear",
    "bslam.fusion.particle",
    "bslam.fusion.posegraph",
)


def register_method(name: str, factory: Callable[[FusionCase], Fuser]) -> None:
    """Register a fusion method: ``factory(case) -> Fuser`` (a class taking the case works)."""
    if not isinstance(name, str) or not name:
        raise InputError("register_method: name must be a non-empty string")
    _METHODS[name] = factory


def _load_builtin_methods() -> None:
    for mod in BUILTIN_METHOD_MODULES:
        importlib.import_module(mod)


def method_names() -> list[str]:
    """Names of all registered methods (importing the built-in fusion modules first)."""
    _load_builtin_methods()
    return sorted(_METHODS)


def get_method(name: str) -> Callable[[FusionCase], Fuser]:
    """The factory registered under ``name``; built-in modules are imported on first miss."""
    if name not in _METHODS:
        _load_builtin_methods()
    try:
        return _METHODS[name]
    except KeyError:
        raise ConfigError(f"unknown fusion method {name!r}; known: {sorted(_METHODS)}") from None


def run_case(case: FusionCase, inputs: FusionInputs) -> FusionResult:
    """Run ``case`` on ``inputs`` with its registered method; the result carries the case name."""
    if not isinstance(case, FusionCase):
        raise InputError(f"run_case: case must be a FusionCase, got {type(case).__name__}")
    if not isinstance(inputs, FusionInputs):
        raise InputError(f"run_case: inputs must be FusionInputs, got {type(inputs).__name__}")
    fuser = get_method(case.method)(case)
    res = fuser.run(inputs)
    if not isinstance(res, FusionResult):
        raise FusionError(f"fusion method {case.method!r} returned {type(res).__name__}, not FusionResult")
    res.method = res.method or case.method
    res.case = case.name
    res.meta.setdefault("case", case.to_dict())
    res.meta["oracle"] = oracle_uses(case, inputs, res, fuser)
    return res


def oracle_uses(case: FusionCase, inputs: FusionInputs, result: FusionResult | None = None,
                fuser: Fuser | None = None) -> list[str]:
    """What ground truth beyond the first pose ``case`` uses on ``inputs`` (empty: none).

    Such a result is labelled ``oracle`` (summary, metrics, plots, recording): it is no achievable
    number. Counted: VO segments after a restart placed at ground truth (``vo_placement="oracle"``), VO frames
the VO result chose with the ground truth (``inputs.vo_oracle``),
    a VO-frame filter (aware EKF, nonlinear, particle, pose graph; ``result.meta["orientation0"]``) whose
    initial VO orientation is the first ground-truth pose (``orientation0="first_pose"``; the default
    ``"gnss"`` uses none), and what the method itself reports through an ``oracle_uses()`` method of its
    :class:`Fuser` (``fuser``; default: one made for ``case``), e.g. the paper KF's all-frames VO alignment
    and ground-truth lever-arm orientation. (The first pose placing the paper KF's VO, as the paper does,
    is not counted.)
    """
    out = []
    o0 = (result.meta.get("orientation0") if result is not None else None) or {}
    if isinstance(o0, dict) and o0.get("orientation0") == "first_pose":
        out.append("initial VO orientation from the first ground-truth pose (orientation0='first_pose')")
    if case.vo != "none" and inputs.has_vo:
        if inputs.vo_placement == "oracle" and inputs.n_vo_restarts:
            out.append("VO segments after a restart placed at ground truth")
        out += list(inputs.vo_oracle)
    fuser = get_method(case.method)(case) if fuser is None else fuser
    own = getattr(fuser, "oracle_uses", None)
    if callable(own):
        out += own()
    return out
