"""Files and output locations: atomic writes, file modes, output checks, OS errors as :class:`OutputError`.

Atomic writes: data is written to a temporary file in the same folder, flushed, then renamed, so a
reader never sees a half-written file and an interrupted run leaves either the old file or the new
one. Every writer in bslam goes through these helpers (:func:`atomic_write_bytes` for data in
memory, :func:`atomic_output` for writers that want a path, e.g. ``zipfile`` or Rerun).

File modes: a written file gets the mode a plain ``open(path, 'w')`` would give it - an existing
file keeps its mode, a new one gets ``0o666 & ~umask`` (``mkstemp`` alone would leave 0600).

Output locations: :func:`check_output_dir` / :func:`check_output_file` check, before any work
starts, that a location can be written (the path or a parent is not an existing file, the folder is
writable, the disk is not full) and raise :class:`~bslam.errors.OutputError` naming the path.
:func:`os_errors` turns an ``OSError`` raised while writing into an ``OutputError`` naming the file.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import tempfile
from pathlib import Path

from bslam.errors import OutputError

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_output",
    "current_umask",
    "plain_file_mode",
    "check_output_dir",
    "check_output_file",
    "os_errors",
    "describe_os_error",
    "MIN_FREE_BYTES",
]

#: an output location on a file system with less free space than this is refused before work starts
MIN_FREE_BYTES = 1 << 20


# ----------------------------------------------------------------------------- file modes

def current_umask() -> int:
    """The process's umask (read from ``/proc/self/status`` where it is there, else set and restored)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def plain_file_mode(path) -> int:
    """The permission bits ``open(path, 'w')`` would leave: an existing file's own, else ``0o666 & ~umask``."""
    try:
        st = os.stat(path)
    except OSError:
        return 0o666 & ~current_umask()
    return st.st_mode & 0o7777


# ----------------------------------------------------------------------------- OS errors

def describe_os_error(e: OSError, path=None, prefer_path: bool = False) -> str:
    """``'PATH: reason'`` for an ``OSError`` (its own file name when it has one, else ``path``; with
    ``prefer_path`` always ``path``, e.g. the target of an atomic write rather than its temporary file)."""
    where = path if (prefer_path and path is not None) or e.filename is None else e.filename
    reason = e.strerror or str(e)
    if e.errno == errno.ENOSPC:
        reason = "no space left on the disk"
    elif e.errno == errno.EROFS:
        reason = "read-only file system"
    elif e.errno in (errno.EACCES, errno.EPERM):
        reason = "permission denied (not writable)"
    elif e.errno == errno.ENOTDIR:
        reason = "a part of the path is a file, not a folder"
    elif e.errno == errno.EISDIR:
        reason = "is a folder, not a file"
    return f"{where}: {reason}" if where is not None else reason


@contextlib.contextmanager
def os_errors(path=None, action: str = "cannot write", prefer_path: bool = False):
    """Turn an ``OSError`` raised inside the block into :class:`OutputError` naming the file (or ``path``)."""
    try:
        yield
    except OutputError:
        raise
    except OSError as e:
        raise OutputError(f"{action} {describe_os_error(e, path, prefer_path)}") from e


# ----------------------------------------------------------------------------- atomic writes

@contextlib.contextmanager
def atomic_output(path):
    """Yield a temporary path next to ``path``; on success it is fsynced, given the plain mode and renamed.

    For writers that need a file name (``zipfile``, Rerun's ``save``). On an exception the temporary
    file is removed and ``path`` is left as it was; ``OSError`` becomes :class:`OutputError`.
    """
    path = Path(path)
    tmp = None
    try:
        with os_errors(path, prefer_path=True):
            path.parent.mkdir(parents=True, exist_ok=True)
            mode = plain_file_mode(path)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            os.close(fd)
        yield Path(tmp)
        with os_errors(path, prefer_path=True):
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.chmod(tmp, mode)
            os.replace(tmp, path)
    except BaseException:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file + fsync + ``os.replace``); returns the path.

    The file gets the mode a plain ``open()`` would give it (:func:`plain_file_mode`); an ``OSError``
    (folder not writable, disk full, a parent that is a file) raises :class:`OutputError` naming ``path``.
    """
    path = Path(path)
    with atomic_output(path) as tmp, os_errors(path, prefer_path=True), open(tmp, "wb") as f:
        f.write(data)
    return path


def atomic_write_text(path, text: str) -> Path:
    """Write text (UTF-8, ``\\n`` line endings exactly as given) atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path, obj, indent: int = 2, sort_keys: bool = True) -> Path:
    """Write ``obj`` as JSON (sorted keys unless ``sort_keys`` is False: where the order means something, such
    as a study's axes; trailing newline) atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys, default=_default) + "\n")


def _default(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# ----------------------------------------------------------------------------- output checks

def _existing_ancestor(p: Path, what: str) -> Path:
    """The nearest existing path at or above ``p``; a file on the way raises OutputError."""
    q = p
    while not q.exists():
        if q.is_symlink():  # a dangling link: creating through it fails later
            raise OutputError(f"{what} {p}: {q} is a broken symbolic link")
        parent = q.parent
        if parent == q:
            break
        q = parent
    if not q.is_dir():
        raise OutputError(f"{what} {p}: {q} is a file, not a folder")
    return q


def _probe_writable(folder: Path, target: Path, what: str) -> None:
    """Create and remove a small file in ``folder``; refuse a folder with under MIN_FREE_BYTES free."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".bslam_probe.", suffix=".tmp", dir=folder)
    except OSError as e:
        raise OutputError(f"{what} {target}: cannot write in {folder} ({describe_os_error(e, folder).split(': ', 1)[-1]})"
                          ) from e
    os.close(fd)
    os.unlink(tmp)
    try:
        st = os.statvfs(folder)
    except (OSError, AttributeError):
        return
    free = st.f_bavail * st.f_frsize
    if free < MIN_FREE_BYTES:
        raise OutputError(f"{what} {target}: the disk holding {folder} is full ({free} bytes free)")


def check_output_dir(path, what: str = "output folder") -> Path:
    """Check that folder ``path`` can be created (or exists) and written, before any work starts.

    Raises :class:`OutputError` naming the path when it, or a parent, is an existing file, when the
    folder (or the nearest existing parent) is not writable, or its disk is full. Creates nothing.
    Returns ``Path(path)``.
    """
    p = Path(path).expanduser()
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what} {p}: is an existing file, not a folder")
    _probe_writable(_existing_ancestor(p, what), p, what)
    return p


def check_output_file(path, what: str = "output file") -> Path:
    """Check that file ``path`` can be written (atomically: a new file in its folder), before any work.

    Raises :class:`OutputError` naming the path when it is an existing folder, a parent is a file, the
    folder is not writable or its disk is full. Creates nothing. Returns ``Path(path)``.
    """
    p = Path(path).expanduser()
    if p.is_dir():
        raise OutputError(f"{what} {p}: is an existing folder, not a file")
    if p.name in ("", ".", ".."):
        raise OutputError(f"{what} {p}: needs a file name")
    _probe_writable(_existing_ancestor(p.parent, what), p, what)
    return p
