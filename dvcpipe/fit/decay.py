"""Decay of cell-induced displacements: per-cell fits, the RMS-ratio test, summaries over cells."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from dvcpipe.errors import InputError, list_labels
from dvcpipe.fit.powerlaw import (
    METHODS,
    FiniteDomainFit,
    PowerLawFit,
    bootstrap_power,
    fit_finite_domain,
    fit_power_law,
)

__all__ = ["CellDecay", "DecayResult", "fit_decay", "fit_cells", "FITS_COLUMNS"]

FITS_COLUMNS = [
    "cell", "n_points", "r_min_um", "r_max_um",
    "n", "n_stderr", "n_ci_low", "n_ci_high", "A", "A_stderr",
    "rms_power", "A_reference", "rms_reference", "rms_ratio",
    "fd_A", "fd_n", "fd_n_stderr", "fd_B", "rms_finite",
    "converged",
]


@dataclass(frozen=True)
class CellDecay:
    """All fits of one cell's decay curve.

    Attributes
    ----------
    power : PowerLawFit
        ``u = A r^-n`` with A and n free.
    reference : PowerLawFit
        ``u = A r^-m`` with m the reference power (2 for 3D linear elasticity).
    finite : FiniteDomainFit
        ``u = A r^-n + B r^n``.
    n_ci : tuple of float
        Bootstrap percentile interval of n (95 % by default).
    r, u : ndarray
        The points fitted (µm).
    """

    power: PowerLawFit
    reference: PowerLawFit
    finite: FiniteDomainFit
    n_ci: tuple[float, float]
    r: np.ndarray
    u: np.ndarray

    @property
    def rms_ratio(self) -> float:
        """RMS(power law) / RMS(reference): below 1 means the free power law fits better."""
        return self.power.rms / self.reference.rms if self.reference.rms > 0 else float("nan")

    @property
    def converged(self) -> bool:
        """Whether all three optimisations reported success."""
        return self.power.success and self.reference.success and self.finite.success


@dataclass
class DecayResult:
    """Fits of every cell and their summary.

    Attributes
    ----------
    cells : dict
        Cell label → `CellDecay`.
    fits : pandas.DataFrame
        One row per cell, columns `FITS_COLUMNS`.
    summary : dict
        ``n_mean, n_sd, ratio_mean, ratio_sd, fd_n_mean, fd_n_sd, n_cells`` and the settings
        (method, reference_power, noise_sd, r_min, r_max, n_boot, seed). SDs are sample
        standard deviations (ddof = 1) over cells, NaN for a single cell.
    """

    cells: dict[Any, CellDecay]
    fits: pd.DataFrame
    summary: dict[str, Any] = field(default_factory=dict)


def fit_decay(
    r: np.ndarray,
    u: np.ndarray,
    *,
    method: str = "log",
    reference_power: float = 2.0,
    noise_sd: float = 0.04,
    n_boot: int = 1000,
    seed: int = 0,
) -> CellDecay:
    """Fit one decay curve u(r) with the free power law, the reference power and the
    finite-domain form, and bootstrap the power.

    Parameters
    ----------
    r, u : array_like, shape (k,)
        Distance from the cell centre and displacement magnitude, µm; k >= 3.
    method : {"log", "weighted"}
        See `dvcpipe.fit.powerlaw`.
    reference_power : float
        Fixed power of the reference fit: 2 for 3D linear elasticity, 1 for 2D.
    noise_sd : float
        Noise SD on u, µm.
    n_boot : int
        Bootstrap resamples for the interval of n.
    seed : int
        Seed of the bootstrap.
    """
    power = fit_power_law(r, u, method=method, noise_sd=noise_sd)
    reference = fit_power_law(r, u, method=method, noise_sd=noise_sd, n=reference_power)
    finite = fit_finite_domain(r, u, method=method, noise_sd=noise_sd)
    low, high, _ = bootstrap_power(r, u, method=method, noise_sd=noise_sd, n_boot=n_boot,
                                   seed=seed)
    return CellDecay(power=power, reference=reference, finite=finite, n_ci=(low, high),
                     r=np.asarray(r, dtype=np.float64), u=np.asarray(u, dtype=np.float64))


def fit_cells(
    table: pd.DataFrame,
    *,
    method: str = "log",
    reference_power: float = 2.0,
    r_min: float | None = None,
    r_max: float | None = None,
    noise_sd: float = 0.04,
    n_boot: int = 1000,
    seed: int = 0,
) -> DecayResult:
    """Fit the decay of every cell in a tidy table and summarise over cells.

    Parameters
    ----------
    table : pandas.DataFrame
        Columns ``cell, r_um, u_um`` (one row per point); the index labels rows in error
        messages (`dvcpipe.io.read_decay_table` uses the line number in the file).
    method, reference_power, noise_sd, n_boot, seed
        As in `fit_decay`. Each cell's bootstrap uses ``seed`` plus its position, so cells
        draw independent resamples and results do not depend on which other cells are present.
    r_min, r_max : float, optional
        Fit only points with ``r_min <= r <= r_max`` (µm).

    Raises
    ------
    InputError
        Unknown method, u <= 0 with the log method (naming the rows), a cell with fewer than
        three points in the r range.
    """
    if method not in METHODS:
        raise InputError(f"unknown fit method {method!r}; choose one of {', '.join(METHODS)}")
    if not noise_sd > 0:
        raise InputError(f"noise SD must be > 0 µm, got {noise_sd}")
    if n_boot < 10:
        raise InputError(f"bootstrap resamples must be at least 10, got {n_boot}")
    if r_min is not None and r_max is not None and r_min >= r_max:
        raise InputError(f"--r-min ({r_min}) must be below --r-max ({r_max})")
    for col in ("cell", "r_um", "u_um"):
        if col not in table.columns:
            raise InputError(f"table has no column '{col}'")
    keep = np.ones(len(table), dtype=bool)
    if r_min is not None:
        keep &= table["r_um"].to_numpy() >= r_min
    if r_max is not None:
        keep &= table["r_um"].to_numpy() <= r_max
    sub = table[keep]
    if method == "log":
        bad = sub.index[sub["u_um"].to_numpy() <= 0]
        if len(bad):
            raise InputError(
                f"the log method needs u > 0; u <= 0 at row(s) {list_labels(bad)} "
                "(use --method weighted, or exclude them with --r-min/--r-max)"
            )
    cells: dict[Any, CellDecay] = {}
    rows = []
    for i, cell in enumerate(pd.unique(table["cell"])):
        pts = sub[sub["cell"] == cell]
        if len(pts) < 3:
            where = "" if r_min is None and r_max is None else " in the r range"
            raise InputError(
                f"cell {cell}: {len(pts)} point(s){where}; a fit needs at least 3"
            )
        if pts["r_um"].nunique() < 3:
            raise InputError(f"cell {cell}: fewer than 3 distinct r values")
        fit = fit_decay(pts["r_um"].to_numpy(float), pts["u_um"].to_numpy(float),
                        method=method, reference_power=reference_power, noise_sd=noise_sd,
                        n_boot=n_boot, seed=seed + i)
        cells[cell] = fit
        rows.append(_row(cell, fit))
    fits = pd.DataFrame(rows, columns=FITS_COLUMNS)
    summary = {
        "n_mean": float(fits["n"].mean()),
        "n_sd": _sd(fits["n"]),
        "ratio_mean": float(fits["rms_ratio"].mean()),
        "ratio_sd": _sd(fits["rms_ratio"]),
        "fd_n_mean": float(fits["fd_n"].mean()),
        "fd_n_sd": _sd(fits["fd_n"]),
        "n_cells": len(fits),
        "all_converged": bool(fits["converged"].all()),
        "method": method,
        "reference_power": float(reference_power),
        "noise_sd_um": float(noise_sd),
        "r_min_um": r_min,
        "r_max_um": r_max,
        "n_boot": int(n_boot),
        "seed": int(seed),
        "sd_ddof": 1,
    }
    return DecayResult(cells=cells, fits=fits, summary=summary)


def _row(cell: Any, fit: CellDecay) -> dict[str, Any]:
    return {
        "cell": cell,
        "n_points": fit.power.n_points,
        "r_min_um": float(fit.r.min()),
        "r_max_um": float(fit.r.max()),
        "n": fit.power.n,
        "n_stderr": fit.power.n_stderr,
        "n_ci_low": fit.n_ci[0],
        "n_ci_high": fit.n_ci[1],
        "A": fit.power.A,
        "A_stderr": fit.power.A_stderr,
        "rms_power": fit.power.rms,
        "A_reference": fit.reference.A,
        "rms_reference": fit.reference.rms,
        "rms_ratio": fit.rms_ratio,
        "fd_A": fit.finite.A,
        "fd_n": fit.finite.n,
        "fd_n_stderr": fit.finite.n_stderr,
        "fd_B": fit.finite.B,
        "rms_finite": fit.finite.rms,
        "converged": fit.converged,
    }


def _sd(values: pd.Series) -> float:
    return float(values.std(ddof=1)) if len(values) > 1 else float("nan")

