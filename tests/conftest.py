"""Fixtures shared by several test files."""

import pytest


@pytest.fixture(scope="module")
def mi():
    """The mitsuba module with bslam's ``bslam_path`` integrator registered; skips on a scalar variant."""
    from bslam.backend import mitsuba

    m = mitsuba()
    if not m.variant().startswith(("llvm_", "cuda_")):
        pytest.skip("bslam_path needs a JIT variant")
    from bslam.render import integrator

    integrator.register()
    return m
