"""Run ORB-SLAM3 (the ``pyorbslam3`` wheel) stereo-inertial on prepared inputs; started by ``benchmarks/vio.py``
with an interpreter that has ``pyorbslam3`` (GPL-3.0; kept out of bslam's process on purpose).

argv: ``JOB.json`` with ``vocabulary``, ``settings``, ``sensor`` ("IMU_STEREO" | "STEREO"), ``frames`` (list of
``[t_s, left_png, right_png]``), ``imu_csv`` (rows ``t_s,gx,gy,gz,ax,ay,az``), ``out`` (JSON written at the end:
per frame the tracking state, pose_valid, imu_initialized and the 4x4 ``pose_wc``; ``OUT.euroc.txt``: ORB-SLAM3's
final trajectory, ``SaveTrajectoryEuRoC``).
"""

from __future__ import annotations

import json
import sys
import time

import cv2
import numpy as np
import pyorbslam3 as pos


def main(job_path: str) -> int:
    job = json.load(open(job_path))
    sensor = getattr(pos.Sensor, job["sensor"])
    imu = np.loadtxt(job["imu_csv"], delimiter=",", ndmin=2) if job["sensor"].startswith("IMU") else None
    slam = pos.Slam(job["vocabulary"], job["settings"], sensor)
    rows = []
    t_prev = -np.inf
    t0 = time.perf_counter()
    for t, left, right in job["frames"]:
        a = cv2.imread(left, cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(right, cv2.IMREAD_GRAYSCALE)
        chunk = None
        if imu is not None:
            chunk = imu[(imu[:, 0] > t_prev) & (imu[:, 0] <= t)]
        res = slam.track_stereo(a, b, float(t), imu=chunk)
        rows.append({"t_s": float(t), "state": str(res.state), "pose_valid": bool(res.pose_valid),
                     "imu_initialized": bool(slam.imu_initialized()) if imu is not None else False,
                     "pose_wc": np.asarray(res.pose_wc, dtype=np.float64).reshape(4, 4).tolist()
                     if res.pose_valid else None})
        t_prev = t
    wall = time.perf_counter() - t0
    slam.shutdown()
    # the final map's trajectory (every tracked frame, in the world after the IMU's initialisations and the last
    # bundle adjustment; inertial modes write the body's = the IMU's poses): "t[ns] tx ty tz qx qy qz qw"
    slam.save_trajectory_euroc(job["out"] + ".euroc.txt")
    json.dump({"frames": rows, "wall_s": wall, "final": job["out"] + ".euroc.txt"}, open(job["out"], "w"))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
