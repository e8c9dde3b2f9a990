"""Noise estimate and Cramér–Rao bound against analytic cases."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from dvcpipe.dvc import cramer_rao_bound, estimate_noise
from dvcpipe.dvc.noise import point_sd, subset_moments


def test_noise_estimate_ignores_a_smooth_signal():
    rng = np.random.default_rng(0)
    signal = 50 * gaussian_filter(rng.normal(size=(24, 32, 32)), 2.0)
    noisy = signal + rng.normal(scale=1.5, size=signal.shape)
    # The signal alone (std 3, blurred by 2 voxels) leaves a residual second difference
    # below 0.3; it adds in quadrature (sqrt(1.5^2 + 0.3^2) = 1.53), and the MAD over 24k
    # voxels scatters by ~1 %: 4 % covers both.
    assert estimate_noise(signal) < 0.3
    assert estimate_noise(noisy) == pytest.approx(1.5, rel=0.04)


def test_bound_of_a_ramp_is_analytic():
    x = np.arange(16, dtype=np.float64)
    ramp = np.broadcast_to(3.0 * x, (16, 16, 16)).copy()
    starts = np.array([[2, 2, 2]])
    bound = cramer_rao_bound(ramp, 0.5, starts, (8, 8, 8), noisy=False)
    # g = 3 along x only: sqrt(2) * 0.5 / (sqrt(512) * 3); no gradient along z, y.
    assert bound[0, 2] == pytest.approx(np.sqrt(2) * 0.5 / (np.sqrt(512) * 3.0))
    assert np.isinf(bound[0, :2]).all()
    # A per-voxel noise map of the same level gives the same bound.
    same = cramer_rao_bound(ramp, np.full(ramp.shape, 0.5), starts, (8, 8, 8), noisy=False)
    np.testing.assert_allclose(same, bound)


def test_bound_weights_each_voxel_by_its_own_noise():
    x = np.arange(16, dtype=np.float64)
    ramp = np.broadcast_to(3.0 * x, (16, 16, 16)).copy()
    sd = np.full(ramp.shape, 0.5)
    sd[:, :, 6:] = 1.0
    starts = np.array([[2, 2, 2]])
    bound = cramer_rao_bound(ramp, sd, starts, (8, 8, 8), noisy=False)
    # The subset's x columns 2..5 have sigma 0.5 and 6..9 sigma 1: Fisher information
    # 256 * 9 / 0.25 + 256 * 9 / 1 per unit noise of both volumes.
    info = 256 * 9 / 0.25 + 256 * 9 / 1.0
    assert bound[0, 2] == pytest.approx(np.sqrt(2.0 / info))
    # The exact gradient given by the caller replaces the central differences. Steep where
    # the noise is high (as under Poisson noise): 256 * 1 / 0.25 + 256 * 36 / 1, below
    # Pan's 512 * 18.5 / 0.625 with the subset's mean squares.
    gx = np.where(np.arange(16) >= 6, 6.0, 1.0) * np.ones_like(ramp)
    given = cramer_rao_bound(ramp, sd, starts, (8, 8, 8),
                             gradients=[np.zeros_like(ramp)] * 2 + [gx])
    assert given[0, 2] == pytest.approx(np.sqrt(2.0 / (256 / 0.25 + 256 * 36)))
    assert given[0, 2] > np.sqrt(2.0 / (512 * 18.5 / 0.625))
    assert np.isinf(given[0, :2]).all()


def test_subset_moments_match_numpy():
    rng = np.random.default_rng(2)
    v = gaussian_filter(rng.normal(size=(10, 12, 14)), 1.0).astype(np.float32)
    mask = np.zeros(v.shape, dtype=bool)
    mask[8, 10, 12] = True
    starts = np.array([[0, 0, 0], [2, 3, 4], [4, 5, 6]])
    window = (6, 7, 8)
    var = rng.uniform(0.5, 1.5, size=v.shape)
    got = subset_moments(v, starts, window, variance=var, mask=mask)
    grads = np.gradient(v.astype(np.float64))
    for k, s in enumerate(starts):
        sl = tuple(slice(s[i], s[i] + window[i]) for i in range(3))
        want = [v[sl].mean(dtype=np.float64), v[sl].var(dtype=np.float64),
                *(np.mean(g[sl] ** 2) for g in grads), var[sl].mean(),
                float(mask[sl].any()), *(np.mean(g[sl] ** 2 / var[sl]) for g in grads)]
        np.testing.assert_allclose(got[k], want, rtol=1e-5, atol=1e-12)
    assert got[:, 6].tolist() == [0.0, 0.0, 1.0]


def test_subset_moments_of_an_offset_volume_with_one_noise_value():
    # One noise value and no mask: the row-sum path inside the one-voxel margin, the
    # general one at the edges. An offset of 1000 over a signal of sd ~0.3 would cost
    # float32 sums of squares their variance without the shift.
    rng = np.random.default_rng(3)
    v = (1000.0 + gaussian_filter(rng.normal(size=(12, 14, 16)), 1.0)).astype(np.float32)
    starts = np.array([[1, 1, 1], [3, 4, 5], [0, 2, 3], [5, 6, 7]])
    window = (6, 7, 8)
    got = subset_moments(v, starts, window, variance=0.25)
    v64 = v.astype(np.float64)
    grads = np.gradient(v64)
    for k, s in enumerate(starts):
        sl = tuple(slice(s[i], s[i] + window[i]) for i in range(3))
        g2 = [np.mean(g[sl] ** 2) for g in grads]
        want = [v64[sl].mean(), v64[sl].var(), *g2, 0.25, 0.0, *(x / 0.25 for x in g2)]
        # float32 row sums of up to 8 terms: relative round-off near 1e-6.
        np.testing.assert_allclose(got[k], want, rtol=2e-5, atol=0)


def test_noise_estimate_of_a_large_volume_uses_a_sample():
    # 64 x 128 x 128 voxels hold 4x the default sample (2^18 differences): every 4th row is
    # used. The median's relative standard error is then 1.17 / sqrt(2^18) = 0.23 %: 1 %
    # is four of them, for the sample and for all rows alike.
    rng = np.random.default_rng(5)
    vol = rng.normal(100.0, 2.0, size=(64, 128, 128)).astype(np.float32)
    assert estimate_noise(vol) == pytest.approx(2.0, rel=0.01)
    assert estimate_noise(vol, max_samples=2 ** 30) == pytest.approx(2.0, rel=0.01)


def test_point_sd_of_a_ramp_is_analytic_and_skips_the_mask():
    g, sigma = 3.0, 0.5
    vol = np.broadcast_to(g * np.arange(20, dtype=np.float64), (12, 12, 20)).copy()
    starts = np.array([[2, 2, 4]])
    window = (8, 8, 8)
    n = 8 ** 3
    sd = point_sd(vol, sigma, starts, window, factor=1.0)
    # Central differences of the ramp are g along x, 0 along z and y (no information).
    expect = np.sqrt(2 * sigma ** 2 / (n * g ** 2 - n * sigma ** 2 / 2))
    np.testing.assert_allclose(sd[0, 2], expect, rtol=1e-12)
    assert np.all(np.isinf(sd[0, :2]))
    # Two noise values: their variances add; the factor scales.
    np.testing.assert_allclose(point_sd(vol, (sigma, 2 * sigma), starts, window,
                                        factor=1.5)[0, 2],
                               1.5 * expect * np.sqrt(5 / 2), rtol=1e-12)
    # Half of the subset masked: half the voxels, sqrt(2) times the SD.
    mask = np.zeros(vol.shape, dtype=bool)
    mask[:6] = True
    np.testing.assert_allclose(point_sd(vol, sigma, starts, window, mask=mask,
                                        factor=1.0)[0, 2], expect * np.sqrt(2), rtol=1e-12)
    assert point_sd(vol, sigma, starts, window).dtype == np.float64
    np.testing.assert_array_equal(point_sd(vol, 0.0, starts, window)[0, 2], 0.0)
