"""Decay fits: the bundled regression numbers, independent re-derivations, synthetic truths."""

import numpy as np
import pytest
from scipy.optimize import curve_fit

from dvcpipe.errors import InputError
from dvcpipe.fit import (
    bootstrap_power,
    fit_cells,
    fit_decay,
    fit_finite_domain,
    fit_power_law,
)
from dvcpipe.io import read_decay_table

# Per-cell n of the bundled table, to two decimals, for each method. They were derived by
# the closed-form straight line through (ln r, ln u) (log method) and by scipy's curve_fit on
# u (weighted method), and the tests below re-derive them that way rather than trusting this
# code's lmfit path.
PINNED_N = {
    "log": [0.64, 0.85, 0.41, 0.39, 0.37, 0.43],
    "weighted": [0.62, 0.73, 0.42, 0.39, 0.41, 0.44],
}
PINNED_MEAN = {"log": 0.52, "weighted": 0.50}
PUBLISHED_MEAN_N = 0.52


@pytest.fixture(scope="module")
def table(bundled_table_path):
    return read_decay_table(bundled_table_path)


@pytest.fixture(scope="module", params=["log", "weighted"])
def result(request, table):
    return request.param, fit_cells(table, method=request.param, n_boot=200)


def test_bundled_per_cell_and_mean_n(result):
    method, res = result
    assert list(res.fits["cell"]) == ["1", "2", "3", "4", "5", "6"]
    np.testing.assert_array_equal(np.round(res.fits["n"].to_numpy(), 2), PINNED_N[method])
    assert round(res.summary["n_mean"], 2) == PINNED_MEAN[method]
    assert res.summary["all_converged"]


def test_log_method_matches_published_mean(table):
    res = fit_cells(table, method="log", n_boot=50)
    assert abs(res.summary["n_mean"] - PUBLISHED_MEAN_N) < 0.005


def test_every_cell_beats_the_r2_reference(result):
    _, res = result
    # The free power law must fit far better than elastic r^-2 on every cell: ratios on
    # this table are below 0.2, against 1 if r^-2 were as good.
    assert (res.fits["rms_ratio"] < 0.2).all()
    assert res.summary["ratio_mean"] < 0.2


def test_log_fit_equals_closed_form_line(table):
    for cell, pts in table.groupby("cell"):
        r, u = pts["r_um"].to_numpy(), pts["u_um"].to_numpy()
        slope, intercept = np.polyfit(np.log(r), np.log(u), 1)
        fit = fit_power_law(r, u, method="log")
        assert fit.n == pytest.approx(-slope, abs=1e-6), cell
        assert fit.A == pytest.approx(np.exp(intercept), rel=1e-5), cell


def test_weighted_fit_equals_curve_fit(table):
    for cell, pts in table.groupby("cell"):
        r, u = pts["r_um"].to_numpy(), pts["u_um"].to_numpy()
        (_, n), _ = curve_fit(lambda r, a, n: a * r**-n, r, u, p0=(u[0] * r[0] ** 0.5, 0.5))
        fit = fit_power_law(r, u, method="weighted")
        assert fit.n == pytest.approx(n, abs=1e-4), cell


def test_reference_fit_is_least_squares_amplitude():
    r = np.linspace(10, 80, 12)
    u = 3.0 * r**-0.5
    ref = fit_power_law(r, u, method="weighted", n=2.0)
    # With n fixed the model is linear in A: A = sum(u r^-2) / sum(r^-4).
    assert ref.A == pytest.approx(np.sum(u * r**-2) / np.sum(r**-4), rel=1e-6)
    assert ref.n == 2.0 and ref.n_fixed and np.isnan(ref.n_stderr)


def test_exact_power_law_recovered():
    r = np.geomspace(10, 100, 15)
    fit = fit_decay(r, 50.0 * r**-1.3, method="log", n_boot=20)
    assert fit.power.n == pytest.approx(1.3, abs=1e-8)
    assert fit.power.rms < 1e-9


def test_elastic_data_gives_ratio_near_one():
    # On r^-2 data the free power can only trim the noise: the weighted fit's RMS is at most
    # the reference's (the free model contains it) and not much below it.
    rng = np.random.default_rng(3)
    r = np.arange(10.0, 60.0, 4.0)
    u = 200.0 * r**-2.0 + rng.normal(0.0, 0.04, r.size)
    fit = fit_decay(r, u, method="weighted", n_boot=20)
    assert abs(fit.power.n - 2.0) < 3 * fit.power.n_stderr
    assert 0.7 < fit.rms_ratio <= 1.0 + 1e-9


@pytest.mark.parametrize("method", ["log", "weighted"])
def test_synthetic_power_law_within_reported_interval(method):
    rng = np.random.default_rng(7)
    r = np.arange(15.0, 80.0, 4.0)
    u = 4.0 * r**-0.52 + rng.normal(0.0, 0.04, r.size)
    fit = fit_decay(r, u, method=method, n_boot=400, seed=1)
    low, high = fit.n_ci
    assert low < 0.52 < high
    assert low < fit.power.n < high
    assert abs(fit.power.n - 0.52) < 3 * fit.power.n_stderr


def test_bootstrap_interval_coverage():
    # Over repeated noisy draws a 95 % interval should hold the truth most of the time;
    # 30 draws with true coverage 0.95 give >= 24 hits with probability > 0.99.
    rng = np.random.default_rng(11)
    r = np.arange(15.0, 80.0, 5.0)
    hits = 0
    for k in range(30):
        u = 4.0 * r**-0.52 + rng.normal(0.0, 0.04, r.size)
        low, high, _ = bootstrap_power(r, u, method="weighted", n_boot=150, seed=k)
        hits += low < 0.52 < high
    assert hits >= 24


def test_finite_domain_recovers_known_parameters():
    r = np.geomspace(5, 250, 25)
    u = 2.0 * r**-0.9 + 1e-4 * r**0.9
    fit = fit_finite_domain(r, u, method="log")
    assert fit.n == pytest.approx(0.9, abs=1e-4)
    assert fit.A == pytest.approx(2.0, rel=1e-3)
    assert fit.B == pytest.approx(1e-4, rel=1e-2)


def test_weighted_method_accepts_non_positive_u_and_log_names_rows(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("cell,r_um,u_um\na,10,1.0\na,20,0.5\na,30,-0.01\na,40,0.2\n")
    table = read_decay_table(path)
    res = fit_cells(table, method="weighted", n_boot=20)
    assert np.isfinite(res.fits["n"].iloc[0])
    with pytest.raises(InputError, match=r"row\(s\) 4"):
        fit_cells(table, method="log", n_boot=20)


def test_r_range_filters_and_too_few_points(table):
    res = fit_cells(table, method="log", r_min=20, r_max=60, n_boot=20)
    assert (res.fits["r_min_um"] >= 20).all() and (res.fits["r_max_um"] <= 60).all()
    with pytest.raises(InputError, match="in the r range"):
        fit_cells(table, r_min=70, n_boot=20)
    with pytest.raises(InputError, match="r-min"):
        fit_cells(table, r_min=60, r_max=20, n_boot=20)
