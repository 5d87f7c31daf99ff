"""Small SE(3) helpers for the built-in DSO (twists ``xi = (v, w)``, translation first)."""

from __future__ import annotations

import numpy as np

__all__ = ["hat", "exp_se3", "log_se3", "adjoint", "inv"]


def hat(w) -> np.ndarray:
    """``[w]_x`` with ``[w]_x p = w x p``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def exp_se3(xi) -> np.ndarray:
    """``exp(xi^)``: ``R = I + sin θ/θ K + (1-cos θ)/θ² K²``, ``t = V v`` with
    ``V = I + (1-cos θ)/θ² K + (θ - sin θ)/θ³ K²``, ``K = [w]_x``."""
    xi = np.asarray(xi, dtype=np.float64)
    v, w = xi[:3], xi[3:]
    th = float(np.linalg.norm(w))
    K = hat(w)
    K2 = K @ K
    if th < 1e-3:  # series (avoids cancellation in 1 - cos)
        a, b, c = 1.0 - th * th / 6.0, 0.5 - th * th / 24.0, 1.0 / 6.0 - th * th / 120.0
    else:
        a = np.sin(th) / th
        b = (1.0 - np.cos(th)) / th**2
        c = (th - np.sin(th)) / th**3
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + a * K + b * K2
    T[:3, 3] = (np.eye(3) + b * K + c * K2) @ v
    return T


def log_se3(T) -> np.ndarray:
    """Inverse of :func:`exp_se3` (angle < π)."""
    R = T[:3, :3]
    c = np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    th = float(np.arccos(c))
    if th < 1e-8:
        w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    else:
        w = th / (2.0 * np.sin(th)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    K = hat(w)
    th = float(np.linalg.norm(w))
    if th < 1e-3:  # series of the V^-1 coefficient: 1/12 + th^2/720
        Vinv = np.eye(3) - 0.5 * K + (1.0 / 12.0 + th * th / 720.0) * (K @ K)
    else:
        Vinv = np.eye(3) - 0.5 * K + (1.0 / th**2) * (1.0 - (th * np.sin(th)) / (2.0 * (1.0 - np.cos(th)))) * (K @ K)
    return np.concatenate([Vinv @ T[:3, 3], w])


def adjoint(T) -> np.ndarray:
    """``Ad(T)`` with ``exp(Ad xi) = T exp(xi) T^-1``: ``[[R, [t]_x R], [0, R]]``."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = hat(t) @ R
    A[3:, 3:] = R
    return A


def inv(T) -> np.ndarray:
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def normalize(T) -> np.ndarray:
    """Re-orthonormalise the rotation of ``T`` (nearest rotation via SVD) after many updates."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = T.copy()
    out[:3, :3] = R
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out
