"""Sensor timing (pure numpy): row times, exposure windows, the frame-time definition, row-pose records."""

from __future__ import annotations

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.effects.timing import (
    SensorTiming,
    frame_row_times,
    read_rolling_shutter_csv,
    readout_index,
    rolling_shutter_records,
    row_exposure_windows,
    row_knot_times,
    row_mid_times,
    write_rolling_shutter_csv,
    write_sensor_timing_json,
)
from bslam.errors import ConfigError, InputError
from bslam.trajectory import Trajectory


def test_defaults_are_global_instantaneous():
    t = SensorTiming()
    assert t.is_instantaneous and not t.rolling_shutter
    np.testing.assert_array_equal(row_mid_times(2.5, t, 7), np.full(7, 2.5))


@pytest.mark.parametrize("H", [5, 6, 120])
def test_row_times_centre_line_is_frame_time(H):
    tm = SensorTiming(line_delay_us=30.0, exposure_ms=4.0)
    mid = row_mid_times(1.0, tm, H)
    d = 30e-6
    np.testing.assert_allclose(np.diff(mid), d, rtol=0, atol=1e-15)          # one line delay per row
    np.testing.assert_allclose(mid.mean(), 1.0, atol=1e-15)                    # centre line at t_k
    np.testing.assert_allclose(mid[-1] - mid[0], (H - 1) * d, atol=1e-15)      # readout time (H-1) d
    if H % 2:
        assert mid[H // 2] == pytest.approx(1.0, abs=1e-15)                   # odd H: middle row exactly
    s, e = row_exposure_windows(1.0, tm, H)
    np.testing.assert_allclose(e - s, 4e-3, atol=1e-15)
    np.testing.assert_allclose(0.5 * (s + e), mid, atol=1e-15)


def test_bottom_to_top_reverses_rows():
    a = row_mid_times(0.0, SensorTiming(line_delay_us=10.0), 9)
    b = row_mid_times(0.0, SensorTiming(line_delay_us=10.0, readout="bottom_to_top"), 9)
    np.testing.assert_allclose(a, b[::-1])
    np.testing.assert_array_equal(readout_index(4, "bottom_to_top"), [3, 2, 1, 0])
    r = frame_row_times([0.0, 1.0], SensorTiming(line_delay_us=10.0, readout="bottom_to_top"), 9)
    assert r["row_first"][0] == 8 and r["row_last"][0] == 0
    assert r["t_first"][1] < r["t_middle"][1] < r["t_last"][1]


def test_knot_times_span_exposure_with_motion_blur_only():
    tm = SensorTiming(line_delay_us=100.0, exposure_ms=8.0, motion_blur=True, time_samples=4)
    k = row_knot_times(0.0, tm, 4, 5)
    np.testing.assert_allclose(k[:, -1] - k[:, 0], 8e-3, atol=1e-15)
    np.testing.assert_allclose(k.mean(axis=1), row_mid_times(0.0, tm, 4), atol=1e-15)
    k2 = row_knot_times(0.0, SensorTiming(line_delay_us=100.0, exposure_ms=8.0), 4, 3)
    np.testing.assert_allclose(k2, np.repeat(row_mid_times(0.0, tm, 4)[:, None], 3, axis=1))
    # auto exposure overrides the settings' exposure
    k3 = row_knot_times(0.0, tm, 4, 5, exposure_ms=2.0)
    np.testing.assert_allclose(k3[:, -1] - k3[:, 0], 2e-3, atol=1e-15)


def test_records_recover_row_poses_and_round_trip(tmp_path):
    # constant yaw rate w and forward speed v: the row poses must be the analytic ones
    w, v = 0.8, 3.0
    ts = np.linspace(0.0, 1.0, 11)
    R0 = geo.look_at_cv([0, 0, 1.5], [0, 10, 1.5])[:3, :3]
    T = np.stack([geo.make_pose(geo.rotation_about_axis([0, 0, 1], w * t) @ R0, [0, v * t, 1.5]) for t in ts])
    # slerp between 0.1 s samples is exact for a constant-rate rotation about a fixed axis
    traj = Trajectory(ts, T, name="yaw")
    tm = SensorTiming(line_delay_us=500.0)
    H = 101
    rec = rolling_shutter_records(traj, tm, H)
    for key, dt in (("first", -50 * 500e-6), ("middle", 0.0), ("last", 50 * 500e-6)):
        np.testing.assert_allclose(rec[f"t_{key}"], ts + dt, atol=1e-12)
        for i, t in enumerate(ts + dt):  # includes extrapolation before t=0 and after t=1
            Rexp = geo.rotation_about_axis([0, 0, 1], w * t) @ R0
            np.testing.assert_allclose(rec[f"T_{key}"][i, :3, :3], Rexp, atol=1e-9)
            np.testing.assert_allclose(rec[f"T_{key}"][i, :3, 3], [0, v * t, 1.5], atol=1e-9)
    p = write_rolling_shutter_csv(tmp_path / "rolling_shutter.csv", rec)
    back = read_rolling_shutter_csv(p)
    for key in ("first", "middle", "last"):
        np.testing.assert_allclose(back[f"t_{key}"], rec[f"t_{key}"], atol=1e-9)
        np.testing.assert_allclose(back[f"T_{key}"], rec[f"T_{key}"], atol=1e-8)
        np.testing.assert_array_equal(back[f"row_{key}"], rec[f"row_{key}"])
    j = write_sensor_timing_json(tmp_path / "sensor_timing.json", tm, H, exposure_ms=np.full(11, 10.0))
    import json

    d = json.loads(j.read_text())
    assert d["readout_time_s"] == pytest.approx(100 * 500e-6)
    assert SensorTiming.from_dict(d["settings"]) == tm


def test_bad_settings_raise():
    with pytest.raises(ConfigError, match="line_delay_us"):
        SensorTiming(line_delay_us=-1.0)
    with pytest.raises(ConfigError, match="readout"):
        SensorTiming(readout="left_to_right")
    with pytest.raises(ConfigError, match="time_samples"):
        SensorTiming(time_samples=0)
    with pytest.raises(ConfigError, match="exposure_ms"):
        SensorTiming(exposure_ms=float("nan"))
    with pytest.raises(ConfigError, match="unknown keys"):
        SensorTiming.from_dict({"exposure": 3})
    with pytest.raises(InputError):
        row_mid_times(0.0, SensorTiming(), 0)
