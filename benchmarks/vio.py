"""An external visual-inertial system on a bslam dataset: ``python benchmarks/vio.py RUN_DIR [--frames N]
[--repeat K] [--ideal-imu]``.

ORB-SLAM3 through the ``pyorbslam3`` wheel (PyPI, GPL-3.0), stereo-inertial (and stereo alone, for comparison),
on a run folder of ``experiments/stereo_imu_dataset.toml`` (``sequence/`` with ``cam1/`` and ``rig.json``,
``imu/imu.csv`` + ``imu.json``). It runs in its own interpreter, named by ``BSLAM_ORBSLAM3_PYTHON`` (a Python
with ``pyorbslam3``, ``numpy`` and ``opencv-python-headless``, e.g. a separate venv): bslam never imports it.
Without one the benchmark prints a note and exits 0 (nothing measured).

What bslam prepares (``--work DIR``, default a temporary folder):

* an ORB-SLAM3 settings file (format 1.0) from the sequence's cameras, the rig, the IMU's mounting
  (``IMU.T_b_c1 = T_imu_cam0``) and its noise figures (every number a YAML float: ORB-SLAM3 refuses integers);
* an ORB vocabulary in DBoW2's text format, trained on the sequence's own frames (ORB-SLAM3's ORBvoc.txt is a
  download this benchmark does not need): OpenCV ORB descriptors of every ``--vocab-every``-th frame,
  hierarchical k-majority clustering (``k = 10``, ``L = 4``), TF-IDF weights over the training frames;
* the IMU samples on the frames' clock (``t_imu - time_offset_s``); ORB-SLAM3 takes, per frame, the samples
  after the previous frame up to this one (the first frame gets the IMU's margin before it).

Printed per mode: frames, frames with a valid pose, the first frame with one, when the IMU initialised
(stereo-inertial), ATE (position RMSE, rotation RMSE) after an SE(3) alignment (metric: no scale fitted) and the
Sim(3) scale, against camera 0's ground truth, over the frames with a valid pose; ORB-SLAM3's wall time. Exit
status 1 when a run fails.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bslam import geometry as geo  # noqa: E402
from bslam.datasets.kalibr import yaml_float  # noqa: E402

CHILD = Path(__file__).with_name("_orbslam3_child.py")


# ----------------------------------------------------------------------------- settings

def _mat(name: str, T) -> str:
    vals = ", ".join(yaml_float(v) for v in np.asarray(T, dtype=np.float64).ravel())
    return f"{name}: !!opencv-matrix\n  rows: 4\n  cols: 4\n  dt: f\n  data: [{vals}]\n"


def orbslam3_settings(cam0, cam1, T_cam0_cam1, T_cam0_imu, imu_cfg: dict, rate_hz: float, fps: float,
                      n_features: int = 1200) -> str:
    """ORB-SLAM3 settings (file format 1.0) for a pinhole stereo rig with an IMU (OpenCV pixel centres)."""
    if not (cam0.is_pinhole and cam1.is_pinhole):
        raise ValueError("this benchmark writes pinhole settings; render the dataset with a pinhole camera")

    def noise(key):
        return float(np.max(np.broadcast_to(np.asarray(imu_cfg[key], dtype=np.float64), (3,))))

    out = ['%YAML:1.0', 'File.version: "1.0"', 'Camera.type: "PinHole"']
    for i, cam in ((1, cam0), (2, cam1)):
        K = cam.K()
        out += [f"Camera{i}.fx: {yaml_float(K[0, 0])}", f"Camera{i}.fy: {yaml_float(K[1, 1])}",
                f"Camera{i}.cx: {yaml_float(K[0, 2])}", f"Camera{i}.cy: {yaml_float(K[1, 2])}",
                f"Camera{i}.k1: 0.0", f"Camera{i}.k2: 0.0", f"Camera{i}.p1: 0.0", f"Camera{i}.p2: 0.0"]
    out += [f"Camera.width: {cam0.width}", f"Camera.height: {cam0.height}", f"Camera.fps: {int(round(fps))}",
            "Camera.RGB: 0", "Stereo.ThDepth: 60.0", _mat("Stereo.T_c1_c2", T_cam0_cam1).rstrip("\n"),
            _mat("IMU.T_b_c1", geo.invert(np.asarray(T_cam0_imu, dtype=np.float64))).rstrip("\n"),
            f"IMU.NoiseGyro: {yaml_float(noise('gyro_noise_density'))}",
            f"IMU.NoiseAcc: {yaml_float(noise('accel_noise_density'))}",
            f"IMU.GyroWalk: {yaml_float(noise('gyro_random_walk'))}",
            f"IMU.AccWalk: {yaml_float(noise('accel_random_walk'))}",
            f"IMU.Frequency: {yaml_float(rate_hz)}",
            f"ORBextractor.nFeatures: {int(n_features)}", "ORBextractor.scaleFactor: 1.2", "ORBextractor.nLevels: 8",
            "ORBextractor.iniThFAST: 20", "ORBextractor.minThFAST: 7",
            "Viewer.KeyFrameSize: 0.05", "Viewer.KeyFrameLineWidth: 1.0", "Viewer.GraphLineWidth: 0.9",
            "Viewer.PointSize: 2.0", "Viewer.CameraSize: 0.08", "Viewer.CameraLineWidth: 3.0",
            "Viewer.ViewpointX: 0.0", "Viewer.ViewpointY: -0.7", "Viewer.ViewpointZ: -1.8",
            "Viewer.ViewpointF: 500.0"]
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- vocabulary

_POP = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint16)


def _hamming(D: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(n, k) Hamming distances between packed descriptors ``D (n,32)`` and ``C (k,32)`` (uint8)."""
    return _POP[np.bitwise_xor(D[:, None, :], C[None, :, :])].sum(axis=2)


def _kmajority(D: np.ndarray, k: int, rng: np.random.Generator, iters: int = 6) -> list[np.ndarray]:
    """k-majority clustering of binary descriptors (k-means++ seeding): the k centres, packed."""
    n = len(D)
    centres = [D[rng.integers(n)]]
    dmin = _hamming(D, centres[0][None])[:, 0].astype(np.float64)
    for _ in range(1, k):
        p = dmin ** 2
        c = D[rng.choice(n, p=p / p.sum())] if p.sum() > 0 else D[rng.integers(n)]
        centres.append(c)
        dmin = np.minimum(dmin, _hamming(D, c[None])[:, 0])
    C = np.array(centres)
    bits = np.unpackbits(D, axis=1)
    for _ in range(iters):
        lab = np.argmin(_hamming(D, C), axis=1)
        for j in range(k):
            m = lab == j
            if m.any():
                C[j] = np.packbits(bits[m].mean(axis=0) > 0.5)
    return list(C)


def train_vocabulary(descriptors_per_image: list[np.ndarray], k: int = 10, L: int = 4, seed: int = 0) -> str:
    """DBoW2 text vocabulary (``k L scoring=L1 weighting=TF-IDF``, then per node ``parent leaf d0..d31 weight``,
    nodes in breadth-first order) trained on binary ORB descriptors ``(n_i, 32) uint8`` of the images."""
    rng = np.random.default_rng(seed)
    D = np.vstack(descriptors_per_image)
    nodes = [{"parent": -1, "desc": None, "leaf": False, "members": np.arange(len(D)), "depth": 0}]
    queue = [0]
    while queue:
        nid = queue.pop(0)
        node = nodes[nid]
        idx = node["members"]
        if node["depth"] == L or len(idx) == 0:
            node["leaf"] = True
            continue
        centres = list(D[idx]) if len(idx) <= k else _kmajority(D[idx], k, rng)
        lab = np.argmin(_hamming(D[idx], np.array(centres)), axis=1)
        for j, c in enumerate(centres):
            nodes.append({"parent": nid, "desc": c, "leaf": False, "members": idx[lab == j],
                          "depth": node["depth"] + 1})
            queue.append(len(nodes) - 1)
        node["members"] = None
    for node in nodes[1:]:  # a child with no members, or one at depth L, is a word
        if node["members"] is not None and (node["depth"] == L or len(node["members"]) <= 1):
            node["leaf"] = True
    # words: leaves; IDF over the training images
    children = {}
    for i, node in enumerate(nodes[1:], start=1):
        children.setdefault(node["parent"], []).append(i)
    leaf_ids = [i for i, node in enumerate(nodes) if i and node["leaf"]]
    word_of = {nid: w for w, nid in enumerate(leaf_ids)}
    n_docs = np.zeros(len(leaf_ids))
    for desc in descriptors_per_image:
        cur = np.zeros(len(desc), dtype=np.int64)
        while True:
            todo = [i for i in range(len(desc)) if cur[i] in children and not nodes[cur[i]]["leaf"]]
            if not todo:
                break
            for i in todo:
                ch = children[cur[i]]
                cur[i] = ch[int(np.argmin(_hamming(desc[i:i + 1], np.array([nodes[c]["desc"] for c in ch]))[0]))]
        for w in {word_of[c] for c in cur if c in word_of}:
            n_docs[w] += 1
    idf = np.log(len(descriptors_per_image) / np.maximum(n_docs, 1.0))
    lines = [f"{k} {L} 0 0"]
    for i, node in enumerate(nodes[1:], start=1):
        w = idf[word_of[i]] if i in word_of else 0.0
        lines.append(f"{node['parent']} {1 if node['leaf'] else 0} " + " ".join(str(int(b)) for b in node["desc"])
                     + f" {w:.6f}")
    return "\n".join(lines)  # no newline at the end: DBoW2's reader would take an empty last line as a node


def orb_descriptors(paths, n_features: int = 1200) -> list[np.ndarray]:
    import cv2

    orb = cv2.ORB_create(nfeatures=n_features, scaleFactor=1.2, nlevels=8, edgeThreshold=19, fastThreshold=20)
    out = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        _, d = orb.detectAndCompute(img, None)
        if d is not None and len(d):
            out.append(np.asarray(d, dtype=np.uint8))
    return out


# ----------------------------------------------------------------------------- run

def _python() -> str | None:
    py = os.environ.get("BSLAM_ORBSLAM3_PYTHON", "")
    if not py:
        return None
    r = subprocess.run([py, "-c", "import pyorbslam3, cv2, numpy"], capture_output=True, text=True)
    return py if r.returncode == 0 else None


def prepare(run_dir: Path, work: Path, n_frames: int | None, vocab_every: int) -> dict:
    from bslam.datasets.bslam_layout import Sequence
    from bslam.imu import read_imu_csv

    seq = Sequence.open(run_dir / "sequence")
    T01 = seq.T_cam0_cam1
    if T01 is None:
        raise SystemExit(f"{run_dir}/sequence is not a stereo sequence (no rig.json)")
    s1 = seq.camera_sequence(1)
    imu = read_imu_csv(run_dir / "imu" / "imu.csv")
    if imu.T_cam_imu is None:
        raise SystemExit(f"{run_dir}/imu/imu.csv: no sidecar imu.json (where the IMU is)")
    n = len(seq) if n_frames is None else min(n_frames, len(seq))
    paths0 = [seq.frame_path(k) for k in range(n)]
    missing = [p for p in paths0 + [s1.frame_path(k) for k in range(n)] if not p.exists()]
    if missing:
        raise SystemExit(f"{len(missing)} frames missing, first {missing[0]}")
    work.mkdir(parents=True, exist_ok=True)
    fps = 1.0 / float(np.median(np.diff(seq.t_s)))
    (work / "settings.yaml").write_text(orbslam3_settings(seq.camera, s1.camera, T01, imu.T_cam_imu,
                                                          imu.meta["config"], imu.rate_hz, fps))
    (work / "vocabulary.txt").write_text(train_vocabulary(orb_descriptors(paths0[::vocab_every])))
    write_imu_for_orbslam3(work / "imu.csv", imu)
    frames = [[float(seq.t_s[k]), str(paths0[k]), str(s1.frame_path(k))] for k in range(n)]
    return {"seq": seq, "n": n, "frames": frames, "T_cam_imu": imu.T_cam_imu}


def write_imu_for_orbslam3(path: Path, imu) -> Path:
    """The child's IMU file: ``t gyro(3) accel(3)`` per sample, on the frames' clock (``t_imu - time_offset_s``)."""
    np.savetxt(path, np.column_stack([imu.t_s - imu.time_offset_s, imu.gyro_radps, imu.accel_mps2]), delimiter=",",
               fmt="%.9f")
    return path


def write_ideal_imu(run_dir: Path, work: Path) -> Path:
    """``work/imu_ideal.csv``: the run's IMU without any error (same motion, mounting, clock and rate), simulated
    the way ``bslam run`` did (the run folder's ``config.toml``: its trajectory generator's analytic motion and
    the IMU's kinematics setting), on the frames' clock. It tells what ORB-SLAM3 does with perfect inertial data,
    so a difference to the noisy IMU is the noise model's and no difference is the data's or ORB-SLAM3's."""
    from bslam.datasets.bslam_layout import Sequence
    from bslam.experiment.config import load_experiment
    from bslam.experiment.steps.imu import imu_model, imu_trajectory
    from bslam.imu import simulate_imu

    cfg = load_experiment(run_dir / "config.toml")
    model = imu_model(cfg.imu, str(run_dir / "config.toml")).ideal()
    gt = Sequence.open(run_dir / "sequence").ground_truth
    imu = simulate_imu(imu_trajectory(gt, cfg.trajectory), model, rng=np.random.default_rng(0), method=cfg.imu.kinematics)
    return write_imu_for_orbslam3(work / "imu_ideal.csv", imu)


def run_mode(py: str, work: Path, prep: dict, sensor: str, imu_csv: Path | None = None, tag: str = "") -> dict:
    name = sensor + tag
    job = {"vocabulary": str(work / "vocabulary.txt"), "settings": str(work / "settings.yaml"), "sensor": sensor,
           "frames": prep["frames"], "imu_csv": str(imu_csv or work / "imu.csv"), "out": str(work / f"{name}.json")}
    (work / f"{name}_job.json").write_text(json.dumps(job))
    r = subprocess.run([py, str(CHILD), str(work / f"{name}_job.json")], capture_output=True, text=True)
    (work / f"{name}.log").write_text(r.stdout + r.stderr)
    if r.returncode != 0:
        return {"sensor": sensor, "error": f"exit {r.returncode}: {(r.stdout + r.stderr)[-400:]}"}
    return {"sensor": sensor, **json.loads((work / f"{name}.json").read_text())}


def _final_trajectory(path: Path):
    """ORB-SLAM3's ``SaveTrajectoryEuRoC`` file: ``t[ns] tx ty tz qx qy qz qw`` per tracked frame."""
    from bslam.trajectory import Trajectory

    a = np.loadtxt(path, ndmin=2)
    return Trajectory(a[:, 0] / 1e9, geo.poses_from_translation_quat_xyzw(a[:, 1:4], a[:, 4:8]), name="orbslam3")


def evaluate(res: dict, seq, T_cam_imu, inertial: bool) -> dict:
    """Counts from the per-frame results; ATE of ORB-SLAM3's final trajectory (the IMU's poses in the inertial
    modes, camera 0's otherwise) against the matching ground truth."""
    from bslam.eval.metrics import ate
    from bslam.trajectory import Trajectory

    rows = res["frames"]
    out = {"frames": len(rows), "valid": sum(r["pose_valid"] for r in rows)}
    inits = [r["t_s"] for r in rows if r["imu_initialized"]]
    out["imu_init_s"] = inits[0] if inits else None
    first = [r["t_s"] for r in rows if r["pose_valid"]]
    out["first_pose_s"] = first[0] if first else None
    final = Path(res["final"])
    if final.is_file() and final.stat().st_size > 0:
        est = _final_trajectory(final)
        gt = seq.ground_truth
        if inertial:
            gt = Trajectory(gt.t_s, gt.T_world_cam @ T_cam_imu, name="ground_truth_imu")
        if len(est) >= 3:
            se3 = ate(gt, est, align="se3")
            sim3 = ate(gt, est, align="sim3")
            span = (gt.t_s >= se3.t_s[0] - 1e-6) & (gt.t_s <= se3.t_s[-1] + 1e-6)
            steps = np.linalg.norm(np.diff(gt.positions[span], axis=0), axis=1)
            out.update(ate_se3_m=se3.trans.rmse, rot_deg=se3.rot.rmse, scale=sim3.alignment.scale, n_final=len(est),
                       length_m=float(steps.sum()))
    out["wall_s"] = res.get("wall_s")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--frames", type=int, default=None, help="the first N frames (default all)")
    ap.add_argument("--modes", nargs="+", default=["IMU_STEREO", "STEREO"])
    ap.add_argument("--vocab-every", type=int, default=4)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--repeat", type=int, default=1, help="runs per mode (ORB-SLAM3 is multi-threaded and "
                    "not deterministic)")
    ap.add_argument("--ideal-imu", action="store_true", help="also run the inertial modes on the run's IMU "
                    "without errors (write_ideal_imu)")
    a = ap.parse_args(argv)
    if a.repeat < 1:
        ap.error(f"--repeat must be >= 1, got {a.repeat}")
    py = _python()
    if py is None:
        print("vio: skipped: no ORB-SLAM3 (set BSLAM_ORBSLAM3_PYTHON to a Python with pyorbslam3, numpy and "
              "opencv-python-headless, e.g. a venv made with `pip install pyorbslam3 opencv-python-headless`)")
        return 0
    work = a.work or Path(tempfile.mkdtemp(prefix="bslam_vio_"))
    prep = prepare(a.run_dir, work, a.frames, a.vocab_every)
    print(f"vio: {prep['n']} frames of {a.run_dir}, work folder {work}")
    print("| mode | frames | valid | first pose at [s] | IMU initialised at [s] | final poses | over [m] | "
          "ATE SE(3) [m] | rot [deg] | Sim(3) scale | wall [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    failed = False
    jobs = [(m, None, "") for m in a.modes]
    if a.ideal_imu:
        ideal = write_ideal_imu(a.run_dir, work)
        jobs += [(m, ideal, "_ideal_imu") for m in a.modes if m.startswith("IMU")]
    jobs = [(m, csv, tag + (f"_run{i + 1}" if a.repeat > 1 else "")) for m, csv, tag in jobs for i in range(a.repeat)]
    for mode, csv, tag in jobs:
        res = run_mode(py, work, prep, mode, csv, tag)
        label = mode + (" " + tag.strip("_").replace("_", " ") if tag else "")
        if "error" in res:
            failed = True
            print(f"| {label} | FAILED: {res['error']} |")
            continue
        e = evaluate(res, prep["seq"], prep["T_cam_imu"], mode.startswith("IMU"))
        init = "-" if mode == "STEREO" else ("never" if e["imu_init_s"] is None else f"{e['imu_init_s']:.2f}")
        ate_s = f"{e['ate_se3_m']:.3f}" if "ate_se3_m" in e else "-"
        sc = f"{e['scale']:.4f}" if "scale" in e else "-"
        rot = f"{e['rot_deg']:.2f}" if "rot_deg" in e else "-"
        fp = "-" if e["first_pose_s"] is None else f"{e['first_pose_s']:.2f}"
        nf = e.get("n_final", 0)
        ln = f"{e['length_m']:.1f}" if "length_m" in e else "-"
        print(f"| {label} | {e['frames']} | {e['valid']} | {fp} | {init} | {nf} | {ln} | {ate_s} | {rot} | {sc} | "
              f"{e['wall_s']:.1f} |")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
