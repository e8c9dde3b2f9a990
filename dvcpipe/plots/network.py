"""Figures of network-model sweeps.

Public surface
--------------
plot_sweep(table, profiles, *, x="connectivity") -> Figure
    Decay exponents against a swept parameter (mean ± SD over seeds) beside the ring-averaged
    u(r) curves, one panel per ρ.
plot_strain_map(nodes, elements, strain, *, limit=None, length_unit="a") -> Figure
    Elements drawn coloured by their strain (tension red, compression blue).
"""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

from dvcpipe.network.analysis import mean_profile

__all__ = ["plot_sweep", "plot_strain_map"]

# Axis and legend names of the usual swept parameters (with units where they have one).
_NAMES = {"rho": "ρ", "connectivity": "C", "law": "law", "resolution": "a/h",
          "jitter": "jitter", "weak": "weak rigidity", "seed": "seed"}
_AXIS_LABELS = {"rho": "ρ (compression / tension stiffness)",
                "connectivity": "connectivity C (elements per node)",
                "resolution": "resolution a / h", "jitter": "node jitter (fraction of h)",
                "weak": "weak-element rigidity (relative)", "contraction": "contraction / a"}

_EXPONENT_STYLE = {"n_power": ("o", "-", "A r$^{-n}$"),
                   "n_finite": ("s", "--", "A r$^{-n}$ + B r$^{n}$"),
                   "n_radial": ("^", ":", "radial part")}


def plot_sweep(table, profiles: dict[str, tuple[np.ndarray, np.ndarray]], *,
               x: str = "connectivity") -> Figure:
    """Exponent-versus-parameter figure of a sweep.

    Parameters
    ----------
    table : pandas.DataFrame
        One row per run (``runs.csv`` of the simulate pipeline): a ``key`` column, the swept
        parameters, ``converged``, ``n_power`` and ``n_finite``. Unconverged runs are left
        out. Rows are grouped by every swept column other than `x` and ``seed``.
    profiles : dict
        ``key -> (r, u)`` ring-averaged profiles (units of a) of the runs.
    x : str
        Column on the horizontal axis of the exponent panel.

    Returns
    -------
    Figure
        Left: n (mean ± SD over seeds) against `x`, solid for ``A r^-n``, dashed for
        ``A r^-n + B r^n``, dotted for ``A r^-n`` fitted to the radial part (where
        present). Right: one panel per ρ with the seed-averaged |u|(r) of each `x` value
        (first law in the table), on log–log axes with r^-1 and r^-√ρ guides.
    """
    ok = table[table["converged"].astype(bool)]
    groups = [c for c in ("rho", "law") if c in ok.columns and c != x]
    rhos = sorted(ok["rho"].unique()) if "rho" in ok.columns else [None]
    fig = Figure(figsize=(4.2 * (1 + len(rhos)), 3.8), layout="constrained")
    axes = fig.subplots(1, 1 + len(rhos), squeeze=False)[0]
    ax = axes[0]
    colours = dict(zip(_group_values(ok, groups), _cycle(), strict=False))
    for combo, sub in _groupby(ok, groups):
        label = ", ".join(_name_value(g, v) for g, v in zip(groups, combo, strict=True))
        stats = sub.groupby(x)
        for name, (marker, line, fit_label) in _EXPONENT_STYLE.items():
            if name not in sub.columns:
                continue
            mean, sd = stats[name].mean(), stats[name].std(ddof=1)
            ax.errorbar(mean.index, mean.to_numpy(), yerr=sd.fillna(0.0).to_numpy(),
                        marker=marker, linestyle=line, color=colours[combo], capsize=2,
                        mfc="white" if name != "n_power" else colours[combo],
                        label=f"{label} ({fit_label})" if label else fit_label)
    ax.axhline(1.0, color="0.6", lw=0.8, ls=":")
    ax.set_xlabel(_AXIS_LABELS.get(x, x))
    ax.set_ylabel("decay power n")
    ax.legend(fontsize=6, loc="best")
    ax.set_title("n (mean ± SD over seeds)", fontsize=9)

    first_law = ok["law"].iloc[0] if "law" in ok.columns and len(ok) else None
    xs = sorted(ok[x].unique()) if len(ok) else []
    cmap = _viridis()
    # viridis runs out into yellow, unreadable on white: stop at its green.
    shade = [0.75 * i / max(len(xs) - 1, 1) for i in range(len(xs))]
    for ax_r, rho in zip(axes[1:], rhos, strict=True):
        sel = ok
        if rho is not None:
            sel = sel[sel["rho"] == rho]
        if first_law is not None:
            sel = sel[sel["law"] == first_law]
        r_max = 2.5  # at least a short guide when every profile ends near 2a
        for i, xv in enumerate(xs):
            keys = sel.loc[sel[x] == xv, "key"]
            curves = [profiles[k] for k in keys if k in profiles]
            if not curves:
                continue
            curve = mean_profile(curves)
            r_max = max(r_max, float(np.max(curve[0])))
            ax_r.loglog(*curve, color=cmap(shade[i]), lw=1.0, label=_name_value(x, xv))
        _guides(ax_r, rho, r_max)
        title = _name_value("rho", rho) if rho is not None else ""
        ax_r.set_title(f"{title} {first_law or ''}".strip(), fontsize=9)
        # Minor-tick labels of a log axis spanning ~1.5 decades overlap; keep the decades.
        ax_r.xaxis.set_minor_formatter(NullFormatter())
        ax_r.set_xlabel("r / a")
        ax_r.set_ylabel("|u| / a (ring average)")
        ax_r.legend(fontsize=6, loc="lower left")
    return fig


def plot_strain_map(nodes: np.ndarray, elements: np.ndarray, strain: np.ndarray, *,
                    limit: float | None = None, length_unit: str = "a") -> Figure:
    """Draw every element coloured by its strain.

    Parameters
    ----------
    nodes : ndarray, shape (N, 2)
        Node positions (x, y).
    elements : ndarray, shape (M, 2)
    strain : ndarray, shape (M,)
    limit : float, optional
        Colour-scale limit (symmetric); default the 99th percentile of |strain|.
    length_unit : str
        The unit of the node positions, for the axis labels (the scenes' cell radius a).
    """
    strain = np.asarray(strain, dtype=np.float64)
    if limit is None:
        limit = float(np.quantile(np.abs(strain), 0.99)) or 1.0
    segs = np.asarray(nodes)[np.asarray(elements)]
    fig = Figure(figsize=(5.5, 5), layout="constrained")
    ax = fig.subplots()
    lc = LineCollection(segs, cmap="RdBu_r", linewidths=0.6)
    lc.set_array(strain)
    lc.set_clim(-limit, limit)
    ax.add_collection(lc)
    ax.autoscale()
    ax.set_aspect("equal")
    ax.set_xlabel(f"x / {length_unit}")
    ax.set_ylabel(f"y / {length_unit}")
    fig.colorbar(lc, ax=ax, label="element strain ln(l/L)")
    return fig


def _name_value(name: str, value) -> str:
    """``ρ = 0.1``: a parameter's symbol and its value to the digits it was given with."""
    text = f"{value:g}" if isinstance(value, float) else str(value)
    return f"{_NAMES.get(name, name)} = {text}"


def _guides(ax, rho, r_max: float) -> None:
    """r^-1 and r^-√ρ from 2a to the end of the data (no guide past the curves)."""
    r = np.array([2.0, r_max])
    ax.loglog(r, 0.1 * (r / 2.0) ** -1.0, color="0.5", lw=0.8, ls=":", label="r$^{-1}$")
    if rho is not None and rho < 1:
        ax.loglog(r, 0.1 * (r / 2.0) ** -np.sqrt(rho), color="0.5", lw=0.8, ls="--",
                  label=f"r$^{{-\\sqrt{{\\rho}}}}$ = r$^{{-{np.sqrt(rho):.2f}}}$")


def _groupby(df, groups):
    if not groups:
        return [((), df)]
    return [((k,) if not isinstance(k, tuple) else k, sub)
            for k, sub in df.groupby(groups, sort=True)]


def _group_values(df, groups):
    return [k for k, _ in _groupby(df, groups)]


def _cycle():
    return [f"C{i % 10}" for i in range(100)]


def _viridis():
    return colormaps["viridis"]
