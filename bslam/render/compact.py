"""Compacted wavefronts for ``bslam_path``'s deep path segments (:mod:`bslam.render.integrator`).

Russian roulette and the sky end most paths within a few segments; :class:`Deep` traces the rest on a wavefront of
the surviving lanes only, :class:`LaneRng` gives those lanes their random numbers.
"""

from __future__ import annotations

__all__ = ["Deep", "LaneRng"]


class Deep:
    """The path segments from :data:`~bslam.render.integrator.RR_FROM_SEGMENT` on, traced on the lanes still alive
    there (``bslam_path`` with ``lighting = "path"``, ``max_depth >= RR_MIN_DEPTH``).

    Russian roulette and escapes to the sky end most paths by the third segment, but a vectorised kernel pays for
    every lane, alive or not. So the wavefront is evaluated there (the radiance so far, the AOVs and the path
    state, one kernel), its alive lanes are compressed into a smaller wavefront (``dr.compress``), the remaining
    segments are traced on that one, and their radiance is added back to its lanes (:meth:`merge`). The compacted
    lanes draw their random numbers from a PCG32 stream each (:class:`LaneRng`: seeded from one sample of the
    pixel's sampler and the lane's index), as the sampler's own state cannot be compacted.

    ``state``: ``(sampler, L, ray, active, beta, prev_si, prev_pdf, prev_delta)`` of the compacted wavefront
    (``prev_si`` reduced to the :class:`mi.Interaction3f` the MIS weights read); ``n``: its width (0: no lane
    alive, ``merge`` returns the radiance as it is).
    """

    def __init__(self, mi, dr, sampler, L, valid, aovs, ray, active, beta, prev_si, prev_pdf, prev_delta):
        self.dr = dr
        seed = mi.UInt32(dr.minimum(sampler.next_1d(active) * 4294967296.0, 4294967295.0))
        dr.eval(L, valid, aovs, ray.o, ray.d, ray.time, active, beta, prev_si.p, prev_si.n, prev_si.time,
                prev_pdf, prev_delta, seed)
        self.L = L
        self.idx = dr.compress(active)
        self.n = dr.width(self.idx)
        if self.n == 0:
            return
        idx = self.idx

        def g(t, x):
            return dr.gather(t, x, idx)

        wl = ray.wavelengths if dr.size_v(ray.wavelengths) == 0 else g(type(ray.wavelengths), ray.wavelengths)
        r = mi.Ray3f(g(mi.Point3f, ray.o), g(mi.Vector3f, ray.d), g(mi.Float, ray.time), wl)
        it = dr.zeros(mi.Interaction3f, self.n)
        it.p, it.n, it.time = g(mi.Point3f, prev_si.p), g(mi.Normal3f, prev_si.n), g(mi.Float, prev_si.time)
        self.state = (LaneRng(mi, g(mi.UInt32, seed), idx), dr.zeros(mi.Spectrum, self.n), r,
                      dr.full(mi.Bool, True, self.n), g(mi.Spectrum, beta), it, g(mi.Float, prev_pdf),
                      g(mi.Bool, prev_delta))

    def merge(self, L_deep):
        """The whole wavefront's radiance: the part before the compaction plus ``L_deep`` at its lanes."""
        if self.n == 0:
            return self.L
        L = self.L
        self.dr.scatter_reduce(self.dr.ReduceOp.Add, L, L_deep, self.idx)
        self.dr.eval(L)  # (the scatter's kernel now: a kernel of the caller's may not read a dirty variable)
        return L


class LaneRng:
    """The ``next_1d`` / ``next_2d`` the integrator's estimators call, from a PCG32 stream per lane (``seed`` its
    initial state, ``lane`` its sequence: distinct lanes, distinct streams)."""

    def __init__(self, mi, seed, lane):
        self.mi = mi
        self.rng = mi.PCG32(len(lane), mi.UInt64(seed), mi.UInt64(lane))

    def next_1d(self, active=True):
        return self.rng.next_float32(active)

    def next_2d(self, active=True):
        return self.mi.Point2f(self.rng.next_float32(active), self.rng.next_float32(active))
