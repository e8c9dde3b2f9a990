"""Cell centre from coordinates, from the cell channel, and from a mask."""

import numpy as np
import pytest
import tifffile
from scipy.ndimage import gaussian_filter

from dvcpipe.errors import InputError
from dvcpipe.io import read_mask
from dvcpipe.paths import (
    centre_from_channel,
    centre_from_coordinates,
    centre_from_mask,
)

VS = (2.0, 0.5, 0.5)  # anisotropic voxels, z 4x coarser, as on a confocal
SHAPE = (30, 80, 90)


def _ball(centre_um, radius_um, shape=SHAPE, vs=VS):
    z, y, x = np.meshgrid(*[np.arange(n) * d for n, d in zip(shape, vs, strict=True)],
                          indexing="ij")
    c = centre_um
    return (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 <= radius_um ** 2


def test_coordinates_um_and_voxels():
    b = centre_from_coordinates((20.0, 15.0, 10.0), VS, SHAPE)
    np.testing.assert_allclose(b.centre_um, (20.0, 15.0, 10.0))
    b = centre_from_coordinates((10, 30, 20), VS, SHAPE, units="voxel")
    np.testing.assert_allclose(b.centre_um, (20.0, 15.0, 10.0))
    assert b.radius_um is None and b.mask is None


@pytest.mark.parametrize("centre, units", [
    ((59.0, 10.0, 10.0), "um"),    # z extent is (30 - 1) * 2 = 58 µm
    ((-0.5, 10.0, 10.0), "um"),
    ((10, 80, 10), "voxel"),       # y index 80 is one past the last voxel
])
def test_coordinates_outside_volume(centre, units):
    with pytest.raises(InputError, match="outside the volume"):
        centre_from_coordinates(centre, VS, SHAPE, units=units)


def test_coordinates_bad_input():
    with pytest.raises(InputError, match="three numbers"):
        centre_from_coordinates((1.0, 2.0), VS, SHAPE)
    with pytest.raises(InputError, match="units"):
        centre_from_coordinates((1.0, 2.0, 3.0), VS, SHAPE, units="mm")


def test_channel_finds_blurred_cell_off_grid():
    rng = np.random.default_rng(3)
    true = np.array([27.3, 19.1, 24.6])  # µm, deliberately between voxel centres
    cell = _ball(true, 6.0).astype(np.float32)
    # A smaller bright blob elsewhere: the largest component must win.
    cell += _ball((12.0, 32.0, 36.0), 2.5).astype(np.float32)
    img = gaussian_filter(cell * 100.0, sigma=(0.5, 2.0, 2.0)) + 10.0
    img = rng.poisson(img).astype(np.float32)
    body = centre_from_channel(img, VS, sigma_um=1.0)
    # The segmented ball is symmetric about its true centre up to voxelisation and Poisson
    # noise at its edge; a quarter of the finest voxel (0.125 µm) is far above the bias of a
    # ~3000-voxel centroid and far below the distance to the distractor.
    np.testing.assert_allclose(body.centre_um, true, atol=0.25)
    # Otsu on a blurred edge cuts near half height, so the equivalent radius is within 10%.
    assert body.radius_um == pytest.approx(6.0, rel=0.1)
    assert body.mask.shape == SHAPE and body.method == "channel"


def test_channel_empty_or_bad():
    with pytest.raises(InputError, match="empty"):
        centre_from_channel(np.full(SHAPE, 7.0, np.float32), VS)
    with pytest.raises(InputError, match="3D"):
        centre_from_channel(np.zeros((5, 5)), VS)
    bad = np.ones(SHAPE, np.float32)
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        centre_from_channel(bad, VS)


def test_channel_input_not_modified():
    img = _ball((20.0, 20.0, 20.0), 5.0).astype(np.float32) * 50
    before = img.copy()
    centre_from_channel(img, VS)
    np.testing.assert_array_equal(img, before)


def test_mask_array_and_files(tmp_path):
    true = np.array([30.0, 20.0, 25.0])
    m = _ball(true, 5.0)
    # Exact centroid of the voxelised ball, computed independently of the module.
    expect = np.argwhere(m).mean(axis=0) * np.asarray(VS)
    b = centre_from_mask(m, VS)
    np.testing.assert_allclose(b.centre_um, expect, atol=1e-9)
    # The voxelised ball is symmetric about a centre between voxels to within half a voxel.
    assert np.all(np.abs(b.centre_um - true) <= 0.5 * np.asarray(VS))
    np.save(tmp_path / "m.npy", m)
    tifffile.imwrite(tmp_path / "m.tif", m.astype(np.uint8) * 255)
    for name in ("m.npy", "m.tif"):
        np.testing.assert_allclose(centre_from_mask(read_mask(tmp_path / name), VS).centre_um,
                                   expect)
    with pytest.raises(TypeError, match="read_mask"):
        centre_from_mask(tmp_path / "m.npy", VS)


def test_mask_errors():
    with pytest.raises(InputError, match="empty"):
        centre_from_mask(np.zeros(SHAPE, bool), VS)
    with pytest.raises(InputError, match="3D"):
        centre_from_mask(np.ones((4, 5), bool), VS)


def test_channel_bodies_lists_the_cells_largest_first():
    from dvcpipe.paths import channel_bodies

    shape = (20, 40, 40)
    z, y, x = np.meshgrid(*[np.arange(n, dtype=float) for n in shape], indexing="ij")
    vol = np.zeros(shape, np.float32)
    vol[(z - 10) ** 2 + (y - 10) ** 2 + (x - 28) ** 2 <= 9.0] = 50.0      # radius 3
    vol[(z - 10) ** 2 + (y - 28) ** 2 + (x - 12) ** 2 <= 16.0] = 50.0     # radius 4
    vol[2, 2, 2] = 50.0                                                   # a speck
    bodies = channel_bodies(vol, (1.0, 1.0, 1.0), sigma_um=0.0)
    # The speck is below a quarter of the largest body; the two balls remain, larger first.
    assert len(bodies) == 2
    np.testing.assert_allclose(bodies[0].centre_um, (10.0, 28.0, 12.0))
    np.testing.assert_allclose(bodies[1].centre_um, (10.0, 10.0, 28.0))
    assert bodies[0].radius_um > bodies[1].radius_um
    first = centre_from_channel(vol, (1.0, 1.0, 1.0), sigma_um=0.0)
    np.testing.assert_allclose(first.centre_um, bodies[0].centre_um)
