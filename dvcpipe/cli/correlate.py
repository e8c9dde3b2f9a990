"""`dvcpipe correlate`: displacement fields of a stack series by digital volume correlation.

Reads the stacks (one multi-time file or one file per time point), correlates every later
stack with the first (entry k: stack k+1 against stack 0) through the one runner,
`dvcpipe.workflow.correlate_to_store`, and writes each time point to the output store as it
finishes, so an interrupted run restarted with the same command keeps the finished time
points. The cell, given by its channel or a mask, is left out of every subset. Bad input stops
the run before anything is written.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

from dvcpipe import workflow
from dvcpipe.atomic import check_inputs_untouched, check_outputs_free, check_writable
from dvcpipe.cli._options import (
    add_batch_options,
    channel,
    positive_float,
    positive_int,
    triple,
)
from dvcpipe.dvc import PRESETS, Settings, describe_presets
from dvcpipe.io import write_vtk
from dvcpipe.io.vtk import vtk_outputs
from dvcpipe.workflow import CellSpec, SeriesSource, cells_mask, field_of_view, file_id

HELP = "3D displacement fields between a reference stack and each later stack (DVC)"


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``correlate`` subcommand to `sub` and return its parser."""
    p = sub.add_parser(
        "correlate", help=HELP, description=HELP[0].upper() + HELP[1:] + ".",
        epilog="Presets and the automatic window:\n" + describe_presets() + "\n"
        "--window/--spacing (voxels) or --window-um/--spacing-um (µm, near-cubic for "
        "anisotropic voxels) override the automatic window; the window chosen and why are "
        "printed and stored with the run.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("stacks", nargs="+", type=Path, metavar="STACK",
                   help="one multi-time file (TZYX / TCZYX), or one file per time point in "
                   "time order; the first time point is the reference")
    p.add_argument("--out", type=Path, required=True, metavar="OUT",
                   help="result store: a .zarr directory (zarr v3) or an .npz file")
    p.add_argument("--voxel-size", type=positive_float, nargs=3, metavar=("DZ", "DY", "DX"),
                   help="voxel size in µm; overrides the file's calibration")
    p.add_argument("--channel", type=channel, default=None, metavar="C",
                   help="the matrix channel, by index or name (required when the files "
                   "have several)")
    p.add_argument("--scene", type=channel, default=None, metavar="S",
                   help="scene / position of a file that holds several (index or name)")
    p.add_argument("--axes", default=None, metavar="AXES",
                   help="axis letters of files without axis metadata, e.g. TZYX or CZYX")
    p.add_argument("--preset", choices=tuple(PRESETS), default="balanced",
                   help="speed/accuracy settings (default: %(default)s; see below)")
    p.add_argument("--window", type=int, nargs="+", metavar="W",
                   help="final subset edge in voxels: one value or three (z y x)")
    p.add_argument("--spacing", type=int, nargs="+", metavar="S",
                   help="grid spacing in voxels: one value or three (z y x)")
    p.add_argument("--window-um", type=positive_float, default=None, metavar="UM",
                   help="final subset edge in µm (near-cubic in µm on anisotropic voxels)")
    p.add_argument("--spacing-um", type=positive_float, default=None, metavar="UM",
                   help="grid spacing in µm")
    p.add_argument("--mode", choices=("cumulative", "incremental"), default="cumulative",
                   help="cumulative (default): every stack against the first; incremental: "
                   "t-1 -> t, summed along trajectories")
    cell = p.add_mutually_exclusive_group()
    cell.add_argument("--cell-channel", type=channel, default=None, metavar="C",
                      help="channel of the stacks holding the cell (index or name): the "
                      "cell is segmented in the reference and left out of every subset")
    cell.add_argument("--cell-mask", "--mask", dest="cell_mask", type=Path, default=None,
                      metavar="FILE", help="cell mask (.npy, .npz or TIFF, nonzero = cell) "
                      "on the stack's voxels, left out of every subset")
    p.add_argument("--vtk", type=Path, default=None, metavar="DIR",
                   help="also write one .vti per time point and a .pvd for ParaView")
    p.add_argument("--threads", type=positive_int, default=None, metavar="T",
                   help="compute threads per worker (default: the CPUs shared out)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing outputs (otherwise a finished or interrupted run "
                   "of the same inputs and settings is resumed)")
    add_batch_options(p, "the time points")
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``dvcpipe correlate`` with parsed `args`; return the exit status."""
    # Before anything is read or computed: --overwrite replaces an output whole, so no
    # output may be, hold or lie inside an input; and each output must be writable.
    check_inputs_untouched([args.out, args.vtk], [*args.stacks, args.cell_mask])
    for out in (args.out, args.vtk):
        if out is not None:
            check_writable(out)
    settings = Settings.from_preset(args.preset, window=triple(args.window, "--window"),
                                    spacing=triple(args.spacing, "--spacing"),
                                    window_um=args.window_um, spacing_um=args.spacing_um)
    source = SeriesSource(tuple(str(p) for p in args.stacks), channel=args.channel,
                          voxel_size=tuple(args.voxel_size) if args.voxel_size else None,
                          axes=args.axes, scene=args.scene)
    stack = source.open()
    vs, shape = tuple(stack.voxel_size), tuple(stack.shape[1:])
    mask, provenance, cells = None, {}, None
    if args.cell_channel is not None or args.cell_mask is not None:
        channel = functools.cache(lambda: source.open(args.cell_channel).data[0])
        # Every cell of the channel (the same rule as `dvcpipe decay`) is left out of the
        # subsets, and the window leaves room for every analysed cell's paths.
        view = field_of_view([CellSpec(label="1", mask=args.cell_mask)], voxel_size=vs,
                             shape=shape,
                             cell_volume=channel if args.cell_channel is not None else None)
        body = view.bodies[0]
        mask, cells = cells_mask(view.all_bodies, shape), view.bodies
        provenance["cell"] = {
            "stack": str(Path(args.stacks[0]).resolve()) if args.cell_channel is not None
            else None,
            "channel": args.cell_channel,
            "mask": file_id(args.cell_mask) if args.cell_mask is not None else None,
            "centre_um": body.centre_um.tolist(), "radius_um": body.radius_um}
    n_times = len(stack) - 1
    if args.vtk is not None:
        check_outputs_free(vtk_outputs(args.vtk, n_times), args.overwrite)
    with _terminate_as_interrupt():
        # Looked up at call time, so that a patched runner is the one called.
        fields = workflow.correlate_to_store(
            source, args.out, settings=settings, mode=args.mode, mask=mask, cells=cells,
            provenance=provenance, workers=args.workers, threads=args.threads,
            scheduler=args.scheduler, progress=not args.no_progress,
            overwrite=args.overwrite)
    if args.vtk is not None:
        write_vtk(args.vtk, fields, overwrite=args.overwrite)
    print(f"wrote {args.out}" + (f" and {args.vtk}" if args.vtk is not None else ""))
    return 0


@contextlib.contextmanager
def _terminate_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM (a plain ``kill``) into KeyboardInterrupt inside the block.

    A killed run then stops like Ctrl-C: temporary files are removed and the finished time
    points kept.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    before = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)
