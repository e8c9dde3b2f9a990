"""The experiment job: confocal stacks → displacement fields → u(r) per cell → decay fits.

Pipeline kind ``"experiment"`` (run by ``dvcpipe run FILE.toml``; ``dvcpipe demo`` writes
one). Stages:

1. **correlate** every time point t = 1..T-1 against stack 0 (cumulative series). Time
   points are independent tasks run through `dvcpipe.batch.run_tasks` (local processes, or
   dask.distributed with a scheduler address); each is stored in ``displacements.zarr`` the
   moment it finishes (``.npz`` without zarr installed), so an interrupted run resumes
   without redoing finished time points.
   Cell bodies, where segmented or given as masks, are excluded from the correlation
   subsets (they carry no matrix texture).
2. **sample** |u| along radial paths from each cell's centre and average over paths and the
   chosen time points (`dvcpipe.paths.radial_profile`) → ``profiles.csv``.
3. **noise**: the measurement noise of the averaged table, from a repeat scan of the
   reference, from the fields' roughness, or given.
4. **decay** fits of every cell (`dvcpipe.pipelines.decay`) → ``decay/`` with the noise band.
5. figures: ``field.png`` (a slice through the first cell's centre) and ``decay/decay.png``.

Every input is checked before anything is written. The outputs other than the resumable
store are written only at the end, each atomically.

Public surface
--------------
Config (and its sections InputConfig, DVCConfig, CellConfig, PathsConfig, NoiseConfig,
FitSettings), run(config, out_dir, *, overwrite, scheduler, workers, progress) -> dict,
OUTPUTS, store_names()
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.io.atomic import atomic_dir, atomic_path, check_outputs_free
from dvcpipe.pipelines.config import to_plain

__all__ = [
    "OUTPUTS",
    "store_names",
    "CellConfig",
    "Config",
    "DVCConfig",
    "FitSettings",
    "InputConfig",
    "NoiseConfig",
    "PathsConfig",
    "run",
]

OUTPUTS = ("profiles.csv", "paths.json", "field.png", "summary.json", "decay",
           "config.resolved.json")


@dataclass(frozen=True)
class InputConfig:
    """The stacks: one file per time point (or files holding several), stack 0 the reference.

    ``voxel_size`` (dz, dy, dx) µm overrides the files' calibration (or supplies a missing
    one). ``channel`` is the matrix channel, ``cell_channel`` the cell's (needed by cells
    without a centre or mask). ``repeat`` is a second scan of the reference, unchanged gel
    (for ``noise.method = "repeat"``). ``axes`` is passed to the reader for bare TIFFs.
    """

    stacks: list[Path]
    channel: int | None = None
    cell_channel: int | None = None
    voxel_size: tuple[float, float, float] | None = None
    repeat: Path | None = None
    axes: str | None = None


@dataclass(frozen=True)
class DVCConfig:
    """Settings passed to `dvcpipe.dvc.correlate` (None: the preset's value).

    ``window`` and ``spacing`` are voxels (one number or z, y, x). ``mask_cells`` excludes
    the segmented or given cell bodies from the subsets.
    """

    preset: str = "balanced"
    window: int | tuple[int, int, int] | None = None
    spacing: int | tuple[int, int, int] | None = None
    subpixel: str | None = None
    interpolation: str | None = None
    max_iterations: int | None = None
    tolerance: float | None = None
    min_quality: float | None = None
    mask_cells: bool = True


@dataclass(frozen=True)
class CellConfig:
    """One cell: ``centre`` (z, y, x) in ``centre_units``, or a ``mask`` file, or neither
    (segmented from the cell channel of stack 0; with several such cells, the largest body
    is the only one found, so give the others a centre or mask)."""

    label: str = "1"
    centre: tuple[float, float, float] | None = None
    centre_units: Literal["um", "voxel"] = "um"
    mask: Path | None = None
    sigma_um: float = 1.0


@dataclass(frozen=True)
class PathsConfig:
    """Radial paths: given ``directions`` (z, y, x) or ``n_paths`` chosen automatically;
    ``times`` are stack time points 1..T-1 (0 is the reference), default all."""

    n_paths: int = 3
    directions: list[tuple[float, float, float]] | None = None
    length_um: float = 100.0
    step_um: float | None = None
    r_min_um: float | None = None
    truncate: bool = False
    times: list[int] | None = None


@dataclass(frozen=True)
class NoiseConfig:
    """How the noise SD of the averaged u(r) is found (for fit weights and the band).

    ``"repeat"``: correlate the reference with ``input.repeat`` and take the spread of that
    (zero) field; ``"roughness"``: the fields' second differences away from the cells;
    ``"given"``: ``sd_um``.
    """

    method: Literal["roughness", "repeat", "given"] = "roughness"
    sd_um: float | None = None


@dataclass(frozen=True)
class FitSettings:
    """Decay-fit settings (see `dvcpipe.fit.fit_cells`); the noise comes from [noise]."""

    method: Literal["log", "weighted"] = "log"
    reference_power: float = 2.0
    r_min: float | None = None
    r_max: float | None = None
    n_boot: int = 1000
    seed: int = 0


@dataclass(frozen=True)
class Config:
    """An experiment pipeline file (``kind = "experiment"``)."""

    input: InputConfig
    kind: Literal["experiment"] = "experiment"
    dvc: DVCConfig = field(default_factory=DVCConfig)
    cells: list[CellConfig] = field(default_factory=lambda: [CellConfig()])
    paths: PathsConfig = field(default_factory=PathsConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    fit: FitSettings = field(default_factory=FitSettings)


def store_names() -> tuple[str, str]:
    """File names of the displacement store and the repeat-scan field in the output.

    zarr directories (``displacements.zarr``, ``repeat.zarr``) when zarr is installed (the
    ``zarr`` extra), else ``.npz`` files, which resume the same way.
    """
    import importlib.util

    ext = ".zarr" if importlib.util.find_spec("zarr") is not None else ".npz"
    return f"displacements{ext}", f"repeat{ext}"


# ----------------------------------------------------------------------------- tasks

def _open(spec: dict[str, Any], channel: int | None):
    from dvcpipe.io.stacks import read_stacks

    return read_stacks(spec["files"], channel=channel, voxel_size=spec["voxel_size"],
                       axes=spec["axes"])


def _limit_threads(threads: int | None) -> None:
    if threads is not None:
        import numba

        numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))


def correlate_time_point(spec: dict[str, Any], t: int, mask: np.ndarray | None,
                         settings: dict[str, Any], threads: int | None = None):
    """Correlate stack `t` against stack 0 (a batch task; reads both in the worker).

    Parameters
    ----------
    spec : dict
        ``files``, ``channel``, ``voxel_size``, ``axes`` of the series.
    t : int
        Time point (>= 1).
    mask : ndarray of bool or None
        Voxels excluded from subsets (the cells).
    settings : dict
        Keyword arguments of `dvcpipe.dvc.correlate` (None values are dropped).
    threads : int, optional
        numba threads in this worker (local workers share the machine's cores).
    """
    from dvcpipe.dvc import correlate

    _limit_threads(threads)
    stack = _open(spec, spec["channel"])
    return correlate(stack.data[0], stack.data[t], voxel_size=stack.voxel_size, mask=mask,
                     **settings)


def correlate_repeat(spec: dict[str, Any], repeat: str, mask: np.ndarray | None,
                     settings: dict[str, Any], threads: int | None = None):
    """Correlate the repeat scan of the reference against stack 0 (a batch task)."""
    from dvcpipe.dvc import correlate
    from dvcpipe.io.stacks import read_stacks

    _limit_threads(threads)
    stack = _open(spec, spec["channel"])
    rep = read_stacks([repeat], channel=spec["channel"], voxel_size=stack.voxel_size,
                      axes=spec["axes"])
    return correlate(stack.data[0], rep.data[0], voxel_size=stack.voxel_size, mask=mask,
                     **settings)


# ----------------------------------------------------------------------------- checks

@dataclass
class _Plan:
    spec: dict[str, Any]
    n_stacks: int
    shape: tuple[int, int, int]
    voxel_size: tuple[float, float, float]
    bodies: list[Any]
    mask: np.ndarray | None
    times: list[int]
    settings: dict[str, Any]


def _check_positive(value, name: str) -> None:
    if value is not None and not (np.isfinite(value) and value > 0):
        raise InputError(f"'{name}' must be > 0, got {value}")


def _prepare(config: Config) -> _Plan:
    """Every check that needs no correlation; raises `InputError` before anything is written."""
    from dvcpipe.io.stacks import read_stacks
    from dvcpipe.paths import centre_from_channel, centre_from_coordinates, centre_from_mask

    inp = config.input
    if not inp.stacks:
        raise InputError("'input.stacks' is empty: give the stack files, reference first")
    stack = read_stacks(inp.stacks, channel=inp.channel, voxel_size=inp.voxel_size,
                        axes=inp.axes)
    n_stacks, shape = stack.shape[0], tuple(stack.shape[1:])
    if n_stacks < 2:
        raise InputError(f"'input.stacks' hold {n_stacks} time point; correlation needs a "
                         f"reference and at least one later stack")
    vs = tuple(float(v) for v in stack.voxel_size)
    spec = {"files": [str(p) for p in inp.stacks], "channel": inp.channel,
            "voxel_size": vs, "axes": inp.axes}

    p = config.paths
    _check_positive(p.length_um, "paths.length_um")
    _check_positive(p.step_um, "paths.step_um")
    if p.r_min_um is not None and not p.r_min_um >= 0:
        raise InputError(f"'paths.r_min_um' must be >= 0, got {p.r_min_um}")
    if p.directions is None and p.n_paths < 1:
        raise InputError(f"'paths.n_paths' must be >= 1, got {p.n_paths}")
    times = list(range(1, n_stacks)) if p.times is None else list(p.times)
    bad = [t for t in times if not 1 <= t < n_stacks]
    if bad:
        raise InputError(f"'paths.times' {bad} out of range: time points are 1..{n_stacks - 1} "
                         f"(0 is the reference)")
    if not times or len(set(times)) != len(times):
        raise InputError(f"'paths.times' must be distinct time points, got {p.times}")

    labels = [c.label for c in config.cells]
    if not labels:
        raise InputError("'cells' is empty: give at least one cell")
    if len(set(labels)) != len(labels):
        raise InputError(f"'cells' labels repeat: {labels}")
    bodies = []
    cell_volume = None
    for i, c in enumerate(config.cells):
        where = f"cells[{i}] ({c.label})"
        if c.centre is not None and c.mask is not None:
            raise InputError(f"{where}: give 'centre' or 'mask', not both")
        try:
            if c.centre is not None:
                body = centre_from_coordinates(c.centre, vs, shape, units=c.centre_units)
            elif c.mask is not None:
                from dvcpipe.paths import read_mask

                m = read_mask(c.mask)
                if m.shape != shape:
                    raise InputError(f"mask {c.mask} has shape {m.shape}, the stacks "
                                     f"{shape}")
                body = centre_from_mask(m, vs)
            else:
                if inp.cell_channel is None:
                    raise InputError("no 'centre' or 'mask', and 'input.cell_channel' is "
                                     "not set")
                if cell_volume is None:
                    cells = read_stacks(inp.stacks[:1], channel=inp.cell_channel,
                                        voxel_size=vs, axes=inp.axes)
                    cell_volume = cells.data[0]
                body = centre_from_channel(cell_volume, vs, sigma_um=c.sigma_um)
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        bodies.append(body)
        if p.directions is not None:
            _check_paths_in_volume(body.centre_um, p, shape, vs, where)

    masks = [b.mask for b in bodies if b.mask is not None]
    mask = np.logical_or.reduce(masks) if (masks and config.dvc.mask_cells) else None

    noise = config.noise
    if noise.method == "repeat" and inp.repeat is None:
        raise InputError("'noise.method' = 'repeat' needs 'input.repeat' (a repeat scan of "
                         "the reference)")
    if noise.method == "given":
        if noise.sd_um is None:
            raise InputError("'noise.method' = 'given' needs 'noise.sd_um'")
        _check_positive(noise.sd_um, "noise.sd_um")
    elif noise.sd_um is not None:
        raise InputError(f"'noise.sd_um' is used only with noise.method = 'given' (method is "
                         f"'{noise.method}')")
    if inp.repeat is not None:
        rep = read_stacks([inp.repeat], channel=inp.channel, voxel_size=vs, axes=inp.axes)
        if tuple(rep.shape[1:]) != shape:
            raise InputError(f"'input.repeat' has volume shape {tuple(rep.shape[1:])}, the "
                             f"stacks {shape}")

    d = config.dvc
    settings = {k: v for k, v in {
        "preset": d.preset, "window": d.window, "spacing": d.spacing, "subpixel": d.subpixel,
        "interpolation": d.interpolation, "max_iterations": d.max_iterations,
        "tolerance": d.tolerance, "min_quality": d.min_quality,
    }.items() if v is not None}
    from dvcpipe.dvc import PRESETS

    if d.preset not in PRESETS:
        raise InputError(f"'dvc.preset' must be one of {', '.join(PRESETS)}; got {d.preset!r}")
    return _Plan(spec=spec, n_stacks=n_stacks, shape=shape, voxel_size=vs, bodies=bodies,
                 mask=mask, times=times, settings=settings)


def _check_paths_in_volume(centre, p: PathsConfig, shape, vs, where: str) -> None:
    """Given directions must stay inside the imaged volume (the grid is checked later)."""
    if p.truncate:
        return
    hi = (np.asarray(shape) - 1) * np.asarray(vs)
    for k, d in enumerate(p.directions):
        d = np.asarray(d, dtype=np.float64)
        norm = np.linalg.norm(d)
        if not norm > 0:
            raise InputError(f"'paths.directions[{k}]' is the zero vector")
        end = centre + p.length_um * d / norm
        if np.any(end < 0) or np.any(end > hi):
            raise InputError(
                f"{where}: path {k + 1} ({p.length_um:g} µm along {tuple(d)}) leaves the "
                f"volume; shorten 'paths.length_um' or set 'paths.truncate' = true"
            )


# ----------------------------------------------------------------------------- run

def _run_batch(tasks, **kwargs) -> dict[str, Any]:
    """`run_tasks`, with bad input found inside the tasks raised as one `InputError`.

    Every other task has finished (and been stored) by then, as `run_tasks` promises.
    """
    from dvcpipe.batch import BatchError, run_tasks

    try:
        return run_tasks(tasks, **kwargs)
    except BatchError as exc:
        bad = [(k, e) for k, e in exc.failures.items() if isinstance(e, InputError)]
        if len(bad) == len(exc.failures):
            key, err = bad[0]
            more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
            raise InputError(f"{key}: {err}{more}") from exc
        raise


def _store_attrs(config: Config, plan: _Plan) -> dict[str, Any]:
    """What a stored time point depends on: resuming needs all of it unchanged."""
    return {
        "inputs": plan.spec["files"],
        "channel": plan.spec["channel"],
        "voxel_size": list(plan.voxel_size),
        "stack_shape": [plan.n_stacks, *plan.shape],
        "dvc": to_plain(config.dvc),
        "cell_mask_voxels": int(plan.mask.sum()) if plan.mask is not None else 0,
    }


def run(
    config: Config,
    out_dir: Path,
    *,
    overwrite: bool = False,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    echo: bool = True,
) -> dict[str, Any]:
    """Run the experiment pipeline into `out_dir`.

    Parameters
    ----------
    config : Config
    out_dir : Path
        Receives the resumable store ``displacements.zarr`` (``.npz`` without zarr), the
        repeat-scan field ``repeat.zarr`` (with noise.method "repeat"), and `OUTPUTS`.
    overwrite : bool
        Replace earlier outputs and recompute every time point. Without it, finished
        outputs are never replaced and an interrupted run's time points are reused.
    scheduler : str, optional
        dask.distributed address for the time points and cells; default local processes.
    workers : int, optional
        Local processes (default: the usable CPUs; 1 runs in this process).
    progress : bool
        Show the batch's progress.
    echo : bool
        Print the fits and the summary.

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    from dvcpipe.batch import Task
    from dvcpipe.io.results import DisplacementStore, write_displacements

    out_dir = Path(out_dir)
    plan = _prepare(config)
    check_outputs_free([out_dir / name for name in OUTPUTS], overwrite)
    store_name, repeat_name = store_names()
    repeat_path = out_dir / repeat_name
    if overwrite and repeat_path.exists():
        import shutil

        if repeat_path.is_dir():
            shutil.rmtree(repeat_path)
        else:
            repeat_path.unlink()

    store = DisplacementStore(out_dir / store_name, plan.n_stacks - 1,
                              attrs=_store_attrs(config, plan), overwrite=overwrite)
    threads = None
    if scheduler is None:
        # Local worker processes split the cores between them instead of each running as
        # many numba threads as there are cores.
        from dvcpipe.batch import default_workers

        n_tasks = plan.n_stacks - 1 + (config.noise.method == "repeat")
        local = min(workers or default_workers(), n_tasks)
        threads = max(1, default_workers() // max(local, 1)) if local > 1 else None
    tasks = [Task(f"t{t}", correlate_time_point,
                  (plan.spec, t, plan.mask, plan.settings, threads))
             for t in range(1, plan.n_stacks)]
    if config.noise.method == "repeat":
        tasks.append(Task("repeat", correlate_repeat,
                          (plan.spec, str(config.input.repeat), plan.mask, plan.settings,
                           threads)))

    def is_done(key: str) -> bool:
        return repeat_path.exists() if key == "repeat" else store.is_done(int(key[1:]) - 1)

    def on_result(key: str, fld) -> None:
        if key == "repeat":
            write_displacements(repeat_path, [fld], attrs=_store_attrs(config, plan))
        else:
            store.write(int(key[1:]) - 1, fld)

    _run_batch(tasks, is_done=is_done, on_result=on_result, scheduler=scheduler,
               workers=workers, progress=progress, desc="time points")
    finished = store.finished()
    fields = [finished[k] for k in range(plan.n_stacks - 1)]
    return _analyse(config, plan, fields, repeat_path, out_dir, overwrite=overwrite,
                    scheduler=scheduler, progress=progress, echo=echo)


def sample_cell(fields, body, paths: PathsConfig, times: list[int], voxel_size, label: str):
    """u(r) of one cell over the chosen time points (a batch task).

    Returns
    -------
    RadialProfile
    """
    from dvcpipe.paths import radial_profile

    return radial_profile(fields, body, directions=paths.directions, n_paths=paths.n_paths,
                          length_um=paths.length_um, step_um=paths.step_um,
                          r_min_um=paths.r_min_um, times=[t - 1 for t in times],
                          truncate=paths.truncate, voxel_size=voxel_size, cell=label)


def _noise(config: Config, plan: _Plan, fields, repeat_path: Path, profiles) -> dict[str, Any]:
    import pandas as pd

    from dvcpipe.paths import estimate_noise, profile_noise

    method = config.noise.method
    table = pd.concat([p.table for p in profiles], ignore_index=True)
    if method == "given":
        return {"method": method, "point_sd_um": None, "sd_um": float(config.noise.sd_um)}
    if method == "repeat":
        from dvcpipe.io.results import read_displacements

        point = estimate_noise(read_displacements(repeat_path)[0], method="repeat")
    else:
        point = roughness_noise([fields[t - 1] for t in plan.times],
                                [b.centre_um for b in plan.bodies],
                                [_exclusion_radius(b, p) for b, p in zip(plan.bodies, profiles,
                                                                         strict=True)])
    return {"method": method, "point_sd_um": point, "sd_um": profile_noise(point, table)}


def roughness_noise(fields, centres_um, radii_um) -> float:
    """Median over `fields` of `estimate_noise` (roughness) away from every cell.

    Grid points within ``radii_um[i]`` of ``centres_um[i]`` are left out: near a cell the
    field bends too sharply for its second differences to be noise alone.
    """
    from dvcpipe.paths import estimate_noise

    per_time = []
    for f in fields:
        z, y, x = np.meshgrid(*f.grid, indexing="ij")
        near = np.zeros(f.shape, dtype=bool)
        for c, rad in zip(centres_um, radii_um, strict=True):
            near |= (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 < rad ** 2
        per_time.append(estimate_noise(f, exclude=near))
    return float(np.median(per_time))


def _exclusion_radius(body, profile) -> float:
    """Two body radii, or where the paths start for a bare centre."""
    return 2.0 * body.radius_um if body.radius_um else float(profile.paths.r_um[0])


def profile_from_displacements(
    path: str | Path,
    *,
    centre=None,
    centre_units: Literal["um", "voxel"] = "um",
    cell_channel: str | Path | None = None,
    cell_channel_index: int | None = None,
    cell_mask: str | Path | None = None,
    n_paths: int = 3,
    directions=None,
    length_um: float = 100.0,
    step_um: float | None = None,
    r_min_um: float | None = None,
    times: list[int] | None = None,
    truncate: bool = False,
    label: str = "1",
    noise: bool = True,
) -> tuple[Any, dict[str, Any] | None]:
    """u(r) of one cell from a stored correlation (``dvcpipe correlate`` or this pipeline).

    Parameters
    ----------
    path : path-like
        A ``.zarr`` directory or ``.npz`` file of `dvcpipe.io.DisplacementStore`; its
        attributes supply the voxel size (``voxel_size``) and, when present, the stack shape.
    centre, centre_units
        The cell centre (z, y, x) in µm or voxels; or else
    cell_channel, cell_channel_index
        A TIFF of the cell channel (its first time point is the reference) and the channel
        index in it, segmented by `dvcpipe.paths.centre_from_channel`; or else
    cell_mask
        A mask file (`dvcpipe.paths.read_mask`).
    n_paths, directions, length_um, step_um, r_min_um, truncate
        As in `dvcpipe.paths.make_paths`.
    times : list of int, optional
        Stack time points 1..T (field k is stack k + 1 against stack 0); default all.
    label : str
        The ``cell`` column's value.
    noise : bool
        Also estimate the noise from the fields' roughness.

    Returns
    -------
    (table, noise)
        The ``cell, r_um, u_um, u_sd, n_samples`` table and the roughness noise estimate
        ``{"method", "point_sd_um", "sd_um"}`` (``sd_um``: of the averaged u), or None.

    Raises
    ------
    InputError
        Not a finished store, no (or more than one) way to find the centre, no voxel size
        in the store, or any error of the centre and path functions.
    """
    from dvcpipe.io.results import read_displacements
    from dvcpipe.paths import (
        centre_from_channel,
        centre_from_coordinates,
        centre_from_mask,
        profile_noise,
        radial_profile,
        read_mask,
    )

    fields = read_displacements(path)
    attrs = fields[0].info.get("attrs", {})
    vs = attrs.get("voxel_size")
    if vs is None:
        raise InputError(f"{path}: the store records no voxel size ('voxel_size' attribute)")
    given = [x is not None for x in (centre, cell_channel, cell_mask)]
    if sum(given) != 1:
        raise InputError("give exactly one of --centre, --cell-channel, --cell-mask to place "
                         "the cell")
    if "stack_shape" in attrs:
        shape = tuple(attrs["stack_shape"][1:])
    else:
        # Without the stack's shape the grid's far corner bounds the volume from below.
        shape = tuple(round(g[-1] / d) + 1 for g, d in zip(fields[0].grid, vs, strict=True))
    if centre is not None:
        body = centre_from_coordinates(centre, vs, shape, units=centre_units)
    elif cell_mask is not None:
        body = centre_from_mask(read_mask(cell_mask), vs)
    else:
        from dvcpipe.io.stacks import read_stacks

        cells = read_stacks([cell_channel], channel=cell_channel_index, voxel_size=vs)
        body = centre_from_channel(cells.data[0], vs)
    n_fields = len(fields)
    if times is not None:
        bad = [t for t in times if not 1 <= t <= n_fields]
        if bad:
            raise InputError(f"--times {bad} out of range: {path} holds time points "
                             f"1..{n_fields} (0 is the reference)")
    prof = radial_profile(fields, body, directions=directions, n_paths=n_paths,
                          length_um=length_um, step_um=step_um, r_min_um=r_min_um,
                          times=None if times is None else [t - 1 for t in times],
                          truncate=truncate, voxel_size=vs, cell=label)
    if not noise:
        return prof.table, None
    point = roughness_noise([fields[k] for k in prof.times], [body.centre_um],
                            [_exclusion_radius(body, prof)])
    return prof.table, {"method": "roughness", "point_sd_um": point,
                        "sd_um": profile_noise(point, prof.table)}


def _analyse(config, plan, fields, repeat_path, out_dir, *, overwrite, scheduler, progress,
             echo) -> dict[str, Any]:
    import pandas as pd

    from dvcpipe.batch import Task
    from dvcpipe.pipelines import decay
    from dvcpipe.plots.decay import save_figure
    from dvcpipe.plots.field import plot_field_slice

    sel = {t - 1: fields[t - 1] for t in plan.times}
    # Sampling a cell takes well under a second: locally it runs in this process rather
    # than shipping every field to a worker; with a scheduler the cells go to the cluster.
    tasks = [Task(f"cell-{c.label}", sample_cell,
                  (fields, body, config.paths, plan.times, plan.voxel_size, c.label))
             for c, body in zip(config.cells, plan.bodies, strict=True)]
    profiles = _run_batch(tasks, scheduler=scheduler, workers=1, progress=progress,
                          desc="cells")
    profiles = [profiles[t.key] for t in tasks]
    tables = [p.table for p in profiles]
    noise = _noise(config, plan, fields, repeat_path, profiles)

    table = pd.concat(tables, ignore_index=True)
    paths_info = {
        c.label: {"centre_um": b.centre_um.tolist(), "centre_method": b.method,
                  "radius_um": b.radius_um,
                  "directions_zyx": p.paths.directions.tolist(),
                  "lengths_um": p.paths.lengths_um.tolist(),
                  "r_um": [float(p.paths.r_um[0]), float(p.paths.r_um[-1])]}
        for c, b, p in zip(config.cells, plan.bodies, profiles, strict=True)
    }
    f = config.fit
    dcfg = decay.Config(input=out_dir / "profiles.csv", fit=decay.FitOptions(
        method=f.method, reference_power=f.reference_power, r_min=f.r_min, r_max=f.r_max,
        noise_sd=noise["sd_um"], n_boot=f.n_boot, seed=f.seed))
    # The fits go to a temporary directory that replaces decay/ only when complete, and the
    # files below are written after it: a failing fit leaves no analysis output behind, so
    # a rerun needs no --overwrite (which would also redo the correlation).
    with atomic_dir(out_dir / "decay") as tmp:
        fit_summary = decay.run(dcfg, tmp, overwrite=True, table=table, echo=False)
        fits = pd.read_csv(tmp / "fits.csv")
    if echo:
        print(decay.format_table(fits, fit_summary))
    last = plan.times[-1]
    fig = plot_field_slice(fields[last - 1], centre_um=plan.bodies[0].centre_um,
                           paths=profiles[0].paths,
                           title=f"time point {last}: |u| through cell "
                                 f"{config.cells[0].label}")
    with atomic_path(out_dir / "profiles.csv") as tmp:
        table.to_csv(tmp, index=False, float_format="%.6g")
    _write_json(out_dir / "paths.json", paths_info)
    save_figure(fig, out_dir / "field.png")

    converged = {int(k + 1): bool(fld.converged) for k, fld in sel.items()}
    summary = {
        "n_mean": fit_summary["n_mean"],
        "n_sd": fit_summary["n_sd"],
        "fit": fit_summary,
        "noise": noise,
        "times": plan.times,
        "cells": [c.label for c in config.cells],
        "dvc_converged": converged,
        "dvc_all_converged": all(converged.values()),
        "valid_fraction": {int(k + 1): float(fld.valid.mean()) for k, fld in sel.items()},
    }
    _write_json(out_dir / "summary.json", summary)
    if echo and not summary["dvc_all_converged"]:
        bad = [t for t, ok in converged.items() if not ok]
        print(f"WARNING: the correlation of time point(s) {bad} did not converge; "
              f"check them before using these fits")
    return summary


def _write_json(path: Path, data: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(to_plain(data), indent=2) + "\n")



# ----------------------------------------------------------------------------- synthetic

def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str | Path):
        return json.dumps(str(v))
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def experiment_toml(sections: dict[str, Any], comment: str = "") -> str:
    """TOML text of an experiment file from ``{section: {key: value}}`` (``cells``: a list).

    Top-level scalars (e.g. ``kind``) come first; values are plain numbers, strings, bools
    and lists of them.
    """
    lines = [f"# {line}" if line else "#" for line in comment.splitlines()]
    tables = {k: v for k, v in sections.items() if isinstance(v, dict | list)}
    lines += [f"{k} = {_toml_value(v)}" for k, v in sections.items() if k not in tables]
    for name, body in tables.items():
        for entry in (body if isinstance(body, list) else [body]):
            lines += ["", f"[[{name}]]" if isinstance(body, list) else f"[{name}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in entry.items() if v is not None]
    return "\n".join(lines) + "\n"


def write_synthetic_experiment(
    directory: str | Path,
    *,
    shape: tuple[int, int, int] = (48, 128, 128),
    voxel_size: tuple[float, float, float] = (2.0, 1.0, 1.0),
    cell_radius_um: float = 5.0,
    u0_um: tuple[float, ...] = (0.8, 1.6, 2.4),
    n: float = 0.5,
    density: float = 0.05,
    psf_sigma_um: tuple[float, float, float] = (1.2, 0.6, 0.6),
    photons: float = 200.0,
    repeat: bool = True,
    seed: int = 0,
    stack_prefix: str = "stacks",
) -> dict[str, Any]:
    """Write a synthetic confocal time series of a contracting cell in a fibrous gel.

    Stack 0 is the relaxed gel; stack t (t = 1..len(u0_um)) is the same fibre network
    displaced by ``u = -u0_um[t-1] (a/r)^n r_hat`` around a cell of radius a at the volume's
    centre (fibres themselves are moved, then imaged with fresh noise). Each stack is an
    ImageJ TIFF ``<stack_prefix>/t<t>.tif`` with two channels (0: gel, 1: cell) and its voxel
    size; ``repeat.tif`` (with `repeat`) is a second scan of stack 0's gel with new noise.
    ``truth.json`` records the field and ``experiment.toml`` (from `demo_sections`) runs
    the experiment pipeline on these files.

    Returns
    -------
    dict
        The truth: centre (µm), radius, u0 per time point, n, voxel size, files.
    """
    import tifffile

    from dvcpipe import synthetic

    directory = Path(directory)
    vs = tuple(float(v) for v in voxel_size)
    centre = tuple(float((s - 1) * d / 2.0) for s, d in zip(shape, vs, strict=True))
    fibres = synthetic.fibre_network(shape, vs, density=density, seed=seed,
                                     exclude=(centre, cell_radius_um))
    amplitudes = (0.0, *map(float, u0_um))
    files = []

    def write(path: Path, channels: list[np.ndarray]) -> None:
        data = np.stack(channels, axis=1) if len(channels) > 1 else channels[0]
        with atomic_path(path) as tmp:
            tifffile.imwrite(tmp, data.astype(np.float32), imagej=True,
                             resolution=(1.0 / vs[2], 1.0 / vs[1]),
                             metadata={"axes": "ZCYX" if len(channels) > 1 else "ZYX",
                                       "spacing": vs[0], "unit": "um"})

    for t, u0 in enumerate(amplitudes):
        field_fn = synthetic.contracting_cell(centre, cell_radius_um, u0, n) if u0 else None
        gel = synthetic.render(fibres, shape, vs, displacement=field_fn,
                               psf_sigma_um=psf_sigma_um, photons=photons,
                               seed=seed * 1000 + t)
        # The contracting cell shrinks by u0; its centre stays.
        cell = synthetic.render_cell(shape, vs, centre, cell_radius_um - u0,
                                     psf_sigma_um=psf_sigma_um, photons=photons,
                                     seed=seed * 1000 + 500 + t)
        path = directory / stack_prefix / f"t{t}.tif"
        write(path, [gel, cell])
        files.append(path)
    truth = {
        "field": "u = -u0 (a/r)^n r_hat for r >= a",
        "centre_um": list(centre), "cell_radius_um": cell_radius_um,
        "u0_um": list(amplitudes[1:]), "n": n, "voxel_size_um": list(vs),
        "shape": list(shape), "stacks": [str(p.relative_to(directory)) for p in files],
    }
    if repeat:
        gel = synthetic.render(fibres, shape, vs, psf_sigma_um=psf_sigma_um, photons=photons,
                               seed=seed * 1000 + 999)
        write(directory / "repeat.tif", [gel])
        truth["repeat"] = "repeat.tif"
    _write_json(directory / "truth.json", truth)
    text = experiment_toml(demo_sections(truth), comment=(
        "Synthetic experiment written by `dvcpipe demo`; truth in truth.json.\n"
        "Run it with: dvcpipe run experiment.toml --out results"))
    with atomic_path(directory / "experiment.toml") as tmp:
        tmp.write_text(text)
    return truth


def demo_sections(truth: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Experiment-file sections for a `write_synthetic_experiment` directory (its defaults).

    DVC windows of 12 µm (6 z-voxels of 2 µm, 12 x-y voxels of 1 µm) on a 4 µm grid;
    eight paths from 24 µm (two windows, clear of the near field that the window smooths)
    to 54 µm (inside the grid of the 128 µm wide volume); noise from the repeat scan.
    `prefix` is put before every file name (e.g. ``"../out/demo/"``).
    """
    return {
        "kind": "experiment",
        "input": {"stacks": [prefix + s for s in truth["stacks"]], "channel": 0,
                  "cell_channel": 1,
                  "repeat": prefix + truth["repeat"] if "repeat" in truth else None},
        "dvc": {"preset": "balanced", "window": [6, 12, 12], "spacing": [2, 4, 4]},
        "cells": [{"label": "demo"}],
        "paths": {"n_paths": 8, "length_um": 54.0, "r_min_um": 24.0},
        "noise": {"method": "repeat" if "repeat" in truth else "roughness"},
        "fit": {"method": "log", "n_boot": 1000, "seed": 0},
    }
