"""Radial paths from a cell centre, |u| sampled along them, averaged into u(r).

Public surface
--------------
RadialPaths
    Centre, unit directions, radii and per-path lengths; ``.points()`` gives positions.
fibonacci_directions(n)
    Nearly uniform unit vectors on the sphere (the candidates of automatic choice).
choose_directions(fields, centre_um, ...)
    Directions through well-correlated matrix, spread apart, avoiding the cell body.
make_paths(fields, centre_um, ...)
    Validated paths: given or automatic directions, length, step, start radius.
sample_paths(field, paths)
    |u| along each path, shape (n_paths, n_r).
radial_profile(fields, centre, ...)
    The averaged u(r) table (``cell, r_um, u_um, u_sd, n_samples``) of one cell.
estimate_noise(field, ...), profile_noise(point_sd, table)
    The measurement noise of one grid point, and of the averaged table.

Conventions: positions and directions are (z, y, x), in µm, measured from the centre of voxel
(0, 0, 0) like `DisplacementField.grid`. Paths that would leave the displacement grid are an
error unless ``truncate=True``, which ends each such path at the grid's edge (its samples
beyond are NaN and the table's ``n_samples`` drops there); an error is the default because a
silently shortened path changes which radii the fit sees.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from dvcpipe.dvc.field import DisplacementField
from dvcpipe.errors import InputError
from dvcpipe.paths._interp import interpolate_field
from dvcpipe.paths.centre import CellBody

__all__ = [
    "RadialPaths",
    "RadialProfile",
    "choose_directions",
    "estimate_noise",
    "fibonacci_directions",
    "make_paths",
    "profile_noise",
    "radial_profile",
    "sample_paths",
]

TABLE_COLUMNS = ("cell", "r_um", "u_um", "u_sd", "n_samples")


@dataclass(frozen=True)
class RadialPaths:
    """Straight paths from a centre.

    Attributes
    ----------
    centre_um : ndarray, shape (3,)
        Start point (z, y, x), µm.
    directions : ndarray, shape (n_paths, 3)
        Unit vectors (z, y, x).
    r_um : ndarray, shape (n_r,)
        Sampled distances from the centre, µm, shared by all paths.
    lengths_um : ndarray, shape (n_paths,)
        Where each path ends (the requested length, or less where truncated at the grid).
    """

    centre_um: np.ndarray
    directions: np.ndarray
    r_um: np.ndarray
    lengths_um: np.ndarray

    def points(self) -> np.ndarray:
        """Sample positions (z, y, x) µm, shape (n_paths, n_r, 3)."""
        return (self.centre_um[None, None, :]
                + self.r_um[None, :, None] * self.directions[:, None, :])

    def active(self) -> np.ndarray:
        """Bool (n_paths, n_r): the sample lies on its (possibly truncated) path."""
        return self.r_um[None, :] <= self.lengths_um[:, None] + 1e-9


@dataclass(frozen=True)
class RadialProfile:
    """u(r) of one cell, averaged over paths and time points.

    Attributes
    ----------
    table : pandas.DataFrame
        Columns ``cell, r_um, u_um, u_sd, n_samples``: mean |u| (µm) at distance r (µm) over
        every path and time point with a sample there, the standard deviation of those
        samples (ddof=1; NaN for a single sample), and their number. Radii without any
        sample are left out.
    paths : RadialPaths
    samples : ndarray, shape (n_times, n_paths, n_r)
        The individual |u| samples, µm (NaN where none).
    times : tuple of int
        Indices into the field sequence that were averaged.
    """

    table: pd.DataFrame
    paths: RadialPaths
    samples: np.ndarray
    times: tuple[int, ...]


def _grid_geometry(field: DisplacementField) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    origin, spacing, last = np.empty(3), np.empty(3), np.empty(3)
    for a, g in enumerate(field.grid):
        if len(g) < 2:
            raise InputError(f"displacement grid has a single point along axis {'zyx'[a]}; "
                             f"paths need at least 2")
        d = np.diff(g)
        if np.any(d <= 0) or np.ptp(d) > 1e-6 * abs(d[0]):
            raise InputError(f"displacement grid along {'zyx'[a]} is not regular")
        origin[a], spacing[a], last[a] = g[0], d.mean(), g[-1]
    return origin, spacing, last


def fibonacci_directions(n: int) -> np.ndarray:
    """`n` nearly uniformly spread unit vectors (z, y, x) on the sphere (Fibonacci lattice).

    Returns
    -------
    ndarray, float64, shape (n, 3)
    """
    if n < 1:
        raise ValueError("n must be >= 1")
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    rho = np.sqrt(1.0 - z * z)
    return np.column_stack([z, rho * np.sin(phi), rho * np.cos(phi)])


def _radii(length_um: float, step_um: float, r_min_um: float) -> np.ndarray:
    if not (np.isfinite(length_um) and length_um > 0):
        raise InputError(f"path length must be a positive number of µm, got {length_um}")
    if not (np.isfinite(step_um) and step_um > 0):
        raise InputError(f"path step must be a positive number of µm, got {step_um}")
    if not (np.isfinite(r_min_um) and 0 <= r_min_um <= length_um):
        raise InputError(f"path start radius must be in [0, length] = [0, {length_um}] µm, "
                         f"got {r_min_um}")
    count = int(np.floor((length_um - r_min_um) / step_um + 1e-9)) + 1
    return r_min_um + step_um * np.arange(count)


def _exit_radius(centre: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Distance from `centre` (inside the box [lo, hi]) along unit `d` to the box's edge."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (hi - centre) / d, np.where(d < 0, (lo - centre) / d, np.inf))
    return float(np.min(t))


def _as_fields(fields) -> list[DisplacementField]:
    if isinstance(fields, DisplacementField):
        return [fields]
    fields = list(fields)
    if not fields:
        raise InputError("no displacement fields to sample")
    return fields


def _check_times(times, count: int) -> tuple[int, ...]:
    if times is None:
        return tuple(range(count))
    out = []
    for t in times:
        if isinstance(t, bool) or not isinstance(t, int | np.integer):
            raise InputError(f"time index {t!r} is not an integer")
        if not 0 <= t < count:
            raise InputError(f"time index {t} is out of range: there are {count} "
                             f"displacement fields (indices 0..{count - 1})")
        out.append(int(t))
    if not out:
        raise InputError("no time points chosen")
    if len(set(out)) != len(out):
        raise InputError(f"time indices repeat: {list(times)}")
    return tuple(out)


def _centre_of(centre) -> tuple[np.ndarray, CellBody | None]:
    if isinstance(centre, CellBody):
        return np.asarray(centre.centre_um, dtype=np.float64), centre
    c = np.asarray(centre, dtype=np.float64)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise InputError(f"cell centre must be three numbers (z, y, x) µm, got {centre!r}")
    return c, None


def _path_scores(fields, centre, dirs, r, lengths, body: CellBody | None,
                 voxel_size) -> np.ndarray:
    """Mean over samples and fields of validity x quality at the nearest grid point."""
    origin, spacing, _ = _grid_geometry(fields[0])
    pts = centre[None, None, :] + r[None, :, None] * dirs[:, None, :]
    on_path = r[None, :] <= lengths[:, None] + 1e-9
    n = np.asarray(fields[0].shape)
    idx = np.clip(np.rint((pts - origin) / spacing).astype(np.int64), 0, n - 1)
    good = np.zeros(pts.shape[:2])
    for f in fields:
        q = np.where(f.valid & np.isfinite(f.quality), np.clip(f.quality, 0.0, 1.0), 0.0)
        good += q[idx[..., 0], idx[..., 1], idx[..., 2]]
    good /= len(fields)
    if body is not None and body.mask is not None and voxel_size is not None:
        vs = np.asarray(voxel_size, dtype=np.float64)
        m = body.mask
        vidx = np.clip(np.rint(pts / vs).astype(np.int64), 0, np.asarray(m.shape) - 1)
        good[m[vidx[..., 0], vidx[..., 1], vidx[..., 2]]] = 0.0
    good[~on_path] = 0.0
    # Normalised by the requested number of samples: a truncated path scores lower.
    return good.sum(axis=1) / len(r)


def choose_directions(
    fields,
    centre_um,
    *,
    n_paths: int = 3,
    length_um: float = 100.0,
    step_um: float | None = None,
    r_min_um: float | None = None,
    body: CellBody | None = None,
    voxel_size=None,
    truncate: bool = False,
    n_candidates: int = 256,
    min_angle_deg: float = 60.0,
) -> np.ndarray:
    """Pick path directions through well-correlated matrix, spread apart.

    Each of `n_candidates` Fibonacci-sphere directions is scored by the mean, over its
    samples and over `fields`, of ``valid * quality`` at the nearest grid point (0 inside
    the cell body when `body` has a mask). With `voxel_size` the score is also multiplied
    by ``min(voxel_size) / |voxel_size * d|``, the resolution along the direction relative
    to the finest, so paths along a coarse (z) axis are taken only where the in-plane matrix
    is poor. Directions are then taken greedily by score,
    skipping any closer than `min_angle_deg` to one already taken; if fewer than `n_paths`
    remain the angle is relaxed by steps of 0.8.

    Parameters
    ----------
    fields : DisplacementField or sequence of them
        Same grid for all (e.g. the time points to be averaged).
    centre_um : sequence of 3 floats
        Path origin (z, y, x), µm.
    n_paths, length_um, step_um, r_min_um, truncate
        As in `make_paths`.
    body : CellBody, optional
        Its mask (if any) marks samples that lie in the cell.
    voxel_size : sequence of 3 floats, optional
        (dz, dy, dx) µm of the imaged volume: weights directions by resolution, and
        places the body mask (needed with a mask).
    n_candidates : int
        Number of candidate directions.
    min_angle_deg : float
        Smallest angle between chosen directions before relaxing.

    Returns
    -------
    ndarray, shape (n_paths, 3)
        Unit vectors (z, y, x), best score first.

    Raises
    ------
    InputError
        Fewer than `n_paths` candidates fit inside the grid (without `truncate`), or none
        meets any valid matrix.
    """
    fields = _as_fields(fields)
    centre = np.asarray(centre_um, dtype=np.float64)
    origin, spacing, last = _grid_geometry(fields[0])
    step = float(spacing.min()) if step_um is None else float(step_um)
    r0 = (body.radius_um if body is not None and body.radius_um else step) \
        if r_min_um is None else float(r_min_um)
    r = _radii(length_um, step, r0)
    cand = fibonacci_directions(n_candidates)
    exits = np.array([_exit_radius(centre, d, origin, last) for d in cand])
    lengths = np.minimum(exits, length_um)
    fits = exits >= length_um - 1e-9
    if not truncate and fits.sum() < n_paths:
        raise InputError(
            f"only {int(fits.sum())} of {n_candidates} directions fit a {length_um:g} µm path "
            f"inside the displacement grid (the longest fits {exits.max():.1f} µm); use "
            f"shorter paths or allow truncation"
        )
    score = _path_scores(fields, centre, cand, r, lengths, body, voxel_size)
    if voxel_size is not None:
        # A path along a coarse axis samples a field measured at that axis's resolution
        # (confocal z is typically 2-5x coarser): weight by the finest voxel edge over the
        # voxel extent along the direction, so in-plane paths win unless their matrix is poor.
        vs = np.asarray(voxel_size, dtype=np.float64)
        score = score * vs.min() / np.sqrt(((cand * vs) ** 2).sum(axis=1))
    if not truncate:
        score = np.where(fits, score, -1.0)
    order = np.argsort(-score, kind="stable")
    order = order[score[order] > 0]
    if len(order) < n_paths:
        raise InputError(f"only {len(order)} directions from the centre cross valid matrix; "
                         f"{n_paths} paths requested")
    angle = np.deg2rad(min_angle_deg)
    while True:
        chosen: list[int] = []
        for i in order:
            if all(cand[i] @ cand[j] <= np.cos(angle) for j in chosen):
                chosen.append(int(i))
                if len(chosen) == n_paths:
                    return cand[chosen]
        angle *= 0.8


def make_paths(
    fields,
    centre,
    *,
    directions=None,
    n_paths: int = 3,
    length_um: float = 100.0,
    step_um: float | None = None,
    r_min_um: float | None = None,
    truncate: bool = False,
    voxel_size=None,
) -> RadialPaths:
    """Radial paths from a cell centre, checked against the displacement grid.

    Parameters
    ----------
    fields : DisplacementField or sequence of them
        The grid (and, for automatic directions, the validity and quality) of these.
    centre : CellBody or sequence of 3 floats
        Path origin (z, y, x), µm.
    directions : array-like (k, 3), optional
        Directions (z, y, x), normalised here. Default: `n_paths` chosen automatically by
        `choose_directions`.
    n_paths : int
        Number of automatic directions (default 3).
    length_um : float
        Path length, µm (default 100).
    step_um : float, optional
        Distance between samples, µm. Default: the smallest grid spacing.
    r_min_um : float, optional
        First sampled radius. Default: the cell body's equivalent radius when known, else
        one step.
    truncate : bool
        End paths at the grid's edge instead of raising.
    voxel_size : sequence of 3 floats, optional
        (dz, dy, dx) µm of the imaged volume (automatic directions: resolution weighting,
        and needed with a body mask).

    Raises
    ------
    InputError
        Centre outside the grid, bad directions/length/step, or a path leaving the grid
        without `truncate`.
    """
    fields = _as_fields(fields)
    c, body = _centre_of(centre)
    origin, spacing, last = _grid_geometry(fields[0])
    if np.any(c < origin - 1e-9) or np.any(c > last + 1e-9):
        raise InputError(
            "cell centre (z, y, x) = ({:.2f}, {:.2f}, {:.2f}) µm is outside the displacement "
            "grid, which spans {:.2f}..{:.2f}, {:.2f}..{:.2f}, {:.2f}..{:.2f} µm".format(
                *c, *np.column_stack([origin, last]).ravel())
        )
    step = float(spacing.min()) if step_um is None else float(step_um)
    if r_min_um is None:
        r_min_um = body.radius_um if body is not None and body.radius_um else step
    r = _radii(float(length_um), step, float(r_min_um))
    if directions is None:
        if isinstance(n_paths, bool) or not isinstance(n_paths, int | np.integer) \
                or n_paths < 1:
            raise InputError(f"number of paths must be a positive integer, got {n_paths!r}")
        dirs = choose_directions(fields, c, n_paths=int(n_paths), length_um=float(length_um),
                                 step_um=step, r_min_um=float(r_min_um), body=body,
                                 voxel_size=voxel_size, truncate=truncate)
    else:
        dirs = np.asarray(directions, dtype=np.float64)
        if dirs.ndim == 1:
            dirs = dirs[None, :]
        if dirs.ndim != 2 or dirs.shape[1] != 3 or len(dirs) == 0 \
                or not np.all(np.isfinite(dirs)):
            raise InputError(f"path directions must be (z, y, x) triples, got {directions!r}")
        norm = np.linalg.norm(dirs, axis=1)
        if np.any(norm < 1e-12):
            raise InputError("a path direction is the zero vector")
        dirs = dirs / norm[:, None]
    exits = np.array([_exit_radius(c, d, origin, last) for d in dirs])
    short = np.flatnonzero(exits < length_um - 1e-9)
    if len(short) and not truncate:
        i = int(short[0])
        raise InputError(
            "path {} (direction z, y, x = {:.2f}, {:.2f}, {:.2f}) leaves the displacement grid "
            "at r = {:.1f} µm, before its length {:g} µm; shorten the paths, move them, or "
            "allow truncation".format(i + 1, *dirs[i], exits[i], length_um)
        )
    lengths = np.minimum(exits, float(length_um))
    if np.any(lengths < r[0]):
        raise InputError(f"a path leaves the displacement grid before its first sample at "
                         f"r = {r[0]:.1f} µm")
    return RadialPaths(centre_um=c, directions=dirs, r_um=r, lengths_um=lengths)


def sample_paths(field: DisplacementField, paths: RadialPaths) -> np.ndarray:
    """|u| along each path by trilinear interpolation over valid grid points only.

    Parameters
    ----------
    field : DisplacementField
    paths : RadialPaths

    Returns
    -------
    ndarray, float64, shape (n_paths, n_r)
        |u| in µm; NaN beyond a truncated path's end or where no valid grid point is near.
    """
    origin, spacing, _ = _grid_geometry(field)
    pts = paths.points()
    vec = interpolate_field(field.u, field.valid, origin, spacing, pts.reshape(-1, 3))
    mag = np.sqrt(np.sum(vec * vec, axis=1)).reshape(pts.shape[:2])
    mag[~paths.active()] = np.nan
    return mag


def _table(samples: np.ndarray, r: np.ndarray, cell) -> pd.DataFrame:
    flat = samples.reshape(-1, samples.shape[-1])
    ok = np.isfinite(flat)
    n = ok.sum(axis=0)
    s = np.where(ok, flat, 0.0)
    keep = n > 0
    mean = np.zeros_like(r, dtype=np.float64)
    mean[keep] = s.sum(axis=0)[keep] / n[keep]
    sd = np.full_like(mean, np.nan)
    many = n > 1
    dev = np.where(ok, flat - mean[None, :], 0.0)
    sd[many] = np.sqrt((dev * dev).sum(axis=0)[many] / (n[many] - 1))
    return pd.DataFrame({
        "cell": [cell] * int(keep.sum()),
        "r_um": r[keep],
        "u_um": mean[keep],
        "u_sd": sd[keep],
        "n_samples": n[keep].astype(np.int64),
    })


def radial_profile(
    fields,
    centre,
    *,
    directions=None,
    n_paths: int = 3,
    length_um: float = 100.0,
    step_um: float | None = None,
    r_min_um: float | None = None,
    times: Sequence[int] | None = None,
    truncate: bool = False,
    voxel_size=None,
    cell=1,
    paths: RadialPaths | None = None,
) -> RadialProfile:
    """u(r) of one cell: |u| along radial paths, averaged over paths and time points.

    Parameters
    ----------
    fields : DisplacementField or sequence of them
        One field per time point, all on the same grid.
    centre : CellBody or sequence of 3 floats
        Cell centre (z, y, x), µm.
    directions, n_paths, length_um, step_um, r_min_um, truncate, voxel_size
        As in `make_paths`; automatic directions are chosen once, from the chosen time
        points together, and used for all of them.
    times : sequence of int, optional
        Indices into `fields` to average (default: all).
    cell : int or str
        Label written in the table's ``cell`` column.
    paths : RadialPaths, optional
        Use these paths instead of building them.

    Returns
    -------
    RadialProfile

    Raises
    ------
    InputError
        Time index out of range or repeated, fields on different grids, or any error of
        `make_paths`.
    """
    fields = _as_fields(fields)
    chosen = _check_times(times, len(fields))
    sel = [fields[t] for t in chosen]
    g0 = fields[0].grid
    for t in chosen:
        if fields[t].shape != fields[0].shape or not all(
                np.allclose(a, b) for a, b in zip(fields[t].grid, g0, strict=True)):
            raise InputError(f"displacement field {t} is on a different grid from field 0")
    if paths is None:
        paths = make_paths(sel, centre, directions=directions, n_paths=n_paths,
                           length_um=length_um, step_um=step_um, r_min_um=r_min_um,
                           truncate=truncate, voxel_size=voxel_size)
    samples = np.stack([sample_paths(f, paths) for f in sel])
    return RadialProfile(table=_table(samples, paths.r_um, cell), paths=paths,
                         samples=samples, times=chosen)


def estimate_noise(
    field: DisplacementField,
    *,
    method: str = "roughness",
    exclude=None,
) -> float:
    """Measurement noise of one displacement component at one grid point, µm (SD).

    Parameters
    ----------
    field : DisplacementField
        ``method="repeat"``: a field between two scans of the same, unchanged gel (a repeat
        scan of the reference); every valid value is noise about a possible rigid drift, so
        the result is the RMS deviation from the per-component median, over components.
        ``method="roughness"``: any measured field; the noise is what the field's second
        differences along each axis hold beyond a smooth trend: for white noise of SD σ,
        ``(u[i-1] - 2 u[i] + u[i+1]) / sqrt(6)`` has SD σ while a smooth field contributes
        only its curvature. Robust (1.4826 x median absolute value). Neighbouring subsets
        that overlap share voxels and so share noise, which makes this an underestimate when
        the grid spacing is smaller than the window; prefer a repeat scan when there is one.
    method : {"roughness", "repeat"}
    exclude : ndarray of bool, shape (nz, ny, nx), optional
        Grid points to leave out (e.g. near the cell where the field is not smooth).

    Raises
    ------
    InputError
        Unknown method, or too few valid grid points (fewer than 10 values).
    """
    valid = field.valid & np.all(np.isfinite(field.u), axis=0)
    if exclude is not None:
        valid = valid & ~np.asarray(exclude, dtype=bool)
    u = field.u.astype(np.float64)
    if method == "repeat":
        if valid.sum() < 10:
            raise InputError("too few valid grid points to estimate the noise (need 10)")
        v = u[:, valid]
        dev = v - np.median(v, axis=1, keepdims=True)
        return float(np.sqrt(np.mean(dev * dev)))
    if method != "roughness":
        raise InputError(f"noise method must be 'roughness' or 'repeat', got {method!r}")
    values = []
    for a in range(3):
        n = valid.shape[a]
        if n < 3:
            continue
        sl = [slice(None)] * 3

        def take(lo, hi, sl=sl, a=a):
            s = list(sl)
            s[a] = slice(lo, hi)
            return tuple(s)

        ok = valid[take(0, n - 2)] & valid[take(1, n - 1)] & valid[take(2, n)]
        for comp in range(3):
            c = u[comp]
            d2 = (c[take(0, n - 2)] - 2.0 * c[take(1, n - 1)] + c[take(2, n)]) / np.sqrt(6.0)
            values.append(d2[ok])
    values = np.concatenate(values) if values else np.empty(0)
    if values.size < 10:
        raise InputError("too few valid grid points to estimate the noise (need 10)")
    return float(1.4826 * np.median(np.abs(values)))


def profile_noise(point_sd: float, table: pd.DataFrame) -> float:
    """SD of the averaged u(r) values from the per-point noise: ``point_sd / sqrt(n)``.

    `n` is the median ``n_samples`` of the table. This treats samples from different paths
    and time points as independent; in a cumulative series all time points share the
    reference scan's noise, so it is a lower bound there.
    """
    n = float(np.median(np.asarray(table["n_samples"], dtype=np.float64)))
    if not n >= 1:
        raise InputError("table has no samples")
    return float(float(point_sd) / np.sqrt(n))
