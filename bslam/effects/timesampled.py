"""Time-sampled rendering in one kernel per frame: rolling shutter and motion blur.

Mitsuba 3.9.1 has no animated transforms (``ray.time`` is read by nothing), so time is handled here:
every ray gets its own instant and is moved into the world by the camera pose at that instant.

Design (one JIT kernel per frame, no recompilation when poses change)
----------------------------------------------------------------------
1. An *identity-pose* helper sensor with the frame's intrinsics generates camera-local rays
   (Mitsuba sensor axes: +X image left, +Y image up, +Z forward) with ``sample_ray_differential``;
   so field of view and principal point behave exactly as in a plain ``mi.render``.
2. Ray ``i`` belongs to pixel ``p = i // spp`` (row ``y = p // W``) and sample ``s = i mod spp``
   (``spp`` is kept *opaque*, so another spp value does not compile a new kernel). Its time fraction
   inside the row's exposure window is stratified: ``f = ((s mod K) + u) / K`` with ``u ~ U[0,1)`` from
   the sampler (``K`` time strata); without motion blur ``f = 1/2`` (mid-exposure).
3. A pose table holds, per row, ``M`` knot poses spanning the row's exposure window
   (quaternion ``q`` and translation ``t`` of ``T_scene_sensor``). The ray's pose is the linear blend of
   the two knots around ``f``: with ``g = f (M - 1)``, ``m = floor(g)``, ``a = g - m``:
   ``t = (1-a) t_m + a t_{m+1}``, ``q = normalize((1-a) q_m + a q_{m+1})`` (``dr.gather``). With
   knots a few milliseconds apart this equals slerp to far below a pixel.
4. ``o_w = q * o * q^-1 + t``, ``d_w = q * d * q^-1``; then ``integrator.sample(...)``; the radiance is
   evaluated (``dr.eval``) *before* ``dr.block_sum(L, spp)`` - otherwise the kernel runs once per
   colour channel - and divided by spp (a box pixel filter: every sample counts for its own pixel).

The table's contents are kernel inputs (evaluated arrays), not literals, so new poses each frame reuse
the compiled kernel; its sizes (``H``, ``M``) and ``K`` are fixed by the settings.

Lens models (radial-tangential, equidistant fisheye; :mod:`bslam.camera`) are applied per ray in this same
kernel: instead of the helper sensor's pinhole ray, a ray's camera-local direction is the bilinear blend of
the unit directions tabulated at the four corners of its pixel (``Camera.ray_table()``, the exact inverse of
the lens at the corners; the blend is normalised), at the sample's sub-pixel position. The ray starts
``near_clip`` along its direction (so rays beyond 90 deg off-axis work) and its differentials are the
table's derivative across one pixel (texture footprints). The table is a kernel input too.

:func:`trace_pixel_centres` casts one ray through each pixel centre (exact directions, no interpolation) with
the same pose table at mid-exposure and returns the primary hit's distance, shading normal and position:
the dense ground truth (depth, normals, flow) of :mod:`bslam.render.groundtruth`; :func:`segments_visible`
tests visibility of points from camera centres (flow occlusion).
"""

from __future__ import annotations

import numpy as np

from bslam import geometry as geo
from bslam.errors import InputError, RenderError

__all__ = ["pose_table", "render_pose_table", "lens_arrays", "trace_pixel_centres", "segments_visible"]


def pose_table(T_scene_sensor) -> tuple[np.ndarray, np.ndarray]:
    """Quaternions and translations of knot poses ``(H, M, 4, 4)`` -> ``q (H,M,4) xyzw``, ``t (H,M,3)``.

    Along each row the quaternion signs are made consistent (``q_m . q_{m+1} >= 0``) so that linear
    blending takes the short way.
    """
    T = np.asarray(T_scene_sensor, dtype=np.float64)
    if T.ndim != 4 or T.shape[2:] != (4, 4):
        raise InputError(f"pose_table: expected (H, M, 4, 4) poses, got shape {T.shape}")
    R = T[..., :3, :3]
    det = np.linalg.det(R)
    if not np.all(np.isfinite(T)) or np.any(np.abs(det - 1.0) > 1e-5):
        raise InputError("pose_table: knot poses must be finite rigid transforms (det R = +1, no scale)")
    q = geo.quat_xyzw_from_rotation(R)
    for m in range(1, q.shape[1]):
        flip = np.sum(q[:, m] * q[:, m - 1], axis=-1) < 0
        q[flip, m] *= -1.0
    return q, np.array(T[..., :3, 3])


def _quat_rotate(dr, mi, qv, qw, v):
    """Rotate ``v`` by the unit quaternion ``(qv, qw)``: ``v + 2 qw (qv x v) + 2 qv x (qv x v)``."""
    c = dr.cross(qv, v)
    return v + 2.0 * qw * c + 2.0 * dr.cross(qv, c)


def lens_arrays(dirs_cv) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat float32 x, y, z arrays of unit directions ``(…,3)`` in CV camera axes, turned into Mitsuba sensor
    axes (+X left, +Y up, +Z forward: ``(-x, -y, z)``), for :func:`render_pose_table` / :func:`trace_pixel_centres`."""
    d = np.asarray(dirs_cv, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(d)):
        raise InputError("lens_arrays: ray directions must be finite")
    return (np.ascontiguousarray(-d[:, 0], dtype=np.float32), np.ascontiguousarray(-d[:, 1], dtype=np.float32),
            np.ascontiguousarray(d[:, 2], dtype=np.float32))


def _lens_rays(dr, mi, lens, pos, W: int, H: int, near_clip: float, far_clip: float):
    """Camera-local ray differentials from the corner table ``lens`` (3 flat arrays, (H+1)(W+1)) at ``pos``."""
    tx, ty, tz = (mi.Float(a) for a in lens)
    ix = dr.clip(mi.UInt32(dr.floor(pos.x)), 0, W - 1)
    iy = dr.clip(mi.UInt32(dr.floor(pos.y)), 0, H - 1)
    fx = pos.x - mi.Float(ix)
    fy = pos.y - mi.Float(iy)
    i00 = iy * (W + 1) + ix
    idx = (i00, i00 + 1, i00 + (W + 1), i00 + (W + 2))  # corners (0,0), (1,0), (0,1), (1,1)
    c = [mi.Vector3f(dr.gather(mi.Float, tx, i), dr.gather(mi.Float, ty, i), dr.gather(mi.Float, tz, i)) for i in idx]
    top = dr.lerp(c[0], c[1], fx)
    bot = dr.lerp(c[2], c[3], fx)
    p = dr.lerp(top, bot, fy)
    dpdu = dr.lerp(c[1] - c[0], c[3] - c[2], fy)  # the blend's change across one pixel
    dpdv = dr.lerp(c[2] - c[0], c[3] - c[1], fx)
    d = dr.normalize(p)
    ray = mi.RayDifferential3f(mi.Point3f(d * near_clip), d)
    ray.maxt = mi.Float(far_clip - near_clip)
    ray.d_x = dr.normalize(p + dpdu)
    ray.d_y = dr.normalize(p + dpdv)
    ray.o_x = mi.Point3f(ray.d_x * near_clip)
    ray.o_y = mi.Point3f(ray.d_y * near_clip)
    ray.has_differentials = True
    return ray


def _check_table(q, t, H):
    q = np.asarray(q, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if q.ndim != 3 or q.shape[0] != H or q.shape[2] != 4 or t.shape != q.shape[:2] + (3,):
        raise InputError(f"pose table shapes q {q.shape}, t {t.shape} do not match {H} rows")
    return q, t


def _pose_at(dr, mi, q, t, y, f):
    """Per-ray rotation (qv, qw) and translation of row ``y`` at exposure fraction ``f`` (``None``: the only knot)."""
    M = q.shape[1]
    flat_q = [mi.Float(np.ascontiguousarray(q[..., c].ravel(), dtype=np.float32)) for c in range(4)]
    flat_t = [mi.Float(np.ascontiguousarray(t[..., c].ravel(), dtype=np.float32)) for c in range(3)]
    if M == 1:
        qq = [dr.gather(mi.Float, fq, y) for fq in flat_q]
        tt = [dr.gather(mi.Float, ft, y) for ft in flat_t]
    else:
        g = dr.clip(f, 0.0, 1.0) * float(M - 1)
        m = dr.minimum(mi.UInt32(dr.floor(g)), M - 2)
        a = g - mi.Float(m)
        i0 = y * M + m
        i1 = i0 + 1
        qq = [dr.lerp(dr.gather(mi.Float, fq, i0), dr.gather(mi.Float, fq, i1), a) for fq in flat_q]
        tt = [dr.lerp(dr.gather(mi.Float, ft, i0), dr.gather(mi.Float, ft, i1), a) for ft in flat_t]
        inv_n = dr.rsqrt(qq[0] * qq[0] + qq[1] * qq[1] + qq[2] * qq[2] + qq[3] * qq[3])
        qq = [c * inv_n for c in qq]
    return mi.Vector3f(qq[0], qq[1], qq[2]), qq[3], mi.Vector3f(tt[0], tt[1], tt[2])


def trace_pixel_centres(scene, dirs, q, t, width: int, height: int) -> dict:
    """One ray per pixel centre from the camera centre, at each row's mid-exposure pose.

    Parameters
    ----------
    scene : ``mi.Scene``
    dirs : 3 flat float32 arrays (:func:`lens_arrays`) of the ``H*W`` pixel-centre unit directions
        (Mitsuba sensor axes, row-major)
    q, t : (H, M, 4) / (H, M, 3) pose table of ``T_scene_sensor`` (:func:`pose_table`); the pose used is the
        blend at exposure fraction 1/2
    width, height : image size

    Returns
    -------
    dict of numpy arrays: ``hit`` (H, W) bool, ``t`` (H, W) float32 distance [scene units] from the camera
    centre (0 where nothing is hit), ``n`` (H, W, 3) float32 shading normal (scene frame, facing the ray's
    origin; 0 where nothing is hit), ``p`` (H, W, 3) float32 hit point (scene frame).
    """
    from bslam.backend import mitsuba

    mi = mitsuba()
    import drjit as dr

    W, H = int(width), int(height)
    q, t = _check_table(q, t, H)
    n = W * H
    if any(len(a) != n for a in dirs):
        raise InputError(f"trace_pixel_centres: {len(dirs[0])} directions for {n} pixels")
    idx = dr.arange(mi.UInt32, n)
    w_o = dr.opaque(mi.UInt32, W)
    y = idx // w_o
    d_loc = mi.Vector3f(*(mi.Float(a) for a in dirs))
    qv, qw, trans = _pose_at(dr, mi, q, t, y, mi.Float(0.5))
    ray = mi.Ray3f(mi.Point3f(trans), dr.normalize(_quat_rotate(dr, mi, qv, qw, d_loc)))
    si = scene.ray_intersect(ray, mi.RayFlags.All, coherent=True)
    hit = si.is_valid()
    nrm = si.sh_frame.n
    nrm = dr.select(dr.dot(nrm, ray.d) > 0, -nrm, nrm)
    dist = dr.select(hit, si.t, 0.0)
    nrm = dr.select(hit, nrm, 0.0)
    p = dr.select(hit, si.p, 0.0)
    dr.eval(hit, dist, nrm, p)
    out = {"hit": np.asarray(hit, dtype=bool).reshape(H, W),
           "t": np.asarray(dist, dtype=np.float32).reshape(H, W),
           "n": np.stack([np.asarray(nrm[c], dtype=np.float32) for c in range(3)], axis=-1).reshape(H, W, 3),
           "p": np.stack([np.asarray(p[c], dtype=np.float32) for c in range(3)], axis=-1).reshape(H, W, 3)}
    return out


def segments_visible(scene, origins, points, rel_eps: float = 1e-3, abs_eps: float = 1e-3) -> np.ndarray:
    """Whether each point ``(N,3)`` is visible from its origin ``(N,3)`` (scene frame): no surface on the
    segment between them, except within ``max(rel_eps * length, abs_eps)`` of the point (its own surface)."""
    from bslam.backend import mitsuba

    mi = mitsuba()
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if o.shape != p.shape:
        raise InputError(f"segments_visible: origins {o.shape} and points {p.shape} differ")
    if len(o) == 0:
        return np.zeros(0, dtype=bool)
    v = p - o
    L = np.linalg.norm(v, axis=1)
    d = v / np.maximum(L, 1e-30)[:, None]
    maxt = np.maximum(L - np.maximum(rel_eps * L, abs_eps), 0.0)
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, c].astype(np.float32)) for c in range(3))),
                   mi.Vector3f(*(mi.Float(d[:, c].astype(np.float32)) for c in range(3))))
    ray.maxt = mi.Float(maxt.astype(np.float32))
    blocked = scene.ray_test(ray)
    return ~np.asarray(blocked, dtype=bool) & (maxt > 0)


def render_pose_table(scene, helper_sensor, integrator, q, t, *, spp: int, seed: int, motion_blur: bool,
                      time_samples: int = 1, lens=None, near_clip: float = 0.01,
                      far_clip: float = 1.0e4, pixels=None) -> np.ndarray:
    """Render one frame whose rays take their pose from a per-(row, knot) table.

    Parameters
    ----------
    scene : ``mi.Scene``
    helper_sensor : perspective sensor with the frame's intrinsics, film (box filter) and sampler, and
        an identity ``to_world``
    integrator : ``mi.SamplingIntegrator`` (e.g. ``path``)
    q : (H, M, 4) knot rotations of ``T_scene_sensor`` (xyzw, from :func:`pose_table`)
    t : (H, M, 3) knot translations [scene units]
    spp : samples per pixel (a sampler may round it; ``ldsampler`` to a power of two)
    seed : sampler seed of this frame
    motion_blur : spread each ray's time over the row's window (else ``f = 1/2``)
    time_samples : time strata ``K`` (samples ``s`` with equal ``s mod K`` share a stratum); so that every
        stratum gets equally many samples, the largest divisor of spp not above ``K`` is used
    lens : ``None`` (the helper sensor's pinhole rays) or 3 flat float32 arrays (:func:`lens_arrays` of
        ``Camera.ray_table()``): unit directions at the ``(H+1) x (W+1)`` pixel corners, Mitsuba sensor axes
    near_clip, far_clip : clip distances of the lens rays [scene units]
    pixels : ``None`` (the whole frame) or (P,) flat pixel indices ``y * W + x`` to render, each with ``spp``
        samples (more samples at a first pass's strongest edges: :func:`bslam.render.denoise.edge_pixels`)

    Returns
    -------
    (H, W, 3 + n_aov) float32: linear radiance, then the integrator's AOV channels (if any), pixel means;
    (P, 3 + n_aov) with ``pixels``, in their order.
    """
    from bslam.backend import mitsuba

    mi = mitsuba()
    import drjit as dr

    film = helper_sensor.film()
    W, H = (int(v) for v in film.crop_size())
    q, t = _check_table(q, t, H)
    M = q.shape[1]
    if lens is not None and any(len(a) != (W + 1) * (H + 1) for a in lens):
        raise InputError(f"render_pose_table: the lens table must have (W+1)(H+1) = {(W + 1) * (H + 1)} entries")
    K = int(time_samples)
    if K < 1:
        raise InputError(f"render_pose_table: time_samples must be >= 1, got {K}")

    sel = None
    n_pix = W * H
    if pixels is not None:
        sel = np.asarray(pixels)
        if sel.ndim != 1 or sel.size == 0 or not np.issubdtype(sel.dtype, np.integer) or sel.min() < 0 \
                or sel.max() >= W * H:
            raise InputError(f"render_pose_table: pixels must be a non-empty 1-d array of flat indices in "
                             f"[0, {W * H}), got shape {sel.shape}, dtype {sel.dtype}")
        n_pix = int(sel.size)
    sampler = helper_sensor.sampler().clone()
    sampler.set_sample_count(int(spp))
    spp = int(sampler.sample_count())
    sampler.set_samples_per_wavefront(spp)
    n = n_pix * spp
    sampler.seed(int(seed) & 0xFFFFFFFF, n)
    # every stratum must get the same number of samples: K_eff = the largest divisor of spp that is <= K
    K = max(d for d in range(1, min(K, spp) + 1) if spp % d == 0)

    idx = dr.arange(mi.UInt32, n)
    spp_o = dr.opaque(mi.UInt32, spp)
    j = idx // spp_o
    s = idx - j * spp_o
    pix = j if sel is None else dr.gather(mi.UInt32, mi.UInt32(sel.astype(np.uint32)), j)
    y = pix // W
    x = pix - y * W
    pos = mi.Vector2f(mi.Float(x), mi.Float(y)) + sampler.next_2d()
    ray, ray_w = helper_sensor.sample_ray_differential(0.0, sampler.next_1d(), pos / mi.ScalarVector2f(W, H),
                                                       sampler.next_2d())
    if lens is not None:  # the lens model: directions from the corner table at the sample's position
        ray = _lens_rays(dr, mi, lens, pos, W, H, float(near_clip), float(far_clip))
        ray_w = mi.Color3f(1.0)
    # ---- per-ray pose from the (row, knot) table
    f = None
    if M > 1:
        if motion_blur:
            k_o = dr.opaque(mi.UInt32, K)
            stratum = s - (s // k_o) * k_o  # s mod K
            f = (mi.Float(stratum) + sampler.next_1d()) / float(K)  # f = ((s mod K) + u) / K
        else:
            f = mi.Float(0.5)
    qv, qw, trans = _pose_at(dr, mi, q, t, y, f)
    ray.o = mi.Point3f(_quat_rotate(dr, mi, qv, qw, mi.Vector3f(ray.o)) + trans)
    ray.d = _quat_rotate(dr, mi, qv, qw, ray.d)
    # the differentials (neighbouring pixels' rays: texture footprints) move with the ray
    ray.o_x = mi.Point3f(_quat_rotate(dr, mi, qv, qw, mi.Vector3f(ray.o_x)) + trans)
    ray.o_y = mi.Point3f(_quat_rotate(dr, mi, qv, qw, mi.Vector3f(ray.o_y)) + trans)
    ray.d_x = _quat_rotate(dr, mi, qv, qw, ray.d_x)
    ray.d_y = _quat_rotate(dr, mi, qv, qw, ray.d_y)
    ray.scale_differential(dr.opaque(mi.Float, 1.0 / np.sqrt(spp)))  # one sample's share, as mi.render does

    L, valid, aovs = integrator.sample(scene, sampler, ray, None, True)
    L = dr.select(valid, mi.Color3f(L) * mi.Color3f(ray_w), 0.0) + dr.zeros(mi.Color3f, n)  # full width even
    aovs = [mi.Float(a) + dr.zeros(mi.Float, n) for a in (aovs or [])]                   # for constant outputs
    dr.eval(L, aovs)  # before block_sum, else the kernel is replayed per channel
    inv = dr.opaque(mi.Float, 1.0 / spp)  # opaque: no new kernel per spp
    chans = [dr.block_sum(L[c], spp) * inv for c in range(3)] + [dr.block_sum(a, spp) * inv for a in aovs]
    out = np.stack([np.asarray(c, dtype=np.float32) for c in chans], axis=-1)
    if out.shape[0] != n_pix:
        raise RenderError(f"render_pose_table: got {out.shape[0]} pixels, expected {n_pix}")
    return out if sel is not None else out.reshape(H, W, out.shape[1])
