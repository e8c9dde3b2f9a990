"""Figures of the network scenes beyond the exponent sweep, and of model versus data.

Public surface
--------------
scene_figures(scene, results) -> dict[str, Figure]
    The figures a scene's module asks for (its ``figures()``: `FigureSpec` kinds
    ``profiles``, ``curves``, ``strain_maps``), drawn from its stored runs
    (``{key: SceneResult}``). Empty when no run converged.
plot_two_cells(results) -> Figure
plot_curves(results, *, x, y, xlabel, ylabel, reference=None) -> Figure
plot_profiles(results) -> Figure
plot_model_vs_data(cells, models) -> Figure
    Normalised u(r) of the measured cells with the model curves and the r^-1, r^-2 lines.
"""

from __future__ import annotations

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

from dvcpipe.network.scenes import get_scene

__all__ = ["plot_curves", "plot_model_vs_data", "plot_profiles", "plot_two_cells",
           "scene_figures"]



def scene_figures(scene: str, results: dict) -> dict[str, Figure]:
    """Figures of one scene's converged runs, by file stem (``strain_maps``, ``poisson``, ...).

    Parameters
    ----------
    scene : str
        Scene name; its module's ``figures()`` (`dvcpipe.network.scenes.Scene`) says which.
    results : dict
        ``key -> SceneResult``.
    """
    ok = {k: r for k, r in results.items() if r.scalars.get("converged")}
    figures = {}
    for name, spec in get_scene(scene).figures().items():
        runs = ok
        if spec.kind == "strain_maps":  # only runs stored with their fields (store_fields)
            runs = {k: r for k, r in ok.items() if "strain" in r.arrays}
        if runs:
            figures[name] = _PLOTS[spec.kind](runs, **spec.options)
    return figures


def _groups(results: dict, names=("rho", "connectivity", "law")) -> dict[tuple, list]:
    """Runs grouped by the parameters (other than the seed) that differ between them."""
    varying = [n for n in names
               if len({str(r.params.get(n)) for r in results.values()}) > 1]
    out: dict[tuple, list] = {}
    for res in results.values():
        out.setdefault(tuple((n, res.params.get(n)) for n in varying), []).append(res)
    return dict(sorted(out.items(), key=lambda kv: str(kv[0])))


_SYMBOLS = {"rho": "ρ", "connectivity": "C"}


def _label(group: tuple) -> str:
    """``ρ = 0.1, C = 8``: the group's parameters, floats to the digits they were given."""
    return ", ".join(f"{_SYMBOLS.get(n, n)} = {v:g}" if isinstance(v, float)
                     else f"{_SYMBOLS.get(n, n)} = {v}" for n, v in group) or "all runs"


def plot_curves(results: dict, *, x: str, y: str, xlabel: str, ylabel: str,
                reference: float | None = None) -> Figure:
    """One array against another, mean ± SD over seeds for each parameter group.

    Parameters
    ----------
    results : dict
        ``key -> SceneResult`` whose ``arrays`` hold `x` and `y` of equal length.
    x, y : str
        Array names.
    reference : float, optional
        A horizontal guide line (ν = 1: the 2D bound of positive compressibility).
    """
    fig = Figure(figsize=(5.0, 3.8), layout="constrained")
    ax = fig.subplots()
    for i, (group, runs) in enumerate(_groups(results).items()):
        xs = np.asarray(runs[0].arrays[x], dtype=np.float64)
        ys = np.array([np.asarray(r.arrays[y], dtype=np.float64) for r in runs])
        mean = np.nanmean(ys, axis=0)
        sd = np.nanstd(ys, axis=0, ddof=1) if len(runs) > 1 else np.zeros_like(mean)
        ax.errorbar(xs, mean, yerr=sd, marker="o", ms=3, capsize=2, color=f"C{i}",
                    label=f"{_label(group)} (n = {len(runs)})")
    if reference is not None:
        ax.axhline(reference, color="0.6", lw=0.8, ls=":")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7)
    return fig


def plot_profiles(results: dict) -> Figure:
    """Ring (or axis) profiles u(r) of decay scenes, seed-averaged per group, log–log."""
    fig = Figure(figsize=(5.0, 3.8), layout="constrained")
    ax = fig.subplots()
    r_max = 2.5  # at least a short segment when every profile ends near 2a
    for i, (group, runs) in enumerate(_groups(results).items()):
        r = np.asarray(runs[0].arrays["r"])
        r_max = max(r_max, float(np.max(r)))
        logs = [np.interp(np.log(r), np.log(res.arrays["r"]),
                          np.log(np.clip(res.arrays["u"], 1e-12, None))) for res in runs]
        ax.loglog(r, np.exp(np.mean(logs, axis=0)), color=_colour(i), lw=1.0,
                  label=_label(group))
    # Span the data only: the 2D scenes reach 40-50a, the sphere 10a.
    rr = np.array([2.0, r_max])
    for p, ls in ((1, ":"), (2, "--")):
        ax.loglog(rr, 0.05 * (rr / 2.0) ** -p, color="0.5", lw=0.8, ls=ls,
                  label=f"r$^{{-{p}}}$")
    _plain_ticks(ax)
    ax.set_xlabel("r / a")
    ax.set_ylabel("|u| / a")
    ax.legend(fontsize=6)
    return fig


def _plain_ticks(ax) -> None:
    """Radius ticks 1, 2, 5, 10, ... as plain numbers on a log axis (no crowded minors)."""
    ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())


def _colour(i: int) -> str:
    """The i-th colour of the default cycle."""
    return f"C{i % 10}"


def _mirror_segments(nodes: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """Segments of a quarter model and its images in x = 0 and y = 0, shape (4M, 2, 2)."""
    seg = np.asarray(nodes)[np.asarray(elements)]
    out = [seg]
    for sx, sy in ((-1, 1), (1, -1), (-1, -1)):
        out.append(seg * np.array([sx, sy]))
    return np.concatenate(out)


def plot_two_cells(results: dict) -> Figure:
    """Tensile and compressive element-strain maps, one row per ρ (first seed of each).

    Each run must hold the fields (``store_fields``): ``nodes``, ``elements``, ``strong``,
    ``strain``. The quarter model is drawn with its mirror images, so both cells show.
    """
    groups = _groups(results)
    fig = Figure(figsize=(8.0, 3.6 * len(groups)), layout="constrained")
    axes = fig.subplots(len(groups), 2, squeeze=False)
    for row, (group, runs) in zip(axes, groups.items(), strict=True):
        res = runs[0]
        strong = np.asarray(res.arrays["strong"], dtype=bool)
        eps = np.asarray(res.arrays["strain"])[strong]
        seg = _mirror_segments(res.arrays["nodes"], np.asarray(res.arrays["elements"])[strong])
        eps4 = np.tile(eps, 4)
        for ax, sign, cmap, name in ((row[0], 1.0, "Reds", "tensile"),
                                     (row[1], -1.0, "Blues", "compressive")):
            mag = np.clip(sign * eps4, 0.0, None)
            top = float(np.quantile(mag[mag > 0], 0.98)) if np.any(mag > 0) else 1.0
            order = np.argsort(mag)
            lc = LineCollection(seg[order], cmap=cmap, linewidths=0.5)
            lc.set_array(mag[order])
            lc.set_clim(0.0, top)
            ax.add_collection(lc)
            ax.autoscale()
            ax.set_aspect("equal")
            ax.set_xlabel("x / a")
            ax.set_ylabel("y / a")
            ax.set_title(f"{name} strain, {_label(group)}", fontsize=9)
            fig.colorbar(lc, ax=ax, shrink=0.8, label=f"|ln(l/L)| ({name})")
            s = res.scalars
            if sign > 0:
                ax.text(0.02, 0.02, f"tether ratio {s['tether_ratio']:.2f}",
                        transform=ax.transAxes, fontsize=7)
            else:
                ax.text(0.02, 0.02, f"|compr.|/tens. in band {s['compression_ratio']:.2f}",
                        transform=ax.transAxes, fontsize=7)
    return fig


def plot_model_vs_data(cells: dict[str, tuple[np.ndarray, np.ndarray, float]],
                       models: dict[str, tuple], *, r_ref: float = 2.0) -> Figure:
    """Measured and modelled decay curves, normalised, with the continuum lines.

    Parameters
    ----------
    cells : dict
        Cell label → ``(r/a, u/u(r_ref), n)``: measured curves, already normalised.
    models : dict
        Model label → ``(r/a, u/u(r_ref), n)``, or ``(r/a, u/u(r_ref), n, lo, hi, n_sd)``
        for a seed ensemble: the band ``lo``–``hi`` of the curves (drawn shaded) and the
        SD of n over seeds (an error bar).
    r_ref : float
        The radius (units of a) where every curve is 1.

    Returns
    -------
    Figure
        Left: the curves on log–log axes with ``(r/r_ref)^-1`` and ``^-2``. Right: the
        decay powers n of cells and models.
    """
    fig = Figure(figsize=(9.0, 4.0), layout="constrained")
    ax, ax_n = fig.subplots(1, 2, gridspec_kw={"width_ratios": [3, 2]})
    for i, (label, (r, u, _)) in enumerate(cells.items()):
        ax.loglog(r, u, "o", ms=3, color=_colour(i), mfc="none", label=f"cell {label}")
    model_colours = [("k", "0.45", "C9", "C8")[j % 4] for j in range(len(models))]
    for colour, (label, (r, u, *band)) in zip(model_colours, models.items(), strict=True):
        ax.loglog(r, u, "-", lw=1.6, color=colour, label=label)
        if len(band) >= 3:
            ax.fill_between(r, band[1], band[2], color=colour, alpha=0.18, lw=0,
                            label=f"{label}: ± SD over seeds" if len(models) < 3 else None)
    all_r = np.concatenate([v[0] for v in (*cells.values(), *models.values())])
    rr = np.geomspace(max(all_r.min(), 1.0), all_r.max(), 20)
    for p, ls in ((1, ":"), (2, "--")):
        ax.loglog(rr, (rr / r_ref) ** -p, color="0.5", ls=ls, lw=0.9,
                  label=f"continuum r$^{{-{p}}}$")
    _plain_ticks(ax)
    ax.set_xlabel("r / a (cell radius)")
    ax.set_ylabel(f"|u| / |u|(r = {r_ref:g} a)")
    ax.legend(fontsize=6, ncol=2)
    labels = [f"cell {k}" for k in cells] + list(models)
    ns = [v[2] for v in cells.values()] + [v[2] for v in models.values()]
    colours = [_colour(i) for i in range(len(cells))] + model_colours
    errs = [0.0] * len(cells) + [v[5] if len(v) > 5 and np.isfinite(v[5]) else 0.0
                                 for v in models.values()]
    ax_n.barh(range(len(ns)), ns, color=colours, xerr=errs, ecolor="0.3", capsize=2)
    ax_n.set_yticks(range(len(ns)), labels, fontsize=7)
    for p in (1, 2):
        ax_n.axvline(p, color="0.5", ls=":" if p == 1 else "--", lw=0.9)
    ax_n.set_xlabel("decay power n")
    ax_n.invert_yaxis()
    return fig


# FigureSpec kind -> the function that draws it from ``{key: SceneResult}``.
_PLOTS = {"profiles": plot_profiles, "curves": plot_curves, "strain_maps": plot_two_cells}
