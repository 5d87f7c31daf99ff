"""The sliding window of keyframes: points, depth filters, photometric bundle adjustment, priors.

Paper sec. 2.3 / 3.2 / 3.3, in our own formulation:

* Active points (``Points``) live in their host keyframe (pixel + inverse depth). Every active
  point has one 8-pixel residual block per other keyframe of the window.
* Candidate points (``Candidates``) carry an inverse-depth interval ``[rho_min, rho_max]``
  narrowed by epipolar search in every new frame (depth filter); well-constrained candidates are
  activated (spread out by a distance grid in the newest keyframe) after a per-point
  Gauss-Newton refinement.
* ``optimize`` runs Levenberg-Marquardt on all keyframe parameters ``(xi, a, b)`` and all inverse
  depths jointly; the inverse depths are eliminated with the Schur complement.
* Marginalisation: points that leave the newest keyframe's view and keyframes dropped from the
  window are removed by Schur complement into a Gaussian prior on the remaining keyframes (of the
  leaving points only inliers seen in >= ``marg_min_obs`` other keyframes; the rest are dropped)
  ``E_prior = 1/2 d^T H_p d + b_p^T d``, ``d = (log(T_cw T_cw0^-1), a - a0, b - b0)``.
  By default the prior is re-centred at the current estimate each time it is updated (no
  first-estimate Jacobians). With ``first_estimate_jacobians`` ``x0`` stays each keyframe's first
  estimate (its pose when it entered the window) and the geometric Jacobians of every residual, in
  the optimisation and in the prior, are taken there (image gradients and residuals at the current
  estimate): the gauge (rigid motion and scale) is then the same null space in every term, and
  a prior made of points marginalised at different estimates pins none of it.
  Residuals of other points into a dropped keyframe are discarded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels as K
from .frames import Frame, Intrinsics
from .se3 import adjoint, exp_se3, inv, log_se3, normalize
from .tracker import TrackRef, make_track_ref

__all__ = ["Points", "Candidates", "Window"]

P = K.PATTERN.shape[0]


@dataclass
class Points:
    """Structure of arrays of active points."""

    host: np.ndarray  # (N,) keyframe id
    u: np.ndarray
    v: np.ndarray
    rho: np.ndarray
    vals: np.ndarray  # (N,P) host intensities
    w: np.ndarray  # (N,P) gradient weights
    res_on: np.ndarray  # (N,F) residual block enabled, per window position

    @classmethod
    def empty(cls, nf=0):
        z = np.zeros(0)
        return cls(np.zeros(0, np.int64), z, z.copy(), z.copy(), np.zeros((0, P)), np.zeros((0, P)),
                   np.zeros((0, nf), bool))

    def __len__(self):
        return len(self.u)

    def subset(self, m):
        return Points(self.host[m], self.u[m], self.v[m], self.rho[m], self.vals[m], self.w[m], self.res_on[m])

    def extend(self, o):
        return Points(np.concatenate([self.host, o.host]), np.concatenate([self.u, o.u]),
                      np.concatenate([self.v, o.v]), np.concatenate([self.rho, o.rho]),
                      np.concatenate([self.vals, o.vals]), np.concatenate([self.w, o.w]),
                      np.concatenate([self.res_on, o.res_on]))


@dataclass
class Candidates:
    """Structure of arrays of candidate (immature) points with inverse-depth intervals."""

    host: np.ndarray
    u: np.ndarray
    v: np.ndarray
    rho_min: np.ndarray
    rho_max: np.ndarray
    vals: np.ndarray
    w: np.ndarray
    grad: np.ndarray  # (N,2) host gradient
    quality: np.ndarray
    interval_px: np.ndarray
    n_bad: np.ndarray  # number of outlier traces
    status: np.ndarray  # last trace status

    @classmethod
    def empty(cls):
        z = np.zeros(0)
        return cls(np.zeros(0, np.int64), z, z.copy(), z.copy(), z.copy(), np.zeros((0, P)), np.zeros((0, P)),
                   np.zeros((0, 2)), z.copy(), z.copy(), np.zeros(0, np.int64), np.zeros(0, np.int8))

    def __len__(self):
        return len(self.u)

    def subset(self, m):
        return Candidates(*(getattr(self, f)[m] for f in self.__dataclass_fields__))

    def extend(self, o):
        return Candidates(*(np.concatenate([getattr(self, f), getattr(o, f)]) for f in self.__dataclass_fields__))


class Window:
    """Keyframe window state and its optimisation (see module docstring)."""

    def __init__(self, intr: Intrinsics, settings, image_shape):
        self.intr = intr
        self.s = settings
        self.frames: list[Frame] = []
        self.points = Points.empty()
        self.cand = Candidates.empty()
        h, w = image_shape
        self.imgs = np.zeros((settings.window_size + 2, h, w, 3), np.float32)
        # the intensities alone, for the energy-only passes: a third of the memory to read (the same values)
        self.imgs1 = np.zeros((settings.window_size + 2, h, w, 1), np.float32)
        self.free_slots = list(range(settings.window_size + 2))
        self.Hp = np.zeros((0, 0))
        self.bp = np.zeros(0)
        self.x0 = []  # per frame (T_cw0, a0, b0)
        self.min_dist = settings.activation_min_distance
        self.next_kf_id = 0
        self.last_ba = {}
        self.n_activated: dict[int, int] = {}  # keyframe id -> points ever activated in it (see choose_marginalization)

    # ------------------------------------------------------------------ frames / prior
    def index_of(self, kf_id):
        for i, f in enumerate(self.frames):
            if f.kf_id == kf_id:
                return i
        raise KeyError(kf_id)

    def host_index(self, host_ids):
        """Window positions of keyframe ids ``host_ids`` ((N,) int64); KeyError for an id not in the window."""
        h = np.asarray(host_ids, dtype=np.int64)
        if h.size == 0:
            return np.zeros(0, dtype=np.int64)
        ids = np.array([f.kf_id for f in self.frames], dtype=np.int64)
        top = max(int(h.max()), int(ids.max()) if ids.size else -1)
        lut = np.full(top + 1, -1, dtype=np.int64)  # kf id -> window position (a table: ids are small)
        lut[ids] = np.arange(len(ids))
        out = lut[np.clip(h, 0, top)]
        miss = (out < 0) | (h < 0)
        if miss.any():
            raise KeyError(int(h[np.argmax(miss)]))
        return out

    def add_keyframe(self, frame: Frame, fix: bool = False):
        frame.is_kf = True
        frame.kf_id = self.next_kf_id
        self.next_kf_id += 1
        frame.slot = self.free_slots.pop(0)
        self.imgs[frame.slot] = frame.pyr[0]
        self.imgs1[frame.slot] = frame.pyr[0][..., :1]
        self.frames.append(frame)
        n = len(self.frames)
        Hp = np.zeros((8 * n, 8 * n))
        bp = np.zeros(8 * n)
        Hp[: 8 * (n - 1), : 8 * (n - 1)] = self.Hp
        bp[: 8 * (n - 1)] = self.bp
        if fix:  # gauge prior on the first keyframe (pose and brightness)
            Hp[8 * (n - 1):, 8 * (n - 1):] += np.eye(8) * self.s.first_kf_prior
        self.Hp, self.bp = Hp, bp
        self.x0.append((frame.T_cw.copy(), frame.a, frame.b))
        self.points.res_on = np.concatenate([self.points.res_on, np.ones((len(self.points), 1), bool)], axis=1)

    def _delta(self):
        d = np.zeros(8 * len(self.frames))
        for i, f in enumerate(self.frames):
            T0, a0, b0 = self.x0[i]
            d[8 * i: 8 * i + 6] = log_se3(f.T_cw @ inv(T0))
            d[8 * i + 6] = f.a - a0
            d[8 * i + 7] = f.b - b0
        return d

    def _recenter_prior(self):
        d = self._delta()
        self.bp = self.bp + self.Hp @ d
        self.x0 = [(f.T_cw.copy(), f.a, f.b) for f in self.frames]

    def prior_terms(self):
        """Prior energy, gradient and Hessian at the current estimate (+ brightness regularisers)."""
        d = self._delta()
        E = 0.5 * d @ self.Hp @ d + self.bp @ d
        g = self.Hp @ d + self.bp
        H = self.Hp.copy()
        for i, f in enumerate(self.frames):
            H[8 * i + 6, 8 * i + 6] += self.s.affine_prior_a
            H[8 * i + 7, 8 * i + 7] += self.s.affine_prior_b
            g[8 * i + 6] += self.s.affine_prior_a * f.a
            g[8 * i + 7] += self.s.affine_prior_b * f.b
            E += 0.5 * (self.s.affine_prior_a * f.a**2 + self.s.affine_prior_b * f.b**2)
        return E, g, H

    # ------------------------------------------------------------------ geometry tables
    def pair_tables(self, frames=None, poses=None):
        """Relative poses ``T_th`` (rotation, translation, adjoint), affine gains ``A_th``, brightness
        offsets and image slots of every keyframe pair; ``poses`` (one ``T_cw`` per frame) replaces the
        frames' current poses in the geometry (the gains are always the current ones)."""
        fr = self.frames if frames is None else frames
        Tcw = [f.T_cw for f in fr] if poses is None else poses
        n = len(fr)
        Rth = np.zeros((n, n, 3, 3))
        tth = np.zeros((n, n, 3))
        Ath = np.ones((n, n))
        Ad = np.zeros((n, n, 6, 6))
        for h in range(n):
            Thw = inv(Tcw[h])
            for t in range(n):
                T = Tcw[t] @ Thw
                Rth[h, t] = T[:3, :3]
                tth[h, t] = T[:3, 3]
                Ath[h, t] = (fr[t].exposure / fr[h].exposure) * np.exp(fr[t].a - fr[h].a)
                Ad[h, t] = adjoint(T)
        bh = np.array([f.b for f in fr])
        slots = np.array([f.slot for f in fr], dtype=np.int64)
        return Rth, tth, Ath, Ad, bh, slots

    def _accumulate(self, pts: Points, want_jac: bool):
        Rth, tth, Ath, Ad, bh, slots = self.pair_tables()
        Rth0, tth0 = Rth, tth
        if want_jac and self.s.first_estimate_jacobians:  # geometric Jacobians at the first estimates
            Rth0, tth0, _, Ad, _, _ = self.pair_tables(poses=[x[0] for x in self.x0])
        hidx = self.host_index(pts.host)
        imgs = self.imgs if want_jac else self.imgs1  # the energy alone reads the intensities alone
        return K.ba_accumulate(imgs, slots, hidx, pts.u, pts.v, pts.rho, pts.vals, pts.w, pts.res_on, K.PATTERN,
                               Rth, tth, Ath, Ad, bh, *self.intr.args(), self.s.huber, len(self.frames), want_jac,
                               Rth0, tth0)

    # ------------------------------------------------------------------ optimisation
    def optimize(self, iters: int):
        """Levenberg-Marquardt over all keyframes and inverse depths; returns a summary dict."""
        nf = len(self.frames)
        if nf < 2 or len(self.points) == 0:
            return {}
        s = self.s
        # outlier removal at the linearisation start: residual blocks with a large mean energy
        *_, e_res = self._accumulate(self.points, False)
        th = s.outlier_energy**2 * P
        fin = np.isfinite(e_res)
        # before optimising, only gross outliers (robust to a poor starting point)
        th0 = max(th, 4.0 * float(np.median(e_res[fin]))) if fin.any() else th
        bad = fin & (e_res > th0)
        self.points.res_on &= ~bad
        self.points.res_on &= ~np.isnan(e_res) | (np.arange(nf)[None, :] == self.host_index(self.points.host)[:, None])
        self._drop_weak_points()
        if len(self.points) == 0:
            return {}
        H, g, Hpp, bpp, Hpf, E, e_res = self._accumulate(self.points, True)
        Epr, gpr, Hpr = self.prior_terms()
        Etot = 0.5 * E + Epr
        E_start = Etot
        lam = 1e-4
        n_acc = 0
        # Most trial steps are rejected (venice loop: 209 of 312), so a trial's energy is evaluated first and its
        # linear system (3x the cost) only for an accepted step. With the Jacobians at the current poses (no FEJ)
        # the kernel's energy and per-block energies without the system are bit for bit those with it (the same
        # blocks, the same sums: test_ba_energy_without_the_system_is_the_energy_with_it), so this changes no number.
        # With first-estimate Jacobians a block can fail at the linearisation pose alone; the system is taken at once.
        energy_first = not s.first_estimate_jacobians
        n_rej = 0  # trial steps rejected in a row
        for _ in range(iters):
            Hf = H + Hpr
            gf = g + gpr
            Hs, gs = K.schur_points(Hf, gf, Hpp, bpp, Hpf, lam)
            dg = np.diag(Hs).copy()
            dg[dg <= 0] = 1.0
            sc = 1.0 / np.sqrt(dg)
            A = (Hs * sc[:, None] * sc[None, :]) + np.eye(len(dg)) * (lam + 1e-9)
            try:
                dx = -sc * np.linalg.solve(A, gs * sc)
            except np.linalg.LinAlgError:
                break
            dp = -(bpp + Hpf @ dx) / np.maximum(Hpp * (1.0 + lam), 1e-12)
            backup = ([f.T_cw.copy() for f in self.frames], [(f.a, f.b) for f in self.frames], self.points.rho.copy())
            for i, f in enumerate(self.frames):
                f.T_cw = normalize(exp_se3(dx[8 * i: 8 * i + 6]) @ f.T_cw)
                f.a += dx[8 * i + 6]
                f.b += dx[8 * i + 7]
            newrho = self.points.rho + np.where(Hpp > 1e-12, dp, 0.0)
            self.points.rho = np.where(newrho > 1e-4 * np.maximum(self.points.rho, 1e-6), newrho,
                                       0.5 * self.points.rho)
            if energy_first:  # the trial's energy alone; its system only if the step is accepted
                *_, E2, e_res2 = self._accumulate(self.points, False)
            else:
                H2, g2, Hpp2, bpp2, Hpf2, E2, e_res2 = self._accumulate(self.points, True)
            Epr2, gpr2, Hpr2 = self.prior_terms()
            # residual blocks that went out of bounds count with the outlier energy
            lost = np.isnan(e_res2) & np.isfinite(e_res)
            Etot2 = 0.5 * (E2 + th * lost.sum()) + Epr2
            if Etot2 < Etot:
                if energy_first:
                    H2, g2, Hpp2, bpp2, Hpf2, E2, e_res2 = self._accumulate(self.points, True)
                H, g, Hpp, bpp, Hpf, E, e_res = H2, g2, Hpp2, bpp2, Hpf2, E2, e_res2
                Epr, gpr, Hpr = Epr2, gpr2, Hpr2
                Etot = 0.5 * E + Epr
                lam = max(lam * 0.25, 1e-6)
                n_acc += 1
                n_rej = 0
                if np.abs(dx).max() < 1e-6:
                    break
            else:
                Ts, ab, rho = backup
                for i, f in enumerate(self.frames):
                    f.T_cw = Ts[i]
                    f.a, f.b = ab[i]
                self.points.rho = rho
                lam *= 8.0
                n_rej += 1
                # near the minimum once a step was accepted: more damping rarely finds another (ba_stop_rejections)
                if lam > 1e3 or (n_acc and s.ba_stop_rejections and n_rej >= s.ba_stop_rejections):
                    break
        nres = int(np.isfinite(e_res).sum())
        self.last_ba = {"E_start": float(E_start), "E_end": float(Etot), "accepted": n_acc,
                        "rmse": float(np.sqrt(E / max(1, nres * P))), "n_points": len(self.points),
                        "n_res": nres}
        # final bookkeeping: disable blocks now out of bounds or outliers, drop points without observations
        self.points.res_on &= ~np.isnan(e_res) | (np.arange(nf)[None, :] == self.host_index(self.points.host)[:, None])
        self.points.res_on &= ~(np.isfinite(e_res) & (e_res > th))
        self._drop_weak_points()
        return self.last_ba

    def _drop_weak_points(self):
        hidx = self.host_index(self.points.host)
        on = self.points.res_on.copy()
        on[np.arange(len(hidx)), hidx] = False
        keep = (on.sum(axis=1) >= 1) & (self.points.rho > 0) & np.isfinite(self.points.rho)
        if not keep.all():
            self.points = self.points.subset(keep)

    def energy(self) -> float:
        """Total energy ``1/2 E_photo + E_prior`` at the current estimate."""
        *_, E, _ = self._accumulate(self.points, False)
        return 0.5 * E + self.prior_terms()[0]

    # ------------------------------------------------------------------ marginalisation
    def marginalize_points(self, mask):
        """Remove points ``mask``: the well-observed inliers among them go into the prior by Schur
        complement of their residuals over their inverse depths; the others are dropped (no trace in
        the prior)."""
        if not mask.any():
            return
        if not self.s.marginalize_points:
            self.points = self.points.subset(~mask)
            return
        pts = self.points.subset(mask)
        H, g, Hpp, bpp, Hpf, E, e_res = self._accumulate(pts, True)
        # only well-observed inlier points carry information into the prior; the others are dropped
        nobs = np.isfinite(e_res).sum(axis=1)
        emean = np.nansum(e_res, axis=1) / np.maximum(nobs, 1) / P
        ok = (Hpp > 1e-9) & (nobs >= self.s.marg_min_obs) & (emean < self.s.huber**2)
        if not ok.any():
            self.points = self.points.subset(~mask)
            return
        if not ok.all():  # H, g must hold the kept points' residuals only (a dropped point's would
            # enter the prior as if its depth were known)
            H, g, Hpp, bpp, Hpf, E, e_res = self._accumulate(pts.subset(ok), True)
        Hs, gs = K.schur_points(H, g, Hpp, bpp, Hpf, 0.0)
        Hs = 0.5 * (Hs + Hs.T)
        if self.s.first_estimate_jacobians:
            # the prior stays linearised at the first estimates x0: the points' quadratic model around the
            # current estimate, gs^T (d - d_now) + 1/2 (d - d_now)^T Hs (d - d_now), in d = x - x0
            self.bp = self.bp + gs - Hs @ self._delta()
        else:
            self._recenter_prior()
            self.bp = self.bp + gs
        self.Hp = self.Hp + Hs
        self.points = self.points.subset(~mask)

    def marginalize_frame(self, idx: int):
        """Drop keyframe ``idx``: its points go into the prior, then the frame itself (Schur)."""
        f = self.frames[idx]
        self.marginalize_points(self.points.host == f.kf_id)
        if not self.s.first_estimate_jacobians:
            self._recenter_prior()
        n = len(self.frames)
        keep = np.array([i for i in range(8 * n) if not (8 * idx <= i < 8 * idx + 8)])
        sel = np.arange(8 * idx, 8 * idx + 8)
        Hmm = self.Hp[np.ix_(sel, sel)] + np.eye(8) * 1e-9 * (np.trace(self.Hp[np.ix_(sel, sel)]) + 1.0)
        Hrm = self.Hp[np.ix_(keep, sel)]
        try:
            Hmm_inv = np.linalg.inv(Hmm)
        except np.linalg.LinAlgError:
            Hmm_inv = np.linalg.pinv(Hmm)
        Hn = self.Hp[np.ix_(keep, keep)] - Hrm @ Hmm_inv @ Hrm.T
        bn = self.bp[keep] - Hrm @ Hmm_inv @ self.bp[sel]
        self.Hp = 0.5 * (Hn + Hn.T)
        self.bp = bn
        del self.x0[idx]
        self.frames.pop(idx)
        self.free_slots.append(f.slot)
        self.free_slots.sort()
        self.points.res_on = np.delete(self.points.res_on, idx, axis=1)
        self.cand = self.cand.subset(self.cand.host != f.kf_id)
        self.n_activated.pop(f.kf_id, None)
        return f

    def choose_marginalization(self, newest: Frame) -> list[int]:
        """Window indices of the keyframes to drop when ``newest`` (tracked, not yet in the window)
        becomes a keyframe, chosen *before* the window is optimised with it (paper sec. 3.3):

        * every keyframe but the current newest one that hosts no point, or whose points that
          project into ``newest`` are fewer than ``kf_min_points_fraction`` of the points ever
          activated in it (:attr:`n_activated`): the new keyframe's optimisation would barely
          constrain it, and left in, such a keyframe slid along its weakest direction (a demo-route
          keyframe hosting no point moved 1.27 VO units in one step once the first keyframe's gauge
          prior had left). The fraction is of the points it ever had, not of those it still hosts:
          points that left the view are gone from the window, so the survivors are nearly all
          visible, and that test kept a keyframe as long as it hosted one point (issue 27: on a
          turning loop the first keyframe stayed 89 keyframe steps with 12-60 points seen across a
          50 deg turn; its gauge prior and those points tilted the window by 0.13 deg, the loop's
          ATE 37 mm);
        * then, while the window would hold more than ``window_size`` keyframes, the one maximising
          the distance score ``sqrt(d(i, newest)) * sum_j 1 / (d(i, j) + eps)`` (keeps a spatially
          spread window), never the current newest one.
        """
        n = len(self.frames)
        if n == 0:
            return []
        hidx = self.host_index(self.points.host)
        vis = np.isfinite(self.track_points_in(newest)[0])
        frac = self.s.kf_min_points_fraction
        out = []
        for i in range(n - 1):
            mine = hidx == i
            had = max(self.n_activated.get(self.frames[i].kf_id, 0), int(mine.sum()))
            if not mine.any() or vis[mine].sum() < frac * had:
                out.append(i)
        pos = [inv(f.T_cw)[:3, 3] for f in self.frames] + [inv(newest.T_cw)[:3, 3]]
        while n + 1 - len(out) > self.s.window_size:
            rest = [i for i in range(n) if i not in out] + [n]  # kept keyframes and the newest (index n)
            best, pick = -1.0, None
            for i in rest[:-2]:
                di = np.linalg.norm(pos[i] - pos[n])
                sc = np.sqrt(di) * sum(1.0 / (np.linalg.norm(pos[i] - pos[j]) + 1e-5) for j in rest[:-1] if j != i)
                if sc > best:
                    best, pick = sc, i
            if pick is None:
                break
            out.append(pick)
        return sorted(out)

    # ------------------------------------------------------------------ candidates
    def add_candidates(self, frame: Frame, uv: np.ndarray, rho_min=None, rho_max=None, settings=None):
        """Add candidates of keyframe ``frame`` at pixels ``uv`` (N,2) with inverse-depth intervals (default
        ``[0, inf)``); ``settings`` as in :meth:`trace_candidates`."""
        if len(uv) == 0:
            return
        u = np.ascontiguousarray(uv[:, 0], dtype=np.float64)
        v = np.ascontiguousarray(uv[:, 1], dtype=np.float64)
        vals, g2 = K.sample_pattern(frame.pyr[0], u, v, K.PATTERN)
        ok = np.all(np.isfinite(vals), axis=1)
        u, v, vals, g2 = u[ok], v[ok], vals[ok], g2[ok]
        n = len(u)
        iu, iv = np.round(u).astype(int), np.round(v).astype(int)
        grad = np.stack([frame.pyr[0][iv, iu, 1], frame.pyr[0][iv, iu, 2]], axis=1).astype(np.float64)
        c = (self.s if settings is None else settings).gradient_weight_c
        rmin = np.zeros(n) if rho_min is None else np.asarray(rho_min, float)[ok]
        rmax = np.full(n, np.inf) if rho_max is None else np.asarray(rho_max, float)[ok]
        new = Candidates(np.full(n, frame.kf_id, np.int64), u, v, rmin, rmax, vals, c * c / (c * c + g2), grad,
                         np.zeros(n), np.full(n, np.inf), np.zeros(n, np.int64), np.full(n, -1, np.int8))
        self.cand = self.cand.extend(new)

    def trace_candidates(self, frame: Frame, settings=None):
        """Depth-filter update of all candidates by epipolar search in ``frame``, with ``settings`` (default the
        window's; :class:`~bslam.dso.builtin.system.DSO` passes the ones of the moment it asks, since it may run
        this on its tracing thread while it tracks the next frame)."""
        if len(self.cand) == 0:
            return
        s = self.s if settings is None else settings
        keep = np.ones(len(self.cand), bool)
        c = self.cand
        for hf in self.frames:
            m = np.nonzero(c.host == hf.kf_id)[0]
            if len(m) == 0 or hf is frame:
                continue
            T = frame.T_cw @ inv(hf.T_cw)
            A = (frame.exposure / hf.exposure) * np.exp(frame.a - hf.a)
            B = frame.b - A * hf.b
            nmin, nmax, st, q, ipx = K.trace_points(
                frame.pyr[0], c.u[m], c.v[m], c.rho_min[m], c.rho_max[m], c.vals[m], c.grad[m], K.PATTERN,
                T[:3, :3].copy(), T[:3, 3].copy(), A, B, *self.intr.args(), s.max_trace_px, s.huber,
                s.trace_energy_th, s.trace_min_quality)
            good = st == 0
            c.rho_min[m[good]] = nmin[good]
            c.rho_max[m[good]] = nmax[good]
            c.quality[m[good]] = q[good]
            upd = (st == 0) | (st == 2)
            c.interval_px[m[upd]] = ipx[upd]
            c.status[m] = st
            c.n_bad[m[st == 3]] += 1
            keep[m[st == 1]] = False  # out of bounds: the point left the view
            keep[m[c.n_bad[m] >= 2]] = False
        self.cand = c.subset(keep)

    def activate(self):
        """Activate well-constrained candidates, spread over the newest keyframe (distance grid)."""
        s = self.s
        c = self.cand
        if len(c) == 0 or len(self.frames) < 2:
            return 0
        newest = self.frames[-1]
        fin = np.isfinite(c.rho_max)
        ready = fin & (c.interval_px < s.activation_max_interval_px) & ((c.status == 0) | (c.status == 2))
        ready &= c.host != newest.kf_id
        if not ready.any():
            return 0
        idx = np.nonzero(ready)[0]
        rho0 = 0.5 * (c.rho_min[idx] + c.rho_max[idx])
        # positions in the newest keyframe
        uvn = np.full((len(idx), 2), np.nan)
        for hf in self.frames[:-1]:
            mm = c.host[idx] == hf.kf_id
            if mm.any():
                uvn[mm] = self._project(hf, newest, c.u[idx[mm]], c.v[idx[mm]], rho0[mm])[0]
        cur = self.track_points_in(newest)
        n_active = len(cur[0])
        # adapt the minimum distance towards the wanted point count (paper: "distance map")
        if n_active < 0.8 * s.n_points:
            self.min_dist = max(2.0, self.min_dist * 0.8)
        elif n_active > 1.1 * s.n_points:
            self.min_dist = min(20.0, self.min_dist * 1.2)
        d = self.min_dist
        W, Hh = self.intr.width, self.intr.height
        gw, gh = int(np.ceil(W / d)), int(np.ceil(Hh / d))
        occ = np.zeros((gh, gw), bool)
        ok = np.isfinite(cur[0])
        occ[np.clip((cur[1][ok] / d).astype(int), 0, gh - 1), np.clip((cur[0][ok] / d).astype(int), 0, gw - 1)] = True
        order = np.lexsort((np.arange(len(idx)), -np.minimum(c.quality[idx], 1e6)))
        chosen = []
        for k in order:
            if not np.isfinite(uvn[k, 0]):
                continue
            gx, gy = int(uvn[k, 0] / d), int(uvn[k, 1] / d)
            if not (0 <= gx < gw and 0 <= gy < gh) or occ[gy, gx]:
                continue
            occ[gy, gx] = True
            chosen.append(k)
            if len(chosen) + n_active >= 1.05 * s.n_points:
                break
        if not chosen:
            return 0
        sel = idx[np.array(chosen)]
        Rth, tth, Ath, Ad, bh, slots = self.pair_tables()
        hidx = self.host_index(c.host[sel])
        rho, emean, nobs = K.refine_points(self.imgs, slots, hidx, c.u[sel], c.v[sel], rho0[np.array(chosen)],
                                           c.vals[sel], c.w[sel], K.PATTERN, Rth, tth, Ath, bh, *self.intr.args(),
                                           s.huber, len(self.frames), 4)
        good = (emean < s.outlier_energy**2) & (nobs >= 1) & (rho > 0)
        gs = sel[good]
        newp = Points(c.host[gs], c.u[gs], c.v[gs], rho[good], c.vals[gs], c.w[gs],
                      np.ones((len(gs), len(self.frames)), bool))
        self.add_points(newp)
        rm = np.zeros(len(c), bool)
        rm[sel] = True  # activated or failed refinement: no longer candidates
        self.cand = c.subset(~rm)
        return int(good.sum())

    def add_points(self, pts: Points):
        """Append active points ``pts`` (their ``res_on`` sized to the window) and count them per host
        keyframe in :attr:`n_activated`."""
        self.points = self.points.extend(pts)
        hosts, counts = np.unique(pts.host, return_counts=True)
        for h, c in zip(hosts.tolist(), counts.tolist()):
            self.n_activated[h] = self.n_activated.get(h, 0) + c

    # ------------------------------------------------------------------ projections
    def _project(self, hf: Frame, tf: Frame, u, v, rho):
        T = tf.T_cw @ inv(hf.T_cw)
        fx, fy, cx, cy = self.intr.args()
        ray = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=1)
        q = ray @ T[:3, :3].T + np.outer(rho, T[:3, 3])
        with np.errstate(divide="ignore", invalid="ignore"):
            un = fx * q[:, 0] / q[:, 2] + cx
            vn = fy * q[:, 1] / q[:, 2] + cy
            rn = rho / q[:, 2]
        bad = (q[:, 2] <= 1e-6) | (un < 2) | (vn < 2) | (un > self.intr.width - 3) | (vn > self.intr.height - 3)
        un[bad] = np.nan
        vn[bad] = np.nan
        rn[bad] = np.nan
        return np.stack([un, vn], axis=1), rn

    def track_points_in(self, tf: Frame):
        """All active points projected into frame ``tf``: ``(u, v, rho)`` arrays (NaN = not visible)."""
        pts = self.points
        u = np.full(len(pts), np.nan)
        v = u.copy()
        r = u.copy()
        for hf in self.frames:
            m = pts.host == hf.kf_id
            if not m.any():
                continue
            if hf is tf:
                u[m], v[m], r[m] = pts.u[m], pts.v[m], pts.rho[m]
            else:
                uv, rn = self._project(hf, tf, pts.u[m], pts.v[m], pts.rho[m])
                u[m], v[m], r[m] = uv[:, 0], uv[:, 1], rn
        return u, v, r

    def make_track_ref(self) -> TrackRef:
        newest = self.frames[-1]
        u, v, r = self.track_points_in(newest)
        ok = np.isfinite(u) & (r > 0)
        return make_track_ref(newest, u[ok], v[ok], r[ok], self.intr, self.s.gradient_weight_c)

    def points_world(self, kf_id, T_cw: np.ndarray | None = None) -> np.ndarray:
        """Active points hosted in keyframe ``kf_id`` in the VO frame, ``(M,3)``, placed from the host's pose
        ``T_cw`` (world-to-camera, ``(4,4)``; default its current pose in the window)."""
        f = self.frames[self.index_of(kf_id)]
        m = self.points.host == kf_id
        fx, fy, cx, cy = self.intr.args()
        u, v, r = self.points.u[m], self.points.v[m], self.points.rho[m]
        X = np.stack([(u - cx) / fx / r, (v - cy) / fy / r, 1.0 / r], axis=1)
        Twc = inv(f.T_cw if T_cw is None else T_cw)
        return X @ Twc[:3, :3].T + Twc[:3, 3]
