"""Stage drift: the uniform translation of a whole stack, estimated and removed.

Between time points a microscope stage, or the gel in its dish, moves: every voxel is then
displaced by the same vector D on top of the cells' fields. Sampled along paths, D adds
``D · d`` to the radial component of every path (d: the path's direction), with a sign that
changes from path to path, so the averaged u(r) stops falling with r and the power reads low
or the fit is refused. D is estimated per time point by least squares of the measured field
against ``D + sum_k A_k r_k^-n_k r_k_hat`` (an amplitude and a power per cell: a scan of a
shared power, then the powers refined together) over the valid grid points whose windows
clear every cell, with one more pass without the points beyond 4 robust SDs; the field minus
D is then what the cells did. A uniform translation is measured without the correlation's
transfer loss, so the calibration of the remaining field is unchanged.

The same fit holds each cell's field, so with several cells one cell's u(r) can be sampled
from the field minus the other cells' fitted fields (`without_neighbours`): fields of
slowly decaying powers reach across the volume, and a neighbour's would otherwise add to
every path.

Public surface
--------------
Drift
    One time point's estimate: the shift and its standard error, µm, the cells' powers in
    the model it was fitted with, the points used.
estimate_drift(field, bodies) -> Drift
resample_drift(field, bodies, *, n, seed) -> list of Drift
    Block-bootstrap replicates of the same fit: the uncertainty of the cells' fields.
remove_drift(fields, bodies) -> (fields, drifts)
without_neighbours(field, bodies, drift, keep, *, scale) -> DisplacementField
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dvcpipe.paths import clear_of_cell, clearance_box_um, window_extent_um

__all__ = ["Drift", "estimate_drift", "remove_drift", "resample_drift", "without_neighbours"]

#: Powers scanned for the model the drift is fitted with.
_POWERS = np.arange(0.05, 3.0001, 0.05)
#: Fewest grid points a drift is fitted to; below it the field is left as measured.
MIN_POINTS = 30
#: Overlapping windows make neighbouring grid points' errors correlated: the standard error
#: of a mean over N points is about this many times the one for independent points
#: (sqrt((window / spacing)^3) with the spacing half the window).
_OVERLAP = np.sqrt(8.0)


@dataclass(frozen=True)
class Drift:
    """The uniform translation of one time point.

    Attributes
    ----------
    shift_um : (3,) floats
        D (z, y, x), µm; zero where it was not estimated.
    se_um : (3,) floats
        Its standard error, µm (NaN where not estimated), allowing for the correlation of
        neighbouring grid points.
    powers : tuple of float
        Each cell's power in the model it was fitted with (empty where not estimated).
    amplitudes : tuple of float
        Each cell's signed amplitude A_k in that model, µm^(1 + n_k) (the field
        ``A_k r^-n_k r_hat``; negative: pointing at the cell); empty where not estimated.
    points : int
        Grid points used.
    converged : bool
        The powers' refinement met its tolerance within its step cap (False, too, where
        nothing was estimated).
    """

    shift_um: tuple[float, float, float]
    se_um: tuple[float, float, float]
    powers: tuple[float, ...]
    amplitudes: tuple[float, ...]
    points: int
    converged: bool

    def record(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {"shift_um": [round(v, 5) for v in self.shift_um],
                "se_um": [None if not np.isfinite(v) else round(v, 5) for v in self.se_um],
                "powers": [round(p, 3) for p in self.powers],
                "amplitudes": [float(f"{a:.4g}") for a in self.amplitudes],
                "points": self.points, "converged": self.converged}


def _clear_points(field, bodies) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 3) µm and displacements (N, 3) µm of valid points clear of the cells."""
    pts = np.stack(np.meshgrid(*field.grid, indexing="ij"), axis=-1)
    u = np.moveaxis(np.asarray(field.u, dtype=np.float64), 0, -1)
    keep = np.asarray(field.valid, dtype=bool) & np.all(np.isfinite(u), axis=-1)
    half = clearance_box_um(field)
    for body in bodies:
        c = np.asarray(body.centre_um, dtype=np.float64)
        if half is not None:
            keep &= clear_of_cell(pts, body, c, half, field.voxel_size)
        else:
            r = np.sqrt(np.sum((pts - c) ** 2, axis=-1))
            keep &= r >= 2.0 * (body.radius_um or 0.0)
    return pts[keep], u[keep]


@dataclass(frozen=True)
class _Geometry:
    """What the least squares needs of the points, computed once for every power tried."""

    n: int
    log_r: np.ndarray      # (K, N)
    unit: np.ndarray       # (K, N, 3), r_hat of each cell
    along: np.ndarray      # (K, N), r_hat_k · u
    dots: np.ndarray       # (K, K, N), r_hat_k · r_hat_l
    u_sum: np.ndarray      # (3,)
    u_ss: float

    @classmethod
    def of(cls, pts: np.ndarray, u: np.ndarray, centres: np.ndarray) -> _Geometry:
        d = pts[None, :, :] - centres[:, None, :]
        r = np.maximum(np.sqrt(np.sum(d * d, axis=-1)), 1e-9)
        unit = d / r[..., None]
        return cls(len(pts), np.log(r), unit, np.einsum("knc,nc->kn", unit, u),
                   np.einsum("knc,lnc->kln", unit, unit), u.sum(axis=0),
                   float(np.sum(u * u)))


def _solve(geo: _Geometry, powers):
    """Least squares of u = D + sum_k A_k r_k^-n_k r_hat_k: (coef, SS, normal matrix)."""
    w = np.exp(-np.asarray(powers, dtype=np.float64)[:, None] * geo.log_r)   # (K, N)
    k = len(w)
    m = np.zeros((3 + k, 3 + k))
    m[:3, :3] = geo.n * np.eye(3)
    m[:3, 3:] = np.einsum("kn,knc->ck", w, geo.unit)
    m[3:, :3] = m[:3, 3:].T
    m[3:, 3:] = np.einsum("kn,ln,kln->kl", w, w, geo.dots)
    rhs = np.concatenate([geo.u_sum, np.einsum("kn,kn->k", w, geo.along)])
    coef = np.linalg.lstsq(m, rhs, rcond=None)[0]
    return coef, float(geo.u_ss - coef @ rhs), m


def _fit(pts, u, centres, start=None):
    """Each cell's power and the solution: (powers, coef, matrix, converged).

    A scan of one power shared by the cells finds the basin; the powers, one per cell, are
    then refined together (Nelder–Mead on the residual sum of squares, at most 200 steps
    per cell): neighbouring cells may decay differently, and a shared power would push the
    difference into the drift. Given `start` (powers, e.g. of the fit to all points when
    fitting a resample of them), the scan is skipped, the simplex starts a quarter of the
    scan's step around it, and the powers are refined to 1e-4 (a replicate's spread is
    measured in hundredths) instead of 1e-6.
    """
    from scipy.optimize import minimize  # slow to import; only the fit needs it

    k = len(centres)
    # The residual sum is the data's sum of squares less the fitted part: a drift of
    # several µm would leave it to rounding, and the simplex would wander. The mean is a
    # uniform translation, which the model's drift takes back exactly.
    mean = np.mean(u, axis=0)
    geo = _Geometry.of(pts, u - mean, centres)
    step = float(_POWERS[1] - _POWERS[0])
    if start is None:
        scan = [_solve(geo, np.full(k, p))[1] for p in _POWERS]
        start = np.full(k, float(_POWERS[int(np.argmin(scan))]))
        ss, xatol, ftol = min(scan), 1e-6, 1e-12
    else:
        start = np.asarray(start, dtype=np.float64)
        step /= 4.0
        ss, xatol, ftol = _solve(geo, np.clip(start, 1e-3, None))[1], 1e-4, 1e-9
    simplex = np.vstack([start, start + step * np.eye(k)])
    res = minimize(lambda p: _solve(geo, np.clip(p, 1e-3, None))[1], start,
                   method="Nelder-Mead",
                   options={"initial_simplex": simplex, "xatol": xatol,
                            # Floored at the rounding of the sums: an exact field's
                            # residual is zero, and no simplex gets below its rounding.
                            "fatol": max(ftol * ss, 1e-12 * geo.u_ss, 1e-300),
                            "maxiter": 200 * k})
    powers = np.clip(res.x, 1e-3, None)
    coef, _, m = _solve(geo, powers)
    coef[:3] += mean
    return powers, coef, m, bool(res.success)


def _residual(pts, u, centres, powers, coef) -> np.ndarray:
    """The measured field minus the fitted model, shape (N, 3)."""
    d = pts[None, :, :] - centres[:, None, :]
    r = np.maximum(np.sqrt(np.sum(d * d, axis=-1)), 1e-9)
    g = d * (r ** (-np.asarray(powers)[:, None] - 1.0))[..., None]
    return u - coef[:3] - np.einsum("k,knc->nc", coef[3:], g)


def estimate_drift(field, bodies: Sequence) -> Drift:
    """The uniform translation of one field around its cells.

    Parameters
    ----------
    field : dvcpipe.dvc.DisplacementField
        µm, with its window record (`dvcpipe.paths.clearance_box_um`) where available.
    bodies : sequence of dvcpipe.paths.CellBody
        The cells; their centres carry the model's radial fields.

    Returns
    -------
    Drift
        Zero shift with NaN errors where fewer than `MIN_POINTS` grid points are clear of
        the cells.
    """
    pts, u = _clear_points(field, bodies)
    if len(pts) < MIN_POINTS or not bodies:
        return Drift((0.0, 0.0, 0.0), (np.nan,) * 3, (), (), len(pts), False)
    return _estimate(pts, u, _centres(bodies))


def _centres(bodies: Sequence) -> np.ndarray:
    return np.array([np.asarray(b.centre_um, dtype=np.float64) for b in bodies])


def _estimate(pts: np.ndarray, u: np.ndarray, centres: np.ndarray, start=None) -> Drift:
    """The joint fit of `estimate_drift` on given points, with its one outlier pass.

    `start`: powers to start from (`_fit`).
    """
    powers, coef, m, converged = _fit(pts, u, centres, start)
    res = _residual(pts, u, centres, powers, coef)
    # One pass without the points beyond 4 robust SDs (outliers the correlation missed).
    sd = 1.4826 * float(np.median(np.abs(res - np.median(res))))
    if sd > 0:
        bad = np.any(np.abs(res) > 4.0 * sd, axis=1)
        if bad.any() and len(pts) - bad.sum() >= MIN_POINTS:
            pts, u = pts[~bad], u[~bad]
            powers, coef, m, converged = _fit(pts, u, centres, start)
            res = _residual(pts, u, centres, powers, coef)
    dof = max(1, res.size - len(coef))
    cov = float(np.sum(res * res)) / dof * np.linalg.pinv(m)
    se = _OVERLAP * np.sqrt(np.clip(np.diag(cov)[:3], 0.0, None))
    return Drift(tuple(float(v) for v in coef[:3]), tuple(float(v) for v in se),
                 tuple(float(p) for p in powers), tuple(float(a) for a in coef[3:]),
                 len(pts), converged)


def resample_drift(field, bodies: Sequence, *, n: int, seed: int = 0) -> list[Drift]:
    """`n` bootstrap replicates of the joint fit of `estimate_drift`.

    Neighbouring grid points share most of their correlation windows, so their errors are
    correlated: the points are resampled in blocks, cubes with the edge of the largest
    window extent (two grid spacings without a window record), drawn with replacement
    until as many points as measured are drawn, and the model (drift, every cell's
    amplitude and power) fitted again to each replicate. The spread of the replicates is
    the uncertainty of the fitted cell fields and drift, together.

    Parameters
    ----------
    field : dvcpipe.dvc.DisplacementField
    bodies : sequence of dvcpipe.paths.CellBody
        As in `estimate_drift`.
    n : int
        Replicates.
    seed : int

    Returns
    -------
    list of Drift
        Empty where `estimate_drift` would estimate nothing (too few points).
    """
    pts, u = _clear_points(field, bodies)
    if len(pts) < MIN_POINTS or not bodies:
        return []
    window = window_extent_um(field)
    spacing = np.array([np.diff(g).mean() if len(g) > 1 else 1.0 for g in field.grid])
    edge = float(np.max(window)) if window is not None else 2.0 * float(spacing.max())
    block = np.floor((pts - pts.min(axis=0)) / edge).astype(np.int64)
    _, ids = np.unique(block, axis=0, return_inverse=True)
    members = [np.flatnonzero(ids.ravel() == b) for b in range(int(ids.max()) + 1)]
    rng = np.random.default_rng(seed)
    centres = _centres(bodies)
    # Each replicate starts from the powers of the fit to every point: a replicate is that
    # fit perturbed, and a fresh scan per replicate would cost most of the time.
    full = _estimate(pts, u, centres)
    out = []
    for _ in range(n):
        picked, count = [], 0
        while count < len(pts):
            idx = members[int(rng.integers(len(members)))]
            picked.append(idx)
            count += len(idx)
        sel = np.concatenate(picked)
        out.append(_estimate(pts[sel], u[sel], centres, full.powers))
    return out


def remove_drift(fields: Sequence, bodies: Sequence) -> tuple[list, list[Drift]]:
    """Every field minus its estimated uniform translation (`estimate_drift`).

    Parameters
    ----------
    fields : sequence of dvcpipe.dvc.DisplacementField
        Not modified.
    bodies : sequence of dvcpipe.paths.CellBody

    Returns
    -------
    fields : list of DisplacementField
        New fields; ``info["drift_um"]`` records the shift removed.
    drifts : list of Drift
    """
    out, drifts = [], []
    for f in fields:
        d = estimate_drift(f, bodies)
        shift = np.asarray(d.shift_um, dtype=np.float32).reshape(3, 1, 1, 1)
        out.append(dataclasses.replace(f, u=np.asarray(f.u, dtype=np.float32) - shift,
                                       info={**f.info, "drift_um": list(d.shift_um)}))
        drifts.append(d)
    return out, drifts


def without_neighbours(field, bodies: Sequence, drift: Drift, keep: int, *,
                       scale: float = 1.0):
    """`field` minus the fitted fields of every cell but one, for sampling that one's u(r).

    Parameters
    ----------
    field : dvcpipe.dvc.DisplacementField
        µm; not modified.
    bodies : sequence of dvcpipe.paths.CellBody
        The cells `drift` was fitted with, in the same order.
    drift : Drift
        `estimate_drift` of this field with these bodies; its amplitudes and powers are
        the cells' fields.
    keep : int
        Index of the cell whose field stays.
    scale : float
        Multiplies the fields removed (1: as fitted; other values test how much a result
        rests on them).

    Returns
    -------
    DisplacementField
        A new field. Grid points where another cell's window reaches into it, or within
        two of its radii, are invalid (NaN): its fitted field is not trusted there.

    Raises
    ------
    ValueError
        `drift` holds no fitted fields (too few points) or not one per body.
    """
    if len(drift.amplitudes) != len(bodies) or len(drift.powers) != len(bodies):
        raise ValueError(f"the drift fit holds {len(drift.amplitudes)} cell fields for "
                         f"{len(bodies)} cells")
    pts = np.stack(np.meshgrid(*field.grid, indexing="ij"), axis=-1)
    u = np.moveaxis(np.asarray(field.u, dtype=np.float64), 0, -1).copy()
    valid = np.asarray(field.valid, dtype=bool).copy()
    half = clearance_box_um(field)
    for j, body in enumerate(bodies):
        if j == keep:
            continue
        c = np.asarray(body.centre_um, dtype=np.float64)
        d = pts - c
        r = np.maximum(np.sqrt(np.sum(d * d, axis=-1)), 1e-9)
        u -= scale * drift.amplitudes[j] * d * (r ** (-drift.powers[j] - 1.0))[..., None]
        near = r < 2.0 * (body.radius_um or 0.0)
        if half is not None:
            near |= ~clear_of_cell(pts, body, c, half, field.voxel_size)
        valid &= ~near
    u[~valid] = np.nan
    return dataclasses.replace(field, u=np.moveaxis(u, -1, 0).astype(np.float32),
                               valid=valid)
