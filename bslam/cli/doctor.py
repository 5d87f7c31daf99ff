"""``bslam doctor``: what bslam found on this machine (Python, Mitsuba variant and why, libLLVM, GPU)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("doctor", help="print the Mitsuba variant bslam chooses and why, versions, libLLVM, GPU")
    p.add_argument("--variant", default=None, help="force a variant (cuda_ad_rgb, llvm_ad_rgb, scalar_rgb)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from bslam import backend

    if args.variant:
        backend.select_variant(args.variant)
    print(backend.doctor_report())
    return 0
