"""GNSS/VO timing at the edges and the input checks of a fusion run."""

from __future__ import annotations

import numpy as np
import pytest

from bslam.errors import InputError
from bslam.fusion import FusionCase, FusionInputs, run_case, synthetic_vo
from bslam.fusion.cases import paper_case
from bslam.fusion.inputs import check_fusion_inputs, gnss_frame_index
from bslam.gnss.fixes import GnssFixes
from bslam.gnss.simulate import GnssConfig, simulate_gnss
from bslam.trajectory import straight


def _fixes(t, enu, sigma=1.0):
    n = len(t)
    return GnssFixes(t_s=np.asarray(t, dtype=float), enu=np.asarray(enu, dtype=float),
                     cov=np.broadcast_to(sigma**2 * np.eye(3), (n, 3, 3)).copy())


def test_fixes_outside_the_frames_are_dropped_and_counted_never_put_on_frame_0():
    t = np.arange(10) * 0.1
    idx, counts = gnss_frame_index(t, [-96.0, -0.5, 0.0, 0.25, 0.9, 0.95, 3.0])
    assert idx[0] == 2  # the fix at 0.0 s, not the one 96 s old
    assert idx[3] == 3 and idx[9] == 4  # 0.25 s -> frame 3 (first at or after); 0.9 s -> frame 9
    assert counts == {"before": 2, "after": 2, "superseded": 0, "used": 3}


def test_no_zero_velocity_vo_update_where_the_vo_has_no_pose():
    gt = straight(length_m=10.0, speed_mps=2.0)
    T_vo, _ = synthetic_vo(gt, scale=1.0)
    T_vo[:5] = np.nan  # VO starts at frame 5
    fixes = simulate_gnss(gt, GnssConfig(), rng=np.random.default_rng(0))
    inp = FusionInputs(t_s=gt.t_s, gnss=fixes, T_vo_cam=T_vo, gt=gt)
    res = run_case(paper_case("vo-velocity"), inp)
    assert res.updates["vo_velocity"].frame[0] == 6  # first difference inside the VO's span, no zero at frame 0
    T_ok, _ = synthetic_vo(gt, scale=1.0)
    res0 = run_case(paper_case("vo-velocity"), inp.replace(T_vo_cam=T_ok, vo_valid=None, vo_segment=None))
    assert res0.updates["vo_velocity"].frame[0] == 0  # with a pose at frame 0 the paper's zero velocity stays


def test_input_checks_name_the_file():
    gt = straight(length_m=20.0, speed_mps=2.0)
    T_vo, _ = synthetic_vo(gt, scale=1.0)
    cases = [paper_case("vo-velocity"), FusionCase("a", method="aware_ekf", gps="xy", vo="velocity")]
    late = _fixes(gt.t_s + 100.0, gt.positions)
    with pytest.raises(InputError, match="fixes.csv.*no GNSS update"):
        check_fusion_inputs(FusionInputs(t_s=gt.t_s, gnss=late, T_vo_cam=T_vo, gt=gt), cases, gnss_source="fixes.csv")
    wrong = _fixes(gt.t_s, gt.positions + [300.0, -200.0, 0.0])
    with pytest.raises(InputError, match="gnss.nmea.*median"):
        check_fusion_inputs(FusionInputs(t_s=gt.t_s, gnss=wrong, T_vo_cam=T_vo, gt=gt), cases, gnss_source="gnss.nmea")
    T_few = T_vo.copy()
    T_few[20:] = np.nan
    early = _fixes(np.r_[-5.0, gt.t_s], np.vstack([gt.positions[:1], gt.positions]))
    w = check_fusion_inputs(FusionInputs(t_s=gt.t_s, gnss=early, T_vo_cam=T_few, gt=gt), cases, vo_source="vo.tum")
    assert any("vo.tum" in x and "pose on only" in x for x in w)
    assert any("1 fix(es) before the first frame" in x for x in w)
    good = FusionInputs(t_s=gt.t_s, gnss=_fixes(gt.t_s, gt.positions + 0.5), T_vo_cam=T_vo, gt=gt)
    assert check_fusion_inputs(good, cases) == []
