"""Scene-result storage and the run store the model pipelines resume from."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dvcpipe.errors import InputError
from dvcpipe.io.scenes import SceneStore, load_scene, save_scene
from dvcpipe.network.scenes import SceneResult


def result(seed: int = 0, scene: str = "circle") -> SceneResult:
    rng = np.random.default_rng(seed)
    return SceneResult(scene, {"seed": seed, "rho": 0.1, "fit_range": [2.0, 10.0],
                               "max_iterations": None},
                       {"converged": True, "n_power": 0.5 + seed, "n_radial": math.nan,
                        "iterations": 7},
                       {"r": rng.random(5), "strain_counts": np.arange(4)})


def test_round_trip_writes_nan_as_null(tmp_path):
    res = result()
    path = save_scene(res, tmp_path / "run")
    doc = json.loads(path.read_text())
    assert doc["scalars"]["n_radial"] is None  # JSON null, not the string "nan"
    back = load_scene(tmp_path / "run")
    assert math.isnan(back.scalars["n_radial"])
    assert back.scalars["n_power"] == 0.5 and back.scalars["iterations"] == 7
    assert back.params == res.params
    for k, v in res.arrays.items():
        np.testing.assert_array_equal(back.arrays[k], v)


def test_loads_the_string_nan_of_earlier_files(tmp_path):
    save_scene(result(), tmp_path / "run")
    doc = json.loads((tmp_path / "run.json").read_text())
    doc["scalars"]["n_radial"] = "nan"
    doc["scalars"]["rms"] = "inf"
    (tmp_path / "run.json").write_text(json.dumps(doc))
    back = load_scene(tmp_path / "run")
    assert math.isnan(back.scalars["n_radial"]) and back.scalars["rms"] == math.inf


def test_done_counts_identical_complete_runs_and_refuses_others(tmp_path):
    store = SceneStore(tmp_path / "runs")
    store.save("a", result(0))
    store.save("b", result(1))
    (tmp_path / "runs" / "b.npz").unlink()  # incomplete: not done
    wanted = {"a": result(0).params, "b": result(1).params, "c": result(2).params}
    # A tuple asks for the same run as the list it is stored as.
    wanted["a"] = {**wanted["a"], "fit_range": (2.0, 10.0)}
    assert store.done(wanted) == {"a"}
    with pytest.raises(InputError, match=r"a\.json was computed with other parameters \(rho\)"):
        store.done({"a": {**result(0).params, "rho": 1.0}})
    (tmp_path / "runs" / "a.json").write_text("{not json")
    with pytest.raises(InputError, match="unreadable stored run"):
        store.done({"a": result(0).params})


def test_reuse_copies_identical_runs_of_the_same_scene_only(tmp_path):
    source = SceneStore(tmp_path / "elsewhere")
    source.save("sphere__x", result(0, scene="sphere"))
    source.save("circle__x", result(1, scene="circle"))
    store = SceneStore(tmp_path / "models")
    wanted = {"k0": result(0).params, "k1": result(1).params, "k2": result(2).params}
    got = store.reuse([tmp_path / "missing", tmp_path / "elsewhere"], wanted, scene="sphere")
    assert got == {"k0"}  # k1 matches a circle run, k2 nothing
    copied = store.load("k0")
    assert copied.scene == "sphere" and copied.scalars["n_power"] == 0.5
    assert store.done(wanted) == {"k0"}
