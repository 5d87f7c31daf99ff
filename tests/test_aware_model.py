"""The aware EKF's parts one at a time: each model and filter step against a known truth.

Jacobians against central finite differences of their own model, predicted covariances and updates
against the textbook formulas worked out by hand here, the filter object against its pure steps.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bslam import geometry as geo
from bslam.errors import InputError
from bslam.fusion.aware_filter import AwareEKF, ekf_predict, gnss_update, run_aware_ekf, vo_update
from bslam.fusion.aware_model import (
    AwareEKFConfig,
    gnss_model,
    initial_state,
    left_jacobian_so3,
    process_model,
    reopen_vo_frame,
    skew,
    velocity_jacobian,
    vo_noise,
    vo_position_model,
    vo_rotation,
    vo_velocity_model,
    world_velocity,
)
from bslam.fusion.inputs import check_filter_arrays, vo_velocity_from_positions
from bslam.fusion.robust import GatePolicy


def _num_jac(fun, x, eps=1e-6):
    """Central differences ``d fun / d x`` of ``fun: (n,) -> (m,)``."""
    cols = []
    for i in range(len(x)):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((fun(x + d) - fun(x - d)) / (2 * eps))
    return np.array(cols).T


def _state(cfg, seed=0):
    rng = np.random.default_rng(seed)
    lay = cfg.layout
    x = rng.normal(size=lay.n)
    x[lay.lam] = -0.4
    if lay.kap is not None:
        x[lay.kap] = 0.02
    return x


_R0 = geo.rotation_about_axis([1.0, 0.2, -0.3], 0.6)
_LAYOUTS = [dict(rotation="yaw"), dict(rotation="full"), dict(rotation="yaw", vo_measurement="position"),
            dict(rotation="full", vo_measurement="position", scale_rate=False)]


def test_skew_is_the_cross_product():
    u, w = np.array([0.3, -1.2, 2.0]), np.array([-0.7, 0.4, 1.1])
    np.testing.assert_allclose(skew(u) @ w, np.cross(u, w), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(skew(u), -skew(u).T)


def test_left_jacobian_series_on_both_sides_of_the_small_angle_switch():
    """``J_l = I + K/2 + K^2/6 + O(t^3)``; just above the switch (1e-6 rad) the closed form's ``1 - cos t``
    cancels to ~3 digits, an absolute error below 1e-9 in ``J``."""
    axis = np.array([0.6, -0.8, 0.0])
    for th in (0.999e-6, 1.001e-6, 1e-3):
        K = skew(th * axis)
        series = np.eye(3) + K / 2 + K @ K / 6
        np.testing.assert_allclose(left_jacobian_so3(th * axis), series, rtol=0, atol=1e-9 + th**3)
    np.testing.assert_array_equal(left_jacobian_so3(np.zeros(3)), np.eye(3))


@pytest.mark.parametrize("rotation", ["yaw", "full"])
def test_vo_rotation_and_its_jacobian(rotation):
    cfg = AwareEKFConfig(rotation=rotation)
    lay = cfg.layout
    x = _state(cfg)
    R, J = vo_rotation(x[None], lay, _R0)
    np.testing.assert_allclose(R[0], geo.rotation_from_rotvec(lay.phi3(x)) @ _R0, rtol=0, atol=1e-14)
    # J maps a change of the rotation states to the left perturbation: R(x + e_i d) R(x)^T = Exp(J[:, i] d)
    for i in range(lay.n_rot):
        d = np.zeros(lay.n)
        d[lay.rot.start + i] = 1e-6
        Rd, _ = vo_rotation((x + d)[None], lay, _R0)
        w = geo.rotvec_from_rotation(Rd[0] @ R[0].T) / 1e-6
        np.testing.assert_allclose(w, np.broadcast_to(J, (1, 3, lay.n_rot))[0][:, i], rtol=0, atol=1e-6)


def test_world_velocity_known_value():
    cfg = AwareEKFConfig(rotation="yaw")
    lay = cfg.layout
    x = np.zeros(lay.n)
    x[lay.u] = [2.0, 0.0, 0.0]  # VO units / s
    x[lay.lam] = math.log(2.0)  # s = 2 VO units per metre
    x[lay.rot] = math.pi / 2  # the VO frame's x axis is world y
    np.testing.assert_allclose(world_velocity(x[None], lay, np.eye(3))[0], [0.0, 1.0, 0.0], rtol=0, atol=1e-15)


@pytest.mark.parametrize("kw", _LAYOUTS)
def test_velocity_jacobian_matches_finite_differences(kw):
    cfg = AwareEKFConfig(**kw)
    lay = cfg.layout
    x = _state(cfg)
    Jn = _num_jac(lambda v: world_velocity(v[None], lay, _R0)[0], x)
    np.testing.assert_allclose(velocity_jacobian(x[None], lay, _R0)[0], Jn, rtol=0, atol=1e-8)


@pytest.mark.parametrize("kw", _LAYOUTS)
def test_process_jacobian_matches_finite_differences(kw):
    cfg = AwareEKFConfig(**kw)
    lay = cfg.layout
    x = _state(cfg)
    _, F, _ = process_model(x[None], 0.04, lay, cfg, _R0)
    Fn = _num_jac(lambda v: process_model(v[None], 0.04, lay, cfg, _R0)[0][0], x)
    np.testing.assert_allclose(F[0], Fn, rtol=0, atol=1e-8)


def _straight_state(cfg, speed_vo=2.0, s=2.0):
    """Yaw 0, R0 = I, scale ``s``, moving along +x at ``speed_vo / s`` m/s."""
    lay = cfg.layout
    x = np.zeros(lay.n)
    x[lay.u] = [speed_vo, 0.0, 0.0]
    x[lay.lam] = math.log(s)
    return x


def test_process_noise_by_hand():
    cfg = AwareEKFConfig(sigma_acc=0.7, sigma_lam_t=0.01, sigma_lam_m=0.02, sigma_rot_t=0.03, sigma_kappa_m=0.04,
                         scale_rate=True)
    lay = cfg.layout
    x = _straight_state(cfg)  # v = (1, 0, 0) m/s, s = 2
    dt = 0.5
    xn, _, Q = process_model(x[None], dt, lay, cfg, np.eye(3))
    q, s, dist = 0.49, 2.0, 0.5  # sigma_acc^2, scale, |v| dt
    E = np.zeros((lay.n, lay.n))
    E[0:3, 0:3] = q * dt**3 / 3 * np.eye(3)
    E[0:3, 3:6] = E[3:6, 0:3] = q * dt**2 / 2 * s * np.eye(3)  # q dt^2/2 M^T, M = s R^T, R = I
    E[3:6, 3:6] = q * dt * s**2 * np.eye(3)
    E[lay.lam, lay.lam] = 0.01**2 * dt + 0.02**2 * dist
    E[lay.rot, lay.rot] = 0.03**2 * dt
    E[lay.kap, lay.kap] = 0.04**2 * dist
    np.testing.assert_allclose(Q[0], E, rtol=1e-14, atol=1e-17)
    np.testing.assert_allclose(xn[0, 0:3], [0.5, 0.0, 0.0], rtol=0, atol=1e-15)  # p' = p + dt R u / s


def test_predicted_covariance_by_hand():
    """``P' = F P F^T + Q`` worked out entry by entry for a diagonal ``P`` on a straight path."""
    cfg = AwareEKFConfig(sigma_acc=0.5, scale_rate=False)
    lay = cfg.layout
    x = _straight_state(cfg)  # w = (1, 0, 0) m/s, s = 2
    dt = 0.2
    pp, pu, pl, pr = 0.3, 0.5, 0.07, 0.02  # variances of p, u, lam, yaw
    P = np.diag([pp] * 3 + [pu] * 3 + [pl, pr])
    F, xn, Pn = ekf_predict(x[None], P[None], dt, lay, cfg, np.eye(3))
    # F: dp/du = dt/s I, dp/dlam = -dt w = (-dt, 0, 0), dp/dyaw = -dt [w]x e_z = (0, dt, 0)
    Fh = np.eye(lay.n)
    Fh[0:3, 3:6] = dt / 2.0 * np.eye(3)
    Fh[0, lay.lam] = -dt
    Fh[1, lay.rot] = dt
    np.testing.assert_allclose(F[0], Fh, rtol=0, atol=1e-15)
    q = 0.25
    a = dt / 2.0  # dp/du
    E = np.zeros((lay.n, lay.n))
    E[0, 0] = pp + a * a * pu + dt * dt * pl + q * dt**3 / 3
    E[1, 1] = pp + a * a * pu + dt * dt * pr + q * dt**3 / 3
    E[2, 2] = pp + a * a * pu + q * dt**3 / 3
    for i in range(3):
        E[i, 3 + i] = E[3 + i, i] = a * pu + q * dt**2 / 2 * 2.0
        E[3 + i, 3 + i] = pu + q * dt * 4.0
    E[0, lay.lam] = E[lay.lam, 0] = -dt * pl
    E[1, lay.rot] = E[lay.rot, 1] = dt * pr
    E[lay.lam, lay.lam] = pl + cfg.sigma_lam_t**2 * dt + cfg.sigma_lam_m**2 * 1.0 * dt
    E[lay.rot, lay.rot] = pr + cfg.sigma_rot_t**2 * dt
    np.testing.assert_allclose(Pn[0], E, rtol=1e-13, atol=1e-16)
    np.testing.assert_array_equal(Pn[0], Pn[0].T)


def test_vo_velocity_model_is_linear_in_u():
    cfg = AwareEKFConfig()
    lay = cfg.layout
    x = _state(cfg)
    z, H = vo_velocity_model(x[None], lay, _R0)
    np.testing.assert_array_equal(z[0], x[lay.u])
    np.testing.assert_allclose(H[0], _num_jac(lambda v: vo_velocity_model(v[None], lay, _R0)[0][0], x), atol=1e-9)


@pytest.mark.parametrize("rotation", ["yaw", "full"])
def test_vo_position_model_value_and_jacobian(rotation):
    cfg = AwareEKFConfig(rotation=rotation, vo_measurement="position")
    lay = cfg.layout
    x = np.zeros(lay.n)
    x[0:3] = [3.0, 0.0, 1.0]
    x[lay.t] = [1.0, 0.0, 1.0]
    x[lay.lam] = math.log(2.0)
    z, _ = vo_position_model(x[None], lay, np.eye(3))
    np.testing.assert_allclose(z[0], [4.0, 0.0, 0.0], rtol=0, atol=1e-15)  # s R^T (p - t) = 2 (2, 0, 0)
    x = _state(cfg, seed=3)
    _, H = vo_position_model(x[None], lay, _R0)
    np.testing.assert_allclose(H[0], _num_jac(lambda v: vo_position_model(v[None], lay, _R0)[0][0], x), atol=1e-8)


def test_vo_noise_in_vo_units():
    cfg = AwareEKFConfig(sigma_vo=0.1)
    x = _straight_state(cfg, speed_vo=6.0, s=3.0)  # speed 2 m/s
    np.testing.assert_allclose(vo_noise(x[None], cfg.layout, cfg)[0], 9.0 * 0.01 * np.eye(3), rtol=1e-15)
    rel = AwareEKFConfig(sigma_vo=0.1, sigma_vo_rel=0.05)  # sigma^2 = 0.1^2 + (0.05 * 2)^2
    np.testing.assert_allclose(vo_noise(x[None], rel.layout, rel)[0], 9.0 * 0.02 * np.eye(3), rtol=1e-14)
    pos = AwareEKFConfig(sigma_vo=0.1, sigma_vo_rel=0.05, vo_measurement="position")  # no speed term for positions
    xp = np.zeros(pos.layout.n)
    xp[pos.layout.u] = [6.0, 0.0, 0.0]
    xp[pos.layout.lam] = math.log(3.0)
    np.testing.assert_allclose(vo_noise(xp[None], pos.layout, pos)[0], 9.0 * 0.01 * np.eye(3), rtol=1e-15)


@pytest.mark.parametrize("axes", [[0, 1], [0, 1, 2]])
def test_gnss_model_selects_the_position(axes):
    cfg = AwareEKFConfig(rotation="full")
    lay = cfg.layout
    x = _state(cfg)
    z, H = gnss_model(x[None], lay, axes)
    np.testing.assert_array_equal(z[0], x[axes])
    np.testing.assert_allclose(H[0], _num_jac(lambda v: gnss_model(v[None], lay, axes)[0][0], x), atol=1e-9)


@pytest.mark.parametrize("kw", _LAYOUTS)
def test_reopen_keeps_position_and_world_velocity(kw):
    cfg = AwareEKFConfig(scale0=0.8, rot0_deg=0.0, **kw)
    lay = cfg.layout
    x = _state(cfg)
    P = np.diag(np.linspace(0.1, 1.0, lay.n))
    F, xn, Pn = reopen_vo_frame(x[None], P[None], lay, cfg, _R0)
    np.testing.assert_array_equal(xn[0, 0:3], x[0:3])
    np.testing.assert_allclose(world_velocity(xn, lay, _R0)[0], world_velocity(x[None], lay, _R0)[0], atol=1e-14)
    assert xn[0, lay.lam] == math.log(0.8)
    np.testing.assert_allclose(Pn[0, lay.lam, lay.lam], cfg.sigma_lam0**2, rtol=1e-15)
    np.testing.assert_array_equal(Pn[0, 0:3, 0:3], P[0:3, 0:3])
    if lay.t is not None:  # t restarts at the position: it shares the position's covariance plus its prior
        np.testing.assert_allclose(Pn[0, lay.t, 0:3], P[0:3, 0:3], rtol=1e-15)
        np.testing.assert_allclose(Pn[0, lay.t, lay.t], P[0:3, 0:3] + cfg.sigma_t0**2 * np.eye(3), rtol=1e-15)
    # F is the Jacobian of the map (u depends on the old state through the world velocity)
    Fn = _num_jac(lambda v: reopen_vo_frame(v[None], P[None], lay, cfg, _R0)[1][0], x)
    np.testing.assert_allclose(F[0][0:3], Fn[0:3], atol=1e-9)
    np.testing.assert_allclose(F[0][lay.lam], Fn[lay.lam], atol=1e-9)


def test_initial_state_from_the_first_fix():
    cfg = AwareEKFConfig(rotation="yaw", vo_measurement="position", v0=(1.0, 0.0, 0.0), scale0=2.0, rot0_deg=90.0)
    lay = cfg.layout
    fix0 = np.array([[5.0, 6.0, 7.0], [np.nan] * 3])
    cov0 = np.broadcast_to(np.diag([0.4, 0.5, 0.6]), (2, 3, 3))
    x, P, from_fix = initial_state(lay, cfg, np.eye(3), fix0, cov0, [0, 1])
    np.testing.assert_array_equal(from_fix, [True, False])
    np.testing.assert_array_equal(x[0, 0:3], [5.0, 6.0, 7.0])
    np.testing.assert_array_equal(x[1, 0:3], [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(x[:, lay.t], x[:, 0:3])
    np.testing.assert_allclose(x[:, lay.u], [[0.0, -2.0, 0.0]] * 2, atol=1e-15)  # u = s R^T v, R = Rz(90)
    np.testing.assert_allclose(np.diagonal(P[0])[0:3], [0.4, 0.5, cfg.sigma_p0**2])  # the fix's xy, sigma_p0 on z
    np.testing.assert_allclose(np.diagonal(P[1])[0:3], [cfg.sigma_p0**2] * 3)
    x2, P2, _ = initial_state(lay, cfg, np.eye(3), fix0, cov0, [0, 1], scale0=(np.array([1.0, 4.0]), np.array([0.1, 0.2])))
    np.testing.assert_allclose(np.exp(x2[:, lay.lam]), [1.0, 4.0])
    np.testing.assert_allclose(P2[:, lay.lam, lay.lam], [0.01, 0.04])
    np.testing.assert_allclose(P2[:, 3, 3], (np.array([1.0, 4.0]) * cfg.sigma_v0) ** 2)
    with pytest.raises(InputError, match="scale0"):
        initial_state(lay, cfg, np.eye(3), fix0, cov0, [0, 1], scale0=(np.array([-1.0, 1.0]), np.array([0.1, 0.1])))


def _kalman_by_hand(x, P, y, H, R):
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    I_KH = np.eye(len(x)) - K @ H
    return x + K @ y, I_KH @ P @ I_KH.T + K @ R @ K.T, y @ np.linalg.inv(S) @ y


def test_gnss_update_is_the_kalman_update_and_gates():
    cfg = AwareEKFConfig(rotation="full", gnss_axes="xy", gate=GatePolicy("reject", 0.999, 2))
    lay = cfg.layout
    rng = np.random.default_rng(1)
    x = np.stack([_state(cfg, 1), _state(cfg, 2)])
    A = rng.normal(size=(lay.n, lay.n))
    P = np.stack([A @ A.T + np.eye(lay.n)] * 2)
    fix = x[:, 0:3] + np.array([[0.5, -0.3, 9.0], [80.0, 0.0, 0.0]])  # run 1: far outside the gate
    cov = np.broadcast_to(np.diag([0.5, 0.6, 0.7]), (2, 3, 3))
    ok = np.array([True, True])
    xn, Pn, nrej, info = gnss_update(x, P, fix, cov, ok, lay, cfg, np.zeros(2, dtype=np.int64))
    H = np.zeros((2, lay.n))
    H[0, 0] = H[1, 1] = 1.0
    ex, eP, enis = _kalman_by_hand(x[0], P[0], fix[0, :2] - x[0, :2], H, cov[0][:2, :2])
    np.testing.assert_allclose(xn[0], ex, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Pn[0], eP, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(info.nis[0], enis, rtol=1e-12)
    np.testing.assert_array_equal(xn[1], x[1])  # rejected: unchanged
    np.testing.assert_array_equal(Pn[1], P[1])
    np.testing.assert_array_equal(info.accepted, [True, False])
    np.testing.assert_array_equal(info.rejected, [False, True])
    np.testing.assert_array_equal(nrej, [0, 1])
    # after max_consecutive_rejects refusals in a row the fix is forced in, the position widened by y^2 first
    xf, _, nrej, info = gnss_update(x, P, fix, cov, ok, lay, cfg, np.array([0, 2]))
    assert info.accepted[1] and nrej[1] == 0
    assert abs(xf[1, 0] - fix[1, 0]) < 0.05 * 80.0


def test_vo_velocity_update_is_one_linear_kalman_update():
    cfg = AwareEKFConfig(sigma_vo=0.2, iterations=3)
    lay = cfg.layout
    x = _state(cfg)
    P = np.diag(np.linspace(0.2, 1.5, lay.n))
    z = x[lay.u] + np.array([0.1, -0.2, 0.05])
    xn, Pn, info = vo_update(x[None], P[None], z[None], np.array([True]), lay, cfg, _R0)
    H = np.zeros((3, lay.n))
    H[:, lay.u] = np.eye(3)
    R = math.exp(2 * x[lay.lam]) * 0.04 * np.eye(3)  # s^2 sigma^2 I
    ex, eP, enis = _kalman_by_hand(x, P, z - x[lay.u], H, R)
    np.testing.assert_allclose(xn[0], ex, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(Pn[0], eP, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(info.nis[0], enis, rtol=1e-12)
    xs, Ps, info = vo_update(x[None], P[None], z[None], np.array([False]), lay, cfg, _R0)
    np.testing.assert_array_equal(xs[0], x)
    assert np.isnan(info.nis[0]) and not info.accepted[0]


def test_vo_position_update_iterates_to_the_gauss_newton_point():
    """With many iterations the update solves ``min |z - h(x')|^2_R + |x' - x|^2_P`` (its gradient vanishes)."""
    cfg = AwareEKFConfig(rotation="full", vo_measurement="position", iterations=30, sigma_vo=0.3)
    lay = cfg.layout
    x = _state(cfg, 4)
    P = np.diag(np.linspace(0.05, 0.4, lay.n))
    z = vo_position_model(x[None], lay, _R0)[0][0] + np.array([0.4, -0.3, 0.2])
    xn, _, _ = vo_update(x[None], P[None], z[None], np.array([True]), lay, cfg, _R0)
    h, H = vo_position_model(xn, lay, _R0)
    R = vo_noise(x[None], lay, cfg)[0]
    grad = -H[0].T @ np.linalg.solve(R, z - h[0]) + np.linalg.solve(P, xn[0] - x)
    assert np.abs(grad).max() < 1e-8 * np.abs(np.linalg.solve(P, xn[0] - x)).max()
    one = AwareEKFConfig(rotation="full", vo_measurement="position", iterations=1, sigma_vo=0.3)
    x1, P1, _ = vo_update(x[None], P[None], z[None], np.array([True]), lay, one, _R0)
    _, H0 = vo_position_model(x[None], lay, _R0)
    ex, eP, _ = _kalman_by_hand(x, P, z - vo_position_model(x[None], lay, _R0)[0][0], H0[0], R)
    np.testing.assert_allclose(x1[0], ex, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(P1[0], eP, rtol=1e-9, atol=1e-12)


def test_filter_object_runs_its_pure_steps():
    cfg = AwareEKFConfig(rotation="full")
    lay = cfg.layout
    x = np.stack([_state(cfg, 5), _state(cfg, 6)])
    P = np.broadcast_to(np.diag(np.linspace(0.1, 1.0, lay.n)), (2, lay.n, lay.n)).copy()
    kf = AwareEKF(x, P, cfg, _R0)
    np.testing.assert_array_equal(kf.F, np.broadcast_to(np.eye(lay.n), (2, lay.n, lay.n)))
    kf.predict(0.1)
    F, xp, Pp = ekf_predict(x, P, 0.1, lay, cfg, _R0)
    np.testing.assert_array_equal(kf.F, F)
    np.testing.assert_array_equal(kf.x_prior, xp)
    np.testing.assert_array_equal(kf.x, xp)
    z = xp[:, lay.u] + 0.1
    ok = np.array([True, False])
    kf.update_vo(z, ok)
    xe, Pe, _ = vo_update(xp, Pp, z, ok, lay, cfg, _R0)
    np.testing.assert_array_equal(kf.x, xe)
    np.testing.assert_array_equal(kf.P, Pe)
    np.testing.assert_array_equal(kf.x_prior, xp)  # the update leaves the prior as it was
    fix = xe[:, 0:3] + 0.2
    cov = np.broadcast_to(np.eye(3), (2, 3, 3))
    kf.update_gnss(fix, cov, np.array([True, True]))
    xg, Pg, _, _ = gnss_update(xe, Pe, fix, cov, np.array([True, True]), lay, cfg, np.zeros(2, dtype=np.int64))
    np.testing.assert_array_equal(kf.x, xg)
    np.testing.assert_array_equal(kf.P, Pg)


def test_run_records_one_smoother_step_per_frame_and_half_step():
    t = np.arange(6) * 0.1
    vo = np.column_stack([t, np.zeros(6), np.zeros(6)])
    vo[3] = np.nan  # no VO velocity at frames 3 and 4: whole steps there
    g = np.column_stack([2 * t, np.zeros(6), np.zeros(6)])
    res = run_aware_ekf(t, vo, g, 1.0, keep_steps=True, segment=np.array([0, 0, 0, -1, 1, 1]))
    # frames 1, 2, 5: half step (-1) + frame step; 3: frame step; 4 (a restart): whole step (-1), re-open, frame
    np.testing.assert_array_equal(res.steps["frame"], [0, -1, 1, -1, 2, 3, -1, 4, -1, 5])
    np.testing.assert_array_equal(res.steps["x_filt"][res.steps["frame"] >= 0], res.x)


def test_vo_velocity_from_positions_and_segments():
    t = np.array([0.0, 0.5, 1.0, 2.0])
    p = np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0], [4.0, 0, 0]])
    v, ok = vo_velocity_from_positions(t, p)
    np.testing.assert_array_equal(v[1:, 0], [2.0, 4.0, 1.0])
    np.testing.assert_array_equal(ok, [False, True, True, True])
    v, ok = vo_velocity_from_positions(t, p, segment=np.array([0, 0, 1, 1]))
    np.testing.assert_array_equal(ok, [False, True, False, True])


def test_check_filter_arrays_names_the_argument():
    t = np.arange(4) * 0.1
    with pytest.raises(InputError, match="gnss_pos"):
        check_filter_arrays(t, np.zeros((4, 3)), np.zeros((3, 3)), 1.0)
    with pytest.raises(InputError, match="t_s"):
        check_filter_arrays(t[::-1], np.zeros((4, 3)), np.zeros((4, 3)), 1.0)
    _, vo, g, c, has_fix, batched = check_filter_arrays(t, np.zeros((2, 4, 3)), np.zeros((4, 3)), 2.0)
    assert vo.shape == g.shape == (2, 4, 3) and c.shape == (2, 4, 3, 3) and batched
    np.testing.assert_array_equal(c[1, 3], 4.0 * np.eye(3))
