"""``dvcpipe simulate FILE.toml --out DIR``: run a network-model sweep (pipeline kind
``simulate``), locally or on a dask.distributed scheduler; finished runs are kept and a rerun
resumes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dvcpipe.cli._options import add_batch_options

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "simulate",
        help="run a fibre-network model sweep (e.g. pipelines/fig3_circle.toml)",
        description="Run every combination of a scene's swept parameters, store each run as "
        "it finishes (DIR/runs/), and write runs.csv, summary.csv and the n-versus-parameter "
        "figure. A rerun skips finished runs.",
    )
    p.add_argument("pipeline", type=Path, help="TOML file with kind = \"simulate\"")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--overwrite", action="store_true",
                   help="recompute runs already stored in DIR")
    add_batch_options(p, "the model runs")
    return p


def run(args: argparse.Namespace) -> int:
    from dvcpipe.batch import BatchError
    from dvcpipe.errors import InputError
    from dvcpipe.pipelines import simulate
    from dvcpipe.pipelines.config import from_mapping, read_toml

    data = read_toml(args.pipeline)
    if data.get("kind") != "simulate":
        raise InputError(f"{args.pipeline}: kind must be \"simulate\", got {data.get('kind')!r}")
    config = from_mapping(simulate.Config, data)
    try:
        summary = simulate.run(config, args.out, overwrite=args.overwrite,
                               scheduler=args.scheduler, workers=args.workers,
                               progress=not args.no_progress)
    except BatchError as exc:
        print(f"dvcpipe simulate: {exc}")
        return 1
    print(json.dumps(summary, indent=1))
    return 0 if summary["unconverged"] == 0 else 1
