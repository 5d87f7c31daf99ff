"""Random streams named under the master seed (bslam.seeding)."""

from __future__ import annotations

import numpy as np
import pytest

from bslam.errors import InputError
from bslam.seeding import stream_rng, stream_seed, stream_seed_sequence


def test_same_seed_and_stream_same_bytes_other_streams_independent():
    a = stream_rng(7, "imu0").standard_normal(100_000)
    b = stream_rng(7, "imu0").standard_normal(100_000)
    np.testing.assert_array_equal(a, b)
    for other in (stream_rng(7, "imu1"), stream_rng(8, "imu0"), stream_rng(7, "gnss"), np.random.default_rng(7)):
        c = other.standard_normal(100_000)
        assert abs(np.corrcoef(a, c)[0, 1]) < 0.02  # 6 sigma of independent draws is 0.019
    assert stream_seed(7, "imu0") != stream_seed(7, "imu1")


def test_legacy_streams_keep_their_numeric_paths():
    # the experiment's GNSS, Monte Carlo and synthetic-VO seeds are those before names (published numbers stay)
    for name, i in (("gnss", 1), ("montecarlo", 2), ("vo", 3)):
        assert stream_seed(0, name) == int(np.random.SeedSequence([0, i]).generate_state(1)[0])
    # the IMU's stream is new: not the old [seed, 4]
    assert stream_seed(0, "imu0") != int(np.random.SeedSequence([0, 4]).generate_state(1)[0])
    with pytest.raises(InputError):
        stream_seed_sequence(-1, "imu0")
    with pytest.raises(InputError):
        stream_seed_sequence(0, "")
