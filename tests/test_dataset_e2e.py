"""The shipped full-dataset experiment end to end (tiny): stereo + IMU + GNSS + depth/flow, exported as a ROS 2 bag."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.mitsuba]

EXP = Path(__file__).resolve().parents[1] / "experiments" / "stereo_imu_dataset.toml"


def test_shipped_dataset_experiment_exports_a_ros2_bag(tmp_path):
    from rosbags.rosbag2 import Reader

    from bslam.datasets.bslam_layout import Sequence
    from bslam.datasets.ros import typestore
    from bslam.experiment import run
    from bslam.experiment.config import experiment_from_dict
    from bslam.gnss import read_gnss_csv
    from bslam.imu import read_imu_csv

    d = tomllib.loads(EXP.read_text())
    # the shipped file, smaller: its first 6 frames at 64x48, 4 spp, VO from ground truth (the frames are still
    # rendered)
    d["output"] = str(tmp_path / "run")
    d["trajectory"]["frames"] = 6
    d["camera"].update(width=64, height=48)
    d["render"].update(spp=4, denoise=False, options={"force": True})
    d["vo"] = {"backend": "synthetic"}
    d["fusion"].update(monte_carlo_runs=0)
    d["logging"].update(rerun=False, plots=False)
    cfg = experiment_from_dict(d, file=str(EXP), base_dir=str(EXP.parent))
    r = run(cfg, verbose=False, progress=False)
    assert r.stages["render"] == "ran" and r.stages["imu"] == "ran" and r.stages["export"] == "ran"
    run_dir = tmp_path / "run"
    seq = Sequence.open(run_dir / "sequence")
    assert seq.T_cam0_cam1 is not None and seq.T_cam0_cam1[0, 3] == pytest.approx(0.3)
    for kind in ("depth", "normals", "flow"):
        assert seq.has_output(kind, 0), kind
    depth = seq.load_depth(0)
    assert depth.shape == (48, 64) and np.nanmax(depth) > 1.0
    flow, valid = seq.load_flow(0)
    assert flow.shape == (48, 64, 2) and valid.any()
    imu = read_imu_csv(run_dir / "imu" / "imu.csv")
    fixes = read_gnss_csv(run_dir / "gnss" / "fixes.csv")
    ts = typestore()
    counts: dict = {}
    first = {}
    with Reader(run_dir / "export" / "rosbag2") as bag:
        for conn, _t, raw in bag.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            first.setdefault(conn.topic, ts.deserialize_cdr(raw, conn.msgtype))
    assert counts["/cam0/image_raw"] == counts["/cam1/image_raw"] == 6
    # 0.2 s of frames and 1 s of IMU margin on each side at 200 Hz
    assert counts["/imu0"] == len(imu) == 441 and counts["/gnss/fix"] == len(fixes) == 2
    assert imu.T_cam_imu is not None and np.linalg.norm(imu.T_cam_imu[:3, 3]) > 0.1
    assert counts["/ground_truth/pose"] == counts["/tf"] == 6 and counts["/tf_static"] == 1
    assert counts["/cam0/depth"] == counts["/cam1/depth"] == 6
    np.testing.assert_array_equal(np.asarray(first["/cam1/image_raw"].data).reshape(48, 64),
                                  seq.camera_sequence(1).load_frame(0))
    assert first["/imu0"].angular_velocity.x == pytest.approx(imu.gyro_radps[0, 0])
    mav0 = run_dir / "export" / "euroc" / "mav0"
    assert (mav0 / "cam1" / "data.csv").exists() and (mav0 / "imu0" / "data.csv").exists()
    cc = (run_dir / "export" / "euroc" / "camchain.yaml").read_text()
    assert "T_cam_imu" in cc and "timeshift_cam_imu: 0.0" in cc and "cam_overlaps: [1]" in cc
    names = sorted(p.name for p in (mav0 / "cam0" / "data").iterdir())
    assert names[0] == f"{1_735_689_600_000_000_000}.png"  # the stamp itself, at the default epoch
