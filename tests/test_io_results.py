"""Displacement stores (zarr v3 / npz) and VTK output.

Fields are hand-made with known values (random u, a NaN/invalid pattern), so a round trip
must give them back bit for bit: float32 data are stored as float32, comparisons are exact.
The VTK files are parsed back with xml.etree and decoded independently of the writer.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from dvcpipe.dvc.field import DisplacementField
from dvcpipe.dvc.settings import ResolvedSettings
from dvcpipe.errors import InputError
from dvcpipe.io.results import DisplacementStore, read_displacements, write_displacements
from dvcpipe.io.vtk import write_vtk

FORMATS = ["zarr", "npz"]


def make_field(seed: int, shape=(3, 4, 5), spacing=(2.0, 1.0, 0.5)) -> DisplacementField:
    rng = np.random.default_rng(seed)
    grid = tuple(np.arange(4, 4 + n) * s * 4 for n, s in zip(shape, spacing, strict=True))
    u = rng.normal(size=(3, *shape)).astype(np.float32)
    valid = rng.random(shape) > 0.2
    u[:, ~valid] = np.nan
    quality = rng.random(shape).astype(np.float32)
    info = {"converged": bool(seed % 2), "iterations": 3 + seed,
            "history": [np.float64(0.5), np.inf], "settings": {"window": (32, 32, 16)}}
    return DisplacementField(grid=grid, u=u, quality=quality, valid=valid, info=info)


def assert_same(a: DisplacementField, b: DisplacementField) -> None:
    for ga, gb in zip(a.grid, b.grid, strict=True):
        np.testing.assert_array_equal(ga, gb)
    np.testing.assert_array_equal(a.u, b.u)  # NaN == NaN here
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_array_equal(a.quality, b.quality)


@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_with_attrs(tmp_path, fmt):
    fields = [make_field(s) for s in range(3)]
    path = write_displacements(tmp_path / f"r.{fmt}", fields,
                               attrs={"voxel_size": (2.0, 0.5, 0.5), "inputs": ["a.tif"]})
    back = read_displacements(path)
    assert len(back) == 3
    for k, (a, b) in enumerate(zip(fields, back, strict=True)):
        assert_same(a, b)
        assert b.info["stack_index"] == k + 1
        assert b.info["converged"] == a.converged
        assert b.info["iterations"] == a.info["iterations"]
        assert b.info["history"] == [0.5, None]  # non-finite floats become null
        assert b.info["settings"] == {"window": [32, 32, 16]}
        assert b.info["attrs"]["voxel_size"] == [2.0, 0.5, 0.5]
        assert b.info["attrs"]["stack_index"] == [1, 2, 3]
    with pytest.raises(InputError, match="exists"):
        write_displacements(path, fields)
    write_displacements(path, fields[:1], overwrite=True)
    assert len(read_displacements(path)) == 1


def test_zarr_layout_is_plain_zarr_v3(tmp_path):
    import zarr

    fields = [make_field(s) for s in range(2)]
    path = write_displacements(tmp_path / "r.zarr", fields, attrs={"voxel_size": [1, 1, 1]})
    group = zarr.open_group(path, mode="r")
    assert group.metadata.zarr_format == 3
    assert group["u"].shape == (2, 3, 3, 4, 5) and group["u"].dtype == np.float32
    assert group["valid"].dtype == bool and group["quality"].shape == (2, 3, 4, 5)
    np.testing.assert_array_equal(group["grid_x"][...], fields[0].grid[2])
    assert group.attrs["converged"] == [False, True]
    assert group.attrs["iterations"] == [3, 4]


def test_npz_loads_without_pickle(tmp_path):
    path = write_displacements(tmp_path / "r.npz", [make_field(0)])
    with np.load(path, allow_pickle=False) as npz:
        assert set(npz.files) >= {"u", "grid_z", "grid_y", "grid_x", "valid", "quality"}
        assert npz["u"].shape == (1, 3, 3, 4, 5)


@pytest.mark.parametrize("fmt", FORMATS)
def test_incremental_store_resumes(tmp_path, fmt):
    path = tmp_path / f"s.{fmt}"
    attrs = {"settings": {"window": 32}, "inputs": ["a", "b", "c", "d"]}
    fields = [make_field(s) for s in range(3)]
    store = DisplacementStore(path, 3, attrs=attrs)
    assert store.done == () and not path.exists()  # nothing is written before a result
    store.write(1, fields[1])
    store.close()
    # An interrupted run: a fresh store object sees exactly what was finished.
    again = DisplacementStore(path, 3, attrs=attrs)
    assert again.done == (1,) and not again.complete
    assert_same(again.read(1), fields[1])
    with pytest.raises(InputError, match="1 of 3"):
        read_displacements(path)
    part = read_displacements(path, partial=True)
    assert [f.info["stack_index"] for f in part] == [2]
    again.write(0, fields[0])
    again.write(2, fields[2])
    assert again.complete
    again.close()
    for a, b in zip(fields, read_displacements(path), strict=True):
        assert_same(a, b)
    assert sorted(DisplacementStore(path, 3, attrs=attrs).finished()) == [0, 1, 2]


@pytest.mark.parametrize("fmt", FORMATS)
def test_store_of_another_run_is_not_mixed(tmp_path, fmt):
    path = tmp_path / f"s.{fmt}"
    store = DisplacementStore(path, 2, attrs={"settings": {"window": 32}})
    store.write(0, make_field(0))
    store.close()
    with pytest.raises(InputError, match=r"different run.*settings"):
        DisplacementStore(path, 2, attrs={"settings": {"window": 16}})
    with pytest.raises(InputError, match="n_times"):
        DisplacementStore(path, 3, attrs={"settings": {"window": 32}})
    # overwrite: the old store survives until the new one is complete
    fresh = DisplacementStore(path, 2, attrs={"settings": {"window": 16}}, overwrite=True)
    assert fresh.done == ()
    assert len(read_displacements(path, partial=True)) == 1
    fresh.write(1, make_field(5))
    back = read_displacements(path, partial=True)
    assert [f.info["stack_index"] for f in back] == [1]
    assert back[0].info["attrs"]["settings"] == {"window": 32}
    fresh.write(0, make_field(6))
    back = read_displacements(path)
    assert [f.info["stack_index"] for f in back] == [1, 2]
    assert back[0].info["attrs"]["settings"] == {"window": 16}
    np.testing.assert_array_equal(back[1].u, make_field(5).u)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"s.{fmt}", f"s.{fmt}.lock"]


def _rewrite_meta(path, fmt, change) -> None:
    """Apply `change(meta)` to a store's attributes in place (to fake an older store)."""
    if fmt == "zarr":
        import zarr

        group = zarr.open_group(path, mode="r+")
        meta = dict(group.attrs)
        change(meta)
        group.attrs.put(meta)
        return
    with np.load(path, allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in npz.files}
    meta = json.loads(str(arrays.pop("attrs_json")))
    change(meta)
    np.savez_compressed(path, attrs_json=np.array(json.dumps(meta)), **arrays)


@pytest.mark.parametrize("fmt", FORMATS)
def test_resolved_settings_round_trip_and_older_records(tmp_path, fmt):
    rs = ResolvedSettings.from_record({"window": [8, 16, 16], "spacing": [4, 8, 4],
                                       "voxel_size": [2.0, 0.5, 0.5], "refine": "hybrid",
                                       "max_window_um": 9.0, "preset": "fast"})
    typed = dataclasses.replace(make_field(0), settings=rs, volume_shape=(20, 40, 40))
    path = write_displacements(tmp_path / f"r.{fmt}", [typed, make_field(1)])
    back = read_displacements(path)
    assert back[0].settings == rs and back[0].voxel_size == rs.voxel_size
    assert back[0].info["settings"] == {"window": [32, 32, 16]}  # the caller's own record
    assert back[1].settings is None and back[1].voxel_size is None

    # Format 2 kept the settings in each field's info["settings"], as correlate wrote them
    # (or, in fields built elsewhere, only a window and the voxel size): they come back
    # typed, the record keeping what they do not hold.
    full = {**dataclasses.asdict(rs), "voxel_size": [2.0, 0.5, 0.5], "window_um": None,
            "passes_windows": [[16, 32, 32], [8, 16, 16]], "choice": {"source": "µm"}}

    def older(meta):
        del meta["resolved_settings"]
        meta["dvcpipe"]["format"] = "dvcpipe.displacements/2"
        meta["time_info"]["0"]["settings"] = json.loads(json.dumps(full))
        meta["time_info"]["1"]["settings"] = {"window": [8, 16, 16], "voxel_size": [2, 1, 1]}

    _rewrite_meta(path, fmt, older)
    old = read_displacements(path)
    assert old[0].settings == rs and old[0].voxel_size == rs.voxel_size
    assert old[0].info["settings"] == {"window_um": None, "passes_windows": [[16, 32, 32],
                                       [8, 16, 16]], "choice": {"source": "µm"}}
    # No spacing recorded: the grid's step (8, 4, 2 µm) in voxels of the record's size.
    assert old[1].settings.window == (8, 16, 16) and old[1].settings.spacing == (4, 4, 2)
    assert old[1].voxel_size == (2.0, 1.0, 1.0) and old[1].info["settings"] == {}


@pytest.mark.parametrize("fmt", FORMATS)
def test_foreign_file_is_refused(tmp_path, fmt):
    path = tmp_path / f"x.{fmt}"
    if fmt == "npz":
        np.savez(path, a=np.zeros(3))
    else:
        path.mkdir()
        (path / "junk.txt").write_text("not zarr")
    with pytest.raises(InputError, match="overwrite"):
        DisplacementStore(path, 2)
    with pytest.raises(InputError):
        read_displacements(path)


def test_bad_suffix_and_grid_change(tmp_path):
    with pytest.raises(InputError, match=r"\.zarr"):
        DisplacementStore(tmp_path / "out.h5", 2)
    store = DisplacementStore(tmp_path / "s.npz", 2)
    store.write(0, make_field(0))
    with pytest.raises(ValueError, match="grid"):
        store.write(1, make_field(1, shape=(3, 4, 6)))


def parse_array(el: ET.Element) -> np.ndarray:
    """Decode a VTK XML DataArray (ascii, or binary with a separate UInt64 header)."""
    dtype = {"Float32": "<f4", "UInt8": "u1"}[el.get("type")]
    text = el.text.strip()
    if el.get("format") == "ascii":
        return np.array(text.split(), dtype=np.float64).astype(dtype)
    nbytes = int(np.frombuffer(base64.b64decode(text[:12]), "<u8")[0])
    data = np.frombuffer(base64.b64decode(text[12:]), dtype)
    assert data.nbytes == nbytes
    return data


@pytest.mark.parametrize("encoding", ["base64", "ascii"])
def test_vtk_parses_back(tmp_path, encoding):
    fields = [make_field(0), make_field(1)]
    pvd = write_vtk(tmp_path / "vtk", fields, encoding=encoding, times=[5.0, 10.0])
    coll = ET.parse(pvd).getroot()
    sets = coll.findall("./Collection/DataSet")
    assert [float(d.get("timestep")) for d in sets] == [5.0, 10.0]
    for field, ds in zip(fields, sets, strict=True):
        root = ET.parse(pvd.parent / ds.get("file")).getroot()
        assert root.get("type") == "ImageData" and root.get("header_type") == "UInt64"
        image = root.find("ImageData")
        nz, ny, nx = field.shape
        assert image.get("WholeExtent") == f"0 {nx - 1} 0 {ny - 1} 0 {nz - 1}"
        # make_field: grid = (4 + i) * 4 * spacing -> origin 16 * spacing, step 4 * spacing
        np.testing.assert_allclose([float(v) for v in image.get("Origin").split()],
                                   [8.0, 16.0, 32.0])
        np.testing.assert_allclose([float(v) for v in image.get("Spacing").split()],
                                   [2.0, 4.0, 8.0])
        arrays = {el.get("Name"): parse_array(el) for el in image.iter("DataArray")}
        disp = arrays["displacement"].reshape(nz, ny, nx, 3)
        # VTK point order: x fastest; components (x, y, z)
        for comp, axis in ((0, 2), (1, 1), (2, 0)):
            np.testing.assert_array_equal(disp[..., comp], field.u[axis])
        np.testing.assert_array_equal(arrays["valid"].reshape(nz, ny, nx), field.valid)
        np.testing.assert_array_equal(arrays["quality"].reshape(nz, ny, nx), field.quality)
        mag = np.sqrt((field.u.astype(np.float64) ** 2).sum(axis=0))
        np.testing.assert_allclose(arrays["magnitude"].reshape(nz, ny, nx), mag, rtol=1e-6)
    with pytest.raises(InputError, match="exists"):
        write_vtk(tmp_path / "vtk", fields)


def test_vtk_refuses_irregular_grid(tmp_path):
    f = make_field(0)
    f.grid = (f.grid[0], np.array([0.0, 1.0, 3.0, 4.0]), f.grid[2])
    with pytest.raises(ValueError, match="uniform"):
        write_vtk(tmp_path, [f])
    assert not any(tmp_path.iterdir())  # nothing written


# ------------------------------------------------------------------ per-point uncertainty

def with_sd(field: DisplacementField, seed: int = 0) -> DisplacementField:
    sd = np.random.default_rng(100 + seed).random(field.u.shape).astype(np.float32)
    sd[:, ~field.valid] = np.nan
    return dataclasses.replace(field, sd=sd)


@pytest.mark.parametrize("fmt", FORMATS)
def test_sd_round_trip_and_fields_without_it(tmp_path, fmt):
    fields = [with_sd(make_field(0)), make_field(1), with_sd(make_field(2), 2)]
    back = read_displacements(write_displacements(tmp_path / f"r.{fmt}", fields))
    np.testing.assert_array_equal(back[0].sd, fields[0].sd)
    assert back[0].sd.dtype == np.float32
    assert back[1].sd is None
    np.testing.assert_array_equal(back[2].sd, fields[2].sd)
    # Incrementally, as a run writes them.
    path = tmp_path / f"s.{fmt}"
    with DisplacementStore(path, 2) as store:
        store.write(1, fields[2])
        np.testing.assert_array_equal(store.read(1).sd, fields[2].sd)
        store.write(0, fields[1])
    back = read_displacements(path)
    assert back[0].sd is None
    np.testing.assert_array_equal(back[1].sd, fields[2].sd)


@pytest.mark.parametrize("fmt", FORMATS)
def test_sd_is_checksummed(tmp_path, fmt):
    f = with_sd(make_field(0))
    path = write_displacements(tmp_path / f"r.{fmt}", [f])
    if fmt == "zarr":
        import zarr

        group = zarr.open_group(path, mode="r+")
        group["sd"][0, 0, 0, 0, 0] = 123.0
    else:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
        arrays["sd"][0, 0, 0, 0, 0] = 123.0
        np.savez_compressed(path, **arrays)
    with pytest.raises(InputError, match=r"time point 0 \(sd differs"):
        read_displacements(path)


@pytest.mark.parametrize("fmt", FORMATS)
def test_store_without_sd_still_reads_and_resumes(tmp_path, fmt):
    # A store of format 3: no sd array, no sd checksums.
    fields = [with_sd(make_field(0)), with_sd(make_field(1), 1)]
    path = tmp_path / f"old.{fmt}"
    with DisplacementStore(path, 2) as store:
        store.write(0, fields[0])
    if fmt == "zarr":
        import shutil

        shutil.rmtree(path / "sd")
    else:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files if name != "sd"}
        np.savez_compressed(path, **arrays)

    def older(meta):
        meta["dvcpipe"]["format"] = "dvcpipe.displacements/3"
        del meta["checksums"]["0"]["sd"]

    _rewrite_meta(path, fmt, older)
    (got,) = read_displacements(path, partial=True)
    assert_same(got, fields[0])
    assert got.sd is None
    with DisplacementStore(path, 2) as store:  # resuming keeps it without sd
        store.write(1, fields[1])
    back = read_displacements(path)
    assert [f.sd for f in back] == [None, None]
    assert_same(back[1], fields[1])


def test_vtk_has_sd_as_a_vector(tmp_path):
    f = with_sd(make_field(0))
    pvd = write_vtk(tmp_path / "vtk", [f, make_field(1)])
    nz, ny, nx = f.shape
    names = []
    for k, ds in enumerate(ET.parse(pvd).getroot().findall("./Collection/DataSet")):
        image = ET.parse(pvd.parent / ds.get("file")).getroot().find("ImageData")
        arrays = {el.get("Name"): (el, parse_array(el)) for el in image.iter("DataArray")}
        names.append(set(arrays))
        if k == 0:
            el, data = arrays["sd_um"]
            assert el.get("NumberOfComponents") == "3"
            sd = data.reshape(nz, ny, nx, 3)
            for comp, axis in ((0, 2), (1, 1), (2, 0)):
                np.testing.assert_array_equal(sd[..., comp], f.sd[axis])
    assert "sd_um" in names[0] and "sd_um" not in names[1]


def test_sd_shape_is_checked():
    f = make_field(0)
    with pytest.raises(ValueError, match="sd has shape"):
        dataclasses.replace(f, sd=np.zeros((3, 1, 1, 1)))
