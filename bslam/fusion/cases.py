"""The paper's five fusion test cases as named presets, runners and tables.

=====================  ===================================================================
name                   what (the paper's section 5)
=====================  ===================================================================
``gps``                (1) GPS position only
``vo-position``        (2) GPS + raw VO position (placed by the first camera, not scaled)
``vo-aligned``         (3) GPS + VO position aligned to ground truth (Umeyama similarity)
``vo-velocity``        (4) GPS position + VO velocity (finite differences, rotated, not scaled)
``gps-period-sweep``   (5) GPS period swept from 1 frame (1/25 s) to 50 frames (2 s): RMSE per
                       axis vs period (:func:`gps_period_sweep`), on case (4) by default
=====================  ===================================================================

All use the paper's defaults (:data:`bslam.fusion.paper_kf.PAPER_DEFAULTS`): x0 = 0 (``initialized``
starts from ground truth), sigma_GPS 1 m on x, y; sigma_DSO 5; sigma_x0 0.02 m; sigma_v0 0.4 m/s;
sv 0.2; GPS every frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bslam.errors import ConfigError
from bslam.fusion.base import FusionCase, FusionInputs, FusionResult, run_case

__all__ = [
    "PAPER_CASES",
    "CASE_NAMES",
    "SWEEP_PERIODS_FRAMES",
    "paper_case",
    "run_paper_cases",
    "SweepRow",
    "gps_period_sweep",
    "format_table",
    "rmse_table",
    "sweep_table",
]

PAPER_CASES: dict[str, FusionCase] = {
    "gps": FusionCase("gps", vo="none", description="(1) GPS position only"),
    "vo-position": FusionCase("vo-position", vo="position", description="(2) GPS + raw VO position"),
    "vo-aligned": FusionCase("vo-aligned", vo="aligned", description="(3) GPS + aligned VO position"),
    "vo-velocity": FusionCase("vo-velocity", vo="velocity", description="(4) GPS position + VO velocity"),
}
#: Case names accepted by :func:`paper_case` (the sweep is :func:`gps_period_sweep`).
CASE_NAMES = tuple(PAPER_CASES) + ("gps-period-sweep",)
#: The GPS periods of case (5) [frames]: 1 frame (1/25 s) to 50 frames (2 s).
SWEEP_PERIODS_FRAMES = (1, 2, 5, 10, 25, 50)


def paper_case(name: str, *, gps_period_frames: int | None = None, initialized: bool = False,
               method: str = "paper_kf", gps: str | None = None, **params) -> FusionCase:
    """The preset ``name`` with optional changes; ``params`` are merged into the method parameters.

    The case name gets ``"@<N>f"`` appended when the GPS period differs from 1 and ``"+init"``
    when initialized, so results stay distinguishable.
    """
    if name not in PAPER_CASES:
        raise ConfigError(f"unknown paper case {name!r}; known: {list(PAPER_CASES)} (and gps-period-sweep)")
    c = PAPER_CASES[name]
    changes: dict = {"method": method, "initialized": bool(initialized)}
    label = name
    if gps_period_frames is not None:
        changes["gps_period_frames"] = int(gps_period_frames)
        if int(gps_period_frames) != 1:
            label += f"@{int(gps_period_frames)}f"
    if gps is not None:
        changes["gps"] = gps
    if initialized:
        label += "+init"
    changes["name"] = label
    if params:
        changes["params"] = params
    return c.replace(**changes)


def run_paper_cases(inputs: FusionInputs, names=tuple(PAPER_CASES), **case_kwargs) -> dict[str, FusionResult]:
    """Run the named presets (default the four single-run cases) on ``inputs``: ``{name: result}``."""
    return {n: run_case(paper_case(n, **case_kwargs), inputs) for n in names}


@dataclass(frozen=True)
class SweepRow:
    """One row of the GPS period sweep: RMSE per axis [m] over all frames (and runs)."""

    base: str
    period_frames: int
    period_s: float
    rmse_x: float
    rmse_y: float
    rmse_z: float
    n_runs: int

    @property
    def rmse_xy(self) -> float:
        return float(np.hypot(self.rmse_x, self.rmse_y))


def gps_period_sweep(inputs: FusionInputs, periods=SWEEP_PERIODS_FRAMES, base: str = "vo-velocity", *,
                     gnss_config=None, n_runs: int = 0, seed: int = 0, **case_kwargs) -> list[SweepRow]:
    """Case (5): RMSE per axis vs GPS period.

    With ``n_runs = 0`` each period is one filter run on ``inputs.gnss`` (decimated to every N-th
    frame). With ``n_runs > 0`` each period is a Monte Carlo of ``n_runs`` runs with fixes simulated
    by ``gnss_config`` (the same seeds for every period), and the RMSE is over all runs and frames.
    """
    from bslam.fusion.montecarlo import monte_carlo

    rows = []
    for per in periods:
        case = paper_case(base, gps_period_frames=int(per), **case_kwargs)
        if n_runs:
            if gnss_config is None:
                raise ConfigError("gps_period_sweep: gnss_config is required with n_runs > 0")
            r = monte_carlo(inputs, case, gnss_config, n_runs=n_runs, seed=seed).rmse_overall
        else:
            r = run_case(case, inputs).rmse(inputs)
        rows.append(SweepRow(base, int(per), float(per) / inputs.fps, float(r[0]), float(r[1]), float(r[2]),
                             int(n_runs) or 1))
    return rows


def format_table(header, rows) -> str:
    """A plain-text table (columns padded; numbers as given)."""
    cells = [[str(h) for h in header]] + [[str(c) for c in r] for r in rows]
    w = [max(len(r[j]) for r in cells) for j in range(len(header))]
    lines = ["  ".join(c.rjust(w[j]) if j else c.ljust(w[j]) for j, c in enumerate(r)) for r in cells]
    lines.insert(1, "  ".join("-" * x for x in w))
    return "\n".join(lines)


def rmse_table(results: dict[str, FusionResult], inputs: FusionInputs) -> str:
    """RMSE per axis over all frames, error at the last frame, for a dict of results."""
    rows = []
    for name, res in results.items():
        m = res.metrics(inputs)
        r = m["rmse_m"]
        fe = m["final_error_m"]
        rows.append([name, f"{r['x']:.3f}", f"{r['y']:.3f}", f"{r['z']:.3f}", f"{m['rmse_xy_m']:.3f}",
                     f"{np.hypot(fe['x'], fe['y']):.3f}"])
    return format_table(["case", "rmse_x_m", "rmse_y_m", "rmse_z_m", "rmse_xy_m", "final_err_xy_m"], rows)


def sweep_table(rows: list[SweepRow]) -> str:
    return format_table(
        ["base", "period_frames", "period_s", "rmse_x_m", "rmse_y_m", "rmse_z_m", "rmse_xy_m", "runs"],
        [[r.base, r.period_frames, f"{r.period_s:.2f}", f"{r.rmse_x:.3f}", f"{r.rmse_y:.3f}", f"{r.rmse_z:.3f}",
          f"{r.rmse_xy:.3f}", r.n_runs] for r in rows],
    )
