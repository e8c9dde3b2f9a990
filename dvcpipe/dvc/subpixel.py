"""Sub-voxel position of a correlation peak from its 3x3x3 neighbourhood.

Public surface
--------------
ESTIMATORS : names accepted by `subvoxel`
subvoxel(neighbourhood, method) -> (offset (nb, 3), ok (nb,))
gaussian3(neighbourhood), quadratic27(neighbourhood)

The neighbourhood is the correlation at the integer peak plus (i, j, k), i, j, k in
(-1, 0, 1), flattened in C order (z slowest), as `dvcpipe.dvc.fft.find_peaks` returns it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ESTIMATORS", "gaussian3", "quadratic27", "subvoxel"]

ESTIMATORS = ("gaussian", "quadratic")

_CENTRE = 13
# Flat indices of the -1 / +1 neighbours along z, y, x.
_MINUS = (4, 10, 12)
_PLUS = (22, 16, 14)


def _three_point(cm, c0, cp):
    denom = cm - 2.0 * c0 + cp
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(denom < 0, 0.5 * (cm - cp) / np.where(denom < 0, denom, -1.0), np.nan)


def gaussian3(neighbourhood: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Three-point Gaussian fit along each axis.

    The logarithm of the correlation is fitted by a parabola through the peak and its two
    neighbours per axis (exact for a Gaussian peak); where a value is not positive, the
    parabola is fitted to the values themselves.

    Parameters
    ----------
    neighbourhood : ndarray, shape (nb, 27)

    Returns
    -------
    offset : ndarray, float64, shape (nb, 3)
        Sub-voxel offset (z, y, x) from the integer peak, in voxels.
    ok : ndarray, bool, shape (nb,)
        False where the peak is not a maximum or the offset exceeds one voxel.
    """
    c = np.asarray(neighbourhood, dtype=np.float64)
    offset = np.empty((len(c), 3))
    for a in range(3):
        cm, c0, cp = c[:, _MINUS[a]], c[:, _CENTRE], c[:, _PLUS[a]]
        positive = (cm > 0) & (c0 > 0) & (cp > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            logs = [np.log(np.where(positive, v, 1.0)) for v in (cm, c0, cp)]
        offset[:, a] = np.where(positive, _three_point(*logs), _three_point(cm, c0, cp))
    ok = np.all(np.isfinite(offset) & (np.abs(offset) <= 1.0), axis=1)
    return offset, ok


def _quadric_pseudo_inverse() -> np.ndarray:
    o = np.arange(-1.0, 2.0)
    z, y, x = (g.ravel() for g in np.meshgrid(o, o, o, indexing="ij"))
    design = np.stack([np.ones(27), z, y, x, z * z, y * y, x * x, z * y, z * x, y * x], axis=1)
    return np.linalg.pinv(design)


def quadratic27(neighbourhood: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares quadric over the 27-neighbourhood; offset = its stationary point.

    ``c(d) = c0 + g.d + d.H.d / 2`` is fitted to the 27 values and the offset solves
    ``H d = -g``. Where H is not negative definite or the offset exceeds one voxel, the
    three-point Gaussian estimate is used instead.

    Parameters
    ----------
    neighbourhood : ndarray, shape (nb, 27)

    Returns
    -------
    offset : ndarray, float64, shape (nb, 3)
        Sub-voxel offset (z, y, x), voxels.
    ok : ndarray, bool, shape (nb,)
        False where neither estimate gives an offset within one voxel.
    """
    c = np.asarray(neighbourhood, dtype=np.float64)
    coef = c @ _quadric_pseudo_inverse().T
    g = coef[:, 1:4]
    h = np.empty((len(c), 3, 3))
    h[:, 0, 0], h[:, 1, 1], h[:, 2, 2] = 2 * coef[:, 4], 2 * coef[:, 5], 2 * coef[:, 6]
    h[:, 0, 1] = h[:, 1, 0] = coef[:, 7]
    h[:, 0, 2] = h[:, 2, 0] = coef[:, 8]
    h[:, 1, 2] = h[:, 2, 1] = coef[:, 9]
    # Negative definite <=> all eigenvalues < 0; the symmetric solver is stable here.
    neg_def = np.all(np.linalg.eigvalsh(h) < 0, axis=1)
    safe_h = np.where(neg_def[:, None, None], h, -np.eye(3))
    offset = -np.linalg.solve(safe_h, g[:, :, None])[:, :, 0]
    ok = neg_def & np.all(np.abs(offset) <= 1.0, axis=1)
    fallback, fallback_ok = gaussian3(c)
    offset = np.where(ok[:, None], offset, fallback)
    return offset, ok | fallback_ok


def subvoxel(neighbourhood: np.ndarray, method: str = "gaussian"):
    """Dispatch to `gaussian3` (``"gaussian"``) or `quadratic27` (``"quadratic"``)."""
    if method == "gaussian":
        return gaussian3(neighbourhood)
    if method == "quadratic":
        return quadratic27(neighbourhood)
    raise ValueError(f"subpixel must be one of {ESTIMATORS}, got {method!r}")
