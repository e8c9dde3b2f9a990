"""Reading stacks: axes, channels, voxel size from OME / ImageJ / the user, lazy access, errors.

Every file is written here with tifffile from a known array, so the expected volume and
calibration are known exactly: comparisons are exact (array_equal) and voxel sizes are
checked to float rounding (the ImageJ resolution tag is a rational number).
"""

from __future__ import annotations

import numpy as np
import pytest
import tifffile

from dvcpipe.errors import InputError
from dvcpipe.io.stacks import read_mask, read_stack, read_stacks, unit_to_um


@pytest.fixture
def tczyx():
    rng = np.random.default_rng(1)
    return rng.integers(0, 4000, size=(3, 2, 5, 6, 7)).astype(np.uint16)


def write_ome(path, data, axes, *, compression=None, **phys):
    tifffile.imwrite(path, data, compression=compression, metadata={"axes": axes, **phys})
    return path


def test_ome_tczyx_channel_and_units(tmp_path, tczyx):
    path = write_ome(tmp_path / "s.ome.tif", tczyx, "TCZYX", PhysicalSizeZ=1500,
                     PhysicalSizeZUnit="nm", PhysicalSizeY=0.25, PhysicalSizeYUnit="micron",
                     PhysicalSizeX=0.25)  # no unit: OME's default, µm
    stack = read_stack(path, channel=1)
    assert stack.shape == (3, 5, 6, 7)
    assert stack.axes == "TCZYX"
    assert stack.voxel_size == pytest.approx((1.5, 0.25, 0.25), rel=1e-12)
    assert stack.info["voxel_size_source"].startswith("OME")
    assert stack.info["reader"] == ["memmap"]
    for t in range(3):
        np.testing.assert_array_equal(stack.data[t], tczyx[t, 1])
    np.testing.assert_array_equal(np.asarray(stack.data), tczyx[:, 1])


def test_compressed_file_is_read_through_zarr_one_volume_at_a_time(tmp_path, tczyx):
    path = write_ome(tmp_path / "c.ome.tif", tczyx, "TCZYX", compression="zlib",
                     PhysicalSizeZ=2.0, PhysicalSizeY=0.5, PhysicalSizeX=0.5)
    stack = read_stack(path, channel=0)
    assert stack.info["reader"] == ["zarr"]
    np.testing.assert_array_equal(stack.data[2], tczyx[2, 0])
    np.testing.assert_array_equal(stack.data[-1, 1], tczyx[2, 0, 1])
    assert len(stack.data[1:]) == 2
    np.testing.assert_array_equal(stack.data[1:][0], tczyx[1, 0])


def test_imagej_hyperstack_spacing_and_resolution(tmp_path, tczyx):
    tzcyx = np.ascontiguousarray(tczyx.transpose(0, 2, 1, 3, 4))
    path = tmp_path / "ij.tif"
    # resolution is pixels per unit; unit "mm" checks the conversion to µm.
    tifffile.imwrite(path, tzcyx, imagej=True, resolution=(1 / 0.0004, 1 / 0.0003),
                     metadata={"axes": "TZCYX", "spacing": 0.002, "unit": "mm"})
    stack = read_stack(path, channel=1)
    assert stack.axes == "TZCYX"
    assert stack.voxel_size == pytest.approx((2.0, 0.3, 0.4), rel=1e-6)
    assert stack.info["voxel_size_source"].startswith("ImageJ")
    np.testing.assert_array_equal(stack.data[1], tczyx[1, 1])


def test_bare_3d_is_zyx_and_needs_user_voxel_size(tmp_path, tczyx):
    path = tmp_path / "bare.tif"
    tifffile.imwrite(path, tczyx[0, 0])
    with pytest.raises(InputError, match="no voxel size"):
        read_stack(path)
    stack = read_stack(path, voxel_size=(2, 0.5, 0.5))
    assert stack.shape == (1, 5, 6, 7) and stack.axes == "ZYX"
    assert stack.voxel_size == (2.0, 0.5, 0.5)
    assert stack.info["voxel_size_source"] == "user"


def test_user_voxel_size_overrides_file_and_says_so(tmp_path, tczyx):
    path = write_ome(tmp_path / "s.ome.tif", tczyx[:, 0], "TZYX", PhysicalSizeZ=1.0,
                     PhysicalSizeY=0.2, PhysicalSizeX=0.2)
    stack = read_stack(path, voxel_size=(3, 1, 1))
    assert stack.voxel_size == (3.0, 1.0, 1.0)
    assert "overrides" in stack.info["voxel_size_source"]
    assert read_stack(path).voxel_size == pytest.approx((1.0, 0.2, 0.2))


def test_bare_4d_needs_axes(tmp_path, tczyx):
    path = tmp_path / "bare4.tif"
    tifffile.imwrite(path, tczyx[:, 0])
    with pytest.raises(InputError, match="axes"):
        read_stack(path, voxel_size=(1, 1, 1))
    stack = read_stack(path, voxel_size=(1, 1, 1), axes="TZYX")
    assert stack.shape == (3, 5, 6, 7)
    np.testing.assert_array_equal(stack.data[2], tczyx[2, 0])
    stack = read_stack(path, voxel_size=(1, 1, 1), axes="CZYX", channel=2)
    assert stack.shape == (1, 5, 6, 7)
    np.testing.assert_array_equal(stack.data[0], tczyx[2, 0])
    with pytest.raises(InputError, match="axes"):
        read_stack(path, voxel_size=(1, 1, 1), axes="ZYX")


def test_channels_must_be_chosen(tmp_path, tczyx):
    path = write_ome(tmp_path / "s.ome.tif", tczyx[0], "CZYX", PhysicalSizeZ=1.0,
                     PhysicalSizeY=0.2, PhysicalSizeX=0.2)
    with pytest.raises(InputError, match="2 channels"):
        read_stack(path)
    with pytest.raises(InputError, match="out of range"):
        read_stack(path, channel=2)
    np.testing.assert_array_equal(read_stack(path, channel=1).data[0], tczyx[0, 1])


def test_one_file_per_time_point(tmp_path, tczyx):
    paths = [write_ome(tmp_path / f"t{t}.ome.tif", tczyx[t], "CZYX", PhysicalSizeZ=1.0,
                       PhysicalSizeY=0.2, PhysicalSizeX=0.2) for t in range(3)]
    stack = read_stacks(paths, channel=0)
    assert stack.shape == (3, 5, 6, 7)
    assert stack.info["files"] == [str(p) for p in paths]
    for t in range(3):
        np.testing.assert_array_equal(stack.data[t], tczyx[t, 0])


def test_time_files_must_agree(tmp_path, tczyx):
    a = write_ome(tmp_path / "a.ome.tif", tczyx[0, 0], "ZYX", PhysicalSizeZ=1.0,
                  PhysicalSizeY=0.2, PhysicalSizeX=0.2)
    b = write_ome(tmp_path / "b.ome.tif", tczyx[0, 0, :4], "ZYX", PhysicalSizeZ=1.0,
                  PhysicalSizeY=0.2, PhysicalSizeX=0.2)
    c = write_ome(tmp_path / "c.ome.tif", tczyx[1, 0], "ZYX", PhysicalSizeZ=2.0,
                  PhysicalSizeY=0.2, PhysicalSizeX=0.2)
    with pytest.raises(InputError, match="shape"):
        read_stacks([a, b])
    with pytest.raises(InputError, match="voxel size"):
        read_stacks([a, c])


@pytest.mark.parametrize("case", ["missing", "garbage", "2d", "nan", "empty"])
def test_bad_input_is_one_line_input_error(tmp_path, tczyx, case, caplog):
    path = tmp_path / "x.tif"
    if case == "garbage":
        path.write_bytes(b"II*\x00" + b"\xff" * 64)
    elif case == "empty":
        path.write_bytes(b"")
    elif case == "2d":
        tifffile.imwrite(path, tczyx[0, 0, 0])
    elif case == "nan":
        vol = tczyx[0, 0].astype(np.float32)
        vol[2, 3, 4] = np.nan
        tifffile.imwrite(path, vol)
    with pytest.raises(InputError) as err:
        stack = read_stack(path, voxel_size=(1, 1, 1))
        stack.check_finite()
    assert "\n" not in str(err.value)
    assert str(path) in str(err.value)
    # tifffile's own warnings about the damage go into the message, not onto stderr
    assert not [r for r in caplog.records if r.name == "tifffile"]


@pytest.mark.parametrize("bad", [(1, 1), (1, 0, 1), (1, -2, 1), (1, np.nan, 1), ("a", 1, 1)])
def test_bad_voxel_size(tmp_path, tczyx, bad):
    path = tmp_path / "bare.tif"
    tifffile.imwrite(path, tczyx[0, 0])
    with pytest.raises(InputError, match="voxel size"):
        read_stack(path, voxel_size=bad)


def test_units_normalised():
    for unit, factor in [("µm", 1), ("μm", 1), ("um", 1), ("micron", 1), ("Microns", 1),
                         ("nm", 1e-3), ("mm", 1e3), ("m", 1e6), ("\\u00B5m", 1)]:
        assert unit_to_um(unit, "here") == factor
    with pytest.raises(InputError, match="furlong"):
        unit_to_um("furlong", "here")


def test_read_mask(tmp_path, tczyx):
    mask = np.zeros((5, 6, 7), np.uint8)
    mask[1:3, 2:4, 3:6] = 255
    path = tmp_path / "mask.tif"
    tifffile.imwrite(path, mask)
    got = read_mask(path, (5, 6, 7))
    assert got.dtype == bool
    np.testing.assert_array_equal(got, mask > 0)
    with pytest.raises(InputError, match="shape"):
        read_mask(path, (5, 6, 8))


def test_read_mask_numpy_formats_and_errors(tmp_path):
    mask = np.zeros((4, 5, 6), np.int16)
    mask[1, 2:4, 0] = -3  # nonzero, negative too, counts as masked
    np.save(tmp_path / "m.npy", mask[np.newaxis])  # a leading singleton axis is dropped
    np.savez(tmp_path / "one.npz", anything=mask)
    np.savez(tmp_path / "named.npz", other=np.ones(3), mask=mask)
    for name in ("m.npy", "one.npz", "named.npz"):
        got = read_mask(tmp_path / name, (4, 5, 6))
        assert got.dtype == bool and got.sum() == 2
        np.testing.assert_array_equal(got, mask != 0)
    assert read_mask(tmp_path / "m.npy").shape == (4, 5, 6)  # the shape check is optional
    np.savez(tmp_path / "two.npz", a=mask, b=mask)
    with pytest.raises(InputError, match="none is named 'mask'"):
        read_mask(tmp_path / "two.npz")
    with pytest.raises(InputError, match="not found"):
        read_mask(tmp_path / "missing.npy")
    (tmp_path / "m.txt").write_text("1")
    with pytest.raises(InputError, match="unknown format"):
        read_mask(tmp_path / "m.txt")
    np.save(tmp_path / "flat.npy", np.ones((4, 5), bool))
    with pytest.raises(InputError, match="3D"):
        read_mask(tmp_path / "flat.npy")
    np.save(tmp_path / "obj.npy", np.array([None, 1], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="cannot read mask"):  # no pickle, ever
        read_mask(tmp_path / "obj.npy")
    bad = np.zeros((4, 5, 6), np.float32)
    bad[0, 0, 0] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    with pytest.raises(InputError, match="NaN"):
        read_mask(tmp_path / "nan.npy")


@pytest.mark.parametrize("compression", [None, "zlib"])
def test_one_time_point_is_read_without_loading_the_series(tmp_path, compression):
    import tracemalloc

    rng = np.random.default_rng(2)
    data = rng.integers(0, 4000, size=(40, 16, 64, 64)).astype(np.uint16)  # 5.2 MB
    path = write_ome(tmp_path / "long.ome.tif", data, "TZYX", compression=compression,
                     PhysicalSizeZ=1.0, PhysicalSizeY=0.2, PhysicalSizeX=0.2)
    stack = read_stack(path)
    tracemalloc.start()
    try:
        vol = stack.data[13]
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    np.testing.assert_array_equal(vol, data[13])
    # One volume is 1/40 of the series (131 kB); zarr and the decoder add a few buffers of
    # that size (~0.6 MB measured), far below the 5.2 MB that loading the series takes.
    assert peak < data.nbytes / 4, (stack.info["reader"], peak)
