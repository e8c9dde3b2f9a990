"""The `dvcpipe` command: a thin shell over the Python API.

Each subcommand lives in its own module with ``add_parser(subparsers)`` and ``run(args) -> int``.
Bad input (`InputError`) prints one line on stderr and exits with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from dvcpipe import __version__
from dvcpipe.errors import InputError

__all__ = ["main"]

# Subcommand modules, in the order `dvcpipe --help` lists them.
_COMMANDS = ("correlate", "decay", "run", "demo", "simulate", "view")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dvcpipe",
        description="Displacement fields around cells in fibrous gels: digital volume "
        "correlation, decay fits, and fibre-network models.",
    )
    parser.add_argument("--version", action="version", version=f"dvcpipe {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMANDS:
        module = importlib.import_module(f"dvcpipe.cli.{name}")
        p = module.add_parser(sub)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `dvcpipe` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except InputError as exc:
        print(f"dvcpipe {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dvcpipe {args.command}: interrupted; finished results are kept",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
