"""Microscope formats (.nd2, .czi, .lif, OME-Zarr) through the bioio reader library.

Public surface
--------------
open_with_reader(path, *, channel=None, scene=None)
    What one such file contributes to a `dvcpipe.io.Stack`: lazy loaders of its ZYX
    volumes (one per time point), the channel and scene chosen, the voxel size from the
    file's metadata. Called by `dvcpipe.io.read_stack` / `read_stacks`; not needed directly.

bioio presents every format as T, C, Z, Y, X with channel names, scenes (positions) and
physical pixel sizes in µm. The plugins are the optional extra ``formats``
(``pip install "dvcpipe[formats]"``): bioio, bioio-nd2, bioio-czi, bioio-lif,
bioio-ome-zarr, bioio-ome-tiff. TIFF files keep their own reader (tifffile) in
`dvcpipe.io.stacks`.

Tested with files the tests write (OME-Zarr, CZI, OME-TIFF through the same route); ``.nd2``
and ``.lif`` go through the same code but no writer exists to make a sample file, so they
are untested here.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.io._volumes import _channel_index, _FileVolumes, _scene_index

__all__ = ["open_with_reader"]

_INSTALL = 'pip install "dvcpipe[formats]"'


def _bioimage(path: Path, reader=None):
    try:
        from bioio import BioImage
    except ImportError:
        raise InputError(f"{path}: reading {path.suffix or 'this'} files needs the formats "
                         f"extra: {_INSTALL}") from None
    try:
        return BioImage(path) if reader is None else BioImage(path, reader=reader)
    except Exception as exc:  # no plugin for the format, or a damaged file
        name = type(exc).__name__
        text = str(exc).splitlines()[0] if str(exc) else "no details"
        if "Unsupported" in name or "plugin" in text.lower():
            raise InputError(f"{path}: no installed reader for this format ({name}); "
                             f"{_INSTALL}") from None
        raise InputError(f"{path}: cannot read ({name}: {text})") from None


def _voxel_size(img, path: Path) -> tuple[tuple[float, float, float] | None, str]:
    try:
        pps = img.physical_pixel_sizes
    except Exception as exc:  # metadata a reader cannot parse
        return None, f"unreadable pixel sizes ({type(exc).__name__})"
    sizes = (pps.Z, pps.Y, pps.X)
    missing = [ax for ax, v in zip("ZYX", sizes, strict=True) if v is None]
    if missing:
        return None, f"metadata lacks the {', '.join(missing)} pixel size"
    vs = tuple(float(v) for v in sizes)
    if not all(math.isfinite(v) and v > 0 for v in vs):
        raise InputError(f"{path}: pixel sizes in the metadata must be positive, got {vs}")
    return vs, "file metadata (bioio physical pixel sizes)"


def open_with_reader(path: Path, *, channel: int | str | None = None,
                     scene: int | str | None = None):
    """Open `path` through bioio; returns the `_FileVolumes` record of `dvcpipe.io.stacks`.

    Parameters
    ----------
    path : Path
        ``.nd2``, ``.czi``, ``.lif`` file or OME-Zarr directory (any format with an
        installed bioio plugin).
    channel : int or str, optional
        Channel index or name; required when there are several.
    scene : int or str, optional
        Scene index or name; required when there are several.

    Raises
    ------
    InputError
        bioio or the format's plugin missing (naming the ``formats`` extra), unreadable
        file, unknown scene or channel (listing the file's), RGB samples, 2D data.
    """
    path = Path(path)
    img = _bioimage(path)
    reader_cls = type(img.reader)
    scenes = [str(s) for s in img.scenes]
    i_scene = _scene_index(path, scene, scenes)
    scene_id = img.scenes[i_scene]
    if i_scene:
        img.set_scene(scene_id)
    dims = img.dims
    order = dims.order
    sizes = {ax: getattr(dims, ax) for ax in order}
    if sizes.get("S", 1) > 1:
        raise InputError(f"{path}: RGB samples (S = {sizes['S']}); DVC needs one intensity "
                         "per voxel: convert to one channel")
    if sizes.get("Z", 1) < 2:
        raise InputError(f"{path}: 2D data (Z = {sizes.get('Z', 1)}); DVC needs 3D volumes")
    n_chan = sizes.get("C", 1)
    names = [str(n) for n in (img.channel_names or [])]
    if len(names) != n_chan:
        names = []
    c = _channel_index(path, channel, n_chan, names)
    voxel_size, note = _voxel_size(img, path)
    shape = (sizes["Z"], sizes["Y"], sizes["X"])

    def make_loader(t: int) -> Callable[[], np.ndarray]:
        def load() -> np.ndarray:
            # A fresh reader per volume: no file handle outlives the call, and a loader
            # sent to another process carries a path, not an open file.
            im = _bioimage(path, reader_cls)
            try:
                if i_scene:
                    im.set_scene(scene_id)
                block = im.get_image_dask_data("ZYX", T=t, C=c).compute()
            except Exception as exc:  # truncated or damaged data surface on reading
                raise InputError(f"{path}: cannot read time point {t} "
                                 f"({type(exc).__name__}: {exc})") from None
            return np.ascontiguousarray(block)
        return load

    plugin = reader_cls.__module__.split(".")[0]
    return _FileVolumes(
        loaders=[make_loader(t) for t in range(sizes.get("T", 1))], shape=shape,
        dtype=np.dtype(img.dtype), axes="TCZYX", voxel_size=voxel_size, voxel_note=note,
        reader=f"bioio:{plugin}", channel=c, channel_name=names[c] if names else None,
        scene=scenes[i_scene] if len(scenes) > 1 else None)
