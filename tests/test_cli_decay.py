"""`dvcpipe decay` end to end: outputs, terminal table, and bad input (exit 2, nothing written)."""

import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from test_experiment import CENTRE, DECAY_FAST, SHAPE, _analytic, _store

from dvcpipe import __version__
from dvcpipe.cli import main
from dvcpipe.dvc import DisplacementField

FAST = ["--bootstrap", "20"]


def test_decay_writes_outputs(bundled_table_path, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["decay", str(bundled_table_path), "--out", str(out), *FAST]) == 0
    printed = capsys.readouterr().out
    assert "mean ± SD over 6 cells" in printed
    fits = pd.read_csv(out / "fits.csv")
    for col in ("cell", "n", "n_stderr", "n_ci_low", "n_ci_high", "A", "rms_power",
                "rms_reference", "rms_ratio"):
        assert col in fits.columns
    summary = json.loads((out / "summary.json").read_text())
    for key in ("n_mean", "n_sd", "ratio_mean", "ratio_sd", "method", "n_cells"):
        assert key in summary
    assert summary["method"] == "log" and summary["n_cells"] == 6
    assert round(summary["n_mean"], 2) == 0.52
    png = (out / "decay.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp files left
    umask = os.umask(0)
    os.umask(umask)
    assert (out / "fits.csv").stat().st_mode & 0o777 == 0o666 & ~umask


def test_existing_output_needs_overwrite(bundled_table_path, tmp_path, capsys):
    out = tmp_path / "out"
    args = ["decay", str(bundled_table_path), "--out", str(out), *FAST]
    assert main(args) == 0
    before = (out / "fits.csv").stat().st_mtime_ns
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "fits.csv").stat().st_mtime_ns == before
    assert main([*args, "--overwrite", "--method", "weighted"]) == 0
    assert json.loads((out / "summary.json").read_text())["method"] == "weighted"


BAD_TABLES = {
    "missing column": ("cell,r,u_um\n1,10,1\n", "missing column"),
    "non-numeric": ("cell,r_um,u_um\n1,10,1\n1,abc,0.5\n1,30,0.3\n",
                    "non-numeric r_um at line(s) 3"),
    "nan": ("cell,r_um,u_um\n1,10,1\n1,20,nan\n1,30,0.3\n", "NaN or infinite u_um at line(s) 3"),
    "empty value": ("cell,r_um,u_um\n1,10,1\n1,20,\n1,30,0.3\n", "line(s) 3"),
    "r not positive": ("cell,r_um,u_um\n1,0,1\n1,20,0.5\n1,30,0.3\n", "r_um must be > 0"),
    "u not positive": ("cell,r_um,u_um\n1,10,1\n1,20,0\n1,30,0.3\n1,40,0.2\n",
                       "u <= 0 at row(s) 3"),
    "too few points": ("cell,r_um,u_um\n1,10,1\n1,20,0.5\n", "cell 1: 2 point(s)"),
    "empty": ("cell,r_um,u_um\n", "no rows"),
    "not csv": ("\x00\x01\x02garbage", "missing column"),
}


def test_a_cell_too_short_to_fit_is_refused_beside_the_others(tmp_path, capsys):
    path = tmp_path / "in.csv"
    path.write_text("cell,r_um,u_um\n1,10,1\n1,20,0.5\n"
                    + "".join(f"2,{r},{r ** -0.5:.6f}\n" for r in (10, 14, 20, 28, 40, 56)))
    out = tmp_path / "out"
    assert main(["decay", str(path), "--out", str(out), *FAST]) == 0
    fits = pd.read_csv(out / "fits.csv").set_index("cell")
    assert not fits.loc[1, "ok"] and np.isnan(fits.loc[1, "n"])
    assert "2 point(s); a fit needs at least 3" in fits.loc[1, "reason"]
    assert fits.loc[2, "n"] == pytest.approx(0.5, abs=1e-4)
    assert "a fit needs at least 3" in capsys.readouterr().out


@pytest.mark.parametrize("case", sorted(BAD_TABLES))
def test_bad_table_exit_2_nothing_written(case, tmp_path, capsys):
    text, message = BAD_TABLES[case]
    path = tmp_path / "in.csv"
    path.write_text(text)
    out = tmp_path / "out"
    assert main(["decay", str(path), "--out", str(out), *FAST]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dvcpipe decay: error: ") and err.count("\n") == 1
    assert message in err
    assert not out.exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--r-min", "1000"], "in the r range"),
        (["--r-min", "60", "--r-max", "20"], "must be below"),
        (["--r-min", "-1"], "must be > 0"),
        (["--noise-sd", "0"], "noise SD"),
    ],
)
def test_bad_options_exit_2(bundled_table_path, tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    assert main(["decay", str(bundled_table_path), "--out", str(out), *FAST, *extra]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_missing_input_file(tmp_path, capsys):
    assert main(["decay", str(tmp_path / "nope.csv"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err


def test_help_and_version():
    run = [sys.executable, "-m", "dvcpipe.cli"]
    top = subprocess.run([*run, "--help"], capture_output=True, text=True, check=True)
    assert "decay" in top.stdout
    sub = subprocess.run([*run, "decay", "--help"], capture_output=True, text=True, check=True)
    assert "--reference-power" in sub.stdout and "--r-min" in sub.stdout
    ver = subprocess.run([*run, "--version"], capture_output=True, text=True, check=True)
    assert ver.stdout.strip() == f"dvcpipe {__version__}"


def _csv(path, cells):
    """Write a decay table of power-law cells {label: (r array, n, extra columns)}."""
    rows = []
    for label, (r, n, extra) in cells.items():
        for i, ri in enumerate(r):
            rows.append({"cell": label, "r_um": ri, "u_um": 4.0 * ri**-n * (1 + 0.01 * (-1) ** i),
                         **{k: v[i] for k, v in extra.items()}})
    pd.DataFrame(rows).to_csv(path, index=False)


def test_not_ok_cell_is_reported_and_left_out_of_the_mean(tmp_path, capsys):
    path = tmp_path / "in.csv"
    wide, narrow = np.arange(15.0, 80.0, 5.0), np.linspace(20.0, 35.0, 8)
    _csv(path, {"good": (wide, 0.5, {}), "narrow": (narrow, 0.9, {})})
    out = tmp_path / "out"
    assert main(["decay", str(path), "--out", str(out), *FAST]) == 0
    printed = capsys.readouterr().out
    assert "radii span a factor 1.75 < min_span 2" in printed
    assert "mean ± SD" not in printed and "1 cell(s) not ok" in printed
    fits = pd.read_csv(out / "fits.csv", keep_default_na=False)
    assert list(fits["ok"]) == [True, False]
    assert list(fits["reason"]) == ["", "radii span a factor 1.75 < min_span 2"]
    for col in ("corr_A_n", "cov_A_n", "aic", "bic", "aic_reference", "boot_success"):
        assert col in fits.columns
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_cells"] == 2 and summary["n_cells_ok"] == 1
    assert summary["n_mean"] == pytest.approx(fits["n"][0], rel=1e-5)  # CSV: 6 digits
    assert summary["n_sd"] is None  # NaN (one ok cell) is written as null


def test_model_valid_column_and_error_bars_from_the_table(tmp_path):
    from dvcpipe.fit import FitOptions, fit_cells
    from dvcpipe.io import read_decay_table
    from dvcpipe.plots.decay import plot_decay

    path = tmp_path / "in.csv"
    r = np.arange(15.0, 80.0, 5.0)
    valid = np.ones(r.size, dtype=bool)
    valid[-1] = False
    _csv(path, {"c1": (r, 0.47, {"model_valid": valid, "u_sd": np.full(r.size, 0.03),
                                 "n_samples": np.full(r.size, 9)})})
    table = read_decay_table(path)
    res = fit_cells(table, FitOptions(noise_sd=0.0026, n_boot=50))
    assert res.fits["reason"][0] == "points where the model is not valid"
    np.testing.assert_allclose(res.cells["c1"].u_err, 0.01)
    fig = plot_decay(res)
    title = fig.axes[0].get_title()
    low, high = res.cells["c1"].n_ci
    assert title == f"cell c1: n = 0.47 [{low:.2f}, {high:.2f}] (not ok)"
    labels = [" ".join(t.get_text().split()) for t in fig.legends[0].get_texts()]
    assert "noise floor 0.0026 µm" in labels
    assert any("not ok: points where the model is not valid" in t for t in labels)
    assert not any("nan" in t for t in [title, *labels])
    # Within the model's range (r <= 70 µm) the same cell is ok.
    ok = fit_cells(table, FitOptions(noise_sd=0.0026, n_boot=50, r_max=70.0))
    assert ok.fits["ok"][0] and "not ok" not in plot_decay(ok).axes[0].get_title()


# ------------------------------------------------------------- decay CLI on a correlate store


@pytest.mark.parametrize("fmt", ["zarr", "npz"])
def test_decay_cli_samples_a_correlate_output(tmp_path, fmt):

    store = _store(tmp_path, fmt=fmt)
    out = tmp_path / "fit"
    assert main(["decay", str(store), "--out", str(out), "--centre", "6", "10", "10",
                 "--noise-from", "given", "--noise-sd", "0.01", *DECAY_FAST]) == 0
    fit = pd.read_csv(out / "fits.csv").iloc[0]
    # Samples at grid points of the exact field u = 0.2 (2/r)^0.5 (mean amplitude of
    # t = 1, 2, 3): the log fit returns n = 0.5 to round-off.
    assert fit["n"] == pytest.approx(0.5, abs=1e-5)
    assert fit["A"] == pytest.approx(0.2 * 2 ** 0.5, rel=1e-5)
    # Voxel units: the same centre is voxel (6, 10, 10) at 1 µm voxels; --times picks t=3.
    out3 = tmp_path / "fit3"
    assert main(["decay", str(store), "--out", str(out3), "--centre", "6", "10", "10",
                 "--centre-units", "voxel", "--times", "3", "--noise-from", "given",
                 "--noise-sd", "0.01", *DECAY_FAST]) == 0
    assert pd.read_csv(out3 / "fits.csv").iloc[0]["A"] == pytest.approx(0.3 * 2 ** 0.5,
                                                                        rel=1e-5)


def test_decay_cli_removes_stage_drift(tmp_path, capsys):
    from dvcpipe.io.results import write_displacements

    drift = np.array([0.01, -0.02, 0.015])       # µm per time point
    fields = []
    for t in (1, 2, 3):
        f = _analytic(0.1 * t)
        f.u = np.where(f.valid, f.u + t * drift.reshape(3, 1, 1, 1), np.nan)
        fields.append(f)
    store = write_displacements(tmp_path / "run.zarr", fields,
                                attrs={"voxel_size": [1.0, 1.0, 1.0],
                                       "stack_shape": [4, *SHAPE]})
    base = ["decay", str(store), "--centre", "6", "10", "10", "--noise-from", "given",
            "--noise-sd", "0.01", *DECAY_FAST]
    assert main([*base, "--out", str(tmp_path / "fit")]) == 0
    assert "stage drift removed" in capsys.readouterr().out
    summary = json.loads((tmp_path / "fit" / "summary.json").read_text())
    for t in (1, 2, 3):
        np.testing.assert_allclose(summary["drift"]["times"][str(t)]["shift_um"], t * drift,
                                   atol=1e-4)
    # The exact field once the drift is gone: n = 0.5 as without any drift.
    fit = pd.read_csv(tmp_path / "fit" / "fits.csv").iloc[0]
    assert fit["n"] == pytest.approx(0.5, abs=1e-3)
    # Kept, the drift adds +-(D . d) to the two paths and the power is off.
    assert main([*base, "--out", str(tmp_path / "raw"), "--drift", "none"]) == 0
    raw = pd.read_csv(tmp_path / "raw" / "fits.csv").iloc[0]
    assert abs(raw["n"] - 0.5) > 0.01
    assert json.loads((tmp_path / "raw" / "summary.json").read_text())["drift"] == {
        "method": "none"}


@pytest.mark.parametrize("second", [False, True])
def test_every_body_of_the_cell_channel_is_analysed(tmp_path, capsys, second):
    # The field is one cell's; the cell channel holds a second, smaller body, which is
    # analysed too and written to cells.csv. Its fitted field (none) is taken out of the
    # first's u(r), whose n stays the exact 0.5.
    import tifffile


    z, y, x = np.meshgrid(*[np.arange(n, dtype=float) for n in SHAPE], indexing="ij")
    channel = np.zeros(SHAPE, np.float32)
    channel[(z - CENTRE[0]) ** 2 + (y - CENTRE[1]) ** 2 + (x - CENTRE[2]) ** 2 <= 4.0] = 100
    if second:
        channel[(z - 6.0) ** 2 + (y - 3.0) ** 2 + (x - 16.0) ** 2 <= 2.25] = 100
    tifffile.imwrite(tmp_path / "cell.tif", channel, imagej=True, metadata={"axes": "ZYX"})
    store = _store(tmp_path)
    out = tmp_path / "fit"
    # Two grid lines that stay on the 20 µm grid from both centres.
    assert main(["decay", str(store), "--out", str(out), "--cell-channel",
                 str(tmp_path / "cell.tif"), "--cell-channel-index", "0", "--noise-from",
                 "given", "--noise-sd", "0.01", "--transfer", "none", "--bootstrap", "20",
                 "--direction", "0", "1", "0", "--direction", "0", "0", "-1",
                 "--path-length", "8", "--path-start", "2", "--path-step", "2"]) == 0
    printed = capsys.readouterr().out
    cells = pd.read_csv(out / "cells.csv", dtype={"label": str})
    fits = pd.read_csv(out / "fits.csv", dtype={"cell": str})
    expected = [CENTRE, (6.0, 3.0, 16.0)] if second else [CENTRE]
    assert list(cells["label"]) == list(fits["cell"]) == [str(k + 1)
                                                          for k in range(len(expected))]
    # (The smoothed, thresholded segmentation trims a ball's outermost voxels.)
    np.testing.assert_allclose(cells[["z_um", "y_um", "x_um"]], expected, atol=0.3)
    np.testing.assert_allclose(fits[["z_um", "y_um", "x_um"]], expected, atol=0.3)
    assert f"cells ({len(expected)} analysed)" in printed
    assert "another cell" not in printed
    assert fits["n"].iloc[0] == pytest.approx(0.5, abs=1e-3)


def test_a_cell_left_out_of_a_hand_placed_list_is_in_the_model(tmp_path, capsys):
    # The store records a cell channel with two bodies; the cell is placed with --centre
    # on the first. The second is not analysed, but it is a cell: listed as such, its
    # (here absent) field in the model, so the first's n is the exact 0.5.
    import tifffile

    from dvcpipe.io.results import read_displacements, write_displacements

    z, y, x = np.meshgrid(*[np.arange(n, dtype=float) for n in SHAPE], indexing="ij")
    channel = np.zeros(SHAPE, np.float32)
    channel[(z - CENTRE[0]) ** 2 + (y - CENTRE[1]) ** 2 + (x - CENTRE[2]) ** 2 <= 4.0] = 100
    channel[(z - 6.0) ** 2 + (y - 3.0) ** 2 + (x - 16.0) ** 2 <= 2.25] = 100
    tifffile.imwrite(tmp_path / "cell.tif", channel, imagej=True, metadata={"axes": "ZYX"})
    fields = read_displacements(_store(tmp_path / "plain"))
    store = write_displacements(tmp_path / "run.zarr", fields, attrs={
        "voxel_size": [1.0, 1.0, 1.0], "stack_shape": [4, *SHAPE],
        "cell": {"stack": str(tmp_path / "cell.tif"), "channel": 0}})
    args = ["decay", str(store), "--centre", *map(str, CENTRE), "--noise-from", "given",
            "--noise-sd", "0.01", "--transfer", "none", *DECAY_FAST]
    assert main([*args, "--out", str(tmp_path / "fit")]) == 0
    fits = pd.read_csv(tmp_path / "fit" / "fits.csv")
    assert len(fits) == 1 and fits["n"].iloc[0] == pytest.approx(0.5, abs=1e-3)
    printed = capsys.readouterr().out
    # The listed cell's own body is not counted as another cell.
    assert "cells (1 analysed, 1 in the cell channel not listed)" in printed
    assert "(not listed): (6.0, 3.0, 16.0)" in printed


def _two_cell_store(path, separation, extent_x):
    """Analytic fields of two equal cells (radius 6 µm, n = 0.5) on a 4 µm grid, noise 5 nm."""
    from dvcpipe.io.results import write_displacements

    grid = [np.arange(0, 40.01, 4.0), np.arange(0, 100.01, 4.0),
            np.arange(0, extent_x + 0.01, 4.0)]
    z, y, x = np.meshgrid(*grid, indexing="ij")
    centres = [(20.0, 50.0, extent_x / 2 + s * separation / 2) for s in (-1, 1)]
    rng = np.random.default_rng(0)
    fields = []
    for t in (1, 2, 3):
        u = rng.normal(0.0, 0.005, (3, *z.shape))
        valid = np.ones(z.shape, bool)
        for c in centres:
            d = np.stack([z - c[0], y - c[1], x - c[2]])
            r = np.maximum(np.sqrt((d ** 2).sum(0)), 1e-9)
            u -= 0.5 * t * (6.0 / np.maximum(r, 6.0)) ** 0.5 * d / r
            valid &= r >= 6.0
        fields.append(DisplacementField(grid=grid, u=np.where(valid, u, np.nan),
                                        quality=np.full(z.shape, 0.9), valid=valid))
    store = write_displacements(path / "two.zarr", fields, attrs={
        "voxel_size": [1.0, 1.0, 1.0], "stack_shape": [4, 41, 101, int(extent_x) + 1]})
    pd.DataFrame({"label": [1, 2], "z": [c[0] for c in centres], "y": [c[1] for c in centres],
                  "x": [c[2] for c in centres], "radius": [6.0, 6.0]}).to_csv(
        path / "cells.csv", index=False)
    return store


@pytest.mark.parametrize("separation, extent", [(40.0, 100.0), (120.0, 200.0)])
def test_listed_neighbours_are_subtracted(tmp_path, capsys, separation, extent):
    # Each cell's paths also hold the other's field; the field minus the other's fitted
    # field gives each n = 0.5, and the spread of n over replicates of that fit widens the
    # interval. Left in (--neighbours none), the other's field lifts the far end of u(r):
    # n is off and the cells are refused with the share.

    store = _two_cell_store(tmp_path, separation, extent)
    base = ["decay", str(store), "--cells", str(tmp_path / "cells.csv"), "--noise-from",
            "given", "--noise-sd", "0.005", "--path-start", "14", "--bootstrap", "50"]
    assert main([*base, "--out", str(tmp_path / "fit")]) == 0
    fits = pd.read_csv(tmp_path / "fit" / "fits.csv")
    # (Trilinear sampling of r^-0.5 on the 4 µm grid reads n about 0.006 low.)
    np.testing.assert_allclose(fits["n"], 0.5, atol=0.01)
    assert fits["ok"].all(), fits["reason"]
    summary = json.loads((tmp_path / "fit" / "summary.json").read_text())
    assert summary["neighbours"]["method"] == "subtract"
    cells = summary["neighbours"]["cells"]
    sd = fits["n_neighbour_sd"].to_numpy()
    # (fits.csv keeps six digits.)
    np.testing.assert_allclose(sd, [cells[str(k)]["n_sd"] for k in fits["cell"]], rtol=1e-5)
    assert np.all((sd > 0) & (sd < 0.02))
    # The interval holds the neighbours' part: at least ±1.96 of their SD.
    assert np.all(fits["n_ci_high"] - fits["n_ci_low"] >= 2 * 1.96 * sd - 1e-9)
    assert np.all((fits["n_ci_low"] < fits["n"]) & (fits["n_ci_high"] > fits["n"]))
    np.testing.assert_allclose(fits["x_um"], [extent / 2 - separation / 2,
                                              extent / 2 + separation / 2])
    np.testing.assert_allclose(fits["radius_um"], 6.0)
    # As measured, each u(r) holds the other's field too: n is off, and said.
    assert main([*base, "--out", str(tmp_path / "raw"), "--neighbours", "none"]) == 0
    raw = pd.read_csv(tmp_path / "raw" / "fits.csv")
    assert (np.abs(raw["n"] - 0.5) > 0.01).all()
    assert not raw["ok"].any()
    assert raw["reason"].str.contains("are not subtracted").all()


def test_decay_cli_estimates_the_noise(tmp_path, capsys):

    sd = 0.01
    store = _store(tmp_path, noise=sd)
    out = tmp_path / "fit"
    assert main(["decay", str(store), "--out", str(out), "--centre", "6", "10", "10",
                 *DECAY_FAST]) == 0
    assert "per grid point (roughness)" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    # Per grid point the roughness estimate sees sd; the averaged u(r) has 2 paths x 3
    # times = 6 samples, so sd / sqrt(6). The small grid (~1000 second differences, a
    # steep field near the cell) allows a 35% tolerance.
    assert summary["noise"]["sd_um"] == pytest.approx(sd / np.sqrt(6), rel=0.35)


def test_decay_cli_takes_the_noise_from_the_predicted_sd(tmp_path, capsys):
    # Fields whose predicted SD is 0.004 µm per point away from the cell and 0.1 µm within
    # two cell radii (r < 4 µm): the noise is 0.004 µm; without an SD it is refused.
    from dvcpipe.io.results import write_displacements

    fields = []
    for t in (1, 2, 3):
        f = _analytic(0.1 * t)
        z, y, x = np.meshgrid(*f.grid, indexing="ij")
        r = np.sqrt((z - CENTRE[0]) ** 2 + (y - CENTRE[1]) ** 2 + (x - CENTRE[2]) ** 2)
        sd = np.where(r < 4.0, 0.1, 0.004) * np.ones((3, 1, 1, 1))
        f.sd = np.where(f.valid, sd, np.nan).astype(np.float32)
        fields.append(f)
    attrs = {"voxel_size": [1.0, 1.0, 1.0], "stack_shape": [4, *SHAPE]}
    store = write_displacements(tmp_path / "run.zarr", fields, attrs=attrs)
    out = tmp_path / "fit"
    args = ["decay", str(store), "--centre", "6", "10", "10", "--radius", "2",
            "--noise-from", "predicted", *DECAY_FAST]
    assert main([*args, "--out", str(out)]) == 0
    noise = json.loads((out / "summary.json").read_text())["noise"]
    assert noise["method"] == "predicted"
    assert noise["point_sd_um"] == pytest.approx(0.004, rel=1e-6)
    bare = write_displacements(tmp_path / "bare.zarr", [_analytic(0.1 * t) for t in (1, 2, 3)],
                               attrs=attrs)
    assert main(["decay", str(bare), *args[2:], "--out", str(tmp_path / "no")]) == 2
    assert "no predicted SD" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    ([], "place the cell with one of --centre, --cell-mask, --cells or --cell-channel"),
    (["--centre", "6", "10", "40"], "outside the volume"),
    (["--centre", "6", "10", "10", "--radius", "2", "--times", "4"],
     r"'times' \[4\] out of range"),
    (["--centre", "6", "10", "10", "--radius", "2", "--path-length", "30"],
     "leaves the displacement grid"),
    (["--centre", "6", "10", "10"], "a centre alone does not say where the correlation "
     "windows clear the cell"),
    (["--radius", "2"], "--radius goes with --centre"),
])
def test_decay_cli_bad_correlate_options(tmp_path, capsys, extra, message):
    import re


    store = _store(tmp_path)
    out = tmp_path / "fit"
    args = ["decay", str(store), "--out", str(out), "--bootstrap", "20",
            "--direction", "0", "1", "0", "--path-length", "8", *extra]
    assert main(args) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not out.exists()


def test_decay_cli_transfer_none_skips_the_calibration(tmp_path, capsys):

    store = _store(tmp_path)   # records no stack files: no reference to calibrate on
    base = ["decay", str(store), "--centre", "6", "10", "10", "--noise-from", "given",
            "--noise-sd", "0.01", *DECAY_FAST]
    assert main([*base, "--out", str(tmp_path / "cal")]) == 0
    assert "reference stack is not readable" in capsys.readouterr().out
    assert main([*base, "--out", str(tmp_path / "none"), "--transfer", "none"]) == 0
    assert "not readable" not in capsys.readouterr().out
    for name, method in (("cal", "calibrate"), ("none", "none")):
        resolved = json.loads((tmp_path / name / "config.resolved.json").read_text())
        assert resolved["transfer"]["method"] == method
    summary = json.loads((tmp_path / "none" / "summary.json").read_text())
    assert summary["transfer"] == {"method": "none"}


def test_decay_cli_csv_rejects_sampling_options(tmp_path, capsys, bundled_table_path):

    out = tmp_path / "fit"
    assert main(["decay", str(bundled_table_path), "--out", str(out), "--centre", "1", "2",
                 "3"]) == 2
    assert "--centre apply only to a correlate output" in capsys.readouterr().err
    assert main(["decay", str(bundled_table_path), "--out", str(out), "--transfer",
                 "none"]) == 2
    assert "--transfer apply only to a correlate output" in capsys.readouterr().err
    assert not out.exists()
