"""`dvcpipe decay`: fit the decay of displacement with distance from each cell.

INPUT is a ``cell, r_um, u_um`` table (the decay pipeline) or a ``dvcpipe correlate`` output,
which is analysed by the experiment pipeline from its stored fields (``input.store``): the
cells located, u(r) sampled, the noise estimated, the fits written, and a
``config.resolved.json`` that reruns the analysis exactly (``dvcpipe run``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from dvcpipe.atomic import check_inputs_untouched, check_writable, replaced_dir
from dvcpipe.cli import COMMANDS
from dvcpipe.cli._options import channel, positive_float
from dvcpipe.errors import InputError
from dvcpipe.fit import FitOptions
from dvcpipe.io.results import read_store_attrs
from dvcpipe.paths import PathSpec
from dvcpipe.pipelines import experiment, run_pipeline
from dvcpipe.pipelines.decay import OUTPUTS, Config, format_table
from dvcpipe.workflow import CellSpec, read_cells_table

HELP = COMMANDS["decay"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``decay`` subcommand to `sub` and return its parser."""
    p = sub.add_parser(
        "decay", help=HELP, description=HELP[0].upper() + HELP[1:] + ".",
    )
    p.add_argument("input", type=Path, metavar="INPUT",
                   help="CSV table with columns cell, r_um, u_um, or a correlate output "
                   "(.zarr directory or .npz) to sample u(r) from")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output directory (fits.csv, summary.json, decay.png, ...)")
    p.add_argument("--method", choices=("log", "weighted"), default="log",
                   help="least squares on ln u (default), or on u weighted by 1/noise SD")
    p.add_argument("--reference-power", type=float, default=2.0, metavar="M",
                   help="fixed power of the linear-elastic reference fit (default 2: 3D; "
                   "1: 2D)")
    p.add_argument("--r-min", type=float, default=None, metavar="UM",
                   help="fit only points with r >= this (µm)")
    p.add_argument("--r-max", type=float, default=None, metavar="UM",
                   help="fit only points with r <= this (µm)")
    p.add_argument("--noise-sd", type=float, default=None, metavar="UM",
                   help="measurement noise SD (µm): of the table's u (default 0.04 for a "
                   "table); of one displacement component at one grid point with "
                   "--noise-from given")
    p.add_argument("--bootstrap", type=int, default=2000, metavar="N",
                   help="bootstrap resamples for the 95%% interval of n (default 2000)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    _add_correlate_input(p)
    return p


def _add_correlate_input(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "correlate output as INPUT",
        "Sample |u| along radial paths from each cell's centre and average over paths and "
        "time points. The cell: --centre, --cell-mask, --cells, or segmented from its "
        "channel (--cell-channel, or the one `correlate --cell-channel` recorded). The "
        "paths start where the correlation windows clear the cell and run to the grid's "
        "edge, ending where |u| falls to the noise; the options below override that.")
    g.add_argument("--centre", type=float, nargs=3, metavar=("Z", "Y", "X"),
                   help="cell centre, in --centre-units")
    g.add_argument("--radius", type=positive_float, default=None, metavar="UM",
                   help="cell radius (µm), with --centre: the paths start where the "
                   "correlation windows clear it (needed unless the cell channel gives it "
                   "or --path-start is set)")
    g.add_argument("--centre-units", choices=("um", "voxel"), default="um",
                   help="units of --centre: µm from the centre of voxel (0,0,0) (default), "
                   "or voxels")
    g.add_argument("--cell-channel", type=Path, metavar="FILE",
                   help="stack with the cell channel (its first time point is segmented)")
    g.add_argument("--cell-channel-index", type=channel, metavar="C",
                   help="channel of --cell-channel holding the cell (index or name)")
    g.add_argument("--cell-mask", type=Path, metavar="FILE",
                   help="cell mask (.npy, .npz or TIFF, nonzero = cell) on the stack's voxels")
    g.add_argument("--cells", type=Path, metavar="CSV",
                   help="several cells: a table with a label column and z, y, x (µm) or a "
                   "mask column per row")
    g.add_argument("--paths", type=int, default=8, metavar="N",
                   help="number of paths chosen through well-correlated matrix (default 8)")
    g.add_argument("--direction", type=float, nargs=3, action="append",
                   metavar=("DZ", "DY", "DX"),
                   help="a path direction (repeat for several); replaces --paths")
    g.add_argument("--path-start", type=float, default=None, metavar="UM",
                   help="first sampled radius (µm); default: where the windows clear the cell")
    g.add_argument("--path-length", type=positive_float, default=None, metavar="UM",
                   help="path length (µm); default: to the displacement grid's edge")
    g.add_argument("--path-step", type=positive_float, default=None, metavar="UM",
                   help="sample spacing along a path (µm); default: the grid spacing")
    g.add_argument("--truncate-paths", action="store_true",
                   help="end paths of a given --path-length at the grid's edge instead of "
                   "failing")
    g.add_argument("--times", type=int, nargs="+", metavar="T",
                   help="time points to average (1 = first stack after the reference); "
                   "default: all")
    g.add_argument("--noise-from", choices=("roughness", "predicted", "given"),
                   default="roughness",
                   help="noise of the fields: from their roughness (default), from the "
                   "correlation's predicted SD per point, or --noise-sd")
    g.add_argument("--snr", type=float, default=5.0, metavar="K",
                   help="end each profile before |u| falls below K noise SDs (default 5)")
    g.add_argument("--drift", choices=("fit", "none"), default=None,
                   help="remove each time point's stage drift, the uniform translation "
                   "fitted with the cells' fields (default), or keep the fields as measured")
    g.add_argument("--neighbours", choices=("subtract", "none"), default=None,
                   help="with several cells: sample each cell's u(r) from the field minus "
                   "the other cells' fitted fields, their uncertainty carried into its "
                   "interval (default), or sample every cell from the field as measured "
                   "(a cell holding more than 5 %% of others' fields is then not ok)")
    g.add_argument("--transfer", choices=("calibrate", "none"), default=None,
                   help="correct u(r) for the correlation's transfer by correlating the "
                   "reference moved by the fitted field (default), or fit u(r) as measured "
                   "(faster; reads low next to the cells)")


_CORRELATE_ONLY = ("centre", "radius", "cell_channel", "cell_channel_index", "cell_mask", "cells",
                   "direction", "path_step", "path_start", "path_length", "times", "drift",
                   "neighbours", "transfer")


def _cells(args: argparse.Namespace, attrs: dict):
    given = [x is not None for x in (args.centre, args.cell_mask, args.cells)]
    if sum(given) > 1 or (any(given) and args.cell_channel is not None):
        raise InputError("give one of --centre, --cell-mask, --cells, --cell-channel to "
                         "place the cell")
    if args.radius is not None and args.centre is None:
        raise InputError("--radius goes with --centre (a --cells table has a radius_um "
                         "column)")
    recorded = attrs.get("cell") or {}
    channel = (Path(recorded["stack"]), recorded["channel"]) if (
        recorded.get("stack") is not None and recorded.get("channel") is not None) else None
    # Cells placed by hand: a recorded cell channel still shows the cells left out.
    seen = channel if channel is not None and channel[0].exists() else (None, None)
    if args.cells is not None:
        return read_cells_table(args.cells), *seen
    if args.centre is not None:
        return [CellSpec(centre=tuple(args.centre), centre_units=args.centre_units,
                         radius_um=args.radius)], *seen
    if args.cell_mask is not None:
        return [CellSpec(mask=args.cell_mask)], *seen
    if args.cell_channel is not None:
        return [CellSpec()], args.cell_channel, args.cell_channel_index
    if channel is not None:
        return [CellSpec()], *channel
    raise InputError("place the cell with one of --centre, --cell-mask, --cells or "
                     "--cell-channel (the store records no cell channel)")


def _experiment(args: argparse.Namespace):
    attrs = read_store_attrs(args.input)
    cells, cell_stack, cell_channel = _cells(args, attrs)
    spec = PathSpec(n_paths=args.paths, directions=args.direction, start_um=args.path_start,
                    length_um=args.path_length, step_um=args.path_step,
                    truncate=args.truncate_paths, times=args.times)
    return experiment.Config(
        input=experiment.InputConfig(store=args.input, cell_stack=cell_stack,
                                     cell_channel=cell_channel),
        cells=cells, paths=spec, decay_dir=".",
        noise=experiment.NoiseConfig(
            method=args.noise_from,
            point_sd_um=args.noise_sd if args.noise_from == "given" else None, snr=args.snr),
        fit=FitOptions(method=args.method, reference_power=args.reference_power,
                       r_min=args.r_min, r_max=args.r_max, n_boot=args.bootstrap,
                       seed=args.seed),
        drift=experiment.DriftConfig(method=args.drift or "fit"),
        neighbours=experiment.NeighboursConfig(method=args.neighbours or "subtract"),
        transfer=experiment.TransferConfig(method=args.transfer or "calibrate"),
        dvc=experiment.DVCConfig(mask_cells=False))


def run(args: argparse.Namespace) -> int:
    """Run ``dvcpipe decay`` with parsed `args`; return the exit status.

    The outputs are built in a directory beside ``--out`` and put in its place once every
    one is written (`dvcpipe.atomic.replaced_dir`): a failed run leaves the old outputs
    as they were, and ``--overwrite`` leaves no file of the old run beside the new ones.
    """
    store = args.input.suffix.lower() in (".zarr", ".npz")
    if not store:
        used = [f"--{n.replace('_', '-')}" for n in _CORRELATE_ONLY
                if getattr(args, n) is not None]
        if used:
            raise InputError(f"{', '.join(used)} apply only to a correlate output "
                             f"(.zarr or .npz), not {args.input}")
    # Every input the run reads: none may be replaced by an output (checked again, with
    # the directory's contents, by `replaced_dir`), and all before anything is computed.
    inputs = [args.input, args.cell_channel, args.cell_mask, args.cells]
    check_inputs_untouched([args.out], inputs, contain=False)
    check_writable(args.out)
    fit = None if store else FitOptions(
        method=args.method, reference_power=args.reference_power, r_min=args.r_min,
        r_max=args.r_max, noise_sd=0.04 if args.noise_sd is None else args.noise_sd,
        n_boot=args.bootstrap, seed=args.seed)
    # Every name either kind of run writes: a table run over an earlier store analysis
    # replaces its profiles and figures too, instead of leaving them beside new fits.
    names = (*experiment.OUTPUTS, *OUTPUTS, "cells")
    with replaced_dir(args.out, args.overwrite, outputs=names, inputs=inputs) as stage:
        if store:
            summary = run_pipeline(_experiment(args), stage, overwrite=True,
                                   progress=False)
        else:
            summary = run_pipeline(Config(input=args.input, fit=fit), stage,
                                   overwrite=True, progress=False, echo=False)
            table = format_table(pd.read_csv(stage / "fits.csv"), summary)
    if store:
        noise = summary["noise"]
        print(f"noise: {noise['point_sd_um']:.2g} µm per grid point ({noise['method']}), "
              f"{noise['sd_um']:.2g} µm on the averaged u(r)")
        print(f"outputs in {args.out}; rerun with: dvcpipe run "
              f"{args.out / 'config.resolved.json'} --out DIR")
    else:
        print(table)
        print(f"wrote {', '.join(str(args.out / n) for n in OUTPUTS)}")
    return 0
