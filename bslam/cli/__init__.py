"""Command-line interface: argument parsing only; every command calls a public Python function.

Subcommands live one per module in this package; each module defines ``register(subparsers)``
that adds its parser and sets ``func`` (called with the parsed namespace, returns an exit code).
Modules are discovered automatically, so adding a command is adding a file.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from bslam._version import __version__
from bslam.errors import BslamError

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bslam",
        description="Simulate, run and evaluate visual odometry + GNSS fusion with perfect ground truth.",
    )
    parser.add_argument("--version", action="version", version=f"bslam {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"{__name__}.{info.name}")
        register = getattr(mod, "register", None)
        if register is not None:
            register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except BslamError as e:
        print(f"bslam {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # one that no bslam function turned into an OutputError: still name the path
        from bslam.fsutil import describe_os_error

        print(f"bslam {args.command}: error: {describe_os_error(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bslam {args.command}: interrupted (rerun the same command to resume)", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
