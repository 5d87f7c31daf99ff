"""GNSS: geodesy against known values and pymap3d, simulated error statistics, file formats."""

import datetime as dt
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from scipy.stats import binomtest, chi2

from bslam.errors import ConfigError, FileFormatError, InputError
from bslam.gnss import (
    DEFAULT_EPOCH,
    GeodeticOrigin,
    GnssConfig,
    GnssFixes,
    ecef_to_geodetic,
    enu_to_geodetic,
    format_nmea,
    gauss_markov,
    geodetic_to_ecef,
    geodetic_to_enu,
    nmea_checksum,
    read_gnss_csv,
    read_nmea,
    simulate_gnss,
    write_gnss_csv,
    write_gpx,
    write_nmea,
)
from bslam.gnss.geodesy import WGS84_A, WGS84_B
from bslam.trajectory import loop, straight

# ----------------------------------------------------------------------------- geodesy


def test_geodesy_known_points():
    np.testing.assert_allclose(geodetic_to_ecef(0, 0, 0), [WGS84_A, 0, 0], atol=1e-9)
    np.testing.assert_allclose(geodetic_to_ecef(0, 90, 10), [0, WGS84_A + 10, 0], atol=1e-8)
    np.testing.assert_allclose(geodetic_to_ecef(90, 0, 0), [0, 0, WGS84_B], atol=1e-8)
    np.testing.assert_allclose(geodetic_to_ecef(-90, 0, 5), [0, 0, -WGS84_B - 5], atol=1e-8)


def test_geodesy_round_trips():
    rng = np.random.default_rng(0)
    lat = rng.uniform(-90, 90, 2000)
    lon = rng.uniform(-180, 180, 2000)
    h = rng.uniform(-500, 9000, 2000)
    la, lo, hh = ecef_to_geodetic(geodetic_to_ecef(lat, lon, h))
    assert np.max(np.abs(la - lat)) < 1e-10 and np.max(np.abs(hh - h)) < 1e-6
    d = (lo - lon + 180) % 360 - 180
    assert np.max(np.abs(d[np.abs(lat) < 89.9])) < 1e-10
    o = GeodeticOrigin(-33.86, 151.21, 40.0)
    enu = rng.normal(0, 2000, (500, 3))
    np.testing.assert_allclose(geodetic_to_enu(*enu_to_geodetic(enu, o), o), enu, atol=1e-7)


def test_enu_axes_are_east_north_up():
    o = GeodeticOrigin(45.0, 10.0, 100.0)
    lat, lon, h = enu_to_geodetic(np.array([[0, 100.0, 0], [100.0, 0, 0], [0, 0, 10.0]]), o)
    assert lat[0] > 45.0 and abs(lon[0] - 10.0) < 1e-9  # north
    assert lon[1] > 10.0 and abs(lat[1] - 45.0) < 1e-5  # east
    assert h[2] == pytest.approx(110.0, abs=1e-6)  # up


def test_geodesy_matches_pymap3d():
    pm = pytest.importorskip("pymap3d")
    rng = np.random.default_rng(1)
    enu = rng.normal(0, 1000, (50, 3))
    lat0, lon0, h0 = 52.4, 16.9, 80.0
    la, lo, hh = enu_to_geodetic(enu, (lat0, lon0, h0))
    la2, lo2, hh2 = pm.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], lat0, lon0, h0)
    np.testing.assert_allclose(la, la2, atol=1e-10)
    np.testing.assert_allclose(lo, lo2, atol=1e-10)
    np.testing.assert_allclose(hh, hh2, atol=1e-6)


# ----------------------------------------------------------------------------- simulation


@pytest.fixture(scope="module")
def long_gt():
    return straight(n_frames=20000, speed_mps=1.0)  # 800 s at 25 fps


def test_white_noise_bias_statistics(long_gt):
    cfg = GnssConfig(sigma_h_m=1.0, sigma_v_m=2.0, bias_enu_m=(0.5, -0.3, 1.0))
    fx = simulate_gnss(long_gt, cfg, rng=np.random.default_rng(5))
    n = len(fx)
    assert n == len(long_gt)
    e = fx.enu - long_gt.positions
    np.testing.assert_allclose(e, fx.true_error, atol=1e-9)
    sig = np.array([1.0, 1.0, 2.0])
    # mean within 4 standard errors of the bias
    assert np.all(np.abs(e.mean(0) - [0.5, -0.3, 1.0]) < 4 * sig / math.sqrt(n))
    # sample variance: n s^2 / sigma^2 ~ chi2(n - 1); 99.9 % two-sided bounds
    v = e.var(0, ddof=1) * (n - 1) / sig**2
    assert np.all((v > chi2.ppf(0.0005, n - 1)) & (v < chi2.ppf(0.9995, n - 1)))
    np.testing.assert_allclose(fx.sigma, np.broadcast_to(sig, (n, 3)))


def test_gauss_markov_autocorrelation_time():
    tau, sig, dt_s = 10.0, 0.7, 1.0
    t = np.arange(100000) * dt_s
    g = gauss_markov(t, sig, tau, np.random.default_rng(9).standard_normal((len(t), 3)))
    assert np.all(np.abs(g.std(0) / sig - 1) < 0.05)
    # autocorrelation at lag tau is exp(-1); tau estimated from it
    lag = int(tau / dt_s)
    x = g - g.mean(0)
    rho = np.sum(x[lag:] * x[:-lag], axis=0) / np.sum(x * x, axis=0)
    tau_hat = -lag * dt_s / np.log(rho)
    assert np.all(np.abs(tau_hat / tau - 1) < 0.15)
    # lag-1 correlation is phi = exp(-dt/tau)
    rho1 = np.sum(x[1:] * x[:-1], axis=0) / np.sum(x * x, axis=0)
    assert np.all(np.abs(rho1 - math.exp(-dt_s / tau)) < 0.01)


def test_simulated_gauss_markov_and_random_walk(long_gt):
    cfg = GnssConfig(sigma_h_m=0.0, sigma_v_m=0.0, gm_sigma_h_m=0.8, gm_sigma_v_m=1.6, gm_tau_s=5.0)
    fx = simulate_gnss(long_gt, cfg, rng=np.random.default_rng(3))
    e = fx.true_error
    # stationary std: effective samples ~ T / (2 tau) = 80 -> generous 30 % bound
    assert np.all(np.abs(e.std(0) / [0.8, 0.8, 1.6] - 1) < 0.3)
    x = e - e.mean(0)
    rho1 = np.sum(x[1:] * x[:-1], 0) / np.sum(x * x, 0)
    np.testing.assert_allclose(rho1, math.exp(-0.04 / 5.0), atol=2e-3)
    np.testing.assert_allclose(fx.sigma[0], [0.8, 0.8, 1.6])  # default report = white (+) GM
    rw = simulate_gnss(long_gt, GnssConfig(sigma_h_m=0, sigma_v_m=0, rw_sigma_h_m=0.1, rw_sigma_v_m=0.2),
                       rng=np.random.default_rng(4))
    inc = np.diff(rw.true_error, axis=0) / math.sqrt(0.04)
    n = len(inc)
    v = inc.var(0, ddof=1) * (n - 1) / np.array([0.1, 0.1, 0.2]) ** 2
    assert np.all((v > chi2.ppf(0.0005, n - 1)) & (v < chi2.ppf(0.9995, n - 1)))
    assert np.all(rw.true_error[0] == 0)


def test_multipath_outages_latency_lever_arm_rate():
    gt = loop([[0, 0], [20, 0], [20, 10], [0, 10]], n_frames=1500, pitch_deg=-4.0)
    cfg = GnssConfig(sigma_h_m=0.5, sigma_v_m=0.5, multipath_prob=0.1, multipath_scale=20.0,
                     outages=((10.0, 15.0), (40.0, 41.0)))
    fx = simulate_gnss(gt, cfg, rng=np.random.default_rng(8))
    assert not np.any((fx.t_valid_s >= 10) & (fx.t_valid_s < 15)) and not np.any((fx.t_valid_s >= 40) & (fx.t_valid_s < 41))
    assert len(fx) == len(gt) - 125 - 25
    k = int(fx.outlier.sum())
    assert binomtest(k, len(fx), 0.1).pvalue > 0.001
    big = np.linalg.norm(fx.true_error, axis=1)
    assert np.median(big[fx.outlier]) > 5 * np.median(big[~fx.outlier])
    # latency + lever arm, noise-free, every 5th frame, phase 2
    lever = (0.1, -0.8, 0.3)
    c2 = GnssConfig(sigma_h_m=0, sigma_v_m=0, latency_s=0.12, lever_arm_cam=lever, period_frames=5, phase_frames=2)
    f2 = simulate_gnss(gt, c2, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(f2.frame, np.arange(2, len(gt), 5))
    np.testing.assert_allclose(f2.t_s - f2.t_valid_s, 0.12)
    T = gt.T_world_cam[f2.frame]
    np.testing.assert_allclose(f2.enu, np.einsum("nij,j->ni", T[:, :3, :3], lever) + T[:, :3, 3], atol=1e-12)
    # a rate in Hz: between frames, interpolated ground truth
    f3 = simulate_gnss(gt, GnssConfig(sigma_h_m=0, sigma_v_m=0, rate_hz=1.0, phase_s=0.5), rng=np.random.default_rng(0))
    np.testing.assert_allclose(f3.t_s, 0.5 + np.arange(len(f3)))
    np.testing.assert_allclose(f3.enu, gt.at(f3.t_s)[:, :3, 3], atol=1e-12)
    assert np.all(f3.frame == -1) and len(f3) == int((gt.t_s[-1] - 0.5) // 1) + 1


def test_reported_covariance_and_determinism():
    gt = straight(n_frames=200)
    cfg = GnssConfig(sigma_h_m=1.0, sigma_v_m=2.0, reported_sigma_h_m=3.0, reported_sigma_v_m=4.0,
                     gm_sigma_h_m=0.2, multipath_prob=0.2, rw_sigma_h_m=0.01)
    a = simulate_gnss(gt, cfg, rng=np.random.default_rng(42))
    b = simulate_gnss(gt, cfg, rng=np.random.default_rng(42))
    c = simulate_gnss(gt, cfg, rng=np.random.default_rng(43))
    assert a.enu.tobytes() == b.enu.tobytes() and a.enu.tobytes() != c.enu.tobytes()
    np.testing.assert_allclose(a.cov[0], np.diag([9.0, 9.0, 16.0]))
    with pytest.raises(ConfigError):
        GnssConfig(sigma_h_m=-1)
    with pytest.raises(ConfigError):
        GnssConfig(outages=((5, 2),))
    with pytest.raises(ConfigError):
        GnssConfig.from_dict({"sigma_hh": 1})
    assert GnssConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(InputError):
        simulate_gnss(gt, cfg, rng=42)


# ----------------------------------------------------------------------------- files


@pytest.fixture(scope="module")
def fixes():
    gt = loop([[0, 0], [20, 0], [20, 10], [0, 10]], n_frames=400)
    cfg = GnssConfig(sigma_h_m=1.0, sigma_v_m=2.0, reported_sigma_h_m=1.5, origin=GeodeticOrigin(-33.9, -70.6, 520.0))
    return simulate_gnss(gt, cfg, rng=np.random.default_rng(1))


def test_nmea_checksum_known_sentence():
    # the widely published GGA example and its checksum
    body = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"
    assert nmea_checksum(body) == "47"
    assert format_nmea(body) == f"${body}*47"


def test_nmea_round_trip_and_checksums(tmp_path, fixes):
    path = write_nmea(tmp_path / "g.nmea", fixes)
    lines = path.read_bytes().decode("ascii").split("\r\n")[:-1]
    assert len(lines) == 3 * len(fixes)
    assert {ln[3:6] for ln in lines} == {"GGA", "GST", "RMC"}
    for ln in lines:
        body, cs = ln[1:].split("*")
        assert nmea_checksum(body) == cs
    back = read_nmea(path, origin=fixes.origin, epoch=DEFAULT_EPOCH)
    assert len(back) == len(fixes)
    np.testing.assert_allclose(back.t_s, fixes.t_s, atol=1e-9)
    np.testing.assert_allclose(back.enu, fixes.enu, atol=2e-3)  # 1e-7 arc-min ~ 0.2 mm, 0.1 mm altitude
    np.testing.assert_allclose(back.cov, fixes.cov, rtol=1e-3)  # from GST sigmas (4 decimals)
    # southern + western hemisphere survived the round trip
    assert ",S," in lines[0] and ",W," in lines[0]
    # default epoch/origin: times relative to the first fix
    back2 = read_nmea(path)
    np.testing.assert_allclose(back2.t_s, fixes.t_s - fixes.t_s[0], atol=1e-9)


def test_nmea_errors_and_midnight(tmp_path, fixes):
    path = write_nmea(tmp_path / "g.nmea", fixes)
    text = path.read_text()
    bad = text.replace("*", "*0", 1)
    (tmp_path / "bad.nmea").write_text(bad)
    with pytest.raises(FileFormatError, match=r"bad\.nmea:1"):
        read_nmea(tmp_path / "bad.nmea")
    assert len(read_nmea(tmp_path / "bad.nmea", check_checksum=False)) == len(fixes)
    with pytest.raises(FileFormatError):
        read_nmea(tmp_path / "missing.nmea")
    # across midnight: RMC dates carry the day
    epoch = dt.datetime(2020, 12, 31, 23, 59, 59, tzinfo=dt.UTC)
    p2 = write_nmea(tmp_path / "mid.nmea", fixes, epoch=epoch)
    back = read_nmea(p2, epoch=epoch, origin=fixes.origin)
    np.testing.assert_allclose(back.t_s, fixes.t_s, atol=1e-9)
    # and without RMC sentences (time of day wraps)
    only_gga = "\r\n".join(ln for ln in p2.read_text().split("\r\n") if "GGA" in ln) + "\r\n"
    (tmp_path / "gga.nmea").write_text(only_gga)
    back = read_nmea(tmp_path / "gga.nmea")
    np.testing.assert_allclose(back.t_s, fixes.t_s - fixes.t_s[0], atol=1e-9)


def test_csv_round_trip_and_llh_only(tmp_path, fixes):
    p = write_gnss_csv(tmp_path / "g.csv", fixes)
    back = read_gnss_csv(p)
    assert back.origin == fixes.origin
    np.testing.assert_allclose(back.enu, fixes.enu, atol=1e-6)
    np.testing.assert_allclose(back.cov, fixes.cov, rtol=1e-8)
    np.testing.assert_allclose(back.t_s, fixes.t_s, atol=1e-6)
    # a foreign CSV with lat/lon/alt only
    lat, lon, alt = enu_to_geodetic(fixes.enu, fixes.origin)
    rows = ["t_s,lat_deg,lon_deg,alt_m"] + [f"{t:.3f},{a:.10f},{b:.10f},{c:.4f}" for t, a, b, c in
                                             zip(fixes.t_s, lat, lon, alt)]
    (tmp_path / "llh.csv").write_text("\n".join(rows) + "\n")
    b2 = read_gnss_csv(tmp_path / "llh.csv", origin=fixes.origin, default_sigma_h_m=2.0)
    np.testing.assert_allclose(b2.enu, fixes.enu, atol=1e-3)
    assert b2.cov[0, 0, 0] == 4.0
    (tmp_path / "bad.csv").write_text("t_s,e_m,n_m,u_m\n0,1,2,3\n1,1,x,3\n")
    with pytest.raises(FileFormatError, match=r"bad\.csv:3"):
        read_gnss_csv(tmp_path / "bad.csv")
    (tmp_path / "unsorted.csv").write_text("t_s,e_m,n_m,u_m\n1,1,2,3\n0,1,2,3\n")
    with pytest.raises(FileFormatError, match="increasing"):
        read_gnss_csv(tmp_path / "unsorted.csv")


def test_gpx_is_valid_xml(tmp_path, fixes):
    p = write_gpx(tmp_path / "g.gpx", fixes)
    root = ET.parse(p).getroot()
    ns = {"g": "http://www.topografix.com/GPX/1/1"}
    pts = root.findall(".//g:trkpt", ns)
    assert len(pts) == len(fixes)
    lat, lon, alt = enu_to_geodetic(fixes.enu, fixes.origin)
    np.testing.assert_allclose([float(q.get("lat")) for q in pts], lat, atol=1e-9)
    np.testing.assert_allclose([float(q.get("lon")) for q in pts], lon, atol=1e-9)
    assert pts[0].find("g:time", ns).text == "2019-02-25T12:00:00.000Z"


def test_fixes_validation():
    with pytest.raises(InputError):
        GnssFixes(t_s=[0, 1], enu=np.zeros((2, 3)), cov=np.zeros((3, 3, 3)))
    with pytest.raises(InputError):
        GnssFixes(t_s=[1, 0], enu=np.zeros((2, 3)), cov=np.zeros((2, 3, 3)))
    with pytest.raises(InputError):
        GeodeticOrigin(95.0, 0.0, 0.0)


def test_nmea_foreign_receiver_log(tmp_path):
    """Another talker (GN), lower-case checksums, a no-fix epoch, GST before GGA, an empty GGA."""
    o = GeodeticOrigin(48.1173, 11.5167, 500.0)

    def sent(body):
        return "$" + body + "*" + nmea_checksum(body).lower()

    lines = [
        sent("GNRMC,123519.00,A,4807.0380,N,01131.0020,E,0.5,54.7,230394,,,A"),
        sent("GNGST,123519.00,1.0,0.8,0.6,10.0,0.7,0.9,1.8"),
        sent("GNGGA,123519.00,4807.0380,N,01131.0020,E,1,08,0.9,545.4,M,46.9,M,,"),
        sent("GNGGA,123520.00,,,,,0,00,99.9,,M,,M,,"),  # no fix: skipped
        sent("GNGGA,123521.00,4807.0390,N,01131.0030,E,2,09,1.1,545.6,M,46.9,M,1.0,0001"),
    ]
    (tmp_path / "rx.nmea").write_text("\n".join(lines) + "\n")
    fx = read_nmea(tmp_path / "rx.nmea", origin=o, uere_m=3.0)
    assert len(fx) == 2
    np.testing.assert_allclose(fx.t_s, [0.0, 2.0])
    assert list(fx.quality) == [1, 2] and list(fx.num_sats) == [8, 9]
    np.testing.assert_allclose(np.diag(fx.cov[0]), [0.9**2, 0.7**2, 1.8**2])  # GST: lon -> E, lat -> N
    np.testing.assert_allclose(np.diag(fx.cov[1]), [3.3**2, 3.3**2, 6.6**2])  # HDOP x UERE
    lat, lon, h = enu_to_geodetic(fx.enu, o)
    assert lat[0] == pytest.approx(48 + 7.038 / 60, abs=1e-9) and h[0] == pytest.approx(545.4 + 46.9, abs=1e-6)
    assert fx.meta["epoch_utc"].startswith("1994-03-23T12:35:19")
