"""Triangle meshes with per-vertex normals and UVs, their builders, and a deterministic binary PLY writer.

Meshes are plain numpy containers (:class:`Mesh`); every builder returns a new mesh. UVs are in
texture units (1 = one repeat of the texture; Mitsuba's ``bitmap`` wraps with ``repeat``), normally
computed from metric coordinates divided by the texture's metric size, so texel density is uniform
across a world.

The PLY writer emits ``binary_little_endian`` with ``x y z nx ny nz u v`` float32 vertex properties
and ``uchar``/``int`` triangle lists, which Mitsuba's ``ply`` shape reads; the same mesh gives the
same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bslam.errors import InputError

__all__ = ["Mesh", "concat", "quad", "box", "triplanar_uv", "from_trimesh", "ply_bytes"]


@dataclass(frozen=True)
class Mesh:
    """Triangles: ``vertices (N,3)`` [m], unit ``normals (N,3)``, ``uv (N,2)``, ``faces (M,3)`` int32."""

    vertices: np.ndarray
    normals: np.ndarray
    uv: np.ndarray
    faces: np.ndarray

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def bounds(self) -> np.ndarray:
        """``(2,3)`` min/max corner [m]."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])


def concat(meshes) -> Mesh:
    """Join meshes into one (face indices shifted); an empty list raises :class:`InputError`."""
    meshes = [m for m in meshes if m.n_faces > 0]
    if not meshes:
        raise InputError("concat: no non-empty meshes")
    offs = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]).astype(np.float64),
        np.concatenate([m.normals for m in meshes]).astype(np.float64),
        np.concatenate([m.uv for m in meshes]).astype(np.float64),
        np.concatenate([m.faces + o for m, o in zip(meshes, offs)]).astype(np.int32),
    )


def quad(origin, edge_u, edge_v, uv_origin=(0.0, 0.0), uv_size=(1.0, 1.0)) -> Mesh:
    """Planar rectangle ``origin + a edge_u + b edge_v`` (a, b in [0, 1]) as two triangles.

    The normal is ``edge_u x edge_v`` (normalised), so the front face is seen counter-clockwise.
    UV at ``(a, b)`` is ``uv_origin + (a, b) * uv_size``.
    """
    o = np.asarray(origin, dtype=np.float64)
    eu = np.asarray(edge_u, dtype=np.float64)
    ev = np.asarray(edge_v, dtype=np.float64)
    n = np.cross(eu, ev)
    nn = np.linalg.norm(n)
    if nn < 1e-12:
        raise InputError("quad: edges are parallel or zero")
    n = n / nn
    ab = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    v = o + ab[:, :1] * eu + ab[:, 1:] * ev
    uv = np.asarray(uv_origin, dtype=np.float64) + ab * np.asarray(uv_size, dtype=np.float64)
    return Mesh(v, np.tile(n, (4, 1)), uv, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32))


def box(lo, hi, *, tile_m=(1.0, 1.0), uv_offset=(0.0, 0.0), sides=("x-", "x+", "y-", "y+", "z+", "z-"),
        v_from_zero: bool = True) -> Mesh:
    """Axis-aligned box ``lo..hi`` [m] with outward faces; UVs metric / ``tile_m`` plus ``uv_offset``.

    Vertical faces: u runs along the face (metres from the face's left edge, walking around the box
    counter-clockwise seen from above), v is height (absolute ``z`` when ``v_from_zero``, so storeys
    of adjacent buildings line up; else from ``lo[2]``). Horizontal faces use world ``(x, y)``.
    ``sides`` picks which faces exist (``'z-'`` is the bottom).
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if np.any(hi <= lo):
        raise InputError(f"box: hi {hi.tolist()} must exceed lo {lo.tolist()} on every axis")
    tu, tv = float(tile_m[0]), float(tile_m[1])
    du, dv = float(uv_offset[0]), float(uv_offset[1])
    sx, sy, sz = hi - lo
    z0 = 0.0 if v_from_zero else lo[2]
    vb = (lo[2] - z0) / tv + dv
    out = []
    # walking counter-clockwise around the footprint: y- (along +x), x+ (along +y), y+ (along -x), x- (along -y)
    perim = 0.0
    walls = [
        ("y-", (lo[0], lo[1], lo[2]), (sx, 0.0, 0.0), sx),
        ("x+", (hi[0], lo[1], lo[2]), (0.0, sy, 0.0), sy),
        ("y+", (hi[0], hi[1], lo[2]), (-sx, 0.0, 0.0), sx),
        ("x-", (lo[0], hi[1], lo[2]), (0.0, -sy, 0.0), sy),
    ]
    for key, o, e, length in walls:
        if key in sides:
            out.append(quad(o, e, (0.0, 0.0, sz), (perim / tu + du, vb), (length / tu, sz / tv)))
        perim += length
    if "z+" in sides:
        out.append(quad((lo[0], lo[1], hi[2]), (sx, 0.0, 0.0), (0.0, sy, 0.0),
                        (lo[0] / tu + du, lo[1] / tv + dv), (sx / tu, sy / tv)))
    if "z-" in sides:
        out.append(quad((lo[0], hi[1], lo[2]), (sx, 0.0, 0.0), (0.0, -sy, 0.0),
                        (lo[0] / tu + du, hi[1] / tv + dv), (sx / tu, -sy / tv)))
    return concat(out)


def triplanar_uv(vertices, normals, tile_m: float, offset=(0.0, 0.0)) -> np.ndarray:
    """UVs ``(N,2)`` by projecting each vertex on the plane most facing its normal, divided by ``tile_m``."""
    v = np.asarray(vertices, dtype=np.float64)
    n = np.abs(np.asarray(normals, dtype=np.float64))
    ax = np.argmax(n, axis=1)
    uv = np.empty((len(v), 2))
    uv[ax == 0] = v[ax == 0][:, [1, 2]]
    uv[ax == 1] = v[ax == 1][:, [0, 2]]
    uv[ax == 2] = v[ax == 2][:, [0, 1]]
    return uv / tile_m + np.asarray(offset, dtype=np.float64)


def from_trimesh(tm, tile_m: float, offset=(0.0, 0.0)) -> Mesh:
    """Flat-shaded :class:`Mesh` from a ``trimesh.Trimesh`` (faces unshared) with triplanar UVs."""
    tri = np.asarray(tm.vertices, dtype=np.float64)[np.asarray(tm.faces)]  # (M,3,3)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = np.linalg.norm(fn, axis=1, keepdims=True)
    keep = ln[:, 0] > 1e-12
    tri, fn = tri[keep], fn[keep] / ln[keep]
    v = tri.reshape(-1, 3)
    n = np.repeat(fn, 3, axis=0)
    faces = np.arange(len(v), dtype=np.int32).reshape(-1, 3)
    return Mesh(v, n, triplanar_uv(v, n, tile_m, offset), faces)


def ply_bytes(mesh: Mesh, comment: str = "bslam") -> bytes:
    """Binary little-endian PLY of ``mesh`` (float32 ``x y z nx ny nz u v``; int32 triangle lists)."""
    nv, nf = len(mesh.vertices), mesh.n_faces
    if not (np.all(np.isfinite(mesh.vertices)) and np.all(np.isfinite(mesh.uv))):
        raise InputError("ply_bytes: mesh has non-finite vertices or UVs")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"comment {comment}\n"
        f"element vertex {nv}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "property float u\nproperty float v\n"
        f"element face {nf}\n"
        "property list uchar int vertex_indices\n"
        "end_header\n"
    ).encode("ascii")
    vert = np.concatenate([mesh.vertices, mesh.normals, mesh.uv], axis=1).astype("<f4")
    face = np.empty(nf, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = mesh.faces
    return header + vert.tobytes() + face.tobytes()
