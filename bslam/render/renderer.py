"""The renderer: load a scene once, render the frame of any camera pose without reloading or recompiling.

Poses are ours (``T_world_cam``, CV camera axes, our Z-up world). The sensor pose in the scene's frame is
``to_world = T_scene_world @ T_world_cam @ diag(-1, -1, 1, 1)`` (:func:`bslam.geometry.mitsuba_from_cv`),
where ``T_scene_world`` maps our world into the scene's frame (identity for our Z-up worlds,
:data:`bslam.geometry.T_YUP_FROM_ZUP` for Y-up exports of the mitsuba-blender add-on).

A plain frame moves the sensor with ``mi.traverse`` (``params['to_world']``, ``params.update()``) and calls
``mi.render(scene, sensor=..., integrator=..., spp=..., seed=...)``; the kernel compiled for the first frame
is reused by every later one (new ``to_world``, ``seed`` and ``spp`` values are kernel inputs).
A time-sampled frame (rolling shutter, motion blur) is one kernel of :mod:`bslam.effects.timesampled`.
A camera with a lens model (``Camera.model`` radtan / equidistant) renders every frame through that kernel
(its per-ray lens table; a still frame is a one-knot table), since Mitsuba's perspective sensor has no lens.
"""

from __future__ import annotations

import numpy as np

from bslam import geometry as geo
from bslam.effects.photometric import luminance
from bslam.effects.timesampled import lens_arrays, pose_table, render_pose_table
from bslam.effects.timing import SensorTiming, row_knot_times
from bslam.errors import ConfigError, InputError, RenderError, SceneError
from bslam.render import integrator as bslam_integrator
from bslam.render.camera import SAMPLERS, Camera, sampler_spp, sensor_dict, to_mitsuba_transform
from bslam.render.denoise import (
    AOV_SPEC,
    N_AOV_CHANNELS,
    DenoiseSettings,
    denoise_frame,
    edge_pixels,
    edge_seed,
    matched_noise,
    noise_rng,
    optical_lowpass,
)

__all__ = ["Renderer", "scene_of", "default_integrator_dict"]


def default_integrator_dict(max_depth: int = 3, aovs: bool = False, lighting: str = "path",
                            sun_radius_deg: float | None = None, second_moment: bool = False) -> dict:
    """Path tracer with a low maximum depth (2 = direct light, 3 = direct light plus one indirect bounce).

    On JIT variants :mod:`bslam.render.integrator`'s ``bslam_path`` (every sun-like light sampled at every
    vertex; ``aovs`` adds the denoiser's channels; ``lighting``: see :class:`Renderer`), on scalar variants
    Mitsuba's ``path`` (path lighting only: the renderer refuses ``lighting='baked'`` there; it has no sun disc, so
    ``sun_radius_deg`` is not used there).
    """
    from bslam.backend import is_jit_variant, mitsuba

    if is_jit_variant(mitsuba().variant()):
        bslam_integrator.register()
        return bslam_integrator.integrator_dict(max_depth, aovs=aovs, lighting=lighting,
                                                sun_radius_deg=sun_radius_deg, second_moment=second_moment)
    if second_moment:
        raise ConfigError("denoise noise_spp (matched sampling noise) needs the bslam_path integrator (a JIT "
                          f"variant), not Mitsuba's path on {mitsuba().variant()}")
    return {"type": "path", "max_depth": int(max_depth), "hide_emitters": False}


def scene_of(scene_or_handle) -> tuple[object, np.ndarray, str]:
    """``(mi.Scene, T_scene_world (4,4), name)`` from a ``mi.Scene`` or a scene handle.

    A handle is anything with ``.scene`` (an ``mi.Scene``) and ``.T_scene_world`` (4x4, maps our Z-up world
    into the scene's frame); a bare scene has an identity ``T_scene_world``.
    """
    from bslam.backend import mitsuba

    mi = mitsuba()
    if isinstance(scene_or_handle, mi.Scene):
        return scene_or_handle, np.eye(4), ""
    sc = getattr(scene_or_handle, "scene", None)
    if not isinstance(sc, mi.Scene):
        raise InputError(f"expected an mi.Scene or a scene handle with .scene, got {type(scene_or_handle).__name__}")
    T = np.asarray(getattr(scene_or_handle, "T_scene_world", np.eye(4)), dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SceneError(f"scene handle T_scene_world must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1.0) > 1e-6
            or np.abs(T[3] - [0, 0, 0, 1]).max() > 0):
        raise SceneError("scene handle T_scene_world must be a rigid transform (rotation + translation): "
                         "Mitsuba refuses a sensor to_world with scale, and a reflection mirrors the image")
    return sc, T, str(getattr(scene_or_handle, "name", "") or "")


class Renderer:
    """Render frames of one scene for any camera pose.

    Parameters
    ----------
    scene : ``mi.Scene`` or a scene handle (``.scene``, ``.T_scene_world``)
    camera : intrinsics (``fx == fy``)
    spp : default samples per pixel (``ldsampler`` rounds up to a power of 4 from 4 on: 4, 16, 64, ...; the
        effective count is in :meth:`settings` as ``spp_effective``, and a rounded count warns once,
        :func:`bslam.render.camera.sampler_spp`, never per frame)
    sampler : ``'ldsampler'`` (low discrepancy, default: cleaner frames) or ``'independent'``, ...
    max_depth : path-tracer depth of the default integrator (2 = direct light only, 3 = one indirect bounce)
    seed : default render seed (per-frame seeds are passed to :meth:`render`)
    integrator : ``None`` (:func:`default_integrator_dict`: ``bslam_path`` of :mod:`bslam.render.integrator`
        on JIT variants, Mitsuba's ``path`` on scalar ones), ``'scene'`` (the scene's own), a plugin dict,
        or an ``mi.Integrator``
    near_clip, far_clip : sensor clip distances [scene units]
    denoise : ``False`` (default), ``True`` or a :class:`bslam.render.denoise.DenoiseSettings`: apply the
        feature-guided filter of :mod:`bslam.render.denoise` to every frame, guided by the primary hit's
        albedo, shading normal and depth (AOVs of ``bslam_path``, which also keeps the delta lights' direct
        part out of the filter; for other integrators a pass of Mitsuba's ``aov`` integrator, same seed);
        ``DenoiseSettings(n_levels=0)`` is the optical low-pass alone (no AOVs are rendered);
        ``DenoiseSettings(noise_spp=M)`` adds the sampling noise of an ``M``-sample render after the filter
        (``bslam_path``'s ``second_moment`` AOV, path lighting only; the noise is drawn from the frame's seed)
    lighting : ``'path'`` (default: every frame path-traced) or ``'baked'``: the scene's smooth lighting (sky and
        bounces, everything but the delta lights' direct part) is baked once at mesh vertices
        (:mod:`bslam.render.bake`, cached on disk) and frames read it through every surface's diffuse lobes: one
        camera ray and the sun's shadow ray per sample, no lighting noise; glossy and specular lobes add one
        sampled reflection segment (the sky, the sun's disc, or the baked radiance of what they reflect). Static
        scenes of triangle meshes, JIT variants, the default integrator (or a ``bslam_path`` dict).
        With ``denoise=True`` baked frames get the optical low-pass alone (``DenoiseSettings(n_levels=0)``):
        there is no lighting noise for the guided filter; what is left (edges, glossy reflections) is the noise
        of the samples, measured in ``benchmarks/render.py``.
    bake : :class:`bslam.render.bake.BakeSettings` for ``lighting='baked'`` (default ``BakeSettings()``)
    sun_radius_deg : apparent radius [deg] of the disc a ``directional`` sun shows to camera rays and glossy
        reflections (``bslam_path``; None = :data:`bslam.render.integrator.SUN_RADIUS_DEG`; a Blender sun lamp's
        Angle is its diameter, so half of it)

    Notes
    -----
    Frames are float32 linear radiance ``(H, W, 3)`` (RGB), pixel ``(row, col)``.
    """

    def __init__(self, scene, camera: Camera, spp: int = 16, sampler: str = "ldsampler", max_depth: int = 3,
                 seed: int = 0, integrator=None, near_clip: float = 0.01, far_clip: float = 1.0e4,
                 denoise=False, lighting: str = "path", bake=None, sun_radius_deg: float | None = None):
        from bslam.backend import mitsuba

        mi = mitsuba()
        self._mi = mi
        self.scene, self.T_scene_world, self.scene_name = scene_of(scene)
        if not isinstance(camera, Camera):
            raise InputError(f"Renderer: camera must be a bslam Camera, got {type(camera).__name__}")
        if sampler not in SAMPLERS:
            raise ConfigError(f"Renderer: sampler must be one of {SAMPLERS}, got {sampler!r}")
        if not isinstance(max_depth, (int, np.integer)) or max_depth < 1:
            raise ConfigError(f"Renderer: max_depth must be an integer >= 1, got {max_depth!r}")
        if integrator is None and max_depth > bslam_integrator.MAX_DEPTH_LIMIT:
            raise ConfigError(f"Renderer: max_depth must be <= {bslam_integrator.MAX_DEPTH_LIMIT} for the default "
                              f"integrator (bslam_path unrolls its path), got {max_depth}; pass "
                              "integrator={'type': 'path', 'max_depth': N} for longer paths")
        if sun_radius_deg is not None:
            r = sun_radius_deg
            if isinstance(r, bool) or not isinstance(r, (int, float, np.floating)) or not 0.0 < r < 10.0:
                raise ConfigError(f"Renderer: sun_radius_deg must be a number in (0, 10) deg, got {r!r}")
            sun_radius_deg = float(r)
        self.sun_radius_deg = sun_radius_deg
        self.camera = camera
        self.sampler = sampler
        self.spp = self._check_spp(spp)
        self.max_depth = int(max_depth)
        self.seed = int(seed)
        self.near_clip, self.far_clip = float(near_clip), float(far_clip)
        # a lens camera's rays come from its table; the helper sensor then only gives film and sampler
        self.lens = None if camera.is_pinhole else tuple(mi.Float(a) for a in lens_arrays(camera.ray_table()))
        sensor_cam = camera if camera.is_pinhole else Camera(camera.width, camera.height, camera.fx, camera.fx,
                                                             camera.cx, camera.cy)
        sd = sensor_dict(sensor_cam, spp=self._effective_spp(self.spp), sampler=sampler, near_clip=near_clip,
                         far_clip=far_clip)
        try:
            self.sensor = mi.load_dict(sd)
            self.helper_sensor = mi.load_dict(sd)  # identity pose: camera-local rays for time sampling
        except Exception as e:  # noqa: BLE001 - Mitsuba raises plain RuntimeError
            raise RenderError(f"Renderer: cannot build the sensor for {camera}: {e}") from e
        self._params = mi.traverse(self.sensor)
        auto_denoise = denoise is True
        if denoise is True:
            denoise = DenoiseSettings()
        elif denoise is False or denoise is None:
            denoise = None
        elif not isinstance(denoise, DenoiseSettings):
            raise ConfigError(f"Renderer: denoise must be a bool or DenoiseSettings, got {denoise!r}")
        self.denoise = denoise
        self.lighting = self._check_lighting(lighting, integrator)
        self.bake_info = None
        if self.lighting == "baked":
            self._bake(scene, bake)
            if auto_denoise:
                # baked frames have no lighting noise for the guided filter to remove: only its optical low-pass is
                # kept (the edge-coverage noise of few samples, issue 21; the glossy reflections' sampling noise,
                # issue 20)
                denoise = self.denoise = DenoiseSettings(n_levels=0)
        self.lowpass_only = denoise is not None and denoise.n_levels == 0
        wants_aovs = denoise is not None and not self.lowpass_only
        self.noise_spp = denoise.noise_spp if denoise is not None else 0
        self.edge_spp = denoise.edge_spp if denoise is not None else 0
        self.second_moment = bool(self.noise_spp)
        bslam_path = integrator is None or (isinstance(integrator, dict)
                                            and integrator.get("type") == bslam_integrator.PLUGIN)
        for name, what in (("noise_spp", "matched sampling noise"), ("edge_spp", "more samples at the edges")):
            if not getattr(self, name):
                continue
            if self.lowpass_only or self.lighting != "path":
                raise ConfigError(f"Renderer: denoise {name} ({what}) needs path lighting and the guided filter "
                                  "(n_levels > 0)")
            if not bslam_path:
                raise ConfigError(f"Renderer: denoise {name} needs the bslam_path integrator, got {integrator!r}")
        if self.noise_spp and self._effective_spp(self.spp) < 2:
            raise ConfigError("Renderer: denoise noise_spp needs at least 2 samples per pixel to estimate the noise")
        if isinstance(integrator, dict) and integrator.get("type") == bslam_integrator.PLUGIN:
            bslam_integrator.register()
            if wants_aovs:
                integrator = {**integrator, "aovs": True}
            if self.second_moment:
                integrator = {**integrator, "second_moment": True}
            if self.lighting == "baked":
                integrator = {**integrator, "lighting": "baked"}
            if sun_radius_deg is not None:
                integrator = {**integrator, "sun_radius_deg": sun_radius_deg}
        if integrator is None:
            self.integrator_desc = default_integrator_dict(self.max_depth, aovs=wants_aovs, lighting=self.lighting,
                                                           sun_radius_deg=sun_radius_deg,
                                                           second_moment=self.second_moment)
            self.integrator = mi.load_dict(self.integrator_desc)
        elif isinstance(integrator, str) and integrator == "scene":
            self.integrator_desc = "scene"
            self.integrator = self.scene.integrator()
        elif isinstance(integrator, dict):
            self.integrator_desc = dict(integrator)
            try:
                self.integrator = mi.load_dict(integrator)
            except Exception as e:  # noqa: BLE001
                raise ConfigError(f"Renderer: cannot load integrator {integrator!r}: {e}") from e
        elif isinstance(integrator, mi.Integrator):
            self.integrator_desc = str(integrator)
            self.integrator = integrator
        else:
            raise ConfigError(f"Renderer: integrator must be None, 'scene', a dict or an mi.Integrator, "
                              f"got {integrator!r}")
        if self.lighting == "baked":
            # shadow rays test the unrefined scene: the same surfaces (the bake splits triangles without moving
            # them) in fewer triangles, about half the cost per ray on the exported street
            self.integrator.use_visibility_scene(self._unrefined_scene)
        # Denoising guides: bslam_path returns albedo, normal, depth and the noise-free delta-light part as
        # AOVs of the same samples. Other integrators get a separate cheap AOV pass with the same seed: the
        # sampler then gives both passes the same pixel positions (and times), so L / albedo is consistent.
        self.own_aovs = (wants_aovs and isinstance(self.integrator_desc, dict)
                         and self.integrator_desc.get("type") == bslam_integrator.PLUGIN)
        self.aov_integrator = (mi.load_dict({"type": "aov", "aovs": AOV_SPEC})
                               if wants_aovs and not self.own_aovs else None)
        self.frames_rendered = 0

    # ------------------------------------------------------------------ helpers
    def _check_lighting(self, lighting, integrator) -> str:
        from bslam.backend import is_jit_variant

        if lighting not in bslam_integrator.LIGHTING:
            raise ConfigError(f"Renderer: lighting must be one of {list(bslam_integrator.LIGHTING)}, got {lighting!r}")
        if lighting == "baked":
            if not is_jit_variant(self._mi.variant()):
                raise ConfigError(f"Renderer: lighting='baked' needs a JIT variant (llvm/cuda), not {self._mi.variant()}")
            if integrator is not None and not (isinstance(integrator, dict)
                                               and integrator.get("type") == bslam_integrator.PLUGIN):
                raise ConfigError("Renderer: lighting='baked' works with the default integrator (bslam_path) only, "
                                  f"got integrator={integrator!r}")
            if self.max_depth < 2:
                raise ConfigError(f"Renderer: lighting='baked' needs max_depth >= 2, got {self.max_depth}")
        return lighting

    def _bake(self, scene, bake) -> None:
        """Replace ``self.scene`` by the baked scene (refined meshes with the smooth-lighting attribute)."""
        from bslam.render.bake import BakeSettings, baked_scene

        if bake is None:
            bake = BakeSettings()
        elif isinstance(bake, dict):
            try:
                bake = BakeSettings(**bake)
            except TypeError as e:
                raise ConfigError(f"Renderer: bad bake settings {bake!r}: {e}") from None
        elif not isinstance(bake, BakeSettings):
            raise ConfigError(f"Renderer: bake must be a BakeSettings or a dict, got {bake!r}")
        files = scene.files() if callable(getattr(scene, "files", None)) else ()
        self._unrefined_scene = self.scene
        self.scene, self.bake_info = baked_scene(self.scene, self.max_depth, bake, files=files)
        self.bake_settings = bake

    def _check_spp(self, spp) -> int:
        """``spp`` as an int, checked before any work: positive, and the frame's wavefront (width x height x
        the sampler's count) within :mod:`bslam.limits`' ``samples_per_frame``."""
        from bslam.limits import check_limit

        if not isinstance(spp, (int, np.integer)) or spp < 1:
            raise ConfigError(f"spp must be a positive integer, got {spp!r}")
        W, H = self.camera.width, self.camera.height
        what = f"a {W}x{H} frame at {int(spp)} samples per pixel would be"
        check_limit("samples_per_frame", W * H * int(spp), what, ConfigError)  # before asking the sampler
        check_limit("samples_per_frame", W * H * self._effective_spp(int(spp)),
                    what + " (the sampler's count)", ConfigError)
        return int(spp)

    def _effective_spp(self, spp: int) -> int:
        """What the sampler takes for ``spp`` (passed on to Mitsuba, which then never rounds or warns per frame)."""
        return sampler_spp(self.sampler, spp)

    def settings(self) -> dict:
        """Everything that determines the pixels (for metadata and settings hashes)."""
        return {
            "camera": self.camera.to_dict(),
            "spp": self.spp,
            "spp_effective": int(self.sensor.sampler().sample_count()),
            "sampler": self.sampler,
            "max_depth": self.max_depth,
            "integrator": self.integrator_desc,
            "near_clip": self.near_clip,
            "far_clip": self.far_clip,
            "T_scene_world": self.T_scene_world.tolist(),
            "variant": self._mi.variant(),
            "filter": "box",
            "denoise": None if self.denoise is None else self.denoise.to_dict(),
            **({} if self.lighting == "path" else
               {"lighting": self.lighting, "bake": {**self.bake_settings.to_dict(), "key": self.bake_info["key"]}}),
        }

    def sensor_to_world(self, T_world_cam) -> np.ndarray:
        """Sensor ``to_world`` in the scene frame: ``T_scene_world @ T_world_cam @ diag(-1,-1,1,1)``."""
        T = geo.validate_poses(T_world_cam, "T_world_cam")
        if np.shape(T_world_cam) == (4, 4):
            T = T[0]
        return self.T_scene_world @ geo.mitsuba_from_cv(T)

    def _denoised(self, img, seed: int, spp: int) -> np.ndarray:
        """The guided filter (and matched noise) of a ``bslam_path`` frame with its own AOV channels."""
        n_ch = 3 + bslam_integrator.N_AOV_CHANNELS + (1 if self.second_moment else 0)
        if img.shape[-1] != n_ch:
            raise RenderError(f"denoising needs {n_ch} channels from {bslam_integrator.PLUGIN}, got {img.shape[-1]}")
        a = img[..., 3:]
        raw = img[..., :3]
        out = denoise_frame(raw, a[..., 0:3], a[..., 3:6], a[..., 6], self.denoise, delta=a[..., 7:10])
        if self.noise_spp:
            out = matched_noise(out, raw, a[..., 10], spp, self.noise_spp, noise_rng(seed))
        return out

    def _finish(self, img, aux=None, seed: int = 0, spp: int = 0, denoised: bool = False) -> np.ndarray:
        out = np.asarray(img, dtype=np.float32)
        if out.ndim == 2:
            out = out[..., None]
        if self.lowpass_only:
            out = optical_lowpass(out[..., :3], self.denoise.lowpass_sigma_px)
        elif denoised:  # edge refinement filtered it already (_refine_edges)
            pass
        elif self.denoise is not None and self.own_aovs:
            out = self._denoised(out, seed, spp)
        elif self.denoise is not None:
            aux = np.asarray(aux, dtype=np.float32)
            if aux.shape[-1] != N_AOV_CHANNELS:
                raise RenderError(f"denoising needs {N_AOV_CHANNELS} AOV channels, got {aux.shape[-1]}")
            out = denoise_frame(out[..., :3], aux[..., 0:3], aux[..., 3:6], aux[..., 6], self.denoise)
        out = np.ascontiguousarray(out[..., :3])
        if out.shape != (self.camera.height, self.camera.width, 3):
            raise RenderError(f"render returned shape {out.shape}, expected "
                              f"({self.camera.height}, {self.camera.width}, 3)")
        if not np.all(np.isfinite(out)):
            bad = int(np.count_nonzero(~np.isfinite(out)))
            raise RenderError(f"render produced {bad} non-finite values (check the scene's emitters/BSDFs)")
        self.frames_rendered += 1
        return out

    # ------------------------------------------------------------------ rendering
    def render(self, T_world_cam, seed: int | None = None, spp: int | None = None) -> np.ndarray:
        """Render the frame of pose ``T_world_cam (4,4)`` -> ``(H, W, 3)`` float32 linear radiance."""
        mi = self._mi
        if np.shape(T_world_cam) != (4, 4):
            raise InputError(f"render: expected one (4,4) pose, got shape {np.shape(T_world_cam)}")
        if self.lens is not None:  # the lens lives in the per-ray kernel: a one-knot pose table
            return self.render_knots(np.broadcast_to(np.asarray(T_world_cam, dtype=np.float64),
                                                     (self.camera.height, 1, 4, 4)), seed=seed, spp=spp)
        T = self.sensor_to_world(T_world_cam)
        spp = self._effective_spp(self.spp if spp is None else self._check_spp(spp))
        seed = self.seed if seed is None else int(seed)
        self._params["to_world"] = to_mitsuba_transform(T)
        self._params.update()
        try:
            img = mi.render(self.scene, sensor=self.sensor, integrator=self.integrator, spp=spp,
                            seed=seed & 0xFFFFFFFF)
            aux = None
            if self.aov_integrator is not None:
                aux = mi.render(self.scene, sensor=self.sensor, integrator=self.aov_integrator, spp=spp,
                                seed=seed & 0xFFFFFFFF)
        except Exception as e:  # noqa: BLE001
            raise RenderError(f"mi.render failed: {e}") from e
        if self.edge_spp:
            q, t = self._pose_table(np.broadcast_to(np.asarray(T_world_cam, dtype=np.float64),
                                                    (self.camera.height, 1, 4, 4)))
            return self._finish(self._refine_edges(img, q, t, seed, spp), seed=seed, spp=spp, denoised=True)
        return self._finish(img, aux, seed=seed, spp=spp)

    def _pose_table(self, T_knots_world_cam):
        """Knot table of :func:`render_pose_table` from ``(H, M, 4, 4)`` ``T_world_cam`` poses (validated)."""
        T = np.asarray(T_knots_world_cam, dtype=np.float64)
        flat = geo.validate_poses(T.reshape(-1, 4, 4), "T_knots_world_cam")
        return pose_table((self.T_scene_world @ geo.mitsuba_from_cv(flat)).reshape(T.shape))

    def _refine_edges(self, img, q, t, seed: int, spp: int, motion_blur: bool = False, time_samples: int = 1):
        """Step 0 of :mod:`bslam.render.denoise`: filter the first pass (``spp`` samples, all channels), render its
        strongest-gradient pixels again with ``edge_spp`` more samples, and give those pixels the plain mean of all
        their samples. Returns ``(H, W, 3)`` radiance (filtered, with the refined pixels)."""
        H, W = self.camera.height, self.camera.width
        img = np.asarray(img, dtype=np.float32)
        out = self._denoised(img, seed, spp)
        sel = edge_pixels(luminance(out), self.denoise.edge_share)
        extra = self._effective_spp(self.edge_spp)
        try:
            sub = render_pose_table(self.scene, self.helper_sensor, self.integrator, q, t, spp=extra,
                                    seed=edge_seed(seed), motion_blur=motion_blur, time_samples=time_samples,
                                    lens=self.lens, near_clip=self.near_clip, far_clip=self.far_clip, pixels=sel)
        except (InputError, RenderError):
            raise
        except Exception as e:  # noqa: BLE001
            raise RenderError(f"edge refinement render failed: {e}") from e
        flat = out.reshape(H * W, 3).copy()
        first = img.reshape(H * W, img.shape[-1])[sel, :3]
        flat[sel] = (first * np.float32(spp) + sub[:, :3] * np.float32(extra)) / np.float32(spp + extra)
        return flat.reshape(H, W, 3)

    def render_knots(self, T_knots_world_cam, seed: int | None = None, spp: int | None = None,
                     motion_blur: bool = False, time_samples: int = 1) -> np.ndarray:
        """Render a frame whose rows see different poses (the time-sampled kernel).

        Parameters
        ----------
        T_knots_world_cam : (H, M, 4, 4) ``T_world_cam`` per image row and knot; knot ``m`` of row ``j`` is
            the pose at fraction ``m / (M - 1)`` of that row's exposure window
        motion_blur, time_samples : see :func:`bslam.effects.timesampled.render_pose_table`
        """
        T = np.asarray(T_knots_world_cam, dtype=np.float64)
        H = self.camera.height
        if T.ndim != 4 or T.shape[0] != H or T.shape[2:] != (4, 4):
            raise InputError(f"render_knots: expected ({H}, M, 4, 4) poses, got shape {T.shape}")
        q, t = self._pose_table(T)
        spp = self._effective_spp(self.spp if spp is None else self._check_spp(spp))
        seed = self.seed if seed is None else int(seed)
        try:
            lens = dict(lens=self.lens, near_clip=self.near_clip, far_clip=self.far_clip)
            img = render_pose_table(self.scene, self.helper_sensor, self.integrator, q, t, spp=spp, seed=seed,
                                    motion_blur=motion_blur, time_samples=time_samples, **lens)
            aux = None
            if self.aov_integrator is not None:
                aux = render_pose_table(self.scene, self.helper_sensor, self.aov_integrator, q, t, spp=spp,
                                        seed=seed, motion_blur=motion_blur, time_samples=time_samples,
                                        **lens)[..., 3:]
        except (InputError, RenderError):
            raise
        except Exception as e:  # noqa: BLE001
            raise RenderError(f"time-sampled render failed: {e}") from e
        if self.edge_spp:
            return self._finish(self._refine_edges(img, q, t, seed, spp, motion_blur=motion_blur,
                                                   time_samples=time_samples), seed=seed, spp=spp, denoised=True)
        return self._finish(img if self.own_aovs else img[..., :3], aux, seed=seed, spp=spp)

    def n_knots(self, timing: SensorTiming) -> int:
        """Knots per row the time-sampled kernel uses: ``K + 1`` with motion blur, else 1."""
        return timing.time_samples + 1 if (timing.motion_blur and timing.exposure_ms > 0) else 1

    def render_timed(self, trajectory, t_frame_s: float, timing: SensorTiming, seed: int | None = None,
                     spp: int | None = None, exposure_ms: float | None = None, T_cam0_cam=None) -> np.ndarray:
        """Render the frame of time ``t_frame_s`` with the sensor timing (rolling shutter, motion blur).

        ``t_frame_s`` is the frame timestamp as defined in :mod:`bslam.effects.timing` (the image centre
        line at mid-exposure); row and sample poses come from ``trajectory.at`` (extrapolated at constant
        velocity beyond its ends). ``exposure_ms`` overrides ``timing.exposure_ms`` (auto exposure).
        An instantaneous timing (global shutter, no motion blur) is a plain :meth:`render`.
        ``T_cam0_cam`` (4,4): render a rig camera whose pose is ``trajectory.at(t) @ T_cam0_cam`` at every row
        and time sample (the trajectory is camera 0's; stereo).
        """
        if not isinstance(timing, SensorTiming):
            raise InputError(f"render_timed: timing must be a SensorTiming, got {type(timing).__name__}")
        e_ms = timing.exposure_ms if exposure_ms is None else float(exposure_ms)
        if not np.isfinite(e_ms) or e_ms < 0:
            raise InputError(f"render_timed: exposure_ms must be finite and >= 0, got {exposure_ms!r}")
        rig = np.eye(4) if T_cam0_cam is None else geo.validate_poses(T_cam0_cam, "T_cam0_cam")[0]
        if not timing.rolling_shutter and not (timing.motion_blur and e_ms > 0):
            return self.render(trajectory.at(float(t_frame_s), extrapolate=True) @ rig, seed=seed, spp=spp)
        M = self.n_knots(timing)
        tk = row_knot_times(float(t_frame_s), timing, self.camera.height, M, exposure_ms=e_ms)
        T = (trajectory.at(tk.ravel(), extrapolate=True) @ rig).reshape(tk.shape + (4, 4))
        return self.render_knots(T, seed=seed, spp=spp, motion_blur=timing.motion_blur and e_ms > 0,
                                 time_samples=timing.time_samples)
