"""Decay fits: the bundled regression numbers, independent re-derivations, synthetic truths."""

import numpy as np
import pandas as pd
import pytest
from scipy.optimize import curve_fit

from dvcpipe.errors import InputError
from dvcpipe.fit import (
    FitOptions,
    bootstrap_power,
    expanded_levels,
    fit_cells,
    fit_decay,
    fit_finite_domain,
    fit_power_law,
)
from dvcpipe.io import read_decay_table
from dvcpipe.pipelines.config import from_mapping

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
    return request.param, fit_cells(table, FitOptions(method=request.param, n_boot=200,
                                                      noise_sd=0.04))


def test_bundled_per_cell_and_mean_n(result):
    method, res = result
    assert list(res.fits["cell"]) == ["1", "2", "3", "4", "5", "6"]
    np.testing.assert_array_equal(np.round(res.fits["n"].to_numpy(), 2), PINNED_N[method])
    assert round(res.summary["n_mean"], 2) == PINNED_MEAN[method]
    assert res.summary["all_converged"]
    # Every bundled cell passes every check, so the mean is over all six.
    assert res.fits["ok"].all() and (res.fits["reason"] == "").all()
    assert res.summary["n_cells"] == res.summary["n_cells_ok"] == 6
    assert (res.fits["boot_success"] == 200).all()


def test_log_method_matches_published_mean(table):
    res = fit_cells(table, FitOptions(method="log", n_boot=50))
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
    fit = fit_decay(r, 50.0 * r**-1.3, FitOptions(n_boot=20))
    assert fit.power.n == pytest.approx(1.3, abs=1e-8)
    assert fit.power.rms < 1e-9


def test_elastic_data_gives_ratio_near_one():
    # On r^-2 data the free power can only trim the noise: the weighted fit's RMS is at most
    # the reference's (the free model contains it) and not much below it.
    rng = np.random.default_rng(3)
    r = np.arange(10.0, 60.0, 4.0)
    u = 200.0 * r**-2.0 + rng.normal(0.0, 0.04, r.size)
    fit = fit_decay(r, u, FitOptions(method="weighted", noise_sd=0.04, n_boot=20))
    assert abs(fit.power.n - 2.0) < 3 * fit.power.n_stderr
    assert 0.7 < fit.rms_ratio <= 1.0 + 1e-9


@pytest.mark.parametrize("method", ["log", "weighted"])
def test_synthetic_power_law_within_reported_interval(method):
    rng = np.random.default_rng(7)
    r = np.arange(15.0, 80.0, 4.0)
    u = 4.0 * r**-0.52 + rng.normal(0.0, 0.04, r.size)
    fit = fit_decay(r, u, FitOptions(method=method, noise_sd=0.04, n_boot=400, seed=1))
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
        ci = bootstrap_power(r, u, method="weighted", n_boot=150, seed=k)
        hits += ci.low < 0.52 < ci.high
    assert hits >= 24


def test_expanded_levels_give_the_t_quantile():
    from scipy import stats
    for m in (3, 8, 20):
        low, high = expanded_levels(0.95, m)
        assert low == pytest.approx(1.0 - high)
        # Normal quantile at the level times sqrt((m-1)/m) is Student's t quantile.
        assert stats.norm.ppf(high) * np.sqrt((m - 1) / m) == pytest.approx(
            stats.t.ppf(0.975, m - 1), rel=1e-9)
    assert expanded_levels(0.95, 10**6) == pytest.approx((0.025, 0.975), abs=1e-4)
    assert expanded_levels(0.9, 1) == pytest.approx((0.05, 0.95))


def test_few_unit_bootstrap_covers_at_its_nominal_level():
    # A cell's 8 paths, each with its own amplitude (SD 10 %) and power (SD 0.05): the
    # spread of n between cells is that of a mean of 8. A plain 2.5-97.5 % percentile
    # interval covers about 86 % of 200 cells here; the expanded levels must reach >= 90 %
    # (their expected 95 % less 3 binomial SDs of 200 draws).
    rng = np.random.default_rng(1)
    r = np.geomspace(15.0, 60.0, 10)
    hits = plain = 0
    for k in range(200):
        n_path = 1.0 + 0.05 * rng.standard_normal(8)
        amp = 1.0 + 0.1 * rng.standard_normal(8)
        units = amp[:, None] * r[None, :] ** -n_path[:, None] \
            * (1.0 + 0.01 * rng.standard_normal((8, r.size)))
        ci = bootstrap_power(r, units.mean(axis=0), units=units, n_boot=300, seed=k)
        assert ci.levels == pytest.approx(expanded_levels(0.95, 8))
        hits += ci.low <= 1.0 <= ci.high
        lo, hi = np.quantile(ci.samples[np.isfinite(ci.samples)], [0.025, 0.975])
        plain += lo <= 1.0 <= hi
    assert hits >= 180
    assert plain < hits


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
    res = fit_cells(table, FitOptions(method="weighted", n_boot=20))
    assert np.isfinite(res.fits["n"].iloc[0])
    with pytest.raises(InputError, match=r"row\(s\) 4"):
        fit_cells(table, FitOptions(n_boot=20))


def test_r_range_filters_and_too_few_points(table):
    res = fit_cells(table, FitOptions(r_min=20, r_max=60, n_boot=20))
    assert (res.fits["r_min_um"] >= 20).all() and (res.fits["r_max_um"] <= 60).all()
    # Cells with fewer than 3 points beyond 70 µm are refused rows beside the others...
    far = fit_cells(table, FitOptions(r_min=70, n_boot=20)).fits.set_index("cell")
    short = far["reason"].str.contains("in the r range; a fit needs at least 3")
    assert short.any() and not short.all()
    assert not far.loc[short, "ok"].any() and far.loc[short, "n"].isna().all()
    assert far.loc[~short, "n"].notna().all()
    # ...and with no cell to fit, the range is an error.
    with pytest.raises(InputError, match="in the r range"):
        fit_cells(table, FitOptions(r_min=1000, n_boot=20))


# --- one options object -------------------------------------------------------------------

@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"method": "cubic"}, "method"),
        ({"reference_power": float("nan")}, "reference_power"),
        ({"r_min": -1.0}, "r_min"),
        ({"r_min": 60.0, "r_max": 20.0}, "r_min"),
        ({"noise_sd": 0.0}, "noise_sd"),
        ({"n_boot": 5}, "n_boot"),
        ({"n_boot": 100.5}, "n_boot"),
        ({"seed": -1}, "seed"),
        ({"confidence": 1.0}, "confidence"),
        ({"min_points": 2}, "min_points"),
        ({"min_span": 0.5}, "min_span"),
    ],
)
def test_fit_options_name_the_bad_field(kwargs, field):
    with pytest.raises(InputError, match=f"'{field}'"):
        FitOptions(**kwargs)


def test_fit_options_from_toml_mapping():
    o = from_mapping(FitOptions, {"method": "weighted", "noise_sd": 0.04, "n_boot": 200}, "fit")
    assert o == FitOptions(method="weighted", noise_sd=0.04, n_boot=200)
    with pytest.raises(InputError, match=r"did you mean 'fit\.n_boot'"):
        from_mapping(FitOptions, {"n_bot": 10}, "fit")
    with pytest.raises(InputError, match="'noise_sd'"):
        from_mapping(FitOptions, {"noise_sd": -0.04}, "fit")


def test_covariance_and_information_criteria_are_those_of_the_line(table):
    # The log fit is the straight line ln u = ln A - n ln r. To first order in the errors,
    # corr(A, n) = corr(ln A, n) = mean(x) / sqrt(mean(x^2)) with x = ln r, whatever the
    # scatter; AIC = N ln(RSS / N) + 2·2.
    res = fit_cells(table, FitOptions(n_boot=20))
    for (_, pts), (_, row) in zip(table.groupby("cell", sort=False), res.fits.iterrows(),
                                  strict=True):
        x, y = np.log(pts["r_um"].to_numpy()), np.log(pts["u_um"].to_numpy())
        coef = np.polyfit(x, y, 1)
        rss = np.sum((y - np.polyval(coef, x)) ** 2)
        assert row["corr_A_n"] == pytest.approx(x.mean() / np.sqrt(np.mean(x**2)), abs=1e-4)
        assert row["aic"] == pytest.approx(x.size * np.log(rss / x.size) + 4, abs=1e-6)
        assert row["cov_A_n"] == pytest.approx(
            row["corr_A_n"] * row["A_stderr"] * row["n_stderr"], rel=1e-6)
    assert (res.fits["aic"] < res.fits["aic_reference"]).all()
    fit = res.cells["1"].power
    assert fit.result is not None and "n:" in fit.result.fit_report()


# --- verdicts -----------------------------------------------------------------------------

def _clean(r, n=0.52, a=4.0, sd=0.04, seed=7):
    return a * r**-n + np.random.default_rng(seed).normal(0.0, sd, r.size)


R_CLEAN = np.arange(15.0, 80.0, 4.0)
NOISY = FitOptions(noise_sd=0.04, n_boot=100)


def test_clean_synthetic_cell_is_ok():
    fit = fit_decay(R_CLEAN, _clean(R_CLEAN), NOISY)
    assert fit.ok and fit.reason == ""


def test_too_few_points_is_not_ok():
    r = np.array([15.0, 25.0, 40.0, 60.0, 80.0])
    fit = fit_decay(r, _clean(r), NOISY)
    assert not fit.ok and fit.reason == "5 points < min_points 6"


def test_narrow_span_is_not_ok():
    r = np.linspace(20.0, 35.0, 8)
    fit = fit_decay(r, _clean(r, sd=0.005), NOISY)
    assert not fit.ok and "radii span a factor 1.75 < min_span 2" in fit.reason


def test_model_not_valid_is_not_ok(tmp_path):
    path = tmp_path / "t.csv"
    rows = [f"a,{r:g},{u:.6g},{'false' if i == 0 else 'true'}"
            for i, (r, u) in enumerate(zip(R_CLEAN, _clean(R_CLEAN), strict=True))]
    path.write_text("cell,r_um,u_um,model_valid\n" + "\n".join(rows) + "\n")
    res = fit_cells(read_decay_table(path), NOISY)
    assert not res.fits["ok"].iloc[0]
    assert res.fits["reason"].iloc[0] == "points where the model is not valid"
    # Only points inside the r range count.
    assert fit_cells(read_decay_table(path), FitOptions(noise_sd=0.04, n_boot=100,
                                                        r_min=16.0)).fits["ok"].iloc[0]


def test_non_boolean_model_valid_is_an_input_error(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("cell,r_um,u_um,model_valid\na,10,1,1\na,20,0.5,0\na,30,0.3,1\n")
    with pytest.raises(InputError, match="'model_valid'"):
        fit_cells(read_decay_table(path), NOISY)


def test_far_end_below_noise_floor_is_not_ok():
    # u falls to ~0.05 µm at the far end, below 2 * 0.04 µm; the same curve with a ten times
    # smaller noise SD is ok.
    r = np.arange(10.0, 100.0, 6.0)
    u = 30.0 * r**-1.5 + np.random.default_rng(2).normal(0.0, 0.004, r.size)
    fit = fit_decay(r, u, NOISY)
    far = u[-3:].mean()
    assert far < 0.08
    assert not fit.ok
    assert f"mean u of the 3 outermost points {far:.2g} µm < 2·noise_sd = 0.08 µm" in fit.reason
    assert fit_decay(r, u, FitOptions(noise_sd=0.004, n_boot=100)).ok
    # An unknown noise SD applies no floor.
    assert "noise floor" not in fit_decay(r, u, FitOptions(n_boot=100)).reason


def test_exact_curve_gives_degenerate_zero_width_interval():
    fit = fit_decay(R_CLEAN, 4.0 * R_CLEAN**-0.52, FitOptions(n_boot=50))
    assert fit.power.n == pytest.approx(0.52, abs=1e-9)
    assert not fit.ok and fit.reason == "degenerate interval (zero width)"


def test_mostly_failed_refits_give_degenerate_interval():
    # Three units, each non-zero at its own two radii only. A unit resample leaves u = 0
    # (no ln u) at some radius unless it draws all three units: 3!/3^3 = 22 % succeed.
    r = np.array([10.0, 14.0, 20.0, 28.0, 40.0, 56.0])
    units = np.zeros((3, 6))
    for j in range(3):
        units[j, 2 * j:2 * j + 2] = 3.0 * r[2 * j:2 * j + 2] ** -0.5
    u = units.mean(axis=0)
    fit = fit_decay(r, u, FitOptions(n_boot=400), units=units)
    assert fit.interval.resampled == "units"
    assert 0.15 * 400 < fit.interval.n_success < 0.3 * 400
    assert not fit.ok and "bootstrap refits succeeded" in fit.reason


def test_no_minimum_inside_the_bounds_is_not_converged():
    # A decay steeper than the bound on n (|n| <= 10): the free fit ends on the bound.
    r = np.linspace(10.0, 40.0, 10)
    fit = fit_decay(r, 1e20 * r**-15.0, FitOptions(n_boot=20))
    assert not fit.power.success and not fit.converged
    assert "power law fit did not converge (n ended on its bound 10" in fit.reason


def test_summary_is_over_ok_cells_only():
    r_short = np.array([15.0, 25.0, 40.0, 60.0, 80.0])
    table = pd.DataFrame({
        "cell": ["good"] * R_CLEAN.size + ["short"] * r_short.size,
        "r_um": np.concatenate([R_CLEAN, r_short]),
        "u_um": np.concatenate([_clean(R_CLEAN), _clean(r_short, n=1.0, a=20.0, seed=3)]),
    })
    res = fit_cells(table, NOISY)
    assert list(res.fits["ok"]) == [True, False]
    assert res.summary["n_cells"] == 2 and res.summary["n_cells_ok"] == 1
    assert res.summary["n_mean"] == res.fits["n"].iloc[0]
    assert np.isnan(res.summary["n_sd"]) and res.summary["message"] == ""
    none_ok = fit_cells(table[table["cell"] == "short"], NOISY)
    assert none_ok.summary["n_cells_ok"] == 0 and np.isnan(none_ok.summary["n_mean"])
    assert "no cell passed the fit checks" in none_ok.summary["message"]


# --- the unit bootstrap -------------------------------------------------------------------

def _units_draw(rng, m=20):
    """Units whose errors are correlated along r: each unit's curve is tilted by a random
    amount δ (u_j = 4 r^-0.5 (1 + δ_j ln(r / 35 µm)), SD(δ) = 0.15), plus small white noise.
    The tilt moves each unit's n, so the n of the average scatters by about 0.15/sqrt(m)
    while the averaged curve stays smooth."""
    r = np.arange(15.0, 80.0, 5.0)
    tilt = rng.normal(0.0, 0.15, m)
    uu = 4.0 * r**-0.5 * (1.0 + tilt[:, None] * np.log(r / 35.0))
    uu += rng.normal(0.0, 0.005, uu.shape)
    samples = pd.DataFrame({"cell": "a", "unit": np.repeat(np.arange(m), r.size),
                            "r_um": np.tile(r, m), "u_um": uu.ravel()})
    return pd.DataFrame({"cell": "a", "r_um": r, "u_um": uu.mean(axis=0)}), samples


def test_unit_bootstrap_covers_correlated_errors_point_bootstrap_does_not():
    rng = np.random.default_rng(5)
    hits_units = hits_points = 0
    wider = []
    for k in range(40):
        table, samples = _units_draw(rng)
        o = FitOptions(n_boot=200, seed=k)
        by_unit = fit_cells(table, o, samples=samples)
        by_point = fit_cells(table, o)
        assert by_unit.summary["interval"] == "units"
        a, b = by_unit.fits.iloc[0], by_point.fits.iloc[0]
        assert a["n"] == b["n"]  # same fit, only the interval differs
        hits_units += a["n_ci_low"] < 0.5 < a["n_ci_high"]
        hits_points += b["n_ci_low"] < 0.5 < b["n_ci_high"]
        wider.append((a["n_ci_high"] - a["n_ci_low"]) / (b["n_ci_high"] - b["n_ci_low"]))
    # 95 % intervals: >= 36 of 40 hits for the unit bootstrap; the point bootstrap sees only
    # the smooth average's tiny residuals and misses most of the time.
    assert hits_units >= 36
    assert hits_points <= 20
    assert np.median(wider) > 5


def test_samples_must_average_to_the_table():
    table, samples = _units_draw(np.random.default_rng(1))
    bad = samples.copy()
    bad.loc[0, "u_um"] += 0.1
    with pytest.raises(InputError, match="do not average"):
        fit_cells(table, FitOptions(n_boot=20), samples=bad)
    with pytest.raises(InputError, match="no column 'unit'"):
        fit_cells(table, FitOptions(n_boot=20), samples=samples.drop(columns="unit"))
    with pytest.raises(InputError, match="no r_um = 15"):
        fit_cells(table, FitOptions(n_boot=20), samples=samples[samples["r_um"] != 15.0])
    with pytest.raises(InputError, match="r_um = 16, which the table lacks"):
        fit_cells(table, FitOptions(n_boot=20),
                  samples=samples.replace({"r_um": {15.0: 16.0}}))
    # Samples outside the r range are left out with the table's points.
    ranged = fit_cells(table, FitOptions(n_boot=20, r_min=20.0),
                       samples=samples.replace({"r_um": {15.0: 16.0}}))
    assert ranged.fits["r_min_um"][0] == 20.0 and ranged.summary["interval"] == "units"


# --- the instrument-model hook ------------------------------------------------------------

def _instrument(r, n, c=100.0):
    """A made-up instrument: the field r^-n seen with a near-field gain 1 + c / r^2."""
    return r**-n * (1.0 + c / r**2)


@pytest.mark.parametrize("method", ["log", "weighted"])
def test_instrument_shape_recovers_n_exactly(method):
    r = np.geomspace(10.0, 80.0, 14)
    u = 3.0 * _instrument(r, 0.5)
    fit = fit_power_law(r, u, method=method, shape=_instrument)
    assert fit.n == pytest.approx(0.5, abs=1e-7)
    assert fit.A == pytest.approx(3.0, rel=1e-6)
    assert fit.rms < 1e-8
    # The plain power law reads the near-field gain as a steeper decay.
    assert fit_power_law(r, u, method=method).n > 0.6
    # The reference fit uses the same shape: A in closed form given n = 2.
    ref = fit_power_law(r, u, method="weighted", n=2.0, shape=_instrument)
    s = _instrument(r, 2.0)
    assert ref.A == pytest.approx(np.sum(u * s) / np.sum(s * s), rel=1e-6)


def test_instrument_shape_in_fit_cells_and_bootstrap():
    r = np.arange(10.0, 80.0, 4.0)
    u = 3.0 * _instrument(r, 0.5) + np.random.default_rng(4).normal(0.0, 0.02, r.size)
    table = pd.DataFrame({"cell": ["x"] * r.size + ["y"] * r.size,
                          "r_um": np.tile(r, 2), "u_um": np.tile(u, 2)})
    calls = []

    def shape(rr, n):
        calls.append(np.size(rr))
        return _instrument(rr, n)

    res = fit_cells(table, FitOptions(noise_sd=0.02, n_boot=200), shapes={"x": shape})
    x, y = res.cells["x"], res.cells["y"]
    assert x.ok and x.n_ci[0] < 0.5 < x.n_ci[1]
    assert abs(x.power.n - 0.5) < 3 * x.power.n_stderr
    assert not y.n_ci[0] < 0.5 < y.n_ci[1]  # the plain fit is biased beyond its interval
    assert res.summary["instrument_model_cells"] == ["x"]
    # Always called on all of the cell's radii (fine grids aside), never point by point.
    assert set(calls) == {r.size}
    with pytest.raises(InputError, match="not in the table"):
        fit_cells(table, FitOptions(n_boot=20), shapes={"z": shape})


def test_bootstrap_closed_form_matches_the_search():
    # The plain power law's log refits take the straight-line slope; a shape callable that
    # is the same r^-n forces the general search. Both must give the same resamples.
    rng = np.random.default_rng(3)
    r = np.linspace(8.0, 60.0, 9)
    u = 2.0 * r ** -0.7 * np.exp(rng.normal(0.0, 0.05, r.size))
    units = u[None, :] * np.exp(rng.normal(0.0, 0.05, (6, r.size)))
    for kw in ({}, {"units": units}):
        fast = bootstrap_power(r, u, method="log", n_boot=40, seed=1, **kw)
        slow = bootstrap_power(r, u, method="log", n_boot=40, seed=1,
                               shape=lambda rr, n: rr ** -n, **kw)
        np.testing.assert_allclose(fast.samples, slow.samples, atol=1e-7)
