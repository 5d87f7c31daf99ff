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
"""

from __future__ import annotations

import numpy as np

from bslam import geometry as geo
from bslam.errors import InputError, RenderError

__all__ = ["pose_table", "render_pose_table"]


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


def render_pose_table(scene, helper_sensor, integrator, q, t, *, spp: int, seed: int, motion_blur: bool,
                      time_samples: int = 1) -> np.ndarray:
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

    Returns
    -------
    (H, W, 3 + n_aov) float32: linear radiance, then the integrator's AOV channels (if any), pixel means.
    """
    from bslam.backend import mitsuba

    mi = mitsuba()
    import drjit as dr

    film = helper_sensor.film()
    W, H = (int(v) for v in film.crop_size())
    q = np.asarray(q, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if q.ndim != 3 or q.shape[0] != H or q.shape[2] != 4 or t.shape != q.shape[:2] + (3,):
        raise InputError(f"render_pose_table: table shapes q {q.shape}, t {t.shape} do not match {H} rows")
    M = q.shape[1]
    K = int(time_samples)
    if K < 1:
        raise InputError(f"render_pose_table: time_samples must be >= 1, got {K}")

    sampler = helper_sensor.sampler().clone()
    sampler.set_sample_count(int(spp))
    spp = int(sampler.sample_count())
    sampler.set_samples_per_wavefront(spp)
    n = W * H * spp
    sampler.seed(int(seed) & 0xFFFFFFFF, n)
    # every stratum must get the same number of samples: K_eff = the largest divisor of spp that is <= K
    K = max(d for d in range(1, min(K, spp) + 1) if spp % d == 0)

    idx = dr.arange(mi.UInt32, n)
    spp_o = dr.opaque(mi.UInt32, spp)
    pix = idx // spp_o
    s = idx - pix * spp_o
    y = pix // W
    x = pix - y * W
    pos = mi.Vector2f(mi.Float(x), mi.Float(y)) + sampler.next_2d()
    ray, ray_w = helper_sensor.sample_ray_differential(0.0, sampler.next_1d(), pos / mi.ScalarVector2f(W, H),
                                                       sampler.next_2d())
    # ---- per-ray pose from the (row, knot) table
    flat_q = [mi.Float(np.ascontiguousarray(q[..., c].ravel(), dtype=np.float32)) for c in range(4)]
    flat_t = [mi.Float(np.ascontiguousarray(t[..., c].ravel(), dtype=np.float32)) for c in range(3)]
    if M == 1:
        i0 = y
        qq = [dr.gather(mi.Float, fq, i0) for fq in flat_q]
        tt = [dr.gather(mi.Float, ft, i0) for ft in flat_t]
    else:
        if motion_blur:
            k_o = dr.opaque(mi.UInt32, K)
            stratum = s - (s // k_o) * k_o  # s mod K
            f = (mi.Float(stratum) + sampler.next_1d()) / float(K)  # f = ((s mod K) + u) / K
        else:
            f = mi.Float(0.5)
        g = dr.clip(f, 0.0, 1.0) * float(M - 1)
        m = dr.minimum(mi.UInt32(dr.floor(g)), M - 2)
        a = g - mi.Float(m)
        i0 = y * M + m
        i1 = i0 + 1
        qq = [dr.lerp(dr.gather(mi.Float, fq, i0), dr.gather(mi.Float, fq, i1), a) for fq in flat_q]
        tt = [dr.lerp(dr.gather(mi.Float, ft, i0), dr.gather(mi.Float, ft, i1), a) for ft in flat_t]
        inv_n = dr.rsqrt(qq[0] * qq[0] + qq[1] * qq[1] + qq[2] * qq[2] + qq[3] * qq[3])
        qq = [c * inv_n for c in qq]
    qv = mi.Vector3f(qq[0], qq[1], qq[2])
    trans = mi.Vector3f(tt[0], tt[1], tt[2])
    ray.o = mi.Point3f(_quat_rotate(dr, mi, qv, qq[3], mi.Vector3f(ray.o)) + trans)
    ray.d = _quat_rotate(dr, mi, qv, qq[3], ray.d)
    # the differentials (neighbouring pixels' rays: texture footprints) move with the ray
    ray.o_x = mi.Point3f(_quat_rotate(dr, mi, qv, qq[3], mi.Vector3f(ray.o_x)) + trans)
    ray.o_y = mi.Point3f(_quat_rotate(dr, mi, qv, qq[3], mi.Vector3f(ray.o_y)) + trans)
    ray.d_x = _quat_rotate(dr, mi, qv, qq[3], ray.d_x)
    ray.d_y = _quat_rotate(dr, mi, qv, qq[3], ray.d_y)
    ray.scale_differential(dr.opaque(mi.Float, 1.0 / np.sqrt(spp)))  # one sample's share, as mi.render does

    L, valid, aovs = integrator.sample(scene, sampler, ray, None, True)
    L = dr.select(valid, mi.Color3f(L) * mi.Color3f(ray_w), 0.0) + dr.zeros(mi.Color3f, n)  # full width even
    aovs = [mi.Float(a) + dr.zeros(mi.Float, n) for a in (aovs or [])]                   # for constant outputs
    dr.eval(L, aovs)  # before block_sum, else the kernel is replayed per channel
    inv = dr.opaque(mi.Float, 1.0 / spp)  # opaque: no new kernel per spp
    chans = [dr.block_sum(L[c], spp) * inv for c in range(3)] + [dr.block_sum(a, spp) * inv for a in aovs]
    out = np.stack([np.asarray(c, dtype=np.float32) for c in chans], axis=-1)
    if out.shape[0] != W * H:
        raise RenderError(f"render_pose_table: got {out.shape[0]} pixels, expected {W * H}")
    return out.reshape(H, W, out.shape[1])
