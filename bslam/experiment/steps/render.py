"""The render stage: the frames (``sequence/``) of the scene along the ground truth."""

from __future__ import annotations

from bslam.errors import BslamError, ConfigError
from bslam.experiment.steps.common import call_with, response_file

__all__ = ["render_kwargs", "render_into", "make_renderer", "run_render"]


def render_kwargs(cfg, response_file, clip) -> dict:
    """The keyword arguments of :func:`bslam.render.render_sequence` for an experiment's render.

    Parameters
    ----------
    cfg : :class:`~bslam.experiment.config.ExperimentConfig` (its [render], [effects] and [camera] rig)
    response_file : ``effects.photometric.response_file`` resolved against the config file's folder, or None
    clip : ``() -> (near, far)``, the clip distances [m] of the scene XML's sensor (called last: it loads the
        scene)
    """
    rc = cfg.render
    kwargs = dict(spp=rc.spp, seed=rc.seed if rc.seed >= 0 else cfg.seed, sampler=rc.sampler,
                  max_depth=rc.max_depth, gray=not rc.rgb)
    if rc.denoise:
        if rc.denoise_settings:
            from bslam.render.denoise import DenoiseSettings

            kwargs["denoise"] = DenoiseSettings(**rc.denoise_settings)
        else:
            kwargs["denoise"] = True
    if rc.lighting != "path":
        kwargs["lighting"] = rc.lighting
        if rc.bake:
            kwargs["bake"] = dict(rc.bake)
    if cfg.effects.photometric:
        kwargs["photometric"] = dict(cfg.effects.photometric)
        if response_file is not None:  # relative to the config file's folder (a worker's CWD is elsewhere)
            kwargs["photometric"]["response_file"] = str(response_file)
    if cfg.effects.timing:
        from bslam.effects.timing import SensorTiming

        try:
            kwargs["timing"] = SensorTiming.from_dict(dict(cfg.effects.timing))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{cfg.source_file or 'experiment'}: effects.timing: {e}") from None
    opts = {k: v for k, v in rc.options.items() if k != "force"}
    if rc.outputs:
        kwargs["outputs"] = list(rc.outputs)
    if cfg.camera.rig() is not None:
        kwargs["T_cam0_cam1"] = cfg.camera.rig()
    kwargs["near_clip"], kwargs["far_clip"] = clip()
    return {**kwargs, **opts}


def _ctx_kwargs(ctx) -> dict:
    return render_kwargs(ctx.cfg, response_file(ctx.cfg), ctx.clip)


def render_into(scene, gt, camera, out_dir, kwargs: dict, *, progress: bool = False):
    """Render (or resume) the frames of ``gt`` into ``out_dir`` (:func:`bslam.render.render_sequence`)."""
    try:
        from bslam.render import render_sequence
    except ImportError:
        raise BslamError("the renderer's render_sequence is not available yet in bslam.render; "
                         "cannot render frames (use vo.backend = 'synthetic' or 'file' meanwhile)") from None
    return call_with(render_sequence, kwargs, "render", scene, gt, camera, out_dir, progress=progress)


def make_renderer(ctx):
    """A :class:`~bslam.render.renderer.Renderer` built as ``render_sequence`` builds it for this render."""
    import inspect

    from bslam.render.renderer import Renderer

    names = set(inspect.signature(Renderer).parameters) - {"scene", "camera"}
    kw = _ctx_kwargs(ctx)
    return call_with(Renderer, {k: v for k, v in kw.items() if k in names}, "render", ctx.scene(), ctx.camera())


def run_render(ctx, frame_range=None, renderer=None) -> dict:
    """Render the run's ``sequence/`` (``frame_range``: only frames ``[start, stop)``; ``renderer``: a warm one)."""
    kwargs = _ctx_kwargs(ctx)
    if frame_range is not None:
        kwargs["frame_range"] = tuple(frame_range)
    if renderer is not None:
        kwargs["renderer"] = renderer
    seq = render_into(ctx.scene(), ctx.gt(), ctx.camera(), ctx.p["sequence"], kwargs, progress=ctx.progress)
    return {"n_frames": len(seq)} if seq is not None else {}
