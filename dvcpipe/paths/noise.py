"""The measurement noise of displacement fields and of the u(r) profiles sampled from them.

Public surface
--------------
field_noise(field, *, method="roughness" | "repeat", exclude=None) -> float
    SD of one displacement component at one grid point, µm: from a field's roughness, or
    from a field between two scans of the unchanged gel.
roughness_noise(fields, centres_um, radii_um) -> float
    `field_noise` by roughness over several time points, away from every cell.
predicted_noise(fields, centres_um, radii_um) -> float
    The fields' own predicted SD per point (`DisplacementField.sd`), away from every cell.
profile_noise(point_sd, table) -> float
    SD of the averaged u(r) values of a profile table.
signal_reach(table, point_sd, *, snr=5.0) -> float
    The largest radius up to which the profile stays above `snr` times the point noise.

The noise of the images themselves (not of a displacement field) is
`dvcpipe.dvc.image_noise`'s business.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from dvcpipe.dvc.field import DisplacementField
from dvcpipe.errors import InputError

__all__ = ["field_noise", "predicted_noise", "profile_noise", "roughness_noise",
           "signal_reach"]


def field_noise(
    field: DisplacementField,
    *,
    method: str = "roughness",
    exclude=None,
) -> float:
    """Measurement noise of one displacement component at one grid point of a field, µm (SD).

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


def roughness_noise(fields, centres_um, radii_um) -> float:
    """Median over `fields` of `field_noise` (roughness), leaving out the cells' near fields.

    Parameters
    ----------
    fields : sequence of DisplacementField
    centres_um : sequence of (z, y, x)
        Cell centres, µm.
    radii_um : sequence of float
        Around each centre, grid points closer than this are left out: the near field bends
        too sharply for its second differences to be noise alone.
    """
    return float(np.median([field_noise(f, exclude=_near_cells(f, centres_um, radii_um))
                            for f in fields]))


def _near_cells(f, centres_um, radii_um) -> np.ndarray:
    """Grid points of `f` closer to any centre than its radius, shape ``f.shape``."""
    z, y, x = np.meshgrid(*f.grid, indexing="ij")
    near = np.zeros(f.shape, dtype=bool)
    for c, rad in zip(centres_um, radii_um, strict=True):
        near |= (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 < rad ** 2
    return near


def predicted_noise(fields, centres_um, radii_um) -> float:
    """Median over `fields` of their predicted SD per component and point, µm.

    The correlation's own estimate (`DisplacementField.sd`, from each subset's residual;
    docs/dvc.md, "Per-point uncertainty"): the median over the valid grid points outside
    the cells' near fields and over the three components, then over the fields. Unlike
    `roughness_noise` it does not read a bending field as noise, and overlapping subsets do
    not hide their shared error from it.

    Parameters
    ----------
    fields : sequence of DisplacementField
        Each with its ``sd``.
    centres_um : sequence of (z, y, x)
        Cell centres, µm.
    radii_um : sequence of float
        Around each centre, grid points closer than this are left out (the window there
        reads the cell).

    Raises
    ------
    InputError
        A field carries no predicted SD (stored before it was kept), or none is left
        outside the cells.
    """
    per_time = []
    for f in fields:
        if f.sd is None:
            raise InputError("the fields carry no predicted SD (a store written before "
                             "dvcpipe kept it): use the noise method 'roughness' or "
                             "'repeat', or correlate again")
        keep = f.valid & ~_near_cells(f, centres_um, radii_um)
        values = np.asarray(f.sd, dtype=np.float64)[:, keep]
        values = values[np.isfinite(values)]
        if values.size == 0:
            raise InputError("no valid grid point with a predicted SD outside the cells")
        per_time.append(float(np.median(values)))
    return float(np.median(per_time))


def signal_reach(table: pd.DataFrame, point_sd: float, *, snr: float = 5.0) -> float:
    """The radius up to which a profile's mean |u| stays above `snr` point-noise SDs.

    |u| of a noisy vector is biased high by about σ²/|u| (3D, σ per component), so where the
    signal falls to a few σ the profile flattens and the decay power reads low. The profile
    is used out to the last radius before the first one below ``snr * point_sd``.

    Parameters
    ----------
    table : DataFrame
        ``r_um, u_um`` of one cell, sorted by radius.
    point_sd : float
        `field_noise` of one component at one grid point, µm.
    snr : float
        Threshold in units of `point_sd` (at 5 the bias of the last point kept is about
        1/25 = 4 % of its |u|).

    Returns
    -------
    float
        µm; the first radius when even that is below the threshold; inf when never.
    """
    r = np.asarray(table["r_um"], dtype=np.float64)
    u = np.asarray(table["u_um"], dtype=np.float64)
    low = np.flatnonzero(u < snr * float(point_sd))
    if not len(low):
        return float("inf")
    return float(r[max(low[0] - 1, 0)])
