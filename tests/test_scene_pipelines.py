"""The ``compare`` and ``collection`` pipeline kinds at toy sizes: outputs, resume, errors."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dvcpipe.errors import InputError
from dvcpipe.pipelines import run_pipeline

ROOT = Path(__file__).resolve().parents[1]

SPHERE = """
[models]
rho = [0.1, 1.0]
connectivity = [14.0]
seeds = [0]
[models.params]
nodes = 17
box_ratio = 8.0
fit_range = [1.5, 4.0]
finite_fit_range = [1.5, 4.0]
"""

TWO_CELLS = """
kind = "simulate"
scene = "two_cells"
[params]
resolution = 2.0
size = 12.0
height = 3.0
fit_range = [1.5, 5.0]
finite_fit_range = [1.5, 6.0]
[sweep]
rho = [0.1, 1.0]
[plot]
x = "rho"
"""


def _compare_toml(tmp_path, extra=""):
    path = tmp_path / "cmp.toml"
    data = (ROOT / "data" / "fibroblasts_fibrin_3d.csv").as_posix()
    path.write_text(f'kind = "compare"\ndata = "{data}"\nr_ref = 3.0\n{extra}\n'
                    f"[fit]\nn_boot = 20\n{SPHERE}")
    return path


def test_compare_table_figure_and_resume(tmp_path):
    path = _compare_toml(tmp_path)
    out = tmp_path / "out"
    first = run_pipeline(path, out, workers=1, progress=False)
    assert first["cells"] == 6 and first["models"] == 2 and first["computed"] == 2
    table = pd.read_csv(out / "comparison.csv")
    cells = table[table["source"] == "cell"]
    # The cells' n are the decay fits of the same table with the same method.
    from dvcpipe.fit import FitOptions, fit_cells
    from dvcpipe.io import read_decay_table

    ref = fit_cells(read_decay_table(ROOT / "data" / "fibroblasts_fibrin_3d.csv"),
                    FitOptions(method="log", n_boot=20))
    assert cells["n"].to_numpy() == pytest.approx(ref.fits["n"].to_numpy(), rel=1e-12)
    assert set(table.loc[table["source"] == "continuum", "n"]) == {1.0, 2.0}
    assert np.isnan(table.loc[table["source"] == "model", "n_se"]).all()  # one seed each
    # Normalised curves pass through 1 at r_ref (fitted value for cells, interpolated for
    # models): the measured points straddling 3a lie within the scatter of the fits (±10 %).
    prof = pd.read_csv(out / "profiles.csv")
    near = prof[(prof["r_over_a"] - 3.0).abs() < 0.3]
    assert near["u_norm"].between(0.85, 1.15).all()
    assert (out / "model_vs_data.png").stat().st_size > 10_000
    assert run_pipeline(path, out, workers=1, progress=False)["computed"] == 0
    # Another comparison reusing the stored runs computes nothing.
    again = _compare_toml(tmp_path, "")
    again.write_text(again.read_text().replace(
        "seeds = [0]", f'seeds = [0]\nreuse = ["{(out / "models").as_posix()}"]'))
    second = run_pipeline(again, tmp_path / "out2", workers=1, progress=False)
    assert second["computed"] == 0 and second["reused"] == 2


def test_compare_band_is_the_seed_sd_of_the_normalised_log_curves():
    from dvcpipe.pipelines.compare import _normalised_band

    # u = 5 r^-1 and u = 7 r^-2, normalised at r = 3: log curves -k ln(r/3), k = 1, 2;
    # mean -1.5 ln(r/3), SD over the pair |ln(r/3)| / sqrt(2).
    r = np.geomspace(1.0, 10.0, 9)
    _, u, lo, hi = _normalised_band([(r, 5.0 / r), (r * 1.0, 7.0 / r**2)], 3.0)
    x = np.log(r / 3.0)
    np.testing.assert_allclose(np.log(u), -1.5 * x, atol=1e-12)
    np.testing.assert_allclose(np.log(hi) - np.log(u), np.abs(x) / np.sqrt(2), atol=1e-12)
    np.testing.assert_allclose(np.log(u) - np.log(lo), np.abs(x) / np.sqrt(2), atol=1e-12)
    single = _normalised_band([(r, 5.0 / r)], 3.0)
    np.testing.assert_allclose(single[2], single[1])


def test_compare_rejects_r_ref_outside_the_data(tmp_path):
    with pytest.raises(InputError, match="r_ref"):
        run_pipeline(_compare_toml(tmp_path, "cell_radius_um = 1.0"), tmp_path / "o",
                     workers=1, progress=False)


def test_collection_runs_members_and_resumes(tmp_path):
    (tmp_path / "two.toml").write_text(TWO_CELLS)
    data = (ROOT / "data" / "fibroblasts_fibrin_3d.csv").as_posix()
    (tmp_path / "cmp.toml").write_text(f'kind = "decay"\ninput = "{data}"\n'
                                       "[fit]\nn_boot = 20\n")
    (tmp_path / "all.toml").write_text('kind = "collection"\n'
                                       'pipelines = ["two.toml", "cmp.toml"]\n')
    out = tmp_path / "all"
    summary = run_pipeline(tmp_path / "all.toml", out, workers=1, progress=False)
    assert summary == {**summary, "members": 2, "succeeded": 2, "failed": 0}
    assert (out / "two" / "strain_maps.png").exists()
    assert (out / "two" / "runs.csv").exists()
    assert (out / "cmp" / "config.resolved.json").exists()
    stamp = (out / "two" / "runs" / "rho-0.1.json").stat().st_mtime_ns
    again = run_pipeline(tmp_path / "all.toml", out, workers=1, progress=False)
    assert again["done_before"] == 2
    assert (out / "two" / "runs" / "rho-0.1.json").stat().st_mtime_ns == stamp
    status = pd.read_csv(out / "collection.csv")
    assert list(status["status"]) == ["done before", "done before"]
    assert json.loads((out / "config.resolved.json").read_text())["kind"] == "collection"


def test_collection_checks_every_member_first(tmp_path):
    (tmp_path / "two.toml").write_text(TWO_CELLS)
    (tmp_path / "all.toml").write_text('kind = "collection"\n'
                                       'pipelines = ["two.toml", "missing.toml"]\n')
    with pytest.raises(InputError, match=r"missing\.toml"):
        run_pipeline(tmp_path / "all.toml", tmp_path / "o", workers=1, progress=False)
    assert not (tmp_path / "o" / "two").exists()


def test_shipped_pipeline_files_load_and_all_toml_lists_every_model_file():
    from dvcpipe.pipelines import load_pipeline

    files = sorted((ROOT / "pipelines").glob("*.toml"))
    for path in files:
        load_pipeline(path)  # schema, scene parameters and every sweep combination
    members = load_pipeline(ROOT / "pipelines" / "all.toml")[1].pipelines
    names = {Path(m).name for m in members}
    models = {p.name for p in files if p.name.startswith(("fig", "model_vs_data"))}
    assert names == models
