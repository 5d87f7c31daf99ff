"""The one settings object of the built-in DSO, with presets.

``DSOSettings.preset("default")`` ~2000 active points at full resolution;
``DSOSettings.preset("fast")`` ~800 points at reduced resolution (424x320 for a 640x480 input,
like upstream's preset 2). Every field is documented below; ``replace(**kw)`` returns a copy
with changes and raises :class:`~bslam.errors.ConfigError` for unknown names.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from bslam.errors import ConfigError

__all__ = ["DSOSettings", "PRESETS"]


@dataclass(frozen=True)
class DSOSettings:
    """Parameters of the built-in direct sparse odometry.

    Image / pyramid
    ---------------
    work_width, work_height : processing size [px]; 0 = input size. Larger inputs are resized
        with area averaging and the intrinsics scaled accordingly (smaller inputs are used as is).
    pyramid_levels : number of pyramid levels (2x2 averaging per level), capped so that the
        coarsest level is at least ~20 px high.
    prefilter_sigma : Gaussian pre-filter [px] of every input image against pixel noise; 0 = none,
        negative = automatic (``0.5 * sigma_n / noise_reference_rmse`` px, at most 1.2 px, from the
        image noise estimate ``sigma_n`` of the first frame; none for clean images).

    Points
    ------
    n_points : desired number of active points in the window (paper: 2000).
    candidates_per_kf : candidate (immature) points selected per new keyframe.
    grad_threshold : ``g_th`` added to the block-median gradient magnitude (region-adaptive
        threshold ``(median_block + g_th)^2`` on ``|∇I|^2``, 32x32 px blocks).
    coarse_threshold_factor : threshold factor per coarser level when a cell has no pixel.
    gradient_weight_c : ``c`` of the gradient-dependent weight ``w_p = c^2 / (c^2 + |∇I|^2)``.

    Photometric error
    -----------------
    huber : Huber threshold ``k`` [grey levels] of the residual norm.
    outlier_energy : a residual block (point x target, 8 pixels) whose mean energy per pixel
        exceeds ``outlier_energy^2`` is an outlier (tracking) / dropped (window BA).
    brightness : ``"free"`` - affine brightness ``(a, b)`` estimated per frame (weak priors
        ``affine_prior_a/b``); ``"fixed"`` - ``a = b = 0`` enforced by the strong priors
        ``fixed_prior_a/b`` (photometrically calibrated input: exposure times + response known);
        ``"auto"`` - fixed while exposure times are given and either the inverse response is known
        or the exposure has not changed, free otherwise. (With noisy images a free gain is biased
        towards lower contrast - regression dilution - and drifts from keyframe to keyframe.)
    affine_prior_a, affine_prior_b : weights of the weak priors ``w a^2``, ``w b^2`` (free mode).
    fixed_prior_a, fixed_prior_b : weights of the strong priors (fixed mode).

    Tracking
    --------
    track_iters : LM iterations per pyramid level.
    track_fail_rmse : tracking is declared lost when the final RMSE [grey levels] exceeds this.
    track_fail_inlier_fraction : ... or when fewer than this fraction of visible points are inliers.
    track_max_brightness_change : ... or when ``|log A|`` of the relative affine gain exceeds this.
    track_min_contrast : ... or when the texture the points show in the new frame, ``A`` times the
        median contrast (std over the pattern) of the reference points [grey levels], is below this:
        a (nearly) black or flat frame constrains no pose. With exposure times a black frame is exactly
        what a tiny exposure predicts (``A ~ t_new / t_ref``), so its photometric error is ~0 whatever
        the pose; this check makes it LOST.
    rmse_hypothesis_factor : alternative motion hypotheses are tried when the constant-motion
        result's RMSE exceeds this factor times the RMSE of the previous frame.

    Keyframes
    ---------
    kf_flow_weight, kf_flow_t_weight, kf_brightness_weight : weights of the keyframe score
        ``w_f sqrt(f) + w_ft sqrt(f_t) + w_a |a|``, flows in px normalised by ``(W+H)`` (paper
        sec. 3.3); a new keyframe when the score exceeds 1.
    kf_max_interval : force a keyframe after this many frames.
    kf_rmse_factor : force a keyframe when the RMSE exceeds this factor times the RMSE of the
        first frame tracked against the current keyframe.
    window_size : keyframes in the optimisation window (paper: 7).
    kf_min_points_fraction : a keyframe (other than the newest) leaves the window when fewer of its
        active points project into the new keyframe than this fraction of the points ever activated in
        it (paper sec. 3.3: 5 %, of points that include immature ones). Measured (issue 27; see
        ``Window.choose_marginalization``) on a turning loop (city_loop, 640x480, 200 frames): 0.05 ATE
        19 mm, 0.1 7.7 mm, 0.2 5.5 mm, 0.3 4.8 mm (before, the fraction was of the points still hosted:
        37 mm); on the demo route (424x320, 300 frames, 4 sampler seeds) mean 18.5 / 17.1 / 20.9 mm
        for 0.1 / 0.2 / 0.3 (before: 31.6 mm).

    Window optimisation
    -------------------
    ba_iters : LM iterations of the windowed bundle adjustment per new keyframe.
    ba_stop_rejections : trial steps rejected in a row, after a step was accepted, that end the window
        optimisation (0: none do; every one of ``ba_iters`` is tried). Where a step was accepted the fit is
        near its minimum: on three loops of issue 27 (fast frames) the 6 steps went "accept, accept, then four
        rejections" on 136 of 151 keyframes, and only 2 had a step accepted after a rejection that followed
        an accepted one (the demo's frames: 3 of 92). The rejected trials are undone, so stopping at the first
        changes no pose but on those few; it takes a quarter of the window's energy evaluations away
        (venice_loop: 517 -> 374 evaluations over 52 keyframes).
    first_kf_prior : weight of the prior fixing the first keyframe (gauge).
    marginalize_points : points leaving the window (out of view of the newest keyframe, or hosted
        by a dropped keyframe) go into the prior by Schur complement; False (default) drops them.
        Only inliers observed in at least ``marg_min_obs`` other keyframes are marginalised; weaker
        ones are dropped. Off by default: without first-estimate Jacobians the Schur prior of the
        points injects scale information that is not there; measured on the shipped worlds
        (``benchmarks/vo.py``, 250 frames, 320x240) it made scale drift 6-73 % and ATE 0.2-1.6 m,
        against 0.1-2 % and 1-3 cm when the points are dropped.
    first_estimate_jacobians : evaluate the geometric Jacobians of all window residuals, and the
        prior, at each keyframe's first estimate (paper sec. 2.3; see :mod:`.window`), so that the
        marginalisation prior leaves the gauge (pose and scale) unobservable. Off by default: with
        ``marginalize_points`` it is consistent (the cheap variant, only the prior at first estimates,
        was worse: city_loop turn 60 mm), but measured (issue 27, same frames) it is not better than
        dropping the points: demo route 424x320 sampler seeds 0-3 17.7 / 18.4 / 23.0 / 19.9 mm
        against 7.3 / 11.8 / 23.3 / 22.9 mm, city_loop turn 5.6 against 3.8 mm, venice_loop 3.8
        against 4.3 mm, KITTI 01 clip 0.344 against 0.337 m, KITTI 06 clip 0.019 against 0.021 m.
    max_trace_px : epipolar search length [px] while the depth interval is unbounded.
    trace_energy_th : mean energy per pixel [grey^2] above which an epipolar match is rejected.
    trace_min_quality : second-best/best energy ratio needed to accept a match.
    activation_max_interval_px : a candidate is activated when its last uncertainty interval [px]
        is below this.
    activation_min_distance : initial minimum distance [px] between activated points (adapted to
        reach ``n_points``).

    Initialisation (documented bootstrap)
    -------------------------------------
    init_min_parallax_deg : median triangulation angle needed before the two-view bootstrap.
    init_min_inliers : minimum essential-matrix inliers.
    init_wide_parallax_deg, init_wide_corners, init_wide_after_frames : from ``init_wide_after_frames``
        frames after the bootstrap's first frame on, it also initialises once ``init_wide_corners`` inliers
        see a rotation-compensated parallax of at least ``init_wide_parallax_deg``, however far the other
        corners are (a start from a standstill: the road's corners see parallax long before the median
        corner does, and the geometry they fix is right; before that frame the longer baseline the median
        test waits for makes the better first map; see the README's hard starts);
        ``init_wide_corners = 0`` keeps the median test alone.
    init_max_frames : give up waiting and restart the bootstrap from the current frame after this
        many frames.
    init_features : corners tracked with pyramidal Lucas-Kanade during the bootstrap.
    backfill_bootstrap : after initialisation, track the buffered bootstrap frames against the
        first keyframe and give them poses (status TRACKED) in :class:`VOResult`; also, newest first and as long
        as they track, the newest ``init_max_frames`` frames of bootstrap attempts given up before (a
        standstill longer than ``init_max_frames``).

    Noise adaptation
    ----------------
    noise_adaptive : scale the photometric thresholds (``huber``, ``outlier_energy``,
        ``trace_energy_th``, ``track_fail_rmse``) by ``f = max(1, rmse / noise_reference_rmse)``,
        ``rmse`` = running mean of the tracking RMSE (before initialisation: a noise estimate of
        the first image), so that noisy renders (few samples per pixel) are not all outliers.
    noise_reference_rmse : tracking RMSE [grey levels] up to which the thresholds stay as set.

    Output
    ------
    refine_output_poses : in :class:`VOResult`, express each non-keyframe relative to its
        reference keyframe's final (optimised) pose instead of the pose at tracking time.
    doubtful_factor : in :class:`VOResult`, a TRACKED pose more than this many local steps off the
        robust curve through its neighbours' poses is reported as DOUBTFUL
        (:func:`bslam.dso.interface.flag_doubtful_poses`); 0 disables the check.
    """

    work_width: int = 0
    work_height: int = 0
    pyramid_levels: int = 5
    prefilter_sigma: float = -1.0
    n_points: int = 2000
    candidates_per_kf: int = 2000
    grad_threshold: float = 7.0
    coarse_threshold_factor: float = 0.75
    gradient_weight_c: float = 50.0
    huber: float = 9.0
    outlier_energy: float = 12.0
    brightness: str = "auto"
    affine_prior_a: float = 1e3
    affine_prior_b: float = 1e-1
    fixed_prior_a: float = 1e12
    fixed_prior_b: float = 1e8
    track_iters: int = 8
    track_fail_rmse: float = 30.0
    track_fail_inlier_fraction: float = 0.35
    track_max_brightness_change: float = 0.7
    track_min_contrast: float = 1.0
    rmse_hypothesis_factor: float = 1.5
    kf_flow_weight: float = 1.0
    kf_flow_t_weight: float = 1.0
    kf_brightness_weight: float = 1.0
    kf_flow_scale: float = 0.04
    kf_max_interval: int = 20
    kf_rmse_factor: float = 2.0
    window_size: int = 7
    kf_min_points_fraction: float = 0.2
    ba_iters: int = 6
    ba_stop_rejections: int = 1
    marginalize_points: bool = False
    marg_min_obs: int = 2
    first_estimate_jacobians: bool = False
    first_kf_prior: float = 1e10
    max_trace_px: float = 30.0
    trace_energy_th: float = 144.0
    trace_min_quality: float = 2.0
    activation_max_interval_px: float = 8.0
    activation_min_distance: float = 6.0
    init_min_parallax_deg: float = 0.6
    init_min_inliers: int = 60
    init_wide_parallax_deg: float = 1.0
    init_wide_corners: int = 40
    init_wide_after_frames: int = 8
    init_max_frames: int = 60
    init_features: int = 600
    backfill_bootstrap: bool = True
    noise_adaptive: bool = True
    noise_reference_rmse: float = 4.0
    refine_output_poses: bool = True
    doubtful_factor: float = 1.0

    @classmethod
    def preset(cls, name: str, **overrides) -> DSOSettings:
        """Settings of a named preset (``default``, ``fast``), with optional overrides."""
        if name not in PRESETS:
            raise ConfigError(f"unknown DSO preset {name!r}; available: {', '.join(PRESETS)}")
        return PRESETS[name].replace(**overrides)

    def replace(self, **kw) -> DSOSettings:
        names = {f.name for f in dataclasses.fields(self)}
        bad = sorted(set(kw) - names)
        if bad:
            raise ConfigError(f"unknown DSO setting(s) {bad}; known: {sorted(names)}")
        new = dataclasses.replace(self, **kw)
        new.validate()
        return new

    def validate(self) -> None:
        if self.n_points < 50:
            raise ConfigError(f"n_points must be >= 50, got {self.n_points}")
        if self.window_size < 3:
            raise ConfigError(f"window_size must be >= 3, got {self.window_size}")
        if self.pyramid_levels < 1:
            raise ConfigError(f"pyramid_levels must be >= 1, got {self.pyramid_levels}")
        if (self.work_width == 0) != (self.work_height == 0) or self.work_width < 0 or self.work_height < 0:
            raise ConfigError(f"work_width/work_height must both be 0 or both positive, got "
                              f"{self.work_width}x{self.work_height}")
        if self.brightness not in ("auto", "free", "fixed"):
            raise ConfigError(f"brightness must be 'auto', 'free' or 'fixed', got {self.brightness!r}")
        if not self.track_min_contrast >= 0:
            raise ConfigError(f"track_min_contrast must be >= 0, got {self.track_min_contrast}")
        if not 0.0 <= self.kf_min_points_fraction < 1.0:
            raise ConfigError(f"kf_min_points_fraction must be in [0, 1), got {self.kf_min_points_fraction}")
        if not (self.init_wide_parallax_deg > 0 and self.init_wide_corners >= 0 and self.init_wide_after_frames >= 1):
            raise ConfigError(f"init_wide_parallax_deg must be > 0, init_wide_corners >= 0 (0: off) and "
                              f"init_wide_after_frames >= 1, got {self.init_wide_parallax_deg}, "
                              f"{self.init_wide_corners} and {self.init_wide_after_frames}")
        if not self.doubtful_factor >= 0:
            raise ConfigError(f"doubtful_factor must be >= 0 (0: no check), got {self.doubtful_factor}")
        for k in ("ba_iters", "track_iters"):
            if not (isinstance(getattr(self, k), int) and getattr(self, k) >= 1):
                raise ConfigError(f"{k} must be an integer >= 1, got {getattr(self, k)!r}")
        if not (isinstance(self.ba_stop_rejections, int) and self.ba_stop_rejections >= 0):
            raise ConfigError(f"ba_stop_rejections must be an integer >= 0 (0: never stop early), got "
                              f"{self.ba_stop_rejections!r}")
        for k in ("huber", "outlier_energy", "track_fail_rmse", "max_trace_px"):
            if getattr(self, k) <= 0:
                raise ConfigError(f"{k} must be positive, got {getattr(self, k)}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PRESETS: dict[str, DSOSettings] = {
    "default": DSOSettings(),
    "fast": DSOSettings(work_width=424, work_height=320, pyramid_levels=4, n_points=800,
                        candidates_per_kf=900, ba_iters=4, track_iters=6, max_trace_px=20.0,
                        activation_min_distance=5.0),
}
