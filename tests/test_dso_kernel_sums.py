"""The built-in VO's speed-ups keep its numbers bit for bit: the kernels' sums against plain pixel-by-pixel ones."""

from __future__ import annotations

import numpy as np
import pytest

from bslam.camera import Camera
from bslam.dso.builtin import DSOSettings
from bslam.dso.builtin import kernels as K
from bslam.dso.builtin import synthetic as S
from bslam.dso.builtin.frames import block_thresholds, build_pyramid
from bslam.dso.builtin.window import Points
from bslam.geometry import make_pose, rotation_from_rotvec


def _ba_pixel_by_pixel(imgs, slot, host, u, v, rho, hvals, hw, res_on, pattern, Rth, tth, Ath, Ad, bh_abs,
                       fx, fy, cx, cy, huber, nfr, Rth0, tth0):
    """The photometric BA system of :func:`K.ba_accumulate` (want_jac) in plain Python and in all 16 parameters of a
    residual block (host and target, the host row ``-J_xi Ad`` formed per pixel): every pattern pixel's terms added
    to the totals one pixel after the other. An independent formulation of the kernel's pair-summed system (the
    kernel's order until it summed per keyframe pair)."""
    n, p, nf8 = len(u), len(pattern), 8 * nfr
    H, g = np.zeros((nf8, nf8)), np.zeros(nf8)
    Hpp, bp, Hpf = np.zeros(n), np.zeros(n), np.zeros((n, nf8))
    e_res = np.full((n, nfr), np.nan)
    E = 0.0
    hgt, wid = imgs.shape[1], imgs.shape[2]
    for i in range(n):
        hh = host[i]
        for tt in range(nfr):
            if tt == hh or not res_on[i, tt]:
                continue
            A, bh, R, tv, R0, tv0, adm = Ath[hh, tt], bh_abs[hh], Rth[hh, tt], tth[hh, tt], Rth0[hh, tt], tth0[hh, tt], Ad[hh, tt]
            rows, ok, e_pt = [], True, 0.0
            for k in range(p):
                ru = (u[i] + pattern[k, 0] - cx) / fx
                rv = (v[i] + pattern[k, 1] - cy) / fy
                qx = R[0, 0] * ru + R[0, 1] * rv + R[0, 2] + tv[0] * rho[i]
                qy = R[1, 0] * ru + R[1, 1] * rv + R[1, 2] + tv[1] * rho[i]
                qz = R[2, 0] * ru + R[2, 1] * rv + R[2, 2] + tv[2] * rho[i]
                if qz <= 1e-6:
                    ok = False
                    break
                un, vn = fx * (qx / qz) + cx, fy * (qy / qz) + cy
                if not K.inside(un, vn, wid, hgt, 1.0):
                    ok = False
                    break
                it, gu, gv = K.sample3(imgs[slot[tt]], un, vn)
                ihb = hvals[i, k] - bh
                r = it - bh_abs[tt] - A * ihb
                wk = hw[i, k] * K.huber_weight(r, huber)
                e_pt += hw[i, k] * K.huber_energy(r, huber)
                qz0 = R0[2, 0] * ru + R0[2, 1] * rv + R0[2, 2] + tv0[2] * rho[i]
                if qz0 <= 1e-6:
                    ok = False
                    break
                x = (R0[0, 0] * ru + R0[0, 1] * rv + R0[0, 2] + tv0[0] * rho[i]) / qz0
                y = (R0[1, 0] * ru + R0[1, 1] * rv + R0[1, 2] + tv0[1] * rho[i]) / qz0
                rp = rho[i] / qz0
                gx, gy = gu * fx, gv * fy
                jx = [gx * rp, gy * rp, -rp * (gx * x + gy * y), -gx * x * y - gy * (1.0 + y * y),
                      gx * (1.0 + x * x) + gy * x * y, -gx * y + gy * x]
                jh = [-(jx[0] * adm[0, c] + jx[1] * adm[1, c] + jx[2] * adm[2, c] + jx[3] * adm[3, c]
                        + jx[4] * adm[4, c] + jx[5] * adm[5, c]) for c in range(6)]
                jr = jh + [A * ihb, A] + jx + [-A * ihb, -1.0]
                jd = (gx * (tv0[0] - x * tv0[2]) + gy * (tv0[1] - y * tv0[2])) / qz0
                rows.append((jr, jd, r, wk))
            if not ok:
                continue
            e_res[i, tt] = e_pt
            E += e_pt
            col = [8 * hh + a for a in range(8)] + [8 * tt + a for a in range(8)]
            for jr, jd, r, wk in rows:  # pixel by pixel
                Hpp[i] += wk * jd * jd
                bp[i] += wk * jd * r
                for a in range(16):
                    ja = jr[a] * wk
                    g[col[a]] += ja * r
                    Hpf[i, col[a]] += ja * jd
                    for b in range(a, 16):
                        H[col[a], col[b]] += ja * jr[b]
    Hs = H + H.T
    for a in range(nf8):
        Hs[a, a] = H[a, a]
    return Hs, g, Hpp, bp, Hpf, E, e_res


@pytest.fixture(scope="module")
def window():
    """A window of 3 keyframes of the synthetic street with points of keyframe 0 at their true depths."""
    world = S.street_world(np.random.default_rng(7))
    cam = Camera.from_fov(160, 120, 70.0)
    s = DSOSettings(n_points=300)
    poses = [make_pose(rotation_from_rotvec([0.0, 0.01 * k, 0.0]), [0.04 * k, 0.0, 0.3 * k]) for k in range(3)]
    win, z0 = S.keyframe_window(cam, world, s, poses, fix_first=True)
    c = win.cand
    rho = 1.0 / z0[np.round(c.v).astype(int), np.round(c.u).astype(int)]
    rho *= 1.0 + 0.05 * np.random.default_rng(1).standard_normal(len(rho))  # not at the optimum: real residuals
    win.points = Points(c.host, c.u, c.v, rho, c.vals, c.w, np.ones((len(c.u), 3), bool))
    return win


def test_ba_accumulate_sums_equal_its_python_source_bit_for_bit(window):
    """The BA kernel sums each residual block's pattern pixels innermost (a total held in a register) and the frame
    system per keyframe pair in the target's 8 parameters: every bit is the one of its own source run as plain
    Python (``py_func``: no reassociation in the compiled code), and the system is the one summed in all 16
    parameters of every block (an independent formulation) to rounding; the energies and the point blocks Hpp, bp,
    the same sums in both, are the same bits."""
    win = window
    pts = win.points.subset(np.arange(len(win.points)) < 80)
    Rth, tth, Ath, Ad, bh, slots = win.pair_tables()
    Rth0, tth0, _, Ad0, _, _ = win.pair_tables(poses=[f.T_cw @ make_pose(rotation_from_rotvec([1e-3, 0, 0]),
                                                                         [1e-3, 0, 0]) for f in win.frames])
    args = (win.imgs, slots, win.host_index(pts.host), pts.u, pts.v, pts.rho, pts.vals, pts.w, pts.res_on, K.PATTERN)
    nf = len(win.frames)
    a_f = 0.1 * np.arange(nf)  # affine gains and offsets away from 0: every term of M = diag(-Ad, -1, -A) counts
    Ath = Ath * np.exp(a_f[None, :] - a_f[:, None])
    bh = bh + 2.0 * np.arange(nf)
    for ad, r0, t0 in ((Ad, Rth, tth), (Ad0, Rth0, tth0)):  # plain Gauss-Newton and first-estimate Jacobians
        tail = (Rth, tth, Ath, ad, bh, *win.intr.args(), win.s.huber, len(win.frames))
        got = K.ba_accumulate(*args, *tail, True, r0, t0)
        want = K.ba_accumulate.py_func(*args, *tail, True, r0, t0)
        full = _ba_pixel_by_pixel(*args, *tail, r0, t0)
        assert np.isfinite(got[-1]).sum() > 100  # residual blocks were summed
        for a, b in zip(got, want):
            assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
        for k in (0, 1, 4):  # H, g, Hpf: the same system to rounding
            scale = np.abs(full[k]).max()
            assert scale > 0 and np.abs(got[k] - full[k]).max() <= 1e-12 * scale
        assert np.array_equal(got[0], got[0].T)  # exactly symmetric
        for k in (2, 3, 5, 6):  # Hpp, bp, E, e_res
            assert np.asarray(got[k]).tobytes() == np.asarray(full[k]).tobytes()


@pytest.mark.parametrize("shape", [(120, 160), (96, 128), (61, 97)])
def test_block_thresholds_equal_the_nanmedian_of_every_block(shape):
    """Blocks without NaN take np.median, the ones cut by the border np.nanmedian: the thresholds are those of
    np.nanmedian over every block, bit for bit (full blocks only, border blocks, both)."""
    img = np.random.default_rng(3).uniform(0, 255, shape).astype(np.float32)
    img3 = build_pyramid(img, 1)[0]
    block, g_th = 32, 7.0
    h, w = shape
    gm = np.sqrt(img3[..., 1] ** 2 + img3[..., 2] ** 2)
    nby, nbx = -(-h // block), -(-w // block)
    pad = np.full((nby * block, nbx * block), np.nan, np.float32)
    pad[:h, :w] = gm
    med = np.nanmedian(pad.reshape(nby, block, nbx, block).transpose(0, 2, 1, 3).reshape(nby, nbx, -1), axis=2)
    p = np.pad(med, 1, mode="edge")
    sm = sum(p[dy:dy + nby, dx:dx + nbx] for dy in range(3) for dx in range(3)) / 9.0
    want = ((sm + g_th) ** 2).astype(np.float64)
    assert block_thresholds(img3, g_th, block).tobytes() == want.tobytes()


def test_host_index_maps_keyframe_ids_to_window_positions(window):
    """Keyframe ids -> positions in the window (the table lookup), KeyError for an id that is not there."""
    win = window
    ids = [f.kf_id for f in win.frames]
    hosts = np.array([ids[2], ids[0], ids[1], ids[0]], dtype=np.int64)
    assert win.host_index(hosts).tolist() == [2, 0, 1, 0]
    assert win.host_index(np.zeros(0, np.int64)).dtype == np.int64
    for bad in (max(ids) + 5, -1):
        with pytest.raises(KeyError):
            win.host_index(np.array([ids[0], bad]))


def test_ba_energy_without_the_system_is_the_energy_with_it(window):
    """Window.optimize evaluates a trial step's energy without the linear system (want_jac False) when the
    Jacobians are taken at the current poses: its E and e_res are then bit for bit those of the call with the
    system (out-of-view and behind-camera blocks included)."""
    win = window
    pts = win.points.subset(np.arange(len(win.points)) < 150)
    pts.rho = pts.rho.copy()
    pts.rho[::7] *= -1.0  # some blocks behind the camera
    pts.u = pts.u.copy()
    pts.u[::5] += 40.0  # some out of view in the other keyframes
    Rth, tth, Ath, Ad, bh, slots = win.pair_tables()
    args = (win.imgs, slots, win.host_index(pts.host), pts.u, pts.v, pts.rho, pts.vals, pts.w, pts.res_on, K.PATTERN,
            Rth, tth, Ath, Ad, bh, *win.intr.args(), win.s.huber, len(win.frames))
    with_sys = K.ba_accumulate(*args, True, Rth, tth)
    without = K.ba_accumulate(*args, False, Rth, tth)
    assert np.isnan(with_sys[-1]).sum() > 50 and np.isfinite(with_sys[-1]).sum() > 50
    assert with_sys[-2] == without[-2]
    assert with_sys[-1].tobytes() == without[-1].tobytes()


def test_optimize_energy_first_takes_the_same_steps(window, monkeypatch):
    """Window.optimize with the energy-first trial evaluation ends at the same poses, depths and energies, bit for
    bit, as one that takes every trial's linear system (the kernel forced to build it)."""
    import copy

    def run(force_system):
        win = copy.deepcopy(window)
        win.points.rho = win.points.rho * 1.1  # away from the optimum: steps accepted and rejected
        if force_system:
            orig = win._accumulate
            monkeypatch.setattr(win, "_accumulate", lambda pts, want_jac: orig(pts, True))
        ba = win.optimize(6)
        return win, ba

    a, ba_a = run(False)
    b, ba_b = run(True)
    assert ba_a["accepted"] >= 1 and ba_a == ba_b
    assert all(fa.T_cw.tobytes() == fb.T_cw.tobytes() for fa, fb in zip(a.frames, b.frames))
    assert a.points.rho.tobytes() == b.points.rho.tobytes()


def _points_on_every_host(win, seed: int):
    """120 of the window's points, each given a random host keyframe, and residuals switched off at random (20 %)."""
    rng = np.random.default_rng(seed)
    pts = win.points.subset(np.arange(len(win.points)) < 120)
    hidx = rng.integers(0, len(win.frames), len(pts.u)).astype(np.int64)
    return pts, hidx, rng.random(pts.res_on.shape) < 0.8


@pytest.mark.parametrize("threads", [1, 2])
def test_ba_accumulate_on_threads_equals_its_python_source_with_every_host(window, threads):
    """The BA kernel forms its blocks on several threads and gives each keyframe pair's sums one owner, which
    adds the pair's blocks in their sequential order: with points on every keyframe of the window (blocks with host
    before and after their target) and residuals switched off here and there, every bit is the one of the kernel's
    source run as plain Python (one loop in order), on 1 thread and on 2."""
    import numba

    win = window
    pts, hidx, res_on = _points_on_every_host(win, 3)
    Rth, tth, Ath, Ad, bh, slots = win.pair_tables()
    Rth0, tth0, _, Ad0, _, _ = win.pair_tables(poses=[f.T_cw @ make_pose(rotation_from_rotvec([1e-3, 0, 0]),
                                                                         [1e-3, 0, 0]) for f in win.frames])
    args = (win.imgs, slots, hidx, pts.u, pts.v, pts.rho, pts.vals, pts.w, res_on, K.PATTERN)
    before = numba.get_num_threads()
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    try:
        got = K.ba_accumulate(*args, Rth, tth, Ath, Ad0, bh, *win.intr.args(), win.s.huber, len(win.frames), True,
                              Rth0, tth0)
        energy = K.ba_accumulate(*args, Rth, tth, Ath, Ad0, bh, *win.intr.args(), win.s.huber, len(win.frames),
                                 False, Rth0, tth0)
    finally:
        numba.set_num_threads(before)
    want = K.ba_accumulate.py_func(*args, Rth, tth, Ath, Ad0, bh, *win.intr.args(), win.s.huber, len(win.frames),
                                   True, Rth0, tth0)
    ok = np.isfinite(got[-1])
    assert ok.sum() > 100 and len(np.unique(hidx[ok.any(axis=1)])) == len(win.frames)  # blocks of every host
    for a, b in zip(got, want):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    assert np.float64(energy[5]).tobytes() == np.float64(want[5]).tobytes()
    assert energy[6].tobytes() == want[6].tobytes()
    if threads == 2:  # the serial compilation (a child forked after OpenMP: bslam.backend.parallel_kernel) too
        ser = K.ba_accumulate.serial(*args, Rth, tth, Ath, Ad0, bh, *win.intr.args(), win.s.huber, len(win.frames),
                                     True, Rth0, tth0)
        for a, b in zip(ser, want):
            assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


def test_use_threads_takes_a_workers_share_of_the_cores(monkeypatch):
    """A study worker's OMP_NUM_THREADS (its share of the cores) bounds the parallel kernels' threads; unset, they
    use numba's whole pool (one thread on numba's workqueue layer: bslam.backend.numba_threads)."""
    import numba

    before = numba.get_num_threads()
    try:
        monkeypatch.setenv("OMP_NUM_THREADS", "1")
        assert K.use_threads() == 1 and numba.get_num_threads() == 1
        full = 1 if numba.threading_layer() == "workqueue" else numba.config.NUMBA_NUM_THREADS
        monkeypatch.setenv("OMP_NUM_THREADS", "64")
        assert K.use_threads() == full == numba.get_num_threads()
        monkeypatch.delenv("OMP_NUM_THREADS")
        assert K.use_threads() == full
    finally:
        numba.set_num_threads(before)


def test_trace_points_on_one_or_two_threads_gives_the_same_bits(window):
    """The depth search runs its points on numba's threads, each with its own buffers: every output, with 1 thread
    or 2, is the same bits as the points one after the other (a buffer shared across threads would mix them)."""
    import numba

    from bslam.geometry import invert

    win = window
    c = win.cand
    host, frame = win.frames[0], win.frames[2]
    T = frame.T_cw @ invert(host.T_cw)
    rho_max = np.where(np.arange(len(c.u)) % 2 == 0, np.inf, 2.0 * c.rho_min + 0.5)  # both kinds of interval
    args = (frame.pyr[0], c.u, c.v, c.rho_min, rho_max, c.vals, c.grad, K.PATTERN, T[:3, :3].copy(),
            T[:3, 3].copy(), 1.0, 0.0, *win.intr.args(), win.s.max_trace_px, win.s.huber, win.s.trace_energy_th,
            win.s.trace_min_quality)
    before = numba.get_num_threads()
    outs = []
    try:
        for th in (1, numba.config.NUMBA_NUM_THREADS):
            numba.set_num_threads(th)
            outs.append(K.trace_points(*args))
    finally:
        numba.set_num_threads(before)
    outs.append(K.trace_points.serial(*args))  # the compilation a child forked after OpenMP runs
    st = outs[0][2]
    assert (st == 0).sum() > 20 and len(np.unique(st)) >= 2  # searches that succeeded and ones that did not
    for a, b, c in zip(*outs):
        assert a.tobytes() == b.tobytes() == c.tobytes()


def _schur_point_by_point(H, g, Hpp, bp, Hpf, lam_p):
    """The Schur complement over the inverse depths in plain Python, one point after the other, the upper
    triangle (a <= b), then mirrored."""
    Hs, gs = H.copy(), g.copy()
    for i in range(len(Hpp)):
        if Hpp[i] <= 1e-12:
            continue
        inv = 1.0 / (Hpp[i] * (1.0 + lam_p))
        nz = [a for a in range(H.shape[0]) if Hpf[i, a] != 0.0]
        for k, a in enumerate(nz):
            fa = Hpf[i, a] * inv
            gs[a] -= fa * bp[i]
            for b in nz[k:]:
                Hs[a, b] -= fa * Hpf[i, b]
    return np.triu(Hs) + np.triu(Hs, 1).T, gs


def test_schur_points_equals_point_by_point_bits(window):
    """The Schur complement sums the upper triangle point after point and mirrors it: with points on every
    keyframe, residuals switched off here and there, a point whose depth is unobservable and damping, every bit
    is the one of a point-by-point loop, the result exactly symmetric and the dense Schur complement to rounding."""
    win = window
    pts, hidx, res_on = _points_on_every_host(win, 5)
    Rth, tth, Ath, Ad, bh, slots = win.pair_tables()
    H, g, Hpp, bp, Hpf, _, _ = K.ba_accumulate(win.imgs, slots, hidx, pts.u, pts.v, pts.rho, pts.vals, pts.w,
                                               res_on, K.PATTERN, Rth, tth, Ath, Ad, bh, *win.intr.args(),
                                               win.s.huber, len(win.frames), True, Rth, tth)
    Hpp = Hpp.copy()
    Hpp[3] = 0.0  # unobservable depth: skipped
    assert (Hpf == 0.0).any() and (Hpf != 0.0).sum() > 500
    for lam in (0.0, 1e-3):
        want = _schur_point_by_point(H, g, Hpp, bp, Hpf, lam)
        got = K.schur_points(H, g, Hpp, bp, Hpf, lam)
        for a, b in zip(got, want):
            assert a.tobytes() == b.tobytes()
        assert np.array_equal(got[0], got[0].T)
        keep = Hpp > 1e-12
        d = 1.0 / (Hpp[keep] * (1.0 + lam))
        dense = H - (Hpf[keep].T * d) @ Hpf[keep]
        assert np.abs(got[0] - dense).max() <= 1e-9 * np.abs(H).max()
        assert np.allclose(got[1], g - Hpf[keep].T @ (d * bp[keep]), rtol=0, atol=1e-9 * np.abs(g).max())


def test_the_energy_only_pass_reads_the_windows_intensity_copy_with_the_same_bits(window):
    """The window keeps its keyframes' intensities apart (``imgs1``) for the BA's energy-only passes: every slot in
    use holds the intensities of ``imgs``, and the pass over it gives the bits of the pass over the full images."""
    win = window
    used = [f.slot for f in win.frames]
    assert win.imgs1.shape == win.imgs.shape[:3] + (1,) and win.imgs1.flags.c_contiguous
    assert win.imgs1[used, ..., 0].tobytes() == win.imgs[used, ..., 0].tobytes()
    Rth, tth, Ath, Ad, bh, slots = win.pair_tables()
    pts = win.points
    args = (slots, win.host_index(pts.host), pts.u, pts.v, pts.rho, pts.vals, pts.w, pts.res_on, K.PATTERN, Rth, tth,
            Ath, Ad, bh, *win.intr.args(), win.s.huber, len(win.frames), False, Rth, tth)
    full = K.ba_accumulate(win.imgs, *args)
    got = win._accumulate(pts, False)
    assert np.isfinite(full[6]).sum() > 100
    assert np.float64(got[5]).tobytes() == np.float64(full[5]).tobytes() and got[6].tobytes() == full[6].tobytes()
