"""Paths clear of other cells, starts where the windows overlap the cell, and u(r) averaged
equally over paths that miss time points (issue 24, parts A-C)."""

import warnings

import numpy as np
import pytest

from dvcpipe.dvc import DisplacementField, ResolvedSettings
from dvcpipe.errors import InputError
from dvcpipe.fit import FitOptions, fit_cells
from dvcpipe.paths import (
    CellBody,
    PathSpec,
    RadialPaths,
    RadialProfile,
    body_radius_um,
    choose_directions,
    make_paths,
    near_other_cells,
    radial_profile,
)
from dvcpipe.paths.sample import _table
from dvcpipe.workflow.profiles import paths_record, sample_cells, with_voxel_size

H = 4.0                          # grid spacing, µm
SHAPE = (31, 41, 41)             # 120 x 160 x 160 µm
CENTRE = np.array([60.0, 80.0, 80.0])
R_CELL = 6.0                     # µm
WINDOW = 8.0                     # µm, the correlation window's edge (isotropic here)


def _body(centre, radius=R_CELL):
    return CellBody(centre_um=np.asarray(centre, float), radius_um=radius, mask=None,
                    method="coordinates")


def _field(centre=CENTRE, window=WINDOW, invalid=None):
    """u = -(R/r)^2 r_hat about `centre`, valid outside the cell, with a window record."""
    g = [np.arange(n) * H for n in SHAPE]
    z, y, x = np.meshgrid(*g, indexing="ij")
    d = np.stack([z - centre[0], y - centre[1], x - centre[2]])
    r = np.sqrt((d ** 2).sum(0))
    valid = r >= R_CELL
    if invalid is not None:
        valid &= ~invalid
    rs = np.where(r > 0, r, 1.0)
    u = np.where(valid, -(R_CELL / rs) ** 2 * d / rs, np.nan)
    settings = None if window is None else ResolvedSettings.from_record(
        {"window": window, "spacing": H, "voxel_size": (1.0, 1.0, 1.0)})
    return DisplacementField(grid=g, u=u, quality=np.where(valid, 0.9, np.nan), valid=valid,
                             settings=settings)


def _closest(centre, d, s, e, b):
    """Closest approach of the segment c + t d, t in [s, e], to b: by sampling it finely."""
    t = np.linspace(s, e, 20001)
    pts = np.asarray(centre)[None, :] + t[:, None] * np.asarray(d)[None, :]
    return float(np.min(np.linalg.norm(pts - np.asarray(b)[None, :], axis=1)))


# --- A: the exclusion rule -------------------------------------------------------------

def test_near_other_cells_geometry_by_hand():
    # Path along +x from the origin, sampled from 10 to 50 µm; window 4 µm.
    c, d = np.zeros(3), np.array([[0.0, 0.0, 1.0]])
    s, e = np.array([10.0]), np.array([50.0])
    bodies = [
        _body((0, 12, 30), 3.0),   # beside the path, 12 µm off; limit 2*3 + 4 = 10: clear
        _body((0, 9, 30), 3.0),    # 9 µm off: near
        _body((0, 0, 60), 1.0),    # beyond the end, 10 µm from it; limit 6: clear
        _body((0, 0, 5), 1.0),     # behind the start, 5 µm from it; limit 6: near
        _body((0, 3, -20), 1.0),   # behind the centre: 30.15 µm from the start: clear
    ]
    near, notes = near_other_cells(c, d, s, e, bodies, 4.0)
    assert near.tolist() == [[False, True, False, True, False]]
    assert notes == []
    # The same verdicts from the sampled segment: closest < 2 R + window.
    for j, b in enumerate(bodies):
        dist = _closest(c, d[0], 10.0, 50.0, b.centre_um)
        assert near[0, j] == (dist < 2 * b.radius_um + 4.0)


def test_body_radius_from_mask_or_none():
    mask = np.zeros((9, 9, 9), bool)
    mask[2:7, 2:7, 2:7] = True                     # 125 voxels of 1 µm^3
    body = CellBody(centre_um=np.full(3, 4.0), radius_um=None, mask=mask, method="mask")
    # (3 * 125 / (4 pi))^(1/3) = 29.842^(1/3) = 3.1018 µm
    assert body_radius_um(body, (1.0, 1.0, 1.0)) == pytest.approx(3.1018, abs=1e-4)
    # 0.5 µm voxels: V = 125 / 8 µm^3, the radius halves.
    assert body_radius_um(body, (0.5, 0.5, 0.5)) == pytest.approx(3.1018 / 2, abs=1e-4)
    bare = CellBody(centre_um=np.zeros(3), radius_um=None, mask=None, method="coordinates")
    assert body_radius_um(bare) is None
    near, notes = near_other_cells(np.zeros(3), [[0, 0, 1]], [0.0], [10.0], [bare], 4.0)
    assert not near.any() and "no radius or mask" in notes[0]


def _first_chosen(field, spec):
    return choose_directions(field, CENTRE, spec, body=_body(CENTRE))


def test_auto_directions_keep_clear_of_a_neighbour():
    f = _field()
    spec = PathSpec(n_paths=8)
    free = _first_chosen(f, spec)
    # A neighbour of radius 5 µm 30 µm out along the best free direction: that path runs
    # through it. Limit 2 * 5 + 8 = 18 µm from its centre.
    other = _body(CENTRE + 30.0 * free[0], 5.0)
    p = make_paths(f, _body(CENTRE), spec, avoid=[other])
    assert len(p.directions) == 8 and p.notes == ()
    starts = p.starts_um
    for d, s, e in zip(p.directions, starts, p.lengths_um, strict=True):
        assert _closest(CENTRE, d, s, e, other.centre_um) >= 18.0 - 1e-3
    # Without `avoid` the first path passes through the neighbour's centre.
    p0 = make_paths(f, _body(CENTRE), spec)
    assert _closest(CENTRE, p0.directions[0], p0.starts_um[0], p0.lengths_um[0],
                    other.centre_um) < 1.0


def test_fewer_paths_when_neighbours_leave_too_few_and_none_raises():
    f = _field()
    # Six cells 40 µm out along the +-z, +-y, +-x axes. A path at angle theta from an axis
    # comes within 40 sin(theta) of that cell, so it is excluded when 40 sin(theta) <
    # 2 R + 8. R = 11 µm: theta < asin(0.75) = 48.6 deg around every axis, leaving only
    # small regions around the 8 cube diagonals (54.7 deg from the axes).
    out = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
    crowd = [_body(CENTRE + 40.0 * np.array(v, float), 11.0) for v in out]
    with pytest.warns(UserWarning, match="instead of 32"):
        p = make_paths(f, _body(CENTRE), PathSpec(n_paths=32),
                       avoid=crowd)
    assert 0 < len(p.directions) < 32
    assert "instead of 32" in p.notes[0]
    for d, s, e in zip(p.directions, p.starts_um, p.lengths_um, strict=True):
        # More than 48.6 deg from every axis: |d_i| < cos(48.6 deg) = sqrt(1 - 0.75^2).
        assert np.all(np.abs(d) < np.sqrt(1 - 0.75 ** 2))
        for b in crowd:
            assert _closest(CENTRE, d, s, e, b.centre_um) >= 30.0 - 1e-3
    # R = 12 µm: theta < asin(0.8) = 53.1 deg; what is left near the diagonals does not
    # cross valid matrix far enough (twice the start): none left, the error names them.
    crowd = [_body(c.centre_um, 12.0) for c in crowd]
    with pytest.raises(InputError, match=r"another cell \(at \(100\.0, 80\.0, 80\.0\) µm, "
                                         r"\(20\.0, 80\.0, 80\.0\) µm"):
        make_paths(f, _body(CENTRE), PathSpec(n_paths=8), avoid=crowd)
    # A neighbour 10 µm away with a radius of 20 µm: every path passes within 48 µm.
    wall = _body(CENTRE + np.array([0.0, 0.0, 10.0]), 20.0)
    with pytest.raises(InputError, match=r"at \(60\.0, 80\.0, 90\.0\) µm"):
        make_paths(f, _body(CENTRE), PathSpec(n_paths=8),
                   avoid=[wall])


def test_given_directions_are_kept_with_a_warning():
    f = _field()
    other = _body(CENTRE + np.array([0.0, 0.0, 40.0]), 5.0)
    spec = PathSpec(directions=[[0, 0, 1], [0, 1, 0]])
    with pytest.warns(UserWarning, match=r"given path 1 .*\(at \(60\.0, 80\.0, 120\.0\) µm"):
        p = make_paths(f, _body(CENTRE), spec, avoid=[other])
    assert len(p.directions) == 2
    assert len(p.notes) == 1 and p.notes[0].startswith("given path 1 ")


def test_sample_cells_each_cell_avoids_the_others():
    # Two analysed cells 50 µm apart along x and one unanalysed body 40 µm along -y of the
    # first; each cell's paths keep 2 R + 8 µm from the others' centres.
    a, b = CENTRE + np.array([0, 0, -25.0]), CENTRE + np.array([0, 0, 25.0])
    extra = _body(a + np.array([0, -40.0, 0]), 4.0)
    fields = [_field(centre=a)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")            # no given directions: nothing to warn
        cells = sample_cells(fields, [_body(a), _body(b)], ["a", "b"], PathSpec(n_paths=6),
                             others=[extra])
    for cp, others in ((cells[0], [_body(b), extra]), (cells[1], [_body(a), extra])):
        paths = cp.profile.paths
        assert len(paths.directions) == 6
        for d, s, e in zip(paths.directions, paths.starts_um, paths.lengths_um, strict=True):
            for o in others:
                assert _closest(cp.body.centre_um, d, s, e, o.centre_um) >= \
                    2 * o.radius_um + WINDOW - 1e-3
    assert paths_record(cells)["a"]["notes"] == []


# --- B: where the paths start ------------------------------------------------------------

def test_start_of_a_radius_only_cell_clears_it_by_the_window():
    # Radius 6 µm, window 8 µm, grid 4 µm: a sample depends on the image within
    # 4 + 4 = 8 µm per axis, so along +x the box clears the sphere from 6 + 8 = 14 µm, and
    # along the (1, 1, 1) diagonal from 6 + 8 sqrt(3) = 19.86 µm (on a 1 µm search: 20).
    f = _field()
    p = make_paths(f, _body(CENTRE), PathSpec(directions=[[0, 0, 1], [1, 1, 1]]))
    np.testing.assert_allclose(p.starts_um, [14.0, 20.0])
    assert p.notes == ()


def test_a_given_start_inside_the_overlap_warns():
    f = _field()
    spec = PathSpec(directions=[[0, 0, 1], [1, 1, 1]], start_um=1.5 * R_CELL)
    with pytest.warns(UserWarning, match=r"overlap the cell on 2 of 2 paths .* from 14\.0 "
                                         r"to 20\.0 µm"):
        p = make_paths(f, _body(CENTRE), spec)
    assert p.r_um[0] == 9.0 and len(p.notes) == 1
    # A given start beyond the overlap says nothing.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p = make_paths(f, _body(CENTRE), PathSpec(directions=[[0, 0, 1]], start_um=15.0))
    assert p.notes == ()


def test_a_given_start_inside_the_overlap_of_a_masked_cell_warns():
    # A ball of radius 6 voxels (1 µm) at the centre: its last voxel along +x is at
    # x = 86 µm; the box reaches 8 voxels, so the grown mask ends at 94 µm and the path
    # along +x (sampled at the nearest voxel) clears it beyond r = 14.5 µm: 15 µm on the
    # 1 µm search.
    f = _field()
    zz, yy, xx = np.ogrid[:121, :161, :161]
    mask = (zz - 60) ** 2 + (yy - 80) ** 2 + (xx - 80) ** 2 <= R_CELL ** 2
    body = CellBody(centre_um=CENTRE, radius_um=R_CELL, mask=mask, method="mask")
    with pytest.warns(UserWarning, match=r"on 1 of 1 paths \(they clear it from 15\.0 µm\)"):
        make_paths(f, body, PathSpec(directions=[[0, 0, 1]], start_um=9.0))


def test_automatic_start_without_a_window_record_is_noted():
    f = _field(window=None)
    p = make_paths(f, _body(CENTRE), PathSpec(directions=[[0, 0, 1]]))
    assert p.r_um[0] == R_CELL
    assert "record no correlation window" in p.notes[0]


# --- C: the table's u is the mean of the resampling units --------------------------------

def test_table_mean_weighs_paths_equally_when_a_path_misses_time_points():
    # Two paths, two radii, two time points; path 2 has no sample at the second time.
    # Per path over time: path 1 (1 + 3) / 2 = 2 and (0.5 + 1.5) / 2 = 1, path 2 5 and 2.5.
    # The table's u is their mean, 3.5 and 1.75 (the pooled mean of the three samples,
    # 3 and 1.5, is not the mean of the units, which the fit's check refused). Both paths
    # have a sample at both radii, so the balancing changes nothing.
    samples = np.array([[[1.0, 0.5], [5.0, 2.5]],
                        [[3.0, 1.5], [np.nan, np.nan]]])
    paths = RadialPaths(centre_um=np.zeros(3), directions=np.eye(3)[:2],
                        r_um=np.array([10.0, 20.0]), lengths_um=np.array([20.0, 20.0]))
    t = _table(samples, paths, "1")
    np.testing.assert_allclose(t.u_um, [3.5, 1.75], rtol=1e-12)
    np.testing.assert_array_equal(t.n_samples, [3, 3])
    np.testing.assert_allclose(t.u_sd, [2.0, 1.0], rtol=1e-12)   # SD of (1, 3, 5), ddof 1
    # The units are the per-path means, unscaled (before the fix the balancing divided
    # them by the count-weighted factor 6/7 and they averaged 4.083, 2.042).
    units = RadialProfile(table=t, paths=paths, samples=samples, times=(1, 2)).units()
    np.testing.assert_allclose(units.u_um, [2.0, 1.0, 5.0, 2.5], rtol=1e-12)
    np.testing.assert_allclose(units.groupby("r_um").u_um.mean(), t.u_um, rtol=1e-12)


def test_profile_with_time_varying_invalid_points_passes_the_fit_check():
    # The refusal of issue 24: grid points invalid at some time points only (here a shell
    # 16-24 µm out, on the +x side of a plane that moves with the time point), so that
    # paths miss samples at some times. The fit checks u_um against the units' NaN-mean.
    rng = np.random.default_rng(0)
    g = [np.arange(n) * H for n in SHAPE]
    z, y, x = np.meshgrid(*g, indexing="ij")
    r = np.sqrt((z - CENTRE[0]) ** 2 + (y - CENTRE[1]) ** 2 + (x - CENTRE[2]) ** 2)
    fields = [_field(invalid=(np.abs(r - 20.0) < 4.0) & (rng.random(r.shape) < 0.9)
                     & (x > CENTRE[2] + 8.0 * k)) for k in range(3)]
    cp = sample_cells(fields, [_body(CENTRE)], ["1"], PathSpec())[0]
    units = cp.units()
    assert (cp.profile.samples.shape[0] * len(cp.profile.paths.directions)
            * len(cp.table) > cp.table.n_samples.sum())      # some samples are missing
    mean = units.groupby("r_um").u_um.mean()
    np.testing.assert_allclose(cp.table.set_index("r_um").u_um.loc[mean.index], mean,
                               rtol=1e-12)
    fit = fit_cells(cp.table, FitOptions(n_boot=20), samples=units).fits.iloc[0]
    # The field is (R/r)^2 exactly; interpolation on a 4 µm grid of this steep field
    # costs a few hundredths of n.
    assert fit["n"] == pytest.approx(2.0, abs=0.05)


def test_radial_profile_passes_avoid_through():
    f = _field()
    other = _body(CENTRE + np.array([0.0, 0.0, 40.0]), 5.0)
    prof = radial_profile(f, _body(CENTRE), PathSpec(n_paths=6),
                          avoid=[other])
    for d, s, e in zip(prof.paths.directions, prof.paths.starts_um, prof.paths.lengths_um,
                       strict=True):
        assert _closest(CENTRE, d, s, e, other.centre_um) >= 18.0 - 1e-3


def test_fields_are_given_the_stacks_voxel_size_once():
    # A field without a voxel size (a store that did not record it) is given the stacks';
    # one that carries another (an override of a store's) is refused, not silently chosen.
    bare = _field(window=None)
    given = with_voxel_size([bare], (2.0, 1.0, 1.0))[0]
    assert given.voxel_size == (2.0, 1.0, 1.0) and bare.voxel_size is None
    own = _field()
    assert with_voxel_size([own], (1, 1, 1))[0] is own
    with pytest.raises(InputError, match=r"field 1 was measured with voxel size"):
        with_voxel_size([own], (2.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="differs from the settings"):
        DisplacementField(grid=own.grid, u=own.u, quality=own.quality, valid=own.valid,
                          voxel_size=(2.0, 1.0, 1.0), settings=own.settings)
