"""`dvcpipe decay`: fit the decay of displacement with distance from each cell."""

from __future__ import annotations

import argparse
from pathlib import Path

from dvcpipe.errors import InputError

HELP = "fit u = A r^-n, the reference power and A r^-n + B r^n to each cell's u(r)"


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "decay", help=HELP, description=HELP[0].upper() + HELP[1:] + ".",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("input", type=Path, metavar="INPUT",
                   help="CSV table with columns cell, r_um, u_um")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output directory (fits.csv, summary.json, decay.png)")
    p.add_argument("--method", choices=("log", "weighted"), default="log",
                   help="least squares on ln u, or on u weighted by 1/noise SD")
    p.add_argument("--reference-power", type=float, default=2.0, metavar="M",
                   help="fixed power of the linear-elastic reference fit (2: 3D, 1: 2D)")
    p.add_argument("--r-min", type=float, default=None, metavar="UM",
                   help="fit only points with r >= this (µm)")
    p.add_argument("--r-max", type=float, default=None, metavar="UM",
                   help="fit only points with r <= this (µm)")
    p.add_argument("--noise-sd", type=float, default=0.04, metavar="UM",
                   help="measurement noise SD on u (µm): weights and the plotted band")
    p.add_argument("--bootstrap", type=int, default=1000, metavar="N",
                   help="bootstrap resamples for the 95%% interval of n")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    return p


def run(args: argparse.Namespace) -> int:
    from dvcpipe.pipelines.decay import Config, FitConfig
    from dvcpipe.pipelines.decay import run as run_decay

    for name in ("r_min", "r_max"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise InputError(f"--{name.replace('_', '-')} must be > 0 µm, got {value}")
    fit = FitConfig(method=args.method, reference_power=args.reference_power,
                    r_min=args.r_min, r_max=args.r_max, noise_sd=args.noise_sd,
                    n_boot=args.bootstrap, seed=args.seed)
    run_decay(Config(input=args.input, fit=fit), args.out, overwrite=args.overwrite)
    return 0
