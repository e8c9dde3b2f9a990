"""Decay fits of displacement magnitude against distance from a cell.

Public surface
--------------
fit_cells(table, *, method, reference_power, r_min, r_max, noise_sd, n_boot, seed)
    Every cell of a ``cell, r_um, u_um`` table → `DecayResult` (fits table and summary).
fit_decay(r, u, ...)
    One cell → `CellDecay`: free power law, fixed reference power, finite-domain form,
    bootstrap interval of n.
fit_power_law(r, u, *, method, noise_sd, n=None) → `PowerLawFit`
fit_finite_domain(r, u, *, method, noise_sd) → `FiniteDomainFit`
bootstrap_power(r, u, ...) → (low, high, samples)
rms_error(u, model)
METHODS
    ``("log", "weighted")``: least squares on ln u (default), or on u weighted by 1/σ.
"""

from dvcpipe.fit.decay import FITS_COLUMNS, CellDecay, DecayResult, fit_cells, fit_decay
from dvcpipe.fit.powerlaw import (
    METHODS,
    FiniteDomainFit,
    PowerLawFit,
    bootstrap_power,
    fit_finite_domain,
    fit_power_law,
    rms_error,
)

__all__ = [
    "FITS_COLUMNS",
    "METHODS",
    "CellDecay",
    "DecayResult",
    "FiniteDomainFit",
    "PowerLawFit",
    "bootstrap_power",
    "fit_cells",
    "fit_decay",
    "fit_finite_domain",
    "fit_power_law",
    "rms_error",
]
