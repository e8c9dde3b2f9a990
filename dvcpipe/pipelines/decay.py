"""The decay job: a ``cell, r_um, u_um`` table → fits.csv, summary.json, decay.png.

Pipeline kind ``"decay"``; the `dvcpipe decay` command builds the same `Config` from its
options.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from scipy.stats import norm

from dvcpipe.atomic import atomic_path, write_json
from dvcpipe.fit import DecayResult, fit_cells
from dvcpipe.fit.options import FitOptions
from dvcpipe.io.tables import read_decay_table
from dvcpipe.pipelines import run_pipeline
from dvcpipe.pipelines.rundir import RESOLVED_CONFIG, SUMMARY, RunDirectory
from dvcpipe.plots.decay import plot_decay, save_figure

__all__ = ["OUTPUTS", "Config", "fit_into", "format_table", "run", "with_cells_info"]

# config.resolved.json is written by `run_pipeline` once `run` has returned.
OUTPUTS = ("fits.csv", SUMMARY, "decay.png", RESOLVED_CONFIG)


@dataclass(frozen=True)
class Config:
    """A decay pipeline file.

    ``kind = "decay"``, ``input`` (CSV) and a ``[fit]`` table (`dvcpipe.fit.FitOptions`).
    """

    input: Path
    kind: Literal["decay"] = "decay"
    fit: FitOptions = field(default_factory=FitOptions)


def run(
    config: Config,
    out_dir: Path,
    *,
    overwrite: bool = False,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    table: pd.DataFrame | None = None,
    samples: pd.DataFrame | None = None,
    echo: bool = True,
    cells_dir: Path | None = None,
    cells_info: pd.DataFrame | None = None,
    shapes: dict | None = None,
) -> dict[str, Any]:
    """Fit the table named by `config` and write the outputs into `out_dir`.

    Run through `dvcpipe.pipelines.run_pipeline`, which then writes ``config.resolved.json``;
    called alone, `run` writes the other `OUTPUTS`.

    Parameters
    ----------
    config : Config
    out_dir : Path
        Receives `OUTPUTS`; nothing is written if any input check fails.
    overwrite : bool
        Replace existing outputs.
    scheduler, workers, progress
        Accepted for the pipeline protocol; six cells fit in seconds in this process.
    table : DataFrame, optional
        Use this table instead of reading ``config.input`` (e.g. profiles sampled from a
        displacement field).
    samples : DataFrame, optional
        ``cell, unit, r_um, u_um``: the independent units behind `table`'s means (e.g. one
        radial path each), resampled for the interval (`dvcpipe.fit.fit_cells`).
    echo : bool
        Print the fits table and summary.
    cells_dir : Path, optional
        With several cells, also draw each one alone (its points, fit and interval of n)
        into ``cells_dir/<label>/decay.png``.
    cells_info : DataFrame, optional
        One row per cell (column ``cell``): its columns are added to fits.csv (e.g. the
        centre ``z_um, y_um, x_um`` and ``radius_um``); a column ``n_neighbour_sd`` (the SD
        of n that other cells' fitted fields carry) widens the interval (`with_cells_info`).
    shapes : dict, optional
        Instrument models by cell (`dvcpipe.fit.fit_cells`), e.g. the correlation window's
        averaging (`dvcpipe.paths.window_shape`).

    Returns
    -------
    dict
        The summary written to summary.json.
    """
    out_dir = Path(out_dir)
    RunDirectory(out_dir).check_free(OUTPUTS, overwrite)
    if table is None:
        table = read_decay_table(config.input)
    result = fit_cells(table, config.fit, samples=samples, shapes=shapes)
    if cells_info is not None:
        result = with_cells_info(result, cells_info)
    summary = {**result.summary, "input": str(config.input)}
    fig = plot_decay(result)
    # Every figure is drawn before anything is written: a failing plot leaves no output.
    own = {} if cells_dir is None or len(result.cells) < 2 else {
        label: plot_decay(_one_cell(result, label)) for label in result.cells}

    with atomic_path(out_dir / "fits.csv") as tmp:
        result.fits.to_csv(tmp, index=False, float_format="%.6g")
    write_json(out_dir / SUMMARY, summary)
    save_figure(fig, out_dir / "decay.png")
    for label, cell_fig in own.items():
        save_figure(cell_fig, Path(cells_dir) / str(label) / "decay.png")
    if echo:
        print(format_table(result.fits, summary))
        print(f"wrote {', '.join(str(out_dir / n) for n in OUTPUTS)}")
    return summary


def with_cells_info(result: DecayResult, info: pd.DataFrame) -> DecayResult:
    """`result` with `info`'s columns beside each cell's fit, its interval widened.

    A column ``n_neighbour_sd`` (σ, an SD of n from a source the resampling of the fit did
    not see) is added in quadrature: ``n_stderr`` becomes sqrt(se² + σ²) and each side of
    the interval, at its distance h from n, becomes sqrt(h² + (z σ)²), z the normal quantile
    of the interval's confidence.
    """
    extra = info.copy()
    extra["cell"] = extra["cell"].astype(str)
    fits = result.fits.assign(cell=result.fits["cell"].astype(str))
    fits = fits.merge(extra, on="cell", how="left", validate="one_to_one")
    if "n_neighbour_sd" in fits:
        sd = fits["n_neighbour_sd"].fillna(0.0).to_numpy(dtype=float)
        z = float(norm.ppf(0.5 + 0.5 * result.options.confidence))
        n = fits["n"].to_numpy(dtype=float)
        with np.errstate(invalid="ignore"):
            fits["n_stderr"] = np.hypot(fits["n_stderr"].to_numpy(dtype=float), sd)
            fits["n_ci_low"] = n - np.hypot(n - fits["n_ci_low"].to_numpy(dtype=float),
                                            z * sd)
            fits["n_ci_high"] = n + np.hypot(fits["n_ci_high"].to_numpy(dtype=float) - n,
                                             z * sd)
    fits = fits.assign(cell=result.fits["cell"].to_numpy())
    return replace(result, fits=fits)


def _one_cell(result: DecayResult, label: Any) -> DecayResult:
    """`result` restricted to one cell: its own figure, titled with its n and interval."""
    return replace(result, cells={label: result.cells[label]},
                   fits=result.fits[result.fits["cell"] == label])


def fit_into(out_dir: Path, subdir: str, config: Config, *, table: pd.DataFrame,
             samples: pd.DataFrame | None = None, cells_dir: Path | None = None,
             cells_info: pd.DataFrame | None = None,
             shapes: dict | None = None) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Fit `table` and put the outputs in ``out_dir / subdir`` once all of them are written.

    ``subdir`` names a directory of its own (replaced whole), or is ``"."`` for `out_dir`
    itself, where the caller's summary stands for the fits' (no ``summary.json`` goes
    there). `cells_dir`, `cells_info` and `shapes` are passed to `run`, through
    `run_pipeline` (which records `config` in ``config.resolved.json``). Returns the fits
    table and the summary.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if Path(config.input).is_relative_to(out_dir):
        # Recorded relative to the run directory: it may be built elsewhere and moved in
        # whole (`dvcpipe.atomic.replaced_dir`), and stays readable where it is moved.
        config = replace(config, input=Path(config.input).relative_to(out_dir))
    tmp = Path(tempfile.mkdtemp(prefix=".decay.", dir=out_dir))
    try:
        summary = run_pipeline(config, tmp, overwrite=True, table=table, samples=samples,
                               echo=False, cells_dir=cells_dir, cells_info=cells_info,
                               shapes=shapes)
        fits = pd.read_csv(tmp / "fits.csv")
        target = out_dir / subdir
        if target.resolve() != out_dir.resolve():
            if target.exists():
                shutil.rmtree(target)
            os.replace(tmp, target)
        else:
            for item in tmp.iterdir():
                if item.name != SUMMARY:
                    os.replace(item, target / item.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return fits, summary


def format_table(fits: pd.DataFrame, summary: dict[str, Any]) -> str:
    """A terminal table of the per-cell fits, their verdicts and the mean ± SD over ok cells.

    `fits` may come back from fits.csv, where an empty reason reads as NaN.
    """
    ref_power = summary["reference_power"]
    reasons = fits["reason"].astype("string").fillna("")
    view = pd.DataFrame({
        "cell": fits["cell"],
        "points": fits["n_points"],
        "n": fits["n"].map("{:.3f}".format),
        "± se": fits["n_stderr"].map("{:.3f}".format),
        f"{100 * summary['confidence']:g}% CI": [
            f"[{lo:.2f}, {hi:.2f}]"
            for lo, hi in zip(fits["n_ci_low"], fits["n_ci_high"], strict=True)],
        "A": fits["A"].map("{:.3g}".format),
        "rms r^-n (µm)": fits["rms_power"].map("{:.4f}".format),
        f"rms r^-{ref_power:g} (µm)": fits["rms_reference"].map("{:.4f}".format),
        "ratio": fits["rms_ratio"].map("{:.3f}".format),
        "n (A r^-n + B r^n)": fits["fd_n"].map("{:.3f}".format),
        "ok": fits["ok"].astype(bool).map({True: "yes", False: "no"}),
        "reason": reasons,
    })
    ref = f"RMS(r^-n) / RMS(r^-{ref_power:g})"
    noise = summary["noise_sd_um"]
    lines = [
        f"decay fits ({summary['method']} least squares, reference power {ref_power:g}, "
        f"noise SD {'unknown' if noise is None else f'{noise:g} µm'}, interval from "
        f"resampled {summary['interval']})",
        view.to_string(index=False),
        "",
    ]
    n_ok, n_cells = summary["n_cells_ok"], summary["n_cells"]
    over = (f"{n_cells} cells, all ok" if n_ok == n_cells
            else f"the {n_ok} ok cells of {n_cells}")
    if n_ok > 1:
        lines += [
            f"n      = {summary['n_mean']:.3f} ± {summary['n_sd']:.3f}   "
            f"(mean ± SD over {over})",
            f"ratio  = {summary['ratio_mean']:.3f} ± {summary['ratio_sd']:.3f}   ({ref})",
        ]
    elif n_ok == 1:
        lines += [f"n      = {summary['n_mean']:.3f}   (one ok cell: no spread over cells)",
                  f"ratio  = {summary['ratio_mean']:.3f}   ({ref})"]
    else:
        lines.append(f"n      = nan   ({summary['message']})")
    if n_ok < n_cells:
        lines.append(f"{n_cells - n_ok} cell(s) not ok (column 'reason'): left out of the "
                     "mean and SD.")
    return "\n".join(lines)
