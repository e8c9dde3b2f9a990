"""`dvcpipe correlate`: displacement fields of a stack series by digital volume correlation.

Reads the stacks (one multi-time file or one file per time point), correlates every later
stack with the first (entry k: stack k+1 against stack 0), and writes each time point to the
output store as it finishes, so an interrupted run restarted with the same command keeps the
finished time points. Bad input stops the run before anything is written.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

from dvcpipe.errors import InputError

HELP = "3D displacement fields between a reference stack and each later stack (DVC)"

_DIGEST_BYTES = 1 << 20


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "correlate", help=HELP, description=HELP[0].upper() + HELP[1:] + ".",
    )
    p.add_argument("stacks", nargs="+", type=Path, metavar="STACK",
                   help="one multi-time TIFF (TZYX / TCZYX), or one TIFF per time point in "
                   "time order; the first time point is the reference")
    p.add_argument("--out", type=Path, required=True, metavar="OUT",
                   help="result store: a .zarr directory (zarr v3) or an .npz file")
    p.add_argument("--voxel-size", type=_positive_float, nargs=3, metavar=("DZ", "DY", "DX"),
                   help="voxel size in µm; overrides the file's calibration")
    p.add_argument("--channel", type=int, default=None, metavar="C",
                   help="index of the matrix channel (required when the files have several)")
    p.add_argument("--axes", default=None, metavar="AXES",
                   help="axis letters of files without axis metadata, e.g. TZYX or CZYX")
    p.add_argument("--preset", choices=("fast", "balanced", "accurate"), default="balanced",
                   help="speed/accuracy settings (default: %(default)s); --window and "
                   "--spacing override its values")
    p.add_argument("--window", type=int, nargs="+", metavar="W",
                   help="final subset edge in voxels: one value or three (z y x)")
    p.add_argument("--spacing", type=int, nargs="+", metavar="S",
                   help="grid spacing in voxels: one value or three (z y x)")
    p.add_argument("--mode", choices=("cumulative", "incremental"), default="cumulative",
                   help="cumulative (default): every stack against the first; incremental: "
                   "t-1 -> t, summed along trajectories")
    p.add_argument("--mask", type=Path, default=None, metavar="FILE",
                   help="ZYX TIFF, nonzero = voxels excluded from subsets (e.g. the cell)")
    p.add_argument("--vtk", type=Path, default=None, metavar="DIR",
                   help="also write one .vti per time point and a .pvd for ParaView")
    p.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                   help="threads of the compiled (numba) kernels (default: all CPUs)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing outputs (otherwise a finished or interrupted run "
                   "of the same inputs and settings is resumed)")
    p.add_argument("--no-progress", dest="progress", action="store_false",
                   help="no progress bars")
    return p


def _triple(values: list[int] | None, flag: str) -> int | tuple[int, int, int] | None:
    if values is None:
        return None
    if len(values) not in (1, 3):
        raise InputError(f"{flag} takes one value or three (z y x), got {len(values)}")
    if min(values) < 1:
        raise InputError(f"{flag} must be >= 1 voxel, got {' '.join(map(str, values))}")
    return values[0] if len(values) == 1 else tuple(values)


def _file_id(path: Path) -> dict:
    """Name, size and a digest of the first and last MiB: enough to tell runs apart."""
    size = path.stat().st_size
    h = hashlib.sha256()
    with path.open("rb") as f:
        h.update(f.read(_DIGEST_BYTES))
        if size > _DIGEST_BYTES:
            f.seek(max(_DIGEST_BYTES, size - _DIGEST_BYTES))
            h.update(f.read(_DIGEST_BYTES))
    return {"name": path.name, "bytes": size, "sha256_ends": h.hexdigest()}


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from dvcpipe import __version__, dvc
    from dvcpipe.io import DisplacementStore, read_mask, read_stacks, write_vtk
    from dvcpipe.io.atomic import check_outputs_free
    from dvcpipe.io.vtk import vtk_outputs

    window = _triple(args.window, "--window")
    spacing = _triple(args.spacing, "--spacing")
    paths = list(args.stacks)
    stack = read_stacks(paths, channel=args.channel, voxel_size=args.voxel_size, axes=args.axes)
    if len(stack) < 2:
        raise InputError(f"{stack.source}: {len(stack)} time point; correlation needs a "
                         "reference and at least one later stack")
    mask = read_mask(args.mask, stack.shape[1:]) if args.mask is not None else None
    stack.check_finite()

    settings = {"preset": args.preset, "window": window, "spacing": spacing,
                "mode": args.mode, "mask": _file_id(args.mask) if mask is not None else None}
    attrs = {
        "voxel_size": list(stack.voxel_size),
        "voxel_size_source": stack.info["voxel_size_source"],
        "unit": "µm",
        "inputs": [_file_id(p) for p in paths],
        "channel": args.channel,
        "axes": stack.axes,
        "stack_shape": list(stack.shape),
        "settings": settings,
    }
    n_times = len(stack) - 1
    store = DisplacementStore(args.out, n_times, attrs=attrs, overwrite=args.overwrite)
    if args.vtk is not None:
        check_outputs_free(vtk_outputs(args.vtk, n_times), args.overwrite)

    print(f"dvcpipe {__version__} correlate: {n_times} time point(s) from {stack.source}; "
          f"volume {stack.shape[1:]} voxels of {tuple(stack.voxel_size)} µm "
          f"({stack.info['voxel_size_source']})", file=sys.stderr)
    done = store.finished()
    if done:
        print(f"  resuming {args.out}: {len(done)} of {n_times} time point(s) already done",
              file=sys.stderr)
    if not store.complete:
        with _thread_limit(args.workers), _terminate_as_interrupt():
            dvc.correlate_series(
                stack.data, mode=args.mode, done=done, on_result=store.write,
                progress=args.progress, voxel_size=stack.voxel_size, preset=args.preset,
                window=window, spacing=spacing, mask=mask,
            )
    fields = [store.read(k) for k in range(n_times)]
    if args.vtk is not None:
        write_vtk(args.vtk, fields, overwrite=args.overwrite)

    for k, f in enumerate(fields):
        valid = float(np.mean(f.valid)) if f.valid.size else 0.0
        mag = f.magnitude[f.valid]
        median = f"{float(np.median(mag)):.3g} µm" if mag.size else "n/a"
        print(f"  stack {k + 1}: {'converged' if f.converged else 'NOT converged'}, "
              f"{f.info.get('iterations')} iterations, {valid:.0%} valid, median |u| {median}",
              file=sys.stderr)
    print(f"wrote {args.out}" + (f" and {args.vtk}" if args.vtk is not None else ""),
          file=sys.stderr)
    return 0


@contextlib.contextmanager
def _thread_limit(workers: int | None) -> Iterator[None]:
    """Limit numba's threads inside the block."""
    if workers is None:
        yield
        return
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(min(workers, numba.config.NUMBA_NUM_THREADS))
    try:
        yield
    finally:
        numba.set_num_threads(before)


@contextlib.contextmanager
def _terminate_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM (a plain ``kill``) into KeyboardInterrupt inside the block, so a killed
    run stops like Ctrl-C: temporary files are removed and the finished time points kept."""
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
