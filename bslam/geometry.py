"""Rigid transforms, camera conventions and pose interpolation (the one module for frames).

Conventions
-----------
* World frame: Blender's, right-handed, Z up, metres; times in seconds, float64.
* A pose ``T_a_b`` maps points from frame ``b`` into frame ``a``: ``p_a = T_a_b @ p_b``.
  Camera poses are ``T_world_cam`` (camera-to-world), float64 arrays of shape ``(N, 4, 4)``
  (a single pose ``(4, 4)`` is accepted wherever noted).
* Internal camera frame: computer vision ("CV"), x right, y down, z forward.
* Mitsuba sensor frame: x left, y up, z forward: ``T_world_mitsuba = T_world_cam_cv @ diag(-1,-1,1,1)``.
* Blender camera frame: looks down -Z, +Y up, +X right: ``T_world_blender = T_world_cam_cv @ diag(1,-1,-1,1)``.
* DSO / TUM trajectories: camera-to-world in CV axes (the same as ours).
* Quaternions are always ``quat_xyzw`` (scalar last), unit norm, and we pick ``qw >= 0``.
* The mitsuba-blender add-on writes a Y-up scene: Blender/our world (x, y, z) becomes (x, z, -y).
"""

from __future__ import annotations

import numpy as np

from bslam.errors import InputError, PoseError

__all__ = [
    "CV_FROM_MITSUBA",
    "CV_FROM_BLENDER",
    "T_YUP_FROM_ZUP",
    "as_poses",
    "validate_poses",
    "is_rotation",
    "make_pose",
    "compose",
    "invert",
    "transform_points",
    "quat_xyzw_from_rotation",
    "rotation_from_quat_xyzw",
    "poses_from_translation_quat_xyzw",
    "translation_quat_xyzw_from_poses",
    "mitsuba_from_cv",
    "cv_from_mitsuba",
    "blender_from_cv",
    "cv_from_blender",
    "look_at_cv",
    "rotation_about_axis",
    "rotvec_from_rotation",
    "rotation_from_rotvec",
    "slerp",
    "interpolate_poses",
    "rotation_angle_deg",
    "umeyama",
    "Similarity",
]

#: Right-multiplying a CV camera pose by this gives the Mitsuba sensor pose (and back: it is its own inverse).
CV_FROM_MITSUBA = np.diag([-1.0, -1.0, 1.0, 1.0])
#: Right-multiplying a CV camera pose by this gives the Blender camera pose (its own inverse).
CV_FROM_BLENDER = np.diag([1.0, -1.0, -1.0, 1.0])
#: Maps points of our Z-up world into the Y-up frame the mitsuba-blender add-on writes: (x, y, z) -> (x, z, -y).
T_YUP_FROM_ZUP = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)

_ORTHO_TOL = 1e-6


def _name(name: str | None) -> str:
    return f"{name}: " if name else ""


def as_poses(T, name: str | None = None) -> tuple[np.ndarray, bool]:
    """Return ``(poses (N,4,4) float64 copy, was_single)`` for a ``(4,4)`` or ``(N,4,4)`` input."""
    arr = np.array(T, dtype=np.float64, copy=True)
    if arr.shape == (4, 4):
        return arr[None], True
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise InputError(f"{_name(name)}expected poses of shape (4,4) or (N,4,4), got {arr.shape}")
    return arr, False


def is_rotation(R, tol: float = _ORTHO_TOL) -> np.ndarray:
    """Boolean per matrix: finite, orthonormal (``R^T R = I`` within ``tol``) and ``det R = +1``."""
    R = np.asarray(R, dtype=np.float64)
    single = R.ndim == 2
    if single:
        R = R[None]
    finite = np.all(np.isfinite(R), axis=(1, 2))
    Rs = np.where(finite[:, None, None], R, 0.0)
    err = np.abs(np.einsum("nji,njk->nik", Rs, Rs) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(Rs)
    ok = finite & (err < tol) & (np.abs(det - 1.0) < tol * 10)
    return ok[0] if single else ok


def validate_poses(T, name: str | None = "poses", tol: float = _ORTHO_TOL) -> np.ndarray:
    """Check and return poses as a float64 ``(N,4,4)`` copy.

    Raises :class:`PoseError` naming ``name`` and the first bad index when a pose has non-finite
    entries, a last row other than ``[0,0,0,1]``, or a rotation that is not orthonormal with det +1.
    """
    arr, _ = as_poses(T, name)
    finite = np.all(np.isfinite(arr), axis=(1, 2))
    if not finite.all():
        i = int(np.argmin(finite))
        raise PoseError(f"{_name(name)}pose {i} has non-finite entries (NaN or inf)")
    bottom_ok = np.all(np.abs(arr[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])) < 1e-9, axis=1)
    if not bottom_ok.all():
        i = int(np.argmin(bottom_ok))
        raise PoseError(f"{_name(name)}pose {i} has last row {arr[i, 3].tolist()}, expected [0, 0, 0, 1]")
    rot_ok = is_rotation(arr[:, :3, :3], tol)
    if not rot_ok.all():
        i = int(np.argmin(rot_ok))
        det = float(np.linalg.det(arr[i, :3, :3]))
        raise PoseError(
            f"{_name(name)}pose {i} is not a rigid transform: rotation not orthonormal with det +1 "
            f"(det = {det:.6g})"
        )
    return arr


def make_pose(R=None, t=None) -> np.ndarray:
    """Build poses from rotations ``(…,3,3)`` and translations ``(…,3)``; broadcasts; returns a new array."""
    R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    t = np.zeros(3) if t is None else np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def compose(*Ts) -> np.ndarray:
    """Compose transforms left to right: ``compose(A, B, C) = A @ B @ C`` (broadcast over leading axes)."""
    if not Ts:
        raise InputError("compose: needs at least one transform")
    out = np.asarray(Ts[0], dtype=np.float64)
    for T in Ts[1:]:
        out = np.matmul(out, np.asarray(T, dtype=np.float64))
    return np.array(out, copy=True)


def invert(T) -> np.ndarray:
    """Inverse of rigid transforms ``(…,4,4)``: ``[R t]^-1 = [R^T, -R^T t]`` (exact for rigid poses)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T, p) -> np.ndarray:
    """Apply ``T (4,4)`` or ``(N,4,4)`` to points ``p (…,3)``: ``R p + t``."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


# ----------------------------------------------------------------------------- quaternions

def quat_xyzw_from_rotation(R) -> np.ndarray:
    """Unit quaternions ``(…,4)`` in ``xyzw`` order with ``w >= 0`` from rotations ``(…,3,3)``.

    Uses the numerically stable branch on the largest diagonal term (Shepperd's method).
    """
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = m00 + m11 + m22
    q = np.empty((R.shape[0], 4))
    cand = np.stack([tr, m00, m11, m22], axis=1)
    k = np.argmax(cand, axis=1)
    # branch w largest
    s = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2.0
    b = k == 0
    q[b, 3] = 0.25 * s[b]
    q[b, 0] = (R[b, 2, 1] - R[b, 1, 2]) / s[b]
    q[b, 1] = (R[b, 0, 2] - R[b, 2, 0]) / s[b]
    q[b, 2] = (R[b, 1, 0] - R[b, 0, 1]) / s[b]
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2.0
    b = k == 1
    q[b, 3] = (R[b, 2, 1] - R[b, 1, 2]) / s[b]
    q[b, 0] = 0.25 * s[b]
    q[b, 1] = (R[b, 0, 1] + R[b, 1, 0]) / s[b]
    q[b, 2] = (R[b, 0, 2] + R[b, 2, 0]) / s[b]
    s = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-300)) * 2.0
    b = k == 2
    q[b, 3] = (R[b, 0, 2] - R[b, 2, 0]) / s[b]
    q[b, 0] = (R[b, 0, 1] + R[b, 1, 0]) / s[b]
    q[b, 1] = 0.25 * s[b]
    q[b, 2] = (R[b, 1, 2] + R[b, 2, 1]) / s[b]
    s = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-300)) * 2.0
    b = k == 3
    q[b, 3] = (R[b, 1, 0] - R[b, 0, 1]) / s[b]
    q[b, 0] = (R[b, 0, 2] + R[b, 2, 0]) / s[b]
    q[b, 1] = (R[b, 1, 2] + R[b, 2, 1]) / s[b]
    q[b, 2] = 0.25 * s[b]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(shape + (4,))


def rotation_from_quat_xyzw(q, name: str | None = "quat_xyzw") -> np.ndarray:
    """Rotations ``(…,3,3)`` from quaternions ``(…,4)`` in ``xyzw`` order (normalised first).

    ``q`` and ``-q`` give the same rotation (double cover). Raises :class:`InputError` for a zero
    or non-finite quaternion.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise InputError(f"{_name(name)}expected (...,4) quaternions, got shape {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(n < 1e-12):
        raise InputError(f"{_name(name)}quaternion is zero or not finite")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def poses_from_translation_quat_xyzw(t_xyz, quat_xyzw) -> np.ndarray:
    """Poses ``(N,4,4)`` from translations ``(N,3)`` and quaternions ``(N,4)`` (``xyzw``)."""
    return make_pose(rotation_from_quat_xyzw(quat_xyzw), np.asarray(t_xyz, dtype=np.float64))


def translation_quat_xyzw_from_poses(T) -> tuple[np.ndarray, np.ndarray]:
    """``(t_xyz (N,3), quat_xyzw (N,4))`` of poses ``(N,4,4)``."""
    T = np.asarray(T, dtype=np.float64)
    return np.array(T[..., :3, 3]), quat_xyzw_from_rotation(T[..., :3, :3])


# ----------------------------------------------------------------------------- conventions

def mitsuba_from_cv(T_world_cam_cv) -> np.ndarray:
    """Mitsuba sensor ``to_world`` from CV camera poses: ``T_world_cam_cv @ diag(-1,-1,1,1)``."""
    return np.matmul(np.asarray(T_world_cam_cv, dtype=np.float64), CV_FROM_MITSUBA)


def cv_from_mitsuba(T_world_mitsuba) -> np.ndarray:
    """CV camera poses from Mitsuba sensor ``to_world`` (the flip is its own inverse)."""
    return np.matmul(np.asarray(T_world_mitsuba, dtype=np.float64), CV_FROM_MITSUBA)


def blender_from_cv(T_world_cam_cv) -> np.ndarray:
    """Blender camera ``matrix_world`` (looks down -Z, +Y up) from CV camera poses."""
    return np.matmul(np.asarray(T_world_cam_cv, dtype=np.float64), CV_FROM_BLENDER)


def cv_from_blender(T_world_blender) -> np.ndarray:
    """CV camera poses from Blender camera ``matrix_world`` (scale-free)."""
    return np.matmul(np.asarray(T_world_blender, dtype=np.float64), CV_FROM_BLENDER)


def look_at_cv(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """CV camera pose ``T_world_cam (4,4)`` at ``eye`` looking at ``target``; image-up along ``up``.

    Columns of R: x (right) = forward x up, y (down) = forward x right... i.e. ``z = forward``,
    ``x = normalize(z x up)``, ``y = z x x``.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    nz = np.linalg.norm(z)
    if nz < 1e-12:
        raise InputError("look_at_cv: eye and target coincide")
    z = z / nz
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    nx = np.linalg.norm(x)
    if nx < 1e-12:
        raise InputError("look_at_cv: viewing direction is parallel to up")
    x = x / nx
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), eye)


def rotation_about_axis(axis, angle_rad) -> np.ndarray:
    """Rotation ``(…,3,3)`` by ``angle_rad`` (broadcast) about a unit ``axis`` (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    angle = np.asarray(angle_rad, dtype=np.float64)
    return rotation_from_rotvec(axis * angle[..., None])


def rotation_from_rotvec(w) -> np.ndarray:
    """Exponential map so(3) -> SO(3): ``R = I + sin θ K + (1 - cos θ) K²`` for ``w = θ k``."""
    w = np.asarray(w, dtype=np.float64)
    th = np.linalg.norm(w, axis=-1)
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1] = -w[..., 2]
    K[..., 0, 2] = w[..., 1]
    K[..., 1, 0] = w[..., 2]
    K[..., 1, 2] = -w[..., 0]
    K[..., 2, 0] = -w[..., 1]
    K[..., 2, 1] = w[..., 0]
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def rotvec_from_rotation(R) -> np.ndarray:
    """Logarithm map SO(3) -> so(3) as rotation vectors ``(…,3)`` (angle in [0, π])."""
    q = quat_xyzw_from_rotation(R)
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1)
    ang = 2.0 * np.arctan2(s, q[..., 3])
    small = s < 1e-12
    fac = np.where(small, 2.0, ang / np.where(small, 1.0, s))
    return v * fac[..., None]


def rotation_angle_deg(R) -> np.ndarray:
    """Rotation angle in degrees of rotations ``(…,3,3)``."""
    return np.degrees(np.linalg.norm(rotvec_from_rotation(R), axis=-1))


def slerp(q0, q1, u) -> np.ndarray:
    """Spherical linear interpolation of ``xyzw`` quaternions, ``u`` in [0, 1]; shortest arc, broadcast."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    th = np.arccos(np.clip(d, -1.0, 1.0))
    sin_th = np.sin(th)
    lin = sin_th < 1e-9
    safe = np.where(lin, 1.0, sin_th)
    w0 = np.where(lin, 1.0 - u, np.sin((1.0 - u) * th) / safe)
    w1 = np.where(lin, u, np.sin(u * th) / safe)
    q = w0 * q0 + w1 * q1
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def interpolate_poses(t_s, T_world_cam, t_query_s, extrapolate: bool = False) -> np.ndarray:
    """Poses at arbitrary times: linear translation, slerp rotation (vectorised).

    Parameters
    ----------
    t_s : (N,) strictly increasing sample times [s]
    T_world_cam : (N,4,4) poses at ``t_s``
    t_query_s : (M,) or scalar query times [s]
    extrapolate : if False, a query outside ``[t_s[0], t_s[-1]]`` (beyond 1e-9 s) raises
        :class:`InputError`; if True, the end segments are extended at constant velocity.

    Returns
    -------
    (M,4,4) poses (or (4,4) for a scalar query).
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    T = np.asarray(T_world_cam, dtype=np.float64)
    tq = np.asarray(t_query_s, dtype=np.float64)
    scalar = tq.ndim == 0
    tq = np.atleast_1d(tq)
    if not np.all(np.isfinite(tq)):
        raise InputError("interpolate_poses: query times must be finite")
    if len(t_s) == 1:
        out = np.repeat(T[:1], len(tq), axis=0)
        return out[0] if scalar else out
    if not extrapolate:
        lo, hi = t_s[0] - 1e-9, t_s[-1] + 1e-9
        bad = (tq < lo) | (tq > hi)
        if bad.any():
            raise InputError(
                f"interpolate_poses: query time {tq[bad][0]!r} s outside trajectory "
                f"[{t_s[0]!r}, {t_s[-1]!r}] s"
            )
    i = np.clip(np.searchsorted(t_s, tq, side="right") - 1, 0, len(t_s) - 2)
    dt = t_s[i + 1] - t_s[i]
    u = (tq - t_s[i]) / dt
    if not extrapolate:
        u = np.clip(u, 0.0, 1.0)
    p = T[i, :3, 3] + u[:, None] * (T[i + 1, :3, 3] - T[i, :3, 3])
    # rotation: R_i * exp(u * log(R_i^T R_{i+1})) -- valid for u outside [0,1] too
    Rrel = np.einsum("nji,njk->nik", T[i, :3, :3], T[i + 1, :3, :3])
    w = rotvec_from_rotation(Rrel)
    R = T[i, :3, :3] @ rotation_from_rotvec(w * u[:, None])
    out = make_pose(R, p)
    return out[0] if scalar else out


# ----------------------------------------------------------------------------- alignment

class Similarity:
    """A similarity transform ``x_b = s R x_a + t`` (``Sim(3)``), as returned by :func:`umeyama`.

    Attributes: ``scale`` (float), ``R`` (3,3), ``t`` (3,).
    """

    __slots__ = ("scale", "R", "t")

    def __init__(self, scale: float, R, t):
        self.scale = float(scale)
        self.R = np.array(R, dtype=np.float64)
        self.t = np.array(t, dtype=np.float64)

    def apply_points(self, p) -> np.ndarray:
        """``s R p + t`` for points ``(…,3)``."""
        return self.scale * np.einsum("ij,...j->...i", self.R, np.asarray(p, dtype=np.float64)) + self.t

    def apply_poses(self, T) -> np.ndarray:
        """Map poses of frame a into frame b: rotation ``R R_i``, position ``s R p_i + t``."""
        T = np.asarray(T, dtype=np.float64)
        return make_pose(self.R @ T[..., :3, :3], self.apply_points(T[..., :3, 3]))

    def matrix(self) -> np.ndarray:
        """4x4 matrix ``[[sR, t], [0, 1]]``."""
        M = make_pose(self.R, self.t)
        M[:3, :3] *= self.scale
        return M

    def __repr__(self) -> str:
        return f"Similarity(scale={self.scale:.6g}, yaw_deg={np.degrees(np.arctan2(self.R[1,0], self.R[0,0])):.4g}, t={self.t.round(4).tolist()})"


def umeyama(src, dst, with_scale: bool = True, yaw_only: bool = False) -> Similarity:
    """Least-squares similarity ``dst ≈ s R src + t`` (Umeyama 1991).

    Parameters
    ----------
    src, dst : (N,3) corresponding points
    with_scale : estimate ``s`` (Sim(3)); otherwise ``s = 1`` (SE(3))
    yaw_only : restrict ``R`` to a rotation about the world Z axis (position + yaw alignment)

    Notes
    -----
    With centred point sets ``A = src - mean``, ``B = dst - mean`` and ``Σ = B^T A / N = U D V^T``:
    ``R = U S V^T`` with ``S = diag(1, 1, det(U V^T))``, ``s = tr(D S) / σ_A²``, ``t = μ_B - s R μ_A``.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise InputError(f"umeyama: src and dst must both be (N,3), got {src.shape} and {dst.shape}")
    n = src.shape[0]
    if n < (2 if yaw_only else 3):
        raise InputError(f"umeyama: need at least 3 point pairs, got {n}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise InputError("umeyama: points must be finite")
    mu_a = src.mean(axis=0)
    mu_b = dst.mean(axis=0)
    A = src - mu_a
    B = dst - mu_b
    var_a = np.sum(A * A) / n
    if var_a < 1e-300:
        raise InputError("umeyama: degenerate point set (all source points coincide)")
    if yaw_only:
        # maximise sum over points of b_xy . R(θ) a_xy:  θ = atan2(Σ (a x b)_z, Σ a·b)
        sxy = np.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0])
        sdot = np.sum(A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1])
        th = np.arctan2(sxy, sdot)
        c, s_ = np.cos(th), np.sin(th)
        R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        RA = A @ R.T
        scale = float(np.sum(B * RA) / (n * var_a)) if with_scale else 1.0
    else:
        Sigma = B.T @ A / n
        U, D, Vt = np.linalg.svd(Sigma)
        S = np.eye(3)
        if np.linalg.det(U) * np.linalg.det(Vt) < 0:
            S[2, 2] = -1.0
        R = U @ S @ Vt
        scale = float(np.trace(np.diag(D) @ S) / var_a) if with_scale else 1.0
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(f"umeyama: degenerate alignment (scale = {scale!r})")
    t = mu_b - scale * R @ mu_a
    return Similarity(scale, R, t)
