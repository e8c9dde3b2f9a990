"""Confocal stacks: axes, channel, scene, voxel size, lazy per-time-point reading.

Public surface
--------------
Stack
    A time series of ZYX volumes: ``data`` (T, Z, Y, X), read one volume at a time,
    ``voxel_size`` (dz, dy, dx) in µm, ``source``, ``axes``, ``info``.
read_stack(path, *, channel=None, voxel_size=None, axes=None, scene=None) -> Stack
    One file holding one volume (ZYX, CZYX) or a time series (TZYX, TCZYX): TIFF (tifffile),
    or ``.nd2`` / ``.czi`` / ``.lif`` / OME-Zarr through bioio (`dvcpipe.io.formats`).
read_stacks(paths, *, channel=None, voxel_size=None, axes=None, scene=None) -> Stack
    One file per time point (or several multi-time files), concatenated along T.
read_mask(path, shape=None) -> ndarray of bool
    The package's one mask reader: ``.npy``, ``.npz`` or TIFF, nonzero = True, optionally
    checked against the stack's volume shape.
parse_channel(text) -> int | str
    A ``--channel`` argument: an index ("1") or a channel name ("fibrin").
StackData
    The (T, Z, Y, X) array-like behind ``Stack.data``.
unit_to_um(unit, where) -> float
    Length-unit names (µm, um, micron, nm, mm, ...) to a factor to µm.

`channel` is an index or a channel name from the file's metadata (OME ``Channel/@Name``,
or the reader's channel names); an unknown name is an `InputError` listing the names.
`scene` picks one OME image (a position) of a multi-image OME-TIFF, or one scene of a
microscope file; a file with several needs it.

Axes come from the file (OME-XML or ImageJ hyperstack metadata, or a tifffile ``axes``
description); a bare 3D TIFF is ZYX; anything else without axis metadata needs `axes`.
The voxel size comes from OME ``PhysicalSize{Z,Y,X}`` (units normalised to µm), else from
ImageJ ``spacing`` plus the X/YResolution tags in ImageJ's ``unit``, else from `voxel_size`.
An explicit `voxel_size` overrides the file's, and ``info["voxel_size_source"]`` says so.

Data are memory-mapped when the file is uncompressed and contiguous, read through a zarr view
of the TIFF otherwise, so indexing one time point reads only that volume.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import threading
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from dvcpipe.errors import InputError, check_voxel_size
from dvcpipe.io._volumes import _channel_index, _FileVolumes, _scene_index
from dvcpipe.io.formats import open_with_reader

__all__ = ["Stack", "StackData", "parse_channel", "read_mask", "read_stack", "read_stacks",
           "unit_to_um"]

# Length units as written by OME, ImageJ and microscope software, in µm. Keys are lower case.
_UNIT_UM = {
    "µm": 1.0, "μm": 1.0, "um": 1.0, "micron": 1.0, "microns": 1.0, "micrometer": 1.0,
    "micrometers": 1.0, "micrometre": 1.0, "micrometres": 1.0, "\\u00b5m": 1.0,
    "nm": 1e-3, "nanometer": 1e-3, "nanometers": 1e-3, "nanometre": 1e-3, "nanometres": 1e-3,
    "pm": 1e-6, "å": 1e-4, "angstrom": 1e-4,
    "mm": 1e3, "millimeter": 1e3, "millimeters": 1e3, "millimetre": 1e3, "millimetres": 1e3,
    "cm": 1e4, "centimeter": 1e4, "centimetre": 1e4,
    "m": 1e6, "meter": 1e6, "meters": 1e6, "metre": 1e6, "metres": 1e6,
}
# ImageJ writes these when a stack carries no calibration.
_UNCALIBRATED = {"", "pixel", "pixels", "px", "none"}
_KNOWN_AXES = set("TCZYXS")


def unit_to_um(unit: str, where: str) -> float:
    """Factor converting a length in `unit` to µm; `InputError` naming `where` if unknown."""
    key = unit.strip().lower()
    if key not in _UNIT_UM:
        raise InputError(f"{where}: unknown length unit {unit!r} (expected µm, nm, mm, ...)")
    return _UNIT_UM[key]


class StackData:
    """A (T, Z, Y, X) array-like that reads one time point per index.

    ``data[t]`` returns the ZYX volume of time point `t` as an ndarray of the file's dtype
    (a read-only memory-mapped view when the file allows), reading only that volume;
    floating-point volumes are checked for NaN/Inf as they are read.
    ``np.asarray(data)`` loads everything. Slices along T give another `StackData`.
    """

    def __init__(self, loaders: Sequence[Callable[[], np.ndarray]], shape: tuple[int, ...],
                 dtype: np.dtype, names: Sequence[str]):
        self._loaders = list(loaders)
        self._names = list(names)
        self.shape = (len(self._loaders), *shape)
        self.dtype = np.dtype(dtype)

    @property
    def ndim(self) -> int:
        """Always 4: (time, z, y, x)."""
        return 4

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key):
        if isinstance(key, slice):
            idx = range(len(self))[key]
            return StackData([self._loaders[i] for i in idx], self.shape[1:], self.dtype,
                             [self._names[i] for i in idx])
        rest = ()
        if isinstance(key, tuple):
            key, rest = key[0], key[1:]
        t = int(key)
        if not -len(self) <= t < len(self):
            raise IndexError(f"time index {t} out of range for {len(self)} time points")
        t %= len(self)
        volume = np.asarray(self._loaders[t]())
        if volume.shape != self.shape[1:]:
            raise InputError(f"{self._names[t]}: volume has shape {volume.shape}, "
                             f"expected {self.shape[1:]}")
        if volume.dtype.kind in "fc" and not np.isfinite(volume).all():
            raise InputError(f"{self._names[t]}: volume contains NaN or Inf values")
        return volume[rest] if rest else volume

    def __iter__(self):
        for t in range(len(self)):
            yield self[t]

    def __array__(self, dtype=None, copy=None):
        out = np.empty(self.shape, dtype=dtype or self.dtype)
        for t in range(len(self)):
            out[t] = self[t]
        return out

    def __repr__(self) -> str:
        return f"StackData(shape={self.shape}, dtype={self.dtype})"


@dataclass
class Stack:
    """A time series of 3D volumes with its voxel size.

    Attributes
    ----------
    data : StackData
        Shape (T, Z, Y, X); ``data[t]`` reads time point `t` only.
    voxel_size : tuple of float
        (dz, dy, dx) in µm.
    source : str
        The file name, or the file names joined by ", ".
    axes : str
        Axes of the source file(s) as read (e.g. ``"TCZYX"``).
    info : dict
        ``voxel_size_source`` (where the voxel size came from), ``files``, ``channel`` (the
        index read), ``channel_name`` (its name in the file, or None), ``scene`` (the name of
        the scene read, or None), ``reader`` per file (``"memmap"``, ``"zarr"`` or
        ``"bioio:<plugin>"``), ``dtype``.
    """

    data: StackData
    voxel_size: tuple[float, float, float]
    source: str
    axes: str
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """(T, Z, Y, X)."""
        return self.data.shape

    def __len__(self) -> int:
        return len(self.data)

    def check_finite(self) -> None:
        """Read every time point once (one at a time) and raise `InputError` on NaN/Inf."""
        if self.data.dtype.kind in "fc":
            for _ in self.data:
                pass


def read_stack(path: str | os.PathLike, *, channel: int | str | None = None,
               voxel_size: Sequence[float] | None = None,
               axes: str | None = None, scene: int | str | None = None) -> Stack:
    """Read one image file (ZYX, CZYX, TZYX or TCZYX) as a lazy `Stack`.

    Parameters
    ----------
    path : path-like
        An OME-TIFF, ImageJ hyperstack or plain multi-page TIFF (read by tifffile); or a
        Nikon ``.nd2``, Zeiss ``.czi``, Leica ``.lif`` file or an OME-Zarr directory
        (``.zarr``), read through bioio (``pip install "dvcpipe[formats]"``).
    channel : int or str, optional
        The matrix channel, by index or by name (e.g. ``"fibrin"``, as the file's channel
        metadata names it); required when the file has more than one channel.
    voxel_size : sequence of 3 float, optional
        (dz, dy, dx) in µm. Used when the file has no calibration; overrides the file's when
        given.
    axes : str, optional
        TIFF only. Axis letters of the file's (squeezed) data, from ``T C Z Y X`` (and ``S``
        for samples, treated as channels), e.g. ``"TZYX"``. Needed for a bare TIFF with more
        than three dimensions; overrides the file's own axes.
    scene : int or str, optional
        The scene (position, OME image, CZI scene, LIF series) to read, by index or name;
        required when the file holds more than one.

    Returns
    -------
    Stack
        ``data`` has shape (T, Z, Y, X), T = 1 for a single volume.

    Raises
    ------
    InputError
        Missing or unreadable file, 2D data, ambiguous axes, channel missing, out of range
        or of unknown name, scene missing or unknown, no voxel size anywhere, unknown units,
        a microscope format without the ``formats`` extra.
    """
    return read_stacks([path], channel=channel, voxel_size=voxel_size, axes=axes,
                       scene=scene)


def read_stacks(paths: Sequence[str | os.PathLike], *, channel: int | str | None = None,
                voxel_size: Sequence[float] | None = None,
                axes: str | None = None, scene: int | str | None = None) -> Stack:
    """Read several image files as one time series, in the given order.

    Each file contributes its time points (one for a ZYX or CZYX file). Every file must have
    the same volume shape and, where calibrated, the same voxel size. Parameters are as in
    `read_stack`; `channel` and `scene` apply to every file.

    Returns
    -------
    Stack
        ``data`` has shape (T, Z, Y, X), T = total number of time points.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise InputError("no input stacks given")
    user_vs = check_voxel_size(voxel_size) if voxel_size is not None else None
    parts = [_open_volumes(p, channel=channel, axes=axes, scene=scene) for p in paths]

    first = parts[0]
    for p, part in zip(paths[1:], parts[1:], strict=True):
        if part.shape != first.shape:
            raise InputError(f"{p}: volume shape {part.shape} differs from {paths[0]}'s "
                             f"{first.shape}")
    calibrated = [(p, part.voxel_size) for p, part in zip(paths, parts, strict=True)
                  if part.voxel_size is not None]
    for p, vs in calibrated[1:]:
        # A voxel size given by the user overrides every file's: a mismatch is moot.
        if user_vs is None and not np.allclose(vs, calibrated[0][1], rtol=1e-6):
            raise InputError(f"{p}: voxel size {_fmt(vs)} µm differs from "
                             f"{calibrated[0][0]}'s {_fmt(calibrated[0][1])} µm")

    if user_vs is not None:
        vs = user_vs
        note = "user"
        found = sorted({_fmt(v) for _, v in calibrated})
        if found:
            note = (f"user (overrides the file's {found[0]} µm)" if len(found) == 1 else
                    f"user (overrides the files' {', '.join(found)} µm)")
    elif calibrated:
        vs = calibrated[0][1]
        note = parts[paths.index(calibrated[0][0])].voxel_note
    else:
        hints = "; ".join(sorted({part.voxel_note for part in parts if part.voxel_note}))
        raise InputError(f"{paths[0]}: no voxel size in the file"
                         + (f" ({hints})" if hints else "")
                         + "; pass voxel_size / --voxel-size DZ DY DX in µm")

    loaders, names = [], []
    for p, part in zip(paths, parts, strict=True):
        loaders += part.loaders
        names += [f"{p} (time point {t})" if len(part.loaders) > 1 else str(p)
                  for t in range(len(part.loaders))]
    dtype = np.result_type(*[part.dtype for part in parts])
    data = StackData(loaders, first.shape, dtype, names)
    info = {
        "voxel_size_source": note,
        "files": [str(p) for p in paths],
        "channel": first.channel,
        "channel_name": first.channel_name,
        "scene": first.scene,
        "reader": [part.reader for part in parts],
        "dtype": str(dtype),
    }
    return Stack(data=data, voxel_size=vs, source=", ".join(str(p) for p in paths),
                 axes=first.axes, info=info)


def read_mask(path: str | os.PathLike, shape: Sequence[int] | None = None) -> np.ndarray:
    """Read a 3D mask: nonzero voxels are True ("masked"; what that means is the caller's).

    The one mask reader of the package: the correlation mask (True = excluded from
    correlation) and the cell mask (True = inside the cell) are both read here.

    Parameters
    ----------
    path : path-like
        ``.npy``; ``.npz`` (its only array, or the one named ``mask``); or a single-volume,
        single-channel TIFF (``.tif``, ``.tiff``; axes from its metadata as in
        `read_stack`). Singleton axes are dropped.
    shape : sequence of 3 int, optional
        The (Z, Y, X) shape the mask must have (the stack's volume shape).

    Returns
    -------
    ndarray of bool, shape (Z, Y, X)

    Raises
    ------
    InputError
        Missing file, unknown suffix, unreadable content, not one 3D volume, NaN/Inf
        values, or a shape other than `shape`.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mask not found: {path}")
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        part = _open_volumes(path, channel=None, axes=None, scene=None)
        if len(part.loaders) != 1:
            raise InputError(f"{path}: a mask must be one ZYX volume, found "
                             f"{len(part.loaders)} time points")
        mask = np.asarray(part.loaders[0]())
    elif suffix in (".npy", ".npz"):
        mask = np.squeeze(_load_numpy_mask(path))
    else:
        raise InputError(f"mask {path}: unknown format (use .npy, .npz or .tif)")
    if mask.ndim != 3:
        raise InputError(f"mask {path} must be 3D (z, y, x), got shape {mask.shape}")
    if shape is not None and mask.shape != tuple(shape):
        raise InputError(f"{path}: mask shape {mask.shape} differs from the stack's "
                         f"{tuple(shape)}")
    if mask.dtype.kind in "fc" and not np.isfinite(mask).all():
        raise InputError(f"{path}: mask contains NaN or Inf values")
    return mask != 0


def _load_numpy_mask(path: Path) -> np.ndarray:
    try:
        if path.suffix.lower() == ".npy":
            return np.load(path, allow_pickle=False)
        with np.load(path, allow_pickle=False) as npz:
            if not npz.files:
                raise InputError(f"mask {path} holds no array")
            if len(npz.files) > 1 and "mask" not in npz.files:
                raise InputError(f"mask {path} holds several arrays ({', '.join(npz.files)}) "
                                 "and none is named 'mask'")
            return npz["mask" if "mask" in npz.files else npz.files[0]]
    except InputError:
        raise
    except Exception as exc:  # not a numpy file, a pickled object array, a damaged zip
        raise InputError(f"cannot read mask {path}: {type(exc).__name__}: {exc}") from None


# Voxel edges of light microscopy, in µm; outside, the unit was most likely mistaken.
PLAUSIBLE_VOXEL_UM = (0.01, 100.0)


def implausible_voxel_size(voxel_size: Sequence[float], where: str) -> str | None:
    """A one-line warning if a voxel edge lies outside `PLAUSIBLE_VOXEL_UM`, else None.

    A size of 1e-6 is metres typed where µm are meant (or 1000, nm): every length in µm,
    the window, the grid and the displacements, would be off by that factor.
    """
    lo, hi = PLAUSIBLE_VOXEL_UM
    if all(lo <= v <= hi for v in voxel_size):
        return None
    return (f"WARNING: {where}: voxel size {_fmt(voxel_size)} µm is outside {lo:g}-{hi:g} "
            "µm, implausible for a confocal stack; voxel sizes are in µm (1e-6 is a metre "
            "value, 1000 a nanometre one): check --voxel-size or the file's calibration")


def _fmt(vs: Sequence[float]) -> str:
    return "(" + ", ".join(f"{v:g}" for v in vs) + ")"



def parse_channel(text: str) -> int | str:
    """A ``--channel`` argument: a channel index (``"1"`` -> 1) or a channel name.

    Raises
    ------
    InputError
        Empty text, or a negative index.
    """
    value = str(text).strip()
    if not value:
        raise InputError("--channel: give a channel index (0, 1, ...) or a channel name")
    if re.fullmatch(r"[+-]?\d+", value):
        index = int(value)
        if index < 0:
            raise InputError(f"--channel {text}: a channel index must be >= 0")
        return index
    return value


# Formats read through bioio (suffix -> the plugin that reads it).
_READER_FORMATS = {".nd2": "bioio-nd2", ".czi": "bioio-czi", ".lif": "bioio-lif",
                   ".zarr": "bioio-ome-zarr"}


def _uses_reader(path: Path) -> bool:
    return path.suffix.lower() in _READER_FORMATS or (
        path.is_dir() and any((path / name).exists() for name in ("zarr.json", ".zattrs")))


def _open_volumes(path: Path, *, channel: int | str | None, axes: str | None,
                  scene: int | str | None) -> _FileVolumes:
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if _uses_reader(path):
        if axes is not None:
            raise InputError(f"{path}: --axes applies to TIFF files only; this format "
                             "states its own axes")
        return open_with_reader(path, channel=channel, scene=scene)
    if not path.is_file():
        raise InputError(f"{path}: not a file")
    with _tifffile_log() as log:
        try:
            with tifffile.TiffFile(path) as tif:
                if not tif.series:
                    raise InputError(f"{path}: cannot read as TIFF (no image data"
                                     + (f"; {log[0]}" if log else "") + ")")
                # In an OME-TIFF each series is an OME Image (a scene, e.g. a position).
                scenes = ([s.name or f"Image:{i}" for i, s in enumerate(tif.series)]
                          if tif.is_ome else [tif.series[0].name or "Image:0"])
                i_scene = _scene_index(path, scene, scenes)
                series = tif.series[i_scene]
                _check_complete(path, tif, series, log)
                file_axes, shape, dtype = series.axes.upper(), tuple(series.shape), series.dtype
                voxel_size, voxel_note = _file_voxel_size(tif, path, i_scene)
                names = (_ome_channel_names(tif.ome_metadata, i_scene)
                         if tif.is_ome and tif.ome_metadata else [])
        except InputError:
            raise
        except Exception as exc:  # tifffile raises many kinds on damaged or non-TIFF files
            text = str(exc).splitlines()[0] if str(exc) else "no details"
            raise InputError(f"{path}: cannot read as TIFF ({type(exc).__name__}: "
                             f"{text})") from None

    file_shape = shape
    ax, shape = _resolve_axes(path, file_axes, shape, axes)
    sizes = dict(zip(ax, shape, strict=True))
    if "Z" not in ax or "Y" not in ax or "X" not in ax:
        raise InputError(f"{path}: 2D data (axes {ax}, shape {shape}); DVC needs 3D volumes "
                         "with Z, Y and X")
    chan_axes = [a for a in ax if a in "CS" and sizes[a] > 1]
    if len(chan_axes) > 1:
        raise InputError(f"{path}: both C and S axes hold channels (axes {ax}); "
                         "pass --axes to say which is which")
    n_chan = sizes[chan_axes[0]] if chan_axes else 1
    if len(names) != n_chan:
        names = []
    c = _channel_index(path, channel, n_chan, names)

    n_t = sizes.get("T", 1)
    read, reader = _array_source(path, series_shape=file_shape, series=i_scene)
    spatial = [a for a in ax if a in "ZYX"]
    order = tuple(spatial.index(a) for a in "ZYX")
    vol_shape = (sizes["Z"], sizes["Y"], sizes["X"])
    # Leading letters that `axes` split the file's first (page) axis into.
    n_split = len(shape) - len(file_shape) + 1

    def make_loader(t: int) -> Callable[[], np.ndarray]:
        index = tuple(t if a == "T" else c if a in "CS" else slice(None) for a in ax)
        if n_split > 1:
            index = (_page_slice(index[:n_split], shape[:n_split]), *index[n_split:])

        def load() -> np.ndarray:
            with _tifffile_log() as log:
                try:
                    block = np.asarray(read(index))
                except Exception as exc:  # truncated or damaged pages surface on reading
                    detail = "; ".join([f"{type(exc).__name__}: {exc}", *log[:1]])
                    raise InputError(f"{path}: cannot read time point {t} "
                                     f"({detail})") from None
            return np.ascontiguousarray(np.transpose(block, order))
        return load

    return _FileVolumes(loaders=[make_loader(t) for t in range(n_t)], shape=vol_shape,
                        dtype=np.dtype(dtype), axes=ax, voxel_size=voxel_size,
                        voxel_note=voxel_note, reader=reader, channel=c,
                        channel_name=names[c] if names else None,
                        scene=scenes[i_scene] if len(scenes) > 1 else None)


@contextlib.contextmanager
def _tifffile_log() -> Iterator[list[str]]:
    """Collect tifffile's log messages in the block instead of printing them.

    A damaged file makes tifffile log a warning and then fail; the caller puts the message
    into its one-line error. If the block succeeds, the messages are logged as usual.
    Only records from the calling thread are held back, so concurrent readers in other
    threads (dask or thread-pool workers) keep their own logging.
    """
    logger = logging.getLogger("tifffile")
    thread = threading.get_ident()
    records: list[logging.LogRecord] = []
    messages: list[str] = []

    def hold(record: logging.LogRecord) -> bool:
        if record.thread != thread or record.levelno < logging.WARNING:
            return True
        records.append(record)
        # tifffile prefixes the object's repr, e.g. "<tifffile.TiffPages @8> ..."
        messages.append(re.sub(r"^<[^>]*>\s*", "", record.getMessage()))
        return False

    # A logger-level filter stops the record before any handler, on this logger or above,
    # sees it; toggling ``propagate`` instead would race with other threads.
    logger.addFilter(hold)
    try:
        yield messages
    finally:
        logger.removeFilter(hold)
    for record in records:
        logger.handle(record)


def _resolve_axes(path: Path, file_axes: str, shape: tuple[int, ...],
                  axes: str | None) -> tuple[str, tuple[int, ...]]:
    """The axis letters of the data and its shape (with the page axis split, if asked).

    `axes` may give a letter's size after it (``"T4ZYX"``): a plain multi-page TIFF then
    reads its pages as 4 time points of Z planes each (time outermost, as the letters say).
    """
    if axes is not None:
        ax, split = _parse_axes(path, axes)
        if len(ax) == len(shape) and not split:
            return ax, tuple(shape)
        extra = len(ax) - len(shape)
        if extra >= 1 and len(set(ax)) == len(ax) and set(ax) <= _KNOWN_AXES:
            return ax, _split_pages(path, ax, split, shape, extra + 1)
        raise InputError(f"{path}: axes {axes!r} do not fit data of shape {shape}: give "
                         f"{len(shape)} distinct letters from TCZYXS, or more with the "
                         "sizes that split the pages (e.g. T4ZYX: 4 time points)")
    if len(shape) < 3:
        raise InputError(f"{path}: 2D data (shape {shape}); DVC needs 3D volumes")
    if set(file_axes) <= _KNOWN_AXES and len(set(file_axes)) == len(file_axes):
        return file_axes, tuple(shape)
    if len(shape) == 3 and file_axes.endswith("YX"):
        return "ZYX", tuple(shape)
    raise InputError(f"{path}: {len(shape)}D data of shape {shape} without axis metadata "
                     f"(axes {file_axes!r}); pass axes= / --axes, e.g. TZYX or CZYX, or "
                     "T4ZYX for pages that hold 4 time points")


def _parse_axes(path: Path, axes: str) -> tuple[str, dict[str, int]]:
    """``"T4ZYX"`` -> ``("TZYX", {"T": 4})``."""
    parts = re.findall(r"([A-Za-z])(\d*)", axes)
    if "".join(a + n for a, n in parts) != axes or not parts:
        raise InputError(f"{path}: axes {axes!r}: give letters from TCZYXS, each optionally "
                         "followed by its size (e.g. TZYX or T4ZYX)")
    letters = "".join(a.upper() for a, _ in parts)
    sizes = {a.upper(): int(n) for a, n in parts if n}
    if any(v < 1 for v in sizes.values()):
        raise InputError(f"{path}: axes {axes!r}: sizes must be >= 1")
    return letters, sizes


def _split_pages(path: Path, ax: str, sizes: dict[str, int], shape: tuple[int, ...],
                 k: int) -> tuple[int, ...]:
    """`shape` with its first axis split into the `k` leading letters of `ax`."""
    lead, pages = ax[:k], shape[0]
    unknown = [a for a in lead if a not in sizes]
    known = int(np.prod([sizes[a] for a in lead if a in sizes]))
    if len(unknown) > 1 or any(a not in lead for a in sizes):
        raise InputError(f"{path}: axes {ax!r}: give the size of all but one of "
                         f"{', '.join(lead)} (the {pages} pages are split into them), e.g. "
                         f"{lead[0]}{sizes.get(lead[0], 2)}{lead[1:]}{ax[k:]}")
    if pages % known:
        raise InputError(f"{path}: {pages} pages cannot be split into "
                         f"{' x '.join(f'{a}={sizes[a]}' for a in lead if a in sizes)}")
    split = tuple(sizes.get(a, pages // known) for a in lead)
    if int(np.prod(split)) != pages:
        raise InputError(f"{path}: axes {ax!r}: sizes {split} hold {int(np.prod(split))} "
                         f"pages, the file {pages}")
    return (*split, *shape[1:])


def _page_slice(index: tuple, sizes: tuple[int, ...]) -> slice:
    """The pages one (split) index selects, as a slice of the file's page axis.

    Every split letter but one is fixed (time point, channel); the free one (Z) runs
    through the pages at a constant stride, its letters' order being row-major.
    """
    strides = [int(np.prod(sizes[i + 1:])) for i in range(len(sizes))]
    start = sum(i * st for i, st in zip(index, strides, strict=True) if isinstance(i, int))
    free = [j for j, i in enumerate(index) if not isinstance(i, int)]
    if not free:
        return slice(start, start + 1)
    j = free[0]
    return slice(start, start + sizes[j] * strides[j], strides[j])


def _check_complete(path: Path, tif, series, log: list[str]) -> None:
    """Refuse a file whose header promises planes the file does not hold.

    tifffile fills planes an OME-XML header claims but the file lacks with zeros, and a
    file cut short loses the pages after the cut (a half file reads as one 2D page), so the
    run would correlate zeros or call the file 2D.
    """
    pages = series.pages
    present = sum(p is not None for p in pages)
    if present < len(pages):
        raise InputError(f"{path}: the header describes {len(pages)} planes (shape "
                         f"{tuple(series.shape)}), the file holds {present}: the file is "
                         "truncated or its metadata is wrong; export it again")
    size = path.stat().st_size
    for page in pages:
        ends = [o + n for o, n in zip(getattr(page, "dataoffsets", ()),
                                      getattr(page, "databytecounts", ()), strict=False)]
        if ends and max(ends) > size:
            raise InputError(f"{path}: the file is truncated (its image data run to byte "
                             f"{max(ends)}, the file has {size}); copy or export it again")
    damage = [m for m in log if "offset" in m or "truncat" in m or "corrupt" in m]
    if damage:
        raise InputError(f"{path}: the file is truncated or damaged ({damage[0]}); copy or "
                         "export it again")


def _array_source(path: Path, series_shape: tuple[int, ...], series: int = 0):
    """A function ``read(index)`` returning ``series[index]``, and the reader's name.

    A memory map when the data are uncompressed and contiguous, else a zarr view of the TIFF
    opened per read (so no file handle outlives the call).
    """
    import zarr  # slow to import; only a TIFF that cannot be memory-mapped needs it

    try:
        mm = tifffile.memmap(path, series=series, mode="r")
    except Exception:  # compressed, tiled or non-contiguous: not memory-mappable
        mm = None
    if mm is not None and mm.shape == series_shape:
        return (lambda index: mm[index]), "memmap"

    def read(index):
        with tifffile.TiffFile(path) as tif, tif.series[series].aszarr(level=0) as store:
            return zarr.open(store, mode="r")[index]
    return read, "zarr"


def _file_voxel_size(tif, path: Path,
                     image: int = 0) -> tuple[tuple[float, float, float] | None, str]:
    """The file's calibration in µm (of OME image `image`), or None with a note."""
    vs, note = None, ""
    if tif.is_ome and tif.ome_metadata:
        vs, note = _ome_voxel_size(tif.ome_metadata, path, image)
    if vs is None and tif.is_imagej and tif.imagej_metadata is not None:
        vs, ij_note = _imagej_voxel_size(tif.imagej_metadata, tif.pages.first, path)
        note = ij_note if vs is not None or not note else f"{note}; {ij_note}"
    return vs, note


def _ome_pixels(root: ET.Element, image: int) -> ET.Element | None:
    """The Pixels element of the `image`-th OME Image."""
    pixels = [el for el in root.iter() if el.tag.rsplit("}", 1)[-1] == "Pixels"]
    return pixels[image] if image < len(pixels) else None


def _ome_channel_names(xml: str, image: int) -> list[str]:
    """Channel names of OME image `image`; [] unless every channel has one."""
    try:
        pixels = _ome_pixels(ET.fromstring(xml), image)
    except ET.ParseError:
        return []
    if pixels is None:
        return []
    names = [el.get("Name") for el in pixels if el.tag.rsplit("}", 1)[-1] == "Channel"]
    return names if names and all(names) else []


def _ome_voxel_size(xml: str, path: Path,
                    image: int = 0) -> tuple[tuple[float, float, float] | None, str]:
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        return None, f"unparsable OME-XML: {exc}"
    pixels = _ome_pixels(root, image)
    if pixels is None:
        return None, "OME-XML without Pixels"
    sizes, missing = [], []
    for ax in "ZYX":
        value = pixels.get(f"PhysicalSize{ax}")
        if value is None:
            missing.append(f"PhysicalSize{ax}")
            continue
        # OME's default unit for PhysicalSize is the micrometre.
        unit = pixels.get(f"PhysicalSize{ax}Unit", "µm")
        try:
            v = float(value)
        except ValueError:
            raise InputError(f"{path}: OME PhysicalSize{ax}={value!r} is not a number") from None
        sizes.append(v * unit_to_um(unit, f"{path}: OME PhysicalSize{ax}Unit"))
    if missing:
        if len(missing) == 3:
            return None, "OME-XML without PhysicalSize"
        return None, f"OME-XML lacks {', '.join(missing)}"
    if not all(math.isfinite(v) and v > 0 for v in sizes):
        raise InputError(f"{path}: OME PhysicalSize values must be positive, got {sizes}")
    return tuple(sizes), "OME PhysicalSizeZ/Y/X"


def _imagej_voxel_size(meta: dict, page,
                       path: Path) -> tuple[tuple[float, float, float] | None, str]:
    unit = str(meta.get("unit", "")).strip()
    if unit.lower() in _UNCALIBRATED:
        return None, "ImageJ metadata without a length unit"
    factor = unit_to_um(unit, f"{path}: ImageJ unit")
    spacing = meta.get("spacing")
    xy = []
    for tag in ("YResolution", "XResolution"):
        res = page.tags.get(tag)
        if res is None:
            return None, f"ImageJ file without {tag}"
        num, den = res.value
        if num <= 0 or den <= 0:
            return None, f"ImageJ file with {tag} {num}/{den}"
        xy.append(den / num * factor)  # the tag holds pixels per unit
    if spacing is None:
        return None, "ImageJ metadata without 'spacing' (z step)"
    try:
        dz = float(spacing) * factor
    except (TypeError, ValueError):
        raise InputError(f"{path}: ImageJ spacing={spacing!r} is not a number") from None
    if not (math.isfinite(dz) and dz > 0):
        raise InputError(f"{path}: ImageJ spacing must be positive, got {spacing!r}")
    return (dz, xy[0], xy[1]), "ImageJ spacing + X/YResolution"
