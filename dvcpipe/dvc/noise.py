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
point_sd(reference, noise_sd, starts, window, *, mask, factor) -> (nb, 3) predicted
    standard deviation of each subset's measured displacement, in voxels
SD_FACTOR : the measured ratio of `correlate`'s random error to that bound
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit, prange

__all__ = ["SD_FACTOR", "bound_from_moments", "cramer_rao_bound", "estimate_noise", "point_sd",
           "subset_moments"]

#: Random error of `correlate` (FFT increments, per axis and grid point, over repeated
#: noise) over the per-subset Cramér–Rao bound that `point_sd` computes from the reference
#: and the global noise estimate. It is not one number: on the synthetic fibre volumes of
#: ``benchmarks/dvc_uncertainty.py`` it runs from about 1.6 (50 photons) to 3.2 (1000
#: photons, 24-voxel windows), because Poisson noise is larger on the fibres than in the
#: background `estimate_noise` reads and a part of the error does not scale with the
#: noise; 2.4 is the midpoint, which keeps the prediction within about 35 % there
#: (docs/dvc.md, section "Per-point uncertainty").
SD_FACTOR = 2.4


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
        z0, y0, x0 = max(starts[k, 0], 0), max(starts[k, 1], 0), max(starts[k, 2], 0)
        z1 = min(starts[k, 0] + window[0], nz)
        y1 = min(starts[k, 1] + window[1], ny)
        x1 = min(starts[k, 2] + window[2], nx)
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
def _gradient_sums(v, mask, starts, window):  # pragma: no cover - compiled
    # Per subset: the sum over its voxels outside the mask of the squared central
    # differences along z, y and x (`numpy.gradient`'s, one-sided at the volume's faces),
    # and the number of those voxels.
    nb = starts.shape[0]
    nz, ny, nx = v.shape
    use_mask = mask.size > 1
    out = np.zeros((nb, 4))
    for k in prange(nb):
        z0, y0, x0 = max(starts[k, 0], 0), max(starts[k, 1], 0), max(starts[k, 2], 0)
        z1 = min(starts[k, 0] + window[0], nz)
        y1 = min(starts[k, 1] + window[1], ny)
        x1 = min(starts[k, 2] + window[2], nx)
        gz = 0.0
        gy = 0.0
        gx = 0.0
        n = 0
        for z in range(z0, z1):
            for y in range(y0, y1):
                for x in range(x0, x1):
                    if use_mask and mask[z, y, x]:
                        continue
                    n += 1
                    gz += _central(v, z, y, x, 0) ** 2
                    gy += _central(v, z, y, x, 1) ** 2
                    gx += _central(v, z, y, x, 2) ** 2
        out[k, 0] = gz
        out[k, 1] = gy
        out[k, 2] = gx
        out[k, 3] = n
    return out


def point_sd(reference: np.ndarray, noise_sd: float | Sequence[float], starts: np.ndarray,
             window: Sequence[int], *, mask: np.ndarray | None = None,
             factor: float = SD_FACTOR) -> np.ndarray:
    """Predicted standard deviation of each subset's displacement, per axis, in voxels.

    `factor` times the Cramér–Rao bound of the subset's translation for uniform noise in
    both volumes, from the reference's own texture over the subset's voxels outside the
    mask::

        sd = factor * sqrt((sigma_ref^2 + sigma_def^2) / (sum_i g_i^2 - n sigma_ref^2 / 2))

    with g_i the central difference of the reference at voxel i along the axis and n the
    voxels summed; n sigma_ref^2 / 2 is the noise's own share of the squared differences
    (`cramer_rao_bound` with ``noisy=True``, for two volumes of equal noise).

    Parameters
    ----------
    reference : ndarray, shape (nz, ny, nx)
        The reference volume, carrying its noise.
    noise_sd : float or (sigma_ref, sigma_def)
        Noise standard deviation of the volumes (`estimate_noise`), same units as
        `reference`; one value for both.
    starts : ndarray, int, shape (nb, 3)
        First voxel (z, y, x) of each subset; the part outside the volume is left out.
    window : (wz, wy, wx)
        Subset shape, voxels.
    mask : ndarray of bool, shape (nz, ny, nx), optional
        Voxels left out (True), e.g. the cell.
    factor : float
        The correlation's random error over the bound (`SD_FACTOR`, measured for
        `dvcpipe.dvc.correlate`'s FFT increments).

    Returns
    -------
    ndarray, float64, shape (nb, 3)
        Standard deviation per subset and axis (z, y, x), voxels; inf where the subset has
        no gradient above the noise (or no voxel outside the mask), 0 for noise-free
        volumes.
    """
    sig = np.broadcast_to(np.asarray(noise_sd, dtype=np.float64), (2,))
    v = np.ascontiguousarray(reference)
    if v.dtype not in (np.float32, np.float64):
        v = v.astype(np.float64)
    m = (np.zeros((1, 1, 1), dtype=bool) if mask is None
         else np.ascontiguousarray(mask, dtype=bool))
    sums = _gradient_sums(v, m, np.ascontiguousarray(starts, dtype=np.int64).reshape(-1, 3),
                          np.asarray(window, dtype=np.int64))
    signal = sums[:, :3] - 0.5 * sig[0] ** 2 * sums[:, 3:]
    var = float(sig[0] ** 2 + sig[1] ** 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        sd = np.where(signal > 0, np.sqrt(var / np.where(signal > 0, signal, 1.0)), np.inf)
    return float(factor) * sd
