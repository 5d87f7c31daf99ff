"""Windowed bundle-adjustment kernels: the photometric residuals' Gauss-Newton blocks over the active window and
the Schur complement of the point (inverse-depth) blocks (conventions: :mod:`bslam.dso.builtin.kernels`)."""

from __future__ import annotations

import numpy as np

from bslam.backend import numba_module, parallel_kernel

from .basics import huber_energy, huber_weight, inside, sample3

_nb = numba_module()  # bslam's threading-layer order (bslam.backend), before a parallel kernel starts numba's pool
njit, prange = _nb.njit, _nb.prange

#: the two halves of a keyframe's 8 parameter rows in a block, as frame-sum owners (see ba_accumulate)
_ROWS = np.array([[0, 3, 4, 7], [1, 2, 5, 6]], dtype=np.int64)


@parallel_kernel(cache=True)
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
    hgt = imgs.shape[1]
    wid = imgs.shape[2]
    # the residual blocks (point i, target tt) in the order of a loop over the points, then the targets:
    # point i's blocks are off[i] .. off[i+1]-1
    off = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        c = 0
        for tt in range(nfr):
            if tt != host[i] and res_on[i, tt]:
                c += 1
        off[i + 1] = off[i] + c
    nb = off[n]
    blk_t = np.empty(nb, dtype=np.int64)
    for i in range(n):
        c = off[i]
        for tt in range(nfr):
            if tt != host[i] and res_on[i, tt]:
                blk_t[c] = tt
                c += 1
    blk_ok = np.zeros(nb, dtype=np.bool_)
    blk_e = np.zeros(nb)
    nbj = nb if want_jac else 1
    JR = np.empty((nbj, 16, p))  # each block's Jacobian rows, parameter-major: JR[b, a, k]
    RR = np.empty((nbj, p))  # its residuals, weights and inverse-depth derivatives per pattern pixel
    WW = np.empty((nbj, p))
    JD = np.empty((nbj, p))
    # 1) residuals and Jacobians, a point per iteration on any thread: nothing here sums across points (a
    # point's Hpp, bp add its own blocks in target order), so every value has the bits of a loop in order
    for i in prange(n):
        hh = host[i]
        rus = np.empty(p)  # the point's pattern rays, the same for every target
        rvs = np.empty(p)
        for k in range(p):
            rus[k] = (u[i] + pattern[k, 0] - cx) / fx
            rvs[k] = (v[i] + pattern[k, 1] - cy) / fy
        for bi in range(off[i], off[i + 1]):
            tt = blk_t[bi]
            jb = bi if want_jac else 0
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
                e_pt += hw[i, k] * huber_energy(r, huber)
                if want_jac:
                    RR[jb, k] = r
                    WW[jb, k] = hw[i, k] * huber_weight(r, huber)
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
                    # target block
                    JR[jb, 8, k] = gx * rp
                    JR[jb, 9, k] = gy * rp
                    JR[jb, 10, k] = -rp * (gx * x + gy * y)
                    JR[jb, 11, k] = -gx * x * y - gy * (1.0 + y * y)
                    JR[jb, 12, k] = gx * (1.0 + x * x) + gy * x * y
                    JR[jb, 13, k] = -gx * y + gy * x
                    JR[jb, 14, k] = -A * ihb
                    JR[jb, 15, k] = -1.0
                    JR[jb, 6, k] = A * ihb
                    JR[jb, 7, k] = A
                    JD[jb, k] = (gx * (u0 - x * u2) + gy * (u1 - y * u2)) / qz0
            if not ok:
                continue
            blk_ok[bi] = True
            blk_e[bi] = e_pt
            e_res[i, tt] = e_pt
            if not want_jac:
                continue
            # host block: -J_xi Ad(T_th), one adjoint column at a time for the block's pixels
            for c in range(6):
                a0, a1, a2, a3, a4, a5 = adm[0, c], adm[1, c], adm[2, c], adm[3, c], adm[4, c], adm[5, c]
                for k in range(p):
                    JR[jb, c, k] = -(JR[jb, 8, k] * a0 + JR[jb, 9, k] * a1 + JR[jb, 10, k] * a2
                                     + JR[jb, 11, k] * a3 + JR[jb, 12, k] * a4 + JR[jb, 13, k] * a5)
            # Every sum below adds this block's pattern pixels k = 0..p-1 in order onto the running total, the same
            # floating-point operations in the same order as a pixel-by-pixel update (results bit for bit equal);
            # summing over k innermost keeps each total in a register instead of a load and store per pixel.
            hpp = Hpp[i]
            bpi = bp[i]
            for k in range(p):
                wk = WW[jb, k]
                jd = JD[jb, k]
                hpp += wk * jd * jd
                bpi += wk * jd * RR[jb, k]
            Hpp[i] = hpp
            bp[i] = bpi
    # the total energy: the blocks in order
    E = 0.0
    for bi in range(nb):
        if blk_ok[bi]:
            E += blk_e[bi]
    if want_jac:
        # 2) the frame sums. Each entry of g, Hpf and H has one owner, which adds the blocks' terms to it in the
        # order of the blocks, as a single loop over them does: the totals are the same bits. An owner is a
        # keyframe with half of its 8 parameter rows (_ROWS: the halves hold as many entries of the upper
        # triangle, for a host block 50 of 100, for a target block 18 of 36), so 2 F owners share the work.
        for own in prange(2 * nfr):
            f = own // 2
            half = own % 2
            col = np.empty(16, dtype=np.int64)  # column in H of the block's 16 parameters (host 8, target 8)
            jw = np.empty(p)  # one Jacobian row times the pattern pixels' weights
            for i in range(n):
                hh = host[i]
                for bi in range(off[i], off[i + 1]):
                    if not blk_ok[bi]:
                        continue
                    tt = blk_t[bi]
                    if hh == f:
                        base = 0
                    elif tt == f:
                        base = 8
                    else:
                        continue
                    for a in range(8):
                        col[a] = 8 * hh + a
                        col[8 + a] = 8 * tt + a
                    for ra in range(4):
                        a = base + _ROWS[half, ra]
                        ia = col[a]
                        for k in range(p):
                            jw[k] = JR[bi, a, k] * WW[bi, k]
                        ga = g[ia]
                        fa = Hpf[i, ia]
                        for k in range(p):
                            ga += jw[k] * RR[bi, k]
                            fa += jw[k] * JD[bi, k]
                        g[ia] = ga
                        Hpf[i, ia] = fa
                        for b in range(a, 16):
                            ib = col[b]
                            hab = H[ia, ib]
                            for k in range(p):
                                hab += jw[k] * JR[bi, b, k]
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
