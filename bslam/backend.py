"""Mitsuba variant selection, in one place.

Order: ``cuda_ad_rgb`` when a CUDA device works, else ``llvm_ad_rgb`` when a libLLVM >= 16 is
found, else ``scalar_rgb`` with a warning. The choice must happen *before* drjit is imported:
drjit loads libLLVM at import, and libLLVM-15 (Debian 12's default) aborts the whole process
("Cannot select fminimum") on the first kernel - it cannot be caught.

libLLVM search: ``DRJIT_LIBLLVM_PATH`` if set (checked, never overridden), else the sonames
``libLLVM-19.so``, ``libLLVM-18.so``, ``libLLVM-17.so``, ``libLLVM-16.so`` through the dynamic
linker (Debian's ``libllvm19`` provides the first). A library's version comes from
``LLVMGetVersion`` (present from LLVM 16 on), so an older one is never picked.

Force a variant with ``BSLAM_VARIANT=scalar_rgb`` (or ``llvm_ad_rgb``, ``cuda_ad_rgb``) or
:func:`select_variant(force=...)`.

numba's threading layer (the built-in VO's parallel kernels, the denoiser) is chosen here too, before numba's
first parallel kernel starts its pool: :func:`numba_module` tries GNU OpenMP (Debian's ``libgomp1``), then
TBB (``libtbb12``), then numba's own ``workqueue`` (numba's default order is TBB first; OpenMP ran the VO fastest
here), with ``OMP_WAIT_POLICY=PASSIVE`` unless set (spinning threads made the VO 3-4x slower than one thread on
cores that another process used). On ``workqueue`` the VO's kernels run on one thread (:func:`numba_threads`): it was slower than one thread
on the VO, and it cannot take launches from two threads at once. ``NUMBA_THREADING_LAYER`` or
``NUMBA_THREADING_LAYER_PRIORITY`` set by the user is kept. GNU OpenMP is not fork-safe: a process forked after
the pool started (``multiprocessing``'s default start method on Linux) runs the serial compilation of every
:func:`parallel_kernel` instead.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys
import warnings
from dataclasses import dataclass, field

from bslam.errors import BackendError

__all__ = ["BackendInfo", "detect", "select_variant", "mitsuba", "VARIANTS", "LLVM_SONAMES", "is_jit_variant",
           "register_plugin", "set_thread_count", "numba_module", "numba_threads", "NUMBA_LAYER_PRIORITY", "parallel_kernel",
           "forked_after_openmp"]

VARIANTS = ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")
LLVM_SONAMES = ("libLLVM-19.so", "libLLVM-18.so", "libLLVM-17.so", "libLLVM-16.so")
_HOW_TO_FAST = (
    "install libLLVM >= 16 for the fast CPU variant: on Debian `sudo apt-get install libllvm19` "
    "(or set DRJIT_LIBLLVM_PATH to a libLLVM-16+ shared library)"
)


@dataclass
class BackendInfo:
    """What :func:`detect` found and which variant it chose, with the reasons."""

    variant: str
    reason: str
    llvm_path: str | None = None
    llvm_version: tuple[int, int, int] | None = None
    cuda_devices: int = 0
    cuda_reason: str = ""
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = [
            f"variant: {self.variant} ({self.reason})",
            f"libLLVM: {self.llvm_path or 'not found'}"
            + (f" (version {'.'.join(map(str, self.llvm_version))})" if self.llvm_version else ""),
            f"CUDA devices: {self.cuda_devices} ({self.cuda_reason})",
        ]
        out += [f"note: {n}" for n in self.notes]
        return out


def _llvm_version(path: str) -> tuple[int, int, int] | None:
    """Load ``path`` and ask ``LLVMGetVersion``; ``None`` if it cannot be loaded or is older than 16."""
    try:
        lib = ctypes.CDLL(path)
    except OSError:
        return None
    try:
        fn = lib.LLVMGetVersion
    except AttributeError:
        return None  # LLVMGetVersion exists from LLVM 16 on
    major, minor, patch = ctypes.c_uint(), ctypes.c_uint(), ctypes.c_uint()
    fn(ctypes.byref(major), ctypes.byref(minor), ctypes.byref(patch))
    return (major.value, minor.value, patch.value)


def _find_llvm(notes: list[str]) -> tuple[str | None, tuple[int, int, int] | None]:
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env:
        v = _llvm_version(env)
        if v is None:
            notes.append(f"DRJIT_LIBLLVM_PATH={env} cannot be loaded or is older than LLVM 16")
            return None, None
        if v[0] < 16:
            notes.append(f"DRJIT_LIBLLVM_PATH={env} is LLVM {v[0]}; drjit needs >= 16")
            return None, None
        return env, v
    for name in LLVM_SONAMES:
        v = _llvm_version(name)
        if v is not None and v[0] >= 16:
            return name, v
    return None, None


def _cuda_devices() -> tuple[int, str]:
    if sys.platform == "darwin":
        return 0, "not on macOS"
    for name in ("libcuda.so.1", "libcuda.so", "nvcuda.dll"):
        try:
            lib = ctypes.CDLL(name)
            break
        except OSError:
            continue
    else:
        return 0, "no CUDA driver library (libcuda.so.1)"
    try:
        if lib.cuInit(0) != 0:
            return 0, "cuInit failed (driver present, no usable device)"
        n = ctypes.c_int(0)
        if lib.cuDeviceGetCount(ctypes.byref(n)) != 0:
            return 0, "cuDeviceGetCount failed"
        return n.value, "CUDA driver OK" if n.value else "driver present, 0 devices"
    except AttributeError:
        return 0, "CUDA driver library lacks cuInit"


_CHOSEN: BackendInfo | None = None


def detect(force: str | None = None) -> BackendInfo:
    """Find what is available and choose a variant (does not import mitsuba)."""
    notes: list[str] = []
    force = force or os.environ.get("BSLAM_VARIANT") or None
    llvm_path, llvm_ver = _find_llvm(notes)
    ncuda, cuda_reason = _cuda_devices()
    if force is not None:
        if force not in VARIANTS:
            raise BackendError(f"unknown Mitsuba variant {force!r}; choose one of {', '.join(VARIANTS)}")
        if force == "cuda_ad_rgb" and ncuda == 0:
            raise BackendError(f"variant cuda_ad_rgb forced but no CUDA device works ({cuda_reason})")
        if force == "llvm_ad_rgb" and llvm_path is None:
            raise BackendError(f"variant llvm_ad_rgb forced but no libLLVM >= 16 was found; {_HOW_TO_FAST}")
        return BackendInfo(force, "forced (BSLAM_VARIANT or argument)", llvm_path, llvm_ver, ncuda, cuda_reason, notes)
    if ncuda > 0:
        return BackendInfo("cuda_ad_rgb", f"{ncuda} CUDA device(s) found", llvm_path, llvm_ver, ncuda, cuda_reason, notes)
    if llvm_path is not None:
        return BackendInfo("llvm_ad_rgb", f"no CUDA device; libLLVM {llvm_ver[0]} found", llvm_path, llvm_ver,
                           ncuda, cuda_reason, notes)
    notes.append("scalar_rgb is 2.5-5x slower; " + _HOW_TO_FAST)
    return BackendInfo("scalar_rgb", "no CUDA device and no libLLVM >= 16", None, None, ncuda, cuda_reason, notes)


def select_variant(force: str | None = None) -> BackendInfo:
    """Choose the variant once per process, set ``DRJIT_LIBLLVM_PATH`` and ``mi.set_variant``.

    Calling again with a different ``force`` after mitsuba was configured raises :class:`BackendError`.
    """
    global _CHOSEN
    if _CHOSEN is not None:
        if force and force != _CHOSEN.variant:
            raise BackendError(f"Mitsuba variant already set to {_CHOSEN.variant}; cannot switch to {force} "
                               "in the same process")
        return _CHOSEN
    info = detect(force)
    if "drjit" in sys.modules and info.variant == "llvm_ad_rgb" and not os.environ.get("DRJIT_LIBLLVM_PATH"):
        info.notes.append("drjit was imported before bslam chose libLLVM; the LLVM backend may use another library")
    if info.llvm_path and not os.environ.get("DRJIT_LIBLLVM_PATH"):
        os.environ["DRJIT_LIBLLVM_PATH"] = info.llvm_path
    try:
        import mitsuba as mi
    except ImportError as e:  # pragma: no cover - mitsuba is a hard dependency
        raise BackendError(f"cannot import mitsuba: {e}") from e
    try:
        mi.set_variant(info.variant)
    except Exception as e:
        raise BackendError(f"mitsuba refused variant {info.variant}: {e}") from e
    if info.variant == "scalar_rgb" and not force:
        warnings.warn("bslam: using Mitsuba's slow scalar_rgb variant; " + _HOW_TO_FAST, RuntimeWarning, stacklevel=2)
    _CHOSEN = info
    return info


def mitsuba(force: str | None = None):
    """Return the ``mitsuba`` module with bslam's variant selected."""
    select_variant(force)
    import mitsuba as mi

    return mi


def is_jit_variant(variant: str) -> bool:
    """True for the llvm/cuda variants (which trace Python plugins into kernels; scalar ones call them per ray)."""
    return variant.startswith(("llvm_", "cuda_"))


def set_thread_count(n: int) -> None:
    """Use ``n`` threads in Dr.Jit's pool (renders, CPU kernels); by default it uses every core, so processes
    that share a machine (a study's workers) each take their share instead."""
    import drjit as dr

    n = max(1, int(n))
    if dr.thread_count() != n:
        dr.set_thread_count(n)


#: numba threading layers in the order bslam tries them (see the module docstring)
NUMBA_LAYER_PRIORITY = ("omp", "tbb", "workqueue")


def numba_module():
    """numba, with :data:`NUMBA_LAYER_PRIORITY` as its threading-layer order unless the user chose one
    (``NUMBA_THREADING_LAYER``, ``NUMBA_THREADING_LAYER_PRIORITY``). The order counts only until numba's first
    parallel kernel starts its pool; import numba through this wherever a kernel is ``parallel=True``."""
    user = bool(os.environ.get("NUMBA_THREADING_LAYER_PRIORITY", "").strip()) or \
        os.environ.get("NUMBA_THREADING_LAYER", "default").strip().lower() not in ("", "default")
    if not user:  # the environment too: numba re-reads its configuration from it when the environment changes
        os.environ["NUMBA_THREADING_LAYER_PRIORITY"] = " ".join(NUMBA_LAYER_PRIORITY)
    # GNU OpenMP's threads spin at every barrier by default: on cores another process uses, that made the VO 3-4x
    # slower than on one thread; passive threads sleep (read by libgomp when numba's pool loads it)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import numba

    if not user:
        numba.config.THREADING_LAYER_PRIORITY = list(NUMBA_LAYER_PRIORITY)
    return numba


_PROBE = None
#: (pid, layer) of the process that started numba's pool here; a child forked after that sees its parent's pid
_POOL = None


def _before_fork() -> None:
    """``os.fork`` hook: note a numba pool someone else started (the user's own parallel code) before the fork, so
    the child knows it cannot use it."""
    global _POOL
    if _POOL is None and "numba" in sys.modules:
        try:
            from numba.np.ufunc import parallel as _par

            if getattr(_par, "_is_initialized", False):
                _POOL = (os.getpid(), str(_par.threading_layer()))
        except Exception:  # noqa: BLE001 - a fork must never fail because of this note
            pass


os.register_at_fork(before=_before_fork)


def forked_after_openmp() -> bool:
    """Whether this process was forked from one whose numba pool runs on GNU OpenMP: libgomp is not fork-safe (numba
    ends such a child at its first parallel kernel: "fork() called from a process already using GNU OpenMP"), so the
    kernels of :func:`parallel_kernel` run their serial compilation there."""
    return _POOL is not None and _POOL[1] == "omp" and _POOL[0] != os.getpid()


def parallel_kernel(**njit_options):
    """Decorator: compile a kernel written with ``prange`` twice, ``parallel=True`` and serial (``prange`` is ``range``
    there; the kernels sum in a fixed order, so both give the same bits), and call the serial one in a process
    forked after numba's OpenMP pool started (:func:`forked_after_openmp`), the parallel one elsewhere. The returned
    function keeps ``py_func``, ``parallel`` and ``serial``."""

    def wrap(func):
        nb = numba_module()
        par = nb.njit(parallel=True, **njit_options)(func)
        # not cached: numba's cache keys a function by its name and signature, not by parallel=..., so the two would
        # load each other's code; the serial one compiles on its first call (in a forked child, or a test)
        ser = nb.njit(**{k: v for k, v in njit_options.items() if k != "cache"})(func)

        def kernel(*args):
            if _POOL is None:
                numba_threads(nb.get_num_threads())  # start the pool here: its pid and layer decide the forks
            return (ser if forked_after_openmp() else par)(*args)

        kernel.__name__, kernel.__qualname__, kernel.__doc__ = func.__name__, func.__qualname__, func.__doc__
        kernel.__module__ = func.__module__
        kernel.py_func, kernel.parallel, kernel.serial = func, par, ser
        return kernel

    return wrap


def _probe_parallel(nb) -> None:
    """Run the smallest parallel kernel once: its first call starts numba's pool and fixes the threading layer."""
    global _PROBE
    if _PROBE is None:
        @nb.njit(parallel=True)
        def _probe(n):
            s = 0
            for i in nb.prange(n):
                s += i
            return s

        _PROBE = _probe
    _PROBE(2)


def numba_threads(requested: int | None = None) -> tuple[int, str]:
    """Start numba's thread pool (once per process) and set how many of its threads the calling thread's parallel
    kernels use; returns ``(threads, layer)``.

    ``requested`` threads, else ``OMP_NUM_THREADS`` where it is a positive integer (a study worker's share of the
    cores: :func:`bslam.study.executors._worker_init`, or Ray's ``num_cpus``), else the whole pool
    (``NUMBA_NUM_THREADS``, by default the machine's cores); never more than the pool holds, and 1 on numba's
    ``workqueue`` layer (see the module docstring).
    """
    global _POOL
    nb = numba_module()
    if forked_after_openmp():  # the parent's OpenMP pool cannot serve a forked child: serial kernels, one thread
        return 1, "omp"
    try:  # starts the pool without compiling anything (numba's own step before a parallel kernel's first launch)
        from numba.np.ufunc.parallel import _launch_threads

        _launch_threads()
    except ImportError:  # a numba without it: the smallest parallel kernel does the same
        _probe_parallel(nb)
    layer = str(nb.threading_layer())
    if _POOL is None:
        _POOL = (os.getpid(), layer)
    n = int(nb.config.NUMBA_NUM_THREADS)
    if requested is not None:
        n = min(n, max(1, int(requested)))
    else:
        env = os.environ.get("OMP_NUM_THREADS", "").strip()
        if env.isdigit() and int(env) > 0:
            n = min(n, int(env))
    if layer == "workqueue":
        n = 1
    nb.set_num_threads(n)
    return n, layer


_PLUGINS: dict = {}


def register_plugin(kind: str, name: str, make_class) -> None:
    """Register a Python Mitsuba plugin once per variant.

    ``kind`` is ``'integrator'``, ``'texture'`` or ``'bsdf'`` (``mi.register_<kind>``); ``make_class(mi)`` builds the
    plugin class for the current variant (Mitsuba's base classes exist only once a variant is set).
    JIT variants only: raises :class:`bslam.errors.BackendError` on a scalar variant.
    """
    mi = mitsuba()
    variant = mi.variant()
    if (kind, name, variant) in _PLUGINS:
        return
    if not is_jit_variant(variant):
        raise BackendError(f"the {name} {kind} needs a JIT variant (llvm_*/cuda_*), not {variant}")
    cls = make_class(mi)
    getattr(mi, f"register_{kind}")(name, lambda props: cls(props))
    _PLUGINS[(kind, name, variant)] = cls


def doctor_report() -> str:
    """Human-readable report for ``bslam doctor`` (imports mitsuba in this process)."""
    lines = [f"Python: {platform.python_version()} ({sys.executable})", f"platform: {platform.platform()}"]
    try:
        info = select_variant()
    except BackendError as e:
        lines.append(f"backend: ERROR {e}")
        return "\n".join(lines)
    import drjit as dr
    import mitsuba as mi

    lines.append(f"mitsuba: {mi.__version__}, drjit: {dr.__version__}")
    lines += info.lines()
    lines.append(f"DRJIT_LIBLLVM_PATH={os.environ.get('DRJIT_LIBLLVM_PATH', '')}")
    lines.append(f"kernel cache: {os.environ.get('DRJIT_CACHE_DIR', os.path.expanduser('~/.drjit'))}")
    try:
        n, layer = numba_threads()
        nb = numba_module()
        lines.append(f"numba: {nb.__version__}, threading layer {layer} (tried in the order "
                     f"{' '.join(nb.config.THREADING_LAYER_PRIORITY)}), the built-in VO's kernels on {n} of "
                     f"{nb.config.NUMBA_NUM_THREADS} threads" + ("" if layer != "workqueue" else
                                                                  " (install libgomp1 for OpenMP)"))
    except Exception as e:  # noqa: BLE001 - report anything
        lines.append(f"numba: ERROR {e}")
    for mod in ("numpy", "scipy", "cv2", "trimesh", "filterpy", "rerun"):
        try:
            m = __import__(mod)
            lines.append(f"{mod}: {getattr(m, '__version__', '?')}")
        except Exception as e:  # noqa: BLE001 - report anything
            lines.append(f"{mod}: MISSING ({e})")
    return "\n".join(lines)
