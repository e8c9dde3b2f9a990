"""The displacement grid as straight paths from a centre see it.

Public surface
--------------
fibonacci_directions(n)
    Nearly uniform unit vectors (z, y, x) on the sphere: the candidate directions of
    `dvcpipe.paths.choose_directions` and `dvcpipe.paths.room_for_paths`.

The private helpers (the grid's origin and spacing, where a ray from the centre leaves it,
the radii a path samples, fields as a list and their voxel size) are shared by the other
modules of the package.
"""

from __future__ import annotations

import numpy as np

from dvcpipe.dvc.field import DisplacementField
from dvcpipe.errors import InputError

__all__ = ["fibonacci_directions"]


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


def _radii(start_um: float, stop_um: float, step_um: float) -> np.ndarray:
    if not (np.isfinite(start_um) and 0 <= start_um <= stop_um):
        raise InputError(f"path start radius must be in [0, {stop_um:.1f}] µm (the path's "
                         f"end), got {start_um:.1f} µm; lower --path-start")
    count = int(np.floor((stop_um - start_um) / step_um + 1e-9)) + 1
    return start_um + step_um * np.arange(count)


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


def _voxel_size(fields: list[DisplacementField]) -> tuple[float, float, float] | None:
    """The voxel size (dz, dy, dx) µm the fields carry; None for fields built without one.

    Raises `InputError` where the fields carry different ones: the paths of one cell place
    its mask and weigh their directions with one voxel size.
    """
    sizes = {f.voxel_size for f in fields}
    if len(sizes) > 1:
        raise InputError(f"the displacement fields carry different voxel sizes "
                         f"{sorted(sizes, key=str)}; the paths need one")
    return fields[0].voxel_size
