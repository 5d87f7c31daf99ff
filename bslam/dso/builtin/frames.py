"""Frames, image pyramids, intrinsics per level and pixel selection."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bslam.camera import Camera

from . import kernels as K

__all__ = ["Intrinsics", "Frame", "build_pyramid", "select_points", "level_coords"]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one pyramid level in *index* coordinates (pixel centre at integers).

    Level ``l`` of a 2x2-averaging pyramid: ``f_l = f_0 / 2^l`` and
    ``c_l = (c_0 + 0.5) / 2^l - 0.5`` (index coordinates).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_camera(cls, cam: Camera) -> Intrinsics:
        return cls(cam.width, cam.height, cam.fx, cam.fy, cam.cx - 0.5, cam.cy - 0.5)

    def level(self, lvl: int, shape) -> Intrinsics:
        s = float(1 << lvl)
        return Intrinsics(int(shape[1]), int(shape[0]), self.fx / s, self.fy / s,
                          (self.cx + 0.5) / s - 0.5, (self.cy + 0.5) / s - 0.5)

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def args(self):
        return self.fx, self.fy, self.cx, self.cy


def level_coords(u, v, lvl: int):
    """Level-0 index coordinates -> level ``lvl``: ``u_l = (u + 0.5) / 2^l - 0.5``."""
    s = float(1 << lvl)
    return (u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5


def build_pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    """``[image3_level0, image3_level1, ...]`` (``(H_l, W_l, 3)`` float32: I, dI/du, dI/dv)."""
    cur = np.ascontiguousarray(img, dtype=np.float32)
    out = [K.make_image3(cur)]
    for _ in range(1, levels):
        cur = K.downsample2(cur)
        out.append(K.make_image3(cur))
    return out


@dataclass(eq=False)
class Frame:
    """One input frame: pyramid, time, exposure and its current pose / brightness estimate.

    ``T_cw`` is world(VO)-to-camera; ``a, b`` are the frame's affine brightness parameters of the
    paper's model: between host ``h`` and target ``t``, ``I_t - b_t ≈ (t_t e^{a_t}) / (t_h e^{a_h})
    (I_h - b_h)`` with exposure times ``t`` (see :mod:`.kernels`).
    """

    index: int
    t_s: float
    exposure: float
    pyr: list
    T_cw: np.ndarray = field(default_factory=lambda: np.eye(4))
    a: float = 0.0
    b: float = 0.0
    is_kf: bool = False
    kf_id: int = -1
    slot: int = -1


def block_thresholds(img3: np.ndarray, g_th: float, block: int = 32) -> np.ndarray:
    """Region-adaptive thresholds on ``|∇I|^2``: ``(median_block(|∇I|) + g_th)^2``.

    The block medians are smoothed with their 3x3 neighbours (mean) so that thresholds vary
    gradually across the image (paper sec. 3.2: "region-adaptive gradient threshold").
    """
    h, w = img3.shape[:2]
    g = np.sqrt(img3[..., 1] ** 2 + img3[..., 2] ** 2)
    nby, nbx = (h + block - 1) // block, (w + block - 1) // block
    pad = np.full((nby * block, nbx * block), np.nan, dtype=np.float32)
    pad[:h, :w] = g
    cells = pad.reshape(nby, block, nbx, block).transpose(0, 2, 1, 3).reshape(nby * nbx, -1)
    # np.median where a block has no NaN (the same order statistics as np.nanmedian, which takes each block's
    # median one at a time: about 20x slower), np.nanmedian for the blocks cut by the image border
    med = np.median(cells, axis=1)
    part = np.isnan(cells).any(axis=1)
    if part.any():
        med[part] = np.nanmedian(cells[part], axis=1)
    med = med.reshape(nby, nbx)
    p = np.pad(med, 1, mode="edge")
    sm = sum(p[dy:dy + nby, dx:dx + nbx] for dy in range(3) for dx in range(3)) / 9.0
    return ((sm + g_th) ** 2).astype(np.float64)


def select_points(pyr, n_target: int, g_th: float, coarse_factor: float, margin: int = 4,
                  exclude: np.ndarray | None = None) -> np.ndarray:
    """Select about ``n_target`` well-distributed high-gradient pixels (level-0 index coords).

    The cell size is adapted (at most 4 passes) so that the count lands within ~20% of the target.
    ``exclude`` (optional (M,2)) removes picks within 2 px of existing points. Returns ``(N,2)``.
    """
    img3 = pyr[0]
    h, w = img3.shape[:2]
    th = block_thresholds(img3, g_th)
    l1 = pyr[1] if len(pyr) > 1 else pyr[0]
    l2 = pyr[2] if len(pyr) > 2 else l1
    cell = max(2, int(round(np.sqrt(h * w / max(n_target, 1)))))
    pts = np.zeros((0, 3))
    for _ in range(4):
        pts = K.select_pixels(img3, th, cell, l1, l2, coarse_factor, margin)
        n = len(pts)
        if 0.8 * n_target <= n <= 1.25 * n_target or n == 0:
            break
        cell = max(2, int(round(cell * np.sqrt(n / n_target))))
    if len(pts) > 1.25 * n_target:  # deterministic thinning: keep every k-th
        step = len(pts) / n_target
        pts = pts[(np.arange(n_target) * step).astype(int)]
    uv = pts[:, :2]
    if exclude is not None and len(exclude) and len(uv):
        occ = np.zeros((h, w), dtype=bool)
        e = np.round(exclude).astype(int)
        ok = (e[:, 0] >= 0) & (e[:, 0] < w) & (e[:, 1] >= 0) & (e[:, 1] < h)
        occ[e[ok, 1], e[ok, 0]] = True
        import cv2

        occ = cv2.dilate(occ.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        ui = uv.astype(int)
        uv = uv[~occ[ui[:, 1], ui[:, 0]]]
    return np.ascontiguousarray(uv)
