"""Frames' error against a reference render, split by the reference's image gradient:
``python benchmarks/frame_noise.py REF NAME=DIR [NAME=DIR ...] [--frames N] [--step S]``.

``REF`` and every ``DIR`` are sequence folders of the same poses (``frames/NNNNNN.png``, 8-bit grey or colour, read as
grey), ``REF`` rendered with many more samples (e.g. 64 spp). For each named folder it prints the RMS of
``frame - reference`` in grey levels and the share of pixels more than 30 grey levels off (per mille), in three
regions of each reference frame: *flat* (Sobel gradient magnitude at or below its 60th percentile), *mid* (60th-90th)
and *edge* (the strongest 10 %, where a direct VO such as upstream DSO picks most of its points); then the share of all
pixels more than 20, 40 and 60 grey levels off. The reference's own noise adds to every figure alike, so compare
settings with each other (16 spp against a fast setting), not with zero.

Why (issue 29): upstream DSO's accuracy on downtown_loop follows the *tails* of the frames' error, not its RMS: at the
same whole-frame RMS as 16-spp frames, the matched sampling noise (``--noise-spp``) has about ten times as many pixels
more than 40 grey levels off, and the guided filter leaves 4-spp coverage noise on the edges (README, "Rendering").
This table tells that in seconds, where the VO runs take minutes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REGIONS = ("flat", "mid", "edge")
#: grey levels of the per-region tail share and of the whole-frame tails
REGION_TAIL = 30.0
TAILS = (20.0, 40.0, 60.0)


def gradient_regions(ref: np.ndarray) -> dict:
    """Masks of :data:`REGIONS` of one ``(H, W)`` grey reference frame: Sobel gradient magnitude (per pixel, in grey
    levels per pixel) at or below its 60th percentile, in the 60th-90th, above the 90th."""
    import cv2

    r = np.asarray(ref, dtype=np.float64)
    gm = np.hypot(cv2.Sobel(r, cv2.CV_64F, 1, 0, ksize=3) / 8.0, cv2.Sobel(r, cv2.CV_64F, 0, 1, ksize=3) / 8.0)
    p60, p90 = np.percentile(gm, [60.0, 90.0])
    return {"flat": gm <= p60, "mid": (gm > p60) & (gm <= p90), "edge": gm > p90}


def noise_table(refs, frames) -> dict:
    """Error statistics of ``frames`` against ``refs`` (two equal-length sequences of ``(H, W)`` grey frames).

    Returns ``{"flat"|"mid"|"edge": (rms, share > REGION_TAIL), "all": (rms, {tail: share > tail})}``; shares are
    fractions (not per mille), RMS in grey levels.
    """
    refs, frames = list(refs), list(frames)
    if len(refs) != len(frames) or not refs:
        raise ValueError(f"noise_table: {len(refs)} reference frames and {len(frames)} frames")
    acc = {k: [] for k in REGIONS}
    every = []
    for r, f in zip(refs, frames):
        r = np.asarray(r, dtype=np.float64)
        f = np.asarray(f, dtype=np.float64)
        if r.shape != f.shape or r.ndim != 2:
            raise ValueError(f"noise_table: frame shape {f.shape} against reference {r.shape} (both (H, W))")
        e = f - r
        for k, m in gradient_regions(r).items():
            acc[k].append(e[m])
        every.append(e.ravel())
    out = {}
    for k in REGIONS:
        e = np.concatenate(acc[k])
        out[k] = (float(np.sqrt(np.mean(e ** 2))), float(np.mean(np.abs(e) > REGION_TAIL)))
    e = np.concatenate(every)
    out["all"] = (float(np.sqrt(np.mean(e ** 2))), {t: float(np.mean(np.abs(e) > t)) for t in TAILS})
    return out


def _read_grey(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise SystemExit(f"frame_noise: cannot read {path}")
    return img


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reference", help="sequence folder of the reference render (frames/NNNNNN.png)")
    ap.add_argument("settings", nargs="+", metavar="NAME=DIR", help="sequence folders of the same poses")
    ap.add_argument("--frames", type=int, default=20, help="frames compared, from the first (default 20)")
    ap.add_argument("--step", type=int, default=2, help="every S-th of them (default 2)")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.step < 1:
        ap.error(f"--frames and --step must be >= 1, got {args.frames}, {args.step}")
    named = []
    for s in args.settings:
        name, sep, d = s.partition("=")
        if not sep or not name or not d:
            ap.error(f"settings are NAME=DIR, got {s!r}")
        named.append((name, Path(d)))
    ref_dir = Path(args.reference)
    ref_files = sorted((ref_dir / "frames").glob("*.png"))[: args.frames: args.step]
    if not ref_files:
        ap.error(f"no frames/*.png in {ref_dir}")
    for name, d in named:
        missing = [f.name for f in ref_files if not (d / "frames" / f.name).exists()]
        if missing:
            ap.error(f"{name}: {d / 'frames'} lacks {len(missing)} of the compared frames (first {missing[0]})")
    refs = [_read_grey(f) for f in ref_files]
    print(f"error against {ref_dir} over {len(ref_files)} frames (grey levels; tails per mille of the pixels)")
    hdr = (f"{'setting':<16}" + "".join(f" {k + ' rms':>9} {'>' + format(REGION_TAIL, 'g'):>6}" for k in REGIONS)
           + f" {'all rms':>8}" + "".join(f" {'>' + format(t, 'g'):>6}" for t in TAILS))
    print(hdr)
    print("-" * len(hdr))
    for name, d in named:
        t = noise_table(refs, [_read_grey(d / "frames" / f.name) for f in ref_files])
        cells = "".join(f" {t[k][0]:9.2f} {1e3 * t[k][1]:6.2f}" for k in REGIONS)
        tails = "".join(f" {1e3 * t['all'][1][x]:6.2f}" for x in TAILS)
        print(f"{name:<16}{cells} {t['all'][0]:8.2f}{tails}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
