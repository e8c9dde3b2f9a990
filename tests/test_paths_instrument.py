"""The instrument model of window averaging and grid interpolation (issue 24, part D)."""

import warnings

import numpy as np
import pytest

from dvcpipe.dvc import DisplacementField, ResolvedSettings
from dvcpipe.fit import FitOptions, fit_cells
from dvcpipe.paths import CellBody, PathSpec, make_paths
from dvcpipe.paths.instrument import window_shape
from dvcpipe.workflow.profiles import sample_cells

# 1.0 x 0.4 x 0.4 µm voxels and a window of 16 voxels on every axis: 16 x 6.4 x 6.4 µm.
VS = (1.0, 0.4, 0.4)
WINDOW_VOX = (16, 16, 16)
W_UM = np.array(WINDOW_VOX) * np.array(VS)


def _grid_field(u_of, spacing, shape, centre, radius, window=WINDOW_VOX):
    g = [np.arange(n) * h for n, h in zip(shape, spacing, strict=True)]
    z, y, x = np.meshgrid(*g, indexing="ij")
    pts = np.stack([z, y, x], axis=-1)
    valid = np.linalg.norm(pts - centre, axis=-1) >= radius
    u = np.moveaxis(u_of(pts), -1, 0)
    settings = ResolvedSettings.from_record(
        {"window": list(window), "voxel_size": list(VS),
         "spacing": [round(h / d) for h, d in zip(spacing, VS, strict=True)]})
    return DisplacementField(grid=g, u=np.where(valid, u, np.nan),
                             quality=np.where(valid, 0.9, np.nan), valid=valid,
                             settings=settings)


def _box_mean(points, centre, n, w_um, m=24):
    """-r^-n r_hat averaged over the box `w_um` about each point: midpoint rule, m^3."""
    offs = [((np.arange(m) + 0.5) / m - 0.5) * w for w in w_um]
    total = np.zeros(points.shape)
    for oz in offs[0]:
        for oy in offs[1]:
            for ox in offs[2]:
                d = points + np.array([oz, oy, ox]) - centre
                r = np.linalg.norm(d, axis=-1, keepdims=True)
                total += -(r ** (-n - 1.0)) * d
    return total / m ** 3


def test_model_is_the_window_mean_and_its_second_order_bias():
    # A path along +x through grid nodes (centre on a node, step = the x spacing), so the
    # interpolation is exact there and the model is the window's mean of -r^-2 r_hat.
    spacing, shape = (8.0, 3.2, 3.2), (9, 41, 41)
    centre = np.array([32.0, 64.0, 64.0])
    f = _grid_field(lambda p: np.zeros(p.shape), spacing, shape, centre, 6.0)
    paths = make_paths(f, centre, PathSpec(directions=[[0, 0, 1]], start_um=19.2,
                                           length_um=57.6, step_um=3.2))
    sh = window_shape(f, paths)
    r = paths.r_um
    pts = centre + r[:, None] * np.array([0.0, 0.0, 1.0])
    brute = -_box_mean(pts, centre, 2.0, W_UM)[:, 2]          # the component along +x
    np.testing.assert_allclose(sh(r, 2.0), brute, rtol=2e-4)
    # To second order in the box's variances w^2 / 12 (z 21.33, y and x 3.413 µm^2):
    # u/A = r^-2 [1 + (3 s_x - 1.5 s_y - 1.5 s_z) / r^2] = r^-2 (1 - 26.88 / r^2).
    far = r >= 40.0
    expected = 1.0 - 26.88 / r[far] ** 2
    got = sh(r[far], 2.0) * r[far] ** 2
    np.testing.assert_allclose(got - 1.0, expected - 1.0, rtol=0.15)
    # A cube of the same volume: the second-order terms cancel (each component of
    # r^-2 r_hat is harmonic): within 1e-3 of r^-2 beyond 40 µm.
    cube = _grid_field(lambda p: np.zeros(p.shape), spacing, shape, centre, 6.0,
                       window=(8, 20, 20))
    np.testing.assert_allclose(window_shape(cube, paths)(r[far], 2.0) * r[far] ** 2, 1.0,
                               atol=1e-3)
    # Between the paths' radii (a plotted curve) the correction is interpolated in log r.
    lo, hi = r[far][0], r[far][1]
    mid = np.sqrt(lo * hi)
    ends = sh(np.array([lo, hi]), 2.0) * np.array([lo, hi]) ** 2
    # (linear in log r of the log ratio: at the log-midpoint, the ratios' geometric mean)
    assert sh(np.array([mid]), 2.0)[0] * mid ** 2 == pytest.approx(np.sqrt(ends.prod()),
                                                                    rel=1e-9)


def test_n2_on_anisotropic_window_recovered_by_the_model():
    # u = -(a/r)^2 r_hat averaged over the 16 x 6.4 x 6.4 µm windows on a grid every 8
    # voxels (8 x 3.2 x 3.2 µm), in a 40 x 100 x 100 µm volume: the plain fit reads n low
    # (1.885 measured), the fit with the instrument model recovers 2 (1.9985 measured).
    a = 6.0
    spacing = (8.0, 3.2, 3.2)
    shape = (5, 30, 30)
    centre = np.array([16.0, 46.4, 46.4]) + np.array([0.0, 1.6, 1.6])   # between nodes
    f = _grid_field(lambda p: a ** 2 * _box_mean(p, centre, 2.0, W_UM, m=8), spacing,
                    shape, centre, a)
    body = CellBody(centre_um=centre, radius_um=a, mask=None, method="coordinates")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cp = sample_cells([f], [body], ["1"], PathSpec())[0]
    opts = FitOptions(n_boot=50)
    plain = fit_cells(cp.table, opts, samples=cp.units()).fits.iloc[0]["n"]
    sh = window_shape(f, cp.profile.paths, body=body)
    model = fit_cells(cp.table, opts, samples=cp.units(), shapes={"1": sh}).fits.iloc[0]["n"]
    assert plain < 1.95                       # the bias of issue 24
    assert model == pytest.approx(2.0, abs=0.02)
