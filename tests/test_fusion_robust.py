"""Chi-square gating and outlier rejection helpers."""

from __future__ import annotations

import numpy as np
import pytest

from bslam.errors import ConfigError, InputError
from bslam.fusion.robust import GatePolicy, chi2_threshold, gate_decision, mahalanobis2, reject_speed_outliers


def test_chi2_threshold_known_values():
    assert abs(chi2_threshold(2, 0.99) - 9.210340371976182) < 1e-9  # -2 ln(0.01)
    assert abs(chi2_threshold(1, 0.95) - 1.959963984540054**2) < 1e-9
    with pytest.raises(InputError):
        chi2_threshold(0, 0.9)


def test_mahalanobis_matches_direct_inverse():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 3, 3))
    S = A @ np.swapaxes(A, 1, 2) + np.eye(3)
    y = rng.normal(size=(5, 3))
    ref = np.array([y[i] @ np.linalg.inv(S[i]) @ y[i] for i in range(5)])
    np.testing.assert_allclose(mahalanobis2(y, S), ref, rtol=1e-12)


def test_gate_modes_and_reacquisition():
    thr = chi2_threshold(2, 0.999)
    d2 = np.array([1.0, thr * 4.0])
    acc, rs = gate_decision(d2, 2, GatePolicy("reject", 0.999, 3), np.array([0, 0]))
    assert acc.tolist() == [True, False] and np.all(rs == 1.0)
    acc, _ = gate_decision(d2, 2, GatePolicy("reject", 0.999, 3), np.array([0, 3]))
    assert acc.tolist() == [True, True]  # forced after 3 rejections in a row
    acc, rs = gate_decision(d2, 2, GatePolicy("inflate", 0.999))
    assert acc.all() and rs[0] == 1.0 and abs(rs[1] - 4.0) < 1e-12
    acc, _ = gate_decision(d2, 2, GatePolicy("none"))
    assert acc.all()
    with pytest.raises(ConfigError):
        GatePolicy("maybe")


def test_gate_false_alarm_rate_matches_probability():
    rng = np.random.default_rng(1)
    y = rng.normal(size=(200000, 3))
    acc, _ = gate_decision(np.sum(y * y, axis=1), 3, GatePolicy("reject", 0.99, 0))
    rate = 1.0 - acc.mean()
    assert abs(rate - 0.01) < 4 * np.sqrt(0.01 * 0.99 / len(y))  # binomial 4-sigma


def test_speed_outlier_prefilter():
    t = np.arange(10.0)
    p = np.column_stack([t * 2.0, np.zeros(10)])
    p[4] += [50.0, 0.0]
    keep = reject_speed_outliers(t, p, max_speed_mps=3.0, sigma_m=0.5)
    assert keep.tolist() == [True] * 4 + [False] + [True] * 5
