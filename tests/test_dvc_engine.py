"""`dvcpipe.dvc.correlate` on synthetic fibre volumes with imposed, known fields.

The deformed volumes are rendered by moving the fibres (no image interpolation), with Poisson
and read noise. At 200 photons per fibre peak and 16^3 subsets the random error of one grid
point is 0.005-0.01 voxel and the interpolation bias of the cubic warp under 0.006 voxel
(measured here and by benchmarks/dvc_accuracy.py). Hence: the worst of ~200 per-point
errors within 0.05 voxel (5 standard deviations plus the bias), and the mean error (the bias)
within 0.01 voxel; both still catch a sign, axis or half-voxel mistake.
"""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from dvcpipe import synthetic as sy
from dvcpipe.dvc import PRESETS, DisplacementField, correlate
from dvcpipe.errors import InputError

SHAPE = (32, 48, 48)
VS = (1.0, 1.0, 1.0)
PSF = 1.0
KW = {"window": 16, "spacing": 8}
POINT_TOL = 0.05  # voxels, worst point (see the module docstring)
BIAS_TOL = 0.01  # voxels, mean over points


@pytest.fixture(scope="module")
def fibres():
    return sy.fibre_network(SHAPE, VS, seed=0)


@pytest.fixture(scope="module")
def reference(fibres):
    return sy.render(fibres, SHAPE, VS, psf_sigma_um=PSF, seed=1)


def _deformed(fibres, displacement, shape=SHAPE, vs=VS, seed=2):
    return sy.render(fibres, shape, vs, psf_sigma_um=PSF, seed=seed, displacement=displacement)


def _errors(res, true_um, vs=VS):
    """Per-point error in voxels, (3, n_valid)."""
    true = np.asarray(true_um, float)
    true = np.broadcast_to(true[:, None, None, None] if true.ndim == 1 else true, res.u.shape)
    return ((res.u - true) / np.asarray(vs)[:, None, None, None])[:, res.valid]


@pytest.mark.parametrize("shift", [(0.4, -0.7, 0.25), (2.0, -3.0, 1.0)],
                         ids=["subvoxel", "integer"])
def test_translation_recovered(fibres, reference, shift):
    dfm = _deformed(fibres, sy.translation(shift))
    res = correlate(reference, dfm, voxel_size=VS, **KW)
    assert res.converged
    assert res.valid.mean() > 0.9
    err = _errors(res, shift)
    assert np.abs(err).max() < POINT_TOL
    # Mean over ~70 points: the bias itself, below 0.01 voxel.
    assert np.all(np.abs(err.mean(axis=1)) < BIAS_TOL)
    assert res.u.dtype == np.float32 and res.u.shape == (3, *res.shape)
    assert set(res.info["timings"]) >= {"compile_s", "total_s", "warp_s", "fft_s"}
    assert 1 <= res.info["iterations"] <= PRESETS["balanced"]["max_iterations"]


def test_large_translation_beyond_the_half_window(fibres, reference):
    # 11 and -10 voxels: beyond the final half-window (8); the 32^3 first pass finds it.
    shift = (1.5, 11.0, -10.0)
    dfm = _deformed(fibres, sy.translation(shift))
    res = correlate(reference, dfm, voxel_size=VS, **KW)
    assert res.converged
    # Subsets whose partner lies outside the volume are invalid, the rest are measured.
    assert res.valid.sum() >= 20
    assert np.abs(_errors(res, shift)).max() < POINT_TOL


def test_sign_convention(fibres, reference):
    # Fibres moved towards +x: u_x = position in deformed - position in reference > 0.
    dfm = _deformed(fibres, sy.translation((0.0, 0.0, 2.0)))
    res = correlate(reference, dfm, voxel_size=VS, **KW)
    assert np.nanmedian(res.u[2]) == pytest.approx(2.0, abs=0.03)
    assert np.nanmedian(res.u[0]) == pytest.approx(0.0, abs=0.03)
    # The same pair the other way round gives the opposite field.
    back = correlate(dfm, reference, voxel_size=VS, **KW)
    assert np.nanmedian(back.u[2]) == pytest.approx(-2.0, abs=0.03)


def test_uniform_strain(fibres, reference):
    g = np.diag([0.03, -0.02, 0.04])
    g[1, 2] = 0.01  # with a shear term
    centre = np.array([15.5, 23.5, 23.5])
    dfm = _deformed(fibres, sy.uniform_strain(g, centre))
    res = correlate(reference, dfm, voxel_size=VS, **KW)
    assert res.converged
    z, y, x = np.meshgrid(*res.grid, indexing="ij")
    true = np.einsum("ij,j...->i...", g, np.stack([z, y, x]) - centre[:, None, None, None])
    err = _errors(res, true)
    assert res.valid.mean() > 0.9
    # Up to 1 voxel of displacement across the volume, recovered at the grid points in the
    # reference configuration (the midpoint correction is exact for a linear field).
    assert np.sqrt(np.mean(err ** 2)) < 0.02
    assert np.abs(err).max() < POINT_TOL
    # Least-squares gradient of the measured field against the imposed one.
    pts = np.stack([z[res.valid], y[res.valid], x[res.valid], np.ones(res.valid.sum())], 1)
    fit = np.linalg.lstsq(pts, res.u[:, res.valid].T, rcond=None)[0][:3].T
    np.testing.assert_allclose(fit, g, atol=1.5e-3)


def test_anisotropic_voxels_give_micrometres(fibres):
    vs = (2.0, 0.5, 0.5)
    shape = (20, 64, 64)  # 40 x 32 x 32 µm
    fib = sy.fibre_network(shape, vs, seed=4)
    shift_um = (1.3, 0.45, -0.8)
    ref = sy.render(fib, shape, vs, psf_sigma_um=(2.0, 0.5, 0.5), seed=1)
    dfm = sy.render(fib, shape, vs, psf_sigma_um=(2.0, 0.5, 0.5), seed=2,
                    displacement=sy.translation(shift_um))
    res = correlate(ref, dfm, voxel_size=vs, window=(10, 24, 24), spacing=(5, 12, 12))
    assert res.converged
    # Grid in µm from the voxel-(0,0,0) centre: subset centres times the voxel size.
    assert res.grid[0][1] - res.grid[0][0] == pytest.approx(5 * 2.0)
    assert res.grid[2][1] - res.grid[2][0] == pytest.approx(12 * 0.5)
    err_vox = _errors(res, shift_um, vs)
    assert np.abs(err_vox).max() < POINT_TOL
    assert res.voxel_size == res.settings.voxel_size == vs


def test_textureless_regions_are_invalid(fibres):
    # Fibres only where x < 18 µm: subsets entirely beyond carry noise only.
    keep = fibres.points[:, 2] < 18.0
    half = sy.Fibres(points=fibres.points[keep], fibre=fibres.fibre[keep],
                     radius_um=fibres.radius_um, step_um=fibres.step_um)
    shift = (0.4, -0.7, 0.25)
    ref = sy.render(half, SHAPE, VS, psf_sigma_um=PSF, seed=1)
    dfm = sy.render(half, SHAPE, VS, psf_sigma_um=PSF, seed=2,
                    displacement=sy.translation(shift))
    res = correlate(ref, dfm, voxel_size=VS, **KW)
    empty = res.grid[2] - 8 > 18.0 + 4 * PSF  # subset starts beyond the last fibre's glow
    assert empty.any() and not res.valid[:, :, empty].any()
    assert np.isnan(res.u[:, :, :, empty]).all()
    textured = res.grid[2] + 8 < 18.0
    assert res.valid[:, :, textured].all()
    # Fully textured subsets are as accurate as anywhere (half-textured ones are noisier).
    err = res.u[:, :, :, textured] - np.array(shift)[:, None, None, None]
    assert np.abs(err).max() < POINT_TOL


def test_noise_only_and_constant_volumes_give_no_measurement():
    rng = np.random.default_rng(0)
    a, b = rng.normal(10, 1, SHAPE), rng.normal(10, 1, SHAPE)
    res = correlate(a, b, voxel_size=VS, **KW)
    assert not res.valid.any() and np.isnan(res.u).all()
    assert not res.converged
    flat = np.full(SHAPE, 7.0)
    res = correlate(flat, flat, voxel_size=VS, **KW)
    assert not res.valid.any() and not res.converged


def test_mask_is_honoured(fibres, reference):
    shift = (0.4, -0.7, 0.25)
    dfm = _deformed(fibres, sy.translation(shift))
    z, y, x = np.indices(SHAPE)
    mask = (z - 16) ** 2 + (y - 24) ** 2 + (x - 24) ** 2 <= 7 ** 2
    # Inside the mask both volumes get unrelated texture of fibre-like contrast (a cell whose
    # interior moves on its own): only the mask keeps it out of the subsets.
    rng = np.random.default_rng(0)
    ref2, dfm2 = reference.copy(), dfm.copy()
    for vol in (ref2, dfm2):
        t = gaussian_filter(rng.normal(size=SHAPE), 1.0)
        vol[mask] = (t / t.std() * reference.std() + reference.mean())[mask]
    unmasked = correlate(ref2, dfm2, voxel_size=VS, **KW)
    masked = correlate(ref2, dfm2, voxel_size=VS, mask=mask, **KW)
    # Grid points inside the mask are not measured.
    gz, gy, gx = (np.round(g).astype(int) for g in masked.grid)
    inside = mask[np.ix_(gz, gy, gx)]
    assert inside.any() and not masked.valid[inside].any()
    # Masked: the neighbours are as accurate as anywhere; unmasked they are pulled away.
    assert np.abs(_errors(masked, shift)).max() < POINT_TOL
    assert np.abs(_errors(unmasked, shift)).max() > 1.5 * POINT_TOL
    assert masked.info["settings"]["masked"]


@pytest.mark.parametrize("subpixel", ["gaussian", "quadratic"])
def test_direct_lags_give_the_fft_answer(fibres, reference, monkeypatch, subpixel):
    # Once captured, subsets are served by the direct ZNCC next to zero lag (`zncc_local`:
    # 7 lags for the three-point estimator, 27 for the quadric). A window of 14 pads to 15,
    # so the FFT's lags -1..1 are the same linear sums: forcing the FFT everywhere must give
    # the same field up to float32 round-off (measured 3e-7 voxel), masked subsets (the
    # masked path) included.
    from dvcpipe.dvc import engine
    from dvcpipe.dvc import fft as _fft

    dfm = _deformed(fibres, sy.translation((0.4, -0.7, 0.25)))
    z, y, x = np.indices(SHAPE)
    mask = (z - 16) ** 2 + (y - 24) ** 2 + (x - 24) ** 2 <= 5 ** 2
    kw = {"window": 14, "spacing": 8, "max_iterations": 4, "tolerance": 1e-9, "mask": mask,
          "subpixel": subpixel}
    direct = correlate(reference, dfm, voxel_size=VS, **kw)
    assert sum(h["n_local"] for h in direct.info["history"]) > 0

    real = _fft.zncc_local

    def unsettled(*args, **kwargs):
        res = real(*args, **kwargs)
        res.settled[:] = False
        return res

    monkeypatch.setattr(engine._fft, "zncc_local", unsettled)
    searched = correlate(reference, dfm, voxel_size=VS, **kw)
    assert sum(h["n_local"] for h in searched.info["history"]) == 0
    np.testing.assert_array_equal(direct.valid, searched.valid)
    np.testing.assert_allclose(direct.u[:, direct.valid], searched.u[:, direct.valid],
                               atol=1e-4)


def test_iteration_cap_reports_not_converged(fibres, reference):
    dfm = _deformed(fibres, sy.translation((0.4, -0.7, 0.25)))
    res = correlate(reference, dfm, voxel_size=VS, max_iterations=1, tolerance=1e-9, **KW)
    assert not res.converged and res.info["iterations"] == 1
    hist = res.info["history"]
    assert hist[-1]["pass"] == len(res.info["settings"]["passes_windows"]) - 1


def test_initial_guess_and_inputs_untouched(fibres, reference):
    shift = (1.0, 2.0, -1.5)
    dfm = _deformed(fibres, sy.translation(shift))
    ref_copy, dfm_copy = reference.copy(), dfm.copy()
    # An initial guess 0.3 voxel off everywhere (replacing the coarse passes).
    guess = DisplacementField(
        grid=tuple(np.array([0.0, 40.0]) for _ in range(3)),
        u=np.broadcast_to(np.array(shift, np.float32)[:, None, None, None] + 0.3,
                          (3, 2, 2, 2)),
        quality=np.ones((2, 2, 2)), valid=np.ones((2, 2, 2), bool))
    res = correlate(reference, dfm, voxel_size=VS, initial=guess, **KW)
    assert res.info["settings"]["initial"] and len(res.info["history"]) == res.info["iterations"]
    assert np.abs(_errors(res, shift)).max() < POINT_TOL
    np.testing.assert_array_equal(reference, ref_copy)
    np.testing.assert_array_equal(dfm, dfm_copy)


@pytest.mark.parametrize("preset", ["fast", "accurate"])
def test_presets_run(fibres, reference, preset):
    shift = (0.4, -0.7, 0.25)
    dfm = _deformed(fibres, sy.translation(shift))
    res = correlate(reference, dfm, voxel_size=VS, settings=preset, window=16,
                    spacing=8 if preset == "fast" else 6)
    assert res.settings.interpolation == PRESETS[preset]["interpolation"]
    # The fast preset's trilinear warp adds up to ~0.035 voxel of bias.
    assert np.abs(_errors(res, shift)).max() < POINT_TOL + (0.035 if preset == "fast" else 0)


@pytest.mark.parametrize(
    ("args", "kwargs", "message"),
    [
        ((np.zeros((8, 40, 40)), np.zeros((8, 40, 41))), {}, "shapes differ"),
        ((np.zeros((40, 40)), np.zeros((40, 40))), {}, "3D"),
        ((np.full((20, 20, 20), np.nan), np.zeros((20, 20, 20))), {}, "NaN/Inf"),
        ((np.zeros((20, 20, 20)), np.full((20, 20, 20), np.inf)), {}, "NaN/Inf"),
        ((np.zeros((12, 40, 40)),) * 2, {"window": 16}, "leave 0 grid point.*--window"),
        ((np.zeros((20, 20, 20)),) * 2, {"window": 8, "spacing": 0}, "spacing"),
        ((np.zeros((20, 20, 20)),) * 2, {"window": 8, "spacing": 2.5}, "whole voxels"),
        ((np.zeros((20, 20, 20)),) * 2, {"voxel_size": (1, -1, 1), "window": 8}, "voxel size"),
        ((np.zeros((20, 20, 20)),) * 2, {"voxel_size": (1, 1), "window": 8}, "voxel size"),
        ((np.zeros((20, 20, 20)),) * 2, {"settings": "best", "window": 8},
         "unknown preset 'best'"),
        ((np.zeros((20, 20, 20)),) * 2, {"subpixel": "spline", "window": 8}, "subpixel"),
        ((np.zeros((20, 20, 20)),) * 2, {"window": 8, "mask": np.zeros((20, 20, 19), bool)},
         "mask shape"),
        ((np.zeros((20, 20, 20)),) * 2, {"window": 8, "smoothing": 2}, "unknown"),
    ],
)
def test_bad_input_is_a_clear_error(args, kwargs, message):
    with pytest.raises(InputError, match=message):
        correlate(*args, **{"voxel_size": (1.0, 1.0, 1.0), **kwargs})


def test_convergence_ignores_points_that_flip_validity():
    from dvcpipe.dvc.engine import _rms_change

    change = np.zeros((3, 2, 2, 2))
    change[0, 0, 0, 0] = 0.6   # measured now, filled in before: its jump is not counted
    change[:, 1, 1, 1] = 0.03  # measured in both iterations
    valid = np.ones((2, 2, 2), dtype=bool)
    before = valid.copy()
    before[0, 0, 0] = False
    steady = np.sqrt(0.03 ** 2 * 3 / 7)  # one of the seven steady points moved
    assert _rms_change(change, valid, before) == pytest.approx(steady)
    # Without a previous iteration (a pass's first) every valid point counts.
    assert _rms_change(change, valid, None) == pytest.approx(
        np.sqrt((0.6 ** 2 + 3 * 0.03 ** 2) / 8))
    assert np.isnan(_rms_change(change, valid, np.zeros_like(valid)))


def test_remaining_error_follows_the_contraction():
    from dvcpipe.dvc.engine import _MAX_CONTRACTION, _remaining_error

    # A geometric iteration u_k = u* + e rho^k: after a change c = e rho^(k-1) (1 - rho) the
    # distance left is e rho^k = c rho / (1 - rho).
    e, rho = 0.1, 0.7
    changes = [e * rho ** (k - 1) * (1 - rho) for k in (1, 2, 3)]
    assert _remaining_error(changes[2], changes[1]) == pytest.approx(e * rho ** 3)
    # Fast contraction: never below the change itself; a pass's first change alone.
    assert _remaining_error(0.01, 0.1) == 0.01
    assert _remaining_error(0.01, None) == 0.01
    # A plateau (or growth) counts as the slowest contraction allowed.
    cap = _MAX_CONTRACTION / (1 - _MAX_CONTRACTION)
    assert _remaining_error(0.01, 0.01) == pytest.approx(0.01 * cap)
    assert _remaining_error(0.02, 0.01) == pytest.approx(0.02 * cap)


def test_predicted_sd_per_point(fibres, reference):
    shift = (0.4, -0.7, 0.25)
    res = correlate(reference, _deformed(fibres, sy.translation(shift)), voxel_size=VS, **KW)
    assert res.sd.dtype == np.float32 and res.sd.shape == (3, *res.shape)
    np.testing.assert_array_equal(np.isnan(res.sd), np.broadcast_to(~res.valid, res.sd.shape))
    assert np.all(res.sd[:, res.valid] > 0) and np.all(np.isfinite(res.sd[:, res.valid]))
    assert "sd_s" in res.info["timings"]
    # The scatter of the errors is of the predicted size (the calibration itself is
    # benchmarks/dvc_uncertainty.py).
    ratio = _errors(res, shift) / (res.sd[:, res.valid] / np.asarray(VS)[:, None])
    assert 0.4 < np.std(ratio) < 2.5


def test_predicted_sd_follows_the_noise(fibres):
    # Same texture, Gaussian noise of sd 8 and 16 (fibre peaks about 50): the residual of
    # every subset doubles, and so does the predicted SD, in expectation (the noise's share
    # of the squared gradients is taken out). The worse registration at sd 16 also enters
    # the residual: on three noise draws the ratio was 2.0-2.4 (and the measured errors'
    # 1.6-3.0, from 256 overlapping subsets).
    shift = (0.3, -0.6, 0.45)
    clean_ref = 50.0 * sy.render(fibres, SHAPE, VS, psf_sigma_um=PSF, photons=None)
    clean_dfm = 50.0 * sy.render(fibres, SHAPE, VS, psf_sigma_um=PSF, photons=None,
                                 displacement=sy.translation(shift))
    rng = np.random.default_rng(5)
    sds = []
    for sigma in (8.0, 16.0):
        res = correlate(clean_ref + rng.normal(scale=sigma, size=SHAPE),
                        clean_dfm + rng.normal(scale=sigma, size=SHAPE), voxel_size=VS,
                        window=16, spacing=4)
        sds.append(res.sd)
    both = ~np.isnan(sds[0][0]) & ~np.isnan(sds[1][0])
    assert both.sum() > 20
    ratio = np.median(sds[1][:, both] / sds[0][:, both], axis=1)
    assert np.all(ratio > 1.9) and np.all(ratio < 2.6)
