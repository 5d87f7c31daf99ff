"""The registered fusion method ``"aware_ekf"``: the scale- and alignment-aware EKF on a fusion case.

The filter itself is :mod:`bslam.fusion.aware_filter` (filter object and loop) over the models of
:mod:`bslam.fusion.aware_model` (state layout, settings, process and measurement models, with the
equations); its inputs come from :func:`bslam.fusion.inputs.fusion_arrays`. This module turns a
:class:`~bslam.fusion.base.FusionCase` into settings (:func:`config_from_params`), prepares a run's
priors (:meth:`AwareEKFMethod.prepare`) and wraps the filter's output as a
:class:`~bslam.fusion.base.FusionResult` (:func:`to_fusion_result`). Its RTS smoother is registered by
:mod:`bslam.fusion.smoother` (``"aware_ekf_rts"``), which uses this module, never the reverse.
"""

from __future__ import annotations

import dataclasses
from dataclasses import replace

import numpy as np

from bslam.errors import FusionError
from bslam.fusion.aware_filter import AwareEKFResult, run_aware_ekf
from bslam.fusion.aware_model import AwareEKFConfig, state_names, velocity_jacobian
from bslam.fusion.base import FusionResult, UpdateRecorder, check_method_params, register_method
from bslam.fusion.inputs import fusion_arrays, widen_heading_prior
from bslam.fusion.robust import GatePolicy

__all__ = [
    "ORIENTATION_KEYS",
    "config_from_params",
    "initial_scale_prior",
    "start_off_outlier",
    "to_fusion_result",
    "AwareEKFMethod",
]


#: VO measurements the gate may refuse in a row before the next is used (inflated; re-acquisition after a lock-out):
#: 10 frames = 0.4 s at 25 fps, longer than a bad-keyframe burst, short against a turn
VO_MAX_REJECTS = 10

_CONFIG_KEYS = {f.name for f in dataclasses.fields(AwareEKFConfig)} - {"gnss_axes", "vo_measurement", "gate", "gate_vo"}
#: keys of every VO-frame filter (read by :func:`bslam.fusion.inputs.fusion_arrays`): see :func:`bslam.fusion.inputs.with_initial_orientation`
ORIENTATION_KEYS = {"orientation0", "orientation0_min_dist_m"}
_EXTRA_KEYS = {"sigma_gps_m", "gate", "gate_prob", "gate_max_rejects", "gate_vo", "gate_vo_prob", "gate_vo_max_rejects"} | ORIENTATION_KEYS


def config_from_params(params, gps: str = "xyz", vo: str = "velocity") -> tuple[AwareEKFConfig, float | None]:
    """:class:`AwareEKFConfig` from a case's ``params`` dict; returns ``(config, sigma_gps_m or None)``.

    Keys: every :class:`AwareEKFConfig` field except ``gnss_axes``/``vo_measurement`` (taken from the
    case's ``gps`` and ``vo``), plus ``sigma_gps_m`` (None: the fixes' reported covariance), ``gate``
    (``"none"``/``"reject"``/``"inflate"``), ``gate_prob``, ``gate_max_rejects``, ``gate_vo``, ``gate_vo_prob``, ``gate_vo_max_rejects`` (default
    :data:`VO_MAX_REJECTS`: VO measurements refused in a row before re-acquisition, 0 = never),
    ``orientation0`` / ``orientation0_min_dist_m`` (read by :func:`~bslam.fusion.inputs.fusion_arrays`). ``scale0 = "gnss"``: the
    initial VO scale from the first VO+GNSS fit (:func:`initial_scale_prior`).
    """
    params = check_method_params("aware_ekf", params, _CONFIG_KEYS | _EXTRA_KEYS, gps=gps,
                                 gps_allowed=("xy", "xyz"), vo=vo, vo_allowed=("velocity", "position"))
    kw = {k: v for k, v in params.items() if k in _CONFIG_KEYS}
    if kw.get("scale0") == "gnss":  # set per run from the first VO+GNSS fit (initial_scale_prior)
        del kw["scale0"]
    for k in ("p0", "v0", "rot0_deg"):
        if isinstance(kw.get(k), list):
            kw[k] = tuple(kw[k])
    gate = params.get("gate", "none")
    if gate != "none":
        kw["gate"] = GatePolicy(gate, float(params.get("gate_prob", 0.999)), int(params.get("gate_max_rejects", 5)))
    gate_vo = params.get("gate_vo", "none")
    if gate_vo != "none":
        kw["gate_vo"] = GatePolicy(gate_vo, float(params.get("gate_vo_prob", 0.9999)),
                                   int(params.get("gate_vo_max_rejects", VO_MAX_REJECTS)))
    sg = params.get("sigma_gps_m")
    return AwareEKFConfig(gnss_axes=gps, vo_measurement=vo, **kw), (None if sg is None else float(sg))


def initial_scale_prior(config, orientation0: dict, params):
    """``config`` with ``scale0`` and ``sigma_lam0`` from the first VO+GNSS fit (``orientation0["vo_units_per_m"]``
    and ``["sigma_log_scale"]``, :func:`bslam.fusion.inputs.initial_vo_orientation`) when ``params["scale0"]`` is
    ``"gnss"`` and the fit has a scale; else unchanged (the default scale prior, 1 with log-std ``sigma_lam0``)."""
    o = orientation0 or {}
    if (params or {}).get("scale0") != "gnss" or not o.get("vo_units_per_m"):
        return config
    return replace(config, scale0=float(o["vo_units_per_m"]), sigma_lam0=float(o["sigma_log_scale"]))


def start_off_outlier(arrays: dict, config: AwareEKFConfig, gnss_cov):
    """``(arrays, config)`` for a start away from a frame-0 fix that the first VO+GNSS fit left out as an outlier.

    With ``p0 = None`` the filter starts at the frame-0 fix with its reported covariance. Where the first VO+GNSS
    fit (:func:`bslam.fusion.inputs.initial_vo_orientation`, whose stretch the heading and scale priors come from
    already) starts at frame 0 and left that fix out (``orientation0["first_fix_outlier"]``, a multipath fix
    off the fitted track by more than 3.7 sigma_h), the start is the fitted track's position there instead
    (``first_fit_enu``), with ``sigma_p0`` the fix's reported std (the largest axis; conservative: the fit over
    the stretch knows it better), and the fix is not used (NaN in the returned ``gnss_pos``). Otherwise both are
    returned unchanged. A start at a 22-35 m multipath fix stated to 2 m used to cost the filter 5-25 frames
    (gated: the five good fixes it refused before re-acquiring; ungated: the error taken up by the scale).

    ``gnss_cov``: the fixes' covariances ``(N,3,3)`` [m^2] or a scalar std [m] (``sigma_gps_m``), as the filter
    gets them.
    """
    o = arrays.get("orientation0") or {}
    g = arrays["gnss_pos"]
    if config.p0 is not None or not o.get("first_fix_outlier") or o["frames"][0] != 0 or not np.all(np.isfinite(g[0])):
        return arrays, config
    c = np.asarray(gnss_cov, dtype=np.float64)
    sig = float(c) if c.ndim == 0 else float(np.sqrt(np.max(np.diagonal(c[0]))))
    g = np.array(g)
    g[0] = np.nan  # the outlier is not used
    return {**arrays, "gnss_pos": g}, replace(config, p0=tuple(o["first_fit_enu"]), sigma_p0=sig)


def to_fusion_result(res: AwareEKFResult, method: str = "aware_ekf", case_name: str = "", extras=None):
    """Wrap a single-run :class:`AwareEKFResult` as a :class:`~bslam.fusion.base.FusionResult`.

    ``extras``: ``scale`` (N,) [VO units/m], ``scale_std_rel`` (N,) (std of log-scale), ``yaw_deg`` (N,),
    ``rot_std_deg`` (N, n_rot), ``R_world_vo`` (3,3) final, ``scale_final``, ``yaw_final_deg`` (floats).
    """
    if res.batched:
        raise FusionError("to_fusion_result: needs a single (unbatched) run")
    lay = res.layout
    Jv = velocity_jacobian(res.x, lay, res.R0)
    vcov = Jv @ res.P @ np.swapaxes(Jv, -1, -2)
    rec = UpdateRecorder()
    nu_g, S_g = res.innovations["gps"]
    for k in np.nonzero(np.isfinite(res.nis_gnss))[0]:
        rec.add("gps", int(k), float(res.t_s[k]), nu_g[k], S_g[k], accepted=bool(res.gnss_used[k]),
                nis=float(res.nis_gnss[k]))
    nu_v, S_v, acc_v = res.innovations["vo"]
    name = "vo_velocity" if res.config.vo_measurement == "velocity" else "vo_position"
    for k in np.nonzero(np.isfinite(res.nis_vo))[0]:
        rec.add(name, int(k), float(res.t_s[k]), nu_v[k], S_v[k], accepted=bool(acc_v[k]), nis=float(res.nis_vo[k]))
    ex = {
        "scale": res.scale, "scale_std_rel": res.log_scale_std, "yaw_deg": res.yaw_deg,
        "rot_std_deg": res.rot_std_deg, "R_world_vo": res.R_world_vo()[-1],
        "scale_final": float(res.scale[-1]), "yaw_final_deg": float(res.yaw_deg[-1]),
        "time_per_step_s": float(res.time_per_step_s),
        "gps_rejected": int(np.sum(res.gnss_rejected)),
    }
    ex.update(extras or {})
    return FusionResult(
        t_s=np.array(res.t_s), state=np.array(res.x), covariance=np.array(res.P), state_names=state_names(lay),
        positions_world=np.array(res.positions), position_covariance=np.array(res.position_cov),
        velocities_world=res.velocities, velocity_covariance=vcov, updates=rec.finish(), method=method,
        case=case_name, extras=ex, meta={"config": _jsonable_config(res.config), **res.meta},
    )


def _jsonable_config(cfg: AwareEKFConfig) -> dict:
    d = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        d[f.name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
    return d


class AwareEKFMethod:
    """Registered method ``"aware_ekf"`` (case ``vo`` = ``"velocity"`` or ``"position"``, ``gps`` = xy/xyz).

    ``case.params`` see :func:`config_from_params`. ``case.initialized`` starts position and velocity
    from ground truth. The GNSS noise is the fixes' reported covariance unless ``sigma_gps_m`` is given.
    """

    def __init__(self, case):
        self.case = case
        self.config, self.sigma_gps = config_from_params(case.params, case.gps, case.vo)

    def prepare(self, inputs) -> tuple[dict, AwareEKFConfig, object]:
        """What :func:`~bslam.fusion.aware_filter.run_aware_ekf` gets for ``inputs``: the arrays
        (:func:`~bslam.fusion.inputs.fusion_arrays`), this run's config
        (heading and scale priors from the first VO+GNSS fit, the ground-truth start when ``initialized``) and
        the GNSS noise (the fixes' covariance, or ``sigma_gps_m``)."""
        a = fusion_arrays(inputs, self.case)
        cfg = widen_heading_prior(self.config, a["orientation0"], "sigma_rot0_deg")
        cfg = initial_scale_prior(cfg, a["orientation0"], self.case.params)
        cov = a["gnss_cov"] if self.sigma_gps is None else self.sigma_gps
        if self.case.initialized:
            if inputs.gt is None:
                raise FusionError(f"case {self.case.name!r} is 'initialized' but no ground truth was given")
            cfg = replace(cfg, p0=tuple(inputs.gt_positions[0]), v0=tuple(inputs.gt_velocities[0]))
        else:
            a, cfg = start_off_outlier(a, cfg, cov)
        return a, cfg, cov

    def forward(self, inputs, keep_steps: bool = False) -> tuple[AwareEKFResult, dict]:
        """The filter over ``inputs`` (:meth:`prepare`, :func:`~bslam.fusion.aware_filter.run_aware_ekf`): the
        filter's result and the arrays it ran on; ``keep_steps`` for a smoother."""
        a, cfg, cov = self.prepare(inputs)
        res = run_aware_ekf(a["t_s"], a["vo_pos"], a["gnss_pos"], cov, R0=a["R0"], config=cfg, keep_steps=keep_steps,
                            segment=a["segment"])
        return res, a

    def finish(self, inputs, res: AwareEKFResult, arrays: dict, method: str = "aware_ekf") -> FusionResult:
        """``res`` (from :meth:`forward`, smoothed or not) as a :class:`~bslam.fusion.base.FusionResult` named ``method``;
        ``R_world_vo`` is that of the last segment's VO frame."""
        out = to_fusion_result(res, method, self.case.name)
        out.extras["R_world_vo"] = out.extras["R_world_vo"] @ arrays["R_world_vo_prior"]  # last segment's VO frame
        out.extras["vo_restarts"] = int(inputs.n_vo_restarts)
        out.meta["orientation0"] = arrays["orientation0"]
        return out

    def run(self, inputs) -> FusionResult:
        res, a = self.forward(inputs)
        return self.finish(inputs, res, a)


register_method("aware_ekf", AwareEKFMethod)
