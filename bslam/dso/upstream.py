"""Backend ``upstream``: run the public DSO's ``dso_dataset`` on a bslam sequence.

Steps (:func:`run_upstream`):

1. write DSO's dataset layout into ``WORK/dataset/`` (:func:`bslam.datasets.tum_mono.write_dso_dataset`:
   8-bit grey images, ``camera.txt``, ``times.txt`` with exposures when known, ``pcalib.txt`` and
   ``vignette.png`` when the photometric model is on);
2. run the binary headless in ``WORK/run/`` (its CWD: ``result.txt`` is written there) with
   ``files=WORK/dataset/images`` (no trailing slash: DSO reads ``times.txt`` from the parent of
   ``files=``), ``calib=``, ``mode=1`` without photometric calibration / ``mode=0`` with it
   (``gamma=``, ``vignette=``), ``preset=``, ``nogui=1 quiet=1 nolog=1``; stdout and stderr go to the
   run's log file; a timeout stops it;
3. parse ``result.txt`` (TUM, camera-to-world; DSO's world is its first keyframe's camera, CV axes,
   the VO frame of :class:`~bslam.dso.interface.VOResult`) and map each pose to the frame with the
   nearest timestamp.

Image size. DSO builds its image pyramid by halving the image while both sides are even and the
level has more than 5000 pixels, up to 6 levels (``setGlobalCalib`` in its ``util/globalCalib.cpp``).
With fewer than 3 levels it warns "I will probably segfault" and does (its pixel selector reads
levels 1 and 2): KITTI's 1226x370 halves once (613 is odd) and crashes at once. With 6 levels its
coarse tracker starts at level 5, past the 5 per-level entries its residual vectors hold (an
``assert(coarsestLvl < 5)`` in a default build). So the adapter hands DSO a centred pixel crop of each
frame whose pyramid has 3 to 5 levels (:func:`dso_output_crop`: the most levels, then the most pixels;
at most 31 px less per side), with the principal point moved by the crop offset
(:meth:`~bslam.camera.Camera.cropped`): the same camera, so its poses need no change. Images too small
for 3 levels raise :class:`~bslam.errors.InputError` before anything runs.

Upstream DSO writes only *marginalised keyframes*: no non-keyframes, none of the last 5-7
keyframes still in its window, nothing before initialisation, and after a reset only the last
attempt. Frames without a pose are NOT_INITIALISED (before the first reported keyframe) or LOST
(after it - "not reported", not necessarily a tracking failure); ``interpolate=True`` fills the
gaps between reported keyframes, flagged INTERPOLATED. No point cloud is read (DSO writes none
by default).

The binary is found, in this order, from the ``dso_bin`` setting, the ``BSLAM_DSO_BIN``
environment variable, or ``dso_dataset`` on ``PATH``.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bslam import geometry as geo
from bslam.datasets import open_sequence
from bslam.datasets.bslam_layout import Sequence
from bslam.datasets.tum_mono import DsoDataset, dso_output_crop, dso_pyramid_levels, write_dso_dataset
from bslam.dso.first_map import FIRST_MAP_FACTOR, check_first_map
from bslam.dso.interface import (
    VOResult,
    complete_by_interpolation,
    flag_doubtful_poses,
    register_backend,
    result_from_poses,
)
from bslam.errors import ExternalToolError, FileFormatError, InputError, VOError
from bslam.fsutil import atomic_write_text
from bslam.trajectory import read_tum

__all__ = [
    "DSO_BIN_ENV",
    "DSO_BIN_NAME",
    "UPSTREAM_NOTE",
    "find_dso_binary",
    "dso_command",
    "ProcessOutcome",
    "run_process",
    "parse_dso_result",
    "dso_events",
    "run_upstream",
]

DSO_BIN_ENV = "BSLAM_DSO_BIN"
DSO_BIN_NAME = "dso_dataset"
UPSTREAM_NOTE = (
    "upstream DSO writes only marginalised keyframes (no non-keyframes, none of the last 5-7 keyframes "
    "of its window, nothing before initialisation, only the last attempt after a reset): frames before "
    "the first reported keyframe are NOT_INITIALISED, later frames without a pose are LOST (not reported, "
    "which does not mean tracking failed there)"
)
_HOW_TO = (f"point bslam at a build of the public DSO (github.com/JakobEngel/dso, build/bin/{DSO_BIN_NAME}): "
           f"set {DSO_BIN_ENV}=/path/to/{DSO_BIN_NAME}, or pass dso_bin=... (settings; CLI --dso-bin), "
           f"or put {DSO_BIN_NAME} on PATH")


def find_dso_binary(dso_bin=None) -> Path:
    """The ``dso_dataset`` executable: ``dso_bin`` argument, else ``$BSLAM_DSO_BIN``, else ``PATH``.

    Raises :class:`ExternalToolError` saying where it looked and how to point bslam at a binary.
    """
    for value, source in ((dso_bin, "setting dso_bin"), (os.environ.get(DSO_BIN_ENV) or None, f"${DSO_BIN_ENV}")):
        if value is None:
            continue
        p = Path(value).expanduser()
        if p.is_dir():
            cand = p / DSO_BIN_NAME
            if not cand.is_file():
                raise ExternalToolError(f"{source} = {value!r} is a folder without {DSO_BIN_NAME}; {_HOW_TO}")
            p = cand
        if not p.is_file():
            found = shutil.which(str(value))  # a bare name on PATH
            if found is None:
                raise ExternalToolError(f"{source} = {value!r}: no such file; {_HOW_TO}")
            p = Path(found)
        if not os.access(p, os.X_OK):
            raise ExternalToolError(f"{source} = {value!r} is not executable (chmod +x?); {_HOW_TO}")
        return p.resolve()
    found = shutil.which(DSO_BIN_NAME)
    if found is None:
        raise ExternalToolError(f"upstream DSO binary {DSO_BIN_NAME!r} not found (no dso_bin setting, "
                                f"${DSO_BIN_ENV} unset, not on PATH); {_HOW_TO}")
    return Path(found).resolve()


def dso_command(binary, dataset: DsoDataset, *, preset: int = 0, mode: int | None = None, quiet: bool = True,
                nolog: bool = True, nomt: bool = False, start: int | None = None, end: int | None = None,
                extra: dict | None = None) -> list[str]:
    """The ``dso_dataset`` argument list (``key=value`` flags, headless).

    ``mode=None`` picks 0 (full photometric calibration) when the dataset has ``pcalib.txt`` and
    ``vignette.png``, else 1 (no calibration; affine brightness estimated). ``extra`` adds other
    flags verbatim (e.g. ``{'speed': 0, 'sampleoutput': 1}``).
    """
    if preset not in (0, 1, 2, 3):
        raise InputError(f"preset must be 0..3, got {preset!r}")
    if mode is None:
        mode = 0 if dataset.photometric else 1
    if mode not in (0, 1, 2):
        raise InputError(f"mode must be 0, 1 or 2, got {mode!r}")
    if mode == 0 and not dataset.photometric:
        raise InputError("mode=0 (full photometric calibration) needs pcalib.txt and vignette.png in the sequence")
    # absolute paths: the binary runs in another working folder (its own run/ folder, for result.txt)
    args = [str(binary), f"files={_abs(dataset.files_arg)}", f"calib={_abs(dataset.camera)}"]
    if dataset.photometric and mode == 0:
        args += [f"gamma={_abs(dataset.pcalib)}", f"vignette={_abs(dataset.vignette)}"]
    args += [f"preset={preset}", f"mode={mode}", "nogui=1"]
    if quiet:
        args.append("quiet=1")
    if nolog:
        args.append("nolog=1")
    if nomt:
        args.append("nomt=1")
    if start is not None:
        args.append(f"start={int(start)}")
    if end is not None:
        args.append(f"end={int(end)}")
    for a in args[1:]:
        k, _, v = a.partition("=")
        if k in _PATH_FLAGS and any(c.isspace() for c in v):
            raise InputError(f"upstream DSO reads its {k}= path with sscanf's %s, which stops at the first space: {v!r} "
                             "would be cut there (run_upstream passes such a folder through a link without spaces)")
    for k, v in (extra or {}).items():
        k = str(k)
        v = str(int(v) if isinstance(v, bool) else v)
        if not k.isidentifier() or any(c.isspace() for c in v) or "=" in v:
            raise InputError(f"extra DSO flag {k}={v!r}: key must be a name, value without spaces or '='")
        if k in (*_PATH_FLAGS, "nogui"):
            raise InputError(f"extra DSO flag {k!r} is set by bslam")
        args.append(f"{k}={v}")
    return args


#: the dso_dataset flags that take a path
_PATH_FLAGS = ("files", "calib", "gamma", "vignette")


def _path_without_spaces(work: Path) -> tuple[Path, Path | None]:
    """``work``, or a link to it without whitespace in its path (DSO cuts a path at the first space) and the folder
    holding the link (to remove afterwards); :class:`InputError` when the temporary folder has spaces too."""
    if not any(c.isspace() for c in str(work)):
        return work, None
    holder = Path(tempfile.mkdtemp(prefix="bslam_dso_link_"))
    if any(c.isspace() for c in str(holder)):
        holder.rmdir()
        raise InputError(f"upstream DSO cannot read paths with spaces and the scratch folder {str(work)!r} has one; "
                         f"so has the temporary folder {str(holder.parent)!r} (set TMPDIR to a folder without spaces, "
                         "or give a work_dir without them)")
    link = holder / "work"
    link.symlink_to(work, target_is_directory=True)
    return link, holder


def _abs(p) -> str:
    """``p`` as an absolute, normalised path (no trailing slash: DSO reads times.txt from files='s parent)."""
    return os.path.abspath(os.fspath(p))


@dataclass(frozen=True)
class ProcessOutcome:
    """What :func:`run_process` observed: exit code, wall time [s] and the captured output."""

    returncode: int
    wall_s: float
    stdout: str
    stderr: str
    log_path: Path


def _tail(text: str, n: int = 15) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    return "\n".join("    " + ln for ln in lines[-n:]) if lines else "    (nothing)"


def _describe_rc(rc: int) -> str:
    if rc < 0:
        try:
            return f"killed by signal {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit code {rc}"


def run_process(cmd: list[str], cwd, timeout_s: float, log_path, name: str = DSO_BIN_NAME) -> ProcessOutcome:
    """Run ``cmd`` in ``cwd`` with stdout/stderr captured to files; write one log; stop it at ``timeout_s``.

    The log file (atomic) holds the command, the CWD, stdout, stderr, exit code and wall time.
    On timeout the process group is terminated (SIGTERM, then SIGKILL after 5 s) and
    :class:`ExternalToolError` is raised; a non-zero exit raises it too, with the last stderr lines.
    """
    cwd = Path(cwd)
    log_path = Path(log_path)
    cwd.mkdir(parents=True, exist_ok=True)
    out_f = tempfile.TemporaryFile(dir=cwd)
    err_f = tempfile.TemporaryFile(dir=cwd)
    timed_out = False
    t0 = time.perf_counter()
    try:
        try:
            proc = subprocess.Popen(cmd, cwd=cwd, stdin=subprocess.DEVNULL, stdout=out_f, stderr=err_f,
                                    start_new_session=True)
        except OSError as e:
            raise ExternalToolError(f"cannot start {cmd[0]}: {e.strerror}; {_HOW_TO}") from e
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            timed_out = True
            _stop_group(proc)
            rc = proc.returncode
        except BaseException:  # KeyboardInterrupt: do not leave the child running
            _stop_group(proc)
            raise
        wall = time.perf_counter() - t0
        out_f.seek(0)
        err_f.seek(0)
        stdout = out_f.read().decode("utf-8", "replace")
        stderr = err_f.read().decode("utf-8", "replace")
    finally:
        out_f.close()
        err_f.close()
    log = (f"# command: {' '.join(cmd)}\n# cwd: {cwd}\n# {'TIMED OUT after ' + str(timeout_s) + ' s; ' if timed_out else ''}"
           f"{_describe_rc(rc)}, wall {wall:.3f} s\n== stdout ==\n{stdout}\n== stderr ==\n{stderr}\n")
    atomic_write_text(log_path, log)
    if timed_out:
        raise ExternalToolError(f"{name} timed out after {timeout_s:g} s and was stopped (raise timeout_s for long "
                                f"sequences); last output lines:\n{_tail(stdout + chr(10) + stderr)}\nfull log: {log_path}")
    if rc != 0:
        raise ExternalToolError(f"{name} failed ({_describe_rc(rc)}); last stderr lines:\n{_tail(stderr)}\n"
                                f"full log: {log_path}")
    return ProcessOutcome(rc, wall, stdout, stderr, log_path)


def _stop_group(proc: subprocess.Popen) -> None:
    """Terminate the child's process group (it was started in its own session), then kill it."""
    for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


def parse_dso_result(path) -> tuple[np.ndarray, np.ndarray]:
    """Read DSO's ``result.txt``: ``(t_s (M,), T_vo_cam (M,4,4))``, TUM camera-to-world.

    Raises :class:`VOError` if the file is missing or holds no pose (DSO did not initialise, or no
    keyframe was marginalised before the end), :class:`FileFormatError` (file and line) for a
    malformed line, non-finite values or unsorted timestamps.
    """
    path = Path(path)
    if not path.exists():
        raise VOError(f"{path}: DSO wrote no result file (it did not get to writing poses)")
    text = path.read_text(errors="replace")
    if not any(ln.strip() and not ln.lstrip().startswith("#") for ln in text.splitlines()):
        raise VOError(f"{path}: DSO's result is empty - it never initialised, or no keyframe was marginalised "
                      "before the sequence ended (needs enough initial motion: >= 13-20 cm/frame on street "
                      "scenes, and more frames)")
    tr = read_tum(path, name="dso_result")
    return np.array(tr.t_s), np.array(tr.T_world_cam)


_EVENTS = {  # what dso_dataset prints (main_dso_pangolin.cpp, FullSystem.cpp), spelling included
    "resets": "RESETTING!",
    "init_failed": "I THINK INITIALIZATINO FAILED! Resetting.",
    "lost": "LOST!",
}


def dso_events(stdout: str) -> dict:
    """Count DSO's own reports in its standard output: ``resets`` (a new system after a failed start),
    ``init_failed`` (the first keyframes' residual over its bound) and ``lost`` (tracking failed)."""
    lines = stdout.splitlines()
    return {k: sum(1 for ln in lines if pat in ln) for k, pat in _EVENTS.items()}


def _as_sequence(seq) -> Sequence:
    # a folder in any layout bslam reads (its own, TUM-mono, EuRoC, KITTI), as `bslam vo` opens it
    return seq if isinstance(seq, Sequence) else open_sequence(seq)


def run_upstream(sequence, *, dso_bin=None, preset: int = 0, mode: int | None = None, photometric: bool | None = None,
                 images: str = "folder", timeout_s: float | None = None, work_dir=None, log_path=None,
                 interpolate: bool = False, quiet: bool = True, nomt: bool = False, start: int | None = None,
                 end: int | None = None, extra_args: dict | None = None, keep_work: bool | None = None,
                 doubtful_factor: float = 1.0, first_map_factor: float = FIRST_MAP_FACTOR) -> VOResult:
    """Run upstream ``dso_dataset`` on a sequence and return its poses for every frame.

    Parameters
    ----------
    sequence : :class:`~bslam.datasets.bslam_layout.Sequence` or its folder
    dso_bin : path of ``dso_dataset`` (else ``$BSLAM_DSO_BIN``, else ``PATH``)
    preset : DSO preset 0..3 (0: 2000 points, full resolution; 2: 800 points at 424x320)
    mode : DSO mode (default: 0 with photometric calibration, 1 without)
    photometric : write pcalib/vignette (``None``: when the sequence has both)
    images : ``'folder'`` or ``'zip'`` (zip needs DSO built with libzip)
    timeout_s : wall-clock limit [s] (default ``120 + 2 s`` per frame)
    work_dir : scratch folder (``dataset/``, ``run/``, ``dso.log``); default a temporary folder, removed
        after a successful run (kept, and named in the error, after a failure)
    log_path : where to write the log (default ``work_dir/dso.log``)
    interpolate : fill frames between reported keyframes (status INTERPOLATED)
    start, end : DSO's ``start=``/``end=`` frame range; extra_args : more DSO flags
    keep_work : keep the scratch folder (default: keep when ``work_dir`` was given)
    doubtful_factor : DSO's keyframe poses more than this many local steps off the curve through their
        neighbours are DOUBTFUL (:func:`~bslam.dso.interface.flag_doubtful_poses`); 0 turns it off
    first_map_factor : with the sequence's ground truth, a segment whose local scale moves by more than this
        factor in its first 5 s has a wrong first map, and all its poses are DOUBTFUL
        (:func:`~bslam.dso.first_map.check_first_map`); 0 turns it off

    Returns
    -------
    :class:`VOResult` over all frames of the sequence; ``meta`` records the command, mode, preset,
    notes, log path, origin frame, the pixel window DSO was given (``dso_input_window``,
    :func:`dso_output_crop`), DSO's own resets and failures read from its output (``dso_events``,
    :func:`dso_events`) and the first-map check (``first_map``); ``timings`` export_s, dso_wall_s, parse_s, total_s, per_frame_ms.
    Raises :class:`InputError` for frames too small for DSO's pyramid, before anything is written.
    """
    t_start = time.perf_counter()
    seq = _as_sequence(sequence)
    crop = dso_output_crop(seq.camera.width, seq.camera.height)  # InputError for too small images, before any work
    binary = find_dso_binary(dso_bin)
    own_tmp = work_dir is None
    work = Path(tempfile.mkdtemp(prefix="bslam_dso_")) if own_tmp else Path(work_dir)
    work = work.absolute()  # DSO runs in work/run: every path it is given must not depend on our CWD
    keep = (not own_tmp) if keep_work is None else bool(keep_work)
    work.mkdir(parents=True, exist_ok=True)
    log = Path(log_path).absolute() if log_path is not None else work / "dso.log"
    if timeout_s is None:
        timeout_s = 120.0 + 2.0 * len(seq)
    link_holder = None
    try:
        t0 = time.perf_counter()
        seen_as, link_holder = _path_without_spaces(work)  # DSO is given the dataset's paths through seen_as
        ds = write_dso_dataset(seq, seen_as / "dataset", images=images, photometric=photometric, crop=crop)
        export_s = time.perf_counter() - t0
        cmd = dso_command(binary, ds, preset=preset, mode=mode, quiet=quiet, nomt=nomt, start=start, end=end,
                          extra=extra_args)
        run_dir = work / "run"
        run_dir.mkdir(parents=True, exist_ok=True)
        result_path = run_dir / "result.txt"
        if result_path.exists():
            result_path.unlink()  # never parse a previous run's poses
        outcome = run_process(cmd, run_dir, timeout_s, log)
        t1 = time.perf_counter()
        try:
            t_pose, T_pose = parse_dso_result(result_path)
        except FileFormatError as e:
            raise VOError(f"dso_dataset wrote a malformed result: {e}; full log: {log}") from e
        except VOError as e:
            raise VOError(f"{e}; full log: {log}") from e
        used_mode = next(int(a.split("=", 1)[1]) for a in cmd if a.startswith("mode="))
        res = result_from_poses(seq.t_s, t_pose, T_pose, keyframes=True, backend="upstream",
                                source=str(result_path))
        k0 = int(np.flatnonzero(res.has_pose)[0])
        d_t = float(np.linalg.norm(res.T_vo_cam[k0, :3, 3]))
        d_r = float(geo.rotation_angle_deg(res.T_vo_cam[k0, :3, :3]))
        notes = [UPSTREAM_NOTE]
        events = dso_events(outcome.stdout)
        if events["resets"]:
            notes.append(f"DSO reset {events['resets']} time(s) ({events['init_failed']} first map(s) failed its own "
                         f"residual test, {events['lost']} lost); only the last attempt's poses are reported")
        if d_t > 1e-6 or d_r > 1e-4:
            notes.append(f"first reported keyframe is not at DSO's origin ({d_t:.3g} VO units, {d_r:.3g} deg)")
        meta = {
            "binary": str(binary),
            "command": cmd,
            # the command's paths went through this link (removed after the run): DSO cuts a path at a space
            "dso_paths_link": {"link": str(seen_as), "to": str(work)} if link_holder is not None else None,
            "preset": int(preset),
            "mode": used_mode,
            "photometric": ds.photometric,
            "exposure_times": ds.has_exposure,
            "origin_frame": k0,
            "dso_input_window": list(crop),  # x0, y0, width, height of the frames DSO was given [px]
            "dso_pyramid_levels": dso_pyramid_levels(crop[2], crop[3]),
            "keyframes_reported": int(len(t_pose)),
            "dso_events": events,
            "poses_are": "marginalised keyframes only",
            "notes": notes,
            "log": str(log) if keep or log_path is not None else None,
            "work_dir": str(work) if keep else None,
            "log_tail": _tail(outcome.stdout + "\n" + outcome.stderr, 20),
        }
        res.meta.update(meta)
        res = flag_doubtful_poses(res, doubtful_factor)
        res = check_first_map(res, seq.ground_truth, first_map_factor)
        if interpolate:
            res = complete_by_interpolation(res)
        parse_s = time.perf_counter() - t1
        total = time.perf_counter() - t_start
        res.timings.update({
            "export_s": export_s,
            "dso_wall_s": outcome.wall_s,
            "parse_s": parse_s,
            "total_s": total,
            "per_frame_ms": 1000.0 * outcome.wall_s / len(seq),
            "fps": len(seq) / outcome.wall_s if outcome.wall_s > 0 else float("inf"),
        })
        return res
    except (ExternalToolError, VOError) as e:
        if own_tmp and not keep:
            keep = True
            raise type(e)(f"{e}\n(scratch folder kept for inspection: {work})") from e
        raise
    finally:
        if link_holder is not None:
            (link_holder / "work").unlink(missing_ok=True)  # the link only, never what it points at
            link_holder.rmdir()
        if own_tmp and not keep:
            shutil.rmtree(work, ignore_errors=True)


register_backend("upstream", run_upstream)
