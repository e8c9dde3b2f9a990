"""Decay figure: u(r) per cell on log–log axes with the fits and continuum reference slopes."""

from __future__ import annotations

import os

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import FormatStrFormatter

from dvcpipe.fit import DecayResult
from dvcpipe.io.atomic import atomic_path

__all__ = ["plot_decay", "save_figure"]


def plot_decay(
    result: DecayResult,
    *,
    noise_sd: float | None = None,
    reference_powers: tuple[float, ...] = (1.0, 2.0),
    title: str | None = None,
) -> Figure:
    """Log–log plot of every cell's u(r) with its power-law fit.

    Parameters
    ----------
    result : DecayResult
        From `dvcpipe.fit.fit_cells`.
    noise_sd : float, optional
        Noise SD of u (µm); drawn as a ±σ band about each cell's points and as a grey
        noise-floor band below σ. Defaults to the one the fits used.
    reference_powers : tuple of float
        Slopes r^-m drawn as dashed guides through the first point of the steepest-starting
        cell (continuum references: 1 for 2D or zero compression stiffness in 3D, 2 for 3D
        linear elasticity).
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    sigma = result.summary.get("noise_sd_um", 0.04) if noise_sd is None else noise_sd
    fig = Figure(figsize=(6.4, 4.8), layout="constrained")
    ax = fig.add_subplot()
    colours = [f"C{i % 10}" for i in range(len(result.cells))]
    r_all = np.concatenate([c.r for c in result.cells.values()])
    u_all = np.concatenate([c.u for c in result.cells.values()])
    rr_all = np.geomspace(r_all.min(), r_all.max(), 100)
    for colour, (label, cell) in zip(colours, result.cells.items(), strict=True):
        order = np.argsort(cell.r)
        r, u = cell.r[order], cell.u[order]
        ax.fill_between(r, np.clip(u - sigma, u.min() * 0.05, None), u + sigma,
                        color=colour, alpha=0.15, linewidth=0)
        ax.plot(r, u, "o", color=colour, markersize=4,
                label=f"cell {label}: n = {cell.power.n:.2f}")
        rr = np.geomspace(r[0], r[-1], 50)
        ax.plot(rr, cell.power(rr), "-", color=colour, linewidth=1.2)
    if sigma > 0:
        ax.axhspan(sigma * 1e-3, sigma, color="0.85", zorder=0,
                   label=f"noise floor ({sigma:g} µm)")
    r0 = r_all.min()
    u0 = u_all[r_all == r0].max()
    for m, style in zip(reference_powers, ("--", ":", "-."), strict=False):
        ax.plot(rr_all, u0 * (rr_all / r0) ** -m, style, color="k", linewidth=1,
                label=f"$r^{{-{m:g}}}$")
    ax.set_xscale("log")
    ax.set_yscale("log")
    # Show the noise floor even when it lies far below the data.
    ax.set_ylim(min(u_all.min() * 0.5, sigma * 0.5) if sigma > 0 else u_all.min() * 0.5,
                u_all.max() * 1.6)
    ax.set_xlabel("distance from cell centre r (µm)")
    ax.set_ylabel("displacement |u| (µm)")
    s = result.summary
    ax.set_title(title or f"n = {s['n_mean']:.2f} ± {s['n_sd']:.2f} "
                          f"(mean ± SD, {s['n_cells']} cells, {s['method']} fit)")
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_formatter(FormatStrFormatter("%g"))
    # Data span less than a decade in r: label the minor ticks too.
    ax.xaxis.set_minor_formatter(FormatStrFormatter("%g"))
    ax.legend(fontsize=7, ncols=2, loc="best")
    return fig


def save_figure(fig: Figure, path: str | os.PathLike, *, dpi: int = 150) -> None:
    """Write `fig` atomically; the format follows the suffix of `path` (.png, .svg, .pdf)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=os.fspath(path).rsplit(".", 1)[-1])
