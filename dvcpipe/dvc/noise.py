"""Image noise and the noise floor of subset correlation.

Public surface
--------------
estimate_noise(volume) -> robust noise standard deviation (same units as the volume)
cramer_rao_bound(volume, noise_sd, starts, window, *, noisy, gradients) -> (nb, 3) lower
    bound on the random error of each subset's displacement, in voxels
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["cramer_rao_bound", "estimate_noise"]


def estimate_noise(volume: np.ndarray) -> float:
    """Robust standard deviation of white noise in a volume.

    The second difference along x, ``v[x-1] - 2 v[x] + v[x+1]``, removes the smooth
    (PSF-blurred) signal and leaves noise of variance 6 sigma^2; its median absolute deviation
    ignores the minority of voxels where fibres still contribute. For Poisson noise this is
    the noise of the typical (background) voxel.

    Parameters
    ----------
    volume : ndarray, shape (nz, ny, nx)

    Returns
    -------
    float
        Noise standard deviation; 0 for a noise-free piecewise-linear volume.
    """
    v = np.asarray(volume, dtype=np.float64)
    if v.shape[-1] < 3:
        return 0.0
    d = v[..., :-2] - 2.0 * v[..., 1:-1] + v[..., 2:]
    mad = np.median(np.abs(d - np.median(d)))
    return float(1.4826 * mad / np.sqrt(6.0))


def cramer_rao_bound(volume: np.ndarray, noise_sd: float | np.ndarray, starts: np.ndarray,
                     window: Sequence[int], *, noisy: bool = True,
                     gradients: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """Lower bound on the random displacement error of subset correlation, per axis.

    ``sigma_u = sqrt(2) * sigma / (sqrt(N) * g)`` (Pan et al. 2008, for noise sigma in both
    volumes), with N the voxels of the subset and g the RMS intensity gradient along the axis
    over the subset, by central differences.

    Parameters
    ----------
    volume : ndarray, shape (nz, ny, nx)
        The reference volume.
    noise_sd : float or ndarray, shape (nz, ny, nx)
        Noise standard deviation of the volumes, same units as `volume`; per voxel (e.g.
        Poisson noise), sigma is the RMS over each subset.
    starts : ndarray, int, shape (nb, 3)
        First voxel of each subset (subsets must lie inside the volume).
    window : (wz, wy, wx)
    noisy : bool
        True when `volume` carries the noise: its own contribution sigma^2 / 2 to the mean
        squared central difference is then subtracted. False for a noise-free rendering.
    gradients : three ndarrays, shape (nz, ny, nx), optional
        ``np.gradient(volume)`` when the caller already has it (several windows of one
        volume); computed here otherwise.

    Returns
    -------
    ndarray, float64, shape (nb, 3)
        Bound per subset and axis (z, y, x), in voxels; inf where there is no gradient.
    """
    v = np.asarray(volume, dtype=np.float64 if gradients is None else None)
    grads = np.gradient(v) if gradients is None else gradients
    window = tuple(int(w) for w in window)
    n = float(np.prod(window))
    var = np.broadcast_to(np.asarray(noise_sd, dtype=np.float64) ** 2, v.shape)
    out = np.empty((len(starts), 3))
    for k, s in enumerate(np.asarray(starts, dtype=np.int64)):
        sl = tuple(slice(s[i], s[i] + window[i]) for i in range(3))
        sigma2 = float(np.mean(var[sl]))
        for a in range(3):
            g2 = (np.mean(np.square(grads[a][sl], dtype=np.float64))
                  - (0.5 * sigma2 if noisy else 0.0))
            out[k, a] = np.sqrt(2.0 * sigma2 / (n * g2)) if g2 > 0 else np.inf
    return out
