"""bslam's version, in a module of its own: modules below the package facade (stage manifests, the renderer's
metadata, the CLI) read it without importing ``bslam/__init__.py``, whose functions import the runner and the
study (an import circle otherwise). Keep it equal to ``version`` in ``pyproject.toml``."""

__version__ = "0.1.0"
