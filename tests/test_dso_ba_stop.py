"""The window optimisation ends at the first rejected trial step after an accepted one (``ba_stop_rejections``):
the rejected trials it skips are undone anyway, so where no later step would have been accepted nothing changes."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from bslam.camera import Camera
from bslam.dso.builtin import DSOSettings
from bslam.dso.builtin import synthetic as S
from bslam.dso.builtin.window import Points, Window
from bslam.errors import ConfigError
from bslam.geometry import make_pose, rotation_from_rotvec


@pytest.fixture(scope="module")
def window():
    """4 keyframes of the synthetic street, the first one's points at noisy depths, the others' poses off."""
    world = S.street_world(np.random.default_rng(7))
    cam = Camera.from_fov(160, 120, 70.0)
    poses = [make_pose(rotation_from_rotvec([0.0, 0.01 * k, 0.0]), [0.04 * k, 0.0, 0.3 * k]) for k in range(4)]
    win, z0 = S.keyframe_window(cam, world, DSOSettings(n_points=300), poses, fix_first=True)
    c = win.cand
    rho = 1.0 / z0[np.round(c.v).astype(int), np.round(c.u).astype(int)]
    rho *= 1.0 + 0.05 * np.random.default_rng(1).standard_normal(len(rho))
    win.points = Points(c.host, c.u, c.v, rho, c.vals, c.w, np.ones((len(c.u), 4), bool))
    for f in win.frames[1:]:
        f.T_cw = make_pose(rotation_from_rotvec([0.002, -0.003, 0.001]), [0.01, -0.005, 0.02]) @ f.T_cw
    return win


def _optimise(win0: Window, iters: int, **settings):
    """A copy of ``win0`` optimised with ``settings``; returns it and the optimisation's steps, 'A' (accepted) or
    'R' (rejected), read off its energy-only and full evaluations."""
    win = copy.deepcopy(win0)
    win.s = win.s.replace(**settings)
    calls = []
    orig = Window._accumulate

    def acc(self, pts, want_jac):
        calls.append("T" if want_jac else "F")
        return orig(self, pts, want_jac)

    Window._accumulate = acc
    try:
        win.optimize(iters)
    finally:
        Window._accumulate = orig
    seq = "".join(calls[2:])  # after the outlier pass and the first system: F per trial, T when it was accepted
    steps = seq.replace("FT", "A").replace("F", "R")
    return win, steps


def test_the_first_rejection_after_an_accepted_step_ends_the_optimisation_and_changes_nothing(window):
    full, steps_full = _optimise(window, 8, ba_stop_rejections=0)
    short, steps_short = _optimise(window, 8, ba_stop_rejections=1)
    assert len(steps_full) == 8
    i = steps_full.find("AR")
    assert i >= 0, f"the case needs an accepted step followed by a rejected one: {steps_full}"
    assert steps_short == steps_full[:i + 2]  # stopped at that rejection
    if "A" not in steps_full[i + 2:]:  # no later step accepted: the same window, bit for bit
        for a, b in zip(full.frames, short.frames):
            np.testing.assert_array_equal(a.T_cw, b.T_cw)
            assert (a.a, a.b) == (b.a, b.b)
        np.testing.assert_array_equal(full.points.rho, short.points.rho)
        assert full.last_ba == short.last_ba
    assert short.last_ba["E_end"] < short.last_ba["E_start"]


def test_two_rejections_in_a_row_end_it_with_ba_stop_rejections_2(window):
    _, steps_full = _optimise(window, 8, ba_stop_rejections=0)
    _, steps = _optimise(window, 8, ba_stop_rejections=2)
    i = steps_full.find("ARR")
    if i >= 0:
        assert steps == steps_full[:i + 3]
    else:
        assert steps_full.startswith(steps)


@pytest.mark.parametrize("field,value", [("ba_iters", 0), ("track_iters", 0), ("ba_iters", 2.5),
                                         ("ba_stop_rejections", -1), ("ba_stop_rejections", 1.5)])
def test_iteration_settings_are_checked(field, value):
    with pytest.raises(ConfigError, match=field):
        DSOSettings(**{field: value}).validate()
