"""Child processes die with their parent: the Linux parent-death signal, for pool workers and servers.

A process bslam starts (a study's pool workers, the web viewer's ``rerun`` server) must not outlive the
bslam process that started it, also when that one is killed with ``kill -9`` and gets no chance to clean up.
On Linux the kernel does it: :func:`die_with_parent` asks it (``prctl(PR_SET_PDEATHSIG)``) to send a signal to
the calling process when its parent ends; the setting survives ``exec``, so a server started through
:func:`popen_kwargs` gets it too. Elsewhere it is a no-op (returns False) and the callers' own shutdown paths
(``close()``, ``stop()``, signal handlers) are all there is.

The parent-death signal reaches only a process's own children. Processes that a child starts in turn (Ray's
raylet starts its agents and workers) are not covered by it and can outlive a killed bslam process by a
minute or more (seen: Ray's dashboard and runtime-env agents, 30-60 s, waiting on the dead GCS). For those
:func:`reap_on_exit` starts a small watcher that outlives this process just long enough to kill every process
that holds a file in a given folder open (or carries a given environment entry), and to remove that folder.
"""

from __future__ import annotations

import os
import signal
import sys

__all__ = ["die_with_parent", "popen_kwargs", "reap_on_exit", "Reaper"]

_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int | None = None, sig: int = signal.SIGKILL) -> bool:
    """Have the kernel send ``sig`` to this process when its parent ends (Linux; returns whether it is set).

    ``parent_pid``: the parent this process was started by; when it is already gone (it died between the
    start and this call, so no signal will come) this process ends at once with ``sig``.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if parent_pid is not None and os.getppid() != parent_pid:
        os.kill(os.getpid(), sig)
    return True


def popen_kwargs() -> dict:
    """Keyword arguments for ``subprocess.Popen`` that make the child die with this process (and give it its
    own session, so :func:`os.killpg` stops it and whatever it starts)."""
    parent = os.getpid()
    if not sys.platform.startswith("linux"):
        return {"start_new_session": True}

    def _pre():  # runs in the child between fork and exec
        os.setsid()
        die_with_parent(parent)

    return {"preexec_fn": _pre}


# The watcher, run as ``python -c``: blocks on its stdin (a pipe only the watched process holds) until that
# process closes it or ends, then SIGKILLs every process that has a file under the folder open or was started
# with the environment entry, and removes the folder. Both marks, as a process that renames itself
# (setproctitle: Ray's agents) overwrites what /proc/PID/environ shows, and one that keeps no file open in the
# folder is found by the other. It imports nothing of bslam, so it starts in tens of milliseconds.
_REAPER = r"""
import os, shutil, signal, sys, time
folder, entry, watched = sys.argv[1], sys.argv[2].encode(), int(sys.argv[3])
inside = os.path.join(os.path.realpath(folder), "") if folder else None
sys.stdin.buffer.read()

def marked(pid):
    if inside:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                try:
                    if os.readlink(f"/proc/{pid}/fd/{fd}").startswith(inside):
                        return True
                except OSError:
                    pass
        except OSError:
            pass
    if entry:
        try:
            with open(f"/proc/{pid}/environ", "rb") as f:
                return entry in f.read().split(b"\0")
        except OSError:
            pass
    return False

killed = set()
for _ in range(5):  # a process may start another while a round kills
    new = 0
    for name in os.listdir("/proc"):
        if name.isdigit() and int(name) not in (os.getpid(), watched) and int(name) not in killed and marked(name):
            try:
                os.kill(int(name), signal.SIGKILL)
                killed.add(int(name))
                new += 1
            except OSError:
                pass
    if not new:
        break
    time.sleep(0.1)
if folder:
    shutil.rmtree(folder, ignore_errors=True)
"""


class Reaper:
    """A started :func:`reap_on_exit` watcher; :meth:`done` runs it now (this process goes on)."""

    def __init__(self, proc):
        self.proc = proc

    def done(self, timeout: float = 10.0) -> None:
        """Let the watcher do its work now (kill the marked processes, remove the folder) and wait for it."""
        if self.proc is None:
            return
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=timeout)
        except Exception:  # noqa: BLE001 - a watcher that hangs is left; it ends on its own
            pass
        self.proc = None


def reap_on_exit(folder: str | None, env: str | None = None) -> Reaper:
    """When this process ends (``kill -9`` included) or :meth:`Reaper.done` is called, kill every process (but
    this one) that has a file under ``folder`` open or was started with the environment entry ``env``
    (``"KEY=VALUE"``), then remove ``folder``.

    For the processes that this process's children start in turn (the parent-death signal does not reach
    them): give them the folder for their logs, or the entry in their environment (set it in ``os.environ``
    before starting them: their children inherit it). Any other process that holds a file in the folder then
    (a ``tail -f`` of one of its logs) is killed too. Linux (reads ``/proc``); elsewhere no watcher is started
    and the returned :class:`Reaper` does nothing.
    """
    import subprocess

    if not sys.platform.startswith("linux") or not os.path.isdir("/proc"):
        return Reaper(None)
    key = env.split("=", 1)[0] if env else None
    child_env = {k: v for k, v in os.environ.items() if k != key}  # the watcher itself does not carry the entry
    proc = subprocess.Popen([sys.executable, "-c", _REAPER, folder or "", env or "", str(os.getpid())],
                            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=child_env,
                            close_fds=True, cwd="/",
                            start_new_session=True)  # its own session: a signal to this process's group spares it
    return Reaper(proc)
