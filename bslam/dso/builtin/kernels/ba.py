"""Windowed bundle-adjustment kernels: the photometric residuals' Gauss-Newton blocks over the active window and
the Schur complement of the point (inverse-depth) blocks (conventions: :mod:`bslam.dso.builtin.kernels`)."""

from __future__ import annotations

import numpy as np
from numba import njit

from .basics import huber_energy, huber_weight, inside, sample3


@njit(cache=True)
def ba_accumulate(imgs, slot, host, u, v, rho, hvals, hw, res_on, pattern,
                  Rth, tth, Ath, Ad, bh_abs, fx, fy, cx, cy, huber, nfr, want_jac, Rth0, tth0):
    """Photometric bundle-adjustment system over a window of ``nfr`` keyframes (paper, sec. 2.3).

    For each active point ``i`` (host keyframe ``h = host[i]``) and each other keyframe ``t`` with
    ``res_on[i, t]``, the 8 pattern residuals ``r = I_t[p'] - b_t - A_th (hvals[i,k] - b_h)`` are
    linearised in the absolute keyframe parameters ``x_f = (xi_f (6), a_f, b_f)`` and the point's
    inverse depth. With ``T_th <- exp(xi_t) T_th exp(-xi_h)``:
    ``dr/dxi_t = J_xi`` and ``dr/dxi_h = -J_xi Ad(T_th)``; ``dr/da_t = -A (I_h - b_h)``,
    ``dr/da_h = +A (I_h - b_h)``, ``dr/db_t = -1``, ``dr/db_h = A``;
    ``dr/drho = [gu,gv] . d(u,v)/drho`` with ``du/drho = fx (t_x - x t_z) / q_z``.

    The residual and the image gradient ``[gu, gv]`` are evaluated at the current relative poses
    ``Rth, tth``; the geometric factors ``d(u,v)/d(xi, rho)`` at the linearisation poses
    ``Rth0, tth0`` (with ``Ad`` their adjoints): first-estimate Jacobians (paper sec. 2.3) when those
    are the keyframes' first estimates, plain Gauss-Newton when they are ``Rth, tth`` themselves.
    Evaluated at one pose per keyframe for every residual, the system keeps the gauge (pose and
    scale) unobservable: its null space is the same in every optimisation and in the prior.

    Returns
    -------
    H (8F,8F), g (8F) : frame block of the normal equations (sum of w J^T J, w J^T r)
    Hpp (N,), bp (N,), Hpf (N, 8F) : point blocks (for the Schur complement over inverse depths)
    E : total Huber energy; e_res (N,F): energy per point/target (NaN where out of bounds)
    """
    n = u.shape[0]
    p = pattern.shape[0]
    nf8 = 8 * nfr
    H = np.zeros((nf8, nf8))
    g = np.zeros(nf8)
    Hpp = np.zeros(n)
    bp = np.zeros(n)
    Hpf = np.zeros((n, nf8)) if want_jac else np.zeros((1, nf8))
    e_res = np.full((n, nfr), np.nan)
    E = 0.0
    hgt = imgs.shape[1]
    wid = imgs.shape[2]
    Jr = np.zeros((16, p))  # Jacobian rows of one residual block, parameter-major: Jr[a, k]
    Jw = np.zeros((16, p))  # the same times the pattern pixel's weight
    Jd = np.zeros(p)
    rr = np.zeros(p)
    ww = np.zeros(p)
    col = np.zeros(16, dtype=np.int64)  # column in H of the block's 16 parameters (host 8, target 8)
    rus = np.zeros(p)  # the point's pattern rays, the same for every target
    rvs = np.zeros(p)
    for i in range(n):
        hh = host[i]
        for k in range(p):
            rus[k] = (u[i] + pattern[k, 0] - cx) / fx
            rvs[k] = (v[i] + pattern[k, 1] - cy) / fy
        for tt in range(nfr):
            if tt == hh or not res_on[i, tt]:
                continue
            img = imgs[slot[tt]]
            A = Ath[hh, tt]
            bh = bh_abs[hh]
            bt = bh_abs[tt]
            # the block's poses as scalars, read once per block (not per pattern pixel)
            R = Rth[hh, tt]
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = (R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2],
                                                           R[2, 0], R[2, 1], R[2, 2])
            tv = tth[hh, tt]
            t0, t1, t2 = tv[0], tv[1], tv[2]
            R0 = Rth0[hh, tt]
            s00, s01, s02, s10, s11, s12, s20, s21, s22 = (R0[0, 0], R0[0, 1], R0[0, 2], R0[1, 0], R0[1, 1],
                                                           R0[1, 2], R0[2, 0], R0[2, 1], R0[2, 2])
            tv0 = tth0[hh, tt]
            u0, u1, u2 = tv0[0], tv0[1], tv0[2]
            adm = Ad[hh, tt]
            rho_i = rho[i]
            ok = True
            e_pt = 0.0
            for k in range(p):
                ru = rus[k]
                rv = rvs[k]
                qx = r00 * ru + r01 * rv + r02 + t0 * rho_i
                qy = r10 * ru + r11 * rv + r12 + t1 * rho_i
                qz = r20 * ru + r21 * rv + r22 + t2 * rho_i
                if qz <= 1e-6:
                    ok = False
                    break
                x = qx / qz
                y = qy / qz
                un = fx * x + cx
                vn = fy * y + cy
                if not inside(un, vn, wid, hgt, 1.0):
                    ok = False
                    break
                it, gu, gv = sample3(img, un, vn)
                ihb = hvals[i, k] - bh
                r = it - bt - A * ihb
                rr[k] = r
                wk = hw[i, k] * huber_weight(r, huber)
                ww[k] = wk
                e_pt += hw[i, k] * huber_energy(r, huber)
                if want_jac:
                    # geometric factors at the linearisation poses
                    qz0 = s20 * ru + s21 * rv + s22 + u2 * rho_i
                    if qz0 <= 1e-6:
                        ok = False
                        break
                    x = (s00 * ru + s01 * rv + s02 + u0 * rho_i) / qz0
                    y = (s10 * ru + s11 * rv + s12 + u1 * rho_i) / qz0
                    rp = rho_i / qz0
                    gx = gu * fx
                    gy = gv * fy
                    j0 = gx * rp
                    j1 = gy * rp
                    j2 = -rp * (gx * x + gy * y)
                    j3 = -gx * x * y - gy * (1.0 + y * y)
                    j4 = gx * (1.0 + x * x) + gy * x * y
                    j5 = -gx * y + gy * x
                    # target block
                    Jr[8, k] = j0
                    Jr[9, k] = j1
                    Jr[10, k] = j2
                    Jr[11, k] = j3
                    Jr[12, k] = j4
                    Jr[13, k] = j5
                    Jr[14, k] = -A * ihb
                    Jr[15, k] = -1.0
                    Jr[6, k] = A * ihb
                    Jr[7, k] = A
                    Jd[k] = (gx * (u0 - x * u2) + gy * (u1 - y * u2)) / qz0
            if not ok:
                continue
            if want_jac:
                # host block: -J_xi Ad(T_th), one adjoint column at a time for the block's pixels
                for c in range(6):
                    a0, a1, a2, a3, a4, a5 = adm[0, c], adm[1, c], adm[2, c], adm[3, c], adm[4, c], adm[5, c]
                    for k in range(p):
                        Jr[c, k] = -(Jr[8, k] * a0 + Jr[9, k] * a1 + Jr[10, k] * a2
                                     + Jr[11, k] * a3 + Jr[12, k] * a4 + Jr[13, k] * a5)
            e_res[i, tt] = e_pt
            E += e_pt
            if not want_jac:
                continue
            # Every sum below adds this block's pattern pixels k = 0..p-1 in order onto the running total, the same
            # floating-point operations in the same order as a pixel-by-pixel update (results bit for bit equal);
            # summing over k innermost keeps each total in a register instead of a load and store per pixel.
            hpp = Hpp[i]
            bpi = bp[i]
            for k in range(p):
                wk = ww[k]
                jd = Jd[k]
                hpp += wk * jd * jd
                bpi += wk * jd * rr[k]
            Hpp[i] = hpp
            bp[i] = bpi
            for a in range(8):
                col[a] = 8 * hh + a
                col[8 + a] = 8 * tt + a
            for a in range(16):
                for k in range(p):
                    Jw[a, k] = Jr[a, k] * ww[k]
            for a in range(16):
                ia = col[a]
                ga = g[ia]
                fa = Hpf[i, ia]
                for k in range(p):
                    ga += Jw[a, k] * rr[k]
                    fa += Jw[a, k] * Jd[k]
                g[ia] = ga
                Hpf[i, ia] = fa
                for b in range(a, 16):
                    ib = col[b]
                    hab = H[ia, ib]
                    for k in range(p):
                        hab += Jw[a, k] * Jr[b, k]
                    H[ia, ib] = hab
    if want_jac:
        # the accumulation above filled (ia, ib) with a <= b only; blocks (h,t) with h > t landed
        # below the diagonal. Symmetrise: H = U + U^T - diag(U).
        Hs = H + H.T
        for a in range(nf8):
            Hs[a, a] = H[a, a]
        H = Hs
    return H, g, Hpp, bp, Hpf, E, e_res


@njit(cache=True)
def schur_points(H, g, Hpp, bp, Hpf, lam_p):
    """Reduced frame system ``H - sum_i Hpf_i^T Hpf_i / Hpp_i``, ``g - sum_i Hpf_i^T bp_i / Hpp_i``.

    The Schur complement over the (block-diagonal) inverse depths of **all** points whose
    residuals were accumulated into ``H, g``; ``Hpp`` is damped by ``(1 + lam_p)``. A point with
    ``Hpp <= 1e-12`` (depth unobservable) cannot be eliminated and is skipped, so its frame terms stay
    in ``H`` as if its depth were known: a caller that builds a prior must accumulate ``H, g`` over
    the points it keeps only (see ``Window.marginalize_points``).
    """
    n = Hpp.shape[0]
    m = H.shape[0]
    Hs = H.copy()
    gs = g.copy()
    idx = np.empty(m, dtype=np.int64)
    val = np.empty(m)  # the point's nonzero frame terms, gathered (the same values as Hpf[i, idx])
    for i in range(n):
        if Hpp[i] <= 1e-12:
            continue
        inv = 1.0 / (Hpp[i] * (1.0 + lam_p))
        nz = 0
        for a in range(m):
            if Hpf[i, a] != 0.0:
                idx[nz] = a
                val[nz] = Hpf[i, a]
                nz += 1
        bpi = bp[i]
        for ia in range(nz):
            a = idx[ia]
            fa = val[ia] * inv
            gs[a] -= fa * bpi
            for ib in range(nz):
                Hs[a, idx[ib]] -= fa * val[ib]
    return Hs, gs
