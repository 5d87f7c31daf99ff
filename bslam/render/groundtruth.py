"""Dense per-frame ground truth: depth (range), surface normals and forward optical flow, and their files.

Everything is measured at the pixel *centres*, by one ray per pixel from the camera centre at the pose of the
pixel's row at mid-exposure (:func:`bslam.effects.timesampled.trace_pixel_centres`: the same pose table and
lens as the rendered frame; the exact lens direction of each centre, ``Camera.pixel_rays()``):

* range ``r`` [m]: distance from the camera centre to the first surface along the ray (0: nothing hit);
* normal: the hit's shading normal rotated into the camera frame (CV axes), facing the camera;
* forward flow to frame ``k+1`` (static world): the hit point ``P = T_world_cam(row) (r d)`` is projected into
  frame ``k+1`` - through its lens, with the pose of the row it lands in (rolling shutter: a fixed-point
  iteration over that row, since the row decides the pose; the renderer too moves each row as a whole) -
  ``flow = uv_{k+1} - uv_k``; ``visible`` marks points inside frame ``k+1`` that no surface hides from camera
  ``k+1``'s centre (a shadow-ray test of the segment).

Units are metres: the scene transform ``T_scene_world`` is rigid, so scene distances are world distances.
File formats are those of :mod:`bslam.datasets.bslam_layout` (``depth/``, ``normals/``, ``flow/``, ``flow_valid/``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.datasets.bslam_layout import OUTPUT_DIRS, write_array
from bslam.datasets.images import write_frame_png
from bslam.effects.timesampled import lens_arrays, pose_table, segments_visible, trace_pixel_centres
from bslam.effects.timing import SensorTiming, row_mid_times
from bslam.errors import InputError

__all__ = ["OUTPUTS", "frame_geometry", "forward_flow", "write_outputs"]

#: the optional outputs render_sequence accepts
OUTPUTS = ("depth", "normals", "flow")

_RAYS: dict = {}


def _pixel_rays(camera) -> np.ndarray:
    if camera not in _RAYS:
        _RAYS.clear()  # one camera at a time is enough (a stereo rig shares intrinsics)
        _RAYS[camera] = camera.pixel_rays()
    return _RAYS[camera]


def row_poses(trajectory, t_frame_s: float, timing: SensorTiming, height: int, T_cam0_cam=None) -> np.ndarray:
    """``T_world_cam`` (H, 4, 4) of every row at its mid-exposure instant (``@ T_cam0_cam`` for a rig camera)."""
    rig = np.eye(4) if T_cam0_cam is None else np.asarray(T_cam0_cam, dtype=np.float64)
    return trajectory.at(row_mid_times(float(t_frame_s), timing, height), extrapolate=True) @ rig


def frame_geometry(renderer, trajectory, t_frame_s: float, timing: SensorTiming, T_cam0_cam=None) -> dict:
    """Trace the pixel centres of one frame.

    Returns
    -------
    dict: ``range`` (H, W) float32 [m] (0: no surface), ``normals`` (H, W, 3) float32 (camera frame, CV axes,
    facing the camera; 0: no surface), ``hit`` (H, W) bool, ``points_world`` (H, W, 3) float64 [m],
    ``T_rows`` (H, 4, 4) the rows' ``T_world_cam``.
    """
    cam = renderer.camera
    H, W = cam.height, cam.width
    T_rows = row_poses(trajectory, t_frame_s, timing, H, T_cam0_cam)
    Ts = renderer.T_scene_world @ geo.mitsuba_from_cv(T_rows)
    q, t = pose_table(Ts[:, None])
    rays = _pixel_rays(cam)
    g = trace_pixel_centres(renderer.scene, lens_arrays(rays), q, t, W, H)
    hit = g["hit"]
    rng = np.where(hit, g["t"], 0.0).astype(np.float32)
    R = T_rows[:, :3, :3]  # (H,3,3) R_world_cam per row
    P_cam = rng[..., None].astype(np.float64) * rays
    n_world = np.einsum("hwj,ji->hwi", g["n"].astype(np.float64), renderer.T_scene_world[:3, :3])  # R_sw^T n
    if np.all(T_rows == T_rows[0]):  # one pose for all rows (global shutter): plain 3x3 products
        P_w = np.einsum("ij,hwj->hwi", R[0], P_cam) + T_rows[0, :3, 3]  # R p + t
        n_cam = np.einsum("hwj,ji->hwi", n_world, R[0])  # R_wc^T n
    else:
        P_w = np.einsum("hij,hwj->hwi", R, P_cam) + T_rows[:, None, :3, 3]
        n_cam = np.einsum("hwj,hji->hwi", n_world, R)
    nn = np.linalg.norm(n_cam, axis=-1, keepdims=True)
    n_cam = np.where(hit[..., None] & (nn > 0), n_cam / np.maximum(nn, 1e-30), 0.0).astype(np.float32)
    return {"range": rng, "normals": n_cam, "hit": hit, "points_world": P_w, "T_rows": T_rows}


def forward_flow(renderer, geometry: dict, trajectory, t_next_s: float, timing: SensorTiming, T_cam0_cam=None,
                 iterations: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Flow of a frame's pixel centres into the frame at ``t_next_s`` (see the module docstring).

    Returns ``(flow float32 (H, W, 2) [px], visible bool (H, W))``; flow is NaN where nothing was hit or the
    point is outside the next camera's field of view (behind it, or past the lens' widest image angle).
    """
    cam = renderer.camera
    H, W = cam.height, cam.width
    hit = geometry["hit"]
    P = geometry["points_world"][hit]  # (N,3)
    T_next = row_poses(trajectory, t_next_s, timing, H, T_cam0_cam)  # (H,4,4)
    row = np.full(len(P), H // 2)
    n_iter = max(1, int(iterations)) if timing.rolling_shutter else 1
    still = bool(np.all(T_next == T_next[0]))  # a global shutter: one pose for every row
    for _ in range(n_iter):
        if still:
            p_cam = np.einsum("nj,ji->ni", P - T_next[0, :3, 3], T_next[0, :3, :3])  # R^T (P - t)
        else:
            T = T_next[row]
            p_cam = np.einsum("nj,nji->ni", P - T[:, :3, 3], T[:, :3, :3])
        uv = cam.project(p_cam)
        v = uv[:, 1]
        row = np.clip(np.floor(np.where(np.isfinite(v), v, H // 2)), 0, H - 1).astype(int)
    # inside the field of view: not further off-axis than the image's widest ray (a lens model is only
    # invertible - and a pinhole only defined - up to there)
    cos_max = float(_pixel_rays(cam)[..., 2].min()) if cam.model == "equidistant" else 0.0
    norm = np.linalg.norm(p_cam, axis=1)
    front = p_cam[:, 2] > cos_max * norm + 1e-9 * norm
    uv = np.where(front[:, None], uv, np.nan)
    centres = np.stack(np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5), axis=-1)[hit]
    flow = np.full((H, W, 2), np.nan, dtype=np.float32)
    flow[hit] = (uv - centres).astype(np.float32)
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    vis = np.zeros(len(P), dtype=bool)
    if inside.any():
        origins_w = T_next[row[inside], :3, 3]
        Tsw = renderer.T_scene_world
        o_s = origins_w @ Tsw[:3, :3].T + Tsw[:3, 3]
        p_s = P[inside] @ Tsw[:3, :3].T + Tsw[:3, 3]
        vis[inside] = segments_visible(renderer.scene, o_s, p_s)
    visible = np.zeros((H, W), dtype=bool)
    visible[hit] = vis
    return flow, visible


def write_outputs(root, name: str, outputs, geometry: dict, flow=None) -> dict:
    """Write one frame's outputs under ``root`` (``depth/NAME.npy`` ...); returns ``{relative path: Path}``."""
    root = Path(root)
    written = {}

    def put(kind, data):
        folder, ext = OUTPUT_DIRS[kind]
        p = root / folder / f"{name}{ext}"
        p.parent.mkdir(parents=True, exist_ok=True)
        written[f"{folder}/{name}{ext}"] = write_array(p, data) if ext == ".npy" else write_frame_png(p, data)

    bad = set(outputs) - set(OUTPUTS)
    if bad:
        raise InputError(f"unknown outputs {sorted(bad)}; choose from {list(OUTPUTS)}")
    if "depth" in outputs:
        put("depth", np.ascontiguousarray(geometry["range"], dtype=np.float32))
    if "normals" in outputs:
        put("normals", np.ascontiguousarray(geometry["normals"], dtype=np.float32))
    if "flow" in outputs and flow is not None:
        put("flow", np.ascontiguousarray(flow[0], dtype=np.float32))
        put("flow_valid", np.where(flow[1], 255, 0).astype(np.uint8))
    return written
