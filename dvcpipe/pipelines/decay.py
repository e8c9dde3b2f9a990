"""The decay job: a ``cell, r_um, u_um`` table → fits.csv, summary.json, decay.png.

Pipeline kind ``"decay"``; the `dvcpipe decay` command builds the same `Config` from its
options.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pandas as pd

from dvcpipe.errors import InputError
from dvcpipe.io.atomic import atomic_path, check_outputs_free
from dvcpipe.pipelines.config import to_plain

__all__ = ["Config", "FitConfig", "OUTPUTS", "run", "format_table"]

OUTPUTS = ("fits.csv", "summary.json", "decay.png", "config.resolved.json")


@dataclass(frozen=True)
class FitConfig:
    """Fit settings (see `dvcpipe.fit.fit_cells`)."""

    method: Literal["log", "weighted"] = "log"
    reference_power: float = 2.0
    r_min: float | None = None
    r_max: float | None = None
    noise_sd: float = 0.04
    n_boot: int = 1000
    seed: int = 0


@dataclass(frozen=True)
class Config:
    """A decay pipeline file: ``kind = "decay"``, ``input`` (CSV) and a ``[fit]`` table."""

    input: Path
    kind: Literal["decay"] = "decay"
    fit: FitConfig = field(default_factory=FitConfig)


def run(
    config: Config,
    out_dir: Path,
    *,
    overwrite: bool = False,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    table: pd.DataFrame | None = None,
    echo: bool = True,
) -> dict[str, Any]:
    """Fit the table named by `config` and write the outputs into `out_dir`.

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
    echo : bool
        Print the fits table and summary.

    Returns
    -------
    dict
        The summary written to summary.json.
    """
    from dvcpipe.fit import fit_cells
    from dvcpipe.io.tables import read_decay_table
    from dvcpipe.plots.decay import plot_decay, save_figure

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out {out_dir} exists and is not a directory")
    check_outputs_free([out_dir / name for name in OUTPUTS], overwrite)
    if table is None:
        table = read_decay_table(config.input)
    f = config.fit
    result = fit_cells(table, method=f.method, reference_power=f.reference_power,
                       r_min=f.r_min, r_max=f.r_max, noise_sd=f.noise_sd, n_boot=f.n_boot,
                       seed=f.seed)
    summary = {**result.summary, "input": str(config.input)}
    fig = plot_decay(result, noise_sd=f.noise_sd)

    with atomic_path(out_dir / "fits.csv") as tmp:
        result.fits.to_csv(tmp, index=False, float_format="%.6g")
    _write_json(out_dir / "summary.json", summary)
    _write_json(out_dir / "config.resolved.json", to_plain(config))
    save_figure(fig, out_dir / "decay.png")
    if echo:
        print(format_table(result.fits, summary))
        print(f"wrote {', '.join(str(out_dir / n) for n in OUTPUTS)}")
    return summary


def format_table(fits: pd.DataFrame, summary: dict[str, Any]) -> str:
    """A terminal table of the per-cell fits and the mean ± SD over cells."""
    view = pd.DataFrame({
        "cell": fits["cell"],
        "points": fits["n_points"],
        "n": fits["n"].map("{:.3f}".format),
        "± se": fits["n_stderr"].map("{:.3f}".format),
        "95% CI": [f"[{lo:.2f}, {hi:.2f}]"
                   for lo, hi in zip(fits["n_ci_low"], fits["n_ci_high"], strict=True)],
        "A": fits["A"].map("{:.3g}".format),
        "rms r^-n (µm)": fits["rms_power"].map("{:.4f}".format),
        f"rms r^-{summary['reference_power']:g} (µm)":
            fits["rms_reference"].map("{:.4f}".format),
        "ratio": fits["rms_ratio"].map("{:.3f}".format),
        "n (A r^-n + B r^n)": fits["fd_n"].map("{:.3f}".format),
        "ok": fits["converged"].map({True: "yes", False: "NO"}),
    })
    ref = f"RMS(r^-n) / RMS(r^-{summary['reference_power']:g})"
    lines = [
        f"decay fits ({summary['method']} least squares, reference power "
        f"{summary['reference_power']:g}, noise SD {summary['noise_sd_um']:g} µm)",
        view.to_string(index=False),
        "",
    ]
    if summary["n_cells"] > 1:
        lines += [
            f"n      = {summary['n_mean']:.3f} ± {summary['n_sd']:.3f}   "
            f"(mean ± SD over {summary['n_cells']} cells)",
            f"ratio  = {summary['ratio_mean']:.3f} ± {summary['ratio_sd']:.3f}   ({ref})",
        ]
    else:
        lines += [f"n      = {summary['n_mean']:.3f}   (one cell: no spread over cells)",
                  f"ratio  = {summary['ratio_mean']:.3f}   ({ref})"]
    if not summary["all_converged"]:
        lines.append("WARNING: some fits did not converge (column 'ok'); do not use them.")
    return "\n".join(lines)


def _write_json(path: Path, data: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(to_plain(data), indent=2) + "\n")
