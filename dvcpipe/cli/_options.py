"""Options shared by the subcommands that fan work out (`dvcpipe.batch.run_tasks`)."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def add_batch_options(p: argparse.ArgumentParser, what: str = "the tasks") -> None:
    """Add ``--scheduler``, ``--workers`` (>= 1) and ``--no-progress``."""
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help=f"dask.distributed scheduler for {what}, e.g. tcp://host:8786; "
                   "without it, local processes")
    p.add_argument("--workers", type=positive_int, default=None, metavar="N",
                   help="local worker processes; without it, the usable CPUs; 1 runs in "
                   "this process")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
