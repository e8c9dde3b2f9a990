"""The experiment pipeline: end to end on a synthetic series, resume, dask, bad input."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile

import dvcpipe.dvc
from dvcpipe.dvc import DisplacementField
from dvcpipe.errors import InputError
from dvcpipe.io.results import read_displacements
from dvcpipe.pipelines import run_pipeline
from dvcpipe.pipelines.config import to_toml
from dvcpipe.pipelines.experiment import STORE
from dvcpipe.synthetic import demo_sections, write_series

# ----------------------------------------------------------------------------- e2e


def test_end_to_end_recovers_decay_power(tmp_path):
    truth = write_series(tmp_path / "data", repeat=False, seed=1)
    sections = demo_sections(truth)   # the defaults: only the files and channels
    sections["fit"] = {"n_boot": 100}
    toml = tmp_path / "data" / "e2e.toml"
    toml.write_text(to_toml(sections))
    out = tmp_path / "res"
    summary = run_pipeline(toml, out, workers=1, progress=False)
    fit = pd.read_csv(out / "decay" / "fits.csv").iloc[0]
    # The acceptance bound. The known field has n = 0.5 exactly; the DVC's own
    # error (a ~2% bias plus noise) is what the tolerance has to absorb.
    assert fit["n"] == pytest.approx(truth["n"], abs=0.05)
    assert summary["dvc_all_converged"]

    info = json.loads((out / "paths.json").read_text())["demo"]
    # Centre from the cell channel: the segmented sphere's centroid is within half the
    # coarsest voxel (2 µm in z) of the true centre.
    assert np.allclose(info["centre_um"], truth["centre_um"], atol=1.0)
    assert info["centre_method"] == "channel"

    # Averaging over paths lowers the scatter of u(r) about the truth: each path's
    # time-averaged row of profiles.csv against the averaged row, both corrected for the
    # correlation's transfer (summary["transfer"]).
    assert summary["transfer"]["method"] == "calibrate" and summary["transfer"]["converged"]
    table = pd.read_csv(out / "profiles.csv")
    a, n, u0 = truth["cell_radius_um"], truth["n"], np.mean(truth["u0_um"])
    table["err"] = table["u_um"] / (u0 * (a / table["r_um"]) ** n) - 1.0
    table = table[table["used"]]
    mean = table[table.path == "mean"].set_index("r_um")["err"]
    single = table[table.path != "mean"]
    single = single[single["r_um"].isin(mean.index)]
    rms_single = np.sqrt(np.mean((single["err"] - single["err"].mean()) ** 2))
    rms_avg = np.sqrt(np.mean((mean - mean.mean()) ** 2))
    # 8 paths: demand a clear but modest gain.
    assert rms_avg < 0.7 * rms_single, (rms_single, rms_avg)
    # And the averaged u(r) itself is within 5% of the truth at every sampled radius.
    assert np.all(np.abs(mean) < 0.05), mean

    assert summary["noise"]["sd_um"] > 0
    for name in ("profiles.csv", "paths.json", "field.png", "summary.json",
                 "config.resolved.json", "decay/fits.csv", "decay/decay.png"):
        assert (out / name).exists(), name
    resolved = json.loads((out / "config.resolved.json").read_text())
    assert Path(resolved["input"]["stacks"][0]).is_absolute()


def test_local_process_pool_matches_in_process(tmp_path):
    # Real engine, tiny series: two spawned worker processes against this process.
    truth = write_series(tmp_path / "data", shape=(24, 48, 48), u0_um=(0.5, 1.0),
                                       repeat=False, seed=2)
    sections = demo_sections(truth)
    sections["dvc"] = {"preset": "fast", "window": [8, 16, 16], "spacing": [4, 8, 8]}
    sections["paths"] = {"n_paths": 2, "length_um": 12.0, "start_um": 6.0, "step_um": 2.0}
    sections["fit"] = {"n_boot": 20}
    toml = tmp_path / "data" / "small.toml"
    toml.write_text(to_toml(sections))
    run_pipeline(toml, tmp_path / "one", workers=1, progress=False)
    run_pipeline(toml, tmp_path / "pool", workers=2, progress=False)
    a = pd.read_csv(tmp_path / "one" / "profiles.csv")
    b = pd.read_csv(tmp_path / "pool" / "profiles.csv")
    # Same inputs, same code; only the numba thread count differs (2 in-process, 1 per
    # worker), which may reorder float32 sums: agreement to 1e-4 relative.
    pd.testing.assert_frame_equal(a, b, rtol=1e-4)


# ----------------------------------------------------------------------------- plumbing

SHAPE = (12, 20, 20)
CENTRE = (6.0, 10.0, 10.0)


def _write_stacks(directory: Path, n_stacks: int, cell: np.ndarray | None = None):
    """Stacks whose intensity encodes their time point t (the fake correlation reads it)."""
    directory.mkdir(parents=True, exist_ok=True)
    names = []
    for t in range(n_stacks):
        gel = np.full(SHAPE, 10.0 + t, dtype=np.float32)
        data = gel if cell is None else np.stack([gel, cell], axis=1)
        name = f"t{t}.tif"
        tifffile.imwrite(directory / name, data, imagej=True, resolution=(1.0, 1.0),
                         metadata={"axes": "ZYX" if cell is None else "ZCYX",
                                   "spacing": 1.0, "unit": "um"})
        names.append(name)
    return names


def _analytic(amplitude: float) -> DisplacementField:
    grid = [np.arange(0.0, n, 2.0) for n in SHAPE]  # grid points on even µm
    z, y, x = np.meshgrid(*grid, indexing="ij")
    d = np.stack([z - CENTRE[0], y - CENTRE[1], x - CENTRE[2]])
    r = np.maximum(np.sqrt((d ** 2).sum(0)), 1e-9)
    u = -amplitude * (2.0 / r) ** 0.5 * d / r
    return DisplacementField(grid=grid, u=u, quality=np.full(z.shape, 0.9),
                             valid=r >= 2.0, info={"converged": True})


@pytest.fixture
def fake_correlate(monkeypatch):
    """Stand-in for the DVC engine: the analytic field scaled by the stack's time point.

    The pipeline's bookkeeping (which time points run, what is stored, resuming) is what
    these tests check; the engine itself is tested on its own and end to end above.
    """
    state = {"calls": [], "fail_at": None}

    def correlate(reference, deformed, *, voxel_size, mask=None, **settings):
        t = round(float(np.mean(deformed)) - float(np.mean(reference)))
        state["calls"].append(t)
        if state["fail_at"] is not None and len(state["calls"]) == state["fail_at"]:
            raise KeyboardInterrupt  # what a killed run looks like to the caller
        return _analytic(0.1 * t)

    monkeypatch.setattr(dvcpipe.dvc, "correlate", correlate)
    return state


def _toml(directory: Path, names, **over) -> Path:
    sections = {
        "kind": "experiment",
        "input": {"stacks": names},
        "dvc": {"preset": "fast", "window": 6, "spacing": 3},
        "cells": [{"label": "c1", "centre": list(CENTRE)}],
        "paths": {"directions": [[0, 1, 0], [0, 0, 1], [0, -1, 0]], "length_um": 7.0,
                  "start_um": 3.0, "step_um": 1.0},
        "noise": {"method": "given", "point_sd_um": 0.01},
        "fit": {"n_boot": 20},
        # The fields are the formula (the correlation is replaced): nothing to correct.
        "transfer": {"method": "none"},
    }
    for key, value in over.items():
        section, _, name = key.partition("__")
        if name:
            sections[section][name] = value
        else:
            sections[section] = value
    path = directory / "exp.toml"
    path.write_text(to_toml(sections))
    return path


def _results(out: Path):
    prof = pd.read_csv(out / "profiles.csv")
    return (prof[prof.path == "mean"].reset_index(drop=True),
            pd.read_csv(out / "decay" / "fits.csv"))


def test_resume_after_interruption(tmp_path, fake_correlate):
    names = _write_stacks(tmp_path / "data", 6)  # reference + 5 time points
    toml = _toml(tmp_path / "data", names)

    fake_correlate["fail_at"] = 3  # killed while correlating the 3rd time point
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(toml, out, workers=1, progress=False)
    assert fake_correlate["calls"] == [1, 2, 3]
    # The two finished time points are stored; no analysis output exists yet.
    assert [f.info["stack_index"] for f in read_displacements(out / STORE, partial=True)] \
        == [1, 2]
    assert not (out / "profiles.csv").exists() and not (out / "decay").exists()

    fake_correlate["fail_at"] = None
    fake_correlate["calls"].clear()
    run_pipeline(toml, out, workers=1, progress=False)
    assert fake_correlate["calls"] == [3, 4, 5]  # finished points are not redone

    fake_correlate["calls"].clear()
    ref = tmp_path / "uninterrupted"
    run_pipeline(toml, ref, workers=1, progress=False)
    assert fake_correlate["calls"] == [1, 2, 3, 4, 5]
    for a, b in zip(_results(out), _results(ref), strict=True):
        pd.testing.assert_frame_equal(a, b)
    # The averaged u(r) is the mean amplitude 0.3 times the analytic (2/r)^0.5: exact
    # at grid points, trilinear in between (the paths run along grid lines).
    prof = _results(out)[0]
    on_grid = prof["r_um"] % 2 == 0
    np.testing.assert_allclose(prof["u_um"][on_grid], 0.3 * (2 / prof["r_um"][on_grid]) ** 0.5,
                               rtol=1e-6)


def test_finished_run_is_not_overwritten(tmp_path, fake_correlate):
    names = _write_stacks(tmp_path / "data", 3)
    toml = _toml(tmp_path / "data", names)
    out = tmp_path / "run"
    run_pipeline(toml, out, workers=1, progress=False)
    with pytest.raises(InputError, match="output exists"):
        run_pipeline(toml, out, workers=1, progress=False)
    fake_correlate["calls"].clear()
    run_pipeline(toml, out, workers=1, progress=False, overwrite=True)
    assert fake_correlate["calls"] == [1, 2]  # --overwrite recomputes


def test_changed_settings_do_not_resume(tmp_path, fake_correlate):
    names = _write_stacks(tmp_path / "data", 4)
    out = tmp_path / "run"
    fake_correlate["fail_at"] = 2
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(_toml(tmp_path / "data", names), out, workers=1, progress=False)
    fake_correlate["fail_at"] = None
    changed = _toml(tmp_path / "data", names, dvc={"preset": "fast", "window": 6,
                                                    "spacing": 2})
    with pytest.raises(InputError, match="different run"):
        run_pipeline(changed, out, workers=1, progress=False)


def test_dask_local_cluster_gives_the_same_result(tmp_path, fake_correlate):
    distributed = pytest.importorskip("distributed")
    names = _write_stacks(tmp_path / "data", 4)
    toml = _toml(tmp_path / "data", names)
    run_pipeline(toml, tmp_path / "local", workers=1, progress=False)
    # In-process workers (threads) see the stand-in engine; the tasks still travel through
    # the scheduler, futures and as_completed exactly as on a real cluster.
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        run_pipeline(toml, tmp_path / "dask", scheduler=cluster.scheduler_address,
                     progress=False)
    for a, b in zip(_results(tmp_path / "local"), _results(tmp_path / "dask"), strict=True):
        pd.testing.assert_frame_equal(a, b)


def test_times_choose_time_points(tmp_path, fake_correlate):
    names = _write_stacks(tmp_path / "data", 4)
    out = tmp_path / "run"
    run_pipeline(_toml(tmp_path / "data", names, paths__times=[3]), out, workers=1,
                 progress=False)
    prof = _results(out)[0]
    on_grid = prof["r_um"] % 2 == 0
    # Only time point 3: amplitude 0.3 (the fake's 0.1 t).
    np.testing.assert_allclose(prof["u_um"][on_grid], 0.3 * (2 / prof["r_um"][on_grid]) ** 0.5,
                               rtol=1e-6)
    assert json.loads((out / "summary.json").read_text())["times"] == [3]


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("over, message", [
    ({"cells": [{"label": "c1", "centre": [6.0, 10.0, 25.0]}]}, r"outside the volume"),
    ({"cells": [{"label": "c1", "centre": [6, 10, 30], "centre_units": "voxel"}]},
     r"outside the volume"),
    ({"paths__times": [0, 1]}, r"stack time points >= 1 \(0 is the reference\)"),
    ({"noise": {"method": "repeat"}}, r"needs 'input\.repeat'"),
    ({"noise": {"method": "given"}}, r"'noise\.point_sd_um' \(--noise-sd.*is given exactly when"),
    ({"cells": [{"label": "c1"}]},
     r"no centre or mask, and no cell channel to segment \(--cell-channel / "
     r"input\.cell_channel\)"),
    ({"cells": [{"label": "a", "centre": [6, 10, 10]}, {"label": "a", "centre": [6, 9, 9]}]},
     r"labels repeat"),
])
def test_bad_input_writes_nothing(tmp_path, fake_correlate, over, message):
    names = _write_stacks(tmp_path / "data", 3)
    out = tmp_path / "run"
    with pytest.raises(InputError, match=message):
        run_pipeline(_toml(tmp_path / "data", names, **over), out, workers=1, progress=False)
    assert not out.exists()
    assert fake_correlate["calls"] == []


def test_empty_cell_channel_and_bad_mask(tmp_path, fake_correlate):
    names = _write_stacks(tmp_path / "data", 3, cell=np.full(SHAPE, 5.0, np.float32))
    cells = {"cells": [{"label": "c1"}]}
    toml = _toml(tmp_path / "data", names, input={"stacks": names, "channel": 0,
                                                  "cell_channel": 1}, **cells)
    with pytest.raises(InputError, match=r"cell c1: cell channel is empty"):
        run_pipeline(toml, tmp_path / "run", workers=1)
    np.save(tmp_path / "data" / "m.npy", np.ones((3, 3, 3), bool))
    toml = _toml(tmp_path / "data", names, input={"stacks": names, "channel": 0},
                 cells=[{"label": "c1", "mask": "m.npy"}])
    with pytest.raises(InputError, match=r"mask shape \(3, 3, 3\) differs from the stack's"):
        run_pipeline(toml, tmp_path / "run", workers=1)
    assert not (tmp_path / "run").exists()


def test_cell_mask_centre_and_exclusion(tmp_path, fake_correlate, monkeypatch):
    names = _write_stacks(tmp_path / "data", 3)
    z, y, x = np.meshgrid(*[np.arange(n, dtype=float) for n in SHAPE], indexing="ij")
    mask = (z - CENTRE[0]) ** 2 + (y - CENTRE[1]) ** 2 + (x - CENTRE[2]) ** 2 <= 2.0 ** 2
    np.save(tmp_path / "data" / "cell.npy", mask)
    seen = []
    inner = dvcpipe.dvc.correlate

    def spy(reference, deformed, *, mask=None, **kw):
        seen.append(mask)
        return inner(reference, deformed, **kw)

    monkeypatch.setattr(dvcpipe.dvc, "correlate", spy)
    out = tmp_path / "run"
    run_pipeline(_toml(tmp_path / "data", names, cells=[{"label": "c1", "mask": "cell.npy"}]),
                 out, workers=1, progress=False)
    info = json.loads((out / "paths.json").read_text())["c1"]
    np.testing.assert_allclose(info["centre_um"], CENTRE)  # a ball is centred exactly
    assert info["centre_method"] == "mask"
    # The body is excluded from the correlation subsets.
    assert all(m is not None and np.array_equal(m, mask) for m in seen) and len(seen) == 2


# ------------------------------------------- stores for the decay-CLI tests (test_cli_decay.py)


def _store(tmp_path, noise=0.0, fmt="zarr"):
    from dvcpipe.io.results import write_displacements

    rng = np.random.default_rng(4)
    fields = []
    for t in (1, 2, 3):
        f = _analytic(0.1 * t)
        if noise:
            f.u = np.where(f.valid, f.u + rng.normal(0, noise, f.u.shape), np.nan)
        fields.append(f)
    return write_displacements(tmp_path / f"run.{fmt}", fields,
                               attrs={"voxel_size": [1.0, 1.0, 1.0],
                                      "stack_shape": [4, *SHAPE]})


DECAY_FAST = ["--bootstrap", "20", "--direction", "0", "1", "0", "--direction", "0", "0", "1",
              "--path-length", "8", "--path-start", "2", "--path-step", "2"]


def test_path_leaving_the_grid_keeps_the_correlation(tmp_path, fake_correlate):
    names = _write_stacks(tmp_path / "data", 3)
    out = tmp_path / "run"
    # Inside the volume (y up to 19 µm) but beyond the displacement grid (y up to 18 µm).
    toml = _toml(tmp_path / "data", names, paths__length_um=8.5)
    with pytest.raises(InputError, match=r"^cell c1: path 1 .* leaves the displacement "
                                         r"grid at r = 8\.0"):
        run_pipeline(toml, out, workers=1, progress=False)
    assert not (out / "profiles.csv").exists() and not (out / "decay").exists()
    fake_correlate["calls"].clear()
    run_pipeline(_toml(tmp_path / "data", names, paths__length_um=8.0), out, workers=1,
                 progress=False)
    assert fake_correlate["calls"] == []  # the stored correlation is reused


def test_bad_input_inside_a_task_is_an_input_error(tmp_path, monkeypatch):
    def refuse(reference, deformed, **kw):
        raise InputError("window (64, 64, 64) exceeds the volume (12, 20, 20)")

    monkeypatch.setattr(dvcpipe.dvc, "correlate", refuse)
    names = _write_stacks(tmp_path / "data", 3)
    with pytest.raises(InputError,
                       match=r"^time point 1: window .* exceeds the volume .*\(and 1 more\)"):
        run_pipeline(_toml(tmp_path / "data", names), tmp_path / "run", workers=1,
                     progress=False)


def test_resolved_config_reruns_to_the_same_fits(tmp_path):
    from dvcpipe.cli import main

    store = _store(tmp_path, noise=0.01)
    out = tmp_path / "fit"
    # Automatic directions, start, length and noise: everything the resolved file fixes.
    assert main(["decay", str(store), "--out", str(out), "--centre", "6", "10", "10",
                 "--radius", "2", "--paths", "3", "--bootstrap", "50"]) == 0
    resolved = json.loads((out / "config.resolved.json").read_text())
    assert resolved["noise"]["method"] == "given" and resolved["placed"]
    assert len(resolved["placed"][0]["paths"]["directions"]) == 3
    again = tmp_path / "again"
    run_pipeline(out / "config.resolved.json", again, progress=False)
    for name in ("fits.csv", "profiles.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(out / name), pd.read_csv(again / name))

