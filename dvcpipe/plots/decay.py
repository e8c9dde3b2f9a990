"""Decay figure: u(r) per cell on log–log axes.

Error bars, the fitted model, the verdicts and the continuum reference slopes.
"""

from __future__ import annotations

import math
import os
import re
import textwrap

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import FormatStrFormatter, FuncFormatter, NullFormatter

from dvcpipe.fit import CellDecay, DecayResult
from dvcpipe.io.atomic import atomic_path

__all__ = ["plot_decay", "save_figure"]

# Okabe–Ito colours without yellow: distinguishable with colour-blindness, dark enough on white.
_COLOURS = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000")
_NOT_OK = "0.6"


def plot_decay(
    result: DecayResult,
    *,
    noise_sd: float | None = None,
    reference_powers: tuple[float, ...] = (1.0, 2.0),
    title: str | None = None,
) -> Figure:
    """Log–log plot of every cell's u(r) with its fitted model and verdict.

    Points carry one-sigma error bars: u_sd / sqrt(n_samples) when the table has those
    columns, else the noise SD. Each cell's fitted model (``A·shape(r, n)``, the instrument
    model when one was used) is drawn over its fitted radii; cells that are not ok are drawn
    in grey with their reason in the legend.

    Parameters
    ----------
    result : DecayResult
        From `dvcpipe.fit.fit_cells`.
    noise_sd : float, optional
        Noise SD of u (µm), drawn as the grey noise-floor band below it; defaults to the one
        the fits used (none drawn when that is unknown).
    reference_powers : tuple of float
        Slopes r^-m drawn as black guides through the first point of the steepest-starting
        cell (continuum references: 1 for 2D or zero compression stiffness in 3D, 2 for 3D
        linear elasticity).
    title : str, optional
        Default: the cell's n and interval for one cell, the mean ± SD over ok cells otherwise.

    Returns
    -------
    matplotlib.figure.Figure
    """
    sigma = result.options.noise_sd if noise_sd is None else noise_sd
    fig = Figure(figsize=(8.5, 4.8), layout="constrained")
    ax = fig.add_subplot()
    r_all = np.concatenate([c.r for c in result.cells.values()])
    u_all = np.concatenate([c.u for c in result.cells.values()])
    rr_all = np.geomspace(r_all.min(), r_all.max(), 100)
    # The weighted method fits u <= 0 too; a log axis can only show the positive points.
    shown = u_all[u_all > 0] if np.any(u_all > 0) else np.array([1.0])
    for k, (label, cell) in enumerate(result.cells.items()):
        colour = _COLOURS[k % len(_COLOURS)] if cell.ok else _NOT_OK
        order = np.argsort(cell.r)
        r, u = cell.r[order], cell.u[order]
        err = None if cell.u_err is None else cell.u_err[order]
        if err is not None:
            # Keep the lower bar above zero on the log axis.
            err = np.vstack([np.clip(np.minimum(err, 0.95 * u), 0.0, None), err])
        ax.errorbar(r, u, yerr=err, fmt="o", color=colour, markersize=4, elinewidth=0.8,
                    capsize=2, label=_cell_label(label, cell), zorder=3 if cell.ok else 2)
        rr = np.geomspace(r[0], r[-1], 60)
        if np.isfinite(cell.power.A) and np.isfinite(cell.power.n):
            ax.plot(rr, cell.power(rr), "-", color=colour, linewidth=1.3,
                    zorder=3 if cell.ok else 2)
    if sigma is not None and sigma > 0:
        ax.axhspan(sigma * 1e-3, sigma, color="0.9", zorder=0,
                   label=f"noise floor {sigma:.2g} µm")
    r0 = r_all.min()
    u0 = u_all[r_all == r0].max()
    u0 = u0 if u0 > 0 else shown.max()
    for m, style in zip(reference_powers, ("--", ":", "-."), strict=False):
        ax.plot(rr_all, u0 * (rr_all / r0) ** -m, style, color="k", linewidth=1,
                label=f"$r^{{-{m:g}}}$ (reference)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    low = shown.min() * 0.5
    if sigma is not None and sigma > 0:
        low = min(low, sigma * 0.5)  # show the noise floor even far below the data
    ax.set_ylim(low, shown.max() * 1.6)
    ax.set_xlabel("distance from cell centre r (µm)")
    ax.set_ylabel("displacement |u| (µm)")
    ax.set_title(title or _default_title(result), fontsize=10)
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_formatter(FormatStrFormatter("%g"))
    # Data span about a decade: label minor ticks too, fewer of them the wider the axis.
    for axis, (lo, hi) in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
        axis.set_minor_formatter(_minor_formatter(hi / lo))
    # Outside the axes, so long verdicts never hide data.
    fig.legend(*ax.get_legend_handles_labels(), fontsize=7, loc="outside right upper")
    return fig


def save_figure(fig: Figure, path: str | os.PathLike, *, dpi: int = 150) -> None:
    """Write `fig` atomically; the format follows the suffix of `path` (.png, .svg, .pdf)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=os.fspath(path).rsplit(".", 1)[-1])


def _minor_formatter(span: float):
    """Every minor tick labelled below a decade, those at 2 and 5 below two, none beyond."""
    if span < 10:
        return FormatStrFormatter("%g")
    if span < 100:
        return FuncFormatter(
            lambda v, _: f"{v:g}" if round(v / 10 ** math.floor(math.log10(v))) in (2, 5)
            else "")
    return NullFormatter()


def _n_text(cell: CellDecay) -> str:
    """``n = 0.47 [0.44, 0.51]``; the interval is left out when it has no finite bounds."""
    if not math.isfinite(cell.power.n):
        return "no fit"
    lo, hi = cell.n_ci
    if math.isfinite(lo) and math.isfinite(hi):
        return f"n = {cell.power.n:.2f} [{lo:.2f}, {hi:.2f}]"
    return f"n = {cell.power.n:.2f} (no interval)"


def _cell_label(label: object, cell: CellDecay) -> str:
    text = f"cell {label}: {_n_text(cell)}"
    if cell.ok:
        return text
    # The legend keeps each reason's headline; fits.csv has the numbers in brackets.
    short = re.sub(r" \([^)]*\)", "", cell.reason)
    return "\n".join(textwrap.wrap(f"{text}, not ok: {short}", 40))


def _default_title(result: DecayResult) -> str:
    s = result.summary
    if len(result.cells) == 1:
        label, cell = next(iter(result.cells.items()))
        return f"cell {label}: {_n_text(cell)}" + ("" if cell.ok else " (not ok)")
    counts = f"{s['n_cells_ok']} of {s['n_cells']} cells ok, {s['method']} fit"
    if s["n_cells_ok"] == 0:
        return f"no cell passed the fit checks ({counts})"
    if s["n_cells_ok"] == 1:
        return f"n = {s['n_mean']:.2f} ({counts})"
    return f"n = {s['n_mean']:.2f} ± {s['n_sd']:.2f} (mean ± SD, {counts})"
