"""The one correlation runner: a stack series into a resumable displacement store.

`dvcpipe correlate` and the experiment pipeline both call `correlate_to_store`, so they reach
the same defaults, record the same provenance and resume the same way.

Public surface
--------------
SeriesSource(files, channel=None, voxel_size=None, axes=None)
    Where the stacks are and how to read them; ``.open()`` reads them lazily.
correlate_to_store(source, out, *, settings, mode, mask, provenance, workers, threads,
                   scheduler, progress, overwrite, log) -> list[DisplacementField]
    Every later stack against the first (or each against the one before), each time point
    written to the store the moment it finishes; a rerun keeps the finished ones. The window
    and spacing are resolved once, from the reference (`dvcpipe.dvc.Settings.resolve`),
    printed with the reason, and recorded in the store.
correlate_pair(source, i, j, mask, settings, threads) -> DisplacementField
    One pair of time points of a series (the batch task; reads both stacks itself).
file_id(path) -> dict
    Name, size and a digest of a file's ends: enough to tell runs apart.
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvcpipe import __version__, dvc
from dvcpipe.atomic import check_inputs_untouched, check_writable
from dvcpipe.batch import (
    BatchError,
    Task,
    default_workers,
    run_tasks,
    thread_limit,
    threads_per_worker,
)
from dvcpipe.dvc import DisplacementField, ResolvedSettings, Settings
from dvcpipe.dvc.engine import _warm_up
from dvcpipe.errors import InputError
from dvcpipe.io import DisplacementStore
from dvcpipe.io.stacks import implausible_voxel_size, read_stacks
from dvcpipe.paths import room_for_paths

__all__ = ["SeriesSource", "correlate_pair", "correlate_to_store", "file_id"]

MODES = ("cumulative", "incremental")
_DIGEST_BYTES = 1 << 20


@dataclass(frozen=True)
class SeriesSource:
    """A stack series on disk: one multi-time file, or one file per time point in order.

    Attributes
    ----------
    files : tuple of str
        The files; the first time point is the reference.
    channel : int or str, optional
        The matrix channel (index, or a name where the format has channel names).
    voxel_size : (dz, dy, dx), optional
        µm; overrides the files' calibration.
    axes : str, optional
        Axis letters of files without axis metadata (e.g. ``"TZYX"``).
    scene : int or str, optional
        The scene (position) of files that hold several.
    """

    files: tuple[str, ...]
    channel: int | str | None = None
    voxel_size: tuple[float, float, float] | None = None
    axes: str | None = None
    scene: int | str | None = None

    def open(self, channel: int | str | bool | None = False):
        """The lazy `dvcpipe.io.Stack`; `channel` other than False reads another channel."""
        return read_stacks(list(self.files),
                           channel=self.channel if channel is False else channel,
                           voxel_size=self.voxel_size, axes=self.axes, scene=self.scene)


def file_id(path: str | Path) -> dict[str, Any]:
    """Name, size and a SHA-256 of the first and last MiB of a file."""
    path = Path(path)
    size = path.stat().st_size
    h = hashlib.sha256()
    with path.open("rb") as f:
        h.update(f.read(_DIGEST_BYTES))
        if size > _DIGEST_BYTES:
            f.seek(max(_DIGEST_BYTES, size - _DIGEST_BYTES))
            h.update(f.read(_DIGEST_BYTES))
    return {"name": path.name, "bytes": size, "sha256_ends": h.hexdigest()}


def correlate_pair(source: SeriesSource, i: int, j: int, mask: np.ndarray | None,
                   settings: Settings, threads: int | None = None) -> DisplacementField:
    """Correlate time point `j` against time point `i` of `source` (a batch task).

    Parameters
    ----------
    source : SeriesSource
    i, j : int
        Time points (0 = the first stack).
    mask : ndarray of bool, shape (nz, ny, nx), or None
        Reference voxels left out of every subset (the cells).
    settings : dvcpipe.dvc.Settings
    threads : int, optional
        Compute threads of this task, numba and scipy.fft (local workers share the
        machine's cores).
    """
    stack = source.open()
    # Looked up at call time, so that a patched `dvcpipe.dvc.correlate` is the one called.
    return dvc.correlate(stack.data[i], stack.data[j], voxel_size=stack.voxel_size,
                         mask=mask, settings=settings, workers=threads)


def _run(tasks, **kwargs) -> dict[str, Any]:
    """`run_tasks`, with bad input found inside the tasks raised as one `InputError`."""
    try:
        return run_tasks(tasks, **kwargs)
    except BatchError as exc:
        bad = [(k, e) for k, e in exc.failures.items() if isinstance(e, InputError)]
        if len(bad) == len(exc.failures):
            key, err = bad[0]
            more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
            raise InputError(f"{key}: {err}{more}") from exc
        raise


def correlate_to_store(
    source: SeriesSource,
    out: str | Path,
    *,
    settings: Settings | None = None,
    mode: str = "cumulative",
    mask: np.ndarray | None = None,
    cells: Sequence | None = None,
    n_paths: int = 8,
    provenance: Mapping[str, Any] | None = None,
    workers: int | None = None,
    threads: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
) -> list:
    """Displacement fields of a series, stored time point by time point in `out`.

    Parameters
    ----------
    source : SeriesSource
        The stacks; at least two time points.
    out : path-like
        A ``.zarr`` directory or ``.npz`` file (`dvcpipe.io.DisplacementStore`). A store of
        the same inputs and settings is resumed; another is refused unless `overwrite`.
    settings : dvcpipe.dvc.Settings, optional
        The correlation settings (``Settings.from_preset("fast", window_um=8.0)``); default
        the "balanced" preset with an automatic window.
    mode : {"cumulative", "incremental"}
        "cumulative": every stack against the first; the time points are independent tasks,
        run in parallel (local processes or dask) and resumable in any order.
        "incremental": each stack against the one before, summed along trajectories
        (`dvcpipe.dvc.correlate_series`); run in order in this process.
    mask : ndarray of bool, shape (nz, ny, nx), optional
        Reference voxels left out of every subset (the cells).
    cells : sequence of dvcpipe.paths.CellBody, optional
        The cells whose decay will be measured. An automatic window is then capped (the
        setting ``max_window_um``, by `dvcpipe.dvc.Settings.resolve`) where needed so that
        `n_paths` directions from every cell have room for a path
        (`dvcpipe.paths.room_for_paths`); where even the smallest window leaves none, the
        window stays as chosen and placing the paths later says why.
    n_paths : int
        Paths per cell the window must leave room for.
    provenance : mapping, optional
        More attributes recorded in the store (e.g. how the mask was found); a rerun with
        different ones does not resume.
    workers : int, optional
        Worker processes for the time points (default: the usable CPUs; 1 runs here).
    threads : int, optional
        Compute threads per worker (numba and scipy.fft); default: the CPUs shared out.
    scheduler : str, optional
        dask.distributed scheduler address.
    progress : bool
        Progress bars.
    overwrite : bool
        Replace an existing store.
    log : callable, optional
        Receives one-line messages (default: print to stderr).

    Returns
    -------
    list of DisplacementField
        Entry k: stack k + 1 against the reference.

    Raises
    ------
    InputError
        Unreadable stacks, fewer than two time points, non-finite voxels, a bad setting, or
        a store of another run.
    """
    if log is None:
        def log(text: str) -> None:
            print(text, file=sys.stderr)

    if mode not in MODES:
        raise InputError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    # An overwritten store is replaced whole: it may not be, hold or lie in an input.
    check_inputs_untouched([out], source.files)
    check_writable(out)
    if settings is None:
        settings = Settings.from_preset()
    elif not isinstance(settings, Settings):
        raise InputError(f"settings must be a dvcpipe.dvc.Settings, got "
                         f"{type(settings).__name__}")
    stack = source.open()
    if len(stack) < 2:
        raise InputError(f"{stack.source}: {len(stack)} time point; correlation needs a "
                         "reference and at least one later stack")
    if stack.data.dtype == np.bool_:
        raise InputError(f"{stack.source}: a binary (bool) stack has no grey levels to "
                         "correlate to a fraction of a voxel; give the grey-level stacks")
    stack.check_finite()
    odd_size = implausible_voxel_size(stack.voxel_size, stack.source)
    if odd_size:
        log(odd_size)
    _check_intensity_ranges(stack, log)
    if mask is not None and tuple(mask.shape) != tuple(stack.shape[1:]):
        raise InputError(f"cell mask has shape {tuple(mask.shape)}, the stacks "
                         f"{tuple(stack.shape[1:])}")
    n_times = len(stack) - 1
    # The window is chosen once, from the reference, and every time point uses it.
    room = _paths_room(cells, n_paths, stack) if cells else None
    resolved, choice = settings.resolve(stack.data[0], stack.voxel_size, mask=mask, room=room)
    room_note = None
    if settings.max_window_um is None and resolved.max_window_um is not None:
        settings = settings.with_overrides(max_window_um=resolved.max_window_um)
        room_note = (f"window capped at {resolved.max_window_um:.3g} µm so that {n_paths} "
                     "paths from each cell reach twice the radius where their windows clear "
                     "it")
    fixed = settings.with_overrides(window=resolved.window, spacing=resolved.spacing)
    attrs = {
        "dvcpipe_version": __version__,
        "voxel_size": [float(v) for v in stack.voxel_size],
        "voxel_size_source": stack.info["voxel_size_source"],
        "unit": "µm",
        "inputs": [file_id(p) for p in source.files],
        "files": [str(Path(p).resolve()) for p in source.files],
        "channel": source.channel,
        "scene": source.scene,
        "axes": stack.axes,
        "stack_shape": list(stack.shape),
        "settings": {**dataclasses.asdict(settings), "mode": mode},
        "window_choice": dataclasses.asdict(choice),
        "cell_mask_voxels": int(mask.sum()) if mask is not None else 0,
        **dict(provenance or {}),
    }
    with DisplacementStore(out, n_times, attrs=attrs, overwrite=overwrite) as store:
        return _fill(store, source, stack, fixed, choice, mode=mode, mask=mask,
                     workers=workers, threads=threads, scheduler=scheduler,
                     progress=progress, out=out, log=log, note=room_note)


# Intensity spreads of the stacks further apart than this are reported: the correlation's
# noise floor and saturation tests are set from the reference's grey levels.
_SPREAD_RATIO = 1e3
# Every this-many voxel along each axis is enough to measure a volume's spread.
_SPREAD_STRIDE = 4


def _check_intensity_ranges(stack, log: Callable[[str], None]) -> None:
    """Warn when the volumes' grey-level spreads differ by more than `_SPREAD_RATIO`.

    A deformed stack 2^40 times brighter than the reference (an int64 export of another
    scaling) leaves no subset valid, and the run would otherwise end at 0 % valid with no
    reason given. Measured on a strided subsample, so a large series is not read twice.
    """
    spreads = []
    for t in range(len(stack)):
        sub = np.asarray(stack.data[t][::_SPREAD_STRIDE, ::_SPREAD_STRIDE, ::_SPREAD_STRIDE],
                         dtype=np.float64)
        spreads.append(float(np.std(sub)) if sub.size else 0.0)
    ref = spreads[0]
    for t, sd in enumerate(spreads[1:], 1):
        lo, hi = sorted((ref, sd))
        ratio = np.inf if lo == 0 else hi / lo
        if ratio > _SPREAD_RATIO:
            log(f"WARNING: {stack.source}: the grey-level spread of stack {t} "
                f"({sd:.3g}) and of the reference ({ref:.3g}) differ by a factor "
                f"{ratio:.3g}; subsets may fail the noise and contrast tests (0 % valid): "
                "export the stacks with one intensity scaling")
            return


def _paths_room(cells, n_paths: int, stack) -> Callable[[ResolvedSettings], bool]:
    """``room(candidate)``: whether `n_paths` directions from every cell have room for a path.

    On the grid a candidate's window and spacing lay out on the stack's volume
    (`dvcpipe.paths.room_for_paths`).
    """
    shape = tuple(int(n) for n in stack.shape[1:])

    def room(candidate: ResolvedSettings) -> bool:
        return all(room_for_paths(c, candidate, volume_shape=shape) >= n_paths for c in cells)

    return room


def _fill(store, source, stack, fixed, choice, *, mode, mask, workers, threads, scheduler,
          progress, out, log, note=None) -> list:
    """Run the time points the store lacks and read the whole series back."""
    n_times = len(stack) - 1
    log(f"dvcpipe {__version__} correlate: {n_times} time point(s) from {stack.source}; "
        f"volume {tuple(stack.shape[1:])} voxels of {tuple(stack.voxel_size)} µm "
        f"({stack.info['voxel_size_source']})"
        + (f"; {int(mask.sum())} cell voxels left out of the subsets" if mask is not None
           else ""))
    log("  " + str(choice).replace("\n", "\n  "))
    if note:
        log(f"  {note}")
    done = store.finished()
    if done:
        log(f"  resuming {out}: {len(done)} of {n_times} time point(s) already done")

    if not store.complete:
        if mode == "cumulative":
            todo = n_times - len(done)
            if scheduler is None and todo > 1 and (workers or default_workers()) > 1:
                # Compiled (or loaded) here once, so the workers load numba's disk cache
                # instead of each compiling and printing the compile notice.
                _warm_up()
            tasks = [Task(f"time point {k + 1}", correlate_pair,
                          (source, 0, k + 1, mask, fixed,
                           threads if threads is not None
                           else threads_per_worker(workers, n_times - len(done))))
                     for k in range(n_times)]
            _run(tasks, is_done=lambda key: store.is_done(int(key.split()[-1]) - 1),
                 on_result=lambda key, f: store.write(int(key.split()[-1]) - 1, f),
                 scheduler=scheduler, workers=workers, progress=progress,
                 desc="time points")
        else:
            with thread_limit(threads):
                dvc.correlate_series(stack.data, mode=mode, done=done, on_result=store.write,
                                 progress=progress, voxel_size=stack.voxel_size, mask=mask,
                                 settings=fixed)
    fields = [store.read(k) for k in range(n_times)]
    for k, f in enumerate(fields):
        valid = float(np.mean(f.valid)) if f.valid.size else 0.0
        mag = f.magnitude[f.valid]
        median = f"{float(np.median(mag)):.3g} µm" if mag.size else "n/a"
        log(f"  stack {k + 1}: {'converged' if f.converged else 'NOT converged'}, "
            f"{f.info.get('iterations')} iterations, {valid:.0%} valid, median |u| {median}")
    return fields
