"""A slice of a displacement field: |u| as a colour map, in-plane u as arrows, paths on top.

Public surface
--------------
plot_field_slice(field, *, axis="z", position_um=None, centre_um=None, paths=None, title=None)
    -> matplotlib.figure.Figure
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from dvcpipe.dvc.field import DisplacementField

__all__ = ["plot_field_slice"]

_AXES = {"z": 0, "y": 1, "x": 2}


def plot_field_slice(
    field: DisplacementField,
    *,
    axis: str = "z",
    position_um: float | None = None,
    centre_um=None,
    paths=None,
    title: str | None = None,
) -> Figure:
    """Colour map of |u| on the grid plane nearest `position_um`, with in-plane arrows.

    Invalid grid points are left blank (white), so what was not measured is visible.

    Parameters
    ----------
    field : DisplacementField
    axis : {"z", "y", "x"}
        The axis normal to the slice.
    position_um : float, optional
        Position of the slice along `axis`, µm; default: the centre's, else mid-grid.
    centre_um : sequence of 3 floats, optional
        Cell centre (z, y, x), µm, marked with a cross.
    paths : RadialPaths, optional
        Drawn projected onto the slice plane.
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    if axis not in _AXES:
        raise ValueError(f"axis must be 'z', 'y' or 'x', got {axis!r}")
    a = _AXES[axis]
    rows, cols = [i for i in range(3) if i != a]
    g = field.grid[a]
    if position_um is None:
        position_um = centre_um[a] if centre_um is not None else g[len(g) // 2]
    k = int(np.argmin(np.abs(g - position_um)))
    take = [slice(None)] * 3
    take[a] = k
    mag = np.where(field.valid, field.magnitude, np.nan)[tuple(take)]
    ur = np.where(field.valid, field.u[rows], np.nan)[tuple(take)]
    uc = np.where(field.valid, field.u[cols], np.nan)[tuple(take)]
    gr, gc = field.grid[rows], field.grid[cols]

    fig = Figure(figsize=(6.4, 5.4), layout="constrained")
    ax = fig.add_subplot()
    step_r, step_c = (gr[1] - gr[0]) if len(gr) > 1 else 1.0, \
        (gc[1] - gc[0]) if len(gc) > 1 else 1.0
    extent = (gc[0] - step_c / 2, gc[-1] + step_c / 2, gr[-1] + step_r / 2, gr[0] - step_r / 2)
    finite = np.isfinite(mag)
    vmax = float(np.nanpercentile(mag, 99)) if finite.any() else 1.0
    im = ax.imshow(mag, extent=extent, cmap="viridis", vmin=0.0, vmax=vmax or 1.0,
                   interpolation="nearest")
    fig.colorbar(im, ax=ax, label="|u| (µm)", shrink=0.85)
    # About 20 arrows across the larger side keep the plot readable.
    every = max(1, int(np.ceil(max(mag.shape) / 20)))
    sub = (slice(None, None, every), slice(None, None, every))
    cc, rr = np.meshgrid(gc[sub[1]], gr[sub[0]])
    inplane = np.hypot(uc[sub], ur[sub])
    big = float(np.nanpercentile(inplane, 95)) if np.isfinite(inplane).any() else 0.0
    if big > 0:
        # Arrows to scale: the 95th-percentile in-plane displacement spans 1.5 arrow
        # spacings; the key shows a round length next to the plot.
        spacing = every * min(abs(step_r), abs(step_c))
        q = ax.quiver(cc, rr, uc[sub], ur[sub], color="w", angles="xy", scale_units="xy",
                      scale=big / (1.5 * spacing), pivot="middle", width=0.004)
        key = _round_length(big)
        ax.quiverkey(q, 0.82, 1.02, key, f"{key:g} µm (in-plane u)", labelpos="E",
                     coordinates="axes", color="k", fontproperties={"size": 8})
    names = "zyx"
    if paths is not None:
        pts = paths.points()
        for i in range(len(pts)):
            on = paths.active()[i]
            ax.plot(pts[i, on, cols], pts[i, on, rows], "-", color="C1", linewidth=1.5,
                    label="sampled paths (projected)" if i == 0 else None)
    if centre_um is not None:
        ax.plot(centre_um[cols], centre_um[rows], "+", color="C3", markersize=12, mew=2,
                label="cell centre")
    if paths is not None or centre_um is not None:
        ax.legend(fontsize=7, loc="upper right")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_xlabel(f"{names[cols]} (µm)")
    ax.set_ylabel(f"{names[rows]} (µm)")
    ax.set_aspect("equal")
    where = f"slice {axis} = {g[k]:.1f} µm"
    ax.set_title(f"{title}\n({where}; blank: invalid)" if title
                 else f"|u| and in-plane u, {where} (blank: invalid)", fontsize=10, loc="left")
    return fig


def _round_length(value: float) -> float:
    """1, 2 or 5 times a power of ten, at most `value` (the arrow key's length)."""
    exponent = np.floor(np.log10(value))
    for m in (5.0, 2.0, 1.0):
        if m * 10 ** exponent <= value:
            return float(m * 10 ** exponent)
    return float(10 ** exponent)
