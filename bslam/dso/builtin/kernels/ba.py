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
    for i in range(n):
        hh = host[i]
        for tt in range(nfr):
            if tt == hh or not res_on[i, tt]:
                continue
            img = imgs[slot[tt]]
            A = Ath[hh, tt]
            bh = bh_abs[hh]
            bt = bh_abs[tt]
            R = Rth[hh, tt]  # views taken once per residual block, not per pattern pixel
            tv = tth[hh, tt]
            R0 = Rth0[hh, tt]
            tv0 = tth0[hh, tt]
            adm = Ad[hh, tt]
            rho_i = rho[i]
            ok = True
            e_pt = 0.0
            for k in range(p):
                ru = (u[i] + pattern[k, 0] - cx) / fx
                rv = (v[i] + pattern[k, 1] - cy) / fy
                qx = R[0, 0] * ru + R[0, 1] * rv + R[0, 2] + tv[0] * rho_i
                qy = R[1, 0] * ru + R[1, 1] * rv + R[1, 2] + tv[1] * rho_i
                qz = R[2, 0] * ru + R[2, 1] * rv + R[2, 2] + tv[2] * rho_i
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
                    qz0 = R0[2, 0] * ru + R0[2, 1] * rv + R0[2, 2] + tv0[2] * rho_i
                    if qz0 <= 1e-6:
                        ok = False
                        break
                    x = (R0[0, 0] * ru + R0[0, 1] * rv + R0[0, 2] + tv0[0] * rho_i) / qz0
                    y = (R0[1, 0] * ru + R0[1, 1] * rv + R0[1, 2] + tv0[1] * rho_i) / qz0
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
                    # host block: -J_xi Ad(T_th)
                    for c in range(6):
                        Jr[c, k] = -(j0 * adm[0, c] + j1 * adm[1, c] + j2 * adm[2, c]
                                     + j3 * adm[3, c] + j4 * adm[4, c] + j5 * adm[5, c])
                    Jr[6, k] = A * ihb
                    Jr[7, k] = A
                    Jd[k] = (gx * (tv0[0] - x * tv0[2]) + gy * (tv0[1] - y * tv0[2])) / qz0
            if not ok:
                continue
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
    for i in range(n):
        if Hpp[i] <= 1e-12:
            continue
        inv = 1.0 / (Hpp[i] * (1.0 + lam_p))
        nz = 0
        for a in range(m):
            if Hpf[i, a] != 0.0:
                idx[nz] = a
                nz += 1
        for ia in range(nz):
            a = idx[ia]
            fa = Hpf[i, a] * inv
            gs[a] -= fa * bp[i]
            for ib in range(nz):
                b = idx[ib]
                Hs[a, b] -= fa * Hpf[i, b]
    return Hs, gs
