"""Random streams: every stream's generator comes from the master seed and the stream's name.

``stream_rng(seed, "imu0")`` is a :class:`numpy.random.Generator` seeded by
``SeedSequence([seed, w0, w1, w2, w3])`` where ``w0..w3`` are the first 16 bytes of ``sha256(name)`` as
little-endian uint32 words. Same seed and name, same bytes; different names, independent streams
(SeedSequence hashes the whole entropy). The streams an experiment had before names were used keep their
numeric paths (``[seed, id]``: ``gnss`` 1, ``montecarlo`` 2, ``vo`` 3), so published results reproduce.
"""

from __future__ import annotations

import hashlib

import numpy as np

from bslam.errors import InputError

__all__ = ["LEGACY_STREAMS", "stream_seed_sequence", "stream_seed", "stream_rng"]

#: Streams whose seed path is a number (as before names): name -> id.
LEGACY_STREAMS = {"gnss": 1, "montecarlo": 2, "vo": 3}


def stream_seed_sequence(seed: int, name: str) -> np.random.SeedSequence:
    """The :class:`numpy.random.SeedSequence` of stream ``name`` under the master ``seed`` (>= 0)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise InputError(f"seed must be an integer >= 0, got {seed!r}")
    if not isinstance(name, str) or not name:
        raise InputError(f"a random stream needs a non-empty name, got {name!r}")
    if name in LEGACY_STREAMS:
        return np.random.SeedSequence([int(seed), LEGACY_STREAMS[name]])
    words = np.frombuffer(hashlib.sha256(name.encode("utf-8")).digest()[:16], dtype="<u4")
    return np.random.SeedSequence([int(seed), *(int(w) for w in words)])


def stream_seed(seed: int, name: str) -> int:
    """A 32-bit seed of stream ``name`` (for files and manifests that record one integer)."""
    return int(stream_seed_sequence(seed, name).generate_state(1)[0])


def stream_rng(seed: int, name: str) -> np.random.Generator:
    """The generator of stream ``name`` under the master ``seed``."""
    return np.random.default_rng(stream_seed_sequence(seed, name))
