"""The Gauss-Newton refinement (`dvcpipe.dvc.refine`): its compiled sums against the numpy
reference, the step on analytic shifts, and the engine choosing it only inside its range."""

import numpy as np
import pytest
from scipy.ndimage import fourier_shift, gaussian_filter

from dvcpipe import synthetic as sy
from dvcpipe.dvc import correlate, refine


def _smooth_volume(shape=(24, 32, 36), seed=0, sigma=1.3):
    rng = np.random.default_rng(seed)
    return (100.0 * gaussian_filter(rng.normal(size=shape), sigma) + 50.0).astype(np.float32)


def _shifted(v, shift):
    # Band-limited (Fourier) shift: the exact translation of a periodic volume, no
    # interpolation model shared with the estimator.
    return np.fft.ifftn(fourier_shift(np.fft.fftn(v.astype(np.float64)), shift)).real.astype(
        np.float32)


def test_subset_sums_match_reference_with_nan_and_clipped_subsets():
    v = _smooth_volume((12, 20, 21))
    a = v.copy()
    a[3, 4, 5] = np.nan  # a masked voxel drops out of every product, with its stencil
    b = 1.2 * _smooth_volume((12, 20, 21), seed=1) + 3.0
    # Starts below zero and windows beyond the far edge are clipped to the volume.
    starts = [np.array([0, 3]), np.array([1, 5]), np.array([-2, 4, 15])]
    sat = float(np.percentile(b, 95))
    got, sc = refine.subset_sums(a, b, starts, (8, 9, 10), saturation=sat)
    want, sc_ref = refine.subset_sums_reference(a, b, starts, (8, 9, 10), saturation=sat)
    assert sc == pytest.approx(sc_ref)
    assert got.shape == (12, len(refine.PRODUCTS))
    assert np.any(got[:, refine.PRODUCTS.index("sat")] > 0)
    # float32 differences inside the kernel against float64 in the reference: sums of a few
    # hundred terms of size up to 1e4 agree to ~1e-6 relative.
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6 * np.abs(want).max())


@pytest.mark.parametrize("gain, offset", [(1.0, 0.0), (0.7, 12.0)])
def test_step_recovers_a_small_shift_whatever_the_contrast(gain, offset):
    v = _smooth_volume()
    d = np.array([0.05, -0.04, 0.06])
    # Symmetric pair: a = R(x - d/2) content moved by -d/2, b by +d/2.
    a, b = _shifted(v, -d / 2), _shifted(v, d / 2)
    res = refine.gauss_newton(a, gain * b + offset,
                              [np.array([4]), np.array([6]), np.array([8])], (16, 20, 20))
    assert res.ok.all()
    # A first-order step leaves an error of second order in d (~d^2 / sigma ~ 0.003 voxel):
    # 0.005 voxel holds it and still catches a sign or axis mistake (d ~ 0.05).
    np.testing.assert_allclose(res.du[0], d, atol=0.005)
    # Zero-lag ZNCC of a pair 0.05 voxel apart, invariant to gain and offset.
    assert 0.95 < res.peak[0] <= 1.0
    # The subset statistics are those of the unscaled volumes.
    sl = np.s_[4:20, 6:26, 8:28]
    assert res.stats[0, 2] == pytest.approx(float(np.std(gain * b[sl] + offset)), rel=0.02)


def test_step_too_large_or_textureless_is_not_ok():
    v = _smooth_volume()
    flat = np.full_like(v, 7.0)
    starts = [np.array([4]), np.array([6]), np.array([8])]
    assert not refine.gauss_newton(flat, flat, starts, (16, 20, 20)).ok.any()
    a, b = _shifted(v, (0, 0, -1.5)), _shifted(v, (0, 0, 1.5))
    res = refine.gauss_newton(a, b, starts, (16, 20, 20), max_step=1.0)
    assert not res.ok.any()


@pytest.fixture(scope="module")
def pair():
    shape, vs = (32, 48, 48), (1.0, 1.0, 1.0)
    fib = sy.fibre_network(shape, vs, seed=0)
    ref = sy.render(fib, shape, vs, psf_sigma_um=1.0, seed=1)
    true = np.array([0.3, -1.2, 2.5])
    dfm = sy.render(fib, shape, vs, psf_sigma_um=1.0, seed=2,
                    displacement=sy.translation(true))
    return ref, dfm, true


@pytest.mark.parametrize("refine_mode", ["gauss-newton", "hybrid", "fft"])
def test_engine_refinements_agree_on_a_translation(pair, refine_mode):
    ref, dfm, true = pair
    res = correlate(ref, dfm, voxel_size=(1.0, 1.0, 1.0), window=16, spacing=8,
                    refine=refine_mode)
    methods = [h["method"] for h in res.info["history"]]
    # The first iteration has to search (FFT); the Gauss-Newton step only follows once the
    # warp is within its range; "fft" never uses it, "hybrid" ends on an FFT iteration.
    assert methods[0] == "fft"
    if refine_mode == "fft":
        assert set(methods) == {"fft"}
    else:
        assert "gauss-newton" in methods
    if refine_mode == "hybrid":
        assert methods[-1] == "fft" and methods[-2] == "gauss-newton"
    assert res.converged and res.valid.all()
    # Same tolerances as tests/test_dvc_engine.py (16^3 subsets, 200 photons), except the
    # worst point of plain Gauss-Newton: its per-point random error is ~1.2x the FFT's
    # (the FFT's sub-voxel fit leans towards the smoothed predictor, see REFINEMENTS) and
    # corner subsets keep about half their voxels after the warp (x1.4): 0.05 x 1.7.
    err = res.u.reshape(3, -1).T - true
    assert np.abs(err).max() < (0.085 if refine_mode == "gauss-newton" else 0.05)
    assert np.abs(err.mean(axis=0)).max() < 0.01


def test_presmooth_keeps_a_translation_and_the_inputs(pair):
    ref, dfm, true = pair
    before = ref.copy()
    res = correlate(ref, dfm, voxel_size=(1.0, 1.0, 1.0), window=16, spacing=8,
                    presmooth=(0.8, 1.0, 1.0))
    np.testing.assert_array_equal(ref, before)
    assert res.settings.presmooth == (0.8, 1.0, 1.0)
    # A low-pass of both volumes does not move the match: tolerances as above.
    err = res.u.reshape(3, -1).T - true
    assert res.valid.all() and np.abs(err).max() < 0.05
    assert np.abs(err.mean(axis=0)).max() < 0.01


@pytest.mark.parametrize("bad", [{"presmooth": -1.0}, {"presmooth": (1.0, 2.0)},
                                 {"refine": "newton"}])
def test_bad_refinement_options_are_input_errors(pair, bad):
    from dvcpipe.errors import InputError

    ref, dfm, _ = pair
    with pytest.raises(InputError):
        correlate(ref, dfm, voxel_size=(1.0, 1.0, 1.0), window=16, spacing=8, **bad)
