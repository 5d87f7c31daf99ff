"""Renderer speed, pipeline overhead, image noise and effect costs: ``python benchmarks/render.py [--quick]``.

Prints one table (all figures measured in this one run, at 640x480 unless noted):

* per shipped world and spp 1/4/16 (ldsampler, ``bslam_path`` depth 3, mip-mapped textures): the first frame (kernel compile; a
  fresh ``DRJIT_CACHE_DIR`` unless ``--keep-cache``) and warm ms/frame, frames/s and CPU-s/frame;
* our per-frame pipeline (render + 8-bit conversion + PNG encode + atomic write + resume record, through
  ``render_sequence``) vs. a bare ``mi.render`` of the same frames: ratio of wall and of CPU time
  (target <= 1.15);
* image noise in grey levels: std of the difference of two renders with different seeds / sqrt(2), for
  Mitsuba's ``path`` (independent 8 spp, ldsampler 16 spp) and ``bslam_path`` (:mod:`bslam.render.integrator`)
  with and without the guided denoiser, each with its RMSE against a many-spp reference and its sharpness
  (gradient ratio); the VO-grade candidates also get the frame rate of the whole per-frame pipeline
  (target: noise <= 3 grey levels at >= 1 frame/s, 640x480, 2 cores);
* one row per camera effect (rolling shutter, motion blur, both) at equal spp: ms/frame and ratio to the
  plain frame (target RS+MB <= 1.2), and the number of kernels compiled while poses change (target 0);
* baked lighting (``Renderer(lighting="baked")``, :mod:`bslam.render.bake`) beside today's VO-grade setting in the
  noise table (4 spp + the 0.5 px low-pass alone - what ``denoise=True`` gives a baked world -, no filter,
  1 spp independent and 4 spp stratified + low-pass), with the bake's size and cost in a note; ``--only lighting``
  runs just path vs baked: per world the warm frame of both (and the bake: computed or a cache hit), then per world
  the noise table of today's depth-3 setting and the two baked 4-spp rows, each with the whole pipeline's frames/s;
* the glossy world (``--only glossy`` runs just these): ``downtown_loop``'s wet-road puddles contre-jour (sun
  ahead at 20 deg, its disc and its reflection in view), warm ms/frame, noise, RMSE against a many-spp reference
  and sharpness beside the diffuse rows above, for ``bslam_path`` (16 spp; 4 spp + denoise) and Mitsuba's ``path``
  (which has no sun disc: not in the sky, not in reflections by delta lobes; the puddles' glossy lobe it lights
  with the delta sun as bslam_path does);
* the Blender test scene against Cycles (``--only blender``, when a Python with bpy and the mitsuba-blender add-on
  are found, else skipped with a note; :func:`blender_rows`): MAD and highlight area with the add-on's errors
  corrected and as written, CPU-s per frame against Cycles at depth 3 and 6, baked against path on principled;
* dataset outputs (``--only dataset`` runs just these): a frame through a radial-tangential and an
  equidistant fisheye lens (per-ray table in the time-sampled kernel) vs. the plain pinhole frame, and the whole
  per-frame pipeline (``render_sequence``) with a stereo rig, with depth + normals + flow, and with both, vs. the
  plain mono pipeline: ms/frame and ratios, all in this one run.

CPU-s/frame is the process CPU time (all threads); ``2 / CPU-s`` is the frame rate the work alone would
allow on 2 idle cores. On a shared machine wall times are inflated by other processes; CPU time less so,
but drjit's waiting worker threads also burn CPU under contention, so at low spp (where 1 and 4 spp cost
the same) that estimate is pessimistic. Ratios are the robust figures.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

import numpy as np


def _fmt_row(cols, widths):
    return "  ".join(str(c).ljust(w) for c, w in zip(cols, widths))


class Timer:
    def __enter__(self):
        self.w0, self.c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *a):
        self.wall = time.perf_counter() - self.w0
        self.cpu = time.process_time() - self.c0


def run(quick: bool = False, keep_cache: bool = False, width: int = 640, height: int = 480, worlds=None) -> list:
    if not keep_cache and "DRJIT_CACHE_DIR" not in os.environ:
        os.environ["DRJIT_CACHE_DIR"] = tempfile.mkdtemp(prefix="bslam_bench_drjit_")
    from bslam.backend import mitsuba

    mi = mitsuba()
    import drjit as dr

    from bslam.render import Renderer, camera_for_scene, render_sequence
    from bslam.render.camera import to_mitsuba_transform
    from bslam.scenes import WORLD_NAMES, list_scenes, load_scene

    rows: list[tuple] = []
    notes: list[str] = [f"variant {mi.variant()}, drjit threads {dr.thread_count()}, "
                        f"load average {os.getloadavg()[0]:.1f} (1 min) on {os.cpu_count()} CPUs"]
    built = {d["name"]: d.get("built", False) for d in list_scenes()}
    names = list(worlds or WORLD_NAMES)
    if quick:
        names = names[:1]
    spps = (1, 4) if quick else (1, 4, 16)
    n_warm = 2
    default_world = names[0]
    handles = {}
    for name in names:
        if not built.get(name):
            notes.append(f"{name}: not built (run `bslam scenes build`); skipped")
            continue
        h = load_scene(name)
        handles[name] = h
        cam = camera_for_scene(h, width, height)
        tr = h.default_trajectory(25.0)
        idx = np.linspace(len(tr) * 0.2, len(tr) * 0.8, n_warm + 1).astype(int)
        for spp in spps:
            r = Renderer(h, cam, spp=spp)
            with Timer() as t_first:
                r.render(tr.T_world_cam[idx[0]], seed=0)
            with Timer() as t_warm:
                for j, k in enumerate(idx[1:]):
                    r.render(tr.T_world_cam[k], seed=j + 1)
            ms = 1000 * t_warm.wall / n_warm
            eff = r.settings()["spp_effective"]  # ldsampler takes 4 for a request of 1
            label = f"{name} spp {spp}" + (f" (takes {eff})" if eff != spp else "")
            rows.append((label, f"first {1000 * t_first.wall:.0f} ms", f"warm {ms:.0f} ms",
                         f"{1000 / ms:.2f} fps", f"CPU {t_warm.cpu / n_warm:.2f} s/frame",
                         f"2/CPU-s {2 / (t_warm.cpu / n_warm):.2f} fps"))
            print(_fmt_row(rows[-1], (26, 14, 14, 10, 20, 24)), flush=True)

    if default_world not in handles:
        notes.append("default world missing: pipeline, noise and effect rows skipped")
        return rows, notes
    h = handles[default_world]
    cam = camera_for_scene(h, width, height)
    tr = h.default_trajectory(25.0)

    # ---- pipeline vs bare mi.render (same frames, same spp/sampler/integrator, warm kernels)
    spp_p = 4
    n_p = 3 if quick else 4
    k0 = len(tr) // 3
    r = Renderer(h, cam, spp=spp_p)
    r.render(tr.T_world_cam[k0], seed=0)  # warm
    sensor, integ = r.sensor, r.integrator
    params = mi.traverse(sensor)
    bare_w = bare_c = ours_w = ours_c = 0.0
    from bslam.render.sequence import frame_seed

    sub = tr[k0:k0 + n_p]
    with tempfile.TemporaryDirectory() as tmp:
        # warm the sequence path once (imports, PNG encoder), into another folder
        render_sequence(h, sub, cam, os.path.join(tmp, "warm"), spp=spp_p, seed=0, progress=False, frames=1,
                        renderer=r)
        with Timer() as tb:
            for k in range(n_p):
                params["to_world"] = to_mitsuba_transform(r.sensor_to_world(sub.T_world_cam[k]))
                params.update()
                np.asarray(mi.render(h.scene, sensor=sensor, integrator=integ, spp=spp_p, seed=frame_seed(0, k)))
        bare_w, bare_c = tb.wall, tb.cpu
        with Timer() as to:
            render_sequence(h, sub, cam, os.path.join(tmp, "seq"), spp=spp_p, seed=0, progress=False, renderer=r)
        ours_w, ours_c = to.wall, to.cpu
    rows.append((f"pipeline/bare ({default_world}, spp {spp_p}, {n_p} frames)",
                 f"bare {1000 * bare_w / n_p:.0f} ms", f"ours {1000 * ours_w / n_p:.0f} ms",
                 f"wall ratio {ours_w / bare_w:.3f}", f"CPU ratio {ours_c / bare_c:.3f}", "target <= 1.15"))
    print(_fmt_row(rows[-1], (26, 14, 14, 18, 16, 16)), flush=True)

    rows += noise_rows(h, cam, tr, quick, notes, default_world)
    rows += effect_rows(h, cam, tr)
    rows += glossy_rows(width, height, quick, notes)
    rows += dataset_rows(h, cam, tr, quick)
    return rows, notes


def noise_rows(h, cam, tr, quick: bool, notes: list, world: str, lighting_only: bool = False) -> list:
    """Noise, RMSE against a many-spp reference, sharpness and (VO-grade candidates) pipeline frames/s."""
    from bslam.effects.photometric import PhotometricSettings, SensorPipeline
    from bslam.render import Renderer, render_sequence
    from bslam.render.denoise import DenoiseSettings

    rows = []
    # ---- noise (grey levels), ideal 8-bit gray conversion; error and sharpness against a reference
    pipe = SensorPipeline(PhotometricSettings(), cam, np.random.default_rng(0))

    def u8(rad):
        return pipe.process(rad, 10.0, 1.0, gray=True, frame=0)[0].astype(np.float64)

    def grad(img):  # mean absolute horizontal gradient [grey / px]: the detail a direct VO tracks
        return float(np.mean(np.abs(np.diff(img, axis=1))))

    T = tr.T_world_cam[len(tr) // 2]
    spp_ref = 64 if quick else 256
    refs = {}
    for md in ((3,) if lighting_only else (2, 3)):
        refs[md] = u8(Renderer(h, cam, spp=spp_ref, max_depth=md).render(T, seed=12345))
    stock = {"type": "path", "max_depth": 3}
    configs = [  # label, Renderer kwargs, max_depth of the reference, VO-grade candidate
        ("Mitsuba path, independent 8 spp", dict(spp=8, sampler="independent", integrator=stock), 3, False),
        ("Mitsuba path, ldsampler 16 spp", dict(spp=16, integrator=stock), 3, False),
        ("bslam_path d3, ldsampler 16 spp", dict(spp=16, max_depth=3), 3, False),
        ("bslam_path d3, 4 spp + denoise", dict(spp=4, max_depth=3, denoise=True), 3, True),
        ("bslam_path d2, 4 spp + denoise", dict(spp=4, max_depth=2, denoise=True), 2, True),
    ]
    if not quick and not lighting_only:
        configs.insert(2, ("Mitsuba path, ldsampler 4 spp + denoise", dict(spp=4, integrator=stock, denoise=True),
                           3, False))
    if lighting_only:  # today's VO-grade setting (depth 3) beside the baked ones
        configs = [c for c in configs if c[3] and c[2] == 3]
    lowpass = DenoiseSettings(n_levels=0)
    configs += [  # baked smooth lighting (bslam.render.bake): camera + sun rays per sample, one reflection segment
        ("baked d3, 4 spp + low-pass (denoise=True)", dict(spp=4, max_depth=3, lighting="baked", denoise=True), 3,
         True),
        ("baked d3, 4 spp, no filter", dict(spp=4, max_depth=3, lighting="baked"), 3, True),
    ]
    if not lighting_only:
        configs += [
            ("baked d3, 1 spp independent + low-pass", dict(spp=1, sampler="independent", max_depth=3,
                                                           lighting="baked", denoise=lowpass), 3, True),
            ("baked d3, 4 spp stratified + low-pass", dict(spp=4, sampler="stratified", max_depth=3,
                                                          lighting="baked", denoise=lowpass), 3, True),
        ]
    n_seq = 3 if quick else 6
    for label, kw, md, candidate in configs:
        with Timer() as t_make:
            r = Renderer(h, cam, **kw)
        if r.bake_info is not None and not any(f"bake: {world} " in n for n in notes):
            b = r.bake_info
            notes.append(f"bake: {world} depth 3, {b['n_vertices']} vertices / {b['n_faces']} faces "
                         f"(baked per round {b['baked_per_round']}), "
                         + (f"cache hit, loaded in {t_make.wall:.1f} s" if b["cache_hit"] else
                            f"baked in {b['bake_s']:.0f} s (load {b['load_s']:.1f} s)")
                         + f"; settings {b['settings']}")
        r.render(T, seed=100)  # compile / warm
        with Timer() as t1:
            a = r.render(T, seed=1)
        b = r.render(T, seed=2)
        ua = u8(a)
        noise = float(np.std(ua - u8(b)) / np.sqrt(2.0))
        rmse = float(np.sqrt(np.mean((ua - refs[md]) ** 2)))
        gr = grad(ua) / grad(refs[md])
        cols = [f"noise {label}", f"{noise:.2f} grey", f"RMSE vs ref {rmse:.2f}", f"gradient x{gr:.2f}",
                f"render {1000 * t1.wall:.0f} ms", f"CPU {t1.cpu:.2f} s"]
        if candidate:
            # frames/s of the whole per-frame pipeline (render + denoise + 8-bit + PNG + atomic write)
            with tempfile.TemporaryDirectory() as tmp:
                sub = tr[len(tr) // 2: len(tr) // 2 + n_seq]
                render_sequence(h, sub, cam, os.path.join(tmp, "warm"), progress=False, frames=1, renderer=r)
                with Timer() as ts:
                    render_sequence(h, sub, cam, os.path.join(tmp, "seq"), progress=False, renderer=r)
            fps = n_seq / ts.wall
            ok = noise <= 3.0 and fps >= 1.0
            cols += [f"pipeline {fps:.2f} fps (CPU {ts.cpu / n_seq:.2f} s/frame)",
                     "VO-grade target met" if ok else "target NOT met",
                     "issue-20 target (>= 3.6 fps) met" if ok and fps >= 3.6 else ""]
        else:
            cols += ["VO-grade" if noise <= 3.0 else "noisy"]
        if lighting_only:
            cols[0] = f"{world}: {cols[0]}"
        rows.append(tuple(cols))
        print(_fmt_row(rows[-1], (60 if lighting_only else 46, 12, 18, 14, 14, 10, 36, 20, 20)), flush=True)
    notes.append(f"noise rows: {world} frame {len(tr) // 2}; reference = bslam_path {spp_ref} spp (no denoise) "
                 "of the same depth; gradient = mean |horizontal gradient| / the reference's (1 = as sharp)")
    return rows


def effect_rows(h, cam, tr) -> list:
    """Rolling shutter / motion blur cost at equal spp, and kernels compiled while poses change."""
    import drjit as dr

    from bslam.effects.timing import SensorTiming
    from bslam.render import Renderer

    rows = []

    # ---- effects at equal spp
    spp_e = 4
    n_e = 2
    r = Renderer(h, cam, spp=spp_e)
    effects = [
        ("plain", SensorTiming(exposure_ms=10.0)),
        ("rolling shutter 30 us/row", SensorTiming(exposure_ms=10.0, line_delay_us=30.0)),
        ("motion blur 10 ms K=4", SensorTiming(exposure_ms=10.0, motion_blur=True, time_samples=4)),
        ("RS + MB", SensorTiming(exposure_ms=10.0, line_delay_us=30.0, motion_blur=True, time_samples=4)),
    ]
    ks = np.linspace(len(tr) * 0.3, len(tr) * 0.7, n_e + 1).astype(int)
    plain_ms = None
    for label, tm in effects:
        r.render_timed(tr, float(tr.t_s[ks[0]]), tm, seed=0)  # compile once per effect kernel
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        dr.kernel_history()
        with Timer() as te:
            for j, k in enumerate(ks[1:]):
                r.render_timed(tr, float(tr.t_s[k]), tm, seed=j + 1)
        hist = dr.kernel_history()
        dr.set_flag(dr.JitFlag.KernelHistory, False)
        compiled = sum(1 for x in hist if x.get("type") == dr.KernelType.JIT and not x.get("cache_hit")
                       and not x.get("cache_disk"))
        ms = 1000 * te.wall / n_e
        cpu = te.cpu / n_e
        if plain_ms is None:
            plain_ms, plain_cpu = ms, cpu
        rows.append((f"effect: {label} (spp {spp_e})", f"{ms:.0f} ms", f"wall x{ms / plain_ms:.3f}",
                     f"CPU x{cpu / plain_cpu:.3f}", f"kernels compiled while moving: {compiled}",
                     "target <= 1.2" if label == "RS + MB" else ""))
        print(_fmt_row(rows[-1], (36, 10, 12, 12, 34, 12)), flush=True)
    return rows


#: the glossy benchmark frame: downtown_loop, camera ~7 m before the big puddle, sun straight ahead at 20 deg
GLOSSY_WORLD, GLOSSY_FRAME, GLOSSY_SUN_ELEVATION_DEG = "downtown_loop", 262, 20.0


def glossy_rows(width: int, height: int, quick: bool = False, notes=None) -> list:
    """Time and noise on the glossy world's contre-jour frame (wet road reflecting the sun and the sky)."""
    from bslam.effects.photometric import PhotometricSettings, SensorPipeline
    from bslam.render import Renderer, camera_for_scene
    from bslam.scenes import list_scenes, load_scene
    from bslam.scenes.sun import sun_ahead

    if not {d["name"]: d.get("built", False) for d in list_scenes()}.get(GLOSSY_WORLD):
        return [(f"glossy {GLOSSY_WORLD}", "not built (run `bslam scenes build`)")]
    tr = load_scene(GLOSSY_WORLD).default_trajectory(25.0)
    h = load_scene(GLOSSY_WORLD, sun=sun_ahead(tr, GLOSSY_FRAME, elevation_deg=GLOSSY_SUN_ELEVATION_DEG))
    cam = camera_for_scene(h, width, height)
    T = tr.T_world_cam[GLOSSY_FRAME]
    pipe = SensorPipeline(PhotometricSettings(), cam, np.random.default_rng(0))

    def u8(rad):
        return pipe.process(rad, 10.0, 1.0, gray=True, frame=0)[0].astype(np.float64)

    def grad(img):
        return float(np.mean(np.abs(np.diff(img, axis=1))))

    spp_ref = 64 if quick else 256
    ref = u8(Renderer(h, cam, spp=spp_ref, max_depth=3).render(T, seed=12345))
    configs = [
        ("bslam_path d3, ldsampler 16 spp", dict(spp=16, max_depth=3)),
        ("bslam_path d3, 4 spp + denoise", dict(spp=4, max_depth=3, denoise=True)),
        ("Mitsuba path, ldsampler 16 spp", dict(spp=16, integrator={"type": "path", "max_depth": 3})),
        # baked lighting: the bake through every diffuse lobe, one sampled reflection segment on the wet road;
        # denoise=True is the 0.5 px low-pass there
        ("baked d3, 4 spp + low-pass (denoise=True)", dict(spp=4, max_depth=3, lighting="baked", denoise=True)),
    ]
    rows = []
    for label, kw in configs:
        r = Renderer(h, cam, **kw)
        r.render(T, seed=100)  # compile / warm
        with Timer() as t1:
            a = r.render(T, seed=1)
        ua, ub = u8(a), u8(r.render(T, seed=2))
        noise = float(np.std(ua - ub) / np.sqrt(2.0))
        rmse = float(np.sqrt(np.mean((ua - ref) ** 2)))
        rows.append((f"glossy {label}", f"{noise:.2f} grey", f"RMSE vs ref {rmse:.2f}",
                     f"gradient x{grad(ua) / grad(ref):.2f}", f"render {1000 * t1.wall:.0f} ms",
                     f"CPU {t1.cpu:.2f} s"))
        print(_fmt_row(rows[-1], (46, 12, 18, 14, 14, 10)), flush=True)
    if notes is not None:
        notes.append(f"glossy rows: {GLOSSY_WORLD} frame {GLOSSY_FRAME}, sun ahead at {GLOSSY_SUN_ELEVATION_DEG} deg "
                     f"(disc and wet-road reflection in view); reference = bslam_path {spp_ref} spp; Mitsuba's "
                     "path shows no sun disc, so its RMSE includes that missing light")
    return rows


def dataset_rows(h, cam, tr, quick: bool = False) -> list:
    """Cost of lens models, stereo and dense ground truth against the plain frame (one run, equal spp)."""
    import dataclasses

    from bslam.render import Renderer, render_sequence

    rows = []
    spp, n = 4, (2 if quick else 3)
    ks = np.linspace(len(tr) * 0.3, len(tr) * 0.7, n + 1).astype(int)
    f_fish = cam.width / 2.0 / (0.55 * np.pi)  # 0.55 pi rad (99 deg) off-axis at the side edges: ~200 deg across
    lenses = [
        ("plain pinhole frame", cam),
        ("pinhole via the lens table (zero radtan)", dataclasses.replace(cam, model="radtan",
                                                                        distortion=(0.0, 0.0, 0.0, 0.0, 0.0))),
        ("radtan lens (k1 -0.28, k2 0.09)", dataclasses.replace(cam, model="radtan",
                                                               distortion=(-0.28, 0.09, 0.001, -0.0008, 0.0))),
        ("equidistant fisheye (~200 deg)", dataclasses.replace(cam, fx=f_fish, fy=f_fish, model="equidistant",
                                                              distortion=(0.01, -0.002, 0.0, 0.0))),
    ]
    base = None
    for label, c in lenses:
        r = Renderer(h, c, spp=spp)
        r.render(tr.T_world_cam[ks[0]], seed=0)  # compile
        with Timer() as t:
            for j, k in enumerate(ks[1:]):
                r.render(tr.T_world_cam[k], seed=j + 1)
        ms, cpu = 1000 * t.wall / n, t.cpu / n
        if base is None:
            base, base_cpu = ms, cpu
        rows.append((f"dataset: {label} (spp {spp})", f"{ms:.0f} ms", f"wall x{ms / base:.3f}",
                     f"CPU x{cpu / base_cpu:.3f}", f"fov x {c.fov_x_deg:.0f} deg"))
        print(_fmt_row(rows[-1], (50, 10, 14, 14, 16)), flush=True)
    T01 = np.eye(4)
    T01[0, 3] = 0.12
    variants = [
        ("mono pipeline", {}),
        ("stereo (cam1 12 cm)", {"T_cam0_cam1": T01}),
        ("depth + normals + flow", {"outputs": ("depth", "normals", "flow")}),
        ("stereo + depth + normals + flow", {"T_cam0_cam1": T01, "outputs": ("depth", "normals", "flow")}),
    ]
    r = Renderer(h, cam, spp=spp)
    sub = tr[int(ks[0]):int(ks[0]) + n + 1]
    base = None
    with tempfile.TemporaryDirectory() as tmp:
        for i, (label, kw) in enumerate(variants):
            render_sequence(h, sub, cam, os.path.join(tmp, f"w{i}"), progress=False, frames=1, renderer=r, **kw)
            with Timer() as t:
                render_sequence(h, sub, cam, os.path.join(tmp, f"s{i}"), progress=False, frames=n, renderer=r, **kw)
            ms, cpu = 1000 * t.wall / n, t.cpu / n
            if base is None:
                base, base_cpu = ms, cpu
            rows.append((f"dataset: {label} (spp {spp})", f"{ms:.0f} ms/frame", f"wall x{ms / base:.3f}",
                         f"CPU x{cpu / base_cpu:.3f}", f"CPU {cpu:.2f} s/frame"))
            print(_fmt_row(rows[-1], (50, 16, 14, 14, 16)), flush=True)
    return rows


def lighting_rows(width: int, height: int, quick: bool, worlds=None, noise_table: bool = True) -> tuple[list, list]:
    """``--only lighting``: path vs baked lighting (issue 20), all in this one run: per world the warm frame of
    today's VO-grade setting (depth 3, 4 spp + denoise) and of baked lighting (4 spp + the 0.5 px low-pass), with
    the bake's cost; then per world (the first only with ``quick``) the noise / RMSE / pipeline table of both."""
    from bslam.backend import mitsuba

    mi = mitsuba()
    import drjit as dr

    from bslam.render import Renderer, camera_for_scene
    from bslam.render.denoise import DenoiseSettings
    from bslam.scenes import WORLD_NAMES, list_scenes, load_scene

    built = {d["name"]: d.get("built", False) for d in list_scenes()}
    names = [n for n in (worlds or WORLD_NAMES) if built.get(n)]
    notes = [f"variant {mi.variant()}, drjit threads {dr.thread_count()}, load average {os.getloadavg()[0]:.1f} "
             f"(1 min) on {os.cpu_count()} CPUs"]
    rows = []
    n_warm = 2 if quick else 4
    for name in names:
        h = load_scene(name)
        cam = camera_for_scene(h, width, height)
        tr = h.default_trajectory(25.0)
        idx = np.linspace(len(tr) * 0.2, len(tr) * 0.8, n_warm + 1).astype(int)
        base = None
        for label, kw in (("path d3, 4 spp + denoise", dict(spp=4, denoise=True)),
                          ("baked d3, 4 spp + low-pass", dict(spp=4, lighting="baked",
                                                              denoise=DenoiseSettings(n_levels=0)))):
            with Timer() as t_make:
                r = Renderer(h, cam, max_depth=3, **kw)
            with Timer() as t_first:
                r.render(tr.T_world_cam[idx[0]], seed=0)
            with Timer() as t_warm:
                for j, k in enumerate(idx[1:]):
                    r.render(tr.T_world_cam[k], seed=j + 1)
            ms, cpu = 1000 * t_warm.wall / n_warm, t_warm.cpu / n_warm
            base = base or (ms, cpu)
            b = r.bake_info
            bake = "" if b is None else (f"bake {'cache hit' if b['cache_hit'] else 'computed'} "
                                         f"{t_make.wall:.0f} s, {b['n_faces']} faces")
            rows.append((f"{name}: {label}", f"first {1000 * t_first.wall:.0f} ms", f"warm {ms:.0f} ms",
                         f"{1000 / ms:.2f} fps", f"CPU {cpu:.2f} s/frame", f"wall x{ms / base[0]:.3f}",
                         f"CPU x{cpu / base[1]:.3f}", bake))
            print(_fmt_row(rows[-1], (44, 12, 12, 10, 18, 12, 12, 30)), flush=True)
    if noise_table:  # noise, RMSE against a many-spp reference and pipeline frames/s, per world
        for name in names[:1] if quick else names:
            h = load_scene(name)
            rows += noise_rows(h, camera_for_scene(h, width, height), h.default_trajectory(25.0), quick, notes,
                               name, lighting_only=True)
    return rows, notes


def _blender_cycles_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("blender_cycles", os.path.join(os.path.dirname(__file__),
                                                                                "blender_cycles.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _principled_street(world: str = "city_straight") -> str:
    """The shipped world with Blender's default material on every surface (as the add-on exports a street whose
    materials are Blender's default Principled BSDF: roughness 0.5, metallic 0, specular 0.5, the texture as base
    colour), written to a temporary XML; returns its path."""
    from bslam.scenes import SHIPPED_DIR

    src = SHIPPED_DIR / world / f"{world}.xml"
    t = src.read_text()
    t = t.replace('<bsdf type="diffuse">', '<bsdf type="principled"><float name="roughness" value="0.5"/>')
    t = t.replace('name="reflectance"', 'name="base_color"')
    t = t.replace('"../_textures/', f'"{SHIPPED_DIR}/_textures/').replace('"meshes/', f'"{src.parent}/meshes/')
    out = os.path.join(tempfile.mkdtemp(prefix="bslam_bench_principled_"), f"{world}_principled.xml")
    with open(out, "w") as f:
        f.write(t)
    return out


def _warm_cpu_and_rmse(r, T, ref, to_u8, n: int = 3) -> tuple[float, float]:
    """CPU-s per warm frame of renderer ``r`` at pose ``T`` (one frame first, to compile; then ``n`` timed with other
    seeds), and the last frame's RMSE [8-bit grey] against ``ref`` (``to_u8``: radiance -> 8-bit grey)."""
    r.render(T, seed=100)
    with Timer() as t:
        for k in range(n):
            img = r.render(T, seed=k + 1)
    return t.cpu / n, float(np.sqrt(np.mean((to_u8(img) - ref) ** 2)))


def principled_street_rows(width: int, height: int, quick: bool, notes: list) -> list:
    """Baked against path lighting on a principled street (:func:`_principled_street`), depth 3, the middle frame of
    the world's trajectory: RMSE against a 256-spp path reference (8-bit grey) and CPU-s per warm frame."""
    from bslam.effects.photometric import PhotometricSettings, SensorPipeline
    from bslam.render import Renderer, camera_for_scene
    from bslam.render.denoise import DenoiseSettings
    from bslam.scenes import load_scene

    os.environ.setdefault("BSLAM_BAKE_CACHE", tempfile.mkdtemp(prefix="bslam_bench_bake_"))
    world = load_scene("city_straight")
    h = load_scene(_principled_street("city_straight"), up_axis="z")
    tr = world.default_trajectory(25.0)
    T = tr.T_world_cam[len(tr) // 2]
    cam = camera_for_scene(world, width, height)
    pipe = SensorPipeline(PhotometricSettings(), cam, np.random.default_rng(0))

    def u8(rad):
        return pipe.process(rad, 10.0, 1.0, gray=True, frame=0)[0].astype(np.float64)

    spp_ref = 64 if quick else 256
    ref = u8(Renderer(h, cam, spp=spp_ref, max_depth=3).render(T, seed=12345))
    rows, base = [], None
    low = DenoiseSettings(n_levels=0)
    for label, kw in (("path d3, 16 spp", dict(spp=16)),
                      ("path d3, 16 spp + low-pass", dict(spp=16, denoise=low)),
                      ("baked d3, 16 spp", dict(spp=16, lighting="baked")),
                      ("baked d3, 4 spp", dict(spp=4, lighting="baked")),
                      ("baked d3, 4 spp + low-pass (--denoise)", dict(spp=4, lighting="baked", denoise=True))):
        with Timer() as tm:
            r = Renderer(h, cam, max_depth=3, **kw)
        cpu, rmse = _warm_cpu_and_rmse(r, T, ref, u8)
        base = base or cpu
        b = r.bake_info
        bake = "" if b is None else ("bake cache hit" if b["cache_hit"] else
                                     f"bake {tm.wall:.0f} s wall, {b['n_faces']} faces (once per scene)")
        rows.append((f"principled street: {label}", f"RMSE vs {spp_ref}-spp path {rmse:.2f} grey",
                     f"CPU {cpu:.3f} s/frame", f"x{base / cpu:.2f} vs path 16 spp", bake))
        print(_fmt_row(rows[-1], (56, 28, 20, 20, 40)), flush=True)
    notes.append("principled street: city_straight with Blender's default Principled BSDF (roughness 0.5, metallic "
                 "0, its textures as base colour) on every surface, middle frame, load average "
                 f"{os.getloadavg()[0]:.1f}")
    return rows


def _timed_rmse8(r, T, ref, bc, n: int = 3) -> tuple[float, float]:
    """CPU-s per warm frame of renderer ``r`` at pose ``T`` (one frame first, to compile; then ``n`` timed with other
    seeds) and the mean of their RMSEs [8-bit sRGB, :func:`blender_cycles.rmse8`] against ``ref``."""
    r.render(T, seed=100)
    errs = []
    with Timer() as t:
        for k in range(n):
            errs.append(bc.rmse8(r.render(T, seed=k + 1), ref))
    return t.cpu / n, float(np.mean(errs))


def _equal_rmse_cpu(h, cam, T, depth, radius, ref, target, spp0: int, e0: float, cpu0: float, bc):
    """bslam's CPU-s per warm frame at an RMSE against ``ref`` no worse than ``target``: ``(spp, sampler, cpu, rmse)``;
    the 16-spp ldsampler figures ``(spp0, e0, cpu0)`` where they already reach it, else the multijitter sampler
    (stratified like the ldsampler, nearly any count: :func:`bslam.render.camera.sampler_spp`) at the count it takes
    for ``spp0 (e / target)^2`` spp (variance ~ 1 / spp), raised by 10 % until it does."""
    from bslam.render import Renderer
    from bslam.render.camera import sampler_spp

    if e0 <= target:
        return spp0, "ldsampler", cpu0, e0
    spp, e = spp0, e0
    for _ in range(4):
        spp = sampler_spp("multijitter", max(int(math.ceil(spp * (e / target) ** 2)), int(math.ceil(1.1 * spp))))
        r = Renderer(h, cam, spp=spp, max_depth=depth, sun_radius_deg=radius, sampler="multijitter")
        cpu, e = _timed_rmse8(r, T, ref, bc)
        if e <= target:
            return spp, "multijitter", cpu, e
    return spp, "multijitter (not reached)", cpu, e


def exported_street_rows(bc, width: int, height: int, quick: bool, tmp: str, world: str = "city_straight",
                         figures: str | None = None, notes: list | None = None) -> list:
    """bslam against Cycles on a street built in Blender (:func:`blender_cycles.street_spec`: the shipped world's
    meshes with Blender's default Principled BSDF, a sun lamp, a constant sky) and exported by the add-on, at
    depth 3 and 6 (Cycles Max Bounces 1 and 4), 16 spp: CPU-s per frame and each renderer's RMSE against its own
    256-spp frame (8-bit sRGB; bslam's the mean over its 3 timed frames); Cycles' time as its render takes it (scene
    sync included) and its sampling alone, ``16 (t_16 - t_1) / 15``; bslam's time at equal RMSE
    (:func:`_equal_rmse_cpu`: where its 16-spp RMSE is above Cycles', the spp that brings it down to Cycles') and
    the efficiency ratio ``(t_c e_c^2) / (t_b e_b^2)`` (the speed-up at equal RMSE if variance ~ 1 / time); the MAD
    of the two 256-spp frames says that they show the same picture. The target (issue 31): >= 3x at depth 6 at equal
    RMSE, measured (not the efficiency extrapolation)."""
    from bslam.render import Renderer, camera_for_scene
    from bslam.render.sequence import sun_radius_for_angle
    from bslam.scenes import load_scene
    from bslam.trajectory import read_trajectory

    n_ref = 64 if quick else 256
    spec = os.path.join(tmp, "street.json")
    bc.street_spec(world, width, height, spec)
    rows = []
    d0 = None
    for depth in (3, 6):
        bounces = depth - 2
        cyc = {}
        for n, seed in ((1, 1), (16, 1), (n_ref, 7)):
            d = os.path.join(tmp, f"street_d{depth}_{n}")
            cyc[n] = bc.make_scene(d, (width, height), n, max_bounces=bounces, street=spec, seed=seed,
                                   export=d0 is None)["cycles"]
            cyc[n]["linear"] = bc.cycles_frames(d)["linear"]
            d0 = d0 or d
        tr = read_trajectory(os.path.join(d0, "camera.json"))
        T = tr.T_world_cam[0]
        radius = sun_radius_for_angle(tr.meta["blender_sun"]["angle_deg"])
        h = load_scene(os.path.join(d0, "scene.xml"))
        cam = camera_for_scene(h)
        ref = Renderer(h, cam, spp=n_ref, max_depth=depth, sun_radius_deg=radius).render(T, seed=12345)
        cpu, e_b = _timed_rmse8(Renderer(h, cam, spp=16, max_depth=depth, sun_radius_deg=radius), T, ref, bc)
        c16, c1 = cyc[16]["cpu_s"], cyc[1]["cpu_s"]
        c_samp = 16.0 * (c16 - c1) / 15.0
        e_c = bc.rmse8(cyc[16]["linear"], cyc[n_ref]["linear"])
        spp_eq, smp_eq, cpu_eq, e_eq = _equal_rmse_cpu(h, cam, T, depth, radius, ref, e_c, 16, e_b, cpu, bc)
        m = bc.mad(bc.srgb8(ref), bc.srgb8(cyc[n_ref]["linear"]))
        if figures and depth == 3:
            _write_figure(os.path.join(figures, "blender_street.png"), [bc.srgb8(cyc[n_ref]["linear"]), bc.srgb8(ref)],
                          notes if notes is not None else [])
        ok = c16 / cpu_eq >= 3.0 and e_eq <= e_c
        eff = (c16 * e_c ** 2) / (cpu * e_b ** 2)  # efficiency ratio: 1 / (time x variance), variance ~ RMSE^2
        rows.append((f"exported street depth {depth} (Cycles bounces {bounces})",
                     f"Cycles 16 spp: CPU {c16:.2f} s (sampling {c_samp:.2f} s), RMSE {e_c:.2f}",
                     f"bslam 16 spp: CPU {cpu:.2f} s, RMSE {e_b:.2f} (x{c16 / cpu:.2f}; efficiency x{eff:.2f})",
                     f"bslam at RMSE <= Cycles': {spp_eq} spp {smp_eq}, CPU {cpu_eq:.2f} s, RMSE {e_eq:.2f}: "
                     f"x{c16 / cpu_eq:.2f} (sampling alone x{c_samp / cpu_eq:.2f})",
                     f"{n_ref}-spp frames MAD {m:.2f}/255",
                     ("target met (>= 3x at equal RMSE)" if ok else "target NOT met") if depth == 6 else ""))
        print(_fmt_row(rows[-1], (40, 52, 40, 90, 26, 30)), flush=True)
        if depth == 3:
            rows += _street_baked_rows(h, cam, T, radius, n_ref)
        else:
            rows.append(_street_baked_d6_row(h, cam, T, radius, ref, e_c, c16, bc))
            print(_fmt_row(rows[-1], (40, 52, 60, 40, 60)), flush=True)
    return rows


def _street_baked_d6_row(h, cam, T, radius, ref, e_c: float, c16: float, bc) -> tuple:
    """Issue 31 item 3 by baked lighting: depth 6 baked (the sky and the bounces up to depth 6 at mesh vertices,
    once per scene) with the 0.5 px low-pass, at the fewest samples (1, 2, 4 multijitter, then 16) whose RMSE
    against bslam's 256-spp path frame ``ref`` (8-bit sRGB, as the path row) is no worse than Cycles' ``e_c`` at 16
    spp: CPU-s per warm frame against Cycles' ``c16``, and with the bake's CPU time spread over 300 frames (the
    demo's length)."""
    from bslam.render import Renderer

    with Timer() as tb:
        r0 = Renderer(h, cam, spp=1, max_depth=6, sun_radius_deg=radius, lighting="baked", sampler="multijitter",
                      denoise=True)
    bake = f"bake {tb.wall:.0f} s wall, {tb.cpu:.0f} CPU-s ({'cache hit' if r0.bake_info['cache_hit'] else 'baked'})"
    for spp in (1, 2, 4, 16):
        r = r0 if spp == 1 else Renderer(h, cam, spp=spp, max_depth=6, sun_radius_deg=radius, lighting="baked",
                                         sampler="multijitter", denoise=True)
        cpu, e = _timed_rmse8(r, T, ref, bc)
        if e <= e_c:
            break
    ok = e <= e_c and c16 / cpu >= 3.0
    amort = cpu + tb.cpu / 300.0
    return ("exported street depth 6, baked + low-pass", f"bslam {spp} spp multijitter: CPU {cpu:.2f} s, RMSE {e:.2f}",
            f"x{c16 / cpu:.2f} vs Cycles 16 spp (RMSE {e_c:.2f}); x{c16 / amort:.2f} with the bake over 300 frames",
            bake, "target met (>= 3x at RMSE <= Cycles')" if ok else "target NOT met")


def _alternated_cpu_and_rmse(renderers: list, T, ref, to_u8, n: int = 5) -> list:
    """``[(cpu_s, rmse)]`` per renderer: each renders one frame first (to compile), then ``n`` rounds render one frame
    of every renderer in turn (other seeds), so that a change of the machine's load falls on all of them alike;
    CPU-s per frame and the mean RMSE [8-bit grey] of its timed frames against ``ref``."""
    for r in renderers:
        r.render(T, seed=100)
    cpu = [0.0] * len(renderers)
    err = [[] for _ in renderers]
    for k in range(n):
        for i, r in enumerate(renderers):
            with Timer() as t:
                img = r.render(T, seed=k + 1)
            cpu[i] += t.cpu
            err[i].append(float(np.sqrt(np.mean((to_u8(img) - ref) ** 2))))
    return [(c / n, float(np.mean(e))) for c, e in zip(cpu, err)]


def _street_baked_rows(h, cam, T, radius, n_ref: int) -> list:
    """Issue 31 item 2 on the exported street: baked against path lighting at depth 3, CPU-s per warm frame and RMSE
    against an ``n_ref``-spp path frame, 8-bit grey through the sensor pipeline (the frames the VO sees), at fixed
    sample counts and at the fewest multijitter samples (with the low-pass) whose RMSE is no worse than path's (found
    on one frame each), all timed in alternation (:func:`_alternated_cpu_and_rmse`). Target: baked >= 3x faster than
    path at 16 spp with an RMSE no worse."""
    from bslam.effects.photometric import PhotometricSettings, SensorPipeline
    from bslam.render import Renderer

    pipe = SensorPipeline(PhotometricSettings(), cam, np.random.default_rng(0))

    def u8(rad):
        return pipe.process(rad, 10.0, 1.0, gray=True, frame=0)[0].astype(np.float64)

    def renderer(**kw):
        return Renderer(h, cam, max_depth=3, sun_radius_deg=radius, **kw)

    ref = u8(Renderer(h, cam, spp=n_ref, max_depth=3, sun_radius_deg=radius).render(T, seed=12345))
    configs = [("path d3, 16 spp", dict(spp=16)), ("baked d3, 4 spp", dict(spp=4, lighting="baked")),
               ("baked d3, 4 spp + low-pass (--denoise)", dict(spp=4, lighting="baked", denoise=True)),
               ("baked d3, 2 spp multijitter + low-pass", dict(spp=2, sampler="multijitter", lighting="baked",
                                                              denoise=True))]
    with Timer() as tm:
        rs = [renderer(**kw) for _, kw in configs]
    path_rmse = float(np.mean([np.sqrt(np.mean((u8(rs[0].render(T, seed=200 + k)) - ref) ** 2)) for k in range(3)]))
    for spp in (2, 3, 4, 6, 8, 12, 16):  # equal RMSE: the fewest multijitter samples that reach path's 16-spp RMSE
        kw = dict(spp=spp, sampler="multijitter", lighting="baked", denoise=True)
        r = renderer(**kw)
        e = float(np.mean([np.sqrt(np.mean((u8(r.render(T, seed=300 + k)) - ref) ** 2)) for k in range(3)]))
        if e <= path_rmse:
            break
    configs.append((f"baked d3 + low-pass at RMSE <= path 16 spp's: {spp} spp multijitter", kw))
    rs.append(r)
    res = _alternated_cpu_and_rmse(rs, T, ref, u8)
    rows = []
    base = res[0]
    for (label, _kw), r, (cpu, rmse) in zip(configs, rs, res):
        verdict = ""
        if r.bake_info is not None:
            verdict = ("target met (>= 3x, RMSE <= path's)" if base[0] / cpu >= 3.0 and rmse <= base[1] else
                       "target NOT met")
        bake = "" if r.bake_info is None or label.startswith("baked d3 + ") else (
            f"bake {r.bake_info['n_faces']} faces, once per scene ({tm.wall:.0f} s wall to set up all four)")
        rows.append((f"exported street: {label}", f"RMSE vs {n_ref}-spp path {rmse:.2f} grey", f"CPU {cpu:.3f} s/frame",
                     f"x{base[0] / cpu:.2f} vs path 16 spp", verdict, bake))
        print(_fmt_row(rows[-1], (50, 28, 20, 20, 36, 40)), flush=True)
    return rows


def _write_figure(path: str, frames: list, notes: list) -> None:
    """8-bit RGB frames side by side (a 4-px white gap) as a PNG at ``path``."""
    import cv2

    frames = [np.clip(np.round(np.asarray(f, np.float64)[..., :3]), 0, 255).astype(np.uint8) for f in frames]
    gap = np.full((frames[0].shape[0], 4, 3), 255, np.uint8)
    row = [frames[0]]
    for f in frames[1:]:
        row += [gap, f]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if not cv2.imwrite(path, cv2.cvtColor(np.concatenate(row, axis=1), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    notes.append(f"wrote {path}")


def blender_rows(width: int, height: int, quick: bool, notes: list, figures: str | None = None) -> list:
    """``--only blender`` (issue 31): the Blender test scene (``benchmarks/blender_scene.py``: sun lamp, Principled
    plane roughness 0.2 metallic 0.5, textured Principled box), exported by the mitsuba-blender add-on, against
    Cycles: the 8-bit frames' MAD and the sun highlight's half-max area with the add-on's errors corrected and as
    written (depth 3, Cycles Max Bounces 1); CPU-s per frame of both at 16 spp, depth 3 and 6; then baked against
    path lighting on the principled scene (RMSE against a 256-spp path reference, CPU-s per warm frame). First the
    principled street (:func:`principled_street_rows`, no Blender needed); the Cycles rows are skipped with a note
    where no Python with bpy (or no add-on) is found (:mod:`blender_cycles`). ``figures``: a folder for the frames side
    by side (:func:`_write_figure`)."""
    bc = _blender_cycles_module()
    ok, why = bc.available()
    rows = principled_street_rows(width, height, quick, notes)
    if not ok:
        notes.append(f"Cycles comparison skipped: {why}")
        print(f"Cycles comparison skipped: {why}", flush=True)
        return rows
    import logging

    from bslam.effects.photometric import PhotometricSettings, SensorPipeline
    from bslam.render import Renderer, camera_for_scene
    from bslam.render.sequence import sun_radius_for_angle
    from bslam.scenes import load_scene
    from bslam.trajectory import read_trajectory

    logging.getLogger("bslam").setLevel(logging.ERROR)  # the add-on fix lines, once per load
    samples = 64 if quick else 256
    tmp = tempfile.mkdtemp(prefix="bslam_bench_blender_")
    os.environ.setdefault("BSLAM_BAKE_CACHE", os.path.join(tmp, "bake"))
    d3 = os.path.join(tmp, "d3")
    rec = bc.make_scene(d3, (width, height), samples, max_bounces=1)
    cy = bc.cycles_frames(d3)
    a_cy = bc.highlight_area(cy["linear"])
    notes.append(f"Cycles {samples} samples (no denoiser, no adaptive sampling), view transform "
                 f"{rec['cycles']['view_transform']}; bslam {samples} spp, its sun a 2 deg disc as the lamp's Angle")
    shown = [cy["rgb8"]]
    for fixes in (True, False):
        b = bc.bslam_frames(d3, spp=samples, max_depth=3, addon_fixes=fixes)
        shown.append(b["rgb8"])
        m = bc.mad(b["rgb8"], cy["rgb8"])
        a = bc.highlight_area(b["linear"])
        label = "add-on errors corrected" if fixes else "XML as written (--as-written)"
        rows.append((f"Cycles vs bslam, {label}", f"MAD {m:.2f}/255", f"highlight {a} px vs Cycles {a_cy} px "
                     f"({100 * (a / a_cy - 1):+.0f} %)",
                     "target met (MAD <= 3, area within 20 %)" if m <= 3 and abs(a / a_cy - 1) <= 0.2 else
                     "target NOT met"))
        print(_fmt_row(rows[-1], (50, 14, 40, 40)), flush=True)
    if figures:
        _write_figure(os.path.join(figures, "blender_cycles.png"), shown, notes)
    # ---- speed at 16 spp, depth 3 and 6 (Cycles Max Bounces = depth - 2), CPU-s per frame
    tr = read_trajectory(os.path.join(d3, "camera.json"))
    T = tr.T_world_cam[0]
    radius = sun_radius_for_angle(tr.meta["blender_sun"]["angle_deg"])
    h = load_scene(os.path.join(d3, "scene.xml"))
    cam = camera_for_scene(h)
    for depth in (3, 6):
        cyc = bc.make_scene(os.path.join(tmp, f"speed{depth}"), (width, height), 16, max_bounces=depth - 2,
                            export=False)["cycles"]
        r = Renderer(h, cam, spp=16, max_depth=depth, sun_radius_deg=radius)
        r.render(T, seed=0)
        with Timer() as t:
            for k in range(3):
                r.render(T, seed=k + 1)
        cpu = t.cpu / 3
        rows.append((f"speed depth {depth}, 16 spp", f"Cycles CPU {cyc['cpu_s']:.2f} s", f"bslam CPU {cpu:.2f} s",
                     f"x{cyc['cpu_s'] / cpu:.2f} faster"))
        print(_fmt_row(rows[-1], (50, 20, 20, 16)), flush=True)
    rows += exported_street_rows(bc, width, height, quick, tmp, figures=figures, notes=notes)
    # ---- principled: baked against path lighting, depth 3
    pipe = SensorPipeline(PhotometricSettings(), cam, np.random.default_rng(0))

    def u8(rad):
        return pipe.process(rad, 10.0, 1.0, gray=True, frame=0)[0].astype(np.float64)

    ref = u8(Renderer(h, cam, spp=256, max_depth=3, sun_radius_deg=radius).render(T, seed=12345))
    base = None
    for label, kw in (("path d3, 16 spp", dict(spp=16)), ("baked d3, 16 spp", dict(spp=16, lighting="baked")),
                      ("baked d3, 4 spp", dict(spp=4, lighting="baked"))):
        r = Renderer(h, cam, max_depth=3, sun_radius_deg=radius, **kw)
        cpu, rmse = _warm_cpu_and_rmse(r, T, ref, u8)
        base = base or cpu
        bake = "" if r.bake_info is None else (f"bake {r.bake_info['bake_s']:.1f} s, {r.bake_info['n_faces']} "
                                               f"faces (once per scene)")
        rows.append((f"principled scene: {label}", f"RMSE vs 256-spp path {rmse:.2f} grey",
                     f"CPU {cpu:.3f} s/frame", f"x{base / cpu:.2f} vs path", bake))
        print(_fmt_row(rows[-1], (50, 28, 20, 14, 30)), flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="default world only, spp 1/4, fewer frames")
    p.add_argument("--keep-cache", action="store_true", help="use the normal drjit kernel cache (first frame "
                                                            "then measures a disk-cache load, not a compile)")
    p.add_argument("--worlds", nargs="+", help="worlds to time (default all shipped)")
    p.add_argument("--only", choices=("dataset", "glossy", "lighting", "blender"),
                   help="run only these rows (dataset: lens, stereo, depth/flow; glossy: the wet-road world; "
                        "lighting: path vs baked lighting per world, and the VO-grade noise table; blender: the "
                        "Blender test scene against Cycles, needs a Python with bpy, see benchmarks/blender_cycles.py)")
    p.add_argument("--no-noise-table", action="store_true", help="--only lighting: the per-world rows only")
    p.add_argument("--figures", metavar="DIR", help="--only blender: write blender_cycles.png (Cycles | bslam | bslam "
                                                    "as written, the test scene) and blender_street.png (Cycles | "
                                                    "bslam, the exported street at depth 3) to DIR")
    p.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"),
                   help="image size (default 640 480; the targets refer to 640x480)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    if args.only == "dataset":
        from bslam.render import camera_for_scene
        from bslam.scenes import WORLD_NAMES, load_scene

        h = load_scene((args.worlds or WORLD_NAMES)[0])
        rows, notes = dataset_rows(h, camera_for_scene(h, args.size[0], args.size[1]), h.default_trajectory(25.0),
                                   args.quick), []
    elif args.only == "lighting":
        if not args.keep_cache and "DRJIT_CACHE_DIR" not in os.environ:
            os.environ["DRJIT_CACHE_DIR"] = tempfile.mkdtemp(prefix="bslam_bench_drjit_")
        rows, notes = lighting_rows(args.size[0], args.size[1], args.quick, args.worlds,
                                    noise_table=not args.no_noise_table)
    elif args.only == "blender":
        notes = []
        rows = blender_rows(args.size[0], args.size[1], args.quick, notes, figures=args.figures)
    elif args.only == "glossy":
        notes = []
        rows = glossy_rows(args.size[0], args.size[1], args.quick, notes)
    else:
        rows, notes = run(quick=args.quick, keep_cache=args.keep_cache, worlds=args.worlds, width=args.size[0],
                          height=args.size[1])
    print()
    print("=" * 100)
    print(f"bslam render benchmark ({args.size[0]}x{args.size[1]}, box filter, mip-mapped textures)")
    for row in rows:
        print("  " + " | ".join(str(c) for c in row if c != ""))
    for n in notes:
        print("  note: " + n)
    print(f"  total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
