"""Trilinear interpolation of a displacement field that skips invalid grid points.

`interpolate_field` runs a numba kernel; `interpolate_field_reference` is the pure-numpy
reference the tests compare it with. Both take the field's regular grid as an origin and a
spacing per axis (µm) and query points in µm, axis order (z, y, x).

Each query point takes the 8 grid corners around it with the usual trilinear weights; corners
that are invalid (or hold a non-finite value) are dropped and the remaining weights are
renormalised to sum to 1. A point with no valid corner of nonzero weight, or outside the
grid, is NaN. So a measurement flagged invalid never leaks into a sample.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["interpolate_field", "interpolate_field_reference"]

# Points this far (in grid cells) beyond the first/last grid point still count as inside:
# round-off in origin + k * spacing must not turn an edge sample into NaN.
_EDGE_TOL = 1e-9


@njit(cache=True, parallel=True)
def _interp_kernel(u, valid, origin, spacing, points, out):  # pragma: no cover - numba
    nz, ny, nx = valid.shape
    n = (nz, ny, nx)
    for p in prange(points.shape[0]):
        idx = np.empty(3, dtype=np.int64)
        frac = np.empty(3, dtype=np.float64)
        inside = True
        for a in range(3):
            f = (points[p, a] - origin[a]) / spacing[a]
            if not (f >= -_EDGE_TOL and f <= n[a] - 1 + _EDGE_TOL):
                inside = False
                break
            i = int(np.floor(f))
            i = min(max(i, 0), n[a] - 2)
            t = min(max(f - i, 0.0), 1.0)
            idx[a] = i
            frac[a] = t
        if not inside:
            out[p, 0] = np.nan
            out[p, 1] = np.nan
            out[p, 2] = np.nan
            continue
        acc0 = 0.0
        acc1 = 0.0
        acc2 = 0.0
        wsum = 0.0
        for dz in range(2):
            wz = frac[0] if dz else 1.0 - frac[0]
            for dy in range(2):
                wy = frac[1] if dy else 1.0 - frac[1]
                for dx in range(2):
                    wx = frac[2] if dx else 1.0 - frac[2]
                    w = wz * wy * wx
                    iz = idx[0] + dz
                    iy = idx[1] + dy
                    ix = idx[2] + dx
                    if w <= 0.0 or not valid[iz, iy, ix]:
                        continue
                    c0 = u[0, iz, iy, ix]
                    c1 = u[1, iz, iy, ix]
                    c2 = u[2, iz, iy, ix]
                    if not (np.isfinite(c0) and np.isfinite(c1) and np.isfinite(c2)):
                        continue
                    acc0 += w * c0
                    acc1 += w * c1
                    acc2 += w * c2
                    wsum += w
        if wsum > 0.0:
            out[p, 0] = acc0 / wsum
            out[p, 1] = acc1 / wsum
            out[p, 2] = acc2 / wsum
        else:
            out[p, 0] = np.nan
            out[p, 1] = np.nan
            out[p, 2] = np.nan


def _check(u, valid, origin, spacing, points):
    u = np.ascontiguousarray(u, dtype=np.float32)
    valid = np.ascontiguousarray(valid, dtype=np.bool_)
    if u.ndim != 4 or u.shape[0] != 3 or u.shape[1:] != valid.shape:
        raise ValueError(f"u must have shape (3, *valid.shape); got {u.shape} and "
                         f"{valid.shape}")
    if min(valid.shape) < 2:
        raise ValueError(f"interpolation needs at least 2 grid points per axis, got "
                         f"{valid.shape}")
    origin = np.ascontiguousarray(origin, dtype=np.float64).reshape(3)
    spacing = np.ascontiguousarray(spacing, dtype=np.float64).reshape(3)
    if np.any(spacing <= 0):
        raise ValueError("grid spacing must be positive")
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {pts.shape}")
    return u, valid, origin, spacing, pts


def interpolate_field(u, valid, origin, spacing, points) -> np.ndarray:
    """Interpolate a vector field at `points`, ignoring invalid grid points (numba).

    Parameters
    ----------
    u : ndarray, shape (3, nz, ny, nx)
        Vector components (uz, uy, ux) on the grid.
    valid : ndarray of bool, shape (nz, ny, nx)
        True where `u` is a measurement.
    origin, spacing : sequence of 3 floats
        Position of grid point (0, 0, 0) and the grid step per axis, µm.
    points : ndarray, shape (P, 3)
        Query positions (z, y, x), µm.

    Returns
    -------
    ndarray, float64, shape (P, 3)
        Interpolated (uz, uy, ux); NaN outside the grid or with no valid corner.
    """
    u, valid, origin, spacing, pts = _check(u, valid, origin, spacing, points)
    out = np.empty((pts.shape[0], 3), dtype=np.float64)
    _interp_kernel(u, valid, origin, spacing, pts, out)
    return out


def interpolate_field_reference(u, valid, origin, spacing, points) -> np.ndarray:
    """Pure-numpy twin of `interpolate_field` (same arguments, same result)."""
    u, valid, origin, spacing, pts = _check(u, valid, origin, spacing, points)
    n = np.asarray(valid.shape)
    f = (pts - origin) / spacing
    inside = np.all((f >= -_EDGE_TOL) & (f <= n - 1 + _EDGE_TOL), axis=1)
    i0 = np.clip(np.floor(np.nan_to_num(f)).astype(np.int64), 0, n - 2)
    t = np.clip(f - i0, 0.0, 1.0)
    acc = np.zeros((len(pts), 3))
    wsum = np.zeros(len(pts))
    u64 = u.astype(np.float64)
    for corner in np.ndindex(2, 2, 2):
        c = np.asarray(corner)
        w = np.prod(np.where(c == 1, t, 1.0 - t), axis=1)
        iz, iy, ix = (i0 + c).T
        vals = u64[:, iz, iy, ix].T
        use = (w > 0) & valid[iz, iy, ix] & np.all(np.isfinite(vals), axis=1)
        acc += np.where(use[:, None], w[:, None] * np.nan_to_num(vals), 0.0)
        wsum += np.where(use, w, 0.0)
    ok = inside & (wsum > 0)
    out = np.full((len(pts), 3), np.nan)
    out[ok] = acc[ok] / wsum[ok, None]
    return out
