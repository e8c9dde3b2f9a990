"""Pipeline kind ``study``: one experiment over several series, pooled into one result.

A series is one field of view imaged over time (its own stacks or finished correlation, and
its own cells). The file shares the analysis settings between the series and lists them::

    kind = "study"

    [dvc]                      # shared by every series: the experiment kind's sections
    preset = "balanced"
    [paths]
    n_paths = 8
    [noise]
    method = "roughness"
    [fit]
    n_boot = 1000

    [[series]]
    name = "dish1"             # names the output directory out/dish1/
    [series.input]             # the experiment kind's [input]: stacks or store, channels...
    stacks = ["dish1/t0.tif", "dish1/t1.tif", "dish1/t2.tif"]
    channel = 0
    [[series.cells]]           # the experiment kind's [[cells]]
    label = "c1"
    centre = [31.0, 47.5, 47.5]
    [[series.cells]]
    label = "c2"
    centre = [31.0, 20.0, 70.0]

    [[series]]
    name = "dish2"
    [series.input]
    store = "dish2/displacements.zarr"
    [[series.cells]]
    label = "c1"
    centre = [30.0, 40.0, 40.0]

The sections ``[dvc]``, ``[paths]``, ``[noise]``, ``[drift]``, ``[neighbours]``, ``[transfer]``
and ``[fit]`` have the schemas of the experiment kind (`dvcpipe.pipelines.experiment`); a
series may carry its own ``noise`` table (a repeat scan of its own) and
``[[series.placed]]`` (each cell's paths as placed, what `resolve` records). Relative
paths are relative to the file.

Each series runs as an experiment (`series_config`) through `dvcpipe.pipelines.run_pipeline`
into ``out_dir/<name>/``, with every output of that kind. A rerun resumes: a series whose
``config.resolved.json`` (written only after it succeeded) is what its current configuration
resolves to is not run again, and an unfinished one keeps its stored time points. A series
that fails does not stop the others: the pooled outputs of the finished ones are written,
then the failures are raised together (`dvcpipe.batch.BatchError`), as in the ``collection``
kind.

Parallelism: the series are `dvcpipe.batch` tasks, on local processes (``workers``, default
the usable CPUs) or on a dask.distributed cluster (``scheduler``). When several series run
at once, each runs its time points one after the other in its own process (one worker, and
locally its share of the CPUs' threads), so the machine is not oversubscribed. When one
series is left to run, or ``workers = 1``, the series run one at a time in this process and
each fans its time points out with ``scheduler`` / ``workers`` as the experiment kind does.

Pooled outputs in ``out_dir`` (rebuilt from the series' directories on every run):
``fits.csv`` (every cell of every finished series: a ``series`` column, then the columns of
the series' ``decay/fits.csv``), ``overview.png`` (every cell's u(r) on one log–log plot with
its fit, titled with the mean n ± SD over the ok cells), ``summary.json`` (the pooled n and
each series' status, time, fits, noise and paths) and ``config.resolved.json``.

Public surface
--------------
Config (series: Series, dvc, paths, noise, fit), Series (name, input, cells, placed,
noise), series_config(config, series) -> experiment.Config, run(config, out_dir, ...) ->
dict, resolve(config, summary) -> Config, OUTPUTS
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from dvcpipe.atomic import atomic_path, json_safe, write_json
from dvcpipe.batch import (
    BatchError,
    Task,
    default_workers,
    run_tasks,
    thread_limit,
    threads_per_worker,
)
from dvcpipe.errors import InputError
from dvcpipe.fit import (
    FITS_COLUMNS,
    CellDecay,
    DecayResult,
    FiniteDomainFit,
    FitOptions,
    PowerInterval,
    PowerLawFit,
)
from dvcpipe.paths import PathSpec
from dvcpipe.pipelines import experiment, run_pipeline
from dvcpipe.pipelines.experiment import (
    CellPaths,
    DriftConfig,
    DVCConfig,
    InputConfig,
    NeighboursConfig,
    NoiseConfig,
    TransferConfig,
)
from dvcpipe.pipelines.rundir import RESOLVED_CONFIG, SUMMARY, RunDirectory
from dvcpipe.plots.decay import plot_decay, save_figure
from dvcpipe.workflow import CellSpec

__all__ = ["OUTPUTS", "Config", "Series", "resolve", "run", "series_config"]

OUTPUTS = ("fits.csv", "overview.png", "summary.json")
_RESERVED = {*OUTPUTS, RESOLVED_CONFIG}
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


@dataclass(frozen=True)
class Series:
    """One series of the study: its input and its cells.

    ``name`` names its output directory (letters, digits, ``_``, ``.``, ``-``); ``input``
    and ``cells`` are the experiment kind's; ``noise``, when given, replaces the study's
    ``[noise]`` for this series; ``placed`` overrides the paths of named cells.
    """

    name: str
    input: InputConfig
    cells: list[CellSpec] = field(default_factory=lambda: [CellSpec()])
    placed: list[CellPaths] = field(default_factory=list)
    noise: NoiseConfig | None = None

    def __post_init__(self) -> None:
        if not _NAME.fullmatch(self.name) or self.name.lower() in _RESERVED:
            raise InputError(f"'series.name' {self.name!r} must be a directory name of "
                             "letters, digits, '_', '.', '-' (and not a pooled output's)")


@dataclass(frozen=True)
class Config:
    """A study pipeline file (``kind = "study"``): shared settings and the series."""

    series: list[Series]
    kind: Literal["study"] = "study"
    dvc: DVCConfig = field(default_factory=DVCConfig)
    paths: PathSpec = field(default_factory=PathSpec)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    drift: DriftConfig = field(default_factory=DriftConfig)
    neighbours: NeighboursConfig = field(default_factory=NeighboursConfig)
    transfer: TransferConfig = field(default_factory=TransferConfig)
    fit: FitOptions = field(default_factory=FitOptions)

    def __post_init__(self) -> None:
        if not self.series:
            raise InputError("'series' must list at least one series ([[series]] tables)")
        names = [s.name.lower() for s in self.series]
        dup = sorted({s.name for s in self.series if names.count(s.name.lower()) > 1})
        if dup:
            raise InputError(f"'series.name' repeats {', '.join(dup)}; each names an output "
                             "directory")


def series_config(config: Config, series: Series) -> experiment.Config:
    """The experiment that one series of `config` runs (e.g. to rerun it on its own)."""
    return experiment.Config(input=series.input, dvc=config.dvc, cells=series.cells,
                             paths=config.paths, placed=series.placed,
                             noise=series.noise or config.noise, drift=config.drift,
                             neighbours=config.neighbours, transfer=config.transfer,
                             fit=config.fit)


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
    """Run every series as an experiment into ``out_dir/<name>/`` and pool the fits.

    Parameters
    ----------
    config : Config
    out_dir : Path
        Receives one directory per series and `OUTPUTS`.
    overwrite : bool
        Run every series again from the start and replace their outputs.
    scheduler, workers, progress
        dask.distributed address, local worker processes, progress bars (module docstring:
        series in parallel, or one at a time with their time points in parallel).
    echo : bool
        Print each series' status and the pooled n.

    Returns
    -------
    dict
        The summary written to ``summary.json``.

    Raises
    ------
    InputError
        Pooled outputs exist that are not a study's (and not `overwrite`).
    BatchError
        After the pooled outputs of the finished series are written, if any series failed.
    """
    out_dir = Path(out_dir)
    _check_outputs(out_dir, overwrite)
    configs = {s.name: series_config(config, s) for s in config.series}
    todo = [name for name, c in configs.items()
            if overwrite or not _finished(c, out_dir / name)]
    local = min(workers or default_workers(), len(todo))
    parallel = len(todo) > 1 and (scheduler is not None or local > 1)
    # overwrite, scheduler, workers, threads, progress of each series. Positional: a dask
    # submit would take keywords such as `workers` for its own.
    inner = (overwrite, None if parallel else scheduler, 1 if parallel else workers,
             threads_per_worker(workers, len(todo)) if parallel and scheduler is None
             else None, progress and not parallel)
    tasks = [Task(name, _run_series, (configs[name], str(out_dir / name), *inner))
             for name in todo]
    seconds: dict[str, float] = {}
    failures: dict[str, BaseException] = {}
    try:
        run_tasks(tasks, on_result=seconds.__setitem__,
                  scheduler=scheduler if parallel else None,
                  workers=workers if parallel else 1, progress=progress, desc="series")
    except BatchError as exc:
        failures = exc.failures
    status = {name: ("failed" if name in failures else "ok" if name in todo
                     else "done before") for name in configs}
    summary = _pool(config, out_dir, status, seconds, failures)
    if echo:
        print(_format(summary))
    if failures:
        raise BatchError(failures)
    return summary


def resolve(config: Config, summary: dict[str, Any]) -> Config:
    """The configuration that reruns this study exactly.

    Each series with its cells' paths as placed and its noise as measured
    (`dvcpipe.pipelines.experiment.resolve`); rerun into the same directory, every series
    is found finished.
    """
    series = []
    for s in config.series:
        done = experiment.resolve(series_config(config, s), summary["series"][s.name])
        series.append(dataclasses.replace(s, placed=done.placed, noise=done.noise))
    return dataclasses.replace(config, series=series)


def _run_series(config: experiment.Config, out_dir: str, overwrite: bool,
                scheduler: str | None, workers: int | None, threads: int | None,
                progress: bool) -> float:
    """Run one series (a `dvcpipe.batch` task); returns its wall time in seconds."""
    t0 = time.perf_counter()
    try:
        with thread_limit(threads):
            run_pipeline(config, out_dir, overwrite=overwrite, scheduler=scheduler,
                         workers=workers, progress=progress, echo=False)
    except BatchError as exc:
        # Failed time points: as a plain error, which travels back from a worker process.
        raise RuntimeError(str(exc)) from None
    return time.perf_counter() - t0


def _check_outputs(out_dir: Path, overwrite: bool) -> None:
    """Refuse to replace pooled outputs unless they are a study's (rebuilt on each run)."""
    run_dir = RunDirectory(out_dir)
    run_dir.check_free()
    try:
        ours = json.loads((out_dir / SUMMARY).read_text()).get("kind") == "study"
    except (OSError, ValueError, AttributeError):
        ours = False
    if not ours:
        run_dir.check_free(OUTPUTS, overwrite)


def _finished(config: experiment.Config, target: Path) -> bool:
    """Whether ``target`` holds the finished outputs of this very experiment.

    Its ``config.resolved.json`` must be what `config` resolves to with the recorded
    summary (`RunDirectory.finished`), what `resolve` replaces must agree too
    (`_agrees`), and the files the pooled outputs read must be there.
    """
    return RunDirectory(target).finished(
        config, experiment.resolve, agrees=_agrees,
        needs=("profiles.csv", f"{config.decay_dir}/fits.csv"))


def _agrees(config: experiment.Config, again: experiment.Config,
            summary: dict[str, Any]) -> bool:
    """Whether the recorded noise and paths are what `config` asks for.

    The noise: the very noise measured, or the same method to measure it; the paths: those
    of every cell `config` places. (`experiment.resolve` puts the recorded ones in `again`,
    so the record alone matches any noise method and any placed paths.)
    """
    method = summary["noise"]["method"]
    noise_same = config.noise == again.noise or (config.noise.method != "given"
                                                 and config.noise.method == method)
    placed = {p.label: json_safe(p.paths) for p in again.placed}
    placed_same = all(placed.get(p.label) == json_safe(p.paths) for p in config.placed)
    return noise_same and placed_same


def _pool(config: Config, out_dir: Path, status: dict[str, str], seconds: dict[str, float],
          failures: dict[str, BaseException]) -> dict[str, Any]:
    """Write the pooled fits, overview figure and summary of the finished series."""
    frames, cells, per_series = [], {}, {}
    for s in config.series:
        entry: dict[str, Any] = {"status": status[s.name],
                                 "seconds": round(float(seconds.get(s.name, 0.0)), 3)}
        per_series[s.name] = entry
        if s.name in failures:
            exc = failures[s.name]
            entry["error"] = f"{type(exc).__name__}: {exc}".splitlines()[0]
            continue
        target = out_dir / s.name
        own = json.loads((target / SUMMARY).read_text())
        fits = pd.read_csv(target / series_config(config, s).decay_dir / "fits.csv",
                           dtype={"cell": str})
        profiles = pd.read_csv(target / "profiles.csv", dtype={"cell": str, "path": str})
        entry.update(n_mean=own["n_mean"], n_sd=own["n_sd"],
                     n_cells=own["fit"]["n_cells"], n_cells_ok=own["fit"]["n_cells_ok"],
                     dvc_all_converged=own["dvc_all_converged"], noise=own["noise"],
                     placed=own["placed"])
        for row in fits.itertuples(index=False):
            cells[f"{s.name}/{row.cell}"] = _recorded_cell(row, profiles, own["fit"])
        fits.insert(0, "series", s.name)
        frames.append(fits)
    table = (pd.concat(frames, ignore_index=True) if frames
             else pd.DataFrame(columns=["series", *FITS_COLUMNS]))
    ok = table[table["ok"].astype(bool)] if len(table) else table
    pooled = {
        "kind": "study",
        "n_mean": _mean(ok, "n"), "n_sd": _sd(ok, "n"),
        "ratio_mean": _mean(ok, "rms_ratio"), "ratio_sd": _sd(ok, "rms_ratio"),
        "n_cells": len(table), "n_cells_ok": len(ok), "method": config.fit.method,
        "series_pooled": [n for n in per_series if n not in failures],
        "series_failed": list(failures), "series": per_series,
    }
    # The figure is drawn before anything is written; it needs at least one cell.
    figure = None
    if cells:
        result = DecayResult(cells=cells, fits=table, summary=pooled,
                             options=dataclasses.replace(config.fit, noise_sd=None))
        figure = plot_decay(result)
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_dir / "fits.csv") as tmp:
        table.to_csv(tmp, index=False, float_format="%.6g")
    if figure is not None:
        save_figure(figure, out_dir / "overview.png")
    else:  # no series finished: an earlier run's figure would mislead
        (out_dir / "overview.png").unlink(missing_ok=True)
    write_json(out_dir / SUMMARY, pooled)
    return pooled


def _recorded_cell(row: Any, profiles: Any, fit: dict[str, Any]) -> Any:
    """A cell's fit as its series recorded it, to draw: fits.csv's numbers, profiles' points.

    The points are the averaged u(r) the fit used (``path = mean``, ``used``, inside the
    fit's r range) with error bars u_sd / sqrt(n_samples), as in the series' own figure.
    """
    nan = float("nan")
    pts = profiles[(profiles["cell"] == row.cell) & (profiles["path"] == "mean")
                   & profiles["used"].astype(bool)]
    r = pts["r_um"].to_numpy(float)
    keep = np.ones(r.size, dtype=bool)
    if fit.get("r_min_um") is not None:
        keep &= r >= fit["r_min_um"]
    if fit.get("r_max_um") is not None:
        keep &= r <= fit["r_max_um"]
    pts = pts[keep]
    common = {"method": fit["method"], "message": "", "n_points": int(row.n_points)}
    power = PowerLawFit(A=row.A, n=row.n, A_stderr=row.A_stderr, n_stderr=row.n_stderr,
                        cov_A_n=row.cov_A_n, corr_A_n=row.corr_A_n, rms=row.rms_power,
                        aic=row.aic, bic=row.bic, n_fixed=False, success=bool(row.converged),
                        **common)
    reference = PowerLawFit(A=row.A_reference, n=fit["reference_power"], A_stderr=nan,
                            n_stderr=nan, cov_A_n=nan, corr_A_n=nan, rms=row.rms_reference,
                            aic=row.aic_reference, bic=row.bic_reference, n_fixed=True,
                            success=bool(row.converged), **common)
    finite = FiniteDomainFit(A=row.fd_A, n=row.fd_n, B=row.fd_B, A_stderr=nan,
                             n_stderr=row.fd_n_stderr, B_stderr=nan, rms=row.rms_finite,
                             success=bool(row.fd_converged), **common)
    # The resamples themselves are not recorded, only the interval they gave.
    interval = PowerInterval(low=row.n_ci_low, high=row.n_ci_high, samples=np.empty(0),
                             n_success=int(row.boot_success), resampled=fit["interval"],
                             confidence=fit["confidence"])
    return CellDecay(power=power, reference=reference, finite=finite, interval=interval,
                     r=pts["r_um"].to_numpy(float), u=pts["u_um"].to_numpy(float),
                     u_err=(pts["u_sd"] / np.sqrt(pts["n_samples"])).to_numpy(float),
                     ok=bool(row.ok), reason="" if row.ok else str(row.reason))


def _mean(table: Any, column: str) -> float:
    return float(table[column].mean()) if len(table) else float("nan")


def _sd(table: Any, column: str) -> float:
    """Sample SD (ddof = 1) over cells, as the per-series summaries; NaN below two."""
    return float(table[column].std(ddof=1)) if len(table) > 1 else float("nan")


def _format(summary: dict[str, Any]) -> str:
    """Each series' status and fits, then the pooled n (the terminal report)."""
    lines = ["series      status       cells ok   n (mean ± SD)    seconds"]
    for name, s in summary["series"].items():
        fits = (f"{s['n_cells_ok']} of {s['n_cells']}".ljust(11)
                + f"{_num(s['n_mean'])} ± {_num(s['n_sd'])}".ljust(16)
                if "n_cells" in s else "")
        lines.append(f"{name[:11]:<12}{s['status']:<13}{fits:<27}{s['seconds']:>8.1f}"
                     + (f"  {s['error']}" if "error" in s else ""))
    lines.append(f"n = {_num(summary['n_mean'])} ± {_num(summary['n_sd'])} (mean ± SD over "
                 f"the {summary['n_cells_ok']} ok cells of {summary['n_cells']} in "
                 f"{len(summary['series_pooled'])} series)")
    return "\n".join(lines)


def _num(value: float | None) -> str:
    """Three decimals; NaN (``null`` once read back from JSON) as ``nan``."""
    return "nan" if value is None else f"{value:.3f}"
