"""The local Ray instance a study starts itself, and joining a running cluster.

* :func:`start_local_ray` / :func:`stop_local_ray`: a new instance only this process can use (loopback only,
  its own session folder, free ports, its own token), which dies with this process;
* :func:`wait_for_ray_address`: whether a cluster answers at an address, in seconds (Ray's own ``ray.init``
  retries a dead one for minutes);
* :func:`remove_stale_ray_dirs`: the session folders of instances whose process and watcher both died.

Used by :class:`bslam.study.executors.RayExecutor`; Ray is imported inside the functions (an optional extra).
"""

from __future__ import annotations

import contextlib
import os
import time

from bslam.children import reap_on_exit
from bslam.errors import BslamError

__all__ = ["RAY_LOOPBACK_ENV", "RAY_DIR_PREFIX", "RAY_SESSION_ENV", "start_local_ray", "stop_local_ray",
           "local_ray_dir", "remove_stale_ray_dirs", "wait_for_ray_address"]

#: Environment that keeps a Ray instance started here on the loopback interface: with it, Ray takes
#: 127.0.0.1 as the node address and every server (GCS, raylet, workers, agents) binds to it.
RAY_LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}

#: How a local instance's session folder is named (under the system temp folder: Ray's socket paths must stay
#: under the 107 characters of a Unix socket address, which a study folder's path can exceed)
RAY_DIR_PREFIX = "bslam-ray-"

#: The environment entry every process of a local instance bslam started carries (its session folder)
RAY_SESSION_ENV = "BSLAM_RAY_SESSION"

_RAY_OWNER_FILE = "bslam-owner"  # in a session folder: the pid of the process that started the instance
_RAY_ENV_KEYS = ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN", *RAY_LOOPBACK_ENV)
_local_ray = None  # the instance start_local_ray started in this process: {"dir", "env"} (what to restore)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_ray_dirs(root: str | None = None) -> list[str]:
    """Remove the session folders of local Ray instances bslam started whose process is gone (killed before it
    could remove its own): ``RAY_DIR_PREFIX*`` folders under ``root`` (default: the system temp folder) that
    belong to this user and name a process (``bslam-owner``) that no longer runs. Returns the removed paths."""
    import shutil
    import tempfile

    root = root or tempfile.gettempdir()
    gone = []
    try:
        entries = [e for e in os.scandir(root) if e.name.startswith(RAY_DIR_PREFIX) and e.is_dir(follow_symlinks=False)]
    except OSError:
        return gone
    for e in entries:
        try:
            if e.stat(follow_symlinks=False).st_uid != os.getuid():
                continue
            pid = int((open(os.path.join(e.path, _RAY_OWNER_FILE)).read().split() or ["0"])[0])
        except (OSError, ValueError):  # no owner file (yet, or not ours): leave it
            continue
        if pid > 0 and not _pid_alive(pid):
            shutil.rmtree(e.path, ignore_errors=True)
            gone.append(e.path)
    return gone


def _restore_env(saved: dict) -> None:
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def _reset_ray_token_cache() -> None:
    """Ray's token loader caches the token a process read first; make it read the environment again."""
    try:
        from ray._raylet import AuthenticationTokenLoader
    except ImportError:  # a Ray without token authentication: nothing cached
        return
    AuthenticationTokenLoader.instance().reset_cache()


def start_local_ray(num_cpus: int, dashboard: bool = False, **init_kwargs):
    """``ray.init`` of a new local instance that only this process can use; returns Ray's context.

    The instance

    * listens on 127.0.0.1 only (the dashboard too), without the dashboard unless asked;
    * keeps its session (logs, sockets, spilled objects) in a folder of its own, ``RAY_DIR_PREFIX*/r`` under
      the system temp folder (``RAY_DIR_PREFIX*`` of mode 0700: Ray makes its own folder world-writable), not
      in Ray's machine-wide ``/tmp/ray``, and takes free ports, not Ray's fixed defaults (6379, 8265, 10001);
    * requires a token made for it alone (``RAY_AUTH_MODE=token``, ``RAY_AUTH_TOKEN``, not the user's
      ``~/.ray/auth_token``): another process on this machine that looks for a cluster
      (``ray.init(address="auto")``) finds it by its raylet's command line (Ray's fallback when no
      ``ray start`` registered one), and is refused (AuthenticationError) where it reaches it, or, in a plain
      environment, tries this machine's network address instead, where it does not listen (and waits there, as
      Ray waits for any dead address); it never joins. ``ray start --address`` from this machine is refused
      by Ray itself (a loopback head takes no other nodes);
    * dies with this process: Ray starts its servers with the kernel's parent-death signal (as
      :func:`bslam.children.die_with_parent` sets it), and a watcher (:func:`bslam.children.reap_on_exit`)
      kills what those servers started (Ray's agents outlived a ``kill -9`` by 30-60 s without it: they hold
      their logs in the session folder open, and carry ``BSLAM_RAY_SESSION`` in their environment), and
      removes the session folder.

    Stop it with :func:`stop_local_ray` (removes the folder and restores the environment); a folder left by
    a process killed together with its watcher is removed by the next start (:func:`remove_stale_ray_dirs`).
    """
    import secrets
    import tempfile

    global _local_ray
    if _local_ray is not None:  # stopped with a bare ray.shutdown(): clean up after it first
        stop_local_ray()
    remove_stale_ray_dirs()
    saved = {k: os.environ.get(k) for k in _RAY_ENV_KEYS}
    os.environ.update(RAY_LOOPBACK_ENV)  # for the processes Ray starts
    os.environ["RAY_AUTH_MODE"] = "token"
    os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(32)
    temp_dir = tempfile.mkdtemp(prefix=RAY_DIR_PREFIX)  # mode 0700; Ray makes its own folder in it 0777
    with open(os.path.join(temp_dir, _RAY_OWNER_FILE), "w") as f:
        f.write(f"{os.getpid()}\n")
    ray_dir = os.path.join(temp_dir, "r")
    # a killed study's watcher kills every process of the instance (each keeps its log files in the folder open,
    # and carries this entry: Ray's servers get it from here, their agents and workers from them), and removes
    # the folder
    reaper = reap_on_exit(temp_dir, f"{RAY_SESSION_ENV}={temp_dir}")
    _local_ray = {"dir": temp_dir, "env": saved, "reaper": reaper}
    try:
        import ray
        from ray._private import ray_constants

        _reset_ray_token_cache()
        ray_constants.ENABLE_RAY_CLUSTER = False  # read when Ray picks the node address (ray imported earlier)
        if dashboard:
            init_kwargs.setdefault("dashboard_host", "127.0.0.1")
        os.environ[RAY_SESSION_ENV] = temp_dir
        try:
            # address="local": always a new instance. Without it Ray joins a cluster it finds (RAY_ADDRESS, or one a
            # `ray start` on this machine registered) and then refuses num_cpus with a ValueError
            with _without_autoscaler_monitor():
                return ray.init(address="local", num_cpus=num_cpus, include_dashboard=bool(dashboard),
                                _node_ip_address="127.0.0.1", _temp_dir=ray_dir, configure_logging=False,
                                log_to_driver=False, **init_kwargs)
        finally:  # only the instance's processes carry it, not what this process starts later
            os.environ.pop(RAY_SESSION_ENV, None)
    except BaseException:
        stop_local_ray()
        raise


@contextlib.contextmanager
def _without_autoscaler_monitor():
    """Start the instance without Ray's autoscaler monitor (``ray start --no-monitor``; ``ray.init`` has no such
    argument, so its head node's ``start_monitor`` is skipped while it starts). A one-machine instance of a fixed
    size has nothing to autoscale; the monitor is a Python process that competes for the CPU while the instance
    starts, and at ``ray.shutdown()`` it ignores SIGTERM until Ray's 1 s grace ends: measured on 2 cores at load
    2-3.5, start 2.34-2.47 s and stop 0.40-0.47 s without it against 2.43-3.65 s and 1.38-1.47 s with it."""
    try:
        from ray._private import node as ray_node
    except ImportError:  # another Ray layout: start as Ray does
        yield
        return
    original = getattr(ray_node.Node, "start_monitor", None)
    if original is None:
        yield
        return
    ray_node.Node.start_monitor = lambda self: None
    try:
        yield
    finally:
        ray_node.Node.start_monitor = original


def local_ray_dir() -> str | None:
    """The session folder of the instance :func:`start_local_ray` started in this process (None: none runs)."""
    return _local_ray["dir"] if _local_ray is not None else None


def stop_local_ray() -> None:
    """Stop the instance :func:`start_local_ray` started (if it still runs), remove its session folder and
    restore the environment it changed. Does nothing when there is none."""
    import shutil

    global _local_ray
    own, _local_ray = _local_ray, None
    if own is None:
        return
    try:
        import ray

        if ray.is_initialized():
            ray.shutdown()
    finally:
        _restore_env(own["env"])
        _reset_ray_token_cache()
        own["reaper"].done()  # kills what Ray's shutdown left (nothing, normally), removes the folder
        shutil.rmtree(own["dir"], ignore_errors=True)


def _at_exit() -> None:  # at exit, after or before Ray's own hook (either order): the folder goes too
    if _local_ray is not None:
        stop_local_ray()


__import__("atexit").register(_at_exit)


def _ray_target(address: str) -> tuple[str, int]:
    """The host and port Ray connects to for ``address`` ("auto", "host:port", "ray://host:port"), resolved as
    Ray resolves them (RAY_ADDRESS, the cluster a `ray start` registered, a raylet found on this machine)."""
    from ray._private import services

    if address.startswith("ray://"):
        hostport = address[len("ray://"):].split("/", 1)[0]
    else:
        try:
            hostport = services.canonicalize_bootstrap_address_or_die(address)
        except ConnectionError as e:
            raise BslamError(f"cannot join the Ray cluster at --address {address}: {' '.join(str(e).split())}"
                             ) from None
        except ValueError as e:
            raise BslamError(f"--address {address!r} is not a Ray address (host:port, auto or ray://host:port): "
                             f"{e}") from None
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise BslamError(f"--address {address!r} is not a Ray address (host:port, auto or ray://host:port)")
    return host.strip("[]"), int(port)


def wait_for_ray_address(address: str, tries: int = 5, timeout_s: float = 15.0) -> tuple[str, int]:
    """Check that something listens at the Ray cluster ``address`` before ``ray.init`` joins it, which retries a
    dead address for many minutes (about 36 s per attempt, 20 attempts, in Ray 2.61).

    Up to ``tries`` TCP connections, one a second, all within ``timeout_s`` seconds. Returns ``(host, port)``;
    raises :class:`BslamError` naming the address when none got through.
    """
    import socket

    host, port = _ray_target(address)
    t0 = time.monotonic()
    deadline = t0 + float(timeout_s)
    last, n = None, 0
    while n < max(1, int(tries)):
        n += 1
        t_try = time.monotonic()
        try:
            with socket.create_connection((host, port), timeout=max(0.1, min(5.0, deadline - t_try))):
                return host, port
        except OSError as e:
            last = e
        rest = deadline - time.monotonic()
        if rest <= 0:
            break
        time.sleep(min(max(0.0, 1.0 - (time.monotonic() - t_try)), rest))
    where = f" ({host}:{port})" if f"{host}:{port}" not in address else ""
    raise BslamError(f"cannot join the Ray cluster at --address {address}{where}: nothing answered in {n} "
                     f"tr{'y' if n == 1 else 'ies'} over {time.monotonic() - t0:.1f} s (last: "
                     f"{type(last).__name__}: {last}); is it running? 'ray status' on its head node")
