"""Trilinear interpolation of a gridded vector field at arbitrary points.

The one interpolator of the package: `dvcpipe.dvc.sample_field` (time series, material
points) and `dvcpipe.paths.sample_paths` (radial paths) both call it.

Public surface
--------------
interpolate_field(u, valid, origin, spacing, points, *, nan_policy="skip", reach=0.0)
    -> ndarray (P, nc), numba kernel.
interpolate_field_reference(...)
    The same in pure numpy, for tests and as a readable specification.
NAN_POLICIES
    ``("skip", "propagate")``.

The grid is regular: an origin and a spacing per axis (µm); query points are in µm, axis
order (z, y, x). Each point takes the 8 grid corners around it with the usual trilinear
weights. A corner is unusable when it is flagged invalid or holds a non-finite value; corners
of zero weight never count, so an exact grid hit is never spoiled by a neighbour. What an
unusable corner of nonzero weight does is the NaN policy:

- ``"skip"``: the corner is dropped and the remaining weights are renormalised to sum to 1
  (NaN when no usable corner is left). A measurement flagged invalid never leaks into a
  sample, and a sample next to a hole still gets a value.
- ``"propagate"``: the sample is NaN, so a value is always a full trilinear interpolation.

A point is outside, hence NaN, when it lies more than `reach` grid steps beyond the first or
last grid point of an axis; within `reach` the end cell is extended linearly. An axis with a
single grid point takes every finite coordinate along it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit, prange

__all__ = ["NAN_POLICIES", "interpolate_field", "interpolate_field_reference"]

NAN_POLICIES = ("skip", "propagate")

# Points this far (in grid cells) beyond the reach still count as inside: round-off in
# origin + k * spacing must not turn an edge sample into NaN.
_EDGE_TOL = 1e-9


@njit(cache=True, parallel=True)
def _interp_kernel(u, valid, origin, spacing, points, propagate, reach,
                   out):  # pragma: no cover - numba
    nc = u.shape[0]
    nz, ny, nx = valid.shape
    n = (nz, ny, nx)
    for p in prange(points.shape[0]):
        idx = np.empty(3, dtype=np.int64)
        frac = np.empty(3, dtype=np.float64)
        acc = np.zeros(nc, dtype=np.float64)
        inside = True
        for a in range(3):
            f = (points[p, a] - origin[a]) / spacing[a]
            if n[a] == 1:
                if not np.isfinite(f):
                    inside = False
                    break
                idx[a] = 0
                frac[a] = 0.0
                continue
            if not (f >= -reach - _EDGE_TOL and f <= n[a] - 1 + reach + _EDGE_TOL):
                inside = False
                break
            i = int(np.floor(f))
            i = min(max(i, 0), n[a] - 2)
            idx[a] = i
            frac[a] = min(max(f - i, -reach), 1.0 + reach)
        if not inside:
            for c in range(nc):
                out[p, c] = np.nan
            continue
        wsum = 0.0
        spoiled = False
        for dz in range(2):
            wz = frac[0] if dz else 1.0 - frac[0]
            for dy in range(2):
                wy = frac[1] if dy else 1.0 - frac[1]
                for dx in range(2):
                    wx = frac[2] if dx else 1.0 - frac[2]
                    w = wz * wy * wx
                    if w == 0.0:
                        continue
                    iz = min(idx[0] + dz, nz - 1)
                    iy = min(idx[1] + dy, ny - 1)
                    ix = min(idx[2] + dx, nx - 1)
                    usable = valid[iz, iy, ix]
                    for c in range(nc):
                        if not np.isfinite(u[c, iz, iy, ix]):
                            usable = False
                    if not usable:
                        spoiled = True
                        continue
                    for c in range(nc):
                        acc[c] += w * u[c, iz, iy, ix]
                    wsum += w
        if propagate:
            ok = not spoiled
            wsum = 1.0  # all 8 weights used; they sum to 1 by construction
        else:
            ok = wsum > 0.0
        for c in range(nc):
            out[p, c] = acc[c] / wsum if ok else np.nan


def _check(u, valid, origin, spacing, points, nan_policy, reach):
    u = np.ascontiguousarray(u, dtype=np.float32)
    valid = np.ascontiguousarray(valid, dtype=np.bool_)
    if u.ndim != 4 or u.shape[0] < 1 or u.shape[1:] != valid.shape:
        raise ValueError(f"u must have shape (nc, *valid.shape); got {u.shape} and "
                         f"{valid.shape}")
    origin = np.ascontiguousarray(origin, dtype=np.float64).reshape(3)
    spacing = np.ascontiguousarray(spacing, dtype=np.float64).reshape(3)
    if np.any(spacing <= 0):
        raise ValueError("grid spacing must be positive")
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {pts.shape}")
    if nan_policy not in NAN_POLICIES:
        raise ValueError(f"nan_policy must be one of {NAN_POLICIES}, got {nan_policy!r}")
    reach = float(reach)
    if not 0.0 <= reach <= 1.0:
        raise ValueError(f"reach must be between 0 and 1 grid step, got {reach}")
    return u, valid, origin, spacing, pts, nan_policy == "propagate", reach


def interpolate_field(
    u: np.ndarray,
    valid: np.ndarray,
    origin: Sequence[float],
    spacing: Sequence[float],
    points: np.ndarray,
    *,
    nan_policy: str = "skip",
    reach: float = 0.0,
) -> np.ndarray:
    """Interpolate a vector field at `points` (numba kernel, parallel over points).

    Parameters
    ----------
    u : ndarray, shape (nc, nz, ny, nx)
        Field components on the grid, e.g. (uz, uy, ux) µm; computed in float32.
    valid : ndarray of bool, shape (nz, ny, nx)
        True where `u` is a measurement.
    origin, spacing : sequence of 3 floats
        Position of grid point (0, 0, 0) and the grid step per axis, µm (the step of an
        axis with one grid point is not used).
    points : ndarray, shape (P, 3)
        Query positions (z, y, x), µm.
    nan_policy : {"skip", "propagate"}
        What an invalid or non-finite corner of nonzero weight does: "skip" drops it and
        renormalises the other weights; "propagate" makes the sample NaN.
    reach : float
        How far beyond the outer grid points, in grid steps (0 to 1), a point still counts
        as inside; there the end cell is extended linearly.

    Returns
    -------
    ndarray, float64, shape (P, nc)
        Interpolated components; NaN outside the grid or where the NaN policy says so.
    """
    u, valid, origin, spacing, pts, propagate, reach = _check(
        u, valid, origin, spacing, points, nan_policy, reach)
    out = np.empty((pts.shape[0], u.shape[0]), dtype=np.float64)
    _interp_kernel(u, valid, origin, spacing, pts, propagate, reach, out)
    return out


def interpolate_field_reference(
    u: np.ndarray,
    valid: np.ndarray,
    origin: Sequence[float],
    spacing: Sequence[float],
    points: np.ndarray,
    *,
    nan_policy: str = "skip",
    reach: float = 0.0,
) -> np.ndarray:
    """Pure-numpy twin of `interpolate_field` (same arguments, same result)."""
    u, valid, origin, spacing, pts, propagate, reach = _check(
        u, valid, origin, spacing, points, nan_policy, reach)
    n = np.asarray(valid.shape)
    single = n == 1
    f = (pts - origin) / spacing
    inside = np.all(np.where(single, np.isfinite(f),
                             (f >= -reach - _EDGE_TOL) & (f <= n - 1 + reach + _EDGE_TOL)),
                    axis=1)
    i0 = np.clip(np.floor(np.nan_to_num(f)).astype(np.int64), 0, np.maximum(n - 2, 0))
    t = np.where(single, 0.0, np.clip(np.nan_to_num(f) - i0, -reach, 1.0 + reach))
    nc = u.shape[0]
    acc = np.zeros((len(pts), nc))
    wsum = np.zeros(len(pts))
    spoiled = np.zeros(len(pts), dtype=bool)
    u64 = u.astype(np.float64)
    for corner in np.ndindex(2, 2, 2):
        c = np.asarray(corner)
        w = np.prod(np.where(c == 1, t, 1.0 - t), axis=1)
        iz, iy, ix = np.minimum(i0 + c, n - 1).T
        vals = u64[:, iz, iy, ix].T
        usable = valid[iz, iy, ix] & np.all(np.isfinite(vals), axis=1)
        use = (w != 0) & usable
        spoiled |= (w != 0) & ~usable
        acc += np.where(use[:, None], w[:, None] * np.nan_to_num(vals), 0.0)
        wsum += np.where(use, w, 0.0)
    if propagate:
        ok = inside & ~spoiled
        wsum = np.ones(len(pts))
    else:
        ok = inside & (wsum > 0)
    out = np.full((len(pts), nc), np.nan)
    out[ok] = acc[ok] / wsum[ok, None]
    return out
