"""The centre of a cell: from given coordinates, from the cell channel, or from a mask.

Public surface
--------------
CellBody
    Centre (z, y, x) in µm, equivalent-sphere radius, the body mask, how it was found.
centre_from_coordinates(centre, voxel_size, shape, *, units="um")
centre_from_channel(volume, voxel_size, *, sigma_um=1.0)
channel_bodies(volume, voxel_size, *, sigma_um=1.0, min_fraction=0.25)
    Every body of the cell channel, largest first (the others are cells left out).
centre_from_mask(mask, voxel_size)

A mask file is read with `dvcpipe.io.read_mask` (paths imports no io).

Positions are in µm measured from the centre of voxel (0, 0, 0), like the grid of a
`DisplacementField`: a voxel index ``(iz, iy, ix)`` is at ``(iz * dz, iy * dy, ix * dx)``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal

import numpy as np

from dvcpipe.errors import InputError, check_voxel_size

__all__ = [
    "CellBody",
    "centre_from_channel",
    "channel_bodies",
    "centre_from_coordinates",
    "centre_from_mask",
]


@dataclass(frozen=True)
class CellBody:
    """Where a cell is.

    Attributes
    ----------
    centre_um : ndarray, float64, shape (3,)
        Centre (z, y, x) in µm from the centre of voxel (0, 0, 0).
    radius_um : float or None
        Radius of the sphere with the body's volume, µm; None when only a point was given.
    mask : ndarray of bool, shape (Z, Y, X), or None
        The cell body (True inside), when it was segmented or given.
    method : str
        ``"coordinates"``, ``"channel"`` or ``"mask"``.
    """

    centre_um: np.ndarray
    radius_um: float | None
    mask: np.ndarray | None
    method: str

    def __repr__(self) -> str:
        # A mask holds millions of voxels: its shape and size say which body this is.
        mask = ("None" if self.mask is None else
                f"<{'x'.join(map(str, self.mask.shape))} mask, "
                f"{int(np.count_nonzero(self.mask))} voxels>")
        radius = "None" if self.radius_um is None else f"{self.radius_um:.4g}"
        centre = ", ".join(f"{v:.4g}" for v in np.asarray(self.centre_um, dtype=float))
        return (f"CellBody(centre_um=({centre}), radius_um={radius}, mask={mask}, "
                f"method={self.method!r})")


def _voxel_size(voxel_size) -> np.ndarray:
    return np.asarray(check_voxel_size(voxel_size), dtype=np.float64)


def _check_inside(centre_um: np.ndarray, voxel_size: np.ndarray, shape) -> None:
    extent = (np.asarray(shape, dtype=np.float64) - 1.0) * voxel_size
    if np.any(centre_um < 0) or np.any(centre_um > extent):
        raise InputError(
            "cell centre (z, y, x) = ({:.2f}, {:.2f}, {:.2f}) µm is outside the volume, "
            "which spans 0..{:.2f}, 0..{:.2f}, 0..{:.2f} µm".format(*centre_um, *extent)
        )


def centre_from_coordinates(
    centre,
    voxel_size,
    shape: tuple[int, int, int],
    *,
    units: Literal["um", "voxel"] = "um",
) -> CellBody:
    """A centre given by the user.

    Parameters
    ----------
    centre : sequence of 3 floats
        (z, y, x), in µm (``units="um"``) from the centre of voxel (0, 0, 0), or in voxel
        indices (``units="voxel"``; fractional indices allowed).
    voxel_size : sequence of 3 floats
        (dz, dy, dx) in µm.
    shape : tuple of 3 ints
        Shape (Z, Y, X) of the volume the centre must lie in.
    units : {"um", "voxel"}

    Raises
    ------
    InputError
        The centre is not three finite numbers, or lies outside the volume.
    """
    vs = _voxel_size(voxel_size)
    c = np.asarray(centre, dtype=np.float64)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise InputError(f"cell centre must be three numbers (z, y, x), got {centre!r}")
    if units == "voxel":
        c = c * vs
    elif units != "um":
        raise InputError(f"centre units must be 'um' or 'voxel', got {units!r}")
    _check_inside(c, vs, shape)
    return CellBody(centre_um=c, radius_um=None, mask=None, method="coordinates")


def _largest_component(mask: np.ndarray) -> np.ndarray:
    from skimage.measure import label

    labels = label(mask, connectivity=1)
    if labels.max() == 0:
        return np.zeros_like(mask, dtype=bool)
    counts = np.bincount(labels.ravel())
    counts[0] = 0
    return labels == int(np.argmax(counts))


def _body(mask: np.ndarray, vs: np.ndarray, method: str) -> CellBody:
    idx = np.argwhere(mask)
    centre = idx.mean(axis=0, dtype=np.float64) * vs
    radius = float((3.0 * len(idx) * np.prod(vs) / (4.0 * np.pi)) ** (1.0 / 3.0))
    return CellBody(centre_um=centre, radius_um=radius, mask=mask, method=method)


def centre_from_channel(volume: np.ndarray, voxel_size, *, sigma_um: float = 1.0) -> CellBody:
    """Segment the cell in its own channel and return its centroid.

    The volume is smoothed by a Gaussian of `sigma_um` (converted to voxels per axis, so
    anisotropic voxels are smoothed isotropically in space), thresholded by Otsu's method,
    and the largest 6-connected foreground component is the cell body.

    Parameters
    ----------
    volume : ndarray, shape (Z, Y, X)
        Cell-channel intensities (any real dtype; not modified).
    voxel_size : sequence of 3 floats
        (dz, dy, dx) in µm.
    sigma_um : float
        Smoothing length in µm; 0 disables smoothing.

    Raises
    ------
    InputError
        The channel is not 3D, is empty (constant or non-finite), or has no foreground.
    """
    vs = _voxel_size(voxel_size)
    return _body(_largest_component(_foreground(volume, vs, sigma_um)), vs, "channel")


def channel_bodies(volume: np.ndarray, voxel_size, *, sigma_um: float = 1.0,
                   min_fraction: float = 0.25) -> list[CellBody]:
    """Every body of the cell channel at least `min_fraction` of the largest, largest first.

    The segmentation of `centre_from_channel` (whose body is the first here); the others
    are cells it leaves out, whose fields still reach the first one's paths.

    Parameters
    ----------
    volume, voxel_size, sigma_um
        As in `centre_from_channel`.
    min_fraction : float
        Smallest body kept, as a fraction of the largest's voxel count (smaller pieces are
        noise or fragments).

    Returns
    -------
    list of CellBody

    Raises
    ------
    InputError
        As `centre_from_channel`.
    """
    from skimage.measure import label

    vs = _voxel_size(voxel_size)
    labels = label(_foreground(volume, vs, sigma_um), connectivity=1)
    counts = np.bincount(labels.ravel())
    counts[0] = 0
    order = [int(k) for k in np.argsort(-counts, kind="stable")
             if counts[k] > 0 and counts[k] >= min_fraction * counts.max()]
    return [_body(labels == k, vs, "channel") for k in order]


def _foreground(volume: np.ndarray, vs: np.ndarray, sigma_um: float) -> np.ndarray:
    """The smoothed, Otsu-thresholded cell channel (bool); raises on an unusable channel."""
    from scipy.ndimage import gaussian_filter
    from skimage.filters import threshold_otsu

    vol = np.asarray(volume)
    if vol.ndim != 3:
        raise InputError(f"cell channel must be a 3D (z, y, x) volume, got shape {vol.shape}")
    vol = vol.astype(np.float32, copy=True)
    if not np.all(np.isfinite(vol)):
        raise InputError("cell channel contains NaN or infinite values")
    if sigma_um < 0:
        raise InputError(f"smoothing sigma must be >= 0 µm, got {sigma_um}")
    if sigma_um > 0:
        vol = gaussian_filter(vol, sigma=sigma_um / vs, mode="nearest")
    lo, hi = float(vol.min()), float(vol.max())
    # Below this contrast Otsu splits noise, not a cell: call the channel empty.
    if not hi - lo > 1e-6 * max(abs(hi), abs(lo), 1.0):
        raise InputError("cell channel is empty (constant intensity): no cell to segment")
    fg = vol > threshold_otsu(vol)
    if not fg.any():
        raise InputError("cell channel has no foreground above the Otsu threshold")
    return fg


def centre_from_mask(mask, voxel_size) -> CellBody:
    """Centroid of the largest connected component of a cell mask.

    Parameters
    ----------
    mask : ndarray of bool, shape (Z, Y, X)
        True (nonzero) inside the cell; read a mask file with `dvcpipe.io.read_mask`.
    voxel_size : sequence of 3 floats
        (dz, dy, dx) in µm.

    Raises
    ------
    InputError
        The mask is not 3D or is empty.
    """
    vs = _voxel_size(voxel_size)
    if isinstance(mask, str | os.PathLike):
        raise TypeError("centre_from_mask takes an array; read the file with "
                        "dvcpipe.io.read_mask first")
    m = np.asarray(mask)
    if m.ndim != 3:
        raise InputError(f"cell mask must be 3D (z, y, x), got shape {m.shape}")
    body = _largest_component(m != 0)
    if not body.any():
        raise InputError("cell mask is empty: no voxel is inside the cell")
    return _body(body, vs, "mask")
