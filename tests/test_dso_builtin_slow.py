"""Built-in DSO end to end on a short *rendered* sequence (Mitsuba); slow, opt-in with ``-m slow``."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def test_builtin_dso_on_rendered_street(tmp_path):
    try:
        from bslam.render.sequence import render_scene
    except Exception as e:  # renderer not importable (no Mitsuba / LLVM)
        pytest.skip(f"renderer not available: {e}")
    from bslam.dso.builtin import run_builtin
    from bslam.geometry import umeyama

    seq = render_scene("city_straight", tmp_path / "seq", frames=70, spp=4, width=320, height=240, max_depth=2,
                       progress=False)
    res = run_builtin(seq, preset="default", n_points=800, candidates_per_kf=900)
    gt = seq.ground_truth.T_world_cam
    assert res.tracked_fraction >= 0.9
    m = res.has_pose & (res.segment == 0)
    p, g = res.T_vo_cam[m, :3, 3], gt[m, :3, 3]
    sim = umeyama(p, g, with_scale=True)
    ate = float(np.sqrt(np.mean(np.sum((sim.apply_points(p) - g) ** 2, axis=1))))
    length = float(np.sum(np.linalg.norm(np.diff(g, axis=0), axis=1)))
    assert ate <= 0.01 * length, f"ATE {ate:.4f} m on {length:.2f} m"
