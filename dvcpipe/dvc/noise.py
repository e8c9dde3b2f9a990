"""Image noise and the noise floor of subset correlation.

Public surface
--------------
estimate_noise(volume) -> robust noise standard deviation (same units as the volume)
cramer_rao_bound(volume, noise_sd, starts, window, *, noisy, gradients) -> (nb, 3) lower
    bound on the random error of each subset's displacement, in voxels
subset_moments(volume, starts, window, *, variance, mask, gradients) -> per-subset mean,
    variance, mean squared gradient per axis, mean noise variance, whether the mask touches
    it, and the mean Fisher information per voxel along each axis
bound_from_moments(moments, window, *, noisy) -> `cramer_rao_bound` from those moments
residual_sd(warped_ref, warped_def, starts, window, *, factor, block) -> (nb, 3)
    predicted standard deviation of each subset's measured displacement, in voxels, from
    the subset's own residual after correlation
RESIDUAL_FACTOR : the measured ratio of `correlate`'s random error to that estimate
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit, prange

__all__ = ["RESIDUAL_BLOCK", "RESIDUAL_FACTOR", "bound_from_moments", "cramer_rao_bound",
           "estimate_noise", "residual_sd", "subset_moments"]

#: Random error of `correlate` (FFT increments, per axis and grid point, over repeated
#: noise) over the residual estimate of `residual_sd`, measured on the synthetic fibre
#: volumes of ``benchmarks/dvc_uncertainty.py`` (docs/dvc.md, "Per-point uncertainty").
RESIDUAL_FACTOR = 1.0
#: Edge (voxels) of the blocks whose summed residual terms `residual_sd` squares: a
#: residual that is smooth over a few voxels (interpolation error, the images' own blur)
#: counts as the correlated error it is.
RESIDUAL_BLOCK = 3


def estimate_noise(volume: np.ndarray, max_samples: int = 2 ** 18) -> float:
    """Robust standard deviation of white noise in a volume.

    The second difference along x, ``v[x-1] - 2 v[x] + v[x+1]``, removes the smooth
    (PSF-blurred) signal and leaves noise of variance 6 sigma^2; its median absolute deviation
    ignores the minority of voxels where fibres still contribute. For Poisson noise this is
    the noise of the typical (background) voxel.

    Parameters
    ----------
    volume : ndarray, shape (nz, ny, nx)
    max_samples : int
        At most about this many differences are used, from x rows spread evenly over the
        volume (every k-th row). The median of 2^18 has a relative standard error near
        0.2 % (1.17 / sqrt(n) for Gaussian noise), so larger volumes cost no more.

    Returns
    -------
    float
        Noise standard deviation; 0 for a noise-free piecewise-linear volume.
    """
    # float32 is exact for integer data up to 2^24 and loses nothing that matters to a
    # median elsewhere; its selections take two thirds of float64's time.
    v = np.asarray(volume, dtype=np.float32)
    nx = v.shape[-1]
    if nx < 3:
        return 0.0
    rows = v.reshape(-1, nx)
    rows = rows[::max(1, -(-len(rows) * (nx - 2) // int(max_samples)))]
    d = (rows[:, :-2] - 2.0 * rows[:, 1:-1] + rows[:, 2:]).ravel()
    d -= np.median(d)
    np.abs(d, out=d)
    return float(1.4826 * np.median(d) / np.sqrt(6.0))


@njit(cache=True, inline="always")
def _subset_box(start, window, nz, ny, nx):
    # The voxel ranges [z0, z1), [y0, y1), [x0, x1) of a subset, clipped to the volume.
    return (max(start[0], 0), min(start[0] + window[0], nz),
            max(start[1], 0), min(start[1] + window[1], ny),
            max(start[2], 0), min(start[2] + window[2], nx))


@njit(cache=True, inline="always")
def _central(v, z, y, x, axis):
    # np.gradient's differences (edge_order=1): central inside, one-sided at the edges.
    # np.float64, not float(): compiled, float() leaves a float32 a float32.
    n = v.shape[axis]
    if n < 2:
        return 0.0
    i = (z, y, x)[axis]
    lo = max(i - 1, 0)
    hi = min(i + 1, n - 1)
    if axis == 0:
        d = np.float64(v[hi, y, x]) - np.float64(v[lo, y, x])
    elif axis == 1:
        d = np.float64(v[z, hi, x]) - np.float64(v[z, lo, x])
    else:
        d = np.float64(v[z, y, hi]) - np.float64(v[z, y, lo])
    return d / (hi - lo)


@njit(cache=True, inline="always")
def _gradient(v, grads, z, y, x, axis):
    if grads.shape[0] == 3:
        return grads[axis, z, y, x]
    return _central(v, z, y, x, axis)


@njit(cache=True, inline="always")
def _information(d2, vv, acc):
    # A voxel's Fisher information; a noise-free voxel with a gradient pins the displacement.
    if vv > 0.0:
        return acc + d2 / vv
    return np.inf if d2 > 0.0 else acc


# Reassociation lets the row sums vectorise; no "nnan": a NaN must reach the sums.
_FAST = {"reassoc", "nsz", "contract"}


@njit(cache=True, nogil=True, fastmath=_FAST)
def _row_stats(v, z, y, x0, x1, shift):  # pragma: no cover - compiled
    # Sum and sum of squares of (v - shift), and the squared central differences (times
    # 4), of one row inside the volume's one-voxel margin, in the volume's precision. The
    # shift (a value of the subset) keeps an offset's square out of the float32 sums.
    s1 = v.dtype.type(0.0)
    s2 = v.dtype.type(0.0)
    gz = v.dtype.type(0.0)
    gy = v.dtype.type(0.0)
    gx = v.dtype.type(0.0)
    for x in range(x0, x1):
        val = v[z, y, x] - shift
        s1 += val
        s2 += val * val
        d = v[z + 1, y, x] - v[z - 1, y, x]
        gz += d * d
        d = v[z, y + 1, x] - v[z, y - 1, x]
        gy += d * d
        d = v[z, y, x + 1] - v[z, y, x - 1]
        gx += d * d
    return s1, s2, gz, gy, gx


@njit(cache=True, parallel=True)
def _moments(v, var, mask, grads, starts, window):  # pragma: no cover - compiled
    nb = starts.shape[0]
    nz, ny, nx = v.shape
    out = np.zeros((nb, 10))
    per_voxel = var.size > 1
    use_mask = mask.size > 1
    for k in prange(nb):
        z0, z1, y0, y1, x0, x1 = _subset_box(starts[k], window, nz, ny, nx)
        n = 0
        s1 = 0.0
        s2 = 0.0
        gz = 0.0
        gy = 0.0
        gx = 0.0
        iz = 0.0
        iy = 0.0
        ix = 0.0
        sv = 0.0
        masked = 0.0
        shift = 0.0
        if (not per_voxel and not use_mask and grads.shape[0] != 3 and z0 > 0 and y0 > 0
                and x0 > 0 and z1 < nz and y1 < ny and x1 < nx):
            # The common case (one noise value, no mask, central differences, away from
            # the edges): sums per row in the volume's precision, float64 across rows.
            centre = v[(z0 + z1) // 2, (y0 + y1) // 2, (x0 + x1) // 2]
            shift = np.float64(centre)
            for z in range(z0, z1):
                for y in range(y0, y1):
                    r1, r2, rz, ry, rx = _row_stats(v, z, y, x0, x1, centre)
                    s1 += r1
                    s2 += r2
                    gz += 0.25 * rz
                    gy += 0.25 * ry
                    gx += 0.25 * rx
            n = (z1 - z0) * (y1 - y0) * (x1 - x0)
        else:
            for z in range(z0, z1):
                for y in range(y0, y1):
                    for x in range(x0, x1):
                        val = np.float64(v[z, y, x])
                        n += 1
                        s1 += val
                        s2 += val * val
                        dz = _gradient(v, grads, z, y, x, 0) ** 2
                        dy = _gradient(v, grads, z, y, x, 1) ** 2
                        dx = _gradient(v, grads, z, y, x, 2) ** 2
                        gz += dz
                        gy += dy
                        gx += dx
                        if per_voxel:
                            vv = var[z, y, x]
                            sv += vv
                            iz = _information(dz, vv, iz)
                            iy = _information(dy, vv, iy)
                            ix = _information(dx, vv, ix)
                        if use_mask and mask[z, y, x]:
                            masked = 1.0
        if n == 0:
            continue
        mean = s1 / n
        out[k, 0] = mean + shift
        out[k, 1] = max(s2 / n - mean * mean, 0.0)
        out[k, 2] = gz / n
        out[k, 3] = gy / n
        out[k, 4] = gx / n
        out[k, 5] = sv / n if per_voxel else var[0, 0, 0]
        out[k, 6] = masked
        if per_voxel:
            out[k, 7] = iz / n
            out[k, 8] = iy / n
            out[k, 9] = ix / n
        else:
            for a in range(3):
                out[k, 7 + a] = _information(out[k, 2 + a], out[k, 5], 0.0)
    return out


def subset_moments(volume: np.ndarray, starts: np.ndarray, window: Sequence[int], *,
                   variance: float | np.ndarray = 0.0,
                   mask: np.ndarray | None = None,
                   gradients: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """Per-subset statistics of a volume, in one pass over each subset.

    Parameters
    ----------
    volume : ndarray, shape (nz, ny, nx)
    starts : ndarray, int, shape (nb, 3)
        First voxel (z, y, x) of each subset; the part outside the volume is left out.
    window : (wz, wy, wx)
        Subset shape, voxels.
    variance : float or ndarray, shape (nz, ny, nx)
        Noise variance, one value or per voxel.
    mask : ndarray of bool, shape (nz, ny, nx), optional
        Excluded voxels.
    gradients : three ndarrays, shape (nz, ny, nx), optional
        Intensity gradient along z, y and x per voxel of displacement; by default
        `numpy.gradient`'s differences of `volume` (central inside, one-sided at the edges).

    Returns
    -------
    ndarray, float64, shape (nb, 10)
        Columns: mean, variance (population), mean squared gradient along z, y and x, mean
        noise variance, 1 where the mask touches the subset (else 0), and the mean of
        gradient^2 / variance along z, y and x (inf where a noise-free voxel has a
        gradient). Zero for a subset wholly outside.
    """
    v = np.ascontiguousarray(volume)
    if v.dtype not in (np.float32, np.float64):
        v = v.astype(np.float64)
    var = np.asarray(variance, dtype=np.float64)
    var = (np.ascontiguousarray(np.broadcast_to(var, v.shape)) if var.ndim else
           var.reshape(1, 1, 1))
    m = (np.zeros((1, 1, 1), dtype=bool) if mask is None
         else np.ascontiguousarray(mask, dtype=bool))
    if gradients is None:
        g = np.zeros((1, 1, 1, 1))
    else:
        g = np.stack([np.asarray(a, dtype=np.float64) for a in gradients])
        if g.shape != (3, *v.shape):
            raise ValueError(f"gradients must be three arrays of the volume's shape "
                             f"{v.shape}, got shape {g.shape}")
    return _moments(v, var, m, g, np.ascontiguousarray(starts, dtype=np.int64).reshape(-1, 3),
                    np.asarray(window, dtype=np.int64))


def cramer_rao_bound(volume: np.ndarray, noise_sd: float | np.ndarray, starts: np.ndarray,
                     window: Sequence[int], *, noisy: bool = True,
                     gradients: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """Lower bound on the random displacement error of subset correlation, per axis.

    The inverse Fisher information of a subset's translation [1]_, for independent noise of
    variance sigma_i^2 at voxel i in both volumes::

        sigma_u = sqrt(2 / sum_i (g_i^2 / sigma_i^2))

    with g_i the intensity gradient along the axis. For uniform noise sigma this is
    ``sqrt(2) * sigma / (sqrt(N) * g)`` (Pan et al. 2008 [2]_), with N the voxels of the subset
    and g the RMS gradient. Under Poisson noise the bright voxels, where the gradients are,
    are the noisy ones; the bound then lies above that formula with sigma the subset's RMS
    noise. An estimator that weights every voxel alike (zero-normalised cross-correlation)
    reaches ``sqrt(2 * sum(g^2 sigma^2)) / sum(g^2)`` at best, between the two.

    Parameters
    ----------
    volume : ndarray, shape (nz, ny, nx)
        The reference volume.
    noise_sd : float or ndarray, shape (nz, ny, nx)
        Noise standard deviation of the volumes, same units as `volume`, one value or per
        voxel (e.g. Poisson noise).
    starts : ndarray, int, shape (nb, 3)
        First voxel of each subset (subsets must lie inside the volume).
    window : (wz, wy, wx)
    noisy : bool
        True when `volume` carries the noise and the gradients are its central differences:
        the noise's own contribution, sigma^2 / 2, to each squared difference is then
        subtracted. False for a noise-free rendering; ignored with `gradients`.
    gradients : three ndarrays, shape (nz, ny, nx), optional
        The noise-free image's derivative along z, y and x per voxel of displacement, where
        a model gives it (e.g. a rendering moved by a small step each way); by default the
        central differences of `volume`, which read low where the image varies within a
        few voxels.

    Returns
    -------
    ndarray, float64, shape (nb, 3)
        Bound per subset and axis (z, y, x), in voxels; inf where there is no gradient.

    References
    ----------
    .. [1] D. Robinson and P. Milanfar, "Fundamental performance limits in image
       registration", IEEE Trans. Image Process. 13, 1185-1199 (2004),
       doi:10.1109/TIP.2004.832923. The Cramér–Rao bound of a translation for white noise;
       the sum above is the same Fisher information with each voxel's own variance.
    .. [2] B. Pan, H. Xie, Z. Wang, K. Qian and Z. Wang, "Study on subset size selection in
       digital image correlation for speckle patterns", Opt. Express 16, 7037-7048 (2008),
       doi:10.1364/OE.16.007037. The random error from the noise variance and the sum of
       squared subset intensity gradients (SSSIG).
    """
    window = tuple(int(w) for w in window)
    moments = subset_moments(volume, starts, window,
                             variance=np.asarray(noise_sd, dtype=np.float64) ** 2,
                             gradients=gradients)
    return bound_from_moments(moments, window, noisy=noisy and gradients is None)


def bound_from_moments(moments: np.ndarray, window: Sequence[int], *,
                       noisy: bool = True) -> np.ndarray:
    """`cramer_rao_bound` from `subset_moments` output: (nb, 3) voxels."""
    n = float(np.prod(window))
    # Each voxel's squared central difference of the noisy volume carries sigma_i^2 / 2 of
    # noise: 1/2 of the mean information per voxel.
    info = n * (moments[:, 7:10] - (0.5 if noisy else 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(info > 0, np.sqrt(2.0 / np.where(info > 0, info, 1.0)), np.inf)


@njit(cache=True, parallel=True)
def _residual_sums(a, b, starts, window, block):  # pragma: no cover - compiled
    # Per subset, over its voxels where both warped volumes and their axis neighbours are
    # finite: per axis the sum of g^2 and the sum over blocks of `block`^3 voxels of
    # (sum of g e)^2 (g the central difference of the mean image (a + b) / 2, e = a - b less
    # its subset mean), then the sum of e^2 and the count.
    nb = starts.shape[0]
    nz, ny, nx = a.shape
    out = np.zeros((nb, 8))
    for k in prange(nb):
        z0, z1, y0, y1, x0, x1 = _subset_box(starts[k], window, nz, ny, nx)
        # The subset's mean difference (an intensity offset between the stacks) first.
        s = 0.0
        c = 0
        for z in range(z0, z1):
            for y in range(y0, y1):
                for x in range(x0, x1):
                    d = np.float64(a[z, y, x]) - np.float64(b[z, y, x])
                    if np.isfinite(d):
                        s += d
                        c += 1
        if c == 0:
            continue
        offset = s / c
        bz = (z1 - z0 + block - 1) // block
        by = (y1 - y0 + block - 1) // block
        bx = (x1 - x0 + block - 1) // block
        ge = np.zeros((bz, by, bx, 3))
        for z in range(z0, z1):
            for y in range(y0, y1):
                for x in range(x0, x1):
                    e = np.float64(a[z, y, x]) - np.float64(b[z, y, x]) - offset
                    if not np.isfinite(e):
                        continue
                    if z == 0 or z == nz - 1 or y == 0 or y == ny - 1 or x == 0 or x == nx - 1:
                        continue
                    gz = 0.25 * (np.float64(a[z + 1, y, x]) + np.float64(b[z + 1, y, x])
                                 - np.float64(a[z - 1, y, x]) - np.float64(b[z - 1, y, x]))
                    gy = 0.25 * (np.float64(a[z, y + 1, x]) + np.float64(b[z, y + 1, x])
                                 - np.float64(a[z, y - 1, x]) - np.float64(b[z, y - 1, x]))
                    gx = 0.25 * (np.float64(a[z, y, x + 1]) + np.float64(b[z, y, x + 1])
                                 - np.float64(a[z, y, x - 1]) - np.float64(b[z, y, x - 1]))
                    if not (np.isfinite(gz) and np.isfinite(gy) and np.isfinite(gx)):
                        continue
                    iz, iy, ix = (z - z0) // block, (y - y0) // block, (x - x0) // block
                    ge[iz, iy, ix, 0] += gz * e
                    ge[iz, iy, ix, 1] += gy * e
                    ge[iz, iy, ix, 2] += gx * e
                    out[k, 0] += gz * gz
                    out[k, 1] += gy * gy
                    out[k, 2] += gx * gx
                    out[k, 6] += e * e
                    out[k, 7] += 1.0
        for axis in range(3):
            out[k, 3 + axis] = np.sum(ge[:, :, :, axis] ** 2)
    return out


def residual_sd(warped_ref: np.ndarray, warped_def: np.ndarray, starts: np.ndarray,
                window: Sequence[int], *, factor: float = RESIDUAL_FACTOR,
                block: int = RESIDUAL_BLOCK) -> np.ndarray:
    """Predicted standard deviation of each subset's displacement, from its own residual.

    The two volumes warped by the measured field (each halfway) differ by their noise and by
    whatever the subset's translation leaves (interpolation error, strain across the
    window). To first order a subset's displacement error is ``-sum(g e) / sum(g^2)`` along
    each axis (g the central difference of the mean image, e the difference of the two
    less its subset mean), so its variance is estimated by the sandwich::

        sd = factor * sqrt(sum_B (sum_{i in B} g_i e_i)^2) / (sum_i g_i^2 - sum_i e_i^2 / 8)

    over blocks B of `block`³ voxels (block 1: the heteroscedastic sandwich of white
    noise; larger blocks count residuals correlated over a few voxels), where
    ``sum e^2 / 8`` is the noise's own share of the squared differences (the mean image
    carries a quarter of e's variance, its central difference half of that). Noise whose
    level follows the intensity (Poisson) is weighted where it lies, and the warps' own
    error is in e; a single noise level for the volume, read from the background, saw
    neither. Voxels on the volume's faces, and those without finite neighbours, are left
    out.

    Parameters
    ----------
    warped_ref, warped_def : ndarray, shape (nz, ny, nx)
        The reference and the deformed volume warped halfway by the field (NaN where left
        out, e.g. masked or not read).
    starts : ndarray, int, shape (nb, 3)
        First voxel (z, y, x) of each subset.
    window : (wz, wy, wx)
        Subset shape, voxels.
    factor : float
        The correlation's random error over this estimate (`RESIDUAL_FACTOR`).
    block : int
        Block edge, voxels (`RESIDUAL_BLOCK`).

    Returns
    -------
    ndarray, float64, shape (nb, 3)
        Voxels, per subset and axis (z, y, x); inf where the subset has no gradient above
        the noise or no voxel to sum.
    """
    sums = _residual_sums(np.ascontiguousarray(warped_ref), np.ascontiguousarray(warped_def),
                          np.ascontiguousarray(starts, dtype=np.int64).reshape(-1, 3),
                          np.asarray(window, dtype=np.int64), int(block))
    signal = sums[:, :3] - sums[:, 6:7] / 8.0
    with np.errstate(divide="ignore", invalid="ignore"):
        sd = np.where(signal > 0, np.sqrt(sums[:, 3:6]) / np.where(signal > 0, signal, 1.0),
                      np.inf)
    return float(factor) * sd
