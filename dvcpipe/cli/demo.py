"""`dvcpipe demo`: a synthetic experiment from stacks to decay fit, with the truth beside it."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import pandas as pd

from dvcpipe.atomic import atomic_path, check_output_dir, check_outputs_free
from dvcpipe.cli import COMMANDS
from dvcpipe.cli._options import HelpFormatter, add_batch_options
from dvcpipe.pipelines import run_pipeline
from dvcpipe.pipelines.config import to_toml
from dvcpipe.synthetic import demo_sections, write_series

HELP = COMMANDS["demo"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``demo`` subcommand to `sub` and return its parser."""
    p = sub.add_parser(
        "demo", help=HELP,
        description="Write a synthetic confocal time series (4 stacks, 48x128x128 voxels of "
        "2x1x1 µm: a cell contracting with u = u0 (a/r)^0.5, u0 growing over 3 time points, "
        "in a fibre network; plus a repeat scan of the reference) and the experiment.toml "
        "that analyses it, run that pipeline, and print the recovered decay power n next to "
        "the truth. Figures: results/field.png and results/decay/decay.png.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("out/demo"), metavar="DIR",
                   help="where the stacks, experiment.toml and results/ go")
    p.add_argument("--seed", type=int, default=0, help="seed of the fibre network and noise")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier demo in DIR")
    add_batch_options(p, "the time points")
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``dvcpipe demo`` with parsed `args`; return the exit status."""
    out = args.out
    check_output_dir(out)
    check_outputs_free([out / "experiment.toml", out / "results"], args.overwrite)
    start = time.perf_counter()
    print(f"writing the synthetic series to {out} ...")
    truth = write_series(out, seed=args.seed)
    with atomic_path(out / "experiment.toml") as tmp:
        tmp.write_text(to_toml(demo_sections(truth), comment=(
            "Synthetic experiment written by `dvcpipe demo`; truth in truth.json.\n"
            "Every setting is the default: only the files and channels are given.\n"
            "Run it with: dvcpipe run experiment.toml --out results")))
    summary = run_pipeline(out / "experiment.toml", out / "results",
                           overwrite=args.overwrite, scheduler=args.scheduler,
                           workers=args.workers, progress=not args.no_progress)
    fit = pd.read_csv(out / "results" / "decay" / "fits.csv").iloc[0]
    noise = summary["noise"]
    print()
    print(f"decay power n:  truth {truth['n']:.3f}   recovered {fit['n']:.3f} "
          f"± {fit['n_stderr']:.3f} (95% CI {fit['n_ci_low']:.3f} .. {fit['n_ci_high']:.3f})")
    print(f"noise floor:    {noise['sd_um']:.4f} µm on the averaged u(r) "
          f"({noise['method']}; {noise['point_sd_um']:.4f} µm per grid point)")
    if not summary["dvc_all_converged"]:
        print("WARNING: some correlations did not converge (see results/summary.json)")
    print(f"figures:        {out / 'results' / 'field.png'}, "
          f"{out / 'results' / 'decay' / 'decay.png'}")
    print(f"re-run:         dvcpipe run {out / 'experiment.toml'} --out {out / 'results'} "
          f"--overwrite")
    print(f"done in {time.perf_counter() - start:.0f} s")
    return 0
