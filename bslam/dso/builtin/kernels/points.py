"""Immature-point kernels: the epipolar depth search (:func:`trace_points`) and the inverse-depth refinement of
points against the window's frames (:func:`refine_points`) (conventions: :mod:`bslam.dso.builtin.kernels`)."""

from __future__ import annotations

import numpy as np

from bslam.backend import numba_module, parallel_kernel

from .basics import huber_energy, huber_weight, inside, sample1, sample3

_nb = numba_module()  # bslam's threading-layer order (bslam.backend), before a parallel kernel starts numba's pool
njit, prange = _nb.njit, _nb.prange


@parallel_kernel(cache=True, nogil=True)
def trace_points(img3, u, v, rho_min, rho_max, hvals, hgrad, pattern, R, t, A, B, fx, fy, cx, cy,
                 max_search_px, huber, energy_th, min_quality_gap):
    """Epipolar search of candidate (immature) points in a new frame (depth filter, paper sec. 3.3).

    For each candidate with inverse-depth interval ``[rho_min, rho_max]`` (``rho_max = inf``
    when unknown) the epipolar segment in the new frame is scanned in 1-pixel steps; the step
    with the lowest pattern SSD (Huber) is refined by 1-D Gauss-Newton along the line and the
    interval is shrunk to the positions ``best +- err`` where the error bound
    ``err = 0.2 + 0.2 (g.d_perp)^2/(g.d)^2 + c / |g.d|`` grows when the image gradient ``g`` is
    orthogonal to the epipolar direction ``d`` (paper: "the geometric error depends on the
    gradient direction").

    Returns
    -------
    new_min, new_max : updated intervals (unchanged where the search was not possible)
    status : 0 good, 1 out of bounds, 2 skipped (line too short: nothing to learn),
             3 outlier (no acceptable match), 4 bad conditioning
    quality : second-best / best energy (>= 1; large = unambiguous)
    interval_px : length [px] of the uncertainty interval in the new frame
    """
    n = u.shape[0]
    p = pattern.shape[0]
    hgt, wid = img3.shape[0], img3.shape[1]
    new_min = rho_min.copy()
    new_max = rho_max.copy()
    status = np.zeros(n, dtype=np.int8)
    quality = np.zeros(n)
    interval_px = np.full(n, np.inf)
    # the points are independent (no sum runs across them): each one's search runs on any thread, its results
    # are the same bits as in a loop over the points in order
    for i in prange(n):
        energies = np.empty(512)  # per point (thread): energies[0..steps] is written before it is read
        ru = (u[i] - cx) / fx
        rv = (v[i] - cy) / fy
        px = R[0, 0] * ru + R[0, 1] * rv + R[0, 2]
        py = R[1, 0] * ru + R[1, 1] * rv + R[1, 2]
        pz = R[2, 0] * ru + R[2, 1] * rv + R[2, 2]
        # first end: rho_min
        qz = pz + t[2] * rho_min[i]
        if qz <= 1e-6:
            status[i] = 1
            continue
        u1 = fx * (px + t[0] * rho_min[i]) / qz + cx
        v1 = fy * (py + t[1] * rho_min[i]) / qz + cy
        if np.isfinite(rho_max[i]):
            qz2 = pz + t[2] * rho_max[i]
            if qz2 <= 1e-6:
                # the near end lies behind the camera: clip to a point in front
                rmx = (1e-3 - pz) / t[2] if t[2] < 0 else rho_max[i]
                qz2 = pz + t[2] * rmx
                if qz2 <= 1e-6:
                    status[i] = 1
                    continue
            else:
                rmx = rho_max[i]
            u2 = fx * (px + t[0] * rmx) / qz2 + cx
            v2 = fy * (py + t[1] * rmx) / qz2 + cy
        else:
            # unknown near bound: direction from a slightly larger inverse depth, fixed length
            rr_ = rho_min[i] + 0.01 * max(rho_min[i], 1e-3) + 1e-3
            qz2 = pz + t[2] * rr_
            if qz2 <= 1e-6:
                status[i] = 1
                continue
            u2 = fx * (px + t[0] * rr_) / qz2 + cx
            v2 = fy * (py + t[1] * rr_) / qz2 + cy
            dd = np.sqrt((u2 - u1) ** 2 + (v2 - v1) ** 2)
            if dd < 1e-9:
                status[i] = 4
                continue
            u2 = u1 + (u2 - u1) / dd * max_search_px
            v2 = v1 + (v2 - v1) / dd * max_search_px
        length = np.sqrt((u2 - u1) ** 2 + (v2 - v1) ** 2)
        if length < 1e-9:
            status[i] = 2
            continue
        du = (u2 - u1) / length
        dv = (v2 - v1) / length
        # conditioning from the host gradient (approximately rotated into the new frame)
        gdot = hgrad[i, 0] * du + hgrad[i, 1] * dv
        gperp = -hgrad[i, 0] * dv + hgrad[i, 1] * du
        a2 = gdot * gdot
        b2 = gperp * gperp
        if a2 < 1e-6:
            status[i] = 4
            continue
        err_px = 0.2 + 0.2 * b2 / a2 + 2.0 / np.sqrt(a2)
        if length < 1.5 * err_px and np.isfinite(rho_max[i]):
            status[i] = 2
            interval_px[i] = length
            continue
        # widen the segment by the error bound on both ends, clip to the image
        su = u1 - du * err_px
        sv = v1 - dv * err_px
        steps = int(length + 2.0 * err_px) + 1
        if steps > 511:
            steps = 511
        best_e = 1e30
        best_k = -1
        for s in range(steps + 1):
            uu = su + du * s
            vv = sv + dv * s
            e = 0.0
            bad = False
            for k in range(p):
                us = uu + pattern[k, 0]
                vs = vv + pattern[k, 1]
                if not inside(us, vs, wid, hgt, 1.0):
                    bad = True
                    break
                r = sample1(img3, us, vs) - A * hvals[i, k] - B
                e += huber_energy(r, huber)
            if bad:
                e = 1e30
            energies[s] = e
            if e < best_e:
                best_e = e
                best_k = s
        if best_k < 0 or best_e >= 1e29:
            status[i] = 1
            continue
        second = 1e30
        for s in range(steps + 1):
            if abs(s - best_k) > 2 and energies[s] < second:
                second = energies[s]
        quality[i] = second / max(best_e, 1e-9)
        # 1-D Gauss-Newton along the line
        lam = float(best_k)
        for _it in range(3):
            Hs = 0.0
            bs = 0.0
            ok = True
            for k in range(p):
                us = su + du * lam + pattern[k, 0]
                vs = sv + dv * lam + pattern[k, 1]
                if not inside(us, vs, wid, hgt, 1.0):
                    ok = False
                    break
                iv, gu, gv = sample3(img3, us, vs)
                r = iv - A * hvals[i, k] - B
                jj = gu * du + gv * dv
                wk = huber_weight(r, huber)
                Hs += wk * jj * jj
                bs += wk * jj * r
            if not ok or Hs < 1e-9:
                break
            step = -bs / Hs
            if step > 0.5:
                step = 0.5
            if step < -0.5:
                step = -0.5
            lam += step
            if abs(step) < 1e-3:
                break
        if best_e > energy_th * p:
            status[i] = 3
            continue
        if quality[i] < min_quality_gap:
            # ambiguous: keep the interval, report
            status[i] = 4
            continue
        # convert the pixel interval back to inverse depths
        bu = su + du * lam
        bv = sv + dv * lam
        interval_px[i] = 2.0 * err_px
        ok2 = True
        rhos = np.zeros(2)
        for e_i in range(2):
            sgn = -1.0 if e_i == 0 else 1.0
            uu = bu + sgn * du * err_px
            vv = bv + sgn * dv * err_px
            xn = (uu - cx) / fx
            yn = (vv - cy) / fy
            # x_n = (px + tx rho) / (pz + tz rho)  ->  rho = (px - x_n pz) / (x_n tz - tx)
            if abs(du) > abs(dv):
                den = xn * t[2] - t[0]
                num = px - xn * pz
            else:
                den = yn * t[2] - t[1]
                num = py - yn * pz
            if abs(den) < 1e-12:
                ok2 = False
                break
            rhos[e_i] = num / den
        if not ok2:
            status[i] = 4
            continue
        lo = min(rhos[0], rhos[1])
        hi = max(rhos[0], rhos[1])
        if hi <= 0:
            status[i] = 3
            continue
        new_min[i] = max(lo, 1e-6)
        new_max[i] = hi
        status[i] = 0
    return new_min, new_max, status, quality, interval_px


@njit(cache=True, nogil=True)
def refine_points(imgs, slot, host, u, v, rho, hvals, hw, pattern, Rth, tth, Ath, bh_abs,
                  fx, fy, cx, cy, huber, nfr, iters):
    """Gauss-Newton on the inverse depth of each point alone, frames fixed (point activation).

    Returns refined ``rho``, the mean energy per pattern pixel and the number of targets seen.
    """
    n = u.shape[0]
    p = pattern.shape[0]
    hgt = imgs.shape[1]
    wid = imgs.shape[2]
    out = rho.copy()
    emean = np.full(n, np.inf)
    nobs = np.zeros(n, dtype=np.int64)
    for i in range(n):
        hh = host[i]
        lam = 1e-2
        r_i = out[i]
        prev = r_i
        last_e = 1e30
        acc_h = 0.0
        acc_b = 0.0
        for it in range(iters + 1):
            Hs = 0.0
            bs = 0.0
            e = 0.0
            cnt = 0
            for tt in range(nfr):
                if tt == hh:
                    continue
                img = imgs[slot[tt]]
                A = Ath[hh, tt]
                R = Rth[hh, tt]
                tv = tth[hh, tt]
                ok = True
                eh = 0.0
                hh_ = 0.0
                bb_ = 0.0
                for k in range(p):
                    ru = (u[i] + pattern[k, 0] - cx) / fx
                    rv = (v[i] + pattern[k, 1] - cy) / fy
                    qx = R[0, 0] * ru + R[0, 1] * rv + R[0, 2] + tv[0] * r_i
                    qy = R[1, 0] * ru + R[1, 1] * rv + R[1, 2] + tv[1] * r_i
                    qz = R[2, 0] * ru + R[2, 1] * rv + R[2, 2] + tv[2] * r_i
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
                    iv, gu, gv = sample3(img, un, vn)
                    r = iv - bh_abs[tt] - A * (hvals[i, k] - bh_abs[hh])
                    jd = (gu * fx * (tv[0] - x * tv[2]) + gv * fy * (tv[1] - y * tv[2])) / qz
                    wk = hw[i, k] * huber_weight(r, huber)
                    eh += hw[i, k] * huber_energy(r, huber)
                    hh_ += wk * jd * jd
                    bb_ += wk * jd * r
                if not ok:
                    continue
                e += eh
                Hs += hh_
                bs += bb_
                cnt += 1
            if cnt == 0:
                break
            if it > 0 and e > last_e:
                # reject the last step, damp more (keep the system of the accepted point)
                r_i = prev
                lam *= 10.0
            else:
                last_e = e
                emean[i] = e / (cnt * p)
                nobs[i] = cnt
                out[i] = r_i
                acc_h = Hs
                acc_b = bs
                lam *= 0.5
            if it == iters or acc_h <= 1e-12:
                break
            prev = out[i]
            step = -acc_b / (acc_h * (1.0 + lam))
            r_i = out[i] + step
            if r_i <= 1e-6:
                r_i = 0.5 * out[i]
    return out, emean, nobs
