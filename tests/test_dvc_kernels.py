"""Each compiled DVC kernel against its pure-numpy reference, and the estimators on
analytic peaks."""

import numpy as np
import pytest
import scipy.fft

from dvcpipe.dvc import fft, outliers, subpixel, warp


@pytest.fixture(scope="module")
def volume():
    rng = np.random.default_rng(0)
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(rng.normal(size=(12, 14, 16)), 1.2).astype(np.float32)


@pytest.mark.parametrize("interpolation", ["quintic", "cubic", "linear"])
def test_warp_matches_scipy_reference(volume, interpolation):
    rng = np.random.default_rng(1)
    # Displacements of up to 3 voxels: some sample points fall outside (NaN in both).
    field = rng.uniform(-3, 3, size=(3, *volume.shape)).astype(np.float32)
    coeffs = warp.prefilter(volume, warp.INTERPOLATIONS[interpolation])
    got = warp.warp(coeffs, field, 0.5, interpolation=interpolation)
    want = warp.warp_reference(coeffs, field, 0.5, interpolation=interpolation)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    assert np.isnan(got).any() and np.isfinite(got).any()
    # float32 sums of 8-216 taps against scipy's float64: round-off of order 1e-6.
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], atol=2e-5)


@pytest.mark.parametrize("interpolation", ["omoms", "linear"])
def test_warp_of_a_region_equals_the_full_warp_there(volume, interpolation):
    rng = np.random.default_rng(4)
    field = rng.uniform(-1, 1, size=(3, *volume.shape)).astype(np.float32)
    order = warp.INTERPOLATIONS[interpolation]
    image = warp.prefilter(volume, order) if order != 1 else volume
    full = warp.warp(image, field, 0.5, interpolation=interpolation)
    # A box reaching past the far x edge: clipped to the volume.
    region = [(2, 9), (3, 11), (5, 40)]
    part = warp.warp(image, field, 0.5, interpolation=interpolation, region=region)
    inside = (slice(2, 9), slice(3, 11), slice(5, None))
    np.testing.assert_array_equal(part[inside], full[inside])
    outside = np.ones(volume.shape, dtype=bool)
    outside[inside] = False
    assert np.isnan(part[outside]).all()


@pytest.mark.parametrize("interpolation", ["quintic", "cubic", "omoms"])
def test_spline_warp_interpolates_samples(volume, interpolation):
    # Integer displacements land on voxels: a B-spline interpolant returns the samples.
    field = np.zeros((3, *volume.shape), dtype=np.float32)
    field[2] = 2.0
    coeffs = warp.prefilter(volume, warp.INTERPOLATIONS[interpolation])
    got = warp.warp(coeffs, field, 1.0, interpolation=interpolation)
    np.testing.assert_allclose(got[:, :, :-2], volume[:, :, 2:], atol=1e-5)
    assert np.isnan(got[:, :, -2:]).all()


def _mirror(j, n):
    period = 2 * (n - 1)
    j = abs(j) % period
    return period - j if j > n - 1 else j


def test_omoms_prefilter_solves_the_interpolation_system(volume):
    # Each line's coefficients c solve sum_j phi(k - j) c_j = s_k with phi(0) = 13/21,
    # phi(+-1) = 4/21 and the mirror boundary: a dense solve per line, axis by axis.
    want = volume.astype(np.float64)
    for axis in range(3):
        n = want.shape[axis]
        m = np.zeros((n, n))
        for k in range(n):
            m[k, k] += 13 / 21
            m[k, _mirror(k - 1, n)] += 4 / 21
            m[k, _mirror(k + 1, n)] += 4 / 21
        want = np.moveaxis(np.linalg.solve(m, np.moveaxis(want, axis, 0).reshape(n, -1))
                           .reshape(np.moveaxis(want, axis, 0).shape), 0, axis)
    got = warp.prefilter(volume, warp.OMOMS)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=2e-6 * np.abs(want).max())


def test_omoms_warp_reproduces_cubics_and_beats_the_cubic_bspline():
    # O-MOMS has approximation order 4: a cubic polynomial is reproduced at any sub-voxel
    # shift away from the boundary (whose mirror is not a cubic); and on a band-limited
    # signal its error is below the cubic B-spline's (Blu et al. 2001: about 1/3 here).
    x = np.arange(48.0)
    shape = (5, 5, 48)
    field = np.zeros((3, *shape), dtype=np.float32)
    field[2] = 0.3
    cubic = 1e-3 * (x - 20.0) ** 3 - 0.02 * (x - 10.0) ** 2 + 0.5 * x
    vol = np.broadcast_to(cubic, shape).astype(np.float32)
    got = warp.warp(warp.prefilter(vol, warp.OMOMS), field, 1.0, interpolation="omoms")
    want = 1e-3 * (x + 0.3 - 20.0) ** 3 - 0.02 * (x + 0.3 - 10.0) ** 2 + 0.5 * (x + 0.3)
    np.testing.assert_allclose(got[2, 2, 16:32], want[16:32], atol=2e-4)
    wave = np.cos(2 * np.pi * x / 4.0) * np.exp(-((x - 24.0) / 8.0) ** 2)
    vol = np.broadcast_to(wave, shape).astype(np.float32)
    truth = (np.cos(2 * np.pi * (x + 0.3) / 4.0) * np.exp(-((x + 0.3 - 24.0) / 8.0) ** 2))
    err = {}
    for name in ("cubic", "omoms"):
        out = warp.warp(warp.prefilter(vol, warp.INTERPOLATIONS[name]), field, 1.0,
                        interpolation=name)
        err[name] = np.abs(out[2, 2, 12:36] - truth[12:36]).max()
    assert err["omoms"] < 0.5 * err["cubic"]


def test_grid_to_points_matches_reference_and_keeps_linear_fields():
    rng = np.random.default_rng(2)
    values = rng.normal(size=(3, 3, 4, 5))
    origin, step = (1.5, 2.0, 0.5), (4.0, 3.0, 2.5)
    coords = [np.arange(-2, 14, 0.7), np.arange(0, 15, 1.0), np.arange(-1, 13, 0.9)]
    got = warp.grid_to_points(values, origin, step, coords)
    want = warp.grid_to_points_reference(values, origin, step, coords)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # A linear field is reproduced exactly, including beyond the outer grid points.
    gz, gy, gx = (o + s * np.arange(n) for o, s, n in zip(origin, step, (3, 4, 5),
                                                           strict=True))
    lin = (0.3 * gz[:, None, None] - 0.2 * gy[None, :, None] + 0.1 * gx[None, None, :]
           + 1.0)[None]
    got = warp.grid_to_points(lin, origin, step, coords)[0]
    z, y, x = np.meshgrid(*coords, indexing="ij")
    np.testing.assert_allclose(got, 0.3 * z - 0.2 * y + 0.1 * x + 1.0, atol=1e-5)


def test_extract_subsets_matches_reference(volume):
    b = np.roll(volume, 1, axis=2).copy()
    b[3, 4, 5] = np.nan  # a left-out voxel
    starts = np.array([[0, 0, 0], [2, 3, 4], [-2, 8, 10], [5, 6, 9]], dtype=np.int64)
    window, fshape = (6, 6, 8), (8, 8, 8)
    got = fft.extract_subsets(volume, b, starts, window, fshape, saturation=1.5)
    want = fft.extract_subsets_reference(volume, b, starts, window, fshape, saturation=1.5)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)
    # Unit norm: the correlation of a subset with itself peaks at exactly 1.
    np.testing.assert_allclose(np.sum(got[0].astype(np.float64) ** 2, axis=(1, 2, 3)), 1.0,
                               rtol=1e-5)


def test_find_peaks_matches_reference_and_recovers_a_shift(volume):
    shift = (2, -1, 3)
    b = np.roll(volume, shift, axis=(0, 1, 2))
    starts = np.zeros((1, 3), dtype=np.int64)
    sa, sb, _ = fft.extract_subsets(volume, b, starts, volume.shape, volume.shape)
    corr = scipy.fft.irfftn(np.conj(scipy.fft.rfftn(sa, axes=(1, 2, 3)))
                            * scipy.fft.rfftn(sb, axes=(1, 2, 3)), s=volume.shape,
                            axes=(1, 2, 3)).astype(np.float32)
    rng = np.random.default_rng(3)
    corr = np.concatenate([corr, rng.random((3, *volume.shape), dtype=np.float32)])
    got = fft.find_peaks(corr, (4, 4, 4))
    want = fft.find_peaks_reference(corr, (4, 4, 4))
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-6)
    # A circular shift is recovered exactly, with ZNCC 1.
    assert tuple(got[0][0]) == shift
    assert got[2][0] == pytest.approx(1.0, abs=1e-5)


def test_zncc_peaks_chunks_and_threads_give_the_same_answer(volume):
    b = np.roll(volume, (1, 0, -2), axis=(0, 1, 2))
    starts = np.array([[z, y, 2] for z in (0, 2, 4) for y in (0, 3, 6)], dtype=np.int64)
    one = fft.zncc_peaks(volume, b, starts, (8, 8, 8), memory_mb=64, workers=1)
    # One subset per chunk, on one thread and on three side by side: the same bits.
    for workers in (1, 3):
        many = fft.zncc_peaks(volume, b, starts, (8, 8, 8), memory_mb=1e-3, workers=workers)
        np.testing.assert_array_equal(one.lag, many.lag)
        np.testing.assert_array_equal(one.neighbourhood, many.neighbourhood)
        np.testing.assert_array_equal(one.stats, many.stats)
    assert sum(one.timings.values()) > 0


@pytest.mark.parametrize("full", [False, True], ids=["face", "cube"])
def test_zncc_local_matches_reference_and_the_fft(volume, full):
    b = np.roll(volume, (0, 1, 0), axis=(0, 1, 2)).copy()
    b[3, 4, 5] = np.nan  # a left-out voxel: that subset takes the masked path
    starts = np.array([[0, 0, 0], [2, 3, 4], [4, 6, 7], [-1, 0, 0]], dtype=np.int64)
    # 7 pads to 8 on every axis (`fft_shape`), so the FFT's lags -1..1 do not wrap around.
    window = (7, 7, 7)
    got = fft.zncc_local(volume, b, starts, window, full=full, saturation=1.5, workers=1)
    inside = slice(0, 3)
    want = fft.zncc_local_reference(volume, b, starts[inside], window, full=full)
    lags = list(range(27)) if full else list(fft.FACE)
    # float32 row sums of 7 products against float64: round-off of order 1e-7.
    np.testing.assert_allclose(got.neighbourhood[inside][:, lags], want[:, lags], atol=1e-6)
    assert np.isnan(np.delete(got.neighbourhood[inside], lags, axis=1)).all()
    # The statistics are those of the FFT path's subsets.
    _, _, stats = fft.extract_subsets(volume, b, starts[inside], window, (8, 8, 8),
                                      saturation=1.5)
    np.testing.assert_allclose(got.stats[inside], stats, rtol=1e-5)
    # With padding the FFT's correlation at lags -1..1 is linear: the same numbers by a
    # second method.
    peaks = fft.zncc_peaks(volume, b, starts[inside], window, max_lag=(1, 1, 1), workers=1)
    centred = np.all(peaks.lag == 0, axis=1)
    assert centred.any()
    np.testing.assert_allclose(got.neighbourhood[inside][centred][:, lags],
                               peaks.neighbourhood[centred][:, lags], atol=1e-5)
    # A subset reaching outside the volume is not served.
    assert not got.settled[3] and np.isnan(got.neighbourhood[3]).all()
    # A shift of two voxels (twice the smoothing) puts the peak off zero lag: none settles.
    far = fft.zncc_local(volume, np.roll(volume, 2, axis=1), starts[inside], window,
                         full=full)
    assert not far.settled.any()


def test_zncc_local_settles_at_zero_lag_and_threads_agree(volume):
    rng = np.random.default_rng(4)
    b = volume + rng.normal(scale=0.01, size=volume.shape).astype(np.float32)
    starts = np.array([[z, y, 2] for z in (0, 2, 4) for y in (0, 3, 6)], dtype=np.int64)
    one = fft.zncc_local(volume, b, starts, (8, 8, 8), workers=1)
    assert one.settled.all()
    np.testing.assert_array_equal(one.lag, 0)
    assert np.all(one.peak > 0.99) and np.all(one.peak <= 1.0 + 1e-6)
    many = fft.zncc_local(volume, b, starts, (8, 8, 8), workers=3)
    np.testing.assert_array_equal(one.neighbourhood, many.neighbourhood)


def _peak_samples(offset, fn):
    o = np.arange(-1.0, 2.0)
    z, y, x = (g.ravel() for g in np.meshgrid(o, o, o, indexing="ij"))
    return fn(z - offset[0], y - offset[1], x - offset[2])[None]


def test_gaussian_estimator_is_exact_on_a_gaussian_peak():
    offset = (0.31, -0.17, 0.45)
    c = _peak_samples(offset, lambda z, y, x: 0.9 * np.exp(-(z**2 / 2.4 + y**2 / 1.6
                                                             + x**2 / 3.0)))
    got, ok = subpixel.gaussian3(c)
    assert ok[0]
    # The log of a separable Gaussian is an exact parabola per axis.
    np.testing.assert_allclose(got[0], offset, atol=1e-12)


def test_quadratic_estimator_is_exact_on_a_rotated_quadric():
    offset = np.array([0.2, -0.35, 0.1])
    h = np.array([[-2.0, 0.4, 0.1], [0.4, -1.5, 0.3], [0.1, 0.3, -1.0]])

    def quadric(z, y, x):
        d = np.stack([z, y, x])
        return 1.0 + 0.5 * np.einsum("i...,ij,j...->...", d, h, d)

    got, ok = subpixel.quadratic27(_peak_samples(offset, quadric))
    assert ok[0]
    np.testing.assert_allclose(got[0], offset, atol=1e-10)


def test_estimators_reject_a_non_peak():
    flat = np.zeros((1, 27))
    flat[0, 22] = 1.0  # the maximum is at a neighbour, not at the centre
    for name in subpixel.ESTIMATORS:
        _, ok = subpixel.subvoxel(flat, name)
        assert not ok[0]


def test_median_test_matches_reference_and_flags_an_outlier():
    rng = np.random.default_rng(4)
    u = rng.normal(scale=0.02, size=(3, 5, 6, 7)) + np.array([1.0, -2.0, 0.5])[:, None, None,
                                                                               None]
    u[:, 2, 3, 3] += (1.5, 0.0, 0.0)
    valid = rng.random((5, 6, 7)) > 0.15
    valid[2, 3, 3] = True
    got = outliers.median_test(u, valid)
    want = outliers.median_test_reference(u, valid)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_allclose(got[1], want[1], equal_nan=True)
    # The 1.5-voxel jump is 15 eps away from the neighbours; nothing else is (noise 0.2 eps).
    assert got[0][2, 3, 3]
    assert got[0].sum() == 1


def test_fill_and_smooth_keep_linear_fields():
    z, y, x = np.meshgrid(np.arange(5.0), np.arange(6.0), np.arange(7.0), indexing="ij")
    lin = np.stack([0.1 * z + 0.2 * y, -0.3 * x + 1, np.full_like(z, 2.0)])
    np.testing.assert_allclose(outliers.smooth(lin), lin, atol=1e-12)
    valid = np.ones(z.shape, dtype=bool)
    valid[1:3, 2:4, 2:5] = False
    filled = outliers.fill_invalid(np.where(valid, lin, np.nan), valid)
    assert np.all(np.isfinite(filled))
    np.testing.assert_array_equal(filled[:, valid], lin[:, valid])
    # The grid-Nyquist pattern is removed entirely in the interior.
    nyq = ((-1.0) ** (z + y + x))[None]
    assert np.abs(outliers.smooth(nyq)[:, 1:-1, 1:-1, 1:-1]).max() < 1e-12
