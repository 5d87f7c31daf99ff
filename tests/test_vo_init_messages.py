"""The built-in VO says why it has not initialised; `bslam vo` warns on a static camera and says
"nothing to do" when its result is already there (issue 27 items 5 and 6)."""

from __future__ import annotations

import numpy as np
import pytest

from bslam.camera import Camera
from bslam.cli import main as cli_main
from bslam.datasets.bslam_layout import write_sequence_header
from bslam.datasets.images import write_frame_png
from bslam.dso.builtin import DSO, DSOSettings
from bslam.dso.builtin import synthetic as S
from bslam.geometry import make_pose
from bslam.trajectory import Trajectory


@pytest.fixture(scope="module")
def static_frames():
    world = S.street_world(np.random.default_rng(3), half_width=8.0, far=60.0)
    cam = Camera.from_fov(160, 120, 70.0)
    T = np.stack([make_pose(np.eye(3), [0.0, 0.0, 0.0])] * 12)
    return cam, S.render_sequence_arrays(cam, T, world, noise_sigma=1.0, rng=np.random.default_rng(1))


def test_static_camera_says_why(static_frames):
    cam, imgs = static_frames
    dso = DSO(cam, DSOSettings(n_points=300, candidates_per_kf=300))
    for k, img in enumerate(imgs):
        dso.track(img, k / 25.0)
    res = dso.result()
    assert not res.tracked.any()
    assert "static camera" in res.meta["init_failure"]
    assert any("never initialised in 12 frames" in n for n in res.meta["notes"])


def _write_sequence(root, cam, imgs):
    T = np.stack([make_pose(np.eye(3), [0.0, 0.0, 0.0])] * len(imgs))
    write_sequence_header(root, cam, Trajectory(np.arange(len(imgs)) / 25.0, T), {"test": "static"})
    for k, img in enumerate(imgs):
        write_frame_png(root / "frames" / f"{k:06d}.png", img)


def test_cli_vo_warns_on_a_static_camera_and_resumes_with_nothing_to_do(static_frames, tmp_path, capsys):
    cam, imgs = static_frames
    seq = tmp_path / "seq"
    _write_sequence(seq, cam, imgs)
    out = tmp_path / "vo.tum"
    assert cli_main(["vo", str(seq), "--out", str(out)]) == 1
    cap = capsys.readouterr()
    assert "warning: no frame tracked: the image barely moves" in cap.err and "static camera" in cap.err
    assert f"wrote {out}" in cap.out
    assert cli_main(["vo", str(seq), "--out", str(out)]) == 1
    cap = capsys.readouterr()
    assert "nothing to do" in cap.out and "wrote" not in cap.out
