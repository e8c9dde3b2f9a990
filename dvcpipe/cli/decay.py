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
                   help="CSV table with columns cell, r_um, u_um, or a correlate output "
                   "(.zarr directory or .npz) to sample u(r) from")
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
    _add_correlate_input(p)
    return p


def _add_correlate_input(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "correlate output as INPUT",
        "Sample |u| along radial paths from one cell's centre and average over paths and "
        "time points (dvcpipe.paths). Place the cell with exactly one of --centre, "
        "--cell-channel, --cell-mask.")
    g.add_argument("--centre", type=float, nargs=3, metavar=("Z", "Y", "X"),
                   help="cell centre, in --centre-units")
    g.add_argument("--centre-units", choices=("um", "voxel"), default="um",
                   help="units of --centre: µm from the centre of voxel (0,0,0), or voxels")
    g.add_argument("--cell-channel", type=Path, metavar="TIFF",
                   help="stack with the cell channel (its first time point is segmented)")
    g.add_argument("--cell-channel-index", type=int, metavar="C",
                   help="channel of --cell-channel holding the cell, if it has several")
    g.add_argument("--cell-mask", type=Path, metavar="FILE",
                   help="cell mask (.npy, .npz or TIFF, nonzero = cell) on the stack's voxels")
    g.add_argument("--paths", type=int, default=3, metavar="N",
                   help="number of paths chosen automatically through well-correlated matrix")
    g.add_argument("--direction", type=float, nargs=3, action="append",
                   metavar=("DZ", "DY", "DX"),
                   help="a path direction (repeat for several); replaces --paths")
    g.add_argument("--path-length", type=float, default=100.0, metavar="UM",
                   help="path length (µm)")
    g.add_argument("--path-step", type=float, default=None, metavar="UM",
                   help="sample spacing along a path (µm); default: the grid spacing")
    g.add_argument("--path-start", type=float, default=None, metavar="UM",
                   help="first sampled radius (µm); default: the cell radius, or one step")
    g.add_argument("--truncate-paths", action="store_true",
                   help="end paths at the grid's edge instead of failing")
    g.add_argument("--times", type=int, nargs="+", metavar="T",
                   help="time points to average (1 = first stack after the reference); "
                   "default: all")
    g.add_argument("--noise-from", choices=("roughness", "given"), default="roughness",
                   help="noise SD of the sampled u(r): estimated from the field's roughness, "
                   "or --noise-sd")


_CORRELATE_ONLY = ("centre", "cell_channel", "cell_channel_index", "cell_mask", "direction",
                   "path_step", "path_start", "times")


def _load_input(args: argparse.Namespace):
    """The u(r) table of a correlate output (None for a CSV, which the decay job reads).

    For a correlate output with ``--noise-from roughness`` the estimated noise SD replaces
    ``args.noise_sd``, so fit weights and the plotted band use it.
    """
    suffix = args.input.suffix.lower()
    if suffix not in (".zarr", ".npz"):
        used = [f"--{n.replace('_', '-')}" for n in _CORRELATE_ONLY
                if getattr(args, n) is not None]
        if used:
            raise InputError(f"{', '.join(used)} apply only to a correlate output "
                             f"(.zarr or .npz), not {args.input}")
        return None
    from dvcpipe.pipelines.experiment import profile_from_displacements

    table, noise = profile_from_displacements(
        args.input, centre=args.centre, centre_units=args.centre_units,
        cell_channel=args.cell_channel, cell_channel_index=args.cell_channel_index,
        cell_mask=args.cell_mask, n_paths=args.paths, directions=args.direction,
        length_um=args.path_length, step_um=args.path_step, r_min_um=args.path_start,
        times=args.times, truncate=args.truncate_paths,
        noise=args.noise_from == "roughness")
    if args.noise_from == "roughness":
        args.noise_sd = noise["sd_um"]
        print(f"noise SD of u(r) from the field's roughness: {noise['sd_um']:.4g} µm "
              f"({noise['point_sd_um']:.4g} µm per grid point)")
    return table


def run(args: argparse.Namespace) -> int:
    from dvcpipe.fit import FitOptions
    from dvcpipe.pipelines.decay import Config
    from dvcpipe.pipelines.decay import run as run_decay

    for name in ("r_min", "r_max"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise InputError(f"--{name.replace('_', '-')} must be > 0 µm, got {value}")
    table = _load_input(args)
    fit = FitOptions(method=args.method, reference_power=args.reference_power,
                     r_min=args.r_min, r_max=args.r_max, noise_sd=args.noise_sd,
                     n_boot=args.bootstrap, seed=args.seed)
    run_decay(Config(input=args.input, fit=fit), args.out, overwrite=args.overwrite,
              table=table)
    return 0
