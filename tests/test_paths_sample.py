"""Radial paths, interpolation over valid grid points, u(r) averaging and noise estimates."""

import dataclasses

import numpy as np
import pytest

from dvcpipe.dvc import (
    DisplacementField,
    ResolvedSettings,
    interpolate_field,
    interpolate_field_reference,
)
from dvcpipe.errors import InputError
from dvcpipe.paths import (
    CellBody,
    balanced,
    choose_directions,
    fibonacci_directions,
    make_paths,
    path_scales,
    radial_profile,
    room_for_paths,
    sample_paths,
)
from dvcpipe.paths.noise import (
    field_noise,
    predicted_noise,
    profile_noise,
    roughness_noise,
    signal_reach,
)
from dvcpipe.paths.spec import PathSpec

H = 4.0                      # grid spacing, µm
SHAPE = (41, 51, 51)
CENTRE = np.array([80.0, 100.0, 100.0])
A, U0, N = 10.0, 1.0, 0.5    # u = -U0 (A / r)^N r_hat


def _grid(shape=SHAPE, h=H):
    return [np.arange(n) * h for n in shape]


def contracting_field(u0=U0, n=N, a=A, centre=CENTRE, noise=0.0, seed=0, shape=SHAPE, h=H):
    """The analytic field on a grid, invalid inside the cell (r < a), optional white noise."""
    g = _grid(shape, h)
    z, y, x = np.meshgrid(*g, indexing="ij")
    d = np.stack([z - centre[0], y - centre[1], x - centre[2]])
    r = np.sqrt((d ** 2).sum(0))
    valid = r >= a
    rs = np.where(valid, r, 1.0)
    u = -u0 * (a / rs) ** n * d / rs
    if noise:
        u = u + np.random.default_rng(seed).normal(0.0, noise, u.shape)
    u = np.where(valid, u, np.nan)
    q = np.where(valid, 0.9, np.nan)
    return DisplacementField(grid=g, u=u, quality=q, valid=valid)


def truth(r, u0=U0, n=N, a=A):
    return u0 * (a / r) ** n


def test_kernel_matches_numpy_reference():
    rng = np.random.default_rng(0)
    u = rng.normal(size=(3, 5, 6, 7)).astype(np.float32)
    valid = rng.random((5, 6, 7)) > 0.3
    spacing = np.array([2.0, 1.0, 1.5])
    # Points inside, on the edges and just outside the grid.
    pts = rng.uniform(-0.7, np.array([4.7, 5.7, 6.7])) * spacing
    pts = np.vstack([rng.uniform(-0.7, [4.7, 5.7, 6.7], (2000, 3)) * spacing,
                     np.array([[0, 0, 0], [4, 5, 6]]) * spacing, pts])
    a = interpolate_field(u, valid, (0.0, 0.0, 0.0), spacing, pts)
    b = interpolate_field_reference(u, valid, (0.0, 0.0, 0.0), spacing, pts)
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    assert np.isnan(a).any() and np.isfinite(a).any()


@pytest.mark.parametrize("nan_policy", ["skip", "propagate"])
@pytest.mark.parametrize("shape", [(5, 6, 7), (1, 6, 7)])
def test_kernel_matches_numpy_reference_every_policy(nan_policy, shape):
    # Both NaN policies, the half-step reach of dvc.sample_field and a single-point axis.
    rng = np.random.default_rng(3)
    u = rng.normal(size=(2, *shape)).astype(np.float32)
    u[0, rng.random(shape) > 0.9] = np.nan
    valid = rng.random(shape) > 0.2
    spacing = np.array([2.0, 1.0, 1.5])
    hi = np.array(shape) - 1 + 0.7
    pts = rng.uniform(-0.7, hi, (2000, 3)) * spacing
    for reach in (0.0, 0.5):
        kw = {"nan_policy": nan_policy, "reach": reach}
        a = interpolate_field(u, valid, (0.0, 0.0, 0.0), spacing, pts, **kw)
        b = interpolate_field_reference(u, valid, (0.0, 0.0, 0.0), spacing, pts, **kw)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
        assert np.isnan(a).any() and np.isfinite(a).any()


def test_propagate_policy_is_scipy_trilinear():
    # A second method: scipy's RegularGridInterpolator is NaN wherever a used corner is NaN.
    from scipy.interpolate import RegularGridInterpolator

    rng = np.random.default_rng(4)
    g = _grid((5, 6, 7), 2.0)
    u = rng.normal(size=(3, 5, 6, 7)).astype(np.float32)
    valid = rng.random((5, 6, 7)) > 0.2
    pts = rng.uniform(0, [8, 10, 12], (1000, 3))
    out = interpolate_field(u, valid, (0, 0, 0), (2, 2, 2), pts, nan_policy="propagate")
    masked = np.where(valid[None], u.astype(np.float64), np.nan)
    expect = np.stack([RegularGridInterpolator(g, c)(pts) for c in masked], axis=1)
    np.testing.assert_array_equal(np.isnan(out), np.isnan(expect))
    np.testing.assert_allclose(out, expect, rtol=1e-10, atol=1e-10)
    assert np.isnan(out).any() and np.isfinite(out).any()


def test_interpolation_exact_for_affine_field():
    # Trilinear interpolation reproduces an affine field exactly when all corners are valid.
    g = _grid((4, 5, 6), 2.0)
    z, y, x = np.meshgrid(*g, indexing="ij")
    u = np.stack([0.1 * z + 0.2 * x, -0.3 * y + 1.0, 0.05 * (x + y + z)]).astype(np.float32)
    pts = np.random.default_rng(1).uniform(0, [6, 8, 10], (500, 3))
    out = interpolate_field(u, np.ones((4, 5, 6), bool), (0, 0, 0), (2, 2, 2), pts)
    zz, yy, xx = pts.T
    expect = np.stack([0.1 * zz + 0.2 * xx, -0.3 * yy + 1.0, 0.05 * (xx + yy + zz)], axis=1)
    np.testing.assert_allclose(out, expect, atol=1e-5)  # float32 grid values


def test_invalid_points_never_contribute():
    rng = np.random.default_rng(2)
    u = rng.normal(size=(3, 6, 6, 6)).astype(np.float32)
    valid = rng.random((6, 6, 6)) > 0.4
    pts = rng.uniform(0, 5, (3000, 3))
    u_huge = u.copy()
    u_huge[:, ~valid] = 1e6
    u_zero = u.copy()
    u_zero[:, ~valid] = 0.0
    a = interpolate_field(u_huge, valid, (0, 0, 0), (1, 1, 1), pts)
    b = interpolate_field(u_zero, valid, (0, 0, 0), (1, 1, 1), pts)
    np.testing.assert_array_equal(a, b)
    # With a single valid corner the value is that corner's.
    v1 = np.zeros((6, 6, 6), bool)
    v1[2, 3, 4] = True
    out = interpolate_field(u, v1, (0, 0, 0), (1, 1, 1), [[2.3, 2.6, 3.9], [0.5, 0.5, 0.5]])
    np.testing.assert_allclose(out[0], u[:, 2, 3, 4], rtol=1e-6)
    assert np.all(np.isnan(out[1]))  # no valid corner near


def test_outside_grid_is_nan():
    u = np.ones((3, 3, 3, 3), np.float32)
    out = interpolate_field(u, np.ones((3, 3, 3), bool), (0, 0, 0), (1, 1, 1),
                            [[2.0, 2.0, 2.0], [2.01, 1.0, 1.0], [-0.01, 1.0, 1.0]])
    assert np.all(out[0] == 1.0) and np.all(np.isnan(out[1:]))


def test_profile_recovers_analytic_field():
    f = contracting_field()
    prof = radial_profile(f, CENTRE, PathSpec(n_paths=3, length_um=70.0))
    t = prof.table
    assert list(t.columns) == ["cell", "r_um", "u_um", "u_sd", "n_samples",
                               "radial_fraction", "model_valid"]
    # A radial field points at the centre along every path (to interpolation error).
    np.testing.assert_allclose(t.radial_fraction[t.r_um >= 20], 1.0, atol=1e-3)
    assert t.model_valid.all()
    assert len(prof.paths.directions) == 3
    np.testing.assert_allclose(np.linalg.norm(prof.paths.directions, axis=1), 1.0)
    far = t[t.r_um >= 20.0]
    # Trilinear interpolation errs by at most (h^2 / 8) |d2u/ds2| per axis; for the
    # components u_i = -U0 A^N x_i r^-(N+1) the second derivatives are bounded by
    # (N + 1)(N + 2) U0 A^N r^-(N+2), so the relative error is below
    # 3 (h^2 / 8) (N + 1)(N + 2) / r^2 (three axes).
    bound = 3 * H ** 2 / 8 * (N + 1) * (N + 2) / far.r_um ** 2
    rel = np.abs(far.u_um / truth(far.r_um) - 1)
    assert np.all(rel <= bound), (rel / bound).max()
    slope = np.polyfit(np.log(far.r_um), np.log(far.u_um), 1)[0]
    assert slope == pytest.approx(-N, abs=0.01)  # the per-point bound above, integrated


def test_step_and_radii():
    f = contracting_field()
    paths = make_paths(f, CENTRE, PathSpec(directions=[[1, 0, 0]], length_um=60, step_um=2.5,
                                           start_um=10))
    np.testing.assert_allclose(paths.r_um, 10 + 2.5 * np.arange(21))
    # Default step: the grid spacing; default start: one step, or the body's radius.
    assert make_paths(f, CENTRE, PathSpec(directions=[[0, 1, 0]], length_um=40)).r_um[0] == H
    body = CellBody(centre_um=CENTRE, radius_um=12.0, mask=None, method="mask")
    assert make_paths(f, body, PathSpec(directions=[[0, 1, 0]], length_um=40)).r_um[0] == 12.0


def test_averaging_lowers_scatter():
    sd = 0.03
    fields = [contracting_field(noise=sd, seed=s) for s in range(4)]
    prof = radial_profile(fields, CENTRE, PathSpec(n_paths=3, length_um=70.0, start_um=20.0))
    true = truth(prof.paths.r_um)
    single = prof.samples[0, 0] - true
    averaged = prof.table.u_um.to_numpy() - true
    rms_single = np.sqrt(np.mean(single ** 2))
    rms_avg = np.sqrt(np.mean(averaged ** 2))
    # 12 samples per radius whose noise is independent across fields and nearly so across
    # paths: the RMS should drop by ~sqrt(12) = 3.5; demand at least 2 to allow for the
    # spread of an RMS over ~13 radii.
    assert rms_avg < rms_single / 2, (rms_single, rms_avg)
    assert (prof.table.n_samples == 12).all()
    # u_sd is the sample scatter. Trilinear interpolation of white noise at a random
    # position has variance sd^2 * E[t^2 + (1 - t)^2]^3 = sd^2 (2/3)^3 (t uniform per axis).
    assert np.median(prof.table.u_sd) == pytest.approx(sd * (2 / 3) ** 1.5, rel=0.25)


def test_times_select_and_validate():
    fields = [contracting_field(u0=k) for k in (1.0, 2.0, 3.0)]
    prof = radial_profile(fields, CENTRE, PathSpec(directions=[[0, 0, 1]], length_um=60,
                                                   times=[3], start_um=40))
    np.testing.assert_allclose(prof.table.u_um, truth(prof.table.r_um, u0=3.0), rtol=2e-3)
    both = radial_profile(fields, CENTRE, PathSpec(directions=[[0, 0, 1]], length_um=60,
                                                   times=[1, 3], start_um=40))
    np.testing.assert_allclose(both.table.u_um, truth(both.table.r_um, u0=2.0), rtol=2e-3)
    with pytest.raises(InputError, match="out of range"):
        radial_profile(fields, CENTRE, PathSpec(times=[4]))
    with pytest.raises(InputError, match="0 is the reference"):
        PathSpec(times=[0])
    with pytest.raises(InputError, match="repeat"):
        PathSpec(times=[1, 1])


def test_paths_leaving_grid_error_or_truncate():
    f = contracting_field()  # x spans 0..200 µm, centre at x = 100
    with pytest.raises(InputError, match=r"leaves the displacement grid at r = 100\.0"):
        make_paths(f, CENTRE, PathSpec(directions=[[0, 0, 1]], length_um=120))
    p = make_paths(f, CENTRE, PathSpec(directions=[[0, 0, 1], [0, 1, 0]], length_um=120,
                                       truncate=True))
    np.testing.assert_allclose(p.lengths_um, [100.0, 100.0])
    prof = radial_profile(f, CENTRE, paths=p)
    assert prof.table.r_um.max() == pytest.approx(100.0)
    assert np.all(np.isnan(prof.samples[0, 0, p.r_um > 100.0]))


def test_centre_outside_grid():
    f = contracting_field()
    with pytest.raises(InputError, match="outside the displacement grid"):
        make_paths(f, (80.0, 100.0, 201.0), PathSpec(directions=[[1, 0, 0]], length_um=10))


def test_bad_directions_and_lengths():
    with pytest.raises(InputError, match="zero vector"):
        PathSpec(directions=[[0, 0, 0]])
    with pytest.raises(InputError, match="triples"):
        PathSpec(directions=[[1, 0]])
    with pytest.raises(InputError, match="length"):
        PathSpec(directions=[[1, 0, 0]], length_um=-5)
    with pytest.raises(InputError, match="step"):
        PathSpec(directions=[[1, 0, 0]], length_um=20, step_um=0)


def test_auto_directions_avoid_bad_matrix():
    f = contracting_field()
    # Only the half-space y < centre is valid, and z > centre correlates poorly there.
    z, y, _ = np.meshgrid(*f.grid, indexing="ij")
    f.valid &= y < CENTRE[1]
    f.quality = np.where(z > CENTRE[0], 0.3, 0.95).astype(np.float32)
    d = choose_directions(f, CENTRE, PathSpec(n_paths=3, length_um=60))
    assert np.all(d[:, 1] < -0.2), d      # all point into the valid half
    assert np.all(d[:, 0] < 0.2), d       # and away from the poor-quality half
    cos = d @ d.T
    assert np.all(cos[np.triu_indices(3, 1)] <= np.cos(np.deg2rad(60)) + 1e-9)


def test_auto_directions_avoid_cell_mask():
    f = dataclasses.replace(contracting_field(), voxel_size=(1.0, 1.0, 1.0))
    mask = np.zeros((161, 201, 201), bool)
    # A long protrusion of the cell along +x: paths through it would sample the cell.
    mask[70:91, 90:111, 100:180] = True
    body = CellBody(centre_um=CENTRE, radius_um=A, mask=mask, method="mask")
    d = choose_directions(f, CENTRE, PathSpec(n_paths=3, length_um=60), body=body)
    assert np.all(d[:, 2] < 0.9), d


def test_auto_directions_need_room():
    f = contracting_field()
    with pytest.raises(InputError, match="fit a 170 µm path"):
        choose_directions(f, CENTRE, PathSpec(length_um=170))


def test_fibonacci_directions_cover_sphere():
    d = fibonacci_directions(500)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    # Uniform on the sphere: mean vector ~0, and <d_i^2> = 1/3 per axis.
    np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=0.01)
    np.testing.assert_allclose((d ** 2).mean(axis=0), 1 / 3, atol=0.01)


def test_sample_paths_uses_vector_magnitude():
    f = contracting_field()
    p = make_paths(f, CENTRE, PathSpec(directions=[[0, 0.6, 0.8]], length_um=41, start_um=40))
    # At r = 40 along (0, 0.6, 0.8) the point (80, 124, 132) is a grid point: exact value.
    assert sample_paths(f, p)[0, 0] == pytest.approx(truth(40.0), rel=1e-6)


def test_noise_estimates():
    sd = 0.02
    noisy = contracting_field(noise=sd, seed=5)
    z, y, x = np.meshgrid(*noisy.grid, indexing="ij")
    near = (z - CENTRE[0]) ** 2 + (y - CENTRE[1]) ** 2 + (x - CENTRE[2]) ** 2 < 30.0 ** 2
    # White noise on a smooth field: the second differences see sd; ~1e5 values give a MAD
    # estimate good to ~1%, the field's curvature adds a little on top of it far out.
    est = field_noise(noisy, exclude=near)
    assert est == pytest.approx(sd, rel=0.05)
    # A repeat scan: pure noise about a rigid drift.
    rng = np.random.default_rng(9)
    g = _grid((10, 12, 12))
    u = rng.normal(0.0, sd, (3, 10, 12, 12)) + np.array([0.5, -0.2, 0.1])[:, None, None, None]
    rep = DisplacementField(grid=g, u=u, quality=np.ones((10, 12, 12)),
                            valid=np.ones((10, 12, 12), bool))
    assert field_noise(rep, method="repeat") == pytest.approx(sd, rel=0.05)
    with pytest.raises(InputError, match="method"):
        field_noise(rep, method="guess")


def test_profile_noise():
    prof = radial_profile([contracting_field()] * 4, CENTRE, PathSpec(n_paths=3, length_um=40))
    assert profile_noise(0.06, prof.table) == pytest.approx(0.06 / np.sqrt(12))


def test_paths_read_one_voxel_size_from_the_fields():
    # The paths take the voxel size from the fields, so fields of different ones (time
    # points of different series) cannot be sampled together.
    f = contracting_field()
    coarse = dataclasses.replace(f, voxel_size=(3.0, 1.0, 1.0))
    with pytest.raises(InputError, match="different voxel sizes"):
        make_paths([coarse, f], CENTRE, PathSpec(directions=[[0, 0, 1]], length_um=40))
    with pytest.raises(InputError, match="different voxel sizes"):
        choose_directions([coarse, f], CENTRE, PathSpec(n_paths=3, length_um=60))


def test_auto_directions_prefer_fine_axes():
    f = contracting_field()
    # Uniform matrix: only the voxel anisotropy (z 3x coarser) distinguishes directions.
    # The weight min(vs)/|vs * d| is 1 in the x-y plane and 1/3 along z, so the three
    # picks must lie close to the plane: |d_z| below 0.3 costs at most 20% of the weight.
    d = choose_directions(dataclasses.replace(f, voxel_size=(3.0, 1.0, 1.0)), CENTRE,
                          PathSpec(n_paths=3, length_um=60))
    assert np.all(np.abs(d[:, 0]) < 0.3), d
    d_iso = choose_directions(dataclasses.replace(f, voxel_size=(1, 1, 1)), CENTRE,
                              PathSpec(n_paths=3, length_um=60))
    assert np.abs(d_iso[:, 0]).max() > 0.3  # without anisotropy z is not avoided


def _with_window(field, window_vox, vs=(1.0, 1.0, 1.0)):
    return dataclasses.replace(field, settings=_resolved(field, window_vox, vs))


def _resolved(field, window_vox, vs):
    spacing = [max(1, round(float(g[1] - g[0]) / d)) for g, d in zip(field.grid, vs,
                                                                     strict=True)]
    return ResolvedSettings.from_record({"window": list(window_vox), "spacing": spacing,
                                         "voxel_size": list(vs)})


def test_default_start_clears_the_cell_by_half_a_window():
    # Window 16 µm, grid 4 µm: a sample's value depends on the image within 8 + 4 = 12 µm
    # per axis. Along +x from a sphere of radius 10 µm the box clears it from r = 22 µm.
    f = _with_window(contracting_field(), (16, 16, 16))
    body = CellBody(centre_um=CENTRE, radius_um=A, mask=None, method="mask")
    p = make_paths(f, body, PathSpec(directions=[[0, 0, 1]], length_um=60, step_um=1.0))
    assert p.r_um[0] == pytest.approx(22.0, abs=0.25 + 1e-9)
    assert p.clear.all()
    # Along a diagonal in the x-y plane the box's corner leads: |p - c| per axis is r/sqrt2,
    # the gap sqrt(2) (r/sqrt2 - 12) reaches 10 at r = 12 sqrt2 + 10 = 26.97 µm.
    p = make_paths(f, body, PathSpec(directions=[[0, 1, 1]], length_um=60, step_um=1.0))
    assert p.r_um[0] == pytest.approx(26.97, abs=0.26)
    # A start given inside that region is kept, and the table says where it is not valid.
    prof = radial_profile(f, body, PathSpec(directions=[[0, 0, 1]], length_um=60,
                                            start_um=12.0, step_um=2.0))
    t = prof.table
    assert list(t.model_valid) == list(t.r_um >= 22.0 - 1e-9)


def test_default_start_from_a_mask():
    f = _with_window(contracting_field(), (8, 8, 8))
    mask = np.zeros((161, 201, 201), bool)
    zz, yy, xx = np.ogrid[:161, :201, :201]
    mask[(zz - 80) ** 2 + (yy - 100) ** 2 + (xx - 100) ** 2 <= A ** 2] = True
    body = CellBody(centre_um=CENTRE, radius_um=A, mask=mask, method="mask")
    # Box half-edge 4 + 4 = 8 µm; the mask's last voxel along +x is at 110 µm.
    p = make_paths(f, body, PathSpec(directions=[[0, 0, 1]], length_um=60, step_um=1.0))
    assert p.r_um[0] == pytest.approx(19.0, abs=0.26)


def test_default_length_runs_to_the_grid_edge():
    f = contracting_field()  # x spans 0..200 µm, y 0..200, centre at 100
    p = make_paths(f, CENTRE, PathSpec(directions=[[0, 0, 1], [0, 1, 0]], start_um=10.0))
    np.testing.assert_allclose(p.lengths_um, [100.0, 100.0])
    assert p.r_um[-1] == pytest.approx(98.0)    # 10 + 4 k, the last within 100 µm


def test_units_are_time_averaged_paths():
    fields = [contracting_field(u0=k) for k in (1.0, 3.0)]
    prof = radial_profile(fields, CENTRE, PathSpec(directions=[[0, 0, 1], [0, 1, 0]],
                                                   length_um=60, start_um=20))
    units = prof.units()
    assert sorted(units.unit.unique()) == [0, 1]
    one = units[units.unit == 0]
    np.testing.assert_allclose(one.u_um, truth(one.r_um, u0=2.0), rtol=2e-3)
    # The table is the mean over units wherever every path has a sample.
    mean = units.groupby("r_um").u_um.mean().to_numpy()
    np.testing.assert_allclose(mean, prof.table.u_um, rtol=1e-12)


def test_roughness_noise_leaves_out_the_cell():
    sd = 0.02
    fields = [contracting_field(noise=sd, seed=s) for s in (1, 2, 3)]
    assert roughness_noise(fields, [CENTRE], [30.0]) == pytest.approx(sd, rel=0.05)


def test_predicted_noise_is_the_median_sd_away_from_the_cells():
    # Predicted SDs of 0.01 µm everywhere but 0.5 µm inside 30 µm of the cell, and an
    # invalid point with a huge SD: the near field and the invalid point are left out.
    fields = []
    for k, sd in enumerate((0.01, 0.02, 0.03)):
        f = contracting_field()
        z, y, x = np.meshgrid(*f.grid, indexing="ij")
        r = np.sqrt((z - CENTRE[0]) ** 2 + (y - CENTRE[1]) ** 2 + (x - CENTRE[2]) ** 2)
        values = np.where(r < 30.0, 0.5, sd)
        valid = f.valid.copy()
        valid.flat[k] = False
        values.flat[k] = 100.0
        fields.append(dataclasses.replace(
            f, valid=valid, sd=np.broadcast_to(values, (3, *values.shape)).astype(np.float32)))
    assert predicted_noise(fields, [CENTRE], [30.0]) == pytest.approx(0.02, rel=1e-6)
    with pytest.raises(InputError, match="no predicted SD"):
        predicted_noise([contracting_field()], [CENTRE], [30.0])


def test_signal_reach():
    import pandas as pd

    t = pd.DataFrame({"r_um": [10.0, 20.0, 30.0, 40.0], "u_um": [1.0, 0.5, 0.09, 0.2]})
    assert signal_reach(t, 0.02, snr=5.0) == 20.0      # 0.09 < 0.1 ends the profile
    assert signal_reach(t, 0.001) == float("inf")


def test_a_field_that_does_not_point_at_the_centre_is_not_valid():
    # A uniform translation along x, sampled along y and z: no radial component at all.
    g = _grid()
    shape = tuple(len(a) for a in g)
    u = np.zeros((3, *shape))
    u[2] = 0.3
    f = DisplacementField(grid=g, u=u, quality=np.full(shape, 0.9), valid=np.ones(shape, bool))
    prof = radial_profile(f, CENTRE, PathSpec(directions=[[0, 1, 0], [1, 0, 0]],
                                              length_um=40, start_um=8))
    # The profile is the displacement along the paths: none. |u| is 0.3 everywhere.
    np.testing.assert_allclose(prof.table.u_um, 0.0, atol=1e-12)
    np.testing.assert_allclose(prof.table.radial_fraction, 0.0, atol=1e-12)
    assert not prof.table.model_valid.any()


def test_path_scales_balance_paths_that_reach_different_radii():
    # Three paths with amplitudes 1.4, 1.0 and 0.6 of one power law, reaching different
    # radii (NaN beyond / before), two time points. Averaged as measured, the near end is
    # the mean of all three and the far end only the strong path's: a tilt that reads as a
    # lower n. With the factors divided out the profile is mean(c) r^-n exactly.
    r = np.linspace(10.0, 60.0, 11)
    c = np.array([1.4, 1.0, 0.6])
    samples = np.broadcast_to(c[None, :, None] * r[None, None, :] ** -N, (2, 3, 11)).copy()
    samples[:, 1, 8:] = np.nan
    samples[:, 2, 5:] = np.nan
    samples[:, 0, :2] = np.nan
    np.testing.assert_allclose(path_scales(samples), c / c.mean(), rtol=1e-8)
    even = np.nanmean(balanced(samples), axis=(0, 1))
    np.testing.assert_allclose(even, c.mean() * r ** -N, rtol=1e-8)
    # Where every path reaches, nothing changes (radii 2-4 here).
    np.testing.assert_allclose(balanced(samples)[:, :, 2:5], samples[:, :, 2:5], rtol=1e-12)
    raw_slope = np.polyfit(np.log(r), np.log(np.nanmean(samples, axis=(0, 1))), 1)[0]
    assert raw_slope > -N + 0.1                      # what the balancing removes
    # Degenerate inputs: one path, or none, keep factors of 1.
    np.testing.assert_array_equal(path_scales(samples[:, :1]), [1.0])
    np.testing.assert_array_equal(path_scales(np.full((1, 2, 3), np.nan)), [1.0, 1.0])


def test_profile_of_an_anisotropic_field_keeps_its_power():
    # u = -U0 g(d) (A/r)^N r_hat with g = 1 + 0.4 d_x: amplitudes differ by direction, and
    # the centre sits off the grid's middle in x, so the +x path runs 2.3 times as far as
    # the -x one. The averaged profile must keep the slope -N (interpolation error only).
    centre = np.array([80.0, 100.0, 60.0])
    g = _grid()
    z, y, x = np.meshgrid(*g, indexing="ij")
    d = np.stack([z - centre[0], y - centre[1], x - centre[2]])
    r = np.sqrt((d ** 2).sum(0))
    valid = r >= A
    rs = np.where(valid, r, 1.0)
    u = -U0 * (1.0 + 0.4 * d[2] / rs) * (A / rs) ** N * d / rs
    fld = DisplacementField(grid=g, u=np.where(valid, u, np.nan),
                            quality=np.where(valid, 0.9, np.nan), valid=valid)
    prof = radial_profile(fld, centre, PathSpec(directions=[[0, 0, 1], [0, 0, -1], [0, 1, 0]],
                                                start_um=20.0))
    t = prof.table[prof.table.n_samples > 0]
    slope = np.polyfit(np.log(t.r_um), np.log(t.u_um), 1)[0]
    assert slope == pytest.approx(-N, abs=0.01)
    np.testing.assert_allclose(path_scales(prof.samples), np.array([1.4, 0.6, 1.0]),  # mean 1
                               rtol=0.01)


@pytest.mark.parametrize("window", [(8, 29, 29), (6, 21, 21), (4, 14, 14)])
def test_room_for_paths_counts_what_path_placement_finds(window):
    # A 6 µm cell in a 60 x 90 x 90 µm volume of 2.5 x 0.7 x 0.7 µm voxels: the larger
    # windows start the paths so far out that none reaches twice its start in the grid.
    from dvcpipe.dvc.grid import make_grid

    shape, vs = (24, 128, 128), np.array([2.5, 0.7, 0.7])
    spacing = tuple(max(1, round(w / 2)) for w in window)
    centre = (np.array(shape) - 1) / 2 * vs + [1.0, -3.0, 2.0]
    zz, yy, xx = np.meshgrid(*[np.arange(n) * d for n, d in zip(shape, vs, strict=True)],
                             indexing="ij")
    mask = (zz - centre[0]) ** 2 + (yy - centre[1]) ** 2 + (xx - centre[2]) ** 2 <= 36.0
    body = CellBody(centre_um=centre, radius_um=6.0, mask=mask, method="mask")
    room = room_for_paths(body, ResolvedSettings.from_record(
        {"window": window, "spacing": spacing, "voxel_size": vs}), volume_shape=shape)
    grid = make_grid(shape, window, spacing)
    g = [c * d for c, d in zip(grid.centres, vs, strict=True)]
    n = tuple(len(c) for c in g)
    f = _with_window(DisplacementField(grid=g, u=np.zeros((3, *n)), quality=np.full(n, 0.9),
                                       valid=np.ones(n, bool)), window, tuple(vs))
    # The placement of the decay step: more paths than there is room for is refused with
    # the same count; as many as there is room for are placed.
    with pytest.raises(InputError, match=rf"only {room} of 256 directions reach twice"):
        choose_directions(f, centre, PathSpec(n_paths=room + 1), body=body)
    if room:
        dirs = choose_directions(f, centre, PathSpec(n_paths=min(room, 8)), body=body)
        assert len(dirs) == min(room, 8)
    assert (room == 0) == (window[0] > 4)
