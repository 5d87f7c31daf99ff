"""The built-in VO's work beside its main thread (issue 27's speed): the depth-filter update of a tracked frame on a
second thread while the next frame is tracked, and frames read ahead. Both must leave every number as it was."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from bslam.camera import Camera
from bslam.dso.builtin import DSO, DSOSettings, prefetched, run_frames
from bslam.dso.builtin import synthetic as S
from bslam.dso.builtin.window import Window
from bslam.geometry import make_pose, rotation_from_rotvec


@pytest.fixture(scope="module")
def clip():
    """36 frames of the synthetic street, turning gently: several keyframes, candidates traced in every frame."""
    world = S.street_world(np.random.default_rng(7))
    cam = Camera.from_fov(256, 192, 70.0)
    n = 36
    T = np.array([make_pose(rotation_from_rotvec([0.0, 0.06 * np.sin(k / 15.0), 0.0]),
                            [0.3 * np.sin(k / 20.0), 0.0, 0.08 * k]) for k in range(n)])
    imgs = S.render_sequence_arrays(cam, T, world, noise_sigma=1.0, rng=np.random.default_rng(11))
    return cam, imgs, np.arange(n) / 25.0


def _run(clip, overlap: bool):
    cam, imgs, t_s = clip
    dso = DSO(cam, DSOSettings(n_points=600, candidates_per_kf=600), overlap_tracing=overlap)
    for k, img in enumerate(imgs):
        dso.track(img, float(t_s[k]))
    return dso, dso.result()


def _slow_traces(monkeypatch, delay_s=0.004):
    """Every depth-filter update sleeps first and records its thread: a step that read the candidates before the
    update it needs had finished would then read them before the update, and change the result."""
    threads = []
    orig = Window.trace_candidates

    def slow(self, frame, settings=None):
        threads.append(threading.current_thread().name)
        time.sleep(delay_s)
        return orig(self, frame, settings)

    monkeypatch.setattr(Window, "trace_candidates", slow)
    orig_add = Window.add_candidates

    def slow_add(self, *args, **kwargs):  # a new keyframe's candidates: chosen on the tracing thread too
        added.append(threading.current_thread().name)
        time.sleep(delay_s)
        return orig_add(self, *args, **kwargs)

    added = []
    monkeypatch.setattr(Window, "add_candidates", slow_add)
    return threads, added


def test_overlapped_depth_filter_updates_give_the_bits_of_one_thread(clip, monkeypatch):
    threads, added = _slow_traces(monkeypatch)
    _, serial = _run(clip, overlap=False)
    assert threads and all(t == threading.current_thread().name for t in threads + added)
    n_serial, n_added = len(threads), len(added)
    threads.clear()
    added.clear()
    dso, overlapped = _run(clip, overlap=True)
    on_tracer = [t for t in threads if t.startswith("bslam-dso-trace")]
    # most tracked frames are updated on the tracing thread; keyframes (and the bootstrap) on the caller's
    assert len(threads) == n_serial and len(on_tracer) >= n_serial // 2, (len(on_tracer), n_serial)
    # every keyframe after the first two gets its candidates there (the bootstrap's first one on the caller's)
    assert len(added) == n_added and sum(t.startswith("bslam-dso-trace") for t in added) >= n_added - 1
    assert overlapped.is_keyframe.sum() >= 3 and overlapped.tracked_fraction > 0.9
    np.testing.assert_array_equal(overlapped.status, serial.status)
    np.testing.assert_array_equal(overlapped.T_vo_cam, serial.T_vo_cam)
    assert overlapped.points_vo.keys() == serial.points_vo.keys()
    for k in serial.points_vo:
        np.testing.assert_array_equal(overlapped.points_vo[k], serial.points_vo[k])
    assert dso._trace_job is None  # result() waited for the last update


def test_an_error_in_a_background_update_reaches_the_caller(clip, monkeypatch):
    cam, imgs, t_s = clip
    orig = Window.trace_candidates

    def failing(self, frame, settings=None):
        if threading.current_thread().name.startswith("bslam-dso-trace"):
            raise RuntimeError("trace failed on the tracing thread")
        return orig(self, frame, settings)

    monkeypatch.setattr(Window, "trace_candidates", failing)
    dso = DSO(cam, DSOSettings(n_points=600, candidates_per_kf=600), overlap_tracing=True)
    with pytest.raises(RuntimeError, match="tracing thread"):
        for k, img in enumerate(imgs):
            dso.track(img, float(t_s[k]))
        dso.result()


def test_overlap_is_off_where_the_kernels_have_one_thread(clip):
    from bslam.backend import numba_module

    nb = numba_module()
    before = nb.get_num_threads()
    try:
        nb.set_num_threads(1)
        assert DSO(clip[0]).overlap_tracing is False
    finally:
        nb.set_num_threads(before)
    assert DSO(clip[0], overlap_tracing=True).overlap_tracing is True


def test_run_frames_through_the_reader_gives_the_same_poses(clip):
    cam, imgs, t_s = clip
    s = DSOSettings(n_points=600, candidates_per_kf=600)
    plain = run_frames(cam, iter(imgs), t_s, settings=s)
    ahead = run_frames(cam, prefetched(lambda k: imgs[k], len(imgs)), t_s, settings=s)
    np.testing.assert_array_equal(ahead.T_vo_cam, plain.T_vo_cam)


def test_prefetched_keeps_the_order_and_reads_on_another_thread():
    seen = []

    def load(k):
        seen.append(threading.current_thread().name)
        return k * 10

    assert list(prefetched(load, 7)) == [0, 10, 20, 30, 40, 50, 60]
    assert len(seen) == 7 and all(t.startswith("bslam-frame-reader") for t in seen)
    assert list(prefetched(load, 0)) == []
    with pytest.raises(ValueError, match="ahead"):
        next(prefetched(load, 3, ahead=0))


def test_prefetched_raises_a_bad_frame_at_its_turn_and_reads_no_further_than_asked():
    loads = []

    def load(k):
        loads.append(k)
        if k == 3:
            raise OSError(f"frame {k}: cannot read")
        return k

    it = prefetched(load, 10, ahead=2)
    got = [next(it), next(it), next(it)]
    assert got == [0, 1, 2]
    with pytest.raises(OSError, match="frame 3"):
        next(it)
    assert max(loads) <= 3 + 2  # at most `ahead` frames past the one that failed
    loads.clear()
    it = prefetched(load, 100, ahead=2)
    assert next(it) == 0
    it.close()  # a consumer that stops: the reader stops too
    time.sleep(0.05)
    assert max(loads) <= 2


def test_a_dso_forked_mid_update_says_so_instead_of_waiting_forever(clip, monkeypatch):
    """A child process forked while the tracing thread ran has neither the thread nor a whole update: the next step
    that needs the update raises a clear error (seen here by faking the child's process id)."""
    import os

    cam, imgs, t_s = clip
    dso = DSO(cam, DSOSettings(n_points=600, candidates_per_kf=600), overlap_tracing=True)
    k = 0
    while dso._trace_job is None:  # until an update runs on the tracing thread
        dso.track(imgs[k], float(t_s[k]))
        k += 1
    pid = os.getpid()
    monkeypatch.setattr(os, "getpid", lambda: pid + 1)
    with pytest.raises(RuntimeError, match="forked"):
        dso.result()
