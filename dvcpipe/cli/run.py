"""`dvcpipe run FILE.toml`: run a declarative pipeline (any kind) into an output directory."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dvcpipe.atomic import json_safe
from dvcpipe.cli import COMMANDS
from dvcpipe.cli._options import HelpFormatter, add_batch_options
from dvcpipe.pipelines import run_pipeline

HELP = COMMANDS["run"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``run`` subcommand to `sub` and return its parser."""
    p = sub.add_parser(
        "run", help=HELP, description="Run a TOML pipeline file. Its top-level 'kind' picks "
        "the pipeline; relative paths in it are relative to the file. The resolved "
        "configuration is written beside the outputs as config.resolved.json. --workers N "
        "runs N tasks (model runs, cells, time points) at a time, each in its own worker "
        "process.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("pipeline", type=Path, metavar="FILE.toml", help="pipeline file")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output directory; without it, results/<file name without .toml>")
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing outputs instead of refusing (or resuming)")
    add_batch_options(p, "the pipeline's runs")
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``dvcpipe run`` with parsed `args`; return the exit status."""
    out = args.out if args.out is not None else Path("results") / args.pipeline.stem
    summary = run_pipeline(args.pipeline, out, overwrite=args.overwrite,
                           scheduler=args.scheduler, workers=args.workers,
                           progress=not args.no_progress)
    print(json.dumps(json_safe(_brief(summary)), indent=2))
    print(f"outputs in {out}")
    return 0


def _brief(summary: dict) -> dict:
    """Top-level scalars of a summary (nested tables stay in the files)."""
    return {k: v for k, v in summary.items() if isinstance(v, str | int | float | bool)
            or v is None}
