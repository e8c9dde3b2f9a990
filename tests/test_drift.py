"""Stage drift: a uniform translation estimated with the cells' fields and removed."""

import dataclasses

import numpy as np
import pytest

from dvcpipe.dvc import DisplacementField
from dvcpipe.paths import CellBody
from dvcpipe.workflow.drift import MIN_POINTS, estimate_drift, remove_drift

GRID = [np.arange(0.0, 48.0, 2.0), np.arange(0.0, 80.0, 2.0), np.arange(0.0, 80.0, 2.0)]


def _field(drift, cells, noise=0.0, seed=0):
    """u = drift + sum of -u0 (a/r)^n r_hat over `cells` ((centre, a, u0, n)), + noise."""
    z, y, x = np.meshgrid(*GRID, indexing="ij")
    u = np.zeros((3, *z.shape)) + np.reshape(drift, (3, 1, 1, 1))
    valid = np.ones(z.shape, bool)
    for c, a, u0, n in cells:
        d = np.stack([z - c[0], y - c[1], x - c[2]])
        r = np.maximum(np.sqrt((d ** 2).sum(0)), 1e-9)
        u -= u0 * (a / r) ** n * d / r
        valid &= r >= a
    u += np.random.default_rng(seed).normal(0.0, noise, u.shape)
    return DisplacementField(grid=GRID, u=np.where(valid, u, np.nan),
                             quality=np.full(z.shape, 0.9), valid=valid)


def _body(c, a):
    return CellBody(centre_um=np.asarray(c, float), radius_um=a, mask=None, method="mask")


@pytest.mark.parametrize("drift", [(0.0, 0.0, 0.0), (0.3, -0.8, 0.5), (0.02, 0.0, -0.01)])
def test_known_drift_is_recovered(drift):
    cell = ((23.0, 41.0, 37.0), 5.0, 0.8, 0.7)       # off the grid's centre
    f = _field(drift, [cell], noise=0.01)
    d = estimate_drift(f, [_body(*cell[:2])])
    err = np.asarray(d.shift_um) - drift
    # White noise of 0.01 µm over ~7000 points: the error is about 0.0003 µm, and the
    # standard error (scaled for correlated points, which these are not) covers it.
    assert np.all(np.abs(err) < 3.0 * np.asarray(d.se_um))
    assert np.all(np.abs(err) < 0.002)
    assert d.powers[0] == pytest.approx(0.7, abs=0.03)
    assert d.points > MIN_POINTS


def test_two_cells_and_the_removed_field():
    cells = [((20.0, 25.0, 30.0), 4.0, 0.5, 0.5), ((28.0, 55.0, 50.0), 5.0, 1.0, 0.5)]
    f = _field((0.1, 0.2, -0.3), cells, noise=0.005)
    before = f.u.copy()
    [g], [d] = remove_drift([f], [_body(*c[:2]) for c in cells])
    np.testing.assert_allclose(d.shift_um, (0.1, 0.2, -0.3), atol=0.002)
    np.testing.assert_array_equal(f.u, before)        # the input is not modified
    truth = _field((0.0, 0.0, 0.0), cells, noise=0.005)
    ok = f.valid
    assert np.max(np.abs(g.u[:, ok] - truth.u[:, ok])) < 0.003
    assert g.info["drift_um"] == list(d.shift_um)


def test_too_few_points_leave_the_field_as_measured():
    f = _field((0.5, 0.0, 0.0), [((23.0, 39.0, 39.0), 5.0, 0.8, 0.5)])
    f = dataclasses.replace(f, valid=np.zeros_like(f.valid))
    [g], [d] = remove_drift([f], [_body((23.0, 39.0, 39.0), 5.0)])
    assert d.shift_um == (0.0, 0.0, 0.0) and np.isnan(d.se_um).all() and d.points == 0
    np.testing.assert_array_equal(np.isnan(g.u), np.isnan(f.u))


def test_without_neighbours_leaves_one_cells_field():
    # Two cells of different powers: each cell's field alone comes back, the other cell's
    # near field is left out, and scaling the removed field by s leaves (1 - s) of it.
    from dvcpipe.workflow.drift import without_neighbours

    cells = [((20.0, 25.0, 30.0), 4.0, 0.5, 0.5), ((28.0, 55.0, 50.0), 5.0, 1.0, 1.0)]
    bodies = [_body(*c[:2]) for c in cells]
    f = _field((0.0, 0.0, 0.0), cells)
    d = estimate_drift(f, bodies)
    assert len(d.amplitudes) == 2
    z, y, x = np.meshgrid(*GRID, indexing="ij")
    for keep in (0, 1):
        other = cells[1 - keep]
        alone = _field((0.0, 0.0, 0.0), [cells[keep]])
        g = without_neighbours(f, bodies, d, keep)
        r_other = np.sqrt((z - other[0][0]) ** 2 + (y - other[0][1]) ** 2
                          + (x - other[0][2]) ** 2)
        assert not g.valid[r_other < 2 * other[1]].any()
        ok = g.valid
        assert ok.sum() > 0.7 * ok.size
        # Noise-free fields of the model's form: the fit is exact to its solver.
        assert np.max(np.abs(g.u[:, ok] - alone.u[:, ok])) < 1e-4
        half = without_neighbours(f, bodies, d, keep, scale=0.5)
        np.testing.assert_allclose(half.u[:, ok] - g.u[:, ok],
                                   0.5 * (f.u[:, ok] - alone.u[:, ok]), atol=1e-4)
    with pytest.raises(ValueError, match="cell fields"):
        without_neighbours(f, bodies[:1], d, 0)
