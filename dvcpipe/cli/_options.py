"""Options shared by the subcommands that fan work out (`dvcpipe.batch.run_tasks`)."""

from __future__ import annotations

import argparse

from dvcpipe.errors import InputError
from dvcpipe.io import parse_channel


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


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def triple(values: list[int] | None, flag: str) -> int | tuple[int, int, int] | None:
    """One value or three (z, y, x) of a repeated option, as the API takes them."""
    if values is None:
        return None
    if len(values) not in (1, 3):
        raise InputError(f"{flag} takes one value or three (z y x), got {len(values)}")
    return values[0] if len(values) == 1 else tuple(values)


def channel(text: str) -> int | str:
    """argparse type: a channel index or a channel name (`dvcpipe.io.parse_channel`)."""
    try:
        return parse_channel(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default only where there is one to show (not None or False)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default is None or action.default is False \
                or action.default is argparse.SUPPRESS:
            return action.help or ""
        return super()._get_help_string(action)
