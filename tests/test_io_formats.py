"""Channels by name, scenes, and microscope formats through the bioio reader.

Every file is written by the test with known voxel values (a ramp plus a per-channel,
per-time, per-scene offset), a known voxel size and channel names, so each read is checked
voxel for voxel against the array that was written. Tests of the bioio route skip unless the
``formats`` extra (and, for CZI, the pylibCZIrw writer) is installed.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import tifffile

from dvcpipe.errors import InputError
from dvcpipe.io import parse_channel, read_stack, read_stacks

SHAPE = (2, 2, 4, 5, 6)  # T, C, Z, Y, X
VS = (2.0, 0.5, 0.25)
NAMES = ["fibrin", "cell"]


def series(offset: int = 0) -> np.ndarray:
    ramp = np.arange(np.prod(SHAPE[2:]), dtype=np.uint16).reshape(SHAPE[2:])
    t = np.arange(SHAPE[0])[:, None, None, None, None] * 1000
    c = np.arange(SHAPE[1])[None, :, None, None, None] * 100
    return (ramp[None, None] + t + c + offset).astype(np.uint16)


def ome_meta(name: str = "Image") -> dict:
    return {"axes": "TCZYX", "PhysicalSizeZ": VS[0], "PhysicalSizeY": VS[1],
            "PhysicalSizeX": VS[2], "Name": name, "Channel": {"Name": NAMES}}


@pytest.fixture
def ome_tiff(tmp_path):
    path = tmp_path / "one.ome.tif"
    tifffile.imwrite(path, series(), metadata=ome_meta())
    return path


@pytest.fixture
def two_positions(tmp_path):
    path = tmp_path / "two.ome.tif"
    with tifffile.TiffWriter(path, ome=True) as tw:
        tw.write(series(0), metadata=ome_meta("pos1"))
        tw.write(series(7), metadata=ome_meta("pos2"))
    return path


def test_parse_channel():
    assert parse_channel("1") == 1 and parse_channel(" 0 ") == 0
    assert parse_channel("fibrin") == "fibrin"
    assert parse_channel("Alexa 488") == "Alexa 488"
    with pytest.raises(InputError, match="--channel"):
        parse_channel("  ")
    with pytest.raises(InputError, match=">= 0"):
        parse_channel("-1")


def test_tiff_channel_by_name(ome_tiff):
    data = series()
    by_name = read_stack(ome_tiff, channel="cell")
    np.testing.assert_array_equal(np.asarray(by_name.data), data[:, 1])
    assert by_name.info["channel"] == 1 and by_name.info["channel_name"] == "cell"
    assert read_stack(ome_tiff, channel="FIBRIN").info["channel"] == 0  # case folded
    np.testing.assert_array_equal(read_stack(ome_tiff, channel=1).data[1], data[1, 1])
    with pytest.raises(InputError, match=r"no channel named 'actin'.*'fibrin', 'cell'"):
        read_stack(ome_tiff, channel="actin")
    with pytest.raises(InputError, match=r"2 channels \('fibrin', 'cell'\)"):
        read_stack(ome_tiff)


def test_tiff_without_names_refuses_a_name(tmp_path):
    path = tmp_path / "plain.ome.tif"
    tifffile.imwrite(path, series(), metadata={"axes": "TCZYX"})
    with pytest.raises(InputError, match="names no channels"):
        read_stack(path, channel="fibrin", voxel_size=VS)


def test_tiff_scenes(two_positions):
    with pytest.raises(InputError, match=r"2 scenes \('pos1', 'pos2'\).*--scene"):
        read_stack(two_positions, channel=0)
    second = read_stack(two_positions, channel="cell", scene="pos2")
    np.testing.assert_array_equal(np.asarray(second.data), series(7)[:, 1])
    assert second.info["scene"] == "pos2" and second.voxel_size == pytest.approx(VS)
    np.testing.assert_array_equal(read_stack(two_positions, channel=0, scene=0).data[1],
                                  series(0)[1, 0])
    np.testing.assert_array_equal(read_stack(two_positions, channel=0, scene="1").data[0],
                                  series(7)[0, 0])
    with pytest.raises(InputError, match="no scene named 'pos3'"):
        read_stack(two_positions, channel=0, scene="pos3")
    with pytest.raises(InputError, match="out of range"):
        read_stack(two_positions, channel=0, scene=2)


def test_missing_extra_names_the_install(tmp_path, monkeypatch):
    path = tmp_path / "run.nd2"
    path.write_bytes(b"not really nd2")
    monkeypatch.setitem(sys.modules, "bioio", None)  # import bioio -> ImportError
    with pytest.raises(InputError, match=r'pip install "dvcpipe\[formats\]"'):
        read_stack(path)


# ----------------------------------------------------------------------- through bioio

def write_ome_zarr(path, data):
    from bioio_ome_zarr.writers import Channel, OMEZarrWriter

    writer = OMEZarrWriter(
        str(path), level_shapes=data.shape, dtype=data.dtype,
        channels=[Channel(label=n, color="FFFFFF") for n in NAMES],
        axes_names=["t", "c", "z", "y", "x"],
        axes_types=["time", "channel", "space", "space", "space"],
        axes_units=[None, None, "micrometer", "micrometer", "micrometer"],
        physical_pixel_size=[1.0, 1.0, *VS])
    writer.write_full_volume(data)


def test_ome_zarr(tmp_path):
    pytest.importorskip("bioio")
    pytest.importorskip("bioio_ome_zarr")
    path = tmp_path / "series.ome.zarr"
    data = series(3)
    write_ome_zarr(path, data)
    stack = read_stack(path, channel="fibrin")
    assert stack.shape == (2, 4, 5, 6)
    assert stack.voxel_size == pytest.approx(VS)
    assert stack.info["reader"] == ["bioio:bioio_ome_zarr"]
    np.testing.assert_array_equal(np.asarray(stack.data), data[:, 0])
    np.testing.assert_array_equal(read_stack(path, channel=1).data[1], data[1, 1])
    with pytest.raises(InputError, match=r"no channel named 'dapi'.*'fibrin', 'cell'"):
        read_stack(path, channel="dapi")
    with pytest.raises(InputError, match="TIFF files only"):
        read_stack(path, channel=0, axes="TCZYX")
    # Two OME-Zarr files as one series, like one file per time point.
    other = tmp_path / "later.ome.zarr"
    write_ome_zarr(other, series(9))
    both = read_stacks([path, other], channel="cell")
    assert both.shape == (4, 4, 5, 6)
    np.testing.assert_array_equal(both.data[2], series(9)[0, 1])


def test_bioio_route_scenes_and_channels(two_positions):
    # The same multi-position OME-TIFF, opened through bioio's reader instead of tifffile:
    # the scene and channel logic of the microscope formats, on a file a test can write.
    pytest.importorskip("bioio")
    pytest.importorskip("bioio_ome_tiff")
    from dvcpipe.io.formats import open_with_reader

    with pytest.raises(InputError, match=r"2 scenes .*--scene"):
        open_with_reader(two_positions, channel=0)
    part = open_with_reader(two_positions, channel="cell", scene=1)
    assert part.shape == (4, 5, 6) and len(part.loaders) == 2
    assert part.voxel_size == pytest.approx(VS) and part.channel == 1
    np.testing.assert_array_equal(part.loaders[1](), series(7)[1, 1])
    with pytest.raises(InputError, match="no channel named 'x'"):
        open_with_reader(two_positions, channel="x", scene=0)


def test_czi(tmp_path):
    pytest.importorskip("bioio_czi")
    pyczi = pytest.importorskip("pylibCZIrw.czi")
    path = tmp_path / "cells.czi"
    data = series(5)
    with pyczi.create_czi(str(path), exist_ok=True) as writer:
        for t in range(SHAPE[0]):
            for c in range(SHAPE[1]):
                for z in range(SHAPE[2]):
                    writer.write(data=data[t, c, z], plane={"T": t, "C": c, "Z": z})
        # CZI stores the scaling in metres, as Zeiss software writes it.
        writer.write_metadata(channel_names=dict(enumerate(NAMES)), scale_x=VS[2] * 1e-6,
                              scale_y=VS[1] * 1e-6, scale_z=VS[0] * 1e-6)
    stack = read_stack(path, channel="cell")
    assert stack.voxel_size == pytest.approx(VS)
    assert stack.shape == (2, 4, 5, 6)
    np.testing.assert_array_equal(np.asarray(stack.data), data[:, 1])
