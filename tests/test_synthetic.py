"""Synthetic fibre volumes: the renderer moves fibres, not pixels, and the fields are right."""

import numpy as np
import pytest

from dvcpipe import synthetic as sy


def test_splat_kernel_matches_numpy_reference():
    rng = np.random.default_rng(0)
    shape = (9, 11, 13)
    # Points partly outside the volume: their footprints must still be clipped correctly.
    pts = rng.random((60, 3)) * np.array(shape) * 1.2 - 1.0
    got = sy.splat(pts, 0.7, shape, (1.1, 0.8, 1.4))
    want = sy.splat_reference(pts, 0.7, shape, (1.1, 0.8, 1.4))
    # Same sums in another order: float64 round-off only.
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_integer_translation_of_fibres_is_a_shift_of_the_image():
    shape, vs = (16, 20, 24), (1.0, 0.5, 0.5)
    fib = sy.fibre_network(shape, vs, density=0.05, seed=3)
    ref = sy.render(fib, shape, vs, photons=None)
    # Move every fibre by exactly (1, 2, 3) voxels: the noise-free image must be the reference
    # shifted by whole voxels (the fibres come from beyond the margin), to float32 round-off.
    shift = np.array([1, 2, 3])
    moved = sy.render(fib, shape, vs, photons=None, displacement=sy.translation(shift * vs))
    np.testing.assert_allclose(moved[1:, 2:, 3:], ref[:-1, :-2, :-3], rtol=1e-5, atol=1e-6)
    assert ref.dtype == np.float32
    assert ref.std() > 0.05  # fibres are there, not a flat background


def test_image_gradients_are_minus_the_spatial_derivative():
    shape, vs = (20, 24, 24), (1.0, 1.0, 1.0)
    fib = sy.fibre_network(shape, vs, density=0.05, seed=4)
    psf = 2.5
    img = sy.render(fib, shape, vs, photons=None, psf_sigma_um=psf).astype(np.float64)
    grads = sy.image_gradients(fib, shape, vs, psf_sigma_um=psf)
    # Moving the fibres by +u shows I(x - u): d/du = -dI/dx. The fourth-order stencil's
    # relative error is k^4 / 30 at k rad per voxel, 0.4 % measured on this blur (2.5
    # voxels; 2.8 % at 1.5, 1.0 % there with the sixth-order stencil): 1 % covers it.
    for a in range(3):
        f = np.moveaxis(img, a, 0)
        d = (-f[4:] + 8 * f[3:-1] - 8 * f[1:-3] + f[:-4]) / 12.0
        g = np.moveaxis(grads[a], a, 0)[2:-2]
        assert np.sqrt(np.mean((g + d) ** 2)) < 0.01 * np.sqrt(np.mean(d ** 2))
    with pytest.raises(ValueError, match="step"):
        sy.image_gradients(fib, shape, vs, step=0.0)


def test_noise_statistics_and_bleaching():
    shape, vs = (12, 24, 24), (1.0, 1.0, 1.0)
    fib = sy.fibre_network(shape, vs, seed=1)
    clean = sy.render(fib, shape, vs, photons=None, background=0.1)
    noisy = sy.render(fib, shape, vs, photons=400.0, read_noise=3.0, background=0.1, seed=5)
    # Poisson + read noise: variance = mean counts + read^2; check the pooled z-score.
    z = (noisy - 400.0 * clean) / np.sqrt(400.0 * clean + 9.0)
    assert abs(z.mean()) < 0.02  # 6912 voxels: the mean of z has sd 0.012
    assert abs(z.std() - 1.0) < 0.03
    bleached = sy.render(fib, shape, vs, photons=None, background=0.1, bleach=0.25)
    np.testing.assert_allclose(bleached - 0.1, 0.75 * (clean - 0.1), rtol=1e-5, atol=1e-6)


def test_excluded_sphere_has_no_fibres():
    shape, vs = (24, 24, 24), (1.0, 1.0, 1.0)
    centre, radius = (12.0, 12.0, 12.0), 6.0
    fib = sy.fibre_network(shape, vs, seed=2, exclude=(centre, radius))
    d = np.linalg.norm(fib.points - np.array(centre), axis=1)
    assert d.min() >= radius
    img = sy.render(fib, shape, vs, photons=None, psf_sigma_um=0.7, background=0.0)
    # At the centre, the nearest fibre is >= 6 µm away: exp(-36/(2*0.71^2)) ~ 1e-15.
    assert img[12, 12, 12] < 1e-6


def test_fields():
    u = sy.contracting_cell((0.0, 0.0, 0.0), 10.0, 2.0, 0.5)
    uz, uy, ux = u(np.array([0.0]), np.array([0.0]), np.array([40.0]))
    # r = 4a: |u| = 2 * (1/4)^0.5 = 1, pointing inward (-x).
    np.testing.assert_allclose([uz[0], uy[0], ux[0]], [0.0, 0.0, -1.0], atol=1e-12)
    uz, uy, ux = u(np.array([5.0]), np.array([0.0]), np.array([0.0]))
    np.testing.assert_allclose(uz, -1.0)  # inside: linear, -u0 r/a
    g = np.array([[0.02, 0, 0], [0, -0.03, 0.01], [0, 0, 0.05]])
    s = sy.uniform_strain(g, (1.0, 2.0, 3.0))
    out = s(np.array(3.0), np.array(4.0), np.array(5.0))
    np.testing.assert_allclose(out, g @ np.array([2.0, 2.0, 2.0]))


def test_cell_channel_is_bright_inside():
    img = sy.render_cell((20, 20, 20), (1.0, 1.0, 1.0), (10.0, 10.0, 10.0), 5.0,
                         photons=None, background=0.0, psf_sigma_um=0.5)
    assert img[10, 10, 10] == pytest.approx(1.0, abs=1e-3)
    assert img[10, 10, 1] < 1e-3
