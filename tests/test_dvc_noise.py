"""Noise estimate and Cramér–Rao bound against analytic cases."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from dvcpipe.dvc import cramer_rao_bound, estimate_noise
from dvcpipe.dvc.noise import residual_sd, subset_moments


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


def test_residual_sd_of_a_ramp_is_analytic_and_skips_what_is_left_out():
    # Warped pair a = ramp + e/2, b = ramp - e/2: the mean image is the ramp (central
    # difference g along x, none along z and y), the residual e alternates +-d (subset
    # mean 0). With blocks of one voxel the sandwich is sqrt(n g^2 d^2) / (n g^2 - n d^2/8).
    g, d = 3.0, 0.4
    shape = (12, 12, 20)
    ramp = np.broadcast_to(g * np.arange(shape[2], dtype=np.float64), shape)
    e = d * np.where(np.indices(shape).sum(axis=0) % 2 == 0, 1.0, -1.0)
    a, b = ramp + e / 2, ramp - e / 2
    starts = np.array([[2, 2, 4]])
    window = (8, 8, 8)
    n = 8 ** 3
    sd = residual_sd(a, b, starts, window, factor=1.0, block=1)
    expect = np.sqrt(n * g ** 2 * d ** 2) / (n * g ** 2 - n * d ** 2 / 8)
    np.testing.assert_allclose(sd[0, 2], expect, rtol=1e-12)
    assert np.all(np.isinf(sd[0, :2]))
    assert sd.dtype == np.float64
    np.testing.assert_allclose(residual_sd(a, b, starts, window, factor=1.5, block=1)[0, 2],
                               1.5 * expect, rtol=1e-12)
    # Planes z < 7 left out (NaN, as the engine's warps leave masked voxels): of the
    # subset's planes 2-9, plane 7 loses its z neighbour, so planes 8 and 9 remain.
    cut = a.copy()
    cut[:7] = np.nan
    m = 2 * 8 * 8
    np.testing.assert_allclose(residual_sd(cut, b, starts, window, factor=1.0, block=1)[0, 2],
                               np.sqrt(m * g ** 2 * d ** 2) / (m * g ** 2 - m * d ** 2 / 8),
                               rtol=1e-12)
    # Blocks of 2 voxels: each block of the alternating residual sums to zero.
    assert residual_sd(a, b, starts, window, factor=1.0, block=2)[0, 2] < 1e-12 * expect
    # Identical volumes: no residual, no error.
    assert residual_sd(ramp, ramp, starts, window)[0, 2] == 0.0


def test_residual_sd_of_white_noise_matches_the_bound():
    # A textured pair with white noise of known sd in both: the residual estimate with
    # blocks (the default) equals, in the median over subsets, the classical
    # sqrt(2 sigma^2 / sum g^2) of the noise-free texture (a second method), within the
    # 10 % that 64 blocks per subset and the noise's share of the gradients leave.
    rng = np.random.default_rng(3)
    shape = (40, 40, 40)
    texture = 200.0 * gaussian_filter(rng.normal(size=shape), 1.5)
    sigma = 0.5
    a = texture + rng.normal(scale=sigma, size=shape)
    b = texture + rng.normal(scale=sigma, size=shape)
    starts = np.array([[z, y, x] for z in (4, 16, 28) for y in (4, 16, 28)
                       for x in (4, 16, 28)])
    window = (12, 12, 12)
    got = residual_sd(a, b, starts, window, factor=1.0)
    grad = np.stack(np.gradient(texture), axis=-1)
    expect = np.array([[np.sqrt(2 * sigma ** 2 / np.sum(
        grad[z:z + 12, y:y + 12, x:x + 12, ax] ** 2)) for ax in range(3)]
        for z, y, x in starts])
    np.testing.assert_allclose(np.median(got / expect), 1.0, rtol=0.1)
