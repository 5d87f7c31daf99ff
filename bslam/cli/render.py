"""``bslam render SCENE_OR_XML [--trajectory FILE] --frames N --width W --height H --spp S --out DIR``.

Argument parsing only: builds :class:`SensorTiming` and ``PhotometricSettings`` from the flags and calls
:func:`bslam.render.render_scene`. Every effect is off by default (ideal images, global shutter).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from bslam.cli._args import positive_float, positive_int
from bslam.errors import ConfigError, InputError


def register(sub) -> None:
    p = sub.add_parser("render", help="render a trajectory through a world or Mitsuba XML into a sequence folder",
                       description="Render 8-bit frames, times.txt, camera.txt/json, ground_truth.tum and "
                                   "meta.json. Resumable: rerun the same command to continue.")
    p.add_argument("scene", metavar="SCENE_OR_XML", help="shipped world name (bslam scenes list) or XML file")
    p.add_argument("--trajectory", help="TUM file (t tx ty tz qx qy qz qw, camera-to-world, CV axes) or a Blender "
                                        "camera JSON export (scripts/blender_export_camera.py); default: the "
                                        "world's default trajectory, else the XML's own camera (still, --frames N)")
    p.add_argument("--fps", type=positive_float, default=25.0, help="frame rate of the default trajectory (default 25)")
    p.add_argument("--frames", type=positive_int, help="render only the first N frames")
    p.add_argument("--out", help="sequence folder (default renders/<scene>)")
    p.add_argument("--overwrite", action="store_true", help="replace a folder rendered with other settings")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group("camera")
    g.add_argument("--width", type=int, help="image width [px] (default: XML sensor's, else 640)")
    g.add_argument("--height", type=int, help="image height [px] (default: XML sensor's, else 480)")
    g.add_argument("--fov", type=float, help="horizontal field of view [deg] (default: XML sensor's, else 70)")
    g.add_argument("--cx", type=float, help="principal point x, continuous pixel coords (default W/2)")
    g.add_argument("--cy", type=float, help="principal point y, continuous pixel coords (default H/2)")
    g.add_argument("--lens", choices=("pinhole", "radtan", "equidistant"), default="pinhole",
                   help="lens model rendered per ray: radtan (OpenCV k1 k2 p1 p2 k3) or equidistant fisheye "
                        "(k1 k2 k3 k4, up to 180+ deg); default pinhole")
    g.add_argument("--distortion", type=float, nargs="+", metavar="K", help="the lens model's coefficients")
    g.add_argument("--focal", type=float, metavar="F", help="focal length [px] (fx = fy), e.g. for a fisheye "
                                                           "(default: from --fov as for a pinhole)")
    g.add_argument("--stereo-baseline", type=float, metavar="M",
                   help="also render a second camera M metres to the right into SEQ/cam1 (same time model)")
    g = p.add_argument_group("dense ground truth (per frame, formats in bslam.datasets.bslam_layout)")
    g.add_argument("--outputs", nargs="+", choices=("depth", "normals", "flow"), default=[],
                   help="depth (range [m], float32 .npy), normals (camera frame), flow (forward to the next frame, "
                        "with a visibility mask)")
    g = p.add_argument_group("renderer")
    g.add_argument("--spp", type=int, default=16, help="samples per pixel (default 16; ldsampler rounds up to 4^k)")
    g.add_argument("--sampler", default="ldsampler", help="ldsampler (default), independent, stratified, "
                                                          "multijitter, orthogonal")
    g.add_argument("--max-depth", type=int, default=None,
                   help="path-tracer depth: 2 = direct sun and sky light, 3 = plus one indirect bounce (default 3, "
                        "whatever an XML's integrator asks: a note says so)")
    g.add_argument("--seed", type=int, default=0, help="base seed (frame k uses SeedSequence([seed, k]))")
    g.add_argument("--rgb", action="store_true", help="RGB frames (default 8-bit gray)")
    g.add_argument("--denoise", action="store_true",
                   help="feature-guided denoising of the sky/indirect light (albedo/normal/depth a-trous filter), "
                        "then a 0.5 px optical low-pass that removes the edge noise of few samples (where DSO "
                        "picks its points): --spp 4 --denoise frames track with the built-in VO; for upstream DSO add "
                        "--lowpass 0 --noise-spp 64 (its reset test needs a camera's noise to throw a wrong first "
                        "map away; issue 29)")
    g.add_argument("--noise-spp", type=int, metavar="M",
                   help="with --denoise: after the filter, add back the sampling noise an M-sample render would have "
                        "(its variance estimated from the frame's own samples: on edges and in the shade, none on "
                        "sunlit flat surfaces; path lighting); issue 29")
    g.add_argument("--lowpass", type=float, metavar="PX",
                   help="with --denoise: the optical low-pass's Gaussian sigma [px] (default 0.5; 0 = off)")
    g.add_argument("--edge-spp", type=int, metavar="K",
                   help="with --denoise: the --edge-share (default 10 %%) of the pixels with the strongest gradients "
                        "of the filtered frame get K more samples and their plain sample mean instead of the filtered "
                        "value (edges, where the filter leaves coverage noise; experimental, issue 29)")
    g.add_argument("--edge-share", type=float, metavar="Q",
                   help="with --edge-spp: the share of the frame's pixels that get the K more samples, in (0, 1] "
                        "(default 0.1)")
    g.add_argument("--lighting", choices=("path", "baked"), default="path",
                   help="path: every frame path-traced (default); baked: the sky and bounce light are baked once per "
                        "world, sun and depth at mesh vertices (cached under $BSLAM_BAKE_CACHE or ~/.cache/bslam/bake) "
                        "and frames trace only camera and sun rays on diffuse surfaces (static scenes)")
    g = p.add_argument_group("scene")
    g.add_argument("--up-axis", choices=("z", "y"), help="scene up axis (y for mitsuba-blender exports)")
    g.add_argument("--param", action="append", default=[], metavar="KEY=VALUE", help="XML $parameter; repeatable")
    g.add_argument("--as-written", action="store_true",
                   help="an XML written by the mitsuba-blender add-on: keep its known conversion errors (Blender's "
                        "principled roughness squared twice, ...) instead of correcting them at load")
    gs = g.add_mutually_exclusive_group()
    gs.add_argument("--sun", type=float, nargs=2, metavar=("AZ", "EL"),
                    help="sun azimuth/elevation [deg] (the world's $sun_* parameters, or an XML's directional "
                         "emitter, e.g. a Blender sun lamp)")
    gs.add_argument("--sun-ahead", type=float, metavar="EL", help="contre-jour: sun ahead of the first frame at EL deg")
    g.add_argument("--sun-angle", type=float, metavar="DEG",
                   help="the sun's apparent diameter [deg] as Blender's sun Angle (default: the Blender camera "
                        "export's sun lamp, else a 2 deg disc)")
    g = p.add_argument_group("sensor timing (rolling shutter, motion blur)")
    g.add_argument("--rolling-shutter-line-delay-us", type=float, default=0.0,
                   help="readout time per row [us]; 0 = global shutter (default)")
    g.add_argument("--readout", choices=("top_to_bottom", "bottom_to_top"), default="top_to_bottom")
    g.add_argument("--motion-blur", action="store_true", help="integrate each row over its exposure window")
    g.add_argument("--time-samples", type=int, default=8, help="time strata per exposure (default 8; divide spp)")
    g = p.add_argument_group("photometric model (exposure, response, vignetting, noise, glare)")
    g.add_argument("--photometric", metavar="FILE.json", help="PhotometricSettings as JSON (flags below override)")
    g.add_argument("--exposure-ms", type=float, help="exposure time [ms] (default 10; also the motion-blur window; "
                                                     "brightness scales with it)")
    g.add_argument("--gain", type=float, help="analog gain (default 1)")
    g.add_argument("--agc", action="store_true", help="auto exposure/gain control towards --agc-target")
    g.add_argument("--agc-target", type=float, help="AGC target mean brightness 0..255 (default 110)")
    g.add_argument("--agc-rate-limit", type=float, help="AGC max relative change per frame (default 0.15)")
    g.add_argument("--exposure-jitter", type=float, metavar="SIGMA",
                   help="random exposure: exposure x (1 + N(0, SIGMA)) per frame (the paper's tool)")
    g.add_argument("--exposure-schedule-ms", type=float, nargs="+", help="cyclic exposure schedule [ms]")
    g.add_argument("--sensitivity", type=float, help="radiance -> full scale: s t L = 1 (default 0.1 per ms)")
    g.add_argument("--response", choices=("linear", "gamma", "srgb", "table"), help="camera response (default srgb)")
    g.add_argument("--gamma", type=float, help="gamma of --response gamma (default 2.2)")
    g.add_argument("--response-file", help="pcalib.txt to use as response table")
    g.add_argument("--vignette", type=float, nargs="+", metavar="A", help="vignetting V = 1 + a1 r^2 + a2 r^4 ...")
    g.add_argument("--shot-noise", action="store_true", help="photon shot noise")
    g.add_argument("--full-well", type=float, help="electrons at full scale (default 10000)")
    g.add_argument("--read-noise", type=float, help="read noise [linear DN of 255]")
    g.add_argument("--grain-grey", type=float, metavar="SIGMA",
                   help="image grain std [8-bit grey levels] after the response curve (white, the same everywhere; "
                        "for upstream DSO's fast frames use --denoise --lowpass 0 --noise-spp 64 instead: issue 29)")
    g.add_argument("--glare", action="store_true", help="bloom and ghost flares from very bright pixels (the sun)")
    g.add_argument("--glare-threshold", type=float, help="radiance above which light glares (default 10)")
    g.add_argument("--glare-strength", type=float, help="fraction of that energy in the bloom (default 0.05)")
    p.set_defaults(func=_run)


def _denoise_from_args(args):
    """``--denoise`` [``--lowpass PX``] [``--noise-spp M``] [``--edge-spp K`` [``--edge-share Q``]] ->
    ``render_scene``'s ``denoise`` (a bool, or DenoiseSettings)."""
    m, lp = getattr(args, "noise_spp", None), getattr(args, "lowpass", None)
    e, q = getattr(args, "edge_spp", None), getattr(args, "edge_share", None)
    if q is not None:
        if not e:
            raise ConfigError("--edge-share needs --edge-spp K (K > 0): it is the share of pixels that get K more "
                              "samples")
        if not (math.isfinite(q) and 0 < q <= 1):
            raise ConfigError(f"--edge-share must be a share of the frame's pixels in (0, 1], got {q}")
    if m is None and lp is None and e is None:
        return args.denoise
    if not args.denoise:
        name = "--noise-spp" if m is not None else ("--lowpass" if lp is not None else "--edge-spp")
        raise ConfigError(f"{name} needs --denoise (it is a step of the denoiser)")
    from bslam.render.denoise import DenoiseSettings

    kw = {} if m is None else {"noise_spp": m}
    if lp is not None:
        kw["lowpass_sigma_px"] = lp
    if e is not None:
        kw["edge_spp"] = e
    if q is not None:
        kw["edge_share"] = float(q)
    return DenoiseSettings(**kw)


def _params(pairs) -> dict:
    out = {}
    for s in pairs:
        if "=" not in s:
            raise InputError(f"--param {s!r}: expected KEY=VALUE")
        k, v = s.split("=", 1)
        out[k.strip()] = v
    return out


def photometric_from_args(args) -> dict:
    """PhotometricSettings as a dict from ``--photometric FILE`` and the flags (flags override the file)."""
    d: dict = {}
    if args.photometric:
        path = Path(args.photometric)
        try:
            d = json.loads(path.read_text())
        except OSError as e:
            raise ConfigError(f"--photometric {path}: cannot read ({e.strerror})") from None
        except json.JSONDecodeError as e:
            raise ConfigError(f"--photometric {path}:{e.lineno}: invalid JSON ({e.msg})") from None
        if not isinstance(d, dict):
            raise ConfigError(f"--photometric {path}: expected a JSON object")
    modes = [m for m, on in (("agc", args.agc), ("jitter", args.exposure_jitter is not None),
                             ("schedule", args.exposure_schedule_ms is not None)) if on]
    if len(modes) > 1:
        raise ConfigError(f"choose one exposure mode, got {modes} (--agc, --exposure-jitter, --exposure-schedule-ms)")
    if modes:
        d["exposure_mode"] = modes[0]
    simple = {"exposure_ms": args.exposure_ms, "gain": args.gain, "agc_target": args.agc_target,
              "agc_rate_limit": args.agc_rate_limit, "jitter_sigma": args.exposure_jitter,
              "sensitivity_per_ms": args.sensitivity, "response": args.response, "gamma": args.gamma,
              "full_well_e": args.full_well, "read_noise_dn": args.read_noise,
              "grain_grey": args.grain_grey}
    d.update({k: v for k, v in simple.items() if v is not None})
    if args.exposure_schedule_ms:
        d["exposure_schedule_ms"] = list(args.exposure_schedule_ms)
    if args.vignette:
        d["vignette_coeffs"] = list(args.vignette)
    if args.shot_noise:
        d["shot_noise"] = True
    if args.response_file:
        d["response_file"] = args.response_file
    if args.glare or args.glare_threshold is not None or args.glare_strength is not None:
        gl = dict(d.get("glare", {}))
        gl["enabled"] = True
        if args.glare_threshold is not None:
            gl["threshold"] = args.glare_threshold
        if args.glare_strength is not None:
            gl["strength"] = args.glare_strength
        d["glare"] = gl
    return d


def check_sun_flags(scene, sun, sun_ahead) -> None:
    """``--sun`` / ``--sun-ahead`` need a scene whose sun can be placed; the error names the flag."""
    if sun is None and sun_ahead is None:
        return
    from bslam.scenes.loader import sun_placement

    if sun_placement(scene) is None:
        flag = "--sun" if sun is not None else "--sun-ahead"
        raise InputError(f"{flag}: {scene} has no sun to place: it declares neither $sun_azimuth/$sun_elevation "
                         "(the shipped worlds do) nor a directional emitter (a Blender sun lamp)")


#: ``bslam render``'s path depth when --max-depth is not given
DEFAULT_MAX_DEPTH = 3


def render_notes(scene, max_depth, max_depth_given: bool, rgb: bool, params=None, addon_fixes: bool = True) -> list:
    """Lines saying where ``bslam render`` renders another path depth or colour mode than the XML asks, and why."""
    from bslam.render.integrator import MAX_DEPTH_LIMIT
    from bslam.scenes.loader import xml_render_request

    req = xml_render_request(scene, params, addon_fixes=addon_fixes)
    out = []
    d = req["max_depth"]
    if d is not None and d != max_depth:
        asked = "unlimited depth (-1)" if d < 0 else f"max_depth {d}"
        if req["addon"] and addon_fixes and req["max_depth_written"] != d:
            asked += f" (it says {req['max_depth_written']}: Cycles' Max Bounces, + 2 as Mitsuba counts)"
        why = ("as --max-depth asks" if max_depth_given else
               f"bslam's default: {DEFAULT_MAX_DEPTH} segments (one indirect bounce) keep frames fast for VO")
        limit = f"; at most {MAX_DEPTH_LIMIT}" if d < 0 or d > MAX_DEPTH_LIMIT else ""
        out.append(f"note: rendering path depth {max_depth}, the XML's {req['integrator']} integrator asks {asked}: "
                   f"{why} (--max-depth N{limit})")
    if req["pixel_format"] is not None and not rgb and req["pixel_format"] not in ("y", "luminance", "ya"):
        out.append(f"note: rendering 8-bit grey, the XML's film is {req['pixel_format'].upper()}: grey is bslam's "
                   "default for monocular VO (--rgb for colour frames)")
    return out


def _run(args) -> int:
    from bslam.effects.photometric import PhotometricSettings
    from bslam.effects.timing import SensorTiming
    from bslam.render import render_scene

    phot = PhotometricSettings.from_dict(photometric_from_args(args), source=args.photometric or "command line")
    timing = SensorTiming(exposure_ms=phot.exposure_ms, line_delay_us=args.rolling_shutter_line_delay_us,
                          readout=args.readout, motion_blur=args.motion_blur, time_samples=args.time_samples)
    check_sun_flags(args.scene, args.sun, args.sun_ahead)
    max_depth = DEFAULT_MAX_DEPTH if args.max_depth is None else args.max_depth
    for line in render_notes(args.scene, max_depth, args.max_depth is not None, args.rgb, _params(args.param),
                             addon_fixes=not args.as_written):
        print(line)
    out = args.out or str(Path("renders") / Path(args.scene).stem)
    extra = {}
    if args.lens != "pinhole" or args.distortion or args.focal:
        extra["lens"] = {"model": args.lens, "distortion": list(args.distortion or []), "focal_px": args.focal}
    if args.outputs:
        extra["outputs"] = list(args.outputs)
    if args.lighting != "path":
        extra["lighting"] = args.lighting
    if args.stereo_baseline:
        if args.stereo_baseline < 0:
            raise InputError(f"--stereo-baseline must be > 0, got {args.stereo_baseline}")
        import numpy as np

        T01 = np.eye(4)
        T01[0, 3] = args.stereo_baseline
        extra["T_cam0_cam1"] = T01
    seq = render_scene(args.scene, out, trajectory=args.trajectory, frames=args.frames, fps=args.fps,
                       width=args.width, height=args.height, fov_x_deg=args.fov, cx=args.cx, cy=args.cy,
                       up_axis=args.up_axis, params=_params(args.param), sun=tuple(args.sun) if args.sun else None,
                       sun_ahead_elevation_deg=args.sun_ahead, spp=args.spp, seed=args.seed, gray=not args.rgb,
                       sampler=args.sampler, max_depth=max_depth, timing=timing, photometric=phot,
                       progress=not args.no_progress, overwrite=args.overwrite, denoise=_denoise_from_args(args),
                       addon_fixes=not args.as_written, sun_angle_deg=args.sun_angle, **extra)
    c = seq.camera
    print(f"wrote {seq.root}: {len(seq)} frames {c.width}x{c.height} ({'gray' if not args.rgb else 'rgb'}), "
          f"fx={c.fx:.3f} cx={c.cx:.3f} cy={c.cy:.3f}")
    return 0
