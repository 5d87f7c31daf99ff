"""Frame-to-keyframe tracking kernels: the Gauss-Newton system of the photometric alignment and the optical-flow
metrics of a relative pose (conventions: :mod:`bslam.dso.builtin.kernels`)."""

from __future__ import annotations

import numpy as np
from numba import njit

from .basics import huber_energy, huber_weight, inside, sample3


@njit(cache=True, nogil=True)
def track_accumulate(img3, u, v, rho, ref_vals, ref_w, pattern, R, t, fx, fy, cx, cy, A, B, huber, cutoff):
    """Gauss-Newton system of the frame-to-keyframe alignment on one pyramid level.

    Residual per pattern pixel ``k`` of point ``i`` (reference frame = newest keyframe):
    ``r = I_new(pi(R ray_k + t rho_i)) - A ref_vals[i,k] - B`` with unknowns
    ``(xi (6), alpha = log A, beta = B)``:
    ``dr/dxi = [gu, gv] . d(u,v)/dxi``, ``dr/dalpha = -A ref``, ``dr/dbeta = -1``.

    Points whose mean Huber energy per pattern pixel exceeds ``cutoff^2`` are outliers: they add
    ``cutoff^2`` per pixel to the energy and nothing to the system.

    Returns ``H (8,8)``, ``g (8)``, energy, n_inlier_points, n_outlier_points, n_visible_points.
    """
    n = u.shape[0]
    p = pattern.shape[0]
    h, w = img3.shape[0], img3.shape[1]
    H = np.zeros((8, 8))
    g = np.zeros(8)
    E = 0.0
    n_in = 0
    n_out = 0
    n_vis = 0
    J = np.zeros((p, 8))
    rr = np.zeros(p)
    ww = np.zeros(p)
    for i in range(n):
        ok = True
        e_pt = 0.0
        for k in range(p):
            ru = (u[i] + pattern[k, 0] - cx) / fx
            rv = (v[i] + pattern[k, 1] - cy) / fy
            qx = R[0, 0] * ru + R[0, 1] * rv + R[0, 2] + t[0] * rho[i]
            qy = R[1, 0] * ru + R[1, 1] * rv + R[1, 2] + t[1] * rho[i]
            qz = R[2, 0] * ru + R[2, 1] * rv + R[2, 2] + t[2] * rho[i]
            if qz <= 1e-6:
                ok = False
                break
            x = qx / qz
            y = qy / qz
            un = fx * x + cx
            vn = fy * y + cy
            if not inside(un, vn, w, h, 1.0):
                ok = False
                break
            iv, gu, gv = sample3(img3, un, vn)
            r = iv - A * ref_vals[i, k] - B
            rp = rho[i] / qz  # inverse depth in the new frame
            gx = gu * fx
            gy = gv * fy
            J[k, 0] = gx * rp
            J[k, 1] = gy * rp
            J[k, 2] = -rp * (gx * x + gy * y)
            J[k, 3] = -gx * x * y - gy * (1.0 + y * y)
            J[k, 4] = gx * (1.0 + x * x) + gy * x * y
            J[k, 5] = -gx * y + gy * x
            J[k, 6] = -A * ref_vals[i, k]
            J[k, 7] = -1.0
            rr[k] = r
            ww[k] = ref_w[i, k] * huber_weight(r, huber)
            e_pt += ref_w[i, k] * huber_energy(r, huber)
        if not ok:
            continue
        n_vis += 1
        if e_pt > cutoff * cutoff * p:
            n_out += 1
            E += cutoff * cutoff * p
            continue
        n_in += 1
        E += e_pt
        for k in range(p):
            wk = ww[k]
            for a in range(8):
                ja = J[k, a] * wk
                g[a] += ja * rr[k]
                for b in range(a, 8):
                    H[a, b] += ja * J[k, b]
    for a in range(8):
        for b in range(a):
            H[a, b] = H[b, a]
    return H, g, E, n_in, n_out, n_vis


@njit(cache=True, nogil=True)
def flow_metrics(u, v, rho, R, t, fx, fy, cx, cy):
    """Mean squared optical flow [px^2] of points under ``(R, t)`` and under ``(I, t)`` alone.

    Used for keyframe selection (paper, sec. 3.3 "keyframe creation"): the full flow ``f`` and the
    rotation-compensated flow ``f_t``.
    """
    n = u.shape[0]
    sf = 0.0
    st = 0.0
    m = 0
    for i in range(n):
        ru = (u[i] - cx) / fx
        rv = (v[i] - cy) / fy
        qx = R[0, 0] * ru + R[0, 1] * rv + R[0, 2] + t[0] * rho[i]
        qy = R[1, 0] * ru + R[1, 1] * rv + R[1, 2] + t[1] * rho[i]
        qz = R[2, 0] * ru + R[2, 1] * rv + R[2, 2] + t[2] * rho[i]
        tz = 1.0 + t[2] * rho[i]
        if qz <= 1e-6 or tz <= 1e-6:
            continue
        du = fx * qx / qz + cx - u[i]
        dv = fy * qy / qz + cy - v[i]
        sf += du * du + dv * dv
        du = fx * (ru + t[0] * rho[i]) / tz + cx - u[i]
        dv = fy * (rv + t[1] * rho[i]) / tz + cy - v[i]
        st += du * du + dv * dv
        m += 1
    if m == 0:
        return 0.0, 0.0, 0
    return sf / m, st / m, m
