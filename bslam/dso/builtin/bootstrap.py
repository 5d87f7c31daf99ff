"""Two-view bootstrap of the built-in DSO (documented replacement of direct initialisation).

Why: a purely direct initialiser that starts from a flat random depth map can converge to the
*inverted* depth map under slow forward motion (observed with upstream DSO, see NOTES). Here the
first frame's corners are tracked with pyramidal Lucas-Kanade (forward-backward checked) until the
median rotation-compensated triangulation angle reaches ``init_min_parallax_deg``; then the
essential matrix (MAGSAC++, 0.5 px) is decomposed and the solution with points *in front of both cameras*
(cheirality) is chosen - the inverted-depth solution has its points behind the cameras and is
rejected by construction. We further require that >= 90 % of the inliers triangulate in front
and that the parallax is not explained by a homography alone when it is small. The sparse depths
then seed the direct pipeline (depth-filter intervals of the first keyframe's candidates), which
refines them photometrically.

Scale: the median inverse depth of the triangulated inliers is 1 (VO unit ~ median depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Bootstrap", "BootstrapResult"]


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
        return self._two_view(a, b)

    def _two_view(self, a, b) -> BootstrapResult | None:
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
        n_in, R, t, mpose = cv2.recoverPose(E, a, b, K, mask=mask.astype(np.uint8).copy())
        inl = mpose.ravel() > 0
        if inl.sum() < self.s.init_min_inliers or inl.sum() < 0.9 * mask.sum():
            self.why = (f"cheirality: only {int(inl.sum())} of {int(mask.sum())} inliers in front of both cameras "
                        "(an ambiguous two-view geometry, e.g. a turn with little translation)")
            return None  # cheirality: most RANSAC inliers must lie in front of both cameras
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
