"""Run a VO backend by name on a sequence: :func:`run_vo` (what ``bslam vo`` calls)."""

from __future__ import annotations

import hashlib
import inspect
import json
import time

import numpy as np

from bslam.datasets import open_sequence
from bslam.datasets.bslam_layout import Sequence
from bslam.dso.interface import VOResult, get_backend
from bslam.dso.io import load_vo_result, save_vo_result, sidecar_paths
from bslam.errors import ConfigError, FileFormatError, VOError
from bslam.fsutil import check_output_file, os_errors

__all__ = ["run_vo", "sequence_fingerprint", "vo_code_fingerprint", "backend_settings", "VO_CODE"]


def sequence_fingerprint(seq: Sequence) -> str:
    """SHA-256 over what a VO reads of a sequence, by content: times and exposures, intrinsics (and a dataset's
    lens and layout), the bytes of every frame, the photometric calibration files and the ground truth (its
    times and poses, exactly).

    Changes when a sequence is re-rendered or its ground truth replaced, so a cached VO result (or stage) of the
    old frames is not reused; a copy of the same frames elsewhere gives the same fingerprint.
    """
    from bslam.digest import canonical, file_digest

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(seq.t_s, dtype=np.float64).tobytes())
    if seq.exposure_ms is not None:
        h.update(b"exposure" + np.ascontiguousarray(seq.exposure_ms, dtype=np.float64).tobytes())
    h.update(canonical(seq.camera.to_dict()).encode())
    if isinstance(seq.meta, dict) and "dataset" in seq.meta:  # layout, lens model of a dataset read by bslam.datasets
        h.update(canonical(seq.meta["dataset"]).encode())
    for p in seq.frame_paths():
        h.update(f"{p.name}:".encode() + bytes.fromhex(file_digest(p)))
    for p in (seq.pcalib_path, seq.vignette_path):
        if p is not None:
            h.update(p.name.encode() + bytes.fromhex(file_digest(p)))
    gt = seq.ground_truth
    if gt is not None:
        h.update(b"ground_truth" + np.ascontiguousarray(gt.t_s, dtype=np.float64).tobytes()
                 + np.ascontiguousarray(gt.T_world_cam, dtype=np.float64).tobytes())
    return h.hexdigest()


#: the modules every VO run goes through (besides its backend's own)
VO_CODE = ("bslam.dso.run", "bslam.dso.io", "bslam.dso.interface")


def vo_code_fingerprint(backend: str) -> str:
    """Fingerprint of the code a VO backend runs: :data:`VO_CODE` and the backend's module with every bslam module
    it imports (:func:`bslam.digest.code_fingerprint`); a backend registered from outside bslam adds its module
    file's bytes."""
    from bslam.digest import code_fingerprint, file_digest

    runner = get_backend(backend)
    mod = inspect.getmodule(runner)
    name = getattr(mod, "__name__", "")
    if name.startswith("bslam."):
        return code_fingerprint((*VO_CODE, name))
    src = inspect.getsourcefile(mod) if mod is not None else None
    return code_fingerprint(VO_CODE) + ":" + (file_digest(src) if src else f"module {name!r} without a source file")


def backend_settings(runner) -> tuple[set[str], bool]:
    """Keyword settings a runner accepts, and whether it takes any (``**settings``)."""
    sig = inspect.signature(runner)
    names = set()
    var_kw = False
    for i, (name, prm) in enumerate(sig.parameters.items()):
        if prm.kind is inspect.Parameter.VAR_KEYWORD:
            var_kw = True
        elif i > 0 and prm.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD):
            names.add(name)
    return names, var_kw


def required_settings(runner) -> set[str]:
    """The settings a runner cannot run without (its parameters after the sequence that have no default)."""
    out = set()
    for i, (name, prm) in enumerate(inspect.signature(runner).parameters.items()):
        if (i > 0 and prm.default is inspect.Parameter.empty
                and prm.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)):
            out.add(name)
    return out


def _canon(obj) -> str:
    from bslam.digest import canonical

    return canonical(obj)


def run_vo(seq, backend: str = "builtin", settings: dict | None = None, out=None, resume: bool = True) -> VOResult:
    """Run VO backend ``backend`` on a sequence; optionally save the result.

    Parameters
    ----------
    seq : sequence folder in any layout :func:`bslam.datasets.open_sequence` reads (bslam's own, TUM-mono,
        EuRoC, KITTI), or an open :class:`~bslam.datasets.bslam_layout.Sequence`
    backend : registered backend name (``builtin``, ``upstream``, ...; see ``backend_names()``)
    settings : keyword settings for the backend (unknown keys raise :class:`ConfigError`)
    out : TUM path of the result (sidecars next to it, :func:`bslam.dso.io.save_vo_result`). A backend
        with a ``work_dir`` setting gets ``<out stem>_work/`` next to it unless one is given. Checked
        before the VO runs (:func:`bslam.fsutil.check_output_file`): an unwritable location raises
        :class:`~bslam.errors.OutputError` at once.
    resume : with ``out`` already holding a complete result of the same backend, settings, backend code
        (:func:`vo_code_fingerprint`) and sequence (same frame bytes, :func:`sequence_fingerprint`), load it
        instead of running again

    Returns
    -------
    :class:`VOResult` with one entry per frame; ``meta['run']`` records backend, settings and the
    sequence fingerprint; ``timings['run_vo_s']`` the wall time of this call.
    """
    t0 = time.perf_counter()
    seq = seq if isinstance(seq, Sequence) else open_sequence(seq)
    runner = get_backend(backend)
    settings = dict(settings or {})
    names, var_kw = backend_settings(runner)
    unknown = set(settings) - names
    if unknown and not var_kw:
        raise ConfigError(f"VO backend {backend!r}: unknown setting(s) {sorted(unknown)}; "
                          f"accepted: {', '.join(sorted(names)) or 'none'}")
    missing = sorted(required_settings(runner) - set(settings))
    if missing:
        raise ConfigError(f"VO backend {backend!r} needs the setting(s) {missing} (bslam vo: "
                          + " ".join(f"--set {m}=..." for m in missing) + "; an experiment: [vo.settings])")
    fp = sequence_fingerprint(seq)
    run_info = {"backend": backend, "settings": json.loads(_canon(settings)), "sequence": str(seq.root),
                "sequence_fingerprint": fp, "code": vo_code_fingerprint(backend)}
    if out is not None:
        out = check_output_file(out, "VO result")  # before any work: a VO run can take long
        if resume and sidecar_paths(out)["meta"].exists():
            try:
                prev = load_vo_result(out)
            except FileFormatError:
                prev = None  # incomplete or mixed files: run again
            if prev is not None:
                r = prev.meta.get("run", {})
                if (r.get("backend") == backend and r.get("sequence_fingerprint") == fp
                        and r.get("code") == run_info["code"]
                        and _canon(r.get("settings")) == _canon(run_info["settings"])):
                    prev.meta["resumed_from"] = str(out)
                    return prev
        if "work_dir" in names and "work_dir" not in settings:
            settings["work_dir"] = out.with_name(f"{out.stem}_work")
    with os_errors(out, "cannot read or write"):
        result = runner(seq, **settings)
    if not isinstance(result, VOResult):
        raise VOError(f"VO backend {backend!r} returned {type(result).__name__}, not a VOResult")
    if len(result.t_s) != len(seq):
        raise VOError(f"VO backend {backend!r} returned {len(result.t_s)} frames for a sequence of {len(seq)}")
    if np.max(np.abs(result.t_s - seq.t_s)) > 1e-6:
        raise VOError(f"VO backend {backend!r} returned frame times that differ from the sequence's times.txt")
    if not result.backend:
        result.backend = backend
    result.meta["run"] = run_info
    result.timings["run_vo_s"] = time.perf_counter() - t0
    result.timings.setdefault("total_s", result.timings["run_vo_s"])
    if out is not None:
        save_vo_result(result, out)
    return result
