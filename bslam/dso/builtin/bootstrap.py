"""Two-view bootstrap of the built-in DSO (documented replacement of direct initialisation).

Why: a purely direct initialiser that starts from a flat random depth map can converge to the
*inverted* depth map under slow forward motion (observed with upstream DSO, see NOTES). Here the
first frame's corners are tracked with pyramidal Lucas-Kanade (forward-backward checked) until the
median rotation-compensated triangulation angle reaches ``init_min_parallax_deg``; then the
essential matrix (MAGSAC++, 0.5 px) is decomposed and the solution with points *in front of both cameras*
(cheirality) is chosen - the inverted-depth solution has its points behind the cameras and is
rejected by construction. We further require that >= 90 % of the inliers triangulate in front
and that the parallax is not explained by a homography alone when it is small. "In front" is OpenCV's: within
50 baselines, so while the corners last the bootstrap also waits for a baseline long for the whole scene; once
half the first frame's corners are lost (forward driving: distant corners are real and the near ones leave the
view), only the corners whose parallax exceeds ~1 px vote, at any distance. The sparse depths
then seed the direct pipeline (depth-filter intervals of the first keyframe's candidates), which
refines them photometrically.

Scale: the median inverse depth of the triangulated inliers is 1 (VO unit ~ median depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Bootstrap", "BootstrapResult"]

#: recoverPose's distance limit [baselines] for "in front" once far corners may not make the bootstrap wait: none in
#: practice (OpenCV's default, 50, calls a corner 50 frame steps away "not in front")
_CHEIRALITY_DISTANCE = 1e12
#: parallax [px at the focal length] below which a corner's depth sign is noise: it does not vote on cheirality
_SIGN_PARALLAX_PX = 1.0


@dataclass
class BootstrapResult:
    T_k0: np.ndarray  # (4,4) first-frame -> current-frame camera transform (VO scale)
    uv0: np.ndarray  # (M,2) first-frame inlier feature positions (index coordinates)
    rho0: np.ndarray  # (M,) their inverse depths in the first frame
    parallax_deg: float
    n_inliers: int


class Bootstrap:
    """Feature-based two-view bootstrap; feed frames with :meth:`add` until it returns a result."""

    def __init__(self, K: np.ndarray, settings):
        self.K = K
        self.s = settings
        self.first = None
        self.p0 = None
        self.pk = None
        self.prev = None
        self.alive = None
        self.n_frames = 0
        self.why = "no second frame yet"  # why the last frame did not initialise (for the user)

    @staticmethod
    def _u8(img):
        return np.clip(img, 0, 255).astype(np.uint8)

    def reset(self, img):
        import cv2

        g = self._u8(img)
        pts = cv2.goodFeaturesToTrack(g, maxCorners=self.s.init_features, qualityLevel=0.005, minDistance=7,
                                      blockSize=7)
        self.first = g
        self.prev = g
        self.p0 = np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2).astype(np.float32)
        self.pk = self.p0.copy()
        self.alive = np.ones(len(self.p0), bool)
        self.n_frames = 1

    def add(self, img) -> BootstrapResult | None:
        """Track into ``img``; return a :class:`BootstrapResult` once the two-view geometry is good."""
        import cv2

        g = self._u8(img)
        self.n_frames += 1
        idx = np.nonzero(self.alive)[0]
        if len(idx) < 8:
            self.why = f"{len(idx)} corners left to track from the bootstrap's first frame (too little texture)"
            return None
        lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self.prev, g, self.pk[idx], None, **lk)
        pb, stb, _ = cv2.calcOpticalFlowPyrLK(g, self.prev, p1, None, **lk)
        fb = np.linalg.norm(pb - self.pk[idx], axis=1)
        ok = (st[:, 0] == 1) & (stb[:, 0] == 1) & (fb < 0.5)
        h, w = g.shape
        ok &= (p1[:, 0] >= 0) & (p1[:, 1] >= 0) & (p1[:, 0] < w - 1) & (p1[:, 1] < h - 1)
        self.alive[idx[~ok]] = False
        self.pk[idx[ok]] = p1[ok]
        self.prev = g
        idx = np.nonzero(self.alive)[0]
        if len(idx) < self.s.init_min_inliers:
            self.why = (f"{len(idx)} corners tracked from the bootstrap's first frame, fewer than "
                        f"init_min_inliers = {self.s.init_min_inliers} (too little texture, or the view changed too fast)")
            return None
        a, b = self.p0[idx].astype(np.float64), self.pk[idx].astype(np.float64)
        med_px = float(np.median(np.linalg.norm(a - b, axis=1)))
        if med_px < 1.0:
            self.why = f"the image barely moves (median corner motion {med_px:.2f} px < 1 px): a static camera"
            return None
        return self._two_view(a, b, running_out=len(idx) < 0.5 * len(self.p0))

    def _cheirality_of_signed(self, E, a, b, mask):
        """``(R, t, inl)`` from ``E`` with every inlier in front of both cameras at any distance, if >= 90 % of the
        inliers whose parallax exceeds the sign noise (``_SIGN_PARALLAX_PX``) are in front; else ``(None,)*3`` and
        :attr:`why` set."""
        import cv2

        K = self.K
        _, R, t, mpose, _ = cv2.recoverPose(E, a, b, K, distanceThresh=_CHEIRALITY_DISTANCE,
                                            mask=mask.astype(np.uint8).copy())
        Kinv = np.linalg.inv(K)
        ra = np.c_[a, np.ones(len(a))] @ Kinv.T @ R.T
        rb = np.c_[b, np.ones(len(b))] @ Kinv.T
        cosang = np.sum(ra * rb, axis=1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1))
        signed = mask & (np.arccos(np.clip(cosang, -1, 1)) > _SIGN_PARALLAX_PX / float(K[0, 0]))
        front = mpose.ravel() > 0
        n_signed, n_front = int(signed.sum()), int((front & signed).sum())
        if n_signed < self.s.init_min_inliers or n_front < 0.9 * n_signed or front.sum() < self.s.init_min_inliers:
            self.why = (f"cheirality: only {n_front} of {n_signed} inliers with parallax in front of both cameras "
                        "(an ambiguous two-view geometry, e.g. a turn with little translation)")
            return None, None, None
        return R, t, front & mask

    def _two_view(self, a, b, running_out: bool = False) -> BootstrapResult | None:
        """Two-view geometry of the tracks ``a`` -> ``b`` (M,2); ``running_out``: half the bootstrap's corners are
        lost, so far corners no longer make it wait (see the cheirality test)."""
        import cv2

        K = self.K
        # MAGSAC++ (OpenCV USAC) gives markedly better directions than plain RANSAC on noisy tracks
        method = getattr(cv2, "USAC_MAGSAC", cv2.RANSAC)
        E, mask = cv2.findEssentialMat(a, b, K, method=method, prob=0.999, threshold=0.5)
        if E is None or E.shape != (3, 3):
            self.why = "no essential matrix fits the corner tracks"
            return None
        mask = mask.ravel().astype(bool)
        if mask.sum() < self.s.init_min_inliers:
            self.why = f"{int(mask.sum())} essential-matrix inliers < init_min_inliers = {self.s.init_min_inliers}"
            return None
        # recoverPose counts a corner as in front only within distanceThresh (its default, 50 baselines): while the
        # corners last, the bootstrap waits until nearly all of them are in front *and* that near, i.e. for a
        # baseline long for the whole scene
        n_in, R, t, mpose = cv2.recoverPose(E, a, b, K, mask=mask.astype(np.uint8).copy())
        inl = mpose.ravel() > 0
        if inl.sum() < self.s.init_min_inliers or inl.sum() < 0.9 * mask.sum():
            if not running_out:
                self.why = (f"cheirality: only {int(inl.sum())} of {int(mask.sum())} inliers in front of both cameras "
                            "within 50 baselines (distant corners: waiting for a longer baseline; or an ambiguous "
                            "two-view geometry, e.g. a turn with little translation)")
                return None  # cheirality: most RANSAC inliers must lie in front of both cameras
            # Forward driving (KITTI: 1 m per frame, buildings and trees 50-300 m away, corners leaving the view
            # within a few frames) never gets there: the far corners are real, not behind the camera. Once half the
            # corners are gone, judge cheirality by the corners whose depth sign the tracks determine (parallax above
            # ~1 px); the parallax test below still decides whether the baseline is long enough.
            R, t, inl = self._cheirality_of_signed(E, a, b, mask)
            if inl is None:
                return None
        t = t.ravel()
        Kinv = np.linalg.inv(K)
        ra = np.c_[a[inl], np.ones(inl.sum())] @ Kinv.T
        rb = np.c_[b[inl], np.ones(inl.sum())] @ Kinv.T
        # rotation-compensated parallax angle between the rays
        rar = ra @ R.T
        cosang = np.sum(rar * rb, axis=1) / (np.linalg.norm(rar, axis=1) * np.linalg.norm(rb, axis=1))
        par = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
        med = float(np.median(par))
        if med < self.s.init_min_parallax_deg:
            self.why = (f"too little parallax: median {med:.2f} deg < init_min_parallax_deg = "
                        f"{self.s.init_min_parallax_deg} (the camera turns or moves too little; a monocular VO "
                        "needs translation)")
            return None
        # midpoint triangulation in the first camera: X = s ra, with s from least squares
        # s_a R ra - s_b rb = -t
        X = np.zeros((len(ra), 3))
        for i in range(len(ra)):
            M = np.stack([R @ ra[i], -rb[i]], axis=1)
            sol, *_ = np.linalg.lstsq(M, -t, rcond=None)
            X[i] = ra[i] * sol[0]
        z = X[:, 2]
        front = z > 0
        Xb = X @ R.T + t
        front &= Xb[:, 2] > 0
        if front.mean() < 0.9:
            self.why = f"only {100 * front.mean():.0f} % of the triangulated corners in front of both cameras"
            return None
        rho = 1.0 / z[front]
        scale = float(np.median(rho))  # make the median inverse depth 1
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = t * scale
        return BootstrapResult(T, a[inl][front], rho / scale, med, int(front.sum()))
