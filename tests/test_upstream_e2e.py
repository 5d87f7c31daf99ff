"""End to end with a real upstream ``dso_dataset`` (runs only when ``BSLAM_DSO_BIN`` points at one).

The sequence is rendered here by a small exact ray caster (a camera inside a box whose walls carry
multi-octave value-noise textures), so the test needs neither Mitsuba nor the scene library. The
camera moves 20 cm/frame with a lateral sway and a slow yaw: enough initial motion for DSO
(see NOTES: it needs >= 13-20 cm/frame). The check is the ATE of DSO's keyframes against ground
truth after a Sim(3) (Umeyama) alignment.

``test_e2e_pipeline_with_stand_in`` runs the same rendering, adapter and evaluation with the
stand-in binary of ``test_upstream.py`` reporting the true poses, so the test code itself is
exercised on every run.
"""

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.camera import Camera
from bslam.datasets.bslam_layout import Sequence, write_sequence_header
from bslam.datasets.images import write_frame_png
from bslam.dso import FrameStatus, run_vo
from bslam.trajectory import Trajectory

BOX_LO = np.array([-4.0, -5.0, 0.0])
BOX_HI = np.array([45.0, 5.0, 4.5])


def _value_noise(rng, n_octaves=4, lattice=64):
    """Tileable multi-octave value noise: a list of (frequency [1/m], lattice values) per octave."""
    return [(0.35 * 2.0**o, rng.random((lattice, lattice))) for o in range(n_octaves)]


def _sample_noise(octaves, u, v):
    out = np.zeros_like(u)
    amp_sum = 0.0
    for o, (f, L) in enumerate(octaves):
        n = L.shape[0]
        x, y = u * f, v * f
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = x - x0, y - y0
        sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)  # smoothstep weights
        i0, j0 = x0.astype(np.int64) % n, y0.astype(np.int64) % n
        i1, j1 = (i0 + 1) % n, (j0 + 1) % n
        top = L[j0, i0] * (1 - sx) + L[j0, i1] * sx
        bot = L[j1, i0] * (1 - sx) + L[j1, i1] * sx
        amp = 0.6**o
        out += amp * (top * (1 - sy) + bot * sy)
        amp_sum += amp
    return out / amp_sum


def render_box(camera: Camera, T_world_cam: np.ndarray, textures, ss: int = 1) -> np.ndarray:
    """8-bit grey image of the textured box seen from inside (exact ray casting, ss x ss supersampling)."""
    W, H = camera.width, camera.height
    off = (np.arange(ss) + 0.5) / ss
    u = (np.arange(W)[:, None] + off[None, :]).ravel()  # continuous pixel coordinates of the samples
    v = (np.arange(H)[:, None] + off[None, :]).ravel()
    uu, vv = np.meshgrid(u, v)
    d_cam = np.stack([(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy, np.ones_like(uu)], -1).reshape(-1, 3)
    R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    d = d_cam @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axes = np.where(d > 0, (BOX_HI - o) / d, (BOX_LO - o) / d)  # exit distance through each slab
    t_axes = np.where(np.isfinite(t_axes) & (t_axes > 0), t_axes, np.inf)
    axis = np.argmin(t_axes, axis=1)
    t = t_axes[np.arange(len(axis)), axis]
    p = o + t[:, None] * d
    val = np.zeros(len(t))
    for a in range(3):
        k0, k1 = [i for i in range(3) if i != a]
        for side in (0, 1):  # 0: the wall at BOX_LO[a], 1: at BOX_HI[a]
            m = (axis == a) & ((d[:, a] > 0) == bool(side))
            if m.any():
                val[m] = _sample_noise(textures[2 * a + side], p[m, k0], p[m, k1])
    img = 128.0 + 420.0 * (val - 0.5)  # contrast stretch of the noise (mean 0.5)
    img = img.reshape(H, ss, W, ss).mean(axis=(1, 3))
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def box_trajectory(n: int, fps: float = 25.0, step_m: float = 0.2) -> Trajectory:
    t = np.arange(n) / fps
    x = step_m * np.arange(n)
    y = 0.8 * np.sin(2 * np.pi * t / 3.0)
    z = 1.5 + 0.2 * np.sin(2 * np.pi * t / 2.0)
    yaw = np.radians(8.0) * np.sin(2 * np.pi * t / 4.0)
    eye = np.stack([x, y, z], 1)
    fwd = np.stack([np.cos(yaw), np.sin(yaw), -0.05 * np.ones(n)], 1)
    T = np.stack([geo.look_at_cv(e, e + f) for e, f in zip(eye, fwd)])
    return Trajectory(t, T, name="box_gt")


def render_box_sequence(root: Path, n: int, width: int, height: int, seed: int = 5, ss: int = 1) -> Sequence:
    rng = np.random.default_rng(seed)
    textures = [_value_noise(rng) for _ in range(6)]
    cam = Camera.from_fov(width, height, 70.0)
    gt = box_trajectory(n)
    assert np.all(gt.positions > BOX_LO + 0.5) and np.all(gt.positions < BOX_HI - 0.5)
    write_sequence_header(root, cam, gt, {"scene": "test box room", "seed": seed})
    for k in range(n):
        write_frame_png(root / "frames" / f"{k:06d}.png", render_box(cam, gt.T_world_cam[k], textures, ss))
    return Sequence.open(root)


def ate_after_sim3(result, seq):
    """RMSE [m] of keyframe positions after the Sim(3) fit, the fitted scale, max rotation error [deg]."""
    m = result.status == FrameStatus.TRACKED
    est = result.T_vo_cam[m]
    gt = seq.ground_truth.T_world_cam[m]
    sim = geo.umeyama(est[:, :3, 3], gt[:, :3, 3], with_scale=True)
    aligned = sim.apply_poses(est)
    err = np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1)
    rot = geo.rotation_angle_deg(np.einsum("nji,njk->nik", aligned[:, :3, :3], gt[:, :3, :3]))
    return float(np.sqrt(np.mean(err**2))), sim.scale, float(np.max(rot))


def test_e2e_pipeline_with_stand_in(tmp_path, monkeypatch):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_upstream import use_truth, write_stand_in

    seq = render_box_sequence(tmp_path / "seq", n=30, width=160, height=128, ss=2)  # DSO takes >= ~160x128
    img = seq.load_frame(0)
    assert img.std() > 15  # textured, not flat
    frames = list(range(4, 24, 2))
    use_truth(monkeypatch, seq, tmp_path, frames=frames, scale=0.07)
    monkeypatch.setenv("FAKE_DSO_CALLS", str(tmp_path / "calls.txt"))
    res = run_vo(seq, backend="upstream", settings={"dso_bin": str(write_stand_in(tmp_path / "fake.py"))})
    ate, scale, rot = ate_after_sim3(res, seq)
    assert ate < 1e-9 and scale == pytest.approx(1 / 0.07) and rot < 1e-6
    # the evaluation notices a wrong pose: shift one keyframe by 10 cm (in VO units) and the ATE grows
    res.T_vo_cam[frames[3], 0, 3] += 0.1 * 0.07
    assert ate_after_sim3(res, seq)[0] > 0.01


# slow (about 2-4 min: rendering 120 VGA frames + DSO) only when it can run; without a binary it stays in
# the default run so that the skip and its reason show up there
_SLOW_IF_RUNNABLE = pytest.mark.slow if os.environ.get("BSLAM_DSO_BIN") else (lambda f: f)


@_SLOW_IF_RUNNABLE
def test_e2e_real_dso(tmp_path):
    binary = os.environ.get("BSLAM_DSO_BIN")
    if not binary:
        pytest.skip("BSLAM_DSO_BIN is not set: point it at a build of upstream dso_dataset to run this test")
    if not (Path(binary).is_file() and os.access(binary, os.X_OK)):
        pytest.skip(f"BSLAM_DSO_BIN={binary!r} is not an executable file")
    seq = render_box_sequence(tmp_path / "seq", n=120, width=640, height=480)
    res = run_vo(seq, backend="upstream", settings={"preset": 0, "timeout_s": 600, "work_dir": tmp_path / "work"},
                 out=tmp_path / "vo.tum")
    n_kf = int(res.tracked.sum())
    assert n_kf >= 10, f"DSO reported only {n_kf} keyframes; log: {tmp_path / 'work' / 'dso.log'}"
    ate, scale, rot = ate_after_sim3(res, seq)
    m = res.tracked
    length = seq.ground_truth[int(np.flatnonzero(m)[0]): int(np.flatnonzero(m)[-1]) + 1].path_length_m()
    print(f"real DSO: {n_kf} keyframes over {length:.2f} m, ATE {1000 * ate:.1f} mm after Sim(3) "
          f"({100 * ate / length:.3f} % of length), scale {scale:.3f} m/unit, max rotation error {rot:.2f} deg, "
          f"{res.timings['fps']:.1f} frames/s")
    assert ate < 0.01 * length
    assert rot < 2.0
