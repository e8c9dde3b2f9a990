"""`dvcpipe decay` end to end: outputs, terminal table, and bad input (exit 2, nothing written)."""

import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from dvcpipe import __version__
from dvcpipe.cli import main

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
