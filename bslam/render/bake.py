"""Baked smooth lighting for static scenes (``Renderer(lighting="baked")``, issue 20).

A static scene lit by delta suns and a sky has, on a diffuse surface point ``x`` with albedo ``A(uv)``,
outgoing radiance ``L = Le + sum_k (A / pi) E_k cos_k V_k + (A / pi) E_s(x)``: the delta lights' direct part
(one deterministic shadow ray each, as :mod:`bslam.render.integrator` does every frame) plus the albedo
times ``E_s``, the irradiance from everything else (the sky, seen or occluded, and the light of the
``max_depth - 2`` further bounces). ``E_s`` is smooth and view independent, so it is path-traced once per scene,
lighting and ``max_depth`` at mesh vertices and interpolated across triangles; a frame then costs one camera
ray and the sun's shadow ray per sample (glossy and specular lobes add one reflection segment, see the
integrator's ``lighting`` property).

The bake:

1. every triangle mesh is refined until no edge is longer than ``spacing_m`` (:func:`subdivide`: each long
   edge is split at its midpoint, the same midpoint for both triangles that share it, so the refined mesh
   has no cracks; positions, normals and UVs are interpolated; the surface is the same);
2. at every vertex ``p`` with shading normal ``n``: ``spp`` cosine-weighted directions ``w`` from
   ``p + eps n``; each gets the emission its ray reaches (the sky, an area light; not the sun's disc, whose
   light is the delta sun's shadow ray) plus the radiance ``bslam_path`` of depth ``max_depth - 1`` returns
   along it (the hidden first segment is this ray), so ``E_s / pi = mean(L)`` (cosine-weighted estimator of
   ``int L cos dw / pi``); the point's own BSDF is replaced by a white Lambertian for this (``bake_white``), so
   glossy surfaces get their irradiance too, not their view-dependent reflection;
3. a vertex buried inside closed geometry (e.g. the ground's vertices under a building: most of its rays hit
   back faces) takes the mean of its unburied neighbours, so its darkness does not bleed into the
   triangles that stick out of the building;
4. ``E_s / pi`` is a per-vertex attribute (:data:`ATTRIBUTE`, RGB) of the refined meshes, which replace the
   originals in a new scene with the same BSDFs and emitters.

Results are cached (an ``.npz`` per key, written atomically) under ``$BSLAM_BAKE_CACHE`` or
``~/.cache/bslam/bake``; the key hashes the scene's geometry, BSDF descriptions, the emitters' parameters, the
files of a scene handle (textures), ``max_depth`` and the bake settings, so another sun, sky or depth bakes
anew and the same scene loads its bake on the next use (in this or any other process).
"""

from __future__ import annotations

import hashlib
import io
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from bslam.errors import ConfigError, RenderError, SceneError
from bslam.render.integrator import ATTRIBUTE

__all__ = ["BakeSettings", "ATTRIBUTE", "BAKE_VERSION", "BAKE_CODE", "subdivide", "bake_key", "bake_context",
           "scene_content_digest", "baked_scene", "cache_dir", "bake_irradiance"]

#: bumped whenever the bake's meaning changes (invalidates cached bakes)
BAKE_VERSION = 3


@dataclass(frozen=True)
class BakeSettings:
    """Bake parameters: vertex spacing [scene units], samples per vertex, sampler seed, normal offset."""

    spacing_m: float = 2.0
    min_spacing_m: float = 0.25
    contrast: float = 0.25
    max_rounds: int = 3
    spp: int = 64
    seed: int = 0
    offset_m: float = 1e-2

    def __post_init__(self):
        s = self.spacing_m
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not np.isfinite(s) or not 0.01 <= s <= 100:
            raise ConfigError(f"BakeSettings.spacing_m must be a number in [0.01, 100], got {s!r}")
        if isinstance(self.spp, bool) or not isinstance(self.spp, (int, np.integer)) or not 1 <= self.spp <= 65536:
            raise ConfigError(f"BakeSettings.spp must be an integer in [1, 65536], got {self.spp!r}")
        m = self.min_spacing_m
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not 0.01 <= m <= s:
            raise ConfigError(f"BakeSettings.min_spacing_m must be a number in [0.01, spacing_m], got {m!r}")
        c = self.contrast
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not c > 0:
            raise ConfigError(f"BakeSettings.contrast must be a number > 0, got {c!r}")
        if isinstance(self.max_rounds, bool) or not isinstance(self.max_rounds, int) or not 0 <= self.max_rounds <= 8:
            raise ConfigError(f"BakeSettings.max_rounds must be an integer in [0, 8], got {self.max_rounds!r}")
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool):
            raise ConfigError(f"BakeSettings.seed must be an integer, got {self.seed!r}")
        o = self.offset_m
        if isinstance(o, bool) or not isinstance(o, (int, float)) or not 0 < o < 1:
            raise ConfigError(f"BakeSettings.offset_m must be a number in (0, 1), got {o!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def cache_dir() -> Path:
    """``$BSLAM_BAKE_CACHE`` or ``~/.cache/bslam/bake``."""
    p = os.environ.get("BSLAM_BAKE_CACHE")
    return Path(p) if p else Path.home() / ".cache" / "bslam" / "bake"


# ---------------------------------------------------------------------------------------------- refinement
def _split_round(V, N, UV, F, split):
    """One refinement round: split the edges marked in ``split (M, 3)`` (edge k = (v_k, v_k+1)) at their
    midpoints (one new vertex per edge, appended) and re-triangulate each face by its number of split edges
    (1: two triangles, 2: three, 3: four), keeping the winding. Marks must agree between the two faces of an
    edge (they do when they are a function of the edge)."""
    ek = np.sort(_face_edges(F), axis=2).reshape(-1, 2)
    uniq, inv = np.unique(ek[split.ravel()], axis=0, return_inverse=True)
    base = len(V)
    V = np.concatenate([V, 0.5 * (V[uniq[:, 0]] + V[uniq[:, 1]])])
    if N is not None:
        nm = N[uniq[:, 0]] + N[uniq[:, 1]]
        nn = np.linalg.norm(nm, axis=1, keepdims=True)
        nm = np.where(nn > 1e-12, nm / np.maximum(nn, 1e-12), N[uniq[:, 0]])
        N = np.concatenate([N, nm])
    if UV is not None:
        UV = np.concatenate([UV, 0.5 * (UV[uniq[:, 0]] + UV[uniq[:, 1]])])
    mid = np.full(split.size, -1, dtype=np.int64)
    mid[split.ravel()] = base + inv.ravel()
    mid = mid.reshape(-1, 3)  # midpoint of edge k of each face (-1: not split)
    cnt = split.sum(axis=1)
    out = [F[cnt == 0]]
    sel = cnt == 1  # one split edge k: rotate so it is edge 0 -> (a, m, c), (m, b, c)
    if sel.any():
        k = np.argmax(split[sel], axis=1)
        rows = np.arange(k.size)
        a, b, c = (F[sel][rows, (k + r) % 3] for r in range(3))
        m = mid[sel][rows, k]
        out += [np.stack([a, m, c], 1), np.stack([m, b, c], 1)]
    sel = cnt == 2  # two split edges, edge k not: rotate so the unsplit one is edge 2 (a = v_{k+1})
    if sel.any():
        k = np.argmin(split[sel], axis=1)
        rows = np.arange(k.size)
        a, b, c = (F[sel][rows, (k + 1 + r) % 3] for r in range(3))
        m01 = mid[sel][rows, (k + 1) % 3]
        m12 = mid[sel][rows, (k + 2) % 3]
        out += [np.stack([m01, b, m12], 1), np.stack([a, m01, m12], 1), np.stack([a, m12, c], 1)]
    sel = cnt == 3
    if sel.any():
        a, b, c = F[sel, 0], F[sel, 1], F[sel, 2]
        m01, m12, m20 = mid[sel, 0], mid[sel, 1], mid[sel, 2]
        out += [np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1), np.stack([m20, m12, c], 1),
                np.stack([m01, m12, m20], 1)]
    return V, N, UV, np.concatenate(out), uniq


def _face_edges(F):
    """``(M, 3, 2)`` vertex indices of each face's edges ``(v0, v1), (v1, v2), (v2, v0)``."""
    return np.stack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], axis=1)


def _edges(V, F):
    """Each face's edges (:func:`_face_edges`) and their lengths ``(M, 3)``."""
    e = _face_edges(F)
    length = np.linalg.norm(V[e[..., 0]] - V[e[..., 1]], axis=2)
    return e, length


def subdivide(V, N, UV, F, spacing: float):
    """Refine a triangle mesh until every edge is at most ``spacing`` long (crack-free midpoint splits).

    Each round splits every edge longer than ``spacing`` at its midpoint (:func:`_split_round`); normals are
    interpolated and renormalised, UVs interpolated. Returns ``(V, N, UV, F)`` (float64 x 3, int64).
    """
    V = np.asarray(V, dtype=np.float64).reshape(-1, 3)
    N = np.asarray(N, dtype=np.float64).reshape(-1, 3) if N is not None else None
    UV = np.asarray(UV, dtype=np.float64).reshape(-1, 2) if UV is not None else None
    F = np.asarray(F, dtype=np.int64).reshape(-1, 3)
    if not spacing > 0:
        raise ConfigError(f"subdivide: spacing must be > 0, got {spacing!r}")
    for _ in range(64):
        _, length = _edges(V, F)
        split = length > spacing
        if not split.any():
            return V, N, UV, F
        V, N, UV, F, _ = _split_round(V, N, UV, F, split)
    raise RenderError("subdivide: did not converge")  # pragma: no cover - 64 halvings reach any spacing


# ---------------------------------------------------------------------------------------------- scene access
def _ordered_shapes(mi, scene) -> list:
    """The scene's shapes in a canonical order (Mitsuba loads shapes in parallel: ``scene.shapes()``'s order can
    differ between two loads of one file): by id, vertex and face count, then the first vertex."""
    def key(sh):
        if not isinstance(sh, mi.Mesh):
            return (str(sh.id()), 0, 0, ())
        p = mi.traverse(sh)
        v = np.array(p["vertex_positions"], dtype=np.float64)[:3]
        return (str(sh.id()), int(sh.vertex_count()), int(sh.face_count()), tuple(v.round(6)))
    return sorted(scene.shapes(), key=key)


def _meshes(mi, scene):
    """``[(shape, V, N or None, UV or None, F)]`` of the scene's shapes (canonical order); non-mesh shapes raise
    SceneError."""
    out = []
    for s in _ordered_shapes(mi, scene):
        if not isinstance(s, mi.Mesh):
            raise SceneError(f"baked lighting needs triangle meshes; shape {s.id()!r} is a {type(s).__name__} "
                             "(use lighting='path' for this scene)")
        p = mi.traverse(s)
        V = np.array(p["vertex_positions"], dtype=np.float64).reshape(-1, 3)
        F = np.array(p["faces"], dtype=np.int64).reshape(-1, 3)
        N = np.array(p["vertex_normals"], dtype=np.float64).reshape(-1, 3) if s.has_vertex_normals() else None
        UV = np.array(p["vertex_texcoords"], dtype=np.float64).reshape(-1, 2) if s.has_vertex_texcoords() else None
        out.append((s, V, N, UV, F))
    return out


def _hash_value(h, v) -> None:
    """Feed a Mitsuba parameter value into ``h`` by dtype, shape and bytes (a transform by its matrix)."""
    if hasattr(v, "matrix"):
        v = v.matrix
    try:
        a = np.asarray(v)
        ok = a.dtype != object
    except (TypeError, ValueError, RuntimeError):
        ok = False
    if ok:
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    else:  # a non-numeric parameter (a plugin reference): its description
        h.update(type(v).__name__.encode() + repr(v).encode())


#: the modules whose code a bake's values depend on (their source, and every bslam module they import, enters the
#: key; the scene's Python plugins are loaded, not imported, by the integrator, so they are named here;
#: BAKE_VERSION stays for changes of meaning the code does not show, e.g. in Mitsuba's behaviour)
BAKE_CODE = ("bslam.render.bake", "bslam.render.integrator", "bslam.scenes.principled", "bslam.scenes.mipmap")


def scene_content_digest(scene) -> str:
    """SHA-256 (hex) of every parameter ``mi.traverse(scene)`` exposes (geometry, BSDF and texture data, emitters),
    by key, dtype, shape and bytes: the contents of a scene that came without its files (a raw ``mi.Scene``)."""
    from bslam.backend import mitsuba

    mi = mitsuba()
    p = mi.traverse(scene)
    h = hashlib.sha256()
    for k in sorted(p.keys()):
        h.update(k.encode() + b"\0")
        _hash_value(h, p[k])
    return h.hexdigest()


def bake_context() -> dict:
    """What a bake depends on besides the scene and its settings: Mitsuba's variant (llvm and cuda bakes are
    not the same numbers) and version, Dr.Jit's version, the bake and integrator code (:data:`BAKE_CODE`)."""
    import drjit as dr

    from bslam.backend import mitsuba
    from bslam.digest import code_fingerprint

    mi = mitsuba()
    return {"variant": str(mi.variant()), "mitsuba": str(mi.__version__), "drjit": str(dr.__version__),
            "code": code_fingerprint(BAKE_CODE)}


def bake_key(scene, max_depth: int, settings: BakeSettings, files=()) -> str:
    """Hex key of a bake: geometry, BSDF descriptions, emitter parameters, ``files``' bytes (a raw scene without
    files: :func:`scene_content_digest`, its textures' data included), depth, settings and :func:`bake_context`."""
    from bslam.backend import mitsuba
    from bslam.digest import canonical

    mi = mitsuba()
    h = hashlib.sha256()
    h.update(canonical({"v": BAKE_VERSION, "max_depth": int(max_depth), "settings": settings.to_dict(),
                        "context": bake_context()}).encode())
    for s, V, N, UV, F in _meshes(mi, scene):
        for a in (V.astype(np.float32), F, None if N is None else N.astype(np.float32),
                  None if UV is None else UV.astype(np.float32)):
            if a is not None:
                _hash_value(h, a)
            else:
                h.update(b"none")
        h.update(str(s.bsdf()).encode())
    for e in scene.emitters():
        h.update(str(e).encode())
        p = mi.traverse(e)
        for k in sorted(p.keys()):
            h.update(k.encode())
            _hash_value(h, p[k])
    files = sorted({str(Path(f).resolve()) for f in files})
    if not files:
        h.update(b"content:" + scene_content_digest(scene).encode())
    for f in files:
        h.update(f.encode())
        with open(f, "rb") as fh:
            h.update(hashlib.sha256(fh.read()).digest())
    return h.hexdigest()[:32]


# ---------------------------------------------------------------------------------------------- the bake
def bake_irradiance(scene, P, Nrm, max_depth: int, settings: BakeSettings, chunk_rays: int = 1 << 21):
    """Smooth irradiance / pi ``(n, 3)`` at points ``P (n,3)`` of the scene's surfaces with normals ``Nrm (n,3)``.

    Each sample is ``bslam_path`` (depth ``max_depth``, AOVs on, ``bake_white``: the hit's BSDF replaced by a
    white Lambertian) along a short ray that ends on the surface at the point (from ``offset_m`` above it, along
    ``-n``): its radiance minus the delta lights' direct part (the ``delta`` AOV) is ``E_s / pi`` (``f = 1 / pi``),
    estimated with the integrator's own sky MIS and bounces, on any surface. Samples whose ray misses the
    point's surface are left out; returns ``(E / pi (n, 3), number of samples used (n,))``.
    """
    from bslam.backend import mitsuba
    from bslam.render import integrator as bi

    mi = mitsuba()
    import drjit as dr

    P = np.asarray(P, dtype=np.float32).reshape(-1, 3)
    Nrm = np.asarray(Nrm, dtype=np.float32).reshape(-1, 3)
    n = len(P)
    bi.register()
    integ = mi.load_dict({**bi.integrator_dict(max_depth, aovs=True), "texture_footprint_px": 0.0,
                          "bake_white": True})
    out = np.zeros((n, 3), dtype=np.float64)
    count = np.zeros(n, dtype=np.float64)
    # low-discrepancy samples per point (as the frames' ldsampler): far less variance than independent ones
    sampler = mi.load_dict({"type": "ldsampler", "sample_count": int(settings.spp)})
    spp = int(sampler.sample_count())  # (a power of two)
    sampler.set_samples_per_wavefront(spp)
    per = max(1, chunk_rays // spp)  # points per chunk
    h = float(settings.offset_m)
    for ci, i0 in enumerate(range(0, n, per)):
        i1 = min(n, i0 + per)
        m = (i1 - i0) * spp
        sampler.seed((int(settings.seed) * 7919 + ci) & 0xFFFFFFFF, m)
        pix = dr.arange(mi.UInt32, m) // dr.opaque(mi.UInt32, spp)
        p = mi.Point3f(*(dr.gather(mi.Float, mi.Float(P[i0:i1, c]), pix) for c in range(3)))
        nn = mi.Vector3f(*(dr.gather(mi.Float, mi.Float(Nrm[i0:i1, c]), pix) for c in range(3)))
        ray = mi.Ray3f(p + nn * h, -nn)
        ray.maxt = mi.Float(2.0 * h)
        L, _, aov = integ.sample(scene, sampler, ray, None, True)
        # the ray reached the point's own surface: the first hit's shading normal (the ``nn`` AOV, 0 where the ray
        # missed) is the point's
        ok = dr.dot(mi.Vector3f(aov[3], aov[4], aov[5]), nn) > 0.5
        r = dr.select(ok, mi.Color3f(L) - mi.Color3f(aov[7], aov[8], aov[9]), 0.0)  # L - delta = E_s / pi
        w = dr.select(ok, 1.0, 0.0)
        dr.eval(r, w)
        ch = [dr.block_sum(r[c], spp) for c in range(3)] + [dr.block_sum(w, spp)]
        res = np.stack([np.asarray(c, dtype=np.float64) for c in ch], axis=-1)
        out[i0:i1] = res[:, :3] / np.maximum(res[:, 3:], 1.0)
        count[i0:i1] = res[:, 3]
    return out, count


def _fill_unknown(E, F, unknown, n_iter: int = 64):
    """Replace unknown vertices' values by the mean of known neighbours (repeated outwards)."""
    E = E.copy()
    known = ~unknown
    if known.all() or not known.any():
        return E
    i = np.concatenate([F[:, 0], F[:, 1], F[:, 2], F[:, 1], F[:, 2], F[:, 0]])
    j = np.concatenate([F[:, 1], F[:, 2], F[:, 0], F[:, 0], F[:, 1], F[:, 2]])
    n = len(E)
    for _ in range(n_iter):
        todo = ~known
        if not todo.any():
            break
        src = known[j] & todo[i]
        if not src.any():
            break
        acc = np.zeros((n, E.shape[1]))
        np.add.at(acc, i[src], E[j[src]])
        cnt = np.bincount(i[src], minlength=n)
        got = cnt > 0
        E[got] = acc[got] / cnt[got, None]
        known = known | got
    return E


_LUM = np.array([0.2126, 0.7152, 0.0722])


def _bake_arrays(mi, scene, max_depth: int, s: BakeSettings) -> dict:
    """Refine, bake, refine where neighbouring vertices differ, bake the new vertices, ...; then fill."""
    meshes = []
    for _sh, V, N, UV, F in _meshes(mi, scene):
        if N is None:  # face normals: give each face its own vertices so a per-vertex normal exists
            V, UV = V[F].reshape(-1, 3), (None if UV is None else UV[F].reshape(-1, 2))
            fn = np.cross(V[1::3] - V[0::3], V[2::3] - V[0::3])
            fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
            N = np.repeat(fn, 3, axis=0)
            F = np.arange(len(V)).reshape(-1, 3)
        meshes.append(list(subdivide(V, N, UV, F, s.spacing_m)))
    E = [np.zeros((len(m[0]), 3)) for m in meshes]
    C = [np.zeros(len(m[0])) for m in meshes]
    todo = [np.arange(len(m[0])) for m in meshes]  # vertices still to bake, per mesh
    stats = []
    for rnd in range(s.max_rounds + 1):
        # bake at a point nudged from the vertex into one of its faces (2 % of the way to its centroid, at most
        # 1 cm): a ray aimed exactly at a corner may end on a neighbouring face of a box
        P = np.concatenate([_nudged(m[0], m[3], t) for m, t in zip(meshes, todo)])
        Nn = np.concatenate([m[1][t] for m, t in zip(meshes, todo)])
        if len(P) == 0:
            break
        Eb, Cb = bake_irradiance(scene, P, Nn, max_depth, s)
        stats.append(len(P))
        off = 0
        for k, t in enumerate(todo):
            E[k][t], C[k][t] = Eb[off:off + len(t)], Cb[off:off + len(t)]
            off += len(t)
        if rnd == s.max_rounds:
            break
        # refine edges longer than min_spacing_m whose ends differ by more than `contrast` (relative luminance;
        # unknown vertices count as dark, so edges into buried regions are refined too)
        y_all = np.concatenate([np.where(c > 0, e @ _LUM, 0.0) for e, c in zip(E, C)])
        floor = 0.05 * max(float(np.median(y_all[y_all > 0])) if np.any(y_all > 0) else 0.0, 1e-12)
        for k, m in enumerate(meshes):
            V, N, UV, F = m
            e, length = _edges(V, F)
            y = np.where(C[k] > 0, E[k] @ _LUM, 0.0)
            ya, yb = y[e[..., 0]], y[e[..., 1]]
            diff = np.abs(ya - yb) / np.maximum(0.5 * (ya + yb), floor)
            split = (length > s.min_spacing_m) & (diff > s.contrast)
            if not split.any():
                todo[k] = np.zeros(0, dtype=np.int64)
                continue
            n0 = len(V)
            V, N, UV, F, _ = _split_round(V, N, UV, F, split)
            meshes[k] = [V, N, UV, F]
            E[k] = np.concatenate([E[k], np.zeros((len(V) - n0, 3))])
            C[k] = np.concatenate([C[k], np.zeros(len(V) - n0)])
            todo[k] = np.arange(n0, len(V))
    arrays = {}
    for k, (V, N, UV, F) in enumerate(meshes):
        y = E[k] @ _LUM
        Ek = _fill_unknown(E[k], F, (C[k] == 0) | (y <= 1e-6 * max(float(np.median(y)), 1e-12)))
        arrays[f"V{k}"] = V.astype(np.float32)
        arrays[f"N{k}"] = N.astype(np.float32)
        if UV is not None:
            arrays[f"UV{k}"] = UV.astype(np.float32)
        arrays[f"F{k}"] = F.astype(np.uint32)
        arrays[f"E{k}"] = np.maximum(Ek, 0.0).astype(np.float32)
    arrays["rounds"] = np.array(stats, dtype=np.int64)
    arrays["ids"] = np.array([str(sh.id()) for sh in _ordered_shapes(mi, scene)])
    return arrays


def _nudged(V, F, idx):
    """Points of vertices ``idx`` moved 2 % (at most 1 cm) towards the centroid of a face that uses them."""
    owner = np.empty(len(V), dtype=np.int64)
    owner[F.ravel()] = np.repeat(np.arange(len(F)), 3)  # (some) face of each vertex
    c = V[F[owner[idx]]].mean(axis=1)
    v = c - V[idx]
    dist = np.linalg.norm(v, axis=1, keepdims=True)
    step = np.minimum(0.02 * dist, 0.01)
    return V[idx] + v / np.maximum(dist, 1e-30) * step


def _build_scene(mi, scene, arrays: dict):
    d = {"type": "scene"}
    shapes = _ordered_shapes(mi, scene)
    ids = [str(s.id()) for s in shapes]
    if "ids" in arrays and [str(x) for x in arrays["ids"]] != ids:
        raise RenderError(f"bake cache: shape ids {list(arrays['ids'])} do not match the scene's {ids}")
    for k, s in enumerate(shapes):
        V, N, F, E = arrays[f"V{k}"], arrays[f"N{k}"], arrays[f"F{k}"], arrays[f"E{k}"]
        UV = arrays.get(f"UV{k}")
        props = mi.Properties()
        props["bsdf"] = s.bsdf()
        m = mi.Mesh(s.id() or f"shape_{k}", len(V), len(F), props, True, UV is not None)
        p = mi.traverse(m)
        p["vertex_positions"] = mi.Float(V.ravel())
        p["vertex_normals"] = mi.Float(N.ravel())
        if UV is not None:
            p["vertex_texcoords"] = mi.Float(UV.ravel())
        p["faces"] = mi.UInt32(F.ravel())
        p.update()
        # add_attribute copies its values from a host vector; a JIT array there is read element by element
        m.add_attribute(ATTRIBUTE, 3, np.ascontiguousarray(E.ravel(), dtype=np.float32))
        name = str(s.id())
        d[name if name and name not in d and not name.startswith("emitter_") else f"shape_{k}"] = m  # keeps the ids
    for k, e in enumerate(scene.emitters()):
        d[f"emitter_{k}"] = e
    return mi.load_dict(d)


def baked_scene(scene, max_depth: int, settings: BakeSettings | None = None, files=(), cache=None,
                verbose: bool = False):
    """The scene with refined meshes carrying :data:`ATTRIBUTE`, from the cache or baked now.

    Returns ``(mi.Scene, info)``; ``info``: ``key``, ``cache_hit``, ``path``, ``n_vertices``, ``n_faces``,
    ``bake_s`` (0 on a cache hit), ``load_s``.
    """
    from bslam.backend import mitsuba
    from bslam.fsutil import atomic_write_bytes

    mi = mitsuba()
    s = settings or BakeSettings()
    if not isinstance(s, BakeSettings):
        raise ConfigError(f"baked_scene: settings must be a BakeSettings, got {s!r}")
    if not 2 <= int(max_depth):
        raise ConfigError(f"baked lighting needs max_depth >= 2 (1 = emitters only), got {max_depth}")
    t0 = time.perf_counter()
    key = bake_key(scene, max_depth, s, files)
    path = Path(cache) if cache is not None else cache_dir()
    path = path / f"{key}.npz"
    hit = False
    arrays = None
    if path.is_file():
        try:
            with np.load(path) as z:
                arrays = {k: z[k] for k in z.files}
            hit = True
        except (OSError, ValueError):  # a damaged cache file: bake again and replace it
            arrays = None
    bake_s = 0.0
    if arrays is None:
        tb = time.perf_counter()
        arrays = _bake_arrays(mi, scene, int(max_depth), s)
        bake_s = time.perf_counter() - tb
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())
    baked = _build_scene(mi, scene, arrays)
    nv = sum(len(v) for k, v in arrays.items() if k[0] == "V")
    nf = sum(len(v) for k, v in arrays.items() if k[0] == "F")
    info = {"key": key, "cache_hit": hit, "path": str(path), "n_vertices": int(nv), "n_faces": int(nf),
            "bake_s": round(bake_s, 3), "load_s": round(time.perf_counter() - t0 - bake_s, 3),
            "settings": s.to_dict(), "max_depth": int(max_depth),
            "baked_per_round": [int(v) for v in arrays.get("rounds", [])]}
    if verbose:
        print(f"bake {key}: {'cache hit' if hit else f'baked in {bake_s:.1f} s'}, {nv} vertices, {nf} faces, "
              f"vertices baked per round {info['baked_per_round']}")
    return baked, info
