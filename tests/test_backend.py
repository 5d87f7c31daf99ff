import json
import os
import subprocess
import sys

import pytest

from bslam import backend
from bslam.errors import BackendError


def test_detect_finds_llvm_or_explains():
    info = backend.detect()
    assert info.variant in backend.VARIANTS
    if info.variant == "llvm_ad_rgb":
        assert info.llvm_version is not None and info.llvm_version[0] >= 16
    if info.variant == "scalar_rgb":
        assert any("libllvm19" in n for n in info.notes)


def test_unknown_variant_rejected():
    with pytest.raises(BackendError, match="unknown Mitsuba variant"):
        backend.detect("gpu_magic")


def test_env_force_and_bad_llvm_path(tmp_path):
    code = (
        "import warnings; warnings.simplefilter('error');\n"
        "from bslam import backend\n"
        "info = backend.detect()\n"
        "print(info.variant, info.llvm_path, info.notes)\n"
    )
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=str(tmp_path / "libLLVM-99.so"))
    env.pop("BSLAM_VARIANT", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    # an unusable DRJIT_LIBLLVM_PATH is reported, never silently replaced
    assert "cannot be loaded" in out
    env = dict(os.environ, BSLAM_VARIANT="scalar_rgb")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.startswith("scalar_rgb")


def test_llvm15_never_selected():
    # libLLVM-15 lacks LLVMGetVersion: treated as too old even if present
    assert backend._llvm_version("libLLVM-15.so") is None


def test_doctor_cli_runs():
    out = subprocess.run([sys.executable, "-m", "bslam", "doctor"], capture_output=True, text=True, check=True).stdout
    assert "variant:" in out and "mitsuba: 3." in out and "Python:" in out


def _numba_threads_in_child(**env):
    """numba_threads() in a fresh process with the NUMBA_THREADING_LAYER* variables of ``env`` only."""
    e = {k: v for k, v in os.environ.items()
         if not k.startswith("NUMBA_THREADING_LAYER") and k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    e.update(env)
    code = ("import json, os, numba; from bslam.backend import numba_threads; n, layer = numba_threads(); "
            "print(json.dumps([n, layer, list(numba.config.THREADING_LAYER_PRIORITY), numba.config.NUMBA_NUM_THREADS, "
            "os.environ.get('OMP_WAIT_POLICY')]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_numba_threading_layer_order_and_workqueue_runs_on_one_thread():
    """bslam tries OpenMP (its threads passive), then TBB, then workqueue (numba's own order starts with TBB), and
    takes OpenMP where libgomp is installed; a layer or wait policy the user names is kept, and on workqueue the
    kernels run on one thread."""
    import ctypes

    n, layer, prio, pool, wait = _numba_threads_in_child()
    assert prio == ["omp", "tbb", "workqueue"] and wait == "PASSIVE"
    try:
        ctypes.CDLL("libgomp.so.1")
        assert layer == "omp"
    except OSError:
        assert layer in ("tbb", "workqueue")
    assert n == (1 if layer == "workqueue" else pool)
    n, layer, prio, pool, wait = _numba_threads_in_child(NUMBA_THREADING_LAYER="workqueue", OMP_WAIT_POLICY="ACTIVE")
    assert (n, layer, wait) == (1, "workqueue", "ACTIVE")
    n, layer, prio, pool, wait = _numba_threads_in_child(NUMBA_THREADING_LAYER_PRIORITY="workqueue tbb omp",
                                                         OMP_NUM_THREADS="1")
    assert prio == ["workqueue", "tbb", "omp"] and (n, layer) == (1, "workqueue")


def test_numba_probe_kernel_starts_the_pool_in_bslams_layer_order():
    """The fallback for a numba without its pool-starting function: the smallest parallel kernel starts the pool,
    in bslam's layer order too."""
    e = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_THREADING_LAYER")}
    code = ("import numba; from bslam.backend import _probe_parallel, numba_module; _probe_parallel(numba_module()); "
            "print(numba.threading_layer())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e, timeout=120)
    assert out.returncode == 0, out.stderr
    want = _numba_threads_in_child()[1]
    assert out.stdout.strip().splitlines()[-1] == want


_FORK_SCRIPT = r"""
import json, multiprocessing as mp
import numpy as np
from bslam.backend import forked_after_openmp, numba_module, numba_threads, parallel_kernel
nb = numba_module()

@parallel_kernel()
def twice(x):
    out = np.empty_like(x)
    for i in nb.prange(x.shape[0]):
        out[i] = 2.0 * x[i]
    return out

def child(k):
    return [bool(forked_after_openmp()), float(twice(np.arange(1000.0) + k).sum())]

@nb.njit(parallel=True)
def users_own(x):
    s = 0.0
    for i in nb.prange(x.shape[0]):
        s += x[i]
    return s

if __name__ == "__main__":
    import sys
    if sys.argv[1] == "user":  # the pool started by the user's own parallel code, not by a bslam kernel
        users_own(np.arange(10.0))
        layer = nb.threading_layer()
    else:
        layer = numba_threads()[1]
    parent = float(twice(np.arange(1000.0)).sum()) if sys.argv[1] == "bslam" else 999000.0
    with mp.get_context("fork").Pool(2) as pool:
        kids = pool.map(child, [0, 1], chunksize=1)
    print(json.dumps({"layer": layer, "parent": parent, "kids": kids}))
"""


def test_parallel_kernels_run_serially_in_a_child_forked_after_openmp(tmp_path):
    """GNU OpenMP is not fork-safe: numba ends a forked child at its first parallel kernel. A parallel_kernel in a
    child forked after the parent's pool started runs its serial compilation, with the same results."""
    script = tmp_path / "fork.py"
    script.write_text(_FORK_SCRIPT)
    for who in ("bslam", "user"):  # the parent's pool started by a bslam kernel, or by the user's own numba code
        out = subprocess.run([sys.executable, str(script), who], capture_output=True, text=True, timeout=300)
        assert out.returncode == 0 and "Terminating" not in out.stderr, (who, out.stderr)
        got = json.loads(out.stdout.strip().splitlines()[-1])
        assert got["parent"] == 999000.0
        assert [k[1] for k in got["kids"]] == [999000.0, 1001000.0]
        assert all(k[0] == (got["layer"] == "omp") for k in got["kids"]), who
