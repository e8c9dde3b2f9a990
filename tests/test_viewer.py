"""The napari reader: layer data of a synthetic store, checked without napari.

The store holds an imposed uniform displacement per time point on a known, offset grid,
so every vector's position, direction and drawn length, and the quality layer's scale and
translate, are known in advance. One test opens the layers in a real (offscreen) napari
viewer and skips where napari is not installed.
"""

from __future__ import annotations

import importlib
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tifffile

from dvcpipe.dvc.field import DisplacementField
from dvcpipe.errors import InputError
from dvcpipe.io import write_displacements
from dvcpipe.viewer import napari_get_reader, store_layers
from dvcpipe.viewer.reader import visibility_factor

REPO = Path(__file__).resolve().parents[1]
SHAPE = (3, 4, 5)
ORIGIN = (2.0, 4.0, 6.0)     # µm, first grid point
STEP = (4.0, 2.0, 2.0)       # µm, grid spacing
U = [np.array([0.5, -0.25, 1.0]), np.array([1.0, -0.5, 2.0])]  # µm, per time point
VOXEL = (2.0, 0.5, 0.5)


def grid():
    return tuple(o + s * np.arange(n) for o, s, n in zip(ORIGIN, STEP, SHAPE, strict=True))


def make_store(tmp_path: Path, fmt: str = "zarr", inputs=None, name: str = "run") -> Path:
    fields = []
    for k, u in enumerate(U):
        valid = np.ones(SHAPE, bool)
        valid[0, 0, k] = False  # one invalid point per time point, at a known place
        disp = np.broadcast_to(u[:, None, None, None], (3, *SHAPE)).astype(np.float32).copy()
        disp[:, ~valid] = np.nan
        quality = np.full(SHAPE, 0.5 + 0.25 * k, np.float32)
        fields.append(DisplacementField(grid=grid(), u=disp, quality=quality, valid=valid))
    attrs = {"voxel_size": list(VOXEL)}
    if inputs is not None:
        attrs["inputs"] = inputs
    return write_displacements(tmp_path / f"{name}.{fmt}", fields, attrs=attrs)


@pytest.mark.parametrize("fmt", ["zarr", "npz"])
def test_vectors_and_quality(tmp_path, fmt):
    path = make_store(tmp_path, fmt)
    layers = store_layers(path)
    assert [kind for _, _, kind in layers] == ["vectors", "image"]  # no readable inputs
    (vec, vkw, _), (qual, qkw, _) = layers
    n = np.prod(SHAPE) - 1
    assert vec.shape == (2 * n, 2, 4)
    factor = vkw["metadata"]["vector_scale"]
    # |u| = 1.146 µm (t0) and 2.291 µm (t1): the 95th percentile is 2.291; the finest grid
    # step is 2 µm; 2 / 2.291 = 0.873 rounds down to 0.5.
    assert factor == 0.5 and "×0.5" in vkw["name"]
    for k, u in enumerate(U):
        sel = vec[:, 0, 0] == k
        assert sel.sum() == n
        np.testing.assert_allclose(vec[sel, 1, 1:] / factor, np.tile(u, (n, 1)), rtol=1e-6)
        np.testing.assert_array_equal(vec[sel, 1, 0], 0.0)  # no motion along time
        # Positions are grid points in µm, and the invalid one (0, 0, k) is left out.
        pos = vec[sel, 0, 1:]
        idx = (pos - ORIGIN) / STEP
        np.testing.assert_allclose(idx, np.round(idx), atol=1e-12)
        assert not np.any(np.all(np.round(idx) == (0, 0, k), axis=1))
        np.testing.assert_allclose(vkw["features"]["magnitude_um"][sel], np.linalg.norm(u),
                                   rtol=1e-6)
    assert vkw["scale"] == (1.0, 1.0, 1.0, 1.0)
    assert qual.shape == (2, *SHAPE)
    assert qkw["scale"] == (1.0, *STEP) and qkw["translate"] == (0.0, *ORIGIN)
    np.testing.assert_array_equal(qual[1], 0.75)
    # World position of quality pixel (t, i, j, l) is the grid point (i, j, l).
    world = np.array(qkw["translate"]) + np.array(qkw["scale"]) * np.array([1, 2, 3, 4])
    np.testing.assert_allclose(world[1:], [g[i] for g, i in zip(grid(), (2, 3, 4),
                                                                  strict=True)])
    with pytest.raises(InputError, match="vector-scale"):
        store_layers(path, vector_scale=-1.0)
    assert store_layers(path, vector_scale=3.0)[0][0][0, 1, 3] == pytest.approx(3.0)


def test_reference_layer_from_inputs(tmp_path):
    rng = np.random.default_rng(0)
    ref = rng.integers(0, 1000, size=(2, 6, 16, 20)).astype(np.uint16)  # T, Z, Y, X
    tifffile.imwrite(tmp_path / "t0.tif", ref, imagej=True, metadata={"axes": "TZYX"})
    size = (tmp_path / "t0.tif").stat().st_size
    path = make_store(tmp_path, inputs=[{"name": "t0.tif", "bytes": size}])
    layers = store_layers(path)
    assert [kind for _, _, kind in layers] == ["image", "vectors", "image"]
    data, kw, _ = layers[0]
    np.testing.assert_array_equal(data, ref[0])  # stack 0: the first time point
    assert kw["scale"] == VOXEL  # the store's voxel size
    # A file of the same name but another size is not taken for the input.
    other = make_store(tmp_path, inputs=[{"name": "t0.tif", "bytes": size + 1}],
                       name="other")
    kinds = [kind for _, _, kind in store_layers(other)]
    assert kinds == ["vectors", "image"]
    assert "not found" in store_layers(other)[0][1]["metadata"]["reference"]


def test_visibility_factor_is_1_2_5():
    # 95th percentile of (0.01, 0.02) by linear interpolation: 0.0195; 2 / 0.0195 = 102.6
    assert visibility_factor(np.array([0.01, 0.02]), (4.0, 2.0, 2.0)) == 100.0
    assert visibility_factor(np.array([np.nan]), (1.0,)) == 1.0
    assert visibility_factor(np.array([3.0]), (2.0,)) == 0.5


def test_reader_hook(tmp_path):
    path = make_store(tmp_path, "npz")
    reader = napari_get_reader(str(path))
    assert callable(reader)
    assert len(reader([str(path)])) == 2
    assert napari_get_reader(str(tmp_path / "other.tif")) is None
    np.savez(tmp_path / "foreign.npz", a=np.zeros(2))
    assert napari_get_reader(str(tmp_path / "foreign.npz")) is None
    assert napari_get_reader([str(path), str(path)]) is None


def test_manifest_and_entry_point():
    yaml = pytest.importorskip("yaml")
    manifest = yaml.safe_load((REPO / "dvcpipe" / "viewer" / "napari.yaml").read_text())
    (command,) = manifest["contributions"]["commands"]
    module, name = command["python_name"].split(":")
    assert getattr(importlib.import_module(module), name) is napari_get_reader
    assert manifest["contributions"]["readers"][0]["command"] == command["id"]
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert project["project"]["entry-points"]["napari.manifest"] == {
        "dvcpipe": "dvcpipe.viewer:napari.yaml"}
    assert "napari.yaml" in project["tool"]["setuptools"]["package-data"]["dvcpipe.viewer"]
    npe2 = pytest.importorskip("npe2")
    parsed = npe2.PluginManifest.from_file(REPO / "dvcpipe" / "viewer" / "napari.yaml")
    assert parsed.name == "dvcpipe"


def test_view_command_without_napari(tmp_path, monkeypatch, capsys):
    import sys

    from dvcpipe.cli import main

    monkeypatch.setitem(sys.modules, "napari", None)
    path = make_store(tmp_path)
    assert main(["view", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == 'dvcpipe view: error: viewing needs napari: pip install "dvcpipe[napari]"'


def test_in_a_napari_viewer(tmp_path, monkeypatch):
    monkeypatch.setenv("QT_QPA_PLATFORM", os.environ.get("QT_QPA_PLATFORM", "offscreen"))
    napari = pytest.importorskip("napari")
    from dvcpipe.viewer import show_store

    path = make_store(tmp_path)
    viewer = napari.Viewer(show=False)
    try:
        show_store(path, viewer=viewer)
        vec, qual = viewer.layers
        assert type(vec).__name__ == "Vectors" and type(qual).__name__ == "Image"
        assert vec.data.shape == (2 * (np.prod(SHAPE) - 1), 2, 4)
        np.testing.assert_allclose(qual.scale, (1.0, *STEP))
        # The quality pixel (1, 0, 0, 0) lands on the first grid point in world µm.
        np.testing.assert_allclose(qual.data_to_world((1, 0, 0, 0)), (1.0, *ORIGIN))
    finally:
        viewer.close()
