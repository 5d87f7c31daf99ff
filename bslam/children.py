"""Child processes die with their parent: the Linux parent-death signal, for pool workers and servers.

A process bslam starts (a study's pool workers, the web viewer's ``rerun`` server) must not outlive the
bslam process that started it, also when that one is killed with ``kill -9`` and gets no chance to clean up.
On Linux the kernel does it: :func:`die_with_parent` asks it (``prctl(PR_SET_PDEATHSIG)``) to send a signal to
the calling process when its parent ends; the setting survives ``exec``, so a server started through
:func:`popen_kwargs` gets it too. Elsewhere it is a no-op (returns False) and the callers' own shutdown paths
(``close()``, ``stop()``, signal handlers) are all there is.
"""

from __future__ import annotations

import os
import signal
import sys

__all__ = ["die_with_parent", "popen_kwargs"]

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
