"""Reductions of a network solution: ring-averaged displacement and element-strain summaries.

Public surface
--------------
RingProfile
    Displacement averaged over rings (2D) or spherical shells (3D) about a centre.
ring_average(positions, u, *, centre, edges)
    Nodes binned by their reference distance from `centre` → `RingProfile`.
ring_edges(r_min, r_max, width)
    Bin edges of equal width covering [r_min, r_max] (the last partial ring dropped).
strain_summary(strain, *, strong=None)
    Fractions, means and quantiles of tensile and compressive element strains → dict.
mean_profile(curves)
    Geometric mean of several u(r) curves (e.g. the seeds of one model) on the first's radii.
rigid_rotation(positions, u, *, centre, r_min, r_max)
    Least-squares rigid rotation angle (2D) of the nodes in an annulus.
rotate_frame(positions, u, angle, *, centre)
    Displacements seen from a frame turned by a small rigid rotation `angle` (2D).

Arrays follow the network convention: positions (N, d) with columns (x, y[, z]), u (N, d)
in the same length unit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dvcpipe.errors import InputError

__all__ = ["RingProfile", "mean_profile", "rigid_rotation", "ring_average", "ring_edges",
           "rotate_frame", "strain_summary"]


@dataclass(frozen=True)
class RingProfile:
    """Displacement averaged over the nodes of each ring ``edges[i] <= r < edges[i+1]``.

    Attributes
    ----------
    r : ndarray, shape (k,)
        Mean reference distance of the ring's nodes from the centre.
    u : ndarray, shape (k,)
        Mean displacement magnitude |u| of the ring's nodes.
    u_sd : ndarray, shape (k,)
        Standard deviation of |u| over the ring (its angular and random fluctuation).
    u_radial : ndarray, shape (k,)
        Mean inward radial component ``-u · r̂`` (positive for a contracting cell).
    count : ndarray, shape (k,), int
        Nodes in the ring; rings with none are left out of every array.
    edges : ndarray, shape (k + 1,)
        The ring edges used (before empty rings were dropped).
    """

    r: np.ndarray
    u: np.ndarray
    u_sd: np.ndarray
    u_radial: np.ndarray
    count: np.ndarray
    edges: np.ndarray


def ring_edges(r_min: float, r_max: float, width: float) -> np.ndarray:
    """Edges ``r_min, r_min + width, ...`` up to the last full ring inside `r_max`."""
    if not (width > 0 and r_max > r_min):
        raise InputError(f"ring edges need width > 0 and r_max > r_min, got "
                         f"({r_min}, {r_max}, {width})")
    k = int(np.floor((r_max - r_min) / width + 1e-9))
    if k < 1:
        raise InputError(f"no full ring of width {width} fits in [{r_min}, {r_max}]")
    return r_min + width * np.arange(k + 1, dtype=np.float64)


def ring_average(positions: np.ndarray, u: np.ndarray, *, centre: np.ndarray | tuple,
                 edges: np.ndarray) -> RingProfile:
    """Average the displacement of nodes over rings of reference radius.

    Parameters
    ----------
    positions : ndarray, shape (N, d)
        Reference node positions.
    u : ndarray, shape (N, d)
        Node displacements.
    centre : array_like, shape (d,)
        Centre of the rings.
    edges : ndarray, shape (k + 1,)
        Increasing ring edges (distances from `centre`).

    Returns
    -------
    RingProfile
    """
    positions = np.asarray(positions, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.float64)
    if positions.ndim != 2 or u.shape != positions.shape:
        raise InputError(f"positions and u must both be (N, d); got {positions.shape} "
                         f"and {u.shape}")
    if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise InputError("ring edges must be an increasing 1D array of at least 2 values")
    d = positions - np.asarray(centre, dtype=np.float64)
    r = np.sqrt(np.einsum("ij,ij->i", d, d))
    mag = np.sqrt(np.einsum("ij,ij->i", u, u))
    with np.errstate(invalid="ignore", divide="ignore"):
        inward = -np.einsum("ij,ij->i", u, d) / r
    inward[r == 0] = 0.0
    ring = np.searchsorted(edges, r, side="right") - 1
    inside = (ring >= 0) & (ring < edges.size - 1)
    ring, r, mag, inward = ring[inside], r[inside], mag[inside], inward[inside]
    k = edges.size - 1
    count = np.bincount(ring, minlength=k)
    with np.errstate(invalid="ignore", divide="ignore"):
        r_mean = np.bincount(ring, r, k) / count
        u_mean = np.bincount(ring, mag, k) / count
        u_sq = np.bincount(ring, mag * mag, k) / count
        radial = np.bincount(ring, inward, k) / count
    ok = count > 0
    sd = np.sqrt(np.clip(u_sq - u_mean**2, 0.0, None))
    return RingProfile(r=r_mean[ok], u=u_mean[ok], u_sd=sd[ok], u_radial=radial[ok],
                       count=count[ok], edges=edges)


def strain_summary(strain: np.ndarray, *, strong: np.ndarray | None = None) -> dict[str, float]:
    """Summary statistics of element strains.

    Parameters
    ----------
    strain : ndarray, shape (M,)
        Element (log) strains.
    strong : ndarray, shape (M,), bool, optional
        Restrict the summary to these elements (e.g. leave out weak ones).

    Returns
    -------
    dict
        ``fraction_tension``, ``fraction_compression`` (strain above/below ±1e-12),
        ``mean_tension``, ``mean_compression`` (mean strain of each group, compression
        negative; NaN for an empty group), ``max_tension``, ``max_compression`` (the extreme
        values), ``q01``, ``q50``, ``q99`` (quantiles) and ``n_elements``.
    """
    eps = np.asarray(strain, dtype=np.float64)
    if strong is not None:
        eps = eps[np.asarray(strong, dtype=bool)]
    if eps.size == 0:
        raise InputError("strain_summary needs at least one element")
    # Strains below this are round-off of an unloaded element, neither tension nor compression.
    tiny = 1e-12
    ten, com = eps[eps > tiny], eps[eps < -tiny]
    q01, q50, q99 = np.quantile(eps, [0.01, 0.5, 0.99])
    return {
        "n_elements": int(eps.size),
        "fraction_tension": ten.size / eps.size,
        "fraction_compression": com.size / eps.size,
        "mean_tension": float(ten.mean()) if ten.size else float("nan"),
        "mean_compression": float(com.mean()) if com.size else float("nan"),
        "max_tension": float(eps.max()),
        "max_compression": float(eps.min()),
        "q01": float(q01),
        "q50": float(q50),
        "q99": float(q99),
    }


def rigid_rotation(positions: np.ndarray, u: np.ndarray, *, centre: np.ndarray | tuple,
                   r_min: float, r_max: float) -> float:
    """Small rigid rotation about `centre` that best explains the tangential displacement.

    The least-squares ω of ``u_θ = ω r`` over the nodes with ``r_min <= r < r_max``:
    ``ω = Σ r u_θ / Σ r²`` (radians, counter-clockwise positive). 2D only.

    Parameters
    ----------
    positions, u : ndarray, shape (N, 2)
        Reference positions and displacements.
    centre : array_like, shape (2,)
    r_min, r_max : float
        The annulus used.
    """
    positions = np.asarray(positions, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2 or u.shape != positions.shape:
        raise InputError("rigid_rotation needs 2D positions and u of shape (N, 2)")
    d = positions - np.asarray(centre, dtype=np.float64)
    r2 = np.einsum("ij,ij->i", d, d)
    sel = (r2 >= r_min * r_min) & (r2 < r_max * r_max)
    if not np.any(sel):
        raise InputError(f"no node in the annulus [{r_min}, {r_max})")
    # r u_θ = x u_y - y u_x (the z component of d × u).
    cross = d[sel, 0] * u[sel, 1] - d[sel, 1] * u[sel, 0]
    return float(cross.sum() / r2[sel].sum())


def rotate_frame(positions: np.ndarray, u: np.ndarray, angle: float, *,
                 centre: np.ndarray | tuple) -> np.ndarray:
    """``u - ω ẑ × (x - centre)``: the displacement relative to a frame rotated by ω (2D).

    Linear in ω, which is exact to first order; `rigid_rotation` of the result over the same
    annulus is zero.
    """
    d = np.asarray(positions, dtype=np.float64) - np.asarray(centre, dtype=np.float64)
    return np.asarray(u, dtype=np.float64) - angle * np.stack([-d[:, 1], d[:, 0]], axis=1)


def mean_profile(
    curves: Sequence[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray]:
    """Geometric mean of several profiles u(r) on the first profile's radii.

    Each curve is interpolated linearly in log u against log r; its points with u <= 0 or
    non-finite u (no displacement to average in log space) are left out.

    Parameters
    ----------
    curves : sequence of (r, u) pairs of 1D arrays
        Radii (increasing) and displacement magnitudes, one pair per curve, any length unit.

    Returns
    -------
    r, u : ndarray, float64, shape (k,)
        The first curve's radii and the geometric mean of the curves there.
    """
    if not curves:
        raise ValueError("mean_profile needs at least one curve")
    r0 = np.asarray(curves[0][0], dtype=np.float64)
    logs = []
    for r, u in curves:
        r, u = np.asarray(r, dtype=np.float64), np.asarray(u, dtype=np.float64)
        good = np.isfinite(u) & (u > 0)
        logs.append(np.interp(np.log(r0), np.log(r[good]), np.log(u[good])))
    return r0, np.exp(np.mean(logs, axis=0))
