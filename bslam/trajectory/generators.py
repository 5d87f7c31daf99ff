"""Ground-truth camera path generators for the paper's scenario shapes.

All generators sample a planar path (in the world XY plane, Z up) at constant speed and a given
frame rate (25 fps by default) and place a CV camera on it at a given height. Orientation either
follows the path heading (smooth through turns, since the rounded corners have a continuous
tangent) or stays locked to one heading (the paper's "no rotating camera" case).

Camera orientation from heading ``psi`` (angle of the view direction from +X, about +Z) and
pitch ``theta`` (positive looks up), in CV axes:
``z = (cos psi cos theta, sin psi cos theta, sin theta)``, ``x = (sin psi, -cos psi, 0)``,
``y = z x x``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bslam import geometry as geo
from bslam.errors import InputError
from bslam.limits import check_limit
from bslam.trajectory.core import Trajectory

__all__ = [
    "DEFAULT_FPS",
    "camera_rotation",
    "RoundedPath",
    "straight",
    "loop",
    "path",
    "path_motion",
    "vibration_motion",
]

DEFAULT_FPS = 25.0


def camera_rotation(heading_rad, pitch_rad=0.0, roll_rad=0.0) -> np.ndarray:
    """``R_world_cam (…,3,3)`` of a CV camera with the given heading, pitch and roll (broadcast)."""
    psi = np.asarray(heading_rad, dtype=np.float64)
    th = np.broadcast_to(np.asarray(pitch_rad, dtype=np.float64), psi.shape)
    cp, sp = np.cos(psi), np.sin(psi)
    ct, st = np.cos(th), np.sin(th)
    z = np.stack([cp * ct, sp * ct, st], axis=-1)
    x = np.stack([sp, -cp, np.zeros_like(psi)], axis=-1)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-1)
    if np.any(np.asarray(roll_rad) != 0):
        R = R @ geo.rotation_about_axis([0.0, 0.0, 1.0], np.broadcast_to(roll_rad, psi.shape))
    return R


@dataclass(frozen=True)
class _Seg:
    kind: str  # "line" or "arc"
    length: float
    p0: np.ndarray  # line start / arc centre
    d: np.ndarray  # line direction (unit) / unused for arcs
    r: float = 0.0
    a0: float = 0.0  # arc start angle (of the radius vector)
    sign: float = 1.0  # +1 counter-clockwise


class RoundedPath:
    """A planar polyline whose corners are replaced by circular arcs of radius ``corner_radius_m``.

    ``sample(s)`` gives positions ``(M,2)`` and tangent headings ``(M,)`` at arc lengths ``s``.
    """

    def __init__(self, waypoints_xy, corner_radius_m: float = 0.0, closed: bool = False):
        wp = np.asarray(waypoints_xy, dtype=np.float64)
        if wp.ndim != 2 or wp.shape[1] != 2 or len(wp) < 2:
            raise InputError(f"waypoints_xy: expected (K,2) with K >= 2, got {wp.shape}")
        if not np.all(np.isfinite(wp)):
            raise InputError("waypoints_xy: must be finite")
        if closed and np.allclose(wp[0], wp[-1]):
            wp = wp[:-1]
        if closed and len(wp) < 3:
            raise InputError("waypoints_xy: a closed loop needs at least 3 distinct waypoints")
        if corner_radius_m < 0:
            raise InputError(f"corner_radius_m must be >= 0, got {corner_radius_m}")
        self.closed = closed
        self.corner_radius_m = float(corner_radius_m)
        k = len(wp)
        nxt = np.roll(wp, -1, axis=0) if closed else wp[1:]
        cur = wp if closed else wp[:-1]
        seg_vec = nxt - cur
        seg_len = np.linalg.norm(seg_vec, axis=1)
        if np.any(seg_len < 1e-9):
            raise InputError("waypoints_xy: consecutive waypoints coincide")
        dirs = seg_vec / seg_len[:, None]
        nseg = len(dirs)
        # corners: at waypoint j between segment j-1 and j
        corner_ids = range(k) if closed else range(1, k - 1)
        trims = np.zeros((nseg, 2))  # amount cut from start/end of each straight segment
        arcs = {}
        for j in corner_ids:
            din = dirs[(j - 1) % nseg]
            dout = dirs[j % nseg]
            cross = din[0] * dout[1] - din[1] * dout[0]
            phi = math.atan2(cross, float(np.dot(din, dout)))  # signed turn angle
            if abs(phi) < 1e-9 or self.corner_radius_m == 0.0:
                continue
            if abs(abs(phi) - math.pi) < 1e-6:
                raise InputError(f"waypoints_xy: path reverses at waypoint {j}")
            d = self.corner_radius_m * math.tan(abs(phi) / 2.0)
            trims[(j - 1) % nseg, 1] += d
            trims[j % nseg, 0] += d
            sign = 1.0 if phi > 0 else -1.0
            normal_in = np.array([-din[1], din[0]]) * sign  # towards the centre
            t_in = wp[j] - din * d
            centre = t_in + normal_in * self.corner_radius_m
            a0 = math.atan2(t_in[1] - centre[1], t_in[0] - centre[0])
            arcs[j] = _Seg("arc", self.corner_radius_m * abs(phi), centre, np.zeros(2), self.corner_radius_m, a0, sign)
        for i in range(nseg):
            if trims[i].sum() > seg_len[i] + 1e-9:
                raise InputError(
                    f"corner_radius_m={self.corner_radius_m} too large: the arcs at both ends of "
                    f"segment {i} ({seg_len[i]:.3f} m) overlap"
                )
        segs: list[_Seg] = []
        for i in range(nseg):
            start = cur[i] + dirs[i] * trims[i, 0]
            length = seg_len[i] - trims[i].sum()
            if length > 1e-12:
                segs.append(_Seg("line", float(length), start, dirs[i]))
            j_end = (i + 1) % k if closed else i + 1
            if j_end in arcs:
                segs.append(arcs[j_end])
        self._segs = segs
        self._cum = np.concatenate([[0.0], np.cumsum([s.length for s in segs])])

    @property
    def length_m(self) -> float:
        return float(self._cum[-1])

    @property
    def n_arcs(self) -> int:
        """Number of corner arcs (each begins and ends with a curvature jump)."""
        return sum(seg.kind == "arc" for seg in self._segs)

    def sample(self, s_m) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(M,2)`` and headings ``(M,)`` [rad] at arc lengths ``s_m`` (wrapped if closed)."""
        s = np.atleast_1d(np.asarray(s_m, dtype=np.float64))
        L = self.length_m
        if self.closed:
            s = np.mod(s, L)
        else:
            s = np.clip(s, 0.0, L)
        idx = np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, len(self._segs) - 1)
        pos = np.empty((len(s), 2))
        head = np.empty(len(s))
        for k, seg in enumerate(self._segs):
            m = idx == k
            if not m.any():
                continue
            u = s[m] - self._cum[k]
            if seg.kind == "line":
                pos[m] = seg.p0 + u[:, None] * seg.d
                head[m] = math.atan2(seg.d[1], seg.d[0])
            else:
                a = seg.a0 + seg.sign * u / seg.r
                pos[m] = seg.p0 + seg.r * np.stack([np.cos(a), np.sin(a)], axis=1)
                head[m] = a + seg.sign * math.pi / 2.0
        return pos, np.arctan2(np.sin(head), np.cos(head))

    def curvature(self, s_m) -> np.ndarray:
        """Signed curvature ``(M,)`` [1/m] at arc lengths ``s_m``: 0 on lines, ``±1/r`` on arcs (+ turns left).

        The rounded path is C1: the curvature jumps where a line meets an arc; at a junction the
        value of the segment that starts there is returned.
        """
        s = np.atleast_1d(np.asarray(s_m, dtype=np.float64))
        s = np.mod(s, self.length_m) if self.closed else np.clip(s, 0.0, self.length_m)
        idx = np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, len(self._segs) - 1)
        kappa = np.array([seg.sign / seg.r if seg.kind == "arc" else 0.0 for seg in self._segs])
        return kappa[idx]


_EXC_AMPLITUDES = ("speed_variation", "pitch_amplitude_rad", "roll_amplitude_rad", "heave_amplitude_m",
                   "vibration_amplitude_m")
_EXC_WAVES = {"pitch": ("pitch_amplitude_rad", "pitch_period_s"), "roll": ("roll_amplitude_rad", "roll_period_s"),
              "heave": ("heave_amplitude_m", "heave_period_s"),
              "vibration": ("vibration_amplitude_m", "vibration_period_s")}


def _excitation(speed_variation, speed_period_s, pitch_amplitude_deg, pitch_period_s, roll_amplitude_deg,
                roll_period_s, heave_amplitude_m, heave_period_s, vibration_mps2=0.0, vibration_hz=9.0) -> dict:
    vals = {"speed_variation": speed_variation, "speed_period_s": speed_period_s,
            "pitch_amplitude_deg": pitch_amplitude_deg, "pitch_period_s": pitch_period_s,
            "roll_amplitude_deg": roll_amplitude_deg, "roll_period_s": roll_period_s,
            "heave_amplitude_m": heave_amplitude_m, "heave_period_s": heave_period_s,
            "vibration_mps2": vibration_mps2, "vibration_hz": vibration_hz}
    for k, v in vals.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(f"path: {k} must be a finite number, got {v!r}")
        if (k.endswith("_period_s") or k == "vibration_hz") and v <= 0:
            raise InputError(f"path: {k} must be > 0, got {v!r}")
    if not 0.0 <= speed_variation < 1.0:
        raise InputError(f"path: speed_variation must be in [0, 1) (the speed never reaches 0), got {speed_variation!r}")
    return {"speed_variation": float(speed_variation), "speed_period_s": float(speed_period_s),
            "pitch_amplitude_rad": math.radians(pitch_amplitude_deg), "pitch_period_s": float(pitch_period_s),
            "roll_amplitude_rad": math.radians(roll_amplitude_deg), "roll_period_s": float(roll_period_s),
            "heave_amplitude_m": float(heave_amplitude_m), "heave_period_s": float(heave_period_s),
            # a vertical sine of acceleration amplitude A at f: displacement -A / (2 pi f)^2 sin(2 pi f tau)
            "vibration_amplitude_m": -float(vibration_mps2) / (2.0 * math.pi * float(vibration_hz)) ** 2,
            "vibration_period_s": 1.0 / float(vibration_hz)}


def _arc(v0: float, exc: dict | None, tau):
    """Arc length travelled, speed and its rate at ``tau`` [s]: ``(s, v, dv)`` of ``v0 (1 - a cos(w tau))``."""
    tau = np.asarray(tau, dtype=np.float64)
    a = 0.0 if exc is None else exc["speed_variation"]
    if a == 0.0:
        return v0 * tau, np.full_like(tau, v0), np.zeros_like(tau)
    w = 2.0 * math.pi / exc["speed_period_s"]
    return v0 * (tau - a / w * np.sin(w * tau)), v0 * (1.0 - a * np.cos(w * tau)), v0 * a * w * np.sin(w * tau)


def _wave(exc: dict | None, kind: str, tau):
    """``(x, dx, ddx)`` of the ``A sin(2 pi tau / T)`` excitation ``kind`` (pitch / roll [rad], heave [m])."""
    tau = np.asarray(tau, dtype=np.float64)
    if exc is None or not exc.get(_EXC_WAVES[kind][0]):
        z = np.zeros_like(tau)
        return z, z, z
    A, T = exc[_EXC_WAVES[kind][0]], exc[_EXC_WAVES[kind][1]]
    w = 2.0 * math.pi / T
    return A * np.sin(w * tau), A * w * np.cos(w * tau), -A * w * w * np.sin(w * tau)


def path(
    waypoints_xy,
    *,
    speed_mps: float,
    corner_radius_m: float = 0.0,
    closed: bool = False,
    fps: float = DEFAULT_FPS,
    n_frames: int | None = None,
    laps: float = 1.0,
    height_m: float = 1.5,
    pitch_deg: float = 0.0,
    orientation: str = "follow",
    locked_heading_deg: float | None = None,
    heading_offset_deg: float = 0.0,
    start_offset_m: float = 0.0,
    t0_s: float = 0.0,
    name: str = "path",
    speed_variation: float = 0.0,
    speed_period_s: float = 10.0,
    pitch_amplitude_deg: float = 0.0,
    pitch_period_s: float = 3.0,
    roll_amplitude_deg: float = 0.0,
    roll_period_s: float = 4.0,
    heave_amplitude_m: float = 0.0,
    heave_period_s: float = 2.0,
    vibration_mps2: float = 0.0,
    vibration_hz: float = 9.0,
) -> Trajectory:
    """Camera trajectory along a rounded polyline: constant speed, or with the excitation a VIO needs.

    Parameters
    ----------
    waypoints_xy : (K,2) corner points [m] in the world XY plane
    speed_mps : constant speed along the path [m/s]
    corner_radius_m : radius of the arcs replacing corners [m]
    closed : whether the last waypoint connects back to the first
    fps : frame rate [1/s]; frame ``k`` is at ``t0_s + k / fps``
    n_frames : number of frames; default covers ``laps`` laps (closed) or the whole path (open),
        the last frame at or before the end
    height_m : camera height above Z = 0 [m]
    pitch_deg : camera pitch, positive looks up [deg]
    orientation : ``"follow"`` (heading = path tangent + ``heading_offset_deg``) or ``"locked"``
        (constant heading ``locked_heading_deg``, default the initial path heading)
    start_offset_m : arc length where the camera starts [m]
    speed_variation, speed_period_s : speed ``v(tau) = speed_mps (1 - speed_variation cos(2 pi tau / T))``
        (``tau = t - t0_s``; ``0 <= speed_variation < 1``: starts at the slowest, never stops); with a
        variation give ``n_frames``
    pitch_amplitude_deg, pitch_period_s : pitch ``pitch_deg + A sin(2 pi tau / T)`` (a vehicle's pitching)
    roll_amplitude_deg, roll_period_s : roll about the optical axis ``A sin(2 pi tau / T)``
    heave_amplitude_m, heave_period_s : height ``height_m + A sin(2 pi tau / T)``
    vibration_mps2, vibration_hz : the body's vertical vibration (a road's): acceleration ``A sin(2 pi f tau)``
        [m/s^2], a displacement of ``A / (2 pi f)^2`` (0.19 mm for 0.6 m/s^2 at 9 Hz)

    All excitation terms are analytic (:func:`path_motion`): the IMU sees exactly the motion rendered.
    """
    if not (speed_mps > 0 and math.isfinite(speed_mps)):
        raise InputError(f"speed_mps must be positive and finite, got {speed_mps}")
    if not (fps > 0 and math.isfinite(fps)):
        raise InputError(f"fps must be positive and finite, got {fps}")
    if orientation not in ("follow", "locked"):
        raise InputError(f"orientation must be 'follow' or 'locked', got {orientation!r}")
    exc = _excitation(speed_variation, speed_period_s, pitch_amplitude_deg, pitch_period_s, roll_amplitude_deg,
                      roll_period_s, heave_amplitude_m, heave_period_s, vibration_mps2, vibration_hz)
    rp = RoundedPath(waypoints_xy, corner_radius_m, closed)
    total = rp.length_m * (laps if closed else 1.0) - (0.0 if closed else start_offset_m)
    if n_frames is None and exc["speed_variation"] > 0:
        raise InputError("path: with a speed variation give n_frames (the duration is not a whole number of laps)")
    if n_frames is None:
        if closed:  # frames cover [0, laps * L): the step after the last frame returns to the start
            n_frames = int(math.ceil(total / speed_mps * fps - 1e-9))
        else:  # the last frame at or before the end
            n_frames = int(math.floor(total / speed_mps * fps + 1e-9)) + 1
    if n_frames < 1:
        raise InputError(f"n_frames must be >= 1, got {n_frames}")
    check_limit("frames", n_frames, "trajectory: would have")
    t = t0_s + np.arange(n_frames) / fps
    s = start_offset_m + _arc(speed_mps, exc, t - t0_s)[0]
    if not closed and s[-1] > rp.length_m + 1e-6:
        raise InputError(
            f"n_frames={n_frames} at {speed_mps} m/s runs past the end of the {rp.length_m:.3f} m path"
        )
    xy, head = rp.sample(s)
    if orientation == "follow":
        psi = head + math.radians(heading_offset_deg)
    else:
        psi0 = head[0] if locked_heading_deg is None else math.radians(locked_heading_deg)
        psi = np.full_like(head, psi0)
    th, ph, hz, vz = (_wave(exc, k, t - t0_s)[0] for k in ("pitch", "roll", "heave", "vibration"))
    R = camera_rotation(psi, math.radians(pitch_deg) + th, ph)
    p = np.column_stack([xy, float(height_m) + hz + vz])
    meta = {
        "generator": "loop" if closed else "path",
        "speed_mps": float(speed_mps),
        "corner_radius_m": float(corner_radius_m),
        "orientation": orientation,
        "path_length_m": rp.length_m,
        "fps": float(fps),
        # everything path_motion needs to evaluate the motion analytically at any time (JSON-able)
        "motion": {
            "generator": "path",
            "waypoints_xy": np.asarray(waypoints_xy, dtype=np.float64).tolist(),
            "speed_mps": float(speed_mps),
            "corner_radius_m": float(corner_radius_m),
            "closed": bool(closed),
            "height_m": float(height_m),
            "pitch_deg": float(pitch_deg),
            "orientation": orientation,
            "heading_rad": float(psi[0]) if orientation == "locked" else None,
            "heading_offset_deg": float(heading_offset_deg),
            "start_offset_m": float(start_offset_m),
            "t0_s": float(t0_s),
            **({"excitation": exc} if any(exc[k] for k in _EXC_AMPLITUDES) else {}),
        },
    }
    return Trajectory(t, geo.make_pose(R, p), name=name, meta=meta)


def vibration_motion(spec: dict, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vertical vibration of a :func:`path` motion spec at ``t_s (M,)``: ``(z [m], dz/dt [m/s], d2z/dt2
    [m/s^2])`` (zeros without one). It is a pure translation along world Z, part of :func:`path_motion`'s."""
    t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    return _wave(spec.get("excitation"), "vibration", t - spec["t0_s"])


def path_motion(spec: dict, t_s) -> dict[str, np.ndarray]:
    """Analytic motion of a :func:`path` trajectory at any times (its ``meta['motion']``).

    Parameters
    ----------
    spec : ``Trajectory.meta['motion']`` of a trajectory made by :func:`path` (or :func:`loop`,
        :func:`straight`)
    t_s : (M,) query times [s]

    Returns
    -------
    dict with ``p_world (M,3)`` [m], ``v_world (M,3)`` [m/s], ``a_world (M,3)`` [m/s^2],
    ``R_world_cam (M,3,3)``, ``omega_world (M,3)`` [rad/s] (camera angular velocity in the world) and
    ``alpha_world (M,3)`` [rad/s^2] (angular acceleration; between the curvature jumps).
    The acceleration is the tangential ``dv/dt`` plus the centripetal ``v^2 kappa`` towards the arc centre
    (plus the heave's); a camera that follows the path turns at ``v kappa`` about world +Z, and pitches and
    rolls with the excitation terms (:func:`path`).
    """
    if spec.get("generator") != "path":
        raise InputError(f"path_motion: not a path() motion spec: {spec!r}")
    t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    rp = RoundedPath(spec["waypoints_xy"], spec["corner_radius_m"], spec["closed"])
    v0 = float(spec["speed_mps"])
    exc = spec.get("excitation")
    tau = t - spec["t0_s"]
    ds, v, dv = _arc(v0, exc, tau)
    s = spec["start_offset_m"] + ds
    xy, head = rp.sample(s)
    kappa = rp.curvature(s)
    if not spec["closed"]:
        outside = (s < 0.0) | (s > rp.length_m + 1e-9)
        if np.any(outside):
            raise InputError(f"path_motion: times outside the path ({rp.length_m:.3f} m at {v0} m/s)")
    zeros = np.zeros_like(t)
    tangent = np.column_stack([np.cos(head), np.sin(head), zeros])
    normal = np.column_stack([-np.sin(head), np.cos(head), zeros])  # left of the tangent
    if spec["orientation"] == "follow":
        psi = head + math.radians(spec["heading_offset_deg"])
        psi_rate, psi_acc = v * kappa, dv * kappa
    else:
        psi = np.full_like(head, spec["heading_rad"])
        psi_rate, psi_acc = zeros, zeros
    th, dth, ddth = _wave(exc, "pitch", tau)
    ph, dph, ddph = _wave(exc, "roll", tau)
    hz, dhz, ddhz = (a + b for a, b in zip(_wave(exc, "heave", tau), _wave(exc, "vibration", tau)))
    R0 = camera_rotation(psi, math.radians(spec["pitch_deg"]) + th)  # before the roll about the optical axis
    x0, z0 = R0[..., 0], R0[..., 2]
    up = np.array([0.0, 0.0, 1.0])
    # R = R0(psi, theta) Rz(phi): heading turns about world up, pitch about the unrolled x axis (d z / d theta =
    # x0 x z0), roll about the optical axis z0
    w_head = psi_rate[:, None] * up
    omega = w_head + dth[:, None] * x0 + dph[:, None] * z0
    dx0 = np.cross(w_head, x0)  # x0 depends on the heading only
    dz0 = np.cross(w_head + dth[:, None] * x0, z0)
    alpha = psi_acc[:, None] * up + ddth[:, None] * x0 + dth[:, None] * dx0 + ddph[:, None] * z0 + dph[:, None] * dz0
    return {
        "p_world": np.column_stack([xy, spec["height_m"] + hz]),
        "v_world": v[:, None] * tangent + dhz[:, None] * up,
        "a_world": dv[:, None] * tangent + (v * v * kappa)[:, None] * normal + ddhz[:, None] * up,
        "R_world_cam": camera_rotation(psi, math.radians(spec["pitch_deg"]) + th, ph),
        "omega_world": omega,
        "alpha_world": alpha,
    }


def straight(
    *,
    length_m: float | None = None,
    n_frames: int | None = None,
    speed_mps: float = 1.6667,
    fps: float = DEFAULT_FPS,
    start_xy=(0.0, 0.0),
    heading_deg: float = 0.0,
    height_m: float = 1.5,
    pitch_deg: float = 0.0,
    camera_yaw_deg: float = 0.0,
    t0_s: float = 0.0,
    name: str = "straight",
) -> Trajectory:
    """Straight line at constant velocity (the paper's first scenario).

    Give ``length_m`` or ``n_frames``. ``camera_yaw_deg`` turns the camera relative to the
    direction of travel (0 looks forward).
    """
    if (length_m is None) == (n_frames is None):
        raise InputError("straight: give exactly one of length_m and n_frames")
    if n_frames is None:
        if not (isinstance(length_m, (int, float)) and math.isfinite(length_m) and length_m >= 0):
            raise InputError(f"straight: length_m must be a finite length >= 0 [m], got {length_m!r}")
        if not (speed_mps > 0 and math.isfinite(speed_mps) and fps > 0 and math.isfinite(fps)):
            raise InputError(f"straight: speed_mps and fps must be positive and finite, got {speed_mps!r}, {fps!r}")
        n_frames = int(math.floor(length_m / speed_mps * fps + 1e-9)) + 1
    h = math.radians(heading_deg)
    start = np.asarray(start_xy, dtype=np.float64)
    end_len = max((n_frames - 1) * speed_mps / fps, 1e-6)
    wp = np.array([start, start + end_len * np.array([math.cos(h), math.sin(h)])])
    tr = path(
        wp,
        speed_mps=speed_mps,
        fps=fps,
        n_frames=n_frames,
        height_m=height_m,
        pitch_deg=pitch_deg,
        orientation="follow",
        heading_offset_deg=camera_yaw_deg,
        t0_s=t0_s,
        name=name,
    )
    meta = dict(tr.meta, generator="straight", heading_deg=float(heading_deg))
    return Trajectory(tr.t_s, tr.T_world_cam, name=name, meta=meta)


def loop(
    waypoints_xy,
    *,
    speed_mps: float = 1.6667,
    corner_radius_m: float = 3.0,
    fps: float = DEFAULT_FPS,
    laps: float = 1.0,
    n_frames: int | None = None,
    height_m: float = 1.5,
    pitch_deg: float = 0.0,
    orientation: str = "follow",
    locked_heading_deg: float | None = None,
    t0_s: float = 0.0,
    name: str = "loop",
    start_offset_m: float = 0.0,
    **excitation,
) -> Trajectory:
    """Closed loop through ``waypoints_xy`` with rounded corners, at constant speed or with :func:`path`'s
    excitation keywords (``speed_variation``, ``pitch_amplitude_deg``, ...)."""
    return path(
        waypoints_xy,
        speed_mps=speed_mps,
        corner_radius_m=corner_radius_m,
        closed=True,
        fps=fps,
        laps=laps,
        n_frames=n_frames,
        height_m=height_m,
        pitch_deg=pitch_deg,
        orientation=orientation,
        locked_heading_deg=locked_heading_deg,
        t0_s=t0_s,
        name=name,
        start_offset_m=start_offset_m,
        **excitation,
    )
