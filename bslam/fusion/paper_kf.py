"""The paper's linear Kalman filter (Kalisz et al. 2019, section 4-5) on filterpy, and its measurement models.

State and model
---------------
State ``x = [x, vx, y, vy, z, vz]`` (the paper's order), world ENU [m, m/s]. Constant velocity,
per axis block, with ``T`` the frame period::

    F_axis = [[1, T], [0, 1]]
    Q_axis = [[d3, d2], [d2, d1]],  d1 = sv T,  d2 = sv T^2 / 2,
             d3 = sv T^3 / 3 + d1   (process_noise="paper": eq. 2-5 exactly as printed)
             d3 = sv T^3 / 3        (process_noise="textbook": continuous white-noise acceleration,
                                     sv = acceleration spectral density [m^2/s^3])

``x0 = 0`` (or the ground-truth position and velocity at frame 0 when the case is ``initialized``),
``P0 = diag(sigma_x0^2, sigma_v0^2, ...)``: the paper's start. ``start="gnss"`` starts as a real system
would: position = the GNSS fix at frame 0 (lever-arm corrected), its position covariance = that fix's
reported covariance (all three axes, whatever ``gps`` selects), velocity 0 with ``sigma_v0``; that fix is
then not used again as an update (it is in the state already).

Per frame ``k``: predict (not at frame 0 unless ``predict_at_first_frame``), then each update whose
measurement exists at that frame, GPS first, then VO. Update (``z`` as a column ``(m,1)``)::

    y = z - H x,  S = H P H^T + R,  K = P H^T S^-1,  x <- x + K y
    update="joseph":   P <- (I - K H) P (I - K H)^T + K R K^T     (default, filterpy's form)
    update="paper":    P <- (I - K H) P (I - K H)^T               (the published code: K R K^T dropped)
    update="standard": P <- (I - K H) P

Measurement models (rows of ``H`` select state entries)
-------------------------------------------------------
* ``gps``: fix position, ``"xy"`` (the paper) or ``"xyz"``; ``R = sigma_gps^2 I`` (``gps_r="sigma"``)
  or the fix's reported covariance (``gps_r="reported"``).
* ``vo_position`` (case ``vo="position"``): raw VO positions placed with the first ground-truth
  pose, not scaled: ``z = R_w0 p_vo + t_w0``; ``R = sigma_vo_position^2 I``.
* ``vo_aligned`` (``vo="aligned"``): VO positions mapped by the Umeyama similarity fitted to
  ground truth on all valid frames or the first ``align_frames`` (the automatic version of the
  paper's manual alignment): ``z = s R p_vo + t``.
* ``vo_velocity`` (``vo="velocity"``): ``z_k = R_w0 (p_vo[k] - p_vo[k-1]) fps`` (finite differences
  rotated into the world by the first camera's orientation, not scaled). At frame 0 the paper uses
  velocity 0 (``vo_velocity_first="zero"``); ``"skip"`` makes no update there. Frames whose VO pose
  or the previous one is missing make no update.

Parameters (``FusionCase.params``; the paper's section 5 defaults in :data:`PAPER_DEFAULTS`)
-------------------------------------------------------------------------------------------
``sigma_gps_m`` 1.0, ``sigma_vo`` 5.0 (VO position [m] and velocity [m/s]; ``sigma_vo_position`` /
``sigma_vo_velocity`` override one), ``sigma_x0_m`` 0.02, ``sigma_v0_mps`` 0.4, ``sv`` 0.2,
``process_noise`` "paper", ``update`` "joseph", ``gps_r`` "sigma", ``vo_axes`` "xyz",
``align_frames`` None, ``align_with_scale`` True, ``vo_velocity_first`` "zero",
``predict_at_first_frame`` False, ``lever_arm_cam`` None (antenna position in the camera frame [m];
GPS fixes are then corrected to the camera, see :func:`lever_arm_offsets`), ``lever_arm_orientation`` "vo"
("oracle": ground truth), ``align_window_s`` 2.0 (``vo="aligned"`` fits the first 2 s of the first VO
segment; "all": every frame, an ``oracle`` fit; ``align_frames`` wins when given).

VO segments (:attr:`FusionInputs.vo_segments`): positions and velocities are placed per segment; a
velocity is never differenced across a restart; with ``vo="position"``/``"aligned"`` a causally placed
segment (``VOSegment.anchored`` False) is re-anchored at the filter's own estimate at its first frame
(no update there). The batch KF (``paper_kf_numpy``, :func:`~bslam.fusion.montecarlo.monte_carlo`)
does the same (:func:`~bslam.fusion.batch_kf.batch_kf_reanchored`: one batch run per re-anchored segment).

Conventions (``conventions`` "bslam" or "paper"; each of the three keys below left at None takes the
value of the chosen convention, an explicit value wins):

* ``update_at_first_frame``: bslam True; paper False (the published loop starts at the second row, so
  the estimate at frame 0 is ``x0``).
* ``vo_frame`` (the VO placement): bslam "first-camera" (VO placed with ``T_world_cam0``, the first
  ground-truth pose); paper "world" (VO positions are already in world axes and scale; ``T_world_cam0``
  is not used for VO).
* ``x0_m``: None = zeros (or ground truth when the case is ``initialized``); three numbers = that start
  position [m] with zero velocity (the paper: x0 y0 z0 of its file names). Both conventions default to zeros.

``start``: ``"x0"`` (default, the paper's: ``x0_m`` or zeros with ``sigma_x0_m``) or ``"gnss"`` (the first
GNSS fix with its reported covariance, see above; excludes ``x0_m`` and ``initialized``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bslam import geometry as geo
from bslam.errors import ConfigError, FusionError
from bslam.fusion.base import (
    FusionCase,
    FusionInputs,
    FusionResult,
    UpdateRecorder,
    check_method_params,
    register_method,
)

__all__ = [
    "PAPER_DEFAULTS",
    "CONVENTIONS",
    "STATE_NAMES",
    "POS_IDX",
    "VEL_IDX",
    "Measurement",
    "resolve_params",
    "transition_matrix",
    "process_noise",
    "selection_matrix",
    "initial_state",
    "gnss_start_fix",
    "placed_inputs",
    "build_measurements",
    "lever_arm_offsets",
    "vo_velocity_world",
    "align_vo",
    "run_paper_kf",
    "PaperKF",
    "result_from_arrays",
]

STATE_NAMES = ("x", "vx", "y", "vy", "z", "vz")
POS_IDX = (0, 2, 4)
VEL_IDX = (1, 3, 5)

PAPER_DEFAULTS = {
    "sigma_gps_m": 1.0,
    "sigma_vo": 5.0,
    "sigma_vo_position": None,
    "sigma_vo_velocity": None,
    "sigma_x0_m": 0.02,
    "sigma_v0_mps": 0.4,
    "sv": 0.2,
    "process_noise": "paper",
    "update": "joseph",
    "gps_r": "sigma",
    "vo_axes": "xyz",
    "align_frames": None,
    "align_with_scale": True,
    "vo_velocity_first": "zero",
    "predict_at_first_frame": False,
    "lever_arm_cam": None,
    "lever_arm_orientation": "vo",
    "align_window_s": 2.0,
    "conventions": "bslam",
    "update_at_first_frame": None,
    "vo_frame": None,
    "x0_m": None,
    "start": "x0",
}
#: What each ``conventions`` value sets for the keys left at None.
CONVENTIONS = {
    "bslam": {"update_at_first_frame": True, "vo_frame": "first-camera"},
    "paper": {"update_at_first_frame": False, "vo_frame": "world"},
}
_CHOICES = {
    "process_noise": ("paper", "textbook"),
    "update": ("joseph", "paper", "standard"),
    "gps_r": ("sigma", "reported"),
    "vo_axes": ("xyz", "xy"),
    "vo_velocity_first": ("zero", "skip"),
    "lever_arm_orientation": ("vo", "oracle", "gt"),
    "conventions": tuple(CONVENTIONS),
    "vo_frame": ("first-camera", "world"),
    "start": ("x0", "gnss"),
}


def resolve_params(params) -> dict:
    """Paper defaults updated with ``params``; unknown keys or bad choices raise ConfigError."""
    check_method_params("paper_kf", params, PAPER_DEFAULTS)
    p = {**PAPER_DEFAULTS, **params}
    if p["conventions"] not in CONVENTIONS:
        raise ConfigError(f"paper_kf: conventions must be one of {tuple(CONVENTIONS)}, got {p['conventions']!r}")
    for k, v in CONVENTIONS[p["conventions"]].items():
        if p[k] is None:
            p[k] = v
    if not isinstance(p["update_at_first_frame"], bool):
        raise ConfigError(f"paper_kf: update_at_first_frame must be true or false, got {p['update_at_first_frame']!r}")
    if p["x0_m"] is not None:
        x0 = np.asarray(p["x0_m"], dtype=np.float64)
        if x0.shape != (3,) or not np.all(np.isfinite(x0)):
            raise ConfigError(f"paper_kf: x0_m must be 3 finite numbers [m], got {p['x0_m']!r}")
        p["x0_m"] = tuple(float(v) for v in x0)
    for k, choices in _CHOICES.items():
        if p[k] not in choices:
            raise ConfigError(f"paper_kf: {k} must be one of {choices}, got {p[k]!r}")
    for k in ("sigma_gps_m", "sigma_vo", "sigma_x0_m", "sigma_v0_mps", "sv"):
        if not (isinstance(p[k], (int, float)) and math.isfinite(p[k]) and p[k] > 0):
            raise ConfigError(f"paper_kf: {k} must be a positive number, got {p[k]!r}")
    if p["sigma_vo_position"] is None:
        p["sigma_vo_position"] = p["sigma_vo"]
    if p["sigma_vo_velocity"] is None:
        p["sigma_vo_velocity"] = p["sigma_vo"]
    if p["lever_arm_cam"] is not None:
        la = np.asarray(p["lever_arm_cam"], dtype=np.float64)
        if la.shape != (3,) or not np.all(np.isfinite(la)):
            raise ConfigError(f"paper_kf: lever_arm_cam must be 3 finite numbers, got {p['lever_arm_cam']!r}")
        p["lever_arm_cam"] = tuple(float(v) for v in la)
    if p["align_frames"] is not None and int(p["align_frames"]) < 3:
        raise ConfigError(f"paper_kf: align_frames must be >= 3 or None, got {p['align_frames']!r}")
    if p["align_window_s"] in ("all", "oracle"):
        p["align_window_s"] = None
    if p["align_window_s"] is not None and not (isinstance(p["align_window_s"], (int, float))
                                                 and p["align_window_s"] > 0):
        raise ConfigError(f"paper_kf: align_window_s must be a positive number [s] or 'all' (oracle), "
                          f"got {p['align_window_s']!r}")
    return p


def transition_matrix(T: float) -> np.ndarray:
    """``F (6,6)``: constant velocity per axis, ``[[1, T], [0, 1]]`` blocks."""
    F = np.eye(6)
    for i in POS_IDX:
        F[i, i + 1] = T
    return F


def process_noise(T: float, sv: float, form: str = "paper") -> np.ndarray:
    """``Q (6,6)`` with per-axis blocks ``[[d3, d2], [d2, d1]]`` (see the module doc for ``form``)."""
    d1 = sv * T  # d1 = sv T
    d2 = sv * T**2 / 2.0  # d2 = sv T^2 / 2
    if form == "paper":
        d3 = sv * T**3 / 3.0 + d1  # d3 = sv T^3 / 3 + sv T   (eq. 2-5 as printed)
    elif form == "textbook":
        d3 = sv * T**3 / 3.0  # d3 = sv T^3 / 3
    else:
        raise ConfigError(f"process_noise form must be 'paper' or 'textbook', got {form!r}")
    Q = np.zeros((6, 6))
    for i in POS_IDX:
        Q[i : i + 2, i : i + 2] = [[d3, d2], [d2, d1]]
    return Q


def selection_matrix(indices) -> np.ndarray:
    """``H (m,6)`` with a 1 at ``(r, indices[r])``."""
    H = np.zeros((len(indices), 6))
    H[np.arange(len(indices)), list(indices)] = 1.0
    return H


@dataclass(eq=False)
class Measurement:
    """One measurement stream: ``z (N,m)`` (or ``(B,N,m)`` for batches), NaN rows where absent.

    ``H (m,6)`` is constant; ``R (N,m,m)`` per frame. ``mask (N,)`` marks frames with an update.
    ``reanchor``: frame lists of VO segments whose placement translation is unknown (causal placement
    after a VO restart); the filter anchors each at its own estimate at the segment's first frame
    (no update there) and offsets the segment's ``z`` by it.
    """

    sensor: str
    H: np.ndarray
    z: np.ndarray
    R: np.ndarray
    reanchor: tuple = ()

    @property
    def mask(self) -> np.ndarray:
        z = self.z if self.z.ndim == 2 else self.z[0]
        return np.all(np.isfinite(z), axis=1)


def vo_velocity_world(inputs: FusionInputs, first: str = "zero") -> np.ndarray:
    """VO velocity ``(N,3)`` [VO units/s] in the world: ``R_j (p_vo[k] - p_vo[k-1]) fps`` within a VO segment.

    NaN where absent or across a segment boundary; 0 at frame 0 (``first="zero"``) only where the VO has a
    pose there (:meth:`FusionInputs.vo_velocity_world`).
    """
    return inputs.vo_velocity_world(first)


def align_vo(inputs: FusionInputs, align_frames: int | None = None, with_scale: bool = True,
             window_s: float | None = None) -> geo.Similarity:
    """Umeyama similarity ``p_world ≈ s R p_vo + t`` fitted on the first VO segment's valid frames.

    Only the first ``align_frames`` frames, or (``window_s``) the frames within ``window_s`` seconds of
    the segment's first pose; neither: all its frames (future ground truth: an ``oracle`` fit).
    """
    if inputs.gt is None:
        raise FusionError("vo-aligned case needs ground truth (gt) to fit the alignment")
    p_vo = inputs.vo_positions()
    p_gt = inputs.gt_positions
    seg0 = inputs.vo_segments[0]
    sel = np.array(seg0.frames)
    if align_frames is not None:
        sel = sel[sel < int(align_frames)]
    elif window_s is not None:
        sel = sel[inputs.t_s[sel] <= inputs.t_s[sel[0]] + float(window_s) + 1e-9]
    if len(sel) < 3:
        raise FusionError(f"vo-aligned: only {len(sel)} valid VO frames to align (need >= 3)")
    return geo.umeyama(p_vo[sel], p_gt[sel], with_scale=with_scale)


def _gps_R(inputs: FusionInputs, idx: np.ndarray, rows: list[int], p: dict) -> np.ndarray:
    n, m = len(idx), len(rows)
    if p["gps_r"] == "sigma":
        return np.broadcast_to(p["sigma_gps_m"] ** 2 * np.eye(m), (n, m, m)).copy()
    R = np.broadcast_to(np.eye(m), (n, m, m)).copy()
    have = idx >= 0
    R[have] = inputs.gnss.cov[idx[have]][:, rows][:, :, rows]
    return R


def lever_arm_offsets(inputs: FusionInputs, params: dict) -> np.ndarray:
    """``(N,3)`` world offsets ``R_world_cam[k] l`` of the antenna from the camera (zeros without a lever arm).

    GPS positions are corrected to the camera as ``z = fix - R_world_cam[k] l``. The orientation comes
    from the VO placed in the world, ``R_j R_vo_cam[k]`` (``lever_arm_orientation="vo"``, the default:
    what a real system has; frames without a VO pose use the last one before them, or ``T_world_cam0``)
    or from the ground truth of every frame (``"oracle"``; ``"gt"`` is the old name).
    """
    n = inputs.n_frames
    if params.get("lever_arm_cam") is None:
        return np.zeros((n, 3))
    lever = np.asarray(params["lever_arm_cam"], dtype=np.float64)
    if params["lever_arm_orientation"] in ("gt", "oracle"):
        R = inputs.gt_poses[:, :3, :3]
    else:
        if not inputs.has_vo or inputs.T_world_cam0 is None:
            raise FusionError("lever_arm_orientation='vo' needs VO poses and T_world_cam0")
        R0 = inputs.T_world_cam0[:3, :3]
        Rv = inputs.vo_rotations_world()
        last = np.nonzero(inputs.vo_valid)[0]
        src = np.searchsorted(last, np.arange(n), side="right") - 1  # last valid VO frame at or before k
        R = np.broadcast_to(R0, (n, 3, 3)).copy()
        ok = src >= 0
        R[ok] = Rv[last[src[ok]]]
    return R @ lever


def oracle_uses(case: FusionCase, params: dict) -> list[str]:
    """What of the ground truth beyond the first pose ``case`` uses (empty: none; see README, ``oracle``)."""
    out = []
    if case.vo == "aligned" and params.get("align_frames") is None and params.get("align_window_s") is None:
        out.append("vo-aligned fitted on all frames")
    if params.get("lever_arm_cam") is not None and params.get("lever_arm_orientation") in ("gt", "oracle"):
        out.append("lever-arm orientation from ground truth")
    return out


def placed_inputs(inputs: FusionInputs, params: dict) -> FusionInputs:
    """``inputs`` as the VO measurements see them: with ``vo_frame="world"`` the VO frame is the world
    (``T_world_cam0`` = identity), otherwise unchanged."""
    if params["vo_frame"] == "world":
        return inputs.replace(T_world_cam0=np.eye(4))
    return inputs


def build_measurements(inputs: FusionInputs, case: FusionCase, params: dict) -> tuple[list[Measurement], dict]:
    """The measurement streams of ``case`` (GPS first, then VO) and an info dict (alignment, ...).

    ``params`` are resolved (:func:`resolve_params`). With ``vo_frame="world"`` the VO is used as
    placed in the world already (identity instead of ``T_world_cam0``); without ``update_at_first_frame``
    no stream has a measurement at frame 0.
    """
    n = inputs.n_frames
    inputs = placed_inputs(inputs, params)
    out: list[Measurement] = []
    info: dict = {}
    if case.gps != "none":
        if inputs.gnss is None:
            raise FusionError(f"case {case.name!r} uses GPS but no GNSS fixes were given")
        rows = [0, 1] if case.gps == "xy" else [0, 1, 2]
        idx = inputs.gps_update_index(case.gps_period_frames, case.gps_phase_frames)
        z = np.full((n, len(rows)), np.nan)
        have = idx >= 0
        z[have] = (inputs.gnss.enu[idx[have]] - lever_arm_offsets(inputs, params)[have])[:, rows]
        if params.get("start") == "gnss":
            z[0] = np.nan  # the start fix is in x0 already
        out.append(Measurement("gps", selection_matrix([POS_IDX[r] for r in rows]), z, _gps_R(inputs, idx, rows, params)))
        info["gps_updates"] = int(np.sum(np.all(np.isfinite(z), axis=1)))
    if case.vo != "none":
        if not inputs.has_vo:
            raise FusionError(f"case {case.name!r} uses VO ({case.vo}) but no VO poses were given")
        axes = [0, 1, 2] if params["vo_axes"] == "xyz" else [0, 1]
        if case.vo == "position":
            zz = inputs.vo_positions_world(1.0)
            sensor, sig, idx = "vo_position", params["sigma_vo_position"], POS_IDX
        elif case.vo == "aligned":
            sim = align_vo(inputs, params["align_frames"], params["align_with_scale"], params["align_window_s"])
            zz = inputs.vo_positions_world(sim.scale)  # later segments: placed, at the alignment's scale
            f0 = inputs.vo_segments[0].frames
            zz[f0] = sim.apply_points(inputs.vo_positions()[f0])
            info["alignment"] = {"scale": sim.scale, "R": sim.R.tolist(), "t": sim.t.tolist(),
                                 "frames": params["align_frames"] or (
                                     f"first {params['align_window_s']} s" if params["align_window_s"] else "all")}
            sensor, sig, idx = "vo_aligned", params["sigma_vo_position"], POS_IDX
        elif case.vo == "velocity":
            zz = vo_velocity_world(inputs, params["vo_velocity_first"])
            sensor, sig, idx = "vo_velocity", params["sigma_vo_velocity"], VEL_IDX
        else:
            raise ConfigError(f"paper_kf: vo must be one of none/position/aligned/velocity, got {case.vo!r}")
        zz = zz[:, axes]
        R = np.broadcast_to(sig**2 * np.eye(len(axes)), (n, len(axes), len(axes))).copy()
        re = tuple(np.array(sg.frames) for sg in inputs.vo_segments[1:] if not sg.anchored) \
            if case.vo in ("position", "aligned") else ()
        out.append(Measurement(sensor, selection_matrix([idx[a] for a in axes]), zz, R, re))
        if re:
            info["vo_reanchored_segments"] = len(re)
    if not params["update_at_first_frame"]:
        for m in out:
            m.z[..., 0, :] = np.nan
        if case.gps != "none":
            info["gps_updates"] = int(np.sum(out[0].mask))
    return out, info


def gnss_start_fix(inputs: FusionInputs, case: FusionCase) -> int:
    """Index into ``inputs.gnss`` of the fix a ``start="gnss"`` case starts from: the fix at frame 0."""
    if inputs.gnss is None or len(inputs.gnss) == 0:
        raise FusionError(f"case {case.name!r}: start='gnss' needs GNSS fixes")
    i = int(inputs.gnss_frame_index()[0])
    if i < 0:
        raise FusionError(f"case {case.name!r}: start='gnss' needs a GNSS fix at the first frame "
                          f"(t = {inputs.t_s[0]:.3f} s); the first fix is at t = {inputs.gnss.t_s[0]:.3f} s")
    return i


def initial_state(inputs: FusionInputs, case: FusionCase, params: dict) -> tuple[np.ndarray, np.ndarray]:
    """``x0 (6,)`` (zeros, ``params["x0_m"]`` with zero velocity, ground truth when ``case.initialized``, or
    the first GNSS fix with ``start="gnss"``) and ``P0 (6,6)``."""
    x0 = np.zeros(6)
    if params.get("start") == "gnss":
        if case.initialized or params.get("x0_m") is not None:
            raise ConfigError(f"case {case.name!r}: start='gnss' excludes x0_m and initialized")
        i = gnss_start_fix(inputs, case)
        off = lever_arm_offsets(placed_inputs(inputs, params), params)[0]
        x0[list(POS_IDX)] = inputs.gnss.enu[i] - off
        P0 = np.diag([0.0, params["sigma_v0_mps"] ** 2] * 3)
        pi = list(POS_IDX)
        P0[np.ix_(pi, pi)] = inputs.gnss.cov[i]
        return x0, P0
    if params.get("x0_m") is not None:
        if case.initialized:
            raise ConfigError(f"case {case.name!r}: x0_m and initialized exclude each other")
        x0[list(POS_IDX)] = params["x0_m"]
    if case.initialized:
        if inputs.gt is None:
            raise FusionError(f"case {case.name!r} is 'initialized' but no ground truth was given")
        x0[list(POS_IDX)] = inputs.gt_positions[0]
        x0[list(VEL_IDX)] = inputs.gt_velocities[0]
    P0 = np.diag([params["sigma_x0_m"] ** 2, params["sigma_v0_mps"] ** 2] * 3)
    return x0, P0


def result_from_arrays(inputs: FusionInputs, case: FusionCase, method: str, xs, Ps, updates, info, params,
                       ) -> FusionResult:
    """Wrap ``xs (N,6)``, ``Ps (N,6,6)`` as a :class:`FusionResult`."""
    pi, vi = list(POS_IDX), list(VEL_IDX)
    return FusionResult(
        t_s=np.array(inputs.t_s), state=xs, covariance=Ps, state_names=STATE_NAMES,
        positions_world=xs[:, pi], position_covariance=Ps[:, pi][:, :, pi],
        velocities_world=xs[:, vi], velocity_covariance=Ps[:, vi][:, :, vi],
        updates=updates, method=method, case=case.name, extras=dict(info),
        meta={"params": {k: v for k, v in params.items()}, "fps": inputs.fps},
    )


def run_paper_kf(inputs: FusionInputs, case: FusionCase) -> FusionResult:
    """Run the paper's KF with filterpy's ``KalmanFilter`` on ``inputs`` (see the module doc)."""
    from filterpy.kalman import KalmanFilter

    p = resolve_params(case.params)
    meas, info = build_measurements(inputs, case, p)
    x0, P0 = initial_state(inputs, case, p)
    n = inputs.n_frames
    T = 1.0 / inputs.fps if n > 1 else 0.0
    kf = KalmanFilter(dim_x=6, dim_z=2)
    kf.F = transition_matrix(T)
    kf.Q = process_noise(T, p["sv"], p["process_noise"])
    kf.x = x0.reshape(6, 1).copy()
    kf.P = P0.copy()
    I6 = np.eye(6)
    masks = [m.mask for m in meas]
    anchors = [{int(f[0]): f for f in m.reanchor} for m in meas]
    meas = [Measurement(m.sensor, m.H, m.z.copy(), m.R) if a else m for m, a in zip(meas, anchors)]
    xs = np.zeros((n, 6))
    Ps = np.zeros((n, 6, 6))
    rec = UpdateRecorder()
    for k in range(n):
        if k > 0 or p["predict_at_first_frame"]:
            kf.predict()
        for m, mask, anc in zip(meas, masks, anchors):
            if k in anc:  # re-anchor a causally placed VO segment at the current estimate; no update here
                f = anc[k]
                m.z[f] += (m.H @ kf.x[:, 0]) - m.z[k]
                continue
            if not mask[k]:
                continue
            P_prior = kf.P.copy()
            z = m.z[k].reshape(-1, 1)  # filterpy needs a column (m,1): a 1-D z broadcasts x to (n,n)
            kf.update(z, R=m.R[k], H=m.H)
            if p["update"] != "joseph":
                I_KH = I6 - kf.K @ m.H
                kf.P = I_KH @ P_prior @ I_KH.T if p["update"] == "paper" else I_KH @ P_prior
            rec.add(m.sensor, k, inputs.t_s[k], kf.y[:, 0], kf.S)
        xs[k] = kf.x[:, 0]
        Ps[k] = kf.P
    return result_from_arrays(inputs, case, "paper_kf", xs, Ps, rec.finish(), info, p)


class PaperKF:
    """Registered method ``"paper_kf"``: ``PaperKF(case).run(inputs)`` runs :func:`run_paper_kf`."""

    def __init__(self, case: FusionCase):
        resolve_params(case.params)  # fail early on bad settings
        self.case = case

    def run(self, inputs: FusionInputs) -> FusionResult:
        return run_paper_kf(inputs, self.case)

    def oracle_uses(self) -> list[str]:
        """What of the ground truth beyond the first pose this case uses (:func:`oracle_uses`)."""
        return oracle_uses(self.case, resolve_params(self.case.params))


register_method("paper_kf", PaperKF)
