"""Throughput of the paper's KF: ``python benchmarks/fusion.py [--frames 10000 --runs 100]``.

Prints one table, all measured in this one run on the same data (a 10,000-frame loop at 25 fps,
GPS x, y every frame, VO velocity every frame: two updates per frame):

* single run: ``paper_kf`` (filterpy, with bookkeeping), ``paper_kf_numpy`` (batched numpy KF,
  batch of one), and a *plain per-step filterpy loop* (``predict``/``update`` only, no records);
* Monte Carlo of ``--runs`` runs (independent GNSS noise, simulation included): the vectorised
  :func:`bslam.fusion.montecarlo.monte_carlo` vs the plain filterpy loop run once per run (timed on
  ``--baseline-runs`` runs and scaled, since it is linear in the number of runs).

Throughput is in frames per second (one frame = predict + its updates) of CPU time of this
process (``time.process_time``, less disturbed than wall time on a shared machine; wall seconds are
shown too); the last column is the ratio to the plain filterpy loop. The first numba call compiles
(cached on disk afterwards); a warm-up run is done before timing. Target: 100 runs x 10,000 frames
in a few seconds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _setup(n_frames: int):
    from bslam.fusion import FusionInputs, synthetic_vo
    from bslam.gnss import GnssConfig, simulate_gnss
    from bslam.trajectory import loop

    gt = loop([[0, 0], [120, 0], [120, 80], [0, 80]], n_frames=n_frames)
    cfg = GnssConfig(sigma_h_m=1.0, sigma_v_m=1.0)
    fixes = simulate_gnss(gt, cfg, rng=np.random.default_rng(0))
    T, _ = synthetic_vo(gt, scale=0.5, scale_drift_per_m=0.002, noise_pos_m=0.02, rng=np.random.default_rng(1))
    return gt, cfg, FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T, gt=gt)


class _Clock:
    """Wall and CPU seconds of a block."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.w, time.process_time() - self.c


def _plain_filterpy(inputs, case) -> _Clock:
    """Minimal filterpy loop (no records)."""
    from filterpy.kalman import KalmanFilter

    from bslam.fusion.paper_kf import (
        build_measurements,
        initial_state,
        process_noise,
        resolve_params,
        transition_matrix,
    )

    p = resolve_params(case.params)
    meas, _ = build_measurements(inputs, case, p)
    x0, P0 = initial_state(inputs, case, p)
    T = 1 / inputs.fps
    zs = [(m.H, m.z[:, :, None], m.R, m.mask) for m in meas]
    with _Clock() as c:
        kf = KalmanFilter(dim_x=6, dim_z=2)
        kf.F, kf.Q = transition_matrix(T), process_noise(T, p["sv"], p["process_noise"])
        kf.x, kf.P = x0.reshape(6, 1).copy(), P0.copy()
        for k in range(inputs.n_frames):
            if k:
                kf.predict()
            for H, z, R, mask in zs:
                if mask[k]:
                    kf.update(z[k], R=R[k], H=H)
    return c


def _best(fn, repeat=2) -> _Clock:
    best = None
    for _ in range(repeat):
        with _Clock() as c:
            fn()
        if best is None or c.cpu < best.cpu:
            best = c
    return best


def run_benchmark(n_frames: int = 10000, n_runs: int = 100, baseline_runs: int = 2) -> list[tuple]:
    from bslam.fusion import run_case
    from bslam.fusion.cases import paper_case
    from bslam.fusion.montecarlo import gnss_run_seeds, monte_carlo
    from bslam.gnss import simulate_gnss

    gt, cfg, inputs = _setup(n_frames)
    case = paper_case("vo-velocity")
    monte_carlo(inputs, case, cfg, n_runs=2, seed=0)  # warm-up: numba compile / cache load
    rows = []
    plain = min((_plain_filterpy(inputs, case) for _ in range(2)), key=lambda c: c.cpu)
    rows.append(("single run: plain filterpy loop", 1, plain))
    rows.append(("single run: paper_kf (filterpy + records)", 1, _best(lambda: run_case(case, inputs))))
    rows.append(("single run: paper_kf_numpy (batched KF, B=1)", 1,
                 _best(lambda: run_case(case.replace(method="paper_kf_numpy"), inputs))))
    rows.append(("Monte Carlo: vectorised monte_carlo (GNSS simulation included)", n_runs,
                 _best(lambda: monte_carlo(inputs, case, cfg, n_runs=n_runs, seed=0), repeat=1)))
    # the baseline: a plain filterpy loop once per run (each with its own GNSS draw), scaled to n_runs
    with _Clock() as c:
        for g in gnss_run_seeds(0, baseline_runs):
            _plain_filterpy(inputs.replace(gnss=simulate_gnss(gt, cfg, rng=g)), case)
    c.wall, c.cpu = c.wall * n_runs / baseline_runs, c.cpu * n_runs / baseline_runs
    rows.append((f"Monte Carlo: plain filterpy loop per run (scaled from {baseline_runs} runs)", n_runs, c))
    base = n_frames / plain.cpu
    return [(name, r, n_frames, c.wall, c.cpu, r * n_frames / c.cpu, r * n_frames / c.cpu / base)
            for name, r, c in rows]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--baseline-runs", type=int, default=2)
    a = ap.parse_args(argv)
    rows = run_benchmark(a.frames, a.runs, a.baseline_runs)
    from bslam.fusion.cases import format_table

    print(format_table(["what", "runs", "frames", "wall_s", "cpu_s", "frames/s (cpu)", "x plain filterpy"],
                       [[n, r, f, f"{w:.3f}", f"{c:.3f}", f"{fps:,.0f}", f"{ratio:.1f}"]
                        for n, r, f, w, c, fps, ratio in rows]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
