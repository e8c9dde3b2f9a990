"""Scene: two contracting cells and the tethers between them (SPEC section 3).

Public surface
--------------
NAME = "two_cells"
SUMMARY
    The tether and densification numbers a sweep aggregates over seeds.
Params
    Shared network parameters plus resolution a/h, the region size, the cell's height above
    the symmetry boundary, contraction, band geometry and fit range.
build(params) -> TwoCellModel
simulate(params) -> SceneResult
    Solve; element strains for the maps; tether-localisation and densification numbers.
figures() -> dict[str, FigureSpec]
    The scene's own figures (drawn by `dvcpipe.plots.scenes`).
band_masks(midpoints, params) -> dict of masks
band_shares(planes) -> dict of the share of each band the model holds
band_numbers(strain, masks, weights, shares=...) -> the tether and densification numbers

Geometry
--------
Lengths in units of the cell radius a = 1, spacing h = 1/resolution. The region is the
square ``|x| <= S/2``, ``0 <= y <= S`` (S = ``size``) with the cell centred at (0, d),
d = ``height``. The bottom y = 0 is a symmetry boundary: the network continues in its
mirror image, which holds the second cell at (0, -d) — the cells are 2d apart. The other
sides are free. The cell is the ring of nodes with ``|r - a| <= h/2`` about (0, d), moved
``contraction · a`` radially inward as in the circle scene.

Model only what is needed: the problem is also mirror-symmetric about x = 0, so the scene
models the quarter x >= 0, y >= 0 of the two-cell problem with mirror planes at x = 0 and
y = 0 (`dvcpipe.network.scenes._common`): a quarter of the nodes of the full two-cell
region, half of the region with the bottom boundary alone. The maps are drawn on the
mirrored network (`dvcpipe.plots.scenes.plot_two_cells`).

What the maps show, in numbers
------------------------------
Three bands of the same size, width 2a and length d - a, measured on the elements' reference
midpoints: the **band** between the cells (``|x| <= a``, ``0 <= y <= d - a``), a **side**
band at 90° about the cell centre (``a <= x <= d``, ``|y - d| <= a``: the one at x > 0)
and the **far** band opposite the band (``|x| <= a``, ``d + a <= y <= 2d``). The band and
the far band straddle the mirror plane x = 0, so the quarter model holds half of each
(``band_shares``) and the side band whole; every band's sum is divided by the share of it
the model holds, so that the numbers compare equal areas of the full two-cell network
(`band_numbers`; `tests/test_network_scenes_two_cells.py` checks the quarter against the
unreduced model). On the strong elements:

``tether_ratio``
    Sum of tensile strains in the band over that in the side band (equal areas). Radially
    symmetric tension about a lone cell gives 1 (`tests/test_network_scenes_two_cells.py`:
    exactly 1 on the undiluted, unjittered lattice, by its 90° symmetry); the second cell's
    own field adds tension between the cells, so a linear network (ρ = 1) reads somewhat
    above 1 (about 1.4 at 8a, 1.2 at 20a apart); tethers — tension concentrated on the
    line joining the cells — give a ratio well above that.
``tether_share``
    The band's share of the tensile strain of band and side band together (0.5 when
    radially symmetric).
``compression_ratio``
    Mean magnitude of the compressive strains over the mean tensile strain in the band
    (the study: above 2 with microbuckling, densification of the band).
``compression_peak_ratio``
    The same with peak values: the 95th percentile of the compressive strain magnitudes
    over that of the tensile strains in the band (``band_compression_p95``,
    ``band_tension_p95``). A percentile rather than the largest element, so that one
    element does not set it. Unlike the sums and means, the interpolated percentile of the
    quarter (an in-plane element at weight 1/2) is not exactly that of the unreduced
    network (the element and its image listed once each): on a band of ~50 elements the
    two differ by up to ~10 %, less on larger bands.
``far_ratio``
    Tensile strain in the band over that in the far band (same distance from the cell, the
    other side): what the neighbouring cell adds.

The ring profile of |u| about the cell (rings from a to S/2, the nodes of the modelled
half-space y >= 0) is stored as ``r``, ``u`` with the usual fits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.network.analysis import ring_average, ring_edges
from dvcpipe.network.lattice import Network, dilute, square_lattice_2d
from dvcpipe.network.scenes import FigureSpec, SceneResult
from dvcpipe.network.scenes._common import (
    BaseParams,
    Plane,
    base_scalars,
    check_fit_ranges,
    cut_cell,
    field_arrays,
    fit_profile,
    halve_in_plane,
    mirror_conditions,
    mirror_jitter,
    plain,
    plane_weights,
    seeds,
    solve_scene,
    strain_histogram,
)

__all__ = ["NAME", "SUMMARY", "Params", "TwoCellModel", "band_masks", "band_numbers",
           "band_shares", "build", "figures", "simulate"]

NAME = "two_cells"

# Aggregated over seeds by the ``simulate`` pipeline (summary.csv).
SUMMARY = ("tether_ratio", "tether_share", "far_ratio", "compression_ratio",
           "compression_peak_ratio")

PLANES = [Plane(0), Plane(1)]


@dataclass(frozen=True)
class Params(BaseParams):
    """Parameters of one two-cell run (shared fields: `BaseParams`).

    Attributes
    ----------
    resolution : float
        a / h, >= 1.
    size : float
        Side S of the square region over a.
    height : float
        Height d of the cell centre above the symmetry boundary over a (cells 2d apart),
        with ``1 < d`` and ``2d <= S``, ``d + a < S/2`` (room for the side band).
    contraction : float
        Inward displacement of the cell nodes over a, in (0, 1).
    fit_range, finite_fit_range : (float, float)
        r / a ranges of the ring-profile fits, within [1, S/2].
    store_fields : bool
        Default True: the maps need the element strains.
    """

    resolution: float = 4.0
    size: float = 20.0
    height: float = 4.0
    contraction: float = 0.1
    fit_range: tuple[float, float] = (1.5, 8.0)
    finite_fit_range: tuple[float, float] = (1.5, 10.0)
    store_fields: bool = True

    def __post_init__(self) -> None:
        self.check_common(8.0)
        if not self.resolution >= 1.0:
            raise InputError(f"resolution a/h must be >= 1, got {self.resolution}")
        if not (1.0 < self.height and 2.0 * self.height <= self.size
                and self.height + 1.0 < self.size / 2):
            raise InputError(f"height {self.height} and size {self.size} must satisfy "
                             "1 < height, 2*height <= size, height + 1 < size/2")
        if not 0.0 < self.contraction < 1.0:
            raise InputError(f"contraction must be in (0, 1), got {self.contraction}")
        check_fit_ranges(self, self.size / 2, "size/2")


@dataclass(frozen=True)
class TwoCellModel:
    """The assembled quarter problem.

    Attributes
    ----------
    network : Network
    prescribed : ndarray, shape (N, 2)
    cell : ndarray, shape (N,), bool
    centre : ndarray, shape (2,)
        The cell centre (0, d).
    h : float
    """

    network: Network
    prescribed: np.ndarray
    cell: np.ndarray
    centre: np.ndarray
    h: float


def build(params: Params) -> TwoCellModel:
    """Quarter region, mirror jitter, cell ring, dilution, halving, conditions."""
    h = 1.0 / params.resolution
    nx = math.floor(params.size / 2 / h + 1e-9)
    ny = math.floor(params.size / h + 1e-9)
    net = square_lattice_2d((nx + 1, ny + 1), h)
    centre = np.array([0.0, params.height])
    jitter_rng, dilution_rng = seeds(params.seed)
    net = mirror_jitter(net, params.jitter, PLANES, seed=jitter_rng)
    r = np.linalg.norm(net.nodes - centre, axis=1)
    net, cell = cut_cell(net, r <= 1.0 + h / 2, shell=np.abs(r - 1.0) <= h / 2)
    net = dilute(net, params.connectivity, weak=params.weak, seed=dilution_rng)
    net = halve_in_plane(net, PLANES)
    net.info.update(seed=params.seed, centre=centre.tolist())
    prescribed = np.full(net.nodes.shape, np.nan)
    d = net.nodes[cell] - centre
    prescribed[cell] = -params.contraction * d / np.linalg.norm(d, axis=1)[:, None]
    prescribed = mirror_conditions(prescribed, net.nodes, PLANES, h)
    return TwoCellModel(network=net, prescribed=prescribed, cell=cell, centre=centre, h=h)


def band_masks(midpoints: np.ndarray, params: Params) -> dict[str, np.ndarray]:
    """Elements (by reference midpoint, shape (M, 2)) in the band, side and far bands.

    Works on the quarter model and on the unreduced one alike: the band and the far band
    are ``|x| <= a`` (both sides of x = 0), the side band the one at x > 0 only, so that on
    the unreduced network the three have the same area 2a (d - a).
    """
    x, y = midpoints[:, 0], midpoints[:, 1]
    d = params.height
    return {
        "band": (np.abs(x) <= 1.0) & (y >= 0.0) & (y <= d - 1.0),
        "side": (x >= 1.0) & (x <= d) & (np.abs(y - d) <= 1.0),
        "far": (np.abs(x) <= 1.0) & (y >= d + 1.0) & (y <= 2.0 * d),
    }


def band_shares(planes: list[Plane]) -> dict[str, float]:
    """The share of each band's area that a model with mirror `planes` holds.

    With the plane x = 0 the model holds the half x >= 0 of the band and of the far band
    (both straddle it) and the whole side band (a <= x): without dividing by these shares
    the band's sum would be that of half the side band's area (the tether ratio halved).
    The plane y = 0 cuts no band: the bands lie in y >= 0, the half-space of one cell.
    """
    straddle = 0.5 if any(p.axis == 0 and p.value == 0.0 for p in planes) else 1.0
    return {"band": straddle, "side": 1.0, "far": straddle}


def simulate(params: Params) -> SceneResult:
    """Run one two-cell model.

    Returns
    -------
    SceneResult
        ``scalars``: convergence and size, ``tether_ratio``, ``tether_share``,
        ``compression_ratio``, ``compression_peak_ratio``, ``far_ratio``,
        ``band_tension_mean``, ``band_compression_mean``, ``band_tension_p95``,
        ``band_compression_p95`` (NaN when unconverged), the ring-profile fits
        ``n_power``, ``n_finite``, ... and ``strain_*``. ``arrays``: ``r``, ``u``, ``u_sd``,
        ``u_radial``, ``count``; ``strain_bins``, ``strain_counts``; with ``store_fields``
        (default) the fields for the maps.
    """
    model = build(params)
    net = model.network
    sol, solve_s = solve_scene(net, model.prescribed, params)
    scalars = base_scalars(net, model.prescribed, sol, solve_s)
    mid = 0.5 * (net.nodes[net.elements[:, 0]] + net.nodes[net.elements[:, 1]])
    masks = {k: m & net.strong for k, m in band_masks(mid, params).items()}
    scalars.update(band_numbers(sol.strain, masks, plane_weights(net, PLANES),
                                shares=band_shares(PLANES), valid=bool(sol.converged)))
    profile = ring_average(net.nodes, sol.u, centre=model.centre,
                           edges=ring_edges(1.0, params.size / 2, model.h))
    scalars.update(fit_profile(profile, params.fit_range, params.finite_fit_range,
                               valid=bool(sol.converged)))
    arrays = {"r": profile.r, "u": profile.u, "u_sd": profile.u_sd,
              "u_radial": profile.u_radial, "count": profile.count,
              **strain_histogram(sol.strain, net.strong)}
    if params.store_fields:
        arrays.update(field_arrays(net, sol))
    return SceneResult(scene=NAME, params=plain(params), scalars=scalars, arrays=arrays,
                       network=net, solution=sol)


def band_numbers(strain: np.ndarray, masks: dict[str, np.ndarray], weights: np.ndarray, *,
                 shares: dict[str, float] | None = None,
                 valid: bool = True) -> dict[str, float]:
    """Tether and densification numbers from element strains and band masks (module doc).

    Parameters
    ----------
    strain : ndarray, shape (M,)
        Element strains.
    masks : dict of ndarray, shape (M,), bool
        ``band``, ``side`` and ``far`` (`band_masks`, restricted to the strong elements).
    weights : ndarray, shape (M,)
        Counts mirror-plane elements by the share of them modelled
        (`_common.plane_weights`), so the numbers are those of the full two-cell network.
    shares : dict of float, optional
        The share of each band's area the model holds (`band_shares`); each band's tension
        sum is divided by it, so the ratios compare equal areas. Default: 1 for every band
        (an unreduced model).
    valid : bool
        False gives NaN for every number (an unconverged run).
    """
    keys = ("tether_ratio", "tether_share", "far_ratio", "compression_ratio",
            "compression_peak_ratio", "band_tension_mean", "band_compression_mean",
            "band_tension_p95", "band_compression_p95")
    if not valid:
        return dict.fromkeys(keys, float("nan"))
    shares = {k: 1.0 for k in masks} if shares is None else shares
    eps = np.asarray(strain, dtype=np.float64)
    tension = {k: float(np.sum(weights[m] * np.clip(eps[m], 0.0, None))) / shares[k]
               for k, m in masks.items()}
    band, w = eps[masks["band"]], weights[masks["band"]]
    ten, com = band > 0, band < 0
    mean_t = float(np.average(band[ten], weights=w[ten])) if ten.any() else float("nan")
    mean_c = float(-np.average(band[com], weights=w[com])) if com.any() else float("nan")
    peak_t = _weighted_quantile(band[ten], w[ten], 0.95)
    peak_c = _weighted_quantile(-band[com], w[com], 0.95)
    with np.errstate(divide="ignore", invalid="ignore"):
        return {
            "tether_ratio": tension["band"] / tension["side"],
            "tether_share": tension["band"] / (tension["band"] + tension["side"]),
            "far_ratio": tension["band"] / tension["far"],
            "compression_ratio": mean_c / mean_t,
            "compression_peak_ratio": peak_c / peak_t,
            "band_tension_mean": mean_t,
            "band_compression_mean": mean_c,
            "band_tension_p95": peak_t,
            "band_compression_p95": peak_c,
        }


def _weighted_quantile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    """Quantile `q` of `values` with `weights` (NaN when empty).

    The inverse of the weighted empirical distribution, each value at the middle of its
    weight's step.
    """
    if values.size == 0:
        return float("nan")
    order = np.argsort(values)
    v, w = values[order], weights[order].astype(np.float64)
    cum = (np.cumsum(w) - 0.5 * w) / w.sum()
    return float(np.interp(q, cum, v))


def figures() -> dict[str, FigureSpec]:
    """Tensile and compressive element-strain maps (runs with ``store_fields``)."""
    return {"strain_maps": FigureSpec("strain_maps")}
