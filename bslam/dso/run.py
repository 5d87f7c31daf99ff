"""Run a VO backend by name on a sequence: :func:`run_vo` (what ``bslam vo`` calls)."""

from __future__ import annotations

import hashlib
import inspect
import json
import time

import numpy as np

from bslam.datasets import open_sequence
from bslam.dso.interface import VOResult, get_backend
from bslam.dso.io import load_vo_result, save_vo_result, sidecar_paths
from bslam.errors import ConfigError, FileFormatError, VOError
from bslam.fsutil import check_output_file, os_errors
from bslam.sequence import Sequence

__all__ = ["run_vo", "sequence_fingerprint", "backend_settings"]


def sequence_fingerprint(seq: Sequence) -> str:
    """SHA-256 over times, intrinsics (and a dataset's lens) and each frame's name, size and modification time.

    Changes when a sequence is re-rendered, so a cached VO result of the old frames is not reused.
    """
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(seq.t_s).tobytes())
    h.update(json.dumps(seq.camera.to_dict(), sort_keys=True).encode())
    if isinstance(seq.meta, dict) and "dataset" in seq.meta:  # layout, lens model of a dataset read by bslam.datasets
        h.update(json.dumps(seq.meta["dataset"], sort_keys=True, default=str).encode())
    for p in seq.frame_paths():
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    for p in (seq.pcalib_path, seq.vignette_path):
        if p is not None:
            h.update(p.read_bytes())
    return h.hexdigest()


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
    return json.dumps(obj, sort_keys=True, default=str)


def run_vo(seq, backend: str = "builtin", settings: dict | None = None, out=None, resume: bool = True) -> VOResult:
    """Run VO backend ``backend`` on a sequence; optionally save the result.

    Parameters
    ----------
    seq : sequence folder in any layout :func:`bslam.datasets.open_sequence` reads (bslam's own, TUM-mono,
        EuRoC, KITTI), or an open :class:`~bslam.sequence.Sequence`
    backend : registered backend name (``builtin``, ``upstream``, ...; see ``backend_names()``)
    settings : keyword settings for the backend (unknown keys raise :class:`ConfigError`)
    out : TUM path of the result (sidecars next to it, :func:`bslam.dso.io.save_vo_result`). A backend
        with a ``work_dir`` setting gets ``<out stem>_work/`` next to it unless one is given. Checked
        before the VO runs (:func:`bslam.fsutil.check_output_file`): an unwritable location raises
        :class:`~bslam.errors.OutputError` at once.
    resume : with ``out`` already holding a complete result of the same backend, settings and
        sequence (same frames), load it instead of running again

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
                "sequence_fingerprint": fp}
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
