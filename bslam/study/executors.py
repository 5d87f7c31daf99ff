"""Executors: run functions on inputs, in dependency order, on a local process pool or a Ray cluster.

An executor knows nothing of bslam's stages: it gets :class:`Task` objects (a module-level function, its
arguments, the keys of the tasks it waits for, the CPUs and memory it declares) and returns their results.
The functions write their outputs atomically and resume what an earlier try finished, so a task that is
run again after its worker died (``max_retries``) never leaves a half file and redoes little.

* :class:`LocalExecutor` (``local``, the default): a pool of ``workers`` processes on this machine (spawned,
  not forked: the renderer's threads do not survive a fork), each with ``threads`` of the cores (default: an
  equal share). The processes persist across the tasks and rounds of a run; all are started at once, and
  each runs an optional ``warmup`` function first (imports, renderer set-up), so no task waits for a worker
  to start. Each worker runs one task at a time and the executor knows which: a worker that dies
  (``kill -9``, out of memory) loses only its own task, which runs again on a new worker (up to
  ``max_retries`` times); the other workers and their tasks go on.
* :class:`RayExecutor` (``ray``, ``pip install 'bslam[ray]'``): Ray tasks with ``num_cpus`` and ``memory``;
  a task whose worker process or node died is submitted again by the executor itself (Ray's own retries are
  off, so ``tries`` counts every try). ``address=None`` starts a local instance (:func:`start_local_ray`)
  with ``workers`` CPUs that listens on 127.0.0.1 only, has no dashboard, keeps its session in a folder of its
  own, takes a token no other process has (so another user's ``--address auto`` does not join it), dies with
  this process and is stopped by :meth:`~RayExecutor.close` (its start and stop times go to ``log``);
  ``"auto"``, ``"host:port"`` or ``"ray://host:port"`` joins a running cluster (started with ``ray start``),
  after checking that it answers (:func:`wait_for_ray_address`: a few tries, seconds, not Ray's minutes of
  retries). Ray gets a task only when the
  cluster has a CPU free for it, so the tasks start in the pool's order (Ray's own queues do not keep it);
  the optional ``warmup`` runs once per CPU of the cluster when the executor starts, as the pool's does.

Both run tasks in the order they became ready (their dependencies finished), first ready first.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

from bslam.errors import BslamError
from bslam.study.ray_local import (  # noqa: F401 - RAY_LOOPBACK_ENV, remove_stale_ray_dirs: re-exported
    RAY_LOOPBACK_ENV,
    local_ray_dir,
    remove_stale_ray_dirs,
    start_local_ray,
    stop_local_ray,
    wait_for_ray_address,
)

__all__ = ["Task", "TaskRecord", "Executor", "LocalExecutor", "RayExecutor", "make_executor", "EXECUTORS",
           "start_local_ray", "stop_local_ray", "remove_stale_ray_dirs", "wait_for_ray_address"]

EXECUTORS = ("local", "ray")


@dataclass
class Task:
    """A function call to run once its dependencies finished."""

    key: str  #: unique name (also what dependants refer to)
    fn: object  #: a module-level function (picklable)
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)
    deps: tuple = ()  #: keys of tasks that must finish first
    cpus: float = 1.0  #: CPUs the task uses (Ray: ``num_cpus``)
    memory_mb: int = 0  #: memory it needs [MiB] (Ray: ``memory``; 0 = undeclared)
    kind: str = ""  #: a label for reports (e.g. "render chunk")


@dataclass
class TaskRecord:
    """What happened to one task: result, tries, wall time from submission to result [s]."""

    key: str
    kind: str
    result: object = None
    tries: int = 0  #: times it was started (1 + the times its worker died under it)
    wall_s: float = 0.0


class Executor:
    """Dependency-ordered execution; subclasses provide :meth:`_start`, :meth:`_submit`, :meth:`_wait`, :meth:`close`."""

    name = "executor"
    died_hint = ""  #: added to the error when a task's workers died too often
    warmup = None  #: a module-level function each worker runs once when it starts (backends that start workers)
    log = None  #: ``log(message)`` for what the executor itself does (a Ray instance started, stopped); None: silent

    def _say(self, msg: str) -> None:
        if self.log is not None:
            self.log(msg)

    def __init__(self, workers: int | None = None, max_retries: int = 3):
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise BslamError(f"workers must be an integer >= 1 (or None: this machine's CPUs), got {workers!r}")
        self.workers = int(workers if workers is not None else max(1, os.cpu_count() or 1))
        self.max_retries = int(max_retries)

    def run(self, tasks: list[Task], on_done=None) -> dict[str, TaskRecord]:
        """Run ``tasks`` (dependencies first); ``on_done(record)`` after each. Returns ``{key: TaskRecord}``.

        A task that raises stops the run with that error (the outputs of tasks still running are complete
        files either way). Call :meth:`close` when done (several runs may share the executor's workers).
        """
        by_key = {t.key: t for t in tasks}
        if len(by_key) != len(tasks):
            raise BslamError("tasks with the same key")
        for t in tasks:
            missing = [d for d in t.deps if d not in by_key]
            if missing:
                raise BslamError(f"task {t.key!r} depends on unknown task(s) {missing}")
        records = {t.key: TaskRecord(t.key, t.kind) for t in tasks}
        done: set[str] = set()
        running: dict = {}  # handle -> key
        started: dict[str, float] = {}
        ready: list[str] = []  # tasks whose dependencies finished, not yet submitted, in the order they got ready
        seen: set[str] = set()  # ready, running or done
        self._start()
        while len(done) < len(tasks):
            new = [t.key for t in tasks if t.key not in seen and all(d in done for d in t.deps)]
            ready += new
            seen.update(new)
            room = self._room()
            while ready:  # first ready, first submitted (as a pool's queue runs them), while the CPUs have room
                t = by_key[ready[0]]
                if room is not None and running and sum(by_key[k].cpus for k in running.values()) + t.cpus > room:
                    break
                ready.pop(0)
                started[t.key] = time.perf_counter()
                records[t.key].tries += 1
                running[self._submit(t)] = t.key
            if not running:
                raise BslamError("tasks wait on each other (a dependency cycle)")
            finished, lost = self._wait(list(running))
            for h, res in finished:
                key = running.pop(h)
                rec = records[key]
                rec.result, rec.wall_s = res, time.perf_counter() - started[key]
                done.add(key)
                if on_done is not None:
                    on_done(rec)
            again = []
            for h in lost:  # a worker died: run the task again (its function resumes), before the others
                key = running.pop(h)
                if records[key].tries > self.max_retries:
                    raise BslamError(f"task {key!r}: its worker died {records[key].tries} times "
                                     f"(max_retries = {self.max_retries}){self.died_hint}")
                del started[key]
                again.append(key)
            ready[:0] = again
        return records

    def start(self) -> None:
        """Start the backend now (connect to the cluster, start the processes); :meth:`run` does it too. Raises
        what keeps it from starting, so a caller can check that before it changes anything."""
        self._start()

    # ---- backend hooks
    def _start(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _room(self) -> float | None:
        """CPUs the running tasks may use together (None: submit every ready task; the backend runs them in
        the order given)."""
        return None

    def _submit(self, task: Task):  # pragma: no cover - abstract
        raise NotImplementedError

    def _wait(self, handles: list):  # pragma: no cover - abstract
        """Block until at least one handle finished: ``([(handle, result)], [lost handles])``; raise a task's error."""
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


def _call(fn, args, kwargs):
    return fn(*args, **kwargs)


def _worker_init(threads: int, warmup=None, parent_pid: int | None = None) -> None:
    """A local worker's start: it dies with the process that started it (:func:`bslam.children.die_with_parent`:
    a ``kill -9`` of ``bslam study`` leaves no worker behind, and so no resource tracker, which ends when its
    last user does), takes its share of the cores, in the variable thread pools read (``OMP_NUM_THREADS``),
    then runs ``warmup()`` (best effort: a failing warm-up leaves the work to the first task, which reports it)."""
    from bslam.children import die_with_parent

    die_with_parent(parent_pid)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    if warmup is not None:
        try:
            warmup()
        except Exception:  # noqa: BLE001 - an optimisation only; the tasks raise the real error
            pass


def _warm_call(warmup) -> None:
    """A Ray worker's warm-up (best effort, as a local worker's)."""
    try:
        warmup()
    except Exception:  # noqa: BLE001 - an optimisation only; the tasks raise the real error
        pass


def _noop() -> None:
    return None


def _worker_main(conn, threads: int, warmup, parent_pid: int | None = None) -> None:
    """A local worker: says it is up, warms up, then runs one task at a time from ``conn`` until told to stop
    (``None``) or the executor is gone (the pipe closed)."""
    conn.send(("up", None, None))
    _worker_init(threads, warmup, parent_pid)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the executor's process ended: so does its worker
            return
        if msg is None:
            return
        job, fn, args, kwargs = msg
        try:
            out = ("ok", job, fn(*args, **kwargs))
        except BaseException as e:  # noqa: BLE001 - the task's error goes back to the executor
            import traceback

            tb = traceback.format_exc().rstrip()
            e.add_note(f"in the local worker (pid {os.getpid()}):\n{tb}")
            out = ("err", job, e)
        try:
            conn.send(out)
        except Exception as e:  # noqa: BLE001 - a result or error that does not pickle
            conn.send(("err", job, BslamError(f"the task's {'result' if out[0] == 'ok' else 'error'} could not be "
                                              f"sent back from its worker ({type(e).__name__}: {e}): {out[2]!r}")))


class _Job:
    """A task handed to the local pool: waiting, then held by one worker, then finished."""

    __slots__ = ("task", "worker", "state", "result")

    def __init__(self, task: Task):
        self.task, self.worker, self.state, self.result = task, None, "queued", None


class _Proc:
    """One local worker process and the pipe to it."""

    def __init__(self, ctx, threads: int, warmup):
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child, threads, warmup, os.getpid()), daemon=True,
                                name="bslam-study-worker")
        self.proc.start()
        child.close()
        self.job: _Job | None = None
        self.up = False  # said it is up (spawned and imported: the script's main guard worked)


class LocalExecutor(Executor):
    """A process pool on this machine: ``workers`` spawned processes of ``threads`` threads each.

    ``threads`` (default: this machine's cores // ``workers``, at least 1) is what a worker's task may use
    (``OMP_NUM_THREADS``; a Ray task gets its ``num_cpus`` the same way). ``warmup``: a module-level function
    every worker runs once when it starts (e.g. :func:`bslam.study.tasks.warm_worker`). A worker that dies loses
    only the task it was running (that task is tried again, counted in its ``tries``); a new worker takes its place.
    """

    name = "local"
    #: why workers die before they run anything, most often
    startup_hint = ("; a Python script that runs a study must do so under if __name__ == '__main__': (the pool's "
                    "processes are spawned and import the script)")

    def __init__(self, workers: int | None = None, max_retries: int = 3, threads: int | None = None,
                 warmup=None):
        super().__init__(workers, max_retries)
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise BslamError(f"threads must be an integer >= 1, got {threads!r}")
        self.threads = threads or max(1, (os.cpu_count() or 1) // self.workers)
        self.warmup = warmup
        self.procs: list[_Proc] | None = None
        self._queue: list[_Job] = []
        self._early_deaths = 0  # workers that died before they were up (spawn failed, no main guard)

    def _new_proc(self) -> _Proc:
        import multiprocessing as mp

        return _Proc(mp.get_context("spawn"), self.threads, self.warmup)

    def _start(self) -> None:
        if self.procs is None:  # all at once: they warm up while the first tasks are planned or wait
            self.procs = [self._new_proc() for _ in range(self.workers)]

    def _submit(self, task: Task):
        job = _Job(task)
        self._queue.append(job)
        return job

    def _dispatch(self) -> None:
        for w in self.procs:
            if not self._queue:
                return
            if w.job is None and w.proc.is_alive():
                job = self._queue[0]
                try:
                    w.conn.send((id(job), job.task.fn, job.task.args, job.task.kwargs))
                except (OSError, ValueError):  # it died just now: its sentinel says so, the job waits for another
                    continue
                self._queue.pop(0)
                job.worker, job.state, w.job = w, "running", job

    def _replace(self, w: _Proc) -> None:
        w.conn.close()
        w.proc.join(timeout=1)
        if not w.up:
            self._early_deaths += 1
            if self._early_deaths > max(3, self.max_retries) * self.workers:
                raise BslamError(f"local workers died {self._early_deaths} times before running a task (exit code "
                                 f"{w.proc.exitcode}){self.startup_hint}")
        self.procs[self.procs.index(w)] = self._new_proc()

    def _wait(self, handles):
        from multiprocessing.connection import wait

        while True:
            self._dispatch()
            finished = [(j, j.result) for j in handles if j.state == "done"]
            lost = [j for j in handles if j.state == "lost"]
            if finished or lost:
                for j in lost:
                    j.state = "queued"  # the base class submits it again (a new _Job)
                return finished, lost
            by_conn = {w.conn: w for w in self.procs}
            by_sentinel = {w.proc.sentinel: w for w in self.procs}
            for obj in wait(list(by_conn) + list(by_sentinel)):
                w = by_conn.get(obj) or by_sentinel.get(obj)
                if w.conn.closed:
                    continue
                dead = False
                while not dead:  # read what it sent before it died, if anything
                    try:
                        if not w.conn.poll():
                            break
                        kind, _job, value = w.conn.recv()
                    except (EOFError, OSError):
                        dead = True
                        break
                    if kind == "up":
                        w.up = True
                        continue
                    job, w.job = w.job, None
                    if kind == "err":
                        value.add_note(f"(raised by task {job.task.key!r})")
                        raise value
                    job.state, job.result = "done", value
                if dead or not w.proc.is_alive():
                    if w.job is not None:  # its task, and only its, is lost
                        w.job.state, w.job = "lost", None
                    self._replace(w)

    def close(self) -> None:
        if self.procs is not None:
            for w in self.procs:
                try:
                    w.conn.send(None)
                except (OSError, ValueError):
                    pass
            for w in self.procs:  # a running task finishes first (as a pool's shutdown waits for it)
                w.proc.join()
                w.conn.close()
            self.procs = None
            self._queue = []


class RayExecutor(Executor):
    """Ray tasks (``num_cpus``, ``memory``, ``max_retries``) on a cluster or a local loopback-only instance.

    At most as many tasks are given to Ray at once as the cluster has CPUs (``ray.cluster_resources()``,
    read again whenever tasks are submitted, so nodes that join are used; an autoscaler therefore sees no queue
    beyond the cluster's CPUs). ``warmup``: a module-level function run once per CPU of the cluster, spread
    over the nodes, when the executor starts (e.g. :func:`bslam.study.tasks.warm_worker`): Ray starts a
    worker process only when a task first needs one, so without it the first task on each worker waits for
    the process to start and pays the imports.

    ``address=None``: a local instance of ``workers`` CPUs (:func:`start_local_ray`), stopped by :meth:`close`;
    ``start_s``/``stop_s`` [s] what its start and stop took (also sent to ``log``). Otherwise the cluster at
    ``address`` is joined once :func:`wait_for_ray_address` (``connect_tries`` tries within
    ``connect_timeout_s`` seconds) found it answering.
    """

    name = "ray"

    def __init__(self, workers: int | None = None, max_retries: int = 3, address: str | None = None,
                 dashboard: bool = False, warmup=None, connect_tries: int = 5, connect_timeout_s: float = 15.0):
        super().__init__(workers, max_retries)
        self.address = address
        self.dashboard = dashboard
        self.warmup = warmup
        self.connect_tries, self.connect_timeout_s = int(connect_tries), float(connect_timeout_s)
        self._owns = False
        self._remote = {}
        self._keys = {}  # ObjectRef -> task key
        self._warming = None  # the warm-up tasks' refs, once submitted
        self.start_s = self.stop_s = None  #: seconds the local instance this executor started took to start, stop
        self.session_dir = None  #: that instance's session folder (while it runs)

    def _start(self) -> None:
        try:
            import ray
        except ImportError:
            raise BslamError("the ray executor needs Ray: pip install 'bslam[ray]'") from None
        if not ray.is_initialized():
            if self.address is None:
                t0 = time.perf_counter()
                try:
                    start_local_ray(self.workers, dashboard=self.dashboard)
                except Exception as e:  # noqa: BLE001 - Ray raises plain Exception (a node that timed out ...)
                    msg = " ".join(str(e).split())
                    raise BslamError(f"could not start a local Ray instance ({type(e).__name__}: {msg}); a loaded "
                                     "or memory-limited machine (ulimit -v) can keep its servers from starting "
                                     "in time: try again, or use --executor local") from None
                self._owns = True
                self.start_s = time.perf_counter() - t0
                self.session_dir = local_ray_dir()
                self._say(f"ray: started a local instance ({self.workers} CPU(s), 127.0.0.1 only, session folder "
                          f"{self.session_dir}) in {self.start_s:.2f} s")
            else:
                wait_for_ray_address(self.address, self.connect_tries, self.connect_timeout_s)
                try:
                    ray.init(address=self.address, configure_logging=False, log_to_driver=False)
                except Exception as e:  # noqa: BLE001 - Ray raises ConnectionError, AuthenticationError, ...
                    msg = " ".join(str(e).split())
                    raise BslamError(f"cannot join the Ray cluster at --address {self.address}: "
                                     f"{msg or type(e).__name__} (is it running? 'ray status' on its head node)"
                                     ) from None
        if self.warmup is not None and self._warming is None:
            # one per CPU, spread over the nodes, not waited for (Ray reuses the warmed worker processes)
            n = max(1, int(ray.cluster_resources().get("CPU", 1)))
            fn = ray.remote(_warm_call)
            self._warming = [fn.options(num_cpus=1, scheduling_strategy="SPREAD", max_retries=0).remote(self.warmup)
                             for _ in range(n)]

    def _room(self) -> float:
        # Ray does not start queued tasks in the order they were submitted (it queues them per function and
        # resources, and leases workers per queue): given every ready task at once, it ran the chunks of a
        # study's second render after the first render's VO and variants, whose dependants then ran one
        # after the other at the end while the other worker idled. Given only what its CPUs run now, it
        # starts them in the order given.
        import ray

        return float(ray.cluster_resources().get("CPU", 1.0))

    def _submit(self, task: Task):
        import ray

        # Ray's own retries off: a try lost with its worker or node comes back from _wait and is submitted again
        # by Executor.run, so the task's record counts every try
        opts = {"num_cpus": task.cpus, "max_retries": 0, "retry_exceptions": False}
        if task.memory_mb:
            opts["memory"] = int(task.memory_mb) * 1024 * 1024
        fn = self._remote.get(id(task.fn))
        if fn is None:
            fn = self._remote[id(task.fn)] = ray.remote(task.fn)
        ref = fn.options(**opts).remote(*task.args, **task.kwargs)
        self._keys[ref] = task.key
        return ref

    def _wait(self, handles):
        import ray

        lost_kinds = tuple(getattr(ray.exceptions, n) for n in ("WorkerCrashedError", "NodeDiedError",
                                                                 "OutOfMemoryError", "LocalRayletDiedError")
                           if hasattr(ray.exceptions, n))
        ready, _ = ray.wait(handles, num_returns=1)
        out, lost = [], []
        for h in ready:
            key = self._keys.pop(h, "?")
            try:
                out.append((h, ray.get(h)))
            except ray.exceptions.RayTaskError as e:  # the task's own error, as raised in the task
                raise e.as_instanceof_cause() from None
            except lost_kinds:  # its worker process or node died under it: try again (Executor.run counts)
                lost.append(h)
            except ray.exceptions.RayError as e:
                raise BslamError(f"task {key!r} failed on Ray ({type(e).__name__}): {e}") from None
        return out, lost

    def close(self) -> None:
        self._warming = None
        if self._owns:
            t0 = time.perf_counter()
            stop_local_ray()
            self._owns = False
            self.stop_s = time.perf_counter() - t0
            self._say(f"ray: stopped the local instance in {self.stop_s:.2f} s (start + stop "
                      f"{self.start_s + self.stop_s:.2f} s)")
            self.session_dir = None


def make_executor(name: str = "local", *, workers: int | None = None, address: str | None = None,
                  max_retries: int = 3, dashboard: bool = False, threads: int | None = None,
                  warmup=None) -> Executor:
    """An executor by name: ``"local"`` or ``"ray"`` (``address``: None = a local instance, "auto", "ray://...").

    ``threads`` is the local pool's (:class:`LocalExecutor`); a Ray task's threads are its declared CPUs.
    ``warmup``: what each worker runs once when it starts (both executors)."""
    if name == "local":
        if address is not None or dashboard:
            raise BslamError("--address and --ray-dashboard are for the ray executor")
        return LocalExecutor(workers, max_retries, threads=threads, warmup=warmup)
    if name == "ray":
        if threads is not None:
            raise BslamError("--threads is for the local executor (a Ray task uses the CPUs it declares: "
                             "resources.cpus)")
        return RayExecutor(workers, max_retries, address=address, dashboard=dashboard, warmup=warmup)
    raise BslamError(f"unknown executor {name!r}; choose from {list(EXECUTORS)}")
