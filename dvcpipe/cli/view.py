"""`dvcpipe view`: open a correlate store in napari."""

from __future__ import annotations

import argparse
from pathlib import Path

from dvcpipe.cli import COMMANDS
from dvcpipe.cli._options import HelpFormatter
from dvcpipe.viewer import show_store

HELP = COMMANDS["view"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``view`` subcommand to `sub` and return its parser."""
    p = sub.add_parser(
        "view", help=HELP, description=HELP[0].upper() + HELP[1:] + ". Needs the napari "
        'extra: pip install "dvcpipe[napari]".',
        formatter_class=HelpFormatter,
    )
    p.add_argument("store", type=Path, metavar="STORE",
                   help="output of dvcpipe correlate (.zarr directory or .npz file)")
    p.add_argument("--vector-scale", type=float, default=None, metavar="F",
                   help="draw displacements F times their length (default: the 95th "
                   "percentile of |u| drawn one grid step long, rounded to 1, 2 or 5 x 10^k)")
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``dvcpipe view`` with parsed `args`; return the exit status."""
    show_store(args.store, vector_scale=args.vector_scale)
    # napari is an optional extra, imported only here: show_store has found it installed.
    import napari

    napari.run()
    return 0
