"""Open a run's recording: the native Rerun viewer, or Rerun's web viewer served on 127.0.0.1 only.

Rerun's own server listens on every interface unless given ``--bind``; :func:`serve_web` always
passes ``--bind 127.0.0.1`` (or the address given), so a run is never exposed to the network by default.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from bslam.errors import ExternalToolError, InputError

__all__ = ["find_recording", "has_display", "view", "serve_web", "WebViewer", "web_viewer_url"]


def find_recording(run_dir_or_rrd) -> Path:
    """The ``.rrd`` of a run folder (``run.rrd``), or the given ``.rrd`` file itself."""
    p = Path(run_dir_or_rrd)
    if p.is_dir():
        p = p / "run.rrd"
    if not p.is_file():
        raise InputError(f"no Rerun recording at {p} (run the experiment first: bslam run EXPERIMENT.toml)")
    try:
        with open(p, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise InputError(f"{p}: cannot read ({e.strerror})") from None
    if not head.startswith(RRD_MAGIC):
        shown = head.decode("ascii", "replace") if head else "an empty file"
        raise InputError(f"{p} is not a Rerun recording (an .rrd file starts with {RRD_MAGIC.decode()}, this one with "
                         f"{shown!r}); give a run folder or the .rrd bslam wrote")
    return p


#: the first bytes of a Rerun recording file (``RRF2`` in Rerun 0.41; the digit is the encoding version)
RRD_MAGIC = b"RRF"


def has_display() -> bool:
    """Whether a native window can open (X11/Wayland display, or macOS / Windows)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _rerun_cmd() -> list[str]:
    exe = Path(sys.executable).with_name("rerun")
    if exe.is_file():
        return [str(exe)]
    found = shutil.which("rerun")
    if found:
        return [found]
    return [sys.executable, "-m", "rerun"]


def view(run_dir_or_rrd, wait: bool = False) -> str:
    """Open the native viewer on a run's recording; without a display, return how to view it instead.

    Returns a message for the user (what was started, or how to view the recording).
    """
    rrd = find_recording(run_dir_or_rrd)
    if not has_display():
        return (f"no display here (DISPLAY/WAYLAND_DISPLAY unset), so the native viewer cannot open.\n"
                f"  - serve it to a browser:   bslam view {run_dir_or_rrd} --web   (127.0.0.1 only; use ssh -L to forward)\n"
                f"  - or copy {rrd} to a machine with a display and run:   rerun {rrd.name}")
    cmd = _rerun_cmd() + [str(rrd)]
    if wait:
        subprocess.run(cmd, check=False)
        return f"viewer closed ({' '.join(cmd)})"
    subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return f"opened the Rerun viewer: {' '.join(cmd)}"


def _rerun_binary() -> list[str] | None:
    """The viewer binary the ``rerun`` entry point would start (``rerun_cli/rerun``), to start it directly: the
    entry point is a Python wrapper whose child would not get the parent-death signal."""
    import importlib.util

    if "RERUN_CLI_PATH" in os.environ:
        return [os.environ["RERUN_CLI_PATH"]]
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or not spec.origin:
        return None
    exe = Path(spec.origin).with_name("rerun.exe" if sys.platform == "win32" else "rerun")
    return [str(exe)] if exe.is_file() and os.access(exe, os.X_OK) else None


def _check_port(host: str, port: int, option: str) -> None:
    """Refuse, in one line, a port out of range or one another program listens on (before rerun starts)."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 < port <= 65535:
        raise InputError(f"{option}: a TCP port is 1..65535 (0 or None: pick a free one), got {port!r}")
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as e:
            import errno

            if e.errno == errno.EADDRINUSE:
                raise InputError(f"{option} {port}: port {port} on {host} is in use by another program; "
                                 f"pick another {option} (or 0 for a free one)") from None
            raise InputError(f"{option} {port}: cannot listen on {host}:{port} ({e.strerror})") from None


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _port_open(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.3)
        return s.connect_ex((host, port)) == 0


def web_viewer_url(host: str, web_port: int, grpc_port: int) -> str:
    """URL of Rerun's web viewer reading the recording from its gRPC proxy."""
    src = f"rerun+http://{host}:{grpc_port}/proxy"
    return f"http://{host}:{web_port}/?url={quote(src, safe='')}"


def _stop_group(proc: subprocess.Popen, timeout_s: float) -> None:
    """SIGTERM the process group led by ``proc`` (started with ``start_new_session``), then SIGKILL."""
    import os
    import signal

    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            break
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            continue
        # the wrapper is gone; make sure no child of the group survives it
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout_s)


@dataclass
class WebViewer:
    """A running ``rerun --serve-web`` process (stop it with :meth:`stop`, or use as a context manager)."""

    process: subprocess.Popen
    url: str
    host: str
    web_port: int
    grpc_port: int
    rrd: Path

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the server and everything it started.

        The ``rerun`` entry point is a wrapper that starts the viewer binary as a child, so the whole
        process group (its own session) is signalled, not just the wrapper.
        """
        _stop_group(self.process, timeout_s)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def serve_web(run_dir_or_rrd, host: str = "127.0.0.1", web_port: int | None = None, grpc_port: int | None = None,
              timeout_s: float = 30.0) -> WebViewer:
    """Serve a run's recording to Rerun's web viewer, bound to ``host`` (127.0.0.1 by default).

    Starts ``rerun --serve-web RUN.rrd --web-viewer-port P --port G --bind HOST`` and waits until
    both ports accept connections. Free ports are picked when not given.

    Returns
    -------
    :class:`WebViewer` with the ``url`` to open in a browser.
    """
    from bslam.children import popen_kwargs

    rrd = find_recording(run_dir_or_rrd)
    if web_port and grpc_port and web_port == grpc_port:
        raise InputError(f"web viewer port and gRPC port must differ (both {web_port})")
    for p, opt in ((web_port, "--port"), (grpc_port, "--grpc-port")):
        if p:
            _check_port(host, p, opt)
    web_port = web_port or _free_port(host)
    grpc_port = grpc_port or _free_port(host)
    if web_port == grpc_port:
        raise InputError(f"web viewer port and gRPC port must differ (both {web_port})")
    # the viewer binary itself (not the Python wrapper), in its own session, killed by the kernel when this
    # process ends in any way (kill -9 included: bslam.children)
    cmd = (_rerun_binary() or _rerun_cmd()) + ["--serve-web", str(rrd), "--web-viewer-port", str(web_port),
                                               "--port", str(grpc_port), "--bind", host]
    log = tempfile.TemporaryFile()
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, **popen_kwargs())
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                log.seek(0)
                tail = log.read().decode(errors="replace").strip().splitlines()[-5:]
                raise ExternalToolError(f"rerun --serve-web exited with code {proc.returncode}: " + " | ".join(tail))
            if _port_open(host, web_port) and _port_open(host, grpc_port):
                return WebViewer(proc, web_viewer_url(host, web_port, grpc_port), host, web_port, grpc_port, rrd)
            time.sleep(0.2)
    except BaseException:  # interrupted while starting: leave no server behind
        _stop_group(proc, 5.0)
        raise
    _stop_group(proc, 5.0)
    raise ExternalToolError(f"rerun --serve-web did not open ports {web_port}/{grpc_port} within {timeout_s} s")
