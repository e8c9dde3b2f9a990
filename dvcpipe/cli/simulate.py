"""``dvcpipe simulate FILE.toml --out DIR``: run a network-model sweep.

The sweep is a pipeline of kind ``simulate``, run locally or on a dask.distributed
scheduler; finished runs are kept and a rerun resumes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dvcpipe.batch import BatchError
from dvcpipe.cli import COMMANDS
from dvcpipe.cli._options import add_batch_options
from dvcpipe.errors import InputError
from dvcpipe.pipelines import load_pipeline, run_pipeline
from dvcpipe.pipelines.simulate import format_summary

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``simulate`` subcommand to `subparsers` and return its parser."""
    p = subparsers.add_parser(
        "simulate",
        help=COMMANDS["simulate"],
        description="Run every combination of a scene's swept parameters, store each run as "
        "it finishes (DIR/runs/), and write runs.csv, summary.csv and the n-versus-parameter "
        "figure. A rerun skips finished runs. The file is read as 'dvcpipe run' reads it "
        "(relative paths against its directory). --workers N runs N model runs at a time, "
        "each in its own worker process.",
    )
    p.add_argument("pipeline", type=Path, help="TOML file with kind = \"simulate\"")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--overwrite", action="store_true",
                   help="recompute runs already stored in DIR")
    add_batch_options(p, "the model runs")
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``dvcpipe simulate`` with parsed `args`; return the exit status."""
    module, config = load_pipeline(args.pipeline)
    if module.__name__ != "dvcpipe.pipelines.simulate":
        raise InputError(f"{args.pipeline}: kind must be \"simulate\", got {config.kind!r}; "
                         "run it with 'dvcpipe run'")
    try:
        summary = run_pipeline(config, args.out, overwrite=args.overwrite,
                               scheduler=args.scheduler, workers=args.workers,
                               progress=not args.no_progress)
    except BatchError as exc:
        print(f"dvcpipe simulate: {exc}")
        return 1
    print(format_summary(summary))
    return 0 if summary["unconverged"] == 0 else 1
