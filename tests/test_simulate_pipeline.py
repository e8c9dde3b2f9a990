"""The ``simulate`` pipeline kind and the ``dvcpipe simulate`` command on tiny sweeps."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from dvcpipe.cli import main
from dvcpipe.errors import InputError
from dvcpipe.io.scenes import load_scene
from dvcpipe.network.scenes.circle import Params, simulate
from dvcpipe.pipelines import run_pipeline
from dvcpipe.pipelines import simulate as pipeline
from dvcpipe.pipelines.config import from_mapping

# A disc b = 5a at a/h = 1.5: about 200 nodes, a fraction of a second per run.
TINY = {"resolution": 1.5, "outer_ratio": 5.0, "fit_range": [1.5, 4.5],
        "finite_fit_range": [1.5, 5.0]}

TOML = """
kind = "simulate"
scene = "circle"

[params]
resolution = 1.5
outer_ratio = 5.0
fit_range = [1.5, 4.5]
finite_fit_range = [1.5, 5.0]

[sweep]
connectivity = [5, 8]
rho = [0.1, 1.0]
seed = [0, 1]
"""


def config(**sweep) -> pipeline.Config:
    sweep = sweep or {"connectivity": [5.0, 8.0], "rho": [0.1, 1.0], "seed": [0, 1]}
    return from_mapping(pipeline.Config, {"kind": "simulate", "scene": "circle",
                                          "params": TINY, "sweep": sweep})


def test_sweep_tables_match_the_runs_and_rerun_resumes(tmp_path):
    cfg = config()
    out = run_pipeline(cfg, tmp_path, workers=1, progress=False)
    assert (out["runs"], out["computed"], out["resumed"]) == (8, 8, 0)
    runs = pd.read_csv(tmp_path / "runs.csv")
    assert len(runs) == 8
    # Each stored run equals a direct simulation with the same parameters.
    direct = simulate(Params(**{**TINY, "fit_range": (1.5, 4.5),
                                "finite_fit_range": (1.5, 5.0), "connectivity": 5.0,
                                "rho": 0.1, "seed": 1}))
    row = runs[(runs.connectivity == 5.0) & (runs.rho == 0.1) & (runs.seed == 1)].iloc[0]
    assert row.n_power == pytest.approx(direct.scalars["n_power"], rel=1e-9)
    stored = load_scene(tmp_path / "runs" / row.key)
    np.testing.assert_allclose(stored.arrays["u"], direct.arrays["u"], rtol=1e-9)
    # summary.csv is the mean and SD over the two seeds of each (C, ρ).
    summary = pd.read_csv(tmp_path / "summary.csv")
    assert len(summary) == 4
    for _, s in summary.iterrows():
        sub = runs[(runs.connectivity == s.connectivity) & (runs.rho == s.rho)]
        assert s.n_power_mean == pytest.approx(sub.n_power.mean())
        assert s.n_power_sd == pytest.approx(sub.n_power.std(ddof=1))
        assert s.runs == 2
    assert (tmp_path / "n_vs_connectivity.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "config.resolved.json").read_text())["scene"] == "circle"
    # A rerun computes nothing and rebuilds the same tables.
    mtime = (tmp_path / "runs" / f"{row.key}.json").stat().st_mtime_ns
    again = pipeline.run(cfg, tmp_path, workers=1, progress=False)
    assert (again["computed"], again["resumed"]) == (0, 8)
    assert (tmp_path / "runs" / f"{row.key}.json").stat().st_mtime_ns == mtime
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "runs.csv"), runs)
    # Extending the sweep computes only the new runs.
    more = pipeline.run(config(connectivity=[5.0, 8.0], rho=[0.1, 1.0], seed=[0, 1, 2]),
                        tmp_path, workers=1, progress=False)
    assert (more["computed"], more["resumed"]) == (4, 8)


def test_changed_parameters_are_refused_unless_overwrite(tmp_path):
    cfg = config(connectivity=[8.0], seed=[0])
    pipeline.run(cfg, tmp_path, workers=1, progress=False)
    changed = from_mapping(pipeline.Config, {
        "kind": "simulate", "params": {**TINY, "jitter": 0.1},
        "sweep": {"connectivity": [8.0], "seed": [0]}})
    with pytest.raises(InputError, match=r"other parameters.*jitter"):
        pipeline.run(changed, tmp_path, workers=1, progress=False)
    out = pipeline.run(changed, tmp_path, overwrite=True, workers=1, progress=False)
    assert out["computed"] == 1
    assert pd.read_csv(tmp_path / "runs.csv").loc[0, "key"] == "connectivity-8.0__seed-0"


@pytest.mark.parametrize("mapping, match", [
    ({"sweep": {"connectivity": [9.0]}}, r"sweep\(connectivity=9.0\).*maximum"),
    ({"sweep": {"connectivty": [4.0]}}, "unknown scene parameter 'sweep.connectivty'"),
    ({"sweep": {"connectivity": []}}, "empty list"),
    ({"sweep": {"rho": [0.1]}}, "plot.x"),
    ({"params": {"rho": 0.1}, "sweep": {"connectivity": [4.0], "rho": [1.0]}}, "both"),
    ({"scene": "nowhere", "sweep": {"connectivity": [4.0]}}, "unknown scene"),
    ({"sweep": []}, "empty list of grids"),
    ({"sweep": [{"connectivity": [4.0], "seed": [0]}, {"seed": [1], "connectivity": [5.0]}]},
     r"sweep\[1\]' sweeps seed, connectivity; every \[\[sweep\]\] grid must list "
     "connectivity, seed"),
])
def test_invalid_configs_are_input_errors(mapping, match):
    with pytest.raises(InputError, match=match):
        from_mapping(pipeline.Config, {"kind": "simulate", **mapping})


def test_grids_run_their_union_once_and_summary_has_the_standard_error(tmp_path):
    # Two grids sharing (C = 8, seed 0): 2 + 3 - 1 runs; C = 5 gets three seeds.
    cfg = from_mapping(pipeline.Config, {
        "kind": "simulate", "params": {**TINY, "rho": 0.1},
        "sweep": [{"connectivity": [8.0], "seed": [0, 1]},
                  {"connectivity": [5.0, 8.0], "seed": [0, 1, 2]}]})
    keys = [k for k, _ in pipeline.runs(cfg)]
    assert keys == ["connectivity-8.0__seed-0", "connectivity-8.0__seed-1",
                    "connectivity-5.0__seed-0", "connectivity-5.0__seed-1",
                    "connectivity-5.0__seed-2", "connectivity-8.0__seed-2"]
    out = pipeline.run(cfg, tmp_path, workers=1, progress=False)
    assert (out["runs"], out["computed"]) == (6, 6)
    runs = pd.read_csv(tmp_path / "runs.csv")
    summary = pd.read_csv(tmp_path / "summary.csv").set_index("connectivity")
    c5 = runs[runs.connectivity == 5.0].n_power
    assert summary.loc[5.0, "seeds"] == 3
    assert summary.loc[5.0, "n_power_se"] == pytest.approx(c5.std(ddof=1) / np.sqrt(3))


def test_reuse_copies_identical_runs_from_another_directory(tmp_path):
    first = config(connectivity=[8.0], rho=[0.1], seed=[0, 1])
    pipeline.run(first, tmp_path / "a", workers=1, progress=False)
    # Another file that sweeps seed only (other keys) and asks for one more seed.
    second = from_mapping(pipeline.Config, {
        "kind": "simulate", "params": {**TINY, "connectivity": 8.0, "rho": 0.1},
        "sweep": {"seed": [0, 1, 2]}, "plot": {"x": "seed"},
        "reuse": [str(tmp_path / "a" / "runs"), str(tmp_path / "missing")]})
    out = pipeline.run(second, tmp_path / "b", workers=1, progress=False)
    assert (out["computed"], out["reused"]) == (1, 2)
    a = pd.read_csv(tmp_path / "a" / "runs.csv").set_index("seed")
    b = pd.read_csv(tmp_path / "b" / "runs.csv").set_index("seed")
    assert b.loc[1, "n_power"] == a.loc[1, "n_power"]


def test_cli_runs_the_sweep_and_reports_bad_files(tmp_path, capsys):
    toml = tmp_path / "sweep.toml"
    toml.write_text(TOML)
    assert main(["simulate", str(toml), "--out", str(tmp_path / "out"), "--workers", "1",
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("8 runs: 8 computed, 0 resumed, 0 unconverged\n")
    assert len(pd.read_csv(tmp_path / "out" / "runs.csv")) == 8
    # The table shows every combination's n as mean ± SD from summary.csv, to 2 decimals.
    summary = pd.read_csv(tmp_path / "out" / "summary.csv")
    for _, s in summary.iterrows():
        assert f"{s.n_power_mean:.2f} ± {s.n_power_sd:.2f}" in printed
    assert "{" not in printed  # a table, not a JSON dump
    assert (tmp_path / "out" / "config.resolved.json").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text(TOML.replace("rho = [0.1, 1.0]", "rho = [0.0]"))
    assert main(["simulate", str(bad), "--out", str(tmp_path / "o2")]) == 2
    assert "rho" in capsys.readouterr().err


def test_sweep_on_a_dask_cluster(tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        out = pipeline.run(config(connectivity=[6.0, 8.0], rho=[1.0], seed=[0]), tmp_path,
                           scheduler=cluster.scheduler_address, progress=False)
    assert out["computed"] == 2
    local = pipeline.run(config(connectivity=[6.0, 8.0], rho=[1.0], seed=[0]),
                         tmp_path / "local", workers=1, progress=False)
    assert local["computed"] == 2
    a = pd.read_csv(tmp_path / "runs.csv")
    b = pd.read_csv(tmp_path / "local" / "runs.csv")
    np.testing.assert_allclose(a.n_power, b.n_power, rtol=1e-9)
