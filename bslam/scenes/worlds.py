"""Layouts of the four shipped worlds: geometry per material, default trajectory and sun.

Every world is in our Z-up frame (metres), ground at ``z = 0`` (water in Venice), and comes with a
default trajectory spec the camera can follow without leaving the street (right-hand lane or canal
centre, 1.5 m above the ground). Geometry is built from textured boxes (:mod:`bslam.scenes.meshes`);
paint markings are thin quads 4 mm above the road. Layout randomness (building heights, lot widths,
facade offsets, rubble) comes from the ``rng`` passed in.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from bslam.scenes import meshes as M

__all__ = ["WorldSpec", "TEXTURES", "GLOSSY", "WORLDS", "build_world"]

# texture name -> (generator key, tile size [m] the UVs are divided by)
TEXTURES = {
    "facade_city": ("facade_city", (32.0, 6.0)),
    "facade_venice": ("facade_venice", (24.0, 6.0)),
    "facade_damaged": ("facade_damaged", (24.0, 6.0)),
    "shopfronts": ("shopfronts", (16.0, 3.0)),
    "shopfronts_damaged": ("shopfronts_damaged", (16.0, 3.0)),
    "asphalt": ("asphalt", (8.0, 8.0)),
    "pavers": ("pavers", (6.0, 6.0)),
    "stone": ("stone", (4.0, 4.0)),
    "quay": ("quay", (4.0, 4.0)),
    "paint": ("paint", (2.0, 2.0)),
    "water": ("water", (8.0, 8.0)),
    "rubble": ("rubble", (6.0, 6.0)),
    "roof": ("roof", (8.0, 8.0)),
}

# glossy material -> (the texture it shows through its coating, Mitsuba roughplastic parameters): a water film
# on asphalt is a dielectric coating (ior 1.333) over the darkened (nonlinear) road texture, nearly a mirror
GLOSSY = {
    "asphalt_wet": ("asphalt", {"alpha": 0.03, "int_ior": 1.333, "nonlinear": True}),
}


@dataclass
class WorldSpec:
    """A generated world before it is written: meshes by material, trajectory and sun defaults."""

    name: str
    description: str
    parts: dict = field(default_factory=lambda: defaultdict(list))  # material -> [Mesh]
    trajectory: dict = field(default_factory=dict)
    sun: tuple = (135.0, 40.0)
    fov_x_deg: float = 70.0

    def add(self, material: str, mesh: M.Mesh) -> None:
        self.parts[material].append(mesh)

    def meshes(self) -> dict:
        return {k: M.concat(v) for k, v in sorted(self.parts.items())}


def _tile(mat):
    return TEXTURES[GLOSSY[mat][0] if mat in GLOSSY else mat][1]


def _puddle(w: WorldSpec, cx, cy, rx, ry, z=0.006, n=24, mat="asphalt_wet"):
    """A flat elliptic puddle (triangle fan) on the road, its UVs aligned with the road texture below it."""
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    wobble = 1.0 + 0.12 * np.sin(3 * a) + 0.07 * np.cos(5 * a)  # not a perfect ellipse
    xy = np.column_stack([cx + rx * wobble * np.cos(a), cy + ry * wobble * np.sin(a)])
    v = np.vstack([[cx, cy], xy])
    verts = np.column_stack([v, np.full(len(v), z)])
    tu = _tile(mat)
    faces = np.array([[0, 1 + i, 1 + (i + 1) % n] for i in range(n)], dtype=np.int32)
    w.add(mat, M.Mesh(verts, np.tile([0.0, 0.0, 1.0], (len(v), 1)), v / np.asarray(tu), faces))


def _building(w: WorldSpec, rng, lo_xy, hi_xy, z0, height, facade, storey_offset=True, roof="roof",
              shops: str | None = None, cornice: bool = True):
    """A box building with a random facade offset (whole styles, keeping storeys aligned).

    ``shops`` (a shop-front texture) replaces the ground storey by a band 2-6 cm proud of the wall;
    ``cornice`` adds a 0.3 m overhanging stone cornice at the roof line (relief for parallax).
    """
    tu, tv = _tile(facade)
    n_styles = int(round(tu / 8.0))
    du = (int(rng.integers(0, n_styles)) * 8.0 + float(rng.uniform(0, 8.0))) / tu
    lo3 = (lo_xy[0], lo_xy[1], z0)
    hi3 = (hi_xy[0], hi_xy[1], z0 + height)
    w.add(facade, M.box(lo3, hi3, tile_m=(tu, tv), uv_offset=(du, 0.0), sides=("x-", "x+", "y-", "y+")))
    w.add(roof, M.box((lo_xy[0], lo_xy[1], z0 + height - 0.01), hi3, tile_m=_tile(roof), sides=("z+",)))
    if shops is not None and height > 6.0:
        e = float(rng.uniform(0.02, 0.06))  # varied so neighbouring bands never share a plane
        su, sv = _tile(shops)
        w.add(shops, M.box((lo_xy[0] - e, lo_xy[1] - e, z0), (hi_xy[0] + e, hi_xy[1] + e, z0 + 2.95),
                           tile_m=(su, sv), uv_offset=(float(rng.uniform()), 0.0), sides=("x-", "x+", "y-", "y+"),
                           v_from_zero=False))
    if cornice and height > 6.0:
        e = float(rng.uniform(0.2, 0.35))
        w.add("stone", M.box((lo_xy[0] - e, lo_xy[1] - e, z0 + height - 0.45), (hi_xy[0] + e, hi_xy[1] + e,
                             z0 + height - 0.05), tile_m=_tile("stone"), v_from_zero=False))


def _block_buildings(w, rng, x0, x1, y0, y1, z0, hmin, hmax, facade, lot=(8.0, 16.0), depth=(10.0, 14.0),
                     damaged=0.0, shops=None, shop_frac=0.6):
    """Buildings around the perimeter of a block footprint ``[x0,x1] x [y0,y1]`` (inner courtyard left empty)."""
    def lots(a, b):
        cuts = [a]
        while cuts[-1] < b - lot[0] * 1.5:
            cuts.append(cuts[-1] + float(rng.uniform(*lot)))
        if len(cuts) == 1:
            cuts.append(b)
        cuts[-1] = b
        return cuts

    def put(lx0, lx1, ly0, ly1):
        if lx1 - lx0 < 1.0 or ly1 - ly0 < 1.0:
            return
        h = float(rng.uniform(hmin, hmax))
        h = max(3.0 * round(h / 3.0), 6.0) + 0.6
        if damaged > 0 and rng.uniform() < damaged:
            # broken top: the full-height part covers only a piece; the rest steps down jaggedly
            k = int(rng.integers(2, 4))
            xs = np.linspace(lx0, lx1, k + 1) if (lx1 - lx0) >= (ly1 - ly0) else None
            ys = np.linspace(ly0, ly1, k + 1) if xs is None else None
            for i in range(k):
                hi = h * float(rng.uniform(0.35, 1.0))
                sh = shops if rng.uniform() < shop_frac else None
                if xs is not None:
                    _building(w, rng, (xs[i], ly0), (xs[i + 1], ly1), z0, hi, facade, shops=sh, cornice=False)
                else:
                    _building(w, rng, (lx0, ys[i]), (lx1, ys[i + 1]), z0, hi, facade, shops=sh, cornice=False)
        else:
            _building(w, rng, (lx0, ly0), (lx1, ly1), z0, h, facade, shops=shops if rng.uniform() < shop_frac else None)

    dy = min(float(rng.uniform(*depth)), (y1 - y0) / 2)
    dx = min(float(rng.uniform(*depth)), (x1 - x0) / 2)
    cx = lots(x0, x1)
    for a, b in zip(cx[:-1], cx[1:]):
        put(a, b, y0, y0 + dy)  # south row
        put(a, b, y1 - dy, y1)  # north row
    cy = lots(y0 + dy, y1 - dy) if (y1 - dy) - (y0 + dy) > 1.0 else []
    for a, b in zip(cy[:-1], cy[1:]):
        put(x0, x0 + dx, a, b)  # west column
        put(x1 - dx, x1, a, b)  # east column


def _row(w, rng, x0, x1, y0, y1, z0, hmin, hmax, facade, lot=(8.0, 16.0)):
    """A row of buildings filling ``[x0,x1] x [y0,y1]``, split into lots along its long side."""
    along_x = (x1 - x0) >= (y1 - y0)
    a, b = (x0, x1) if along_x else (y0, y1)
    cuts = [a]
    while cuts[-1] < b - lot[0] * 1.5:
        cuts.append(cuts[-1] + float(rng.uniform(*lot)))
    if len(cuts) == 1:
        cuts.append(b)
    cuts[-1] = b
    for c0, c1 in zip(cuts[:-1], cuts[1:]):
        h = max(3.0 * round(float(rng.uniform(hmin, hmax)) / 3.0), 6.0) + 0.6
        lo, hi = ((c0, y0), (c1, y1)) if along_x else ((x0, c0), (x1, c1))
        _building(w, rng, lo, hi, z0, h, facade)


def _backdrop(w, rng, X0, X1, Y0, Y1, hmin, hmax, facade, depth=12.0, z0=0.0, lot=(8.0, 16.0)):
    """Buildings all around the world's edge so that views down a street end in facades, not sky."""
    _row(w, rng, X0 - depth, X1 + depth, Y0 - depth, Y0, z0, hmin, hmax, facade, lot)
    _row(w, rng, X0 - depth, X1 + depth, Y1, Y1 + depth, z0, hmin, hmax, facade, lot)
    _row(w, rng, X0 - depth, X0, Y0, Y1, z0, hmin, hmax, facade, lot)
    _row(w, rng, X1, X1 + depth, Y0, Y1, z0, hmin, hmax, facade, lot)


def _paint_line(w, p0, p1, width, dash=None, gap=None, z=0.004):
    """Paint stripe(s) from ``p0`` to ``p1`` (2-D) of ``width`` [m]; dashed when ``dash`` and ``gap`` are given."""
    p0 = np.asarray(p0, float)
    p1 = np.asarray(p1, float)
    d = p1 - p0
    L = float(np.linalg.norm(d))
    u = d / L
    nrm = np.array([-u[1], u[0]])
    segs = [(0.0, L)] if dash is None else [(s, min(s + dash, L)) for s in np.arange(0.0, L, dash + gap)]
    tu = _tile("paint")[0]
    for s0, s1 in segs:
        a = p0 + u * s0 - nrm * width / 2
        eu = np.r_[u * (s1 - s0), 0.0]
        ev = np.r_[nrm * width, 0.0]
        w.add("paint", M.quad(np.r_[a, z], eu, ev, (s0 / tu, 0.0), ((s1 - s0) / tu, width / tu)))


def _street_grid(w, rng, xs, ys, road_w, walk_w, hmin, hmax, facade, curb_h=0.15, margin=30.0, damaged=0.0,
                 lamp_every=15.0, shops=None):
    """Grid of streets on lines ``x = xs[i]`` and ``y = ys[j]``, sidewalks, buildings, markings, lamps."""
    X0, X1 = xs[0] - margin, xs[-1] + margin
    Y0, Y1 = ys[0] - margin, ys[-1] + margin
    # road everywhere (hidden under blocks)
    tu = _tile("asphalt")
    w.add("asphalt", M.quad((X0, Y0, 0.0), (X1 - X0, 0, 0), (0, Y1 - Y0, 0), (X0 / tu[0], Y0 / tu[1]),
                            ((X1 - X0) / tu[0], (Y1 - Y0) / tu[1])))
    ex = [X0 - road_w] + list(xs) + [X1 + road_w]
    ey = [Y0 - road_w] + list(ys) + [Y1 + road_w]
    hr = road_w / 2
    for i in range(len(ex) - 1):
        for j in range(len(ey) - 1):
            bx0, bx1 = max(ex[i] + hr, X0), min(ex[i + 1] - hr, X1)
            by0, by1 = max(ey[j] + hr, Y0), min(ey[j + 1] - hr, Y1)
            if bx1 - bx0 < 4 or by1 - by0 < 4:
                continue
            # sidewalk slab: pavers on top, stone curb faces
            w.add("pavers", M.box((bx0, by0, 0.0), (bx1, by1, curb_h), tile_m=_tile("pavers"), sides=("z+",)))
            w.add("stone", M.box((bx0, by0, 0.0), (bx1, by1, curb_h), tile_m=_tile("stone"),
                                 sides=("x-", "x+", "y-", "y+"), v_from_zero=False))
            _block_buildings(w, rng, bx0 + walk_w, bx1 - walk_w, by0 + walk_w, by1 - walk_w, curb_h, hmin, hmax,
                             facade, damaged=damaged, shops=shops)
            # street lamps / posts along the curb
            for side in range(4):
                if side < 2:
                    yv = by0 + 0.5 if side == 0 else by1 - 0.5
                    for xv in np.arange(bx0 + 3.0, bx1 - 2.0, lamp_every):
                        _post(w, xv + float(rng.uniform(-1, 1)), yv, curb_h)
                else:
                    xv = bx0 + 0.5 if side == 2 else bx1 - 0.5
                    for yv in np.arange(by0 + 3.0, by1 - 2.0, lamp_every):
                        _post(w, xv, yv + float(rng.uniform(-1, 1)), curb_h)
    # markings: per street segment between intersections; crosswalks before each intersection
    for x in xs:
        for a, b in zip(ey[:-1], ey[1:]):
            s0, s1 = max(a + hr + 4.0, Y0), min(b - hr - 4.0, Y1)
            if s1 - s0 > 6:
                _paint_line(w, (x, s0), (x, s1), 0.12, dash=3.0, gap=3.0)
                _paint_line(w, (x - hr + 0.35, s0), (x - hr + 0.35, s1), 0.10)
                _paint_line(w, (x + hr - 0.35, s0), (x + hr - 0.35, s1), 0.10)
        for y in ys:
            for sgn in (-1, 1):
                yc = y + sgn * (hr + 2.0)
                for k in np.arange(-hr + 0.6, hr - 0.4, 1.0):
                    _paint_line(w, (x + k, yc - 1.5), (x + k, yc + 1.5), 0.5)
    for y in ys:
        for a, b in zip(ex[:-1], ex[1:]):
            s0, s1 = max(a + hr + 4.0, X0), min(b - hr - 4.0, X1)
            if s1 - s0 > 6:
                _paint_line(w, (s0, y), (s1, y), 0.12, dash=3.0, gap=3.0)
                _paint_line(w, (s0, y - hr + 0.35), (s1, y - hr + 0.35), 0.10)
                _paint_line(w, (s0, y + hr - 0.35), (s1, y + hr - 0.35), 0.10)
        for x in xs:
            for sgn in (-1, 1):
                xc = x + sgn * (hr + 2.0)
                for k in np.arange(-hr + 0.6, hr - 0.4, 1.0):
                    _paint_line(w, (xc - 1.5, y + k), (xc + 1.5, y + k), 0.5)
    _backdrop(w, rng, X0, X1, Y0, Y1, hmin, hmax, facade)
    return (X0, X1, Y0, Y1)


def _post(w, x, y, z0, h=4.5):
    w.add("stone", M.box((x - 0.08, y - 0.08, z0), (x + 0.08, y + 0.08, z0 + h), tile_m=_tile("stone"),
                         sides=("x-", "x+", "y-", "y+", "z+")))
    w.add("roof", M.box((x - 0.25, y - 0.15, z0 + h - 0.05), (x + 0.25, y + 0.15, z0 + h + 0.12),
                        tile_m=_tile("roof")))


def _rubble_pile(w, rng, cx, cy, radius, n, zmax=1.2):
    """Heap of random tilted concrete chunks and brick fragments around ``(cx, cy)``."""
    import trimesh

    for _ in range(n):
        r = radius * math.sqrt(float(rng.uniform()))
        a = float(rng.uniform(0, 2 * math.pi))
        size = rng.uniform(0.2, 1.1, size=3) * np.array([1.0, 1.0, 0.6])
        tm = trimesh.creation.box(extents=size)
        rot = trimesh.transformations.euler_matrix(*rng.uniform(-0.6, 0.6, size=2), float(rng.uniform(0, math.pi)))
        h = zmax * (1.0 - r / radius) * float(rng.uniform(0.2, 1.0))
        rot[:3, 3] = (cx + r * math.cos(a), cy + r * math.sin(a), h * 0.5)
        tm.apply_transform(rot)
        mat = "rubble" if rng.uniform() < 0.6 else "stone"
        w.add(mat, M.from_trimesh(tm, _tile(mat)[0], offset=rng.uniform(0, 1, size=2)))
    tm = trimesh.creation.icosphere(subdivisions=1, radius=1.0)
    v = np.asarray(tm.vertices) * np.array([radius, radius, zmax * 0.7])
    v[:, 2] = np.maximum(v[:, 2], -0.05)
    v = v * (1.0 + 0.15 * rng.uniform(-1, 1, size=(len(v), 1)))
    tm = trimesh.Trimesh(v + np.array([cx, cy, 0.0]), tm.faces, process=False)
    w.add("rubble", M.from_trimesh(tm, _tile("rubble")[0]))


def _car(w, rng, x, y, heading_x: bool, mat="roof"):
    """A parked car (two boxes) - or a burnt-out shell when ``mat='rubble'``."""
    L, W = float(rng.uniform(3.8, 4.6)), 1.8
    lx, ly = (L, W) if heading_x else (W, L)
    w.add(mat, M.box((x - lx / 2, y - ly / 2, 0.2), (x + lx / 2, y + ly / 2, 0.95), tile_m=_tile(mat)))
    cx, cy = (lx * 0.3, ly * 0.45) if heading_x else (lx * 0.45, ly * 0.3)
    w.add("facade_damaged" if mat == "rubble" else "stone",
          M.box((x - cx, y - cy, 0.95), (x + cx, y + cy, 1.45), tile_m=_tile("stone")))


# ----------------------------------------------------------------------------- the four worlds

def _city_straight(rng) -> WorldSpec:
    w = WorldSpec("city_straight", "Grid city: blocks of varied height, sidewalks and markings; long straight street "
                  "(camera drives 100 m along the right lane of the main street, y = -2 m).")
    xs = [-40.0, 0.0, 40.0, 80.0, 120.0, 160.0]
    ys = [-36.0, 0.0, 36.0]
    _street_grid(w, rng, xs, ys, road_w=8.0, walk_w=3.0, hmin=9.0, hmax=27.0, facade="facade_city", margin=22.0,
                 shops="shopfronts")
    for x in np.arange(-20.0, 150.0, 11.0):
        if rng.uniform() < 0.6 and all(abs(x - c) > 8 for c in xs):
            _car(w, rng, x, 3.1, True)
    w.trajectory = {"kind": "straight", "start_xy": [5.0, -2.0], "heading_deg": 0.0, "length_m": 100.0,
                    "height_m": 1.5, "speed_mps": 1.6667}
    w.sun = (150.0, 35.0)
    return w


def _city_loop(rng) -> WorldSpec:
    w = WorldSpec("city_loop", "Grid city; counter-clockwise loop around two blocks (right lane, 6 m corner radius).")
    xs = [-40.0, 0.0, 40.0, 80.0]
    ys = [-36.0, 0.0, 36.0]
    _street_grid(w, rng, xs, ys, road_w=8.0, walk_w=3.0, hmin=9.0, hmax=30.0, facade="facade_city", margin=22.0,
                 shops="shopfronts")
    o = 2.0  # lane offset (right-hand traffic, counter-clockwise loop: outward)
    wp = [[0.0 - o, 0.0 - o], [80.0 + o, 0.0 - o], [80.0 + o, 36.0 + o], [0.0 - o, 36.0 + o]]
    w.trajectory = {"kind": "loop", "waypoints_xy": wp, "corner_radius_m": 6.0, "height_m": 1.5,
                    "speed_mps": 1.6667}
    w.sun = (60.0, 40.0)
    return w


def _venice_loop(rng) -> WorldSpec:
    w = WorldSpec("venice_loop", "Venice-like: 7 m canals between tall stucco facades rising from the water, stone "
                  "quays with algae, walkways and low bridges; the camera (a boat, 1.5 m above the water) circles "
                  "one island along the canal centres (3.5 m corner radius).")
    cw = 7.0  # canal width
    xs = [-34.0, 0.0, 34.0, 68.0]
    ys = [-28.0, 0.0, 28.0, 56.0]
    X0, X1, Y0, Y1 = xs[0] - 20, xs[-1] + 20, ys[0] - 20, ys[-1] + 20
    tu = _tile("water")
    w.add("water", M.quad((X0, Y0, 0.0), (X1 - X0, 0, 0), (0, Y1 - Y0, 0), (X0 / tu[0], Y0 / tu[1]),
                          ((X1 - X0) / tu[0], (Y1 - Y0) / tu[1])))
    ex = [X0 - cw] + xs + [X1 + cw]
    ey = [Y0 - cw] + ys + [Y1 + cw]
    for i in range(len(ex) - 1):
        for j in range(len(ey) - 1):
            bx0, bx1 = max(ex[i] + cw / 2, X0), min(ex[i + 1] - cw / 2, X1)
            by0, by1 = max(ey[j] + cw / 2, Y0), min(ey[j + 1] - cw / 2, Y1)
            if bx1 - bx0 < 4 or by1 - by0 < 4:
                continue
            # quay wall (stone with algae at the waterline), 1.2 m high, one tile of v
            q = _tile("quay")
            w.add("quay", M.box((bx0, by0, -0.6), (bx1, by1, 0.6), tile_m=(q[0], q[1] / 1.0),
                                uv_offset=(float(rng.uniform()), 0.15), sides=("x-", "x+", "y-", "y+"),
                                v_from_zero=True))
            # a walkway (fondamenta) on one random side of the island, else buildings at the quay edge
            side = int(rng.integers(0, 4))
            ins = [0.0, 0.0, 0.0, 0.0]
            ins[side] = 1.8
            w.add("pavers", M.box((bx0, by0, 0.0), (bx1, by1, 0.6), tile_m=_tile("pavers"), sides=("z+",)))
            _block_buildings(w, rng, bx0 + ins[0], bx1 - ins[1], by0 + ins[2], by1 - ins[3], 0.6, 11.0, 21.0,
                             "facade_venice", lot=(5.0, 10.0), depth=(8.0, 11.0))
    _backdrop(w, rng, X0, X1, Y0, Y1, 11.0, 21.0, "facade_venice", z0=-0.5, lot=(5.0, 10.0))
    # low flat bridges across some canals
    for x, y, along_x in [(17.0, 28.0, False), (34.0, 14.0, True), (-17.0, 0.0, False), (51.0, 0.0, False),
                          (0.0, 42.0, True)]:
        bl, bw = cw + 2.0, 2.6
        lx, ly = (bw, bl) if not along_x else (bl, bw)
        w.add("stone", M.box((x - lx / 2, y - ly / 2, 2.6), (x + lx / 2, y + ly / 2, 3.0), tile_m=_tile("stone")))
        for s in (-1, 1):
            if along_x:
                w.add("stone", M.box((x - lx / 2, y + s * (bw / 2 - 0.1) - 0.1, 3.0),
                                     (x + lx / 2, y + s * (bw / 2 - 0.1) + 0.1, 3.9), tile_m=_tile("stone")))
            else:
                w.add("stone", M.box((x + s * (bw / 2 - 0.1) - 0.1, y - ly / 2, 3.0),
                                     (x + s * (bw / 2 - 0.1) + 0.1, y + ly / 2, 3.9), tile_m=_tile("stone")))
    # mooring poles along the canals
    placed = 0
    while placed < 40:
        off = float(rng.choice([-1, 1])) * (cw / 2 - 0.6)
        if rng.uniform() < 0.5:
            x, y = float(rng.choice(xs)) + off, float(rng.uniform(ys[0], ys[-1]))
            along = [abs(y - c) for c in ys]
        else:
            x, y = float(rng.uniform(xs[0], xs[-1])), float(rng.choice(ys)) + off
            along = [abs(x - c) for c in xs]
        if min(along) < cw / 2 + 3.0:  # keep the crossings clear
            continue
        w.add("stone", M.box((x - 0.12, y - 0.12, -0.5), (x + 0.12, y + 0.12, 2.8), tile_m=_tile("stone")))
        placed += 1
    wp = [[0.0, 0.0], [34.0, 0.0], [34.0, 28.0], [0.0, 28.0]]
    w.trajectory = {"kind": "loop", "waypoints_xy": wp, "corner_radius_m": 3.5, "height_m": 1.5,
                    "speed_mps": 1.6667}
    w.sun = (120.0, 62.0)
    w.fov_x_deg = 75.0
    return w


def _downtown_loop(rng) -> WorldSpec:
    w = WorldSpec("downtown_loop", "Downtown after a disaster: 14 m roads with 4 m sidewalks, tall damaged buildings "
                  "with broken tops and windows, rubble heaps, burnt cars and glossy wet-road puddles; "
                  "counter-clockwise loop around one block (right lane, 9 m corner radius).")
    xs = [-55.0, 0.0, 55.0, 110.0]
    ys = [-50.0, 0.0, 50.0]
    _street_grid(w, rng, xs, ys, road_w=14.0, walk_w=4.0, hmin=15.0, hmax=45.0, facade="facade_damaged",
                 margin=25.0, damaged=0.5, lamp_every=20.0, shops="shopfronts_damaged")
    # rubble heaps along the curbs and on the road edge, burnt cars
    placed = 0
    while placed < 26:
        d = float(rng.choice([-1, 1])) * float(rng.uniform(7.0, 9.5))
        rad = float(rng.uniform(1.0, min(3.0, abs(d) - 5.5)))
        if rng.uniform() < 0.5:
            x, y = float(rng.uniform(xs[0], xs[-1])), float(rng.choice(ys)) + d
            along = [abs(x - c) for c in xs]
        else:
            x, y = float(rng.choice(xs)) + d, float(rng.uniform(ys[0], ys[-1]))
            along = [abs(y - c) for c in ys]
        if min(along) < 7.0 + 4.0 + rad:  # keep intersections (the other street's lanes) clear
            continue
        _rubble_pile(w, rng, x, y, rad, int(rng.integers(5, 12)))
        placed += 1
    placed = 0
    while placed < 8:
        if rng.uniform() < 0.5:
            x, y, hx = float(rng.uniform(xs[0], xs[-1])), float(rng.choice(ys)) + float(rng.choice([-5.6, 5.6])), True
            along = [abs(x - c) for c in xs]
        else:
            x, y, hx = float(rng.choice(xs)) + float(rng.choice([-5.6, 5.6])), float(rng.uniform(ys[0], ys[-1])), False
            along = [abs(y - c) for c in ys]
        if min(along) < 7.0 + 4.0 + 2.5:
            continue
        _car(w, rng, x, y, hx, mat="rubble")
        placed += 1
    # dust patches on the road
    tu = _tile("rubble")
    for _ in range(20):
        x = float(rng.uniform(xs[0], xs[-1]))
        y = float(rng.uniform(ys[0], ys[-1]))
        s = float(rng.uniform(2.0, 5.0))
        w.add("rubble", M.quad((x, y, 0.002), (s, 0, 0), (0, s, 0), (x / tu[0], y / tu[1]), (s / tu[0], s / tu[1])))
    # wet road (burst pipes): puddles in the first leg's lane, mirrors of the sky and, contre-jour, of the sun
    _puddle(w, 21.0, -3.8, 6.5, 2.4)
    _puddle(w, 31.5, -2.2, 2.5, 1.4)
    o = 3.5
    wp = [[0.0 - o, 0.0 - o], [55.0 + o, 0.0 - o], [55.0 + o, 50.0 + o], [0.0 - o, 50.0 + o]]
    w.trajectory = {"kind": "loop", "waypoints_xy": wp, "corner_radius_m": 9.0, "height_m": 1.5,
                    "speed_mps": 1.6667}
    w.sun = (200.0, 30.0)
    return w


WORLDS = {
    "city_straight": _city_straight,
    "city_loop": _city_loop,
    "venice_loop": _venice_loop,
    "downtown_loop": _downtown_loop,
}


def build_world(name: str, rng: np.random.Generator) -> WorldSpec:
    """Generate the named world's layout with ``rng`` (see :data:`WORLDS`)."""
    return WORLDS[name](rng)
