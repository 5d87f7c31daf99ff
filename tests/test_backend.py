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
