"""The transfer calibration: a known field moved into the images, what comes back, the fix.

The images are rendered (`dvcpipe.synthetic`) with a known contracting-cell field; the
expected u(r) is that formula, evaluated independently of the correlation and the paths.
"""

import numpy as np
import pytest
from scipy import optimize

from dvcpipe import synthetic
from dvcpipe.dvc import Settings, correlate
from dvcpipe.dvc.warp import prefilter
from dvcpipe.errors import InputError
from dvcpipe.paths import CellBody, PathSpec
from dvcpipe.pipelines.experiment import TransferConfig
from dvcpipe.workflow import rescaled, sample_cells
from dvcpipe.workflow.transfer import (
    CellModel,
    _half_way_source,
    calibrate,
    calibration_pair,
    model_displacement,
    move_volume,
)

SHAPE, VS = (24, 72, 72), (1.0, 1.0, 1.0)
CENTRE = tuple((s - 1) / 2 for s in SHAPE)
A_CELL, U0, N = 6.0, 1.2, 0.5
DIRECTIONS = [(0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1),
              (0, 0.7071, 0.7071), (0, -0.7071, 0.7071), (0, 0.7071, -0.7071),
              (0, -0.7071, -0.7071)]


def _smooth(z, y, x):
    """A smooth analytic volume (period 18 voxels), for exact moved values."""
    k = 2 * np.pi / 18.0
    return np.sin(k * y) * np.cos(k * x) + 0.5 * np.sin(k * z + 0.3)


def test_model_field_is_the_formula():
    m = CellModel(CENTRE, A_CELL, U0 * A_CELL ** N, N, -1.0)
    pts = np.array([[CENTRE[0], CENTRE[1] + 18.0, CENTRE[2]],
                    [CENTRE[0], CENTRE[1], CENTRE[2] - 3.0]]).T
    u = model_displacement([m], pts)
    # Outside: -u0 (a/r)^n along +y at r = 18; inside: -u0 r/a pointing at the centre.
    np.testing.assert_allclose(u[:, 0], [0.0, -U0 * (A_CELL / 18.0) ** N, 0.0], rtol=1e-12)
    np.testing.assert_allclose(u[:, 1], [0.0, 0.0, U0 * 3.0 / A_CELL], rtol=1e-12)


def test_move_volume_places_content_at_the_displaced_position():
    # A smooth volume moved by the model: content of X must sit at X + u(X). For sample
    # voxels x, X is solved independently (scipy root) and the moved value compared with
    # the analytic volume at X; quintic interpolation of this smooth volume is good to 1e-3.
    m = CellModel(CENTRE, A_CELL, U0 * A_CELL ** N, N, -1.0)
    moved, iterations = move_volume(_smooth(*np.indices(SHAPE)).astype(np.float32), [m], VS)
    assert iterations < 50
    rng = np.random.default_rng(0)
    for _ in range(20):
        xv = np.array([rng.integers(4, s - 4) for s in SHAPE], dtype=np.float64)
        X = optimize.fsolve(lambda X, xv=xv: X + model_displacement([m], X[:, None])[:, 0]
                            - xv, xv)
        assert moved[tuple(xv.astype(int))] == pytest.approx(_smooth(*X), abs=2e-3)
    # Coefficients computed once and passed in give the same image.
    vol = _smooth(*np.indices(SHAPE)).astype(np.float32)
    again, _ = move_volume(vol, [m], VS, coefficients=prefilter(vol, 5))
    np.testing.assert_array_equal(again, moved)


def test_calibration_pair_is_displaced_by_the_model_field():
    # First image: content of X at X - u(X)/2; second: at X + u(X)/2; so the pair's
    # displacement at a point x of the first image is u(X) with X - u(X)/2 = x. X is solved
    # independently (scipy root) and both images compared with the analytic volume.
    m = CellModel(CENTRE, A_CELL, U0 * A_CELL ** N, N, -1.0)
    first, second = calibration_pair(_smooth(*np.indices(SHAPE)).astype(np.float32), [m], VS)
    half = [CellModel(m.centre_um, m.radius_um, 0.5 * m.A, m.n, m.sign)]
    rng = np.random.default_rng(1)
    for _ in range(20):
        xv = np.array([rng.integers(4, s - 4) for s in SHAPE], dtype=np.float64)
        X1 = optimize.fsolve(lambda X, xv=xv: X - model_displacement(half, X[:, None])[:, 0]
                             - xv, xv)
        X2 = optimize.fsolve(lambda X, xv=xv: X + model_displacement(half, X[:, None])[:, 0]
                             - xv, xv)
        assert first[tuple(xv.astype(int))] == pytest.approx(_smooth(*X1), abs=2e-3)
        assert second[tuple(xv.astype(int))] == pytest.approx(_smooth(*X2), abs=2e-3)
        np.testing.assert_allclose(_half_way_source([m], xv[:, None])[:, 0], X1, atol=1e-6)


def test_folding_field_is_refused():
    m = CellModel(CENTRE, 2.0, 40.0, 2.0, -1.0)     # |du/dr| >> 1 at the cell surface
    with pytest.raises(InputError, match="folds"):
        move_volume(np.zeros(SHAPE, np.float32), [m], VS)


@pytest.fixture(scope="module")
def measured():
    fib = synthetic.fibre_network(SHAPE, VS, density=0.05, seed=0, exclude=(CENTRE, A_CELL))
    truth = synthetic.contracting_cell(CENTRE, A_CELL, U0, N)
    kw = dict(psf_sigma_um=1.5, photons=200)
    ref = synthetic.render(fib, SHAPE, VS, seed=1, **kw)
    dfm = synthetic.render(fib, SHAPE, VS, seed=2, displacement=truth, **kw)
    zz, yy, xx = np.indices(SHAPE)
    mask = ((zz - CENTRE[0]) ** 2 + (yy - CENTRE[1]) ** 2 + (xx - CENTRE[2]) ** 2
            < A_CELL ** 2)
    settings = Settings.from_preset("balanced", window=12, spacing=6)
    fld = correlate(ref, dfm, voxel_size=VS, settings=settings, mask=mask)
    body = CellBody(np.array(CENTRE), A_CELL, mask, "mask")
    spec = PathSpec(directions=DIRECTIONS, start_um=15.0, length_um=30.0, step_um=3.0)
    prof = sample_cells([fld], [body], ["1"], spec)[0]
    return ref, mask, settings, prof


def _ratio(prof):
    t = prof.table
    return t["r_um"].to_numpy(), t["u_um"].to_numpy() / (U0 * (A_CELL / t["r_um"]) ** N)


def test_calibration_recovers_the_imposed_profile(measured):
    # The true model given (the fit is the pipeline's job): the corrected u(r) is the
    # formula within 2 % from 2.5 cell radii out, where the raw one reads low near the cell.
    ref, mask, settings, prof = measured
    truth = CellModel(CENTRE, A_CELL, U0 * A_CELL ** N, N, -1.0)
    corrected, record = calibrate(
        [prof], ref, lambda profs: {"1": truth}, lambda cp, g: rescaled(cp, g),
        settings=settings, mask=mask, voxel_size=VS, max_rounds=1)
    assert record.rounds == 1
    _, raw = _ratio(prof)
    _, fixed = _ratio(corrected[0])
    assert raw[0] < 0.96                       # the transfer is there to correct
    np.testing.assert_allclose(fixed, 1.0, atol=0.02)


def test_calibration_iterates_to_a_fixed_power(measured):
    # The model from a fit of the profile itself: the rounds stop when n settles, and the
    # settled n is closer to the truth than the raw fit.
    from dvcpipe.fit import FitOptions, fit_cells

    ref, mask, settings, prof = measured

    def models_of(profs):
        fit = fit_cells(profs[0].table, FitOptions(n_boot=10, min_points=3)).fits.iloc[0]
        return {"1": CellModel(CENTRE, A_CELL, float(fit["A"]), float(fit["n"]), -1.0)}

    _, record = calibrate([prof], ref, models_of, lambda cp, g: rescaled(cp, g),
                                  settings=settings, mask=mask, voxel_size=VS,
                                  tolerance=0.01, max_rounds=4)
    assert record.converged and record.rounds <= 4
    n_raw, n_final = record.powers[0]["1"], record.powers[-1]["1"]
    assert abs(n_final - N) < abs(n_raw - N)
    assert abs(n_final - N) < 0.03


def test_transfer_options_are_checked():
    with pytest.raises(InputError, match=r"transfer\.tolerance"):
        TransferConfig(tolerance=0.0)
    with pytest.raises(InputError, match=r"transfer\.max_rounds"):
        TransferConfig(max_rounds=0)
