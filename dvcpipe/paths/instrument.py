"""What window averaging and grid interpolation do to u(r): an instrument model for the fit.

Public surface
--------------
window_shape(field, paths, *, body, n_range, n_step, order) -> shape(r_um, n)
    The u/A that the paths would report for the field ``A r^-n r_hat``: averaged over each
    grid point's correlation window, interpolated onto the paths like the data
    (`dvcpipe.paths.sample_paths`) and averaged over the paths like the table. It is the
    ``shapes`` hook of `dvcpipe.fit.fit_cells`.

Why: a grid point's displacement is the mean over its window, and samples between grid
points are trilinear interpolations. For a field A r^-2 r_hat (each component harmonic) the
mean over a cube equals the centre value to second order, but over a box longer along z
than in-plane it does not: for a path in the x-y plane the component along the path is, to
second order in the box's SDs σ, ``A r^-2 [1 + (3 σ_par² - 1.5 σ_perp1² - 1.5 σ_perp2²) / r²]``,
lowered near the cell when σ_z > σ_x. The trilinear interpolation between z planes far
apart (a coarse z grid) lowers it the same way. Both flatten u(r): with a window of 16
voxels on 1.0 x 0.4 x 0.4 µm voxels (16 x 6.4 x 6.4 µm, grid every 8 voxels) n = 2 reads
1.885 (docs/decay.md, "Windows and grids that are not cubic in µm").
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dvcpipe.dvc.field import DisplacementField
from dvcpipe.paths.centre import CellBody
from dvcpipe.paths.clearance import window_extent_um
from dvcpipe.paths.geometry import _grid_geometry
from dvcpipe.paths.sample import RadialPaths, _path_means, balanced, sample_paths

__all__ = ["window_shape"]


def _unit_field(points: np.ndarray, centre: np.ndarray, n: float,
                radius_um: float) -> np.ndarray:
    """``-r^-n r_hat`` at `points` (..., 3) µm; zero inside the cell (its subsets mask it)."""
    d = points - centre
    r = np.sqrt(np.sum(d * d, axis=-1))
    inside = r < max(radius_um, 1e-9)
    rs = np.where(inside, 1.0, r)
    return np.where(inside[..., None], 0.0, -(rs ** (-n - 1.0))[..., None] * d)


def _model_samples(field: DisplacementField, paths: RadialPaths, n: float,
                   nodes: np.ndarray, weights: np.ndarray, radius_um: float) -> np.ndarray:
    """The model's |u · d| along `paths` averaged like the table, shape (n_r,); NaN: none."""
    origin, spacing, _ = _grid_geometry(field)
    shape = np.asarray(field.shape)
    pts = paths.points()[paths.active()]
    # Only the corners the trilinear interpolation of a path sample reads are needed.
    base = np.floor((pts - origin) / spacing).astype(np.int64)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    idx = np.clip((base[:, None, :] + corners[None]).reshape(-1, 3), 0, shape - 1)
    idx = np.unique(idx, axis=0)
    idx = idx[field.valid[idx[:, 0], idx[:, 1], idx[:, 2]]]
    grid_pts = origin + idx * spacing                                    # (m, 3)
    u_pts = np.zeros((len(idx), 3))
    for node, w in zip(nodes, weights, strict=True):
        u_pts += w * _unit_field(grid_pts + node, paths.centre_um, n, radius_um)
    u = np.full((3, *field.shape), np.nan, dtype=np.float64)
    valid = np.zeros(field.shape, dtype=bool)
    u[:, idx[:, 0], idx[:, 1], idx[:, 2]] = u_pts.T
    valid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    model = DisplacementField(grid=field.grid, u=u, quality=np.where(valid, 1.0, np.nan),
                              valid=valid)
    along = sample_paths(model, paths)                                  # (n_paths, n_r)
    # Averaged as the table averages the data (`balanced`, then the mean over paths): the
    # window changes each path's amplitude by its direction, and the balancing reads that
    # as the path's amplitude factor where some paths end.
    per_path = _path_means(balanced(along[None]))
    have = np.isfinite(per_path)
    count = have.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, np.where(have, per_path, 0.0).sum(axis=0) / count, np.nan)


def window_shape(
    field: DisplacementField,
    paths: RadialPaths,
    *,
    body: CellBody | None = None,
    n_range: tuple[float, float] = (-1.0, 5.0),
    n_step: float = 0.2,
    order: int = 4,
) -> Callable[[np.ndarray, float], np.ndarray]:
    """The instrument model of window averaging and grid interpolation along `paths`.

    Parameters
    ----------
    field : DisplacementField
        Its grid, validity and window (``field.settings``, `window_extent_um`; without
        them the grid points are point values and only the interpolation counts).
    paths : RadialPaths
        The paths the profile was sampled along (`dvcpipe.paths.RadialProfile.paths`).
    body : CellBody, optional
        With a radius, the window's part inside the cell carries no displacement (the cell
        is left out of the subsets).
    n_range, n_step : floats
        The model is computed at powers n on this grid and interpolated (cubic spline of
        its log ratio to r^-n, which is smooth in n); outside it, computed at each call.
    order : int
        Gauss-Legendre nodes per axis of the window's mean (4: exact for polynomials up to
        degree 7 over the box).

    Returns
    -------
    callable ``shape(r_um, n) -> ndarray``
        u/A at the radii r (µm) for the field ``A r^-n r_hat``: positive, vectorised over
        r. Exact on ``paths.r_um``; between them the correction to r^-n is interpolated in
        log r, beyond them held at its end values. Radii where no path has a model sample
        take r^-n.
    """
    from scipy.interpolate import CubicSpline

    window = window_extent_um(field)
    g, gw = np.polynomial.legendre.leggauss(order)
    if window is None:
        nodes, weights = np.zeros((1, 3)), np.ones(1)
    else:
        # The window's mean as a product rule over its box (edges `window`, µm).
        axes = [0.5 * w * g for w in window]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        weights = (np.stack(np.meshgrid(gw, gw, gw, indexing="ij"), axis=-1)
                   .reshape(-1, 3).prod(axis=1) / 8.0)
    radius = float(body.radius_um) if body is not None and body.radius_um else 0.0
    r_all = np.asarray(paths.r_um, dtype=np.float64)

    def log_ratio(n: float) -> np.ndarray:
        m = _model_samples(field, paths, n, nodes, weights, radius)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.log(m) + n * np.log(r_all)
        return np.where(np.isfinite(out), out, 0.0)

    n_grid = np.arange(n_range[0], n_range[1] + 0.5 * n_step, n_step)
    spline = CubicSpline(n_grid, np.stack([log_ratio(float(n)) for n in n_grid]), axis=0)

    log_r = np.log(r_all)

    def shape(r_um, n: float) -> np.ndarray:
        r = np.atleast_1d(np.asarray(r_um, dtype=np.float64))
        n = float(n)
        corr = spline(n) if n_range[0] <= n <= n_range[1] else log_ratio(n)
        # Exact on the paths' radii; between them (a plotted curve) the correction is
        # interpolated in log r, and held at the end values beyond them.
        return np.exp(np.interp(np.log(r), log_r, corr) - n * np.log(r))

    return shape
